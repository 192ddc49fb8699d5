"""Scene = CSG body + camera + lights, and the versioned JSON scene file.

File format (version 1)::

    {"format": "sdfcsg-scene", "version": 1,
     "body": <node dict>,                               # required, Node.to_dict() shape
     "camera": {"origin": [..], "target": [..], "up": [..], "fov": 40.0},   # optional
     "lights": [{"type": "directional", "irradiance": 3.0, "direction": [..]}, ...],
     "background": [r, g, b],                           # optional
     "shapes": {"floor": {"type": "rectangle", ...}}}   # optional native Mitsuba shapes

Materials are the per-primitive ``albedo`` fields of the node dicts. Node fields that have a
default in the Python constructor may be left out. A node used several times in a tree is written
several times; on load, copies with the same ``name`` (or, for unnamed shared nodes, the same
file-only ``id`` that :func:`save_scene` writes) become one object again.

Every problem in a file raises one :class:`SceneError` whose message starts with the file name and
the JSON path of the offending value (``body.children[2].radius: must be > 0, got -1.0``).
Lights and native shapes follow the schemas of :mod:`sdfcsg.scene_checks` (the same rules as
``render(lights=..., shapes=...)``); the files they name (``"filename"`` of a ``ply``/``obj`` mesh
or a ``bitmap`` texture) resolve against the scene file's folder and must stay inside it unless
``load_scene(path, allow_paths=[...])`` allows more.
Node values are checked by the node constructors themselves (one set of rules for the Python API
and the file); this module only adds what the constructors cannot know: the path, unknown or
missing fields, and JSON oddities (NaN/Infinity tokens, duplicate keys).
"""

from __future__ import annotations

import inspect
import json
import math
import os
import re
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .camera import Camera
from .program.nodes import MAX_DEPTH, REGISTRY, Node, deep_tree
from .scene_checks import (  # noqa: F401
    LIGHT_TYPES,
    FileAccess,
    FileRef,
    SceneError,
    check_lights,
    check_rgb,
    check_shapes,
    check_transform,
    json_kind,
    key_path,
    path_inside,
    scene_error,
)

FORMAT = "sdfcsg-scene"
VERSION = 1
#: Largest magnitude accepted in a file: node parameters are float32.
FLOAT32_MAX = float(np.finfo(np.float32).max)

_TOP_KEYS = ("format", "version", "body", "camera", "lights", "background", "shapes")


@dataclass
class Scene:
    """A CSG ``body`` with an optional ``camera`` and ``lights``.

    ``lights``: list of Mitsuba emitter dictionaries (``{"type": "directional", ...}``, types in
    :data:`LIGHT_TYPES`; an ``[r, g, b]`` list is turned into ``{"type": "rgb", "value": [...]}``);
    ``None`` means the renderer's default lighting. ``background``: RGB radiance of rays that miss,
    or None. ``extra_shapes``: native Mitsuba shape dictionaries (e.g. a floor) by id.
    Bad values raise :class:`SceneError` naming the field (``lights[0].direction: ...``).
    """

    body: Node
    camera: Camera | None = None
    lights: list[dict] | None = None
    background: tuple | None = None
    extra_shapes: dict[str, dict] = field(default_factory=dict)

    def __post_init__(self):
        if not isinstance(self.body, Node):
            raise TypeError(f"body: expected an sdfcsg node, got {type(self.body).__name__}")
        if self.camera is not None and not isinstance(self.camera, Camera):
            raise TypeError(f"camera: expected sdfcsg.Camera, got {type(self.camera).__name__}")
        if self.lights is not None:
            self.lights = check_lights(self.lights, "lights")
        if self.background is not None:
            self.background = tuple(check_rgb(self.background, "background"))
        self.extra_shapes = check_shapes({} if self.extra_shapes is None else self.extra_shapes,
                                         "extra_shapes")


# ---------------------------------------------------------------------------------------------
# Nodes: dict -> Node
# ---------------------------------------------------------------------------------------------

def _layout(cls) -> tuple[str, set[str], set[str]]:
    """(children kind 'leaf' | 'child' | 'children', allowed fields, required fields) of a node class.

    Read from the constructor so that new node types need no second schema here.
    """
    from .program.primitives import Primitive

    if issubclass(cls, Primitive):
        return "leaf", set(cls.spec) | {"center", "albedo"}, set()
    kind, allowed, required = "leaf", set(), set()
    for p in list(inspect.signature(cls.__init__).parameters.values())[1:]:
        if p.kind is inspect.Parameter.VAR_POSITIONAL or p.name in ("a", "b"):
            kind = "children"
        elif p.name == "child":
            kind = "child"
        elif p.name != "name" and p.kind is not inspect.Parameter.VAR_KEYWORD:
            allowed.add(p.name)
            if p.default is inspect.Parameter.empty:
                required.add(p.name)
    return kind, allowed, required


def _share_key(d: dict, path: str):
    """('name', n) or ('id', i) identifying copies of one shared node; None for plain nodes."""
    if isinstance(d.get("name"), str):
        return ("name", d["name"])
    if "id" in d:
        if not isinstance(d["id"], str) or not d["id"]:
            raise scene_error(f"{path}.id", f"expected a non-empty string, got {d['id']!r}")
        return ("id", d["id"])
    return None


def node_from_dict(d, path: str = "body", _memo: dict | None = None) -> Node:
    """Build a node tree from its dict; errors are :class:`SceneError` with the JSON path."""
    memo = {} if _memo is None else _memo
    if not isinstance(d, dict):
        raise scene_error(path, f'expected a node object {{"type": ...}}, got {json_kind(d)}')
    key = _share_key(d, path)
    if key in memo:
        first, first_path, node = memo[key]
        if first == d:
            return node
        raise scene_error(path, f"{key[0]} {key[1]!r} is also used at {first_path} by a different node "
                         "(copies of one shared node must be identical)")
    node = _build(d, path, memo)
    if key is not None:
        if key in memo:  # a descendant carries the same name
            raise scene_error(path, f"{key[0]} {key[1]!r} is also used at {memo[key][1]} by a different node")
        memo[key] = (d, path, node)
    return node


def _build(d: dict, path: str, memo: dict) -> Node:
    kind_name = d.get("type")
    if not isinstance(kind_name, str) or kind_name not in REGISTRY:
        what = "missing" if "type" not in d else f"unknown node type {kind_name!r}"
        raise scene_error(f"{path}.type", f"{what} (known: {', '.join(sorted(REGISTRY))})")
    cls = REGISTRY[kind_name]
    kind, allowed, required = _layout(cls)
    container = {"leaf": set(), "child": {"child"}, "children": {"children"}}[kind]
    for k in d:
        if k not in allowed | container | {"type", "name", "id"}:
            raise scene_error(key_path(path, str(k)), f"unknown field for {kind_name} "
                       f"(allowed: {', '.join(sorted(allowed | container | {'name'}))})")
    for k in sorted((required | container) - set(d)):
        raise scene_error(f"{path}.{k}", f"missing (required by {kind_name})")
    children: list[Node] = []
    if kind == "child":
        children = [node_from_dict(d["child"], f"{path}.child", memo)]
    elif kind == "children":
        if not isinstance(d["children"], list):
            raise scene_error(f"{path}.children", f"expected a list of nodes, got {json_kind(d['children'])}")
        children = [node_from_dict(c, f"{path}.children[{i}]", memo) for i, c in enumerate(d["children"])]
    fields = {k: v for k, v in d.items() if k in allowed or k == "name"}
    try:
        return cls.build(children, fields)
    except (ValueError, TypeError, OverflowError) as e:
        raise _prefixed(path, e, allowed | container | {"name"}) from e


def _prefixed(path: str, e: Exception, names: set[str]) -> SceneError:
    """Constructor messages start with the parameter name (``radius: ...``): put the path before it."""
    msg = str(e)
    m = re.match(r"([A-Za-z_]\w*)((?:\[\d+\])*):", msg)
    if m and m.group(1) in names:
        return SceneError(f"{path}.{msg}", f"{path}.{m.group(1)}{m.group(2)}")
    return scene_error(path, msg)


# ---------------------------------------------------------------------------------------------
# Whole scenes: dict <-> Scene
# ---------------------------------------------------------------------------------------------

def _scan(obj, path: str, duplicates: dict | None = None) -> None:
    """Reject what Python's json accepts but a scene must not hold: NaN/Infinity, numbers beyond
    float32, and keys given twice (``duplicates``: id(dict) -> keys, recorded while parsing)."""
    if isinstance(obj, bool) or obj is None or isinstance(obj, str):
        return
    if isinstance(obj, (int, float)):
        if isinstance(obj, float) and not math.isfinite(obj):
            raise scene_error(path, f"expected a finite number, got {obj} (NaN and Infinity are not allowed)")
        if abs(obj) > FLOAT32_MAX:
            shown = f"{obj:.4g}" if isinstance(obj, float) else f"an integer of {len(str(abs(obj)))} digits"
            raise scene_error(path, f"expected a number within the float32 range (|x| <= {FLOAT32_MAX:.4g}), "
                             f"got {shown}")
        return
    if isinstance(obj, dict):
        for k in (duplicates or {}).get(id(obj), ()):
            raise scene_error(key_path(path, k), "duplicate key")
        for k, v in obj.items():
            _scan(v, key_path(path, str(k)), duplicates)
        return
    if isinstance(obj, list):
        for i, v in enumerate(obj):
            _scan(v, f"{path}[{i}]", duplicates)


def scene_from_dict(d, base=None, allow_paths=()) -> Scene:
    """Scene from a parsed scene file (see the module docstring for the format).

    The dict is untrusted input: file names in it resolve against ``base`` (default: the working
    directory) and must stay inside it or one of the ``allow_paths`` folders.
    """
    files = FileAccess.confined(os.getcwd() if base is None else base, allow_paths)
    with deep_tree():  # trees as deep as the constructors allow (nodes.MAX_DEPTH)
        return _scene_from_dict(d, files)


def _scene_from_dict(d, files: FileAccess) -> Scene:
    if not isinstance(d, dict):
        raise SceneError(f'expected a JSON object {{"format": "{FORMAT}", ...}}, got {json_kind(d)}')
    _scan(d, "")
    if d.get("format") != FORMAT:
        raise scene_error("format", f"expected {FORMAT!r}, got {d.get('format')!r}" if "format" in d
                   else f'missing (a scene file starts {{"format": "{FORMAT}", "version": {VERSION}, ...}})')
    version = d.get("version")
    if "version" not in d:
        raise scene_error("version", f"missing (expected {VERSION})")
    if isinstance(version, bool) or not isinstance(version, int) or version != VERSION:
        raise scene_error("version", f"unsupported scene file version {version!r} "
                                     f"(this sdfcsg reads version {VERSION})")
    for k in d:
        if k not in _TOP_KEYS:
            raise scene_error(key_path("", str(k)), f"unknown field (allowed: {', '.join(_TOP_KEYS)})")
    if "body" not in d:
        raise scene_error("body", "missing (the CSG node tree)")
    body = node_from_dict(d["body"], "body")
    camera = camera_from_dict(d["camera"]) if "camera" in d else None
    lights = check_lights(d["lights"], "lights") if "lights" in d else None
    background = tuple(check_rgb(d["background"], "background")) if "background" in d else None
    shapes = check_shapes(d.get("shapes", {}), "shapes", files)
    return Scene(body=body, camera=camera, lights=lights, background=background, extra_shapes=shapes)


def camera_from_dict(d) -> Camera:
    """A :class:`Camera` from its scene-file object; a bad field raises :class:`SceneError` naming it."""
    if not isinstance(d, dict):
        raise scene_error("camera", f"expected an object {{origin, target, up, fov}}, got {json_kind(d)}")
    allowed = tuple(Camera.__dataclass_fields__)  # the dataclass fields, in order
    for k in d:
        if k not in allowed:
            raise scene_error(key_path("camera", str(k)), f"unknown field (allowed: {', '.join(allowed)})")
    try:
        return Camera(**d)
    except (ValueError, TypeError, OverflowError) as e:
        raise _prefixed("camera", e, set(allowed)) from e


class _F32(float):
    """A float that holds a float32 parameter: written in its shortest float32 form (0.8, not
    0.800000011920929), which converts back to the same float32 on load."""


def _mark_f32(v):
    if isinstance(v, list):
        return [_mark_f32(x) for x in v]
    return _F32(v) if isinstance(v, float) else v


def _plain(obj, path: str, base: str | None = None):
    """JSON-ready copy (tuples/numpy -> lists/floats, Mitsuba transforms -> 4x4 lists, checked file
    names relative to ``base`` where they lie inside it); SceneError with the path for anything else."""
    if isinstance(obj, FileRef):
        return os.path.relpath(obj, base) if base is not None and path_inside(obj, base) else str(obj)
    if isinstance(obj, (bool, str)) or obj is None:
        return obj
    if "Transform" in type(obj).__name__ and hasattr(obj, "matrix"):
        return _plain(np.array(obj.matrix, dtype=np.float64), path)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        if not math.isfinite(obj):
            raise scene_error(path, f"cannot write the non-finite number {float(obj)} to a scene file")
        return obj if isinstance(obj, _F32) else float(obj)
    if isinstance(obj, dict):
        return {str(k): _plain(v, key_path(path, str(k)), base) for k, v in obj.items()}
    if isinstance(obj, (list, tuple, np.ndarray)):
        return [_plain(v, f"{path}[{i}]", base) for i, v in enumerate(list(obj))]
    raise scene_error(path, f"cannot write a {type(obj).__name__} to a scene file")


def _body_dict(body: Node) -> dict:
    """``body.to_dict()`` plus a file-only ``id`` on unnamed nodes that occur more than once, with
    the float32 parameters marked for short printing."""
    keys = {id(n): k for k, n in body.node_keys().items()}  # also rejects clashing names
    count: dict[int, int] = {}

    def visit(n):
        count[id(n)] = count.get(id(n), 0) + 1
        for c in n.children:
            visit(c)

    def annotate(n, d):
        for k in n.own_params():
            if k in d:
                d[k] = _mark_f32(d[k])
        if count[id(n)] > 1 and not n.name:
            d["id"] = keys[id(n)]
        kids = d.get("children", [d["child"]] if "child" in d else [])
        for c, cd in zip(n.children, kids):
            annotate(c, cd)

    visit(body)
    d = body.to_dict()
    annotate(body, d)
    return d


def scene_to_dict(scene, base=None) -> dict:
    """The scene file dict of a :class:`Scene` (or of a bare node, as a scene with only a body).

    ``base``: the folder the file will be written to; file names inside it are written relative
    to it (others absolute).
    """
    if isinstance(scene, Node):
        scene = Scene(body=scene)
    if not isinstance(scene, Scene):
        raise TypeError(f"scene: expected an sdfcsg Scene or Node, got {type(scene).__name__}")
    with deep_tree(scene.body):
        return _scene_dict(scene, base)


def _scene_dict(scene: Scene, base) -> dict:
    try:
        body = _body_dict(scene.body)
    except ValueError as e:
        raise scene_error("body", str(e)) from e
    d: dict[str, Any] = {"format": FORMAT, "version": VERSION, "body": body}
    if scene.camera is not None:
        d["camera"] = scene.camera.to_dict()
    if scene.lights is not None:
        d["lights"] = scene.lights
    if scene.background is not None:
        d["background"] = list(scene.background)
    if scene.extra_shapes:
        d["shapes"] = scene.extra_shapes
    out = _plain(d, "", None if base is None else os.path.realpath(base))
    _scan(out, "")  # e.g. a float32 parameter that overflowed to inf
    return out


# ---------------------------------------------------------------------------------------------
# Files
# ---------------------------------------------------------------------------------------------

def load_scene(path, allow_paths=()) -> Scene:
    """Read a scene file; any problem raises :class:`SceneError` naming the file and JSON path
    (a missing file raises ``FileNotFoundError``).

    Files the scene references (meshes, textures) resolve against the scene file's folder and must
    lie inside it, or inside one of the ``allow_paths`` folders.
    """
    path = os.fspath(path)
    files_base = os.path.dirname(os.path.abspath(path))
    FileAccess.confined(files_base, allow_paths)  # bad allow_paths fail before the file is read
    try:
        with open(path, "rb") as f:
            raw = f.read()
    except FileNotFoundError:
        raise
    except OSError as e:  # a folder, no permission, ...
        raise SceneError(f"{path}: cannot read the scene file: {e.strerror or e}") from None
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise SceneError(f"{path}: not a UTF-8 JSON text file ({e.reason} at byte {e.start})") from None
    with deep_tree():  # trees as deep as the constructors allow (nodes.MAX_DEPTH)
        return _parse(path, text, files_base, allow_paths)


def _parse(path: str, text: str, files_base: str, allow_paths) -> Scene:
    duplicates: dict[int, list[str]] = {}  # id(object) -> keys given twice (json keeps the last)

    def pairs(items):
        d = dict(items)
        if len(d) != len(items):
            seen: set = set()
            duplicates[id(d)] = [k for k, _ in items if k in seen or seen.add(k)]
        return d

    try:
        d = json.loads(text, object_pairs_hook=pairs)
    except json.JSONDecodeError as e:
        raise SceneError(f"{path}:{e.lineno}:{e.colno}: not valid JSON: {e.msg} "
                         f"(line {e.lineno}, column {e.colno})") from None
    except RecursionError:
        raise SceneError(f"{path}: body: nodes nested too deeply (sdfcsg reads trees up to "
                         f"{MAX_DEPTH} levels)") from None
    except ValueError as e:  # e.g. an integer literal beyond Python's digit limit
        raise SceneError(f"{path}: not a readable JSON file: {e}") from None
    try:
        _scan(d, "", duplicates)
        return scene_from_dict(d, files_base, allow_paths)
    except SceneError as e:
        raise SceneError(f"{path}: {e}", e.path) from None
    except RecursionError:
        raise SceneError(f"{path}: body: nodes nested too deeply (sdfcsg reads trees up to "
                         f"{MAX_DEPTH} levels)") from None


def _number(v: float) -> str:
    if isinstance(v, _F32):
        short = str(np.float32(v))
        if float(np.float32(float(short))) == v:  # the load path: JSON float, then float32
            return short
    return repr(float(v))


#: Nesting levels that get their own indented lines; deeper values are written on one line (the
#: indentation of a deep chain would make the file grow with the square of its depth).
_INDENT_LEVELS = 40


def _to_json(obj, level: int = 0) -> str:
    """Indented JSON with lists of plain values on one line."""
    if level >= _INDENT_LEVELS:
        return _compact(obj)
    if isinstance(obj, dict):
        if not obj:
            return "{}"
        pad = "  " * (level + 1)
        items = [f"{pad}{json.dumps(k)}: {_to_json(v, level + 1)}" for k, v in obj.items()]
        return "{\n" + ",\n".join(items) + "\n" + "  " * level + "}"
    if isinstance(obj, list):
        if not any(isinstance(v, (dict, list)) for v in obj):
            return _compact(obj)
        pad = "  " * (level + 1)
        return "[\n" + ",\n".join(pad + _to_json(v, level + 1) for v in obj) + "\n" + "  " * level + "]"
    return _compact(obj)


def _compact(obj) -> str:
    """JSON on one line, numbers as :func:`_number` writes them."""
    if isinstance(obj, dict):
        return "{" + ", ".join(f"{json.dumps(k)}: {_compact(v)}" for k, v in obj.items()) + "}"
    if isinstance(obj, list):
        return "[" + ", ".join(_compact(v) for v in obj) + "]"
    if isinstance(obj, float):
        return _number(obj)
    return json.dumps(obj)


def dumps(scene, base=None) -> str:
    """Scene file text of a :class:`Scene` or bare node (what :func:`save_scene` writes; ``base``
    as in :func:`scene_to_dict`)."""
    d = scene_to_dict(scene, base)
    with deep_tree():  # as deep as scene_to_dict allowed
        return _to_json(d) + "\n"


def save_scene(scene, path) -> None:
    """Write a :class:`Scene` (or a bare node) to ``path`` atomically.

    The text goes to a temporary file in the same folder, moved over ``path`` with
    ``os.replace`` (:func:`sdfcsg.fileio.write_atomic`): a failed save leaves an existing file
    untouched, a new file's mode follows the umask and a replaced file keeps its mode.
    """
    from .fileio import write_atomic

    path = os.fspath(path)
    write_atomic(path, dumps(scene, os.path.dirname(os.path.abspath(path))))
