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

:class:`EditorModel` is made of parts, one module each: :mod:`.history` (the undo stack),
:mod:`.values` (parameter and light edits), :mod:`.tree` (structural edits) and :mod:`.files`
(Save, Save as, autosave, recovery); :mod:`.document` holds the limits, :class:`EditError` and
the helpers they share.
"""

from __future__ import annotations

import hashlib
import json
import os

from ..program.nodes import deep_tree
from ..program.ops import Boolean
from ..program.primitives import Primitive, Sphere
from ..program.transforms import Translate
from ..scene import Scene, load_scene, scene_to_dict
from ..scene_checks import json_kind
from .document import (
    CATALOGUE,
    FIELDS,
    MAX_KEY_CHARS,
    OPS,
    EditError,
    _box_center_size,
    _check_path,
    _copy,
    _frame,
    _index,
    _kids,
    _slider,
)
from .files import Files
from .history import History
from .tree import TreeEdits
from .values import ValueEdits

__all__ = ["EditError", "EditorModel"]


class EditorModel(History, Files, ValueEdits, TreeEdits):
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
            raise EditError(f"op: expected an object {{\"op\": ...}}, got {json_kind(op)}", "op")
        name = op.get("op")
        if not isinstance(name, str) or name not in OPS:
            shown = repr(name)[:60] if isinstance(name, str) else json_kind(name)
            raise EditError(f"op: unknown op {shown} (known: {', '.join(OPS)})", "op")
        group = op.get("group") if name == "set" else None
        if group is not None and not ((isinstance(group, str) and len(group) <= MAX_KEY_CHARS) or
                                      (type(group) is int and abs(group) < 2**63)):
            raise EditError(f"group: expected a short string, an integer or null, got {json_kind(group)}", "group")
        with deep_tree(self._scene.body):
            out = getattr(self, f"_op_{name}")(op)
        if name != "select":
            self._group = group if name == "set" else None
        return out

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
            own = n.own_params()
            out = {k: (None if k in own else v) for k, v in d.items() if k not in ("children", "child", "id")}
            kids = [strip(cd, cn) for cd, cn in zip(_kids(d), n.children)]
            if kids:
                out["children"] = kids
            return out

        rest = {k: v for k, v in self._doc.items() if k not in ("body", "lights")}
        text = json.dumps([strip(self._doc["body"], body), rest], sort_keys=True)
        digest = hashlib.sha256(text.encode()).hexdigest()
        return self._signatures.setdefault(digest, len(self._signatures) + 1)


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
        for pname in node.own_params():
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
        main = node.main_param
        main = f"{key}.{main}" if main is not None and main in node.own_params() else None
        return params, fields, main
