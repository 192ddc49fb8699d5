"""Checks of a scene's Mitsuba parts (lights, background, extra shapes, ``to_world``) and the
:class:`SceneError` they raise; used by :class:`sdfcsg.scene.Scene` and the scene file loader.

Errors name the JSON path of the bad value (``lights[0].direction: must be a non-zero vector``).
"""

from __future__ import annotations

import json
import re
from typing import Any

import numpy as np

from .nodes import check_scalar, check_vec3

#: Light type -> {field: kind}: the Mitsuba emitters that need no shape. ``to_world`` takes the
#: renderer's JSON form (``{"translate": [..], "rotate": {"axis": [..], "angle": deg}, "scale": s}``
#: or a 4x4 nested list), as do the ``to_world`` entries of extra shapes.
LIGHT_TYPES: dict[str, dict[str, str]] = {
    "constant": {"radiance": "spectrum"},
    "directional": {"irradiance": "spectrum", "direction": "direction", "to_world": "transform"},
    "point": {"intensity": "spectrum", "position": "point", "to_world": "transform"},
    "spot": {"intensity": "spectrum", "cutoff_angle": "angle", "beam_width": "angle", "to_world": "transform"},
}


class SceneError(ValueError):
    """A bad scene file or scene description; ``path`` is the JSON path of the bad value."""

    def __init__(self, message: str, path: str | None = None):
        super().__init__(message)
        self.path = path


def _err(path: str, msg: str) -> SceneError:
    return SceneError(f"{path}: {msg}", path)


def _kind(v) -> str:
    """JSON name of a value's type, for messages."""
    for t, name in ((bool, "a boolean"), (str, "a string"), (dict, "an object"), (list, "a list"),
                    ((int, float), "a number")):
        if isinstance(v, t):
            return name
    return "null" if v is None else type(v).__name__


def _key_path(path: str, key: str) -> str:
    if re.fullmatch(r"[A-Za-z_]\w*", key):
        return f"{path}.{key}" if path else key
    return f"{path}[{json.dumps(key)}]"


def _checked(fn, value, path, **rules):
    """Run a ``nodes.check_*`` validator, turning its errors (which name ``path``) into SceneError."""
    try:
        return fn(value, path, **rules)
    except (ValueError, TypeError) as e:
        msg = str(e)  # starts with ``path`` or a component of it (``path[1]: ...``)
        where = msg.split(": ", 1)[0] if msg.startswith(path) else path
        raise SceneError(msg if msg.startswith(path) else f"{path}: {msg}", where) from None


def check_rgb(value, path) -> list[float]:
    """Three finite numbers >= 0 (an RGB colour or radiance)."""
    v = _checked(check_vec3, value, path)
    if np.any(v < 0):
        raise _err(path, f"components must be >= 0, got {v.tolist()}")
    return v.tolist()


def _spectrum(value, path):
    """A number >= 0, an [r, g, b] list, or ``{"type": "rgb", "value": [r, g, b]}`` (Mitsuba's form)."""
    if isinstance(value, dict):
        if value.get("type") != "rgb" or set(value) != {"type", "value"}:
            raise _err(path, f'expected {{"type": "rgb", "value": [r, g, b]}}, got {value!r}')
        return {"type": "rgb", "value": check_rgb(value["value"], f"{path}.value")}
    if isinstance(value, (list, tuple, np.ndarray)):
        # Mitsuba reads a plain list as a vector, not a colour: give it the rgb wrapper.
        return {"type": "rgb", "value": check_rgb(value, path)}
    return _checked(check_scalar, value, path, nonnegative=True)


def check_lights(lights, path: str = "lights") -> list[dict]:
    """Validated copies of Mitsuba emitter dicts (see :data:`LIGHT_TYPES`)."""
    if not isinstance(lights, (list, tuple)):
        raise _err(path, f"expected a list of light objects, got {_kind(lights)}")
    out = []
    for i, light in enumerate(lights):
        p = f"{path}[{i}]"
        if not isinstance(light, dict):
            raise _err(p, f"expected a light object {{\"type\": ...}}, got {_kind(light)}")
        kind = light.get("type")
        if kind not in LIGHT_TYPES:
            raise _err(f"{p}.type", f"expected one of {sorted(LIGHT_TYPES)}, got {kind!r}")
        spec = LIGHT_TYPES[kind]
        new: dict[str, Any] = {"type": kind}
        for key, value in light.items():
            kp = _key_path(p, str(key))
            if key == "type":
                continue
            if key == "id":
                if not isinstance(value, str) or not value:
                    raise _err(kp, f"expected a non-empty string, got {value!r}")
                new[key] = value
            elif spec.get(key) == "spectrum":
                new[key] = _spectrum(value, kp)
            elif spec.get(key) == "direction":
                new[key] = _checked(check_vec3, value, kp, nonzero=True).tolist()
            elif spec.get(key) == "point":
                new[key] = _checked(check_vec3, value, kp).tolist()
            elif spec.get(key) == "angle":
                new[key] = _checked(check_scalar, value, kp, positive=True)
                if not new[key] < 180:
                    raise _err(kp, f"must be < 180 degrees, got {new[key]}")
            elif spec.get(key) == "transform":
                new[key] = check_transform(value, kp)
            else:
                raise _err(kp, f"unknown field for a {kind} light (allowed: {', '.join(sorted(spec) + ['id'])})")
        out.append(new)
    return out


def check_shapes(shapes, path: str = "shapes") -> dict[str, dict]:
    """Validated copy of ``{id: Mitsuba shape dict}``; the dicts are passed to Mitsuba as they are."""
    if not isinstance(shapes, dict):
        raise _err(path, f"expected an object of id -> shape, got {_kind(shapes)}")
    out = {}
    for sid, shape in shapes.items():
        p = _key_path(path, str(sid))
        if not isinstance(sid, str) or not sid:
            raise _err(p, f"shape id must be a non-empty string, got {sid!r}")
        if not isinstance(shape, dict):
            raise _err(p, f"expected a Mitsuba shape object {{\"type\": ...}}, got {_kind(shape)}")
        if not isinstance(shape.get("type"), str) or not shape["type"]:
            raise _err(f"{p}.type", f"expected a Mitsuba shape type name, got {shape.get('type')!r}")
        out[sid] = dict(shape)
        if "to_world" in shape:
            out[sid]["to_world"] = check_transform(shape["to_world"], f"{p}.to_world")
    return out


def check_transform(value, path: str):
    """A ``to_world`` in the renderer's JSON form (or a Mitsuba transform object, kept as is)."""
    if "Transform" in type(value).__name__:
        return value
    if isinstance(value, (list, tuple)):
        rows = [_checked(_row4, r, f"{path}[{i}]") for i, r in enumerate(value)]
        if len(rows) != 4:
            raise _err(path, f"expected a 4x4 matrix (4 rows), got {len(rows)} rows")
        return rows
    if not isinstance(value, dict):
        raise _err(path, 'expected a 4x4 matrix or {"translate": .., "rotate": .., "scale": ..}, '
                         f"got {_kind(value)}")
    out: dict[str, Any] = {}
    for k, v in value.items():
        kp = _key_path(path, str(k))
        if k == "translate":
            out[k] = _checked(check_vec3, v, kp).tolist()
        elif k == "rotate":
            if not isinstance(v, dict) or set(v) != {"axis", "angle"}:
                raise _err(kp, f'expected {{"axis": [x, y, z], "angle": degrees}}, got {v!r}')
            out[k] = {"axis": _checked(check_vec3, v["axis"], f"{kp}.axis", nonzero=True).tolist(),
                      "angle": _checked(check_scalar, v["angle"], f"{kp}.angle")}
        elif k == "scale":
            s = _checked(check_vec3, v, kp, scalar_ok=True)
            if np.any(s == 0):
                raise _err(kp, f"components must be non-zero, got {s.tolist()}")
            out[k] = s.tolist() if isinstance(v, (list, tuple, np.ndarray)) else float(s[0])
        else:
            raise _err(kp, "unknown transform field (allowed: translate, rotate, scale)")
    return out


def _row4(row, path):
    if isinstance(row, (str, bytes)) or not hasattr(row, "__len__") or len(row) != 4:
        raise ValueError(f"{path}: expected a row of 4 numbers, got {row!r}")
    return [check_scalar(x, f"{path}[{j}]") for j, x in enumerate(row)]
