"""Every node type: 1-Lipschitz, conservative bounds, AD gradients vs float64 finite differences,
parameter keys, ``set_params``, JSON round trip."""

import json
import sys

import drjit as dr
import numpy as np
import pytest
from csg_random import random_tree
from hypothesis import given, settings
from hypothesis import strategies as st

import sdfcsg as sc
from sdfcsg.backend import Array3f64, Float64
from sdfcsg.program.nodes import REGISTRY, to_numpy
from sdfcsg.program.primitives import Primitive

E = lambda: sc.ellipsoid((0.9, 0.5, 0.3), center=(0.1, 0, 0), name="egg")  # noqa: E731
S = lambda: sc.sphere(0.7, center=(0.2, -0.1, 0.1), name="ball")  # noqa: E731
B = lambda: sc.box((1.0, 0.8, 0.6), center=(-0.2, 0.1, 0.0), name="brick")  # noqa: E731

#: One or more example trees per node type (the id's prefix before "/" is the type name).
EXAMPLES = {
    "sphere": S,
    "box": B,
    "rounded_box": lambda: sc.rounded_box((1.0, 0.7, 0.8), radius=0.15, center=(0.1, 0, -0.1)),
    "cylinder": lambda: sc.cylinder(0.4, 1.1, center=(0, 0.1, 0)),
    "capsule": lambda: sc.capsule((-0.3, 0, -0.2), (0.4, 0.1, 0.3), radius=0.25),
    "torus": lambda: sc.torus(0.7, 0.2, center=(0, 0, 0.1)),
    "cone": lambda: sc.cone(0.5, 1.0, center=(0, 0, 0.1)),
    "cone/frustum": lambda: sc.cone(0.6, 0.9, top_radius=0.25),
    "ellipsoid": E,
    "plane": lambda: sc.plane((0.3, -0.5, 1.0), offset=0.2, center=(0.1, 0, 0)),
    "plane/axis": lambda: sc.plane((0, 0, -1.0), offset=0.3, center=(0.1, 0, 0.2)),
    "union": lambda: S() | B(),
    "union/smooth": lambda: sc.union(S(), B(), k=0.3),
    "union/smooth_ellipsoid": lambda: sc.union(E(), sc.sphere(0.3, center=(0.9, 0, 0)), k=0.5),
    "union/three": lambda: sc.union(S(), B(), sc.torus(0.8, 0.1)),
    # Three equal spheres: the folded smooth union sinks by 0.39 k, more than one fold's k/4.
    "union/smooth_three": lambda: sc.union(*[sc.sphere(0.7, center=(0.1, 0, 0)) for _ in range(3)], k=0.4),
    "intersection": lambda: S() & B(),
    "intersection/smooth": lambda: sc.intersection(S(), B(), k=0.3),
    "difference": lambda: B() - S(),
    "difference/smooth": lambda: sc.difference(B(), S(), k=0.3),
    "round": lambda: B().round(0.1),
    "round/ellipsoid": lambda: E().round(0.3),
    "shell": lambda: S().shell(0.1),
    "shell/ellipsoid": lambda: E().shell(0.2),
    "translate": lambda: S().translate((0.3, -0.2, 0.5)),
    "rotate": lambda: sc.cone(0.6, 0.9, top_radius=0.25).rotate(35.0, axis=(1, 1, 0)),
    "scale": lambda: sc.capsule(radius=0.3).scale(1.7),
    "scale/round_ellipsoid": lambda: E().round(0.2).scale(0.6),
    "mirror": lambda: sc.rounded_box((1.0, 0.5, 0.7), radius=0.1, center=(0.4, 0, 0)).mirror((1, 1, 0)),
}
#: A primitive type without a hand-written example gets one from its defaults, off the origin, so a
#: new primitive is checked here without an edit to this file.
for _type, _cls in REGISTRY.items():
    if issubclass(_cls, Primitive) and not any(k.split("/")[0] == _type for k in EXAMPLES):
        EXAMPLES[_type] = lambda cls=_cls: cls(center=(0.1, -0.05, 0.08))
IDS = sorted(EXAMPLES)


def test_every_node_type_has_an_example():
    assert {k.split("/")[0] for k in EXAMPLES} == set(REGISTRY)


def box_points(lo, hi, n, rng):
    return rng.uniform(lo, hi, size=(n, 3))


def sample_box(node, margin=0.6):
    lo, hi = node.bounds()
    lo, hi = np.maximum(lo, -3.0), np.minimum(hi, 3.0)   # planes are unbounded
    return lo - margin, hi + margin


# ---------------------------------------------------------------------------------------------
# Lipschitz and bounds
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("key", IDS)
def test_lipschitz(key, rng):
    node = EXAMPLES[key]()
    lo, hi = sample_box(node)
    a = box_points(lo, hi, 20000, rng)
    scale = np.where(rng.random(20000) < 0.5, 1e-3, 0.5)[:, None]   # near and far pairs
    b = a + rng.normal(size=a.shape) * scale
    lhs = np.abs(node.sdf(a) - node.sdf(b))
    rhs = np.linalg.norm(a - b, axis=1) * (1 + 1e-4) + 1e-12
    assert np.all(lhs <= rhs), f"{key}: Lipschitz ratio {np.max(lhs / np.linalg.norm(a - b, axis=1)):.6f}"


@pytest.mark.parametrize("seed", range(8))
def test_lipschitz_random_smooth_trees(seed):
    rng = np.random.default_rng(100 + seed)
    node = random_tree(rng, 5, hard_only=False)
    lo, hi = sample_box(node)
    a = box_points(lo, hi, 20000, rng)
    b = a + rng.normal(size=a.shape) * np.where(rng.random(20000) < 0.5, 1e-3, 0.5)[:, None]
    lhs = np.abs(node.sdf(a) - node.sdf(b))
    assert np.all(lhs <= np.linalg.norm(a - b, axis=1) * (1 + 1e-4) + 1e-12), node.to_dict()


@pytest.mark.parametrize("key", IDS)
def test_bounds_conservative(key, rng):
    node = EXAMPLES[key]()
    lo, hi = node.bounds()
    slo, shi = sample_box(node, margin=1.5)
    pts = box_points(slo, shi, 100_000, rng)
    outside = np.any((pts < lo) | (pts > hi), axis=1)
    assert outside.mean() > 0.2 or np.all(np.isinf(lo)), "the sample should reach outside"
    f = node.sdf(pts)
    assert np.all(f[outside] >= 0), f"{key}: {np.sum(f[outside] < 0)} points with f < 0 outside bounds"
    assert np.any(f < 0), f"{key}: the sample should reach inside"


@pytest.mark.parametrize("seed", range(8))
def test_bounds_conservative_random_smooth_trees(seed):
    rng = np.random.default_rng(seed)
    node = random_tree(rng, 4, hard_only=False)
    lo, hi = node.bounds()
    pad = 0.5 * (hi - lo)
    pts = box_points(lo - pad, hi + pad, 50_000, rng)
    outside = np.any((pts < lo) | (pts > hi), axis=1)
    assert np.all(node.sdf(pts)[outside] >= 0), node.to_dict()


# ---------------------------------------------------------------------------------------------
# Gradients
# ---------------------------------------------------------------------------------------------

def _scalar_components(node):
    """(key, component or None) of every parameter."""
    out = []
    for k, v in node.params().items():
        out += [(k, None)] if isinstance(v, sc.program.nodes.Float) else [(k, i) for i in range(3)]
    return out


def fd_param(node, key, comp, pts, h):
    """d f / d param at pts by float64 differences (central; one-sided at a bound such as 0)."""
    value0 = to_numpy(node.params()[key])

    def at(d):
        v = value0 + d if comp is None else value0 + d * np.eye(3)[comp]
        node.set_params({key: v})
        # The step as float32 holds it (a plane normal is stored normalized, f does not change).
        stored = np.float32(v).astype(np.float64)
        return (float(stored) if comp is None else stored[comp]), node.sdf(pts)

    x0 = value0 if comp is None else value0[comp]
    rules = node.node_keys()[key.rpartition(".")[0]].constraints.get(key.rpartition(".")[2], {})
    try:
        if rules.get("nonnegative") and x0 - h < 0:
            raise ValueError
        (xp, fp), (xm, fm) = at(h), at(-h)
        g = (fp - fm) / (xp - xm)
    except ValueError:
        # Second-order one-sided difference (float32 keeps x0 + 2h = 2 (x0 + h) when x0 = 0).
        (x1, f1), (x2, f2) = at(h), at(2 * h)
        assert x0 == 0 and x2 == 2 * x1
        g = (4 * f1 - f2 - 3 * _f_at(node, key, value0, pts)) / (2 * x1)
    node.set_params({key: value0})
    return g


def _f_at(node, key, value, pts):
    node.set_params({key: value})
    return node.sdf(pts)


def stable_fd(fds, tol=1e-4):
    """Points where FD at several step sizes agree (away from kinks)."""
    return np.all([np.abs(f - fds[-1]) <= tol * (1 + np.abs(fds[-1])) for f in fds[:-1]], axis=0)


def grad_points(node, rng, n=400):
    lo, hi = sample_box(node, margin=0.3)
    return box_points(lo, hi, n, rng)


@pytest.mark.parametrize("key", IDS)
def test_param_gradients_match_fd(key, rng):
    node = EXAMPLES[key]()
    pts = grad_points(node, rng)
    p = Array3f64(np.ascontiguousarray(pts.T))
    checked = 0
    for pkey, comp in _scalar_components(node):
        fds = [fd_param(node, pkey, comp, pts, h) for h in (1e-3, 5e-4, 2.5e-4)]
        ok, fd1 = stable_fd(fds), fds[-1]
        assert ok.mean() > 0.8, f"{key}/{pkey}: FD unstable on {1 - ok.mean():.2f} of the points"
        var = node.params()[pkey]
        # Forward mode, per point.
        dr.enable_grad(var)
        f = node.sdf(p)
        if comp is None:
            dr.set_grad(var, 1.0)
        else:
            dr.set_grad(var, [float(i == comp) for i in range(3)])
        dr.forward_to(f, flags=dr.ADFlag.Default | dr.ADFlag.AllowNoGrad)
        g_fwd = np.array(dr.grad(f), dtype=np.float64)
        dr.disable_grad(var)
        assert np.all(np.isfinite(g_fwd)), f"{key}/{pkey}: NaN forward gradient"
        np.testing.assert_allclose(g_fwd[ok], fd1[ok], rtol=1e-3, atol=1e-4, err_msg=f"{key}/{pkey}[{comp}] fwd")
        # Reverse mode, of a weighted sum over the stable points.
        dr.enable_grad(var)
        w = rng.uniform(0.5, 1.5, size=len(pts)) * ok
        f = node.sdf(p)
        dr.backward(dr.sum(f * Float64(w)), flags=dr.ADFlag.Default | dr.ADFlag.AllowNoGrad)
        g = np.array(dr.grad(var), dtype=np.float64).reshape(-1)
        dr.disable_grad(var)
        g_rev = g[0] if comp is None else g[comp]
        expect = float(np.sum(w * fd1))
        assert abs(g_rev - expect) <= 1e-3 * (abs(expect) + np.sum(w)) , f"{key}/{pkey}[{comp}] rev {g_rev} vs {expect}"
        checked += 1
    assert checked == len(_scalar_components(node)) > 0


def fd_point(node, pts, h):
    g = np.empty_like(pts)
    for i in range(3):
        e = np.zeros(3)
        e[i] = h
        g[:, i] = (node.sdf(pts + e) - node.sdf(pts - e)) / (2 * h)
    return g


@pytest.mark.parametrize("key", IDS)
def test_point_gradients_match_fd(key, rng):
    node = EXAMPLES[key]()
    pts = grad_points(node, rng, n=2000)
    fds = [fd_point(node, pts, h) for h in (2e-5, 1e-5, 5e-6)]
    ok, g1 = np.all(stable_fd(fds, tol=1e-5), axis=1), fds[-1]
    assert ok.mean() > 0.8
    p = Array3f64(np.ascontiguousarray(pts.T))
    dr.enable_grad(p)
    f = node.sdf(p)
    dr.backward(f)
    g = np.array(dr.grad(p), dtype=np.float64).T
    assert np.all(np.isfinite(g))
    np.testing.assert_allclose(g[ok], g1[ok], rtol=1e-4, atol=1e-6)
    if node.exact and type(node).__name__ in ("Sphere", "Box", "Cylinder", "Torus", "Cone", "Capsule"):
        # Exact SDFs have unit gradients (away from the medial axis, which FD stability skips).
        np.testing.assert_allclose(np.linalg.norm(g[ok], axis=1), 1.0, atol=1e-5)


@pytest.mark.parametrize("key", IDS)
def test_no_nan_gradients_at_centres(key):
    """Centres of primitives and the origin: safe_norm keeps every gradient finite."""
    node = EXAMPLES[key]()
    centres = [to_numpy(v) for k, v in node.params().items() if k.endswith(".center")]
    pts = np.array(centres + [np.zeros(3), [0.0, 0.0, 0.3]])
    p = Array3f64(np.ascontiguousarray(pts.T))
    params = node.params()
    dr.enable_grad(p, *params.values())
    f = node.sdf(p)
    dr.backward(dr.sum(f))
    for k, v in {"p": p, **params}.items():
        assert np.all(np.isfinite(np.array(dr.grad(v)))), f"{key}: NaN gradient of {k}"
    dr.disable_grad(p, *params.values())


def test_float32_points_give_float32_gradients(rng):
    node = EXAMPLES["union/smooth"]()
    r = node.params()["ball.radius"]
    dr.enable_grad(r)
    pts = grad_points(node, rng).astype(np.float32)
    f = node.sdf(sc.program.nodes.Array3f(pts.T.copy()))
    assert isinstance(f, sc.program.nodes.Float)
    dr.backward(dr.sum(f))
    assert np.isfinite(dr.grad(r)[0]) and dr.grad(r)[0] != 0


# ---------------------------------------------------------------------------------------------
# Parameters
# ---------------------------------------------------------------------------------------------

def test_param_keys_named_and_unnamed():
    body = sc.union(sc.sphere(1.0, name="ball"), sc.box(1.0), sc.box(0.5).translate((1, 0, 0)), k=0.1)
    assert set(body.params()) == {
        "ball.radius", "ball.center", "ball.albedo",
        "box0.size", "box0.center", "box0.albedo", "box1.size", "box1.center", "box1.albedo",
        "translate0.offset", "union0.k"}


def test_unnamed_keys_skip_taken_names():
    body = sc.sphere(1.0, name="sphere0") | sc.sphere(2.0)
    keys = body.node_keys()
    assert keys["sphere0"].name == "sphere0" and keys["sphere1"].value("radius") == 2.0


def test_duplicate_names_raise():
    body = sc.sphere(1.0, name="x") | sc.box(1.0, name="x")
    with pytest.raises(ValueError, match="'x'"):
        body.params()


def test_shared_node_is_one_key_set():
    c = sc.sphere(1.0, name="c")
    body = c | c.translate((1, 0, 0))
    assert sorted(body.params()) == ["c.albedo", "c.center", "c.radius", "translate0.offset"]


def test_kept_walk_and_keys_follow_copies_and_renames():
    # walk() and node_keys() are kept with the node: a copy with new children (hard_version) walks
    # its own tree, the original keeps its own, and a renamed node changes the keys.
    from sdfcsg.compare import hard_version

    a, b = sc.sphere(1.0, name="a"), sc.box(1.0)
    body = sc.union(a, sc.union(b, sc.cylinder(0.5, 1.0), k=0.1))
    before = list(body.walk())
    hard = hard_version(body)
    assert hard is not body and list(hard.walk())[0] is hard
    assert [n.type_name for n in hard.walk()] == [n.type_name for n in before]
    assert not any(getattr(n, "smooth", False) for n in hard.walk())
    assert list(body.walk()) == before and before[2].smooth
    keys = body.node_keys()
    keys.pop("a")  # the caller's copy
    assert body.node_keys()["a"] is a
    a.name = "ball"
    assert "ball.radius" in body.params() and "a.radius" not in body.params()
    assert list(body.params()) == list(body.params())  # the same order from the kept keys


def test_kept_walk_leaves_nodes_free_without_the_cycle_collector():
    # What a node keeps of its tree must not hold the node itself: nodes (and the Dr.Jit
    # variables and per-body caches that go with them) are freed when the last reference goes.
    import gc
    import weakref

    body = sc.sphere(1.0, name="a") | sc.box(1.0)
    list(body.walk()), body.params(), body.node_keys()
    ref = weakref.ref(body)
    was = gc.isenabled()
    gc.disable()
    try:
        del body
        assert ref() is None
    finally:
        if was:
            gc.enable()


def test_nodes_are_immutable_but_renameable():
    # Renders keep what they derive from a node: changing an attribute (Rotate.axis, children,
    # smooth, ...) would leave them stale. Every node type in the registry, every public attribute.
    covered = set()
    for make in EXAMPLES.values():
        for node in make().walk():
            covered.add(node.type_name)
            attrs = [a for a in vars(node) if not a.startswith("_")]
            assert "children" in attrs and ("axis" in attrs or not isinstance(node, (sc.Rotate, sc.Mirror)))
            for attr in attrs:
                if attr == "name":
                    continue
                old = vars(node).get(attr)
                with pytest.raises(AttributeError, match="build a new node"):
                    setattr(node, attr, getattr(node, attr, None))
                with pytest.raises(AttributeError):
                    delattr(node, attr)
                assert vars(node).get(attr) is old
            node.name = "renamed"
            assert node.name == "renamed" and node.node_keys()["renamed"] is node
            with pytest.raises(ValueError, match="name"):
                node.name = "a.b"
            assert node.name == "renamed"
    assert covered == set(REGISTRY)


def test_rotated_render_cannot_go_stale():
    rot = sc.box((1.0, 0.3, 0.2)).rotate(30.0, axis=(0, 0, 1))
    before = rot.sdf(np.array([[0.4, 0.1, 0.0]]))
    with pytest.raises(AttributeError):
        rot.axis = np.array([1.0, 0.0, 0.0])
    np.testing.assert_array_equal(rot.sdf(np.array([[0.4, 0.1, 0.0]])), before)


@pytest.mark.parametrize("name", ["", "a.b", 3])
def test_bad_names(name):
    with pytest.raises(ValueError, match="name"):
        sc.sphere(1.0, name=name)


def test_set_params_changes_f(rng):
    body = sc.sphere(1.0, name="ball").translate((0.5, 0, 0))
    body.set_params({"ball.radius": 2.0, "translate0.offset": (0, 1, 0)})
    pts = rng.normal(size=(100, 3))
    np.testing.assert_allclose(body.sdf(pts), np.linalg.norm(pts - [0, 1, 0], axis=1) - 2.0, atol=1e-6)


@pytest.mark.parametrize("values,err,match", [
    ({"ball.radius": -1.0}, ValueError, "ball.radius"),
    ({"ball.radius": float("inf")}, ValueError, "ball.radius"),
    ({"ball.center": (1, 2)}, ValueError, "ball.center"),
    ({"ball.albedo": (0.5, 1.5, 0)}, ValueError, "ball.albedo"),
    ({"ball.radius": "2"}, TypeError, "ball.radius"),
    ({"ball.nope": 1.0}, KeyError, "ball.nope"),
    ({"scale0.factor": 0.0}, ValueError, "scale0.factor"),
    ({"union0.k": -0.1}, ValueError, "union0.k"),
    ({"round0.radius": -0.1}, ValueError, "round0.radius"),
    ({"brick.size": (1, -1, 1)}, ValueError, "brick.size"),
    # What float32 cannot hold, by the constructors' rules.
    ({"ball.radius": 1e-46}, ValueError, "ball.radius"),
    ({"ball.radius": 1e-30}, ValueError, "ball.radius"),
    ({"ball.radius": 1e30}, ValueError, "ball.radius"),
    ({"ball.radius": 10 ** 400}, ValueError, "ball.radius"),
    ({"union0.k": 1e-46}, ValueError, "union0.k"),
    ({"scale0.factor": 1e-30}, ValueError, "scale0.factor"),
    ({"scale0.factor": 1e18, "ball.radius": 2.0}, ValueError, "scale0.factor"),  # beyond MAX_LENGTH
    ({"ball.radius": 1e18}, ValueError, "scale0.factor"),  # the same, from below the scale
    ({"brick.center": (0, 1e30, 0)}, ValueError, "brick.center"),
])
def test_set_params_validates_all_or_nothing(values, err, match):
    body = sc.union(sc.sphere(1.0, name="ball").scale(1.2), B(), k=0.2).round(0.05)
    before = {k: to_numpy(v) for k, v in body.params().items()}
    with pytest.raises(err, match=match):
        # A good value first: it must not be applied either.
        body.set_params({"ball.radius": 0.5, "brick.center": (1, 1, 1), **values})
    after = {k: to_numpy(v) for k, v in body.params().items()}
    assert before.keys() == after.keys()
    for k in before:
        np.testing.assert_array_equal(before[k], after[k], err_msg=k)


@pytest.mark.parametrize("make,bad,good,match", [
    (lambda: sc.torus(1.0, 0.3, name="t"), {"t.minor_radius": 1.2},
     {"t.minor_radius": 1.2, "t.major_radius": 1.5}, r"t\.minor_radius"),
    (lambda: sc.torus(1.0, 0.3, name="t"), {"t.major_radius": 0.2},
     {"t.major_radius": 0.2, "t.minor_radius": 0.1}, r"t\.minor_radius"),
    (lambda: sc.rounded_box(1.0, radius=0.2, name="t"), {"t.radius": 0.6},
     {"t.radius": 0.6, "t.size": 1.5}, r"t\.radius"),
    (lambda: sc.rounded_box(1.0, radius=0.2, name="t"), {"t.size": (1.0, 0.3, 1.0)},
     {"t.size": (1.0, 0.3, 1.0), "t.radius": 0.1}, r"t\.radius"),
])
def test_set_params_checks_cross_parameter_rules(make, bad, good, match):
    node = make()
    before = {k: to_numpy(v) for k, v in node.params().items()}
    with pytest.raises(ValueError, match=match):
        node.set_params(bad)
    for k, v in node.params().items():
        np.testing.assert_array_equal(to_numpy(v), before[k], err_msg=k)
    node.set_params(good)   # changed together, the rule holds
    for k, v in good.items():
        np.testing.assert_allclose(to_numpy(node.params()[k]), v, rtol=1e-6)


def test_set_params_takes_a_dict():
    body = S()
    with pytest.raises(TypeError, match="values: expected a dict"):
        body.set_params([("ball.radius", 0.5)])
    with pytest.raises(TypeError, match="values: keys"):
        body.set_params({("ball", "radius"): 0.5})


def test_set_params_holds_the_params_lock():
    # Renderers hold PARAMS_LOCK while reading parameters: set_params from another thread waits.
    import threading

    body = S()
    done = threading.Event()
    with sc.program.nodes.PARAMS_LOCK:
        t = threading.Thread(target=lambda: (body.set_params({"ball.radius": 0.5}), done.set()))
        t.start()
        assert not done.wait(0.2)
        assert to_numpy(body.params()["ball.radius"]) == pytest.approx(0.7)
    t.join(10)
    assert done.is_set() and to_numpy(body.params()["ball.radius"]) == 0.5


def test_empty_points_give_an_empty_result():
    body = S() | B()
    for dtype in (np.float32, np.float64):
        out = body.sdf(np.zeros((0, 3), dtype=dtype))
        assert out.shape == (0,) and out.dtype == dtype
    assert body.sdf(np.zeros((0, 3), dtype=np.int64)).dtype == np.float64


def test_no_exact_mesh_error_names_the_key():
    # The key in the tree (as in body.params()), not the bare type name.
    body = sc.union(B(), sc.union(S(), sc.torus(0.8, 0.1), k=0.1))
    with pytest.raises(sc.NoExactMeshError, match="'union1'") as info:
        body.to_manifold()
    assert info.value.node is body.children[1]
    assert "union1.k" in body.params()


def test_set_params_keeps_attached_variables():
    body = S()
    r = sc.program.nodes.Float(0.9)
    dr.enable_grad(r)
    body.set_params({"ball.radius": r})
    f = body.sdf(sc.program.nodes.Array3f(0.2, -0.1, 0.1))   # at the centre: f = -r
    dr.backward(f)
    assert dr.grad(r)[0] == pytest.approx(-1.0)


def test_cached_reads_and_bounds_follow_every_kind_of_parameter_change():
    from sdfcsg.program import accel

    body = S() | B()
    ball = body.children[0]
    assert np.allclose(ball.bounds()[0], [-0.5, -0.8, -0.6])
    body.set_params({"ball.center": (1.0, 0.0, 0.0)})  # a new variable
    assert np.allclose(ball.bounds()[0], [0.3, -0.7, -0.7])
    c = body.params()["ball.center"]
    c.x[0] = 2.0  # an in-place write (keeps the variable index when nothing else holds it)
    assert np.allclose(ball.bounds()[0], [1.3, -0.7, -0.7])
    assert np.allclose(to_numpy(c), [2.0, 0.0, 0.0])
    c.x += 1.0  # a new variable for one component
    assert np.allclose(to_numpy(c), [3.0, 0.0, 0.0])
    # Alternating values: freed variable indices are recycled, the reads must still follow.
    for i in range(20):
        body.set_params({"ball.radius": 0.5 + 0.1 * (i % 3)})
        assert ball.bounds()[1][0] == pytest.approx(3.0 + 0.5 + 0.1 * (i % 3))
    body.set_params({"ball.radius": 0.7})
    assert np.allclose(accel.bound_box(ball)[0], [2.3, -0.7, -0.7])
    lo, _ = ball.bounds()
    lo += 100.0  # callers get copies: the cache is not changed through them
    assert np.allclose(ball.bounds()[0], [2.3, -0.7, -0.7])
    assert np.allclose(body.bounds()[1], [3.7, 0.7, 0.7])
    values, by_key = body.param_values(), list(body.params().values())
    assert len(values) == len(by_key) and all(a is b for a, b in zip(values, by_key))
    assert not body.grad_enabled()
    dr.enable_grad(body.params()["brick.size"])
    assert body.grad_enabled()


# ---------------------------------------------------------------------------------------------
# JSON round trip
# ---------------------------------------------------------------------------------------------

def from_dict(d):
    d = dict(d)
    cls = REGISTRY[d.pop("type")]
    children = [from_dict(c) for c in d.pop("children", [])]
    if "child" in d:
        children = [from_dict(d.pop("child"))]
    return cls.build(children, d)


@pytest.mark.parametrize("key", IDS)
def test_json_round_trip(key, rng):
    node = EXAMPLES[key]()
    back = from_dict(json.loads(json.dumps(node.to_dict())))
    assert back.to_dict() == node.to_dict()
    assert set(back.params()) == set(node.params())
    pts = grad_points(node, rng, n=1000)
    np.testing.assert_array_equal(back.sdf(pts), node.sdf(pts))


@settings(max_examples=15, derandomize=True, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(1, 6), st.booleans())
def test_json_round_trip_random_trees(seed, n, hard):
    node = random_tree(np.random.default_rng(seed), n, hard_only=hard)
    back = from_dict(json.loads(json.dumps(node.to_dict())))
    assert back.to_dict() == node.to_dict()
    pts = grad_points(node, np.random.default_rng(seed), n=1000)
    np.testing.assert_array_equal(back.sdf(pts), node.sdf(pts))


# ---------------------------------------------------------------------------------------------
# Deep trees
# ---------------------------------------------------------------------------------------------

def test_chained_operators_give_one_nary_boolean():
    parts = [sc.sphere(0.1, center=(0.01 * i, 0, 0)) for i in range(1000)]
    b = parts[0]
    for s in parts[1:]:
        b = b | s
    assert isinstance(b, sc.Union) and list(b.children) == parts and b.depth() == 2
    assert b.bounds()[1][0] == pytest.approx(10.09, rel=1e-6)
    c = parts[0]
    for s in parts[1:4]:
        c = c & s
    assert isinstance(c, sc.Intersection) and list(c.children) == parts[:4]
    # The same solid and albedo as the nested tree, the same parameter keys.
    few = [sc.sphere(0.5, center=(0.3 * i, 0, 0), albedo=(0.1 * i, 0, 0)) for i in range(4)]
    flat = few[0] | few[1] | few[2] | few[3]
    nested = sc.union(sc.union(sc.union(few[0], few[1]), few[2]), few[3])
    p = Array3f64(np.linspace(-1, 2, 50), np.zeros(50), np.zeros(50))
    for a, b2 in zip(flat.sdf_albedo(p), nested.sdf_albedo(p)):
        np.testing.assert_array_equal(np.array(a), np.array(b2))
    assert list(flat.params()) == list(nested.params())


def test_operators_keep_shared_named_and_smooth_operands_whole():
    s = [sc.sphere(0.2, center=(0.3 * i, 0, 0)) for i in range(4)]
    pair = s[0] | s[1]
    moved = pair.translate((0, 1, 0))        # pair is now in a tree: it stays one node
    body = pair | moved
    assert body.children == (pair, moved) and list(pair.children) == s[:2]
    named = sc.union(s[0], s[1], name="pair")
    assert (named | s[2]).children == (named, s[2])
    smooth = sc.union(s[0], s[1], k=0.1)
    assert (smooth | s[2]).children == (smooth, s[2])
    assert (s[2] | (s[0] | s[1])).children == (s[2], s[0], s[1])   # right operand too
    assert ((s[0] | s[1]) - s[2]).children[0].children == (s[0], s[1])


def test_deep_trees_evaluate_serialize_and_mesh():
    # Beyond Python's default recursion limit (1000 frames), within MAX_DEPTH.
    body = sc.box(1.0)
    for i in range(400):
        body = body - sc.sphere(0.01, center=(5, 5, float(i)))
    np.testing.assert_allclose(body.sdf(np.array([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0]])), [-0.5, 1.5])
    chain = sc.sphere(0.5, name="ball")
    for _ in range(900):
        chain = chain.translate((1e-3, 0, 0))
    assert chain.depth() == 901
    d = chain.to_dict()
    assert d["offset"] == pytest.approx([1e-3, 0, 0])
    lo, hi = chain.bounds()
    assert lo[0] == pytest.approx(0.4, abs=1e-4) and hi[0] == pytest.approx(1.4, abs=1e-4)
    assert chain.to_manifold(16).volume() > 0.4
    assert len(chain.params()) == 903 and "901 deep" in repr(chain)
    limit = sys.getrecursionlimit()
    with sc.program.nodes.deep_tree(chain):
        assert sys.getrecursionlimit() > 900 * 3
        json.dumps(chain.to_dict())   # an upper layer's own walk
    assert sys.getrecursionlimit() == limit


def test_too_deep_trees_are_refused_by_depth():
    chain = sc.sphere(0.5)
    for _ in range(sc.program.nodes.MAX_DEPTH - 1):
        chain = chain.translate((0, 0, 1e-3))
    assert chain.depth() == sc.program.nodes.MAX_DEPTH
    assert chain.bounds()[1][2] == pytest.approx(0.5 + 1e-3 * (sc.program.nodes.MAX_DEPTH - 1), rel=1e-4)
    with pytest.raises(ValueError, match=f"children: the tree would be {sc.program.nodes.MAX_DEPTH + 1} nodes deep"):
        chain.translate((0, 0, 1e-3))
    with pytest.raises(ValueError, match="MAX_DEPTH"):
        chain | sc.box(1.0).translate((0, 0, 1)) - chain


# ---------------------------------------------------------------------------------------------
# copy()
# ---------------------------------------------------------------------------------------------

def _copy_example():
    shared = sc.sphere(0.4, center=(0.2, 0.0, 0.1), name="ball")
    return shared, sc.union(shared.translate((0.5, 0.0, 0.0)), shared.rotate(30.0, (0, 1, 0)),
                            sc.box(0.5, name="brick") - sc.cylinder(0.2, 2.0).scale(1.1), k=0.1)


def test_own_params_are_the_node_s_own_and_a_new_dict():
    ball = sc.sphere(0.7, name="ball")
    body = (ball - sc.box(0.5, name="cut")).translate((1, 0, 0), name="moved")
    assert sorted(ball.own_params()) == ["albedo", "center", "radius"]
    assert sorted(body.own_params()) == ["offset"]
    own = ball.own_params()
    own.clear()  # a copy: the node keeps its parameters
    assert sorted(ball.own_params()) == ["albedo", "center", "radius"]
    assert float(to_numpy(ball.own_params()["radius"])) == pytest.approx(0.7)


def test_copy_has_the_same_structure_and_values(rng):
    _, body = _copy_example()
    twin = body.copy()
    assert twin is not body and type(twin) is type(body)
    assert twin.to_dict() == body.to_dict()
    assert list(twin.params()) == list(body.params())
    pts = rng.uniform(-1.5, 1.5, (300, 3))
    np.testing.assert_array_equal(twin.sdf(pts), body.sdf(pts))
    np.testing.assert_array_equal(twin.sdf(pts.astype(np.float32)), body.sdf(pts.astype(np.float32)))


def test_copy_keeps_shared_subtrees_shared_and_new():
    shared, body = _copy_example()
    twin = body.copy()
    a, b = twin.children[0].child, twin.children[1].child
    assert a is b and a is not shared
    assert len(list(twin.walk())) == len(list(body.walk()))
    assert not {id(n) for n in twin.walk()} & {id(n) for n in body.walk()}


def test_copy_has_independent_parameters():
    _, body = _copy_example()
    twin = body.copy()
    assert all(twin.params()[k] is not v for k, v in body.params().items())
    twin.set_params({"ball.radius": 0.3, "brick.center": (0.1, 0.2, 0.3)})
    assert to_numpy(body.params()["ball.radius"]) == pytest.approx(0.4)
    assert to_numpy(body.params()["brick.center"]).tolist() == [0.0, 0.0, 0.0]
    body.set_params({"translate0.offset": (0.0, 1.0, 0.0)})
    assert to_numpy(twin.params()["translate0.offset"]).tolist() == [0.5, 0.0, 0.0]


def test_copy_replaces_parameters_as_set_params_checks_them():
    _, body = _copy_example()
    other = body.copy({"ball.radius": 0.25})
    assert to_numpy(other.params()["ball.radius"]) == pytest.approx(0.25)
    assert to_numpy(body.params()["ball.radius"]) == pytest.approx(0.4)
    with pytest.raises(ValueError, match="ball.radius"):
        body.copy({"ball.radius": -1.0})
    with pytest.raises(KeyError):
        body.copy({"nothing.radius": 1.0})


def test_copy_detaches_gradients_and_chains_like_the_original():
    body = sc.sphere(0.5, name="a") | sc.box(0.4, center=(0.6, 0, 0))
    r = body.params()["a.radius"]
    dr.enable_grad(r)
    twin = body.copy()
    assert not dr.grad_enabled(twin.params()["a.radius"])
    c = sc.sphere(0.2, center=(0, 0.6, 0))
    # An unnamed hard union of no tree stays flattened by | as the original is.
    assert (twin | c).to_dict() == (body | c).to_dict()


def test_copy_of_a_deep_tree():
    chain = sc.sphere(0.5)
    for _ in range(300):
        chain = chain.translate((0.0, 0.0, 1e-3))
    twin = chain.copy()
    assert twin.depth() == chain.depth() == 301
    np.testing.assert_array_equal(twin.sdf(np.zeros((1, 3))), chain.sdf(np.zeros((1, 3))))
