"""Rigid transforms and uniform scale, acting on the query point (distances stay exact)."""

from __future__ import annotations

import math

import drjit as dr
import numpy as np

from .nodes import (
    MAX_LENGTH,
    CompositeNode,
    Node,
    check_vec3,
    register,
    rotation_matrix,
    to_numpy,
    transform_bounds,
)
from .walk import MAP


def _unit(a: np.ndarray) -> np.ndarray:
    """``a / |a|``, leaving an already unit vector bit for bit as it is: normalizing twice can move
    the last bit, and a saved scene must reload exactly."""
    n = np.linalg.norm(a)
    return a if abs(n - 1.0) <= 1e-15 else a / n


class Transform(CompositeNode):
    """One child seen through a point map."""

    def __init__(self, child: Node, name=None):
        super().__init__(name=name, children=(child,))

    @property
    def child(self) -> Node:
        return self.children[0]

    # -- the MAP protocol (sdfcsg.program.walk) -------------------------------------------------
    role = MAP

    def child_point(self, p):
        """The point the child is evaluated at: the inverse map of ``p``."""
        raise NotImplementedError

    def parent_distance(self, d, p):
        return d

    def child_cutoff(self, D, p):
        """Rigid maps keep distances: the child's cutoff is ``D`` (None, exact, by default)."""
        return None

    def map_bound(self, b):
        """The bound of this node given its child's bound ``b`` (None: none, also by default)."""
        return None

    def lower_bound(self, child_bounds):
        return self.map_bound(child_bounds[0])

    def _fields(self):
        return {**self._own_fields(), "child": self.child.to_dict()}

    @classmethod
    def build(cls, children, fields):
        return cls(children[0], **fields)


class _Linear(Transform):
    """A transform x -> M x with an orthogonal ``matrix()``: bounds are the mapped child box."""

    def axis_vector(self, p):
        """The fixed unit ``axis`` in ``p``'s precision (a kernel constant here; the tape
        evaluator, :mod:`sdfcsg.program.tape`, reads it from its buffer instead)."""
        return type(p)(*[float(x) for x in self.axis])

    def matrix(self) -> np.ndarray:
        raise NotImplementedError

    def sublevel_bounds(self, level):
        lo, hi = self.child.sublevel_bounds(level)
        return transform_bounds(lo, hi, self.matrix())

    def map_bound(self, b):
        if b is None:
            return None
        lo, hi, a, beta = b
        lo2, hi2 = transform_bounds(lo, hi, self.matrix())
        return lo2, hi2, a, beta


@register
class Translate(Transform):
    type_name = "translate"
    constraints = {"offset": {"length": True}}

    def __init__(self, child, offset, name=None):
        super().__init__(child, name=name)
        self._store("offset", "vec3", offset)

    def child_point(self, p):
        return p - self.param("offset", p)

    def sublevel_bounds(self, level):
        lo, hi = self.child.sublevel_bounds(level)
        t = to_numpy(self._params["offset"])
        return lo + t, hi + t

    def _to_manifold(self, segments):
        return self.child._to_manifold(segments).translate(tuple(to_numpy(self._params["offset"])))

    def child_cutoff(self, D, p):
        return D

    def map_bound(self, b):
        if b is None:
            return None
        lo, hi, a, beta = b
        t = self.value("offset")
        return lo + t, hi + t, a, beta

    def _own_fields(self):
        return {"offset": to_numpy(self._params["offset"]).tolist()}


@register
class Rotate(_Linear):
    """Rotation by ``angle`` degrees about the unit ``axis`` through the origin (axis is fixed).

    An angle beyond +-360 is stored reduced modulo 360 (in float64, exactly: the float32 kernels
    would lose its fraction, or overflow in ``sin``/``cos``)."""
    type_name = "rotate"
    main_param = "angle"

    def __init__(self, child, angle, axis=(0, 0, 1), name=None):
        super().__init__(child, name=name)
        self._store("angle", "scalar", angle)
        a = check_vec3(axis, "axis", nonzero=True)
        self.axis = _unit(a)

    def _adjust(self, pname, v):
        return math.fmod(v, 360.0) if abs(v) > 360.0 else v

    def matrix(self) -> np.ndarray:
        return rotation_matrix(self.axis, to_numpy(self._params["angle"]))

    def child_point(self, p):
        # Rodrigues with -angle: the child is evaluated at R^-1 p.
        theta = self.param("angle", p) * (np.pi / 180.0)
        c, s = dr.cos(theta), -dr.sin(theta)
        k = self.axis_vector(p)
        return p * c + dr.cross(k, p) * s + k * (dr.dot(k, p) * (1.0 - c))

    def _to_manifold(self, segments):
        M = np.hstack([self.matrix(), np.zeros((3, 1))])
        return self.child._to_manifold(segments).transform(M)

    def child_cutoff(self, D, p):
        return D

    def _own_fields(self):
        return {"angle": to_numpy(self._params["angle"]), "axis": self.axis.tolist()}


@register
class Scale(Transform):
    """Uniform scale by ``factor`` > 0 about the origin: ``s * f(p / s)``.

    The factor is a length ratio in [MIN_LENGTH, MAX_LENGTH], and the scaled child must stay
    within +-MAX_LENGTH. The child sees ``p / s``: a small factor enlarges far points (with
    ``s = 1e-12``, world points beyond about 1e7 overflow the child's float32 squares)."""
    type_name = "scale"
    main_param = "factor"
    constraints = {"factor": {"positive": True, "length": True}}
    checks_subtree = True

    def __init__(self, child, factor, name=None):
        super().__init__(child, name=name)
        self._store("factor", "scalar", factor)
        self._check()

    def _check(self):
        # The scaled child must stay within MAX_LENGTH (its coordinates are squared in float32).
        s = to_numpy(self._params["factor"])
        lo, hi = self.child.bounds()
        ext = np.concatenate([lo, hi])
        ext = np.abs(ext[np.isfinite(ext)])
        extent = float(ext.max()) if ext.size else 0.0
        if extent * s > MAX_LENGTH:
            raise ValueError(f"factor: {s:g} scales the child (extent {extent:g}) beyond +-{MAX_LENGTH:g} "
                             f"(MAX_LENGTH: float32 squares of coordinates must stay finite)")

    def child_point(self, p):
        return p / self.param("factor", p)

    def parent_distance(self, d, p):
        return d * self.param("factor", p)

    def sublevel_bounds(self, level):
        # s f(p/s) < level  <=>  p/s in {f < level/s}.
        s = to_numpy(self._params["factor"])
        lo, hi = self.child.sublevel_bounds(level / s)
        return lo * s, hi * s

    def _to_manifold(self, segments):
        return self.child._to_manifold(segments).scale(to_numpy(self._params["factor"]))

    def child_cutoff(self, D, p):
        # s f(p/s) < D  <=>  f(p/s) < D/s.
        return D / self.param("factor", p)

    def map_bound(self, b):
        if b is None:
            return None
        lo, hi, a, beta = b
        s = self.value("factor")
        return lo * s, hi * s, a, beta * s

    def _own_fields(self):
        return {"factor": to_numpy(self._params["factor"])}


@register
class Mirror(_Linear):
    """Reflection across the plane through the origin with normal ``axis`` (fixed)."""
    type_name = "mirror"

    def __init__(self, child, axis, name=None):
        super().__init__(child, name=name)
        a = check_vec3(axis, "axis", nonzero=True)
        self.axis = _unit(a)

    def matrix(self) -> np.ndarray:
        n = self.axis
        return np.eye(3) - 2.0 * np.outer(n, n)

    def child_point(self, p):
        n = self.axis_vector(p)
        return p - n * (2.0 * dr.dot(p, n))

    def _to_manifold(self, segments):
        return self.child._to_manifold(segments).mirror(tuple(self.axis))

    def child_cutoff(self, D, p):
        return D

    def _own_fields(self):
        return {"axis": self.axis.tolist()}
