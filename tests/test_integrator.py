"""The sdfcsg integrator plugin: parameters, traversal, mixing with native shapes, radiometry, AD."""

# Monkeypatched: sdfcsg.integrators.mitsuba_fork.direct_block/direct_film (no public switch of the direct path).

import contextlib

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest
from kernel_history import jit_kernels

import sdfcsg as sc
from sdfcsg.render import load_mitsuba_scene, mitsuba, param_key, render, render_loaded, save_image, scene_dict

mitsuba()
RES = (64, 64)
FRONT = sc.Camera(origin=(0, -5, 0), target=(0, 0, 0), up=(0, 0, 1), fov=40)


def _centre_sampler(d):
    """Pixel-centre rays (no jitter) from the camera centre (Mitsuba starts rays on the near plane),
    so pixels are exact functions of the geometry."""
    d["sensor"]["sampler"] = {"type": "stratified", "sample_count": 1, "jitter": False}
    d["sensor"]["near_clip"] = 1e-6
    return d


def _load(body, **kw):
    kw.setdefault("camera", FRONT)
    kw.setdefault("resolution", RES)
    kw.setdefault("spp", 1)
    return mi.load_dict(_centre_sampler(scene_dict(body, **kw)))


def _save_failure(output_dir, name, actual, reference):
    save_image(f"{output_dir}/{name}_actual.png", actual)
    save_image(f"{output_dir}/{name}_reference.png", reference)
    save_image(f"{output_dir}/{name}_difference.png", np.abs(actual - reference), srgb=False)


# ---------------------------------------------------------------------------------------------
# Plugin parameters
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("name, value", [("max_steps", 0), ("max_steps", 2.5), ("eps", -1.0), ("min_step", 0.0),
                                         ("ao_samples", -1), ("ao_strength", -0.5), ("shadow_softness", -1.0),
                                         ("shadow_max_steps", 0), ("aovs", "depth,colour"),
                                         ("background", [1.0, 2.0]), ("bodies", "nokey"), ("cast", "maybe"),
                                         ("max_steps", 2**40), ("shadow_max_steps", 2**17), ("ao_samples", 10**6),
                                         ("evaluator", "fast"), ("evaluator", True)])
def test_bad_plugin_parameters_name_the_property(name, value):
    with pytest.raises(Exception, match=name):
        mi.load_dict({"type": "sdfcsg", name: value})


def test_unknown_plugin_parameter_is_refused():
    with pytest.raises(Exception, match="max_stepz"):
        mi.load_dict({"type": "scene", "integrator": {"type": "sdfcsg", "max_stepz": 3}})


def test_docstring_lists_parameters():
    from sdfcsg.integrators.sphere_tracer import SphereTracer

    for p in ("max_steps", "eps", "min_step", "ao_samples", "ao_step", "ao_strength", "shadow_softness",
              "shadow_max_steps", "background", "aovs", "bodies", "prune", "shading", "cast"):
        assert p in SphereTracer.__doc__


# ---------------------------------------------------------------------------------------------
# Traversal: parameters write through to the user's node
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("res, spp, crop, tiled", [((16, 12), 1, None, True), ((16, 12), 3, None, True),
                                                   ((10, 6), 1, None, False), ((16, 12), 1, (4, 2, 8, 8), True)])
def test_primary_rays_are_generated_in_4x4_pixel_tiles(res, spp, crop, tiled):
    d = scene_dict(sc.sphere(0.8), camera=FRONT, resolution=res, spp=spp)
    d["sensor"]["film"]["rfilter"] = {"type": "box"}  # splats at the pixel itself
    if crop is not None:
        d["sensor"]["film"].update(crop_offset_x=crop[0], crop_offset_y=crop[1], crop_width=crop[2],
                                   crop_height=crop[3])
    scene = mi.load_dict(d)
    sensor, integ = scene.sensors()[0], scene.integrator()
    w, h = res if crop is None else crop[2:]
    ox, oy = (0, 0) if crop is None else crop[:2]

    def rays(sample_rays):
        sampler, _ = integ.prepare(sensor, seed=0, spp=spp)
        ray, _, pos = sample_rays(scene, sensor, sampler)
        px = np.array(pos).T.astype(np.int64) - (ox, oy)
        return px[:, 1] * w + px[:, 0], px, np.array(ray.d).T

    pix, px, dirs = rays(integ.sample_rays)
    assert np.array_equal(np.bincount(pix, minlength=w * h), np.full(w * h, spp))  # every pixel spp times
    ref_pix, _, ref_dirs = rays(lambda *a: mi.ad.integrators.common.ADIntegrator.sample_rays(integ, *a))
    assert np.array_equal(pix, ref_pix) == (not tiled)  # untiled: Mitsuba's lane order
    # The rays of a pixel pass through that pixel (jittered within it, as Mitsuba's).
    a, b = dirs[np.argsort(pix, kind="stable")], ref_dirs[np.argsort(ref_pix, kind="stable")]
    assert np.max(np.abs(a - b)) < 2.0 / w
    if tiled:  # each run of 16 spp lanes is one 4x4 tile
        for k in range(0, len(px), 16 * spp):
            assert np.ptp(px[k:k + 16 * spp, 0]) == 3 and np.ptp(px[k:k + 16 * spp, 1]) == 3


@pytest.mark.parametrize("aov, pixel_format, crop, spp", [
    (None, "rgb", None, 1), ("depth,normal,mask", "rgb", None, 1), ("albedo,ao", "rgba", None, 1),
    ("mask", "rgb", (4, 2, 8, 8), 1), (None, "rgba", None, 2), ("depth", "rgb", (0, 0, 12, 8), 1),
    ("depth", "luminance", None, 1), (None, "xyz", None, 1)])
def test_frames_written_directly_equal_imageblock_splats(aov, pixel_format, crop, spp, monkeypatch):
    # One sample per pixel skips ImageBlock.put (mitsuba_fork.direct_block): the image must be
    # the one Mitsuba's splatting gives, bit for bit.
    from sdfcsg.integrators import mitsuba_fork

    body = sc.box(0.9) - sc.sphere(0.5, center=(0.3, -0.4, 0.2))
    d = scene_dict(body, camera=sc.Camera(origin=(2.5, -3.0, 1.8)), resolution=(16, 12), spp=spp)
    d["integrator"]["aovs"] = aov or ""
    d["sensor"]["film"].update(rfilter={"type": "box"}, pixel_format=pixel_format)
    if crop is not None:
        d["sensor"]["film"].update(crop_offset_x=crop[0], crop_offset_y=crop[1], crop_width=crop[2],
                                   crop_height=crop[3])
    scene = mi.load_dict(d)
    got = np.array(mi.render(scene, spp=spp, seed=3))
    held = np.array(scene.sensors()[0].film().develop())  # the film holds the same frame
    calls = []
    orig = mitsuba_fork.direct_block
    monkeypatch.setattr(mitsuba_fork, "direct_block", lambda *a: calls.append(1) or orig(*a))
    again = np.array(mi.render(scene, spp=spp, seed=3))
    monkeypatch.setattr(mitsuba_fork, "direct_film", lambda film: False)
    want = np.array(mi.render(scene, spp=spp, seed=3))
    assert got.shape == want.shape and np.isfinite(got).all()
    np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(again, want)
    np.testing.assert_array_equal(held, want)
    assert bool(calls) == (spp == 1)  # the direct path is taken for one sample per pixel


@pytest.mark.parametrize("pixel_format, develops", [("rgb", False), ("rgba", False), ("luminance", True)])
def test_direct_frames_need_no_develop_pass(pixel_format, develops):
    # RGB(A) images come out of the frame's kernel; other pixel formats are converted by develop().
    body = sc.sphere(0.8)
    d = scene_dict(body, camera=sc.Camera(origin=(2.5, -3.0, 1.8)), resolution=(16, 12), spp=1)
    d["integrator"]["aovs"] = "depth"
    d["sensor"]["film"].update(pixel_format=pixel_format)
    scene = mi.load_dict(d)
    dr.eval(mi.render(scene, spp=1))
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        dr.eval(mi.render(scene, spp=1, seed=1))
        sizes = [k["size"] for k in dr.kernel_history() if k["type"] == dr.KernelType.JIT]
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, False)
    assert 16 * 12 in sizes  # the frame
    assert any(s > 16 * 12 for s in sizes) == develops


def test_traverse_exposes_body_parameters_and_update_changes_render():
    ball = sc.sphere(0.8, name="ball")
    body = ball.translate((0.1, 0, 0), name="move")
    scene = _load(body)
    params = mi.traverse(scene)
    for k in ("ball.radius", "ball.center", "ball.albedo", "move.offset"):
        assert param_key(k) in params
    before = render_loaded(scene, spp=1)
    params[param_key("ball.radius")] = 0.5
    params[param_key("move.offset")] = mi.Vector3f(-0.3, 0.0, 0.0)
    params.update()
    # The user's own node object changed ...
    assert ball.params()["ball.radius"][0] == pytest.approx(0.5)
    after = render_loaded(scene, spp=1)
    assert np.abs(after - before).max() > 0.1
    # ... and a fresh scene of the modified node renders the same image.
    fresh = render_loaded(_load(body), spp=1)
    np.testing.assert_array_equal(after, fresh)


def test_set_params_on_node_changes_next_render_of_loaded_scene():
    ball = sc.sphere(0.8, name="ball")
    scene = _load(ball, aov="mask")
    a = render_loaded(scene, spp=1, aov="mask")
    ball.set_params({"ball.radius": 0.4})
    b = render_loaded(scene, spp=1, aov="mask")
    assert b.sum() < 0.5 * a.sum()


def test_hand_written_dict_finds_bodies():
    ball = sc.sphere(0.8, name="ball")
    d = _centre_sampler({"type": "scene", "integrator": {"type": "sdfcsg", "aovs": "mask"},
                         "sensor": FRONT.sensor_dict(RES, 1), "thing": sc.csg_shape(ball),
                         "sky": {"type": "constant"}})
    scene = load_mitsuba_scene(d)
    assert "integrator.thing.ball.radius" in mi.traverse(scene)
    mask = render_loaded(scene, spp=1, aov="mask")
    # Plain mi.load_dict works too: bodies are found on the first render.
    mask2 = render_loaded(mi.load_dict(d), spp=1, aov="mask")
    np.testing.assert_array_equal(mask, mask2)
    assert 0.1 < mask.mean() < 0.3


# ---------------------------------------------------------------------------------------------
# Mixing with native shapes
# ---------------------------------------------------------------------------------------------

def _cube(center, half):
    return {"type": "cube", "to_world": mi.ScalarTransform4f().translate(list(center)).scale(half),
            "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.2, 0.4, 0.6]}}}


@pytest.mark.parametrize("cube_y, want_depth", [(-1.5, 5.0 - 1.8), (2.0, 4.0)])
def test_nearest_hit_wins_between_body_and_native_mesh(cube_y, want_depth):
    # Off-centre in x: the centre pixel's ray must not run along a triangle's diagonal edge.
    scene = _load(sc.sphere(1.0), aov="depth", shapes={"cube": _cube((0.05, cube_y, 0), 0.3)})
    depth = render_loaded(scene, spp=1, aov="depth")[..., 0]
    assert depth[32, 32] == pytest.approx(want_depth, abs=2e-3)


def test_two_bodies_nearest_wins_and_both_are_traversed():
    near = sc.sphere(0.5, center=(0.0, -1.0, 0.0), name="near", albedo=(1.0, 0.0, 0.0))
    far = sc.box(1.5, name="far", albedo=(0.0, 1.0, 0.0))
    d = _centre_sampler({"type": "scene", "integrator": {"type": "sdfcsg", "aovs": "depth,albedo"},
                         "sensor": FRONT.sensor_dict(RES, 1), "a": sc.csg_shape(far), "b": sc.csg_shape(near)})
    scene = load_mitsuba_scene(d)
    params = mi.traverse(scene)
    assert "integrator.a.far.size" in params and "integrator.b.near.radius" in params
    img = np.array(mi.render(scene, spp=1))
    depth, albedo = img[..., 3], img[..., 4:7]
    assert depth[32, 32] == pytest.approx(3.5, abs=2e-3)
    np.testing.assert_allclose(albedo[32, 32], [1, 0, 0], atol=1e-6)
    np.testing.assert_allclose(albedo[32, 20], [0, 1, 0], atol=1e-6)  # beside the sphere: the box



@pytest.mark.parametrize("shading, cast", [(True, True), (False, True), (False, False)])
def test_rays_pass_zero_sets_without_interior(shading, cast):
    # ``a - a`` is a's surface with nothing inside: the march stops on it, the surface test finds
    # no solid, and the ray goes on to the wall behind (as the mesh booleans' empty result shows).
    a = sc.sphere(1.0)
    wall = sc.box((4.0, 0.2, 4.0), center=(0.0, 3.0, 0.0))
    opts = {"shading": shading, "cast": cast}
    depth = render_loaded(_load((a - a) | wall, aov="depth", integrator=opts), spp=1, aov="depth")[..., 0]
    want = render_loaded(_load(wall, aov="depth", integrator=opts), spp=1, aov="depth")[..., 0]
    assert np.all(want[20:44, 20:44] > 0)  # the ghost's disc, seen in front of the wall
    np.testing.assert_allclose(depth, want, atol=2e-3)


@pytest.mark.parametrize("shading", [True, False])
def test_flush_cut_renders_like_the_solid_it_leaves(shading):
    # a - b with b flush with four faces of a: the SDF max(fa, -fb) is 0 on those faces beyond the
    # cut (sheets without interior); the rays stopping there must go on, so the image is that of
    # the half box the mesh booleans give.
    a = sc.box((2.0, 2.0, 2.0))
    cut = a - sc.box((2.0, 2.0, 2.0), center=(1.0, 0.0, 0.0))
    half = sc.box((1.0, 2.0, 2.0), center=(-0.5, 0.0, 0.0))
    cam = sc.Camera(origin=(2.5, -3.0, 2.0), target=(0, 0, 0), up=(0, 0, 1), fov=40)
    opts = {"shading": shading}
    depth = render_loaded(_load(cut, camera=cam, aov="depth", integrator=opts), spp=1, aov="depth")[..., 0]
    want = render_loaded(_load(half, camera=cam, aov="depth", integrator=opts), spp=1, aov="depth")[..., 0]
    assert (want > 0).sum() > 500
    assert np.sum((depth > 0) != (want > 0)) <= 4  # (pixels on the silhouette may differ)
    both = (depth > 0) & (want > 0)
    np.testing.assert_allclose(depth[both], want[both], atol=2e-3)

def test_native_albedo_comes_from_its_bsdf():
    scene = _load(sc.sphere(0.3, center=(0, 3, 3)), aov="albedo", shapes={"cube": _cube((0.05, 0, 0), 0.5)})
    albedo = render_loaded(scene, spp=1, aov="albedo")
    np.testing.assert_allclose(albedo[32, 32], [0.2, 0.4, 0.6], atol=1e-4)


def test_empty_body_renders_background_and_its_proxy_is_transparent():
    a = sc.sphere(1.0)
    empty = a - a
    img = render(empty, camera=FRONT, resolution=RES, spp=1, background=(0.1, 0.2, 0.3))
    np.testing.assert_allclose(img.reshape(-1, 3), np.tile([0.1, 0.2, 0.3], (RES[0] * RES[1], 1)), atol=1e-6)
    # A native cube inside the proxy (bounding box of a) is seen through it.
    scene = _load(empty, aov="depth", shapes={"cube": _cube((0.05, 0, 0), 0.5)})
    depth = render_loaded(scene, spp=1, aov="depth")[..., 0]
    assert depth[32, 32] == pytest.approx(4.5, abs=2e-3)


# ---------------------------------------------------------------------------------------------
# Radiometry, AO, shadows
# ---------------------------------------------------------------------------------------------

def test_lambert_under_directional_light_matches_analytic(output_dir):
    E, a = 2.0, 0.6
    ball = sc.sphere(1.0, albedo=a)
    light = {"type": "directional", "direction": [0.3, 1.0, -0.5], "irradiance": E}
    l_dir = -np.array(light["direction"]) / np.linalg.norm(light["direction"])
    scene = _load(ball, lights=[light], background=0.0, integrator={"aovs": "normal,mask"})
    img = np.array(mi.render(scene, spp=1))
    rgb, n, mask = img[..., :3], img[..., 3:6], img[..., 6]
    want = np.repeat(a * E / np.pi * np.maximum(n @ l_dir, 0.0)[..., None] * mask[..., None], 3, axis=-1)
    inside = mask > 0
    if not np.allclose(rgb[inside], want[inside], atol=2e-3):
        _save_failure(output_dir, "lambert_directional", rgb, want)
    np.testing.assert_allclose(rgb[inside], want[inside], atol=2e-3)
    # Normals themselves: pixel (32, 32)'s centre ray is half a pixel right of and below the axis.
    s = 0.5 * 2 * np.tan(np.radians(20)) / RES[0]
    d = np.array([s, 1.0, -s]) / np.linalg.norm([s, 1.0, -s])
    o = np.array([0.0, -5.0, 0.0])
    t = -(o @ d) - np.sqrt((o @ d) ** 2 - (o @ o - 1.0))
    np.testing.assert_allclose(n[32, 32], o + t * d, atol=2e-3)


def test_constant_environment_on_isolated_sphere_gives_albedo_times_radiance():
    a, Le = 0.7, 0.5
    ball = sc.sphere(1.0, albedo=a)
    scene = _load(ball, lights=[{"type": "constant", "radiance": Le}], integrator={"aovs": "mask,ao"})
    img = np.array(mi.render(scene, spp=1))
    mask, ao = img[..., 3], img[..., 4]
    inside = mask > 0
    np.testing.assert_allclose(ao[inside], 1.0, atol=1e-3)  # convex: no occlusion
    np.testing.assert_allclose(img[..., :3][inside], a * Le, atol=2e-3)
    np.testing.assert_allclose(img[..., :3][~inside], Le, atol=1e-6)  # misses see the environment


def test_point_light_radiometry():
    I, a = 5.0, 0.5
    ball = sc.sphere(1.0, albedo=a)
    light = {"type": "point", "position": [0, -3, 0], "intensity": I}
    scene = _load(ball, lights=[light], background=0.0)
    img = render_loaded(scene, spp=1)
    # Centre pixel: point (0,-1,0), normal towards the light at distance 2.
    assert img[32, 32, 0] == pytest.approx(a / np.pi * I / 4.0, rel=1e-2)


def test_ao_darkens_concave_corner():
    floor = sc.box((4, 4, 1), center=(0, 0, -0.5))
    wall = sc.box((1, 4, 4), center=(-0.5, 0, 1.0))
    cam = sc.Camera(origin=(3, -3, 2.5), target=(0, 0, 0), up=(0, 0, 1), fov=50)
    ao = render(floor | wall, camera=cam, resolution=RES, spp=1, aov="ao", integrator={"ao_step": 0.1})[..., 0]
    depth = render(floor | wall, camera=cam, resolution=RES, spp=1, aov="depth")[..., 0]
    # Crease pixel = the image centre (target (0,0,0) lies on the crease line).
    assert depth[32, 32] > 0
    assert ao[32, 32] < 0.75
    # Open floor near the front edge is unoccluded.
    assert ao[56, 40] == pytest.approx(1.0, abs=2e-2)


def _floor(z=0.0):
    return {"type": "rectangle", "to_world": mi.ScalarTransform4f().translate([0, 0, z]).scale(4.0),
            "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.5, 0.5, 0.5]}}}


def test_sdf_shadow_falls_on_native_floor(output_dir):
    cam = sc.Camera(origin=(5, 0, 3), target=(0, 0, 0), up=(0, 0, 1), fov=40)
    light = [{"type": "directional", "direction": [0, 0, -1], "irradiance": 3.0}]
    kw = dict(camera=cam, resolution=RES, spp=1, lights=light, background=0.0, shapes={"floor": _floor()})
    lit = render(sc.sphere(0.5, center=(0, 0, -50)), **kw)  # body far below the floor: no shadow
    shadowed = render(sc.sphere(0.5, center=(0, 0, 1.5)), **kw)
    # Floor point (0,0,0) is the image centre, straight below the sphere.
    if not shadowed[32, 32, 0] < 0.05 * lit[32, 32, 0]:
        _save_failure(output_dir, "sdf_shadow", shadowed, lit)
    assert lit[32, 32, 0] == pytest.approx(0.5 * 3.0 / np.pi, rel=1e-2)
    assert shadowed[32, 32, 0] < 0.05 * lit[32, 32, 0]
    # Far floor (image bottom corner) is as lit as without the sphere.
    assert shadowed[60, 4, 0] == pytest.approx(lit[60, 4, 0], rel=1e-3)


def test_native_shape_shadows_body():
    light = [{"type": "directional", "direction": [-1, 0, -1], "irradiance": 2.0}]
    cam = sc.Camera(origin=(5, 0, 0), target=(0, 0, 0), up=(0, 0, 1), fov=40)
    blocker = {"type": "rectangle",
               "to_world": mi.ScalarTransform4f().translate([2.5, 0, 2]).scale([1.0, 1.5, 1.0])}
    kw = dict(camera=cam, resolution=RES, spp=1, lights=light, background=0.0)
    lit = render(sc.sphere(1.0), **kw)
    shadowed = render(sc.sphere(1.0), shapes={"blocker": blocker}, **kw)
    # (the centre pixel's normal is half a pixel off the x axis)
    assert lit[32, 32, 0] == pytest.approx(0.8 * 2.0 / np.pi * np.sqrt(0.5), rel=5e-2)
    assert shadowed[32, 32, 0] < 1e-4


# ---------------------------------------------------------------------------------------------
# Differentiation
# ---------------------------------------------------------------------------------------------

def test_depth_gradient_of_sphere_centre_has_right_sign():
    ball = sc.sphere(1.0, center=(0.2, 0.0, 0.0), name="ball")
    scene = _load(ball, aov="depth")
    params = mi.traverse(scene)
    key = param_key("ball.center")
    dr.enable_grad(params[key])
    params.update()
    img = mi.render(scene, params, spp=1)
    depth = img[:, :, 3]
    # Interior pixels only (the mean over hits): moving the sphere away (+y) increases depth.
    inside = dr.detach(depth) > 0
    loss = dr.sum(dr.select(inside, depth, 0.0)) / dr.maximum(dr.sum(dr.select(inside, 1.0, 0.0)), 1.0)
    dr.backward(loss)
    g = np.array(dr.grad(params[key])).ravel()
    assert np.all(np.isfinite(g))
    assert g[1] > 0.5  # d(mean depth)/d(center.y) ~ 1
    assert abs(g[0]) < 0.2 * g[1]


def test_radiance_gradient_is_finite_and_nonzero():
    ball = sc.sphere(1.0, center=(0.2, 0.0, 0.0), name="ball")
    scene = _load(ball)
    params = mi.traverse(scene)
    keys = [param_key("ball.center"), param_key("ball.radius"), param_key("ball.albedo")]
    for k in keys:
        dr.enable_grad(params[k])
    params.update()
    img = mi.render(scene, params, spp=1)
    dr.backward(dr.mean(img[:, :32, :]) - dr.mean(img[:, 32:, :]))
    for k in keys:
        g = np.array(dr.grad(params[k])).ravel()
        assert np.all(np.isfinite(g)) and np.abs(g).max() > 1e-5, k


def test_unchanged_body_keeps_its_prepared_frame_values():
    import drjit as dr_

    body = sc.sphere(0.6, name="ball") | sc.box(0.5, center=(0.6, 0.0, 0.0), name="cube")
    scene = _load(body)
    other = _load(body, integrator={"cast": False})  # a second integrator tracing the same body
    integ, integ2 = scene.integrator(), other.integrator()

    def prepared(i=integ, s=scene):
        try:
            frame = i.prepare_frame(s)
            q = frame.bodies[0]
            union = dr_.detail.collect_indices(list(frame.union_box))
            return (q, union), dr_.detail.collect_indices(list(q.box) + q.vars)
        finally:
            i.end_frame()

    ((a, a_union), ia), ((b, b_union), ib) = prepared(), prepared()
    assert ia == ib and b.box is a.box  # same parameter variables: the same box variables
    assert b_union == a_union  # and the same union box (per integrator)
    _, i2 = prepared(integ2, other)
    assert i2 == ia  # shared with the other integrator, which must see the current ones
    body.set_params({"cube.center": (0.7, 0.0, 0.0)})
    (c, c_union), ic = prepared()
    assert ic != ia and c.bounds[1][0] > a.bounds[1][0] and c_union != a_union
    _, i2 = prepared(integ2, other)
    assert i2 == ic
    sp = mi.traverse(scene)
    dr.enable_grad(sp[param_key("ball.radius")])
    sp.update()
    (d, _), _ = prepared()
    assert d.grad and not c.grad
    # Edits made in place through mi.traverse are seen too.
    sp[param_key("cube.center")] = mi.Vector3f(0.0, 0.0, 0.0)
    dr.disable_grad(sp[param_key("ball.radius")])
    sp.update()
    (e, _), _ = prepared()
    assert e.bounds[1][0] < c.bounds[1][0]
    # Frames of both integrators after the edits are those of a fresh scene.
    fresh = render_loaded(_load(body), spp=1, aov="depth")
    np.testing.assert_array_equal(render_loaded(scene, spp=1, aov="depth"), fresh)


OTHER_CENTRE = "integrator.other.other.center"


def _bind_every_body(d):
    """``d`` without the integrator's explicit body list: load_mitsuba_scene then binds every
    ``sdfcsg`` shape of it (a second body is a body, not a native proxy)."""
    for v in d.values():
        if isinstance(v, dict) and v.get("type") == "sdfcsg":
            v.pop("bodies", None)
    return d


def _boxes_limit(monkeypatch, limit):
    """The integrator's atom boxes for up to ``limit`` atoms with gradients, however large."""
    from sdfcsg.integrators import frame

    monkeypatch.setattr(frame, "GRAD_BOXES", limit)
    monkeypatch.setattr(frame, "GRAD_BOXES_FILL", 1e9)


def _l2_step(scene, keys, one_pass):
    """Gradients enabled on the ``mi.traverse`` keys ``keys``, the image in one pass
    (``render_attached``) or Mitsuba's two (its derivative pass is ``render_backward``), and the
    backward pass of an L2 loss: ``(image, [gradient of each key])``."""
    params = mi.traverse(scene)
    for k in keys:
        dr.enable_grad(params[k])
    params.update()
    if one_pass:
        img = scene.integrator().render_attached(scene, seed=2, spp=1)
    else:
        img = mi.render(scene, params, spp=1, seed=2, seed_grad=5)
    dr.backward(dr.mean(dr.square(img - 0.3), axis=None))
    return np.array(dr.detach(img)), [np.array(dr.grad(params[k])).ravel() for k in keys]


@pytest.mark.parametrize("keys,settings", [(("ball.center",), {}), (("hole.radius", "cube.albedo"), {}),
                                           (("ball.radius", "hole.center"), {}),
                                           (("ball.center", "hole.radius"), {"prune": False}),
                                           (("ball.center",), {"aovs": "normal"}),
                                           (("ball.center", "other"), {})])
@pytest.mark.parametrize("one_pass", [True, False])
def test_derivative_lanes_from_atom_boxes_give_the_same_gradients(keys, settings, one_pass, monkeypatch):
    # With few atoms carrying gradients, the AD pass skips lanes provably far from their boxes
    # (pixel normal, AO, shadow and silhouette work; in Mitsuba's derivative pass the shading of
    # lanes without derivatives too): the image and every gradient must be those
    # of the pass that does the work everywhere (GRAD_BOXES = 0), a subtracted atom, a second
    # body without gradients, the unpruned evaluator and the normal AOV included.
    cam = sc.Camera(origin=(3.5, -3.0, 2.5), target=(0, 0, 0.2), up=(0, 0, 1), fov=40)
    light = [{"type": "directional", "direction": [-0.3, 0.4, -1.0], "irradiance": 3.0}]

    def run(limit):
        _boxes_limit(monkeypatch, limit)
        body = (sc.box(1.0, name="cube") - sc.cylinder(0.3, 2.0, center=(0.1, 0, 0), name="hole")) | sc.sphere(
            0.35, center=(0.2, 0.9, 0.6), name="ball") | sc.box((0.3, 0.3, 0.3), center=(-0.8, -0.6, 0.0))
        other = sc.sphere(0.3, center=(-0.6, 0.8, 0.9), name="other")  # a second body, no gradients
        d = _centre_sampler(scene_dict(body, camera=cam, resolution=RES, spp=1, lights=light,
                                       shapes={"floor": _floor(-0.5)},
                                       integrator={"ao_samples": 4, "shadow_softness": 12, **settings}))
        d["other"] = sc.csg_shape(other)
        d["sky"] = {"type": "constant", "radiance": {"type": "rgb", "value": [0.3, 0.35, 0.4]}}  # AO counts
        scene = load_mitsuba_scene(_bind_every_body(d))
        assert OTHER_CENTRE in mi.traverse(scene)
        # "other": the second body's centre (then both bodies carry gradients)
        return _l2_step(scene, [OTHER_CENTRE if k == "other" else param_key(k) for k in keys], one_pass)

    img_all, g_all = run(0)
    img, g = run(16)
    np.testing.assert_array_equal(img, img_all)
    for k, a, b in zip(keys, g, g_all):
        assert np.abs(b).max() > 1e-6, k
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-7 * np.abs(b).max(), err_msg=k)


def test_derivative_only_pass_shades_what_silhouette_rays_see(monkeypatch):
    # Mitsuba's derivative pass skips the shading of lanes without derivatives, but a ray in a
    # silhouette's band needs the radiance of what it sees (the jump): here a wall, far from the
    # moving ball, in the shadow of a slab that has no gradients.
    light = [{"type": "directional", "direction": [0.0, 0.5, -1.0], "irradiance": 3.0}]

    def run(limit):
        _boxes_limit(monkeypatch, limit)
        # The slab shades the wall behind the ball, not the ball.
        body = sc.sphere(0.5, name="ball") | sc.box((6.0, 0.2, 6.0), center=(0.0, 2.0, 0.0)) | sc.box(
            (6.0, 2.0, 0.2), center=(0.0, 1.0, 2.5))
        d = _centre_sampler(scene_dict(body, camera=FRONT, resolution=RES, spp=1, lights=light,
                                       integrator={"ao_samples": 0, "shadow_softness": 12}))
        scene = load_mitsuba_scene(d)
        params = mi.traverse(scene)
        key = param_key("ball.center")
        dr.enable_grad(params[key])
        params.update()
        img = mi.render(scene, params, spp=1, seed=2, seed_grad=5)
        dr.backward(dr.mean(img[:, :30, :], axis=None) - dr.mean(img[:, 34:, :], axis=None))  # moves in x
        return np.array(dr.grad(params[key])).ravel()

    g_all, g = run(0), run(16)
    assert np.abs(g_all).max() > 1e-5
    np.testing.assert_allclose(g, g_all, rtol=1e-4, atol=1e-7 * np.abs(g_all).max())


@pytest.mark.parametrize("seed", [3, 6, 13])
def test_derivative_lanes_on_random_trees(seed, monkeypatch):
    # The atom boxes on random trees (transforms, subtractions, smooth booleans for odd seeds, all
    # primitive types), two random parameters with gradients: both passes give the gradients of
    # the passes that skip nothing. (16 seeds were checked this way when this was written.)
    from csg_random import random_tree

    cam = sc.Camera(origin=(3.5, -3.0, 2.5), target=(0, 0, 0.0), up=(0, 0, 1), fov=45)
    light = [{"type": "directional", "direction": [-0.3, 0.4, -1.0], "irradiance": 3.0}]
    n_prims = int(np.random.default_rng(1000 + seed).integers(3, 9))
    tree = random_tree(np.random.default_rng(seed), n_prims, hard_only=seed % 2 == 0)
    keys = [k for k in tree.params() if not k.endswith("albedo")]
    pick = [keys[i] for i in np.random.default_rng(seed).choice(len(keys), size=min(2, len(keys)), replace=False)]

    def run(limit, one_pass):
        _boxes_limit(monkeypatch, limit)
        body = random_tree(np.random.default_rng(seed), n_prims, hard_only=seed % 2 == 0)
        d = _centre_sampler(scene_dict(body, camera=cam, resolution=(48, 48), spp=1, lights=light,
                                       shapes={"floor": _floor(-1.5)},
                                       integrator={"ao_samples": 3, "shadow_softness": 12}))
        d["sky"] = {"type": "constant", "radiance": {"type": "rgb", "value": [0.3, 0.35, 0.4]}}
        return _l2_step(load_mitsuba_scene(d), [param_key(k) for k in pick], one_pass)[1]

    for one_pass in (True, False):
        skipping, everywhere = run(16, one_pass), run(0, one_pass)
        assert max(np.abs(g).max() for g in everywhere) > 1e-5
        for k, a, b in zip(pick, skipping, everywhere):
            np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6 * max(np.abs(b).max(), 1e-3), err_msg=k)


@pytest.mark.parametrize("one_pass", [True, False])
def test_a_second_body_with_gradients_leaves_the_first_bodys_gradient(one_pass):
    # Each body's attached terms are its own: enabling gradients on another body must not change
    # this one's (a per-body select once overwrote the first body's normal derivative).
    cam = sc.Camera(origin=(3.5, -3.0, 2.5), target=(0, 0, 0.2), up=(0, 0, 1), fov=40)
    light = [{"type": "directional", "direction": [-0.3, 0.4, -1.0], "irradiance": 3.0}]

    def grad(keys):
        body = sc.box(1.0, name="cube") | sc.sphere(0.35, center=(0.2, 0.9, 0.6), name="ball")
        d = _centre_sampler(scene_dict(body, camera=cam, resolution=RES, spp=1, lights=light,
                                       integrator={"ao_samples": 4, "shadow_softness": 12}))
        d["other"] = sc.csg_shape(sc.sphere(0.3, center=(-0.6, 0.8, 0.9), name="other"))
        return _l2_step(load_mitsuba_scene(_bind_every_body(d)), keys, one_pass)[1][0]

    alone = grad([param_key("ball.center")])
    both = grad([param_key("ball.center"), OTHER_CENTRE])
    assert np.abs(alone).max() > 1e-6
    np.testing.assert_allclose(both, alone, rtol=1e-4, atol=1e-7 * np.abs(alone).max())


def test_atom_boxes_are_used_only_where_they_can_skip_work(monkeypatch):
    # A subtracted part's box is the kept part's (here the whole body): no boxes, every lane
    # does the work; a small part's box is kept, up to GRAD_BOXES atoms with gradients.
    from sdfcsg.integrators import frame as frame_mod

    body = (sc.box(1.6, name="cube") - sc.cylinder(0.3, 3.0, name="hole")) | sc.sphere(0.2, center=(1.2, 0, 0),
                                                                                         name="ball")
    scene = _load(body)
    integ = scene.integrator()
    params = mi.traverse(scene)

    def boxes(keys):
        for k in [param_key(k) for k in ("hole.radius", "ball.center", "cube.size")]:
            dr.disable_grad(params[k])
        for k in keys:
            dr.enable_grad(params[param_key(k)])
        params.update()
        frame = integ.prepare_frame(scene)
        integ.end_frame()
        return frame.bodies[0].grad_boxes

    assert boxes(["hole.radius"]) is None
    got = boxes(["ball.center"])
    assert got is not None and len(got) == 1
    np.testing.assert_allclose(np.array(got[0][0]).ravel(), [1.0, -0.2, -0.2], atol=1e-4)
    assert boxes(["cube.size"]) is None
    assert boxes([]) is None
    monkeypatch.setattr(frame_mod, "GRAD_BOXES", 0)
    assert boxes(["ball.center"]) is None


def test_scene_parameters_reach_the_body_after_set_params():
    # mi.traverse hands out the node's variables; a set_params afterwards gives the node new ones,
    # and params[k] = v; params.update() wrote into the old ones: silently lost, no gradients.
    body = sc.sphere(0.5, name="ball") | sc.box(0.4, center=(0.8, 0, 0), name="cube")
    scene = sc.load_mitsuba_scene(sc.scene_dict(body, resolution=(16, 16), spp=1))
    params = mi.traverse(scene)
    body.set_params({"ball.radius": 0.6, "cube.center": (0.9, 0.0, 0.0)})
    k = sc.param_key("ball.radius")
    params[k] = mi.Float(0.8)
    dr.enable_grad(params[k])
    params.update()
    radius = body.params()["ball.radius"]
    assert radius[0] == pytest.approx(0.8) and dr.grad_enabled(radius)
    # The parameter not written through params keeps its set_params value.
    np.testing.assert_allclose(np.array(body.params()["cube.center"]).ravel(), [0.9, 0.0, 0.0])
    # A value that set_params would refuse is refused here too.
    params[sc.param_key("cube.center")] = mi.Array3f(1e30, 0.0, 0.0)
    with pytest.raises(ValueError, match="cube.center"):
        params.update()


def test_preparing_a_frame_launches_no_kernel():
    # The frame's precision floors read the camera position; reading the sensor's transform
    # (an unevaluated variable) each frame added a kernel to every frame and fit step.
    body = sc.sphere(0.5, name="ball") | sc.box(0.4, center=(0.8, 0, 0), name="cube")
    scene = load_mitsuba_scene(scene_dict(body, resolution=(16, 16), spp=1))
    integ = scene.integrator()
    render_loaded(scene, spp=1)
    body.set_params({"ball.radius": 0.45})
    dr.eval(body.params()["ball.radius"])
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        dr.kernel_history()
        integ.prepare_frame(scene)
        integ.frame_state()
        kernels = [k for k in dr.kernel_history() if k["type"] == dr.KernelType.JIT]
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, False)
        integ.end_frame()
    assert kernels == []


# ---------------------------------------------------------------------------------------------
# The ``evaluator`` property: the structure-independent tape against the inlined kernels
# ---------------------------------------------------------------------------------------------

def _jit_kernels(f):
    """``(f(), [(hash, cache hit)])`` of the JIT kernels that ``f`` launches."""
    out, h = jit_kernels(f)
    return out, [(k["hash"], bool(k["cache_hit"])) for k in h]


def _tape_test_body(seed, n=6):
    from csg_random import random_tree

    return random_tree(np.random.default_rng(seed), n, hard_only=False)


@pytest.mark.parametrize("seed", [3, 8])
def test_tape_and_inlined_images_agree(seed, output_dir):
    body = _tape_test_body(seed)
    lo, hi = body.bounds()
    c = 0.5 * (lo + hi)
    cam = sc.Camera(origin=tuple(c + (0.0, -2.5 * float(np.max(hi - lo)), 0.6)), target=tuple(c), up=(0, 0, 1), fov=40)
    kw = dict(camera=cam, resolution=RES, spp=1)
    imgs = {}
    for ev in ("inlined", "tape"):
        integ = {"evaluator": ev, "aovs": "depth,normal"}
        scene = mi.load_dict(_centre_sampler(scene_dict(body, integrator=integ, **kw)))
        imgs[ev] = np.asarray(mi.render(scene, spp=1))
        frame = scene.integrator().prepare_frame(scene)
        try:  # each traced its own way
            assert frame.bodies[0].tape == (ev == "tape")
        finally:
            scene.integrator().end_frame()
    a, b = imgs["tape"], imgs["inlined"]
    depth_a, depth_b = a[..., 3], b[..., 3]
    # The same stops up to the march's threshold (eps t; 4 of them for the retries' restarts);
    # rays grazing a surface within it may stop on either side: a few pixels at most.
    tol = 4.0 * 1e-4 * np.maximum(depth_b, 1.0) + 1e-5
    far = np.abs(depth_a - depth_b) > tol
    off = np.abs(a - b).max(axis=-1) > 1e-3
    if far.mean() > 0.01 or off.mean() > 0.01:
        _save_failure(output_dir, f"tape_vs_inlined_{seed}", a[..., :3], b[..., :3])
    assert (depth_b > 0).mean() > 0.05  # the body is in view
    assert far.mean() <= 0.01, f"{far.sum()} pixels' depths differ by more than the march's threshold"
    assert off.mean() <= 0.01, f"{off.sum()} pixels differ by more than 1e-3"


@pytest.mark.parametrize("aov", [None, "depth"])
def test_a_new_structure_on_the_tape_compiles_no_kernel(aov):
    # A structure's first frame with the tape runs only kernels that another tree's frame ran
    # (by hash: the on-disk kernel cache makes "cache hits" of compiled ones too); the inlined
    # kernels of the same new structure are new ones (so the test can tell them apart). Fixed
    # clip planes and a point light: Mitsuba bakes the derived clip planes and a directional
    # light's scene bounding sphere into its kernels (the scene's, not the integrator's).
    first, second = _tape_test_body(21, 5), _tape_test_body(22, 9)
    cam = sc.Camera(origin=(0, -6, 1), target=(0, 0, 0), up=(0, 0, 1), near_clip=0.01, far_clip=100.0)
    lights = [{"type": "constant", "radiance": {"type": "rgb", "value": [0.2, 0.22, 0.25]}},
              {"type": "point", "position": [3.0, -4.0, 5.0],
               "intensity": {"type": "rgb", "value": [40.0, 40.0, 40.0]}}]
    kw = dict(camera=cam, resolution=(32, 32), spp=1, aov=aov, lights=lights)
    _, ks_first = _jit_kernels(lambda: render(first, integrator={"evaluator": "tape"}, **kw))
    seen = {h for h, _ in ks_first}
    img, ks = _jit_kernels(lambda: render(second, integrator={"evaluator": "tape"}, **kw))
    assert ks and {h for h, _ in ks} <= seen, f"{len({h for h, _ in ks} - seen)} new kernels"
    ref, ks_inl = _jit_kernels(lambda: render(second, integrator={"evaluator": "inlined"}, **kw))
    assert {h for h, _ in ks_inl} - seen
    assert np.abs(img - ref).max(axis=-1).mean() < 0.01


def test_a_recorded_tape_frame_replays_with_the_new_buffer(monkeypatch):
    # New parameter values re-fill the tape's buffer (a new variable): a recorded frame must
    # replay reading it, not the buffer it was recorded with. Whether Dr.Jit replays or records
    # a call again is its own choice (value-dependent): of several edits, at least one must
    # replay, and every frame must be the fresh render's. (The plain tape: the grid's new cell
    # buffers make Dr.Jit record each frame with new values again.)
    import sdfcsg.frozen as frozen
    from sdfcsg.integrators import frame
    from sdfcsg.program.tape import TapeProgram

    monkeypatch.setattr(frame, "TAPE_PROGRAM", TapeProgram)
    first = sc.sphere(0.7, center=(-0.3, 0.0, 0.0), name="ball") | sc.box(0.6, center=(0.3, 0.0, 0.2), name="cube")
    scene = _load(first, integrator={"evaluator": "tape", "aovs": "depth"})
    base = np.asarray(frozen.render_frame(scene, spp=1))
    replays = 0
    for i, (r, c) in enumerate([(0.6, (0.3, 0.1, 0.2)), (0.9, (0.5, 0.0, -0.1)), (0.62, (0.3, 0.1, 0.2)),
                                (0.85, (0.45, 0.0, -0.1)), (0.65, (0.35, 0.05, 0.1))]):
        first.set_params({"ball.radius": r, "cube.center": c})
        n = frozen.recordings(scene)
        img = np.asarray(frozen.render_frame(scene, spp=1))
        replays += i > 0 and frozen.recordings(scene) == n  # (the first edit's call may record once more)
        fresh = np.asarray(mi.render(_load(first, integrator={"evaluator": "tape", "aovs": "depth"}), spp=1))
        assert np.abs(base - fresh).max() > 0.1
        np.testing.assert_allclose(img, fresh, atol=1e-5)
    assert replays >= 1


def test_auto_traces_a_new_structure_with_the_tape_in_edit_loops():
    from sdfcsg.integrators.frame import EvaluatorPolicy

    body = _tape_test_body(41, 4)
    scene = _load(body)  # evaluator "auto", the default
    integ = scene.integrator()

    def tape(interactive):
        with integ.interactive_frames() if interactive else contextlib.nullcontext():
            frame = integ.prepare_frame(scene)
        integ.end_frame()
        return frame.bodies[0].tape

    assert not tape(False)  # a plain render: the inlined kernels
    kinds = [tape(True) for _ in range(EvaluatorPolicy.STABLE_FRAMES + 2)]
    assert kinds == [True] * EvaluatorPolicy.STABLE_FRAMES + [False] * 2
    assert not tape(False)


def test_auto_keeps_the_tape_until_the_inlined_kernels_are_ready():
    from sdfcsg.integrators.frame import EvaluatorPolicy

    body = _tape_test_body(43, 4)
    scene = _load(body)
    integ = scene.integrator()
    warm = {"ready": False}
    seen = []

    def ready(b):
        seen.append(b)
        return warm["ready"]

    def tape():
        with integ.interactive_frames(ready):
            frame = integ.prepare_frame(scene)
        integ.end_frame()
        return frame.bodies[0].tape

    # Past STABLE_FRAMES: the tape while the kernels are not ready, the inlined ones once they are.
    assert [tape() for _ in range(EvaluatorPolicy.STABLE_FRAMES + 2)] == [True] * (EvaluatorPolicy.STABLE_FRAMES + 2)
    assert seen and all(b is body for b in seen)
    integ.pin_inlined(scene)  # (the literals a warm-up elsewhere compiles with)
    warm["ready"] = True
    assert not tape()
    with pytest.raises(TypeError, match="ready"):
        with integ.interactive_frames(ready=True):
            pass
    # "tape" and "inlined" do not ask.
    for ev, want in (("tape", True), ("inlined", False)):
        s2 = _load(_tape_test_body(43, 4), integrator={"evaluator": ev})
        with s2.integrator().interactive_frames(lambda b, want=want: not want):
            assert s2.integrator().prepare_frame(s2).bodies[0].tape is want
        s2.integrator().end_frame()


def test_pin_inlined_fixes_the_literals_from_the_values_then():
    # pin_inlined fixes the cutoff and the reach from the current values: a later edit (a part
    # moved far, a larger box) keeps them, so kernels that a warm-up compiled from the pinned
    # values are this integrator's.
    def first_frame(body, pin_then=None):
        scene = _load(body, integrator={"evaluator": "inlined"})
        integ = scene.integrator()
        if pin_then is not None:
            integ.pin_inlined(scene)
            body.set_params(pin_then)
        q = integ.prepare_frame(scene).bodies[0]
        integ.end_frame()
        return q.sdf.cutoff, q.reach_cutoff

    body = _tape_test_body(47, 4)
    key = next(k for k in body.params() if k.endswith("center"))
    far = {key: [6.0, 0.0, 0.0]}
    before = first_frame(_tape_test_body(47, 4))
    moved = _tape_test_body(47, 4)
    moved.set_params(far)
    after = first_frame(moved)
    assert after != before  # the literals depend on the values
    assert first_frame(body, pin_then=far) == before



def test_tape_gradients_match_the_inlined_ones():
    # With gradients the tape gives the values and the deciding atoms, the atoms' formulas the
    # derivatives: the same gradients as the inlined evaluator's (same seed, same samples).
    grads = {}
    for ev in ("inlined", "tape"):
        body = sc.sphere(0.8, center=(0.1, 0.0, 0.0), name="ball") - sc.box(0.5, center=(0.4, -0.5, 0.2), name="cut")
        scene = _load(body, integrator={"evaluator": ev})
        params = mi.traverse(scene)
        keys = [param_key("ball.center"), param_key("cut.size"), param_key("ball.albedo")]
        for k in keys:
            dr.enable_grad(params[k])
        params.update()
        img = mi.render(scene, params, spp=1, seed=3)
        dr.backward(dr.mean(img[:, :32, :]) - dr.mean(img[32:, :, :]))
        grads[ev] = np.concatenate([np.array(dr.grad(params[k])).ravel() for k in keys])
    assert np.abs(grads["inlined"]).max() > 1e-4
    np.testing.assert_allclose(grads["tape"], grads["inlined"], rtol=1e-3, atol=1e-5)
