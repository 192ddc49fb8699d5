"""``sdfcsg.render`` in a loop: a new body each call (the same structure), against
``sdfcsg.frozen.render_frame`` on a scene loaded once, side by side in one run.

    python benchmarks/bench_render_loop.py [--n 64] [--res 512] [--repeats 15] [--quick] [--json PATH]
                                           [--avx2] [--skip moved]

A new user renders with the one-call API, building the body afresh every frame. ``sc.render``
keeps loaded scenes by structure and settings (``sdfcsg.render.SCENE_CACHE``) and writes the new
body's values into the kept one, so the frame recorded for the first body is replayed. Depth
frames (``aov="depth"``), 1 spp, ``bench_perf.make_body(n)`` and its camera and light; medians:

* ``render_frame``: ``sdfcsg.frozen.render_frame`` of one loaded scene, evaluated (the target);
* ``render_loaded``: the same plus the numpy image ``sc.render`` returns;
Each kind runs as a loop of its own (one kind after the other: kinds of the same structure share
the cache's entry), timed in turns with ``render_frame``; its ratio is to the ``render_frame``
median of its own turns.

* ``same``: ``sc.render`` of a new ``make_body(n)`` each call (equal values, new variables);
* ``recolor``: ``sc.render`` of new bodies with other values each call (albedos and the carved
  parts' sizes: the body's bounds and pruning hierarchy stay, so the kept scene is used);
* ``moved``: ``sc.render`` of new bodies moved a little each call (new bounds: the cache loads a
  scene for each, as without it);
* ``off``: ``same`` with the cache off (``SCENE_CACHE.size = 0``), today's cost of the call;
* ``edited``: ``render_frame`` (and the numpy image) of a loaded scene whose body was given the
  ``recolor`` values by ``set_params`` before the call (untimed): the floor of a frame with new
  values, which recomputes bounds and pruning boxes in Python.

Bodies are built before the timed calls. Every image of the cached paths is checked against a
fresh render of the same body (bit for bit) after the timing. Prints the ratios to
``render_frame`` and the CPU (AVX-512 or not, cores). ``--avx2`` has LLVM generate AVX2 code of
width 8 (``jit_llvm_set_target`` through ctypes), as on the AVX2-only machines of issue 21.

Results go to ``benchmarks/output/results.json`` under ``"render_loop"`` (``--write-results``:
the tracked ``benchmarks/results.json``, other keys kept; ``--avx2``: under ``"render_loop_avx2"``).
Under load from other processes the ratios grow: quote a quiet run.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

# isort: off
import sdfcsg as sc  # noqa: E402  (first: picks libLLVM before drjit/mitsuba load)
import drjit as dr  # noqa: E402
# isort: on

from bench_perf import CAMERA, LIGHT, cpu_info, make_body, simd_name, write_section  # noqa: E402

from sdfcsg.frozen import render_frame  # noqa: E402
from sdfcsg.render import SCENE_CACHE, load_dict, scene_dict  # noqa: E402


def variants(n: int, count: int, kind: str) -> list:
    """``count`` new bodies of ``make_body(n)``'s structure: ``same`` values, ``recolor`` (other
    albedos, carved parts resized) or ``moved`` (every primitive shifted)."""
    out = []
    for i in range(count):
        b = make_body(n)
        if kind == "same":
            out.append(b)
            continue
        p, new = b.params(), {}
        rng = np.random.default_rng(i)
        for key, v in p.items():
            if kind == "recolor" and key.endswith(".albedo"):
                new[key] = tuple(rng.uniform(0.2, 0.9, 3))
            elif kind == "moved" and key.endswith(".center"):
                new[key] = tuple(np.asarray(v, dtype=np.float64).ravel() + 1e-3 * (i + 1))
        if kind == "recolor":
            for node in b.walk():
                if node.type_name == "difference":
                    cut = node.children[1]
                    ck = next(k for k, m in b.node_keys().items() if m is cut)
                    for pname in cut.own_params():
                        if pname in ("radius", "size"):
                            new[f"{ck}.{pname}"] = np.asarray(cut.value(pname)) * rng.uniform(0.8, 1.0)
        out.append(b.copy(new))
    return out


def run(n: int = 64, res: int = 512, repeats: int = 15, warmup: int = 2, log=print, skip=(), avx2=False) -> dict:
    kw = dict(camera=CAMERA, resolution=(res, res), spp=1, aov="depth", lights=[LIGHT])
    count = repeats + warmup
    bodies = {k: variants(n, count, k) for k in ("same", "recolor", "moved") if k not in skip}
    bodies["off"] = variants(n, count, "same")

    def loaded_scene(body):
        return load_dict(scene_dict(body, integrator={"shading": False}, **kw))

    loaded = loaded_scene(make_body(n))
    edited_body = make_body(n)
    edited = loaded_scene(edited_body)
    SCENE_CACHE.clear()
    got = {k: [] for k in bodies}

    def frame(scene):
        img = render_frame(scene, spp=1, seed=0)
        dr.eval(img)
        dr.sync_thread()

    def frame_numpy(scene):
        return np.asarray(render_frame(scene, spp=1, seed=0))[..., 3:4].copy()

    def call(kind, i):
        size = SCENE_CACHE.size
        if kind == "off":
            SCENE_CACHE.size = 0
        try:
            got[kind].append(sc.render(bodies[kind][i], **kw))
        finally:
            SCENE_CACHE.size = size

    def edit(i):  # (untimed) the loaded scene's own body takes the recolor values
        edited_body.set_params(bodies["recolor"][i].params())

    # One loop per kind (as a user runs one), each timed in turns with render_frame.
    blocks = {k: (None, lambda i, k=k: call(k, i)) for k in bodies}
    if "recolor" in bodies:
        blocks["edited"] = (edit, lambda i: frame_numpy(edited))
    times, med = {"render_frame": [], "render_loaded": []}, {}
    for kind, (before, f) in blocks.items():
        paths = {"render_frame": lambda i: frame(loaded), "render_loaded": lambda i: frame_numpy(loaded), kind: f}
        ts = {k: [] for k in paths}
        for i in range(count):
            for k, g in paths.items():
                if k == kind and before is not None:
                    before(i)
                t0 = time.perf_counter()
                g(i)
                if i >= warmup:
                    ts[k].append(time.perf_counter() - t0)
        times["render_frame"] += ts["render_frame"]
        times["render_loaded"] += ts["render_loaded"]
        med[kind] = float(np.median(ts[kind]))
        med[f"render_frame ({kind})"] = float(np.median(ts["render_frame"]))
    med["render_frame"] = float(np.median(times["render_frame"]))
    med["render_loaded"] = float(np.median(times["render_loaded"]))
    info = SCENE_CACHE.info()
    # Cached images against fresh renders of the same bodies (the cache off).
    SCENE_CACHE.size, size = 0, SCENE_CACHE.size
    try:
        same = all(np.array_equal(img, sc.render(b, **kw)) for k in ("same", "recolor", "moved") if k in bodies
                   for img, b in list(zip(got[k], bodies[k]))[warmup::max(1, repeats // 3)])
    finally:
        SCENE_CACHE.size = size
    ratio = {k: med[k] / med[f"render_frame ({k})" if k in blocks else "render_frame"]
             for k in ("render_frame", "render_loaded", *blocks)}
    m = cpu_info()
    out = {"n": n, "res": res, "repeats": repeats, "machine": m, "code": "AVX2, width 8" if avx2 else "host",
           "median_s": med, "ratio_to_render_frame": ratio,
           "recolor_to_edited": med["recolor"] / med["edited"] if "edited" in med else None, "cache": info,
           "bit_identical": same}
    log(f"N={n} {res}x{res} depth, 1 spp, medians of {repeats}; CPU: {m['model']} ({m['cpus']} cores, "
        f"{simd_name(m)}); code: {out['code']}")
    for k in ratio:
        own = f" (render_frame in its turns: {1e3 * med[f'render_frame ({k})']:.2f} ms)" if k in blocks else ""
        log(f"  {k:14s} {1e3 * med[k]:8.2f} ms   {ratio[k]:5.2f}x render_frame{own}")
    if out["recolor_to_edited"] is not None:
        log(f"  recolor / edited (new values in a loaded scene): {out['recolor_to_edited']:.2f}x")
    log(f"  cache: {info}; cached images equal to fresh renders: {same}")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=64)
    ap.add_argument("--res", type=int, default=512)
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--quick", action="store_true", help="N=8, 128x128, 5 repeats")
    ap.add_argument("--avx2", action="store_true", help="generate AVX2 code of width 8 (as on AVX2-only CPUs); use "
                    "a fresh DRJIT_CACHE_DIR, or kernels cached for the host's target may be replayed")
    ap.add_argument("--skip", default="", help="comma-separated kinds to leave out (e.g. moved: a compile per body)")
    where = ap.add_mutually_exclusive_group()
    where.add_argument("--json", default=None, help="results file (default: benchmarks/output/results.json)")
    where.add_argument("--write-results", action="store_true", help="write the tracked benchmarks/results.json")
    a = ap.parse_args(argv)
    if a.avx2:
        from llvm_target import force_avx2

        force_avx2()
    skip = tuple(x for x in a.skip.split(",") if x)
    res = run(8, 128, 5, skip=skip, avx2=a.avx2) if a.quick else run(a.n, a.res, a.repeats, skip=skip, avx2=a.avx2)
    path = write_section("render_loop", res, a)
    print(f"wrote {path}")
    return 0 if res["bit_identical"] else 1


if __name__ == "__main__":
    sys.exit(main())
