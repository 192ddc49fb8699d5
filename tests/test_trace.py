"""Pure Dr.Jit tracing functions of sdfcsg.tracer.trace, checked against closed-form answers."""

import drjit as dr
import numpy as np
import pytest

import sdfcsg as sc
from sdfcsg.backend import Array3f, Bool, Float
from sdfcsg.tracer import trace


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
    t, hit = trace.sphere_trace(ball.sdf, O, D, Float(0.0), Float(20.0), max_steps=256, eps=1e-5)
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
    t, hit = trace.sphere_trace(ball.sdf, O, D, Float(0.0), Float([3.0, 10.0]))
    assert np.array(hit).tolist() == [False, True]
    # One step from t=0 lands exactly on the surface only after the hit test of step 2.
    _, hit = trace.sphere_trace(ball.sdf, O, D, Float(0.0), Float(10.0), max_steps=1)
    assert not np.array(hit).any()


def test_normal_and_gradient_of_sphere(rng):
    ball = sc.sphere(1.0)
    p = rng.normal(size=(100, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    P = Array3f(p.T.astype(np.float32).copy())
    n = np.array(trace.normal(ball.sdf, P)).T
    np.testing.assert_allclose(n, p, atol=1e-3)
    g = np.array(trace.gradient(ball.sdf, P * 2.0)).T
    np.testing.assert_allclose(np.linalg.norm(g, axis=1), 1.0, atol=1e-3)


def test_reattach_gives_implicit_derivative():
    # Ray at angle: t(r) on a sphere of radius r; dt/dr = -1/cos(theta), theta = incidence angle.
    ball = sc.sphere(1.0, name="ball")
    r = ball.params()["ball.radius"]
    dr.enable_grad(r)
    O, D, dn = _rays([[0.5, -4.0, 0.0]], [[0, 1, 0]])
    t, hit = trace.sphere_trace(ball.sdf, O, D, Float(0.0), Float(10.0), eps=1e-6)
    assert np.array(hit)[0]
    t_att = trace.reattach(ball.sdf, O, D, t)
    assert float(np.array(t_att)[0]) == pytest.approx(float(np.array(t)[0]))
    dr.backward(t_att)
    cos = np.sqrt(1 - 0.5 ** 2)
    assert float(np.array(dr.grad(r))[0]) == pytest.approx(-1.0 / cos, rel=2e-2)


def test_ambient_occlusion_convex_is_one_and_crease_is_dark():
    ball = sc.sphere(1.0)
    P = Array3f(0.0, 0.0, 1.0)
    N = Array3f(0.0, 0.0, 1.0)
    assert float(np.array(trace.ambient_occlusion(ball.sdf, P, N))[0]) == pytest.approx(1.0, abs=1e-3)
    # Floor slab and a wall: the point in the crease sees the wall along its normal taps.
    floor = sc.box((4, 4, 1), center=(0, 0, -0.5))
    wall = sc.box((1, 4, 4), center=(-0.5 - 0.02, 0, 0))
    ell = floor | wall
    crease = float(np.array(trace.ambient_occlusion(ell.sdf, Array3f(0.03, 0.0, 0.0), N, step=0.1))[0])
    open_floor = float(np.array(trace.ambient_occlusion(ell.sdf, Array3f(1.5, 0.0, 0.0), N, step=0.1))[0])
    assert open_floor == pytest.approx(1.0, abs=1e-3)
    assert crease < 0.7 * open_floor


def test_soft_shadow_occluded_lit_and_penumbra():
    blocker = sc.sphere(0.5, center=(0, 0, 2))
    up = Array3f(0.0, 0.0, 1.0)
    O = Array3f([0.0, 3.0, 0.55], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0])
    s = np.array(trace.soft_shadow(blocker.sdf, O, up, Float(1e-2), Float(10.0), k=16.0, max_steps=128))
    assert s[0] == pytest.approx(0.0, abs=1e-3)   # straight under the blocker
    assert s[1] == pytest.approx(1.0, abs=1e-3)   # far away
    assert 0.02 < s[2] < 0.98                     # grazing the blocker's edge: penumbra
    s_off = np.array(trace.soft_shadow(blocker.sdf, O, up, Float(1e-2), Float(10.0), active=Bool(False)))
    assert np.all(s_off == 1.0)


def test_is_surface_rejects_zero_set_without_interior():
    a = sc.sphere(1.0)
    O, D, _ = _rays([[0, -5, 0]], [[0, 1, 0]])
    for body, want in ((a, True), (a - a, False)):
        t, hit = trace.sphere_trace(body.sdf, O, D, Float(0.0), Float(10.0))
        assert np.array(hit)[0]  # both stop at |f| ~ 0 ...
        assert np.array(trace.is_surface(body.sdf, O, D, t, hit))[0] == want  # ... only one is a solid



def _rim_rays(rng, n):
    """Rays from (3.2, 2.4, 2) onto the rim where a box cuts a sphere (one part of the benchmark's
    N=64 body): the gradient taps of hits on the rim straddle the crease."""
    part = (sc.sphere(0.1308088, center=(0.540533, -0.1417317, 0.5524217))
            - sc.box((0.1895206, 0.1098647, 0.1818159), center=(0.5702929, -0.1858312, 0.5919389)))
    cam = np.array([3.2, 2.4, 2.0])
    aim = np.array([0.59, -0.2406, 0.6197]) + rng.normal(size=(n, 3)) * 0.03
    O, D, dn = _rays(np.broadcast_to(cam, (n, 3)), aim - cam)
    t, hit = trace.sphere_trace(part.sdf, O, D, Float(0.0), Float(20.0), omega=1.0)
    return part, O, D, dn, cam, t, hit


def _solid_ahead(part, cam, dn, t, eps=1e-4):
    """Whether dense samples of the SDF find solid all along the second half of the probe depth
    behind each stop (the ray enters the solid there and stays in it)."""
    depth = trace.AHEAD * eps * np.maximum(t, 1e-3) + 1e-5
    s = np.linspace(0.5, 1.0, 26)
    P = cam[None, None] + dn[:, None] * (t[:, None] + s[None] * depth[:, None])[..., None]
    f = np.array(part.sdf(Array3f(P.reshape(-1, 3).T.astype(np.float32).copy()))).reshape(len(t), -1)
    return (f < -1e-6).all(axis=1)


def test_surface_test_keeps_hits_on_creases(rng):
    # Hits whose taps straddle the rim get a short, turned gradient; the probe along it ended
    # outside the solid and left pinholes (the mesh booleans render a surface there).
    part, O, D, dn, cam, t, hit = _rim_rays(rng, 20000)
    kept, _, _ = trace.surface_loop(part.sdf, O, D, t, hit)
    gradient_only, _, _ = trace.surface_loop(part.sdf, O, D, t, hit, ahead=False)
    t, hit, kept, gradient_only = (np.array(x) for x in (t, hit, kept, gradient_only))
    solid = hit & _solid_ahead(part, cam, dn, t)
    assert solid.sum() > 1000
    assert not np.any(solid & ~kept)  # solid right behind the stop: always a hit
    assert np.sum(solid & ~gradient_only) > 10  # ... which the gradient's probe alone missed
    assert np.array(trace.is_surface(part.sdf, O, D, Float(t), Bool(hit)))[solid].all()


def test_surface_ahead_keeps_the_same_hits(rng):
    # The depth/mask frames' test (probe ahead first) against the shading frames' one, on rim
    # hits, thin plates and shells, and zero sets without interior.
    part, O, D, _, _, t, hit = _rim_rays(rng, 20000)
    cases = [(part, O, D, t, hit)]
    body = _plates_and_shells()
    o = rng.uniform(-1.5, 1.5, size=(4000, 3)) + np.array([0.0, 3.5, 0.0])
    O2, D2, _ = _rays(o, rng.uniform(-1.0, 1.0, size=(4000, 3)) - o)
    cases.append((body, O2, D2) + trace.sphere_trace(body.sdf, O2, D2, Float(0.0), Float(20.0), omega=1.0))
    a = sc.sphere(1.0)
    for b in (a - a, sc.box((1, 1, 1)) - sc.box((1, 1, 0.5), center=(0, 0, 0.25))):
        o = rng.normal(size=(2000, 3))
        o = 4 * o / np.linalg.norm(o, axis=1, keepdims=True)
        O3, D3, _ = _rays(o, rng.uniform(-0.6, 0.6, size=(2000, 3)) - o)
        cases.append((b, O3, D3) + trace.sphere_trace(b.sdf, O3, D3, Float(0.0), Float(20.0), omega=1.0))
    for body, O, D, t, hit in cases:
        want = np.array(trace.surface_loop(body.sdf, O, D, t, hit)[0])
        got, g, albedo = trace.surface_ahead(body.sdf, O, D, t, hit)
        assert g is None and albedo is None
        np.testing.assert_array_equal(np.array(got), want)
    ghost = cases[2]  # a - a: stops everywhere on the sphere, never a hit
    assert np.array(ghost[4]).sum() > 100 and not np.array(trace.surface_ahead(ghost[0].sdf, *ghost[1:])[0]).any()


def _ghost_before_wall():
    """A zero set without interior (``a - a``: the sphere's surface, never negative) in front of
    a wall; rays along +x from x = -5 meet it at t = 4 and t = 6, the wall at t = 7.9."""
    a = sc.sphere(1.0)
    return (a - a) | sc.box((0.2, 4.0, 4.0), center=(3.0, 0.0, 0.0))


@pytest.mark.parametrize("shading", [True, False])
def test_rejected_stops_march_on_to_what_is_behind(shading):
    body = _ghost_before_wall()
    O, D, _ = _rays([[-5.0, y, 0.0] for y in (0.0, 0.3, -0.6, 1.5)], [[1.0, 0.0, 0.0]] * 4)

    def test(o, d, t, hit):
        if shading:
            return trace.surface_loop(body.sdf, o, d, t, hit)
        return trace.surface_ahead(body.sdf, o, d, t, hit)

    for omega in (1.0, None):
        t, _, (kept, *_) = trace.sphere_trace(body.sdf, O, D, Float(0.0), Float(20.0), then=test,
                                              retries=16, omega=omega)
        np.testing.assert_array_equal(np.array(kept), [True, True, True, True])
        np.testing.assert_allclose(np.array(t), 7.9, atol=2e-3)  # through the ghost, onto the wall
    # Without restarts (or too few to pass both of the ghost's sheets: the plain march stops at
    # each) the ghost leaves a miss.
    for retries in (0, 1):
        t, _, (kept, *_) = trace.sphere_trace(body.sdf, O, D, Float(0.0), Float(20.0), then=test, retries=retries,
                                              omega=1.0)
        np.testing.assert_array_equal(np.array(kept), [False, False, False, True])

def _plates_and_shells():
    """Thin parts a too-long step would jump: plates and a spherical shell 2e-3 thick."""
    plates = [sc.box((1.6, 0.002, 1.6), center=(0.0, y, 0.0)) for y in (-0.6, 0.0, 0.45)]
    shell = sc.sphere(0.35, center=(0.9, 0.2, -0.3)).shell(0.002)
    body = plates[0]
    for part in plates[1:] + [shell]:
        body = body | part
    return body


@pytest.mark.parametrize("omega", [1.3, 1.8, 2.0])
def test_over_relaxed_trace_does_not_tunnel_through_thin_parts(rng, omega):
    body = _plates_and_shells()
    n = 1500
    o = rng.uniform(-1.5, 1.5, size=(n, 3)) + np.array([0.0, 3.5, 0.0])
    aim = rng.uniform(-1.0, 1.0, size=(n, 3))
    O, D, dn = _rays(o, aim - o)
    t1, h1 = (np.array(x) for x in trace.sphere_trace(body.sdf, O, D, Float(0.0), Float(20.0), omega=1.0))
    t2, h2, steps2 = (np.array(x) for x in trace.sphere_trace(body.sdf, O, D, Float(0.0), Float(20.0), omega=omega,
                                                              return_steps=True))
    # Exact first hit: dense samples of f along each ray (step 4e-4 < half the thickness).
    ts = np.arange(0.0, 7.0, 4e-4, dtype=np.float32)
    first = np.full(n, np.inf)
    for j in range(0, n, 250):
        P = (o[j:j + 250, None, :] + ts[None, :, None] * dn[j:j + 250, None, :]).astype(np.float32)
        f = np.array(body.sdf(Array3f(P.reshape(-1, 3).T.copy()))).reshape(P.shape[:2])
        inside = f < 0
        any_in = inside.any(axis=1)
        first[j:j + 250][any_in] = ts[np.argmax(inside[any_in], axis=1)]
    solid = np.isfinite(first)
    assert solid.mean() > 0.5  # the rays do meet the thin parts
    assert np.all(h2[solid]) and np.all(h1[solid])
    # No hit behind the first thin part: the over-relaxed march stops where the plain one does.
    assert np.all(t2[solid] <= first[solid] + 1e-3)
    assert np.all(np.abs(t2[solid] - t1[solid]) < 2e-3)
    assert np.mean(steps2) > 0


def test_over_relaxed_trace_matches_plain_hits_on_a_sphere(rng):
    ball = sc.sphere(0.8)
    o = rng.normal(size=(2000, 3)) * 0.1 + np.array([0, -4.0, 0])
    aim = rng.uniform(-1.2, 1.2, size=(2000, 3)) * np.array([1, 0, 1])
    O, D, _ = _rays(o, aim - o)
    t1, h1, s1 = (np.array(x) for x in trace.sphere_trace(ball.sdf, O, D, Float(0.0), Float(20.0), omega=1.0,
                                                          return_steps=True))
    t2, h2, s2 = (np.array(x) for x in trace.sphere_trace(ball.sdf, O, D, Float(0.0), Float(20.0), return_steps=True))
    d = np.array(D).T
    miss = np.linalg.norm(np.cross(-o, d), axis=1)  # distance of the line from the centre
    sure = np.abs(miss - 0.8) > 1e-2
    assert np.array_equal(h1[sure], h2[sure])
    both = h1 & h2
    assert np.all(np.abs(t1[both] - t2[both]) < 2e-3)
    assert s2.mean() < s1.mean()  # the point of over-relaxing: fewer steps


def test_sphere_trace_rejects_omega_below_one():
    O, D, _ = _rays([[0, -5, 0]], [[0, 1, 0]])
    with pytest.raises(ValueError, match="omega"):
        trace.sphere_trace(sc.sphere(1.0).sdf, O, D, Float(0.0), Float(10.0), omega=0.5)


@pytest.mark.parametrize("size,spp", [((8, 4), 1), ((12, 8), 3)])
def test_tile_order_is_a_permutation_of_4x4_tiles(size, spp):
    w, h = size
    n = w * h * spp
    src = np.array(trace.tile_order(n, size))
    assert np.array_equal(np.sort(src), np.arange(n))
    pix = src // spp
    x, y = pix % w, pix // w
    # Each run of 16 spp lanes is one 4x4 pixel tile.
    for k in range(0, n, 16 * spp):
        assert x[k:k + 16 * spp].max() - x[k:k + 16 * spp].min() == 3
        assert y[k:k + 16 * spp].max() - y[k:k + 16 * spp].min() == 3
    assert trace.tile_order(n + 1, size) is None
    assert trace.tile_order(6 * 4, (6, 4)) is None  # width not a multiple of the tile


def test_tiled_trace_equals_untiled(rng):
    from sdfcsg.program import accel

    parts = [sc.sphere(0.12, center=tuple(c)) for c in rng.uniform(-1, 1, size=(40, 3))]
    body = parts[0]
    for p in parts[1:]:
        body = body | p
    pr = accel.PrunedSDF(body, cutoff=0.05)
    assert pr.prunes
    w, h = 32, 24
    x, y = np.meshgrid((np.arange(w) + 0.5) / w * 2 - 1, (np.arange(h) + 0.5) / h * 2 - 1)
    d = np.stack([x.ravel(), np.full(w * h, -3.0), y.ravel()], axis=1)
    O, D, _ = _rays(np.tile([0.0, 3.0, 0.0], (w * h, 1)), d)
    a = [np.array(v) for v in trace.sphere_trace(pr, O, D, Float(0.0), Float(10.0), return_steps=True)]
    b = [np.array(v) for v in trace.sphere_trace(pr, O, D, Float(0.0), Float(10.0), return_steps=True,
                                                 image_size=(w, h))]
    assert a[1].any() and not a[1].all()
    for u, v in zip(a, b):
        assert np.array_equal(u, v)


# ---------------------------------------------------------------------------------------------
# SDF programs and the first-hit query
# ---------------------------------------------------------------------------------------------

def _dense_union(rng, n=12):
    parts = [sc.sphere(float(r), center=tuple(c)) for r, c in
             zip(rng.uniform(0.15, 0.3, n), rng.uniform(-1.0, 1.0, (n, 3)))]
    return sc.union(*parts, sc.box(0.4, center=(0.0, 0.0, 1.2)) - sc.sphere(0.25, center=(0.0, 0.0, 1.4)))


def test_programs_evaluate_the_tree(rng):
    from sdfcsg.program import accel, atoms
    from sdfcsg.program.program import PlainProgram, SDFProgram

    body = _dense_union(rng)
    P = Array3f(rng.uniform(-1.5, 1.5, (500, 3)).astype(np.float32).T.copy())
    f = np.array(body.distance(P))
    plain, pruned, tracing = PlainProgram(body), accel.PrunedSDF(body), accel.tracing_sdf(body)
    for prog in (plain, pruned, tracing):
        assert isinstance(prog, SDFProgram) and prog.body is body
        g, idx, _ = prog.sdf_index(P, None, True)
        exact = f < (tracing.cutoff if prog is tracing else np.inf)  # (its own cutoff: exact below it)
        assert exact.sum() > 20
        np.testing.assert_array_equal(np.array(g)[exact], f[exact])
        np.testing.assert_array_equal(np.array(idx)[exact], np.array(atoms.indexed_eval(body, P)[1])[exact])
        assert all(a is b for a, b in zip(prog.param_values(), body.param_values()))
    np.testing.assert_array_equal(np.array(plain(P)), f)
    np.testing.assert_array_equal(np.array(pruned(P)), f)
    D = tracing.cutoff  # exact below the cutoff, a lower bound of at least the cutoff above
    g = np.array(tracing(P))
    np.testing.assert_array_equal(np.minimum(g, D), np.minimum(f, D))
    assert np.all(g <= f)
    assert plain.box_variables() == [] and not plain.prunes and plain.cast(P, P, 0.0, 1.0, True) is None
    assert pruned.box_variables() and pruned.prunes
    assert pruned.attached() is pruned.attached() and pruned.attached().body is body


def test_first_hit_is_the_march_with_the_surface_test(rng):
    from sdfcsg.program import accel
    from sdfcsg.program.program import PlainProgram

    body = _dense_union(rng)
    o = np.tile([0.0, -5.0, 0.0], (400, 1)) + rng.uniform(-1.2, 1.2, (400, 3)) * [1, 0, 1]
    O, D, _ = _rays(o, [[0.0, 1.0, 0.0]] * 400)
    want_t, _, (want_hit, _, _) = trace.sphere_trace(
        body.distance, O, D, Float(0.0), Float(20.0), retries=trace.RETRIES,
        then=lambda o_, d_, t_, h_: trace.surface_ahead(body.distance, o_, d_, t_, h_))
    want_t, want_hit = np.array(want_t), np.array(want_hit)
    assert 50 < want_hit.sum() < 400
    for prog in (PlainProgram(body), accel.tracing_sdf(body)):
        t, hit = trace.first_hit(prog, O, D, Float(0.0), Float(20.0))
        t, hit = np.array(t), np.array(hit)
        np.testing.assert_array_equal(hit, want_hit)
        np.testing.assert_allclose(t[hit], want_t[hit], atol=2e-3)
    # The ghost of a zero set without interior is passed, as the integrator's primary rays do.
    ghost = _ghost_before_wall()
    O, D, _ = _rays([[-5.0, y, 0.0] for y in (0.0, 0.3, -0.6, 1.5)], [[1.0, 0.0, 0.0]] * 4)
    t, hit = trace.first_hit(PlainProgram(ghost), O, D, Float(0.0), Float(20.0))
    np.testing.assert_array_equal(np.array(hit), [True] * 4)
    np.testing.assert_allclose(np.array(t), 7.9, atol=2e-3)
