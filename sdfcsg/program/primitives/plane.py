"""Plane: a half-space (exact, unbounded)."""

from __future__ import annotations

import drjit as dr
import manifold3d as m3
import numpy as np

from ..nodes import DEFAULT_ALBEDO, infinite_bounds, register, rotation_matrix, safe_norm, unit_vector
from .base import COORD, Primitive

__all__ = ["Plane", "halfspace", "plane"]

#: Half edge of the big cube standing in for a half-space in ``to_manifold()``.
HALFSPACE_EXTENT = 50.0


@register
class Plane(Primitive):
    """Half-space ``dot(p - center, n) <= offset`` (n = normalized ``normal``); unbounded.

    The normal is stored normalized (in float64, so tiny or huge components keep their direction)."""
    type_name = "plane"
    spec = {"normal": ("vec3", {"nonzero": True}, (0.0, 0.0, 1.0)), "offset": ("scalar", COORD, 0.0)}
    main_param = "offset"

    def _adjust(self, pname, v):
        return unit_vector(v) if pname == "normal" else v

    def _local(self, q, p):
        n = self._v("normal", p)
        return dr.dot(q, n) / safe_norm(n) - self._f("offset", p)

    def lower_bound(self, child_bounds=()):
        return None  # unbounded: no box

    def _local_bounds(self):
        n = self.value("normal")
        n = n / np.linalg.norm(n)
        lo, hi = infinite_bounds()
        axis = np.flatnonzero(np.abs(n) == 1.0)
        if axis.size == 1:
            i = axis[0]
            if n[i] > 0:
                hi[i] = self.value("offset")
            else:
                lo[i] = -self.value("offset")
        return lo, hi

    def _local_manifold(self, segments):
        L = HALFSPACE_EXTENT
        n = self.value("normal")
        n = n / np.linalg.norm(n)
        cube = m3.Manifold.cube((2 * L, 2 * L, 2 * L), center=True).translate((0.0, 0.0, -L))
        z = np.array([0.0, 0.0, 1.0])
        axis = np.cross(z, n)
        if np.linalg.norm(axis) < 1e-12:
            M = np.eye(3) if n[2] > 0 else np.diag([1.0, -1.0, -1.0])
        else:
            M = rotation_matrix(axis, np.degrees(np.arccos(np.clip(n @ z, -1, 1))))
        t = n * self.value("offset")
        return cube.transform(np.hstack([M, t[:, None]]))


def plane(normal=(0, 0, 1), offset=0.0, center=(0, 0, 0), name=None, albedo=DEFAULT_ALBEDO) -> Plane:
    """Half-space below the plane ``dot(p - center, n) = offset`` (exact)."""
    return Plane(normal=normal, offset=offset, center=center, name=name, albedo=albedo)


halfspace = plane
