"""Lower-bound boxes of CSG subtrees, from the current parameter values (numpy).

Every node gets a box ``B`` and ``(alpha, beta)`` such that for every point outside ``B``,
``f(p) >= alpha * dist(p, B) - beta``. Exact primitives have ``(1, 0)``; the ellipsoid bound
``(rmin/rmax, 0)`` over the cube of ``rmax``; round/shell add their offset to ``beta``; smooth
unions add ``(n-1) k/4``; intersections and differences take the box of one (the first) child,
which is conservative. The plane and unknown node types get no box. The pruned evaluator
(:mod:`sdfcsg.program.accel`) skips the subtrees whose box is farther than its distance bound.
"""

from __future__ import annotations

from .geometry import BIG, finite_box  # noqa: F401  (BIG: re-exported)
from .nodes import Node
from .ops import Difference
from .walk import LEAF, AtomWalker


def bound_box(node: Node, memo: dict | None = None):
    """``(lo, hi, alpha, beta)`` with ``f(p) >= alpha dist(p, [lo, hi]) - beta`` outside the box,
    or None when the node gives no such bound (each node type's :meth:`~Node.lower_bound`).
    ``memo``: id -> result, shared across calls that see the same parameter values."""
    return _bound_box(node, {} if memo is None else memo)


def _bound_box(node: Node, memo: dict):
    key = id(node)
    if key not in memo:
        if node.role == LEAF:
            memo[key] = node.memo("bound_box", lambda: node.lower_bound(()))
        else:
            memo[key] = node.lower_bound([_bound_box(c, memo) for c in node.children])
    return memo[key]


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
            b = m.map_bound(b)
        self.out.append(b)


