"""Silhouette and soft-shadow gradient machinery (sdfcsg.tracer.visibility), pure Dr.Jit.

Coverage tests: parallel rays along +y through a 3x3 window; the coverage ``C = mean(hit)`` of a
body has a known or finite-difference derivative, which ``mean(hit + dw)`` must reproduce.
Tolerances: 3% against exact values and FD for smooth silhouettes (the kernel bias is
O(width^2), the rest is Monte-Carlo noise of 512^2 jittered rays), 5% for booleans.
"""

# Private: vis._refine, vis._golden_min (symbolic loops inside the public terms, checked against closed forms).

import inspect
import math

import drjit as dr
import numpy as np
import pytest

import sdfcsg as sc
from sdfcsg.backend import Array3f, Bool, Float
from sdfcsg.tracer import trace
from sdfcsg.tracer import visibility as vis

N = 384
WINDOW = 3.0


@pytest.fixture(scope="module")
def rays():
    rng = np.random.default_rng(7)
    u = (np.arange(N)[:, None] + rng.random((N, N))) / N * WINDOW - WINDOW / 2
    v = (np.arange(N)[None, :] + rng.random((N, N))) / N * WINDOW - WINDOW / 2
    o = Array3f(u.ravel().astype(np.float32), np.full(N * N, -3.0, np.float32), v.ravel().astype(np.float32))
    return o, Array3f(0.0, 1.0, 0.0)


def coverage(body, o, d):
    _, hit = trace.sphere_trace(body.sdf, o, d, Float(0.0), Float(6.0))
    return float(dr.mean(dr.select(hit, 1.0, 0.0))[0])


def coverage_grad(body, key, o, d, width=0.02):
    """d mean(hit)/d param via the soft silhouette term (reverse mode)."""
    p = body.params()[key]
    dr.enable_grad(p)
    try:
        _, hit, ts, s, found = vis.near_miss_trace(body.sdf, o, d, Float(0.0), Float(6.0))
        dw, band, _, _ = vis.silhouette_weight(body.sdf, o, d, ts, s, found & ~hit, Float(width))
        c = dr.mean(dr.select(hit, 1.0, 0.0) + dw)
        dr.backward(c)
        return np.array(dr.grad(p), dtype=np.float64).ravel()
    finally:
        dr.disable_grad(p)


def fd_coverage(body, key, o, d, h=1e-2):
    v0 = np.array(dr.detach(body.params()[key]), dtype=np.float64).ravel()
    out = []
    for e in np.eye(v0.size):
        vals = []
        for sgn in (1, -1):
            x = v0 + sgn * h * e
            body.set_params({key: float(x[0]) if v0.size == 1 else x})
            vals.append(coverage(body, o, d))
        out.append((vals[0] - vals[1]) / (2 * h))
    body.set_params({key: float(v0[0]) if v0.size == 1 else v0})
    return np.array(out)


def test_near_miss_distance_of_sphere():
    r = 0.7
    b = np.linspace(r + 5e-4, r + 0.1, 500).astype(np.float32)
    o = Array3f(b, np.full(b.size, -3.0, np.float32), np.zeros(b.size, np.float32))
    d = Array3f(0.0, 1.0, 0.0)
    body = sc.sphere(r)
    t, hit, ts, s, found = vis.near_miss_trace(body.sdf, o, d, Float(0.0), Float(6.0))
    assert not np.any(np.array(hit))
    assert np.all(np.array(found))
    np.testing.assert_allclose(np.array(s), b - r, rtol=1e-3, atol=2e-6)
    np.testing.assert_allclose(np.array(ts), 3.0, atol=0.02)


def test_trace_matches_sphere_trace_and_direct_hits_report_no_graze(rays):
    o, d = rays
    body = sc.sphere(1.0) - sc.box(0.8, center=(0.5, -0.5, 0.0))
    # The plain march (sdfcsg.tracer.trace may over-relax by default; the near-miss trace does not).
    plain = {"omega": 1.0} if "omega" in inspect.signature(trace.sphere_trace).parameters else {}
    t_ref, hit_ref = trace.sphere_trace(body.sdf, o, d, Float(0.0), Float(6.0), **plain)
    t, hit, ts, s, found = vis.near_miss_trace(body.sdf, o, d, Float(0.0), Float(6.0))
    assert np.array_equal(np.array(hit), np.array(hit_ref))
    np.testing.assert_array_equal(np.array(t), np.array(t_ref))
    # A convex sphere hit head-on: f decreases all the way, no local minimum in front.
    ball = sc.sphere(1.0)
    _, hit, _, _, found = vis.near_miss_trace(ball.sdf, o, d, Float(0.0), Float(6.0))
    assert not np.any(np.array(found) & np.array(hit))


def test_graze_in_front_of_a_hit_is_found():
    # A ray passing 0.02 above a small sphere, then hitting a wall behind it.
    body = sc.sphere(0.3) | sc.box((4, 0.2, 4), center=(0, 1.5, 0))
    o = Array3f([0.32], [-3.0], [0.0])
    d = Array3f(0.0, 1.0, 0.0)
    _, hit, ts, s, found = vis.near_miss_trace(body.sdf, o, d, Float(0.0), Float(6.0))
    assert bool(hit[0]) and bool(found[0])
    assert abs(s[0] - 0.02) < 1e-4 and abs(ts[0] - 3.0) < 0.05


def test_rays_running_into_their_hit_report_no_graze():
    """A ray whose march is cut at its hit (``t_max = t_hit``) is approaching that surface: its
    last sample (f at the hit tolerance) is no near miss. Reporting it gave every hit ray a
    spurious kernel term right in front of its hit."""
    box = sc.box(1.0)
    x = np.linspace(-0.45, 0.45, 64).astype(np.float32)
    o = Array3f(x, np.full(x.size, -4.0, np.float32), np.full(x.size, 0.1, np.float32))
    d = Array3f(0.0, 1.0, 0.0)
    t_hit, hit = trace.sphere_trace(box.sdf, o, d, Float(0.0), Float(8.0))
    assert np.all(np.array(hit))
    # Cut just before the surface, as where the first tracer stopped within its hit tolerance.
    _, _, _, _, found = vis.near_miss_trace(box.sdf, o, d, Float(0.0), t_hit - 2e-3, t_hit=t_hit)
    assert not np.any(np.array(found))


def test_box_edge_mask_derivative_through_the_integrator():
    """A box seen face-on: moving it sideways moves each side edge of its image by the same
    amount. The mask AOV's derivative summed over each half of the image must match that edge
    motion (the minimiser must be the sample the distance came from: a fallback to the bracket's
    midpoint put it in front of the face, where the distance does not depend on x; 9% lost)."""
    from sdfcsg.render import mitsuba, param_key, scene_dict

    mi = mitsuba()
    res, spp, D = 64, 32, 4.0
    cam = sc.Camera(origin=(0, -D, 0), target=(0, 0, 0), fov=45)
    body = sc.box(1.0).translate((0, 0, 0), name="t")
    scene = mi.load_dict(scene_dict(body, camera=cam, resolution=(res, res), spp=spp, aov="mask",
                                    lights=[{"type": "constant", "radiance": {"type": "rgb", "value": [1, 1, 1]}}],
                                    integrator={"type": "sdfcsg", "ao_samples": 0}))
    sp = mi.traverse(scene)
    k = param_key("t.offset")
    dr.enable_grad(sp[k])
    sp.update()
    dr.set_grad(sp[k], mi.Vector3f(1.0, 0.0, 0.0))
    img = mi.render(scene, params=sp, spp=spp, seed=0, seed_grad=1)
    ad = np.array(dr.forward_to(img))[..., -1]
    dr.disable_grad(sp[k])
    # Front face (1 x 1 at depth D - 0.5) in pixels: its edge moves 1 unit -> `side` pixels.
    side = (1.0 / (D - 0.5)) / (2 * math.tan(math.radians(22.5))) * res
    exact = side * side  # pixels of coverage per unit of x, per side edge
    left, right = ad[:, : res // 2].sum(), ad[:, res // 2:].sum()
    assert abs(left + exact) < 0.06 * exact and abs(right - exact) < 0.06 * exact, (left, right, exact)


def test_kernel_has_unit_mass_on_a_straight_edge():
    # Rays parallel to the face x = c of a half-space at offsets u: d/dc of sum(dw) du must be 1.
    plane = sc.box((2.0, 0.5, 8.0), center=(-1.0, 0.0, 0.0), name="slab")
    du = 2e-4
    u = (np.arange(1, 3000) * du).astype(np.float32)
    o = Array3f(u, np.full(u.size, -3.0, np.float32), np.zeros(u.size, np.float32))
    d = Array3f(0.0, 1.0, 0.0)
    p = plane.params()["slab.size"]
    dr.enable_grad(p)
    _, hit, ts, s, found = vis.near_miss_trace(plane.sdf, o, d, Float(0.0), Float(6.0))
    dw, band, _, _ = vis.silhouette_weight(plane.sdf, o, d, ts, s, found & ~hit, Float(0.02))
    dr.backward(dr.sum(dw) * du)
    g = np.array(dr.grad(p)).ravel()
    # Growing size.x by h moves the face x = 0 out by h/2 (the centre stays put).
    assert abs(g[0] - 0.5) < 0.01, g


def test_sphere_radius_coverage_gradient(rays):
    o, d = rays
    r = 0.7
    body = sc.sphere(r, name="b")
    g = coverage_grad(body, "b.radius", o, d)
    exact = 2 * math.pi * r / WINDOW**2
    assert abs(g[0] - exact) < 0.03 * exact, (g, exact)


@pytest.mark.parametrize("case", ["box_size", "union_radius", "difference_radius", "sphere_center_clipped"])
def test_coverage_gradient_matches_fd(rays, case):
    o, d = rays
    if case == "box_size":
        body, key, tol = sc.box((1.2, 1.0, 0.9), name="b"), "b.size", 0.03
    elif case == "union_radius":
        body, key, tol = sc.sphere(0.7, name="b") | sc.sphere(0.7, center=(0.8, 0, 0.3)), "b.radius", 0.05
    elif case == "difference_radius":
        # A through-hole seen end on: its rim is a silhouette against the background.
        body, key, tol = sc.box(1.6) - sc.cylinder(0.4, 3.0, center=(0.2, 0, 0.1), name="b").rotate(
            90, (1, 0, 0)), "b.radius", 0.05
    else:  # half outside the window: moving it changes the visible area
        body, key, tol = sc.sphere(0.6, center=(1.3, 0, 0.2), name="b"), "b.center", 0.05
    g = coverage_grad(body, key, o, d)
    fd = fd_coverage(body, key, o, d)
    scale = max(np.max(np.abs(fd)), 1e-3)
    assert np.all(np.abs(g - fd) < tol * scale + 2e-3), (case, g, fd)


def _soft_shadow_attached(sdf, o, d, t_min, t_max, *, k):
    """trace.soft_shadow with the derivative of vis.shadow_derivative (the integrator's composition)."""
    _, res, t_arg = trace.soft_shadow(sdf, o, d, t_min, t_max, k=k, max_steps=64, min_step=1e-3, max_step=0.5,
                                      return_argmin=True)
    return vis.shadow_derivative(lambda p, _t: sdf(p), o, d, res, t_arg, k=k)


def test_soft_shadow_attached_primal_and_gradient():
    occ = sc.sphere(0.5, center=(0, 0, 1.0), name="occ")
    x = np.linspace(-0.9, 0.9, 64).astype(np.float32)
    o = Array3f(x, np.zeros_like(x), np.zeros_like(x))
    d = Array3f(0.0, 0.0, 1.0)
    ref = trace.soft_shadow(occ.sdf, o, d, Float(0.01), Float(4.0), k=8.0)
    p = occ.params()["occ.radius"]
    dr.enable_grad(p)
    att = _soft_shadow_attached(occ.sdf, o, d, Float(0.01), Float(4.0), k=8.0)
    np.testing.assert_array_equal(np.array(dr.detach(att)), np.array(ref))
    dr.backward(dr.sum(att))
    g = float(dr.grad(p)[0])
    dr.disable_grad(p)

    def total(r):
        occ.set_params({"occ.radius": r})
        return float(dr.sum(trace.soft_shadow(occ.sdf, o, d, Float(0.01), Float(4.0), k=8.0))[0])

    fd = (total(0.5 + 1e-3) - total(0.5 - 1e-3)) / 2e-3
    assert g < 0 and abs(g - fd) < 0.1 * abs(fd), (g, fd)


def test_reattach_matches_the_analytic_hit_derivative():
    # Rays along +y from y = -3 at offsets b hit a sphere of radius r: t = 3 - sqrt(r^2 - b^2).
    r = 1.0
    b = np.linspace(0.0, 0.95, 40).astype(np.float32)
    o = Array3f(b, np.full(b.size, -3.0, np.float32), np.zeros(b.size, np.float32))
    d = Array3f(0.0, 1.0, 0.0)
    body = sc.sphere(r, name="s")
    t, hit = trace.sphere_trace(body.sdf, o, d, Float(0.0), Float(6.0))
    p = body.params()["s.radius"]
    dr.enable_grad(p)
    ta, on = vis.reattach(body.sdf, o, d, t)
    dr.forward(p)
    g = np.array(dr.grad(ta))
    dr.disable_grad(p)
    assert np.all(np.array(on))
    np.testing.assert_array_equal(np.array(dr.detach(ta)), np.array(t))  # primal unchanged
    cos = np.sqrt(r * r - b * b) / r
    exact = -r / np.sqrt(r * r - b * b)
    m = cos > 0.1  # the step fades out at grazing hits (cos < 0.05)
    np.testing.assert_allclose(g[m], exact[m], rtol=2e-3)


def test_reattach_ignores_edges_next_to_a_face_hit():
    # Rays hitting the -y face of a box just inside its +x edge: growing size.x moves the edge,
    # not the face, so the hit distance must not move (the plain step at the stopping point
    # differentiates the edge there).
    box = sc.box(1.6, name="b")
    x = np.linspace(0.79, 0.7999, 30).astype(np.float32)
    cam = np.array([4.0, -3.0, 2.0])
    tg = np.stack([x, np.full_like(x, -0.8), np.full_like(x, 0.1)], 1)
    dirs = (tg - cam) / np.linalg.norm(tg - cam, axis=1, keepdims=True)
    o = Array3f(*[Float(np.full(x.size, c, np.float32)) for c in cam])
    d = Array3f(*[Float(dirs[:, i].astype(np.float32)) for i in range(3)])
    t, hit = trace.sphere_trace(box.sdf, o, d, Float(0.0), Float(20.0))
    sx = Float(1.6)
    dr.enable_grad(sx)
    box.set_params({"b.size": Array3f(sx, 1.6, 1.6)})
    ta, on = vis.reattach(box.sdf, o, d, t)
    ta_plain = trace.reattach(box.sdf, o, d, t)
    dr.forward(sx)
    assert np.all(np.array(hit))
    assert np.max(np.abs(np.array(dr.grad(ta))[np.array(on)])) < 1e-3
    assert np.max(np.abs(np.array(dr.grad(ta_plain)))) > 0.05  # what the plain step does there


def test_pixel_normal_is_the_normal_on_smooth_surfaces():
    s = sc.sphere(1.0, name="s")
    rng = np.random.default_rng(3)
    v = rng.normal(size=(200, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    p = Array3f(*[Float(v[:, i].astype(np.float32)) for i in range(3)])
    n = vis.pixel_normal(s.sdf, p, Float(0.02))
    assert np.max(np.abs(np.array(n).T - v)) < 1e-3
    # The offset is one pixel at the hit, widened on oblique faces up to OBLIQUE_MAX.
    h = vis.pixel_stencil(Float(0.01), Float(2.0), Array3f(0, 0, 1), Array3f(0, 0.6, -0.8))
    assert abs(h[0] - 0.02 / 0.8) < 1e-6
    h = vis.pixel_stencil(Float(0.01), Float(2.0), Array3f(0, 0, 1), Array3f(0, 1, 0))
    assert abs(h[0] - 0.02 * vis.OBLIQUE_MAX) < 1e-6


def test_pixel_normal_carries_the_crease_step_of_the_shading():
    """Across a box crease the shading jumps; the derivative of the pixel-normal shading over the
    rays must integrate to that jump times the crease's motion (the fine normal's FD)."""
    # Parallel rays at 45 degrees see the box's -x face for u < cx and its top for u > cx.
    n = 4000
    u = ((np.arange(n) + 0.5) / n * 2.0 - 1.0).astype(np.float32)
    o = Array3f(Float(u - 5.0), Float(np.zeros(n, np.float32)), Float(np.full(n, 5.0, np.float32)))
    d = Array3f(1.0, 0.0, -1.0) * (1.0 / math.sqrt(2.0))
    light = Array3f(-0.5, 0.0, 1.0) * (1.0 / math.sqrt(1.25))
    box = sc.box(2.0, name="b")

    def image(cx, fine):
        box.set_params({"b.center": Array3f(cx, 0.0, 0.0)})
        t, hit = trace.sphere_trace(box.sdf, o, d, Float(0.0), Float(20.0))
        assert np.all(np.array(hit))
        if fine:
            nrm = trace.normal(box.sdf, dr.fma(d, t, o))
        else:
            ta, _ = vis.reattach(box.sdf, o, d, t)
            nrm = vis.pixel_normal(box.sdf, dr.fma(d, ta, o), Float(0.02))
        return dr.mean(dr.maximum(dr.dot(nrm, light), 0.0)) * 2.0  # integral over u

    cx = Float(0.0)
    dr.enable_grad(cx)
    img = image(cx, fine=False)
    dr.forward(cx)
    g = float(dr.grad(img)[0])
    fd = (float(image(0.01, True)[0]) - float(image(-0.01, True)[0])) / 0.02
    jump = (0.5 - 1.0) / math.sqrt(1.25)  # side face minus top: the crease moves to larger u
    assert abs(fd - jump) < 0.03 * abs(jump), (fd, jump)
    assert abs(g - fd) < 0.05 * abs(fd), (g, fd)


def test_ambient_occlusion_attached_value_and_gradient():
    """Same value as the renderer's AO; its derivative w.r.t. a parameter matches FD in a concave
    corner (a floor slab and a wall block, the block moving towards the shading points)."""
    body = sc.box((3.0, 3.0, 0.2), center=(0, 0, -0.1)) | sc.box((0.4, 3.0, 1.0), center=(0.3, 0, 0.5), name="w")
    xs = np.linspace(-0.3, 0.0, 40).astype(np.float32)
    p = Array3f(xs, np.zeros_like(xs), np.zeros_like(xs))  # on the floor, in front of the wall
    n = Array3f(0.0, 0.0, 1.0)

    def sdf(q, cutoff=None):
        return body.sdf(q)

    ref = trace.ambient_occlusion(body.sdf, p, n, 5, 0.05, 1.0)
    key = "w.center"
    c = body.params()[key]
    dr.enable_grad(c)
    ao = vis.ambient_occlusion_attached(sdf, p, n, 5, 0.05, 1.0)
    np.testing.assert_allclose(np.array(ao), np.array(ref), atol=1e-6)
    dr.set_grad(c, Array3f(1.0, 0.0, 0.0))
    g = np.array(dr.forward_to(ao), dtype=np.float64)
    dr.disable_grad(c)
    vals = []
    for sgn in (1, -1):
        body.set_params({key: (0.3 + sgn * 2e-4, 0.0, 0.5)})
        vals.append(np.array(trace.ambient_occlusion(body.sdf, p, n, 5, 0.05, 1.0), dtype=np.float64))
    fd = (vals[0] - vals[1]) / 4e-4
    assert np.abs(fd).max() > 0.1  # the wall does shade these points
    # A tap within the FD step of a kink (floor and wall equally near) sees the mean slope: a few.
    good = np.abs(g - fd) < 0.02 + 0.05 * np.abs(fd).max()
    assert good.mean() >= 0.9, (g, fd)


# ---------------------------------------------------------------------------------------------
# The symbolic loops of the refinement, the golden-section search and the pixel normal
# ---------------------------------------------------------------------------------------------

def _rays_at(cam, targets):
    dirs = (targets - cam) / np.linalg.norm(targets - cam, axis=1, keepdims=True)
    o = Array3f(*[Float(np.full(len(targets), c, np.float32)) for c in cam])
    d = Array3f(*[Float(dirs[:, i].astype(np.float32)) for i in range(3)])
    return o, d


def test_refine_lands_on_the_surface_with_the_unrolled_newton_steps():
    body = sc.sphere(1.0) - sc.box(0.8, center=(0.6, 0.6, 0.6))
    rng = np.random.default_rng(11)
    cam = np.array([3.0, -2.5, 1.5])
    o, d = _rays_at(cam, rng.uniform(-0.7, 0.7, (400, 3)))
    t, hit = trace.sphere_trace(body.sdf, o, d, Float(0.0), Float(10.0))
    active = hit & Bool(np.arange(400) % 3 != 0)  # a third left out
    tol = 2e-5 * dr.maximum(t, 1.0)
    p, f, g = vis._refine(body.sdf, o, d, t, 1e-4, 3, 0.02, tol, active)
    # The same Newton steps written out (three, as before the loop), without the early stop.
    tr = Float(t)
    for _ in range(3):
        q = dr.fma(d, tr, o)
        tr = tr - body.sdf(q) / dr.minimum(dr.dot(trace.gradient(body.sdf, q, 1e-4), d), -0.02)
    q = dr.fma(d, tr, o)
    act, hitn, TOL = np.array(active), np.array(hit), np.array(tol)
    assert act.sum() > 150
    P, Q, P0 = np.array(p).T, np.array(q).T, np.array(dr.fma(d, t, o)).T
    F = np.array(f)
    # On the surface wherever the unrolled steps got there, near the traced point, on the ray.
    unrolled_on = np.abs(np.array(body.sdf(q))) < TOL
    assert np.all(np.abs(F[act & unrolled_on]) < TOL[act & unrolled_on] * 1.0001)
    assert np.mean(np.abs(F[act]) < TOL[act]) > 0.95
    assert np.max(np.linalg.norm(P[act] - P0[act], axis=1)) < 5e-3
    np.testing.assert_allclose(np.median(np.linalg.norm(P[act] - Q[act], axis=1)), 0.0, atol=1e-6)
    D = np.array(d).T
    np.testing.assert_allclose(np.cross(P[act] - P0[act], D[act]), 0.0, atol=2e-6)
    # f and g are the values at p.
    np.testing.assert_allclose(F[act], np.array(body.sdf(p))[act], atol=1e-7)
    G = np.array(trace.gradient(body.sdf, p, 1e-4)).T
    np.testing.assert_allclose(np.array(g).T[act], G[act], atol=1e-4)
    # Lanes left out keep the traced point.
    out = hitn & ~act
    np.testing.assert_array_equal(P[out], np.array(dr.fma(d, t, o)).T[out])


def test_golden_min_finds_the_closest_approach():
    # Rays passing a unit sphere at offsets b: the closest approach is b - 1 at t = 3.
    b = np.linspace(1.05, 1.5, 16).astype(np.float32)
    o = Array3f(Float(b), Float(np.full(16, -3.0, np.float32)), Float(np.zeros(16, np.float32)))
    d = Array3f(0.0, 1.0, 0.0)
    s = sc.sphere(1.0)
    active = Bool(np.arange(16) < 12)
    t, f = vis._golden_min(s.sdf, o, d, Float(2.0), Float(4.5), 16, active=active)
    T, F = np.array(t), np.array(f)
    np.testing.assert_allclose(T[:12], 3.0, atol=2e-3)
    np.testing.assert_allclose(F[:12], b[:12] - 1.0, atol=1e-5)
    np.testing.assert_array_equal(T[12:], 2.0)  # inactive: the interval start, finite
    np.testing.assert_array_equal(F[12:], 0.0)


def test_pixel_normal_loop_equals_the_unrolled_stencil():
    body = sc.box(1.4) | sc.cylinder(0.3, 2.0, center=(0.5, 0.0, 0.0))
    rng = np.random.default_rng(5)
    P = rng.uniform(-0.9, 0.9, (300, 3)).astype(np.float32)
    p = Array3f(*[Float(P[:, i]) for i in range(3)])
    h = Float(rng.uniform(0.001, 0.05, 300).astype(np.float32))
    active = Bool(np.arange(300) % 4 != 0)
    a = np.array(vis.pixel_normal(body.sdf, p, h)).T
    b = np.array(vis.pixel_normal(body.sdf, p, h, active=active)).T
    m = np.array(active)
    np.testing.assert_allclose(b[m], a[m], atol=2e-6)
    np.testing.assert_array_equal(b[~m], 0.0)


def test_near_misses_within_reach_are_the_same_without_refining_the_others(rays):
    o, d = rays
    body = (sc.box(1.0) - sc.sphere(0.45, center=(0.3, -0.5, 0.2))) | sc.torus(0.6, 0.15, center=(0.0, 0.3, 0.9))

    def reach(t):
        return 0.02 * t

    full = vis.near_miss_trace(body.sdf, o, d, Float(0.0), Float(6.0))
    part = vis.near_miss_trace(body.sdf, o, d, Float(0.0), Float(6.0), reach=reach)
    t, hit, ts, s, found = (np.array(x) for x in full)
    t2, hit2, ts2, s2, found2 = (np.array(x) for x in part)
    np.testing.assert_array_equal(t2, t)
    np.testing.assert_array_equal(hit2, hit)
    np.testing.assert_array_equal(found2, found)
    near = found & (s < 0.02 * ts)
    assert near.sum() > 500 and (found & ~near).sum() > 500
    # Every near miss the caller wants is the same; the others were not refined, and stay out.
    np.testing.assert_array_equal(ts2[near], ts[near])
    np.testing.assert_array_equal(s2[near], s[near])
    assert np.all(s2[found & ~near] >= 0.02 * ts2[found & ~near])
    assert np.any(s2[found & ~near] > s[found & ~near])


def test_silhouette_band_keeps_only_lanes_whose_weight_has_a_derivative(rays):
    from sdfcsg.program import atoms

    o, d = rays
    a = sc.sphere(0.5, center=(-0.6, 0.0, 0.0), name="a")
    body = a | sc.box(0.7, center=(0.6, 0.0, 0.1))
    att = atoms.AttachedSDF(body)
    key = "a.center"
    p = body.params()[key]
    out = []
    for f_lanes in (None, lambda q: att.evaluate(q, lanes=True)[::2]):
        dr.enable_grad(p)
        _, hit, ts, s, found = vis.near_miss_trace(body.sdf, o, d, Float(0.0), Float(6.0))
        dw, band, _, _ = vis.silhouette_weight(body.sdf if f_lanes is None else att, o, d, ts, s, found & ~hit,
                                               Float(0.02), f_lanes=f_lanes)
        dr.backward(dr.sum(dw))
        out.append((np.array(dr.grad(p)).ravel(), np.array(band)))
        dr.disable_grad(p)
    (g0, b0), (g1, b1) = out
    assert np.abs(g0).max() > 1e-3
    # (The same terms; the parallel sum over lanes adds them in another order.)
    np.testing.assert_allclose(g1, g0, rtol=1e-4, atol=1e-6)
    assert np.all(b0[b1]) and b1.sum() < 0.8 * b0.sum() and b1.sum() > 100


def test_near_boxes_and_rays_near_boxes():
    # A unit box at the origin, bound (alpha, beta) = (0.5, 0.1): points count within
    # (r + beta) / alpha of it; a segment counts where some point of it does.
    lo, hi = Array3f(-0.5, -0.5, -0.5), Array3f(0.5, 0.5, 0.5)
    boxes = [(lo, hi, Float(0.5), Float(0.1))]
    p = Array3f([0.0, 1.0, 1.5, 2.0], [0.0] * 4, [0.0] * 4)  # distances 0, 0.5, 1.0, 1.5
    assert np.array(vis.near_boxes(p, boxes, Float(0.3))).tolist() == [True, True, False, False]
    assert np.array(vis.near_boxes(p, boxes, Float(0.6))).tolist() == [True, True, True, False]
    # Rays along +x at heights 0.8 and 1.5 above the box's top (z = 0.5); the box grown by
    # (0.3 + 0.1) / 0.5 = 0.8 reaches x = -1.3.
    o = Array3f([-3.0] * 3, [0.0] * 3, [1.3, 2.0, 1.3])
    d = Array3f([1.0] * 3, [0.0] * 3, [0.0] * 3)
    t0, t1 = Float([0.0, 0.0, 0.0]), Float([6.0, 6.0, 1.5])  # the third stops before the grown box
    assert np.array(vis.ray_near_boxes(o, d, t0, t1, boxes, Float(0.3))).tolist() == [True, False, False]
    assert not np.array(vis.ray_near_boxes(o, d, t0, t1, [], Float(0.3))).any()
