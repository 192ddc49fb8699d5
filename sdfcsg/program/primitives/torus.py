"""Torus (exact)."""

from __future__ import annotations

import manifold3d as m3
import numpy as np

from ..constraints import Below
from ..nodes import DEFAULT_ALBEDO, register, safe_len2
from .base import POS, Primitive

__all__ = ["Torus", "torus"]


@register
class Torus(Primitive):
    """Ring in the xy plane: tube of ``minor_radius`` around a circle of ``major_radius``."""
    type_name = "torus"
    spec = {"major_radius": ("scalar", POS, 1.0), "minor_radius": ("scalar", POS, 0.25)}
    cross_rules = (Below("minor_radius", "major_radius"),)
    main_param = "major_radius"

    def _local(self, q, p):
        qx = safe_len2(q.x, q.y) - self._f("major_radius", p)
        return safe_len2(qx, q.z) - self._f("minor_radius", p)

    def _local_bounds(self):
        R, r = self.value("major_radius"), self.value("minor_radius")
        return np.array([-R - r, -R - r, -r]), np.array([R + r, R + r, r])

    def _local_manifold(self, segments):
        R, r = self.value("major_radius"), self.value("minor_radius")
        circle = m3.CrossSection.circle(r, segments).translate((R, 0.0))
        return m3.Manifold.revolve(circle, segments)


def torus(major_radius=1.0, minor_radius=0.25, center=(0, 0, 0), name=None, albedo=DEFAULT_ALBEDO) -> Torus:
    """Torus with its ring in the xy plane (exact)."""
    return Torus(major_radius=major_radius, minor_radius=minor_radius, center=center, name=name, albedo=albedo)
