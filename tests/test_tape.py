"""The structure-independent evaluator (sdfcsg.program.tape): the inlined evaluator's values,
albedo, atom indices and gradients, from one kernel per kind whatever the tree.

Tolerance of values: the tape runs the nodes' own float32 formulas in the same order as the
inlined kernel, so the values agree to :data:`ULPS` float32 ulps of the scene's scale (the
largest coordinate or distance involved, about 2-4 here); in practice they are equal bit for bit.
"""

import drjit as dr
import numpy as np
import pytest
from csg_random import random_tree, sample_points
from kernel_history import jit_kernels

import sdfcsg as sc
from sdfcsg.backend import Array3f
from sdfcsg.program import atoms, tape
from sdfcsg.program.nodes import MAX_DEPTH, REGISTRY
from sdfcsg.program.primitives import Primitive
from sdfcsg.program.program import SDFProgram
from sdfcsg.program.tape import TapeProgram, UnsupportedNodeError
from sdfcsg.program.transforms import Transform

ULPS = 4
EPS32 = float(np.finfo(np.float32).eps)


def _points(body, rng, n=4000):
    return sample_points(body, rng, n, clip=3.0)


def _p(pts):
    return Array3f(pts.T.copy())


def _assert_close(got, ref, pts):
    scale = max(1.0, float(np.max(np.abs(pts))), float(np.max(np.abs(ref))))
    np.testing.assert_allclose(got, ref, rtol=0, atol=ULPS * EPS32 * scale)


def _assert_albedo(got, ref):
    got = np.array(got)
    np.testing.assert_allclose(got, np.broadcast_to(np.array(ref), got.shape), rtol=0, atol=ULPS * EPS32)


def _examples():
    """One node of every registered type (hard and smooth booleans both), over two primitives."""
    a = sc.box((0.8, 0.6, 0.5), center=(0.1, -0.05, 0.0), albedo=(0.9, 0.1, 0.1))
    b = sc.sphere(0.45, center=(0.3, 0.2, 0.1), albedo=(0.1, 0.2, 0.9))
    out = {}
    for name, cls in sorted(REGISTRY.items()):
        if issubclass(cls, Primitive):
            out[name] = cls(center=(0.05, -0.1, 0.08), albedo=(0.3, 0.6, 0.2))
        elif name in tape.BOOLEANS:
            out[name] = cls(a, b)
            out[f"smooth {name}"] = cls(a, b, k=0.2)
        elif name == "translate":
            out[name] = a.translate((0.2, -0.3, 0.1))
        elif name == "rotate":
            out[name] = a.rotate(37.0, axis=(0.3, -0.5, 0.8))
        elif name == "scale":
            out[name] = a.scale(1.3)
        elif name == "mirror":
            out[name] = (a | b).mirror((0.6, 0.0, -0.8))
        elif name == "round":
            out[name] = a.round(0.1)
        elif name == "shell":
            out[name] = a.shell(0.1)
        else:
            raise AssertionError(f"test_tape: no example of the registered node type {name!r}; add one here")
    return out


def _assert_gradients(prog, body, pts) -> tuple[dict, dict]:
    """The gradients of ``sum(prog.attached()(pts))`` are those of the inlined evaluator's sum,
    for every parameter, and not all zero; returns ``body.params()`` and the gradients."""
    params = body.params()
    for v in params.values():
        dr.enable_grad(v)
    dr.backward(dr.sum(prog.attached()(_p(pts))))
    got = {k: np.array(dr.grad(v), dtype=np.float64).ravel() for k, v in params.items()}
    for v in params.values():
        dr.clear_grad(v)
    dr.backward(dr.sum(body.distance(_p(pts))))
    ref = {k: np.array(dr.grad(v), dtype=np.float64).ravel() for k, v in params.items()}
    scale = max(1.0, max(float(np.max(np.abs(g))) for g in ref.values()))
    for k in params:
        np.testing.assert_allclose(got[k], ref[k], rtol=1e-5, atol=1e-5 * scale, err_msg=k)
    assert any(np.any(g != 0) for g in got.values())
    return params, got


EXAMPLES = _examples()


@pytest.mark.parametrize("name", sorted(EXAMPLES))
def test_every_registered_type_gives_the_inlined_values_and_albedo(name):
    body = EXAMPLES[name]
    pts = _points(body, np.random.default_rng(3))
    prog = TapeProgram(body)
    _assert_close(np.array(prog(_p(pts))), np.array(body.distance(_p(pts))), pts)
    d, c = prog.sdf_albedo(_p(pts))
    d0, c0 = body.sdf_albedo(_p(pts))
    _assert_close(np.array(d), np.array(d0), pts)
    _assert_albedo(c, c0)


@pytest.mark.parametrize("seed", range(8))
@pytest.mark.parametrize("hard_only", [True, False])
def test_random_trees_give_the_inlined_values_albedo_and_atoms(seed, hard_only):
    rng = np.random.default_rng(seed)
    body = random_tree(rng, int(rng.integers(2, 14)), hard_only=hard_only)
    pts = _points(body, rng)
    prog = TapeProgram(body)
    assert isinstance(prog, SDFProgram)
    ref = np.array(body.distance(_p(pts)))
    _assert_close(np.array(prog(_p(pts))), ref, pts)
    _assert_close(np.array(body.sdf(pts)), ref, pts)  # (the numpy entry point: the same values)
    d, c = prog.sdf_albedo(_p(pts))
    d0, c0 = body.sdf_albedo(_p(pts))
    _assert_close(np.array(d), np.array(d0), pts)
    _assert_albedo(c, c0)
    g, i, c1 = prog.sdf_index(_p(pts), albedo=True)
    g0, i0, _ = atoms.indexed_eval(body, _p(pts))
    _assert_close(np.array(g), np.array(g0), pts)
    np.testing.assert_array_equal(np.array(i), np.array(i0))
    _assert_albedo(c1, c0)


def test_a_shared_subtree_is_evaluated_twice_and_stored_once():
    part = sc.sphere(0.4, center=(0.2, 0.0, 0.0), name="part")
    body = sc.union(part, part.rotate(90.0), part.mirror((1, 0, 0)), name="top")
    prog = TapeProgram(body)
    assert len(prog.tape.nodes) == 4
    assert sorted(prog.offsets()) == sorted(body.params())
    pts = _points(body, np.random.default_rng(5))
    _assert_close(np.array(prog(_p(pts))), np.array(body.distance(_p(pts))), pts)


def _kernels(f):
    """The hashes of the JIT kernels that running ``f`` launched (Dr.Jit's kernel history), and
    whether each was a kernel cache hit."""
    dr.eval()
    _, h = jit_kernels(lambda: dr.eval(f()))
    return [k["hash"] for k in h], [bool(k["cache_hit"]) for k in h]


@pytest.mark.parametrize("kind", ["distance", "albedo", "index"])
def test_a_new_structure_runs_the_same_kernel(kind):
    run = {"distance": lambda prog, p: prog(p),
           "albedo": lambda prog, p: prog.sdf_albedo(p),
           "index": lambda prog, p: prog.sdf_index(p)[:2]}[kind]
    rng = np.random.default_rng(11)
    first = random_tree(rng, 5, hard_only=False)
    second = random_tree(rng, 12, hard_only=False)  # another shape, other types, other size
    pts = _points(first, rng, 2000)[:2000]
    prog = TapeProgram(first)
    prog2 = TapeProgram(second)
    assert prog.tape.ops.tolist() != prog2.tape.ops.tolist()
    h1, _ = _kernels(lambda: run(prog, _p(pts)))
    h2, hits = _kernels(lambda: run(prog2, _p(pts)))
    assert h1 and h2 == h1 and all(hits)
    # An edit of the same program: a primitive added, nodes re-parented.
    edited = sc.union(second.children[0], first, sc.cylinder(0.3, 0.8, center=(0.1, 0.2, 0.3)).translate((0.1, 0, 0)))
    prog2.rebuild(edited)
    h3, hits = _kernels(lambda: run(prog2, _p(pts)))
    assert h3 == h1 and all(hits)
    _assert_close(np.array(prog2(_p(pts))), np.array(edited.distance(_p(pts))), pts)
    # The inlined kernels of the two structures differ (the check can fail).
    assert _kernels(lambda: first.distance(_p(pts)))[0] != _kernels(lambda: edited.distance(_p(pts)))[0]


def test_refresh_follows_set_params_without_a_new_kernel():
    body = sc.union(sc.sphere(0.5, name="ball"), sc.box(0.6, center=(0.4, 0, 0), name="cube").rotate(20, name="turn"))
    prog = TapeProgram(body)
    pts = _points(body, np.random.default_rng(2))
    before = np.array(prog(_p(pts)))
    body.set_params({"ball.radius": 0.7, "turn.angle": -35.0, "cube.center": (0.3, 0.1, 0.0)})
    np.testing.assert_array_equal(np.array(prog(_p(pts))), before)  # the buffer holds the old values
    h1, _ = _kernels(lambda: prog(_p(pts)))
    prog.refresh()
    h2, hits = _kernels(lambda: prog(_p(pts)))
    assert h1 and h2 == h1 and all(hits)
    after = np.array(prog(_p(pts)))
    _assert_close(after, np.array(body.distance(_p(pts))), pts)
    assert np.max(np.abs(after - before)) > 0.1


@pytest.mark.parametrize("seed", range(4))
def test_gradients_equal_the_inlined_ones_and_finite_differences(seed):
    rng = np.random.default_rng(100 + seed)
    body = random_tree(rng, int(rng.integers(3, 9)), hard_only=seed % 2 == 0)
    pts = _points(body, rng, 3000)
    prog = TapeProgram(body)
    params, got = _assert_gradients(prog, body, pts)
    # Finite differences of the tape's own values (set_params + refresh), central, on the scalar
    # parameters: the sum over points is smooth but for the few points at a kink.
    base = {k: float(np.asarray(dr.detach(v)).ravel()[0]) for k, v in params.items() if dr.width(v) == 1
            and isinstance(v, sc.backend.Float) and not k.endswith(".albedo")}
    for k, x in list(base.items())[:6]:
        h = 0.05 if k.endswith(".angle") else 2e-3  # (degrees; lengths)
        vals = []
        for s in (1, -1):
            body.set_params({k: x + s * h})
            prog.refresh()
            vals.append(float(np.sum(np.array(prog(_p(pts)), dtype=np.float64))))
        body.set_params({k: x})
        fd = (vals[0] - vals[1]) / (2 * h)
        assert abs(fd - got[k][0]) <= 2e-2 * max(1.0, abs(got[k][0])), (k, fd, got[k][0])


def test_trees_as_deep_as_max_depth():
    pts = np.random.default_rng(4).uniform(-1.5, 1.5, size=(500, 3)).astype(np.float32)
    chain = sc.sphere(0.5, center=(-0.1, 0, 0))
    for _ in range(MAX_DEPTH - 1):
        chain = chain.translate((1e-4, 0.0, 0.0))  # maps: a point stack MAX_DEPTH deep
    nested = sc.sphere(0.3)
    for i in range(MAX_DEPTH - 1):  # named: no flattening, a value stack MAX_DEPTH deep
        nested = sc.union(sc.sphere(0.3, center=(float(np.sin(i)), float(np.cos(i)), 0.0)), nested, name=f"u{i}")
    for body in (chain, nested):
        assert body.depth() == MAX_DEPTH
        prog = TapeProgram(body)
        _assert_close(np.array(prog(_p(pts))), body.sdf(pts), pts)


def test_unsupported_types_and_points_are_refused_by_name():
    class Twist(Transform):
        type_name = "twist"

        def child_point(self, p):
            return p

        def _own_fields(self):
            return {}

    with pytest.raises(UnsupportedNodeError, match="'twist'") as e:
        TapeProgram(sc.union(sc.sphere(1.0), Twist(sc.box(1.0))))
    assert isinstance(e.value.node, Twist)
    with pytest.raises(TypeError, match="Array3f"):
        TapeProgram(sc.sphere(1.0))(sc.backend.Array3f64(0, 0, 0))
    with pytest.raises(TypeError, match="sdfcsg node"):
        TapeProgram("sphere")


def test_the_tracer_takes_the_program():
    from sdfcsg.backend import Float
    from sdfcsg.program.program import PlainProgram
    from sdfcsg.tracer import trace

    rng = np.random.default_rng(21)
    body = random_tree(rng, 7, hard_only=False)
    o = np.tile([0.0, -5.0, 0.0], (300, 1)) + rng.uniform(-1.2, 1.2, (300, 3)) * [1, 0, 1]
    O = Array3f(o.T.astype(np.float32).copy())
    D = Array3f(np.tile([[0.0], [1.0], [0.0]], (1, 300)).astype(np.float32))
    want_t, want_hit = trace.first_hit(PlainProgram(body), O, D, Float(0.0), Float(20.0))
    t, hit = trace.first_hit(TapeProgram(body), O, D, Float(0.0), Float(20.0))
    want_hit = np.array(want_hit)
    assert 20 < want_hit.sum() < 300
    np.testing.assert_array_equal(np.array(hit), want_hit)
    np.testing.assert_allclose(np.array(t)[want_hit], np.array(want_t)[want_hit], rtol=0, atol=1e-5)
