"""Parameter rules that involve several parameters of a node, and the clamp that keeps fitted
values inside every rule.

A node's single-parameter rules are its ``constraints`` (keywords of ``check_scalar`` and
``check_vec3``: positive, non-negative, in [0, 1], ...); a rule between two parameters of one
node (a torus' ``minor_radius < major_radius``) is a :class:`Below` in the node type's
``cross_rules``. Both are written once and serve twice: construction and ``set_params`` refuse
values outside them, and :func:`clamp_params` moves an optimizer's step back inside them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import drjit as dr
import numpy as np

from ..backend import Array3f, Array3f64
from .nodes import Node

#: Smallest value a positive parameter is clamped to after a step.
MIN_POSITIVE = 1e-3
#: Cross-constraints are kept strict by this relative margin (torus minor < major, ...).
STRICT_MARGIN = 1e-3


def _smallest(v):
    """The smallest component of a Dr.Jit 3-vector; a scalar itself."""
    if isinstance(v, (Array3f, Array3f64)):
        return dr.minimum(dr.minimum(v.x, v.y), v.z)
    return v


@dataclass(frozen=True)
class Below:
    """The rule ``small < factor * big`` between two parameters of one node (``big``: the
    smallest component of a vector). ``bound``: how messages name the right-hand side."""

    small: str
    big: str
    factor: float = 1.0
    bound: str = ""

    def check(self, node: Node) -> None:
        """Raise ValueError, naming ``small``, where the node's values break the rule."""
        limit = self.factor * float(np.min(node.value(self.big)))
        v = node.value(self.small)
        if v >= limit:
            raise ValueError(f"{self.small}: must be < {self.bound or self.big} ({limit}), got {v}")

    def clamp(self, pname: str, v, get, margin: float):
        """``v``, the new value of ``pname``, moved inside the rule with the relative ``margin``.

        ``get(name)``: another parameter's new value; ``get.fitted(name)``: whether it is one of
        the values being clamped. When both sides are fitted, ``small`` gives way.
        """
        m = 1 - margin
        if pname == self.small:
            return dr.minimum(v, m * self.factor * _smallest(get(self.big)))
        if pname == self.big and not get.fitted(self.small):
            return dr.maximum(v, get(self.small) * (1.0 / self.factor) / m)
        return v


def clamp_simple(rules: dict, v):
    """``v`` moved inside the single-parameter ``rules`` (a node type's ``constraints`` entry)."""
    if rules.get("positive"):
        v = dr.maximum(v, MIN_POSITIVE)
    if rules.get("nonnegative"):
        v = dr.maximum(v, 0.0)
    if rules.get("unit_interval"):
        v = dr.clip(v, 0.0, 1.0)
    return v


class _Getter:
    """Parameter values of one node: the new (clamped) value when fitted, else the current one."""

    def __init__(self, node, prefix, values):
        self.node, self.prefix, self.values = node, prefix, values

    def fitted(self, name):
        return f"{self.prefix}.{name}" in self.values

    def __call__(self, name):
        return dr.detach(self.values.get(f"{self.prefix}.{name}", self.node._params[name]))


def clamp_params(body: Node, values: dict[str, Any]) -> dict[str, Any]:
    """``values`` (key -> Dr.Jit variable) moved back inside the parameter constraints.

    Positive parameters stay >= :data:`MIN_POSITIVE`, non-negative ones >= 0, albedos in [0, 1];
    torus ``minor_radius < major_radius`` and rounded-box ``radius < size/2`` are kept strict
    (by :data:`STRICT_MARGIN`) by clamping the fitted parameter; when both are fitted, the minor
    radius (the rounding radius) gives way.
    """
    nodes = body.node_keys()
    simple = {}
    for key, v in values.items():
        prefix, _, pname = key.rpartition(".")
        simple[key] = clamp_simple(nodes[prefix].constraints.get(pname, {}), v)
    out = {}
    for key, v in simple.items():
        prefix, _, pname = key.rpartition(".")
        node = nodes[prefix]
        get = _Getter(node, prefix, simple)
        for rule in node.cross_rules:
            v = rule.clamp(pname, v, get, STRICT_MARGIN)
        out[key] = v
    return out
