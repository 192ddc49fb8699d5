"""Ellipsoid (a distance bound)."""

from __future__ import annotations

import manifold3d as m3

from ..fastmath import fmin
from ..nodes import DEFAULT_ALBEDO, register, safe_norm
from .base import POS, Primitive

__all__ = ["Ellipsoid", "ellipsoid"]


@register
class Ellipsoid(Primitive):
    """Axis-aligned ellipsoid. The SDF is a conservative bound (``exact = False``), 1-Lipschitz."""
    type_name = "ellipsoid"
    exact = False
    spec = {"radii": ("vec3", POS, (1.0, 0.5, 0.25))}
    main_param = "radii"

    def _local(self, q, p):
        r = self._v("radii", p)
        rmin = fmin(fmin(r.x, r.y), r.z)
        # (|q/r| - 1) rmin, with q scaled down (rmin/r <= 1) instead of up: q/r's float32 square
        # overflows far from a thin ellipsoid.
        return safe_norm(q * (rmin / r)) - rmin

    def lower_bound(self, child_bounds=()):
        """A distance bound: ``f >= (rmin / rmax) dist(p, cube of rmax)``."""
        r = self.value("radii")
        c = self.value("center")
        return c - r.max(), c + r.max(), float(r.min() / r.max()), 0.0

    def _local_bounds(self):
        r = self.value("radii")
        return -r, r

    def sublevel_bounds(self, level):
        # f < level  <=>  |q/r| < 1 + level/rmin: the ellipsoid scaled by that factor.
        r = self.value("radii")
        h = r * (1.0 + level / r.min())
        c = self.value("center")
        return c - h, c + h

    def _local_manifold(self, segments):
        return m3.Manifold.sphere(1.0, segments).scale(tuple(self.value("radii")))

    def interior_point(self):
        return self.value("center"), -float(self.value("radii").min())


def ellipsoid(radii=(1.0, 0.5, 0.25), center=(0, 0, 0), name=None, albedo=DEFAULT_ALBEDO) -> Ellipsoid:
    """Axis-aligned ellipsoid (a distance *bound*, flagged by ``exact = False``)."""
    return Ellipsoid(radii=radii, center=center, name=name, albedo=albedo)
