"""Booleans and modifiers: algebraic properties (hypothesis), smooth-blend bounds, albedo, errors."""

import drjit as dr
import numpy as np
import pytest
from csg_random import random_tree
from hypothesis import given, settings
from hypothesis import strategies as st

import sdfcsg as sc
from sdfcsg.backend import Array3f

PROPS = settings(max_examples=12, derandomize=True, deadline=None)
seeds = st.integers(0, 2**31 - 1)
sizes = st.integers(1, 4)


def tree(seed, n, hard=True):
    return random_tree(np.random.default_rng(seed), n, hard_only=hard)


def points(node, seed, n=4000):
    lo, hi = node.bounds()
    return np.random.default_rng(seed).uniform(lo - 0.3, hi + 0.3, size=(n, 3))


def around(*nodes, seed=0, n=4000):
    los, his = zip(*(nd.bounds() for nd in nodes))
    lo, hi = np.min(los, axis=0), np.max(his, axis=0)
    return np.random.default_rng(seed).uniform(lo - 0.3, hi + 0.3, size=(n, 3))


@PROPS
@given(seeds, seeds, sizes, sizes, st.booleans())
def test_union_commutes(sa, sb, na, nb, hard):
    a, b = tree(sa, na, hard), tree(sb, nb, hard)
    p = around(a, b, seed=sa)
    np.testing.assert_array_equal((a | b).sdf(p), (b | a).sdf(p))
    np.testing.assert_array_equal((a & b).sdf(p), (b & a).sdf(p))
    # The smooth blend is symmetric too (up to rounding).
    np.testing.assert_allclose(sc.union(a, b, k=0.2).sdf(p), sc.union(b, a, k=0.2).sdf(p), atol=1e-12)


@PROPS
@given(seeds, sizes, st.booleans())
def test_self_difference_is_empty(seed, n, hard):
    a = tree(seed, n, hard)
    p = points(a, seed)
    assert np.all((a - a).sdf(p) >= 0)
    np.testing.assert_array_equal((a - a).sdf(p), np.abs(a.sdf(p)))


@PROPS
@given(seeds, sizes, st.booleans())
def test_idempotent(seed, n, hard):
    a = tree(seed, n, hard)
    p = points(a, seed)
    np.testing.assert_array_equal((a & a).sdf(p), a.sdf(p))
    np.testing.assert_array_equal((a | a).sdf(p), a.sdf(p))


@PROPS
@given(seeds, seeds, seeds, sizes)
def test_hard_ops_associate(sa, sb, sc_, n):
    a, b, c = tree(sa, n), tree(sb, n), tree(sc_, n)
    p = around(a, b, c, seed=sb)
    u = (a | b) | c
    np.testing.assert_array_equal(u.sdf(p), (a | (b | c)).sdf(p))
    np.testing.assert_array_equal(u.sdf(p), sc.union(a, b, c).sdf(p))
    i = (a & b) & c
    np.testing.assert_array_equal(i.sdf(p), (a & (b & c)).sdf(p))
    np.testing.assert_array_equal(i.sdf(p), sc.intersection(a, b, c).sdf(p))
    # a - b == a & complement(b): checked through max(a, -b).
    np.testing.assert_array_equal((a - b).sdf(p), np.maximum(a.sdf(p), -b.sdf(p)))


@PROPS
@given(seeds, seeds, st.floats(0.01, 0.5))
def test_smooth_ops_stay_within_k_over_4(sa, sb, k):
    a, b = tree(sa, 2), tree(sb, 2)
    p = around(a, b, seed=sa)
    fa, fb = a.sdf(p), b.sdf(p)
    kf = float(np.float32(k))
    eps = 1e-9
    su = sc.union(a, b, k=k).sdf(p)
    assert np.all(su <= np.minimum(fa, fb) + eps) and np.all(su >= np.minimum(fa, fb) - kf / 4 - eps)
    si = sc.intersection(a, b, k=k).sdf(p)
    assert np.all(si >= np.maximum(fa, fb) - eps) and np.all(si <= np.maximum(fa, fb) + kf / 4 + eps)
    sd = sc.difference(a, b, k=k).sdf(p)
    assert np.all(sd >= np.maximum(fa, -fb) - eps) and np.all(sd <= np.maximum(fa, -fb) + kf / 4 + eps)
    # Far from the blend zone (|fa - fb| >= k) the smooth result is the hard one.
    far = np.abs(fa - fb) >= kf * 1.001
    np.testing.assert_allclose(su[far], np.minimum(fa, fb)[far], atol=1e-12)


@PROPS
@given(seeds, st.integers(3, 5), st.floats(0.05, 0.5))
def test_nary_smooth_union_within_n_minus_1_folds(seed, n, k):
    rng = np.random.default_rng(seed)
    kids = [random_tree(rng, 1) for _ in range(n)]
    p = around(*kids, seed=seed)
    hard = np.min([c.sdf(p) for c in kids], axis=0)
    f = sc.union(*kids, k=k).sdf(p)
    kf = float(np.float32(k))
    assert np.all(f <= hard + 1e-9) and np.all(f >= hard - (n - 1) * kf / 4 - 1e-9)


def test_smooth_union_blends_at_the_seam():
    a, b = sc.sphere(1.0, center=(-0.9, 0, 0)), sc.sphere(1.0, center=(0.9, 0, 0))
    p = np.array([[0.0, 0.0, 0.0]])
    assert sc.union(a, b, k=0.4).sdf(p)[0] == pytest.approx((a | b).sdf(p)[0] - 0.1, abs=1e-6)


def test_round_and_shell_formulas(rng):
    b = sc.box((1.0, 0.6, 0.8))
    p = rng.uniform(-1, 1, size=(2000, 3))
    np.testing.assert_allclose(b.round(0.1).sdf(p), b.sdf(p) - np.float32(0.1), atol=1e-12)
    np.testing.assert_allclose(b.shell(0.1).sdf(p), np.abs(b.sdf(p)) - np.float32(0.1) / 2, atol=1e-12)
    assert b.round(0.0).sdf(p).tolist() == b.sdf(p).tolist()


def test_albedo_follows_the_chosen_surface():
    red = sc.sphere(1.0, center=(-0.8, 0, 0), albedo=(1, 0, 0))
    blue = sc.sphere(1.0, center=(0.8, 0, 0), albedo=(0, 0, 1))
    p = Array3f([-1.9, 1.9, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0])
    _, c = (red | blue).sdf_albedo(p)
    assert np.allclose(np.array(c)[:, :2].T, [[1, 0, 0], [0, 0, 1]])
    # Difference: the cut surface (where b wins) shows b's albedo.
    _, c = (red - blue).sdf_albedo(Array3f(0.1, 0.0, 0.0))
    assert np.allclose(np.array(c).ravel(), [0, 0, 1])
    # Smooth union: an even blend exactly between equal spheres.
    d, c = sc.union(red, blue, k=0.5).sdf_albedo(Array3f(0.0, 0.0, 0.0))
    assert np.allclose(np.array(c).ravel(), [0.5, 0, 0.5], atol=1e-6)
    assert dr.allclose(d, sc.union(red, blue, k=0.5).sdf(Array3f(0.0, 0.0, 0.0)))


def test_hard_booleans_have_no_k_param():
    u = sc.sphere(1.0) | sc.box(1.0)
    assert not u.smooth and u.k() == 0.0 and "union0.k" not in u.params()
    assert "k" not in u.to_dict()
    s = sc.union(sc.sphere(1.0), sc.box(1.0), k=0.25)
    assert s.smooth and s.to_dict()["k"] == 0.25 and "union0.k" in s.params()


def test_boolean_errors():
    with pytest.raises(ValueError, match="at least 2"):
        sc.union(sc.sphere(1.0))
    with pytest.raises(ValueError, match="k"):
        sc.union(sc.sphere(1.0), sc.box(1.0), k=-1.0)
    with pytest.raises(TypeError, match=r"children\[1\]"):
        sc.union(sc.sphere(1.0), "box")
    with pytest.raises(ValueError, match="exactly 2"):
        sc.Difference.build([sc.sphere(1.0)] * 3, {})
    with pytest.raises(ValueError, match="radius"):
        sc.sphere(1.0).round(-0.1)
    with pytest.raises(ValueError, match="thickness"):
        sc.sphere(1.0).shell(0.0)
