"""Small SDF and box helpers, generic over float32/float64 Dr.Jit types (and numpy boxes)."""

from __future__ import annotations

import math

import drjit as dr
import numpy as np

from ..backend import Array3f, Array3f64, Float, Float64
from .fastmath import fmax

#: Coordinates beyond this are treated as unbounded.
BIG = 1e30


def finite_box(lo, hi) -> bool:
    """Whether ``[lo, hi]`` is a non-empty box with finite corners (below :data:`BIG`)."""
    return bool(np.all(np.abs(lo) < BIG) and np.all(np.abs(hi) < BIG) and np.all(lo <= hi))


def safe_norm(v):
    """|v| with finite gradients at v = 0 (``dr.norm`` gives NaN there)."""
    return dr.sqrt(fmax(dr.squared_norm(v), 1e-30))


def safe_len2(x, y):
    return dr.sqrt(fmax(x * x + y * y, 1e-30))


def _fold(ufunc, arrays) -> np.ndarray:
    it = iter(arrays)
    out = np.array(next(it), dtype=np.float64)
    for a in it:
        ufunc(out, a, out=out)
    return out


def elementwise_min(arrays) -> np.ndarray:
    """Componentwise minimum of a sequence of small numpy arrays (``np.min(list, axis=0)`` first
    converts the list to an array, which dominates for the 3-vectors of boxes)."""
    return _fold(np.minimum, arrays)


def elementwise_max(arrays) -> np.ndarray:
    """Componentwise maximum, as :func:`elementwise_min`."""
    return _fold(np.maximum, arrays)


def max3(v):
    return fmax(fmax(v.x, v.y), v.z)


def points_like(p):
    """(Float type, Array3 type) matching the precision of ``p``."""
    if dr.type_v(p) == dr.VarType.Float64:
        return Float64, Array3f64
    return Float, Array3f


def empty_bounds() -> tuple[np.ndarray, np.ndarray]:
    return np.full(3, np.inf), np.full(3, -np.inf)


def infinite_bounds() -> tuple[np.ndarray, np.ndarray]:
    return np.full(3, -np.inf), np.full(3, np.inf)


def rotation_matrix(axis, angle_degrees: float) -> np.ndarray:
    """3x3 rotation by ``angle_degrees`` about unit ``axis`` (right-handed)."""
    k = np.asarray(axis, dtype=np.float64)
    k = k / np.linalg.norm(k)
    a = math.radians(angle_degrees)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(a) * K + (1 - math.cos(a)) * (K @ K)


def transform_bounds(lo, hi, M: np.ndarray, t=None):
    """AABB of the box (lo, hi) under x -> M x + t (infinite stays infinite)."""
    t = np.zeros(3) if t is None else np.asarray(t, dtype=np.float64)
    if np.any(lo > hi):
        return lo.copy(), hi.copy()
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        return infinite_bounds()
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    c = corners @ M.T + t
    return c.min(axis=0), c.max(axis=0)

