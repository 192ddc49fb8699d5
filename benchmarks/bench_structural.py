"""Structural edit to the finished frame: the tape evaluator against the inlined kernels.

    python benchmarks/bench_structural.py [--n 64 1024] [--size 512] [--repeats 3] [--avx2]
                                          [--timeout 300] [--write-results | --json PATH]

For each N and each ``evaluator`` ("tape", "inlined"; the sdfcsg integrator's property), one
subprocess with an empty kernel cache (``DRJIT_CACHE_DIR`` a fresh folder) on
``bench_perf.make_body(N)``, as the editor renders (``sc.EditView`` of a loaded scene, 1 spp,
``--size`` squared pixels, the default lights, a camera with fixed clip planes):

* ``warm``: the first frame of the body (for the tape: its kernels compile, once for every tree);
* ``edit``: a primitive added (a small sphere inside the body's bounds, another one each
  repeat: a new structure each time), the new scene loaded and its first frame finished (image
  read back), the editor's path after a structural edit; wall time, LLVM time (Dr.Jit's kernel
  history, ``backend_time``) and the kernels compiled (not in the in-memory cache), medians;
* ``second``: the edited scene's next full frame (``EditView.reset()``, a replay), median.

Results go to ``benchmarks/output/results.json`` under ``"structural"`` (``--write-results``:
the tracked ``benchmarks/results.json``, other keys kept; ``--avx2``: LLVM generates AVX2 code of
width 8, ``llvm_target.force_avx2``, results under ``"structural_avx2"``). A process that runs
past ``--timeout`` seconds is recorded as such (the inlined kernels of large N compile for minutes).
Quote the CPU (printed).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
from bench_perf import cpu_info, cpu_line, fresh_cases, fresh_options, write_section  # noqa: E402  (imports sdfcsg first)

EVALUATORS = ("tape", "inlined")


def one(n: int, evaluator: str, size: int, repeats: int, avx2: bool = False) -> dict:
    """The measurements of one N and evaluator (run in a process of its own, empty kernel cache)."""
    # isort: off
    import sdfcsg as sc  # (first: picks libLLVM before drjit loads)
    import mitsuba as mi
    import numpy as np
    # isort: on
    from bench_perf import make_body

    from sdfcsg.render import scene_dict

    if avx2:
        from llvm_target import force_avx2

        force_avx2()
    body = make_body(n)
    lo, hi = (np.asarray(b, dtype=np.float64) for b in body.bounds())
    c, r = 0.5 * (lo + hi), float(np.linalg.norm(hi - lo))
    cam = sc.Camera(origin=tuple(c + np.array([0.3, -1.2, 0.5]) * r), target=tuple(c), up=(0, 0, 1), fov=40,
                    near_clip=0.01 * r, far_clip=10.0 * r)
    integ = {"evaluator": evaluator}

    def frame(b):
        """``(view, image)`` of a new scene of ``b``: loaded, its first frame finished."""
        scene = mi.load_dict(scene_dict(b, camera=cam, resolution=(size, size), spp=1, integrator=integ))
        view = sc.EditView(scene)
        img = np.asarray(view.render())
        return view, img

    def measured(f):
        """``(f(), wall s, LLVM s, kernels compiled)``."""
        from bench_perf import kernels_of, llvm_seconds

        v, wall, ks = kernels_of(f)
        return v, wall, llvm_seconds(ks), sum(not k["cache_hit"] for k in ks)

    _, wall, llvm, k = measured(lambda: frame(body))
    out = {"n": n, "evaluator": evaluator, "size": size, "warm": {"wall_s": wall, "llvm_s": llvm, "compiled": k}}
    rng = np.random.default_rng(7)
    edits, seconds = [], []
    for _ in range(repeats):
        p = rng.uniform(lo + 0.25 * (hi - lo), hi - 0.25 * (hi - lo))
        s = 0.05 * float(np.min(hi - lo))

        def edit(p=p, s=s):
            return frame(body | sc.sphere(s, center=tuple(float(x) for x in p)))
        (view, _), wall, llvm, k = measured(edit)
        edits.append({"wall_s": wall, "llvm_s": llvm, "compiled": k})
        for _ in range(2):
            view.reset()
            t0 = time.perf_counter()
            np.asarray(view.render())
            seconds.append(time.perf_counter() - t0)
    out["edits"] = edits
    out["edit"] = {key: float(np.median([e[key] for e in edits])) for key in ("wall_s", "llvm_s", "compiled")}
    out["second_s"] = float(np.median(seconds))
    return out


def run(ns, size: int, repeats: int, timeout: float, avx2: bool = False, log=print) -> dict:
    cases = [({"n": n, "evaluator": ev, "size": size},
              ["--one", n, ev, "--size", size, "--repeats", repeats] + (["--avx2"] if avx2 else []))
             for n in ns for ev in EVALUATORS]
    return {"method": __doc__.split("\n\n")[1].strip(), "machine": cpu_info(),
            "code": "AVX2, width 8" if avx2 else "host", "size": size, "repeats": repeats,
            "rows": fresh_cases(__file__, cases, timeout, _row, log)}


HEAD = (f"{'N':>5} {'evaluator':>8} | {'warm s':>7} {'llvm s':>7} | {'edit->frame s':>13} {'llvm s':>7} "
        f"{'compiled':>8} | {'second frame s':>14}")


def _row(r: dict) -> str:
    w, e = r["warm"], r["edit"]
    return (f"{r['n']:>5} {r['evaluator']:>8} | {w['wall_s']:>7.3f} {w['llvm_s']:>7.3f} | {e['wall_s']:>13.3f} "
            f"{e['llvm_s']:>7.3f} {e['compiled']:>8.0f} | {r['second_s']:>14.3f}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, nargs="+", default=[64, 1024])
    ap.add_argument("--size", type=int, default=512, help="frame width and height")
    ap.add_argument("--repeats", type=int, default=3)
    fresh_options(ap, timeout=300.0)
    a = ap.parse_args(argv)
    if a.one is not None:
        print(json.dumps(one(int(a.one[0]), a.one[1], a.size, a.repeats, a.avx2)))
        return 0
    print(f"{cpu_line(a.avx2)}; {a.size}x{a.size}, 1 spp, EditView frames, medians of {a.repeats}")
    print(HEAD)
    res = run(a.n, a.size, a.repeats, a.timeout, avx2=a.avx2)
    path = write_section("structural", res, a)
    print(f"\nwrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
