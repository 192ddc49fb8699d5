"""Frozen frames and differentiable steps (sdfcsg.frozen) against the plain Mitsuba calls."""

import drjit as dr
import numpy as np
import pytest

import sdfcsg as sc
from sdfcsg import frozen
from sdfcsg.render import mitsuba, param_key, scene_dict

CAM = sc.Camera(origin=(3.0, -2.4, 2.0), fov=40)
RES = (48, 40)


def _body():
    return (sc.box(1.2, name="cube") - sc.cylinder(0.35, 3.0, center=(0.1, 0.0, 0.0), name="hole")) | sc.sphere(
        0.4, center=(0.0, 0.0, 0.9), name="ball")


def _scene(body, **integrator):
    mi = mitsuba()
    return mi.load_dict(scene_dict(body, camera=CAM, resolution=RES, spp=1, integrator=integrator or None))


def l2(img, target):
    return dr.mean(dr.square(img - target), axis=None)


def _step(scene, sp, key, value, target, seed, plain=False, decorrelate=True):
    """(loss, gradient) of one step at ``value``: backward_frame, or the plain calls."""
    mi = mitsuba()
    sp[key] = mi.Vector3f(*value)
    dr.enable_grad(sp[key])
    sp.update()
    if plain:
        if decorrelate:
            img = mi.render(scene, params=sp, spp=1, seed=seed)
        else:
            img = scene.integrator().render_attached(scene, seed=seed, spp=1)
        loss = l2(img, target)
        dr.backward(loss)
    else:
        loss = frozen.backward_frame(scene, sp, l2, (target,), spp=1, seed=seed, decorrelate=decorrelate)
    return float(loss.array[0]), np.array(dr.grad(sp[key])).ravel()


def _with_grad(key):
    """A scene of ``_body()``, its parameters, and gradients enabled on ``key``."""
    mi = mitsuba()
    scene = _scene(_body())
    sp = mi.traverse(scene)
    dr.enable_grad(sp[param_key(key)])
    sp.update()
    return scene, sp


def _recordings(scene):
    return frozen.recordings(scene, "backward")


def test_backward_frame_equals_the_plain_step_as_values_change(variant):
    mi = mitsuba()
    target = mi.render(_scene(_body()), spp=1, seed=0)
    a, b = _scene(_body()), _scene(_body())
    sa, sb = mi.traverse(a), mi.traverse(b)
    key = param_key("hole.center")
    rng = np.random.default_rng(3)
    counts = []
    for i in range(7):
        value = [float(x) for x in (0.1, 0.0, 0.0) + rng.normal(0.0, 0.05, 3)]
        seed = 1 + i % 2
        want = _step(a, sa, key, value, target, seed, plain=True)
        got = _step(b, sb, key, value, target, seed)
        assert got[0] == pytest.approx(want[0], rel=1e-5)
        np.testing.assert_allclose(got[1], want[1], rtol=1e-4, atol=1e-7)
        assert np.any(got[1] != 0)
        counts.append(_recordings(b))
    # Replayed: the first calls may record again (Mitsuba objects settle after a first render),
    # later ones with new values and seeds do not.
    assert counts[-1] == counts[-3] and counts[-1] <= 3


@pytest.mark.parametrize("decorrelate, unroll_atoms", [(True, 64), (False, 64), (False, 0)])
def test_replays_equal_the_plain_step_between_detached_frames(variant, monkeypatch, decorrelate,
                                                              unroll_atoms):
    # unroll_atoms 0: the recording batches the attached taps too, as for bodies of many atoms.
    from sdfcsg.integrators import surface

    monkeypatch.setattr(surface, "UNROLL_ATOMS", unroll_atoms)
    # Recordings hold the atom dispatch of sdfcsg.program.atoms; a first version built on dr.switch
    # replayed varying gradients, interleaved with detached frames as here.
    mi = mitsuba()

    def body():  # eight atoms (the drift needed a few)
        parts = [sc.sphere(0.3, center=(x, y, 0.3 * x)) for x in (-0.6, 0.6) for y in (-0.6, 0.6)]
        parts += [sc.cylinder(0.2, 0.8, center=(0.0, 0.7, 0.0)), sc.box(0.5, center=(0.0, -0.7, 0.2))]
        return sc.union(*parts) | (sc.box(0.9, name="cube") - sc.sphere(0.35, center=(0.1, 0.0, 0.45), name="hole"))

    target = mi.render(_scene(body()), spp=1, seed=0)
    a, b = _scene(body()), _scene(body())
    sa, sb = mi.traverse(a), mi.traverse(b)
    key = param_key("hole.center")
    for i in range(6):
        value = (0.1, 0.02 * (i % 2), 0.45)
        want = _step(a, sa, key, value, target, 1, plain=True, decorrelate=decorrelate)
        got = _step(b, sb, key, value, target, 1, decorrelate=decorrelate)
        assert got[0] == pytest.approx(want[0], rel=1e-5)
        np.testing.assert_allclose(got[1], want[1], rtol=1e-4, atol=1e-7)
        assert np.any(got[1] != 0)
        dr.disable_grad(sb[key])
        sb.update()
        frozen.render_frame(b, spp=1, seed=i)


def _kernels_of_last_step(scene, sp, key, value, target, steps=3):
    """JIT kernels launched by the last of ``steps`` frozen one-pass steps, and its gradient."""
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        for _ in range(steps):
            dr.kernel_history()
            got = _step(scene, sp, key, value, target, 1, decorrelate=False)
        kernels = sum(1 for k in dr.kernel_history() if k["type"] == dr.KernelType.JIT)
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, False)
    return kernels, got


def test_many_atoms_with_gradients_batch_the_attached_taps(variant, monkeypatch):
    # Above UNROLL_GRAD_ATOMS atoms with gradients the recording batches the pixel-normal and AO
    # taps (kernels of their own, 8 lanes per point) instead of unrolling them: same gradients.
    from sdfcsg.integrators import surface

    mi = mitsuba()
    target = mi.render(_scene(_body()), spp=1, seed=0)
    key = param_key("hole.center")
    value = (0.12, 0.02, 0.0)
    out = {}
    for limit in (1, 0):  # one atom (the hole) carries gradients
        monkeypatch.setattr(surface, "UNROLL_GRAD_ATOMS", limit)
        scene = _scene(_body())
        out[limit] = _kernels_of_last_step(scene, mi.traverse(scene), key, value, target)
    plain_scene = _scene(_body())
    want = _step(plain_scene, mi.traverse(plain_scene), key, value, target, 1, plain=True, decorrelate=False)
    (unrolled, got_u), (batched, got_b) = out[1], out[0]
    assert batched > unrolled
    for got in (got_u, got_b):
        assert got[0] == pytest.approx(want[0], rel=1e-5)
        np.testing.assert_allclose(got[1], want[1], rtol=1e-4, atol=1e-7)
    assert np.any(got_b[1] != 0)


def test_one_pass_image_is_the_rendered_image(variant):
    mi = mitsuba()
    scene = _scene(_body())
    sp = mi.traverse(scene)
    want = np.array(mi.render(scene, spp=1, seed=3))
    dr.enable_grad(sp[param_key("ball.radius")])
    sp.update()
    img = scene.integrator().render_attached(scene, seed=3, spp=1)
    assert dr.grad_enabled(img)
    np.testing.assert_allclose(np.array(dr.detach(img)), want, rtol=0, atol=1e-6)


def test_decorrelate_is_checked(variant):
    mi = mitsuba()
    scene, sp = _with_grad("hole.radius")
    target = mi.render(scene, spp=1, seed=0)
    with pytest.raises(TypeError, match="decorrelate"):
        frozen.backward_frame(scene, sp, l2, (target,), decorrelate=1)
    native = mi.load_dict({"type": "scene", "integrator": {"type": "direct"},
                           "sensor": {"type": "perspective", "film": {"type": "hdrfilm", "width": 8, "height": 8}},
                           "ball": {"type": "sphere", "bsdf": {"type": "diffuse"}}, "light": {"type": "constant"}})
    with pytest.raises(ValueError, match="decorrelate: False needs the sdfcsg integrator"):
        frozen.backward_frame(native, mi.traverse(native), l2, (target,), decorrelate=False)


def test_backward_frame_re_records_on_structure_change(variant):
    mi = mitsuba()
    body = _body()
    scene = _scene(body)
    sp = mi.traverse(scene)
    target = mi.render(scene, spp=1, seed=0)
    key = param_key("ball.center")
    for _ in range(3):
        _step(scene, sp, key, (0.0, 0.1, 0.9), target, 1)
    before = _recordings(scene)
    # Gradients on a second parameter: another recording, still the plain step's values.
    radius = param_key("hole.radius")
    dr.enable_grad(sp[radius])
    sp.update()
    loss = frozen.backward_frame(scene, sp, l2, (target,), spp=1, seed=1)
    assert _recordings(scene) == before + 1
    assert np.isfinite(float(loss.array[0])) and float(dr.grad(sp[radius])[0]) != 0.0


def test_backward_frame_without_freezing_matches(variant, monkeypatch):
    mi = mitsuba()
    scene = _scene(_body())
    sp = mi.traverse(scene)
    target = mi.render(scene, spp=1, seed=0)
    key = param_key("hole.center")
    got = _step(scene, sp, key, (0.12, 0.0, 0.0), target, 1)
    monkeypatch.setattr(frozen, "FREEZE", False)
    plain = _step(scene, sp, key, (0.12, 0.0, 0.0), target, 1)
    assert got[0] == pytest.approx(plain[0], rel=1e-5)
    np.testing.assert_allclose(got[1], plain[1], rtol=1e-4, atol=1e-7)


def test_backward_frame_bad_loss(variant):
    scene, sp = _with_grad("hole.radius")
    with pytest.raises(TypeError, match="loss"):
        frozen.backward_frame(scene, sp, "l2")
    with pytest.raises(Exception, match="loss: must return one Dr.Jit float"):
        frozen.backward_frame(scene, sp, lambda img: img)


def test_frames_leave_no_state_on_the_integrator(variant):
    # dr.freeze compares the integrator's attributes between calls: values left over from a frame
    # would make every second frame record again.
    mi = mitsuba()
    scene = _scene(_body())
    integ = scene.integrator()
    before = {k: v for k, v in vars(integ).items() if k != "_reach"}
    mi.render(scene, spp=1, seed=0)
    sp = mi.traverse(scene)
    dr.enable_grad(sp[param_key("hole.radius")])
    sp.update()
    dr.backward(dr.mean(mi.render(scene, params=sp, spp=1, seed=0), axis=None))
    after = {k: v for k, v in vars(integ).items() if k != "_reach"}
    assert after.keys() == before.keys()
    assert [k for k in before if after[k] is not before[k]] == []  # every attribute as it was
    assert not any(dr.is_array_v(v) for v in after.values())


def test_primal_pass_of_an_attached_frame_is_the_detached_image(variant):
    # A frame prepared outside mi.render with gradients enabled (as backward_frame does) renders
    # its primal image through the detached path: same pixels as without gradients.
    mi = mitsuba()
    scene = _scene(_body())
    want = np.array(mi.render(scene, spp=1, seed=3))
    sp = mi.traverse(scene)
    dr.enable_grad(sp[param_key("ball.radius")])
    sp.update()
    integ = scene.integrator()
    frame = integ.prepare_frame(scene)
    try:
        assert frame.bodies[0].grad
        got = np.array(mi.render(scene, spp=1, seed=3))
    finally:
        integ.end_frame()
    np.testing.assert_array_equal(got, want)


def test_frame_keys_stand_for_their_structure_and_are_never_reused():
    integ = _scene(_body()).integrator()

    def key(k):
        return frozen.frame_int(integ, k)
    a, b = key(("scene", 1, ("union", 2))), key(("scene", 2))
    assert a != b and key(("scene", 1, ("union", 2))) == a
    for i in range(frozen.KEY_TABLE_SIZE + 4):  # the table is cleared when full: later keys still get new ints
        key(("filler", i))
    c = key(("scene", 1, ("union", 2)))
    assert c not in (a, b) and key(("scene", 1, ("union", 2))) == c


def test_readme_loop_with_a_mitsuba_optimizer(variant):
    # The own-loop example of docs/fitting.md: mi.ad.Adam over mi.traverse parameters, frozen steps.
    mi = mitsuba()
    target = mi.render(_scene(_body()), spp=1, seed=0)
    body = _body()
    body.set_params({"hole.radius": 0.25})
    scene = _scene(body)
    params = mi.traverse(scene)
    key = param_key("hole.radius")
    opt = mi.ad.Adam(lr=0.01)
    opt[key] = params[key]
    params.update(opt)
    history = []
    for _ in range(40):
        params.update(opt)
        value = frozen.backward_frame(scene, params, l2, (target,), spp=1)
        opt.step()
        history.append(float(value.array[0]))
    assert min(history) < 0.3 * history[0]
    assert abs(float(opt[key][0]) - 0.35) < 0.03  # from 0.25 (Adam overshoots, then comes back)


def test_backward_frame_without_gradients_says_so(variant):
    mi = mitsuba()
    scene = _scene(_body())
    sp = mi.traverse(scene)
    target = mi.render(scene, spp=1, seed=0)
    with pytest.raises(ValueError, match="params: no body parameter has gradients enabled"):
        frozen.backward_frame(scene, sp, l2, (target,))


def test_backward_frame_with_a_native_integrator_is_the_plain_step(variant):
    mi = mitsuba()
    scene = mi.load_dict({"type": "scene", "integrator": {"type": "direct"},
                          "sensor": {"type": "perspective", "film": {"type": "hdrfilm", "width": 16, "height": 16}},
                          "ball": {"type": "sphere", "bsdf": {"type": "diffuse"}},
                          "light": {"type": "constant"}})
    sp = mi.traverse(scene)
    key = "ball.bsdf.reflectance.value"
    target = mi.render(scene, spp=2, seed=0) * 0.5
    dr.enable_grad(sp[key])
    sp.update()
    value = frozen.backward_frame(scene, sp, l2, (target,), spp=2, seed=1)
    got = np.array(dr.grad(sp[key])).ravel()
    dr.set_grad(sp[key], 0.0)
    want_loss = l2(mi.render(scene, params=sp, spp=2, seed=1), target)
    dr.backward(want_loss)
    np.testing.assert_allclose(got, np.array(dr.grad(sp[key])).ravel(), rtol=1e-5)
    assert float(value.array[0]) == pytest.approx(float(want_loss.array[0]), rel=1e-6)


def test_frozen_frames_of_two_scenes_sharing_a_body(variant):
    # Two integrators trace one body (its pruning boxes are shared): frames alternate between them
    # and follow edits, each equal to a plain render (a regression: stale box variables once made
    # a recording read a variable that was not among its inputs).
    mi = mitsuba()
    body = _body()
    scenes = [_scene(body), _scene(body, cast=False)]
    for i in range(6):
        if i % 3 == 2:
            body.set_params({"ball.center": (0.0, 0.05 * i, 0.9)})
        for s in scenes:
            got = np.array(frozen.render_frame(s, spp=1, seed=i))
            np.testing.assert_array_equal(got, np.array(mi.render(s, spp=1, seed=i)))


def test_frozen_frames_replay_over_new_seeds_and_edits(variant):
    body = _body()
    scene = _scene(body)
    counts = []
    for i in range(7):
        body.set_params({"ball.radius": 0.4 + 0.01 * i})
        frozen.render_frame(scene, spp=1, seed=i)
        counts.append(frozen.recordings(scene, "frame"))
    # Seeds and parameter values are opaque inputs from the first call: no recording for them.
    assert counts[-1] == counts[-3] and counts[-1] <= 2


def test_a_step_after_a_failed_step_works(variant):
    # A loss that fails inside the recording left the scene's film holding a variable of it, and
    # every later step on the scene failed ("backward_frame(): None"): nothing may be left broken.
    mi = mitsuba()
    scene, sp = _with_grad("hole.radius")
    target = mi.render(scene, spp=1, seed=0) * 0.9
    with pytest.raises(ValueError, match="loss: must return one Dr.Jit float"):
        frozen.backward_frame(scene, sp, lambda img: img)
    value = frozen.backward_frame(scene, sp, l2, (target,), spp=1, seed=0)
    g = np.array(dr.grad(sp[param_key("hole.radius")])).ravel()
    dr.set_grad(sp[param_key("hole.radius")], 0.0)
    plain = l2(mi.render(scene, params=sp, spp=1, seed=0), target)
    dr.backward(plain)
    np.testing.assert_allclose(np.array(value), np.array(dr.detach(plain)), rtol=1e-6)
    np.testing.assert_allclose(g, np.array(dr.grad(sp[param_key("hole.radius")])).ravel(), rtol=1e-4)


def test_render_frame_of_a_deep_tree():
    # 1,000 levels: the integrator's own walks (pruning plans, bounds) recurse past Python's
    # default limit; render_frame runs them under sdfcsg.program.nodes.deep_tree.
    chain = sc.sphere(0.5)
    for _ in range(999):
        chain = chain.translate((1e-4, 0, 0))
    assert chain.depth() == 1000
    img = sc.render(chain, resolution=(8, 8), spp=1)
    ref = sc.render(sc.sphere(0.5, center=(0.0999, 0, 0)), resolution=(8, 8), spp=1)
    np.testing.assert_allclose(img, ref, atol=2e-3)


def _threads(*targets):
    import threading

    errors = []

    def run(f):
        try:
            f()
        except Exception as e:  # noqa: BLE001  (reported below)
            errors.append(e)

    ts = [threading.Thread(target=run, args=(f,)) for f in targets]
    for t in ts:
        t.start()
    for t in ts:
        t.join(timeout=300)
    return errors


def test_one_body_rendered_from_three_threads_and_edited_from_a_fourth():
    # Before: "record(): ... registry entries mismatch" / "variable ... created before recording".
    body = _body()
    done = []

    def renders():
        for i in range(3):
            sc.render(body, camera=CAM, resolution=(16, 16), spp=1, seed=i)
        done.append(1)

    def edits():
        for i in range(20):
            body.set_params({"ball.radius": 0.35 + 0.01 * (i % 5)})

    assert _threads(renders, renders, renders, edits) == []
    assert len(done) == 3
    fresh = _body()
    fresh.set_params({"ball.radius": 0.39})  # the last edit
    assert np.array_equal(sc.render(body, camera=CAM, resolution=(16, 16), spp=1),
                          sc.render(fresh, camera=CAM, resolution=(16, 16), spp=1))


def _repeated_frames(scene, n, seed):
    """(the scene's frame, a thread function rendering it ``n`` more times, the list it fills)."""
    ref = np.array(frozen.render_frame(scene, spp=1, seed=seed))
    out = []

    def frames():
        for _ in range(n):
            out.append(np.array(frozen.render_frame(scene, spp=1, seed=seed)))

    return ref, frames, out


def test_frames_of_a_loaded_scene_and_steps_from_threads(variant):
    mi = mitsuba()
    scene = _scene(_body())
    ref, frames, out = _repeated_frames(scene, 4, seed=3)

    def steps():
        with sc.program.nodes.PARAMS_LOCK:  # (a scene loaded with mi.load_dict in a thread: see render_frame)
            s2 = _scene(_body())
        sp = mi.traverse(s2)
        target = mi.TensorXf(ref)
        for i in range(3):
            _step(s2, sp, param_key("ball.center"), (0.0, 0.05 * i, 0.9), target, seed=i)

    def view():
        v = sc.EditView(scene)  # (frames of the same scene, from another thread)
        for _ in range(3):
            v.render()

    assert _threads(frames, frames, steps, view) == []
    for img in out:
        np.testing.assert_array_equal(img, ref)


def _racing(monkeypatch, before_raising=None):
    """Frozen calls that fail as Dr.Jit's do when another thread changes the Mitsuba registry
    meanwhile, after running ``before_raising(*args)`` (what a recording did before it failed)."""
    def call(f, *args):
        if before_raising is not None:
            before_raising(*args)
        raise RuntimeError("record(): error (see above)") from RuntimeError(
            "replay(): the registry entries of the domain differ from the recording's")
    monkeypatch.setattr(frozen, "call_frozen", call)


def test_a_step_refused_for_a_registry_change_is_taken_once_by_the_plain_calls(variant, monkeypatch):
    mi = mitsuba()
    target = mi.TensorXf(np.array(frozen.render_frame(_scene(_body()), spp=1, seed=3)))
    key, value = param_key("ball.center"), (0.0, 0.1, 0.9)
    scene, sp = _with_grad("ball.center")
    want = _step(scene, sp, key, value, target, seed=2, plain=True)
    scene, sp = _with_grad("ball.center")
    # The refused recording had accumulated a gradient already: it must not count.
    _racing(monkeypatch, lambda k, s, params, st, seed, spp, loss, args, dec: frozen._backward_frozen(
        k, s, params, st, seed, spp, loss, args, dec))
    got = _step(scene, sp, key, value, target, seed=2)
    assert got[0] == pytest.approx(want[0], rel=1e-5)
    np.testing.assert_allclose(got[1], want[1], rtol=1e-4, atol=1e-7)


def test_a_frame_refused_for_a_registry_change_renders_or_names_its_error(variant, monkeypatch):
    from sdfcsg import limits

    scene = _scene(_body())
    ref = np.array(frozen.render_frame(scene, spp=1, seed=4))
    _racing(monkeypatch)
    np.testing.assert_array_equal(np.array(frozen.render_frame(scene, spp=1, seed=4)), ref)
    monkeypatch.setattr(limits, "MAX_SPP", 2**24)
    monkeypatch.setattr(limits, "MAX_FRAME_SAMPLES", 2**40)
    with pytest.raises(RuntimeError, match=r"render_frame\(\): .*exceeds 2.32"):
        frozen.render_frame(scene, spp=2**22)


def test_a_frozen_call_waits_for_a_collection_another_thread_has_under_way():
    # gc.disable() does not stop a collection already running; its finalizers (freeing Mitsuba
    # objects of dead scenes) would change the registry in the middle of the frozen call.
    import gc
    import threading
    import time

    events, started = [], threading.Event()

    class Slow:
        def __del__(self):
            events.append("finalizer")
            started.set()
            time.sleep(0.3)
            events.append("finalized")

    def collect():
        a = Slow()
        a.cycle = a
        del a
        gc.collect()

    t = threading.Thread(target=collect)
    t.start()
    assert started.wait(10)
    frozen.call_frozen(lambda: events.append("call"))
    t.join()
    assert events == ["finalizer", "finalized", "call"]


def test_compiling_a_large_structure_says_so_once(monkeypatch, capsys):
    monkeypatch.setattr(frozen, "COMPILE_NOTICE_PRIMITIVES", 3)
    big = _body() | sc.torus(0.5, 0.1, center=(0.0, 0.0, -1.2))  # a structure no other test renders
    scene = _scene(big)
    frozen.render_frame(scene, spp=1)
    err = capsys.readouterr().err
    assert err.count("compiling") == 1 and "4 primitives" in err
    frozen.render_frame(scene, spp=1, seed=1)
    frozen.render_frame(_scene(_body() | sc.torus(0.5, 0.1, center=(0.0, 0.0, -1.2))), spp=1)  # the same structure
    assert "compiling" not in capsys.readouterr().err


def test_small_bodies_compile_silently(capsys):
    frozen.render_frame(_scene(_body() | sc.capsule((0, 0, -1.5), (0, 0.3, -1.5), 0.1)), spp=1)
    assert "compiling" not in capsys.readouterr().err


def test_frames_while_another_thread_loads_scenes(variant):
    # Loading makes Mitsuba objects, which a frozen frame replaying meanwhile sees as a registry
    # mismatch: a thread that loads scenes with mi.load_dict holds PARAMS_LOCK, as render_frame's
    # docstring says. (Without it, frames retry in Python on the mismatches Dr.Jit reports, but a
    # run here also hung once: not supported.)
    mi = mitsuba()
    scene = _scene(_body())
    ref, frames, out = _repeated_frames(scene, 20, seed=1)

    def loads():
        for _ in range(10):
            with sc.program.nodes.PARAMS_LOCK:
                mi.load_dict({"type": "scene", "s": {"type": "sphere"}, "e": {"type": "constant"}})

    assert _threads(frames, loads) == []
    for img in out:
        np.testing.assert_array_equal(img, ref)
