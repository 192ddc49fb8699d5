"""Transforms act on the query point as documented and agree with manifold3d's transforms."""

import numpy as np
import pytest
from csg_random import inside_by_ray_parity, mesh_arrays
from scipy.spatial.transform import Rotation

import sdfcsg as sc


def chiral():
    """A shape without mirror or rotation symmetries, off the origin."""
    return (sc.box((1.0, 0.6, 0.4), center=(0.3, 0.1, 0.0))
            | sc.sphere(0.35, center=(0.8, 0.4, 0.2))
            | sc.cylinder(0.15, 0.9, center=(-0.1, 0.3, 0.3)))


def pts(rng, n=3000, r=2.0):
    return rng.uniform(-r, r, size=(n, 3))


def test_translate(rng):
    c, t = chiral(), np.array([0.3, -0.7, 1.1])
    p = pts(rng)
    np.testing.assert_allclose(c.translate(tuple(t)).sdf(p), c.sdf(p - t.astype(np.float32)), atol=1e-6)


@pytest.mark.parametrize("angle,axis", [(90.0, (0, 0, 1)), (-33.0, (1, 2, -0.5)), (180.0, (1, 0, 0)),
                                        (410.0, (0, 1, 1))])
def test_rotate_matches_scipy(angle, axis, rng):
    c = chiral()
    R = Rotation.from_rotvec(np.radians(angle) * np.asarray(axis, float) / np.linalg.norm(axis)).as_matrix()
    p = pts(rng)
    # f_rot(p) = f(R^-1 p); row vectors: p @ R == (R^T p^T)^T.
    np.testing.assert_allclose(c.rotate(angle, axis=axis).sdf(p), c.sdf(p @ R), atol=2e-6)


def test_rotations_compose(rng):
    c = chiral()
    p = pts(rng)
    np.testing.assert_allclose(c.rotate(20, axis=(1, 1, 0)).rotate(25, axis=(1, 1, 0)).sdf(p),
                               c.rotate(45, axis=(1, 1, 0)).sdf(p), atol=2e-6)


@pytest.mark.parametrize("s", [0.5, 1.0, 2.3])
def test_scale_is_exact(s, rng):
    p = pts(rng)
    np.testing.assert_allclose(sc.sphere(0.7, center=(0.2, 0, 0)).scale(s).sdf(p),
                               sc.sphere(0.7 * s, center=(0.2 * s, 0, 0)).sdf(p), atol=2e-6)
    c = chiral()
    np.testing.assert_allclose(c.scale(s).sdf(p), s * c.sdf(p / np.float32(s)), atol=2e-6)


@pytest.mark.parametrize("axis", [(1, 0, 0), (0, 1, 0), (1, -1, 2)])
def test_mirror(axis, rng):
    c = chiral()
    n = np.asarray(axis, float) / np.linalg.norm(axis)
    p = pts(rng)
    np.testing.assert_allclose(c.mirror(axis).sdf(p), c.sdf(p - 2 * np.outer(p @ n, n)), atol=2e-6)
    # An involution.
    np.testing.assert_allclose(c.mirror(axis).mirror(axis).sdf(p), c.sdf(p), atol=2e-6)


TRANSFORMED = {
    "translate": lambda c: c.translate((0.4, -0.3, 0.2)),
    "rotate": lambda c: c.rotate(63.0, axis=(0.3, -1, 0.5)),
    "scale": lambda c: c.scale(1.6),
    "mirror": lambda c: c.mirror((1, 1, 0)),
    "chain": lambda c: c.rotate(-40, axis=(1, 0, 0)).mirror((0, 0, 1)).scale(0.8).translate((0.1, 0.2, 0.3)),
}


@pytest.mark.parametrize("kind", sorted(TRANSFORMED))
def test_same_solid_as_manifold(kind, rng):
    """Sign from the SDF == containment in the transformed mesh; bounds hold the mesh."""
    node = TRANSFORMED[kind](chiral())
    man = node.to_manifold(96)
    verts, faces = mesh_arrays(man)
    lo, hi = node.bounds()
    bb = man.bounding_box()
    assert np.all(np.asarray(bb[:3]) >= lo - 1e-6) and np.all(np.asarray(bb[3:]) <= hi + 1e-6)
    xy = rng.uniform(lo[:2] - 0.2, hi[:2] + 0.2, size=(200, 2))
    z = rng.uniform(lo[2] - 0.2, hi[2] + 0.2, size=(200, 50))
    p = np.column_stack([np.repeat(xy, 50, axis=0), z.reshape(-1)])
    f = node.sdf(p)
    inside = inside_by_ray_parity(verts, faces, xy, z).reshape(-1)
    far = np.abs(f) > 0.01
    assert 0.02 < inside[far].mean() < 0.95
    assert np.all((f[far] < 0) == inside[far])
    assert man.volume() == pytest.approx(chiral().to_manifold(96).volume() * (1.6 ** 3 if kind == "scale" else
                                                                            0.8 ** 3 if kind == "chain" else 1),
                                         rel=1e-6)


def test_fields_and_params():
    r = sc.sphere(1.0).rotate(30, axis=(0, 0, 2), name="spin")
    assert r.to_dict()["axis"] == [0.0, 0.0, 1.0] and r.to_dict()["angle"] == 30.0
    assert set(r.params()) >= {"spin.angle"} and not any(k.endswith(".axis") for k in r.params())
    m = sc.sphere(1.0).mirror((0, 3, 0))
    assert m.to_dict()["axis"] == [0.0, 1.0, 0.0] and not any(k.startswith("mirror0") for k in m.params())
    s = sc.sphere(1.0).scale(2)
    assert s.to_dict()["factor"] == 2.0 and "scale0.factor" in s.params()


@pytest.mark.parametrize("make,match", [
    (lambda: sc.sphere(1.0).scale(0.0), "factor"),
    (lambda: sc.sphere(1.0).scale(-1.0), "factor"),
    (lambda: sc.sphere(1.0).rotate(float("nan")), "angle"),
    (lambda: sc.sphere(1.0).rotate(10, axis=(0, 0, 0)), "axis"),
    (lambda: sc.sphere(1.0).mirror((0, 0, 0)), "axis"),
    (lambda: sc.sphere(1.0).translate((1, 2)), "offset"),
])
def test_bad_transform_parameters(make, match):
    with pytest.raises((ValueError, TypeError), match=match):
        make()


@pytest.mark.parametrize("angle", [1e9, -1e9 + 0.5, 1e30, 721.25])
def test_large_angles_reduced_in_float64(angle, rng):
    # float32 keeps no fraction of 1e9 degrees (nor finite sin/cos of 1e30 * pi/180).
    import math

    reduced = math.fmod(angle, 360.0)
    p = pts(rng, 500)
    big, small = chiral().rotate(angle, axis=(1, 2, 3), name="r"), chiral().rotate(reduced, axis=(1, 2, 3))
    np.testing.assert_array_equal(big.sdf(p), small.sdf(p))
    assert big.to_dict()["angle"] == pytest.approx(reduced, abs=1e-5)
    other = chiral().rotate(0.0, axis=(1, 2, 3), name="r")
    other.set_params({"r.angle": angle})   # the same rule
    np.testing.assert_array_equal(other.sdf(p), small.sdf(p))


def test_large_attached_angle_keeps_its_gradient():
    import drjit as dr

    from sdfcsg.backend import Array3f, Float

    body = sc.box((1.0, 0.4, 0.2), center=(0.5, 0, 0)).rotate(0.0, name="r")
    ref = sc.box((1.0, 0.4, 0.2), center=(0.5, 0, 0)).rotate(100.0, name="r")
    p = Array3f(0.3, 0.9, 0.05)
    grads = []
    for node, value in ((body, 100.0 + 360.0 * 2778), (ref, 100.0)):
        a = Float(value)
        dr.enable_grad(a)
        node.set_params({"r.angle": a})
        f = node.sdf(p)
        dr.backward(f)
        grads.append((f[0], dr.grad(a)[0]))
    assert grads[0][0] == pytest.approx(grads[1][0], abs=1e-5)
    assert grads[0][1] == pytest.approx(grads[1][1], rel=1e-4) and grads[1][1] != 0


class _SwapXY(sc.program.transforms.Transform):
    """A map written against the public MAP protocol only (sdfcsg.program.walk): x <-> y."""
    type_name = "swap_xy"  # (not registered: a local node type)

    def child_point(self, p):
        return type(p)(p.y, p.x, p.z)

    def child_cutoff(self, D, p):
        return D  # a reflection keeps distances

    def sublevel_bounds(self, level):
        lo, hi = self.child.sublevel_bounds(level)
        return lo[[1, 0, 2]], hi[[1, 0, 2]]

    def _own_fields(self):
        return {}


def test_a_new_map_node_is_evaluated_by_every_evaluator(rng):
    from sdfcsg.backend import Array3f
    from sdfcsg.program import accel, atoms

    swapped = _SwapXY(chiral())
    p = pts(rng)
    np.testing.assert_array_equal(swapped.sdf(p), chiral().sdf(p[:, [1, 0, 2]]))
    body = sc.union(swapped, sc.sphere(0.3, center=(1.2, 0.0, 0.0)), sc.box(0.2, center=(0.0, -1.2, 0.0)),
                    sc.sphere(0.2, center=(0.0, 0.0, 1.3)))
    P = Array3f(p.astype(np.float32).T.copy())
    f = np.array(body.distance(P))
    np.testing.assert_array_equal(np.array(accel.PrunedSDF(body, min_items=2)(P)), f)
    D = 0.1
    g = np.array(accel.PrunedSDF(body, cutoff=D, min_items=2)(P))
    np.testing.assert_array_equal(np.minimum(g, D), np.minimum(f, D))
    d, idx, _ = atoms.indexed_eval(body, P)
    np.testing.assert_array_equal(np.array(d), f)
    parts, idx = atoms.atoms(body), np.array(idx)
    assert any(swapped in path for _, path in parts)
    for i, (atom, path) in enumerate(parts):
        sel = idx == i
        if sel.any():
            q = Array3f(p[sel].astype(np.float32).T.copy())
            np.testing.assert_array_equal(np.array(atoms.path_eval(atom, path, q)[0]), f[sel])
