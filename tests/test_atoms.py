"""Atom-wise derivatives (sdfcsg.program.atoms): the value of the detached evaluation, the plain tree's
derivative from the atom it selects."""

import drjit as dr
import numpy as np
import pytest
from csg_random import random_tree

import sdfcsg as sc
from sdfcsg.backend import Array3f, Float
from sdfcsg.program import accel, atoms


def _points(body, rng, n=6000):
    """Points around the body, half of them near its surface."""
    lo, hi = body.bounds()
    pad = 0.3 * (hi - lo) + 0.2
    p = rng.uniform(lo - pad, hi + pad, size=(4 * n, 3))
    f = body.sdf(p)
    return np.concatenate([p[:n], p[np.abs(f) < 0.05][:n]]).astype(np.float32)


def _arr(pts):
    return Array3f(pts.T.copy())


def _trees():
    for seed in range(8):
        rng = np.random.default_rng(seed)
        yield seed, random_tree(rng, int(rng.integers(4, 12)), hard_only=seed % 2 == 0), rng


@pytest.mark.parametrize("seed,body,rng", list(_trees()), ids=lambda x: str(x) if isinstance(x, int) else "")
def test_the_selected_atom_gives_the_value(seed, body, rng):
    pts = _points(body, rng)
    p = _arr(pts)
    f = np.array(body.sdf(p))
    d, idx, c = atoms.indexed_eval(body, p, albedo=True)
    np.testing.assert_array_equal(np.array(d), f)
    np.testing.assert_array_equal(np.array(c), np.array(body.sdf_albedo(p)[1]))
    parts = atoms.atoms(body)
    assert len(parts) == atoms.atom_count(body)
    idx = np.array(idx)
    assert idx.min() >= 0 and idx.max() < len(parts)
    # Each lane's atom through its path reproduces the tree's value.
    for i in np.unique(idx):
        sel = idx == i
        v = np.array(atoms.path_eval(*parts[i], _arr(pts[sel]))[0])
        np.testing.assert_allclose(v, f[sel], rtol=0, atol=1e-6)


@pytest.mark.parametrize("seed", range(6))
def test_pruned_index_equals_the_plain_index_below_the_cutoff(seed):
    rng = np.random.default_rng(40 + seed)
    body = random_tree(rng, int(rng.integers(8, 16)), hard_only=seed % 2 == 0)
    pts = _points(body, rng)
    p = _arr(pts)
    D = 0.15
    f, idx, _ = atoms.indexed_eval(body, p)
    g, gidx, _ = accel.PrunedSDF(body, cutoff=D, min_items=2, leaf_size=1).sdf_index(p)
    f, idx, g, gidx = (np.array(x) for x in (f, idx, g, gidx))
    below = f < D
    assert below.any()
    np.testing.assert_array_equal(g[below], f[below])
    # Ties between items may pick another atom of the same value: compare the atoms' values.
    parts = atoms.atoms(body)
    for i in np.unique(gidx[below]):
        sel = below & (gidx == i)
        v = np.array(atoms.path_eval(*parts[i], _arr(pts[sel]))[0])
        np.testing.assert_allclose(v, f[sel], rtol=0, atol=1e-6)
    assert np.mean(gidx[below] == idx[below]) > 0.99


def _grads(fn, body, pts, w):
    """d/d(params) and d/dp of sum(w f(p))."""
    values = body.param_values()
    for v in values:
        dr.enable_grad(v)
    p = _arr(pts)
    dr.enable_grad(p)
    y = fn(p)
    dr.backward(dr.sum(Float(w) * y))
    gp = np.array(dr.grad(p))
    gv = [np.array(dr.grad(v)).ravel() for v in values]
    for v in values:
        dr.disable_grad(v)
    return np.array(dr.detach(y)), gp, np.concatenate(gv)


@pytest.mark.parametrize("seed,body,rng", list(_trees()), ids=lambda x: str(x) if isinstance(x, int) else "")
def test_attached_derivatives_equal_the_plain_tree(seed, body, rng):
    pts = _points(body, rng)
    w = rng.uniform(0.5, 1.5, len(pts)).astype(np.float32)
    y0, gp0, gv0 = _grads(body.sdf, body, pts, w)
    att = atoms.AttachedSDF(body)
    y1, gp1, gv1 = _grads(att, body, pts, w)
    np.testing.assert_array_equal(y1, y0)
    np.testing.assert_allclose(gp1, gp0, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(gv1, gv0, rtol=1e-3, atol=1e-3 * np.abs(gv0).max())


def test_attached_pruned_derivatives_equal_the_plain_tree_near_the_surface(rng):
    body = random_tree(rng, 14, hard_only=True)
    pts = _points(body, rng)
    pts = pts[np.abs(body.sdf(pts)) < 0.1]
    w = rng.uniform(0.5, 1.5, len(pts)).astype(np.float32)
    pr = accel.PrunedSDF(body, cutoff=0.15, min_items=2, leaf_size=2)
    att = atoms.AttachedSDF(body, lambda p, cutoff, albedo: pr.sdf_index(p, cutoff, albedo))
    y0, gp0, gv0 = _grads(body.sdf, body, pts, w)
    y1, gp1, gv1 = _grads(att, body, pts, w)
    np.testing.assert_array_equal(y1, y0)
    np.testing.assert_allclose(gp1, gp0, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(gv1, gv0, rtol=1e-3, atol=1e-3 * np.abs(gv0).max())


def test_only_atoms_with_gradients_run_for_detached_points():
    a, b, c = sc.sphere(0.5, center=(-0.6, 0, 0)), sc.box((0.6, 0.6, 0.6), center=(0.6, 0, 0)), sc.sphere(0.3)
    body = (a | b) - c.translate((0.6, 0.0, 0.0))
    att = atoms.AttachedSDF(body)
    p = _arr(np.array([[-0.9, 0, 0], [0.9, 0.4, 0], [0.6, 0.0, 0.1]], np.float32))
    assert att.wanted(p) == []
    off = body.params()["translate0.offset"]
    dr.enable_grad(off)
    try:
        assert att.wanted(p) == [2]  # the translated sphere, through its path
        y = att(p)
        dr.backward(dr.sum(y))
        # Only the third point sees the subtracted sphere: f = -(|p - o| - r), df/do = (p - o)/|p - o|.
        np.testing.assert_allclose(np.array(dr.grad(off)).ravel(), [0.0, 0.0, 1.0], atol=1e-5)
        dp = Array3f(p)
        dr.enable_grad(dp)
        assert att.wanted(dp) == [0, 1, 2]
    finally:
        dr.disable_grad(off)


def test_attached_albedo_carries_the_derivative_of_a_smooth_blend(rng):
    a = sc.sphere(0.5, center=(-0.3, 0, 0), albedo=(1.0, 0.0, 0.0))
    b = sc.sphere(0.5, center=(0.3, 0, 0), albedo=(0.0, 0.0, 1.0))
    body = sc.union(a, b, k=0.3) - sc.box((0.2, 0.2, 2.0), center=(0.0, 0.6, 0.0))
    pts = np.array([[0.0, 0.45, 0.1], [0.05, -0.4, 0.2], [-0.6, 0.1, 0.0]], np.float32)
    att = atoms.AttachedSDF(body)
    for k, fn in enumerate((body.sdf_albedo, att.sdf_albedo)):
        p = _arr(pts)
        dr.enable_grad(p)
        d, c = fn(p)
        dr.backward(dr.sum(c[0]))
        if k == 0:
            ref = np.array(dr.grad(p)), np.array(dr.detach(c))
        else:
            np.testing.assert_array_equal(np.array(dr.detach(c)), ref[1])
            np.testing.assert_allclose(np.array(dr.grad(p)), ref[0], rtol=1e-5, atol=1e-6)
    assert np.abs(ref[0]).max() > 0.1  # the blend's colour changes across the point


def test_pruned_bounds_carry_no_atom(rng):
    body = random_tree(rng, 16, hard_only=True)
    pts = _points(body, rng)
    D = 0.1
    g, idx, _ = accel.PrunedSDF(body, cutoff=D, min_items=2, leaf_size=1).sdf_index(_arr(pts))
    g, idx = np.array(g), np.array(idx)
    f = body.sdf(pts)
    none = idx == atoms.NO_ATOM
    assert none.any() and (~none).any()
    assert np.all(f[none] >= D - 1e-6) and np.all(g[none] <= f[none] + 1e-6)
    # Elsewhere the index names an atom whose value g is.
    parts = atoms.atoms(body)
    for i in np.unique(idx[~none]):
        sel = idx == i
        np.testing.assert_allclose(np.array(atoms.path_eval(*parts[i], _arr(pts[sel]))[0]), g[sel], atol=1e-6)


@pytest.mark.parametrize("seed,body,rng", list(_trees()), ids=lambda x: str(x) if isinstance(x, int) else "")
def test_atom_bounds_hold_where_the_atom_is_selected(seed, body, rng):
    # accel.atom_bounds: wherever atom i is selected with value v, alpha dist(p, box_i) - beta <=
    # max(v, 0) (the promise the integrator's derivative lanes rest on: a value below r >= 0 puts
    # the point near the box), subtracted atoms included.
    bounds = accel.atom_bounds(body)
    assert len(bounds) == len(atoms.atoms(body))
    assert any(b is not None for b in bounds)
    pts = _points(body, rng)
    d, idx, _ = atoms.indexed_eval(body, _arr(pts))
    d, idx = np.array(d), np.array(idx)
    checked = 0
    for i, b in enumerate(bounds):
        m = idx == i
        if b is None or not m.any():
            continue
        lo, hi, alpha, beta = b
        dist = np.linalg.norm(np.maximum(np.maximum(lo - pts[m], pts[m] - hi), 0.0), axis=1)
        kind = type(atoms.atoms(body)[i][0]).__name__
        assert np.all(alpha * dist - beta <= np.maximum(d[m], 0.0) + 1e-4), f"atom {i}: {kind}"
        checked += int(m.sum())
    assert checked > len(pts) // 4


def test_atom_bounds_of_a_subtracted_atom_are_the_kept_part(rng):
    # The hole's value -f_b is selected only inside the cube, far from the hole's own box too.
    body = sc.box(1.0) - sc.sphere(0.2, center=(0.3, 0.0, 0.0))
    (clo, chi, _, _), (hlo, hhi, _, _) = accel.atom_bounds(body)
    np.testing.assert_allclose(hlo, clo)
    np.testing.assert_allclose(hhi, chi)
    p = _arr(np.array([[-0.45, 0.0, 0.0]], np.float32))  # inside the cube, 0.55 from the hole's centre
    d, idx, _ = atoms.indexed_eval(body, p)
    assert np.array(idx)[0] in (0, 1)
