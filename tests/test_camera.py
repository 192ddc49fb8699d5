"""sdfcsg.Camera: checks, clip planes derived from the scene, scale and precision."""

import json

import numpy as np
import pytest

import sdfcsg as sc

RES = (32, 32)


def _mask(body, cam, **kw):
    return sc.render(body, camera=cam, resolution=RES, spp=1, aov="mask", **kw)[..., 0] > 0


@pytest.fixture(scope="module")
def unit_mask():
    return _mask(sc.sphere(1.0), sc.Camera(origin=(4, 3, 2)))


def test_up_of_any_length_works(unit_mask):
    # Before: up = (0, 0, 1e-30) passed the checks and rendered nothing (normalized in float32).
    assert np.array_equal(_mask(sc.sphere(1.0), sc.Camera(origin=(4, 3, 2), up=(0, 0, 1e-30))), unit_mask)
    assert np.array_equal(_mask(sc.sphere(1.0), sc.Camera(origin=(4, 3, 2), up=(0, 0, 1e20))), unit_mask)


def test_a_tiny_view_vector_works_where_it_is_resolved():
    body = sc.sphere(1.0, center=(5, 0, 0))
    far = _mask(body, sc.Camera(origin=(0, 0, 0), target=(5, 0, 0)))
    assert far.any()
    assert np.array_equal(_mask(body, sc.Camera(origin=(0, 0, 0), target=(1e-30, 0, 0))), far)


@pytest.mark.parametrize("kw, name", [({"origin": (1e5, 0, 0), "target": (1e5 + 1e-9, 0, 0)}, "target"),
                                      ({"target": (4, 3, 2)}, "target"), ({"up": (4, 3, 2)}, "up"),
                                      ({"up": (0, 0, 0)}, "up"), ({"near_clip": 0.0}, "near_clip"),
                                      ({"far_clip": -1.0}, "far_clip"), ({"near_clip": float("nan")}, "near_clip"),
                                      ({"near_clip": 2.0, "far_clip": 1.0}, "far_clip"),
                                      ({"near_clip": 1e-40}, "near_clip"), ({"far_clip": "far"}, "far_clip")])
def test_bad_cameras_name_the_field(kw, name):
    with pytest.raises((ValueError, TypeError), match=name):
        sc.Camera(**{"origin": (4, 3, 2), **kw})


def test_clip_planes_round_trip_through_scene_files(tmp_path):
    cam = sc.Camera(origin=(4, 3, 2), near_clip=0.5, far_clip=20.0)
    assert cam.to_dict()["near_clip"] == 0.5 and "near_clip" not in sc.Camera().to_dict()
    path = tmp_path / "s.json"
    sc.save_scene(sc.Scene(body=sc.sphere(1.0), camera=cam), path)
    assert sc.load_scene(path).camera == cam
    d = json.loads(path.read_text())
    d["camera"]["near_clip"] = -1
    with pytest.raises(sc.SceneError, match="camera.near_clip"):
        sc.scene_from_dict(d)
    d["camera"]["near_clip"] = 0.1
    d["camera"]["far"] = 3
    with pytest.raises(sc.SceneError, match="camera.far"):
        sc.scene_from_dict(d)


def test_derived_clip_planes_hold_the_scene():
    cam = sc.Camera(origin=(4, 3, 2))
    near, far = cam.clip_range((-1, -1, -1), (1, 1, 1))
    assert 0 < near < 0.01 * 3.0 and 100 * np.linalg.norm([5, 4, 3]) < far < 1e5
    near, far = cam.clip_range((-np.inf, -np.inf, -np.inf), (np.inf, np.inf, 0.0))  # a half-space
    assert 0 < near < 0.01 and far > 1e4
    near, far = sc.Camera(origin=(0.5, 0, 0)).clip_range((-10, -10, -10), (10, 10, 10))  # inside the box
    assert 0 < near < 1e-4 and far > 1e4
    near, far = sc.Camera(origin=(4e6, 3e6, 2e6)).clip_range((-1e6, -1e6, -1e6), (1e6, 1e6, 1e6))
    assert 1e3 < near < 3e4 and far > 1e9
    assert cam.clip_range() == (None, None)
    assert sc.Camera(origin=(4, 3, 2), far_clip=7.0).clip_range((-1, -1, -1), (1, 1, 1))[1] == 7.0
    near, far = sc.Camera(origin=(4, 3, 2), near_clip=50.0).clip_range((-1, -1, -1), (1, 1, 1))
    assert near == 50.0 and far > near


def test_a_body_moved_after_loading_stays_in_view():
    # The clip planes are derived when the scene is loaded; edits may move the body away.
    import mitsuba as mi

    from sdfcsg.render import render_loaded, scene_dict

    body = sc.sphere(0.5, name="ball")
    scene = mi.load_dict(scene_dict(body, camera=sc.Camera(origin=(4, 3, 2)), resolution=RES, spp=1, aov="mask"))
    body.set_params({"ball.center": (-40.0, -30.0, -20.0), "ball.radius": 5.0})  # 10x further, along the view
    img = render_loaded(scene, spp=1, aov="mask")[..., 0]
    assert img[RES[1] // 2, RES[0] // 2] > 0


def test_user_clip_planes_are_applied(unit_mask):
    # A far plane in front of the sphere: nothing; a near plane behind it: nothing.
    assert not _mask(sc.sphere(1.0), sc.Camera(origin=(4, 3, 2), far_clip=3.0)).any()
    assert not _mask(sc.sphere(1.0), sc.Camera(origin=(4, 3, 2), near_clip=7.0)).any()
    assert np.array_equal(_mask(sc.sphere(1.0), sc.Camera(origin=(4, 3, 2), near_clip=1.0, far_clip=9.0)),
                          unit_mask)


@pytest.mark.parametrize("scale", [1e-3, 1e6])
def test_scenes_of_any_scale_render(scale, unit_mask):
    # Before: blank at 1e-3 (Mitsuba's near plane 0.01) and at 1e6 (far plane 1e4, tracing boxes
    # clipped at 1e5).
    cam = sc.Camera(origin=(4 * scale, 3 * scale, 2 * scale))
    m = _mask(sc.sphere(scale), cam)
    assert np.array_equal(m, unit_mask)


def test_native_shapes_widen_the_clip_range():
    # A floor far behind the small sphere still shows: the far plane follows the native shapes.
    floor = {"type": "rectangle", "to_world": {"translate": [0, 0, -1e5], "scale": 1e6}}
    img = sc.render(sc.sphere(1.0), camera=sc.Camera(origin=(4, 3, 2)), resolution=RES, spp=1, aov="mask",
                    shapes={"floor": floor})
    assert img[-1].min() > 0  # the bottom row sees the floor
    clipped = sc.render(sc.sphere(1.0), camera=sc.Camera(origin=(4, 3, 2), far_clip=1e4), resolution=RES, spp=1,
                        aov="mask", shapes={"floor": floor})
    assert clipped[-1].max() == 0  # (Mitsuba's default far plane)


def test_far_from_the_origin_precision(unit_mask):
    # A unit sphere 1e5 from the origin lost 18% of its pixels (tracing boxes clipped at 1e5);
    # at 1e6 float32 cannot hold it: a clear refusal instead of an empty image.
    c = np.array([1e5, 0, 0])
    m = _mask(sc.sphere(1.0, center=c), sc.Camera(origin=tuple(c + [4, 3, 2]), target=tuple(c)))
    assert np.count_nonzero(m != unit_mask) <= 0.03 * np.count_nonzero(unit_mask)
    c = np.array([1e6, 0, 0])
    with pytest.raises(ValueError, match="float32"):
        _mask(sc.sphere(1.0, center=c), sc.Camera(origin=tuple(c + [4, 3, 2]), target=tuple(c)))
