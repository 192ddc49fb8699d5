"""Agreement report: the SDF body against its exact mesh-boolean counterpart (manifold3d).

Metrics (see :class:`CompareReport`): sign agreement on random points, volume and area of the
SDF mesh against the exact mesh, surface distances, rendered mask IoU and depth error, and for
smooth bodies the blend's deviation from the hard body. Point containment in a mesh and the
mesh renders use Mitsuba's ray tracer, vectorized over all points (much faster than
``trimesh.contains`` on many points).
"""

from __future__ import annotations

import math
import os
from dataclasses import asdict, dataclass, field

import numpy as np

from .camera import Camera
from .fileio import write_atomic
from .mesh import to_mesh
from .program.nodes import Node, NoExactMeshError

DISTANCE_METHOD = ("exact point-to-triangle distances (trimesh.proximity.closest_point) from area-weighted "
                   "random samples on each mesh to the other mesh; Hausdorff = max over both directions "
                   "(a sample-limited lower bound of the true value)")


@dataclass
class CompareReport:
    """Result of :func:`compare`; ``None`` marks a metric that could not be computed (see ``notes``).

    ``reference``: ``"exact"`` (the body's ``to_manifold()``), ``"exact-hard"`` (smooth booleans
    replaced by hard ones, then ``to_manifold()``) or ``"sdf-mesh"`` (no exact counterpart, e.g.
    round/shell: the SDF's own mesh). Distances are in scene units, ``*_rel_err`` relative to the
    reference, ``sign_agreement`` over uniform points in the padded box, ``sign_agreement_near``
    over points within a few edge lengths of the reference surface.
    """

    body: str
    reference: str
    edge_length: float
    segments: int
    points: int
    sign_agreement: float
    sign_agreement_near: float
    volume_sdf: float
    volume_ref: float
    volume_rel_err: float
    area_sdf: float
    area_ref: float
    area_rel_err: float
    hausdorff: float | None
    mean_distance: float | None
    mesh_sdf_residual: float
    distance_samples: int
    distance_method: str = DISTANCE_METHOD
    views: int = 0
    resolution: tuple = (0, 0)
    mask_iou: float | None = None
    depth_mae: float | None = None
    depth_max: float | None = None
    view_iou: list = field(default_factory=list)
    view_depth_mae: list = field(default_factory=list)
    blend_max_deviation: float | None = None
    blend_volume_diff: float | None = None
    sheet: str | None = None
    notes: list = field(default_factory=list)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["resolution"] = list(self.resolution)
        return d

    def table(self) -> str:
        """Human-readable two-column table."""
        def fmt(v):
            if v is None:
                return "n/a"
            if isinstance(v, float):
                return f"{v:.6g}"
            if isinstance(v, list):
                return ", ".join(fmt(x) for x in v) or "-"
            return str(v)

        rows = [("body", self.body), ("reference", self.reference), ("edge length", self.edge_length),
                ("segments", self.segments), ("points", self.points),
                ("sign agreement (box)", self.sign_agreement), ("sign agreement (near)", self.sign_agreement_near),
                ("volume sdf / ref", f"{fmt(self.volume_sdf)} / {fmt(self.volume_ref)}"),
                ("volume rel. error", self.volume_rel_err),
                ("area sdf / ref", f"{fmt(self.area_sdf)} / {fmt(self.area_ref)}"),
                ("area rel. error", self.area_rel_err), ("hausdorff", self.hausdorff),
                ("mean surface distance", self.mean_distance), ("max |f| on sdf mesh", self.mesh_sdf_residual),
                ("mask IoU (mean)", self.mask_iou), ("mask IoU per view", self.view_iou),
                ("depth MAE (mean)", self.depth_mae), ("depth max error", self.depth_max),
                ("blend max |f_smooth - f_hard|", self.blend_max_deviation),
                ("blend volume diff", self.blend_volume_diff), ("sheet", self.sheet)]
        w = max(len(k) for k, _ in rows)
        lines = [f"{k:<{w}}  {fmt(v)}" for k, v in rows]
        lines.append(f"{'distance method':<{w}}  {self.distance_method}")
        lines += [f"{'note':<{w}}  {n}" for n in self.notes]
        return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# Reference solids
# ---------------------------------------------------------------------------------------------

def hard_version(node: Node) -> Node:
    """A copy of ``node`` with every smooth boolean replaced by its hard counterpart.

    Parameters are shared with ``node`` (the Dr.Jit variables are not copied).
    """
    from .program.ops import Boolean

    def rebuild(n: Node) -> Node:
        kids = tuple(rebuild(c) for c in n.children)
        if not (any(a is not b for a, b in zip(kids, n.children)) or (isinstance(n, Boolean) and n.smooth)):
            return n
        if isinstance(n, Boolean) and n.smooth:
            return n.derived(children=kids, smooth=False, drop_params=("k",))
        return n.derived(children=kids)

    return rebuild(node)


def is_smooth(node: Node) -> bool:
    from .program.ops import Boolean
    return any(isinstance(n, Boolean) and n.smooth for n in node.walk())


def manifold_to_trimesh(man):
    import trimesh

    m = man.to_mesh()
    return trimesh.Trimesh(np.asarray(m.vert_properties)[:, :3].astype(np.float64),
                           np.asarray(m.tri_verts).astype(np.int64), process=False)


# ---------------------------------------------------------------------------------------------
# Mitsuba helpers: ray-parity containment and mesh renders
# ---------------------------------------------------------------------------------------------

def _mi():
    from .backend import set_default_variant

    return set_default_variant()


def mitsuba_scene(mesh):
    """A Mitsuba scene holding ``mesh`` (a trimesh) as a native triangle mesh."""
    mi = _mi()
    mm = mi.Mesh("body", len(mesh.vertices), len(mesh.faces))
    p = mi.traverse(mm)
    p["vertex_positions"] = mi.Float(np.asarray(mesh.vertices, dtype=np.float32).ravel())
    p["faces"] = mi.UInt32(np.asarray(mesh.faces, dtype=np.uint32).ravel())
    p.update()
    return mi.load_dict({"type": "scene", "body": mm})


# Three fixed, irrational-looking directions: a ray grazing an edge in one rarely does in all.
_PARITY_DIRS = np.array([[0.5773, 0.5774, 0.5775], [-0.6142, 0.3271, 0.7182], [0.2113, -0.8391, 0.5012]])


def contains(scene, points: np.ndarray, max_crossings: int = 256) -> np.ndarray:
    """Inside test of a closed mesh by ray parity, majority vote over three directions."""
    import drjit as dr
    mi = _mi()
    votes = np.zeros(len(points), dtype=np.int32)
    o0 = mi.Point3f(np.ascontiguousarray(points.T, dtype=np.float32))
    for d in _PARITY_DIRS:
        d = d / np.linalg.norm(d)
        ray = mi.Ray3f(o0, mi.Vector3f(*[float(x) for x in d]))
        count = mi.UInt32(0)
        active = mi.Bool(True)
        for _ in range(max_crossings):
            si = scene.ray_intersect(ray, active)
            hit = active & si.is_valid()
            count += dr.select(hit, mi.UInt32(1), mi.UInt32(0))
            # Restart just past the hit: spawn offsets along the normal, which could skip a sheet.
            ray = mi.Ray3f(dr.select(hit, si.p + ray.d * 1e-5, ray.o), ray.d)
            active = hit
            dr.eval(count, ray.o, active)
            if not dr.any(active):
                break
        votes += (np.asarray(count) % 2).astype(np.int32)
    return votes >= 2


def view_cameras(lo, hi, views: int, fov: float = 40.0) -> list[Camera]:
    """``views`` cameras on a spiral around the box (lo, hi), each framing the whole box."""
    c = 0.5 * (lo + hi)
    r = max(0.5 * float(np.linalg.norm(hi - lo)), 1e-3)
    dist = 1.15 * r / math.sin(math.radians(0.5 * fov))
    cams = []
    for i in range(views):
        az = math.radians(35.0 + 360.0 * i / max(views, 1))
        el = math.radians(25.0 - 40.0 * i / max(views - 1, 1)) if views > 1 else math.radians(25.0)
        d = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
        cams.append(Camera(origin=tuple(c + dist * d), target=tuple(c), up=(0.0, 0.0, 1.0), fov=fov))
    return cams


def render_mesh_depth(scene, camera: Camera, resolution, spp: int, seed: int = 0):
    """(depth, coverage) images of a Mitsuba mesh scene from ``spp`` jittered rays a pixel.

    depth: mean ray distance of the samples that hit (0 where none did); coverage: hit fraction.
    """
    import drjit as dr
    mi = _mi()
    w, h = (int(v) for v in resolution)
    box = scene.bbox()  # clip planes as sdfcsg.render derives them (depth counts from the near plane)
    bounds = (np.array(box.min, dtype=np.float64), np.array(box.max, dtype=np.float64)) if box.valid() else None
    sensor = mi.load_dict(camera.sensor_dict((w, h), spp=spp, bounds=bounds))
    sampler = mi.load_dict({"type": "independent", "sample_count": spp})
    sampler.seed(seed, w * h * spp)
    pix = dr.arange(mi.UInt32, w * h * spp) // spp
    pos = (mi.Point2f(mi.Float(pix % w), mi.Float(pix // w)) + sampler.next_2d()) / mi.ScalarVector2f(w, h)
    ray, _ = sensor.sample_ray(0.0, 0.5, pos, mi.Point2f(0.5))
    si = scene.ray_intersect(ray)
    hit = np.asarray(si.is_valid(), dtype=np.float64).reshape(h, w, spp)
    t = np.where(hit > 0, np.asarray(si.t, dtype=np.float64).reshape(h, w, spp), 0.0)
    cov = hit.mean(axis=2)
    depth = np.divide(t.sum(axis=2), hit.sum(axis=2), out=np.zeros((h, w)), where=hit.sum(axis=2) > 0)
    return depth, cov


def _sdf_render(body, camera, resolution, spp, notes):
    """(depth, coverage) of the SDF body from ``sdfcsg.render``, or None when it is missing."""
    try:
        from .render import render
    except ImportError as e:
        notes.append(f"SDF render skipped: sdfcsg.render not available ({e})")
        return None
    try:
        depth = render(body, camera=camera, resolution=resolution, spp=spp, aov="depth")
        mask = render(body, camera=camera, resolution=resolution, spp=spp, aov="mask")
    except Exception as e:  # noqa: BLE001  (the report must survive a renderer failure, and says so)
        notes.append(f"SDF render failed: {type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}")
        return None
    return _plane(np.asarray(depth, dtype=np.float64)), _plane(np.asarray(mask, dtype=np.float64))


def _plane(img):
    img = np.asarray(img)
    return img[..., 0] if img.ndim == 3 else img


# ---------------------------------------------------------------------------------------------
# The report
# ---------------------------------------------------------------------------------------------

def _check_int(v, name, lo):
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
        raise ValueError(f"{name}: expected an integer >= {lo}, got {v!r}")
    return int(v)


def _surface_distances(a, b, n: int, seed: int):
    """(hausdorff, mean) between meshes a and b from n samples on each (see DISTANCE_METHOD)."""
    import trimesh

    out = []
    for i, (src, dst) in enumerate(((a, b), (b, a))):
        pts, _ = trimesh.sample.sample_surface(src, n, seed=seed + i)
        _, dist, _ = trimesh.proximity.closest_point(dst, pts)
        out.append(dist)
    d = np.concatenate(out)
    return float(d.max()), float(d.mean())


def _near_points(mesh, n, sigma, rng):
    import trimesh

    pts, fi = trimesh.sample.sample_surface(mesh, n, seed=int(rng.integers(2**31)))
    return pts + mesh.face_normals[fi] * rng.normal(0.0, sigma, (n, 1))


def compare(body: Node, points: int = 100_000, seed: int = 0, views: int = 3, sheet=None, *,
            edge_length: float = 0.02, segments: int = 128, resolution=(128, 128), spp: int = 4,
            distance_samples: int = 10_000) -> CompareReport:
    """Compare ``body``'s SDF against its exact mesh-boolean counterpart; see :class:`CompareReport`.

    ``points``: random test points (half uniform in the padded bounding box, half near the
    reference surface). ``views``: rendered views for mask IoU / depth error (0 to skip).
    ``sheet``: path of a PNG image sheet (SDF depth | mesh depth | difference per view).
    """
    if not isinstance(body, Node):
        raise TypeError(f"body: expected an sdfcsg node, got {type(body).__name__}")
    points = _check_int(points, "points", 2)
    views = _check_int(views, "views", 0)
    spp = _check_int(spp, "spp", 1)
    distance_samples = _check_int(distance_samples, "distance_samples", 1)
    if sheet is not None and not os.fspath(sheet).lower().endswith(".png"):
        raise ValueError(f"sheet: expected a .png path, got {os.fspath(sheet)!r}")
    notes: list[str] = []
    rng = np.random.default_rng(seed)

    sdf_mesh = to_mesh(body, edge_length=edge_length)
    if len(sdf_mesh.faces) == 0:
        raise ValueError(f"body: {body.label()!r} is empty at edge_length={edge_length}; nothing to compare")
    smooth = is_smooth(body)
    hard = hard_version(body) if smooth else body
    try:
        ref_mesh = manifold_to_trimesh(hard.to_manifold(segments))
        reference = "exact-hard" if smooth else "exact"
    except NoExactMeshError as e:
        ref_mesh = sdf_mesh
        reference = "sdf-mesh"
        notes.append(f"no exact counterpart ({e}); compared against the SDF mesh only")
    if smooth:
        notes.append("smooth booleans: reference is the hard body; the blend deviation is reported")
    if len(ref_mesh.faces) == 0:
        notes.append("the exact mesh is empty")
    ref_scene = mitsuba_scene(ref_mesh)

    # Sign agreement: SDF sign against containment in the reference mesh.
    lo = np.minimum(sdf_mesh.bounds[0], ref_mesh.bounds[0]) if len(ref_mesh.faces) else sdf_mesh.bounds[0]
    hi = np.maximum(sdf_mesh.bounds[1], ref_mesh.bounds[1]) if len(ref_mesh.faces) else sdf_mesh.bounds[1]
    pad = 0.1 * (hi - lo)
    n_uni = points // 2
    uni = rng.uniform(lo - pad, hi + pad, (n_uni, 3))
    near_src = ref_mesh if len(ref_mesh.faces) else sdf_mesh
    near = _near_points(near_src, points - n_uni, 2.0 * edge_length, rng)
    agree = []
    for P in (uni, near):
        inside_sdf = np.asarray(body.sdf(P)) < 0
        inside_ref = contains(ref_scene, P) if len(ref_mesh.faces) else np.zeros(len(P), bool)
        agree.append(float(np.mean(inside_sdf == inside_ref)))

    vol_ref = float(ref_mesh.volume) if len(ref_mesh.faces) else 0.0
    area_ref = float(ref_mesh.area)
    vol_sdf, area_sdf = float(sdf_mesh.volume), float(sdf_mesh.area)
    if reference == "sdf-mesh" or len(ref_mesh.faces) == 0:
        hd = md = None
    else:
        hd, md = _surface_distances(sdf_mesh, ref_mesh, distance_samples, seed)
    import trimesh

    mpts, _ = trimesh.sample.sample_surface(sdf_mesh, distance_samples, seed=seed + 7)
    residual = float(np.abs(np.asarray(body.sdf(mpts))).max())

    report = CompareReport(
        body=body.label(), reference=reference, edge_length=float(edge_length), segments=int(segments),
        points=points, sign_agreement=agree[0], sign_agreement_near=agree[1],
        volume_sdf=vol_sdf, volume_ref=vol_ref, volume_rel_err=_rel(vol_sdf, vol_ref),
        area_sdf=area_sdf, area_ref=area_ref, area_rel_err=_rel(area_sdf, area_ref),
        hausdorff=hd, mean_distance=md, mesh_sdf_residual=residual, distance_samples=distance_samples,
        views=views, resolution=tuple(int(v) for v in resolution), notes=notes)
    if smooth:
        _blend(report, body, hard, sdf_mesh, ref_mesh, edge_length, distance_samples, rng)
    if views:
        _views(report, body, ref_scene, lo, hi, views, resolution, spp, seed, sheet)
    elif sheet is not None:
        notes.append("sheet not written: views=0")
    return report


def _rel(a, b):
    return float(abs(a - b) / abs(b)) if b else float("inf") if a else 0.0


def _blend(report, body, hard, sdf_mesh, ref_mesh, edge_length, n, rng):
    """Blend deviation: max |f_smooth - f_hard| at points near either surface, volume difference."""
    pts = [_near_points(sdf_mesh, n, edge_length, rng)]
    if len(ref_mesh.faces) and ref_mesh is not sdf_mesh:
        pts.append(_near_points(ref_mesh, n, edge_length, rng))
    P = np.concatenate(pts)
    fs, fh = np.asarray(body.sdf(P)), np.asarray(hard.sdf(P))
    band = np.minimum(np.abs(fs), np.abs(fh)) < 2.0 * edge_length
    report.blend_max_deviation = float(np.abs(fs - fh)[band].max()) if band.any() else 0.0
    hard_vol = report.volume_ref if report.reference == "exact-hard" else float(to_mesh(hard, edge_length).volume)
    report.blend_volume_diff = float(report.volume_sdf - hard_vol)


def _views(report, body, ref_scene, lo, hi, views, resolution, spp, seed, sheet):
    cams = view_cameras(lo, hi, views)
    mesh_imgs = [render_mesh_depth(ref_scene, cam, resolution, spp, seed) for cam in cams]
    sdf_imgs = []
    for cam in cams:
        r = _sdf_render(body, cam, resolution, spp, report.notes)
        if r is None:
            sdf_imgs = None
            break
        sdf_imgs.append(r)
    if sdf_imgs is not None:
        for (sd, sm), (md, mm) in zip(sdf_imgs, mesh_imgs):
            inter, union = np.minimum(sm, mm).sum(), np.maximum(sm, mm).sum()
            report.view_iou.append(float(inter / union) if union else 1.0)
            full = (sm >= 1.0 - 1e-6) & (mm >= 1.0 - 1e-6)
            err = np.abs(sd - md)[full]
            report.view_depth_mae.append(float(err.mean()) if err.size else 0.0)
            report.depth_max = max(report.depth_max or 0.0, float(err.max()) if err.size else 0.0)
        report.mask_iou = float(np.mean(report.view_iou))
        report.depth_mae = float(np.mean(report.view_depth_mae))
    if sheet is not None:
        report.sheet = write_sheet(sheet, sdf_imgs, mesh_imgs, report.body)


def write_sheet(path, sdf_imgs, mesh_imgs, title: str) -> str:
    """PNG sheet: one row per view, SDF depth | mesh depth | |difference| (SDF column blank if None)."""
    import matplotlib
    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    path = os.fspath(path)
    if not path.lower().endswith(".png"):
        raise ValueError(f"sheet: expected a .png path, got {path!r}")
    n = len(mesh_imgs)
    fig, axes = plt.subplots(n, 3, figsize=(9, 3 * n), squeeze=False)
    for r, (md, mc) in enumerate(mesh_imgs):
        sd, sc_ = sdf_imgs[r] if sdf_imgs else (None, None)
        hits = [img[cov > 0.999] for img, cov in ((md, mc), (sd, sc_)) if img is not None]
        hits = np.concatenate(hits) if hits else np.zeros(0)
        vmin, vmax = (float(hits.min()), float(hits.max())) if hits.size else (0.0, 1.0)
        diff = None
        if sd is not None:  # only where both are fully covered: silhouettes mix depth with misses
            diff = np.where((sc_ > 0.999) & (mc > 0.999), np.abs(sd - md), 0.0)
        panels = [("SDF depth", sd, sc_), ("mesh depth", md, mc), ("|difference|", diff, None)]
        for c, (name, img, cov) in enumerate(panels):
            ax = axes[r, c]
            ax.set_axis_off()
            ax.set_title(f"view {r}: {name}", fontsize=9)
            if img is None:
                ax.text(0.5, 0.5, "not available", ha="center", va="center", transform=ax.transAxes)
                continue
            if cov is not None:  # background (no hit) drawn white, not as depth 0
                ax.imshow(np.where(cov > 0, img, np.nan), cmap="viridis", vmin=vmin, vmax=vmax)
            else:
                im = ax.imshow(img, cmap="magma", vmin=0)
                fig.colorbar(im, ax=ax, fraction=0.046)
    fig.suptitle(title)
    fig.tight_layout()
    try:
        write_atomic(path, lambda tmp: fig.savefig(tmp, dpi=80))
    finally:
        plt.close(fig)
    return path
