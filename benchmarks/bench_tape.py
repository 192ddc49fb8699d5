"""The structure-independent evaluators (plain tape, grid tape) against the inlined ones.

``sdfcsg.program.tape.TapeProgram`` runs every instruction at every point,
``sdfcsg.program.tape_grid.GridTapeProgram`` those of the items near it (a grid's cell).

    python benchmarks/bench_tape.py [--n 8 64 256 1000] [--points 20] [--repeats 7] [--rays 256]
                                    [--tape-max 2000] [--avx2] [--write-results | --json PATH]

For each N, one subprocess with an empty kernel cache (``DRJIT_CACHE_DIR`` a fresh folder) on
``bench_perf.make_body(N)`` (hard unions and differences of spheres, boxes and cylinders):

* ``tape build``, ``grid build``: the tree compiled to the buffers in Python (``TapeProgram(body)``;
  ``GridTapeProgram(body)``: its items' segments and the grid's cells, default margin), medians;
* first evaluation of a *new structure*, wall time and LLVM time (Dr.Jit's kernel history,
  ``backend_time``): for the tapes, once as the process's very first evaluation of that kind (its
  kernel compiles, once for every tree) and once for a new structure after another tree
  (``make_body(N, seed=1)``) ran (the kernel is reused: no compile); for the inlined evaluator
  (``body.distance``), the new structure's first evaluation (it compiles);
* evaluation time at ``2^points`` points uniform in the bounds box (medians of ``--repeats``,
  timed in turns): the inlined evaluator, the inlined pruned one
  (``sdfcsg.program.accel.tracing_sdf``), the plain tape and the grid tape, and the ratios to
  the inlined one (above ``--tape-max`` primitives, the grid tape only: the inlined kernels
  take minutes to compile there, the plain tape seconds per evaluation); the plain tape's values
  are checked equal to the inlined ones, the grid tape's equal where they are below its margin
  and at most the inlined ones elsewhere;
* the tracer's first hits (``trace.first_hit``: the march and its surface test, the kernel that
  inlines the SDF more than once) of ``--rays`` x ``--rays`` parallel rays through the body's box:
  the new structure's first run for the plain program and the tapes (the tapes' kernels compiled
  on another tree before), the run time after (medians) of the plain program, the pruned one,
  the tapes, the hits compared with the plain program's (the plain tape's must be the same; the
  grid tape's and the pruned evaluator's, lower bounds, march to other stops: a few grazing rays
  differ).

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
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
from bench_perf import cpu_info, fresh_process, simd_name, write_section  # noqa: E402  (imports sdfcsg first)


def one(n: int, points: int, repeats: int, rays: int = 0, avx2: bool = False, tape_max: int = 2000) -> dict:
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
        return _one(n, points, repeats, rays, n <= tape_max)
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, was)


def _measure(f):
    """``(f(), {wall_s, llvm_s, kernels})`` of a run of ``f`` that finishes its work."""
    import drjit as dr
    from bench_perf import kernels_of, llvm_seconds

    dr.eval()
    dr.sync_thread()
    v, wall, ks = kernels_of(f)
    return v, {"wall_s": wall, "llvm_s": llvm_seconds(ks), "kernels": len(ks)}


def _median_build(make, repeats: int = 5):
    """``(the last program, median seconds)`` of ``repeats`` builds."""
    import numpy as np

    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        prog = make()
        ts.append(time.perf_counter() - t0)
    return prog, float(np.median(ts))


def _one(n: int, points: int, repeats: int, rays: int, full: bool) -> dict:
    import numpy as np

    from sdfcsg.backend import Array3f
    from sdfcsg.program.accel import tracing_sdf
    from sdfcsg.program.tape import TapeProgram
    from sdfcsg.program.tape_grid import GridTapeProgram

    sys.path.insert(0, HERE)
    from bench_perf import _finish, count_primitives, make_body, timed_turns

    def values(f):
        def go():
            v = f(p)
            _finish(v)
            return np.asarray(v)
        return go

    body = make_body(n)
    other = make_body(n, seed=1)
    lo, hi = body.bounds()
    P = np.random.default_rng(1).uniform(lo, hi, size=(1 << points, 3)).astype(np.float32)
    p = Array3f(P.T.copy())
    _finish(p)
    out = {"n": n, "primitives": count_primitives(body)}
    prog, out["tape_build_s"] = _median_build(lambda: TapeProgram(body))
    out["instructions"] = len(prog.tape)
    grid, out["grid_build_s"] = _median_build(lambda: GridTapeProgram(body))
    out["grid"] = {"margin": grid.margin, "dims": list(grid.dims), "cells": grid.cells,
                   "instructions": grid.instructions}
    # Each tape's very first evaluation (its kernel compiles) on another structure, then the
    # new structure's (build included).
    firsts = {}
    for name, cls in (("tape", TapeProgram), ("grid", GridTapeProgram))[0 if full else 1:]:
        _, out[f"{name}_first_ever"] = _measure(lambda cls=cls: values(cls(other))())
        firsts[name], out[f"{name}_new_structure"] = _measure(lambda cls=cls: values(cls(body))())
    fns = [lambda: _finish(grid(p))]
    if full:
        v_inl, out["inlined_new_structure"] = _measure(values(body.distance))
        out["max_abs_diff"] = float(np.max(np.abs(firsts["tape"] - v_inl)))
        below = v_inl < grid.margin
        out["grid_max_abs_diff_below_margin"] = float(np.max(np.abs(firsts["grid"] - v_inl)[below], initial=0.0))
        out["grid_above_exact"] = int(np.sum(firsts["grid"] > v_inl + 1e-6 * np.maximum(1.0, np.abs(v_inl))))
        pruned = tracing_sdf(body)
        _finish(pruned(p))
        fns += [lambda: _finish(body.distance(p)), lambda: _finish(pruned(p)), lambda: _finish(prog(p))]
    ts = timed_turns(fns, repeats, 1) + [None] * 3
    out["grid_eval_s"], out["inlined_eval_s"], out["pruned_eval_s"], out["tape_eval_s"] = ts[:4]
    out["eval_ratio"] = ts[3] / ts[1] if full else None
    out["grid_eval_ratio"] = ts[0] / ts[1] if full else None
    if rays:
        out["trace"] = _trace(body, other, rays, repeats, full)
    return out


def _trace(body, other, rays: int, repeats: int, full: bool = True) -> dict:
    """The tracer's first hits (``trace.first_hit``, the march and its surface test) of
    ``rays x rays`` parallel rays through the body's box, with the tapes, the plain (inlined)
    program and the pruned one (``full``; else the grid tape only): the new structure's first run
    (after the tapes' kernels compiled on ``other``), the run time after (medians), the hits
    compared with the plain program's."""
    import numpy as np
    from bench_perf import _finish, timed_turns

    from sdfcsg.backend import Array3f, Float
    from sdfcsg.program.accel import tracing_sdf
    from sdfcsg.program.program import PlainProgram
    from sdfcsg.program.tape import TapeProgram
    from sdfcsg.program.tape_grid import GridTapeProgram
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
    kinds = (("tape", TapeProgram), ("grid", GridTapeProgram)) if full else (("grid", GridTapeProgram),)
    got = {}
    for name, cls in kinds:
        hits(cls(other))  # (the tape's trace kernels compile here)
        got[name], out[f"{name}_new_structure"] = _measure(lambda cls=cls: hits(cls(body)))
    progs = {"grid": GridTapeProgram(body)}
    if full:
        plain_hits, out["inlined_new_structure"] = _measure(lambda: hits(PlainProgram(body)))
        out["hits"] = int(plain_hits.sum())
        for name in got:
            out[f"{name}_hits_differ"] = int(np.sum(got[name] != plain_hits))
        progs.update(inlined=PlainProgram(body), pruned=tracing_sdf(body), tape=TapeProgram(body))
        # (a lower bound's march stops elsewhere than the exact one's: a few grazing rays'
        # hit tests come out otherwise, for the inlined pruned evaluator too)
        out["pruned_hits_differ"] = int(np.sum(hits(progs["pruned"]) != plain_hits))
    else:
        out["hits"] = int(got["grid"].sum())
    ts = timed_turns([lambda pr=pr: hits(pr) for pr in progs.values()], max(1, repeats // 2), 1)
    for name in ("grid", "inlined", "pruned", "tape"):
        out[f"{name}_s"] = None
    for name, t in zip(progs, ts):
        out[f"{name}_s"] = t
    out["hits_differ"] = out.get("tape_hits_differ")
    out["ratio"] = out["tape_s"] / out["inlined_s"] if full else None
    out["grid_ratio"] = out["grid_s"] / out["inlined_s"] if full else None
    return out


def run(ns, points: int, repeats: int, rays: int = 0, log=print, avx2: bool = False, tape_max: int = 2000) -> dict:
    rows = []
    for n in ns:
        args = ["--one", n, "--points", points, "--repeats", repeats, "--rays", rays, "--tape-max", tape_max]
        try:
            rows.append(fresh_process(__file__, args + (["--avx2"] if avx2 else [])))
        except RuntimeError as e:
            raise SystemExit(f"N={n}: the measuring process failed:\n{e}") from None
        log(_row(rows[-1]))
    return {"method": __doc__.split("\n\n")[3].strip(), "machine": cpu_info(),
            "code": "AVX2, width 8" if avx2 else "host", "points": 1 << points, "repeats": repeats,
            "rays": rays * rays, "tape_max": tape_max, "rows": rows}



HEAD = (f"{'N':>5} {'instr':>6} {'grid':>12} {'cells':>6} {'g.instr':>8} | build ms {'tape':>6} {'grid':>7} | "
        f"first ever s {'tape':>6} {'grid':>6} | new structure s {'tape':>6} {'grid':>6} {'inl':>6} "
        f"{'inl llvm':>8} | eval ms {'inl':>7} {'pruned':>7} {'tape':>7} {'grid':>7} | grid/inl")


def _v(x, fmt: str, scale: float = 1.0) -> str:
    """``x`` (times ``scale``) as ``fmt``, or a dash of its width where it was not measured."""
    width = fmt.split(".")[0].lstrip(">").rstrip("d") or "1"
    return format(scale * x if scale != 1.0 else x, fmt) if x is not None else format("-", f">{width}")


def _row(r: dict) -> str:
    g, w = r["grid"], lambda k: (r.get(k) or {}).get("wall_s")
    dims = "x".join(str(d) for d in g["dims"])
    return (f"{r['n']:>5} {r['instructions']:>6} {dims:>12} {g['cells']:>6} {g['instructions']:>8} | "
            f"{'':8} {1e3 * r['tape_build_s']:>6.2f} {1e3 * r['grid_build_s']:>7.2f} | "
            f"{'':12} {_v(w('tape_first_ever'), '>6.3f')} {_v(w('grid_first_ever'), '>6.3f')} | "
            f"{'':15} {_v(w('tape_new_structure'), '>6.3f')} {_v(w('grid_new_structure'), '>6.3f')} "
            f"{_v(w('inlined_new_structure'), '>6.3f')} "
            f"{_v((r.get('inlined_new_structure') or {}).get('llvm_s'), '>8.3f')} | "
            f"{'':7} {_v(r['inlined_eval_s'], '>7.1f', 1e3)} {_v(r['pruned_eval_s'], '>7.1f', 1e3)} "
            f"{_v(r['tape_eval_s'], '>7.1f', 1e3)} {_v(r['grid_eval_s'], '>7.1f', 1e3)} | "
            f"{_v(r['grid_eval_ratio'], '>7.2f')}x")


TRACE_HEAD = (f"{'N':>5} | new structure s {'tape':>6} {'grid':>6} {'inl':>6} | "
              f"{'inlined s':>9} {'pruned s':>8} {'tape s':>7} {'grid s':>7} {'grid/inl':>8} | "
              f"{'hits':>6} {'differ tape':>11} {'grid':>5} {'pruned':>6}")


def _trace_row(r: dict) -> str:
    t = r["trace"]

    def w(k):
        return (t.get(k) or {}).get("wall_s")

    return (f"{r['n']:>5} | {'':15} {_v(w('tape_new_structure'), '>6.3f')} {_v(w('grid_new_structure'), '>6.3f')} "
            f"{_v(w('inlined_new_structure'), '>6.3f')} | {_v(t['inlined_s'], '>9.3f')} "
            f"{_v(t['pruned_s'], '>8.3f')} {_v(t['tape_s'], '>7.3f')} {t['grid_s']:>7.3f} "
            f"{_v(t['grid_ratio'], '>7.2f')}x | {t['hits']:>6} {_v(t.get('tape_hits_differ'), '>11d')} "
            f"{_v(t.get('grid_hits_differ'), '>5d')} {_v(t.get('pruned_hits_differ'), '>6d')}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, nargs="+", default=[8, 64, 256, 1000])
    ap.add_argument("--points", type=int, default=20, help="log2 of the number of points")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--rays", type=int, default=256, help="rays per side of the first-hit section (0: none)")
    ap.add_argument("--tape-max", type=int, default=2000,
                    help="largest N that measures the plain tape and the inlined evaluators (above: the grid tape)")
    ap.add_argument("--avx2", action="store_true", help="LLVM generates AVX2 code of width 8 (as on AVX2-only CPUs)")
    ap.add_argument("--one", type=int, default=None, help=argparse.SUPPRESS)
    where = ap.add_mutually_exclusive_group()
    where.add_argument("--json", default=None, help="results file (default: benchmarks/output/results.json)")
    where.add_argument("--write-results", action="store_true", help="write the tracked benchmarks/results.json")
    a = ap.parse_args(argv)
    if a.one is not None:
        print(json.dumps(one(a.one, a.points, a.repeats, a.rays, a.avx2, a.tape_max)))
        return 0
    m = cpu_info()
    print(f"CPU: {m['model']} ({m['cpus']} cores, {simd_name(m)})"
          f"; code: {'AVX2, width 8 (--avx2)' if a.avx2 else 'the host CPU'}"
          f"; 2^{a.points} points, medians of {a.repeats}")
    print(HEAD)
    res = run(a.n, a.points, a.repeats, a.rays, avx2=a.avx2, tape_max=a.tape_max)
    if a.rays:
        print(f"\nfirst hits of {a.rays}x{a.rays} rays (trace.first_hit), seconds:")
        print(TRACE_HEAD)
        for r in res["rows"]:
            print(_trace_row(r))
    path = write_section("tape", res, a)
    print(f"\nwrote {path}")
    bad = [r["n"] for r in res["rows"] if (r.get("max_abs_diff") or 0) > 1e-5
           or (r.get("grid_max_abs_diff_below_margin") or 0) > 1e-5 or r.get("grid_above_exact")
           or r.get("trace", {}).get("hits_differ")]
    if bad:
        print(f"the tapes' values or hits differ from the inlined ones at N={bad}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
