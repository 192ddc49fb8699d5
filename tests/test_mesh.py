import xml.etree.ElementTree as ET
import zipfile

import numpy as np
import pytest
import trimesh
from csg_random import random_tree

import sdfcsg as sc
from sdfcsg import mesh as M
from sdfcsg.scene import Scene

EDGE = 0.02


def three_holes():
    c = sc.cylinder(0.4, 3.0)
    return (sc.sphere(1.0) & sc.box(1.6)) - c - c.rotate(90, (1, 0, 0)) - c.rotate(90, (0, 1, 0))


def plane_cube():
    """The cube [-0.5, 0.5]^3 as six half-spaces: its faces are exactly zero on lattice samples."""
    normals = [(1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)]
    return sc.intersection(*[sc.plane(n, 0.5) for n in normals])


# (body factory, genus)
EXACT_BODIES = {
    "sphere": (lambda: sc.sphere(1.0), 0),
    "box_minus_cylinder": (lambda: sc.box(1.6) - sc.cylinder(0.4, 3.0), 1),
    "three_holes": (three_holes, 5),
    "torus_rotated": (lambda: sc.torus(0.8, 0.3).rotate(30, (1, 1, 0)).translate((0.2, -0.1, 0.3)), 1),
    "capsule_union_box": (lambda: sc.capsule((-0.6, 0, 0), (0.6, 0.2, 0.1), 0.3) | sc.box((0.5, 0.9, 0.4)), 0),
}


def assert_closed(mesh):
    assert len(mesh.faces) > 0
    assert mesh.is_watertight
    assert mesh.is_winding_consistent
    assert mesh.volume > 0
    # vertices merged: no two vertices at one position
    assert len(np.unique(mesh.vertices, axis=0)) == len(mesh.vertices)


def assert_outward(mesh, body):
    """The SDF grows along the face normals (outward), by area (crease slivers may not)."""
    c, n = mesh.triangles_center, mesh.face_normals
    eps = 0.25 * EDGE
    grows = np.asarray(body.sdf(c + eps * n)) > np.asarray(body.sdf(c - eps * n))
    assert np.sum(mesh.area_faces * grows) / mesh.area > 0.99


@pytest.mark.parametrize("name", sorted(EXACT_BODIES))
def test_mesh_watertight_genus_volume(name):
    make, genus = EXACT_BODIES[name]
    body = make()
    mesh = body.to_mesh()
    assert_closed(mesh)
    assert_outward(mesh, body)
    assert mesh.body_count == 1
    assert M.genus(mesh) == genus
    exact = body.to_manifold().volume()
    assert mesh.volume == pytest.approx(exact, rel=0.01)


@pytest.mark.parametrize("hard_only", [True, False], ids=["hard", "smooth"])
def test_random_trees_watertight(hard_only):
    rng = np.random.default_rng(2024 if hard_only else 2025)
    for _ in range(6):
        body = random_tree(rng, int(rng.integers(2, 6)), hard_only=hard_only)
        mesh = body.to_mesh(0.03)
        assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0, body.to_dict()
        if hard_only:
            assert mesh.volume == pytest.approx(body.to_manifold(96).volume(), rel=0.05)


def test_finer_edge_converges():
    body = EXACT_BODIES["box_minus_cylinder"][0]()
    exact = body.to_manifold().volume()
    coarse = abs(body.to_mesh(0.08).volume - exact)
    fine = abs(body.to_mesh(0.02).volume - exact)
    assert fine < coarse


def test_exact_zero_samples_stay_watertight():
    body = plane_cube()
    grid = M.make_grid(body, EDGE, bounds=([-0.5] * 3, [0.5] * 3))
    raw = M.evaluate_grid(body, grid, nudge=False)
    assert (raw == 0).sum() > 1000  # the case under test really occurs
    nudged = M.evaluate_grid(body, grid)
    assert not (nudged == 0).any()
    mesh = M.mesh_from_grid(nudged, grid)
    assert_closed(mesh)
    assert M.genus(mesh) == 0
    assert mesh.volume == pytest.approx(1.0, rel=0.01)


def test_surface_closes_at_grid_border():
    # bounds() that are not conservative (here: a grid inside the sphere) still give a closed mesh
    body = sc.sphere(1.0)
    grid = M.make_grid(body, 0.05, bounds=([-0.5] * 3, [0.5] * 3))
    mesh = M.mesh_from_grid(M.evaluate_grid(body, grid), grid)
    assert_closed(mesh)
    assert np.all(mesh.bounds[1] - mesh.bounds[0] < 1.3)


def test_box_faces_on_samples():
    # A box of size 1 at edge 0.02 puts its faces on lattice planes (0.5 = 25 * 0.02).
    body = sc.box(1.0)
    mesh = body.to_mesh(EDGE)
    assert_closed(mesh)
    assert M.genus(mesh) == 0
    assert mesh.volume == pytest.approx(1.0, rel=0.01)
    assert np.allclose(mesh.bounds, [[-0.5] * 3, [0.5] * 3], atol=1e-4)


def test_sphere_exact_zero_samples():
    body = sc.sphere(1.0)
    grid = M.make_grid(body, EDGE)
    assert (M.evaluate_grid(body, grid, nudge=False) == 0).any()  # (+-1, 0, 0) etc. are samples
    assert_closed(body.to_mesh(EDGE))


@pytest.mark.parametrize("chunk", [1, 5000, 1 << 24])
def test_chunked_grid_matches_pointwise(chunk):
    body = three_holes()
    grid = M.make_grid(body, 0.1)
    vol = M.evaluate_grid(body, grid, chunk_samples=chunk, nudge=False)
    assert vol.shape == grid.shape
    ref = np.asarray(body.sdf(grid.points().astype(np.float32))).reshape(grid.shape)
    np.testing.assert_allclose(vol, ref, atol=1e-6)


def test_smooth_round_shell_export(tmp_path):
    smooth = sc.union(sc.sphere(0.6), sc.box(0.8, center=(0.5, 0, 0)), k=0.2)
    smooth_diff = sc.difference(sc.box(1.2), sc.sphere(0.75), k=0.1)
    rounded = sc.box(1.0).round(0.1)
    for body in (smooth, smooth_diff, rounded):
        mesh = body.export(tmp_path / "b.ply")
        assert_closed(mesh)
        assert_outward(mesh, body)
        assert mesh.body_count == 1
    # smooth union adds material over the hard union
    assert smooth.to_mesh().volume > (sc.sphere(0.6) | sc.box(0.8, center=(0.5, 0, 0))).to_mesh().volume
    # rounded box: volume of the Minkowski sum of a unit cube and a ball of 0.1
    r = 0.1
    assert rounded.to_mesh().volume == pytest.approx(1 + 6 * r + 3 * np.pi * r**2 + 4 / 3 * np.pi * r**3, rel=0.01)


def test_shell_has_two_closed_sheets():
    mesh = sc.sphere(1.0).shell(0.1).to_mesh()
    assert mesh.is_watertight and mesh.is_winding_consistent
    parts = mesh.split(only_watertight=True)
    assert len(parts) == 2
    assert M.genus(mesh) == -1  # two spheres: Euler characteristic 4
    assert mesh.volume == pytest.approx(4 / 3 * np.pi * (1.05**3 - 0.95**3), rel=0.01)


def read_3mf_stdlib(path):
    ns = {"m": "http://schemas.microsoft.com/3dmanufacturing/core/2015/02"}
    with zipfile.ZipFile(path) as z:
        assert "[Content_Types].xml" in z.namelist() and "_rels/.rels" in z.namelist()
        root = ET.fromstring(z.read("3D/3dmodel.model"))
    v = np.array([[float(e.get(k)) for k in "xyz"] for e in root.iterfind(".//m:vertex", ns)])
    f = np.array([[int(e.get(k)) for k in ("v1", "v2", "v3")] for e in root.iterfind(".//m:triangle", ns)])
    return trimesh.Trimesh(v, f, process=False)


@pytest.mark.parametrize("fmt", M.FORMATS)
def test_export_round_trip(tmp_path, fmt):
    body = EXACT_BODIES["box_minus_cylinder"][0]()
    path = tmp_path / f"body.{fmt}"
    mesh = body.export(path, edge_length=0.04)
    assert path.is_file()
    back = read_3mf_stdlib(path) if fmt == "3mf" else trimesh.load(path, force="mesh")
    assert len(back.vertices) == len(mesh.vertices)
    assert len(back.faces) == len(mesh.faces)
    assert back.is_watertight
    assert back.volume == pytest.approx(mesh.volume, rel=1e-5)
    assert [p.name for p in tmp_path.iterdir()] == [path.name]  # no temporary file left behind


def test_3mf_reads_in_trimesh(tmp_path):
    pytest.importorskip("lxml")  # trimesh's 3MF reader needs it; sdfcsg's writer does not
    mesh = sc.sphere(1.0).export(tmp_path / "s.3mf", edge_length=0.05)
    back = trimesh.load(tmp_path / "s.3mf", force="mesh")
    assert len(back.faces) == len(mesh.faces)
    assert back.volume == pytest.approx(mesh.volume, rel=1e-5)


def test_export_overwrites_atomically(tmp_path):
    path = tmp_path / "b.stl"
    path.write_bytes(b"old")
    sc.sphere(0.5).export(path, edge_length=0.05)
    assert trimesh.load(path).is_watertight


def test_empty_body_export_raises(tmp_path):
    body = sc.box(1.0) - sc.box(1.0)
    assert len(body.to_mesh().faces) == 0
    path = tmp_path / "empty.stl"
    with pytest.raises(ValueError, match="empty"):
        body.export(path)
    assert not path.exists()
    assert list(tmp_path.iterdir()) == []
    disjoint = sc.sphere(0.3) & sc.sphere(0.3, center=(2, 0, 0))  # empty bounds
    with pytest.raises(ValueError, match="empty"):
        disjoint.export(path)


def test_unknown_suffix_raises(tmp_path):
    path = tmp_path / "body.xyz"
    with pytest.raises(ValueError, match="body.xyz"):
        sc.sphere(1.0).export(path)
    with pytest.raises(ValueError, match="no suffix"):
        sc.sphere(1.0).export(tmp_path / "body")
    assert list(tmp_path.iterdir()) == []


def test_unbounded_needs_bounds():
    body = sc.plane((0, 0, 1), 0.0)
    with pytest.raises(ValueError, match="bounds="):
        body.to_mesh()
    mesh = body.to_mesh(0.05, bounds=((-1, -1, -1), (1, 1, 1)))  # clipped to the box
    assert_closed(mesh)
    assert mesh.volume == pytest.approx(4.0, rel=0.02)


@pytest.mark.parametrize("kw, match", [
    ({"edge_length": 0}, "edge_length"), ({"edge_length": -1}, "edge_length"),
    ({"edge_length": float("nan")}, "edge_length"), ({"edge_length": "a"}, "edge_length"),
    ({"bounds": ((1, 1, 1), (0, 0, 0))}, "bounds"), ({"bounds": (1, 2)}, "bounds"),
    ({"edge_length": 1e-4}, "max_samples"), ({"chunk_samples": 0}, "chunk_samples"),
])
def test_bad_arguments(kw, match):
    with pytest.raises((ValueError, TypeError), match=match):
        M.to_mesh(sc.sphere(1.0), **kw)


def test_cli_mesh(tmp_path, monkeypatch, capsys):
    from sdfcsg import cli, scene

    body = EXACT_BODIES["box_minus_cylinder"][0]()
    seen = []

    def fake_load(path, allow_paths=()):
        seen.append(path)
        return Scene(body=body)

    monkeypatch.setattr(scene, "load_scene", fake_load, raising=False)
    out = tmp_path / "body.stl"
    assert cli.main(["mesh", "scene.json", "-o", str(out), "--edge", "0.05"]) == 0
    assert seen == ["scene.json"]
    back = trimesh.load(out)
    assert back.is_watertight and M.genus(back) == 1
    assert "watertight True" in capsys.readouterr().out
    assert cli.main(["mesh", "scene.json", "-o", str(tmp_path / "b.foo")]) == 2
    assert "b.foo" in capsys.readouterr().err


def test_cli_mesh_real_scene_file(tmp_path):
    from sdfcsg import cli, scene

    path = tmp_path / "scene.json"
    scene.save_scene(Scene(body=sc.sphere(0.5, name="ball")), path)
    out = tmp_path / "ball.obj"
    assert cli.main(["mesh", str(path), "-o", str(out), "--edge", "0.05"]) == 0
    assert trimesh.load(out, force="mesh").volume == pytest.approx(4 / 3 * np.pi * 0.125, rel=0.02)


def test_progress_bar_runs(capsys):
    body = sc.sphere(1.0)
    grid = M.make_grid(body, 0.1)
    a = M.evaluate_grid(body, grid, chunk_samples=grid.shape[0] * grid.shape[1], progress=True)
    b = M.evaluate_grid(body, grid, progress=False)
    np.testing.assert_array_equal(a, b)
    assert "slab" in capsys.readouterr().err
    M.evaluate_grid(body, grid, chunk_samples=grid.shape[0] * grid.shape[1])  # default: off, not a tty
    assert "slab" not in capsys.readouterr().err


# -- vertex colours ---------------------------------------------------------------------------

def two_colour_body():
    """A red ball with a blue box cut out of it: the cut surface shows the box's albedo."""
    return sc.sphere(1.0, albedo=(0.8, 0.2, 0.1)) - sc.box(1.0, center=(0.9, 0, 0), albedo=(0.1, 0.3, 0.9))


@pytest.mark.parametrize("fmt", ["glb", "ply", "obj"])
@pytest.mark.parametrize("method", ["marching_cubes", "exact"])
def test_export_keeps_albedo_as_vertex_colours(tmp_path, fmt, method):
    from sdfcsg.render import srgb_encode

    body = two_colour_body()
    path = tmp_path / f"b.{fmt}"
    mesh = body.export(path, edge_length=0.05, method=method, segments=32)
    back = trimesh.load(path, force="mesh", process=False)
    assert back.visual.kind == "vertex"
    assert len(back.vertices) == len(mesh.vertices)
    albedo = M.vertex_albedo(body, back.vertices)
    want = albedo if M.COLOR_FORMATS[fmt] == "linear" else srgb_encode(albedo)
    rgb = np.asarray(back.visual.vertex_colors)[:, :3].astype(np.float64) / 255.0
    np.testing.assert_allclose(rgb, want, atol=0.6 / 255)
    colours = {tuple(c) for c in np.asarray(back.visual.vertex_colors)[:, :3]}
    assert len(colours) == 2  # the ball's and the cut's


def test_stl_and_3mf_have_no_colours_but_the_same_geometry(tmp_path):
    body = two_colour_body()
    a = body.export(tmp_path / "b.stl", edge_length=0.05)
    b = body.export(tmp_path / "b.ply", edge_length=0.05)
    np.testing.assert_array_equal(a.vertices, b.vertices)
    np.testing.assert_array_equal(a.faces, b.faces)


# -- exact meshes -----------------------------------------------------------------------------

def test_exact_method_keeps_sharp_edges():
    body = EXACT_BODIES["box_minus_cylinder"][0]()
    corners = np.array([[x, y, z] for x in (-0.8, 0.8) for y in (-0.8, 0.8) for z in (-0.8, 0.8)])
    exact = body.to_mesh(method="exact", segments=64)
    assert_closed(exact)
    assert M.genus(exact) == 1
    assert exact.volume == pytest.approx(body.to_manifold(64).volume(), rel=1e-6)  # float32 vertices
    nearest = lambda m: np.min(np.linalg.norm(m.vertices[None] - corners[:, None], axis=2), axis=1)  # noqa: E731
    assert nearest(exact).max() < 1e-6  # every box corner is a vertex
    assert nearest(body.to_mesh(0.05)).min() > 0.01  # marching cubes cuts the corners


def test_exact_method_clipped_to_bounds():
    mesh = sc.box(2.0).to_mesh(method="exact", bounds=((-0.5, -0.5, -0.5), (0.5, 0.5, 1.5)))
    assert_closed(mesh)
    assert mesh.volume == pytest.approx(1.5, rel=1e-6)
    with pytest.raises(ValueError, match="bounds"):
        sc.box(2.0).to_mesh(method="exact", bounds=((1, 1, 1), (0, 0, 0)))


def test_exact_method_refuses_smooth_bodies(tmp_path):
    body = sc.union(sc.sphere(0.6), sc.box(0.8, center=(0.5, 0, 0)), k=0.2, name="blend")
    path = tmp_path / "b.stl"
    with pytest.raises(sc.NoExactMeshError, match="'blend'.*exact|exact.*'blend'"):
        body.export(path, method="exact")
    with pytest.raises(sc.NoExactMeshError, match="round"):
        sc.box(1.0).round(0.1).to_mesh(method="exact")
    assert not path.exists()
    with pytest.raises(ValueError, match="method"):
        sc.sphere(1.0).to_mesh(method="dual_contouring")
    with pytest.raises(ValueError, match="segments"):
        sc.sphere(1.0).to_mesh(method="exact", segments=2)
    with pytest.raises(ValueError, match="method='exact'"):
        (sc.box(1.0) - sc.box(1.0)).export(path, method="exact")
    assert list(tmp_path.iterdir()) == []


def test_cli_mesh_method_exact(tmp_path, capsys):
    from sdfcsg import cli, scene

    path = tmp_path / "scene.json"
    scene.save_scene(Scene(body=sc.box(1.0, name="cube") - sc.sphere(0.6, name="ball")), path)
    out = tmp_path / "body.stl"
    assert cli.main(["mesh", str(path), "-o", str(out), "--method", "exact"]) == 0
    back = trimesh.load(out)
    assert back.is_watertight
    assert back.volume == pytest.approx(sc.load_scene(path).body.to_manifold().volume(), rel=1e-6)
    capsys.readouterr()
    scene.save_scene(Scene(body=sc.union(sc.box(1.0), sc.sphere(0.6), k=0.1, name="soft")), path)
    assert cli.main(["mesh", str(path), "-o", str(tmp_path / "soft.stl"), "--method", "exact"]) == 2
    assert "'soft'" in capsys.readouterr().err
    assert not (tmp_path / "soft.stl").exists()
