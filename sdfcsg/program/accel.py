"""Pruned SDF evaluation: a box hierarchy over the hard unions of a CSG tree.

``PrunedSDF(body)`` is an :class:`sdfcsg.program.program.SDFProgram` (callable ``Array3f ->
Float``, like ``body.distance``) that skips subtrees whose bounding box is provably farther than
the current distance bound. Skipping happens per SIMD packet: each hierarchy node becomes a
symbolic ``dr.if_stmt`` whose body the LLVM backend jumps over when no lane of the packet needs it.

Contract (``g = PrunedSDF(body, cutoff=D)(p)``, ``f = body.distance(p)``, ``D >= 0``):

* ``g == f`` wherever ``f < D`` (so everywhere inside the solid: the sign is exact);
* ``D <= g <= f`` wherever ``f >= D``: a lower bound of ``f`` that is still at least ``D``, so a
  sphere-tracing step by ``g`` is safe (``g <= f <= distance``) and at least ``D`` long.

``cutoff=None`` (the default) is exact everywhere: only the running minimum of a union prunes.
Up to float32 rounding of the box tests (boxes are padded by :data:`sdfcsg.program.cast.PAD`).
The boxes are the lower bounds of :mod:`sdfcsg.program.bounds`.

Only hard unions skip work. Subtracted subtrees, shells and smooth booleans are evaluated exactly
(``cutoff=None`` below them) because they need the distance on both sides of zero; a one-child
map passes the cutoff its ``child_cutoff`` gives (:mod:`sdfcsg.program.walk`).

Boxes depend on parameter values: call :meth:`PrunedSDF.refresh` after changing parameters (the
hierarchy topology is kept; boxes are refitted, so the kernels do not change).
"""

from __future__ import annotations

import math

import drjit as dr
import numpy as np

from ..backend import Array3f, Float, UInt32
from . import cast
from .atoms import NO_ATOM, atom_count, takes_second
from .bounds import BIG, atom_bounds, bound_box  # noqa: F401  (atom_bounds, bound_box: re-exported)
from .cast import padded_f32
from .fastmath import fmax, fmin
from .geometry import elementwise_max, elementwise_min
from .nodes import Node
from .ops import Difference, Union
from .primitives import Primitive
from .program import SDFProgram
from .walk import Walker, evaluate

#: Items per hierarchy leaf: a box test costs about as much as a simple primitive.
LEAF_SIZE = 8


# ---------------------------------------------------------------------------------------------
# Anchors: interior points, for an upper bound of a union
# ---------------------------------------------------------------------------------------------

def interior_point(node: Node):
    """``(a, fa)``: a point inside a primitive and an upper bound of its SDF there, or None.

    With them, ``f(p) <= fa + |p - a|`` (1-Lipschitz) bounds a union from above everywhere.
    """
    if not isinstance(node, Primitive) or type(node).interior_point is Primitive.interior_point:
        return None  # (the type gives none)
    return node.memo("interior_point", node.interior_point)


#: Anchors (interior points) per union for the upper bound of the exact mode.
MAX_ANCHORS = 16


# ---------------------------------------------------------------------------------------------
# Hierarchy over the items of a (flattened) hard union
# ---------------------------------------------------------------------------------------------

def union_items(node: Union) -> list[Node]:
    """Children of nested hard unions, flattened (min is associative)."""
    out = []
    for c in node.children:
        if isinstance(c, Union) and not c.smooth:
            out.extend(union_items(c))
        else:
            out.append(c)
    return out


class _BVHNode:
    __slots__ = ("items", "kids", "lo", "hi", "alpha", "beta", "vars", "values")

    def __init__(self, items, kids):
        self.items, self.kids = items, kids  # item indices (leaf) or two _BVHNode
        self.vars = None
        self.values = None  # what ``vars`` hold (refits that leave a box as it was keep them)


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
    b.lo = elementwise_min(x[0] for x in parts)
    b.hi = elementwise_max(x[1] for x in parts)
    b.alpha = min(q[2] for q in parts)
    b.beta = max(q[3] for q in parts)


def _box_vars(b: _BVHNode):
    lo, hi = padded_f32(b.lo, b.hi)
    a, c = Array3f(*lo.tolist()), Array3f(*hi.tolist())
    alpha = dr.opaque(Float, b.alpha) if b.alpha != 1.0 else None
    beta = dr.opaque(Float, b.beta) if b.beta != 0.0 else None
    dr.make_opaque(a, c)
    return a, c, alpha, beta


class _UnionPlan:
    """A hard union: its items, their hierarchy, and the items that cannot be boxed."""

    def __init__(self, node: Union, leaf_size: int, memo: dict):
        self.node = node
        self.items = union_items(node)
        self.leaf_size = leaf_size
        self.anchors = []
        self.item_buf = None
        boxes = [bound_box(c, memo) for c in self.items]
        self.loose = [i for i, b in enumerate(boxes) if b is None]
        boxed = [i for i, b in enumerate(boxes) if b is not None]
        self.root = _build(boxed, boxes, leaf_size) if boxed else None
        self.refresh(boxes)

    def refresh(self, boxes=None, memo=None):
        if self.root is None:
            return
        memo = {} if memo is None else memo
        boxes = boxes or [bound_box(c, memo) for c in self.items]
        if any(boxes[i] is None for i in self._boxed(self.root)):
            raise ValueError(f"{self.node.label()}: a parameter change made a pruned subtree unbounded; "
                             f"rebuild the PrunedSDF")
        _refit(self.root, boxes)
        self._make_vars(self.root)
        self._make_anchors()
        self.item_buf = Float(cast.item_boxes(boxes))  # one upload per refresh (sdfcsg.program.cast)

    def _make_anchors(self):
        """One interior point per subtree of the hierarchy's widest level of at most MAX_ANCHORS."""
        level = [self.root]
        while True:
            nxt = [k for b in level for k in (b.kids or (b,))]
            if len(nxt) > MAX_ANCHORS or nxt == level:
                break
            level = nxt
        old = getattr(self, "_anchor_vars", {})
        self.anchors, self._anchor_vars = [], {}
        for b in level:
            cands = [interior_point(self.items[i]) for i in self._boxed(b)]
            cands = [a for a in cands if a is not None]
            if cands:
                a, fa = min(cands, key=lambda x: x[1])
                key = (tuple(float(x) for x in a), float(fa))
                v = old.get(key)
                if v is None:
                    # Slack for float32 rounding of f and of the distance.
                    pa = Array3f(*key[0])
                    dr.make_opaque(pa)
                    v = (pa, dr.opaque(Float, key[1] + 1e-5))
                self._anchor_vars[key] = v
                self.anchors.append(v)

    def _boxed(self, b):
        return b.items if not b.kids else [i for k in b.kids for i in self._boxed(k)]

    def _make_vars(self, b):
        # An edit moves the boxes on one path to the root: the others keep their variables (new
        # opaque variables cost a memset each, and a frozen frame's inputs stay the same).
        values = (b.lo.tobytes(), b.hi.tobytes(), b.alpha, b.beta)
        if values != b.values:
            b.vars, b.values = _box_vars(b), values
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
    q = fmax(fmax(lo - p, p - hi), 0.0)
    return dr.sqrt(dr.squared_norm(q))


class PrunedSDF(SDFProgram, Walker):
    """``Array3f -> Float`` evaluator of ``body`` that skips far subtrees (see the module doc).

    ``cutoff``: the bound D (a number, or a callable ``p -> Float`` evaluated per call); None is
    exact. ``leaf_size``: union items per hierarchy leaf. ``min_items``: unions with fewer items
    are evaluated without a hierarchy. ``stats``: count box tests per call site (for benchmarks).
    """

    def __init__(self, body: Node, cutoff=None, leaf_size: int | None = None, min_items: int = 4):
        if not isinstance(body, Node):
            raise TypeError(f"body: expected an sdfcsg node, got {type(body).__name__}")
        leaf_size = LEAF_SIZE if leaf_size is None else leaf_size
        if isinstance(leaf_size, bool) or not isinstance(leaf_size, int) or leaf_size < 1:
            raise ValueError(f"leaf_size: expected a positive integer, got {leaf_size!r}")
        if cutoff is not None and not callable(cutoff):
            cutoff = float(cutoff)
            if not (cutoff >= 0 and math.isfinite(cutoff)):
                raise ValueError(f"cutoff: expected a finite number >= 0, got {cutoff!r}")
        self.body = body
        self.cutoff = cutoff
        self.min_items = min_items
        self.leaf_size = leaf_size
        self.plans: dict[int, _UnionPlan] = {}
        self._atom_counts: dict = {}  # id(node) -> atom count (sdfcsg.program.atoms), for atom indices
        self._plan(body, leaf_size, {})

    def _plan(self, node, leaf_size, memo):
        if isinstance(node, Union) and not node.smooth and id(node) not in self.plans:
            plan = _UnionPlan(node, leaf_size, memo)
            if len(plan.items) >= self.min_items and plan.root is not None:
                self.plans[id(node)] = plan
            for c in plan.items:
                self._plan(c, leaf_size, memo)
            return
        for c in node.children:
            self._plan(c, leaf_size, memo)

    def refresh(self):
        """Refit all boxes to the current parameter values (call after ``set_params``)."""
        memo: dict = {}
        for plan in self.plans.values():
            plan.refresh(memo=memo)

    def layout(self) -> tuple:
        """What the kernels of this evaluator inline besides the values of its boxes: the cutoff
        (a literal), each pruned union's unboxed items and hierarchy (with which box bounds are
        variables), its anchors and item boxes. Equal layouts of one body: the same kernels."""
        def bvh(b):
            return (tuple(b.items), tuple(bvh(k) for k in b.kids), tuple(v is None for v in b.vars))

        return (self.cutoff, tuple((tuple(p.loose), None if p.root is None else bvh(p.root), len(p.anchors),
                                    p.item_buf is not None) for p in self.plans.values()))

    def hierarchy_fits(self) -> bool:
        """Whether a PrunedSDF built now, from the current values, would prune the same unions
        and group their boxed items as this one does: the hierarchies are built from the boxes
        of the values at construction, and :meth:`refresh` only refits them."""
        def shape(b):
            return (tuple(b.items), tuple(shape(k) for k in b.kids))

        now: dict = {}
        _plan_shapes(self.body, self.leaf_size, self.min_items, {}, now)
        return now == {k: (tuple(p.loose), shape(p.root)) for k, p in self.plans.items()}

    def box_count(self) -> int:
        return sum(1 for plan in self.plans.values() for _ in plan.nodes())

    @property
    def prunes(self) -> bool:
        """Whether some union has a hierarchy below its root box: only then does the work per
        SIMD packet depend on how near its lanes are to each other (``trace.sphere_trace``
        regroups rays into tiles for it)."""
        return self.box_count() > len(self.plans)

    def box_variables(self) -> list:
        """The opaque box variables (inputs of the kernels; e.g. for ``dr.freeze``)."""
        out = []
        for plan in self.plans.values():
            for b in plan.nodes():
                out.extend(v for v in b.vars if v is not None)
            for a, fa in plan.anchors:
                out += [a, fa]
            if plan.item_buf is not None:
                out.append(plan.item_buf)
        return out

    def cast(self, o, d, t_min, t_max, active, **kw):
        """``(t, hit, steps)`` of the first hits by :func:`sdfcsg.program.cast.cast` (item by item), or None
        where :func:`sdfcsg.program.cast.applicable` says no (the root is not a pruned hard union of boxed
        items, or has more than ``cast.MAX_ITEMS`` of them)."""
        return cast.cast(self, o, d, t_min, t_max, active, **kw) if cast.applicable(self) else None

    def __call__(self, p, cutoff=None):
        """``g(p)``; ``cutoff`` overrides the instance's bound (a Float per lane is fine)."""
        return self.visit(self.body, p, self.cutoff_at(p, cutoff), False, None)[0]

    def sdf_albedo(self, p, cutoff=None):
        """``(g(p), albedo)`` like ``body.sdf_albedo``; the albedo is exact wherever ``f < cutoff``
        (ties between union items may pick another, equally near, item than the plain tree)."""
        return self.visit(self.body, p, self.cutoff_at(p, cutoff), True, None)[:2]

    def sdf_index(self, p, cutoff=None, albedo=False):
        """``(g(p), atom index, albedo or None)``: the index (``sdfcsg.program.atoms.atoms`` order) of the
        atom whose value ``g`` is, or ``sdfcsg.program.atoms.NO_ATOM`` where ``g`` is a skipped box's bound
        (only where ``f >= cutoff``)."""
        g, c, i = self.visit(self.body, p, self.cutoff_at(p, cutoff), albedo, 0)
        return g, i, c

    def _atom_bases(self, kids, base):
        out = []
        for k in kids:
            out.append(base)
            base += atom_count(k, self._atom_counts)
        return out

    def cutoff_at(self, p, cutoff=None):
        """The cutoff at the points ``p``: ``cutoff``, else the instance's (a Float, or None: exact)."""
        D = cutoff if cutoff is not None else self.cutoff
        if callable(D):
            return D(p)
        return None if D is None else Float(D)

    # The walk (sdfcsg.program.walk.Walker): visit(node, p, D, alb, base) returns
    # (g, albedo or None, atom index or None) with: g = f where f < D, D <= g <= f elsewhere
    # (D None: g = f everywhere). ``base``: the index of the node's first atom
    # (sdfcsg.program.atoms), or None for no index.
    def boolean(self, node, p, D, alb, base):
        if isinstance(node, Union) and id(node) in self.plans:
            return self._union(self.plans[id(node)], p, D, alb, base)
        hard = not node.smooth
        k = node.blend_radius(p)
        kids = union_items(node) if isinstance(node, Union) and hard else node.children
        # A smooth boolean is one atom: its children carry no index.
        bases = self._atom_bases(kids, base) if hard and base is not None else [None] * len(kids)
        d, c, i = self.visit(kids[0], p, D if hard else None, alb, bases[0])

        def rest(d, c, i):
            for child, b in zip(kids[1:], bases[1:]):
                # Subtracted shapes need f on both sides of zero: evaluate them exactly.
                Dc = D if hard and not isinstance(node, Difference) else None
                d2, c2, i2 = self.visit(child, p, Dc, alb, b)
                if i is not None:
                    i = dr.select(takes_second(node, d, d2), i2, i)
                d, c = node.combine(d, d2, c, c2, k)
            return d, c, i

        if hard and D is not None and not isinstance(node, Union):
            # A hard intersection or difference is >= its first child: where that is already
            # >= D, it is a valid result (D <= g <= f), and the other children are skipped.
            return dr.if_stmt((d, c, i), d < D, rest, lambda d, c, i: (d, c, i), arg_labels=("d", "c", "i"),
                              label="sdfcsg.prune_rest")
        d, c, i = rest(d, c, i)
        if not hard and base is not None:
            i = dr.full(UInt32, base, dr.width(d))
        return d, c, i

    def map(self, node, p, D, alb, base):
        Dc = None if D is None else node.child_cutoff(D, p)
        d, c, i = self.visit(node.child, node.child_point(p), Dc, alb, base)
        return node.parent_distance(d, p), c, i

    def leaf(self, node, p, D, alb, base):
        d, c = evaluate(node, p, alb)
        return d, c, None if base is None else dr.full(UInt32, base, dr.width(d))

    def _union(self, plan: _UnionPlan, p, D, alb, base=None):
        items = plan.items
        bases = self._atom_bases(items, base) if base is not None else [None] * len(items)
        v = dr.full(Float, dr.inf, dr.width(p))
        c = Array3f(0.0) if alb else None
        ix = dr.full(UInt32, base, dr.width(p)) if base is not None else None
        for i in plan.loose:
            v, c, ix = _pick_min(v, c, ix, *self.visit(items[i], p, D, alb, bases[i]))
        # Lower bounds of skipped subtrees: plain boxes (alpha 1, beta 0) as squared distances,
        # so their tests need no square root (the bottleneck); the others as distances.
        if D is None and plan.anchors:
            # Exact mode: any upper bound U of f is a cutoff that keeps g == f everywhere (g = f
            # where f < U, and f <= U). Interior points give one: f <= fa + |p - a|.
            for a, fa in plan.anchors:
                u = dr.fma(dr.sqrt(dr.squared_norm(p - a)), 1.0 + 1e-6, fa)
                D = u if D is None else fmin(D, u)
        m_lb = dr.full(Float, dr.inf, dr.width(p)) if D is not None else None
        m2 = dr.full(Float, dr.inf, dr.width(p)) if D is not None else None

        def visit(b, v, m_lb, m2, c, ix):
            lo, hi, alpha, beta = b.vars
            q = fmax(fmax(lo - p, p - hi), 0.0)
            dist2 = dr.squared_norm(q)
            cut = v if D is None else fmin(v, D)
            if alpha is None and beta is None:
                # lb = dist (or -inf inside) <= cut  <=>  inside, or cut >= 0 and dist^2 <= cut^2
                go = (dist2 == 0.0) | ((cut >= 0.0) & (dist2 <= cut * cut))
                if m2 is not None:
                    m2 = dr.select(go, m2, fmin(m2, dist2))
            else:
                dist = dr.sqrt(dist2)
                lb = dist if alpha is None else dist * alpha
                if beta is not None:
                    lb = lb - beta
                lb = dr.select(dist > 0.0, lb, -dr.inf)
                go = lb <= cut
                if m_lb is not None:
                    m_lb = dr.select(go, m_lb, fmin(m_lb, lb))

            def true_fn(v, m_lb, m2, c, ix):
                if b.kids:
                    for k in b.kids:
                        v, m_lb, m2, c, ix = visit(k, v, m_lb, m2, c, ix)
                    return v, m_lb, m2, c, ix
                for i in b.items:
                    g, ci, gi = self.visit(items[i], p, v if D is None else fmin(v, D), alb, bases[i])
                    v, c, ix = _pick_min(v, c, ix, g, ci, gi)
                return v, m_lb, m2, c, ix

            def false_fn(v, m_lb, m2, c, ix):
                return v, m_lb, m2, c, ix

            return dr.if_stmt((v, m_lb, m2, c, ix), go, true_fn, false_fn,
                              arg_labels=("v", "m_lb", "m2", "c", "ix"), label="sdfcsg.prune")

        v, m_lb, m2, c, ix = visit(plan.root, v, m_lb, m2, c, ix)
        if m_lb is None:
            return v, c, ix
        bound = fmin(m_lb, dr.sqrt(m2))
        if ix is not None:  # a skipped box's bound is no atom's value (and does not move with them)
            ix = dr.select(bound < v, NO_ATOM, ix)
        return fmin(v, bound), c, ix


def _plan_shapes(node, leaf_size, min_items, memo, out) -> None:
    """``out[id(union)] = (unboxed items, hierarchy shape)`` of the unions PrunedSDF._plan would
    prune at the current values, without making its variables."""
    def shape(b):
        return (tuple(b.items), tuple(shape(k) for k in b.kids))

    if isinstance(node, Union) and not node.smooth and id(node) not in out:
        items = union_items(node)
        boxes = [bound_box(c, memo) for c in items]
        boxed = [i for i, b in enumerate(boxes) if b is not None]
        if len(items) >= min_items and boxed:
            out[id(node)] = (tuple(i for i, b in enumerate(boxes) if b is None), shape(_build(boxed, boxes, leaf_size)))
        for c in items:
            _plan_shapes(c, leaf_size, min_items, memo, out)
        return
    for c in node.children:
        _plan_shapes(c, leaf_size, min_items, memo, out)


def _pick_min(v, c, ix, g, cg, ig):
    take = g < v
    ix = None if ix is None else dr.select(take, ig, ix)
    if c is None:
        return fmin(v, g), None, ix
    return fmin(v, g), dr.select(take, Array3f(cg), c), ix


def pruned(body: Node, cutoff=None, **kw) -> PrunedSDF:
    """Shorthand for :class:`PrunedSDF`."""
    return PrunedSDF(body, cutoff=cutoff, **kw)

# ---------------------------------------------------------------------------------------------
# Tracing helpers
# ---------------------------------------------------------------------------------------------

#: Cutoff of the tracing evaluator as a fraction of the body's bounds diagonal.
CUTOFF_FRACTION = 0.025


def tracing_cutoff(body: Node, bounds=None) -> float:
    """The default cutoff D for sphere tracing ``body``: small against the body, large against
    the hit tolerance (the hit test and normals need ``f`` exactly only where it is tiny).
    ``bounds``: ``body.bounds()`` when the caller has it already."""
    lo, hi = body.bounds() if bounds is None else bounds
    diag = float(np.linalg.norm(np.clip(hi, -BIG, BIG) - np.clip(lo, -BIG, BIG))) if np.all(lo <= hi) else 1.0
    return max(CUTOFF_FRACTION * min(diag, 1e3), 1e-3)


def tracing_sdf(body: Node, refresh: bool = True, bounds=None, values_key=None) -> PrunedSDF:
    """The :class:`PrunedSDF` of ``body`` with :func:`tracing_cutoff`, kept with the node (one
    per body node), boxes refitted to the current parameters (``refresh``). ``values_key``:
    ``body.values_key()`` where the caller has it."""
    pr = body.__dict__.get("_tracing_sdf")
    if pr is None or pr.body is not body:  # (a shallow copy of a node shares its __dict__ entries)
        pr = body.__dict__["_tracing_sdf"] = PrunedSDF(body, cutoff=tracing_cutoff(body, bounds))
        return pr
    if refresh:
        # Refitted only when a parameter changed: the boxes are kernel inputs shared by every
        # frame (and integrator) that traces this body, and unchanged values keep their variables.
        # The cutoff stays: it is a kernel literal, and any value > 0 is correct.
        body.subtree_memo("tracing_refresh", pr.refresh, None if values_key is None else body.param_values(),
                          values_key)
    return pr
