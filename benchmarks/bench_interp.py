"""Inlined against interpreted SDF evaluation: the trade behind the kernels' design.

    python benchmarks/bench_interp.py [--n 8 64 256] [--points 20] [--repeats 7]

The integrator inlines a body's distance function into its kernels (code per primitive), so a
kernel's size, and the LLVM compile that a new tree structure pays once, grow with the tree: the
cold first image at N=64 is ~0.9 s of compile (``bench_perf.py``'s ``first`` section). An
interpreter over a node buffer keeps the kernel the same for every tree: one loop over the
tree's instructions in postfix order, a ``dr.switch`` on the node type, a per-lane stack in local
memory. This measures both on ``bench_perf.py``'s seeded bodies (hard unions and differences of
spheres, boxes and cylinders), side by side in one run: kernel operations, LLVM time (empty
kernel cache), and evaluations per second at ``2^points`` points as in ``bench_perf.py``'s
evaluation section (medians over ``--repeats``), the interpreted and the pruned (exact) values
checked against the inlined ones. The primitives'
formulas are the nodes' own (``Primitive._local`` on gathered parameters).
"""

from __future__ import annotations

import argparse
import atexit
import os
import shutil
import sys
import tempfile

if __name__ == "__main__":
    # An empty kernel cache for this run (read when Dr.Jit starts), so compile times are real;
    # not when imported (by the tests), whose later subprocesses would inherit it.
    os.environ["DRJIT_CACHE_DIR"] = tempfile.mkdtemp(prefix="sdfcsg_interp_")
    atexit.register(shutil.rmtree, os.environ["DRJIT_CACHE_DIR"], True)

import drjit as dr  # noqa: E402
import numpy as np  # noqa: E402

from sdfcsg.backend import Array3f, Float, UInt32  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_perf import _finish, count_primitives, make_body, morton_order, timed_turns  # noqa: E402

from sdfcsg.program import accel  # noqa: E402
from sdfcsg.program.ops import Difference, Intersection, Union  # noqa: E402
from sdfcsg.program.primitives import Primitive  # noqa: E402

BOOLEANS = (Union, Intersection, Difference)


class _Gathered:
    """Stands in for a primitive in ``Primitive._local``: its parameters, gathered per lane."""

    def __init__(self, values):
        self.values = values

    def _f(self, key, p):
        return self.values[key]

    _v = param = _f


class Program:
    """Postfix instructions of a tree of hard booleans over primitives: ``(opcode, base)``, where
    opcodes are the primitive types (in ``types`` order) followed by the booleans, and ``base``
    is a primitive's offset in the parameter buffer (its centre, then its ``spec`` parameters)."""

    def __init__(self, body):
        self.types: list[type] = []
        ops, bases, params = [], [], []
        depth = [0, 0]

        def emit(node):
            if isinstance(node, Primitive):
                if type(node) not in self.types:
                    self.types.append(type(node))
                ops.append(self.types.index(type(node)))
                bases.append(len(params))
                for key in ["center", *type(node).spec]:
                    params.extend(np.ravel(node.value(key)).tolist())
                depth[0] += 1
                depth[1] = max(depth)
            elif isinstance(node, BOOLEANS) and not node.smooth:
                emit(node.children[0])
                for child in node.children[1:]:
                    emit(child)
                    ops.append(-1 - BOOLEANS.index(type(node)))  # resolved below
                    bases.append(0)
                    depth[0] -= 1
            else:
                raise TypeError(f"bench_interp: node type {type(node).__name__!r} is not interpreted "
                                "(only hard booleans of primitives)")

        emit(body)
        first_boolean = len(self.types)
        self.ops = UInt32([o if o >= 0 else first_boolean - 1 - o for o in ops])
        self.bases = UInt32(bases)
        self.params = Float(np.asarray(params, dtype=np.float32))
        self.count = len(ops)
        self.depth = depth[1]

    def _primitive(self, cls):
        def f(p, base):
            def read(k):
                return dr.gather(Float, self.params, base + k)

            values = {"center": Array3f(read(0), read(1), read(2))}
            k = 3
            for key, (kind, _, _) in cls.spec.items():
                values[key] = read(k) if kind == "scalar" else Array3f(read(k), read(k + 1), read(k + 2))
                k += 1 if kind == "scalar" else 3
            return cls._local(_Gathered(values), p - values["center"], p)
        return f

    def __call__(self, p):
        """The body's distance at ``p`` (Array3f), by one loop over the instructions."""
        n = dr.width(p)
        prims = [self._primitive(cls) for cls in self.types]
        # The hard combinations, as the boolean nodes make them (their combine without albedo).
        combines = [lambda a, b, cls=cls: cls.combine(None, a, b, None, None, None)[0] for cls in BOOLEANS]
        first_boolean = len(self.types)

        def step(i, sp, stack):
            op = dr.gather(UInt32, self.ops, i)
            base = dr.gather(UInt32, self.bases, i)

            def push(op, base, sp, stack):
                stack.write(dr.switch(op, prims, p, base), sp)
                return sp + 1, stack

            def combine(op, base, sp, stack):
                a, b = stack.read(sp - 2), stack.read(sp - 1)
                # (selects: the three are a few instructions each, cheaper than a dispatch)
                d = combines[-1](a, b)
                for j in range(len(combines) - 2, -1, -1):
                    d = dr.select(op == first_boolean + j, combines[j](a, b), d)
                stack.write(d, sp - 2)
                return sp - 1, stack

            sp, stack = dr.if_stmt((op, base, sp, stack), op < first_boolean, push, combine)
            return i + 1, sp, stack

        stack = dr.alloc_local(Float, self.depth, dr.zeros(Float, n))
        state = (dr.zeros(UInt32, n), dr.zeros(UInt32, n), stack)
        _, _, stack = dr.while_loop(state, lambda i, sp, stack: i < self.count, step, label="bench_interp")
        return stack.read(UInt32(0))


def _compile(f, p):
    """``(values, kernel operations, backend compile seconds)`` of the first evaluation of ``f`` at ``p``."""
    dr.kernel_history()
    v = f(p)
    _finish(v)
    kernels = [k for k in dr.kernel_history() if k["type"] == dr.KernelType.JIT]
    ops = sum(k.get("operation_count", 0) for k in kernels)
    compile_s = sum(k.get("backend_time", 0.0) for k in kernels) / 1e3
    return np.asarray(v), ops, compile_s


def bench(n: int, points: int, repeats: int) -> dict:
    body = make_body(n)
    prog = Program(body)
    # As bench_perf's evaluation section: uniform in the bounds box, along a Z curve (pruning
    # skips per SIMD packet).
    lo, hi = body.bounds()
    P = np.random.default_rng(1).uniform(lo, hi, size=(1 << points, 3)).astype(np.float32)
    p = Array3f(P[morton_order(P, lo, hi)].T.copy())
    prims = count_primitives(body)
    out = {"n": n, "primitives": prims, "instructions": prog.count}
    evaluators = {"inlined": body.distance, "pruned": accel.PrunedSDF(body), "interpreted": prog}
    ref = None
    for name, f in evaluators.items():
        v, ops, compile_s = _compile(f, p)
        ref = v if ref is None else ref
        out[name] = {"ops": ops, "compile_s": compile_s, "max_abs_diff": float(np.max(np.abs(v - ref)))}
    # Timed in turns, as bench_perf compares paths (load from other processes hits all alike).
    times = timed_turns([lambda f=f: _finish(f(p)) for f in evaluators.values()], repeats, 1)
    for name, t in zip(evaluators, times):
        out[name].update(eval_s=t, gprim_s=prims * (1 << points) / t / 1e9)
    return out


def main(argv=None):
    a = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    a.add_argument("--n", type=int, nargs="+", default=[8, 64, 256])
    a.add_argument("--points", type=int, default=20, help="log2 of the number of points")
    a.add_argument("--repeats", type=int, default=7)
    args = a.parse_args(argv)
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    print(f"{'N':>5} {'evaluator':<12} {'kernel ops':>10} {'jit ms':>8} {'G prim/s':>9} {'vs inlined':>10} "
          f"{'max |diff|':>10}")
    for n in args.n:
        r = bench(n, args.points, args.repeats)
        for name in ("inlined", "pruned", "interpreted"):
            e = r[name]
            print(f"{n:>5} {name:<12} {e['ops']:>10} {1e3 * e['compile_s']:>8.0f} {e['gprim_s']:>9.2f} "
                  f"{r['inlined']['eval_s'] / e['eval_s']:>9.2f}x {e['max_abs_diff']:>10.2g}")
        for name in ("pruned", "interpreted"):
            if r[name]["max_abs_diff"] > 1e-5:
                raise SystemExit(f"N={n}: the {name} values differ from the inlined ones by "
                                 f"{r[name]['max_abs_diff']:.3g}")


if __name__ == "__main__":
    main()
