"""SDF trees vs their exact mesh counterparts (``to_manifold``): sign, volume, errors, README example."""

import math

import numpy as np
import pytest
from csg_random import inside_by_ray_parity, mesh_arrays, random_tree

import sdfcsg as sc

N_TREES = 50
SEGMENTS = 128
SIGN_COLUMNS, SIGN_PER_COLUMN = 400, 250          # 100k points
MC_CELLS = 128                                     # 128^3 = 2.1M stratified points


def tessellation_scale(node, factor=1.0):
    """Largest primitive half-diagonal times the scale factors above it (sets the chord sag)."""
    if isinstance(node, sc.Scale):
        factor *= node.to_dict()["factor"]
    if not node.children:
        lo, hi = node.bounds()
        return factor * 0.5 * float(np.linalg.norm(hi - lo))
    return max(tessellation_scale(c, factor) for c in node.children)


#: Deepest point of a manifold3d sphere triangle below the sphere, in units of the chord sag
#: r(1 - cos(pi/n)): measured 2.69 (triangle centroids, n = 64..256); 3 bounds it.
SAG_FACTOR = 3.0


def sign_band(node, segments):
    """Half-width of the band around the surface where mesh and SDF may disagree on the sign."""
    # x1.5 margin on the tessellation error, plus float32 evaluation noise.
    return 1.5 * SAG_FACTOR * tessellation_scale(node) * (1.0 - math.cos(math.pi / segments)) + 1e-4


def stratified_points(lo, hi, n, rng):
    idx = np.stack(np.meshgrid(*[np.arange(n)] * 3, indexing="ij"), axis=-1).reshape(-1, 3)
    u = (idx + rng.random(idx.shape)) / n
    return (lo + u * (hi - lo)).astype(np.float32)


def mc_volume(node, rng, n=MC_CELLS):
    lo, hi = node.bounds()
    pts = stratified_points(lo, hi, n, rng)
    return float(np.mean(node.sdf(pts) < 0) * np.prod(hi - lo))


TREES = [(seed, 2 + seed % 7) for seed in range(N_TREES)]


@pytest.mark.slow
@pytest.mark.parametrize("seed,n_prims", TREES)
def test_random_tree_sign_and_volume(seed, n_prims):
    rng = np.random.default_rng(1000 + seed)
    body = random_tree(rng, n_prims, hard_only=True, with_transforms=True)
    man = body.to_manifold(SEGMENTS)
    verts, faces = mesh_arrays(man)

    lo, hi = body.bounds()
    pad = 0.1 * (hi - lo)
    xy = rng.uniform(lo[:2] - pad[:2], hi[:2] + pad[:2], size=(SIGN_COLUMNS, 2))
    z = rng.uniform(lo[2] - pad[2], hi[2] + pad[2], size=(SIGN_COLUMNS, SIGN_PER_COLUMN))
    pts = np.column_stack([np.repeat(xy, SIGN_PER_COLUMN, axis=0), z.reshape(-1)])
    f = body.sdf(pts)
    far = np.abs(f) > sign_band(body, SEGMENTS)
    inside_mesh = inside_by_ray_parity(verts, faces, xy, z).reshape(-1)
    agree = np.mean((f[far] < 0) == inside_mesh[far])
    assert far.mean() > 0.9, f"band too wide: only {far.mean():.3f} of the points are outside it"
    assert agree >= 0.999, f"sign agrees on only {agree:.5f} of {far.sum()} points; tree {body.to_dict()}"

    v_mesh, v_sdf = man.volume(), mc_volume(body, rng)
    assert v_mesh > 0
    assert abs(v_sdf - v_mesh) <= 0.01 * v_mesh, f"MC volume {v_sdf:.5f} vs mesh {v_mesh:.5f}"


def test_ray_parity_on_a_sphere(rng):
    """The containment helper itself: points in/out of a tessellated unit sphere."""
    verts, faces = mesh_arrays(sc.sphere(1.0).to_manifold(64))
    xy = rng.uniform(-1.1, 1.1, size=(50, 2))
    z = rng.uniform(-1.1, 1.1, size=(50, 40))
    r = np.sqrt((xy ** 2).sum(1)[:, None] + z ** 2)
    ins = inside_by_ray_parity(verts, faces, xy, z)
    far = np.abs(r - 1) > 0.01
    assert np.all(ins[far] == (r[far] < 1))


def readme_body():
    a, b, c = sc.sphere(1.0), sc.box(1.6), sc.cylinder(0.4, 3.0)
    return (a & b) - c - c.rotate(90, axis=(1, 0, 0)) - c.rotate(90, axis=(0, 1, 0))


def test_readme_example(rng):
    body = readme_body()
    man = body.to_manifold(256)
    assert man.genus() == 5
    v_sdf = mc_volume(body, rng)
    assert abs(v_sdf - man.volume()) <= 0.005 * man.volume()
    # The shared cylinder is one node: one set of keys, two rotations.
    keys = set(body.params())
    assert {"cylinder0.radius", "rotate0.angle", "rotate1.angle"} <= keys and "cylinder1.radius" not in keys
    assert body.sdf(np.zeros((1, 3)))[0] > 0      # the origin is in the holes


@pytest.mark.parametrize("make", [
    lambda a, b: sc.union(a, b, k=0.1),
    lambda a, b: sc.intersection(a, b, k=0.1),
    lambda a, b: sc.difference(a, b, k=0.1),
    lambda a, b: a.round(0.05),
    lambda a, b: a.shell(0.05),
], ids=["smooth_union", "smooth_intersection", "smooth_difference", "round", "shell"])
def test_no_exact_mesh_names_the_node(make):
    node = make(sc.sphere(1.0), sc.box(1.0, center=(0.5, 0, 0)))
    node.name = "culprit"
    with pytest.raises(sc.NoExactMeshError, match="culprit"):
        node.to_manifold()
    # Nested below hard nodes it is still found, and named.
    with pytest.raises(sc.NoExactMeshError, match="culprit"):
        (sc.box(2.0) - node.translate((0.1, 0, 0))).to_manifold()


@pytest.mark.parametrize("bad", [2, 0, -5, 3.5, "64", True, None])
def test_segments_validated(bad):
    with pytest.raises(ValueError, match="segments"):
        sc.sphere(1.0).to_manifold(segments=bad)


def test_segments_accepted():
    v3 = sc.sphere(1.0).to_manifold(segments=3).volume()
    v256 = sc.sphere(1.0).to_manifold(segments=np.int64(256)).volume()
    assert 0 < v3 < v256 < 4 / 3 * math.pi
    # The volume deficit is at most 3x the relative radial deficit.
    assert 4 / 3 * math.pi - v256 < 4 / 3 * math.pi * 3 * SAG_FACTOR * (1 - math.cos(math.pi / 256))
