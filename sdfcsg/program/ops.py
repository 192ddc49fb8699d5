"""Boolean operators (hard and smooth) and surface modifiers (round, shell).

Hard booleans are exact on the outside of unions and a bound elsewhere (the usual min/max CSG).
Smooth variants use the quadratic polynomial smin of radius ``k``, folded pairwise over the
children: each fold deviates from the hard result by at most ``k/4`` (so an n-ary smooth union by
at most ``(n-1) k/4``), and the result stays 1-Lipschitz.
"""

from __future__ import annotations

import drjit as dr

from .fastmath import fclip, fmax, fmin
from .nodes import CompositeNode, Node, _as_float, check_scalar, elementwise_max, elementwise_min, register, to_numpy
from .walk import BOOLEAN, MAP


def smin(a, b, k):
    """Quadratic smooth minimum and the blend weight of ``a`` (1 where a wins)."""
    h = fclip(0.5 + 0.5 * (b - a) / k, 0.0, 1.0)
    return dr.lerp(b, a, h) - k * h * (1.0 - h), h


def _mix(ca, cb, h):
    return cb + (ca - cb) * h


class Boolean(CompositeNode):
    """n-ary boolean; ``k > 0`` makes it smooth (``k`` is then a differentiable parameter)."""

    #: ``k`` is a length: 0 (hard) or in [MIN_LENGTH, MAX_LENGTH].
    constraints = {"k": {"positive": True, "length": True}}

    def __init__(self, *children: Node, k=0.0, name=None):
        if len(children) < self.min_children:
            raise ValueError(f"{self.type_name}: needs at least {self.min_children} shapes, got {len(children)}")
        super().__init__(name=name, children=children)
        # Any non-zero k is a blend radius (a tiny one is refused, not turned into a hard boolean).
        self.smooth = check_scalar(k, "k", nonnegative=True) > 0 or _as_float(k, "k") != 0
        if self.smooth:
            self._store("k", "scalar", k)

    min_children = 2
    main_param = "k"

    def lower_bound(self, child_bounds):
        """The first child's bound: max(a, ...) >= a, max(a, -b) >= a, and the smooth versions are
        >= the hard ones (the union overrides this)."""
        return child_bounds[0]

    def k(self) -> float:
        return to_numpy(self._params["k"]) if self.smooth else 0.0

    # -- the BOOLEAN protocol (sdfcsg.program.walk) ----------------------------------------------
    role = BOOLEAN

    def blend_radius(self, p):
        """``k`` in the precision of ``p`` for a smooth boolean, None for a hard one."""
        return self.param("k", p) if self.smooth else None

    def combine(self, a, b, ca, cb, k):
        """``(distance, albedo or None)`` of the result so far ``a`` (albedo ``ca``, or None)
        with the next child's ``b`` (``cb``); ``k``: :meth:`blend_radius` (None: hard)."""
        raise NotImplementedError

    def _fields(self):
        out = {"k": self.k()} if self.smooth else {}
        out["children"] = [c.to_dict() for c in self.children]
        return out

    @classmethod
    def build(cls, children, fields):
        return cls(*children, **fields)

    def _check_hard(self):
        if self.smooth:
            super()._to_manifold(0)


def _pick(mask, ca, cb):
    return None if ca is None else dr.select(mask, ca, cb)


@register
class Union(Boolean):
    type_name = "union"

    def lower_bound(self, child_bounds):
        """The children's boxes joined; a smooth union falls up to ``(n-1) k/4`` below the min."""
        if any(b is None for b in child_bounds):
            return None
        grow = (len(self.children) - 1) * self.k() / 4.0
        return (elementwise_min(b[0] for b in child_bounds), elementwise_max(b[1] for b in child_bounds),
                min(b[2] for b in child_bounds), max(b[3] for b in child_bounds) + grow)

    def combine(self, a, b, ca, cb, k):
        if k is None:
            return fmin(a, b), _pick(a <= b, ca, cb)
        d, h = smin(a, b, k)
        return d, None if ca is None else _mix(ca, cb, h)

    def sublevel_bounds(self, level):
        # Each pairwise smin fold is >= min - k/4, so {f < level} lies in the children's
        # {f < level + (n-1) k/4}.
        grow = (len(self.children) - 1) * self.k() / 4.0
        boxes = [c.sublevel_bounds(level + grow) for c in self.children]
        return elementwise_min(x[0] for x in boxes), elementwise_max(x[1] for x in boxes)

    def _to_manifold(self, segments):
        self._check_hard()
        import manifold3d as m3
        return m3.Manifold.batch_boolean([c._to_manifold(segments) for c in self.children], m3.OpType.Add)


@register
class Intersection(Boolean):
    type_name = "intersection"

    def combine(self, a, b, ca, cb, k):
        if k is None:
            return fmax(a, b), _pick(a >= b, ca, cb)
        d, h = smin(-a, -b, k)
        return -d, None if ca is None else _mix(ca, cb, h)

    def sublevel_bounds(self, level):
        # The smooth intersection is >= the hard one (max), so no growth is needed.
        boxes = [c.sublevel_bounds(level) for c in self.children]
        return elementwise_max(x[0] for x in boxes), elementwise_min(x[1] for x in boxes)

    def _to_manifold(self, segments):
        self._check_hard()
        import manifold3d as m3
        return m3.Manifold.batch_boolean([c._to_manifold(segments) for c in self.children], m3.OpType.Intersect)


@register
class Difference(Boolean):
    """``a`` minus ``b`` (exactly two children); the cut surface shows ``b``'s albedo."""
    type_name = "difference"

    def __init__(self, a: Node, b: Node, k=0.0, name=None):
        if isinstance(k, Node) or isinstance(name, Node):
            n = 3 + isinstance(name, Node)
            raise TypeError(f"difference: takes exactly two shapes (a minus b), got {n}; "
                            f"subtract a union of the others instead")
        super().__init__(a, b, k=k, name=name)

    def combine(self, a, b, ca, cb, k):
        if k is None:
            return fmax(a, -b), _pick(a >= -b, ca, cb)
        d, h = smin(-a, b, k)
        return -d, None if ca is None else _mix(ca, cb, h)

    def sublevel_bounds(self, level):
        return self.children[0].sublevel_bounds(level)

    def _to_manifold(self, segments):
        self._check_hard()
        a, b = self.children
        return a._to_manifold(segments) - b._to_manifold(segments)

    @classmethod
    def build(cls, children, fields):
        if len(children) != 2:
            raise ValueError(f"children: difference takes exactly 2 shapes, got {len(children)}")
        return cls(*children, **fields)


class Modifier(CompositeNode):
    """A node with one child and one scalar parameter ``pname``."""

    pname = ""

    @property
    def main_param(self) -> str:
        return self.pname

    def __init__(self, child: Node, value, name=None):
        super().__init__(name=name, children=(child,))
        self._store(self.pname, "scalar", value)

    @property
    def child(self) -> Node:
        return self.children[0]

    def _fields(self):
        return {self.pname: to_numpy(self._params[self.pname]), "child": self.child.to_dict()}

    @classmethod
    def build(cls, children, fields):
        return cls(children[0], **fields)

    # -- the MAP protocol (sdfcsg.program.walk): the child sees the same point --------------------
    role = MAP

    def child_point(self, p):
        return p

    def parent_distance(self, d, p):
        raise NotImplementedError

    def child_cutoff(self, D, p):
        """None: the child must be exact (a shell needs its distance on both sides of zero)."""
        return None

    def growth(self) -> float:
        """How far the modified distance may fall below the child's: ``f_mod >= f_child - growth``."""
        raise NotImplementedError

    def map_bound(self, b):
        """The bound of this node given its child's bound ``b`` (None: none)."""
        if b is None:
            return None
        lo, hi, a, beta = b
        return lo, hi, a, beta + self.growth()

    def lower_bound(self, child_bounds):
        return self.map_bound(child_bounds[0])

    def sublevel_bounds(self, level):
        # Both modifiers satisfy f_mod >= f_child - growth; a distance bound (ellipsoid) below
        # may reach further out than ``growth`` past its box, so ask the child.
        return self.child.sublevel_bounds(level + self.growth())


@register
class Round(Modifier):
    """Offset outward by ``radius``: ``f - r``."""
    type_name = "round"
    pname = "radius"
    constraints = {"radius": {"nonnegative": True, "length": True}}

    def __init__(self, child, radius, name=None):
        super().__init__(child, radius, name=name)

    def parent_distance(self, d, p):
        return d - self.param("radius", p)

    def child_cutoff(self, D, p):
        # f_child < D + r  <=>  f < D: the child's pruned value under D + r, minus r, is this one's.
        return D + self.param("radius", p)

    def growth(self):
        return to_numpy(self._params["radius"])


@register
class Shell(Modifier):
    """Onion: a wall of total ``thickness`` centred on the child's surface, ``|f| - t/2``."""
    type_name = "shell"
    pname = "thickness"
    constraints = {"thickness": {"positive": True, "length": True}}

    def __init__(self, child, thickness, name=None):
        super().__init__(child, thickness, name=name)

    def parent_distance(self, d, p):
        return dr.abs(d) - 0.5 * self.param("thickness", p)

    def growth(self):
        return 0.5 * to_numpy(self._params["thickness"])


def union(*shapes: Node, k=0.0, name=None) -> Union:
    """Union of ``shapes``; ``k > 0``: smooth blend radius."""
    return Union(*shapes, k=k, name=name)


def intersection(*shapes: Node, k=0.0, name=None) -> Intersection:
    """Intersection of ``shapes``; ``k > 0``: smooth blend radius."""
    return Intersection(*shapes, k=k, name=name)


def difference(a: Node, b: Node, k=0.0, name=None) -> Difference:
    """``a`` minus ``b``; ``k > 0``: smooth blend radius."""
    return Difference(a, b, k=k, name=name)
