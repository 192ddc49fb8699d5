"""SDF -> triangle mesh: chunked Dr.Jit grid evaluation, marching cubes, and file export.

The grid is evaluated in z-slabs (each slab one Dr.Jit kernel over index arithmetic), so the
Dr.Jit temporaries of deep trees stay bounded by ``chunk_samples`` whatever the grid size; only
the float32 grid itself (4 bytes a sample) is held whole for scikit-image's marching cubes.

Marching cubes rounds every sharp edge (its vertices lie on cube edges, so the nearest one sits
up to a voxel from a CSG crease); ``method="exact"`` meshes bodies of hard booleans with
manifold3d instead (``to_manifold``), keeping the edges. Exported files in formats that hold
vertex colours (:data:`COLOR_FORMATS`) carry each vertex's albedo.
"""

from __future__ import annotations

import io
import math
import os
import sys
from dataclasses import dataclass

import drjit as dr
import numpy as np

from .backend import Array3f, Float, Int32, UInt32
from .fileio import write_atomic
from .program.nodes import DEFAULT_SEGMENTS, Node, NoExactMeshError

#: Samples per Dr.Jit kernel launch (one z-slab holds at most this many).
DEFAULT_CHUNK_SAMPLES = 1 << 22
#: Refuse grids above this many samples (4 bytes each) instead of exhausting memory.
DEFAULT_MAX_SAMPLES = 1 << 30
#: Empty cells added around ``bounds()`` on every side.
PAD_CELLS = 2
FORMATS = ("stl", "obj", "ply", "glb", "3mf")
#: Formats written with per-vertex colours (the albedo), and their encoding: glTF's COLOR_0 is
#: linear; PLY and OBJ colours are read as sRGB by viewers, like image pixels.
COLOR_FORMATS = {"glb": "linear", "ply": "srgb", "obj": "srgb"}
METHODS = ("marching_cubes", "exact")


@dataclass(frozen=True)
class Grid:
    """A regular lattice: sample ``(i, j, k)`` sits at ``(start + (i, j, k)) * spacing``."""

    start: tuple[int, int, int]
    shape: tuple[int, int, int]
    spacing: float

    @property
    def origin(self) -> np.ndarray:
        return np.asarray(self.start, dtype=np.float64) * self.spacing

    @property
    def size(self) -> int:
        return int(np.prod(self.shape))

    def points(self) -> np.ndarray:
        """All sample positions, (size, 3), in the grid's C order (for tests and small grids)."""
        axes = [self.spacing * np.arange(s, s + n) for s, n in zip(self.start, self.shape)]
        return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)


def make_grid(node: Node, edge_length: float, bounds=None, max_samples: int = DEFAULT_MAX_SAMPLES) -> Grid:
    """Lattice covering ``bounds`` (default ``node.bounds()``) padded by :data:`PAD_CELLS` cells.

    The lattice is aligned to integer multiples of ``edge_length``, so meshes do not depend on
    how loose the bounds are (and axis-aligned faces at round coordinates hit samples exactly,
    which :func:`evaluate_grid` handles).
    """
    if isinstance(edge_length, bool) or not isinstance(edge_length, (int, float, np.integer, np.floating)):
        raise TypeError(f"edge_length: expected a number, got {type(edge_length).__name__}")
    h = float(edge_length)
    if not (math.isfinite(h) and h > 0):
        raise ValueError(f"edge_length: must be a finite number > 0, got {edge_length!r}")
    if bounds is None:
        lo, hi = (np.asarray(b, dtype=np.float64) for b in node.bounds())
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
            raise ValueError(f"bounds: body {node.label()!r} is unbounded (bounds() = {lo.tolist()}, "
                             f"{hi.tolist()}); pass bounds=(lo, hi) to mesh a finite piece of it")
    else:
        lo, hi = _check_bounds(bounds)
    if np.any(lo > hi):
        lo = hi = np.zeros(3)  # empty body: a tiny grid that yields no surface
    i0 = np.floor(lo / h) - PAD_CELLS
    i1 = np.ceil(hi / h) + PAD_CELLS
    shape = tuple(int(n) for n in (i1 - i0 + 1))
    size = int(np.prod(shape, dtype=np.float64))
    if size > max_samples:
        raise ValueError(f"edge_length: {h} gives a {shape[0]}x{shape[1]}x{shape[2]} grid ({size:.3g} samples), "
                         f"above max_samples={max_samples:.3g}; use a larger edge_length or tighter bounds")
    return Grid(start=tuple(int(v) for v in i0), shape=shape, spacing=h)


def _progress(total: int, enabled):
    from tqdm import tqdm

    if enabled is None:
        enabled = total >= 8 and sys.stderr.isatty()
    return tqdm(total=total, desc="sdf grid", unit="slab", disable=not enabled, leave=False)


def evaluate_grid(node: Node, grid: Grid, chunk_samples: int = DEFAULT_CHUNK_SAMPLES, progress=None,
                  nudge: bool = True) -> np.ndarray:
    """Float32 SDF samples, shape ``grid.shape`` (x, y, z), evaluated slab by slab along z.

    ``nudge``: replace exact zeros by ``1e-4 * spacing`` (outside). Samples exactly on the level
    (axis-aligned faces on lattice planes) are marching cubes' classic failure case: vertices
    collapse onto the sample and merging can pinch the surface. The nudge makes the
    inside/outside call explicit; such faces then count as outside, so their edges chamfer like
    a sampled box's.
    """
    if isinstance(chunk_samples, bool) or not isinstance(chunk_samples, (int, np.integer)) or chunk_samples < 1:
        raise ValueError(f"chunk_samples: expected a positive integer, got {chunk_samples!r}")
    nx, ny, nz = grid.shape
    layer = nx * ny
    slab = max(1, min(nz, int(chunk_samples) // layer))
    out = np.empty((nz, ny, nx), dtype=np.float32)
    h = float(grid.spacing)
    sx, sy, sz = grid.start
    with dr.suspend_grad(), _progress(math.ceil(nz / slab), progress) as bar:
        for k0 in range(0, nz, slab):
            nk = min(slab, nz - k0)
            idx = dr.arange(UInt32, nk * layer)
            # Integer lattice coordinates times h: the same float32 position for a sample
            # whichever grid it belongs to.
            i = Int32(idx % nx) + sx
            j = Int32((idx // nx) % ny) + sy
            k = Int32(idx // layer) + dr.opaque(Int32, k0 + sz)  # opaque: one kernel for all slabs
            p = Array3f(Float(i) * h, Float(j) * h, Float(k) * h)
            d = node.distance(p)
            s = np.asarray(d, dtype=np.float32).reshape(nk, ny, nx)
            del d
            bad = int(np.count_nonzero(~np.isfinite(s)))
            if bad:
                raise ValueError(f"body {node.label()!r}: the SDF is not finite at {bad} grid samples")
            if nudge:
                s[s == 0] = np.float32(1e-4 * h)
            out[k0:k0 + nk] = s
            bar.update(1)
    return out.transpose(2, 1, 0)


def mesh_from_grid(vol: np.ndarray, grid: Grid):
    """Marching cubes of the zero level set; a ``trimesh.Trimesh`` with outward normals."""
    import trimesh
    from skimage import measure

    vol = vol.copy()
    # The outermost samples are forced outside, so the surface closes even where a body's
    # bounds() were not conservative (the mesh is then clipped to the grid).
    for axis in range(3):
        for end in (0, -1):
            sl = [slice(None)] * 3
            sl[axis] = end
            vol[tuple(sl)] = np.maximum(vol[tuple(sl)], np.float32(grid.spacing))
    if not (vol < 0).any():
        return trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64), process=False)
    verts, faces, _, _ = measure.marching_cubes(vol, level=0.0, spacing=(grid.spacing,) * 3,
                                                gradient_direction="descent", allow_degenerate=False)
    verts = verts.astype(np.float64) + grid.origin
    mesh = trimesh.Trimesh(verts, faces, process=False)
    # skimage shares vertices along cube edges already; merging exact duplicates only.
    mesh.merge_vertices(digits_vertex=12)
    mesh.remove_unreferenced_vertices()
    # skimage's winding is outward for "descent" here; the check keeps it so if that ever changes.
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def to_mesh(node: Node, edge_length: float = 0.02, *, method: str = "marching_cubes", segments: int = DEFAULT_SEGMENTS,
            bounds=None, chunk_samples: int = DEFAULT_CHUNK_SAMPLES, max_samples: int = DEFAULT_MAX_SAMPLES,
            progress=None):
    """Triangle mesh of ``node``'s zero level set sampled every ``edge_length``.

    ``method``: ``"marching_cubes"`` (default; any body, sharp edges rounded to the grid) or
    ``"exact"``: the solid from exact mesh booleans (``node.to_manifold(segments)``), whose
    edges are sharp; only for bodies of hard booleans (else :class:`NoExactMeshError` naming
    the node) and ignoring ``edge_length`` and the grid options. ``bounds=(lo, hi)`` overrides
    ``node.bounds()`` (required for unbounded bodies such as a plane; the result is then
    clipped to the box). ``progress``: tqdm bar over slabs (None: only on a terminal for large
    grids). Returns a watertight, consistently wound ``trimesh.Trimesh`` with outward normals
    (empty when the body is empty).
    """
    if not isinstance(node, Node):
        raise TypeError(f"node: expected an sdfcsg node, got {type(node).__name__}")
    if method not in METHODS:
        raise ValueError(f"method: expected one of {', '.join(map(repr, METHODS))}, got {method!r}")
    if method == "exact":
        return exact_mesh(node, segments, bounds=bounds)
    grid = make_grid(node, edge_length, bounds=bounds, max_samples=max_samples)
    body = node
    if bounds is not None:
        from .program.ops import Intersection
        from .program.primitives import Box

        lo, hi = (np.asarray(b, dtype=np.float64).reshape(3) for b in bounds)
        body = Intersection(node, Box(size=hi - lo, center=0.5 * (lo + hi)))
    vol = evaluate_grid(body, grid, chunk_samples=chunk_samples, progress=progress)
    return mesh_from_grid(vol, grid)


def exact_mesh(node: Node, segments: int = DEFAULT_SEGMENTS, bounds=None):
    """``node.to_manifold(segments)`` as a ``trimesh.Trimesh`` (clipped to ``bounds=(lo, hi)``).

    Raises :class:`NoExactMeshError` naming the node when the body has smooth booleans,
    rounding or shells (nodes without an exact mesh-boolean counterpart).
    """
    import trimesh

    try:
        man = node.to_manifold(segments)
    except NoExactMeshError as e:
        raise NoExactMeshError(f"method='exact': {e}") from None
    if bounds is not None:
        import manifold3d as m3

        lo, hi = _check_bounds(bounds)
        man = man ^ m3.Manifold.cube(tuple(hi - lo)).translate(tuple(lo))
    m = man.to_mesh()
    mesh = trimesh.Trimesh(np.asarray(m.vert_properties)[:, :3].astype(np.float64),
                           np.asarray(m.tri_verts).astype(np.int64), process=False)
    mesh.remove_unreferenced_vertices()
    return mesh


def _check_bounds(bounds):
    try:
        lo, hi = (np.asarray(b, dtype=np.float64).reshape(3) for b in bounds)
    except (TypeError, ValueError):
        raise ValueError(f"bounds: expected (lo, hi), two 3-vectors, got {bounds!r}") from None
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(lo < hi)):
        raise ValueError(f"bounds: need finite lo < hi in every axis, got {lo.tolist()}, {hi.tolist()}")
    return lo, hi


def vertex_albedo(node: Node, vertices) -> np.ndarray:
    """Linear albedo (n, 3) of ``node`` at the points ``vertices`` (n, 3): what a render shows there."""
    v = np.ascontiguousarray(np.asarray(vertices, dtype=np.float32).reshape(-1, 3).T)
    if v.shape[1] == 0:
        return np.zeros((0, 3), dtype=np.float32)
    with dr.suspend_grad():
        _, a = node.sdf_albedo(Array3f(v))
        return np.asarray(a, dtype=np.float32).T.copy()


def colored(mesh, node: Node, encoding: str = "srgb"):
    """A copy of ``mesh`` whose vertex colours are ``node``'s albedo (8-bit, ``"srgb"`` or ``"linear"``)."""
    import trimesh

    a = np.clip(vertex_albedo(node, mesh.vertices), 0.0, 1.0)
    if encoding == "srgb":
        from .images import srgb_encode

        a = srgb_encode(a)
    elif encoding != "linear":
        raise ValueError(f"encoding: expected 'srgb' or 'linear', got {encoding!r}")
    rgba = np.concatenate([np.round(a * 255.0), np.full((len(a), 1), 255.0)], axis=1).astype(np.uint8)
    out = mesh.copy()
    out.visual = trimesh.visual.ColorVisuals(out, vertex_colors=rgba)
    return out


def export(node: Node, path, edge_length: float = 0.02, **kw):
    """Mesh ``node`` (see :func:`to_mesh`, e.g. ``method="exact"``) and write it to ``path``
    atomically; returns the mesh written.

    The format follows the suffix: .stl, .obj, .ply, .glb or .3mf; OBJ, PLY and GLB files carry
    the albedo as vertex colours (:data:`COLOR_FORMATS`). An empty body raises ValueError and
    writes nothing.
    """
    path = os.fspath(path)
    fmt = _format(path)
    mesh = to_mesh(node, edge_length=edge_length, **kw)
    if len(mesh.faces) == 0:
        how = f"method={kw['method']!r}" if kw.get("method", "marching_cubes") != "marching_cubes" \
            else f"edge_length={edge_length}"
        raise ValueError(f"{path}: body {node.label()!r} is empty (no surface at {how}); nothing written")
    if fmt in COLOR_FORMATS:
        mesh = colored(mesh, node, COLOR_FORMATS[fmt])
    write_mesh(mesh, path, fmt)
    return mesh


def _format(path: str) -> str:
    fmt = os.path.splitext(path)[1].lower().lstrip(".")
    if fmt not in FORMATS:
        raise ValueError(f"{path}: unknown mesh format {fmt or '(no suffix)'!r}; use one of "
                         f"{', '.join('.' + f for f in FORMATS)}")
    return fmt


def write_mesh(mesh, path, fmt: str | None = None) -> None:
    """Write a trimesh to ``path`` atomically (:func:`sdfcsg.fileio.write_atomic`)."""
    path = os.fspath(path)
    fmt = fmt or _format(path)
    data = export_3mf(mesh) if fmt == "3mf" else mesh.export(file_type=fmt)
    write_atomic(path, data)


def export_3mf(mesh, unit: str = "millimeter") -> bytes:
    """Minimal 3MF core-spec package (one object, one build item) written with the stdlib.

    trimesh's own 3MF writer needs lxml, which sdfcsg does not depend on.
    """
    import zipfile
    from xml.sax.saxutils import quoteattr

    v = np.asarray(mesh.vertices, dtype=np.float64)
    f = np.asarray(mesh.faces, dtype=np.int64)
    verts = "".join(f'<vertex x="{x:.9g}" y="{y:.9g}" z="{z:.9g}"/>' for x, y, z in v)
    tris = "".join(f'<triangle v1="{a}" v2="{b}" v3="{c}"/>' for a, b, c in f)
    model = ('<?xml version="1.0" encoding="UTF-8"?>\n'
             f'<model unit={quoteattr(unit)} xml:lang="en-US" '
             'xmlns="http://schemas.microsoft.com/3dmanufacturing/core/2015/02">'
             '<resources><object id="1" type="model"><mesh>'
             f'<vertices>{verts}</vertices><triangles>{tris}</triangles>'
             '</mesh></object></resources><build><item objectid="1"/></build></model>')
    content_types = ('<?xml version="1.0" encoding="UTF-8"?>\n'
                     '<Types xmlns="http://schemas.openxmlformats.org/package/2006/content-types">'
                     '<Default Extension="rels" '
                     'ContentType="application/vnd.openxmlformats-package.relationships+xml"/>'
                     '<Default Extension="model" '
                     'ContentType="application/vnd.ms-package.3dmanufacturing-3dmodel+xml"/>'
                     '</Types>')
    rels = ('<?xml version="1.0" encoding="UTF-8"?>\n'
            '<Relationships xmlns="http://schemas.openxmlformats.org/package/2006/relationships">'
            '<Relationship Target="/3D/3dmodel.model" Id="rel0" '
            'Type="http://schemas.microsoft.com/3dmanufacturing/2013/01/3dmodel"/></Relationships>')
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as z:
        z.writestr("[Content_Types].xml", content_types)
        z.writestr("_rels/.rels", rels)
        z.writestr("3D/3dmodel.model", model)
    return buf.getvalue()


def genus(mesh) -> int:
    """Genus of a closed connected orientable mesh, from its Euler characteristic."""
    return (2 - int(mesh.euler_number)) // 2


def _node_methods(mesh_of=to_mesh, write=export):
    """``Node.to_mesh``/``Node.export`` (the README's API) are this module's functions, attached
    here because :mod:`sdfcsg.program.nodes` sits below this module; importing ``sdfcsg`` imports it."""

    def to_mesh(self, edge_length: float = 0.02, **kw):
        """Triangle mesh (``trimesh.Trimesh``) of the SDF's zero level set, sampled at ``edge_length``;
        ``method="exact"``: the manifold3d solid (see :func:`sdfcsg.mesh.to_mesh` for all options)."""
        return mesh_of(self, edge_length=edge_length, **kw)

    def export(self, path, edge_length: float = 0.02, **kw):
        """Write the mesh (as :meth:`to_mesh`) to ``path`` atomically; the format follows the suffix
        (stl, obj, ply, glb, 3mf; OBJ, PLY and GLB carry the albedo as vertex colours)."""
        return write(self, path, edge_length=edge_length, **kw)

    Node.to_mesh = to_mesh
    Node.export = export


_node_methods()
