"""Sphere (exact)."""

from __future__ import annotations

import manifold3d as m3
import numpy as np

from ..nodes import DEFAULT_ALBEDO, register, safe_norm
from .base import POS, Primitive

__all__ = ["Sphere", "sphere"]


@register
class Sphere(Primitive):
    type_name = "sphere"
    spec = {"radius": ("scalar", POS, 1.0)}
    main_param = "radius"

    def _local(self, q, p):
        return safe_norm(q) - self._f("radius", p)

    def _local_bounds(self):
        r = self.value("radius")
        return np.full(3, -r), np.full(3, r)

    def _local_manifold(self, segments):
        return m3.Manifold.sphere(self.value("radius"), segments)

    def interior_point(self):
        return self.value("center"), -self.value("radius")


def sphere(radius=1.0, center=(0, 0, 0), name=None, albedo=DEFAULT_ALBEDO) -> Sphere:
    """Sphere of ``radius`` (exact)."""
    return Sphere(radius=radius, center=center, name=name, albedo=albedo)
