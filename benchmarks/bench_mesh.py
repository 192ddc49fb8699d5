"""Mesh extraction: marching cubes (``sdfcsg.mesh``) against dual contouring (``isomesh``) on sharp edges.

    python benchmarks/bench_mesh.py [--depth 6 7] [--write-results | --json PATH]

For each body and octree depth d, both extractors mesh the same cube (the body's bounds padded,
side L) at the same cell size h = L / 2^d: marching cubes on sdfcsg's lattice at edge length h,
isomesh's adaptive octree (``min_depth`` d-3, ``max_depth`` d, gradients from Dr.Jit's AD of
``body.sdf`` on float64 points). Measured:

* edge distance: points every h/8 along the sharp edges (dihedral angle > 30 degrees) of the exact
  mesh (``to_manifold(256)``; for smooth bodies that of the hard version, kept only where the
  blend leaves the SDF unchanged, i.e. edges the smooth body has too), their distance to the
  extracted surface (mean, max) and to its nearest vertex (mean), in cells (units of h);
* faces, watertight / winding-consistent, connected components, volume error against the exact mesh (hard bodies),
  max |f| at the vertices (in cells), the extractor's wall time (median of ``--repeats``).

``isomesh`` is optional (``pip install isomesh``; wheels for CPython 3.11+); without it only
marching cubes is measured. Results go to ``benchmarks/output/results.json`` under ``"mesh"``
(``--write-results``: the tracked ``benchmarks/results.json``, other keys kept).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

import numpy as np

# isort: off
import sdfcsg as sc  # first: picks libLLVM before drjit loads
import drjit as dr
from sdfcsg.backend import Array3f64
# isort: on

from sdfcsg import mesh as M
from sdfcsg.compare import hard_version, is_smooth

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_perf import cpu_info, results_path, write_results  # noqa: E402

EDGE_ANGLE_DEG = 30.0


def bodies() -> dict:
    c = sc.cylinder(0.4, 3.0)
    return {
        "box_minus_cylinder": sc.box(1.6) - sc.cylinder(0.4, 3.0),
        "three_holes": (sc.sphere(1.0) & sc.box(1.6)) - c - c.rotate(90, (1, 0, 0)) - c.rotate(90, (0, 1, 0)),
        # edges off the lattice axes: a rotated box with a slanted cut
        "rotated_boxes": (sc.box((1.4, 1.0, 0.8)).rotate(27, (1, 2, 0.5))
                          | sc.box(0.7, center=(0.5, 0.3, 0.2)).rotate(-40, (0, 0, 1))),
        # smooth blend where the parts meet, the box's own edges stay sharp
        "smooth_difference": sc.difference(sc.box(1.6), sc.sphere(0.95, center=(0.5, 0.4, 0.6)), k=0.15),
        # more than one connected surface: two solids, and a shell's outer and inner sheets
        "two_spheres": sc.sphere(0.5, center=(-0.8, 0, 0)) | sc.sphere(0.5, center=(0.8, 0, 0)),
        "shell": sc.sphere(1.0).shell(0.1),
    }


def sdf_with_gradient(body):
    """isomesh's callback: (values, gradients) of ``body`` at (N, 3) float64 points, by Dr.Jit AD."""
    def f(pos):
        p = Array3f64(np.ascontiguousarray(np.asarray(pos, dtype=np.float64).T))
        dr.enable_grad(p)
        d = body.sdf(p)
        dr.backward(d)
        return np.asarray(dr.detach(d), dtype=np.float64), np.asarray(dr.grad(p), dtype=np.float64).T.copy()
    return f


def cube(body, pad_cells: float, depth: int):
    lo, hi = (np.asarray(b, dtype=np.float64) for b in body.bounds())
    c, half = 0.5 * (lo + hi), 0.5 * float(np.max(hi - lo))
    # pad by a few cells of the final size: half * (1 + 2 pad / 2^d)
    half = half / (1.0 - 2.0 * pad_cells / 2 ** depth)
    return c - half, c + half


def sharp_edge_points(exact, spacing: float, keep=None):
    """Points every ``spacing`` along the edges of ``exact`` whose dihedral angle exceeds EDGE_ANGLE_DEG."""
    sharp = exact.face_adjacency_angles > np.radians(EDGE_ANGLE_DEG)
    pts = []
    for a, b in exact.vertices[exact.face_adjacency_edges[sharp]]:
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / spacing)))
        t = (np.arange(n) + 0.5) / n
        pts.append(a + t[:, None] * (b - a))
    pts = np.concatenate(pts) if pts else np.zeros((0, 3))
    if keep is not None and len(pts):
        pts = pts[keep(pts)]
    return pts


def measure(mesh, body, edges, exact_volume, h):
    import trimesh

    out = {"faces": int(len(mesh.faces)), "vertices": int(len(mesh.vertices)),
           "watertight": bool(mesh.is_watertight), "winding_consistent": bool(mesh.is_winding_consistent),
           "components": int(mesh.body_count) if len(mesh.faces) else 0}
    if len(mesh.faces) == 0:
        return out
    out["volume_rel_err"] = None if exact_volume is None else float(abs(mesh.volume - exact_volume) / exact_volume)
    out["vertex_residual_max_cells"] = float(np.abs(np.asarray(body.sdf(mesh.vertices))).max() / h)
    if len(edges):
        _, d_surf, _ = trimesh.proximity.closest_point(mesh, edges)
        from scipy.spatial import cKDTree

        d_vert, _ = cKDTree(mesh.vertices).query(edges)
        out.update(edge_points=int(len(edges)), edge_surface_mean_cells=float(d_surf.mean() / h),
                   edge_surface_max_cells=float(d_surf.max() / h), edge_vertex_mean_cells=float(d_vert.mean() / h))
    return out


def timed(fn, repeats):
    times, result = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - t0)
    return result, statistics.median(times)


def bench(name, body, depth, repeats, isomesh):
    import trimesh

    lo, hi = cube(body, 2.0, depth)
    h = float(hi[0] - lo[0]) / 2 ** depth
    smooth = is_smooth(body)
    hard = hard_version(body) if smooth else body
    try:
        exact = M.exact_mesh(hard, 256)
    except sc.NoExactMeshError:  # round / shell: no reference edges or volume
        exact = None
    keep = None
    if smooth:  # only the edges the blend leaves as they are
        def keep(p):
            return np.abs(np.asarray(body.sdf(p)) - np.asarray(hard.sdf(p))) < 1e-7
    edges = sharp_edge_points(exact, h / 8, keep) if exact is not None else np.zeros((0, 3))
    exact_volume = None if smooth or exact is None else float(exact.volume)
    row = {"body": name, "depth": depth, "cell": h, "smooth": smooth,
           "exact_components": None if exact is None else int(exact.body_count)}
    M.to_mesh(body, h)  # compile the grid kernel
    mc, t = timed(lambda: M.to_mesh(body, h), repeats)
    row["marching_cubes"] = dict(measure(mc, body, edges, exact_volume, h), time_s=t)
    if isomesh is not None:
        f = sdf_with_gradient(body)
        f(np.zeros((4, 3)))  # compile

        def dc():
            v, fc = isomesh.extract(f, bbox_min=tuple(lo), bbox_max=tuple(hi), min_depth=max(1, depth - 3),
                                    max_depth=depth, angle_threshold=EDGE_ANGLE_DEG, adaptive=True)
            m = trimesh.Trimesh(v, fc, process=False)
            if len(m.faces) and m.volume < 0:
                m.invert()
            return m

        dcm, t = timed(dc, repeats)
        row["dual_contouring"] = dict(measure(dcm, body, edges, exact_volume, h), time_s=t)
    return row


def print_row(r):
    keys = [("faces", "faces", "d"), ("watertight", "wt", ""), ("components", "parts", "d"),
            ("edge_surface_mean_cells", "edge-surf mean", ".3f"),
            ("edge_surface_max_cells", "max", ".3f"), ("edge_vertex_mean_cells", "edge-vert mean", ".3f"),
            ("volume_rel_err", "vol err", ".2e"), ("vertex_residual_max_cells", "|f| max", ".2e"),
            ("time_s", "time s", ".3f")]
    for method in ("marching_cubes", "dual_contouring"):
        m = r.get(method)
        if m is None:
            continue
        cells = "  ".join(f"{label} {format(m[k], fmt) if m.get(k) is not None else '-'}" for k, label, fmt in keys)
        print(f"{r['body']:20s} d={r['depth']} {method:16s} {cells}", flush=True)


METHOD = ("same cell h = L / 2^depth for both (L: side of the padded bounds cube); marching cubes = "
          "sdfcsg.mesh.to_mesh(edge_length=h); dual contouring = isomesh.extract(adaptive, min_depth=depth-3, "
          "max_depth=depth, angle 30, Dr.Jit AD gradients); edge_* = distances in cells from points every h/8 on the "
          "exact mesh's (to_manifold(256)) edges sharper than 30 degrees (smooth bodies: only where the blend "
          "leaves f as the hard body's) to the extracted surface / its nearest vertex; time_s = median wall time")


def _version(dist):
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(dist)
    except PackageNotFoundError:
        return None


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--depth", type=int, nargs="+", default=[6, 7])
    p.add_argument("--repeats", type=int, default=3)
    where = p.add_mutually_exclusive_group()
    where.add_argument("--json", default=None, help="results file (default: benchmarks/output/results.json)")
    where.add_argument("--write-results", action="store_true", help="write the tracked benchmarks/results.json")
    a = p.parse_args(argv)
    try:
        import isomesh
    except ImportError:
        isomesh = None
        print("isomesh not installed: marching cubes only", file=sys.stderr)
    rows = []
    for name, body in bodies().items():
        for d in a.depth:
            rows.append(bench(name, body, d, a.repeats, isomesh))
            print_row(rows[-1])
    res = {"mesh": {"method": METHOD, "isomesh": _version("isomesh") if isomesh else None,
                    "machine": cpu_info(), "rows": rows}}
    path = write_results(res, results_path(a.json, a.write_results), keep_others=True, own=frozenset(("mesh",)))
    print(f"\nwrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
