"""Lower-bound boxes of CSG subtrees, from the current parameter values (numpy).

Every node gets a box ``B`` and ``(alpha, beta)`` such that for every point outside ``B``,
``f(p) >= alpha * dist(p, B) - beta``. Exact primitives have ``(1, 0)``; the ellipsoid bound
``(rmin/rmax, 0)`` over the cube of ``rmax``; round/shell add their offset to ``beta``; smooth
unions add ``(n-1) k/4``; intersections and differences take the box of one (the first) child,
which is conservative. The plane and unknown node types get no box. The pruned evaluator
(:mod:`sdfcsg.program.accel`) skips the subtrees whose box is farther than its distance bound.
"""

from __future__ import annotations

import numpy as np

from .geometry import elementwise_max, elementwise_min, transform_bounds
from .nodes import Node
from .ops import Difference, Intersection, Round, Shell, Union
from .primitives import Ellipsoid, Plane, Primitive
from .transforms import Mirror, Rotate, Scale, Translate
from .walk import AtomWalker

#: Coordinates beyond this are treated as unbounded.
BIG = 1e30


def _finite(lo, hi) -> bool:
    return bool(np.all(np.abs(lo) < BIG) and np.all(np.abs(hi) < BIG) and np.all(lo <= hi))


def bound_box(node: Node, memo: dict | None = None):
    """``(lo, hi, alpha, beta)`` with ``f(p) >= alpha dist(p, [lo, hi]) - beta`` outside the box,
    or None when the node gives no such bound (unbounded, unknown type). ``memo``: id -> result,
    shared across calls that see the same parameter values."""
    if memo is None:
        return _bound_box(node, {})
    return _bound_box(node, memo)


def _bound_box(node: Node, memo: dict):
    key = id(node)
    if key not in memo:
        memo[key] = _bound_box_uncached(node, memo)
    return memo[key]


def _bound_box_uncached(node: Node, memo: dict):
    bound_box = _bound_box  # noqa: F811  (children go through the memo)
    if isinstance(node, Primitive):
        return node.memo("bound_box", lambda: _primitive_box(node))
    if isinstance(node, Union):
        boxes = [bound_box(c, memo) for c in node.children]
        if any(b is None for b in boxes):
            return None
        grow = (len(node.children) - 1) * node.k() / 4.0
        return (elementwise_min(x[0] for x in boxes), elementwise_max(x[1] for x in boxes),
                min(b[2] for b in boxes), max(b[3] for b in boxes) + grow)
    if isinstance(node, (Intersection, Difference)):
        # max(a, ...) >= a, and the smooth versions are >= the hard ones.
        return bound_box(node.children[0], memo)
    if isinstance(node, (Round, Shell, Translate, Rotate, Mirror, Scale)):
        return _map_box(node, bound_box(node.child, memo))
    return None


def _map_box(node: Node, b):
    """The bound of a one-child map ``node`` (round, shell, transform) whose child has bound ``b``
    (None: none, also for maps of other types)."""
    if b is None:
        return None
    lo, hi, a, beta = b
    if isinstance(node, (Round, Shell)):
        return lo, hi, a, beta + node.growth()
    if isinstance(node, Translate):
        t = node.value("offset")
        return lo + t, hi + t, a, beta
    if isinstance(node, Scale):
        s = node.value("factor")
        return lo * s, hi * s, a, beta * s
    if isinstance(node, (Rotate, Mirror)):
        lo2, hi2 = transform_bounds(lo, hi, node.matrix())
        return lo2, hi2, a, beta
    return None


def atom_bounds(body: Node, memo: dict | None = None) -> list:
    """Per atom of ``body`` (in :func:`sdfcsg.program.atoms.atoms` order) ``(lo, hi, alpha, beta)`` or
    None: at every point where the atom is the one the hard booleans select and its value ``v``
    (through its path) is below ``r``, ``alpha dist(p, [lo, hi]) - beta < r``. The atom's own
    bound, moved by the maps above it (as :func:`bound_box`), except past a subtraction: the
    subtracted value ``-P_b`` is selected only where it is at least the kept child's, so there the
    difference's bound (its first child's) holds instead."""
    w = _AtomBounds({} if memo is None else memo)
    w.visit(body, ())
    return w.out


class _AtomBounds(AtomWalker):
    """:func:`atom_bounds`' walk; ``chain``: the maps above, and ``(difference,)`` for each
    subtraction passed."""

    def __init__(self, memo: dict):
        self.memo, self.out = memo, []

    def selector(self, node, chain):
        for j, c in enumerate(node.children):
            negated = isinstance(node, Difference) and j > 0
            self.visit(c, chain + ((node,),) if negated else chain)

    def map(self, node, chain):
        self.visit(node.child, chain + (node,))

    def atom(self, node, chain):
        # Start at the subtraction nearest the root, if any: what lies below it is replaced by
        # its bound (and is not read: the atom's own parameters may be changing every step).
        start = min((j for j, m in enumerate(chain) if isinstance(m, tuple)), default=None)
        if start is None:
            b, above = _bound_box(node, self.memo), chain
        else:
            b, above = _bound_box(chain[start][0], self.memo), chain[:start]
        for m in reversed(above):
            b = _map_box(m, b)
        self.out.append(b)


def _primitive_box(node: Primitive):
    if isinstance(node, Plane):
        return None
    if isinstance(node, Ellipsoid):
        r = node.value("radii")
        c = node.value("center")
        return c - r.max(), c + r.max(), float(r.min() / r.max()), 0.0
    if type(node).leaf_distance_albedo is not Primitive.leaf_distance_albedo or not node.exact:
        return None
    lo, hi = node.bounds()
    return (lo, hi, 1.0, 0.0) if _finite(lo, hi) else None

