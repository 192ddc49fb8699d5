"""The ``sdfcsg_body`` shape plugin: a CSG body in a Mitsuba scene dictionary.

Mitsuba 3.9 cannot run shapes written in Python and a scene property cannot carry a Python
object, so a body enters a scene in two parts:

* :func:`register_body` files the user's node object under a string key in a module-level
  registry (weak: the registry never keeps a body alive; the integrator that renders it holds it);
* the shape factory turns ``{"type": "sdfcsg_body", "body": key, "bsdf": ...}`` into a native
  *proxy*: the body's bounding-box cube carrying the BSDF and the dictionary id. The proxy makes
  the scene bounds right and lets the integrator find the body; the ``sdfcsg`` integrator never
  shades it (native rays skip proxies, the body itself is sphere traced).
"""

from __future__ import annotations

import itertools
import weakref

import drjit as dr
import mitsuba as mi
import numpy as np

_BODIES: "weakref.WeakValueDictionary[str, object]" = weakref.WeakValueDictionary()
_KEYS: "weakref.WeakKeyDictionary[object, str]" = weakref.WeakKeyDictionary()
#: Mitsuba registry index of a proxy -> (shape id, body key). Indices are checked against the
#: shape id when used, since a dead proxy's index may be reused.
_PROXIES: dict[int, tuple[str, str]] = {}
_COUNTER = itertools.count()

#: Padding of the proxy cube and of the tracing box around the body's bounds.
BOUNDS_PAD = 1e-3
#: Half edge of the proxy of an unbounded body (a plane).
UNBOUNDED_EXTENT = 100.0


def register_body(body) -> str:
    """Registry key of ``body`` (the same node always gets the same key)."""
    from sdfcsg.program.nodes import Node

    if not isinstance(body, Node):
        raise TypeError(f"body: expected an sdfcsg node, got {type(body).__name__}")
    key = _KEYS.get(body)
    if key is None:
        key = f"sdfcsg-body-{next(_COUNTER)}"
        _KEYS[body] = key
        _BODIES[key] = body
    return key


def lookup_body(key: str):
    """The node registered under ``key``; KeyError naming it when it is gone."""
    body = _BODIES.get(key)
    if body is None:
        raise KeyError(f"body: no live sdfcsg body is registered as {key!r} (use sdfcsg.render.csg_shape(body) "
                       f"and keep the node alive until the scene is loaded)")
    return body


def shape_index(shape) -> int:
    """Mitsuba's registry index of a shape (what a ShapePtr lane holds)."""
    return int(dr.reinterpret_array(mi.UInt32, mi.ShapePtr(shape))[0])


def proxy_box(body) -> tuple[np.ndarray, np.ndarray]:
    """The (padded, finite) box the proxy covers; empty bodies get a tiny box at the origin."""
    lo, hi = body.bounds()
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    if np.any(lo > hi):
        return np.full(3, -BOUNDS_PAD), np.full(3, BOUNDS_PAD)
    lo = np.clip(lo, -UNBOUNDED_EXTENT, UNBOUNDED_EXTENT) - BOUNDS_PAD
    hi = np.clip(hi, -UNBOUNDED_EXTENT, UNBOUNDED_EXTENT) + BOUNDS_PAD
    return lo, hi


def _factory(props: "mi.Properties"):
    if "body" not in props:
        raise ValueError(f"{props.id() or 'sdfcsg shape'}: body: missing (a key from sdfcsg.render.csg_shape)")
    key = props["body"]
    if not isinstance(key, str):
        raise TypeError(f"body: expected a registry key string, got {type(key).__name__}")
    body = lookup_body(key)
    lo, hi = proxy_box(body)
    c, h = 0.5 * (lo + hi), 0.5 * (hi - lo)
    d = {"type": "cube", "to_world": mi.ScalarTransform4f().translate(c.tolist()).scale(h.tolist())}
    if props.id():
        d["id"] = props.id()
    if "bsdf" in props:
        d["bsdf"] = props["bsdf"]
    for k in props.keys():  # anything else would be silently ignored: refuse it instead
        if k not in ("body", "bsdf"):
            raise ValueError(f"{props.id() or 'sdfcsg shape'}: unknown property {k!r} (expected body, bsdf)")
    # This factory runs inside the scene's own (parallel) load: a nested parallel load here was
    # the suspect of an intermittent failure of a plugin loaded beside it ("basic_string::_M_create").
    proxy = mi.load_dict(d, parallel=False)
    _PROXIES[shape_index(proxy)] = (proxy.id(), key)
    return proxy


def proxies_in(scene) -> list[tuple[object, str]]:
    """(proxy shape, body key) for every sdfcsg proxy of ``scene``."""
    out = []
    for s in scene.shapes():
        entry = _PROXIES.get(shape_index(s))
        if entry is not None and entry[0] == s.id() and entry[1] in _BODIES:
            out.append((s, entry[1]))
    return out


#: Plugin names are shared between shapes and integrators, so the shape cannot also be "sdfcsg".
SHAPE_TYPE = "sdfcsg_body"
mi.register_shape(SHAPE_TYPE, _factory)
