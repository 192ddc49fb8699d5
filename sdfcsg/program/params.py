"""Parameter handling of nodes: reading, checking and replacing their Dr.Jit variables.

:class:`ParamsMixin` is a base of :class:`sdfcsg.program.nodes.Node`; it holds the methods that
deal with ``self._params`` (name -> float32 Dr.Jit variable of width 1) and with the values
derived from them (memos kept until the variables change, see :func:`sdfcsg.program.checks.cached`).
"""

from __future__ import annotations

import threading
from typing import Any, ClassVar

import drjit as dr
import numpy as np

from ..backend import Array3f, Float
from .checks import _current_indices, cached, check_scalar, check_vec3, scalar_param, to_numpy, value_key, vec3_param
from .geometry import points_like

#: Lock held by :meth:`ParamsMixin.set_params` while it validates and swaps parameter values;
#: renderers hold it while they read them, so a ``set_params`` from another thread waits for the frame.
PARAMS_LOCK = threading.RLock()


class ParamsMixin:
    """Parameter methods of a node (see the module doc); needs ``_params``, ``_memo``,
    ``constraints``, ``_subtree()`` and ``node_keys()`` of :class:`sdfcsg.program.nodes.Node`."""

    def param(self, key: str, p):
        """Parameter ``key`` as a Dr.Jit variable in the precision of the points ``p`` (the
        stored variable itself for float32 points): what evaluators read in kernels."""
        v = self._params[key]
        F, A = points_like(p)
        if isinstance(v, Float):
            return v if F is Float else F(v)
        return v if A is Array3f else A(v)

    # Shorthands of :meth:`param` for the formulas of subclasses.
    _f = param
    _v = param

    def value(self, key: str):
        """Parameter ``key`` read back: a float for scalars, a numpy (3,) array for vectors."""
        return to_numpy(self._params[key])

    def own_params(self) -> dict:
        """This node's own parameters, name -> Dr.Jit variable (a new dict; :meth:`params` has the
        whole subtree's by dotted key)."""
        return dict(self._params)

    def memo(self, name: str, compute):
        """``compute()``, kept until one of this node's own parameters changes (values derived
        from parameters that every frame needs, such as primitive boxes; see :func:`cached`)."""
        return cached(self._memo, name, tuple(self._params.values()), compute)

    def subtree_memo(self, name: str, compute, values=None, key=None):
        """``compute()``, kept until a parameter of this node or below changes (values a frame
        derives from the whole subtree: its bounds, its pruning boxes; see :func:`cached`).
        ``values``: ``self.param_values()`` where the caller already has it; ``key``:
        ``self.values_key(values)``, where it has that too (one look at the variables for
        several memos)."""
        # id(self) in the key: shallow copies of a node share its memo dict (sdfcsg.compare).
        values = self.param_values() if values is None else values
        return cached(self._memo, ("subtree", name, id(self)), values, compute,
                      self.values_key(values) if key is None else key)

    def values_key(self, values=None) -> tuple[list, list]:
        """:func:`value_key` of ``self.param_values()`` (or ``values``, the same list), made once
        per state of the subtree's parameters and shared by its memos."""
        values = self.param_values() if values is None else values
        k = ("values_key", id(self))
        hit = self._memo.get(k)
        if hit is None or hit[1] != _current_indices(values):
            hit = self._memo[k] = value_key(values)
        return hit

    def param_values(self) -> list:
        """The parameter arrays of this subtree, in the order of ``params()`` (without building
        the keys: per-frame code needs only the variables)."""
        return [v for n in self._subtree() for v in n._params.values()]

    def grad_enabled(self, values=None) -> bool:
        """Whether a parameter of this node or below has gradients enabled (``values``:
        ``self.param_values()`` where the caller already has it)."""
        return any(dr.grad_enabled(v) for v in (self.param_values() if values is None else values))


    def params(self) -> dict[str, Any]:
        """Differentiable parameters by dotted key (``"ball.radius"``): the live Dr.Jit variables."""
        return {f"{k}.{pk}": pv for k, n in self.node_keys().items() for pk, pv in n._params.items()}

    def set_params(self, values: dict[str, Any]) -> None:
        """Replace parameters by dotted key; values are numbers/vectors or Dr.Jit variables.

        Constraints (positive radii, ...) are checked as the constructors check them; nothing is
        changed if any value is bad. Holds :data:`PARAMS_LOCK` while it checks and swaps.
        """
        if not isinstance(values, dict):
            raise TypeError(f"values: expected a dict of dotted key -> value (as body.params() gives), "
                            f"got {type(values).__name__}")
        with PARAMS_LOCK:
            self._set_params(values)

    def _set_params(self, values: dict[str, Any]) -> None:
        nodes = self.node_keys()
        staged = []
        for key, value in values.items():
            if not isinstance(key, str):
                raise TypeError(f"values: keys must be dotted parameter names, got {key!r}")
            prefix, _, pname = key.rpartition(".")
            node = nodes.get(prefix)
            if node is None or pname not in node._params:
                raise KeyError(f"{key!r}: no such parameter (have {sorted(self.params())})")
            staged.append((node, pname, node._coerce_param(pname, value, key)))
        old = [(node, pname, node._params[pname]) for node, pname, _ in staged]
        for node, pname, v in staged:
            node._params[pname] = v
        # Cross-parameter rules (torus minor < major, ...) need the new values together; rules on
        # a subtree (a scale's extent) see a change anywhere below.
        prefix = {id(n): k for k, n in nodes.items()}
        check = {id(n): n for n, _, _ in staged}
        check.update((id(n), n) for n in nodes.values() if n.checks_subtree)
        for node in check.values():
            try:
                node._check()
            except ValueError as e:
                for n, pname, v in old:
                    n._params[pname] = v
                raise ValueError(f"{prefix[id(node)]}.{e}") from None

    #: Whether :meth:`_check` reads the subtree's parameters (``set_params`` then runs it on any change).
    checks_subtree: ClassVar[bool] = False

    def _check(self):
        """Cross-parameter checks, run on construction and by ``set_params`` (raise ValueError)."""

    def _adjust(self, pname: str, v):
        """The value stored for the checked float64 value ``v`` of ``pname`` (a plane normal is
        normalized, an angle reduced): done in float64 before the float32 rounding. For a vector,
        the adjusted value must be a positive multiple of ``v``."""
        return v

    def _store(self, pname: str, kind: str, value, **extra) -> None:
        """Check and store parameter ``pname`` (``kind``: ``"scalar"`` or ``"vec3"``) as
        ``set_params`` does (``extra``: constructor-only rules, such as ``scalar_ok``)."""
        self._params[pname] = self._coerce(pname, kind, value, pname, extra)

    def _coerce_param(self, pname: str, value, key: str):
        kind = "scalar" if isinstance(self._params[pname], Float) else "vec3"
        return self._coerce(pname, kind, value, key, {})

    def _coerce(self, pname: str, kind: str, value, key: str, extra: dict):
        rules = {**self.constraints.get(pname, {}), **extra}
        check = check_scalar if kind == "scalar" else check_vec3
        if dr.is_array_v(value) and dr.width(value) == 1 and dr.grad_enabled(value):
            # An attached variable (e.g. from an optimizer): keep it, so gradients flow.
            val = check(to_numpy(value), key, **rules)
            new = self._adjust(pname, val)
            var = Float(value) if kind == "scalar" else Array3f(value)
            if kind == "scalar" and new != val:  # same derivative, shifted value
                var = Float(new) + (var - dr.detach(var))
            elif kind == "vec3" and not np.array_equal(new, val):
                var = var * Float(float(np.linalg.norm(new) / np.linalg.norm(val)))
            return var
        v = self._adjust(pname, check(value, key, **rules))
        return scalar_param(v) if kind == "scalar" else vec3_param(v)

