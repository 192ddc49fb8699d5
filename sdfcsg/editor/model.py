"""The editor's document model: the scene, the selection and the undo stack (no rendering).

Every editor action is an op dict given to :meth:`EditorModel.apply` (or one of its methods),
so the editor's behaviour is testable without a browser. The ops come from the page: they are
untrusted input, checked for type and size before use; a refused op raises :class:`EditError`
and changes nothing.

The document is the scene-file dict (:func:`sdfcsg.scene_to_dict` form). Tree paths are lists
of child indices from the body's root through the node dicts (a node's children are its
``"children"``, or ``[child]``); a node used several times (same ``name``) appears at several
paths, and paths name occurrences. Parameters are addressed by their ``body.params()`` keys.

Values are checked by a private *shadow* body built from the document with the scene loader
(:func:`sdfcsg.scene_from_dict`): parameter edits go through its ``_set_params`` (the checks
of ``set_params`` without :data:`sdfcsg.program.nodes.PARAMS_LOCK`, which a render thread may hold for
seconds: the shadow body is never rendered), structural edits rebuild it from the edited
document, so every rule and message is the node constructors' or the loader's own.
"""

from __future__ import annotations

import datetime
import hashlib
import json
import math
import os
import re
import stat
from typing import Any

import numpy as np

from ..fileio import write_atomic
from ..program.nodes import MAX_DEPTH, REGISTRY, check_scalar, check_vec3, deep_tree, to_numpy
from ..program.ops import Boolean
from ..program.primitives import Primitive, Sphere
from ..program.transforms import Mirror, Rotate, Scale, Translate
from ..render import DEFAULT_LIGHTS
from ..scene import Scene, SceneError, load_scene, save_scene, scene_from_dict, scene_to_dict
from ..scene_checks import _kind, check_lights

#: Undo steps kept (older ones are forgotten).
MAX_UNDO = 500
#: Longest parameter key, node name or file name accepted in an op.
MAX_KEY_CHARS = 256
MAX_NAME_CHARS = 100
MAX_FILE_NAME_CHARS = 255
#: Most parameters one ``set_values`` op may carry.
MAX_VALUES = 10000
#: Largest sidecar file read back for recovery.
MAX_SIDECAR_BYTES = 64 * 1024 * 1024

PRIMITIVES = tuple(sorted(t for t, c in REGISTRY.items() if issubclass(c, Primitive)))
BOOLEANS = ("union", "intersection", "difference")
TRANSFORMS = ("translate", "rotate", "scale", "mirror")
MODIFIERS = ("round", "shell")
CATALOGUE = {"primitives": list(PRIMITIVES), "booleans": list(BOOLEANS),
             "transforms": list(TRANSFORMS), "modifiers": list(MODIFIERS)}
OPS = ("set", "set_field", "add", "wrap", "delete", "duplicate", "move", "rename", "select",
       "lights", "set_values", "restore", "discard_recovery")

#: The parameter a gizmo wheel scales or turns, by node type (a vec3 is scaled uniformly).
MAIN_PARAM = {"sphere": "radius", "box": "size", "rounded_box": "size", "cylinder": "radius",
              "capsule": "radius", "torus": "major_radius", "cone": "radius", "ellipsoid": "radii",
              "plane": "offset", "round": "radius", "shell": "thickness", "scale": "factor",
              "rotate": "angle", "union": "k", "intersection": "k", "difference": "k"}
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
    """Deep copy of JSON data (dicts, lists, scalars): several times faster than copy.deepcopy."""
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
        raise EditError(f"{field}: expected a string, got {_kind(value)}", field)
    if len(value) > limit:
        raise EditError(f"{field}: longer than {limit} characters", field)
    return value


def _check_path(value, field: str = "path") -> list[int]:
    if not isinstance(value, (list, tuple)):
        raise EditError(f"{field}: expected a list of child indices, got {_kind(value)}", field)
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
        raise EditError(f"{key}: expected a number or 3 numbers, got {_kind(value)}", key)
    return value


def _affine(node) -> tuple[np.ndarray, np.ndarray] | None:
    """(M, t) with child-frame point q -> parent-frame point M q + t, for transforms."""
    if isinstance(node, Translate):
        return np.eye(3), np.asarray(to_numpy(node._params["offset"]))
    if isinstance(node, (Rotate, Mirror)):
        return node.matrix(), np.zeros(3)
    if isinstance(node, Scale):
        return np.eye(3) * to_numpy(node._params["factor"]), np.zeros(3)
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


# ---------------------------------------------------------------------------------------------
# The model
# ---------------------------------------------------------------------------------------------

class EditorModel:
    """The edited scene, the selection and the undo stack (see the module docstring).

    ``path``: a scene file (read with :func:`sdfcsg.load_scene`'s rules and ``allow_paths``;
    its :class:`SceneError` propagates), a file that does not exist yet (a new scene, saved
    there), or None (a new scene: Save needs a name, "Save as" into the working directory). A
    new scene's body is one sphere named ``"sphere"``.

    Attributes: ``path`` (the file, or None), ``folder`` (the only folder Save, Save as and the
    autosave sidecar write to), ``version`` (+1 on every document change: edit, undo, redo,
    restore), ``structure`` (equal values <=> the same tree shape, names, node types and
    non-parameter fields: only parameter values or lights differ), ``dirty``, ``selection`` (a
    tree path or None).
    """

    def __init__(self, path=None, allow_paths=()):
        if isinstance(allow_paths, (str, os.PathLike)):
            allow_paths = [allow_paths]
        self.allow_paths = tuple(allow_paths or ())
        if path is None:
            self.path = None
            self.folder = os.getcwd()
            scene = None
        else:
            self.path = os.path.abspath(os.fspath(path))
            self.folder = os.path.dirname(self.path)
            if os.path.exists(self.path):
                scene = load_scene(self.path, self.allow_paths)
            elif not os.path.isdir(self.folder):
                raise FileNotFoundError(f"{path}: folder {self.folder!r} does not exist")
            else:
                scene = None
        if scene is None:
            scene = Scene(body=Sphere(name="sphere"))
        self.version = 0
        self.selection: list[int] | None = None
        self._signatures: dict[str, int] = {}
        self._undo: list[dict] = []
        self._redo: list[dict] = []
        self._serial = 0
        self._saved_serial = 0
        self._group = None  # the undo group the top entry was made by (merging sets)
        self._autosaved_version: int | None = None
        self._wrote_sidecar = False
        self.autosave_error: str | None = None
        self._tree_cache: tuple | None = None
        with deep_tree():
            self._install(scene_to_dict(scene, base=self.folder), scene)
            self._file_doc = _copy(self._doc) if self.path and os.path.exists(self.path) else None
        self._pending = self._read_sidecar()

    # -- public state -------------------------------------------------------------------------
    @property
    def dirty(self) -> bool:
        """Whether the document differs from the last save (or the file as opened)."""
        return self._top_serial() != self._saved_serial

    @property
    def sidecar_path(self) -> str | None:
        """``folder/.<name>.autosave.json``: where unsaved work is kept (None without a file)."""
        if self.path is None:
            return None
        return os.path.join(self.folder, f".{os.path.basename(self.path)}.autosave.json")

    def document(self) -> dict:
        """A deep copy of the scene-file dict (the :func:`sdfcsg.scene_to_dict` form)."""
        with deep_tree(self._scene.body):
            return _copy(self._doc)

    def values(self) -> dict[str, float | list[float]]:
        """Every parameter by ``body.params()`` key, as plain numbers."""
        return {k: (v if isinstance(v, float) else list(v)) for k, v in self._values.items()}

    def state(self) -> dict:
        """The JSON-ready state the page shows (see the editor brief: file, dirty, version,
        structure, can_undo/can_redo, selection, tree, params/fields/main of the selected node,
        catalogue, lights, recovery)."""
        with deep_tree(self._scene.body):
            return self._state()

    def state_json(self, **extra) -> str:
        """``json.dumps({**extra, **state()})``, run where a deep tree's nesting needs it (the
        tree of a 2,000-deep body is nested as deep: plain ``json.dumps`` overflows Python's
        default recursion limit)."""
        with deep_tree(self._scene.body):
            return json.dumps({**extra, **self._state()})

    def _state(self) -> dict:
        params, fields, main = self._selected_params()
        return {
            "file": os.path.basename(self.path) if self.path else None,
            "dirty": self.dirty, "version": self.version, "structure": self.structure,
            "can_undo": bool(self._undo), "can_redo": bool(self._redo),
            "selection": None if self.selection is None else list(self.selection),
            "tree": _copy(self._tree()),
            "params": params, "fields": fields, "main": main,
            "catalogue": _copy(CATALOGUE),
            "lights": self._lights_state(),
            "recovery": self.recovery(),
            "gizmo": self._gizmo(),
        }

    def _gizmo(self) -> dict | None:
        """Where the selected node is and which parameter moves it: ``{"key": "ball.center" |
        "move.offset" | None, "origin": world centre of its box, "matrix": 3x3 rows with
        world = matrix @ local + t}`` (a drag of d in the world changes the key by
        ``inverse(matrix) @ d``); None without a selection."""
        if self.selection is None:
            return None
        _, nodes = self._resolve(self.selection)
        node = nodes[-1]
        M, t = _frame(nodes[:-1])
        center, _ = _box_center_size(node)
        key = self._key_of[id(node)]
        pname = "center" if isinstance(node, Primitive) else "offset" if isinstance(node, Translate) else None
        return {"key": f"{key}.{pname}" if pname else None,
                "origin": [float(x) for x in M @ center + t], "matrix": [[float(x) for x in r] for r in M]}

    # -- ops ----------------------------------------------------------------------------------
    def apply(self, op: dict) -> dict:
        """Apply one edit op; returns ``{"structural": bool}`` (whether the tree's structure
        changed). A refused op raises :class:`EditError` naming the field; nothing changed.

        Ops (every one an undo step unless noted; paths are tree paths):

        - ``{"op": "set", "key": "ball.radius", "value": 0.9, "group": "drag-17"}``: consecutive
          sets with the same non-null ``group`` are one undo step (a slider drag).
        - ``{"op": "set_values", "values": {key: value, ...}}``: many parameters, one step.
        - ``{"op": "set_field", "path", "field", "value"}``: a non-parameter field (a rotate's
          or mirror's ``axis``; a boolean's ``k``: 0 makes it hard, > 0 smooth).
        - ``{"op": "add", "type": <primitive>, "parent": path | null}``: a new primitive at the
          selection's centre (or the origin), unioned with the root or appended to a union or
          intersection; selects it.
        - ``{"op": "wrap", "path", "type", "k": 0.0, "with": "sphere"}``: the node in a boolean
          (with a new primitive ``with`` beside it), a transform or a modifier; selects it.
        - ``{"op": "delete", "path"}``, ``{"op": "duplicate", "path"}``,
          ``{"op": "move", "path", "parent", "index"}``, ``{"op": "rename", "path", "name"}``.
        - ``{"op": "lights", "env", "direction", "irradiance"}``: any of them.
        - ``{"op": "select", "path": path | null}``: no document change, no undo step.
        - ``{"op": "restore"}``: the autosaved work found on opening, as one step;
          ``{"op": "discard_recovery"}``: forget it (no document change).
        """
        if not isinstance(op, dict):
            raise EditError(f"op: expected an object {{\"op\": ...}}, got {_kind(op)}", "op")
        name = op.get("op")
        if not isinstance(name, str) or name not in OPS:
            shown = repr(name)[:60] if isinstance(name, str) else _kind(name)
            raise EditError(f"op: unknown op {shown} (known: {', '.join(OPS)})", "op")
        group = op.get("group") if name == "set" else None
        if group is not None and not ((isinstance(group, str) and len(group) <= MAX_KEY_CHARS) or
                                      (type(group) is int and abs(group) < 2**63)):
            raise EditError(f"group: expected a short string, an integer or null, got {_kind(group)}", "group")
        with deep_tree(self._scene.body):
            out = getattr(self, f"_op_{name}")(op)
        if name != "select":
            self._group = group if name == "set" else None
        return out

    def undo(self) -> bool:
        """Undo the last edit; False when there is none. EditError (nothing changed) where the
        earlier document no longer loads (a mesh file it names was removed meanwhile)."""
        if not self._undo:
            return False
        self._revert(self._undo[-1], "old")
        self._redo.append(self._undo.pop())
        self._group = None
        self.version += 1
        return True

    def redo(self) -> bool:
        """Redo the last undone edit; False when there is none (EditError as :meth:`undo`)."""
        if not self._redo:
            return False
        self._revert(self._redo[-1], "new")
        self._undo.append(self._redo.pop())
        self._group = None
        self.version += 1
        return True

    # -- files --------------------------------------------------------------------------------
    def save(self, name: str | None = None) -> str:
        """Write the scene atomically (:func:`sdfcsg.save_scene`); returns the path.

        ``name``: "Save as", a bare file name ending ``.json`` in :attr:`folder` (no folders,
        no ``..``, not hidden, not a symbolic link leading out of the folder, not another
        existing file): otherwise :class:`EditError` with ``key="name"``. Clears ``dirty`` and
        removes the autosave sidecar.
        """
        if name is None:
            if self.path is None:
                raise EditError("name: this scene has no file yet; give a file name (Save as)", "name")
            target = self.path
        else:
            target = self._save_as_target(name)
        try:
            scene = scene_from_dict(self._doc, base=self.folder, allow_paths=self.allow_paths)
            save_scene(scene, target)
        except (OSError, SceneError) as e:
            msg = e.strerror if isinstance(e, OSError) and e.strerror else str(e)
            raise EditError(f"name: cannot save {os.path.basename(target)}: {msg}", "name") from None
        old_sidecar = self.sidecar_path
        self.path = target
        self._saved_serial = self._top_serial()
        with deep_tree(self._scene.body):
            self._file_doc = _copy(self._doc)
        for sp in {old_sidecar, self.sidecar_path} - {None}:
            self._remove_sidecar(sp)
        self._autosaved_version = None
        return target

    def autosave(self) -> str | None:
        """Write the sidecar (atomically) when the document is dirty and changed since the
        last autosave; returns its path, or None when nothing was written. A clean document's
        sidecar written by this model is removed. Write errors are kept in ``autosave_error``."""
        sp = self.sidecar_path
        if sp is None:
            return None
        if not self.dirty:
            if self._wrote_sidecar:
                self._remove_sidecar(sp)
            return None
        if self._autosaved_version == self.version:
            return None
        if os.path.islink(sp):  # never write through a link someone put in our sidecar's place
            self.autosave_error = f"{os.path.basename(sp)}: is a symbolic link; not written"
            return None
        try:
            with deep_tree(self._scene.body):
                text = json.dumps(self._doc) + "\n"
            write_atomic(sp, text)
        except OSError as e:
            self.autosave_error = f"{os.path.basename(sp)}: {e.strerror or e}"
            return None
        self.autosave_error = None
        self._autosaved_version = self.version
        self._wrote_sidecar = True
        return sp

    def recovery(self) -> dict | None:
        """``{"sidecar": name, "saved": ISO time}`` when a sidecar found on opening differs
        from the file (restore it with the ``restore`` op, or ``discard_recovery``)."""
        if self._pending is None:
            return None
        return {"sidecar": self._pending["sidecar"], "saved": self._pending["saved"]}

    # -- internals: the document --------------------------------------------------------------
    @property
    def structure(self) -> int:
        return self._structure

    def _install(self, doc: dict, scene: Scene, structure: int | None = None, index=None) -> None:
        """Make ``doc`` (with its shadow ``scene``) the document and rebuild the indexes
        (``index``: :func:`_index` of them, where the caller has it)."""
        self._doc, self._scene = doc, scene
        self._nodes, self._key_of, self._occ, self._values = index or _index(doc, scene.body)
        with deep_tree(scene.body):
            self._structure = self._signature() if structure is None else structure
        self._tree_cache = None

    def _signature(self) -> int:
        """The structure id of the current document: documents without their parameter values
        and lights that are equal get the same id."""
        body = self._scene.body

        def strip(d, n):
            out = {k: (None if k in n._params else v) for k, v in d.items() if k not in ("children", "child", "id")}
            kids = [strip(cd, cn) for cd, cn in zip(_kids(d), n.children)]
            if kids:
                out["children"] = kids
            return out

        rest = {k: v for k, v in self._doc.items() if k not in ("body", "lights")}
        text = json.dumps([strip(self._doc["body"], body), rest], sort_keys=True)
        digest = hashlib.sha256(text.encode()).hexdigest()
        return self._signatures.setdefault(digest, len(self._signatures) + 1)

    def _top_serial(self) -> int:
        return self._undo[-1]["serial"] if self._undo else 0

    def _push(self, entry: dict) -> None:
        self._serial += 1
        entry["serial"] = self._serial
        self._undo.append(entry)
        del self._undo[:-MAX_UNDO]
        self._redo.clear()
        self.version += 1

    def _revert(self, entry: dict, side: str) -> None:
        kind = entry["kind"]
        if kind == "values":
            i = 0 if side == "old" else 1
            self._store_values({k: v[i] for k, v in entry["changes"].items()})
        elif kind == "lights":
            self._set_lights_doc(entry[side])
        else:
            doc = entry[side]
            with deep_tree():
                try:
                    scene = scene_from_dict(doc, base=self.folder, allow_paths=self.allow_paths)
                except SceneError as e:
                    raise EditError(str(e), None) from None
                self._install(doc, scene, entry[f"{side}_structure"])
            self.selection = self._valid_selection(entry[f"{side}_selection"])

    def _resolve(self, path, field: str = "path") -> tuple[list[dict], list]:
        """(node dicts, nodes) from the root to the occurrence at ``path``."""
        path = _check_path(path, field)
        d, n = self._doc["body"], self._scene.body
        dicts, nodes = [d], [n]
        for depth, i in enumerate(path):
            kids = _kids(d)
            if i >= len(kids):
                where = "the root" if depth == 0 else f"the node at {path[:depth]}"
                raise EditError(f"{field}: {path} names no node ({where} has {len(kids)} children)", field)
            d, n = kids[i], n.children[i]
            dicts.append(d)
            nodes.append(n)
        return dicts, nodes

    def _valid_selection(self, path):
        if path is None:
            return None
        try:
            self._resolve(path)
        except EditError:
            return None
        return list(path)

    # -- internals: parameter edits -----------------------------------------------------------
    def _check_values(self, values: dict) -> dict:
        """Keys and value shapes checked (before the nodes' own checks)."""
        out = {}
        for key, value in values.items():
            if not isinstance(key, str) or len(key) > MAX_KEY_CHARS:
                raise EditError(f"key: expected a parameter key, got {repr(key)[:80]}", "key")
            prefix, _, pname = key.rpartition(".")
            node = self._nodes.get(prefix)
            if node is None or pname not in node._params:
                raise EditError(f"{key}: no such parameter", key)
            out[key] = _number_or_vec(value, key)
        return out

    def _store_values(self, values: dict) -> dict:
        """Set parameters through the shadow body (all or none); returns {key: (old, new)} of
        the values that changed."""
        try:
            self._scene.body._set_params(values)
        except (ValueError, TypeError, OverflowError, KeyError) as e:
            msg = e.args[0] if isinstance(e, KeyError) and e.args else str(e)
            key = _param_key(msg)
            raise EditError(msg, key if key in self._values else next(iter(values), None)) from None
        changes = {}
        for key in values:
            prefix, _, pname = key.rpartition(".")
            node = self._nodes[prefix]
            new = _plain(to_numpy(node._params[pname]))
            old = self._values[key]
            if new == old:
                continue
            changes[key] = (old, new)
            self._values[key] = new
            for d in self._occ[id(node)]:
                d[pname] = new if isinstance(new, float) else list(new)
        return changes

    def _op_set(self, op):
        key = op.get("key")
        if not isinstance(key, str):
            raise EditError(f"key: expected a parameter key, got {_kind(key)}", "key")
        values = self._check_values({key: op.get("value")})
        changes = self._store_values(values)
        if changes:
            self._record_values(changes, op.get("group"))
        return {"structural": False}

    def _op_set_values(self, op):
        values = op.get("values")
        if not isinstance(values, dict):
            raise EditError(f"values: expected an object of key -> value, got {_kind(values)}", "values")
        if len(values) > MAX_VALUES:
            raise EditError(f"values: {len(values)} entries, more than {MAX_VALUES}", "values")
        changes = self._store_values(self._check_values(values))
        if changes:
            self._record_values(changes, None)
        return {"structural": False}

    def _record_values(self, changes: dict, group) -> None:
        top = self._undo[-1] if self._undo else None
        if (group is not None and top is not None and top["kind"] == "values" and not self._redo
                and self._group == group and top.get("group") == group):
            # One slider drag, one undo step: keep the first old values, take the new ones.
            for k, (old, new) in changes.items():
                top["changes"][k] = (top["changes"][k][0] if k in top["changes"] else old, new)
            self._serial += 1
            top["serial"] = self._serial  # (its content changed: a save of the earlier drag state is stale)
            self.version += 1
            return
        self._push({"kind": "values", "changes": dict(changes), "group": group})

    # -- internals: lights --------------------------------------------------------------------
    def _lights_list(self) -> list:
        lights = self._doc.get("lights")
        return _copy(lights) if lights is not None else _copy([dict(x) for x in DEFAULT_LIGHTS])

    def _lights_state(self) -> dict:
        env, direction, irr = None, None, None
        for light in self._lights_list():
            if light["type"] == "constant" and env is None:
                env = _spectrum_value(light.get("radiance", 1.0))
            elif light["type"] == "directional" and direction is None:
                direction = [float(x) for x in light.get("direction", [0.0, 0.0, 1.0])]
                irr = _spectrum_value(light.get("irradiance", 1.0))
        return {"env": 0.0 if env is None else env, "direction": direction or [0.0, 0.0, -1.0],
                "irradiance": 0.0 if irr is None else irr}

    def _set_lights_doc(self, lights) -> None:
        if lights is None:
            self._doc.pop("lights", None)
        else:
            self._doc["lights"] = _copy(lights)

    def _op_lights(self, op):
        checked = {}
        for field, rules in (("env", {"nonnegative": True}), ("irradiance", {"nonnegative": True})):
            if field in op:
                checked[field] = self._checked(check_scalar, op[field], field, **rules)
        if "direction" in op:
            v = _number_or_vec(op["direction"], "direction")
            checked["direction"] = self._checked(check_vec3, v, "direction", nonzero=True).tolist()
        if not checked:
            return {"structural": False}
        lights = self._lights_list()
        types = [x["type"] for x in lights]
        if "env" in checked:
            if "constant" not in types:
                lights.insert(0, {"type": "constant", "radiance": 0.0})
                types.insert(0, "constant")
            lights[types.index("constant")]["radiance"] = checked["env"]
        if "direction" in checked or "irradiance" in checked:
            if "directional" not in types:
                lights.append({"type": "directional", "direction": [0.0, 0.0, -1.0], "irradiance": 0.0})
                types.append("directional")
            light = lights[types.index("directional")]
            if "direction" in checked:
                light["direction"] = checked["direction"]
            if "irradiance" in checked:
                light["irradiance"] = checked["irradiance"]
        try:
            lights = check_lights(lights, "lights")
        except SceneError as e:
            raise EditError(str(e), "lights") from None
        old = _copy(self._doc["lights"]) if "lights" in self._doc else None
        if old == lights:
            return {"structural": False}
        self._set_lights_doc(lights)
        self._push({"kind": "lights", "old": old, "new": _copy(lights)})
        return {"structural": False}

    @staticmethod
    def _checked(fn, value, field, **rules):
        try:
            return fn(value, field, **rules)
        except (ValueError, TypeError, OverflowError) as e:
            raise EditError(str(e), field) from None

    # -- internals: structural edits ----------------------------------------------------------
    def _working_copy(self) -> tuple[dict, dict, dict]:
        """(copy of the document, id(copied dict) -> node, id(node) -> copied dict). The
        occurrences of a shared node are ONE dict in the copy, so an edit of the node changes
        every occurrence (copies of a shared node must stay identical)."""
        memo: dict[int, dict] = {}
        node_of: dict[int, Any] = {}

        def cp(d, n):
            hit = memo.get(id(n))
            if hit is not None:
                return hit
            out = {}
            for k, v in d.items():
                if k == "children":
                    out[k] = [cp(cd, cn) for cd, cn in zip(v, n.children)]
                elif k == "child":
                    out[k] = cp(v, n.children[0])
                else:
                    out[k] = _copy(v)
            memo[id(n)] = out
            node_of[id(out)] = n
            return out

        work = {k: _copy(v) for k, v in self._doc.items() if k != "body"}
        with deep_tree(self._scene.body):
            work["body"] = cp(self._doc["body"], self._scene.body)
        return work, node_of, memo

    def _commit(self, work: dict, selection, key: str | None) -> dict:
        """Validate the edited copy with the scene loader and make it the document (one undo
        step); loader messages name ``key`` instead of the JSON path."""
        with deep_tree():
            return self._commit_deep(work, selection, key)

    def _commit_deep(self, work: dict, selection, key: str | None) -> dict:
        try:
            scene = scene_from_dict(work, base=self.folder, allow_paths=self.allow_paths)
            doc = scene_to_dict(scene, base=self.folder)
        except SceneError as e:
            msg, key = _rekey(e, key)
            raise EditError(msg, key) from None
        except (ValueError, TypeError, OverflowError, RecursionError) as e:
            raise EditError(str(e), None) from None
        index = _index(doc, scene.body)
        if doc == self._doc:
            self.selection = self._valid_selection(selection)
            return {"structural": False}
        old = {"doc": self._doc, "structure": self._structure, "selection": self.selection}
        self._install(doc, scene, index=index)
        self.selection = self._valid_selection(selection)
        self._push({"kind": "doc", "old": old["doc"], "new": doc, "old_structure": old["structure"],
                    "new_structure": self._structure, "old_selection": old["selection"],
                    "new_selection": self.selection})
        return {"structural": True}

    def _taken(self) -> set:
        return set(self._nodes)

    @staticmethod
    def _set_slot(work, chain, path, new) -> None:
        if not path:
            work["body"] = new
        elif "children" in chain[-2]:
            chain[-2]["children"][path[-1]] = new
        else:
            chain[-2]["child"] = new

    @staticmethod
    def _replace_everywhere(work, old, new) -> None:
        """Every slot holding the dict ``old`` holds ``new`` instead."""
        if work["body"] is old:
            work["body"] = new
        seen = set()
        stack = [work["body"]]
        while stack:
            d = stack.pop()
            if id(d) in seen:
                continue
            seen.add(id(d))
            if "children" in d:
                d["children"] = [new if c is old else c for c in d["children"]]
                stack.extend(d["children"])
            elif "child" in d:
                if d["child"] is old:
                    d["child"] = new
                stack.append(d["child"])

    @staticmethod
    def _find(work, target) -> list[int] | None:
        """The first path (depth first) of the dict ``target`` in ``work``."""
        stack = [(work["body"], [])]
        seen = set()
        while stack:
            d, p = stack.pop()
            if d is target:
                return p
            if id(d) in seen:
                continue
            seen.add(id(d))
            kids = _kids(d)
            stack.extend((c, p + [i]) for i, c in reversed(list(enumerate(kids))))
        return None

    def _detach(self, work, chain, path) -> None:
        """Remove the occurrence at ``path`` from ``work``: a boolean left with one child is
        replaced by it, a transform or modifier left empty goes too."""
        while True:
            if not path:
                raise EditError("path: cannot remove the root (the scene needs one solid)", "path")
            parent = chain[-2]
            if "children" in parent:
                parent["children"].pop(path[-1])
                if len(parent["children"]) == 1:
                    self._replace_everywhere(work, parent, parent["children"][0])
                return
            path, chain = path[:-1], chain[:-1]

    def _work_chain(self, memo, nodes) -> list[dict]:
        return [memo[id(n)] for n in nodes]

    def _new_primitive(self, type_name, center, taken, field: str) -> dict:
        if not isinstance(type_name, str) or type_name not in PRIMITIVES:
            shown = repr(type_name)[:60] if isinstance(type_name, str) else _kind(type_name)
            raise EditError(f"{field}: unknown primitive type {shown} (known: {', '.join(PRIMITIVES)})", field)
        name = _fresh(type_name, taken)
        taken.add(name)
        return {"type": type_name, "name": name, "center": [float(x) for x in center]}

    def _op_add(self, op):
        parent = op.get("parent")
        work, node_of, memo = self._working_copy()
        taken = self._taken()
        if self.selection is not None:
            _, snodes = self._resolve(self.selection)
        else:
            snodes = [self._scene.body]
        world = _beside(snodes, op.get("type"))
        if parent is None:
            root = work["body"]
            new = self._new_primitive(op.get("type"), world, taken, "type")
            if root.get("type") == "union" and "k" not in root:
                root["children"].append(new)
                path = [len(root["children"]) - 1]
            else:
                work["body"] = {"type": "union", "children": [root, new]}
                path = [1]
        else:
            dicts, nodes = self._resolve(parent, "parent")
            pd = memo[id(nodes[-1])]
            if pd.get("type") not in ("union", "intersection"):
                what = "a difference takes exactly two shapes" if pd.get("type") == "difference" else \
                    f"a {pd.get('type')} is not a union or intersection"
                raise EditError(f"parent: cannot add to {parent}: {what}", "parent")
            M, t = _frame(nodes)
            local = np.linalg.solve(M, world - t)
            new = self._new_primitive(op.get("type"), local, taken, "type")
            pd["children"].append(new)
            path = list(parent) + [len(pd["children"]) - 1]
        return self._commit(work, path, "type")

    def _op_wrap(self, op):
        dicts, nodes = self._resolve(op.get("path"))
        path = list(op.get("path"))
        kind = op.get("type")
        kinds = BOOLEANS + TRANSFORMS + MODIFIERS
        if not isinstance(kind, str) or kind not in kinds:
            shown = repr(kind)[:60] if isinstance(kind, str) else _kind(kind)
            raise EditError(f"type: cannot wrap in {shown} (one of {', '.join(kinds)})", "type")
        work, node_of, memo = self._working_copy()
        chain = self._work_chain(memo, nodes)
        target = chain[-1]
        center, size = _box_center_size(nodes[-1])
        if kind in BOOLEANS:
            k = self._checked(check_scalar, op.get("k", 0.0), "k", nonnegative=True, length=True)
            beside = center + np.array([0.5 * size, 0.0, 0.0])
            other = self._new_primitive(op.get("with", "sphere"), beside, self._taken(), "with")
            new = {"type": kind, "children": [target, other]}
            if k > 0:
                new["k"] = k
        elif kind == "translate":
            new = {"type": kind, "offset": [0.0, 0.0, 0.0], "child": target}
        elif kind == "rotate":
            new = {"type": kind, "angle": 0.0, "axis": [0.0, 0.0, 1.0], "child": target}
        elif kind == "scale":
            new = {"type": kind, "factor": 1.0, "child": target}
        elif kind == "mirror":
            new = {"type": kind, "axis": [1.0, 0.0, 0.0], "child": target}
        else:
            new = {"type": kind, "radius" if kind == "round" else "thickness": 0.05 * size, "child": target}
        self._set_slot(work, chain, path, new)
        return self._commit(work, path, "type")

    def _op_delete(self, op):
        dicts, nodes = self._resolve(op.get("path"))
        path = list(op.get("path"))
        work, node_of, memo = self._working_copy()
        self._detach(work, self._work_chain(memo, nodes), path)
        return self._commit(work, None, "path")

    def _op_duplicate(self, op):
        dicts, nodes = self._resolve(op.get("path"))
        path = list(op.get("path"))
        work, node_of, memo = self._working_copy()
        chain = self._work_chain(memo, nodes)
        taken = self._taken()
        renames: dict[str, str] = {}
        ids = {d["id"] for d in self._all_dicts() if "id" in d}

        def clone(d, seen):
            hit = seen.get(id(d))
            if hit is not None:  # shared inside the copy: stays shared there
                return hit
            out = {k: _copy(v) for k, v in d.items() if k not in ("children", "child")}
            if "name" in out:
                out["name"] = renames.setdefault(out["name"], _fresh(out["name"], taken))
                taken.add(out["name"])
            if "id" in out:
                out["id"] = _fresh(out["id"] + "_copy", ids)
                ids.add(out["id"])
            if "children" in d:
                out["children"] = [clone(c, seen) for c in d["children"]]
            elif "child" in d:
                out["child"] = clone(d["child"], seen)
            seen[id(d)] = out
            return out

        with deep_tree(nodes[-1]):
            copy = clone(chain[-1], {})
        parent = chain[-2] if path else None
        if parent is not None and parent.get("type") in ("union", "intersection"):
            parent["children"].insert(path[-1] + 1, copy)
            sel = path[:-1] + [path[-1] + 1]
        else:
            self._set_slot(work, chain, path, {"type": "union", "children": [chain[-1], copy]})
            sel = path + [1]
        return self._commit(work, sel, "path")

    def _all_dicts(self):
        for ds in self._occ.values():
            yield ds[0]

    def _op_move(self, op):
        dicts, nodes = self._resolve(op.get("path"))
        path = list(op.get("path"))
        pdicts, pnodes = self._resolve(op.get("parent"), "parent")
        index = op.get("index", None)
        if not path:
            raise EditError("path: cannot move the root", "path")
        if any(n is nodes[-1] for n in pnodes) or id(pnodes[-1]) in {id(n) for n in nodes[-1].walk()}:
            raise EditError("parent: cannot move a node into its own subtree", "parent")
        work, node_of, memo = self._working_copy()
        chain = self._work_chain(memo, nodes)
        target, pd = chain[-1], memo[id(pnodes[-1])]
        kind = pd.get("type")
        if kind not in BOOLEANS:
            raise EditError(f"parent: {op.get('parent')} is a {kind}, not a boolean", "parent")
        same = chain[-2] is pd
        if kind == "difference" and not same:
            raise EditError("parent: a difference takes exactly two shapes", "parent")
        if same:
            pd["children"].pop(path[-1])
        else:
            self._detach(work, chain, path)
        n = len(pd["children"])
        if index is None:
            index = n
        if isinstance(index, bool) or not isinstance(index, int) or not 0 <= index <= n:
            raise EditError(f"index: expected an integer in [0, {n}], got {repr(index)[:40]}", "index")
        pd["children"].insert(index, target)
        ppath = self._find(work, pd)
        return self._commit(work, None if ppath is None else ppath + [index], "parent")

    def _op_rename(self, op):
        dicts, nodes = self._resolve(op.get("path"))
        name = _check_str(op.get("name"), "name", MAX_NAME_CHARS)
        node = nodes[-1]
        if not name or "." in name or name != name.strip() or any(ord(c) < 32 for c in name):
            raise EditError(f"name: expected a non-empty name without '.', spaces at its ends or control "
                            f"characters, got {name!r}", "name")
        if name == node.name:
            return {"structural": False}
        owner = self._nodes.get(name)
        if owner is not None and owner is not node:
            raise EditError(f"name: {name!r} is already used by another node", "name")
        work, node_of, memo = self._working_copy()
        d = memo[id(node)]
        d["name"] = name
        d.pop("id", None)
        return self._commit(work, self.selection, "name")

    def _op_set_field(self, op):
        dicts, nodes = self._resolve(op.get("path"))
        node = nodes[-1]
        field = _check_str(op.get("field"), "field", MAX_KEY_CHARS)
        allowed = FIELDS.get(node.type_name, ())
        key = f"{self._key_of[id(node)]}.{field}"
        if field not in allowed:
            hint = f" (fields: {', '.join(allowed)})" if allowed else ""
            raise EditError(f"{key}: not a field of a {node.type_name}{hint}; parameters are set with 'set'",
                            "field")
        value = op.get("value")
        work, node_of, memo = self._working_copy()
        d = memo[id(node)]
        if field == "k":
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise EditError(f"{key}: expected a number, got {_kind(value)}", key)
            k = self._checked(check_scalar, value, key, nonnegative=True, length=True)
            if k == 0:
                d.pop("k", None)
            else:
                d["k"] = k
        else:
            d[field] = _number_or_vec(value, key)
        return self._commit(work, self.selection, key)

    def _op_select(self, op):
        path = op.get("path")
        if path is None:
            self.selection = None
        else:
            self._resolve(path)
            self.selection = list(path)
        return {"structural": False}

    def _op_restore(self, op):
        if self._pending is None:
            raise EditError("restore: there is no autosaved work to restore", "op")
        pending = self._pending
        out = self._commit(pending["doc"], None, None)  # (the loader does not change it)
        self._pending = None
        return out

    def _op_discard_recovery(self, op):
        if self._pending is not None and not self._wrote_sidecar and self.sidecar_path:
            self._remove_sidecar(self.sidecar_path)
        self._pending = None
        return {"structural": False}

    # -- internals: files ---------------------------------------------------------------------
    def _save_as_target(self, name) -> str:
        if not isinstance(name, str):
            raise EditError(f"name: expected a file name, got {_kind(name)}", "name")
        bad = None
        if not name or len(name) > MAX_FILE_NAME_CHARS:
            bad = f"expected a file name of 1 to {MAX_FILE_NAME_CHARS} characters"
        elif "/" in name or "\\" in name or (os.altsep and os.altsep in name) or "\0" in name:
            bad = "a bare file name is needed (Save as writes into the scene's folder only)"
        elif name.startswith("."):
            bad = "hidden names (starting with '.') are not allowed"
        elif not name.endswith(".json"):
            bad = "the file name must end with .json"
        elif any(ord(c) < 32 for c in name):
            bad = "control characters are not allowed"
        if bad:
            raise EditError(f"name: {bad}, got {name[:80]!r}", "name")
        target = os.path.join(self.folder, name)
        folder = os.path.realpath(self.folder)
        real = os.path.realpath(target)
        current = self.path is not None and os.path.realpath(self.path) == real
        if not current and not real.startswith(folder.rstrip(os.sep) + os.sep):
            raise EditError(f"name: {name!r} is a link leading out of the scene's folder", "name")
        if os.path.lexists(target):
            if os.path.isdir(real):
                raise EditError(f"name: {name!r} is a folder", "name")
            if not current and os.path.exists(real):
                raise EditError(f"name: {name!r} exists already; choose another name", "name")
        return target

    def _remove_sidecar(self, sp: str) -> None:
        try:
            st = os.lstat(sp)
            if stat.S_ISREG(st.st_mode):
                os.unlink(sp)
        except OSError:
            pass
        if sp == self.sidecar_path:
            self._wrote_sidecar = False

    def _read_sidecar(self) -> dict | None:
        """The recovery offer: a sidecar (from an earlier session) that differs from the file."""
        self.recovery_error = None
        sp = self.sidecar_path
        if sp is None:
            return None
        try:
            st = os.lstat(sp)
        except OSError:
            return None
        if not stat.S_ISREG(st.st_mode) or st.st_size > MAX_SIDECAR_BYTES:
            self.recovery_error = f"{os.path.basename(sp)}: not a regular file of at most {MAX_SIDECAR_BYTES} bytes"
            return None
        try:
            # O_NOFOLLOW: a link put there after the lstat above is not followed either.
            fd = os.open(sp, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_NONBLOCK", 0))
            with os.fdopen(fd, "rb") as f:
                raw = f.read(MAX_SIDECAR_BYTES + 1)
            with deep_tree():
                data = json.loads(raw.decode("utf-8"))
                scene = scene_from_dict(data, base=self.folder, allow_paths=self.allow_paths)
                doc = scene_to_dict(scene, base=self.folder)
                _index(doc, scene.body)
                same = doc == self._doc
        except (OSError, ValueError, TypeError, RecursionError) as e:
            self.recovery_error = f"{os.path.basename(sp)}: {e}"[:500]
            return None
        if same:
            return None
        saved = datetime.datetime.fromtimestamp(st.st_mtime, datetime.timezone.utc).isoformat(timespec="seconds")
        return {"doc": doc, "sidecar": os.path.basename(sp), "saved": saved}

    # -- internals: state ---------------------------------------------------------------------
    def _tree(self) -> dict:
        if self._tree_cache is not None and self._tree_cache[0] == self._structure:
            return self._tree_cache[1]
        count = {i: len(ds) for i, ds in self._occ.items()}
        key_of = self._key_of

        def item(n, path):
            key = key_of[id(n)]
            return {"label": n.name or key, "name": n.name, "key": key, "type": n.type_name,
                    "path": path, "shared": count[id(n)] > 1, "smooth": bool(getattr(n, "smooth", False)),
                    "children": [item(c, path + [i]) for i, c in enumerate(n.children)]}

        with deep_tree(self._scene.body):
            tree = item(self._scene.body, [])
        self._tree_cache = (self._structure, tree)
        return tree

    def _selected_params(self):
        if self.selection is None:
            return [], [], None
        _, nodes = self._resolve(self.selection)
        node = nodes[-1]
        key = self._key_of[id(node)]
        params = []
        for pname in node._params:
            pkey = f"{key}.{pname}"
            value = self._values[pkey]
            if isinstance(value, float):
                params.append({"key": pkey, "name": pname, "kind": "scalar", "value": value,
                               **_slider(node, pname, value)})
            else:
                params.append({"key": pkey, "name": pname, "kind": "color" if pname == "albedo" else "vec3",
                               "value": list(value)})
        fields = []
        for field in FIELDS.get(node.type_name, ()):
            if field == "k":
                if isinstance(node, Boolean) and not node.smooth:
                    fields.append({"key": f"{key}.k", "name": "k", "kind": "scalar", "value": 0.0,
                                   "min": 0.0, "max": 1.0, "step": 0.01})
            else:
                fields.append({"key": f"{key}.{field}", "name": field, "kind": "vec3",
                               "value": [float(x) for x in getattr(node, field)]})
        main = MAIN_PARAM.get(node.type_name, getattr(node, "main_param", None))
        main = f"{key}.{main}" if main is not None and main in node._params else None
        return params, fields, main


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
        for pname, var in n._params.items():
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
