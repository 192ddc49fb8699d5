"""Box and rounded box (exact)."""

from __future__ import annotations

import drjit as dr
import manifold3d as m3

from ..constraints import Below
from ..fastmath import fmax, fmin
from ..nodes import DEFAULT_ALBEDO, max3, register, safe_norm
from .base import POS, Primitive

__all__ = ["Box", "RoundedBox", "box", "rounded_box"]


def _box_sdf(q, half):
    d = dr.abs(q) - half
    return safe_norm(fmax(d, 0)) + fmin(max3(d), 0)


@register
class Box(Primitive):
    type_name = "box"
    spec = {"size": ("vec3", {**POS, "scalar_ok": True}, (1.0, 1.0, 1.0))}
    main_param = "size"

    def _local(self, q, p):
        return _box_sdf(q, 0.5 * self._v("size", p))

    def _local_bounds(self):
        h = 0.5 * self.value("size")
        return -h, h

    def _local_manifold(self, segments):
        return m3.Manifold.cube(tuple(self.value("size")), center=True)

    def interior_point(self):
        return self.value("center"), -0.5 * float(self.value("size").min())


@register
class RoundedBox(Primitive):
    type_name = "rounded_box"
    spec = {"size": ("vec3", {**POS, "scalar_ok": True}, (1.0, 1.0, 1.0)),
            "radius": ("scalar", POS, 0.1)}
    cross_rules = (Below("radius", "size", 0.5, "half the smallest size"),)
    main_param = "size"

    def _local(self, q, p):
        r = self._f("radius", p)
        return _box_sdf(q, 0.5 * self._v("size", p) - r) - r

    def _local_bounds(self):
        h = 0.5 * self.value("size")
        return -h, h

    def _local_manifold(self, segments):
        h = 0.5 * self.value("size") - self.value("radius")
        ball = m3.Manifold.sphere(self.value("radius"), segments)
        return m3.Manifold.batch_hull([ball.translate((sx * h[0], sy * h[1], sz * h[2]))
                                       for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])

    def interior_point(self):
        return self.value("center"), -0.5 * float(self.value("size").min())


def box(size=(1, 1, 1), center=(0, 0, 0), name=None, albedo=DEFAULT_ALBEDO) -> Box:
    """Axis-aligned box of full edge lengths ``size`` (a number gives a cube), centred (exact)."""
    return Box(size=size, center=center, name=name, albedo=albedo)


def rounded_box(size=(1, 1, 1), radius=0.1, center=(0, 0, 0), name=None, albedo=DEFAULT_ALBEDO) -> RoundedBox:
    """Box of outer ``size`` with edges rounded by ``radius`` (exact)."""
    return RoundedBox(size=size, radius=radius, center=center, name=name, albedo=albedo)
