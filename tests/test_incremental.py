"""EditView (sdfcsg.incremental): incremental frames against fresh renders of the same state."""

import drjit as dr
import numpy as np
import pytest
from kernel_history import jit_kernels

import sdfcsg as sc
from sdfcsg import frozen
from sdfcsg.backend import Float
from sdfcsg.incremental import EditView
from sdfcsg.render import mitsuba, render_frame, scene_dict

CAM = sc.Camera(origin=(3.2, -2.6, 2.4), target=(0.0, 0.0, -0.2), fov=45)
RES = (64, 48)
SUN = {"type": "directional", "direction": [-0.2, 0.1, -1.0], "irradiance": {"type": "rgb", "value": [2.0, 2.0, 2.0]}}
#: The view and the fresh renders it is checked against trace the same way (see _scene).
INLINED = {"evaluator": "inlined"}
SKY = {"type": "constant", "radiance": {"type": "rgb", "value": [0.2, 0.2, 0.25]}}


def _body():
    """A table with a hole, a post, and a ball high above the table (its shadow falls on it)."""
    table = sc.box((2.4, 2.4, 0.2), center=(0.0, 0.0, -0.6), name="table") - sc.cylinder(
        0.3, 1.0, center=(-0.6, 0.5, -0.6), name="hole")
    return table | sc.box((0.3, 0.3, 0.8), center=(0.7, -0.6, -0.1), name="post") | sc.sphere(
        0.25, center=(0.2, 0.3, 0.9), name="ball")


def _scene(body, lights=(SUN, SKY), aov=None, integrator=None, **film):
    # The inlined kernels unless asked otherwise: the view and the fresh render it is checked
    # against then trace the same way (by default, "auto", an edit loop's first frames use the
    # tape: tests below).
    integrator = INLINED if integrator is None else integrator
    mi = mitsuba()
    d = scene_dict(body, camera=CAM, resolution=RES, spp=1, aov=aov, lights=[dict(x) for x in lights],
                   integrator=integrator)
    d["sensor"]["film"].update(film)
    return mi.load_dict(d)


def _check(view, scene, *, incremental, max_fraction=1.0):
    """The view's next frame against a fresh render of the same state."""
    got = np.array(view.render())
    want = np.array(render_frame(scene, spp=1, seed=view.seed))
    assert view.incremental is incremental
    if incremental:
        assert 0.0 <= view.fraction <= max_fraction
    # Kept pixels may differ within the march's tolerance (a hit within eps * t, a normal there);
    # a pixel the view fails to re-trace differs by whole shades.
    np.testing.assert_allclose(got, want, rtol=1e-3, atol=1e-3)
    assert np.mean(np.abs(got - want) > 1e-5) < 0.01
    return got


def test_first_frame_is_a_full_render(variant):
    scene = _scene(_body())
    view = EditView(scene)
    assert view.incremental is None
    got = np.array(view.render())
    assert view.incremental is False and view.fraction == 1.0
    assert np.array_equal(got, np.array(render_frame(scene, spp=1, seed=0)))


@pytest.mark.parametrize("aov", [None, "depth", "normal", "ao"])
def test_edits_match_fresh_renders(variant, aov):
    body = _body()
    scene = _scene(body, aov=aov)
    view = EditView(scene)
    view.render()
    rng = np.random.default_rng(7)
    for i in range(4):
        c = np.array([0.2, 0.3, 0.9]) + rng.normal(0.0, 0.08, 3)
        body.set_params({"ball.center": c.tolist(), **({"post.size": [0.3, 0.3, 0.8 + 0.05 * i]} if i == 2 else {})})
        _check(view, scene, incremental=True, max_fraction=0.6)


def test_a_moving_shadow_is_re_traced(variant):
    # Table pixels in the ball's old and new shadow change although their rays pass far from the
    # ball: only the shadow-ray test finds them.
    body = _body()
    scene = _scene(body, lights=(SUN,))
    view = EditView(scene)
    before = np.array(view.render())
    body.set_params({"ball.center": [-0.3, -0.2, 0.9]})
    after = _check(view, scene, incremental=True, max_fraction=0.5)
    changed = np.any(np.abs(after - before) > 1e-3, axis=-1)
    assert changed.sum() > 20
    # The ball's shadow region moved on the table: pixels below the ball's image changed.
    rows = np.nonzero(changed.any(axis=1))[0]
    assert rows.max() > RES[1] // 2


def test_a_moved_union_box_re_traces_the_shadows_it_ends(variant):
    # Soft-shadow marches end at the bodies' union box; raising the top ball raises its top face,
    # so grazing shadow rays over the other ball now sample further: their penumbra changes.
    sun = {**SUN, "direction": [-0.6, 0.2, -1.0]}
    body = sc.box((2.4, 2.4, 0.2), center=(0.0, 0.0, -0.6), name="table") | sc.sphere(
        0.3, center=(0.3, -0.3, 0.0), name="b") | sc.sphere(0.3, center=(-0.5, 0.5, 0.0), name="a")
    mi = mitsuba()
    scene = mi.load_dict(scene_dict(body, camera=CAM, resolution=(128, 96), spp=1, lights=[sun], integrator=INLINED))
    view = EditView(scene)
    view.render()
    for z in (0.5, 1.0, 0.0):
        body.set_params({"a.center": [-0.5, 0.5, z]})
        _check(view, scene, incremental=True, max_fraction=0.6)


def test_shadows_on_a_native_floor_and_two_bodies(variant):
    # The floor is a Mitsuba rectangle: its pixels in the ball's old and new shadow are re-traced
    # from their (native) hit points; a second body edited in the same frame.
    mi = mitsuba()
    ball = sc.sphere(0.35, center=(0.0, 0.0, 0.2), name="ball")
    post = sc.box((0.3, 0.3, 1.0), center=(0.9, 0.6, -0.5), name="post")
    d = scene_dict(ball, camera=CAM, resolution=RES, spp=1, lights=[SUN, SKY], integrator=INLINED)
    d["floor"] = {"type": "rectangle", "to_world": mi.ScalarTransform4f().translate([0, 0, -1]).scale(3)}
    d["post"] = sc.csg_shape(post)
    d["integrator"]["bodies"] += f",post={d['post']['body']}"
    scene = mi.load_dict(d)
    view = EditView(scene)
    before = np.array(view.render())
    ball.set_params({"ball.center": [-0.4, 0.3, 0.2]})
    post.set_params({"post.size": [0.3, 0.3, 1.3]})  # (raises the union box's top: many shadow rays)
    after = _check(view, scene, incremental=True)
    assert np.sum(np.any(np.abs(after - before) > 1e-3, axis=-1)) > 20
    params = mi.traverse(scene)
    params["floor.to_world"] = mi.ScalarTransform4f().translate([0, 0, -0.9]).scale(3)  # a native shape moves
    params.update()
    _check(view, scene, incremental=False)
    _check(view, scene, incremental=True, max_fraction=0.0)


@pytest.mark.parametrize("seed", range(3))
def test_random_bodies_and_edits_match_fresh_renders(variant, seed):
    # Parts of every kind (smooth blends, rounds, shells, ellipsoids, transforms: SDFs that are
    # only bounds reach past their boxes) on a slab that catches their shadows.
    from csg_random import random_tree

    rng = np.random.default_rng(seed)
    parts = [random_tree(rng, int(rng.integers(1, 4)), hard_only=False).translate(
        tuple(rng.uniform(-1.2, 1.2, 3) * [1, 1, 0.5])) for _ in range(4)]
    body = sc.union(sc.box((5.0, 5.0, 0.2), center=(0, 0, -1.4), name="slab"), *parts)
    cam = sc.Camera(origin=(4.5, -3.8, 3.2), target=(0.0, 0.0, -0.3), fov=50)
    mi = mitsuba()
    scene = mi.load_dict(scene_dict(body, camera=cam, resolution=RES, spp=1, lights=[SUN, SKY], integrator=INLINED))
    view = EditView(scene)
    view.render()
    keys = [k for k in body.params() if k.endswith(".center") and not k.startswith("slab")]
    for _ in range(3):
        key = keys[int(rng.integers(len(keys)))]
        c = np.array(sc.program.nodes.to_numpy(body.params()[key])) + rng.normal(0.0, 0.08, 3)
        body.set_params({key: c.tolist()})
        _check(view, scene, incremental=True)


@pytest.mark.parametrize("opts", [{"prune": False}, {"cast": False}, {"ao_samples": 0}, {"shadow_softness": 0.0}])
def test_integrator_settings(variant, opts):
    body = _body()
    mi = mitsuba()
    scene = mi.load_dict(scene_dict(body, camera=CAM, resolution=RES, spp=1, lights=[SUN, SKY],
                                    integrator={**INLINED, **opts}))
    view = EditView(scene)
    view.render()
    for c in ([0.0, 0.0, 0.8], [-0.3, 0.2, 0.7]):
        body.set_params({"ball.center": c})
        _check(view, scene, incremental=True, max_fraction=0.6)


def test_nothing_changed_traces_nothing(variant):
    scene = _scene(_body())
    view = EditView(scene)
    first = np.array(view.render())
    again = np.array(view.render())
    assert view.incremental and view.fraction == 0.0
    assert np.array_equal(first, again)


def test_several_parts_and_a_body_without_top_union(variant):
    body = _body()
    scene = _scene(body)
    view = EditView(scene)
    view.render()
    body.set_params({"ball.radius": 0.3, "post.center": [0.6, -0.6, -0.1], "hole.radius": 0.35})
    _check(view, scene, incremental=True)
    # A difference at the top: the whole body is one part.
    body2 = sc.box(1.5, name="cube") - sc.sphere(0.9, name="ball")
    scene2 = _scene(body2)
    view2 = EditView(scene2)
    view2.render()
    body2.set_params({"ball.radius": 0.95})
    _check(view2, scene2, incremental=True)


def test_camera_change_and_reset_give_full_frames(variant):
    mi = mitsuba()
    body = _body()
    scene = _scene(body)
    view = EditView(scene)
    view.render()
    params = mi.traverse(scene)
    params["sensor.to_world"] = mi.ScalarTransform4f().look_at(origin=[3.0, -2.8, 2.2], target=[0, 0, -0.2],
                                                               up=[0, 0, 1])
    params.update()
    _check(view, scene, incremental=False)
    body.set_params({"ball.radius": 0.2})
    _check(view, scene, incremental=True)
    view.reset()
    _check(view, scene, incremental=False)


def test_light_change_gives_a_full_frame(variant):
    mi = mitsuba()
    scene = _scene(_body())
    view = EditView(scene)
    view.render()
    params = mi.traverse(scene)
    key = next(k for k in params.keys() if k.endswith("irradiance.value"))
    params[key] = mi.Color3f(1.0, 0.5, 0.5)
    params.update()
    _check(view, scene, incremental=False)


def test_rgba_film_and_unfrozen_frames(variant, monkeypatch):
    monkeypatch.setattr(frozen, "FREEZE", False)
    body = _body()
    scene = _scene(body, pixel_format="rgba")
    view = EditView(scene, seed=3)
    view.render()
    body.set_params({"ball.center": [0.0, 0.0, 0.8]})
    got = _check(view, scene, incremental=True, max_fraction=0.6)
    assert got.shape[-1] == 4


def test_unsupported_set_ups_render_full_frames(variant):
    area = {"type": "rectangle", "emitter": {"type": "area", "radiance": {"type": "rgb", "value": [3.0, 3.0, 3.0]}}}
    mi = mitsuba()
    body = _body()
    d = scene_dict(body, camera=CAM, resolution=RES, spp=1, lights=[SUN], integrator=INLINED)
    d["panel"] = {**area, "to_world": mi.ScalarTransform4f().translate([0, 0, 3]).scale(0.5)}
    scene = mi.load_dict(d)
    view = EditView(scene)
    view.render()
    body.set_params({"ball.radius": 0.3})
    _check(view, scene, incremental=False)
    # A film size that is not a multiple of the 4x4 tiles.
    odd = _scene(_body(), width=30)
    view = EditView(odd)
    _check(view, odd, incremental=False)


def test_bad_arguments(variant):
    mi = mitsuba()
    native = mi.load_dict({"type": "scene", "integrator": {"type": "path"}, "s": {"type": "sphere"}})
    with pytest.raises(TypeError, match="scene: EditView needs the sdfcsg integrator"):
        EditView(native)
    with pytest.raises(TypeError, match="scene: EditView needs a loaded Mitsuba scene"):
        EditView(sc.Scene(body=_body()))
    for seed in (-1, 1.5, True):
        with pytest.raises(ValueError, match="seed"):
            EditView(_scene(_body()), seed=seed)
    with pytest.raises(TypeError, match="ready"):
        EditView(_scene(_body()), ready=True)


def test_ready_keeps_the_frames_on_the_tape_until_it_says_so(variant):
    from sdfcsg.integrators.frame import EvaluatorPolicy

    scene = _scene(_body(), integrator={})  # (evaluator "auto")
    fresh = np.asarray(render_frame(scene, spp=1, seed=0))  # (not an edit loop's: the inlined kernels)
    warm = {"ready": False}
    view = EditView(scene, ready=lambda body: warm["ready"])
    for _ in range(2):  # (the second call may record once more)
        view.reset()
        np.asarray(view.render())
    n = frozen.recordings(scene, "edit")
    # Without ready, the inlined kernels would come after STABLE_FRAMES: a new recording.
    for _ in range(EvaluatorPolicy.STABLE_FRAMES + 2):
        view.reset()
        tape = np.asarray(view.render())
    assert frozen.recordings(scene, "edit") == n
    warm["ready"] = True
    view.reset()
    img = np.asarray(view.render())
    assert frozen.recordings(scene, "edit") == n + 1  # the inlined frame's
    np.testing.assert_allclose(img, fresh, atol=1e-4)
    assert np.abs(tape - fresh).max() < 0.05  # (the tape's frame: the same image within its tolerance)


def test_gradients_enabled_give_plain_frames(variant):
    body = _body()
    scene = _scene(body)
    view = EditView(scene)
    view.render()
    r = dr.opaque(Float, 0.25)
    dr.enable_grad(r)
    body.set_params({"ball.radius": r})
    got = np.array(view.render())
    assert view.incremental is False
    assert got.shape == (RES[1], RES[0], 3)


@pytest.mark.parametrize("aov", [None, "depth"])
def test_tape_edits_match_fresh_renders(variant, aov):
    body = _body()
    scene = _scene(body, aov=aov, integrator={"evaluator": "tape"})
    view = EditView(scene)
    view.render()
    rng = np.random.default_rng(5)
    for _ in range(3):
        c = np.array([0.2, 0.3, 0.9]) + rng.normal(0.0, 0.08, 3)
        body.set_params({"ball.center": c.tolist()})
        _check(view, scene, incremental=True, max_fraction=0.6)


def _kernel_hashes(f):
    out, h = jit_kernels(f)
    return out, {k["hash"] for k in h}


def test_a_structural_edit_shows_its_first_frame_without_a_new_kernel(variant):
    # By default ("auto"), a new structure's frames use the tape: after an edit that adds a part
    # (a new body, a new scene, as the editor loads it), the view's first frame runs only kernels
    # that the previous structure's frames ran, and it is the fresh render of the new body.
    cam = sc.Camera(origin=(3.2, -2.6, 2.4), target=(0.0, 0.0, -0.2), fov=45, near_clip=0.01, far_clip=50.0)

    def scene_of(body, integrator=None):
        mi = mitsuba()
        return mi.load_dict(scene_dict(body, camera=cam, resolution=RES, spp=1, lights=[dict(SUN), dict(SKY)],
                                       integrator=integrator))

    body = _body()
    view = EditView(scene_of(body))
    _, seen = _kernel_hashes(lambda: np.array(view.render()))
    body.set_params({"ball.center": [0.1, 0.3, 0.9]})
    _, more = _kernel_hashes(lambda: np.array(view.render()))  # (the incremental frame's kernels)
    seen |= more
    edited = body | sc.sphere(0.2, center=(-0.4, -0.3, -0.3), name="bead")  # inside the bounds
    scene = scene_of(edited)
    got, new = _kernel_hashes(lambda: np.array(EditView(scene).render()))
    assert new and new <= seen, f"{len(new - seen)} new kernels"
    tape = {"evaluator": "tape"}
    want = np.array(render_frame(scene_of(edited, tape), spp=1, seed=0))
    np.testing.assert_allclose(got, want, rtol=1e-3, atol=1e-3)
    assert np.abs(got - np.array(render_frame(scene_of(body, tape), spp=1, seed=0))).max() > 0.05  # the bead shows
