"""The CSG node base class and the name -> class registry.

Every node holds its differentiable parameters as opaque Dr.Jit variables (float32, size 1) in
``self._params``; evaluation casts them to the precision of the query points (:meth:`Node.param`),
so the same tree evaluates in float32 (rendering) or float64 (finite-difference checks).
Evaluators walk a tree by the nodes' roles and public protocol (:mod:`sdfcsg.program.walk`).

Constructors and ``set_params`` check parameters by one path (:mod:`sdfcsg.program.checks`, with
the node's ``constraints``). Nodes are immutable once built (except ``name``), and trees at most
:data:`MAX_DEPTH` deep (:mod:`sdfcsg.program.deep`). This module also re-exports the names of
those modules and of :mod:`sdfcsg.program.geometry` that callers import from here.
"""

from __future__ import annotations

import copy as _copy
from typing import Any, ClassVar, Iterator

import drjit as dr
import numpy as np

from ..backend import Array3f, Array3f64, Float, Float64
from .checks import (  # noqa: F401  (re-exported)
    FLOAT32_MAX,
    FLOAT32_TINY,
    MAX_LENGTH,
    MIN_LENGTH,
    _as_float,
    _current_indices,
    cached,
    check_scalar,
    check_vec3,
    scalar_param,
    to_numpy,
    unit_vector,
    value_key,
    vec3_param,
)
from .deep import _SHALLOW, MAX_DEPTH, _deep, deep_tree  # noqa: F401  (re-exported)
from .geometry import (  # noqa: F401  (re-exported)
    elementwise_max,
    elementwise_min,
    empty_bounds,
    infinite_bounds,
    max3,
    points_like,
    rotation_matrix,
    safe_len2,
    safe_norm,
    transform_bounds,
)
from .params import PARAMS_LOCK, ParamsMixin  # noqa: F401  (re-exported)
from .walk import LEAF, evaluate

DEFAULT_ALBEDO = (0.8, 0.8, 0.8)
DEFAULT_SEGMENTS = 128

#: name -> Node subclass; serves the scene file and the CLI.
REGISTRY: dict[str, type["Node"]] = {}


def register(cls):
    """Class decorator adding a node type to :data:`REGISTRY` under ``cls.type_name``."""
    if cls.type_name in REGISTRY:
        raise ValueError(f"node type {cls.type_name!r} registered twice")
    REGISTRY[cls.type_name] = cls
    return cls


class NoExactMeshError(TypeError):
    """Raised by ``to_manifold()`` for nodes without an exact mesh-boolean counterpart; ``node``
    is the node, named in the message by its key in the tree (as in ``body.params()``)."""

    def __init__(self, msg: str, node: "Node | None" = None):
        super().__init__(msg)
        self.node = node


def _check_name(name) -> None:
    if name is not None and (not isinstance(name, str) or not name or "." in name):
        raise ValueError(f"name: expected a non-empty string without '.', got {name!r}")


class _Sealed(type):
    """Seals a node once its constructor returns (see :meth:`Node.__setattr__`)."""

    def __call__(cls, *args, **kw):
        node = super().__call__(*args, **kw)
        node.__dict__["_sealed"] = frozenset(k for k in node.__dict__ if not k.startswith("_"))
        return node


class Node(ParamsMixin, metaclass=_Sealed):
    """Base class of all CSG nodes (primitives, booleans, transforms, modifiers).

    Subclasses set ``type_name`` and ``role`` and implement that role's evaluation protocol
    (:mod:`sdfcsg.program.walk`), ``bounds`` or ``sublevel_bounds``, ``_to_manifold`` and
    ``_fields`` (the JSON fields besides ``type``, ``name`` and children).

    A node is immutable once built (renders and caches keep what they derived from it): the
    attributes its constructor set cannot be assigned or deleted, except its ``name``, which may
    be changed (the keys follow); :meth:`set_params` replaces its parameter values.
    """
    def __setattr__(self, attr: str, value) -> None:
        if attr not in self.__dict__.get("_sealed", ()):
            object.__setattr__(self, attr, value)
        elif attr == "name":
            _check_name(value)
            object.__setattr__(self, attr, value)
        else:
            raise AttributeError(f"{type(self).__name__}.{attr}: a node cannot be changed after it is built; "
                                 f"build a new node (or use set_params for its parameters)")

    def __delattr__(self, attr: str) -> None:
        if attr not in self.__dict__.get("_sealed", ()):
            object.__delattr__(self, attr)
        else:
            raise AttributeError(f"{type(self).__name__}.{attr}: a node cannot be changed after it is built")

    def derived(self, *, children=None, drop_params=(), **attrs) -> "Node":
        """A shallow copy with new ``children`` and attributes (``attrs``, existing ones only),
        sharing this node's parameter variables less ``drop_params``: for derived trees such as
        :func:`sdfcsg.compare.hard_version`. This node is unchanged."""
        m = _copy.copy(self)
        d = m.__dict__
        d["_params"] = {k: v for k, v in self._params.items() if k not in drop_params}
        d.pop("_depth", None)
        if children is not None:
            children = tuple(children)
            for i, c in enumerate(children):
                if not isinstance(c, Node):
                    raise TypeError(f"children[{i}]: expected an sdfcsg node, got {type(c).__name__}")
            d["children"] = children
        for k, v in attrs.items():
            if k.startswith("_") or k not in d:
                raise AttributeError(f"{type(self).__name__}.{k}: no such attribute")
            d[k] = v
        return m

    type_name: ClassVar[str] = "node"
    #: True when ``sdf`` is the exact Euclidean distance (where the children are exact).
    exact: ClassVar[bool] = True
    #: Parameter constraints re-checked by :meth:`set_params`: name -> checker kwargs.
    constraints: ClassVar[dict[str, dict]] = {}
    #: The parameter that stands for the node's size (the editor's Alt+wheel scales it), or None.
    main_param: ClassVar[str | None] = None
    #: Rules between this node's parameters (:class:`sdfcsg.program.constraints.Below`).
    cross_rules: ClassVar[tuple] = ()

    def __init__(self, *, name: str | None = None, children: tuple["Node", ...] = ()):
        _check_name(name)
        for i, c in enumerate(children):
            if not isinstance(c, Node):
                raise TypeError(f"children[{i}]: expected an sdfcsg node, got {type(c).__name__}")
        self.name = name
        self.children = tuple(children)
        self._params: dict[str, Any] = {}
        self._memo: dict[str, tuple] = {}
        depth = 1 + max((c.depth() for c in self.children), default=0)
        if depth > MAX_DEPTH:
            raise ValueError(f"children: the tree would be {depth} nodes deep, more than MAX_DEPTH ({MAX_DEPTH}); "
                             f"balance it (e.g. union(*parts) instead of nesting)")
        self._depth = depth
        for c in self.children:  # (see _flat_operands)
            c.__dict__["_parents"] = c.__dict__.get("_parents", 0) + 1

    def depth(self) -> int:
        """Nodes on the longest path from this node to a leaf (1 for a primitive, at most
        :data:`MAX_DEPTH`); computed without recursion and kept (children are fixed)."""
        d = self.__dict__.get("_depth")
        if d is not None:
            return d
        stack = [self]
        while stack:
            n = stack[-1]
            if "_depth" in n.__dict__:
                stack.pop()
                continue
            todo = [c for c in n.children if "_depth" not in c.__dict__]
            if todo:
                stack.extend(todo)
                continue
            n.__dict__["_depth"] = 1 + max((c.__dict__["_depth"] for c in n.children), default=0)
            stack.pop()
        return self.__dict__["_depth"]


    # -- evaluation (see sdfcsg.program.walk for the protocol of each role) ----------------------
    #: How evaluators walk this node: :data:`sdfcsg.program.walk.LEAF`, ``BOOLEAN`` or ``MAP``.
    role: ClassVar[str] = LEAF

    def distance(self, p):
        """Signed distance of this subtree at Dr.Jit points ``p`` (``Array3f``/``Array3f64``),
        in their precision: the plain tree, as the kernels inline it."""
        return evaluate(self, p)[0]

    def distance_albedo(self, p):
        """``(distance, albedo)`` at Dr.Jit points, as :meth:`distance`."""
        return evaluate(self, p, True)

    def leaf_distance(self, p):
        """A leaf's own signed distance at Dr.Jit points (role ``LEAF``)."""
        raise NotImplementedError

    def leaf_distance_albedo(self, p):
        """A leaf's ``(distance, albedo)`` (role ``LEAF``)."""
        raise NotImplementedError

    @_deep
    def sdf(self, points):
        """Signed distance (negative inside).

        ``points``: numpy array (N, 3) -> numpy (N,) in the same precision (float32 stays
        float32, anything else is evaluated in float64); a Dr.Jit Array3f/Array3f64 -> Float/Float64.
        """
        if isinstance(points, np.ndarray) or isinstance(points, (list, tuple)):
            arr = np.asarray(points)
            if arr.ndim != 2 or arr.shape[1] != 3:
                raise ValueError(f"points: expected an array of shape (N, 3), got {arr.shape}")
            if len(arr) == 0:  # Dr.Jit has no empty arrays of points to evaluate
                return np.zeros(0, dtype=np.float32 if arr.dtype == np.float32 else np.float64)
            if arr.dtype == np.float32:
                p = Array3f(arr.T.copy())
            else:
                p = Array3f64(np.ascontiguousarray(arr.T, dtype=np.float64))
            d = self.distance(p)
            return np.array(d)
        if not dr.is_array_v(points) or dr.size_v(points) != 3:
            raise TypeError(f"points: expected numpy (N, 3) or a Dr.Jit 3-vector, got {type(points).__name__}")
        _, A = points_like(points)
        return self.distance(A(points))


    @_deep
    def sdf_albedo(self, p):
        """(distance, albedo) for Dr.Jit points: a boolean shows the albedo of the surface it picks."""
        _, A = points_like(p)
        return self.distance_albedo(A(p))


    # -- geometry -----------------------------------------------------------------------------
    def lower_bound(self, child_bounds: list):
        """``(lo, hi, alpha, beta)`` with ``f(p) >= alpha dist(p, [lo, hi]) - beta`` outside the
        box, given the children's such bounds (None where a child has none), or None: no bound
        (the default, so an unknown node type is never pruned). See :mod:`sdfcsg.program.bounds`."""
        return None

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Conservative axis-aligned bounding box (lo, hi); may be infinite or empty (lo > hi)."""
        raise NotImplementedError

    def sublevel_bounds(self, level: float) -> tuple[np.ndarray, np.ndarray]:
        """A box holding ``{p : f(p) < level}`` (``level >= 0``), for parents that offset ``f``.

        This default grows ``bounds()`` by ``level``, valid where ``f`` is at least the distance to
        the solid outside it (exact SDFs); distance bounds and composite nodes override it.
        """
        lo, hi = self.bounds()
        return lo - level, hi + level

    @_deep
    def to_manifold(self, segments: int = DEFAULT_SEGMENTS):
        """The same solid as a ``manifold3d.Manifold`` built with exact mesh booleans.

        ``segments``: circular segments for curved primitives (tessellation error ~ r(1-cos(pi/segments))).
        """
        if isinstance(segments, bool) or not isinstance(segments, (int, np.integer)) or segments < 3:
            raise ValueError(f"segments: expected an integer >= 3, got {segments!r}")
        try:
            return self._to_manifold(int(segments))
        except NoExactMeshError as e:
            keys = {id(n): k for k, n in self.node_keys().items()}
            if e.node is None or id(e.node) not in keys:
                raise
            raise NoExactMeshError(self._no_mesh_message(e.node, keys[id(e.node)]), e.node) from None

    @staticmethod
    def _no_mesh_message(node: "Node", key: str) -> str:
        return (f"node {key!r} ({node.type_name}) has no exact mesh-boolean counterpart; "
                f"use body.to_mesh() for an SDF mesh instead")

    def _to_manifold(self, segments: int):
        raise NoExactMeshError(self._no_mesh_message(self, self.label()), self)

    # -- structure ----------------------------------------------------------------------------
    def label(self) -> str:
        return self.name or self.type_name

    def walk(self) -> Iterator["Node"]:
        """Unique nodes of the tree, depth first, parents before children."""
        return iter(self._subtree())

    def _subtree(self) -> tuple["Node", ...]:
        # Every frame walks the tree several times (parameters, bounds, structure): the order is
        # kept with the node. Children are fixed at construction; a copy given new children (as
        # sdfcsg.compare.hard_version makes) gets a new tuple, which invalidates it.
        # Only the descendants are kept: a node holding itself would be freed by the cyclic
        # garbage collector instead of when its last reference goes.
        return (self,) + self._descendants()

    def _descendants(self) -> tuple["Node", ...]:
        c = self.__dict__.get("_subtree_cache")
        if c is not None and c[0] is self.children:
            return c[1]
        seen: set[int] = {id(self)}
        out = []
        stack = list(reversed(self.children))
        while stack:
            n = stack.pop()
            if id(n) in seen:
                continue
            seen.add(id(n))
            out.append(n)
            stack.extend(reversed(n.children))
        rest = tuple(out)
        self.__dict__["_subtree_cache"] = (self.children, rest)
        return rest

    def node_keys(self) -> dict[str, "Node"]:
        """Key prefix -> node: the node's name, or ``<type><index>`` for unnamed nodes."""
        rest = self._descendants()
        nodes = (self,) + rest
        names = tuple(n.name for n in nodes)
        c = self.__dict__.get("_keys_cache")
        if c is None or c[0] is not rest or c[1] != names:
            # The keys in walk order, one per node (kept without the nodes, see _subtree).
            c = self.__dict__["_keys_cache"] = (rest, names, tuple(self._node_keys(nodes)))
        return dict(zip(c[2], nodes))

    @staticmethod
    def _node_keys(nodes) -> dict[str, "Node"]:
        out: dict[str, Node] = {}
        counters: dict[str, int] = {}
        named = {n.name for n in nodes if n.name}
        for n in nodes:
            if n.name:
                if n.name in out:
                    raise ValueError(f"name: {n.name!r} is used by two different nodes")
                out[n.name] = n
                continue
            while True:
                i = counters.get(n.type_name, 0)
                counters[n.type_name] = i + 1
                key = f"{n.type_name}{i}"
                if key not in named:
                    break
            out[key] = n
        return out


    def copy(self, params: dict[str, Any] | None = None) -> "Node":
        """A clone of this tree: the same structure, names and parameter values in new
        variables (set_params on one leaves the other as it is; no gradients attached). Subtrees
        the tree shares are shared by the clone too. ``params``: values to replace, by dotted key
        as :meth:`set_params` takes them (checked as it checks them)."""
        clones: dict[int, Node] = {}
        for n in _children_first(self):
            m = _copy.copy(n)
            d = m.__dict__
            for k in _DERIVED:
                d.pop(k, None)
            d["_params"] = {k: _fresh(v) for k, v in n._params.items()}
            d["_memo"] = {}
            kids = tuple(clones[id(c)] for c in n.children)
            for c in kids:  # (see _flat_operands)
                c.__dict__["_parents"] = c.__dict__.get("_parents", 0) + 1
            d["children"] = kids
            clones[id(n)] = m
        out = clones[id(self)]
        if params:
            out.set_params(params)
        return out

    # -- serialization ------------------------------------------------------------------------
    @_deep
    def to_dict(self) -> dict:
        """JSON-ready description: ``{"type": ..., "name": ..., <fields>, children}``."""
        d: dict[str, Any] = {"type": self.type_name}
        if self.name:
            d["name"] = self.name
        d.update(self._fields())
        return d

    def _fields(self) -> dict:
        raise NotImplementedError

    def __repr__(self):
        if self.depth() > _SHALLOW:  # (the repr of a deep dict recurses in C)
            return f"{type(self).__name__}(<{len(self._subtree())} nodes, {self.depth()} deep>)"
        return f"{type(self).__name__}({self.to_dict()})"

    # -- operators ----------------------------------------------------------------------------
    # The operator classes live in modules above this one (ops, transforms); :data:`REGISTRY`
    # holds them once ``sdfcsg`` is imported, so this module does not import them.
    def __or__(self, other):
        """Hard union; chains (``b = b | part``) give one n-ary union (see :func:`_flat_operands`)."""
        Union = REGISTRY["union"]
        return Union(*_flat_operands(Union, self), *_flat_operands(Union, other))

    def __and__(self, other):
        """Hard intersection; chains give one n-ary intersection, as ``|``."""
        Intersection = REGISTRY["intersection"]
        return Intersection(*_flat_operands(Intersection, self), *_flat_operands(Intersection, other))

    def __sub__(self, other):
        return REGISTRY["difference"](self, other)

    def translate(self, offset, name=None):
        """Move by ``offset``."""
        return REGISTRY["translate"](self, offset, name=name)

    def rotate(self, angle, axis=(0, 0, 1), name=None):
        """Rotate by ``angle`` degrees about ``axis`` through the world origin (as manifold3d)."""
        return REGISTRY["rotate"](self, angle, axis=axis, name=name)

    def scale(self, factor, name=None):
        """Uniform scale about the world origin (the distance stays exact)."""
        return REGISTRY["scale"](self, factor, name=name)

    def mirror(self, axis, name=None):
        """Reflect across the plane through the origin with normal ``axis``."""
        return REGISTRY["mirror"](self, axis, name=name)

    def round(self, radius, name=None):
        """Offset the surface outward by ``radius`` (rounds convex edges)."""
        return REGISTRY["round"](self, radius, name=name)

    def shell(self, thickness, name=None):
        """Hollow shell of total wall ``thickness`` centred on the surface (onion)."""
        return REGISTRY["shell"](self, thickness, name=name)


def _flat_operands(cls, node) -> tuple:
    """The operands ``node`` stands for in a hard ``cls`` operator: its children where it is
    itself an unnamed hard ``cls`` that is no other node's child (a chain's previous result),
    else ``node``. The n-ary boolean is exactly the same solid (min/max are associative, and the
    albedo goes to the first of equal children either way) without a recursion level per part;
    the chain's intermediate nodes, which hold no parameters, are not in it (so later unnamed
    nodes of their type are numbered without them). A node already in a tree stays whole (it is
    shared: the tree must keep holding it), as do named and smooth ones."""
    if (type(node) is cls and not node.smooth and node.name is None
            and not node.__dict__.get("_parents")):
        return node.children
    return (node,)


class CompositeNode(Node):
    """A node built from children: its box is the sublevel box of its children at level 0."""

    @_deep
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return self.sublevel_bounds(0.0)


#: Values a node keeps of its tree or derives for a renderer, dropped by :meth:`Node.copy`.
_DERIVED = ("_subtree_cache", "_keys_cache", "_parents", "_tracing_sdf", "_tape_program", "_tape_plain")


def _children_first(root: Node) -> list[Node]:
    """The unique nodes of the tree of ``root``, each after all of its children (no recursion)."""
    out, done, stack = [], set(), [(root, False)]
    while stack:
        n, expanded = stack.pop()
        if id(n) in done:
            continue
        if expanded:
            done.add(id(n))
            out.append(n)
            continue
        stack.append((n, True))
        stack.extend((c, False) for c in reversed(n.children) if id(c) not in done)
    return out


def _fresh(v):
    """A new opaque variable holding the (detached) value of the parameter ``v``."""
    return scalar_param(to_numpy(v)) if isinstance(v, (Float, Float64)) else vec3_param(to_numpy(v))
