"""The structure-independent evaluator (``sdfcsg.program.tape``) against the inlined one.

    python benchmarks/bench_tape.py [--n 8 64 256 1000] [--points 20] [--repeats 7] [--rays 256]
                                    [--avx2] [--write-results | --json PATH]

For each N, one subprocess with an empty kernel cache (``DRJIT_CACHE_DIR`` a fresh folder) on
``bench_perf.make_body(N)`` (hard unions and differences of spheres, boxes and cylinders):

* ``tape build``: the tree compiled to the buffers in Python (``TapeProgram(body)``), median;
* first evaluation of a *new structure*, wall time and LLVM time (Dr.Jit's kernel history,
  ``backend_time``): for the tape, once as the process's very first tape evaluation (the tape
  kernel compiles, once for every tree) and once for a new structure after another tree
  (``make_body(N, seed=1)``) ran (the kernel is reused: no compile); for the inlined evaluator
  (``body.distance``), the new structure's first evaluation (it compiles);
* evaluation time at ``2^points`` points uniform in the bounds box (medians of ``--repeats``,
  timed in turns), and the ratio tape / inlined; the values are checked equal;
* the tracer's first hits (``trace.first_hit``: the march and its surface test, the kernel that
  inlines the SDF more than once) of ``--rays`` x ``--rays`` parallel rays through the body's box:
  the new structure's first run for both (the tape's kernels compiled on another tree before),
  the run time after (medians), the hits compared.

Results go to ``benchmarks/output/results.json`` under ``"tape"`` (``--write-results``: the
tracked ``benchmarks/results.json``, other keys kept). Quote the CPU (printed: model and whether
it has AVX-512; LLVM targets the host's vector width). ``--avx2``: LLVM generates AVX2 code of
width 8 instead (``llvm_target.force_avx2``), as on the AVX2-only machines; results under
``"tape_avx2"``.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
from bench_perf import cpu_info, results_path, simd_name, write_results  # noqa: E402  (imports sdfcsg first)


def one(n: int, points: int, repeats: int, rays: int = 0, avx2: bool = False) -> dict:
    """The measurements of one N (run in a process of its own, empty kernel cache)."""
    # isort: off
    import sdfcsg  # noqa: F401  (first: picks libLLVM before drjit loads)
    import drjit as dr
    # isort: on

    if avx2:
        sys.path.insert(0, HERE)
        from llvm_target import force_avx2

        force_avx2()

    was = dr.flag(dr.JitFlag.KernelHistory)
    dr.set_flag(dr.JitFlag.KernelHistory, False)  # (on, it slows the build's reads of the parameters 4x)
    try:
        return _one(n, points, repeats, rays)
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, was)


def _one(n: int, points: int, repeats: int, rays: int) -> dict:
    import drjit as dr
    import numpy as np

    from sdfcsg.backend import Array3f
    from sdfcsg.program.tape import TapeProgram

    sys.path.insert(0, HERE)
    from bench_perf import _finish, count_primitives, make_body, timed_turns

    def first(f, p):
        """``(values, wall seconds, LLVM seconds, kernels)`` of the first run of ``f(p)``."""
        _finish(p)
        dr.set_flag(dr.JitFlag.KernelHistory, True)
        dr.kernel_history()
        t0 = time.perf_counter()
        v = f(p)
        _finish(v)
        wall = time.perf_counter() - t0
        ks = [k for k in dr.kernel_history() if k["type"] == dr.KernelType.JIT]
        dr.set_flag(dr.JitFlag.KernelHistory, False)
        return np.asarray(v), wall, sum(k.get("backend_time", 0.0) for k in ks) / 1e3, len(ks)

    def first_hit_kernels(f):
        """``(f(), {wall_s, llvm_s, kernels})`` of a run of ``f`` that finishes its work."""
        dr.set_flag(dr.JitFlag.KernelHistory, True)
        dr.kernel_history()
        t0 = time.perf_counter()
        v = f()
        wall = time.perf_counter() - t0
        ks = [k for k in dr.kernel_history() if k["type"] == dr.KernelType.JIT]
        dr.set_flag(dr.JitFlag.KernelHistory, False)
        return v, {"wall_s": wall, "llvm_s": sum(k.get("backend_time", 0.0) for k in ks) / 1e3, "kernels": len(ks)}

    body = make_body(n)
    other = make_body(n, seed=1)
    lo, hi = body.bounds()
    P = np.random.default_rng(1).uniform(lo, hi, size=(1 << points, 3)).astype(np.float32)
    p = Array3f(P.T.copy())
    out = {"n": n, "primitives": count_primitives(body)}
    builds = []
    for _ in range(5):
        t0 = time.perf_counter()
        prog = TapeProgram(body)
        builds.append(time.perf_counter() - t0)
    out["instructions"] = len(prog.tape)
    out["tape_build_s"] = float(np.median(builds))
    # The very first tape evaluation (the tape kernel compiles) on another structure, then the
    # new structure's.
    t0 = time.perf_counter()
    prog_other = TapeProgram(other)
    _, wall, llvm, _ = first(prog_other, p)
    out["tape_first_ever"] = {"wall_s": time.perf_counter() - t0, "llvm_s": llvm}
    t0 = time.perf_counter()
    prog = TapeProgram(body)
    v_tape, wall, llvm, k = first(prog, p)
    out["tape_new_structure"] = {"wall_s": time.perf_counter() - t0, "llvm_s": llvm, "kernels": k}
    t0 = time.perf_counter()
    v_inl, wall, llvm, k = first(body.distance, p)
    out["inlined_new_structure"] = {"wall_s": time.perf_counter() - t0, "llvm_s": llvm, "kernels": k}
    out["max_abs_diff"] = float(np.max(np.abs(v_tape - v_inl)))
    t_inl, t_tape = timed_turns([lambda: _finish(body.distance(p)), lambda: _finish(prog(p))], repeats, 1)
    out["inlined_eval_s"], out["tape_eval_s"] = t_inl, t_tape
    out["eval_ratio"] = t_tape / t_inl
    if rays:
        out["trace"] = _trace(body, other, rays, repeats, first_hit_kernels)
    return out


def _trace(body, other, rays: int, repeats: int, measure) -> dict:
    """The tracer's first hits (``trace.first_hit``, the march and its surface test) of
    ``rays x rays`` parallel rays through the body's box, with the tape and with the plain
    (inlined) program: the new structure's first run (after the tape's kernels compiled on
    ``other``), the run after (medians), the hits compared."""
    import numpy as np
    from bench_perf import _finish, timed_turns

    from sdfcsg.backend import Array3f, Float
    from sdfcsg.program.program import PlainProgram
    from sdfcsg.program.tape import TapeProgram
    from sdfcsg.tracer import trace

    lo, hi = body.bounds()
    x, z = np.meshgrid(np.linspace(lo[0], hi[0], rays), np.linspace(lo[2], hi[2], rays))
    O = Array3f(np.stack([x.ravel(), np.full(x.size, lo[1] - 1.0), z.ravel()]).astype(np.float32))
    D = Array3f(np.tile([[0.0], [1.0], [0.0]], (1, x.size)).astype(np.float32))
    t_max = Float(float(hi[1] - lo[1]) + 2.0)

    def hits(prog):
        t, hit = trace.first_hit(prog, O, D, Float(0.0), t_max)
        _finish(t, hit)
        return np.asarray(hit)

    out = {"rays": rays * rays}
    measure(lambda: hits(TapeProgram(other)))  # (the tape's trace kernels compile here)
    tape_hits, out["tape_new_structure"] = measure(lambda: hits(TapeProgram(body)))
    plain_hits, out["inlined_new_structure"] = measure(lambda: hits(PlainProgram(body)))
    out["hits"] = int(tape_hits.sum())
    out["hits_differ"] = int(np.sum(tape_hits != plain_hits))
    tape, plain = TapeProgram(body), PlainProgram(body)
    out["inlined_s"], out["tape_s"] = timed_turns([lambda: hits(plain), lambda: hits(tape)], max(1, repeats // 2), 0)
    out["ratio"] = out["tape_s"] / out["inlined_s"]
    return out


def run(ns, points: int, repeats: int, rays: int = 0, log=print, avx2: bool = False) -> dict:
    rows = []
    for n in ns:
        cache = tempfile.mkdtemp(prefix="sdfcsg_tape_")
        try:
            env = {**os.environ, "DRJIT_CACHE_DIR": cache}
            cmd = [sys.executable, os.path.abspath(__file__), "--one", str(n), "--points", str(points),
                   "--repeats", str(repeats), "--rays", str(rays)] + (["--avx2"] if avx2 else [])
            r = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
            if r.returncode != 0:
                raise SystemExit(f"N={n}: the measuring process failed:\n{r.stderr[-3000:]}")
            rows.append(json.loads(r.stdout.strip().splitlines()[-1]))
        finally:
            shutil.rmtree(cache, True)
        log(_row(rows[-1]))
    return {"method": __doc__.split("\n\n")[2].strip(), "machine": cpu_info(),
            "code": "AVX2, width 8" if avx2 else "host", "points": 1 << points, "repeats": repeats,
            "rays": rays * rays, "rows": rows}


HEAD = (f"{'N':>5} {'instr':>6} {'build ms':>8} | {'tape 1st ever s':>15} {'llvm s':>7} | "
        f"{'tape new s':>10} {'llvm s':>7} | {'inlined new s':>13} {'llvm s':>7} | "
        f"{'tape eval ms':>12} {'inl eval ms':>11} {'ratio':>6} {'max|diff|':>9}")


def _row(r: dict) -> str:
    a, b, c = r["tape_first_ever"], r["tape_new_structure"], r["inlined_new_structure"]
    return (f"{r['n']:>5} {r['instructions']:>6} {1e3 * r['tape_build_s']:>8.2f} | {a['wall_s']:>15.3f} "
            f"{a['llvm_s']:>7.3f} | {b['wall_s']:>10.3f} {b['llvm_s']:>7.3f} | {c['wall_s']:>13.3f} "
            f"{c['llvm_s']:>7.3f} | {1e3 * r['tape_eval_s']:>12.1f} {1e3 * r['inlined_eval_s']:>11.1f} "
            f"{r['eval_ratio']:>5.1f}x {r['max_abs_diff']:>9.2g}")


TRACE_HEAD = (f"{'N':>5} | {'tape new s':>10} {'llvm s':>7} | {'inlined new s':>13} {'llvm s':>7} | "
              f"{'tape s':>7} {'inlined s':>9} {'ratio':>6} | {'hits':>6} {'differ':>6}")


def _trace_row(r: dict) -> str:
    t = r["trace"]
    a, b = t["tape_new_structure"], t["inlined_new_structure"]
    return (f"{r['n']:>5} | {a['wall_s']:>10.3f} {a['llvm_s']:>7.3f} | {b['wall_s']:>13.3f} {b['llvm_s']:>7.3f} | "
            f"{t['tape_s']:>7.3f} {t['inlined_s']:>9.3f} {t['ratio']:>5.1f}x | {t['hits']:>6} {t['hits_differ']:>6}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, nargs="+", default=[8, 64, 256, 1000])
    ap.add_argument("--points", type=int, default=20, help="log2 of the number of points")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--rays", type=int, default=256, help="rays per side of the first-hit section (0: none)")
    ap.add_argument("--avx2", action="store_true", help="LLVM generates AVX2 code of width 8 (as on AVX2-only CPUs)")
    ap.add_argument("--one", type=int, default=None, help=argparse.SUPPRESS)
    where = ap.add_mutually_exclusive_group()
    where.add_argument("--json", default=None, help="results file (default: benchmarks/output/results.json)")
    where.add_argument("--write-results", action="store_true", help="write the tracked benchmarks/results.json")
    a = ap.parse_args(argv)
    if a.one is not None:
        print(json.dumps(one(a.one, a.points, a.repeats, a.rays, a.avx2)))
        return 0
    m = cpu_info()
    print(f"CPU: {m['model']} ({m['cpus']} cores, {simd_name(m)})"
          f"; code: {'AVX2, width 8 (--avx2)' if a.avx2 else 'the host CPU'}"
          f"; 2^{a.points} points, medians of {a.repeats}")
    print(HEAD)
    res = run(a.n, a.points, a.repeats, a.rays, avx2=a.avx2)
    if a.rays:
        print(f"\nfirst hits of {a.rays}x{a.rays} rays (trace.first_hit), seconds:")
        print(TRACE_HEAD)
        for r in res["rows"]:
            print(_trace_row(r))
    key = "tape_avx2" if a.avx2 else "tape"
    path = write_results({key: res}, results_path(a.json, a.write_results), keep_others=True, own=frozenset((key,)))
    print(f"\nwrote {path}")
    bad = [r["n"] for r in res["rows"] if r["max_abs_diff"] > 1e-5 or r.get("trace", {}).get("hits_differ")]
    if bad:
        print(f"the tape's values or hits differ from the inlined ones at N={bad}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
