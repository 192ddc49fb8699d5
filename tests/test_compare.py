import importlib
import importlib.util
import json

import numpy as np
import pytest

import sdfcsg as sc
from sdfcsg.compare import (
    CompareReport,
    contains,
    hard_version,
    is_smooth,
    manifold_to_trimesh,
    mitsuba_scene,
    render_mesh_depth,
    view_cameras,
)
from sdfcsg.scene import Scene

POINTS = 20_000
HAS_RENDER = importlib.util.find_spec("sdfcsg.render") is not None


def run(body, **kw):
    kw.setdefault("points", POINTS)
    kw.setdefault("distance_samples", 3000)
    kw.setdefault("resolution", (48, 48))
    kw.setdefault("spp", 2)
    return sc.compare(body, **kw)


@pytest.mark.parametrize("body", [sc.sphere(1.0), sc.box((1.0, 0.7, 1.3)) - sc.sphere(0.5, center=(0.5, 0, 0))],
                         ids=["sphere", "box_minus_sphere"])
def test_agreement_on_exact_bodies(body):
    r = run(body)
    assert r.reference == "exact"
    assert r.sign_agreement > 0.999
    assert r.sign_agreement_near > 0.98
    assert r.hausdorff < 0.02
    assert r.mean_distance < 0.002
    assert r.volume_rel_err < 0.01
    assert r.area_rel_err < 0.03  # marching cubes chamfers sharp box edges: ~2% less area
    assert r.mesh_sdf_residual < 0.02
    assert r.blend_max_deviation is None


def test_wrong_pairing_shows_disagreement(monkeypatch):
    body = sc.sphere(1.0)
    wrong = sc.sphere(0.8).to_manifold()
    monkeypatch.setattr(body, "to_manifold", lambda segments=128: wrong)
    r = run(body, views=0)
    assert r.sign_agreement < 0.99
    assert r.sign_agreement_near < 0.8
    assert r.hausdorff > 0.15
    assert r.volume_rel_err > 0.5


def test_contains_matches_analytic_sphere(rng):
    ref = manifold_to_trimesh(sc.sphere(1.0).to_manifold(256))
    P = rng.uniform(-1.3, 1.3, (20_000, 3))
    r = np.linalg.norm(P, axis=1)
    clear = np.abs(r - 1.0) > 1e-3  # beyond the tessellation error
    inside = contains(mitsuba_scene(ref), P)
    np.testing.assert_array_equal(inside[clear], r[clear] < 1.0)


def test_smooth_body_against_hard_version():
    k = 0.2
    body = sc.union(sc.sphere(0.6), sc.box(0.8, center=(0.5, 0, 0)), k=k)
    r = run(body, views=0)
    assert r.reference == "exact-hard"
    assert any("smooth" in n for n in r.notes)
    # quadratic smin deviates from min by at most k/4, and does so at the crease
    assert 0.5 * k / 4 < r.blend_max_deviation <= k / 4 + 1e-4
    assert r.blend_volume_diff > 0  # the blend adds material
    assert r.volume_sdf - r.volume_ref == pytest.approx(r.blend_volume_diff)


def test_hard_version_replaces_smooth_only():
    a, b = sc.sphere(0.6), sc.box(0.8, center=(0.5, 0, 0))
    smooth = sc.difference(sc.union(a, b, k=0.2), sc.sphere(0.3), k=0.05).translate((0.1, 0, 0))
    hard = hard_version(smooth)
    assert is_smooth(smooth) and not is_smooth(hard)
    assert smooth.to_dict()["child"]["k"] == pytest.approx(0.05)  # original untouched
    expect = ((a | b) - sc.sphere(0.3)).translate((0.1, 0, 0))
    P = np.random.default_rng(3).uniform(-1, 1, (1000, 3))
    np.testing.assert_allclose(hard.sdf(P), expect.sdf(P), atol=1e-6)
    assert hard.to_manifold(32).volume() == pytest.approx(expect.to_manifold(32).volume())
    plain = sc.sphere(1.0) - sc.box(0.5)
    assert hard_version(plain) is plain


def test_round_and_shell_use_sdf_mesh():
    r = run(sc.box(1.0).round(0.1), views=0)
    assert r.reference == "sdf-mesh"
    assert r.hausdorff is None and r.mean_distance is None
    assert r.sign_agreement > 0.999
    assert any("no exact counterpart" in n for n in r.notes)
    s = run(sc.union(sc.sphere(0.5), sc.sphere(0.5, center=(0.6, 0, 0)), k=0.1).shell(0.05), views=0)
    assert s.reference == "sdf-mesh"
    assert s.blend_max_deviation is not None and s.blend_max_deviation > 0


def test_report_table_and_dict():
    r = run(sc.sphere(1.0), views=1)
    d = r.to_dict()
    json.dumps(d)
    assert d["sign_agreement"] == r.sign_agreement
    assert set(d) >= {"hausdorff", "mean_distance", "mask_iou", "depth_mae", "notes", "distance_method"}
    t = r.table()
    assert "sign agreement" in t and "hausdorff" in t and "closest_point" in t
    assert f"{r.hausdorff:.6g}" in t
    assert isinstance(r, CompareReport)


def test_seed_reproducible():
    body = sc.sphere(1.0) - sc.box(0.8, center=(0.7, 0, 0))
    a, b = run(body, views=0, seed=4), run(body, views=0, seed=4)
    assert a.to_dict() == b.to_dict()


def test_views_and_sheet(tmp_path):
    import matplotlib.image as mpimg

    body = sc.sphere(0.8) - sc.cylinder(0.3, 3.0)
    sheet = tmp_path / "sheet.png"
    r = run(body, views=2, sheet=sheet)
    assert r.sheet == str(sheet) and sheet.is_file()
    img = mpimg.imread(sheet)
    assert img.ndim == 3 and img.shape[0] > 100
    if HAS_RENDER:
        assert r.mask_iou > 0.95 and len(r.view_iou) == 2
        assert r.depth_mae < 0.02
    else:
        assert r.mask_iou is None and r.depth_mae is None
        assert any("sdfcsg.render" in n for n in r.notes)


@pytest.mark.skipif(not HAS_RENDER, reason="sdfcsg.render not written yet")
def test_render_failure_is_reported(monkeypatch):
    R = importlib.import_module("sdfcsg.render")  # (sdfcsg.render the attribute is the function)

    def broken(*a, **kw):
        raise RuntimeError("renderer exploded")

    monkeypatch.setattr(R, "render", broken)
    r = run(sc.sphere(1.0), views=1)
    assert r.mask_iou is None
    assert any("renderer exploded" in n for n in r.notes)


def test_mesh_depth_render_of_sphere():
    ref = manifold_to_trimesh(sc.sphere(1.0).to_manifold(128))
    cam = sc.Camera(origin=(4.0, 0.0, 0.0), target=(0, 0, 0), fov=40)
    depth, cov = render_mesh_depth(mitsuba_scene(ref), cam, (33, 33), spp=4)
    assert cov[16, 16] == 1.0 and cov[0, 0] == 0.0
    assert depth[16, 16] == pytest.approx(3.0, abs=0.01)
    # the sphere's silhouette covers pi r'^2 of the image, r' = tan(asin(1/4)) / tan(20 deg) half-widths
    rr = np.tan(np.arcsin(0.25)) / np.tan(np.radians(20))
    assert cov.mean() == pytest.approx(np.pi * rr**2 / 4, rel=0.05)


def test_mesh_depth_counts_from_the_same_near_plane_as_render():
    # Depth runs from the near plane: the mesh renderer used Mitsuba's default (0.01) while
    # sdfcsg.render derives one from the scene's bounds, an offset in every depth comparison.
    body = sc.box(1.0)
    cam = sc.Camera(origin=(4.0, 0.3, 0.2), target=(0, 0, 0), fov=30)
    sdf = sc.render(body, camera=cam, resolution=(17, 17), spp=1, aov="depth")[..., 0]
    mesh, cov = render_mesh_depth(mitsuba_scene(manifold_to_trimesh(body.to_manifold())), cam, (17, 17), spp=1)
    inside = (cov == 1.0) & (sdf > 0)
    assert inside.sum() > 50
    assert np.abs(sdf[inside] - mesh[inside]).max() < 1e-3


def test_view_cameras_frame_the_box():
    lo, hi = np.array([-1.0, -0.5, -0.2]), np.array([1.0, 0.5, 0.2])
    cams = view_cameras(lo, hi, 3)
    assert len(cams) == 3 and len({c.origin for c in cams}) == 3
    for c in cams:
        assert np.linalg.norm(np.array(c.origin)) > np.linalg.norm(hi - lo)


def test_bad_arguments():
    with pytest.raises(ValueError, match="points"):
        sc.compare(sc.sphere(1.0), points=0)
    with pytest.raises(ValueError, match="views"):
        sc.compare(sc.sphere(1.0), views=-1)
    with pytest.raises(TypeError, match="body"):
        sc.compare("sphere")
    with pytest.raises(ValueError, match="empty"):
        sc.compare(sc.box(1.0) - sc.box(1.0))
    with pytest.raises(ValueError, match="sheet"):
        sc.compare(sc.sphere(1.0), sheet="out.jpg")


def test_cli_compare(capsys, tmp_path):
    from sdfcsg import cli, scene

    path = tmp_path / "scene.json"
    scene.save_scene(Scene(body=sc.sphere(1.0) - sc.box(0.6, center=(0.8, 0, 0))), path)
    sheet = tmp_path / "s.png"
    assert cli.main(["compare", str(path), "--points", "4000", "--sheet", str(sheet)]) == 0
    out = capsys.readouterr().out
    assert "sign agreement" in out and "exact" in out
    assert sheet.is_file()
    assert cli.main(["compare", str(path), "--sheet", str(tmp_path / "s.jpg")]) == 2
    assert "sheet" in capsys.readouterr().err
