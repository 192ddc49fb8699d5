"""Performance of sdfcsg against numpy and the Mitsuba mesh pipeline, measured side by side.

    python benchmarks/bench_perf.py [--quick] [--write-results | --json PATH] [--only eval,render,...]

Scenes are seeded CSG bodies of N primitives (spheres, boxes, cylinders; a union of parts, a quarter
of which carve a smaller primitive out), seen by a fixed camera with one directional light at
512x512, 1 spp. All numbers are medians of repeated runs in one process after warm-up (first-image
times come from fresh subprocesses). Sections (``--only``): eval, render, edit, growth, first, diff.
Targets of the issue are checked at the end; misses print by how much. The results go to
``benchmarks/output/results.json`` (ignored by git); ``--write-results`` updates the tracked
``benchmarks/results.json`` (top-level keys of other benchmarks in it are kept).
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

import numpy as np

# isort: off
import sdfcsg as sc  # first: picks libLLVM before drjit/mitsuba load
import drjit as dr
from sdfcsg.backend import Array3f
# isort: on

from sdfcsg import backend
from sdfcsg.program import accel
from sdfcsg.program.ops import Difference, Intersection, Union
from sdfcsg.program.primitives import Box, Cylinder, Sphere
from sdfcsg.program.transforms import Translate
from sdfcsg.tracer import trace

CAMERA = sc.Camera(origin=(3.2, 2.4, 2.0), target=(0.0, 0.0, 0.0), fov=40.0)
LIGHT = {"type": "directional", "direction": [-0.45, -0.3, -0.84],
         "irradiance": {"type": "rgb", "value": [2.3, 2.2, 2.05]}}
#: Circular segments of the meshes: chord error below half a pixel at 512^2 for every N here.
MESH_SEGMENTS = 48
FULL = {"ns": (1, 8, 64, 256), "res": 512, "points": 1 << 20, "repeats": 7, "warmup": 2,
        "resolutions": (256, 512, 1024), "growth_n": 64, "edit_n": 64, "first_n": 64, "diff_n": 64}
QUICK = {"ns": (1, 8), "res": 128, "points": 1 << 16, "repeats": 3, "warmup": 1,
         "resolutions": (64, 128), "growth_n": 8, "edit_n": 8, "first_n": 8, "diff_n": 8}


# ---------------------------------------------------------------------------------------------
# Scenes
# ---------------------------------------------------------------------------------------------

def make_body(n: int, seed: int = 0) -> sc.Node:
    """A seeded body of ``n`` primitives spread over [-1, 1]^3 (sizes shrink like n^(-1/3)).

    Parts are single primitives or ``a - b`` with a smaller ``b`` near ``a``'s centre; the parts
    are shuffled and joined by a balanced tree of binary unions (so the tree is not spatially
    ordered: the pruned evaluator has to build its own hierarchy).
    """
    if n < 1:
        raise ValueError(f"n: expected >= 1, got {n}")
    rng = np.random.default_rng(seed)
    s = 1.3 / n ** (1 / 3)

    def prim(c, size, kind):
        c = tuple(float(x) for x in c)
        if kind == 0:
            return sc.sphere(0.5 * size, center=c)
        if kind == 1:
            return sc.box(tuple(rng.uniform(0.5, 1.0, 3) * size), center=c)
        return sc.cylinder(0.35 * size, size, center=c)

    parts, count = [], 0
    while count < n:
        c = rng.uniform(-1, 1, 3) * (1 - 0.5 * s) if n > 1 else np.zeros(3)
        part = prim(c, s * rng.uniform(0.8, 1.3), int(rng.integers(3)))
        count += 1
        if count < n and rng.random() < 0.25:
            part = part - prim(c + rng.uniform(-0.3, 0.3, 3) * s, 0.6 * s, int(rng.integers(3)))
            count += 1
        parts.append(part)
    order = rng.permutation(len(parts))
    parts = [parts[i] for i in order]

    def balanced(ps):
        if len(ps) == 1:
            return ps[0]
        h = len(ps) // 2
        return balanced(ps[:h]) | balanced(ps[h:])

    return balanced(parts)


def count_primitives(body: sc.Node) -> int:
    return sum(1 for n in body.walk() if not n.children)


def primitive_keys(body: sc.Node) -> list[str]:
    """Key prefixes of the primitives, in walk order."""
    return [k for k, n in body.node_keys().items() if not n.children]


# ---------------------------------------------------------------------------------------------
# numpy reference evaluator (the same tree, float32)
# ---------------------------------------------------------------------------------------------

def numpy_sdf(node: sc.Node, P: np.ndarray) -> np.ndarray:
    """Signed distance of the benchmark node types with numpy; P is (N, 3) float32."""
    if isinstance(node, Sphere):
        q = P - node.value("center").astype(np.float32)
        return np.sqrt(np.einsum("ij,ij->i", q, q)) - np.float32(node.value("radius"))
    if isinstance(node, Box):
        q = np.abs(P - node.value("center").astype(np.float32)) - 0.5 * node.value("size").astype(np.float32)
        out = np.maximum(q, 0)
        return np.sqrt(np.einsum("ij,ij->i", out, out)) + np.minimum(q.max(axis=1), 0)
    if isinstance(node, Cylinder):
        q = P - node.value("center").astype(np.float32)
        dxy = np.sqrt(q[:, 0] ** 2 + q[:, 1] ** 2) - np.float32(node.value("radius"))
        dz = np.abs(q[:, 2]) - np.float32(0.5 * node.value("height"))
        return np.minimum(np.maximum(dxy, dz), 0) + np.sqrt(np.maximum(dxy, 0) ** 2 + np.maximum(dz, 0) ** 2)
    if isinstance(node, Translate):
        return numpy_sdf(node.child, P - node.value("offset").astype(np.float32))
    if isinstance(node, (Union, Intersection, Difference)) and not node.smooth:
        d = numpy_sdf(node.children[0], P)
        for c in node.children[1:]:
            e = numpy_sdf(c, P)
            if isinstance(node, Union):
                np.minimum(d, e, out=d)
            elif isinstance(node, Intersection):
                np.maximum(d, e, out=d)
            else:
                np.maximum(d, -e, out=d)
        return d
    raise TypeError(f"numpy_sdf: node type {node.type_name!r} is not supported by the reference")


# ---------------------------------------------------------------------------------------------
# Timing helpers
# ---------------------------------------------------------------------------------------------

def timed(fn, repeats: int, warmup: int) -> tuple[float, list[float]]:
    """Median seconds of ``fn()`` (which must finish its own work) after ``warmup`` calls."""
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts)), ts


def timed_pair(fa, fb, repeats: int, warmup: int) -> tuple[float, float]:
    """Medians of ``fa()`` and ``fb()`` timed alternately (a shared, noisy machine loads both alike)."""
    return tuple(timed_turns((fa, fb), repeats, warmup))


def timed_turns(fns, repeats: int, warmup: int) -> list[float]:
    """Medians of the calls ``fns`` timed in turns, as :func:`timed_pair`."""
    for _ in range(warmup):
        for f in fns:
            f()
    ts = [[] for _ in fns]
    for _ in range(repeats):
        for f, t in zip(fns, ts):
            t0 = time.perf_counter()
            f()
            t.append(time.perf_counter() - t0)
    return [float(np.median(t)) for t in ts]


def timed_blocks(fa, fb, repeats: int, warmup: int, rounds: int = 3) -> tuple[float, float]:
    """Medians of ``fa()`` and ``fb()``, each timed in blocks of back-to-back calls (``rounds``
    blocks of each, alternating), for work whose memory traffic would slow down the other one
    right after it (a differentiable step before a frame); the first call of a block is not timed."""
    return tuple(timed_block_turns((fa, fb), repeats, warmup, rounds))


def timed_block_turns(fns, repeats: int, warmup: int, rounds: int = 3) -> list[float]:
    """:func:`timed_blocks` for any number of calls ``fns``: medians, in their order."""
    for _ in range(warmup):
        for f in fns:
            f()
    per = max(1, -(-repeats // rounds))
    ts = [[] for _ in fns]
    for _ in range(rounds):
        for f, out in zip(fns, ts):
            f()
            for _ in range(per):
                t0 = time.perf_counter()
                f()
                out.append(time.perf_counter() - t0)
    return [float(np.median(t)) for t in ts]


def _finish(*xs):
    dr.eval(*xs)
    dr.sync_thread()


def morton_order(P: np.ndarray, lo, hi, bits: int = 10) -> np.ndarray:
    """Permutation sorting points along a Z-order curve (coherent SIMD packets)."""
    q = np.clip(((P - lo) / np.maximum(hi - lo, 1e-12) * ((1 << bits) - 1)), 0, (1 << bits) - 1).astype(np.uint64)
    code = np.zeros(len(P), np.uint64)
    for b in range(bits):
        for a in range(3):
            code |= ((q[:, a] >> np.uint64(b)) & np.uint64(1)) << np.uint64(3 * b + a)
    return np.argsort(code, kind="stable")


# ---------------------------------------------------------------------------------------------
# 1. SDF evaluation
# ---------------------------------------------------------------------------------------------

def bench_eval(body, n_points: int, repeats: int, warmup: int, seed: int = 1) -> dict:
    """Primitive evaluations per second: numpy, plain Dr.Jit, pruned (exact) and pruned with the
    tracing cutoff; points uniform in the bounds box. Pruning skips per SIMD packet, so it runs on
    the same points sorted along a Z curve (a permutation; plain/numpy do not care)."""
    n = count_primitives(body)
    lo, hi = body.bounds()
    P = np.random.default_rng(seed).uniform(lo, hi, size=(n_points, 3)).astype(np.float32)
    Ps = P[morton_order(P, lo, hi)]
    p, ps = Array3f(P.T.copy()), Array3f(Ps.T.copy())
    _finish(p, ps)
    exact = accel.PrunedSDF(body)
    cut = accel.PrunedSDF(body, cutoff=accel.tracing_cutoff(body))
    t_np, _ = timed(lambda: numpy_sdf(body, P), max(1, repeats // 2), 1 if n_points <= 1 << 18 or n < 64 else 0)
    out = {"n": n, "points": n_points, "numpy_s": t_np}
    for name, fn, pts in (("plain", body.distance, p), ("plain_sorted", body.distance, ps), ("pruned", exact, ps),
                          ("pruned_unsorted", exact, p), ("pruned_cutoff", cut, ps)):
        t, _ = timed(lambda fn=fn, pts=pts: _finish(fn(pts)), repeats, warmup)
        out[f"{name}_s"] = t
    # Values agree: exact pruning bit for bit; the cutoff version where f < cutoff.
    f, g = np.array(body.distance(ps)), np.array(exact(ps))
    out["pruned_equal"] = bool(np.array_equal(f, g))
    for k in ("numpy", "plain", "plain_sorted", "pruned", "pruned_unsorted", "pruned_cutoff"):
        out[f"{k}_gprim_s"] = n * n_points / out[f"{k}_s"] / 1e9
    out["best_vs_numpy"] = out["numpy_s"] / min(out["plain_s"], out["pruned_s"])
    return out


# ---------------------------------------------------------------------------------------------
# 2. Rendering: SDF path and mesh path
# ---------------------------------------------------------------------------------------------

def mitsuba():
    from sdfcsg.render import mitsuba as _mi
    return _mi()


def sdf_scene(body, res: int, aov: str | None, prune: bool = True, cast: bool = True):
    """Loaded Mitsuba scene of ``body`` with the sdfcsg integrator (``aov``: depth/mask or None;
    ``prune``, ``cast``: the integrator's properties)."""
    from sdfcsg.render import scene_dict

    mi = mitsuba()
    opts = {} if prune else {"prune": False}
    if not cast:
        opts["cast"] = False
    if aov in ("depth", "mask"):
        opts["shading"] = False  # as sdfcsg.render(aov=...) does: only the AOV is wanted
    return mi.load_dict(scene_dict(body, camera=CAMERA, resolution=(res, res), spp=1, aov=aov, lights=[LIGHT],
                                   integrator=opts))


def sdf_frame(scene, seed: int = 0):
    """One evaluated frame through ``sdfcsg.frozen.render_frame`` (frozen after the first)."""
    from sdfcsg.render import render_frame

    img = render_frame(scene, spp=1, seed=seed)
    _finish(img)
    return img


def mesh_arrays(body, segments: int = MESH_SEGMENTS):
    m = body.to_manifold(segments).to_mesh()
    return (np.asarray(m.vert_properties, dtype=np.float32)[:, :3].copy(),
            np.asarray(m.tri_verts, dtype=np.uint32).copy())


def mesh_scene(V, F, res: int, integrator: str):
    """The mesh path: a Mitsuba mesh, ``aov`` (depth) or ``direct`` integrator, the same light."""
    mi = mitsuba()
    mesh = mi.Mesh("body", vertex_count=len(V), face_count=len(F), has_vertex_normals=False)
    p = mi.traverse(mesh)
    p["vertex_positions"] = dr.ravel(mi.Point3f(V.T.copy()))
    p["faces"] = dr.ravel(mi.Vector3u(F.T.copy()))
    p.update()
    integ = {"type": "aov", "aovs": "dd.y:depth"} if integrator == "depth" else {"type": "direct"}
    return mi.load_dict({"type": "scene", "integrator": integ, "sensor": CAMERA.sensor_dict((res, res), 1),
                         "body": mesh, "light": dict(LIGHT)})


def mesh_frame(scene, seed: int = 0):
    img = mitsuba().render(scene, spp=1, seed=seed)
    _finish(img)
    return img


def bench_render(body, res: int, repeats: int, warmup: int) -> dict:
    V, F = mesh_arrays(body)
    out = {"n": count_primitives(body), "res": res, "triangles": int(len(F))}
    for key, aov, integ in (("depth", "depth", "depth"), ("full", None, "direct")):
        s = sdf_scene(body, res, aov)
        t0 = time.perf_counter()
        sdf_frame(s)
        out[f"sdf_{key}_first_s"] = time.perf_counter() - t0
        m = mesh_scene(V, F, res, integ)
        out[f"sdf_{key}_s"], out[f"mesh_{key}_s"] = timed_pair(lambda s=s: sdf_frame(s), lambda m=m: mesh_frame(m),
                                                               repeats, warmup)
        out[f"{key}_ratio"] = out[f"sdf_{key}_s"] / out[f"mesh_{key}_s"]
    return out


#: Jittered frames per path of the mask comparison against the mesh (see :func:`compare_renders`).
MASK_FRAMES = 4


def compare_renders(body, res: int) -> dict:
    """Pruned vs unpruned render: mask differences and the largest depth difference; and the
    mask against the mesh booleans' render: pixels that are background in each of
    ``MASK_FRAMES`` jittered SDF frames and a surface in each mesh frame ("holes"), and the
    other way round ("extra": mostly the mesh's chords inside curved silhouettes)."""
    mi = mitsuba()
    s = sdf_scene(body, res, "depth", prune=True)
    a = np.array(mi.render(s, spp=1))[..., 3]
    b = np.array(mi.render(sdf_scene(body, res, "depth", prune=False), spp=1))[..., 3]
    both = (a > 0) & (b > 0)
    m = mesh_scene(*mesh_arrays(body), res, "depth")
    sdf_hit = np.stack([np.array(sdf_frame(s, seed=k))[..., 3] > 0 for k in range(MASK_FRAMES)])
    mesh_hit = np.stack([np.array(mesh_frame(m, seed=k))[..., 0] > 0 for k in range(MASK_FRAMES)])
    return {"mask_diff_pixels": int(np.sum((a > 0) != (b > 0))),
            "depth_max_diff": float(np.abs(a - b)[both].max()) if both.any() else 0.0,
            "mesh_holes": int(np.sum(~sdf_hit.any(0) & mesh_hit.all(0))),
            "mesh_extra": int(np.sum(sdf_hit.all(0) & ~mesh_hit.any(0)))}


# ---------------------------------------------------------------------------------------------
# 3. Edit loop
# ---------------------------------------------------------------------------------------------

def _edits(body, count: int):
    """``count`` parameter edits of one primitive (its centre moves back and forth)."""
    key = primitive_keys(body)[0]
    c0 = np.array(sc.program.nodes.to_numpy(body.params()[f"{key}.center"]))
    return [(f"{key}.center", tuple(c0 + np.array([0.02 * ((i % 4) - 1.5), 0.0, 0.0]))) for i in range(count)]


def bench_edit(body, res: int, repeats: int, warmup: int) -> dict:
    """Time from ``set_params`` of one primitive to a finished image (numpy), both paths: the full
    image (sdfcsg Lambert+AO+shadows vs Mitsuba ``direct``) and the depth image."""
    edits = _edits(body, 2 * (repeats + warmup))
    out = {"n": count_primitives(body), "res": res}
    count = [0]

    def edit():
        k, v = edits[count[0] % len(edits)]
        count[0] += 1
        body.set_params({k: v})

    for key, aov, integ in (("full", None, "full"), ("depth", "depth", "depth")):
        s = sdf_scene(body, res, aov)
        view = sc.EditView(sdf_scene(body, res, aov))

        def sdf_edit(s=s):
            edit()
            return np.array(sdf_frame(s))

        def view_edit(view=view):
            edit()
            return np.array(view.render())

        def mesh_edit(integ=integ):
            edit()
            V, F = mesh_arrays(body)
            return np.array(mesh_frame(mesh_scene(V, F, res, integ)))

        # In blocks of back-to-back edits per path, as an edit loop runs them: right after ~0.1 s
        # of mesh booleans an SDF frame finds cold caches and sleeping worker threads.
        timer = timed_turns if os.environ.get("SDFCSG_BENCH_EDIT_TURNS") else timed_block_turns
        out[f"sdf_{key}_s"], out[f"view_{key}_s"], out[f"mesh_{key}_s"] = timer(
            (sdf_edit, view_edit, mesh_edit), repeats, warmup)
        out[f"{key}_ratio"] = out[f"sdf_{key}_s"] / out[f"mesh_{key}_s"]
        out[f"view_{key}_ratio"] = out[f"view_{key}_s"] / out[f"mesh_{key}_s"]
        out[f"view_{key}_fraction"] = view.fraction  # share of the pixels its last frame traced
        out[f"view_{key}_incremental"] = bool(view.incremental)
    # The pieces of the SDF edit: parameter write + box refit (Python) vs the frame's kernels.
    s = sdf_scene(body, res, None)
    integ = s.integrator()
    sdf_frame(s)
    out["sdf_prepare_s"], _ = timed(lambda: (edit(), integ.prepare_frame(s), integ.frame_state()), repeats, warmup)
    integ.end_frame()
    return out


# ---------------------------------------------------------------------------------------------
# 4. Cost growth and steps per ray
# ---------------------------------------------------------------------------------------------

def pinhole_rays(res: int, camera=CAMERA):
    """Pixel-centre primary rays of ``camera`` (the Mitsuba perspective convention, fov along x)."""
    o = np.array(camera.origin, float)
    f = np.array(camera.target, float) - o
    f /= np.linalg.norm(f)
    r = np.cross(f, camera.up)
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    tx = np.tan(np.radians(camera.fov) / 2)
    x = ((np.arange(res) + 0.5) / res * 2 - 1) * tx
    X, Y = np.meshgrid(-x, -x)
    d = f[None] + X.reshape(-1, 1) * r[None] + Y.reshape(-1, 1) * u[None]
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return Array3f(*o.tolist()), Array3f(d.T.astype(np.float32).copy())


def _rays(body, res: int):
    """Pixel-centre primary rays and their interval in the body's box (evaluated once)."""
    o, d = pinhole_rays(res)
    lo, hi = trace.box_param(*body.bounds())
    tn, tf = trace.ray_box(o, d, lo, hi)
    t = dr.maximum(tn, 0.0)
    dr.eval(o, d, t, tf)
    return o, d, t, tf


def _primary(rays, res: int, sdf, by_items: bool, max_steps: int = 256, eps: float = 1e-4):
    o, d, t, tf = rays
    _, hit, i = trace.sphere_trace(sdf, o, d, t, tf, t <= tf, max_steps=max_steps, eps=eps, return_steps=True,
                                   image_size=(res, res), by_items=by_items)
    return t <= tf, hit, i


def steps_per_ray(body, res: int, sdf=None, by_items: bool = True) -> dict:
    """Mean steps of primary rays as the integrator traces them (rays in 4x4 tiles): item by item
    (``sdfcsg.program.cast``, a step evaluates the items whose box holds it) or, with ``by_items=False``,
    the over-relaxed march of the pruned union (a step evaluates the union)."""
    sdf = sdf or accel.tracing_sdf(body)
    box, hit, i = (np.array(x) for x in _primary(_rays(body, res), res, sdf, by_items))
    return {"steps_per_ray": float(i.mean()), "steps_per_box_ray": float(i[box].mean()) if box.any() else 0.0,
            "hit_fraction": float(hit.mean())}


def cast_times(body, res: int, repeats: int, warmup: int) -> dict:
    """Depth frames with the integrator's ``cast`` on and off (item-by-item primary rays vs the
    pruned union march), side by side, and the steps of each on pinhole rays."""
    from sdfcsg.program import cast

    on, off = sdf_scene(body, res, "depth", cast=True), sdf_scene(body, res, "depth", cast=False)
    limit, cast.MAX_ITEMS = cast.MAX_ITEMS, 1 << 30  # also above its item limit
    try:
        cast_s, union_s = timed_pair(lambda: sdf_frame(on), lambda: sdf_frame(off), repeats, warmup)
        c = steps_per_ray(body, res, by_items=True)
    finally:
        cast.MAX_ITEMS = limit
    u = steps_per_ray(body, res, by_items=False)
    return {"depth_cast_s": cast_s, "depth_union_s": union_s, "cast_ratio": union_s / cast_s,
            "cast_steps_per_box_ray": c["steps_per_box_ray"], "union_steps_per_box_ray": u["steps_per_box_ray"]}


def bench_growth(bodies: dict, n_res: int, resolutions, repeats: int, warmup: int, render_rows: dict,
                 res: int) -> dict:
    """Frame time against N (from the render rows) and resolution; steps per primary ray."""
    per_n = {}
    for n, body in bodies.items():
        row = render_rows.get(n, {})
        per_n[n] = {"depth_s": row.get("sdf_depth_s"), "full_s": row.get("sdf_full_s"), **steps_per_ray(body, res),
                    **cast_times(body, res, repeats, warmup)}
    per_res = {}
    body = bodies[n_res]
    for res in resolutions:
        row = {}
        for key, aov in (("depth", "depth"), ("full", None)):
            s = sdf_scene(body, res, aov)
            row[f"{key}_s"], _ = timed(lambda s=s: sdf_frame(s), repeats, warmup)
        per_res[res] = row
    return {"per_n": per_n, "per_res": per_res, "n_res": n_res}


# ---------------------------------------------------------------------------------------------
# 5. First image (subprocesses, cold and warm kernel cache)
# ---------------------------------------------------------------------------------------------

def child_first_image(path: str, n: int, res: int) -> dict:
    """Runs in a fresh process: build the scene and render one full image. ``after_import_s``
    counts from here (``import sdfcsg`` done), ``after_floor_s`` from the variant being set: what
    any Mitsuba program pays first (Python, imports, ``mi.set_variant``) is not in it."""
    t_imp = time.perf_counter()
    mitsuba()
    t_floor = time.perf_counter()
    body = make_body(n)
    if path == "sdf":
        img = np.array(sdf_frame(sdf_scene(body, res, None)))
    else:
        V, F = mesh_arrays(body)
        img = np.array(mesh_frame(mesh_scene(V, F, res, "full")))
    t_end = time.perf_counter()
    return {"after_import_s": t_end - t_imp, "after_floor_s": t_end - t_floor, "mean": float(img[..., :3].mean())}


def bench_first(n: int, res: int) -> dict:
    """Process start to first image; cold = an empty Dr.Jit kernel cache (``DRJIT_CACHE_DIR`` set
    to a new temp dir), warm = a second process on that now filled cache."""
    out = {"n": n, "res": res}
    with tempfile.TemporaryDirectory() as cache:
        # Bytecode caches as on a user's machine (pip writes them for installed packages; Python
        # for an editable checkout's modules): some sandboxes set PYTHONDONTWRITEBYTECODE.
        env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
        env["DRJIT_CACHE_DIR"] = cache
        for path in ("sdf", "mesh"):
            for kind in ("cold", "warm"):
                if kind == "cold":
                    for f in os.listdir(cache):
                        os.remove(os.path.join(cache, f))
                t0 = time.perf_counter()
                r = subprocess.run([sys.executable, __file__, "--child-first", path, str(n), str(res)], env=env,
                                   capture_output=True, text=True, check=True)
                total = time.perf_counter() - t0
                child = json.loads(r.stdout.strip().splitlines()[-1])
                out[f"{path}_{kind}_s"] = total
                out[f"{path}_{kind}_after_import_s"] = child["after_import_s"]
                out[f"{path}_{kind}_after_floor_s"] = child["after_floor_s"]
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-c", "from sdfcsg.render import mitsuba; mitsuba()"], env=env,
                       check=True, capture_output=True)
        out["import_only_s"] = time.perf_counter() - t0
    return out


# ---------------------------------------------------------------------------------------------
# 6. Differentiable step
# ---------------------------------------------------------------------------------------------

def _l2(img, target):
    return dr.mean(dr.square(img - target), axis=None)


def _kernels_per_step(step, count=3):
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    counts = []
    try:
        for _ in range(count):
            dr.kernel_history()  # clears
            step()
            counts.append(sum(1 for k in dr.kernel_history() if k.get("type") == dr.KernelType.JIT))
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, False)
    return counts


def bench_diff(body, res: int, repeats: int, warmup: int) -> dict:
    """Forward+backward of an image loss w.r.t. one primitive's centre over the forward render,
    and the number of kernels launched per step: the frozen step (``sdfcsg.frozen.backward_frame``)
    in one pass (``decorrelate=False``, what ``sdfcsg.fit`` runs with its fixed sample pattern)
    and decorrelated (``mi.render``'s two passes), and the plain ``mi.render`` + ``dr.backward``,
    each timed in blocks alternating with blocks of the frozen forward frame."""
    from sdfcsg.frozen import backward_frame
    from sdfcsg.render import param_key

    mi = mitsuba()
    s = sdf_scene(body, res, None)
    params = mi.traverse(s)
    key = param_key(f"{primitive_keys(body)[0]}.center")
    target = mi.render(s, spp=1, seed=0)
    _finish(target)
    x0 = np.array(dr.detach(params[key])).ravel()

    def detach():
        if dr.grad_enabled(params[key]):
            dr.disable_grad(params[key])
            params.update()

    def forward():
        detach()
        _finish(mi.render(s, spp=1, seed=1))

    def frame():  # frozen (a body parameter with gradients enabled would make it a plain render)
        detach()
        sdf_frame(s, seed=1)

    def attach():
        params[key] = mi.Vector3f(*[float(v) for v in x0])  # a fresh leaf each step
        dr.enable_grad(params[key])
        params.update()

    def step():
        attach()
        img = mi.render(s, params, spp=1, seed=1)
        dr.backward(_l2(img, target))
        g = dr.grad(params[key])
        _finish(g)
        return g

    def frozen_step(decorrelate=False):
        attach()
        backward_frame(s, params, _l2, (target,), spp=1, seed=1, decorrelate=decorrelate)
        g = dr.grad(params[key])
        _finish(g)
        return g

    def frozen_step_decorrelated():
        return frozen_step(True)

    def one_pass_step():  # the plain calls of the one-pass step
        attach()
        dr.backward(_l2(s.integrator().render_attached(s, seed=1, spp=1), target))
        g = dr.grad(params[key])
        _finish(g)
        return g

    # The same body with gradients on every primitive's centre (a fit of all of them): its own
    # copy and scene, so that the frames above stay detached.
    from sdfcsg.scene import node_from_dict

    s_all = sdf_scene(node_from_dict(body.to_dict()), res, None)
    p_all = mi.traverse(s_all)
    keys_all = [param_key(f"{k}.center") for k in primitive_keys(body)]
    x_all = [np.array(dr.detach(p_all[k])).ravel() for k in keys_all]

    def frozen_step_all():
        for k, x in zip(keys_all, x_all):
            p_all[k] = mi.Vector3f(*[float(v) for v in x])
            dr.enable_grad(p_all[k])
        p_all.update()
        backward_frame(s_all, p_all, _l2, (target,), spp=1, seed=1, decorrelate=False)
        g = [dr.grad(p_all[k]) for k in keys_all]
        _finish(*g)
        return g

    t_fwd, _ = timed(forward, repeats, warmup)
    t_frozen4, t_astep = timed_blocks(frame, frozen_step_all, repeats, warmup + 2)
    t_frozen, t_fstep = timed_blocks(frame, frozen_step, repeats, warmup + 2)
    fcounts = _kernels_per_step(frozen_step)
    t_frozen3, t_dstep = timed_blocks(frame, frozen_step_decorrelated, repeats, warmup + 2)
    dcounts = _kernels_per_step(frozen_step_decorrelated)
    t_frozen2, t_step = timed_blocks(frame, step, repeats, warmup)
    counts = _kernels_per_step(step)
    g, gf = np.array(step()).ravel(), np.array(frozen_step_decorrelated()).ravel()
    g1, gf1 = np.array(one_pass_step()).ravel(), np.array(frozen_step()).ravel()
    grads = (g, gf, g1, gf1)
    return {"n": count_primitives(body), "res": res, "forward_s": t_fwd, "forward_frozen_s": t_frozen,
            "step_s": t_step, "frozen_step_s": t_fstep, "ratio": t_fstep / t_frozen,
            "decorrelated_step_s": t_dstep, "ratio_decorrelated": t_dstep / t_frozen3,
            "all_centres_step_s": t_astep, "ratio_all_centres": t_astep / t_frozen4,
            "ratio_plain": t_step / t_frozen2, "kernels_per_step": fcounts, "kernels_per_decorrelated_step": dcounts,
            "kernels_per_plain_step": counts,
            "grad": gf1.tolist(), "grad_decorrelated": gf.tolist(), "grad_plain": g.tolist(),
            "grad_finite": bool(all(np.all(np.isfinite(x)) for x in grads)),
            "grads_agree": bool(np.allclose(g, gf, rtol=1e-3, atol=1e-7)
                                and np.allclose(g1, gf1, rtol=1e-3, atol=1e-7))}


# ---------------------------------------------------------------------------------------------
# Report
# ---------------------------------------------------------------------------------------------

def _fmt_t(s):
    if s is None:
        return "-"
    return f"{s * 1e3:8.1f} ms" if s < 10 else f"{s:8.2f} s "


def _check(name, value, target, lower_is_better=True):
    ok = value <= target if lower_is_better else value >= target
    by = (value / target) if lower_is_better else (target / value)
    return {"target": name, "value": value, "goal": target, "ok": bool(ok),
            "missed_by": None if ok else f"{by:.2f}x"}


def targets(res: dict) -> list[dict]:
    out = []
    ev, rd = res.get("eval", {}), res.get("render", {})
    if 64 in ev:
        best = max(ev[64]["plain_gprim_s"], ev[64]["pruned_gprim_s"])
        out.append(_check("SDF eval N=64 >= 7 G prim-evals/s (best exact evaluator)", best, 7.0, False))
        out.append(_check("SDF eval N=64 >= 30x numpy", ev[64]["best_vs_numpy"], 30.0, False))
    for n, goal in ((8, 1.0), (64, 2.0), (256, 3.0)):
        if n in rd:
            out.append(_check(f"depth render N={n} <= {goal}x Mitsuba mesh", rd[n]["depth_ratio"], goal))
    if 64 in rd and 256 in rd:
        out.append(_check("N=256 frame <= 3x N=64 frame (full image)", rd[256]["sdf_full_s"] / rd[64]["sdf_full_s"],
                          3.0))
    ed = res.get("edit")
    if ed and ed["n"] >= 64:
        for key in ("full", "depth"):
            for path, name in (("view", "EditView"), ("sdf", "every pixel re-traced")):
                ratio = ed[f"view_{key}_ratio"] if path == "view" else ed[f"{key}_ratio"]
                out.append(_check(f"edit loop N=64 <= 1/10 of the mesh path ({key} image, {name})", ratio, 0.1))
                out.append(_check(f"edit loop N=64 <= 16 ms ({key} image, {name})", ed[f"{path}_{key}_s"] * 1e3,
                                  16.0))
    fi = res.get("first")
    if fi and fi["n"] >= 64:
        out.append(_check("cold first image N=64 <= 0.5 s (process start)", fi["sdf_cold_s"], 0.5))
        out.append(_check("warm first image N=64 <= 0.15 s (process start)", fi["sdf_warm_s"], 0.15))
        # Re-scoped: the platform's own start (Python, imports, mi.set_variant) exceeds 0.15 s.
        out.append(_check("cold first image N=64 <= 0.5 s (after the variant is set)", fi["sdf_cold_after_floor_s"],
                          0.5))
        out.append(_check("warm first image N=64 <= 0.15 s (after the variant is set)", fi["sdf_warm_after_floor_s"],
                          0.15))
    df = res.get("diff")
    if df:
        out.append(_check("forward+backward <= 3x forward (frozen one-pass step, as sdfcsg.fit / frozen frame)",
                          df["ratio"], 3.0))
        out.append(_check("forward+backward <= 3x forward (frozen decorrelated step / frozen frame)",
                          df["ratio_decorrelated"], 3.0))
        k = df["kernels_per_step"]
        out.append({"target": "constant kernel count per step", "value": k, "goal": "constant",
                    "ok": len(set(k)) == 1, "missed_by": None if len(set(k)) == 1 else "varies"})
    return out


def _cast_limit() -> int:
    from sdfcsg.program import cast
    return cast.MAX_ITEMS


def print_report(res: dict) -> None:
    p = print
    p(f"sdfcsg benchmarks ({res['machine']}); medians; ratios measured side by side in this run")
    if "eval" in res:
        p("\nSDF evaluation, G primitive-evaluations/s (2^%d points in the bounds box)" %
          int(np.log2(next(iter(res["eval"].values()))["points"])))
        p("  pruned: exact, points Z-ordered (unsorted: same points in random order); cutoff: exact only "
          "where f < D (tracing)")
        p(f"{'N':>5} {'numpy':>7} {'plain':>7} {'pruned':>7} {'unsorted':>8} {'cutoff':>7} {'vs numpy':>9}  "
          f"pruned==plain")
        for n, r in res["eval"].items():
            p(f"{n:>5} {r['numpy_gprim_s']:7.2f} {r['plain_gprim_s']:7.2f} {r['pruned_gprim_s']:7.2f} "
              f"{r['pruned_unsorted_gprim_s']:8.2f} {r['pruned_cutoff_gprim_s']:7.2f} {r['best_vs_numpy']:8.1f}x  "
              f"{r['pruned_equal']}")
    if "render" in res:
        p("\nRender %dx%d, 1 spp: sdfcsg vs Mitsuba on the to_manifold() mesh" % ((res["config"]["res"],) * 2))
        p(f"{'N':>5} {'tris':>8} {'sdf depth':>11} {'mesh depth':>11} {'ratio':>6} {'sdf full':>11} "
          f"{'mesh direct':>11} {'ratio':>6} {'1st frame*':>10}")
        for n, r in res["render"].items():
            p(f"{n:>5} {r['triangles']:>8} {_fmt_t(r['sdf_depth_s'])} {_fmt_t(r['mesh_depth_s'])} "
              f"{r['depth_ratio']:6.2f} {_fmt_t(r['sdf_full_s'])} {_fmt_t(r['mesh_full_s'])} {r['full_ratio']:6.2f} "
              f"{_fmt_t(r['sdf_full_first_s'])}")
        p("  * first full frame in this process: tracing + compile, or a hit in the disk kernel cache")
        for n, c in res.get("render_compare", {}).items():
            p(f"  N={n}: pruned vs unpruned depth: {c['mask_diff_pixels']} mask pixels differ, "
              f"max depth diff {c['depth_max_diff']:.2e}; against the mesh ({MASK_FRAMES} jittered frames "
              f"each): {c['mesh_holes']} holes, {c['mesh_extra']} extra pixels")
    if "edit" in res:
        e = res["edit"]
        p(f"\nEdit loop (N={e['n']}, {e['res']}^2, set_params -> finished image in numpy; mesh path: "
          f"to_manifold booleans + Mitsuba scene + render)")
        for key in ("full", "depth"):
            p(f"  {key:>5}: sdf {_fmt_t(e[f'sdf_{key}_s'])}  EditView {_fmt_t(e[f'view_{key}_s'])}  "
              f"mesh {_fmt_t(e[f'mesh_{key}_s'])}  ratios {e[f'{key}_ratio']:.3f} / {e[f'view_{key}_ratio']:.3f}"
              f"  (EditView traced {100 * e[f'view_{key}_fraction']:.1f}% of the pixels)")
        p("  sdf: render_frame re-traces every pixel; EditView (sdfcsg.incremental) only those the edit can change")
        p(f"  of which set_params + box refit (Python, per edit): {_fmt_t(e['sdf_prepare_s'])}")
    if "growth" in res:
        g = res["growth"]
        p(f"\nCost growth: per frame against N ({res['config']['res']}^2) and steps per primary ray")
        p("  depth frame with the integrator's cast on (sdfcsg.program.cast; by default up to %d union items) and off"
          % _cast_limit())
        p("  (the pruned union march), side by side; steps of pinhole rays entering the box (cast: leaf-march")
        p("  steps; union: union evaluations)")
        for n, r in g["per_n"].items():
            p(f"  N={n:>4}: depth {_fmt_t(r['depth_s'])}  full {_fmt_t(r['full_s'])}  depth cast on "
              f"{_fmt_t(r['depth_cast_s'])} off {_fmt_t(r['depth_union_s'])} ({r['cast_ratio']:.2f}x)  steps "
              f"cast {r['cast_steps_per_box_ray']:.1f} union {r['union_steps_per_box_ray']:.1f}")
        p(f"  against resolution (N={g['n_res']}):")
        for rr, r in g["per_res"].items():
            p(f"  {rr:>5}^2: depth {_fmt_t(r['depth_s'])}  full {_fmt_t(r['full_s'])}")
    if "first" in res:
        f = res["first"]
        p(f"\nFirst image (N={f['n']}, {f['res']}^2 full image, process start -> image; after imports / after "
          "mi.set_variant in ())")
        for path in ("sdf", "mesh"):
            p(f"  {path:>4}: cold {_fmt_t(f[path + '_cold_s'])} ({_fmt_t(f[path + '_cold_after_import_s'])} / "
              f"{_fmt_t(f[path + '_cold_after_floor_s']).strip()})  warm {_fmt_t(f[path + '_warm_s'])} "
              f"({_fmt_t(f[path + '_warm_after_import_s'])} / {_fmt_t(f[path + '_warm_after_floor_s']).strip()})")
        p(f"  python + import sdfcsg, mitsuba alone: {_fmt_t(f['import_only_s'])}")
    if "diff" in res:
        d = res["diff"]
        p(f"\nDifferentiable step (N={d['n']}, {d['res']}^2, image loss, grad w.r.t. one centre); steps timed in "
          f"blocks alternating with the frozen forward frame ({_fmt_t(d['forward_frozen_s'])}; unfrozen "
          f"{_fmt_t(d['forward_s'])})")
        p(f"  frozen step, one pass (backward_frame(decorrelate=False), as sdfcsg.fit): {_fmt_t(d['frozen_step_s'])}"
          f"  ratio {d['ratio']:.2f}  JIT kernels per step {d['kernels_per_step']}")
        p(f"  frozen step, decorrelated (backward_frame(), as mi.render):            "
          f"{_fmt_t(d['decorrelated_step_s'])}  ratio {d['ratio_decorrelated']:.2f}  JIT kernels per step "
          f"{d['kernels_per_decorrelated_step']}")
        p(f"  frozen step, one pass, gradients on all {d['n']} centres:                  "
          f"{_fmt_t(d['all_centres_step_s'])}  ratio {d['ratio_all_centres']:.2f}")
        p(f"  mi.render + dr.backward:                                               {_fmt_t(d['step_s'])}  ratio "
          f"{d['ratio_plain']:.2f}  JIT kernels per step {d['kernels_per_plain_step']}")
        p(f"  frozen and plain steps give the same gradients: {d['grads_agree']}")
    if res.get("targets"):
        p("\nTargets")
        for t in res["targets"]:
            v = t["value"]
            vs = f"{v:.3g}" if isinstance(v, float) else str(v)
            p(f"  [{'ok' if t['ok'] else 'MISS'}] {t['target']}: {vs}" +
              ("" if t["ok"] else f"  (missed by {t['missed_by']})"))


# ---------------------------------------------------------------------------------------------
# Main
# ---------------------------------------------------------------------------------------------

SECTIONS = ("eval", "render", "edit", "growth", "first", "diff")


def run(config: dict, sections=SECTIONS, log=print) -> dict:
    """Run the benchmark ``sections`` with ``config`` (FULL or QUICK); returns the results dict."""
    res: dict = {"config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in config.items()},
                 "machine": f"{os.cpu_count()} cores, drjit {dr.__version__}, {backend.BACKEND.upper()} backend"}
    bodies = {n: make_body(n) for n in sorted(set(config["ns"]) | {config["growth_n"], config["edit_n"],
                                                                  config["diff_n"]})}
    R, W = config["repeats"], config["warmup"]
    if "eval" in sections:
        res["eval"] = {}
        for n in config["ns"]:
            log(f"eval N={n}")
            res["eval"][n] = bench_eval(bodies[n], config["points"], R, W)
    if "render" in sections or "growth" in sections:
        res["render"], res["render_compare"] = {}, {}
        for n in config["ns"]:
            log(f"render N={n}")
            res["render"][n] = bench_render(bodies[n], config["res"], R, W)
            if n >= 8:
                try:
                    res["render_compare"][n] = compare_renders(bodies[n], config["res"])
                except RuntimeError as e:  # an integrator without the ``prune`` switch
                    log(f"render_compare N={n}: {str(e).splitlines()[0]}")
    if "edit" in sections:
        log("edit loop")
        res["edit"] = bench_edit(make_body(config["edit_n"]), config["res"], R, W)
    if "growth" in sections:
        log("growth")
        res["growth"] = bench_growth({n: bodies[n] for n in config["ns"]}, config["growth_n"],
                                     config["resolutions"], R, W, res["render"], config["res"])
    if "first" in sections:
        log("first image")
        res["first"] = bench_first(config["first_n"], config["res"])
    if "diff" in sections:
        log("differentiable step")
        res["diff"] = bench_diff(bodies[config["diff_n"]], config["res"], R, W)
    res["targets"] = targets(res)
    return res


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    return x


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="smoke run: small N, low resolution, few repeats")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--json", default=None,
                       help="where to write the results (default: benchmarks/output/results.json)")
    where.add_argument("--write-results", action="store_true",
                       help="write the tracked benchmarks/results.json")
    p.add_argument("--only", default=",".join(SECTIONS), help=f"comma-separated sections of {', '.join(SECTIONS)}")
    p.add_argument("--child-first", nargs=3, metavar=("PATH", "N", "RES"), help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.child_first:
        path, n, r = a.child_first
        print(json.dumps(child_first_image(path, int(n), int(r))))
        return 0
    sections = [s.strip() for s in a.only.split(",") if s.strip()]
    bad = [s for s in sections if s not in SECTIONS]
    if bad:
        p.error(f"--only: unknown sections {bad} (expected some of {', '.join(SECTIONS)})")
    res = run(QUICK if a.quick else FULL, sections, log=lambda m: print(f"... {m}", file=sys.stderr, flush=True))
    print_report(res)
    path = write_results(_jsonable(res), results_path(a.json, a.write_results), keep_others=True)
    print(f"\nwrote {path}")
    return 0


HERE = os.path.dirname(os.path.abspath(__file__))
#: The tracked results file (``--write-results``) and the default, ignored, output folder.
RESULTS = os.path.join(HERE, "results.json")
OUTPUT = os.path.join(HERE, "output")
#: Top-level keys this benchmark writes; others in an existing file (other benchmarks') stay.
OWN_KEYS = frozenset(("config", "machine", "render_compare", "targets", *SECTIONS))


def fresh_process(script: str, args: list, timeout: float | None = None) -> dict:
    """The JSON object that ``python script *args`` prints last, run in a process of its own on an
    empty kernel cache (``DRJIT_CACHE_DIR`` a fresh folder, removed afterwards), so that its
    timings include every compile. Raises ``subprocess.TimeoutExpired`` past ``timeout`` seconds,
    RuntimeError (with the end of its stderr) when it fails."""
    cache = tempfile.mkdtemp(prefix="sdfcsg_bench_")
    try:
        env = {**os.environ, "DRJIT_CACHE_DIR": cache}
        r = subprocess.run([sys.executable, os.path.abspath(script), *map(str, args)], env=env, capture_output=True,
                           text=True, check=False, timeout=timeout)
        if r.returncode != 0:
            raise RuntimeError(r.stderr.strip()[-3000:] or "(no output)")
        return json.loads(r.stdout.strip().splitlines()[-1])
    finally:
        shutil.rmtree(cache, True)


def fresh_options(ap, timeout: float) -> None:
    """The options of a benchmark that measures each case in a process of its own
    (:func:`fresh_cases`): ``--timeout``, ``--avx2``, the internal ``--one CASE ARG``, and where the
    results go (``--json PATH`` or ``--write-results``)."""
    ap.add_argument("--timeout", type=float, default=timeout, help="seconds per measuring process")
    ap.add_argument("--avx2", action="store_true", help="LLVM generates AVX2 code of width 8 (as on AVX2-only CPUs)")
    ap.add_argument("--one", nargs=2, default=None, help=argparse.SUPPRESS)
    where = ap.add_mutually_exclusive_group()
    where.add_argument("--json", default=None, help="results file (default: benchmarks/output/results.json)")
    where.add_argument("--write-results", action="store_true", help="write the tracked benchmarks/results.json")


def fresh_cases(script: str, cases, timeout: float, line, log=print) -> list:
    """The rows of ``cases`` (``(label, args)``: a dict naming the case, the arguments of
    ``script``), each measured in a fresh process (:func:`fresh_process`) and logged as
    ``line(row)``. A case past ``timeout`` seconds is recorded as ``{**label, "timeout_s": timeout}``;
    a failing one ends the benchmark (SystemExit naming the case and its error)."""
    rows = []
    for label, args in cases:
        name = ", ".join(f"{k}={v}" for k, v in label.items())
        try:
            rows.append(fresh_process(script, args, timeout))
        except subprocess.TimeoutExpired:
            rows.append({**label, "timeout_s": timeout})
            log(f"{name}: ran past the timeout ({timeout:.0f} s)")
            continue
        except RuntimeError as e:
            raise SystemExit(f"{name}: the measuring process failed:\n{e}") from None
        log(line(rows[-1]))
    return rows


def cpu_line(avx2: bool) -> str:
    """This machine's CPU and the code generated (``--avx2``), as the benchmarks print them first."""
    m = cpu_info()
    return (f"CPU: {m['model']} ({m['cpus']} cores, {simd_name(m)})"
            f"; code: {'AVX2, width 8 (--avx2)' if avx2 else 'the host CPU'}")


def kernels_of(f):
    """``(f(), wall seconds, the JIT kernels it launched)``: Dr.Jit's kernel history around one
    call (its entries carry ``backend_time`` in ms and ``cache_hit``)."""
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    dr.kernel_history()
    t0 = time.perf_counter()
    v = f()
    wall = time.perf_counter() - t0
    ks = [k for k in dr.kernel_history() if k["type"] == dr.KernelType.JIT]
    dr.set_flag(dr.JitFlag.KernelHistory, False)
    return v, wall, ks


def llvm_seconds(kernels) -> float:
    return sum(k.get("backend_time", 0.0) for k in kernels) / 1e3


def cpu_info() -> dict:
    """The machine of a benchmark run: CPU model, architecture, cores, AVX-512 / AVX2, Python."""
    import platform

    model, flags = "", ""
    try:
        with open("/proc/cpuinfo") as f:
            for ln in f:
                if ln.startswith("model name") and not model:
                    model = ln.split(":", 1)[1].strip()
                if ln.startswith("flags") and not flags:
                    flags = ln
    except OSError:
        pass
    return {"model": model, "arch": platform.machine(), "cpus": os.cpu_count(), "avx512f": " avx512f" in flags,
            "avx2": " avx2" in flags, "python": platform.python_version()}


def simd_name(machine: dict) -> str:
    """``AVX-512``, ``AVX2`` or ``no AVX2`` for a :func:`cpu_info` dict."""
    return "AVX-512" if machine["avx512f"] else "AVX2" if machine["avx2"] else "no AVX2"


def results_path(json_path=None, tracked: bool = False) -> str:
    """``json_path`` if given, the tracked results.json if ``tracked``, else output/results.json."""
    if json_path:
        return json_path
    if tracked:
        return RESULTS
    os.makedirs(OUTPUT, exist_ok=True)
    return os.path.join(OUTPUT, "results.json")


def write_section(name: str, res: dict, args) -> str:
    """Write ``res`` under the key ``name`` (``name + "_avx2"`` for ``--avx2`` runs) of the results
    file that ``args`` names (``--json`` / ``--write-results``), other keys kept; returns its path."""
    key = f"{name}_avx2" if getattr(args, "avx2", False) else name
    return write_results({key: res}, results_path(args.json, args.write_results), keep_others=True,
                         own=frozenset((key,)))


def write_results(res: dict, path: str, keep_others: bool = True, own=OWN_KEYS) -> str:
    """Write ``res`` to ``path`` atomically; with ``keep_others``, top-level keys of an existing
    file that are not in ``own`` (written by other benchmarks) are kept."""
    from sdfcsg.fileio import write_atomic

    old = {}
    if keep_others and os.path.exists(path):
        with open(path) as f:
            try:
                old = json.load(f)
            except ValueError:
                old = {}
    old = old if isinstance(old, dict) else {}
    # The file's key order stays; new keys go last.
    out = {k: res.get(k, v) for k, v in old.items() if k in res or k not in own}
    out.update((k, v) for k, v in res.items() if k not in out)
    write_atomic(path, json.dumps(out, indent=1))
    return path


if __name__ == "__main__":
    sys.exit(main())
