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
map's ``child_point`` / ``parent_distance`` run on a stand-in (:class:`_Gathered`) whose
parameters are gathered from the buffer.

Gradients flow to the nodes' own variables, not through the buffer: Dr.Jit (1.5) does not
differentiate local memory (the stacks), so the tape's values are detached. As for the other
programs, :meth:`TapeProgram.attached` is the differentiable evaluator
(:class:`sdfcsg.program.atoms.AttachedSDF`): the value and the deciding atom's index come from
the tape (:meth:`TapeProgram.sdf_index`), the derivative from that atom's own formula on its
path, inlined. Those derivative kernels are specialised on the tree, as today's; the values'
kernel is not. The buffer is rebuilt from the nodes' values (:meth:`TapeProgram.refresh`).

Only float32 points (``Array3f``) are evaluated.
"""

from __future__ import annotations

import drjit as dr
import numpy as np

from ..backend import Array3f, Float, UInt32
from .nodes import PARAMS_LOCK, REGISTRY, Node
from .primitives import Primitive
from .program import SDFProgram
from .walk import BOOLEAN, LEAF, MAP

#: Smallest capacity of the instruction and parameter buffers (they grow by doubling).
MIN_CAPACITY = 64
#: Smallest capacity of the per-lane value stack and of the point stack.
MIN_STACK = 16
MIN_POINT_STACK = 8
#: Largest stack capacity (per lane): a guard, above what trees of MAX_DEPTH levels need (2,048).
MAX_STACK = 4096

#: The booleans the tape combines, by type name (each hard and smooth).
BOOLEANS = ("union", "intersection", "difference")
#: The maps the tape knows: type name -> ((parameter, kind), ...), (fixed vector attribute, ...).
MAPS = {
    "translate": ((("offset", "vec3"),), ()),
    "rotate": ((("angle", "scalar"),), ("axis",)),
    "scale": ((("factor", "scalar"),), ()),
    "mirror": ((), ("axis",)),
    "round": ((("radius", "scalar"),), ()),
    "shell": ((("thickness", "scalar"),), ()),
}


class UnsupportedNodeError(TypeError):
    """A node type that the tape cannot evaluate; ``node`` is the node."""

    def __init__(self, msg: str, node=None):
        super().__init__(msg)
        self.node = node


def _pow2(n: int, lo: int) -> int:
    c = lo
    while c < n:
        c *= 2
    return c


def _size(kind: str) -> int:
    return 1 if kind == "scalar" else 3


class _Gathered:
    """Stands in for a node of type ``cls`` in its own formulas: ``param``/``_f``/``_v`` return
    the values gathered from the buffer, ``axis_vector`` the gathered axis; other attributes are
    the class's (methods bound to the stand-in)."""

    def __init__(self, cls, values: dict):
        self._cls = cls
        self._values = values

    def param(self, key, p):
        return self._values[key]

    _f = _v = param

    def axis_vector(self, p):
        return self._values["axis"]

    def __getattr__(self, name):
        if name.startswith("__"):
            raise AttributeError(name)
        attr = getattr(self._cls, name)
        return attr.__get__(self, self._cls) if callable(attr) and hasattr(attr, "__get__") else attr


class _Table:
    """The opcodes of the registered node types (the same for every tree: what the kernel
    holds): leaves first, then the hard/smooth booleans, then the maps' enters and exits."""

    def __init__(self):
        self.registered = tuple(sorted(REGISTRY))
        self.leaves = [REGISTRY[n] for n in self.registered
                       if REGISTRY[n].role is LEAF and issubclass(REGISTRY[n], Primitive)]
        self.booleans = [REGISTRY[n] for n in BOOLEANS if n in REGISTRY]
        self.maps = [REGISTRY[n] for n in MAPS if n in REGISTRY]
        # type -> ([(key, kind)], [constant]) in buffer order.
        self.layout: dict[type, tuple[list, list]] = {}
        for cls in self.leaves:
            keys = [("center", "vec3")] + [(k, kind) for k, (kind, _, _) in cls.spec.items()] + [("albedo", "vec3")]
            self.layout[cls] = (keys, [])
        for cls in self.maps:
            keys, consts = MAPS[cls.type_name]
            self.layout[cls] = (list(keys), list(consts))
        self.leaf_op = {cls: i for i, cls in enumerate(self.leaves)}
        # type -> (((key, scalar?), ...), (constant, ...)): what the compiler reads per node.
        self.plans = {cls: (tuple((k, kind == "scalar") for k, kind in keys), tuple(consts))
                      for cls, (keys, consts) in self.layout.items()}
        self.combine0 = len(self.leaves)
        # Boolean j: opcode combine0 + 2 j (hard), + 1 (smooth).
        self.bool_op = {cls: self.combine0 + 2 * j for j, cls in enumerate(self.booleans)}
        self.enter0 = self.combine0 + 2 * len(self.booleans)
        self.exit0 = self.enter0 + len(self.maps)
        self.map_op = {cls: j for j, cls in enumerate(self.maps)}
        self.count = self.exit0 + len(self.maps)
        if self.count > 64 or len(self.booleans) > 3:
            raise RuntimeError(f"tape: {self.count} opcodes, more than an instruction word holds (64)")


_TABLE: list = [None]


def _table() -> _Table:
    t = _TABLE[0]
    if t is None or t.registered != tuple(sorted(REGISTRY)):
        t = _TABLE[0] = _Table()
    return t


def _unsupported(node) -> UnsupportedNodeError:
    return UnsupportedNodeError(f"tape: node type {node.type_name!r} ({type(node).__name__}) is not supported by the "
                                f"tape evaluator (supported: the registered primitives, "
                                f"{', '.join(BOOLEANS)}, {', '.join(MAPS)}); use the inlined evaluator",
                                node)


class Tape:
    """A tree compiled to buffers (numpy; see the module doc): ``ops``, ``fuse``, ``args``,
    ``atom_ids`` (instructions), ``values`` (float32 parameters and constants), ``slices`` (node id ->
    ``{key: (offset, size)}``), ``nodes`` (the unique nodes, in buffer order), ``max_stack``,
    ``max_points`` (stack depths the instructions need) and ``atoms`` (atom count)."""

    def __init__(self, body: Node):
        if not isinstance(body, Node):
            raise TypeError(f"body: expected an sdfcsg node, got {type(body).__name__}")
        t = _table()
        ops: list[int] = []
        fuse: list[int] = []
        args: list[int] = []
        atom_ids: list[int] = []
        values: list[float] = []
        slices: dict[int, dict[str, tuple[int, int]]] = {}
        nodes: list[Node] = []
        base: dict[int, int] = {}
        state = [0, 0, 0, 0]  # value stack, its most, point stack, its most
        combine0, enter0, exit0 = t.combine0, t.enter0, t.exit0
        plans = t.plans

        def place(node, plan) -> int:
            b = base.get(id(node))
            if b is not None:
                return b
            b = base[id(node)] = len(values)
            sl = slices[id(node)] = {}
            own = node.own_params()
            for key, scalar in plan[0]:
                v = own[key]
                if scalar:
                    sl[key] = (len(values), 1)
                    values.append(v[0])
                else:
                    sl[key] = (len(values), 3)
                    values.extend((v[0][0], v[1][0], v[2][0]))
            for key in plan[1]:
                values.extend(float(x) for x in getattr(node, key))
            nodes.append(node)
            return b

        def emit(op, b, a):
            if combine0 <= op < enter0:
                state[0] -= 1
                if (op - combine0) % 2 == 0 and ops[-1] < combine0 and not fuse[-1]:
                    # A hard boolean right after a leaf: one instruction (the leaf's value
                    # combined with the top of the stack, see _evaluate).
                    fuse[-1] = 1 + (op - combine0) // 2
                    return
            elif op >= exit0:
                state[2] -= 1
            elif op >= enter0:
                state[2] += 1
                state[3] = max(state[3], state[2])
            ops.append(op)
            fuse.append(0)
            args.append(b)
            atom_ids.append(a)

        _NO_SMOOTH = ((), ())
        _SMOOTH = ((("k", True),), ())
        atoms = 0
        # An explicit stack (trees are up to MAX_DEPTH deep): (node, in_smooth) to visit, or
        # (None, (op, base, atom id)) to emit.
        todo: list[tuple] = [(body, False)]
        pop, push = todo.pop, todo.append
        while todo:
            node, inside = pop()
            if node is None:
                emit(*inside)
                continue
            cls = type(node)
            role = node.role
            if role is LEAF:
                op = t.leaf_op.get(cls)
                if op is None:
                    raise _unsupported(node)
                a = 0
                if not inside:
                    a, atoms = atoms, atoms + 1
                ops.append(op)
                fuse.append(0)
                args.append(place(node, plans[cls]))
                atom_ids.append(a)
                state[0] += 1
                state[1] = max(state[1], state[0])
            elif role is BOOLEAN:
                op = t.bool_op.get(cls)
                if op is None:
                    raise _unsupported(node)
                smooth = node.smooth
                b = place(node, _SMOOTH if smooth else _NO_SMOOTH)
                op += 1 if smooth else 0
                a = 0
                if smooth and not inside:
                    a, atoms = atoms, atoms + 1
                kids = node.children
                inner = inside or smooth
                for c in reversed(kids[1:]):
                    push((None, (op, b, a)))
                    push((c, inner))
                push((kids[0], inner))
            elif role is MAP:
                j = t.map_op.get(cls)
                if j is None:
                    raise _unsupported(node)
                b = place(node, plans[cls])
                push((None, (exit0 + j, b, 0)))
                push((node.child, inside))
                push((None, (enter0 + j, b, 0)))
            else:
                raise _unsupported(node)
        sp, max_sp, psp, max_psp = state
        self.slices = slices
        self.nodes = nodes
        self.ops = np.asarray(ops, dtype=np.uint32)
        #: Per instruction: 0, or for a leaf, 1 + the hard boolean it is combined with (fused).
        self.fuse = np.asarray(fuse, dtype=np.uint32)
        self.args = np.asarray(args, dtype=np.uint32)
        self.atom_ids = np.asarray(atom_ids, dtype=np.uint32)
        self.values = np.asarray(values, dtype=np.float32)
        self.max_stack = max_sp
        self.max_points = max_psp
        self.atoms = atoms
        self.table = t

    def __len__(self) -> int:
        return len(self.ops)

    def read_values(self) -> np.ndarray:
        """The parameter buffer's contents from the nodes' current values (same layout)."""
        out = self.values.copy()
        for node in self.nodes:
            own = node.own_params()
            for key, (off, n) in self.slices[id(node)].items():
                out[off:off + n] = _read(own[key])
        return out


def _read(v) -> list:
    """The float32 value(s) of a parameter variable (a direct read: ~0.2 us a component)."""
    if isinstance(v, Float):
        return [v[0]]
    return [v.x[0], v.y[0], v.z[0]]


def _padded(a: np.ndarray, capacity: int) -> np.ndarray:
    out = np.zeros(capacity, dtype=a.dtype)
    out[:len(a)] = a
    return out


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
        self._capacity = _pow2(max(len(tape), 1), self._capacity)
        self._value_capacity = _pow2(max(len(tape.values), 1), self._value_capacity)
        self._stack = _pow2(tape.max_stack, self._stack)
        self._points = _pow2(tape.max_points, self._points)
        if len(tape.values) >= 1 << 24:
            raise ValueError(f"body: {len(tape.values)} parameter values, more than the tape addresses (2^24)")
        self.code = UInt32(_padded(tape.args * 256 + tape.fuse * 64 + tape.ops, self._capacity))
        self.atom_ids = UInt32(_padded(tape.atom_ids, self._capacity))
        self.count = dr.opaque(UInt32, len(tape))
        self._fill(tape.values)

    def _fill(self, values: np.ndarray) -> None:
        self.buffer = Float(_padded(values, self._value_capacity))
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
        k += _size(kind)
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


def _evaluate(prog: TapeProgram, p, albedo: bool, index: bool):
    """``(f, atom index or None, albedo or None)`` at ``p`` by the tape's loop. The top of the
    stack stays in registers (``d``, ``c``, ``k``): a leaf spills the old top to local memory, a
    boolean reads one value back, a map none (13% faster than both operands in memory, N=64)."""
    t = prog.tape.table
    buf = prog.buffer
    n = dr.width(p)

    def leaf_fn(cls):
        keys, consts = t.layout[cls]

        def f(p, base):
            g = _Gathered(cls, _reader(buf, base, keys, consts))
            if albedo:
                d, c = g.leaf_distance_albedo(p)
                return d, Array3f(c)
            return g.leaf_distance(p)
        return f

    def enter_fn(cls):
        keys, consts = t.layout[cls]
        return lambda p, base: Array3f(_Gathered(cls, _reader(buf, base, keys, consts)).child_point(p))

    def exit_fn(cls):
        keys, consts = t.layout[cls]
        return lambda d, p, base: Float(_Gathered(cls, _reader(buf, base, keys, consts)).parent_distance(d, p))

    leaves = [leaf_fn(c) for c in t.leaves]
    enters = [enter_fn(c) for c in t.maps]
    exits = [exit_fn(c) for c in t.maps]
    booleans = [_Gathered(c, {}) for c in t.booleans]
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
    state = (u, u, u, Array3f(p), z, Array3f(z) if albedo else z, u, ds, cs, ix, ps)
    count = prog.count
    out = dr.while_loop(state, lambda i, *s: i < count, step, label="sdfcsg.tape")
    return out[4], (out[6] if index else None), (out[5] if albedo else None)
