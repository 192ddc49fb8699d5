"""The CSG node base class, parameter handling and the name -> class registry.

Every node holds its differentiable parameters as opaque Dr.Jit variables (float32, size 1) in
``self._params``; evaluation casts them to the precision of the query points, so the same tree
evaluates in float32 (rendering) or float64 (finite-difference checks).

Constructors and ``set_params`` check parameters by one path (``check_scalar``/``check_vec3``
with the node's ``constraints``), on the float32 values stored: lengths and coordinates within
+-:data:`MAX_LENGTH`, positive lengths at least :data:`MIN_LENGTH`, so that the formulas'
float32 squares stay finite and the smallest solid has an inside. Nodes are immutable once built
(except ``name``), and trees at most :data:`MAX_DEPTH` deep (:func:`deep_tree`).
"""

from __future__ import annotations

import contextlib
import copy
import functools
import math
import sys
import threading
from typing import Any, ClassVar, Iterator

import drjit as dr
import numpy as np

from ..backend import Array3f, Array3f64, Float, Float64
from .fastmath import fmax

DEFAULT_ALBEDO = (0.8, 0.8, 0.8)
DEFAULT_SEGMENTS = 128
FLOAT32_MAX = float(np.finfo(np.float32).max)
#: Smallest normal float32: a non-zero parameter below it would be stored as a subnormal or 0.
FLOAT32_TINY = float(np.finfo(np.float32).tiny)
#: Largest magnitude of a length or coordinate parameter (radii, sizes, centres, offsets, ...).
#: The formulas square coordinates in float32 (squared norms of differences of a few such
#: values): ``3 * (4 * MAX_LENGTH)**2`` stays far below ``FLOAT32_MAX`` (3.4e38).
MAX_LENGTH = 1e18
#: Smallest positive length (radii, sizes, smooth radius ``k``, shell thickness, scale factor):
#: well above :func:`safe_norm`'s floor (1e-15), which would leave a smaller solid no inside,
#: and with a square (1e-24) in float32's normal range.
MIN_LENGTH = 1e-12
#: Lock held by :meth:`Node.set_params` while it validates and swaps parameter values; renderers
#: hold it while they read them, so a ``set_params`` from another thread waits for the frame.
PARAMS_LOCK = threading.RLock()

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


# ---------------------------------------------------------------------------------------------
# Parameter validation and conversion
# ---------------------------------------------------------------------------------------------

def _as_float(value, name: str) -> float:
    if isinstance(value, (Float, Float64)):
        value = dr.detach(value)
        if dr.width(value) != 1:
            raise ValueError(f"{name}: expected a scalar, got an array of width {dr.width(value)}")
        value = value[0]
    if value is None:
        raise TypeError(f"{name}: expected a number, got null/None")
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise TypeError(f"{name}: expected a number, got {type(value).__name__}")
    try:
        v = float(value)
    except OverflowError:  # a Python int beyond float64
        raise ValueError(f"{name}: {_digits(value)} is out of float32 range (|x| <= {FLOAT32_MAX:.3g})") from None
    if not math.isfinite(v):
        raise ValueError(f"{name}: expected a finite number, got {v}")
    if abs(v) > FLOAT32_MAX:
        # Parameters are float32: a larger value would silently become infinite.
        raise ValueError(f"{name}: {v} is out of float32 range (|x| <= {FLOAT32_MAX:.3g})")
    return v


def _tiny(v: np.ndarray) -> np.ndarray:
    """Where a non-zero value would be stored as a float32 subnormal or 0."""
    return (v != 0) & (np.abs(v) < FLOAT32_TINY)


def _refuse_tiny(v, name: str) -> None:
    # A positive parameter stored as 0 or a subnormal: a radius of 0, a blend radius dividing by 0.
    raise ValueError(f"{name}: {v} rounds to 0 or a subnormal in float32 (positive values need "
                     f">= {FLOAT32_TINY:.3g})")


def _digits(value) -> str:
    return f"an integer of {len(str(abs(int(value))))} digits"


def _as_vec3(value, name: str) -> np.ndarray:
    if isinstance(value, (Array3f, Array3f64)):
        if dr.width(value) != 1:
            raise ValueError(f"{name}: expected one 3-vector, got an array of width {dr.width(value)}")
        value = np.array(dr.detach(value), dtype=np.float64).reshape(3)
    if isinstance(value, (str, bytes)) or not hasattr(value, "__len__"):
        raise TypeError(f"{name}: expected 3 numbers, got {type(value).__name__}")
    if len(value) != 3:
        raise ValueError(f"{name}: expected 3 numbers, got {len(value)}")
    return np.array([_as_float(v, f"{name}[{i}]") for i, v in enumerate(value)])


def _check_length(v32: np.ndarray, v, name: str, positive: bool, what: str) -> None:
    if np.any(np.abs(v32) > MAX_LENGTH):
        raise ValueError(f"{name}: {what} must lie within +-{MAX_LENGTH:g} (MAX_LENGTH: float32 squares of "
                         f"coordinates must stay finite), got {v}")
    if positive and np.any(v32 < float(np.float32(MIN_LENGTH))):  # MIN_LENGTH itself passes
        raise ValueError(f"{name}: {what} must be >= {MIN_LENGTH:g} (MIN_LENGTH: smaller solids have no "
                         f"float32 inside), got {v}")


def check_scalar(value, name: str, *, positive=False, nonnegative=False, length=False) -> float:
    """Validate a scalar parameter; errors name ``name``.

    Every number must be finite and within the float32 range; the rules hold for the float32
    value a parameter stores. A non-zero value below the normal float32 range is refused where it
    must be positive, and returned as 0 elsewhere (not stored as a subnormal). ``length``: a
    length or coordinate, within +-:data:`MAX_LENGTH`, and with ``positive`` at least
    :data:`MIN_LENGTH`.
    """
    v = _as_float(value, name)
    if _tiny(np.array(v)):
        if positive:
            _refuse_tiny(v, name)
        v = 0.0  # closer to 0 than any normal float32: stored as 0, not as a subnormal
    v32 = float(np.float32(v))
    if positive and not v32 > 0:
        raise ValueError(f"{name}: must be > 0, got {v}")
    if nonnegative and not v32 >= 0:
        raise ValueError(f"{name}: must be >= 0, got {v}")
    if length:
        _check_length(np.array(v32), v, name, positive, "the value")
    return v


def check_vec3(value, name: str, *, positive=False, unit_interval=False, nonzero=False,
               scalar_ok=False, length=False) -> np.ndarray:
    """Validate a 3-vector parameter (``scalar_ok`` broadcasts a number); errors name ``name``.

    The rules hold for the float32 values stored, as in :func:`check_scalar` (``length``:
    every component; the components of a ``nonzero`` direction are returned as given).
    """
    if scalar_ok and isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool):
        value = [value] * 3
    v = _as_vec3(value, name)
    tiny = _tiny(v)
    if positive and np.any(tiny):
        _refuse_tiny(v.tolist(), name)
    if not nonzero:  # (a direction is normalized from its float64 components)
        v[tiny] = 0.0
    v32 = v.astype(np.float32).astype(np.float64)
    if positive and not np.all(v32 > 0):
        raise ValueError(f"{name}: all components must be > 0, got {v.tolist()}")
    if unit_interval and not np.all((v32 >= 0) & (v32 <= 1)):
        raise ValueError(f"{name}: components must lie in [0, 1], got {v.tolist()}")
    if nonzero and not np.linalg.norm(v) > 0:
        raise ValueError(f"{name}: must be a non-zero vector")
    if length:
        _check_length(v32, v.tolist(), name, positive, "components")
    return v


def unit_vector(v) -> np.ndarray:
    """``v / |v|`` computed in float64 (a float32 norm of tiny or huge components underflows or
    overflows). A vector already unit to float32 precision is kept as it is: normalizing a stored
    float32 unit vector again can move its last bit, and a saved scene must reload exactly."""
    v = np.asarray(v, dtype=np.float64)
    n = float(np.linalg.norm(v))
    if abs(n - 1.0) <= 1e-6:
        return v
    u = v / n
    u[np.abs(u) < FLOAT32_TINY] = 0.0  # would be float32 subnormals
    return u


def scalar_param(v: float) -> Float:
    """An opaque (never baked into kernels) float32 Dr.Jit scalar."""
    return dr.opaque(Float, float(v))


def vec3_param(v) -> Array3f:
    a = Array3f(*[float(x) for x in v])
    dr.make_opaque(a)
    return a


def value_key(arrays) -> tuple[list, list]:
    """``(kept, indices)``: references to the Dr.Jit variables of ``arrays`` and their JIT indices.

    While ``kept`` lives, equal indices mean equal values: the kept references stop the indices
    from being recycled, and make in-place writes (``x[0] = v`` writes in place when nothing else
    holds the variable) copy to a new index instead."""
    kept = [type(a)(dr.detach(a)) for a in arrays]
    return kept, dr.detail.collect_indices(kept)


def _current_indices(arrays) -> list:
    # AD + JIT indices: equal to the kept JIT indices only for the same variables (where no
    # gradients are enabled); with gradients a key misses, which is safe.
    return dr.detail.collect_indices(arrays)


#: id(array) -> (kept variables, their indices, value): reads of unchanged parameters (every
#: frame reads every parameter for bounds and boxes). See :func:`value_key`.
_READS: dict = {}
_READS_MAX = 1 << 14


def cached(store: dict, key, arrays, compute, current=None):
    """``compute()`` kept in ``store[key]`` until one of the Dr.Jit ``arrays`` it derives from
    changes (see :func:`value_key`). ``current``: ``value_key(arrays)`` where the caller keeps
    one for these arrays (it is then only made once for several memos of the same values)."""
    hit = store.get(key)
    idx = _current_indices(arrays) if current is None else current[1]
    if hit is not None and hit[1] == idx:
        return hit[2]
    kept, idx = value_key(arrays) if current is None else current
    value = compute()
    store[key] = (kept, idx, value)
    return value


def to_numpy(x) -> np.ndarray | float:
    """Detached numpy copy of a parameter (float for scalars, shape (3,) for vectors)."""
    if dr.width(x) == 1 and isinstance(x, (Float, Float64, Array3f, Array3f64)):
        if len(_READS) >= _READS_MAX:
            _READS.clear()
        v = cached(_READS, id(x), (x,), lambda: _read(x))
        return v if isinstance(v, float) else v.copy()
    return _read(x)


def _read(x):
    x = dr.detach(x)
    if isinstance(x, (Float, Float64)):
        return float(x[0])
    if dr.width(x) == 1:  # per-component reads: 5x faster than np.array (per-frame box refits)
        return np.array([x.x[0], x.y[0], x.z[0]], dtype=np.float64)
    return np.array(x, dtype=np.float64).reshape(3)


# ---------------------------------------------------------------------------------------------
# Small SDF helpers, generic over float32/float64 Dr.Jit types
# ---------------------------------------------------------------------------------------------

def safe_norm(v):
    """|v| with finite gradients at v = 0 (``dr.norm`` gives NaN there)."""
    return dr.sqrt(fmax(dr.squared_norm(v), 1e-30))


def safe_len2(x, y):
    return dr.sqrt(fmax(x * x + y * y, 1e-30))


def _fold(ufunc, arrays) -> np.ndarray:
    it = iter(arrays)
    out = np.array(next(it), dtype=np.float64)
    for a in it:
        ufunc(out, a, out=out)
    return out


def elementwise_min(arrays) -> np.ndarray:
    """Componentwise minimum of a sequence of small numpy arrays (``np.min(list, axis=0)`` first
    converts the list to an array, which dominates for the 3-vectors of boxes)."""
    return _fold(np.minimum, arrays)


def elementwise_max(arrays) -> np.ndarray:
    """Componentwise maximum, as :func:`elementwise_min`."""
    return _fold(np.maximum, arrays)


def max3(v):
    return fmax(fmax(v.x, v.y), v.z)


def points_like(p):
    """(Float type, Array3 type) matching the precision of ``p``."""
    if dr.type_v(p) == dr.VarType.Float64:
        return Float64, Array3f64
    return Float, Array3f


# ---------------------------------------------------------------------------------------------
# Deep trees
# ---------------------------------------------------------------------------------------------

#: Deepest tree (nodes on the longest root-to-leaf path) that the constructors build (and
#: evaluation, bounds, meshing and serialization walk). The walks recurse once per level, a few
#: Python frames each; some callers' walks also use C stack (about 0.5 KB per level where
#: Python re-enters through C): 2,000 levels stay well within a thread's 8 MB stack. Dr.Jit
#: traces such kernels (5,000-deep chains were checked); LLVM compiles them slowly (seconds at
#: 1,000 levels).
MAX_DEPTH = 2000
_FRAMES_PER_LEVEL = 12  # the node walks use 2-4 frames per level; upper layers' walks more
_SHALLOW = 40  # trees up to this depth need no raised limit
_LIMIT_LOCK = threading.Lock()
_LIMIT_STATE = {"active": 0, "saved": None}


@contextlib.contextmanager
def deep_tree(*nodes: "Node"):
    """Context manager (or, called, decorator) letting recursive walks of the trees of ``nodes``
    run at their depth: Python's recursion limit is raised (for all threads, restored when the
    last such context exits) to cover the deepest one's walks; without nodes, to cover any tree
    (:data:`MAX_DEPTH`, which constructors enforce). The node entry points (``sdf``,
    ``sdf_albedo``, ``bounds``, ``to_dict``, ``to_manifold``) use it; upper layers wrap their own
    walks (rendering, scene files) in it: ``with deep_tree(body): ...`` or ``@deep_tree()``.
    """
    depth = max((n.depth() for n in nodes), default=MAX_DEPTH)
    if depth > MAX_DEPTH:
        raise ValueError(f"body: the tree is {depth} nodes deep, more than MAX_DEPTH ({MAX_DEPTH}); "
                         f"balance it (e.g. union(*parts) instead of chained |)")
    if depth <= _SHALLOW:
        yield
        return
    need = _stack_depth() + _FRAMES_PER_LEVEL * depth + 1000
    with _LIMIT_LOCK:
        st = _LIMIT_STATE
        if st["active"] == 0:
            st["saved"] = sys.getrecursionlimit()
        st["active"] += 1
        if sys.getrecursionlimit() < need:
            sys.setrecursionlimit(need)
    try:
        yield
    finally:
        with _LIMIT_LOCK:
            st["active"] -= 1
            if st["active"] == 0:
                sys.setrecursionlimit(st["saved"])


def _stack_depth() -> int:
    f, n = sys._getframe(), 0
    while f is not None:
        f, n = f.f_back, n + 1
    return n


def _deep(method):
    """Runs a node entry point under :func:`deep_tree` when its tree is deep."""
    @functools.wraps(method)
    def wrapper(self, *args, **kw):
        if self.depth() <= _SHALLOW:
            return method(self, *args, **kw)
        with deep_tree(self):
            return method(self, *args, **kw)
    return wrapper


# ---------------------------------------------------------------------------------------------
# Node base class
# ---------------------------------------------------------------------------------------------

def _check_name(name) -> None:
    if name is not None and (not isinstance(name, str) or not name or "." in name):
        raise ValueError(f"name: expected a non-empty string without '.', got {name!r}")


class _Sealed(type):
    """Seals a node once its constructor returns (see :meth:`Node.__setattr__`)."""

    def __call__(cls, *args, **kw):
        node = super().__call__(*args, **kw)
        node.__dict__["_sealed"] = frozenset(k for k in node.__dict__ if not k.startswith("_"))
        return node


class Node(metaclass=_Sealed):
    """Base class of all CSG nodes (primitives, booleans, transforms, modifiers).

    Subclasses set ``type_name`` and implement ``_eval``, ``bounds``, ``_to_manifold`` and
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
        m = copy.copy(self)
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

    def memo(self, name: str, compute):
        """``compute()``, kept until one of this node's own parameters changes (values derived
        from parameters that every frame needs, such as primitive boxes; see :func:`cached`)."""
        return cached(self._memo, name, tuple(self._params.values()), compute)

    def subtree_memo(self, name: str, compute, values=None, key=None):
        """``compute()``, kept until a parameter of this node or below changes (values a frame
        derives from the whole subtree: its bounds, its pruning boxes; see :func:`cached`).
        ``values``: ``self.param_values()`` where the caller already has it; ``key``:
        ``self.values_key(values)``, where it has that too (one look at the variables for
        several memos)."""
        # id(self) in the key: shallow copies of a node share its memo dict (sdfcsg.compare).
        values = self.param_values() if values is None else values
        return cached(self._memo, ("subtree", name, id(self)), values, compute,
                      self.values_key(values) if key is None else key)

    def values_key(self, values=None) -> tuple[list, list]:
        """:func:`value_key` of ``self.param_values()`` (or ``values``, the same list), made once
        per state of the subtree's parameters and shared by its memos."""
        values = self.param_values() if values is None else values
        k = ("values_key", id(self))
        hit = self._memo.get(k)
        if hit is None or hit[1] != _current_indices(values):
            hit = self._memo[k] = value_key(values)
        return hit

    def param_values(self) -> list:
        """The parameter arrays of this subtree, in the order of ``params()`` (without building
        the keys: per-frame code needs only the variables)."""
        return [v for n in self._subtree() for v in n._params.values()]

    def grad_enabled(self, values=None) -> bool:
        """Whether a parameter of this node or below has gradients enabled (``values``:
        ``self.param_values()`` where the caller already has it)."""
        return any(dr.grad_enabled(v) for v in (self.param_values() if values is None else values))

    # -- evaluation ---------------------------------------------------------------------------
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
            d = self._eval(p)
            return np.array(d)
        if not dr.is_array_v(points) or dr.size_v(points) != 3:
            raise TypeError(f"points: expected numpy (N, 3) or a Dr.Jit 3-vector, got {type(points).__name__}")
        _, A = points_like(points)
        return self._eval(A(points))

    def _eval(self, p):
        raise NotImplementedError

    @_deep
    def sdf_albedo(self, p):
        """(distance, albedo) for Dr.Jit points: a boolean shows the albedo of the surface it picks."""
        _, A = points_like(p)
        return self._eval_albedo(A(p))

    def _eval_albedo(self, p):
        raise NotImplementedError

    def _f(self, key: str, p):
        """Scalar parameter ``key`` cast to the precision of ``p``."""
        v = self._params[key]
        F, _ = points_like(p)
        return v if F is Float else F(v)

    def _v(self, key: str, p):
        v = self._params[key]
        _, A = points_like(p)
        return v if A is Array3f else A(v)

    # -- geometry -----------------------------------------------------------------------------
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Conservative axis-aligned bounding box (lo, hi); may be infinite or empty (lo > hi)."""
        raise NotImplementedError

    def _sublevel_bounds(self, level: float) -> tuple[np.ndarray, np.ndarray]:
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

    # -- parameters ---------------------------------------------------------------------------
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

    def params(self) -> dict[str, Any]:
        """Differentiable parameters by dotted key (``"ball.radius"``): the live Dr.Jit variables."""
        return {f"{k}.{pk}": pv for k, n in self.node_keys().items() for pk, pv in n._params.items()}

    def set_params(self, values: dict[str, Any]) -> None:
        """Replace parameters by dotted key; values are numbers/vectors or Dr.Jit variables.

        Constraints (positive radii, ...) are checked as the constructors check them; nothing is
        changed if any value is bad. Holds :data:`PARAMS_LOCK` while it checks and swaps.
        """
        if not isinstance(values, dict):
            raise TypeError(f"values: expected a dict of dotted key -> value (as body.params() gives), "
                            f"got {type(values).__name__}")
        with PARAMS_LOCK:
            self._set_params(values)

    def _set_params(self, values: dict[str, Any]) -> None:
        nodes = self.node_keys()
        staged = []
        for key, value in values.items():
            if not isinstance(key, str):
                raise TypeError(f"values: keys must be dotted parameter names, got {key!r}")
            prefix, _, pname = key.rpartition(".")
            node = nodes.get(prefix)
            if node is None or pname not in node._params:
                raise KeyError(f"{key!r}: no such parameter (have {sorted(self.params())})")
            staged.append((node, pname, node._coerce_param(pname, value, key)))
        old = [(node, pname, node._params[pname]) for node, pname, _ in staged]
        for node, pname, v in staged:
            node._params[pname] = v
        # Cross-parameter rules (torus minor < major, ...) need the new values together; rules on
        # a subtree (a scale's extent) see a change anywhere below.
        prefix = {id(n): k for k, n in nodes.items()}
        check = {id(n): n for n, _, _ in staged}
        check.update((id(n), n) for n in nodes.values() if n.checks_subtree)
        for node in check.values():
            try:
                node._check()
            except ValueError as e:
                for n, pname, v in old:
                    n._params[pname] = v
                raise ValueError(f"{prefix[id(node)]}.{e}") from None

    #: Whether :meth:`_check` reads the subtree's parameters (``set_params`` then runs it on any change).
    checks_subtree: ClassVar[bool] = False

    def _check(self):
        """Cross-parameter checks, run on construction and by ``set_params`` (raise ValueError)."""

    def _adjust(self, pname: str, v):
        """The value stored for the checked float64 value ``v`` of ``pname`` (a plane normal is
        normalized, an angle reduced): done in float64 before the float32 rounding. For a vector,
        the adjusted value must be a positive multiple of ``v``."""
        return v

    def _store(self, pname: str, kind: str, value, **extra) -> None:
        """Check and store parameter ``pname`` (``kind``: ``"scalar"`` or ``"vec3"``) as
        ``set_params`` does (``extra``: constructor-only rules, such as ``scalar_ok``)."""
        self._params[pname] = self._coerce(pname, kind, value, pname, extra)

    def _coerce_param(self, pname: str, value, key: str):
        kind = "scalar" if isinstance(self._params[pname], Float) else "vec3"
        return self._coerce(pname, kind, value, key, {})

    def _coerce(self, pname: str, kind: str, value, key: str, extra: dict):
        rules = {**self.constraints.get(pname, {}), **extra}
        check = check_scalar if kind == "scalar" else check_vec3
        if dr.is_array_v(value) and dr.width(value) == 1 and dr.grad_enabled(value):
            # An attached variable (e.g. from an optimizer): keep it, so gradients flow.
            val = check(to_numpy(value), key, **rules)
            new = self._adjust(pname, val)
            var = Float(value) if kind == "scalar" else Array3f(value)
            if kind == "scalar" and new != val:  # same derivative, shifted value
                var = Float(new) + (var - dr.detach(var))
            elif kind == "vec3" and not np.array_equal(new, val):
                var = var * Float(float(np.linalg.norm(new) / np.linalg.norm(val)))
            return var
        v = self._adjust(pname, check(value, key, **rules))
        return scalar_param(v) if kind == "scalar" else vec3_param(v)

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
        return self._sublevel_bounds(0.0)


def empty_bounds() -> tuple[np.ndarray, np.ndarray]:
    return np.full(3, np.inf), np.full(3, -np.inf)


def infinite_bounds() -> tuple[np.ndarray, np.ndarray]:
    return np.full(3, -np.inf), np.full(3, np.inf)


def rotation_matrix(axis, angle_degrees: float) -> np.ndarray:
    """3x3 rotation by ``angle_degrees`` about unit ``axis`` (right-handed)."""
    k = np.asarray(axis, dtype=np.float64)
    k = k / np.linalg.norm(k)
    a = math.radians(angle_degrees)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(a) * K + (1 - math.cos(a)) * (K @ K)


def transform_bounds(lo, hi, M: np.ndarray, t=None):
    """AABB of the box (lo, hi) under x -> M x + t (infinite stays infinite)."""
    t = np.zeros(3) if t is None else np.asarray(t, dtype=np.float64)
    if np.any(lo > hi):
        return lo.copy(), hi.copy()
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        return infinite_bounds()
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    c = corners @ M.T + t
    return c.min(axis=0), c.max(axis=0)

