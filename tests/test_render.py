"""Render API: ground truth against exact meshes, analytic depth, determinism, I/O, CLI."""

import json

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest
from csg_random import mesh_arrays, random_tree

import sdfcsg as sc
from sdfcsg.render import load_image, mitsuba, render, render_loaded, save_image, scene_dict, srgb_decode, srgb_encode
from sdfcsg.scene import Scene

mitsuba()
RES = (96, 96)


def _exact_sensor(d):
    """Pixel-centre rays starting at the camera centre (no jitter, no near-plane offset)."""
    d["sensor"]["sampler"] = {"type": "stratified", "sample_count": 1, "jitter": False}
    d["sensor"]["near_clip"] = 1e-6
    return d


def _save_failure(output_dir, name, actual, reference):
    save_image(f"{output_dir}/{name}_actual.png", actual, srgb=False)
    save_image(f"{output_dir}/{name}_reference.png", reference, srgb=False)
    save_image(f"{output_dir}/{name}_difference.png", np.abs(actual - reference), srgb=False)


def _sdf_depth(body, cam, res):
    d = _exact_sensor(scene_dict(body, camera=cam, resolution=res, spp=1, aov="depth"))
    scene = mi.load_dict(d)
    return render_loaded(scene, spp=1, aov="depth")[..., 0], scene


def _mesh_depth(verts, faces, cam, res):
    mesh = mi.Mesh("truth", vertex_count=len(verts), face_count=len(faces), has_vertex_normals=False)
    p = mi.traverse(mesh)
    p["vertex_positions"] = dr.ravel(mi.Point3f(verts.T.astype(np.float32)))
    p["faces"] = dr.ravel(mi.Vector3u(faces.T.astype(np.uint32)))
    p.update()
    sensor = _exact_sensor({"sensor": cam.sensor_dict(res, 1)})["sensor"]
    scene = mi.load_dict({"type": "scene", "integrator": {"type": "aov", "aovs": "dd.y:depth"},
                          "sensor": sensor, "truth": mesh})
    return np.array(mi.render(scene, spp=1))[..., 0]


def _framing(body, direction=(3.0, 2.0, 1.5)):
    lo, hi = body.bounds()
    c, r = 0.5 * (lo + hi), 0.5 * np.linalg.norm(hi - lo)
    u = np.asarray(direction) / np.linalg.norm(direction)
    return sc.Camera(origin=tuple(c + 3.0 * r * u), target=tuple(c), fov=40), r


# ---------------------------------------------------------------------------------------------
# Ground truth
# ---------------------------------------------------------------------------------------------

def test_sphere_depth_matches_ray_sphere_intersection(output_dir):
    c, r = np.array([0.2, -0.1, 0.3]), 0.9
    cam = sc.Camera(origin=(3, -2, 1.5), target=tuple(c), fov=35)
    depth, scene = _sdf_depth(sc.sphere(r, center=tuple(c)), cam, RES)
    w, h = RES
    jj, ii = np.mgrid[0:h, 0:w]
    uv = mi.Point2f(((ii + 0.5) / w).ravel().astype(np.float32), ((jj + 0.5) / h).ravel().astype(np.float32))
    ray, _ = scene.sensors()[0].sample_ray(0.0, 0.0, uv, mi.Point2f(0.5))
    o, d = np.array(ray.o).T.astype(np.float64), np.array(ray.d).T.astype(np.float64)
    oc = o - c
    b = np.sum(oc * d, axis=1)
    disc = b * b - (np.sum(oc * oc, axis=1) - r * r)
    want = np.where(disc > 0, -b - np.sqrt(np.maximum(disc, 0)), 0.0).reshape(h, w)
    sure = (np.abs(disc) > 2e-2).reshape(h, w)  # leave out pixels grazing the silhouette
    # The tracer stops at f < eps t (eps = 1e-4): a depth error up to ~ eps t / cos(incidence).
    cos = (np.sqrt(np.maximum(disc, 0)) / r).reshape(h, w)
    tol = 2.0 * (1e-4 * want + 1e-5) / np.maximum(cos, 1e-3)
    bad = sure & (np.abs(depth - want) > tol)
    if bad.any():
        _save_failure(output_dir, "sphere_depth", depth[..., None] / want.max(), want[..., None] / want.max())
    assert not bad.any(), f"{bad.sum()} pixels off, worst {np.abs(depth - want)[bad].max():.2e}"
    assert (depth > 0).sum() > 0.2 * w * h


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_random_trees_match_exact_mesh_booleans(seed, output_dir):
    rng = np.random.default_rng(1000 + seed)
    body = random_tree(rng, int(rng.integers(2, 5)), hard_only=True, with_transforms=True)
    cam, radius = _framing(body, direction=rng.normal(size=3))
    segments = 128
    verts, faces = mesh_arrays(body.to_manifold(segments))
    truth = _mesh_depth(verts, faces, cam, RES)
    depth, _ = _sdf_depth(body, cam, RES)
    a, b = truth > 0, depth > 0
    iou = (a & b).sum() / max((a | b).sum(), 1)
    both = a & b
    err = np.abs(truth - depth)[both]
    # Chord error of the tessellation, plus the tracer's relative tolerance at this distance.
    tol = radius * (1 - np.cos(np.pi / segments)) + 1e-4 * 4 * radius
    ok = iou >= 0.99 and np.median(err) <= tol
    if not ok:
        m = max(truth.max(), depth.max())
        _save_failure(output_dir, f"mesh_truth_{seed}", depth[..., None] / m, truth[..., None] / m)
    assert a.sum() > 100, "degenerate view"
    assert iou >= 0.99, f"mask IoU {iou:.4f} for {body.to_dict()}"
    assert np.median(err) <= tol, f"median depth error {np.median(err):.2e} > {tol:.2e}"


# ---------------------------------------------------------------------------------------------
# API behaviour
# ---------------------------------------------------------------------------------------------

def _example_body():
    c = sc.cylinder(0.4, 3.0)
    return (sc.sphere(1.0) & sc.box(1.6)) - c - c.rotate(90, (1, 0, 0)) - c.rotate(90, (0, 1, 0))


def test_render_shapes_and_aovs():
    body = _example_body()
    img = render(body, resolution=(48, 32), spp=2)
    assert img.shape == (32, 48, 3) and img.dtype == np.float32
    assert np.all(np.isfinite(img)) and img.max() > 0.2
    for aov, ch in (("depth", 1), ("normal", 3), ("mask", 1), ("albedo", 3), ("ao", 1)):
        out = render(body, resolution=(48, 32), spp=1, aov=aov)
        assert out.shape == (32, 48, ch), aov
    mask = render(body, resolution=(48, 32), spp=1, aov="mask")
    depth = render(body, resolution=(48, 32), spp=1, aov="depth")
    assert np.all((depth > 0) == (mask > 0))


def test_same_seed_same_image_bit_for_bit():
    body = _example_body()
    kw = dict(resolution=(64, 48), spp=4,
              lights=[{"type": "constant", "radiance": 0.3},
                      {"type": "spot", "to_world": mi.ScalarTransform4f().look_at([3, 2, 4], [0, 0, 0], [0, 0, 1]),
                       "intensity": 20.0}])
    a = render(body, seed=7, **kw)
    b = render(body, seed=7, **kw)
    c = render(body, seed=8, **kw)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)


def test_scene_object_with_native_floor_and_lights():
    body = sc.sphere(0.5, center=(0, 0, 0.6))
    floor = {"type": "rectangle", "to_world": {"scale": 3.0},
             "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.5, 0.5, 0.5]}}}
    lights = [{"type": "directional", "direction": [0.0, 0.0, -1.0], "irradiance": 2.0}]
    cam = sc.Camera(origin=(3, 0, 2), target=(0, 0, 0.3), fov=45)
    scene = Scene(body=body, camera=cam, lights=lights, background=[0.0, 0.0, 0.0], extra_shapes={"floor": floor})
    img = render(scene, resolution=(48, 48), spp=1)
    mask = render(scene, resolution=(48, 48), spp=1, aov="mask")
    assert mask.mean() > 0.5  # floor fills much of the view
    # Explicit arguments override the Scene's own.
    dark = render(scene, resolution=(48, 48), spp=1, lights=[{"type": "constant", "radiance": 0.0}])
    assert img.max() > 0.2 and dark.max() == 0.0


@pytest.mark.parametrize("kw, name", [({"resolution": (0, 10)}, "resolution"), ({"resolution": 64}, "resolution"),
                                      ({"resolution": (10.5, 10)}, "resolution"), ({"spp": 0}, "spp"),
                                      ({"spp": 1.5}, "spp"), ({"aov": "colour"}, "aov"), ({"seed": -1}, "seed"),
                                      ({"background": [1, 2]}, "background")])
def test_bad_arguments_name_themselves(kw, name):
    with pytest.raises((ValueError, TypeError), match=name):
        render(sc.sphere(1.0), **kw)


@pytest.mark.parametrize("kw, message", [
    ({"spp": 2**31}, "spp: at most"), ({"resolution": (16, 16), "spp": 2**26}, "spp: at most"),
    ({"resolution": (4096, 4096), "spp": 128}, r"spp: 4096x4096 pixels x 128 spp"),
    ({"resolution": (100_000, 100_000), "spp": 1}, "resolution: 100000x100000"),
    ({"resolution": (16, 16), "aov": ["depth"]}, "aov: unknown output"),
    ({"resolution": (16, 16), "integrator": {"max_steps": 2**40}}, "integrator.max_steps"),
    ({"resolution": (16, 16), "integrator": {"shadow_max_steps": 2**33}}, "integrator.shadow_max_steps"),
])
def test_huge_or_malformed_frames_are_refused_up_front(kw, message):
    # Before: minutes of work, a frozen-function error without its cause, or an unhashable-list TypeError.
    with pytest.raises(ValueError, match=message):
        render(sc.sphere(1.0), **kw)


def test_frame_errors_of_loaded_scenes_name_the_cause(monkeypatch):
    from sdfcsg import limits
    from sdfcsg.frozen import render_frame

    scene = mi.load_dict(scene_dict(sc.sphere(1.0), resolution=(256, 256), spp=1))
    with pytest.raises(ValueError, match="spp: 256x256 pixels x 32768 spp"):
        render_frame(scene, spp=2**15)
    # Past our own bounds, Mitsuba refuses inside the recording: its message comes out, not
    # "record(): error encountered while recording a frozen function (see above)" alone.
    monkeypatch.setattr(limits, "MAX_SPP", 2**20)
    monkeypatch.setattr(limits, "MAX_FRAME_SAMPLES", 2**40)
    with pytest.raises(RuntimeError, match="exceeds 2.32"):
        render_frame(scene, spp=2**17)
    assert render_loaded(scene, spp=1).shape == (256, 256, 3)  # still renders


def test_bad_camera_and_body():
    with pytest.raises(ValueError, match="fov"):
        sc.Camera(fov=0)
    with pytest.raises(TypeError, match="body"):
        render("sphere")
    with pytest.raises(TypeError, match="camera"):
        render(sc.sphere(1.0), camera={"origin": [1, 2, 3]})


# ---------------------------------------------------------------------------------------------
# Image I/O
# ---------------------------------------------------------------------------------------------

def test_srgb_round_trip(rng):
    x = rng.uniform(0, 1, size=1000).astype(np.float32)
    np.testing.assert_allclose(srgb_decode(srgb_encode(x)), x, atol=1e-5)


def test_png_and_exr_round_trip(tmp_path, rng):
    img = rng.uniform(0, 1, size=(12, 17, 3)).astype(np.float32)
    save_image(tmp_path / "a.exr", img)
    np.testing.assert_array_equal(load_image(tmp_path / "a.exr"), img)
    save_image(tmp_path / "a.png", img)
    back = load_image(tmp_path / "a.png")
    assert back.shape == img.shape
    # 8-bit sRGB quantization: half a code step in the encoded domain.
    np.testing.assert_allclose(srgb_encode(back), srgb_encode(img), atol=0.5 / 255 + 1e-6)
    save_image(tmp_path / "m.png", img[..., :1], srgb=False)
    np.testing.assert_allclose(load_image(tmp_path / "m.png", srgb=False), img[..., :1], atol=0.5 / 255 + 1e-6)


def test_image_errors(tmp_path):
    with pytest.raises(ValueError, match="img"):
        save_image(tmp_path / "a.png", np.zeros((4, 4, 7)))
    with pytest.raises(FileNotFoundError):
        load_image(tmp_path / "missing.png")


# ---------------------------------------------------------------------------------------------
# CLI
# ---------------------------------------------------------------------------------------------

def test_cli_render_writes_images(tmp_path):
    from sdfcsg.cli import main

    scene = {"format": "sdfcsg-scene", "version": 1, "body": _example_body().to_dict(),
             "camera": {"origin": [4, 3, 2], "target": [0, 0, 0], "up": [0, 0, 1], "fov": 40}}
    path = tmp_path / "s.json"
    path.write_text(json.dumps(scene))
    out = tmp_path / "out.png"
    assert main(["render", str(path), "-o", str(out), "--res", "40x30", "--spp", "6", "--seed", "1"]) == 0
    img = load_image(out)
    assert img.shape == (30, 40, 3) and img.max() > 0.2
    # Passes of spp accumulate to the same image for the same seed.
    out2 = tmp_path / "out2.png"
    main(["render", str(path), "-o", str(out2), "--res", "40x30", "--spp", "6", "--seed", "1"])
    np.testing.assert_array_equal(load_image(out2), img)
    depth = tmp_path / "depth.exr"
    assert main(["render", str(path), "-o", str(depth), "--res", "40x30", "--spp", "1", "--aov", "depth"]) == 0
    d = load_image(depth)
    assert d.shape == (30, 40, 1) and 3.0 < d.max() < 8.0
    assert main(["render", str(path), "-o", str(out), "--aov", "nope"]) == 2


@pytest.mark.parametrize("flags, message", [(["--spp", str(2**31)], "--spp: at most"),
                                            (["--res", "100000x100000"], "--res: 100000x100000")])
def test_cli_render_refuses_huge_jobs_at_once(tmp_path, capsys, flags, message):
    from sdfcsg.cli import main

    path = tmp_path / "s.json"
    path.write_text(json.dumps({"format": "sdfcsg-scene", "version": 1, "body": sc.sphere(1.0).to_dict()}))
    assert main(["render", str(path), "-o", str(tmp_path / "o.png"), *flags]) == 2
    assert message in capsys.readouterr().err


@pytest.mark.parametrize("before, expected", [("", None), ("mi.set_variant('scalar_rgb'); ", "scalar_rgb")])
def test_import_sets_a_variant_unless_one_is_set(before, expected, variant):
    import subprocess
    import sys

    code = (f"import mitsuba as mi; {before}import sdfcsg; mi.ScalarTransform4f().translate([1, 2, 3]); "
            "print(mi.variant())")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == [expected or variant]
