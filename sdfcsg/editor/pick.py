"""Picking: the tree path of the primitive occurrence that a ray meets first, from samples of the
body's SDF along the ray (numpy and Dr.Jit; no Mitsuba)."""

from __future__ import annotations

import math

import numpy as np

#: Samples along a picking ray in the body's box, then per refinement round around the hit.
PICK_SAMPLES = 2048
PICK_REFINE = 64
PICK_ROUNDS = 4


def _atom_paths(body):
    """``[(atom, tree path, maps on the way)]`` in the order of :func:`sdfcsg.program.atoms.atoms`."""
    from ..program.atoms import is_map, is_selector

    out = []
    stack = [(body, [], [])]
    while stack:
        node, path, maps = stack.pop()
        if is_selector(node):
            for j in reversed(range(len(node.children))):
                stack.append((node.children[j], path + [j], maps))
        elif is_map(node):
            stack.append((node.children[0], path + [0], maps + [node]))
        else:
            out.append((node, path, maps))
    return out


def _points(p):
    from ..backend import Array3f64

    p = np.atleast_2d(np.asarray(p, dtype=np.float64))
    return Array3f64(np.ascontiguousarray(p.T))


def _ray_box(o, d, lo, hi) -> tuple[float, float]:
    """Entry and exit distances of the ray ``o + t d`` through the box (may be empty: t0 > t1)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        a, b = (lo - o) * inv, (hi - o) * inv
    a = np.where(np.isnan(a), -np.inf, a)
    b = np.where(np.isnan(b), np.inf, b)
    t0 = float(np.max(np.minimum(a, b)))
    t1 = float(np.min(np.maximum(a, b)))
    return max(t0, 0.0), t1


def ray_hit(body, o, d, t_max: float = math.inf):
    """Distance along the ray ``o + t d`` (``d`` unit) to the body's first surface, or None:
    :data:`PICK_SAMPLES` samples of ``body.sdf`` in the body's box, the first sign change refined
    by rounds of :data:`PICK_REFINE` samples around it."""
    lo, hi = (np.asarray(v, dtype=np.float64) for v in body.bounds())
    if np.any(lo > hi):
        return None
    # Unbounded bodies (a half-space) are searched to a reach of the finite part or the camera.
    fin = np.isfinite(lo) & np.isfinite(hi)
    size = float(np.linalg.norm(np.where(fin, hi - lo, 0.0)))
    reach = 100.0 * max(size, float(np.linalg.norm(o - np.clip(o, np.where(fin, lo, o), np.where(fin, hi, o)))), 1.0)
    t0, t1 = _ray_box(o, d, lo, hi)
    t1 = min(t1, t_max, t0 + reach)
    if not t0 < t1:
        return None
    ts = np.linspace(t0, t1, PICK_SAMPLES)
    f = np.asarray(body.sdf(o + ts[:, None] * d))
    inside = f <= 0
    if inside[0]:
        return float(ts[0])
    idx = np.flatnonzero(inside)
    if not len(idx):
        return None
    a, b = ts[idx[0] - 1], ts[idx[0]]
    for _ in range(PICK_ROUNDS):
        ts = np.linspace(a, b, PICK_REFINE)
        inside = np.asarray(body.sdf(o + ts[:, None] * d)) <= 0
        j = int(np.argmax(inside)) if inside.any() else len(ts) - 1
        a, b = ts[max(j - 1, 0)], ts[j]
    return float(0.5 * (a + b))


def resolve_atom(node, p, path: list) -> list:
    """The tree path (below ``path``, the path of ``node``) of the primitive occurrence that owns
    the point ``p`` (numpy, in ``node``'s frame): the atom ``sdfcsg.program.atoms.indexed_eval`` selects,
    and inside a smooth boolean the child with the smallest ``|distance|``."""
    from ..program.atoms import indexed_eval, is_map, is_selector
    from ..program.ops import Boolean
    from ..program.transforms import Transform

    while True:
        if is_selector(node) or is_map(node):
            _, idx, _ = indexed_eval(node, _points(p))
            i = int(np.asarray(idx).ravel()[0])
            atoms = _atom_paths(node)
            if not 0 <= i < len(atoms):
                return path
            atom, sub, maps = atoms[i]
            q = _points(p)
            for m in maps:
                if isinstance(m, Transform):
                    q = m.child_point(q)
            p = np.asarray(q, dtype=np.float64).reshape(3, -1)[:, 0]
            node, path = atom, path + sub
        elif isinstance(node, Boolean) and node.smooth and node.children:
            dist = [abs(float(np.asarray(c.sdf(p[None, :])).ravel()[0])) for c in node.children]
            j = int(np.argmin(dist))
            node, path = node.children[j], path + [j]
        else:
            return path


def pick_path(body, o, d, t_max: float = math.inf):
    """The tree path of the primitive occurrence whose surface the ray ``o + t d`` meets first,
    or None (see :func:`ray_hit` and :func:`resolve_atom`)."""
    t = ray_hit(body, np.asarray(o, dtype=np.float64), np.asarray(d, dtype=np.float64), t_max)
    if t is None:
        return None
    return resolve_atom(body, np.asarray(o) + t * np.asarray(d), [])
