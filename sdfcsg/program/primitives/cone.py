"""Capped cone and frustum (exact)."""

from __future__ import annotations

import drjit as dr
import manifold3d as m3
import numpy as np

from ..fastmath import fmax
from ..nodes import DEFAULT_ALBEDO, register, safe_len2
from .base import NONNEG, POS, Primitive

__all__ = ["Cone", "cone"]


@register
class Cone(Primitive):
    """Capped cone along z: ``radius`` at the bottom, ``top_radius`` at the top, centred on its height."""
    type_name = "cone"
    spec = {"radius": ("scalar", POS, 0.5), "height": ("scalar", POS, 1.0),
            "top_radius": ("scalar", NONNEG, 0.0)}
    main_param = "radius"

    def _local(self, q, p):
        # In the (radial, axial) half-plane the section is the convex trapezoid (0,-h), (r1,-h),
        # (r2,h), (0,h). Inside and outside the face regions the distance is the largest signed
        # distance to the edge lines (linear: a well-defined derivative on the surface itself,
        # where the length of a closest-point difference has a direction made of rounding noise);
        # in the two vertex regions outside it is the distance to the vertex.
        h = 0.5 * self._f("height", p)
        r1, r2 = self._f("radius", p), self._f("top_radius", p)
        x, y = safe_len2(q.x, q.y), q.z
        ex, ey = r2 - r1, 2.0 * h  # side edge from V1 = (r1, -h) to V2 = (r2, h)
        inv = dr.rsqrt(ex * ex + ey * ey)
        side = (ey * (x - r1) - ex * (y + h)) * inv  # outward normal (ey, -ex) / |e|
        planes = fmax(fmax(-y - h, y - h), side)
        t = ((x - r1) * ex + (y + h) * ey) * (inv * inv)
        at_v1 = (t < 0.0) & (x > r1)
        at_v2 = (t > 1.0) & (x > r2)
        d1 = safe_len2(x - r1, y + h)
        d2 = safe_len2(x - r2, y - h)
        return dr.select(at_v1, d1, dr.select(at_v2, d2, planes))

    def _local_bounds(self):
        r = max(self.value("radius"), self.value("top_radius"))
        h = 0.5 * self.value("height")
        return np.array([-r, -r, -h]), np.array([r, r, h])

    def _local_manifold(self, segments):
        return m3.Manifold.cylinder(self.value("height"), self.value("radius"), self.value("top_radius"),
                                    segments, center=True)


def cone(radius=0.5, height=1.0, top_radius=0.0, center=(0, 0, 0), name=None, albedo=DEFAULT_ALBEDO) -> Cone:
    """Capped cone along z, base (``radius``) at the bottom, centred on its height (exact)."""
    return Cone(radius=radius, height=height, top_radius=top_radius, center=center, name=name, albedo=albedo)
