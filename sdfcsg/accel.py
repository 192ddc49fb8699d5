"""Pruned SDF evaluation: a box hierarchy over the hard unions of a CSG tree.

``PrunedSDF(body)`` is a callable ``Array3f -> Float`` (like ``body._eval``) that skips subtrees
whose bounding box is provably farther than the current distance bound. Skipping happens per SIMD
packet: each hierarchy node becomes a symbolic ``dr.if_stmt`` whose body the LLVM backend jumps
over when no lane of the packet needs it.

Contract (``g = PrunedSDF(body, cutoff=D)(p)``, ``f = body._eval(p)``, ``D >= 0``):

* ``g == f`` wherever ``f < D`` (so everywhere inside the solid: the sign is exact);
* ``D <= g <= f`` wherever ``f >= D``: a lower bound of ``f`` that is still at least ``D``, so a
  sphere-tracing step by ``g`` is safe (``g <= f <= distance``) and at least ``D`` long.

``cutoff=None`` (the default) is exact everywhere: only the running minimum of a union prunes.
Up to float32 rounding of the box tests (boxes are padded by :data:`PAD`).

Lower bounds: every node gets a box ``B`` and ``(alpha, beta)`` such that for every point outside
``B``, ``f(p) >= alpha * dist(p, B) - beta``. Exact primitives have ``(1, 0)``; the ellipsoid
bound ``(rmin/rmax, 0)`` over the cube of ``rmax``; round/shell add their offset to ``beta``;
smooth unions add ``(n-1) k/4``; intersections and differences take the box of one (the first)
child, which is conservative. The plane and unknown node types are never pruned.

Only hard unions skip work. Subtracted subtrees, shells and smooth booleans are evaluated exactly
(``cutoff=None`` below them) because they need the distance on both sides of zero.

Boxes depend on parameter values: call :meth:`PrunedSDF.refresh` after changing parameters (the
hierarchy topology is kept; boxes are refitted, so the kernels do not change).
"""

from __future__ import annotations

import math

import drjit as dr
import numpy as np
from drjit.llvm.ad import Array3f, Float

from .nodes import Node, to_numpy
from .ops import Difference, Intersection, Round, Shell, Union
from .primitives import Ellipsoid, Plane, Primitive
from .transforms import Mirror, Rotate, Scale, Transform, Translate

#: Absolute padding of every box (float32 rounding of the primitive evaluation).
PAD = 1e-5
#: Items per hierarchy leaf: a box test costs about as much as a simple primitive.
LEAF_SIZE = 2
#: Coordinates beyond this are treated as unbounded.
BIG = 1e5


# ---------------------------------------------------------------------------------------------
# Lower-bound boxes (numpy, from the current parameter values)
# ---------------------------------------------------------------------------------------------

def _finite(lo, hi) -> bool:
    return bool(np.all(np.abs(lo) < BIG) and np.all(np.abs(hi) < BIG) and np.all(lo <= hi))


def bound_box(node: Node):
    """``(lo, hi, alpha, beta)`` with ``f(p) >= alpha dist(p, [lo, hi]) - beta`` outside the box,
    or None when the node gives no such bound (unbounded, unknown type)."""
    if isinstance(node, Primitive):
        if isinstance(node, Plane):
            return None
        if isinstance(node, Ellipsoid):
            r = node.value("radii")
            c = node.value("center")
            return c - r.max(), c + r.max(), float(r.min() / r.max()), 0.0
        if type(node)._eval_albedo is not Primitive._eval_albedo or not node.exact:
            return None
        lo, hi = node.bounds()
        return (lo, hi, 1.0, 0.0) if _finite(lo, hi) else None
    if isinstance(node, Union):
        boxes = [bound_box(c) for c in node.children]
        if any(b is None for b in boxes):
            return None
        grow = (len(node.children) - 1) * node.k() / 4.0
        return (np.min([b[0] for b in boxes], axis=0), np.max([b[1] for b in boxes], axis=0),
                min(b[2] for b in boxes), max(b[3] for b in boxes) + grow)
    if isinstance(node, (Intersection, Difference)):
        # max(a, ...) >= a, and the smooth versions are >= the hard ones.
        return bound_box(node.children[0])
    if isinstance(node, (Round, Shell)):
        b = bound_box(node.child)
        return None if b is None else (b[0], b[1], b[2], b[3] + node._growth())
    if isinstance(node, (Translate, Rotate, Mirror, Scale)):
        b = bound_box(node.child)
        if b is None:
            return None
        lo, hi, a, beta = b
        if isinstance(node, Translate):
            t = to_numpy(node._params["offset"])
            return lo + t, hi + t, a, beta
        if isinstance(node, Scale):
            s = to_numpy(node._params["factor"])
            return lo * s, hi * s, a, beta * s
        from .nodes import transform_bounds
        lo2, hi2 = transform_bounds(lo, hi, node.matrix())
        return lo2, hi2, a, beta
    return None


# ---------------------------------------------------------------------------------------------
# Hierarchy over the items of a (flattened) hard union
# ---------------------------------------------------------------------------------------------

def _union_items(node: Union) -> list[Node]:
    """Children of nested hard unions, flattened (min is associative)."""
    out = []
    for c in node.children:
        if isinstance(c, Union) and not c.smooth:
            out.extend(_union_items(c))
        else:
            out.append(c)
    return out


class _BVHNode:
    __slots__ = ("items", "kids", "lo", "hi", "alpha", "beta", "vars")

    def __init__(self, items, kids):
        self.items, self.kids = items, kids  # item indices (leaf) or two _BVHNode
        self.vars = None


def _build(idx: list[int], boxes, leaf_size: int) -> _BVHNode:
    if len(idx) <= leaf_size:
        return _BVHNode(idx, ())
    cen = np.array([0.5 * (boxes[i][0] + boxes[i][1]) for i in idx])
    axis = int(np.argmax(cen.max(axis=0) - cen.min(axis=0)))
    order = [idx[j] for j in np.argsort(cen[:, axis], kind="stable")]
    half = len(order) // 2
    return _BVHNode([], (_build(order[:half], boxes, leaf_size), _build(order[half:], boxes, leaf_size)))


def _refit(b: _BVHNode, boxes) -> None:
    if b.kids:
        for k in b.kids:
            _refit(k, boxes)
        parts = [(k.lo, k.hi, k.alpha, k.beta) for k in b.kids]
    else:
        parts = [boxes[i] for i in b.items]
    b.lo = np.min([q[0] for q in parts], axis=0)
    b.hi = np.max([q[1] for q in parts], axis=0)
    b.alpha = min(q[2] for q in parts)
    b.beta = max(q[3] for q in parts)


def _box_vars(b: _BVHNode):
    lo = (np.asarray(b.lo, np.float64) - PAD).astype(np.float32)
    hi = (np.asarray(b.hi, np.float64) + PAD).astype(np.float32)
    lo = np.nextafter(lo, np.float32(-np.inf))  # round outward
    hi = np.nextafter(hi, np.float32(np.inf))
    a, c = Array3f(*lo.tolist()), Array3f(*hi.tolist())
    alpha = dr.opaque(Float, b.alpha) if b.alpha != 1.0 else None
    beta = dr.opaque(Float, b.beta) if b.beta != 0.0 else None
    dr.make_opaque(a, c)
    return a, c, alpha, beta


class _UnionPlan:
    """A hard union: its items, their hierarchy, and the items that cannot be boxed."""

    def __init__(self, node: Union, leaf_size: int):
        self.node = node
        self.items = _union_items(node)
        self.leaf_size = leaf_size
        boxes = [bound_box(c) for c in self.items]
        self.loose = [i for i, b in enumerate(boxes) if b is None]
        boxed = [i for i, b in enumerate(boxes) if b is not None]
        self.root = _build(boxed, boxes, leaf_size) if boxed else None
        self.refresh(boxes)

    def refresh(self, boxes=None):
        if self.root is None:
            return
        boxes = boxes or [bound_box(c) for c in self.items]
        if any(boxes[i] is None for i in self._boxed(self.root)):
            raise ValueError(f"{self.node.label()}: a parameter change made a pruned subtree unbounded; "
                             f"rebuild the PrunedSDF")
        _refit(self.root, boxes)
        self._make_vars(self.root)

    def _boxed(self, b):
        return b.items if not b.kids else [i for k in b.kids for i in self._boxed(k)]

    def _make_vars(self, b):
        b.vars = _box_vars(b)
        for k in b.kids:
            self._make_vars(k)

    def nodes(self):
        stack = [self.root] if self.root is not None else []
        while stack:
            b = stack.pop()
            yield b
            stack.extend(b.kids)


# ---------------------------------------------------------------------------------------------
# The evaluator
# ---------------------------------------------------------------------------------------------

def box_distance(p, lo, hi):
    """Euclidean distance from ``p`` to the box [lo, hi] (0 inside)."""
    q = dr.maximum(dr.maximum(lo - p, p - hi), 0.0)
    return dr.sqrt(dr.squared_norm(q))


class PrunedSDF:
    """``Array3f -> Float`` evaluator of ``body`` that skips far subtrees (see the module doc).

    ``cutoff``: the bound D (a number, or a callable ``p -> Float`` evaluated per call); None is
    exact. ``leaf_size``: union items per hierarchy leaf. ``min_items``: unions with fewer items
    are evaluated without a hierarchy. ``stats``: count box tests per call site (for benchmarks).
    """

    def __init__(self, body: Node, cutoff=None, leaf_size: int = LEAF_SIZE, min_items: int = 4):
        if not isinstance(body, Node):
            raise TypeError(f"body: expected an sdfcsg node, got {type(body).__name__}")
        if isinstance(leaf_size, bool) or not isinstance(leaf_size, int) or leaf_size < 1:
            raise ValueError(f"leaf_size: expected a positive integer, got {leaf_size!r}")
        if cutoff is not None and not callable(cutoff):
            cutoff = float(cutoff)
            if not (cutoff >= 0 and math.isfinite(cutoff)):
                raise ValueError(f"cutoff: expected a finite number >= 0, got {cutoff!r}")
        self.body = body
        self.cutoff = cutoff
        self.min_items = min_items
        self.plans: dict[int, _UnionPlan] = {}
        self._plan(body, leaf_size)

    def _plan(self, node, leaf_size):
        if isinstance(node, Union) and not node.smooth and id(node) not in self.plans:
            plan = _UnionPlan(node, leaf_size)
            if len(plan.items) >= self.min_items and plan.root is not None:
                self.plans[id(node)] = plan
            for c in plan.items:
                self._plan(c, leaf_size)
            return
        for c in node.children:
            self._plan(c, leaf_size)

    def refresh(self):
        """Refit all boxes to the current parameter values (call after ``set_params``)."""
        for plan in self.plans.values():
            plan.refresh()

    def box_count(self) -> int:
        return sum(1 for plan in self.plans.values() for _ in plan.nodes())

    def box_variables(self) -> list:
        """The opaque box variables (inputs of the kernels; e.g. for ``dr.freeze``)."""
        out = []
        for plan in self.plans.values():
            for b in plan.nodes():
                out.extend(v for v in b.vars if v is not None)
        return out

    def __call__(self, p, cutoff=None):
        """``g(p)``; ``cutoff`` overrides the instance's bound (a Float per lane is fine)."""
        D = cutoff if cutoff is not None else self.cutoff
        if callable(D):
            D = D(p)
        elif D is not None:
            D = Float(D)
        return self._eval(self.body, p, D)

    # Each _eval returns g with: g = f where f < D, D <= g <= f elsewhere (D None: g = f).
    def _eval(self, node, p, D):
        if isinstance(node, Union) and id(node) in self.plans:
            return self._union(self.plans[id(node)], p, D)
        if isinstance(node, Union) and not node.smooth:
            return _fold_min([self._eval(c, p, D) for c in _union_items(node)])
        if isinstance(node, Intersection) and not node.smooth:
            return _fold_max([self._eval(c, p, D) for c in node.children])
        if isinstance(node, Difference) and not node.smooth:
            a, b = node.children
            return dr.maximum(self._eval(a, p, D), -self._eval(b, p, None))
        if isinstance(node, Round):
            Dc = None if D is None else D + node._f("radius", p)
            return self._eval(node.child, p, Dc) - node._f("radius", p)
        if isinstance(node, Shell):
            return node._apply(self._eval(node.child, p, None), p)
        if isinstance(node, (Union, Intersection, Difference)):  # smooth: exact children
            k = node._f("k", p)
            d = self._eval(node.children[0], p, None)
            for c in node.children[1:]:
                d, _ = node._combine(d, self._eval(c, p, None), None, None, k)
            return d
        if isinstance(node, (Translate, Rotate, Mirror, Scale)):
            Dc = D
            if isinstance(node, Scale) and D is not None:
                Dc = D / node._f("factor", p)
            return node._post(self._eval(node.child, node._inverse(p), Dc), p)
        if isinstance(node, Transform):
            return node._post(self._eval(node.child, node._inverse(p), None), p)
        return node._eval(p)

    def _union(self, plan: _UnionPlan, p, D):
        items = plan.items
        v = dr.full(Float, dr.inf, dr.width(p))
        for i in plan.loose:
            v = dr.minimum(v, self._eval(items[i], p, D))
        m_lb = dr.full(Float, dr.inf, dr.width(p)) if D is not None else None

        def visit(b, v, m_lb):
            lo, hi, alpha, beta = b.vars
            dist = box_distance(p, lo, hi)
            lb = dist if alpha is None else dist * alpha
            if beta is not None:
                lb = lb - beta
            lb = dr.select(dist > 0.0, lb, -dr.inf)
            cut = v if D is None else dr.minimum(v, D)
            go = lb <= cut
            if m_lb is not None:
                m_lb = dr.select(go, m_lb, dr.minimum(m_lb, lb))

            def true_fn(v, m_lb):
                if b.kids:
                    for k in b.kids:
                        v, m_lb = visit(k, v, m_lb)
                    return v, m_lb
                for i in b.items:
                    cd = v if D is None else dr.minimum(v, D)
                    v = dr.minimum(v, self._eval(items[i], p, cd))
                return v, m_lb

            def false_fn(v, m_lb):
                return v, m_lb

            return dr.if_stmt((v, m_lb), go, true_fn, false_fn, arg_labels=("v", "m_lb"),
                              label="sdfcsg.prune")

        v, m_lb = visit(plan.root, v, m_lb)
        return v if m_lb is None else dr.minimum(v, m_lb)


def _fold_min(ds):
    d = ds[0]
    for x in ds[1:]:
        d = dr.minimum(d, x)
    return d


def _fold_max(ds):
    d = ds[0]
    for x in ds[1:]:
        d = dr.maximum(d, x)
    return d


def pruned(body: Node, cutoff=None, **kw) -> PrunedSDF:
    """Shorthand for :class:`PrunedSDF`."""
    return PrunedSDF(body, cutoff=cutoff, **kw)
