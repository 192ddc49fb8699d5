"""The primitive base class: parameters from a ``spec``, the centre, the albedo, and the hooks
each primitive fills in (distance, box, mesh, interior point, cross-parameter rules)."""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np

from ..geometry import finite_box
from ..nodes import DEFAULT_ALBEDO, Node

#: A positive length (in [MIN_LENGTH, MAX_LENGTH]), a non-negative one, a coordinate.
POS = {"positive": True, "length": True}
NONNEG = {"nonnegative": True, "length": True}
COORD = {"length": True}


class Primitive(Node):
    """A leaf solid. ``spec`` lists its own parameters: name -> (kind, rules, default); the rules
    are :func:`check_scalar`/:func:`check_vec3` keywords, applied by the constructor and by
    ``set_params`` alike, as are the :class:`~sdfcsg.program.constraints.Below` rules between
    parameters in ``cross_rules``.

    A primitive type fills in ``_local(q, p)`` (the distance at ``q``, the query point ``p``
    relative to the centre), ``_local_bounds()`` and ``_local_manifold(segments)`` (box and
    exact mesh about the centre), and where it can, :meth:`interior_point`. Registered with
    ``@register``, it is a node type of the scene file, the CLI and the editor.
    """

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

    def _check(self):
        for rule in self.cross_rules:
            rule.check(self)

    def interior_point(self) -> tuple[np.ndarray, float] | None:
        """``(a, fa)``: a point inside the solid and an upper bound of its SDF there, or None
        where the type gives none. Unions bound their SDF from above with them."""
        return None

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

    def lower_bound(self, child_bounds=()):
        """An exact primitive with finite bounds: ``f >= dist(p, box)`` outside its box."""
        if type(self).leaf_distance_albedo is not Primitive.leaf_distance_albedo or not self.exact:
            return None
        lo, hi = self.bounds()
        return (lo, hi, 1.0, 0.0) if finite_box(lo, hi) else None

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
