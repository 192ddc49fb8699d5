"""sdfcsg.fit: argument errors, NaN detection, constraints, report, CLI and parameter recovery."""

import importlib
import json
import os
import sys

import drjit as dr
import numpy as np
import pytest

import sdfcsg as sc
from sdfcsg.backend import Array3f, Float
from sdfcsg.fit import FitError, FitResult, clamp_params, fit

fitmod = importlib.import_module("sdfcsg.fit")  # ``sdfcsg.fit`` itself is the function

RES = (64, 64)
CAM = sc.Camera(origin=(3.5, -3.0, 2.0), fov=40)
CAM2 = sc.Camera(origin=(-3.0, -3.5, -1.5), fov=40)


def _target(body, cam=CAM, res=RES, **kw):
    return sc.render(body, camera=cam, resolution=res, spp=4, seed=0, **kw)


@pytest.fixture(scope="module")
def sphere_target():
    return _target(sc.sphere(1.0, name="ball"))


def test_exports():
    assert sc.fit is fit and sc.FitResult is FitResult and sc.FitError is FitError
    assert issubclass(FitError, RuntimeError)


def test_unknown_param_key_names_it(sphere_target):
    with pytest.raises(KeyError, match="ball.radiu"):
        fit(sc.sphere(0.8, name="ball"), [(CAM, sphere_target)], ["ball.radiu"], iterations=2)


@pytest.mark.parametrize("kw, word", [({"lr": 0.0}, "lr"), ({"lr": float("nan")}, "lr"),
                                      ({"iterations": 0}, "iterations"), ({"iterations": 2.5}, "iterations"),
                                      ({"loss": "l3"}, "loss"), ({"patience": 0}, "patience"),
                                      ({"lr_final": -1.0}, "lr_final"), ({"decorrelate": "yes"}, "decorrelate")])
def test_bad_arguments_name_the_argument(sphere_target, kw, word):
    args = {"iterations": 2, **kw}
    with pytest.raises(ValueError, match=word):
        fit(sc.sphere(0.8, name="ball"), [(CAM, sphere_target)], ["ball.radius"], **args)


def test_settings_come_from_a_config_with_keyword_overrides(sphere_target):
    assert sc.FitConfig is fitmod.FitConfig
    body = sc.sphere(0.8, name="ball")
    cfg = sc.FitConfig(iterations=2, lr=0.05, progress=False)
    r = fit(body, [(CAM, sphere_target)], ["ball.radius"], config=cfg)
    assert r.iterations == 2 and r.spp == cfg.spp == 4
    r2 = fit(body, [(CAM, sphere_target)], ["ball.radius"], config=cfg, iterations=1)
    assert r2.iterations == 1 and cfg.iterations == 2  # an override leaves the config as it was
    assert r2.params == pytest.approx(fit(body, [(CAM, sphere_target)], ["ball.radius"], iterations=1, lr=0.05,
                                          progress=False).params)


def test_unknown_settings_and_bad_configs_are_named(sphere_target):
    body = sc.sphere(0.8, name="ball")
    with pytest.raises(TypeError, match="'iteration'.*'learning_rate'"):
        fit(body, [(CAM, sphere_target)], ["ball.radius"], iteration=2, learning_rate=0.1)
    with pytest.raises(TypeError, match="config"):
        fit(body, [(CAM, sphere_target)], ["ball.radius"], config={"iterations": 2})
    with pytest.raises(ValueError, match="lr"):
        sc.FitConfig(lr=-1.0)
    with pytest.raises(ValueError, match="spp"):
        fit(body, [(CAM, sphere_target)], ["ball.radius"], config=sc.FitConfig(), spp=0)
    with pytest.raises(ValueError, match="callback"):
        sc.FitConfig(callback="print")


def test_bad_targets():
    body = sc.sphere(0.8, name="ball")
    with pytest.raises(ValueError, match="targets"):
        fit(body, [], ["ball.radius"])
    with pytest.raises(ValueError, match="targets\\[0\\]"):
        fit(body, [(CAM, np.zeros((4, 4, 5)))], ["ball.radius"])
    with pytest.raises(ValueError, match="camera"):
        fit(body, [np.zeros((8, 8, 3))], ["ball.radius"])  # a bare image needs the scene's camera
    with pytest.raises(ValueError, match="mask"):
        fit(body, [(CAM, np.zeros((8, 8, 3)), np.ones((4, 4)))], ["ball.radius"])


@pytest.mark.parametrize("value", [np.nan, np.inf])
def test_non_finite_target_names_the_target(sphere_target, value):
    # Before: a FitError at iteration 0 blaming the parameter.
    bad = sphere_target.copy()
    bad[5, 7, 0] = value
    with pytest.raises(ValueError, match=r"targets\[1\]: .*1 pixel.*row 5, column 7"):
        fit(sc.sphere(0.8, name="ball"), [(CAM, sphere_target), (CAM, bad)], ["ball.radius"], iterations=3,
            progress=False)


def test_non_finite_pixels_of_zero_weight_do_not_count(sphere_target):
    bad = sphere_target.copy()
    bad[5, 7] = np.nan
    weight = np.ones(bad.shape[:2], np.float32)
    weight[5, 7] = 0.0
    r = fit(sc.sphere(1.0, name="ball"), [(CAM, bad, weight)], ["ball.radius"], iterations=3, progress=False)
    assert r.history[0] == 0.0  # the truth, exactly matched on every counted pixel


def test_eight_bit_targets_are_decoded_as_srgb(sphere_target):
    from sdfcsg.render import srgb_encode

    # An 8-bit image (0..255, as an image file holds it) of the truth: its loss at the truth is
    # the 8-bit quantization error, not 5e3 as when taken for linear light.
    img8 = np.round(srgb_encode(sphere_target) * 255).astype(np.uint8)
    r = fit(sc.sphere(1.0, name="ball"), [(CAM, img8)], ["ball.radius"], iterations=1, progress=False)
    assert r.history[0] < 1e-4
    with pytest.raises(ValueError, match=r"targets\[0\]: .*int64"):
        fit(sc.sphere(1.0, name="ball"), [(CAM, img8.astype(np.int64))], ["ball.radius"], iterations=1)


@pytest.mark.parametrize("target", [np.full((8, 8, 3), "a"), [["x", "y"]], {"a": 1}])
def test_targets_that_are_not_images(target):
    with pytest.raises(ValueError, match=r"targets\[0\]"):
        fit(sc.sphere(1.0, name="ball"), [(CAM, target)], ["ball.radius"], iterations=1)


@pytest.mark.parametrize("params", [42, [1, 2], None, {"ball.radius": 1}])
def test_bad_params_name_the_argument(sphere_target, params):
    with pytest.raises((TypeError, ValueError), match="params"):
        fit(sc.sphere(1.0, name="ball"), [(CAM, sphere_target)], params, iterations=1)


def test_a_parameter_without_effect_is_a_fit_error(sphere_target):
    # Before: drjit.backward()'s "the argument does not depend on the input variable(s)".
    with pytest.raises(FitError, match="'ball.albedo'"):
        fit(sc.sphere(1.0, name="ball"), [(CAM, sphere_target)], ["ball.albedo"], iterations=2, progress=False,
            integrator={"shading": False})


def test_fit_takes_scenes_with_mitsuba_transforms(sphere_target):
    import mitsuba as mi

    floor = {"type": "rectangle", "to_world": mi.ScalarTransform4f().translate([0, 0, -1.0]).scale(3.0)}
    src = sc.Scene(body=sc.sphere(0.8, name="ball"), extra_shapes={"floor": floor})
    target = sc.render(sc.Scene(body=sc.sphere(1.0), extra_shapes={"floor": floor}), camera=CAM, resolution=RES,
                       spp=4)
    r = fit(src, [(CAM, target)], ["ball.radius"], iterations=3, lr=0.05, progress=False)
    assert r.history[-1] < r.history[0]
    assert src.body.params()["ball.radius"][0] == pytest.approx(0.8)  # the input is untouched
    assert src.extra_shapes == {"floor": floor}


def test_nan_gradient_names_iteration_and_parameter(sphere_target, monkeypatch):
    """A gradient that turns non-finite at iteration 2 (finite loss) stops the fit there."""
    real = dr.grad
    calls = {"n": 0}

    def grad(x):
        g = real(x)
        if sys._getframe(1).f_globals.get("__name__") != "sdfcsg.fit":
            return g  # (other readers: backward_frame keeps the gradients it may restore)
        calls["n"] += 1
        if calls["n"] == 3:  # the fit's third gradient read: iteration 2 (one parameter)
            g = g * float("nan")
        return g

    monkeypatch.setattr(fitmod.dr, "grad", grad)
    with pytest.raises(FitError, match=r"iteration 2: non-finite gradient .*'ball\.center'"):
        fit(sc.sphere(0.8, name="ball"), [(CAM, sphere_target)], ["ball.center"], iterations=5, progress=False)


def test_input_body_is_not_modified_and_result_is_a_copy(sphere_target):
    body = sc.sphere(0.8, name="ball")
    r = fit(body, [(CAM, sphere_target)], ["ball.radius"], iterations=5, lr=0.05, progress=False)
    assert body.params()["ball.radius"][0] == pytest.approx(0.8)
    assert r.body is not body
    assert r.params["ball.radius"] == pytest.approx(float(r.body.params()["ball.radius"][0]))
    assert r.initial == {"ball.radius": pytest.approx(0.8)}
    assert len(r.history) == r.iterations <= 5
    assert not dr.grad_enabled(r.body.params()["ball.radius"])


def test_clamp_params_keeps_constraints():
    t = sc.torus(1.0, 0.3, name="t")
    rb = sc.rounded_box((1.0, 0.8, 0.6), 0.1, name="r")
    body = t | rb
    out = clamp_params(body, {"t.minor_radius": Float(1.5), "r.radius": Float(0.9)})
    assert out["t.minor_radius"][0] < 1.0
    assert out["r.radius"][0] < 0.3
    out = clamp_params(body, {"t.major_radius": Float(0.1), "t.minor_radius": Float(-2.0)})
    assert out["t.minor_radius"][0] == pytest.approx(fitmod.MIN_POSITIVE)
    assert out["t.minor_radius"][0] < out["t.major_radius"][0]
    out = clamp_params(rb, {"r.size": Array3f(-1.0, 2.0, 0.1)})
    size = np.array(out["r.size"]).ravel()
    assert np.all(size > 2 * 0.1) and size[1] == pytest.approx(2.0)
    out = clamp_params(sc.sphere(1.0, albedo=0.5, name="s"), {"s.albedo": Array3f(-0.2, 0.5, 1.7)})
    assert np.allclose(np.array(out["s.albedo"]).ravel(), [0.0, 0.5, 1.0])


def test_constraints_hold_at_every_step():
    """Large steps on a torus: minor < major and both positive after every step."""
    target = _target(sc.torus(1.0, 0.35, name="t"))
    seen = []

    def check(it, loss, values):
        seen.append(values)
        assert 0 < values["t.minor_radius"] < values["t.major_radius"]

    fit(sc.torus(0.6, 0.5, name="t"), [(CAM, target)], ["t.minor_radius", "t.major_radius"], iterations=6,
        lr=0.4, progress=False, callback=check)
    assert len(seen) == 6


def test_report_and_early_stop(tmp_path, sphere_target):
    # The start is the truth: the loss is exactly 0 with the same sample pattern, stop at once.
    r = fit(sc.sphere(1.0, name="ball"), [(CAM, sphere_target)], ["ball.radius"], iterations=50, progress=False)
    assert r.converged and r.iterations == 1 and r.history[0] == 0.0
    paths = r.save_report(tmp_path / "rep")
    names = {os.path.basename(p) for p in paths}
    assert {"loss.png", "view0_before.png", "view0_target.png", "view0_after.png", "report.json"} <= names
    for p in paths:
        assert os.path.getsize(p) > 0
    rep = json.loads((tmp_path / "rep" / "report.json").read_text())
    assert rep["fitted"]["ball.radius"] == pytest.approx(1.0)


def test_targets_from_files_and_masks(tmp_path):
    true = sc.sphere(1.0, name="ball")
    img = _target(true)
    path = tmp_path / "t.png"
    sc.save_image(path, img)
    weight = np.zeros(img.shape[:2], np.float32)
    weight[:, : img.shape[1] // 2] = 1.0  # only the left half counts
    r = fit(sc.sphere(0.8, name="ball"), [(CAM, str(path), weight)], ["ball.radius"], iterations=40, lr=0.03,
            progress=False)
    assert r.history[-1] < 0.3 * r.history[0]
    assert abs(r.params["ball.radius"] - 1.0) < 0.1


def test_l1_loss_fits_a_radius(sphere_target):
    r = fit(sc.sphere(0.8, name="ball"), [(CAM, sphere_target)], ["ball.radius"], iterations=40, lr=0.03, loss="l1",
            progress=False)
    assert r.history[-1] < 0.3 * r.history[0]
    assert abs(r.params["ball.radius"] - 1.0) < 0.05


def test_silhouette_loss_grows_a_sphere():
    true = sc.sphere(1.0, name="ball")
    mask = _target(true, aov="mask")
    r = fit(sc.sphere(0.75, name="ball"), [(CAM, mask)], ["ball.radius"], iterations=40, lr=0.03, loss="silhouette",
            progress=False)
    assert r.history[-1] < 0.2 * r.history[0]
    assert abs(r.params["ball.radius"] - 1.0) < 0.05


def test_cli_fit_writes_scene_and_report(tmp_path):
    from sdfcsg.cli import main

    true = sc.Scene(body=sc.sphere(1.0, name="ball"), camera=CAM)
    target = tmp_path / "target.exr"
    sc.save_image(target, _target(true.body))
    start = tmp_path / "start.json"
    sc.save_scene(sc.Scene(body=sc.sphere(0.8, name="ball"), camera=CAM), start)
    out, rep = tmp_path / "fitted.json", tmp_path / "rep"
    rc = main(["fit", str(start), "--target", str(target), "--param", "ball.radius", "--iterations", "30",
               "--lr", "0.03", "-o", str(out), "--report", str(rep)])
    assert rc == 0
    fitted = sc.load_scene(out)
    assert abs(float(fitted.body.params()["ball.radius"][0]) - 1.0) < 0.1
    assert fitted.camera == CAM
    assert (rep / "loss.png").exists()
    # Two targets need one --camera each; a bad one is named.
    rc = main(["fit", str(start), "--target", str(target), "--target", str(target), "--param", "ball.radius",
               "-o", str(out)])
    assert rc == 2
    rc = main(["fit", str(start), "--target", str(target), "--camera", "{\"origin\": [1, 2]}", "--param",
               "ball.radius", "-o", str(out)])
    assert rc == 2


# ---------------------------------------------------------------------------------------------
# Recovery
# ---------------------------------------------------------------------------------------------

def _recovery_cases():
    """(name, factory(values) -> body, true values, start values, scale per key)."""
    return [
        ("sphere", lambda v: sc.sphere(v["s.radius"], center=v["s.center"], name="s"),
         {"s.radius": 0.9, "s.center": [0.1, -0.1, 0.05]}, {"s.radius": 0.7, "s.center": [-0.15, 0.1, 0.2]}),
        ("box", lambda v: sc.box(v["b.size"], name="b"), {"b.size": [1.4, 1.0, 0.8]}, {"b.size": [1.1, 1.25, 1.0]}),
        ("hole", lambda v: sc.box(1.6) - sc.cylinder(v["h.radius"], 3.0, center=v["h.center"], name="h"),
         {"h.radius": 0.4, "h.center": [0.15, -0.1, 0.0]}, {"h.radius": 0.3, "h.center": [-0.1, 0.1, 0.0]}),
        ("torus", lambda v: sc.torus(v["t.major_radius"], v["t.minor_radius"], name="t"),
         {"t.major_radius": 0.9, "t.minor_radius": 0.3}, {"t.major_radius": 0.7, "t.minor_radius": 0.38}),
        ("cylinder", lambda v: sc.cylinder(v["c.radius"], v["c.height"], name="c"),
         {"c.radius": 0.6, "c.height": 1.4}, {"c.radius": 0.45, "c.height": 1.1}),
        ("capsule", lambda v: sc.capsule((0, 0, -0.5), (0, 0, 0.5), v["c.radius"], name="c"),
         {"c.radius": 0.45}, {"c.radius": 0.33}),
        ("union", lambda v: sc.sphere(0.6) | sc.sphere(0.6, center=v["u.center"], name="u"),
         {"u.center": [0.7, 0.1, 0.2]}, {"u.center": [0.5, -0.1, 0.4]}),
        ("intersection", lambda v: sc.sphere(v["s.radius"], name="s") & sc.box(1.5),
         {"s.radius": 1.0}, {"s.radius": 0.8}),
        ("ellipsoid", lambda v: sc.ellipsoid(v["e.radii"], name="e"),
         {"e.radii": [1.0, 0.7, 0.5]}, {"e.radii": [0.8, 0.85, 0.4]}),
        ("translate", lambda v: sc.box(1.0).translate(v["t.offset"], name="t"),
         {"t.offset": [0.2, 0.0, 0.1]}, {"t.offset": [-0.1, 0.2, -0.15]}),
    ]


def _recover(case, iterations=150):
    name, make, true, start = case
    views = [(c, _target(make(true), c)) for c in (CAM, CAM2)]
    r = fit(make(start), views, list(true), iterations=iterations, lr=0.03, lr_final=0.002, tol=1e-6, patience=15,
            progress=False)
    lo, hi = make(true).bounds()
    scale = 0.5 * float(np.max(np.asarray(hi) - np.asarray(lo)))  # the body's half extent
    err = max(float(np.max(np.abs(np.subtract(r.params[k], true[k])))) for k in true)
    return err / scale, r


#: The scene whose fit is still held back (see the test).
EDGE_CASES = {"translate"}


@pytest.mark.slow
def test_recovery_on_ten_scenes():
    """Each parameter within 1% of the body's scale (half its largest extent), at 64x64.

    The goal is 9 of 10 scenes; measured: 9 (0.002-0.52% with fit's one-pass steps, 0.001-0.12%
    decorrelated; 0.002-0.21% before the atom-wise derivatives). The translated box stalls at 28-35%
    (offset 0.06, 0.14, 0.03 against 0.2, 0, 0.1): the error left is nearly along the first
    view's axis, where that view sees only a slight change of scale, and the second view (from
    below) sees three unlit faces barely darker than the background, whose gradient for that
    direction is a small difference of opposite silhouette edges (each within 5% of finite
    differences, their difference not). At 32x32 the sphere's centre still carried a 1% bias of
    the pixel-wide normal stencil and the box with a hole stalled at 1.4%. The test holds what
    is achieved: the 9 within 1%, and the translated box closer to the truth than its start.
    """
    errors, starts = {}, {}
    for case in _recovery_cases():
        errors[case[0]], r = _recover(case)
        name, make, true, start = case
        lo, hi = make(true).bounds()
        scale = 0.5 * float(np.max(np.asarray(hi) - np.asarray(lo)))
        starts[name] = max(float(np.max(np.abs(np.subtract(start[k], true[k])))) for k in true) / scale
    smooth = {n: e for n, e in errors.items() if n not in EDGE_CASES}
    assert all(e < 0.01 for e in smooth.values()), errors
    assert all(errors[n] < starts[n] for n in EDGE_CASES), (errors, starts)
