"""Large bodies: depth frames of ``bench_perf.make_body(N)`` against Mitsuba's ray tracing of the
exact mesh, first frame from the body's construction on an empty kernel cache, and memory.

    python benchmarks/bench_large.py [--n 64 1024 10000] [--res 512] [--repeats 7]
                                     [--config NAME=JSON ...] [--limit NAME=N] [--timeout 900] [--avx2]
                                     [--json PATH | --write-results]

Each (N, configuration) runs in a subprocess of its own with an empty kernel cache
(``DRJIT_CACHE_DIR`` a fresh folder), so the first frame includes every compile. A configuration
is a name and the ``sdfcsg`` integrator's extra properties as JSON (default: ``default={}``, the
integrator's defaults); e.g. ``--config inlined='{"evaluator": "inlined"}'``. Per run:

* ``build_s``: ``make_body(N)`` (Python);
* ``first_frame_s``: the first 512x512 depth frame (``shading`` off, as ``sc.render(aov="depth")``)
  from the body's construction: scene loading, tracing, compiling, rendering;
* ``frame_s``: the median of ``--repeats`` later frames (``sdfcsg.frozen.render_frame``);
* ``mesh_s``: the median of Mitsuba's ``aov`` depth frames of the exact mesh (manifold3d
  booleans, ``body.to_manifold``) of the same body, timed in turns with ``frame_s``, and
  ``mesh_build_s`` (once per N, in the first configuration's run);
* ``sdf_peak_rss_mb``: the process's peak resident memory (``ru_maxrss``) after the first frame,
  before the mesh is built; ``peak_rss_mb``: at the end.

A run past ``--timeout`` seconds is killed and recorded as such (``timed_out``: the first frame
took longer). Results go to ``benchmarks/output/results.json`` under ``"large"`` (``--avx2``:
``"large_avx2"``; ``--write-results``: the tracked ``benchmarks/results.json``, other keys kept).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
from bench_perf import cpu_info, fresh_process, simd_name, write_section  # noqa: E402  (imports sdfcsg first)


def one(n: int, res: int, repeats: int, integrator: dict, mesh: bool, avx2: bool) -> dict:
    """The measurements of one (N, configuration), in this process (see the module doc)."""
    import resource
    import time

    # isort: off
    import sdfcsg as sc  # noqa: F401  (first: picks libLLVM before drjit loads)
    import drjit as dr
    # isort: on

    if avx2:
        from llvm_target import force_avx2

        force_avx2()
    from bench_perf import CAMERA, LIGHT, _finish, make_body, mesh_arrays, mesh_frame, mesh_scene, mitsuba, timed_pair

    from sdfcsg.frozen import render_frame
    from sdfcsg.render import scene_dict

    mi = mitsuba()
    t0 = time.perf_counter()
    body = make_body(n)
    t1 = time.perf_counter()
    scene = mi.load_dict(scene_dict(body, camera=CAMERA, resolution=(res, res), spp=1, aov="depth", lights=[LIGHT],
                                    integrator={"shading": False, **integrator}))
    img = render_frame(scene, spp=1, seed=0)
    _finish(img)
    t2 = time.perf_counter()
    out = {"n": n, "build_s": t1 - t0, "first_frame_s": t2 - t1, "first_from_construction_s": t2 - t0}

    def frame(seed=[0]):  # noqa: B006  (a counter: new seeds, the same recording)
        seed[0] += 1
        _finish(render_frame(scene, spp=1, seed=seed[0]))

    out["sdf_peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # (before any mesh)
    if mesh:
        t3 = time.perf_counter()
        V, F = mesh_arrays(body)
        out["mesh_build_s"] = time.perf_counter() - t3
        out["triangles"] = int(len(F))
        m = mesh_scene(V, F, res, "depth")
        out["frame_s"], out["mesh_s"] = timed_pair(frame, lambda: mesh_frame(m), repeats, 2)
        out["ratio_to_mesh"] = out["frame_s"] / out["mesh_s"]
    else:
        import numpy as np

        frame()
        ts = []
        for _ in range(repeats):
            t = time.perf_counter()
            frame()
            ts.append(time.perf_counter() - t)
        out["frame_s"] = float(np.median(ts))
    dr.sync_thread()
    out["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    return out


def run(ns, res: int, repeats: int, configs: dict, timeout: float, avx2: bool = False, log=print,
        limits=None) -> dict:
    rows = []
    limits = limits or {}
    for n in ns:
        for i, (name, integ) in enumerate(configs.items()):
            if name in limits and n > limits[name]:
                rows.append({"n": n, "config": name, "skipped": f"N above --limit {name}={limits[name]}"})
                log(_line(rows[-1]))
                continue
            args = ["--one", n, "--res", res, "--repeats", repeats, "--config", f"{name}={json.dumps(integ)}"]
            args += (["--mesh"] if i == 0 else []) + (["--avx2"] if avx2 else [])
            try:
                row = fresh_process(__file__, args, timeout)
            except RuntimeError as e:
                row = {"n": n, "error": str(e).splitlines()[-1:]}
            except subprocess.TimeoutExpired:
                row = {"n": n, "timed_out": True, "timeout_s": timeout}
            row["config"] = name
            rows.append(row)
            log(_line(row))
    return {"machine": cpu_info(), "code": "AVX2, width 8" if avx2 else "host", "res": res, "repeats": repeats,
            "configs": configs, "rows": rows}


def _line(r: dict) -> str:
    if "skipped" in r:
        return f"N={r['n']:>6} {r['config']:>10}: skipped ({r['skipped']})"
    if r.get("timed_out"):
        return f"N={r['n']:>6} {r['config']:>10}: first frame over {r['timeout_s']:.0f} s (killed)"
    if "error" in r:
        return f"N={r['n']:>6} {r['config']:>10}: failed: {r['error']}"
    mesh = (f"; mesh {1e3 * r['mesh_s']:.1f} ms ({r['ratio_to_mesh']:.2f}x), mesh build {r['mesh_build_s']:.1f} s, "
            f"{r['triangles']:,} triangles") if "mesh_s" in r else ""
    return (f"N={r['n']:>6} {r['config']:>10}: build {r['build_s']:.2f} s, first frame {r['first_frame_s']:.2f} s, "
            f"frame {1e3 * r['frame_s']:.1f} ms{mesh}, peak RSS {r['sdf_peak_rss_mb']:.0f} MB before the mesh, "
            f"{r['peak_rss_mb']:.0f} MB at the end")


def _config(text: str) -> tuple[str, dict]:
    name, sep, js = text.partition("=")
    if not sep or not name:
        raise argparse.ArgumentTypeError(f"--config: expected NAME=JSON, got {text!r}")
    try:
        value = json.loads(js)
    except json.JSONDecodeError as e:
        raise argparse.ArgumentTypeError(f"--config {name}: {e}") from None
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError(f"--config {name}: expected a JSON object of integrator properties")
    return name, value


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, nargs="+", default=[64, 1024, 10000])
    ap.add_argument("--res", type=int, default=512)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--config", type=_config, action="append", default=None, help="NAME=JSON integrator properties")
    ap.add_argument("--timeout", type=float, default=900.0, help="seconds per run before it is killed")
    ap.add_argument("--limit", action="append", default=[], metavar="NAME=N",
                    help="run configuration NAME only up to N primitives (e.g. inlined=1024)")
    ap.add_argument("--avx2", action="store_true", help="LLVM generates AVX2 code of width 8 (as on AVX2-only CPUs)")
    ap.add_argument("--one", type=int, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--mesh", action="store_true", help=argparse.SUPPRESS)
    where = ap.add_mutually_exclusive_group()
    where.add_argument("--json", default=None, help="results file (default: benchmarks/output/results.json)")
    where.add_argument("--write-results", action="store_true", help="write the tracked benchmarks/results.json")
    a = ap.parse_args(argv)
    configs = dict(a.config or [("default", {})])
    if a.one is not None:
        (_, integ), = configs.items()
        print(json.dumps(one(a.one, a.res, a.repeats, integ, a.mesh, a.avx2)))
        return 0
    m = cpu_info()
    code = "AVX2, width 8" if a.avx2 else "the host CPU"
    print(f"CPU: {m['model']} ({m['cpus']} cores, {simd_name(m)}); code: {code}; {a.res}x{a.res} depth, "
          f"medians of {a.repeats}")
    limits = {}
    for text in a.limit:
        name, _, n = text.partition("=")
        if name not in configs or not n.isdigit():
            ap.error(f"--limit: expected NAME=N with NAME one of {', '.join(configs)}, got {text!r}")
        limits[name] = int(n)
    res = run(a.n, a.res, a.repeats, configs, a.timeout, a.avx2, limits=limits)
    path = write_section("large", res, a)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
