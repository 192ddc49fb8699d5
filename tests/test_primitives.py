"""Primitive SDFs equal the true distance, checked against fine meshes (``to_manifold(256)``)."""

import math

import numpy as np
import pytest
import trimesh
from csg_random import inside_by_ray_parity, mesh_arrays

import sdfcsg as sc
from sdfcsg.backend import Array3f, Float
from sdfcsg.program.constraints import clamp_params
from sdfcsg.program.primitives import Primitive

SEGMENTS = 256
#: Deepest point of a tessellated curved surface below the true one, in chord sags
#: r(1 - cos(pi/n)): 1 for the facets of a cylinder/cone side, measured 2.69 for sphere triangles.
SAG_FACTOR = 3.0
N_POINTS = 1500

PRIMS = {
    "sphere": lambda: sc.sphere(0.8, center=(0.1, -0.2, 0.3)),
    "box": lambda: sc.box((1.2, 0.6, 0.9), center=(-0.1, 0.2, 0.0)),
    "rounded_box": lambda: sc.rounded_box((1.2, 0.8, 0.6), radius=0.2, center=(0.0, 0.1, -0.1)),
    "cylinder": lambda: sc.cylinder(0.5, 1.4, center=(0.2, 0.0, 0.1)),
    "capsule": lambda: sc.capsule((-0.4, 0.1, -0.3), (0.5, -0.2, 0.4), radius=0.3, center=(0.0, 0.0, 0.1)),
    "torus": lambda: sc.torus(0.8, 0.25, center=(0.0, 0.1, 0.0)),
    "cone": lambda: sc.cone(0.6, 1.2, center=(0.0, 0.0, 0.2)),
    "frustum": lambda: sc.cone(0.7, 1.0, top_radius=0.3, center=(0.1, 0.0, 0.0)),
    "inverted_frustum": lambda: sc.cone(0.2, 0.8, top_radius=0.6),
    # (large: the sample boxes of sample_around hold a fair share of inside points)
    "octahedron": lambda: sc.octahedron(2.0, center=(0.1, -0.2, 0.3)),
}

#: Largest radius of curvature's circle (sets the tessellation error).
CURVE_RADIUS = {"sphere": 0.8, "box": 0.0, "rounded_box": 0.2, "cylinder": 0.5, "capsule": 0.3,
                "torus": 1.05, "cone": 0.6, "frustum": 0.7, "inverted_frustum": 0.6, "octahedron": 0.0}


#: Every registered primitive type (new ones are covered by the tests over it).
REGISTERED = sorted(t for t, c in sc.REGISTRY.items() if issubclass(c, Primitive))


def sample_around(node, rng, n=N_POINTS, pad=0.4):
    """Half the points in the bounds box, half in a box ``pad`` larger."""
    lo, hi = node.bounds()
    return np.concatenate([rng.uniform(lo, hi, size=(n // 2, 3)),
                           rng.uniform(lo - pad, hi + pad, size=(n - n // 2, 3))])


def mesh_distance(node, pts):
    """(unsigned distance to the fine mesh, inside flag by ray parity) of points."""
    verts, faces = mesh_arrays(node.to_manifold(SEGMENTS))
    mesh = trimesh.Trimesh(verts, faces, process=False)
    _, dist, _ = trimesh.proximity.closest_point(mesh, pts)
    inside = inside_by_ray_parity(verts, faces, pts[:, :2], pts[:, 2:3]).reshape(-1)
    return dist, inside


def tolerance(kind):
    return SAG_FACTOR * CURVE_RADIUS[kind] * (1 - math.cos(math.pi / SEGMENTS)) + 2e-5


@pytest.mark.parametrize("kind", sorted(PRIMS))
def test_exact_distance(kind, rng):
    node = PRIMS[kind]()
    assert node.exact
    pts = sample_around(node, rng)
    f = node.sdf(pts)
    dist, inside = mesh_distance(node, pts)
    tol = tolerance(kind)
    assert 0.1 < inside.mean() < 0.9, "sample points should be both inside and outside"
    err = np.abs(np.abs(f) - dist)
    assert err.max() <= tol, f"{kind}: |f| off the mesh distance by {err.max():.2e} > {tol:.2e}"
    far = dist > tol
    assert np.all((f[far] < 0) == inside[far]), f"{kind}: wrong sign"


def test_float32_matches_float64(rng):
    for kind, make in PRIMS.items():
        node = make()
        pts = sample_around(node, rng, n=500)
        np.testing.assert_allclose(node.sdf(pts.astype(np.float32)), node.sdf(pts), atol=2e-6, err_msg=kind)


@pytest.mark.parametrize("radii", [(1.0, 0.5, 0.25), (0.6, 0.6, 0.9), (0.3, 0.8, 0.5)])
def test_ellipsoid_is_a_bound(radii, rng):
    node = sc.ellipsoid(radii, center=(0.1, 0.0, -0.1))
    assert not node.exact
    pts = sample_around(node, rng)
    f = node.sdf(pts)
    dist, inside = mesh_distance(node, pts)
    tol = SAG_FACTOR * max(radii) * (1 - math.cos(math.pi / SEGMENTS)) + 2e-5
    assert np.all(np.abs(f) <= dist + tol)
    far = dist > tol
    assert np.all((f[far] < 0) == inside[far])
    # Not a trivial bound: on average it is a fair share of the distance.
    assert np.mean(np.abs(f[far]) / dist[far]) > 0.5 * min(radii) / max(radii)


@pytest.mark.parametrize("normal,offset", [((0, 0, 1), 0.0), ((1, -2, 0.5), 0.3), ((0, -1, 0), -0.2)])
def test_plane_analytic(normal, offset, rng):
    c = np.array([0.2, -0.1, 0.4])
    node = sc.plane(normal, offset, center=tuple(c))
    pts = rng.uniform(-3, 3, size=(2000, 3))
    n = np.asarray(normal, float) / np.linalg.norm(normal)
    # Parameters are stored in float32: 1e-6 covers their rounding.
    np.testing.assert_allclose(node.sdf(pts), (pts - c) @ n - offset, atol=1e-6)
    # The mesh stand-in (a big cube) agrees in sign near the origin.
    verts, faces = mesh_arrays(node.to_manifold())
    inside = inside_by_ray_parity(verts, faces, pts[:, :2], pts[:, 2:3]).reshape(-1)
    f = node.sdf(pts)
    far = np.abs(f) > 1e-5
    assert np.all((f[far] < 0) == inside[far])


def test_sphere_distance_analytic(rng):
    node = sc.sphere(1.3, center=(0.5, 0.0, -0.5))
    pts = rng.normal(size=(1000, 3)) * 2
    np.testing.assert_allclose(node.sdf(pts), np.linalg.norm(pts - [0.5, 0, -0.5], axis=1) - 1.3, atol=1e-6)


@pytest.mark.parametrize("make,param", [
    (lambda: sc.sphere(-1.0), "radius"),
    (lambda: sc.box((1, 0, 1)), "size"),
    (lambda: sc.rounded_box(1.0, radius=0.6), "radius"),
    (lambda: sc.cylinder(0.5, float("nan")), "height"),
    (lambda: sc.torus(0.5, 0.7), "minor_radius"),
    (lambda: sc.cone(0.5, 1.0, top_radius=-0.1), "top_radius"),
    (lambda: sc.ellipsoid((1, 1)), "radii"),
    (lambda: sc.plane((0, 0, 0)), "normal"),
    (lambda: sc.sphere(1.0, center=(0, 0)), "center"),
    (lambda: sc.sphere(1.0, albedo=(2, 0, 0)), "albedo"),
    (lambda: sc.sphere("1"), "radius"),
    (lambda: sc.octahedron(0.0), "radius"),
    (lambda: sc.octahedron((1, 1, 1)), "radius"),
])
def test_bad_parameters_are_named(make, param):
    with pytest.raises((ValueError, TypeError), match=param):
        make()


def test_unknown_parameter():
    with pytest.raises(TypeError, match="radius2"):
        sc.Sphere(radius2=1.0)


@pytest.mark.parametrize("name", sorted(PRIMS))
def test_parameter_derivatives_on_the_surface(name):
    """d f / d parameter at points on the surface itself (where the renderer's implicit step takes
    it) matches central differences. A distance written as the length of a closest-point
    difference has no defined direction there (rounding noise): the cone's side gave 0.23-0.83
    instead of 0.86, and the fits' gradients with it."""
    import drjit as dr

    from sdfcsg.backend import Array3f, Float
    from sdfcsg.tracer import trace

    node = PRIMS[name]()
    rng = np.random.default_rng(3)
    n = 2000
    lo, hi = node.bounds()
    c = 0.5 * (np.asarray(lo) + np.asarray(hi))
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o = c - 4.0 * d + rng.uniform(-0.2, 0.2, size=(n, 3))
    O, D = Array3f(o.T.astype(np.float32)), Array3f(d.T.astype(np.float32))
    t, hit = trace.sphere_trace(node.sdf, O, D, Float(0.0), Float(8.0), eps=1e-6)
    for _ in range(3):  # Newton along the ray, as the renderer's refined implicit step: |f| ~ 1e-7
        q = dr.fma(D, t, O)
        t = t - node.sdf(q) / dr.minimum(dr.dot(trace.gradient(node.sdf, q, 1e-4), D), -0.02)
    P = np.array(dr.fma(D, t, O)).T[np.array(hit)]
    p = Array3f(P.T.astype(np.float32))
    for key, v in node.params().items():
        if key.endswith("center") or key.endswith("albedo"):
            continue
        base = np.array(v, dtype=np.float64).ravel()
        for j in range(base.size):
            x = node.params()[key]
            dr.enable_grad(x)
            f = node.sdf(p)
            e = np.zeros(base.size)
            e[j] = 1.0
            dr.set_grad(x, type(x)(*[float(a) for a in e]) if base.size > 1 else 1.0)
            ad = np.array(dr.forward_to(f), dtype=np.float64)
            dr.disable_grad(x)
            steps = (1e-3, -1e-3) if np.all(base - 1e-3 * e > 0) else (1e-3, 0.0)  # one-sided at a bound
            vals = []
            for step in steps:
                w = base + step * e
                node.set_params({key: w if base.size > 1 else float(w[0])})
                vals.append(np.array(node.sdf(p), dtype=np.float64))
            node.set_params({key: base if base.size > 1 else float(base[0])})
            fd = (vals[0] - vals[1]) / (steps[0] - steps[1])
            good = np.abs(ad - fd) < 0.02 + 0.02 * np.abs(fd)
            # Points on edges and vertices (kinks) may differ: at most 2%.
            assert good.mean() > 0.98, (name, key, j, float(good.mean()))


def test_plane_normal_normalized_in_float64():
    # A float32 norm of (1e-20, 0, 0) underflows and one of (3e38, 3e38, 0) overflows.
    x = np.array([[1.0, 0.0, 0.0], [1.0, 1.0, 0.0], [-2.0, 0.5, 3.0]])
    for normal, unit in [((1e-20, 0, 0), (1, 0, 0)), ((3e38, 3e38, 0), (2 ** -0.5, 2 ** -0.5, 0))]:
        plane = sc.plane(normal, name="p")
        np.testing.assert_allclose(plane.sdf(x), x @ np.array(unit), rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(plane.value("normal"), unit, rtol=1e-7)
        other = sc.plane((0, 0, 1), name="p")
        other.set_params({"p.normal": normal})  # the same rule
        np.testing.assert_array_equal(other.value("normal"), plane.value("normal"))
    # A unit normal is kept bit for bit (a saved plane reloads exactly).
    n = sc.plane((0.3, -0.5, 1.0)).value("normal")
    np.testing.assert_array_equal(sc.plane(tuple(n)).value("normal"), n)


@pytest.mark.parametrize("make", [
    lambda r: sc.sphere(r), lambda r: sc.box(2 * r), lambda r: sc.cylinder(r, 2 * r),
    lambda r: sc.torus(2 * r, r), lambda r: sc.capsule(radius=r, a=(0, 0, 0), b=(0, 0, 0)),
    lambda r: sc.octahedron(r),
])
def test_smallest_solids_have_an_inside(make):
    # MIN_LENGTH sits above safe_norm's floor: the smallest allowed solid is not empty.
    node = make(sc.program.nodes.MIN_LENGTH)
    lo, hi = node.bounds()
    c = np.array([(lo + hi) / 2]) + [[sc.program.nodes.MIN_LENGTH * 1.5 if isinstance(node, sc.Torus) else 0, 0, 0]]
    for dtype in (np.float32, np.float64):
        assert node.sdf(c.astype(dtype))[0] < 0


def test_largest_solids_stay_finite():
    # MAX_LENGTH keeps float32 squares of coordinates finite.
    L = sc.program.nodes.MAX_LENGTH
    node = sc.sphere(L, center=(-L, L, -L))
    d = node.sdf(np.array([[L, -L, L]], dtype=np.float32))[0]
    assert np.isfinite(d) and d == pytest.approx(np.sqrt(12) * L - L, rel=1e-5)


def test_values_below_float32_normal_range():
    # A coordinate or albedo closer to 0 than any normal float32 is stored as 0 (not as a
    # subnormal); a positive size there is refused (it would be stored as 0).
    ball = sc.sphere(1.0, center=(1e-300, -1e-40, 0.5), albedo=(0.5, 1e-42, 0.5), name="b")
    assert ball.value("center").tolist() == [0.0, 0.0, 0.5]
    assert ball.value("albedo")[1] == 0.0
    ball.set_params({"b.center": (2e-39, 0, 0)})
    assert ball.value("center")[0] == 0.0
    with pytest.raises(ValueError, match=r"b\.radius"):
        ball.set_params({"b.radius": 1e-40})
    # A direction keeps its tiny components until it is normalized in float64.
    np.testing.assert_allclose(sc.plane((1e-39, 1e-39, 0)).value("normal"), [2 ** -0.5, 2 ** -0.5, 0], rtol=1e-7)


def test_thin_ellipsoid_stays_finite_far_away():
    # q / radii squared in float32 overflowed at 1e9 from a 1e-12-thin ellipsoid.
    node = sc.ellipsoid((sc.program.nodes.MIN_LENGTH, 1.0, 1.0))
    p = np.array([[1e9, 0, 0], [0, 3.0, 0], [0.0, 0.0, 0.0]], dtype=np.float32)
    d = node.sdf(p)
    assert np.all(np.isfinite(d))
    np.testing.assert_allclose(d[:2], [1e9, 2e-12], rtol=1e-5)
    assert d[2] < 0


@pytest.mark.parametrize("name", sorted(PRIMS))
def test_bounds_hold_the_mesh(name):
    node = PRIMS[name]()
    verts, _ = mesh_arrays(node.to_manifold(64))
    lo, hi = node.bounds()
    assert np.all(verts >= lo - 1e-6) and np.all(verts <= hi + 1e-6)


def test_octahedron_against_its_definition(rng):
    """|x| + |y| + |z| <= r: volume 4/3 r^3, vertices on the axes, 1/6 of its box, and inside the
    distance to the nearest face plane."""
    r, c = 0.7, np.array([0.2, -0.1, 0.4])
    node = sc.octahedron(r, center=tuple(c))
    m = node.to_manifold()
    assert m.volume() == pytest.approx(4 / 3 * r ** 3, rel=1e-6)
    verts, _ = mesh_arrays(m)
    assert len(verts) == 6
    np.testing.assert_allclose(np.abs(verts - c).max(axis=1), r, rtol=1e-6)
    np.testing.assert_allclose(node.sdf(verts), 0.0, atol=1e-6)
    pts = rng.uniform(c - r, c + r, size=(20000, 3))
    f = node.sdf(pts)
    assert (f < 0).mean() == pytest.approx(1 / 6, abs=0.01)
    inner = np.abs(pts - c).sum(axis=1) < r
    np.testing.assert_allclose(f[inner], (np.abs(pts[inner] - c).sum(axis=1) - r) / np.sqrt(3), atol=1e-6)


#: Primitive types that give an interior point (a union's upper bound uses it).
WITH_INTERIOR_POINT = {"sphere", "box", "rounded_box", "cylinder", "capsule", "ellipsoid", "octahedron"}


@pytest.mark.parametrize("name", sorted(PRIMS) + ["ellipsoid"])
def test_interior_points_bound_the_sdf(name, rng):
    node = PRIMS[name]() if name in PRIMS else sc.ellipsoid((0.9, 0.3, 0.5), center=(0.1, 0.2, -0.3))
    ip = node.interior_point()
    assert (ip is not None) == (node.type_name in WITH_INTERIOR_POINT)
    if ip is None:
        return
    a, fa = ip
    assert fa < 0
    for dtype in (np.float32, np.float64):  # (up to the rounding of the point's coordinates)
        assert node.sdf(np.array([a], dtype=dtype))[0] <= fa + 1e-6
    pts = sample_around(node, rng, n=500)
    assert np.all(node.sdf(pts) <= fa + np.linalg.norm(pts - a, axis=1) + 1e-6)


@pytest.mark.parametrize("type_name", REGISTERED)
def test_scene_file_round_trip(type_name, tmp_path, rng):
    cls = sc.REGISTRY[type_name]
    node = cls(center=(0.1, -0.2, 0.3), albedo=(0.2, 0.5, 0.9), name="p")
    path = tmp_path / "scene.json"
    sc.save_scene(node, path)
    back = sc.load_scene(path).body
    assert type(back) is cls and back.to_dict() == node.to_dict()
    pts = rng.uniform(-2, 2, size=(500, 3))
    np.testing.assert_array_equal(back.sdf(pts), node.sdf(pts))


@pytest.mark.parametrize("type_name", REGISTERED)
def test_clamped_values_pass_the_rules(type_name, rng):
    """clamp_params (the fit's clamp after each step) lands inside the rules that construction and
    set_params check, cross-parameter rules included, whichever parameters are fitted."""
    node = sc.REGISTRY[type_name](name="p")
    keys = [k for k in node.params() if not k.endswith(".normal")]  # (a direction: not clamped)
    for _ in range(30):
        values = {}
        for key in rng.permutation(keys)[: rng.integers(1, len(keys) + 1)]:
            v = np.array(node.params()[key], dtype=np.float64).ravel()
            new = (v + 0.5) * rng.uniform(-2.0, 3.0, size=v.size)
            values[key] = Float(float(new[0])) if v.size == 1 else Array3f(*new.tolist())
        node.set_params(clamp_params(node, values))
