"""Capsule (exact)."""

from __future__ import annotations

import drjit as dr
import manifold3d as m3
import numpy as np

from ..fastmath import fclip, fmax
from ..nodes import DEFAULT_ALBEDO, register, safe_norm
from .base import COORD, POS, Primitive

__all__ = ["Capsule", "capsule"]


@register
class Capsule(Primitive):
    """Segment a-b swept by a ball of ``radius``."""
    type_name = "capsule"
    spec = {"a": ("vec3", COORD, (0.0, 0.0, -0.5)), "b": ("vec3", COORD, (0.0, 0.0, 0.5)),
            "radius": ("scalar", POS, 0.25)}
    main_param = "radius"

    def _local(self, q, p):
        a, b = self._v("a", p), self._v("b", p)
        pa, ba = q - a, b - a
        h = fclip(dr.dot(pa, ba) / fmax(dr.dot(ba, ba), 1e-30), 0.0, 1.0)
        return safe_norm(pa - ba * h) - self._f("radius", p)

    def _local_bounds(self):
        a, b, r = self.value("a"), self.value("b"), self.value("radius")
        return np.minimum(a, b) - r, np.maximum(a, b) + r

    def _local_manifold(self, segments):
        ball = m3.Manifold.sphere(self.value("radius"), segments)
        return m3.Manifold.batch_hull([ball.translate(tuple(self.value("a"))),
                                       ball.translate(tuple(self.value("b")))])

    def interior_point(self):
        mid = self.value("center") + 0.5 * (self.value("a") + self.value("b"))
        return mid, -self.value("radius")


def capsule(a=(0, 0, -0.5), b=(0, 0, 0.5), radius=0.25, center=(0, 0, 0), name=None,
            albedo=DEFAULT_ALBEDO) -> Capsule:
    """Capsule around the segment a-b (exact)."""
    return Capsule(a=a, b=b, radius=radius, center=center, name=name, albedo=albedo)
