"""Capped cylinder (exact)."""

from __future__ import annotations

import drjit as dr
import manifold3d as m3
import numpy as np

from ..fastmath import fmax, fmin
from ..nodes import DEFAULT_ALBEDO, register, safe_len2
from .base import POS, Primitive

__all__ = ["Cylinder", "cylinder"]


@register
class Cylinder(Primitive):
    """Capped cylinder along z, centred on its height."""
    type_name = "cylinder"
    spec = {"radius": ("scalar", POS, 0.5), "height": ("scalar", POS, 1.0)}
    main_param = "radius"

    def _local(self, q, p):
        dxy = safe_len2(q.x, q.y) - self._f("radius", p)
        dz = dr.abs(q.z) - 0.5 * self._f("height", p)
        return fmin(fmax(dxy, dz), 0) + safe_len2(fmax(dxy, 0), fmax(dz, 0))

    def _local_bounds(self):
        r, h = self.value("radius"), 0.5 * self.value("height")
        return np.array([-r, -r, -h]), np.array([r, r, h])

    def _local_manifold(self, segments):
        r = self.value("radius")
        return m3.Manifold.cylinder(self.value("height"), r, r, segments, center=True)

    def interior_point(self):
        return self.value("center"), -min(self.value("radius"), 0.5 * self.value("height"))


def cylinder(radius=0.5, height=1.0, center=(0, 0, 0), name=None, albedo=DEFAULT_ALBEDO) -> Cylinder:
    """Capped cylinder along z, centred on its height (exact)."""
    return Cylinder(radius=radius, height=height, center=center, name=name, albedo=albedo)
