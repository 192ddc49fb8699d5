"""Seeded random CSG trees and mesh-containment helpers for tests (shared by several test files).

``random_tree(rng, n_prims)`` returns a bounded, non-degenerate tree: its solid fills at least
``MIN_FILL`` of its bounding box, checked by a small Monte-Carlo estimate from the SDF itself.
Degenerate draws are re-drawn from the same generator, so a seed always gives the same tree.
"""

from __future__ import annotations

import numpy as np

import sdfcsg as sc

#: Smallest accepted (solid volume) / (bounds-box volume).
MIN_FILL = 0.02
#: Smallest accepted absolute volume.
MIN_VOLUME = 0.01
#: Points of the degeneracy check.
_CHECK_POINTS = 20_000
_MAX_TRIES = 200

#: Bounded primitives (the plane is unbounded and left out).
PRIMITIVES = ("sphere", "box", "rounded_box", "cylinder", "capsule", "torus", "cone", "ellipsoid")
HARD_OPS = ("union", "intersection", "difference")
SMOOTH_OPS = HARD_OPS + ("smooth_union", "smooth_intersection", "smooth_difference", "round", "shell")
TRANSFORMS = ("translate", "rotate", "scale", "mirror")


def _unit(rng) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def random_primitive(rng, kind: str | None = None) -> sc.Node:
    """One primitive with random size and a centre near the origin (so booleans overlap)."""
    kind = kind or PRIMITIVES[rng.integers(len(PRIMITIVES))]
    c = tuple(rng.uniform(-0.4, 0.4, size=3))
    u = lambda lo, hi: float(rng.uniform(lo, hi))  # noqa: E731
    if kind == "sphere":
        return sc.sphere(u(0.3, 0.9), center=c)
    if kind == "box":
        return sc.box(tuple(rng.uniform(0.4, 1.5, size=3)), center=c)
    if kind == "rounded_box":
        size = rng.uniform(0.5, 1.5, size=3)
        return sc.rounded_box(tuple(size), radius=u(0.02, 0.45) * size.min(), center=c)
    if kind == "cylinder":
        return sc.cylinder(u(0.2, 0.7), u(0.4, 1.6), center=c)
    if kind == "capsule":
        a = rng.uniform(-0.5, 0.5, size=3)
        return sc.capsule(tuple(a), tuple(-a + rng.uniform(-0.2, 0.2, size=3)), radius=u(0.15, 0.5), center=c)
    if kind == "torus":
        R = u(0.4, 0.9)
        return sc.torus(R, u(0.12, 0.6) * R, center=c)
    if kind == "cone":
        r = u(0.3, 0.8)
        top = 0.0 if rng.random() < 0.4 else u(0.05, 1.2) * r
        return sc.cone(r, u(0.4, 1.5), top_radius=top, center=c)
    if kind == "ellipsoid":
        return sc.ellipsoid(tuple(rng.uniform(0.25, 0.9, size=3)), center=c)
    raise ValueError(f"kind: unknown primitive {kind!r}")


def random_transform(rng, child: sc.Node, kind: str | None = None) -> sc.Node:
    kind = kind or TRANSFORMS[rng.integers(len(TRANSFORMS))]
    if kind == "translate":
        return child.translate(tuple(rng.uniform(-0.3, 0.3, size=3)))
    if kind == "rotate":
        return child.rotate(float(rng.uniform(-180, 180)), axis=tuple(_unit(rng)))
    if kind == "scale":
        return child.scale(float(rng.uniform(0.7, 1.4)))
    if kind == "mirror":
        return child.mirror(tuple(_unit(rng)))
    raise ValueError(f"kind: unknown transform {kind!r}")


def random_op(rng, a: sc.Node, b: sc.Node, ops=HARD_OPS) -> sc.Node:
    """Combine two subtrees with an op drawn from ``ops`` (round/shell wrap the union)."""
    op = ops[rng.integers(len(ops))]
    k = float(rng.uniform(0.05, 0.3))
    if op == "union":
        return a | b
    if op == "intersection":
        return a & b
    if op == "difference":
        return a - b
    if op == "smooth_union":
        return sc.union(a, b, k=k)
    if op == "smooth_intersection":
        return sc.intersection(a, b, k=k)
    if op == "smooth_difference":
        return sc.difference(a, b, k=k)
    if op == "round":
        return (a | b).round(0.5 * k)
    if op == "shell":
        return (a | b).shell(k)
    raise ValueError(f"op: unknown operation {op!r}")


def _grow(rng, n_prims: int, ops, with_transforms: bool) -> sc.Node:
    if n_prims == 1:
        node = random_primitive(rng)
    else:
        left = int(rng.integers(1, n_prims))
        node = random_op(rng, _grow(rng, left, ops, with_transforms),
                         _grow(rng, n_prims - left, ops, with_transforms), ops)
    if with_transforms and rng.random() < 0.35:
        node = random_transform(rng, node)
    return node


def fill_fraction(node: sc.Node, rng, n: int = _CHECK_POINTS) -> tuple[float, float]:
    """(fraction of the bounds box inside the solid, box volume), from the SDF."""
    lo, hi = node.bounds()
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))) or np.any(hi <= lo):
        return 0.0, 0.0
    pts = rng.uniform(lo, hi, size=(n, 3))
    return float(np.mean(node.sdf(pts) < 0)), float(np.prod(hi - lo))


def sample_points(body: sc.Node, rng, n: int, clip: float | None = None) -> np.ndarray:
    """float32 points: ``n`` uniform in ``body``'s bounds box grown by 30 % + 0.2 (the box first
    clipped to ``[-clip, clip]`` for unbounded bodies), plus those of them near the surface
    (``|f| < 0.1``) once more, where tracing needs the values."""
    lo, hi = body.bounds()
    if clip is not None:
        lo, hi = np.maximum(lo, -clip), np.minimum(hi, clip)
    pad = 0.3 * (hi - lo) + 0.2
    p = rng.uniform(lo - pad, hi + pad, size=(n, 3))
    near = p[np.abs(body.sdf(p)) < 0.1]
    return np.concatenate([p, near]).astype(np.float32)


def random_tree(rng, n_prims: int, hard_only: bool = True, with_transforms: bool = True) -> sc.Node:
    """A random CSG tree of ``n_prims`` primitives (>= 1).

    ``hard_only``: only union/intersection/difference (the tree then has an exact mesh,
    ``to_manifold()``); otherwise smooth booleans, round and shell appear too.
    ``with_transforms``: wrap subtrees in translate/rotate/scale/mirror at random.
    Degenerate trees (near-empty solid) are re-drawn from ``rng``, deterministically.
    """
    if n_prims < 1:
        raise ValueError(f"n_prims: expected >= 1, got {n_prims}")
    ops = HARD_OPS if hard_only else SMOOTH_OPS
    for _ in range(_MAX_TRIES):
        node = _grow(rng, n_prims, ops, with_transforms)
        frac, box_volume = fill_fraction(node, rng)
        if frac >= MIN_FILL and frac * box_volume >= MIN_VOLUME:
            return node
    raise RuntimeError(f"random_tree: no non-degenerate tree of {n_prims} primitives in {_MAX_TRIES} tries")


# ---------------------------------------------------------------------------------------------
# Mesh helpers for checking SDFs against to_manifold()
# ---------------------------------------------------------------------------------------------

def mesh_arrays(manifold):
    m = manifold.to_mesh()
    return np.asarray(m.vert_properties, dtype=np.float64)[:, :3], np.asarray(m.tri_verts, dtype=np.int64)


def inside_by_ray_parity(verts, faces, xy, z):
    """Inside test of the closed mesh for points (xy[i], z[i, j]): parity of crossings of the +z ray.

    All points of a column share one vertical line, so each line is intersected once with every
    triangle (vectorized), and the points of the column just count crossings above them.
    """
    v = verts[faces]                                   # (F, 3, 3)
    v0, e1, e2 = v[:, 0], v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]
    den = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    keep = np.abs(den) > 1e-300                        # vertical triangles never cross a vertical line
    v0, e1, e2, den = v0[keep], e1[keep], e2[keep], den[keep]
    lo, hi = v[keep, :, :2].min(axis=1), v[keep, :, :2].max(axis=1)
    inside = np.zeros(z.shape, dtype=bool)
    for i, (x, y) in enumerate(xy):
        cand = np.flatnonzero((lo[:, 0] <= x) & (x <= hi[:, 0]) & (lo[:, 1] <= y) & (y <= hi[:, 1]))
        rx, ry = x - v0[cand, 0], y - v0[cand, 1]
        u = (rx * e2[cand, 1] - ry * e2[cand, 0]) / den[cand]
        w = (e1[cand, 0] * ry - e1[cand, 1] * rx) / den[cand]
        hit = (u >= 0) & (w >= 0) & (u + w <= 1)
        zc = np.sort(v0[cand, 2][hit] + u[hit] * e1[cand, 2][hit] + w[hit] * e2[cand, 2][hit])
        above = len(zc) - np.searchsorted(zc, z[i], side="right")
        inside[i] = above % 2 == 1
    return inside
