"""The structure-independent evaluator with spatial pruning (sdfcsg.program.tape_grid): the
inlined evaluator's values, albedo and atom indices below the margin, a lower bound of at least
the margin elsewhere, one kernel whatever the tree.

Bodies: unions of random trees (tests/csg_random.py) spread apart, so that the grid's cells hold
few of them and most points see dropped items. Values are compared with test_tape's tolerance
(ULPS float32 ulps of the scene's scale); the bounds to a float32 ulp of it.
"""

import numpy as np
import pytest
from csg_random import random_primitive, random_tree, sample_points
from test_tape import _assert_albedo, _assert_close, _assert_gradients, _kernels, _p

import sdfcsg as sc
from sdfcsg.backend import Array3f, Float
from sdfcsg.program import atoms
from sdfcsg.program.program import PlainProgram, SDFProgram
from sdfcsg.program.tape_grid import GridTapeProgram, LeveledTapeProgram

EPS32 = float(np.finfo(np.float32).eps)


def spread(rng, parts: int, hard_only: bool = True, size: float = 6.0) -> sc.Node:
    """A hard union of ``parts`` random trees and primitives moved to random places in a cube of
    side ``size`` (nested unions: the items are flattened)."""
    kids = []
    for _ in range(parts):
        if rng.random() < 0.4:
            kid = random_primitive(rng)
        else:
            kid = random_tree(rng, int(rng.integers(2, 6)), hard_only=hard_only)
        kids.append(kid.translate(tuple(rng.uniform(-0.5, 0.5, 3) * size)))
    body = kids[0]
    for k in kids[1:]:
        body = body | k if rng.random() < 0.5 else k | body
    return body


def _check_contract(prog, body, pts):
    """Exact (value, albedo, atom index) where ``f < margin``; ``margin <= g <= f`` elsewhere."""
    m = prog.margin
    p = _p(pts)
    f = np.array(body.distance(p))
    g = np.array(prog(p))
    below = f < m
    assert below.any() and (~below).any()
    _assert_close(g[below], f[below], pts)
    tol = EPS32 * max(1.0, float(np.max(np.abs(pts))))
    assert np.all(g[~below] >= m - tol)
    assert np.all(g[~below] <= f[~below] + tol)
    assert np.array_equal(np.sign(g), np.sign(f))
    d, c = prog.sdf_albedo(p)
    d0, c0 = body.sdf_albedo(p)
    _assert_close(np.array(d), g, pts)
    _assert_albedo(np.array(c)[:, below], np.array(c0)[:, below])
    gi, i, c1 = prog.sdf_index(p, albedo=True)
    g0, i0, _ = atoms.indexed_eval(body, p)
    _assert_close(np.array(gi), g, pts)
    np.testing.assert_array_equal(np.array(i)[below], np.array(i0)[below])
    # Where g is the dropped items' bound (below no kept item), the index says so.
    i, bound = np.array(i), np.array(gi) < f - tol
    assert np.all(i[bound] == atoms.NO_ATOM)
    _assert_albedo(np.array(c1)[:, below], np.array(c0)[:, below])
    return g, f


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("hard_only", [True, False])
def test_exact_below_the_margin_and_a_lower_bound_above(seed, hard_only):
    rng = np.random.default_rng(seed)
    body = spread(rng, int(rng.integers(4, 24)), hard_only=hard_only)
    pts = sample_points(body, rng, 20_000)
    prog = GridTapeProgram(body, margin=float(rng.uniform(0.05, 0.4)))
    assert isinstance(prog, SDFProgram) and prog.cutoff == prog.margin and prog.prunes
    assert prog.cells > 1 and prog.instructions < prog.cells * len(prog.tape)  # (it prunes)
    g, f = _check_contract(prog, body, pts)
    assert np.mean(g < f) > 0.05  # (many points see the bound: the checks above can fail)


def test_a_large_margin_coarsens_the_grid_within_the_pair_budget():
    # A margin of many cells would put every item in most cells (the buffers and the binning
    # grow with the pairs): larger cells instead, the same contract.
    rng = np.random.default_rng(7)
    body = spread(rng, 20)
    pts = sample_points(body, rng, 20_000)
    free = GridTapeProgram(body, margin=1.5)
    capped = GridTapeProgram(body, margin=1.5, max_pairs=200)
    assert capped.cells < free.cells and capped.instructions < free.instructions
    _check_contract(capped, body, pts)


@pytest.mark.parametrize("seed", range(3))
def test_other_roots_and_unboxed_items(seed):
    rng = np.random.default_rng(50 + seed)
    a, b = spread(rng, 6), spread(rng, 5, hard_only=False)
    plane = sc.plane((0.0, 0.0, 1.0), offset=-2.0)
    # (the plane: an unboxed item, in every cell and outside the grid)
    bodies = [a - b, sc.union(a, b, k=0.3), a.translate((0.3, 0.0, 0.0)), a | plane]
    for body in bodies:
        pts = sample_points(body, rng, 8000, clip=6.0)
        _check_contract(GridTapeProgram(body, margin=0.2), body, pts)


def test_items_sharing_a_subtree_store_its_parameters_once():
    part = sc.box((0.5, 0.3, 0.4), name="part") - sc.sphere(0.25, name="hole")
    body = sc.union(part, part.translate((3.0, 0.0, 0.0)), part.rotate(90.0).translate((0.0, 3.0, 0.0)), name="top")
    prog = GridTapeProgram(body, margin=0.2)
    assert len(prog.items) == 3 and sorted(prog.offsets()) == sorted(body.params())
    assert len(prog.tape.nodes) == 6  # (the box, the sphere, their difference, two translations, the rotation)
    _check_contract(prog, body, sample_points(body, np.random.default_rng(9), 8000))


def test_points_far_outside_the_grid_get_a_bound():
    rng = np.random.default_rng(7)
    body = spread(rng, 10)
    prog = GridTapeProgram(body, margin=0.1)
    far = rng.normal(size=(2000, 3))
    far = (far / np.linalg.norm(far, axis=1, keepdims=True) * rng.uniform(8, 100, (2000, 1))).astype(np.float32)
    f, g = body.sdf(far), np.array(prog(_p(far)))
    assert np.all(g >= 0.1) and np.all(g <= f + 1e-4 * np.abs(f))
    assert np.median(g / f) > 0.5  # (a useful bound: the march leaps towards the body)


def test_a_new_structure_and_new_parameters_run_the_same_kernel():
    rng = np.random.default_rng(11)
    first = spread(rng, 40, hard_only=False)
    second = spread(rng, 9) - sc.sphere(1.0)  # another root, other types, other size
    pts = sample_points(first, rng, 3000)[:3000]
    prog = GridTapeProgram(first, margin=0.2)
    runs = {"distance": lambda: prog(_p(pts)), "albedo": lambda: prog.sdf_albedo(_p(pts)),
            "index": lambda: prog.sdf_index(_p(pts))[:2]}
    h1 = {k: _kernels(f)[0] for k, f in runs.items()}
    cells, instr = prog.cells, prog.instructions
    prog.rebuild(second)
    assert (prog.cells, prog.instructions) != (cells, instr)
    for k, f in runs.items():
        h2, hits = _kernels(f)
        assert h1[k] and h2 == h1[k] and all(hits), k
    _check_contract(prog, second, sample_points(second, rng, 8000))
    # set_params moves an item far away: refresh bins it where it is now, with the same kernel.
    moved = second.children[0].children[0]
    key = next(k for k, n in second.node_keys().items() if n is moved)
    second.set_params({f"{key}.offset": (9.0, -9.0, 9.0)})
    prog.refresh()
    h3, hits = _kernels(runs["distance"])
    assert h3 == h1["distance"] and all(hits)
    _check_contract(prog, second, sample_points(second, rng, 8000))
    # The inlined kernels of the two structures differ (the check can fail).
    assert _kernels(lambda: first.distance(_p(pts)))[0] != _kernels(lambda: second.distance(_p(pts)))[0]


@pytest.mark.parametrize("seed", range(2))
def test_gradients_equal_the_inlined_ones_near_the_surface(seed):
    rng = np.random.default_rng(200 + seed)
    body = spread(rng, 8, hard_only=seed == 0)
    pts = sample_points(body, rng, 6000)
    prog = GridTapeProgram(body, margin=0.3)
    pts = pts[body.sdf(pts) < 0.25]  # (below the margin: the atom and its value are exact there)
    _assert_gradients(prog, body, pts)


def test_the_tracer_takes_the_program():
    from sdfcsg.tracer import trace

    rng = np.random.default_rng(21)
    body = spread(rng, 30, hard_only=False)
    n = 4000
    o = np.tile([0.0, -9.0, 0.0], (n, 1)) + rng.uniform(-3.5, 3.5, (n, 3)) * [1, 0, 1]
    O = Array3f(o.T.astype(np.float32).copy())
    D = Array3f(np.tile([[0.0], [1.0], [0.0]], (1, n)).astype(np.float32))
    want_t, want_hit = trace.first_hit(PlainProgram(body), O, D, Float(0.0), Float(20.0))
    t, hit = trace.first_hit(GridTapeProgram(body), O, D, Float(0.0), Float(20.0))
    want_hit = np.array(want_hit)
    assert 200 < want_hit.sum() < n - 200
    np.testing.assert_array_equal(np.array(hit), want_hit)
    # Both stop on the surface, within the march's tolerance (eps t, eps = 1e-4), not at the same
    # step: the march takes other steps where the bound is below the exact value.
    t = np.array(t)[want_hit]
    on = body.sdf(o[want_hit] + t[:, None] * [0.0, 1.0, 0.0])
    assert np.all(np.abs(on) <= 2e-4 * t)
    np.testing.assert_allclose(t, np.array(want_t)[want_hit], rtol=2e-3)


def test_bad_arguments_are_refused_by_name():
    with pytest.raises(ValueError, match="margin"):
        GridTapeProgram(sc.sphere(1.0), margin=0.0)
    with pytest.raises(TypeError, match="sdfcsg node"):
        GridTapeProgram("sphere")
    with pytest.raises(TypeError, match="Array3f"):
        GridTapeProgram(sc.sphere(1.0))(sc.backend.Array3f64(0, 0, 0))


# ---------------------------------------------------------------------------------------------
# Several margins in one program, chosen per point by the call's cutoff (LeveledTapeProgram)
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("seed", range(3))
def test_leveled_values_are_exact_below_each_points_cutoff(seed):
    rng = np.random.default_rng(300 + seed)
    body = spread(rng, 16, hard_only=seed != 1)
    pts = sample_points(body, rng, 20_000)
    prog = LeveledTapeProgram(body, margins=(0.05, 0.15, 0.4))
    p = _p(pts)
    f = np.array(body.distance(p))
    c = rng.uniform(0.0, 0.5, len(pts)).astype(np.float32)
    m = np.minimum(c, 0.4)
    tol = EPS32 * max(1.0, float(np.max(np.abs(pts))))
    for g, idx, alb in (prog.sdf_index(p, Float(c), albedo=True), (prog(p), None, None)):
        g = np.array(g)
        cut = m if idx is not None else np.full_like(m, 0.4)  # (no cutoff: the largest margin)
        below = f < cut
        assert below.any() and (~below).any()
        _assert_close(g[below], f[below], pts)
        assert np.all(g[~below] >= cut[~below] - tol) and np.all(g[~below] <= f[~below] + tol)
        if idx is not None:
            g0, i0, _ = atoms.indexed_eval(body, p)
            assert np.array_equal(np.array(idx)[below], np.array(i0)[below])
            _assert_albedo(np.array(alb)[:, below], np.array(body.sdf_albedo(p)[1])[:, below])
    # Small cutoffs run the cells of the small margin: fewer instructions than the largest's.
    assert prog.levels[0].instructions < prog.levels[-1].instructions


def test_leveled_programs_run_one_kernel_for_any_tree_and_margins():
    rng = np.random.default_rng(12)
    first = spread(rng, 20)
    pts = sample_points(first, rng, 3000)[:3000]
    prog = LeveledTapeProgram(first, margins=(0.05, 0.2, 0.5))
    c = Float(rng.uniform(0.0, 0.6, len(pts)).astype(np.float32))
    h1, _ = _kernels(lambda: prog(_p(pts), c))
    other = LeveledTapeProgram(spread(rng, 7) - sc.sphere(1.0), margins=(0.1, 0.3))
    h2, hits = _kernels(lambda: other(_p(pts), c))
    assert h1 and h2 == h1 and all(hits)


def test_leveled_margins_are_checked():
    body = sc.sphere(1.0) | sc.box(0.5, center=(2.0, 0.0, 0.0))
    for bad in ((), (0.1, 0.05), (0.1, -1.0), (0.1, 0.2, 0.3, 0.4)):
        with pytest.raises(ValueError, match="margins"):
            LeveledTapeProgram(body, margins=bad)
