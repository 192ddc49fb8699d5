"""The one way evaluators walk a CSG tree: by the role of each node, through its public protocol.

Every node has a ``role`` (a class attribute) and implements the methods of that role:

* :data:`LEAF` (primitives): ``leaf_distance(p)`` -> distance, ``leaf_distance_albedo(p)`` ->
  ``(distance, albedo)``, at Dr.Jit points ``p`` (``Array3f`` or ``Array3f64``), in their
  precision.
* :data:`BOOLEAN` (union, intersection, difference): ``children``, ``smooth``,
  ``blend_radius(p)`` (the parameter ``k`` in ``p``'s precision, None for a hard boolean) and
  ``combine(a, b, ca, cb, k)`` -> ``(distance, albedo or None)``: the result so far ``a`` (albedo
  ``ca``) combined with the next child's ``b`` (``cb``), ``k`` from ``blend_radius``; the children
  are folded left to right.
* :data:`MAP` (transforms, round, shell): ``child``, ``child_point(p)`` (where the child is
  evaluated), ``parent_distance(d, p)`` (the node's distance from the child's ``d``; ``p`` is the
  node's own point) and ``child_cutoff(D, p)``: a cutoff for the child under which a pruned
  evaluation of the child (exact below the cutoff, a lower bound at least the cutoff elsewhere)
  gives such an evaluation of this node under ``D``, or None where the child must be exact.

Parameters are read with ``node.param(key, p)``: the Dr.Jit variable cast to ``p``'s precision.

:func:`evaluate` is the plain evaluation (``Node.distance``); :class:`Walker` is the recursion
that the other evaluators (the pruned one, the atoms' walks through :class:`AtomWalker`)
specialize: one hook per role, children visited through :meth:`Walker.visit`.
"""

from __future__ import annotations

#: Node roles (see the module doc).
LEAF = "leaf"
BOOLEAN = "boolean"
MAP = "map"


def is_selector(node) -> bool:
    """Whether ``node`` picks one child's value (a hard boolean)."""
    return node.role is BOOLEAN and not node.smooth


def is_map(node) -> bool:
    """Whether ``node`` maps its one child's value (a transform, round or shell)."""
    return node.role is MAP


class Walker:
    """A recursion over a tree by role: :meth:`visit` calls :meth:`leaf`, :meth:`boolean` or
    :meth:`map` with the node and the walk's arguments; the hooks recurse with :meth:`visit`.
    The defaults evaluate as :func:`evaluate` does (arguments ``p, albedo``)."""

    def visit(self, node, *args):
        role = node.role
        if role is BOOLEAN:
            return self.boolean(node, *args)
        if role is MAP:
            return self.map(node, *args)
        return self.leaf(node, *args)

    def leaf(self, node, p, albedo=False):
        return node.leaf_distance_albedo(p) if albedo else (node.leaf_distance(p), None)

    def boolean(self, node, p, albedo=False):
        k = node.blend_radius(p)
        kids = node.children
        d, c = self.visit(kids[0], p, albedo)
        for child in kids[1:]:
            d2, c2 = self.visit(child, p, albedo)
            d, c = node.combine(d, d2, c, c2, k)
        return d, c

    def map(self, node, p, albedo=False):
        d, c = self.visit(node.child, node.child_point(p), albedo)
        return node.parent_distance(d, p), c


class AtomWalker(Walker):
    """A walk over the *atoms* of a tree (:mod:`sdfcsg.program.atoms`): hard booleans go to
    :meth:`selector`, one-child maps to :meth:`map`, every other node (a leaf, a smooth boolean
    with all it holds) to :meth:`atom`."""

    def boolean(self, node, *args):
        return self.atom(node, *args) if node.smooth else self.selector(node, *args)

    def leaf(self, node, *args):
        return self.atom(node, *args)

    def selector(self, node, *args):
        raise NotImplementedError

    def atom(self, node, *args):
        raise NotImplementedError


_PLAIN = Walker()


def evaluate(node, p, albedo: bool = False):
    """``(f(p), albedo or None)`` of the plain tree of ``node`` at Dr.Jit points ``p``."""
    return _PLAIN.visit(node, p, albedo)
