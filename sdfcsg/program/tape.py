"""A structure-independent evaluator: a CSG tree compiled to instruction and parameter buffers.

The plain and pruned evaluators inline each node's formula into the kernels, so a kernel is
specialised on the tree's structure: a structural edit (a node added, removed, re-parented, an
operator changed) is a new kernel and a new LLVM compile. :class:`TapeProgram` compiles the tree
in Python (no kernel) into

* an instruction buffer: one UInt32 per instruction, ``opcode | fuse << 6 | offset << 8`` (the
  opcode; for a leaf, 1 + the hard boolean that combines it with the value below, where the
  boolean's instruction would directly follow the leaf's, 0 otherwise: one instruction for both;
  the offset of the node's parameters in the parameter buffer: :attr:`TapeProgram.code`), and
  the atom index of each (``atom_ids``, for :meth:`TapeProgram.sdf_index`);
* one parameter buffer (Float): every node's parameters, once per node (a subtree that the tree
  holds twice is evaluated twice and read from one place), in the order of its type's layout
  (a primitive's centre, its ``spec`` parameters, its albedo; a map's parameters of
  :data:`MAPS`; a smooth boolean's ``k``), then the fixed axes of rotations and mirrors (data,
  not parameters). :meth:`TapeProgram.offsets` gives each parameter's place.

One kernel per evaluator kind (distance, distance and albedo, distance and atom index) loops over
the instructions: a leaf pushes its value on a per-lane stack (``dr.alloc_local``), a boolean
combines the top two, a map (transform, round, shell) saves the point on a point stack and maps
it for its child (``enter``), then maps the child's value and restores the point (``exit``). The
kernel depends only on the registered node types and on the stack capacities (powers of two,
at least :data:`MIN_STACK` / :data:`MIN_POINT_STACK`: a tree needs at most one value slot per
level, so the first covers every tree up to 16 levels deep, a balanced union of 30,000 parts,
and the second 8 nested maps; deeper trees use one more kernel per power of two); the
instruction count is an opaque variable and the buffers grow geometrically (capacity a power of
two, at least :data:`MIN_CAPACITY`), so any other tree reuses the compiled kernel.

The formulas are the nodes' own: a primitive's ``leaf_distance``, a boolean's ``combine``, a
map's ``child_point`` / ``parent_distance`` run on a stand-in (:class:`Gathered`) whose
parameters are gathered from the buffer.

Gradients flow to the nodes' own variables, not through the buffer: Dr.Jit (1.5) does not
differentiate local memory (the stacks), so the tape's values are detached. As for the other
programs, :meth:`TapeProgram.attached` is the differentiable evaluator
(:class:`sdfcsg.program.atoms.AttachedSDF`): the value and the deciding atom's index come from
the tape (:meth:`TapeProgram.sdf_index`), the derivative from that atom's own formula on its
path, inlined. Those derivative kernels are specialised on the tree, as today's; the values'
kernel is not. The buffer is rebuilt from the nodes' values (:meth:`TapeProgram.refresh`).

Only float32 points (``Array3f``) are evaluated.

Every point runs every instruction. :class:`sdfcsg.program.tape_grid.GridTapeProgram` (the same
kernel loop, over a range of instructions per point) runs only those of the items near the point,
with a cutoff (exact below its margin).
"""

from __future__ import annotations

import drjit as dr
import numpy as np

from ..backend import Array3f, Float, UInt32
from .atoms import NO_ATOM
from .nodes import PARAMS_LOCK, Node
from .program import SDFProgram
from .tape_compile import (  # noqa: F401  (BOOLEANS, MAPS, UnsupportedNodeError: re-exported)
    BOOLEANS,
    MAPS,
    MAX_STACK,
    MIN_CAPACITY,
    MIN_POINT_STACK,
    MIN_STACK,
    Gathered,
    Tape,
    UnsupportedNodeError,
    padded,
    pow2,
    slot_size,
)


class TapeProgram(SDFProgram):
    """A body evaluated by the structure-independent kernel (see the module doc).

    Implements the :class:`sdfcsg.program.program.SDFProgram` interface (the cutoff is ignored:
    the values are exact everywhere): call with points for distances, :meth:`sdf_albedo`,
    :meth:`sdf_index`, :meth:`param_values`, :meth:`refresh` after ``set_params`` (re-fills the
    parameter buffer, no new kernel), :meth:`rebuild` after a structural edit (new buffer
    contents; the same kernel where the capacities hold). Its values are detached (unlike
    :class:`sdfcsg.program.program.PlainProgram`'s): derivatives come from :meth:`attached`."""

    cutoff = None

    def __init__(self, body: Node):
        self._capacity = MIN_CAPACITY
        self._value_capacity = MIN_CAPACITY
        self._stack = MIN_STACK
        self._points = MIN_POINT_STACK
        self.rebuild(body)

    # -- buffers ----------------------------------------------------------------------------------
    def rebuild(self, body: Node) -> None:
        """Compile ``body`` (a new structure) into the buffers; capacities only grow."""
        tape = Tape(body)
        if tape.max_stack > MAX_STACK or tape.max_points > MAX_STACK:
            raise ValueError(f"body: the tape needs a stack of {max(tape.max_stack, tape.max_points)} values per "
                             f"point, more than MAX_STACK ({MAX_STACK}); balance the tree")
        self.body = body
        self.tape = tape
        self._capacity = pow2(max(len(tape), 1), self._capacity)
        self._value_capacity = pow2(max(len(tape.values), 1), self._value_capacity)
        self._stack = pow2(tape.max_stack, self._stack)
        self._points = pow2(tape.max_points, self._points)
        if len(tape.values) >= 1 << 24:
            raise ValueError(f"body: {len(tape.values)} parameter values, more than the tape addresses (2^24)")
        self.code = UInt32(padded(tape.args * 256 + tape.fuse * 64 + tape.ops, self._capacity))
        self.atom_ids = UInt32(padded(tape.atom_ids, self._capacity))
        self.count = dr.opaque(UInt32, len(tape))
        self._fill(tape.values)

    def _fill(self, values: np.ndarray) -> None:
        self.buffer = Float(padded(values, self._value_capacity))
        self._values = values

    def refresh(self) -> None:
        """Re-fill the parameter buffer from the nodes' current values (after ``set_params``);
        the kernel and the instructions stay."""
        with PARAMS_LOCK:
            values = self.tape.read_values()
        self._fill(values)

    def slice(self, node: Node, key: str) -> tuple[int, int]:
        """``(offset, size)`` of parameter ``key`` of ``node`` (a node of the body) in :attr:`buffer`."""
        sl = self.tape.slices.get(id(node))
        if sl is None or key not in sl:
            raise KeyError(f"{key!r}: no such parameter of {node.label()!r} in this tape")
        return sl[key]

    def offsets(self) -> dict[str, tuple[int, int]]:
        """Dotted parameter key (as ``body.params()``) -> ``(offset, size)`` in :attr:`buffer`."""
        out = {}
        for k, n in self.body.node_keys().items():
            for pk, sl in self.tape.slices.get(id(n), {}).items():
                out[f"{k}.{pk}"] = sl
        return out

    def param_values(self) -> list:
        """The variables the kernels read: the body's parameters (the derivative kernels of
        :meth:`attached` read them) and the tape's buffers (after :meth:`refresh`)."""
        return self.body.param_values() + [self.code, self.atom_ids, self.count, self.buffer]

    def box_variables(self) -> list:
        return []

    @property
    def prunes(self) -> bool:
        return False

    def cast(self, o, d, t_min, t_max, active, **kw):
        return None

    # -- evaluation -------------------------------------------------------------------------------
    def __call__(self, p, cutoff=None):
        return self._run(p, False, False)[0]

    def distance(self, p, cutoff=None):
        return self(p, cutoff)

    def sdf_albedo(self, p, cutoff=None):
        d, _, c = self._run(p, True, False)
        return d, c

    def sdf_index(self, p, cutoff=None, albedo=False):
        """``(f(p), atom index, albedo or None)``, the atoms in :func:`sdfcsg.program.atoms.atoms` order."""
        return self._run(p, albedo, True)

    def _run(self, p, albedo: bool, index: bool):
        if not isinstance(p, Array3f):
            raise TypeError(f"p: the tape evaluates float32 points (Array3f), got {type(p).__name__}")
        with dr.suspend_grad():  # (local memory is not differentiable: see the module doc)
            return _evaluate(self, Array3f(dr.detach(p)), albedo, index)


def _reader(buf, base, keys, consts):
    values = {}
    k = 0
    for key, kind in keys:
        if kind == "scalar":
            values[key] = dr.gather(Float, buf, base + k)
        else:
            values[key] = Array3f(*[dr.gather(Float, buf, base + k + j) for j in range(3)])
        k += slot_size(kind)
    for key in consts:
        values[key] = Array3f(*[dr.gather(Float, buf, base + k + j) for j in range(3)])
        k += 3
    return values


def _dispatch(index, fns, *args):
    """``fns[index](*args)`` for an ``index`` in range, by a balanced tree of symbolic ifs on it.
    Every lane of a SIMD packet runs the same instruction, so a packet takes one path; measured
    as fast as ``dr.switch`` here (N=64), and without its troubles in frozen recordings (see
    :func:`sdfcsg.program.atoms._dispatch`)."""
    def node(lo, hi, *a):
        if hi - lo == 1:
            return fns[lo](*a)
        mid = (lo + hi) // 2
        return dr.if_stmt(a, index < mid, lambda *a: node(lo, mid, *a), lambda *a: node(mid, hi, *a),
                          label="sdfcsg.tape.dispatch")
    return node(0, len(fns), *args)


def _evaluate(prog: TapeProgram, p, albedo: bool, index: bool, start=None, end=None, top=None):
    """``(f, atom index or None, albedo or None)`` at ``p`` by the tape's loop. The top of the
    stack stays in registers (``d``, ``c``, ``k``): a leaf spills the old top to local memory, a
    boolean reads one value back, a map none (fewer local-memory accesses than both operands in
    memory).

    ``start``, ``end`` (UInt32 per lane): run instructions ``start`` to ``end`` only (default: 0
    to ``prog.count``); ``top`` (Float per lane): the value below the first one pushed (albedo 0,
    atom index ``NO_ATOM``), for instructions that combine with it (``sdfcsg.program.tape_grid``)."""
    t = prog.tape.table
    buf = prog.buffer
    n = dr.width(p)

    def leaf_fn(cls):
        keys, consts = t.layout[cls]

        def f(p, base):
            g = Gathered(cls, _reader(buf, base, keys, consts))
            if albedo:
                d, c = g.leaf_distance_albedo(p)
                return d, Array3f(c)
            return g.leaf_distance(p)
        return f

    def enter_fn(cls):
        keys, consts = t.layout[cls]
        return lambda p, base: Array3f(Gathered(cls, _reader(buf, base, keys, consts)).child_point(p))

    def exit_fn(cls):
        keys, consts = t.layout[cls]
        return lambda d, p, base: Float(Gathered(cls, _reader(buf, base, keys, consts)).parent_distance(d, p))

    leaves = [leaf_fn(c) for c in t.leaves]
    enters = [enter_fn(c) for c in t.maps]
    exits = [exit_fn(c) for c in t.maps]
    booleans = [Gathered(c, {}) for c in t.booleans]
    n_leaf, n_map = len(t.leaves), len(t.maps)

    def leaf(op, fuse, base, atom, sp, psp, p, d, c, k, ds, cs, ix, ps):
        # Pushed: the old top spilled (above the live entries, harmless where fused).
        ds.write(d, sp)
        if albedo:
            cs.write(c, sp)
        if index:
            ix.write(k, sp)
        r = _dispatch(dr.minimum(op, n_leaf - 1), leaves, p, base)
        b, cb = (r[0], r[1]) if albedo else (r, c)
        # Fused with hard boolean j (fuse = j + 1): the top combined with the leaf's value.
        dn, cn, kn = b, cb, atom
        for j, g in enumerate(booleans):
            hit = fuse == j + 1
            dj, cj = g.combine(d, b, c if albedo else None, cb if albedo else None, None)
            dn = dr.select(hit, dj, dn)
            if albedo:
                cn = dr.select(hit, cj, cn)
            if index:
                kn = dr.select(hit, g.combine(d, b, k, atom, None)[1], kn)
        sp = dr.select(fuse == 0, sp + 1, sp)
        return sp, psp, p, dn, cn, (kn if index else k), ds, cs, ix, ps

    def combine(op, fuse, base, atom, sp, psp, p, b, cb, kb, ds, cs, ix, ps):
        a = ds.read(sp - 1)
        ca = cs.read(sp - 1) if albedo else None
        ia = ix.read(sp - 1) if index else None
        smooth = ((op - t.combine0) & 1) == 1
        r = dr.select(smooth, dr.gather(Float, buf, base), 1.0)
        d, c, i = None, None, None
        for j, g in enumerate(booleans):
            for s in (False, True):
                dj, cj = g.combine(a, b, ca, cb if albedo else None, r if s else None)
                ij = (atom if s else g.combine(a, b, ia, kb, None)[1]) if index else None
                if d is None:
                    d, c, i = dj, cj, ij
                else:
                    hit = op == t.combine0 + 2 * j + s
                    d = dr.select(hit, dj, d)
                    c = dr.select(hit, cj, c) if albedo else None
                    i = dr.select(hit, ij, i) if index else None
        return sp - 1, psp, p, d, (c if albedo else cb), (i if index else kb), ds, cs, ix, ps

    def enter(op, fuse, base, atom, sp, psp, p, d, c, k, ds, cs, ix, ps):
        ps.write(p, psp)
        q = _dispatch(dr.minimum(op - t.enter0, n_map - 1), enters, p, base)
        return sp, psp + 1, q, d, c, k, ds, cs, ix, ps

    def leave(op, fuse, base, atom, sp, psp, p, d, c, k, ds, cs, ix, ps):
        p0 = ps.read(psp - 1)
        d = _dispatch(dr.minimum(op - t.exit0, n_map - 1), exits, d, p0, base)
        return sp, psp - 1, p0, d, c, k, ds, cs, ix, ps

    def not_leaf(op, *s):
        return dr.if_stmt((op, *s), op < t.enter0, combine, not_combine)

    def not_combine(op, *s):
        return dr.if_stmt((op, *s), op < t.exit0, enter, leave)

    def step(i, *s):
        word = dr.gather(UInt32, prog.code, i)
        op, fuse, base = word & 63, (word >> 6) & 3, word >> 8
        atom = dr.gather(UInt32, prog.atom_ids, i) if index else UInt32(0)
        s = dr.if_stmt((op, fuse, base, atom, *s), op < t.combine0, leaf, not_leaf)
        return (i + 1, *s)

    z = dr.zeros(Float, n)
    ds = dr.alloc_local(Float, prog._stack, z)
    cs = dr.alloc_local(Array3f, prog._stack, Array3f(z)) if albedo else None
    ix = dr.alloc_local(UInt32, prog._stack, dr.zeros(UInt32, n)) if index else None
    ps = dr.alloc_local(Array3f, prog._points, Array3f(z))
    u = dr.zeros(UInt32, n)
    d0 = z if top is None else Float(top)
    k0 = u if top is None else dr.full(UInt32, NO_ATOM, n)
    i0 = u if start is None else UInt32(start)
    state = (i0, u, u, Array3f(p), d0, Array3f(z) if albedo else z, k0, ds, cs, ix, ps)
    count = prog.count if end is None else end
    out = dr.while_loop(state, lambda i, *s: i < count, step, label="sdfcsg.tape")
    return out[4], (out[6] if index else None), (out[5] if albedo else None)
