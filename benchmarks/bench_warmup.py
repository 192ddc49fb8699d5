"""Pauses after a structural edit in the editor's viewer, with and without the warm-up helper.

    python benchmarks/bench_warmup.py [--n 64 192] [--repeats 2] [--avx2] [--timeout 900]
                                      [--write-results | --json PATH]

For each N and each mode (``warmup``: ``sdfcsg.editor.warmup`` compiles a new structure's inlined
kernels in a helper process; ``in_process``: without it, as ``sdfcsg edit --no-warmup``), one
subprocess with an empty kernel cache drives ``sdfcsg.editor.viewer.Viewer`` (512x384, the
default lights, refinement to 16 spp) on ``bench_perf.make_body(N)`` (N + 1 at most 256: larger
bodies stay on the tape, nothing to warm up). After the first
structure's frames (and, with the helper, its warm-up), each repeat:

* adds a primitive (a new structure), then drags a parameter of it for ``--drag`` seconds (a new
  value every 30 ms, as a slider sends them), then waits for the refined image (and, with the
  helper, for its report);
* records the frames' times (``Frame.render_ms``): ``first_ms``, the edit's first frame;
  ``longest_ms``, the longest frame from the edit to the refined image (a frame that compiles
  kernels in this process is a pause of that length); ``gap_ms``, the longest time between two
  frames shown during the drag; ``final_s``, the edit to the refined image; ``refine_ms``, the
  median refinement pass after the helper's report (the inlined kernels; before it, and without
  the helper under ``auto`` until the compile, the tape's); ``warm_s``, the helper's time.

Medians over ``--repeats``. ``--avx2``: LLVM generates AVX2 code of width 8 in both processes
(``llvm_target.force_avx2``), results under ``"warmup_avx2"``, else ``"warmup"``; in
``benchmarks/output/results.json`` (``--write-results``: the tracked ``benchmarks/results.json``).
Quote the CPU (printed).
"""

from __future__ import annotations

import argparse
import json
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
from bench_perf import cpu_info, cpu_line, fresh_cases, fresh_options, write_section  # noqa: E402  (imports sdfcsg first)

MODES = ("warmup", "in_process")
SIZE = (512, 384)
MAX_SPP = 16
#: The helper of --avx2 runs: the same forced target as the measuring process.
AVX2_HELPER = ("import sys; sys.path.insert(0, {here!r}); import sdfcsg; from llvm_target import force_avx2; "
               "force_avx2(); from sdfcsg.editor.warmup import main; sys.exit(main())")


def one(n: int, mode: str, repeats: int, drag: float, avx2: bool) -> dict:
    """The measurements of one N and mode, in this process (see the module doc)."""
    import threading
    import time

    import numpy as np

    import sdfcsg as sc

    if avx2:
        from llvm_target import force_avx2

        force_avx2()
    from bench_perf import make_body

    from sdfcsg.editor.viewer import Viewer
    from sdfcsg.editor.warmup import Warmup

    frames, cond = [], threading.Condition()

    def on_frame(f):
        with cond:
            frames.append((time.perf_counter(), f))
            cond.notify_all()
        v.ack(f.id)

    def wait(pred, start, timeout=1800):
        with cond:
            ok = cond.wait_for(lambda: any(pred(f) for _, f in frames[start:]), timeout=timeout)
        if not ok:
            raise RuntimeError(f"no such frame in {timeout} s")

    def plain(x):
        a = np.asarray(x, dtype=np.float64).ravel()
        return float(a[0]) if a.size == 1 else a.tolist()

    v = Viewer(on_frame, resolution=SIZE, max_spp=MAX_SPP)
    if mode == "warmup":
        v.warmup = Warmup(command=[sys.executable, "-c", AVX2_HELPER.format(here=HERE)] if avx2 else None)
    body = make_body(n)
    lo, hi = (np.asarray(b, dtype=np.float64) for b in body.bounds())
    rng = np.random.default_rng(5)
    version = 1

    def show(b):
        nonlocal version
        doc = sc.scene_to_dict(sc.Scene(b))
        values = v.job(lambda: {k: plain(x) for k, x in sc.scene_from_dict(doc).body.params().items()}).result()
        with cond:
            start = len(frames)
        t0 = time.perf_counter()
        v.submit(doc, version, version, values)
        return doc, values, start, t0

    doc, values, start, _ = show(body)
    wait(lambda f: f.final, start)
    warm0 = v.warm_ready(timeout=1800) if mode == "warmup" else None
    runs = []
    for r in range(repeats):
        version += 1
        p = rng.uniform(lo + 0.25 * (hi - lo), hi - 0.25 * (hi - lo))
        s = 0.05 * float(np.min(hi - lo))
        edited = body | sc.sphere(s, center=tuple(float(x) for x in p), name=f"added{r}")
        doc, values, start, t0 = show(edited)
        structure = version
        wait(lambda f, ver=version: f.version == ver, start)
        key = f"added{r}.radius"
        t_drag = time.perf_counter()
        k = 0
        while time.perf_counter() - t_drag < drag:  # a drag: a new value every 30 ms
            k += 1
            version += 1
            values = dict(values)
            values[key] = s * (1.0 + 0.3 * np.sin(0.2 * k))
            v.submit(doc, version, structure, values)
            time.sleep(0.03)
        t_end = time.perf_counter()
        warm = v.warm_ready(timeout=1800) if mode == "warmup" else None
        wait(lambda f, ver=version: f.version == ver and f.final, start)
        with cond:
            got = frames[start:]
        t_final = next(t for t, f in got if f.version == version and f.final)
        times = [t for t, _ in got]
        during = [t for t in times if t_drag <= t <= t_end]
        gaps = np.diff([t_drag] + during + [t_end]) if during else [t_end - t_drag]
        # One more value once the helper has reported: its refinement passes (the kernels now used).
        version += 1
        values = dict(values)
        values[key] = 1.1 * s
        with cond:
            settle = len(frames)
        v.submit(doc, version, structure, values)
        wait(lambda f, ver=version: f.version == ver and f.final, settle)
        with cond:
            passes = [f.render_ms for _, f in frames[settle:] if f.spp > 1]
        runs.append({"first_ms": got[0][1].render_ms, "longest_ms": max(f.render_ms for _, f in got),
                     "longest_frames": sorted(((f.render_ms, f.spp) for _, f in got), reverse=True)[:4],
                     "gap_ms": 1e3 * float(np.max(gaps)), "frames_in_drag": len(during),
                     "final_s": t_final - t0, "refine_ms": float(np.median(passes)) if passes else None,
                     "warm": warm, "warm_s": list(v.warmup.seconds.values())[-1] if warm else None})
    errors = [f.error for _, f in frames if f.error]
    v.close()
    out = {"n": n, "mode": mode, "first_warm": warm0, "runs": runs, "errors": errors}
    for key in ("first_ms", "longest_ms", "gap_ms", "final_s", "refine_ms", "warm_s"):
        vals = [x[key] for x in runs if x[key] is not None]
        out[key] = float(np.median(vals)) if vals else None
    return out


def run(ns, repeats: int, drag: float, timeout: float, avx2: bool, log=print) -> dict:
    cases = [({"n": n, "mode": mode}, ["--one", n, mode, "--repeats", repeats, "--drag", drag] + (["--avx2"] * avx2))
             for n in ns for mode in MODES]
    return {"method": __doc__.split("\n\n")[1].strip(), "machine": cpu_info(),
            "code": "AVX2, width 8" if avx2 else "host", "size": list(SIZE), "max_spp": MAX_SPP,
            "repeats": repeats, "drag_s": drag, "rows": fresh_cases(__file__, cases, timeout, _row, log)}


HEAD = (f"{'N':>5} {'mode':>10} | {'first ms':>8} {'longest ms':>10} {'drag gap ms':>11} {'final s':>7} "
        f"{'refine ms':>9} {'helper s':>8}")


def _fmt(x, spec):
    return format(x, spec) if x is not None else format("-", spec.split(".")[0].rstrip("f") or "")


def _row(r: dict) -> str:
    return (f"{r['n']:>5} {r['mode']:>10} | {_fmt(r['first_ms'], '>8.0f')} {_fmt(r['longest_ms'], '>10.0f')} "
            f"{_fmt(r['gap_ms'], '>11.0f')} {_fmt(r['final_s'], '>7.2f')} {_fmt(r['refine_ms'], '>9.0f')} "
            f"{_fmt(r['warm_s'], '>8.2f')}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, nargs="+", default=[64, 192])
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--drag", type=float, default=3.0, help="seconds of parameter drag after each structural edit")
    fresh_options(ap, timeout=900.0)
    a = ap.parse_args(argv)
    if a.one is not None:
        print(json.dumps(one(int(a.one[0]), a.one[1], a.repeats, a.drag, a.avx2)))
        return 0
    print(f"{cpu_line(a.avx2)}; {SIZE[0]}x{SIZE[1]}, refined to {MAX_SPP} spp, medians of {a.repeats}")
    print(HEAD)
    res = run(a.n, a.repeats, a.drag, a.timeout, a.avx2)
    path = write_section("warmup", res, a)
    print(f"\nwrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
