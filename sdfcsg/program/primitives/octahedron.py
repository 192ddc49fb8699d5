"""Regular octahedron (exact)."""

from __future__ import annotations

import math

import drjit as dr
import manifold3d as m3
import numpy as np

from ..fastmath import fclip
from ..nodes import DEFAULT_ALBEDO, register, safe_norm
from .base import POS, Primitive

__all__ = ["Octahedron", "octahedron"]

_INV_SQRT3 = 1.0 / math.sqrt(3.0)


@register
class Octahedron(Primitive):
    """Regular octahedron ``|x| + |y| + |z| <= radius``: vertices at ``radius`` on the axes."""
    type_name = "octahedron"
    spec = {"radius": ("scalar", POS, 1.0)}
    main_param = "radius"

    def _local(self, q, p):
        # Inigo Quilez's exact sdOctahedron. Inside, and outside over a face, the distance is the
        # face plane's (linear, so well-defined derivatives on the surface). Outside near an edge
        # or vertex one coordinate is below m/3: the closest point lies on the edge in that
        # coordinate's plane; u is that coordinate and (v, w) the next two, in cyclic order.
        s = self._f("radius", p)
        a = dr.abs(q)
        m = a.x + a.y + a.z - s
        cx, cy = 3.0 * a.x < m, 3.0 * a.y < m
        at_edge = cx | cy | (3.0 * a.z < m)
        u = dr.select(cx, a.x, dr.select(cy, a.y, a.z))
        v = dr.select(cx, a.y, dr.select(cy, a.z, a.x))
        w = dr.select(cx, a.z, dr.select(cy, a.x, a.y))
        k = fclip(0.5 * (w - v + s), 0.0, s)
        d_edge = safe_norm(type(q)(u, v - s + k, w - k))
        return dr.select(at_edge, d_edge, m * _INV_SQRT3)

    def _local_bounds(self):
        r = self.value("radius")
        return np.full(3, -r), np.full(3, r)

    def _local_manifold(self, segments):
        r = self.value("radius")
        verts = np.vstack([np.eye(3) * r, -np.eye(3) * r])
        return m3.Manifold.hull_points(verts)

    def interior_point(self):
        # f(center) = -radius / sqrt(3); 0.57735 keeps the bound above its float32 value.
        return self.value("center"), -0.57735 * self.value("radius")


def octahedron(radius=1.0, center=(0, 0, 0), name=None, albedo=DEFAULT_ALBEDO) -> Octahedron:
    """Regular octahedron with its vertices at ``radius`` from the centre on the axes (exact)."""
    return Octahedron(radius=radius, center=center, name=name, albedo=albedo)
