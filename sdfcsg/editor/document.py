"""The editor's document: the limits and catalogue of ops, :class:`EditError`, and helpers on
scene-file dicts and nodes that the model's parts share (copies, tree paths, checks of op fields,
frames of transform chains, the parameter index of a document).
"""

from __future__ import annotations

import math
import re

import numpy as np

from ..program.nodes import MAX_DEPTH, REGISTRY, deep_tree, to_numpy
from ..program.primitives import Primitive
from ..program.transforms import Mirror, Rotate, Scale, Translate
from ..scene import SceneError
from ..scene_checks import json_kind

#: Longest parameter key, node name or file name accepted in an op.
MAX_KEY_CHARS = 256
MAX_NAME_CHARS = 100
MAX_FILE_NAME_CHARS = 255
#: Most parameters one ``set_values`` op may carry.
MAX_VALUES = 10000

PRIMITIVES = tuple(sorted(t for t, c in REGISTRY.items() if issubclass(c, Primitive)))
BOOLEANS = ("union", "intersection", "difference")
TRANSFORMS = ("translate", "rotate", "scale", "mirror")
MODIFIERS = ("round", "shell")
CATALOGUE = {"primitives": list(PRIMITIVES), "booleans": list(BOOLEANS),
             "transforms": list(TRANSFORMS), "modifiers": list(MODIFIERS)}
OPS = ("set", "set_field", "add", "wrap", "delete", "duplicate", "move", "rename", "select",
       "lights", "set_values", "restore", "discard_recovery")

#: Non-parameter fields the page may set (``set_field``), by node type.
FIELDS = {"rotate": ("axis",), "mirror": ("axis",), "union": ("k",), "intersection": ("k",),
          "difference": ("k",)}


class EditError(ValueError):
    """An edit that was refused; nothing changed. ``key``: the parameter key or op field it is
    about (``"ball.radius"``, ``"name"``, ``"path"``, ``"type"``...), or None. ``str(e)`` is the
    project's message, e.g. ``"ball.radius: must be > 0, got -1.0"``."""

    def __init__(self, message: str, key: str | None = None):
        super().__init__(message)
        self.key = key


# ---------------------------------------------------------------------------------------------
# Small helpers
# ---------------------------------------------------------------------------------------------

def _copy(v):
    """Deep copy of JSON data (dicts, lists, scalars), without copy.deepcopy's memo and dispatch."""
    if isinstance(v, dict):
        return {k: _copy(x) for k, x in v.items()}
    if isinstance(v, list):
        return [_copy(x) for x in v]
    return v


def _short(x: float) -> float:
    """The shortest decimal that converts back to the same float32 (0.8, not
    0.800000011920929): what the scene file shows, and the same value for the nodes."""
    f = np.float32(x)
    v = float(str(f))
    return v if np.float32(v) == f else float(f)


def _plain(v):
    """A stored float32 parameter as plain JSON numbers (float, or a list of 3 floats), in
    their shortest form (:func:`_short`)."""
    return _short(v) if isinstance(v, float) else [_short(x) for x in v]


def _kids(d: dict) -> list:
    if "children" in d:
        return d["children"]
    if "child" in d:
        return [d["child"]]
    return []


def _fresh(base: str, taken: set) -> str:
    stem = re.sub(r"\d+$", "", base) or "node"
    i = 1
    while f"{stem}{i}" in taken:
        i += 1
    return f"{stem}{i}"


def _param_key(message: str) -> str | None:
    """The dotted key a node message starts with (``ball.center[1]: ...`` -> ``ball.center``)."""
    m = re.match(r"([^\s:\[]+)(?:\[\d+\])*:", message)
    return m.group(1) if m else None


def _check_str(value, field: str, limit: int) -> str:
    if not isinstance(value, str):
        raise EditError(f"{field}: expected a string, got {json_kind(value)}", field)
    if len(value) > limit:
        raise EditError(f"{field}: longer than {limit} characters", field)
    return value


def _check_path(value, field: str = "path") -> list[int]:
    if not isinstance(value, (list, tuple)):
        raise EditError(f"{field}: expected a list of child indices, got {json_kind(value)}", field)
    if len(value) > MAX_DEPTH:
        raise EditError(f"{field}: {len(value)} levels deep, more than MAX_DEPTH ({MAX_DEPTH})", field)
    for i, x in enumerate(value):
        if isinstance(x, bool) or not isinstance(x, int) or x < 0:
            raise EditError(f"{field}[{i}]: expected a child index (an integer >= 0), got {x!r}"[:200], field)
    return list(value)


def _number_or_vec(value, key: str):
    """Type and size check before the node's own checks (a list of 10^6 numbers is refused at
    once). Numpy scalars and 3-arrays (a fit's results) are taken as plain numbers."""
    if isinstance(value, np.ndarray) and value.ndim <= 1 and value.size <= 3:
        value = value.tolist()
    elif isinstance(value, (np.integer, np.floating)):
        value = value.item()
    if isinstance(value, (list, tuple)):
        if len(value) != 3:
            raise EditError(f"{key}: expected a number or 3 numbers, got a list of {len(value)}", key)
        return list(value)
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise EditError(f"{key}: expected a number or 3 numbers, got {json_kind(value)}", key)
    return value


def _affine(node) -> tuple[np.ndarray, np.ndarray] | None:
    """(M, t) with child-frame point q -> parent-frame point M q + t, for transforms."""
    if isinstance(node, Translate):
        return np.eye(3), np.asarray(node.value("offset"))
    if isinstance(node, (Rotate, Mirror)):
        return node.matrix(), np.zeros(3)
    if isinstance(node, Scale):
        return np.eye(3) * node.value("factor"), np.zeros(3)
    return None


def _frame(nodes) -> tuple[np.ndarray, np.ndarray]:
    """World from the frame below the chain ``nodes`` (root first)."""
    M, t = np.eye(3), np.zeros(3)
    for n in nodes:
        a = _affine(n)
        if a is not None:
            M, t = M @ a[0], M @ a[1] + t
    return M, t


def _box_center_size(node) -> tuple[np.ndarray, float]:
    """Centre and largest extent of a node's box in its own frame (finite parts only)."""
    lo, hi = node.bounds()
    center = np.zeros(3)
    if isinstance(node, Primitive):
        center = np.asarray(node.value("center"), dtype=np.float64)
    ok = np.isfinite(lo) & np.isfinite(hi) & (lo <= hi)
    center[ok] = 0.5 * (lo[ok] + hi[ok])  # (unbounded axes, a half-space's: its own centre)
    ext = (hi - lo)[ok]
    size = float(ext.max()) if ext.size else 1.0
    return center, size if math.isfinite(size) and size > 0 else 1.0


def _beside(nodes, type_name) -> np.ndarray:
    """Where a new primitive of ``type_name`` (default size) goes: touching the world box of the
    last of ``nodes`` (a chain from the root) on its +x side, centred on it in y and z, so that it
    shows beside the selection instead of inside it; the origin for an unbounded selection."""
    cls = REGISTRY.get(type_name) if isinstance(type_name, str) else None
    if cls is None or not issubclass(cls, Primitive):
        return np.zeros(3)  # (the type is refused, naming it, by _new_primitive)
    lo, hi = (np.asarray(v, dtype=np.float64) for v in nodes[-1].bounds())
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(lo <= hi)):
        return np.zeros(3)
    M, t = _frame(nodes[:-1])
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    world = corners @ M.T + t
    wlo, whi = world.min(axis=0), world.max(axis=0)
    nlo, nhi = cls().bounds()
    half = float(0.5 * (nhi[0] - nlo[0])) if np.isfinite(nhi[0] - nlo[0]) else 0.5
    center = 0.5 * (wlo + whi)
    center[0] = whi[0] + half
    return center


def _index(doc: dict, body) -> tuple[dict, dict, dict, dict]:
    """(key -> node, id(node) -> key, id(node) -> its dicts in ``doc``, key -> value) of a
    document and its body; writes the parameters into ``doc`` in their short form."""
    with deep_tree(body):
        keys = body.node_keys()
        occ: dict[int, list] = {}

        def walk(d, n):
            occ.setdefault(id(n), []).append(d)
            for cd, cn in zip(_kids(d), n.children):
                walk(cd, cn)

        walk(doc["body"], body)
    values = {}
    for key, n in keys.items():
        for pname, var in n.own_params().items():
            v = values[f"{key}.{pname}"] = _plain(to_numpy(var))
            for d in occ[id(n)]:  # the document shows the same short numbers
                d[pname] = v if isinstance(v, float) else list(v)
    return keys, {id(n): k for k, n in keys.items()}, occ, values


def _slider(node, pname: str, value: float) -> dict:
    """A default slider range around ``value`` that honours the parameter's constraint."""
    if isinstance(node, Rotate) and pname == "angle":
        return {"min": -360.0, "max": 360.0, "step": 1.0}
    rules = node.constraints.get(pname, {})
    hi = max(4.0, 4.0 * abs(value))
    if rules.get("positive"):
        lo = min(1e-3, value)
    elif rules.get("nonnegative"):
        lo = 0.0
    else:
        lo = -hi
    return {"min": lo, "max": hi, "step": 0.01}


def _spectrum_value(v) -> float:
    """A light's scalar strength: the number, or the mean of an RGB value."""
    if isinstance(v, dict):
        v = v.get("value", 0.0)
    if isinstance(v, (list, tuple)):
        return float(sum(v) / len(v)) if v else 0.0
    return float(v)


def _rekey(e: SceneError, key: str | None) -> tuple[str, str | None]:
    """(message, key): a loader message about the field ``key`` names (its last dotted part)
    with its JSON path (``body.children[0].axis: ...``) replaced by ``key``."""
    msg, path = str(e), e.path or ""
    base = re.sub(r"(\[\d+\])+$", "", path)
    if key and base and msg.startswith(base) and base.rpartition(".")[2] == key.rpartition(".")[2]:
        return f"{key}{msg[len(base):]}", key
    return msg, None
