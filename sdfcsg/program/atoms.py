"""Derivatives of a CSG body's distance from the one part of the tree that decides it.

A hard boolean's value is one child's value (negated for a subtracted child), and transforms,
round and shell map one child's value. So at every point ``f(p) = P_i(p)``, where the *atom*
``i`` is the part the hard booleans select there (a primitive, a smooth boolean with all it
holds, or any other node that is not a hard boolean or a one-child map), and ``P_i`` is the chain
of one-child maps from the root down to it: its transforms, rounds, shells and negations.

Differentiating the whole tree costs a pass over all of it per evaluation, backward included,
although only the selected atom's derivative survives the min/max selections. An
:class:`AttachedSDF` instead takes the value and the atom's index from one detached evaluation
(the pruned one, :meth:`sdfcsg.program.accel.PrunedSDF.sdf_index`, or :func:`indexed_eval`), and the
derivatives from ``P_i`` alone, dispatched by a tree of symbolic ifs on the index: a SIMD packet
runs the atoms its lanes select, forward and backward. The value is the detached evaluation's,
bit for bit; the derivative is the plain tree's wherever that evaluation is exact (below its
cutoff), almost everywhere (at ties between parts the tree's derivative is one-sided anyway).
"""

from __future__ import annotations

import drjit as dr

from ..backend import Array3f, Bool, Float, UInt32
from .nodes import Node
from .ops import Difference, Intersection, Union
from .walk import AtomWalker, evaluate, is_map, is_selector  # noqa: F401  (is_map, is_selector re-exported)

#: Path marker: the subtracted child of a hard difference (its value enters negated).
NEGATE = "negate"
#: Atom index of values that are no atom's (a pruned evaluator's box bounds): no derivative.
NO_ATOM = 0xFFFFFFFF


class _Count(AtomWalker):
    def __init__(self, memo: dict):
        self.memo = memo

    def visit(self, node):
        key = id(node)
        n = self.memo.get(key)
        if n is None:
            n = self.memo[key] = super().visit(node)
        return n

    def selector(self, node):
        return sum(self.visit(c) for c in node.children)

    def map(self, node):
        return self.visit(node.child)

    def atom(self, node):
        return 1


def atom_count(node: Node, memo: dict | None = None) -> int:
    """Number of atoms of ``node`` (1 unless it is a selector or a map); ``memo``: id -> count,
    shared by calls on parts of one tree."""
    return _Count({} if memo is None else memo).visit(node)


class _Atoms(AtomWalker):
    def __init__(self):
        self.out: list[tuple[Node, tuple]] = []

    def selector(self, node, path):
        for j, c in enumerate(node.children):
            self.visit(c, path + ((NEGATE,) if isinstance(node, Difference) and j > 0 else ()))

    def map(self, node, path):
        self.visit(node.child, path + (node,))

    def atom(self, node, path):
        self.out.append((node, path))


def atoms(body: Node) -> list[tuple[Node, tuple]]:
    """``[(atom, path)]`` in depth-first order (the order of the atom indices); ``path``: the maps
    and :data:`NEGATE` markers from the root down to the atom."""
    w = _Atoms()
    w.visit(body, ())
    return w.out


def path_eval(atom: Node, path: tuple, p, albedo: bool = False):
    """``(P(p), albedo or None)``: the atom seen through its path (see the module doc)."""
    points = []
    q = p
    for m in path:
        points.append(q)
        if m is not NEGATE:
            q = m.child_point(q)
    d, c = evaluate(atom, q, albedo)
    for m, pm in zip(reversed(path), reversed(points)):
        d = -d if m is NEGATE else m.parent_distance(d, pm)
    return d, c


def takes_second(node: Node, a, b):
    """Mask of lanes where the selector ``node`` combining ``a`` (so far) with the next child's
    ``b`` returns ``b`` (as ``fastmath.fmin``/``fmax`` do; ties keep ``a``)."""
    if isinstance(node, Union):
        return b < a
    if isinstance(node, Intersection):
        return b > a
    return -b > a


class _Indexed(AtomWalker):
    """:func:`indexed_eval`'s walk; arguments ``(p, base)``, results ``(f, index, albedo)``."""

    def __init__(self, albedo: bool, memo: dict):
        self.albedo, self.memo = albedo, memo

    def selector(self, node, p, base):
        kids = node.children
        d, i, c = self.visit(kids[0], p, base)
        b = base + atom_count(kids[0], self.memo)
        for child in kids[1:]:
            d2, i2, c2 = self.visit(child, p, b)
            b += atom_count(child, self.memo)
            i = dr.select(takes_second(node, d, d2), i2, i)
            d, c = node.combine(d, d2, c, c2, None)
        return d, i, c

    def map(self, node, p, base):
        d, i, c = self.visit(node.child, node.child_point(p), base)
        return node.parent_distance(d, p), i, c

    def atom(self, node, p, base):
        d, c = evaluate(node, p, self.albedo)
        return d, dr.full(UInt32, base, dr.width(d)), c


def indexed_eval(node: Node, p, albedo: bool = False, base: int = 0, memo: dict | None = None):
    """``(f(p), atom index, albedo or None)`` of the plain tree (``node.distance``'s value and
    ``sdf_albedo``'s albedo, the same selections)."""
    return _Indexed(albedo, {} if memo is None else memo).visit(node, p, base)


def _grad_enabled(nodes) -> bool:
    return any(dr.grad_enabled(v) for n in nodes for v in n._params.values())


class AttachedSDF:
    """Differentiable evaluation of ``body``: the value of a detached evaluation, the derivative
    of the atom it selects (see the module doc).

    ``indexed(p, cutoff, albedo)`` returns ``(g, atom index, albedo or None)`` from a detached
    evaluation: :meth:`sdfcsg.program.accel.PrunedSDF.sdf_index` (exact below its cutoff, and the
    derivative with it) or, by default, :func:`indexed_eval` (exact everywhere). Where the index
    is :data:`NO_ATOM` (``g`` is a pruned box's bound, no atom's value), ``g`` has no derivative.
    Callable like an SDF (``f(p, cutoff=None)``); :meth:`sdf_albedo` as ``body.sdf_albedo``.
    Without gradients on ``p`` or any parameter (``dr.suspend_grad`` included) it is just the
    detached evaluation.
    """

    def __init__(self, body: Node, indexed=None):
        self.body = body
        self.atoms = atoms(body)
        self._nodes = [[m for m in path if m is not NEGATE] + list(atom.walk()) for atom, path in self.atoms]
        self._indexed = indexed or (lambda p, cutoff, albedo: indexed_eval(body, p, albedo))

    def __call__(self, p, cutoff=None):
        return self.evaluate(p, cutoff, False)[0]

    def sdf_albedo(self, p, cutoff=None):
        return self.evaluate(p, cutoff, True)

    def wanted(self, p) -> list[int]:
        """Atoms whose derivative can be nonzero: all when ``p`` carries gradients, else those
        with a parameter (on the path included) that does."""
        if dr.grad_enabled(p):
            return list(range(len(self.atoms)))
        return self.param_atoms()

    def param_atoms(self) -> list[int]:
        """Atoms with a parameter (on the path included) that carries gradients."""
        return [i for i, nodes in enumerate(self._nodes) if _grad_enabled(nodes)]

    def evaluate(self, p, cutoff=None, albedo=False, lanes=False):
        """``(value, albedo or None)``, differentiable (see the class doc); ``lanes``: and the mask
        of the lanes whose value carries a derivative (its atom has one), third."""
        with dr.suspend_grad():
            g, idx, c = self._indexed(Array3f(dr.detach(p)), cutoff, albedo)
        want = self.wanted(p)
        if not want:
            return (g, c, Bool(False)) if lanes else (g, c)
        if len(want) == len(self.atoms):
            dense, active = idx, idx != NO_ATOM
        else:  # few atoms carry gradients: only they run, renumbered
            dense, active = UInt32(0), Bool(False)
            for j, i in enumerate(want):
                m = idx == i
                dense = dr.select(m, j, dense)
                active |= m
        targets = [self._target(i, albedo) for i in want]
        out = _dispatch(dense, targets, p, active, albedo)
        d_att, c_att = out if albedo else (out, None)
        g = g + dr.select(active, d_att - dr.detach(d_att), 0.0)
        if albedo:
            c = c + dr.select(active, c_att - dr.detach(c_att), 0.0)
        return (g, c, active) if lanes else (g, c)

    def _target(self, i, albedo):
        atom, path = self.atoms[i]

        def target(p):  # (one type in every branch of the dispatch)
            d, c = path_eval(atom, path, p, albedo)
            return (Float(d), Array3f(c)) if albedo else Float(d)
        return target


def _dispatch(dense, targets, p, active, albedo):
    """``targets[dense](p)`` per lane (0 where not ``active``), by a balanced tree of symbolic ifs
    on ``dense``: a SIMD packet takes the branches its lanes need, and the backward pass runs
    only those atoms too. Not ``dr.switch``: it was slower in frozen steps, a one-target switch
    beside another holding the same function emits it twice (LLVM rejects the kernel), and it
    replayed wrong, varying gradients from ``dr.freeze`` recordings."""
    def node(lo, hi, p):
        if hi - lo == 1:
            return targets[lo](p)
        mid = (lo + hi) // 2
        return dr.if_stmt((p,), dense < mid, lambda p: node(lo, mid, p), lambda p: node(mid, hi, p),
                          arg_labels=("p",), label="sdfcsg.atom")

    def none(p):
        z = dr.zeros(Float, dr.width(p))
        return (z, Array3f(z)) if albedo else z
    return dr.if_stmt((p,), Bool(active), lambda p: node(0, len(targets), p), none, arg_labels=("p",),
                      label="sdfcsg.atoms")


def attached(body: Node, pruned=None) -> AttachedSDF:
    """The :class:`AttachedSDF` of ``body`` over its ``pruned`` evaluator
    (:class:`sdfcsg.program.accel.PrunedSDF`; kept with it) or, without one, over the plain tree."""
    if pruned is None:
        return AttachedSDF(body)
    att = getattr(pruned, "_attached", None)
    if att is None or att.body is not body:
        att = pruned._attached = AttachedSDF(body, lambda p, cutoff, albedo: pruned.sdf_index(p, cutoff, albedo))
    return att
