"""The compiler of :mod:`sdfcsg.program.tape`: a CSG tree to instruction and parameter buffers
(:class:`Tape`), and the table of node formulas the evaluator dispatches on."""

from __future__ import annotations

import numpy as np

from .nodes import REGISTRY, Node
from .primitives import Primitive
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


def pow2(n: int, lo: int) -> int:
    c = lo
    while c < n:
        c *= 2
    return c


def slot_size(kind: str) -> int:
    return 1 if kind == "scalar" else 3


class Gathered:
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
    ``max_points`` (stack depths the instructions need) and ``atoms`` (atom count).

    ``items``: compile these nodes (the items of ``body``, a hard union, in order) one after the
    other instead, each to a segment of its own that leaves its value on the stack (nothing joins
    them); ``segments`` holds each one's ``(start, end)`` in the instructions, the atoms are
    numbered on across them (the body's atom order) and one node's parameters are stored once.
    Without ``items``, ``segments`` is ``[(0, len)]``."""

    def __init__(self, body: Node, items: list | None = None):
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
                comps = _components(own[key], scalar)
                sl[key] = (len(values), len(comps))
                values.extend(comps)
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
        todo: list[tuple] = []
        pop, push = todo.pop, todo.append
        segments = []
        for root in ([body] if items is None else items):
            push((root, False))
            state[0] = 0  # (each segment starts on an empty stack)
            first = len(ops)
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
            segments.append((first, len(ops)))
        self.segments = segments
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
                out[off:off + n] = _components(own[key], n == 1)
        return out


def _components(v, scalar: bool) -> list:
    """The float32 value(s) of a parameter variable (a scalar or a 3-vector), read directly."""
    return [v[0]] if scalar else [v.x[0], v.y[0], v.z[0]]


def padded(a: np.ndarray, capacity: int) -> np.ndarray:
    out = np.zeros(capacity, dtype=a.dtype)
    out[:len(a)] = a
    return out
