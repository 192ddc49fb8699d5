"""Item-by-item first hits of hard unions (sdfcsg.program.cast), checked against dense samples of the SDF."""

import drjit as dr
import numpy as np
import pytest
from csg_random import random_primitive

import sdfcsg as sc
from sdfcsg.backend import Array3f, Float
from sdfcsg.program import accel, cast
from sdfcsg.tracer import trace

EPS = 1e-4


def _union(parts):
    body = parts[0]
    for p in parts[1:]:
        body = body | p
    return body


def _dense_union(rng, n, kinds=None):
    parts = []
    for _ in range(n):
        p = random_primitive(rng, kinds[rng.integers(len(kinds))] if kinds else None)
        parts.append(p.translate(tuple(rng.uniform(-1.2, 1.2, 3))))
    return _union(parts)


def _rays(body, rng, n=600):
    lo, hi = body.bounds()
    c, r = 0.5 * (lo + hi), 0.5 * np.linalg.norm(hi - lo)
    u = rng.normal(size=(n, 3))
    o = c + 2.5 * r * u / np.linalg.norm(u, axis=1, keepdims=True)
    aim = c + rng.uniform(-0.8, 0.8, size=(n, 3)) * (hi - lo) / 2
    d = aim - o
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return o.astype(np.float32), d.astype(np.float32)


def _march(body, sdf, o, d, by_items):
    lo, hi = trace.box_param(*body.bounds())
    O, D = Array3f(o.T.copy()), Array3f(d.T.copy())
    tn, tf = trace.ray_box(O, D, lo, hi)
    t0 = trace.dr.maximum(tn, 0.0)
    t, hit = trace.sphere_trace(sdf, O, D, t0, tf, t0 <= tf, eps=EPS, by_items=by_items)
    return np.array(t), np.array(hit), np.array(t0), np.array(tf)


def _f(body, P):
    return np.array(body.sdf(Array3f(np.ascontiguousarray(P.T, dtype=np.float32))))


def _check_first_hits(body, o, d, t, hit, t0, tf, samples=3000):
    """Hits are tolerance hits with no solid before them; misses pass no solid."""
    f_hit = _f(body, o[hit] + t[hit, None] * d[hit])
    assert np.all(f_hit < EPS * np.maximum(t[hit], 1e-3) + 1e-6)
    s = np.linspace(0.0, 1.0, samples)
    for k in range(len(o)):
        if not t0[k] <= tf[k]:
            continue
        end = t[k] - 1e-3 if hit[k] else tf[k]
        if end <= t0[k]:
            continue
        ts = t0[k] + s * (end - t0[k])
        f = _f(body, o[k] + ts[:, None] * d[k])
        assert f.min() > -2e-3, f"ray {k}: solid at t={ts[np.argmin(f)]:.4f} before the reported {t[k]:.4f}"


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_cast_finds_the_first_hits_of_a_dense_union(seed):
    rng = np.random.default_rng(seed)
    body = _dense_union(rng, 24)
    pr = accel.PrunedSDF(body, cutoff=accel.tracing_cutoff(body))
    assert cast.applicable(pr)
    o, d = _rays(body, rng)
    t, hit, t0, tf = _march(body, pr, o, d, by_items=True)
    assert 0.2 < hit.mean() < 0.98
    _check_first_hits(body, o, d, t, hit, t0, tf)
    # The union march agrees except on rays that graze a surface within the tolerance.
    t2, hit2, _, _ = _march(body, body.sdf, o, d, by_items=False)
    assert np.mean(hit == hit2) > 0.98
    both = hit & hit2
    assert np.mean(np.abs(t[both] - t2[both]) < 1e-3 * t[both]) > 0.98


def test_cast_covers_items_that_reach_beyond_their_base_box(rng):
    """Rounded, smooth and scaled items: boxes with beta > 0 or alpha < 1 are grown for the cast."""
    parts = []
    for _ in range(10):
        c = tuple(rng.uniform(-1.0, 1.0, 3))
        a = sc.box(tuple(rng.uniform(0.2, 0.5, 3)), center=c)
        parts.append(a.round(0.08))
        b = sc.sphere(0.2, center=c)
        parts.append(sc.union(b, sc.sphere(0.15, center=tuple(np.add(c, 0.25))), k=0.1))
        parts.append(sc.ellipsoid((0.3, 0.1, 0.2), center=c).scale(0.8))
    body = _union(parts)
    pr = accel.PrunedSDF(body, cutoff=accel.tracing_cutoff(body))
    plan = pr.plans[id(body)]
    boxes = [accel.bound_box(c) for c in plan.items]
    assert any(b[3] > 0 for b in boxes) and any(b[2] < 1 for b in boxes)
    o, d = _rays(body, rng, 400)
    t, hit, t0, tf = _march(body, pr, o, d, by_items=True)
    assert hit.mean() > 0.2
    _check_first_hits(body, o, d, t, hit, t0, tf)


def test_cast_applies_only_to_pruned_unions_of_boxed_items(rng):
    spheres = _union([sc.sphere(0.2, center=tuple(c)) for c in rng.uniform(-1, 1, (8, 3))])
    assert cast.applicable(accel.PrunedSDF(spheres))
    with_plane = spheres | sc.plane((0.0, 0.0, 1.0), -2.0)
    assert accel.PrunedSDF(with_plane).cast(Array3f(0.0), Array3f(1.0, 0.0, 0.0), Float(0.0), Float(1.0),
                                            True) is None
    assert not cast.applicable(accel.PrunedSDF(sc.box((2.0, 2.0, 2.0)) - spheres))
    # sphere_trace then marches the union as before.
    pr = accel.PrunedSDF(with_plane)
    O, D = Array3f(0.0, 0.0, 5.0), Array3f(0.0, 0.0, -1.0)
    t, hit = trace.sphere_trace(pr, O, D, Float(0.0), Float(20.0))
    assert bool(hit[0]) and float(t[0]) <= 7.0 + 1e-3


def test_cast_is_left_to_the_union_march_for_large_unions(rng):
    many = _union([sc.sphere(0.05, center=tuple(c)) for c in rng.uniform(-1, 1, (cast.MAX_ITEMS + 1, 3))])
    pr = accel.PrunedSDF(many)
    assert len(pr.plans[id(many)].items) == cast.MAX_ITEMS + 1
    assert not cast.applicable(pr)
    assert pr.cast(Array3f(0.0, 0.0, 5.0), Array3f(0.0, 0.0, -1.0), Float(0.0), Float(20.0), True) is None


def test_cast_follows_refreshed_parameters():
    body = _union([sc.sphere(0.3, center=(x, 0.0, 0.0)) for x in (-1.0, 0.0, 1.0)] +
                  [sc.sphere(0.3, center=(0.0, 1.0, 0.0))])
    pr = accel.PrunedSDF(body)
    O, D = Array3f(2.0, 5.0, 0.0), Array3f(0.0, -1.0, 0.0)
    t, hit, _ = pr.cast(O, D, Float(0.0), Float(20.0), True)
    assert not bool(hit[0])
    key = [k for k, n in body.node_keys().items() if isinstance(n, sc.program.primitives.Sphere)][2]
    body.set_params({f"{key}.center": (2.0, 0.0, 0.0)})
    pr.refresh()
    t, hit, _ = pr.cast(O, D, Float(0.0), Float(20.0), True)
    assert bool(hit[0]) and float(t[0]) == pytest.approx(4.7, abs=1e-3)


def test_integrator_cast_switch_gives_the_same_depth(output_dir):
    """The integrator's ``cast`` property: the item-by-item and the union march see the same surface."""
    from sdfcsg.render import mitsuba, render_loaded, save_image, scene_dict

    mi = mitsuba()
    rng = np.random.default_rng(7)
    body = _dense_union(rng, 20, kinds=("sphere", "box", "cylinder", "rounded_box"))
    cam = sc.Camera(origin=(4.0, 3.0, 2.5), target=(0.0, 0.0, 0.0), fov=45)
    depth, ops = {}, {}
    for on in (True, False):
        d = scene_dict(body, camera=cam, resolution=(96, 96), spp=1, aov="depth",
                       integrator={"shading": False, "cast": on})
        dr.set_flag(dr.JitFlag.KernelHistory, True)
        try:
            depth[on] = render_loaded(mi.load_dict(d), spp=1, aov="depth")[..., 0]
            ops[on] = max(k.get("operation_count", 0) for k in dr.kernel_history())
        finally:
            dr.set_flag(dr.JitFlag.KernelHistory, False)
    assert ops[True] != ops[False]  # the switch changes the traced kernel
    a, b = depth[True], depth[False]
    if not np.array_equal(a > 0, b > 0):
        save_image(f"{output_dir}/cast_on.png", a / max(a.max(), 1e-6), srgb=False)
        save_image(f"{output_dir}/cast_off.png", b / max(b.max(), 1e-6), srgb=False)
    assert (a > 0).sum() > 1000
    assert np.sum((a > 0) != (b > 0)) <= 3  # rays grazing a surface within the hit tolerance
    both = (a > 0) & (b > 0)
    close = np.abs(a[both] - b[both]) <= 2e-4 * b[both] + 1e-5
    assert close.mean() > 0.998
