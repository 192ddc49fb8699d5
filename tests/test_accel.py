"""Pruned CSG evaluation (sdfcsg.program.accel): same values where they matter, lower bounds elsewhere."""

import drjit as dr
import numpy as np
import pytest
from csg_random import random_tree, sample_points

import sdfcsg as sc
from sdfcsg.backend import Array3f
from sdfcsg.program import accel


def _points(body, rng, n=20_000):
    return sample_points(body, rng, n)


def _eval(fn, pts):
    return np.array(fn(Array3f(pts.T.copy())))


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("hard_only", [True, False])
def test_pruned_equals_plain_below_cutoff_and_bounds_it_above(seed, hard_only):
    rng = np.random.default_rng(seed)
    body = random_tree(rng, int(rng.integers(6, 16)), hard_only=hard_only)
    pts = _points(body, rng)
    f = _eval(body.sdf, pts)
    D = 0.15
    g = _eval(accel.PrunedSDF(body, cutoff=D, min_items=2, leaf_size=1), pts)
    below = f < D
    assert below.any() and (~below).any()
    np.testing.assert_array_equal(g[below], f[below])
    assert np.all(g[~below] >= D)
    assert np.all(g[~below] <= f[~below])
    assert np.array_equal(np.sign(g), np.sign(f))


@pytest.mark.parametrize("seed", range(4))
def test_exact_mode_equals_plain_everywhere(seed):
    rng = np.random.default_rng(100 + seed)
    body = random_tree(rng, 10, hard_only=seed % 2 == 0)
    pts = _points(body, rng)
    np.testing.assert_array_equal(_eval(accel.PrunedSDF(body, min_items=2), pts), _eval(body.sdf, pts))


@pytest.mark.parametrize("seed", range(6))
def test_bound_box_is_a_lower_bound_outside_the_box(seed):
    rng = np.random.default_rng(200 + seed)
    body = random_tree(rng, 8, hard_only=seed % 2 == 0)
    for node in body.walk():
        b = accel.bound_box(node)
        if b is None:
            continue
        lo, hi, alpha, beta = b
        p = rng.uniform(lo - 1.0, hi + 1.0, size=(4000, 3))
        dist = np.linalg.norm(np.maximum(np.maximum(lo - p, p - hi), 0.0), axis=1)
        out = dist > 0
        f = node.sdf(p)
        assert np.all(f[out] >= alpha * dist[out] - beta - 1e-9), node.label()


def test_refresh_follows_parameter_changes(rng):
    balls = [sc.sphere(0.2, center=(x, 0, 0), name=f"b{i}") for i, x in enumerate(np.linspace(-2, 2, 8))]
    body = sc.union(*balls)
    pr = accel.PrunedSDF(body, cutoff=0.1)
    pts = np.array([[3.0, 0.0, 0.0], [0.0, 2.0, 0.0]], dtype=np.float32)
    body.set_params({"b0.center": (3.0, 0.0, 0.0), "b3.center": (0.0, 2.0, 0.0)})
    pr.refresh()
    np.testing.assert_allclose(_eval(pr, pts), [-0.2, -0.2], atol=1e-6)


def test_refresh_keeps_the_variables_of_unchanged_boxes(rng):
    balls = [sc.sphere(0.2, center=(x, 0, 0), name=f"b{i}") for i, x in enumerate(np.linspace(-2, 2, 16))]
    body = sc.union(*balls)
    pr = accel.PrunedSDF(body, cutoff=0.1, leaf_size=2)
    def indices():  # (the last variable: the item buffer, re-uploaded by every refit)
        return [tuple(dr.detail.collect_indices(v)) for v in pr.box_variables()[:-1]]
    before = indices()
    body.set_params({"b0.radius": 0.25})
    pr.refresh()
    after = indices()
    assert len(after) == len(before)
    changed = sum(a != b for a, b in zip(before, after))
    # The boxes on b0's path to the root (and the anchor of its subtree) are new; the rest stay.
    assert 0 < changed < len(before) // 3
    pts = _points(body, rng, 2000)
    np.testing.assert_allclose(np.minimum(_eval(pr, pts), 0.1), np.minimum(body.sdf(pts), 0.1), atol=1e-5)


def test_layout_and_hierarchy_tell_when_a_new_evaluator_would_differ():
    balls = [sc.sphere(0.2, center=(x, 0, 0), name=f"b{i}") for i, x in enumerate(np.linspace(-2, 2, 16))]
    body = sc.union(*balls)
    pr = accel.PrunedSDF(body, cutoff=0.1, leaf_size=2)
    layout = pr.layout()
    assert pr.hierarchy_fits() and accel.PrunedSDF(body, cutoff=0.1, leaf_size=2).layout() == layout
    body.set_params({"b0.radius": 0.25})  # a refit: the same grouping
    pr.refresh()
    assert pr.hierarchy_fits() and pr.layout() == layout
    body.set_params({"b0.center": (2.5, 0.0, 0.0)})  # b0 now sorts last: a new build groups otherwise
    pr.refresh()
    assert not pr.hierarchy_fits()
    assert accel.PrunedSDF(body, cutoff=0.1, leaf_size=2).hierarchy_fits()
    assert accel.PrunedSDF(body, cutoff=0.2, leaf_size=2).layout() != layout  # (the cutoff is a literal)


def test_unbounded_and_unknown_nodes_are_evaluated_not_pruned(rng):
    body = sc.union(sc.plane((0, 0, 1), -1.0), *[sc.box(0.3, center=(x, 0, 0)) for x in range(5)])
    pts = _points(sc.union(*body.children[1:]), rng, 5000)
    g = _eval(accel.PrunedSDF(body, cutoff=0.2), pts)
    f = _eval(body.sdf, pts)
    np.testing.assert_array_equal(g[f < 0.2], f[f < 0.2])


def test_bad_arguments_name_themselves():
    with pytest.raises(ValueError, match="leaf_size"):
        accel.PrunedSDF(sc.sphere(1), leaf_size=0)
    with pytest.raises(ValueError, match="cutoff"):
        accel.PrunedSDF(sc.sphere(1), cutoff=-1)
    with pytest.raises(TypeError, match="body"):
        accel.PrunedSDF("sphere")


def test_box_distance_matches_numpy(rng):
    lo, hi = np.array([-1.0, -0.5, 0.0]), np.array([1.0, 0.5, 2.0])
    p = rng.uniform(-3, 3, size=(1000, 3)).astype(np.float32)
    d = np.array(accel.box_distance(Array3f(p.T.copy()), Array3f(*lo.tolist()), Array3f(*hi.tolist())))
    want = np.linalg.norm(np.maximum(np.maximum(lo - p, p - hi), 0.0), axis=1)
    np.testing.assert_allclose(d, want, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("seed", range(3))
def test_pruned_albedo_matches_plain_near_the_surface(seed):
    rng = np.random.default_rng(300 + seed)
    body = random_tree(rng, 10, hard_only=seed != 1)
    pts = _points(body, rng)
    f = _eval(body.sdf, pts)
    p = Array3f(pts.T.copy())
    d0, c0 = body.sdf_albedo(p)
    d1, c1 = accel.PrunedSDF(body, cutoff=0.1, min_items=2, leaf_size=1).sdf_albedo(p)
    near = np.abs(f) < 0.1
    np.testing.assert_array_equal(np.array(d1)[near], np.array(d0)[near])
    # Albedo differs only where two union items tie exactly (not at random points).
    np.testing.assert_array_equal(np.array(c1)[:, near], np.array(c0)[:, near])


# ---------------------------------------------------------------------------------------------
# Rendering: pruned == unpruned, frozen frames follow parameter edits
# ---------------------------------------------------------------------------------------------

def _camera_for(body):
    lo, hi = body.bounds()
    c, r = 0.5 * (lo + hi), 0.5 * np.linalg.norm(hi - lo)
    return sc.Camera(origin=tuple(c + 3 * r * np.array([0.77, 0.51, 0.38])), target=tuple(c), fov=40)


def _depth(body, prune, res=96, camera=None):
    from sdfcsg.render import mitsuba, render_loaded, scene_dict

    mi = mitsuba()
    d = scene_dict(body, camera=camera or _camera_for(body), resolution=(res, res), spp=1, aov="depth",
                   integrator={"prune": prune, "shading": False})
    return render_loaded(mi.load_dict(d), spp=1, aov="depth")[..., 0]


def _bench():
    import importlib
    import os
    import sys

    sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "benchmarks"))
    return importlib.import_module("bench_perf")


@pytest.mark.parametrize("case", ["random0", "random1", "random2", "spread32"])
def test_pruned_render_equals_unpruned(case, output_dir):
    from sdfcsg.render import save_image

    if case.startswith("random"):
        seed = int(case[-1])
        body = random_tree(np.random.default_rng(seed), 12, hard_only=seed != 1)
        cam = None
    else:  # primitives spread out: most subtrees are pruned for most rays
        body, cam = _bench().make_body(32, seed=3), _bench().CAMERA
    a, b = _depth(body, True, camera=cam), _depth(body, False, camera=cam)
    if not np.array_equal(a > 0, b > 0):
        save_image(f"{output_dir}/accel_{case}_pruned.png", a / max(a.max(), 1e-6), srgb=False)
        save_image(f"{output_dir}/accel_{case}_plain.png", b / max(b.max(), 1e-6), srgb=False)
    assert np.array_equal(a > 0, b > 0)
    both = b > 0
    assert both.sum() > 100
    # Both stop within the relative hit tolerance eps = 1e-4 of the surface.
    np.testing.assert_allclose(a[both], b[both], rtol=2e-4, atol=1e-5)


def test_frozen_frames_follow_parameter_edits():
    import drjit as dr

    from sdfcsg.render import mitsuba, render_frame, scene_dict

    mi = mitsuba()
    body = _bench().make_body(16, seed=5)
    key = f"{_bench().primitive_keys(body)[0]}.center"
    scene = mi.load_dict(scene_dict(body, camera=_bench().CAMERA, resolution=(64, 64), spp=1))
    c0 = sc.program.nodes.to_numpy(body.params()[key])
    frames = []
    for i in range(4):  # the first calls record, later ones replay
        body.set_params({key: tuple(c0 + [0.05 * i, 0.0, 0.0])})
        got = np.array(render_frame(scene, spp=1, seed=i))
        want = np.array(mi.render(scene, spp=1, seed=i))
        np.testing.assert_array_equal(got, want)
        frames.append(got)
        dr.eval()
    assert not np.array_equal(frames[0], frames[3])


def test_pruned_full_image_close_to_unpruned():
    from sdfcsg.render import mitsuba, render_loaded, scene_dict

    mi = mitsuba()
    B = _bench()
    body = B.make_body(32, seed=3)
    imgs = []
    for prune in (True, False):
        d = scene_dict(body, camera=B.CAMERA, resolution=(96, 96), spp=1, lights=[B.LIGHT],
                       integrator={"prune": prune})
        imgs.append(render_loaded(mi.load_dict(d), spp=1))
    diff = np.abs(imgs[0] - imgs[1]).max(axis=2)
    assert imgs[1].mean() > 0.01
    # Shadow and AO marches take other (still safe) steps: penumbrae move by a little.
    assert diff.mean() < 1e-3 and np.mean(diff > 1e-2) < 0.01


def test_pruned_gradients_match_unpruned():
    import drjit as dr

    from sdfcsg.render import mitsuba, param_key, scene_dict

    mi = mitsuba()
    body = _bench().make_body(12, seed=4)
    cam = _camera_for(body)
    key = param_key(f"{_bench().primitive_keys(body)[0]}.center")
    grads = []
    for prune in (True, False):
        scene = mi.load_dict(scene_dict(body, camera=cam, resolution=(48, 48), spp=1, integrator={"prune": prune}))
        params = mi.traverse(scene)
        target = mi.render(scene, spp=1, seed=0)
        params[key] = mi.Vector3f(dr.detach(params[key]))
        dr.enable_grad(params[key])
        params.update()
        img = mi.render(scene, params, spp=1, seed=0)
        dr.backward(dr.mean(dr.square(img - 0.8 * target), axis=None))
        grads.append(np.array(dr.grad(params[key])).ravel())
        dr.disable_grad(params[key])
    assert np.linalg.norm(grads[1]) > 0
    # Equal up to the loss weights: penumbrae of the two renders differ a little (other steps).
    np.testing.assert_allclose(grads[0], grads[1], rtol=2e-2, atol=1e-2 * np.abs(grads[1]).max())


def test_prunes_only_with_a_hierarchy_below_the_root(rng):
    def spheres(n):
        parts = [sc.sphere(0.1, center=tuple(c)) for c in rng.uniform(-1, 1, size=(n, 3))]
        body = parts[0]
        for p in parts[1:]:
            body = body | p
        return body

    assert not accel.PrunedSDF(spheres(accel.LEAF_SIZE)).prunes  # one leaf: nothing to skip per packet
    assert accel.PrunedSDF(spheres(4 * accel.LEAF_SIZE)).prunes
    assert not accel.PrunedSDF(sc.sphere(1.0)).prunes
