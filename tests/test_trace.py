"""Pure Dr.Jit tracing functions of sdfcsg.trace, checked against closed-form answers."""

import drjit as dr
import numpy as np
import pytest
from drjit.llvm.ad import Array3f, Bool, Float

import sdfcsg as sc
from sdfcsg import trace


def _rays(o, d):
    o = np.asarray(o, dtype=np.float32)
    d = np.asarray(d, dtype=np.float32)
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    return Array3f(o.T.copy()), Array3f(d.T.copy()), d


def test_ray_box_matches_slab_formula(rng):
    o = rng.uniform(-3, 3, size=(200, 3))
    d = rng.normal(size=(200, 3))
    lo, hi = np.array([-1.0, -0.5, -0.2]), np.array([0.7, 1.2, 0.4])
    O, D, dn = _rays(o, d)
    tn, tf = trace.ray_box(O, D, *trace.box_param(lo, hi))
    tn, tf = np.array(tn), np.array(tf)
    t0, t1 = (lo - o) / dn, (hi - o) / dn
    want_n = np.minimum(t0, t1).max(axis=1)
    want_f = np.maximum(t0, t1).min(axis=1)
    np.testing.assert_allclose(tn, want_n, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(tf, want_f, rtol=1e-4, atol=1e-4)


def test_ray_box_axis_parallel_rays():
    O, D, _ = _rays([[0.2, 0.0, -5.0], [3.0, 0.0, -5.0], [1.0, 0.0, -5.0]], [[0, 0, 1]] * 3)
    tn, tf = trace.ray_box(O, D, *trace.box_param([-1, -1, -1], [1, 1, 1]))
    tn, tf = np.array(tn), np.array(tf)
    assert tn[0] == pytest.approx(4.0) and tf[0] == pytest.approx(6.0)
    assert tn[1] > tf[1]  # passes beside the box
    assert tn[2] <= tf[2]  # grazes the face x = 1 (origin on the slab plane): not NaN
    assert np.all(np.isfinite(tn))


def test_sphere_trace_hits_sphere_at_analytic_distance(rng):
    ball = sc.sphere(0.8, center=(0.1, -0.2, 0.3))
    c = np.array([0.1, -0.2, 0.3])
    o = c + rng.normal(size=(300, 3)) * 0.1 + np.array([0, -4.0, 0])
    aim = c + rng.uniform(-1.2, 1.2, size=(300, 3)) * np.array([1, 0, 1])
    O, D, dn = _rays(o, aim - o)
    t, hit = trace.sphere_trace(ball._eval, O, D, Float(0.0), Float(20.0), max_steps=256, eps=1e-5)
    t, hit = np.array(t), np.array(hit)
    # Ray/sphere quadratic.
    oc = o - c
    b = np.sum(oc * dn, axis=1)
    disc = b * b - (np.sum(oc * oc, axis=1) - 0.8 ** 2)
    want_hit = disc > 0
    sure = np.abs(disc) > 1e-2  # leave out grazing rays
    assert np.array_equal(hit[sure], want_hit[sure])
    t_true = -b - np.sqrt(np.maximum(disc, 0))
    m = want_hit & sure
    # Stopping at f < eps t leaves a position error up to (eps t + float noise) / cos(incidence).
    cos = np.sqrt(np.maximum(disc, 0)) / 0.8
    bound = 2.0 * (1e-5 * t_true + 2e-5) / np.maximum(cos, 1e-3)  # 2x: the sphere curves away
    err = np.abs(t[m] - t_true[m])
    assert np.all(err <= bound[m]), (err / bound[m]).max()


def test_sphere_trace_respects_t_max_and_max_steps():
    ball = sc.sphere(1.0)
    O, D, _ = _rays([[0, -5, 0]] * 2, [[0, 1, 0]] * 2)
    t, hit = trace.sphere_trace(ball._eval, O, D, Float(0.0), Float([3.0, 10.0]))
    assert np.array(hit).tolist() == [False, True]
    # One step from t=0 lands exactly on the surface only after the hit test of step 2.
    _, hit = trace.sphere_trace(ball._eval, O, D, Float(0.0), Float(10.0), max_steps=1)
    assert not np.array(hit).any()


def test_normal_and_gradient_of_sphere(rng):
    ball = sc.sphere(1.0)
    p = rng.normal(size=(100, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    P = Array3f(p.T.astype(np.float32).copy())
    n = np.array(trace.normal(ball._eval, P)).T
    np.testing.assert_allclose(n, p, atol=1e-3)
    g = np.array(trace.gradient(ball._eval, P * 2.0)).T
    np.testing.assert_allclose(np.linalg.norm(g, axis=1), 1.0, atol=1e-3)


def test_reattach_gives_implicit_derivative():
    # Ray at angle: t(r) on a sphere of radius r; dt/dr = -1/cos(theta), theta = incidence angle.
    ball = sc.sphere(1.0, name="ball")
    r = ball.params()["ball.radius"]
    dr.enable_grad(r)
    O, D, dn = _rays([[0.5, -4.0, 0.0]], [[0, 1, 0]])
    t, hit = trace.sphere_trace(ball._eval, O, D, Float(0.0), Float(10.0), eps=1e-6)
    assert np.array(hit)[0]
    t_att = trace.reattach(ball._eval, O, D, t)
    assert float(np.array(t_att)[0]) == pytest.approx(float(np.array(t)[0]))
    dr.backward(t_att)
    cos = np.sqrt(1 - 0.5 ** 2)
    assert float(np.array(dr.grad(r))[0]) == pytest.approx(-1.0 / cos, rel=2e-2)


def test_ambient_occlusion_convex_is_one_and_crease_is_dark():
    ball = sc.sphere(1.0)
    P = Array3f(0.0, 0.0, 1.0)
    N = Array3f(0.0, 0.0, 1.0)
    assert float(np.array(trace.ambient_occlusion(ball._eval, P, N))[0]) == pytest.approx(1.0, abs=1e-3)
    # Floor slab and a wall: the point in the crease sees the wall along its normal taps.
    floor = sc.box((4, 4, 1), center=(0, 0, -0.5))
    wall = sc.box((1, 4, 4), center=(-0.5 - 0.02, 0, 0))
    ell = floor | wall
    crease = float(np.array(trace.ambient_occlusion(ell._eval, Array3f(0.03, 0.0, 0.0), N, step=0.1))[0])
    open_floor = float(np.array(trace.ambient_occlusion(ell._eval, Array3f(1.5, 0.0, 0.0), N, step=0.1))[0])
    assert open_floor == pytest.approx(1.0, abs=1e-3)
    assert crease < 0.7 * open_floor


def test_soft_shadow_occluded_lit_and_penumbra():
    blocker = sc.sphere(0.5, center=(0, 0, 2))
    up = Array3f(0.0, 0.0, 1.0)
    O = Array3f([0.0, 3.0, 0.55], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0])
    s = np.array(trace.soft_shadow(blocker._eval, O, up, Float(1e-2), Float(10.0), k=16.0, max_steps=128))
    assert s[0] == pytest.approx(0.0, abs=1e-3)   # straight under the blocker
    assert s[1] == pytest.approx(1.0, abs=1e-3)   # far away
    assert 0.02 < s[2] < 0.98                     # grazing the blocker's edge: penumbra
    s_off = np.array(trace.soft_shadow(blocker._eval, O, up, Float(1e-2), Float(10.0), active=Bool(False)))
    assert np.all(s_off == 1.0)


def test_is_surface_rejects_zero_set_without_interior():
    a = sc.sphere(1.0)
    O, D, _ = _rays([[0, -5, 0]], [[0, 1, 0]])
    for body, want in ((a, True), (a - a, False)):
        t, hit = trace.sphere_trace(body._eval, O, D, Float(0.0), Float(10.0))
        assert np.array(hit)[0]  # both stop at |f| ~ 0 ...
        assert np.array(trace.is_surface(body._eval, O, D, t, hit))[0] == want  # ... only one is a solid
