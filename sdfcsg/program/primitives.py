"""Primitive solids: exact signed distances after Inigo Quilez's catalogue, and mesh counterparts.

All primitives take ``center=`` (translation), ``name=`` (key prefix of their parameters) and
``albedo=`` (linear RGB in [0, 1], used by the renderer).
"""

from __future__ import annotations

from typing import Any, ClassVar

import drjit as dr
import manifold3d as m3
import numpy as np

from .fastmath import fclip, fmax, fmin
from .nodes import (
    DEFAULT_ALBEDO,
    Node,
    infinite_bounds,
    max3,
    register,
    rotation_matrix,
    safe_len2,
    safe_norm,
    to_numpy,
    unit_vector,
)

#: Half edge of the big cube standing in for a half-space in ``to_manifold()``.
HALFSPACE_EXTENT = 50.0


class Primitive(Node):
    """A leaf solid. ``spec`` lists its own parameters: name -> (kind, rules, default); the rules
    are :func:`check_scalar`/:func:`check_vec3` keywords, applied by the constructor and by
    ``set_params`` alike."""

    spec: ClassVar[dict[str, tuple[str, dict, Any]]] = {}
    constraints: ClassVar[dict[str, dict]] = {"albedo": {"unit_interval": True, "scalar_ok": True},
                                              "center": {"length": True}}

    def __init__(self, *, center=(0.0, 0.0, 0.0), albedo=DEFAULT_ALBEDO, name=None, **kw):
        super().__init__(name=name)
        for k in kw:
            if k not in self.spec:
                raise TypeError(f"{self.type_name}: unknown parameter {k!r} (expected {sorted(self.spec)})")
        for pname, (kind, _, default) in self.spec.items():
            self._store(pname, kind, kw.get(pname, default))
        self._store("center", "vec3", center)
        self._store("albedo", "vec3", albedo)
        self._check()

    def __init_subclass__(cls, **kw):
        super().__init_subclass__(**kw)
        cls.constraints = {**Primitive.constraints, **{k: r for k, (_, r, _) in cls.spec.items()}}

    def value(self, key):
        return to_numpy(self._params[key])

    def leaf_distance(self, p):
        return self._local(p - self._v("center", p), p)

    def leaf_distance_albedo(self, p):
        d = self.leaf_distance(p)
        _, A = type(d), type(p)
        return d, A(self._v("albedo", p))

    def _local(self, q, p):
        raise NotImplementedError

    def _local_bounds(self):
        raise NotImplementedError

    def bounds(self):
        lo, hi = self.memo("bounds", self._bounds)
        return lo.copy(), hi.copy()

    def _bounds(self):
        lo, hi = self._local_bounds()
        c = self.value("center")
        return lo + c, hi + c

    def _to_manifold(self, segments):
        return self._local_manifold(segments).translate(tuple(self.value("center")))

    def _local_manifold(self, segments):
        raise NotImplementedError

    def _fields(self):
        out = {}
        for k in list(self.spec) + ["center", "albedo"]:
            v = self.value(k)
            out[k] = v if isinstance(v, float) else v.tolist()
        return out

    @classmethod
    def build(cls, children, fields):
        return cls(**fields)


#: A positive length (in [MIN_LENGTH, MAX_LENGTH]), a non-negative one, a coordinate.
POS = {"positive": True, "length": True}
NONNEG = {"nonnegative": True, "length": True}
COORD = {"length": True}


@register
class Sphere(Primitive):
    type_name = "sphere"
    spec = {"radius": ("scalar", POS, 1.0)}

    def _local(self, q, p):
        return safe_norm(q) - self._f("radius", p)

    def _local_bounds(self):
        r = self.value("radius")
        return np.full(3, -r), np.full(3, r)

    def _local_manifold(self, segments):
        return m3.Manifold.sphere(self.value("radius"), segments)


def _box_sdf(q, half):
    d = dr.abs(q) - half
    return safe_norm(fmax(d, 0)) + fmin(max3(d), 0)


@register
class Box(Primitive):
    type_name = "box"
    spec = {"size": ("vec3", {**POS, "scalar_ok": True}, (1.0, 1.0, 1.0))}

    def _local(self, q, p):
        return _box_sdf(q, 0.5 * self._v("size", p))

    def _local_bounds(self):
        h = 0.5 * self.value("size")
        return -h, h

    def _local_manifold(self, segments):
        return m3.Manifold.cube(tuple(self.value("size")), center=True)


@register
class RoundedBox(Primitive):
    type_name = "rounded_box"
    spec = {"size": ("vec3", {**POS, "scalar_ok": True}, (1.0, 1.0, 1.0)),
            "radius": ("scalar", POS, 0.1)}

    def _check(self):
        if self.value("radius") >= 0.5 * self.value("size").min():
            raise ValueError(f"radius: must be < half the smallest size ({0.5 * self.value('size').min()}), "
                             f"got {self.value('radius')}")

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


@register
class Cylinder(Primitive):
    """Capped cylinder along z, centred on its height."""
    type_name = "cylinder"
    spec = {"radius": ("scalar", POS, 0.5), "height": ("scalar", POS, 1.0)}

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


@register
class Capsule(Primitive):
    """Segment a-b swept by a ball of ``radius``."""
    type_name = "capsule"
    spec = {"a": ("vec3", COORD, (0.0, 0.0, -0.5)), "b": ("vec3", COORD, (0.0, 0.0, 0.5)),
            "radius": ("scalar", POS, 0.25)}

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


@register
class Torus(Primitive):
    """Ring in the xy plane: tube of ``minor_radius`` around a circle of ``major_radius``."""
    type_name = "torus"
    spec = {"major_radius": ("scalar", POS, 1.0), "minor_radius": ("scalar", POS, 0.25)}

    def _check(self):
        if self.value("minor_radius") >= self.value("major_radius"):
            raise ValueError(f"minor_radius: must be < major_radius ({self.value('major_radius')}), "
                             f"got {self.value('minor_radius')}")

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


@register
class Cone(Primitive):
    """Capped cone along z: ``radius`` at the bottom, ``top_radius`` at the top, centred on its height."""
    type_name = "cone"
    spec = {"radius": ("scalar", POS, 0.5), "height": ("scalar", POS, 1.0),
            "top_radius": ("scalar", NONNEG, 0.0)}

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


@register
class Ellipsoid(Primitive):
    """Axis-aligned ellipsoid. The SDF is a conservative bound (``exact = False``), 1-Lipschitz."""
    type_name = "ellipsoid"
    exact = False
    spec = {"radii": ("vec3", POS, (1.0, 0.5, 0.25))}

    def _local(self, q, p):
        r = self._v("radii", p)
        rmin = fmin(fmin(r.x, r.y), r.z)
        # (|q/r| - 1) rmin, with q scaled down (rmin/r <= 1) instead of up: q/r's float32 square
        # overflows far from a thin ellipsoid.
        return safe_norm(q * (rmin / r)) - rmin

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


@register
class Plane(Primitive):
    """Half-space ``dot(p - center, n) <= offset`` (n = normalized ``normal``); unbounded.

    The normal is stored normalized (in float64, so tiny or huge components keep their direction)."""
    type_name = "plane"
    spec = {"normal": ("vec3", {"nonzero": True}, (0.0, 0.0, 1.0)), "offset": ("scalar", COORD, 0.0)}

    def _adjust(self, pname, v):
        return unit_vector(v) if pname == "normal" else v

    def _local(self, q, p):
        n = self._v("normal", p)
        return dr.dot(q, n) / safe_norm(n) - self._f("offset", p)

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


# ---------------------------------------------------------------------------------------------
# Public constructors (explicit signatures for users; the classes validate)
# ---------------------------------------------------------------------------------------------

def sphere(radius=1.0, center=(0, 0, 0), name=None, albedo=DEFAULT_ALBEDO) -> Sphere:
    """Sphere of ``radius`` (exact)."""
    return Sphere(radius=radius, center=center, name=name, albedo=albedo)


def box(size=(1, 1, 1), center=(0, 0, 0), name=None, albedo=DEFAULT_ALBEDO) -> Box:
    """Axis-aligned box of full edge lengths ``size`` (a number gives a cube), centred (exact)."""
    return Box(size=size, center=center, name=name, albedo=albedo)


def rounded_box(size=(1, 1, 1), radius=0.1, center=(0, 0, 0), name=None, albedo=DEFAULT_ALBEDO) -> RoundedBox:
    """Box of outer ``size`` with edges rounded by ``radius`` (exact)."""
    return RoundedBox(size=size, radius=radius, center=center, name=name, albedo=albedo)


def cylinder(radius=0.5, height=1.0, center=(0, 0, 0), name=None, albedo=DEFAULT_ALBEDO) -> Cylinder:
    """Capped cylinder along z, centred on its height (exact)."""
    return Cylinder(radius=radius, height=height, center=center, name=name, albedo=albedo)


def capsule(a=(0, 0, -0.5), b=(0, 0, 0.5), radius=0.25, center=(0, 0, 0), name=None,
            albedo=DEFAULT_ALBEDO) -> Capsule:
    """Capsule around the segment a-b (exact)."""
    return Capsule(a=a, b=b, radius=radius, center=center, name=name, albedo=albedo)


def torus(major_radius=1.0, minor_radius=0.25, center=(0, 0, 0), name=None, albedo=DEFAULT_ALBEDO) -> Torus:
    """Torus with its ring in the xy plane (exact)."""
    return Torus(major_radius=major_radius, minor_radius=minor_radius, center=center, name=name, albedo=albedo)


def cone(radius=0.5, height=1.0, top_radius=0.0, center=(0, 0, 0), name=None, albedo=DEFAULT_ALBEDO) -> Cone:
    """Capped cone along z, base (``radius``) at the bottom, centred on its height (exact)."""
    return Cone(radius=radius, height=height, top_radius=top_radius, center=center, name=name, albedo=albedo)


def ellipsoid(radii=(1.0, 0.5, 0.25), center=(0, 0, 0), name=None, albedo=DEFAULT_ALBEDO) -> Ellipsoid:
    """Axis-aligned ellipsoid (a distance *bound*, flagged by ``exact = False``)."""
    return Ellipsoid(radii=radii, center=center, name=name, albedo=albedo)


def plane(normal=(0, 0, 1), offset=0.0, center=(0, 0, 0), name=None, albedo=DEFAULT_ALBEDO) -> Plane:
    """Half-space below the plane ``dot(p - center, n) = offset`` (exact)."""
    return Plane(normal=normal, offset=offset, center=center, name=name, albedo=albedo)


halfspace = plane
