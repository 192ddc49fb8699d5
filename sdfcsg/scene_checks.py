"""Checks of a scene's Mitsuba parts (lights, background, native shapes, ``to_world``, the files
they reference) and the :class:`SceneError` they raise; one code path for :class:`sdfcsg.Scene`,
the scene file loader, :func:`sdfcsg.render`, :func:`sdfcsg.fit` and the CLI.

Errors name the JSON path of the bad value (``lights[0].direction: must be a non-zero vector``).
Native shapes and lights are checked against the schemas below, so nothing reaches Mitsuba that
the schema does not know (Mitsuba crashes on some values, e.g. a null field).

Scene files are untrusted input. A file name in a scene file resolves against the scene file's
folder and must stay inside it (or inside a folder the caller allows, :class:`FileAccess`); it
must be a regular file of a known mesh or image format, no larger than
:data:`MAX_FILE_BYTES`, that starts like its format. Errors never show the file's contents.
"""

from __future__ import annotations

import json
import os
import re
import stat
from dataclasses import dataclass
from typing import Any

import numpy as np

from .program.nodes import check_scalar, check_vec3

#: Light type -> {field: kind}: the Mitsuba emitters that need no shape. ``to_world`` takes the
#: renderer's JSON form (``{"translate": [..], "rotate": {"axis": [..], "angle": deg}, "scale": s}``
#: or a 4x4 nested list), as do the ``to_world`` entries of native shapes.
LIGHT_TYPES: dict[str, dict[str, str]] = {
    "constant": {"radiance": "spectrum"},
    "directional": {"irradiance": "spectrum", "direction": "direction", "to_world": "transform"},
    "point": {"intensity": "spectrum", "position": "point", "to_world": "transform"},
    "spot": {"intensity": "spectrum", "cutoff_angle": "angle", "beam_width": "angle", "to_world": "transform"},
}

#: Fields every native shape may have.
SHAPE_COMMON: dict[str, str] = {"to_world": "transform", "flip_normals": "bool", "bsdf": "bsdf",
                                "emitter": "area"}
#: Native Mitsuba shape type -> {field: kind} (besides :data:`SHAPE_COMMON`).
SHAPE_TYPES: dict[str, dict[str, str]] = {
    "rectangle": {},
    "disk": {},
    "cube": {},
    "sphere": {"center": "point", "radius": "length"},
    "cylinder": {"p0": "point", "p1": "point", "radius": "length"},
    "ply": {"filename": "mesh:ply", "face_normals": "bool", "flip_tex_coords": "bool"},
    "obj": {"filename": "mesh:obj", "face_normals": "bool", "flip_tex_coords": "bool"},
}
#: BSDF type -> fields. The sphere tracer shades Lambert with the BSDF's diffuse reflectance.
BSDF_TYPES: dict[str, dict[str, str]] = {
    "diffuse": {"reflectance": "reflectance"},
    "twosided": {"bsdf": "bsdf"},
}
#: Texture type -> fields (a ``reflectance`` may be a texture).
TEXTURE_TYPES: dict[str, dict[str, str]] = {
    "bitmap": {"filename": "image", "raw": "bool", "filter_type": "choice:bilinear,nearest",
               "wrap_mode": "choice:repeat,mirror,clamp"},
    "checkerboard": {"color0": "reflectance", "color1": "reflectance"},
}
#: Emitters a native shape may carry.
AREA_TYPES: dict[str, dict[str, str]] = {"area": {"radiance": "spectrum"}}

#: File suffixes a reference may have, by kind, with the bytes such a file starts with (None:
#: a text format without a signature).
FILE_FORMATS: dict[str, dict[str, tuple[bytes, ...] | None]] = {
    "ply": {".ply": (b"ply\n", b"ply\r\n")},
    "obj": {".obj": None},
    "image": {".png": (b"\x89PNG\r\n\x1a\n",), ".jpg": (b"\xff\xd8\xff",), ".jpeg": (b"\xff\xd8\xff",),
              ".exr": (b"v/1\x01",), ".hdr": (b"#?",), ".pfm": (b"PF", b"Pf"), ".bmp": (b"BM",)},
}
#: Largest file a scene may reference.
MAX_FILE_BYTES = 256 * 1024 * 1024
#: Shape type of sdfcsg bodies: registry keys are never addressable from a scene.
_BODY_SHAPE = "sdfcsg_body"


class SceneError(ValueError):
    """A bad scene file or scene description; ``path`` is the JSON path of the bad value."""

    def __init__(self, message: str, path: str | None = None):
        super().__init__(message)
        self.path = path


@dataclass(frozen=True)
class FileAccess:
    """Where the file names of a scene resolve and which folders they may point into.

    ``base``: the folder relative names resolve against (a scene file's own folder); ``roots``:
    the folders references must stay inside after symbolic links are resolved (``None``: anywhere,
    for scenes built in Python); ``max_bytes``: the largest file accepted.
    """

    base: str
    roots: tuple[str, ...] | None = None
    max_bytes: int = MAX_FILE_BYTES

    @classmethod
    def confined(cls, base, allow_paths=(), max_bytes: int = MAX_FILE_BYTES) -> "FileAccess":
        """Names resolve against ``base`` and must stay inside it or one of ``allow_paths``."""
        if isinstance(allow_paths, (str, os.PathLike)):
            allow_paths = [allow_paths]
        roots = [os.path.realpath(base)]
        for i, p in enumerate(allow_paths or ()):
            if not isinstance(p, (str, os.PathLike)):
                raise TypeError(f"allow_paths[{i}]: expected a folder path, got {type(p).__name__}")
            if not os.path.isdir(p):
                raise ValueError(f"allow_paths[{i}]: {os.fspath(p)!r} is not a folder")
            roots.append(os.path.realpath(p))
        return cls(os.path.abspath(base), tuple(roots), max_bytes)


#: Python-built scenes: names relative to the working directory, no folder restriction.
TRUSTED = None


class FileRef(str):
    """A checked file name (absolute, symbolic links resolved); scene files store it relative to
    their own folder."""


def scene_error(path: str, msg: str) -> SceneError:
    """A :class:`SceneError` whose message starts with the JSON ``path`` of the bad value."""
    return SceneError(f"{path}: {msg}", path)


def json_kind(v) -> str:
    """JSON name of a value's type, for messages."""
    for t, name in ((bool, "a boolean"), (str, "a string"), (dict, "an object"), (list, "a list"),
                    ((int, float), "a number")):
        if isinstance(v, t):
            return name
    return "null" if v is None else type(v).__name__


def key_path(path: str, key: str) -> str:
    """The JSON path of ``key`` inside ``path``: ``a.b``, or ``a["odd key"]``."""
    if re.fullmatch(r"[A-Za-z_]\w*", key):
        return f"{path}.{key}" if path else key
    return f"{path}[{json.dumps(key)}]"


def _checked(fn, value, path, **rules):
    """Run a ``nodes.check_*`` validator, turning its errors (which name ``path``) into SceneError."""
    try:
        return fn(value, path, **rules)
    except (ValueError, TypeError, OverflowError) as e:
        msg = str(e)  # starts with ``path`` or a component of it (``path[1]: ...``)
        where = msg.split(": ", 1)[0] if msg.startswith(path) else path
        raise SceneError(msg if msg.startswith(path) else f"{path}: {msg}", where) from None


def check_rgb(value, path, upper: float | None = None) -> list[float]:
    """Three finite numbers >= 0 (an RGB colour or radiance); ``upper``: largest component."""
    v = _checked(check_vec3, value, path)
    if upper is not None and np.any((v < 0) | (v > upper)):
        raise scene_error(path, f"components must lie in [0, {upper:g}], got {v.tolist()}")
    if np.any(v < 0):
        raise scene_error(path, f"components must be >= 0, got {v.tolist()}")
    return v.tolist()


def _spectrum(value, path, upper: float | None = None):
    """A number >= 0, an [r, g, b] list, or ``{"type": "rgb", "value": [r, g, b]}`` (Mitsuba's form)."""
    if isinstance(value, dict):
        form = '{"type": "rgb", "value": [r, g, b]}'
        if value.get("type") != "rgb":
            raise scene_error(f"{path}.type", f'expected "rgb" (a colour is {form}), got {_shown(value.get("type"))}')
        for k in value:
            if k not in ("type", "value"):
                raise scene_error(key_path(path, str(k)), f"unknown field (a colour is {form})")
        if "value" not in value:
            raise scene_error(f"{path}.value", f"missing (a colour is {form})")
        return {"type": "rgb", "value": check_rgb(value["value"], f"{path}.value", upper)}
    if isinstance(value, (list, tuple, np.ndarray)):
        # Mitsuba reads a plain list as a vector, not a colour: give it the rgb wrapper.
        return {"type": "rgb", "value": check_rgb(value, path, upper)}
    v = _checked(check_scalar, value, path, nonnegative=upper is None)
    if upper is not None and not 0 <= v <= upper:
        raise scene_error(path, f"must lie in [0, {upper:g}], got {v}")
    return v


def _shown(value) -> str:
    """A short description of a bad value for a message (values of a scene file, never of other files)."""
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


def _type_name(obj: dict, path: str, types: dict, what: str) -> str:
    kind = obj.get("type")
    if "type" not in obj:
        raise scene_error(f"{path}.type", f"missing (a {what} type: one of {', '.join(sorted(types))})")
    if not isinstance(kind, str):
        raise scene_error(f"{path}.type", f"expected a {what} type name (one of {', '.join(sorted(types))}), "
                                   f"got {json_kind(kind)}")
    if kind not in types:
        hint = (" (sdfcsg bodies are not native shapes: a scene's CSG tree goes in 'body')"
                if kind == _BODY_SHAPE else "")
        raise scene_error(f"{path}.type",
                          f"unknown {what} type {_shown(kind)}{hint} (known: {', '.join(sorted(types))})")
    return kind


def _object(value, path: str, types: dict, what: str, files, common: dict | None = None) -> dict:
    """A validated copy of a ``{"type": ..., <fields>}`` object of one of ``types``."""
    if not isinstance(value, dict):
        raise scene_error(path, f'expected a {what} object {{"type": ...}}, got {json_kind(value)}')
    kind = _type_name(value, path, types, what)
    spec = {**(common or {}), **types[kind]}
    out: dict[str, Any] = {"type": kind}
    for key, v in value.items():
        if key == "type":
            continue
        kp = key_path(path, str(key))
        if key not in spec:
            raise scene_error(kp, f"unknown field for a {kind} {what} (allowed: {', '.join(sorted(spec))})")
        out[key] = _field(spec[key], v, kp, files)
    return out


def _field(kind: str, value, path: str, files):
    """One field of a light, shape, BSDF or texture, checked by its kind."""
    if value is None:
        raise scene_error(path, "must not be null")
    if kind == "spectrum":
        return _spectrum(value, path)
    if kind == "reflectance":  # a colour in [0, 1] or a texture
        if isinstance(value, dict) and value.get("type") in TEXTURE_TYPES:
            return _object(value, path, TEXTURE_TYPES, "texture", files)
        return _spectrum(value, path, upper=1.0)
    if kind == "direction":
        return _checked(check_vec3, value, path, nonzero=True).tolist()
    if kind == "point":
        return _checked(check_vec3, value, path).tolist()
    if kind == "length":
        return _checked(check_scalar, value, path, positive=True)
    if kind == "angle":
        v = _checked(check_scalar, value, path, positive=True)
        if not v < 180:
            raise scene_error(path, f"must be < 180 degrees, got {v}")
        return v
    if kind == "id":
        if not isinstance(value, str) or not value:
            raise scene_error(path, f"expected a non-empty string, got {_shown(value)}")
        return value
    if kind == "bool":
        if not isinstance(value, bool):
            raise scene_error(path, f"expected true or false, got {json_kind(value)}")
        return value
    if kind.startswith("choice:"):
        choices = kind.split(":", 1)[1].split(",")
        if value not in choices:
            raise scene_error(path, f"expected one of {', '.join(choices)}, got {_shown(value)}")
        return value
    if kind == "transform":
        return check_transform(value, path)
    if kind == "bsdf":
        return _object(value, path, BSDF_TYPES, "BSDF", files)
    if kind == "area":
        return _object(value, path, AREA_TYPES, "shape emitter", files)
    if kind.startswith("mesh:"):
        return check_file(value, path, kind.split(":", 1)[1], files)
    if kind == "image":
        return check_file(value, path, "image", files)
    raise AssertionError(f"unknown field kind {kind!r}")


def check_lights(lights, path: str = "lights") -> list[dict]:
    """Validated copies of Mitsuba emitter dicts (see :data:`LIGHT_TYPES`)."""
    if not isinstance(lights, (list, tuple)):
        raise scene_error(path, f"expected a list of light objects, got {json_kind(lights)}")
    return [_object(light, f"{path}[{i}]", LIGHT_TYPES, "light", TRUSTED, {"id": "id"})
            for i, light in enumerate(lights)]


def check_shapes(shapes, path: str = "shapes", files: FileAccess | None = TRUSTED) -> dict[str, dict]:
    """Validated copy of ``{id: native shape dict}`` (see :data:`SHAPE_TYPES`); file names are
    resolved and checked with ``files`` (``TRUSTED``: relative to the working directory, anywhere)."""
    if not isinstance(shapes, dict):
        raise scene_error(path, f"expected an object of id -> shape, got {json_kind(shapes)}")
    out = {}
    for sid, shape in shapes.items():
        p = key_path(path, str(sid))
        if not isinstance(sid, str) or not sid:
            raise scene_error(p, f"shape id must be a non-empty string, got {sid!r}")
        out[sid] = _object(shape, p, SHAPE_TYPES, "shape", files, SHAPE_COMMON)
    return out


def check_ids(ids: dict[str, str]) -> None:
    """Mitsuba object ids must be unique in a scene: ``ids`` maps each id to the path that sets it."""
    seen: dict[str, str] = {}
    for path, oid in ids.items():
        if oid in seen:
            raise scene_error(path, f"id {oid!r} is already used by {seen[oid]}")
        seen[oid] = path


def check_transform(value, path: str):
    """A ``to_world`` in the renderer's JSON form (or a Mitsuba transform object, kept as is);
    singular or non-affine matrices are refused."""
    if "Transform" in type(value).__name__:
        _check_matrix(np.array(value.matrix, dtype=np.float64), path)
        return value
    if isinstance(value, (list, tuple)):
        rows = [_checked(_row4, r, f"{path}[{i}]") for i, r in enumerate(value)]
        if len(rows) != 4:
            raise scene_error(path, f"expected a 4x4 matrix (4 rows), got {len(rows)} rows")
        _check_matrix(np.array(rows, dtype=np.float64), path)
        return rows
    if not isinstance(value, dict):
        raise scene_error(path, 'expected a 4x4 matrix or {"translate": .., "rotate": .., "scale": ..}, '
                         f"got {json_kind(value)}")
    out: dict[str, Any] = {}
    for k, v in value.items():
        kp = key_path(path, str(k))
        if k == "translate":
            out[k] = _checked(check_vec3, v, kp).tolist()
        elif k == "rotate":
            if not isinstance(v, dict) or set(v) != {"axis", "angle"}:
                raise scene_error(kp, f'expected {{"axis": [x, y, z], "angle": degrees}}, got {_shown(v)}')
            out[k] = {"axis": _checked(check_vec3, v["axis"], f"{kp}.axis", nonzero=True).tolist(),
                      "angle": _checked(check_scalar, v["angle"], f"{kp}.angle")}
        elif k == "scale":
            s = _checked(check_vec3, v, kp, scalar_ok=True)
            if np.any(s == 0):
                raise scene_error(kp, f"components must be non-zero, got {s.tolist()}")
            out[k] = s.tolist() if isinstance(v, (list, tuple, np.ndarray)) else float(s[0])
        else:
            raise scene_error(kp, "unknown transform field (allowed: translate, rotate, scale)")
    return out


def _check_matrix(m: np.ndarray, path: str) -> None:
    if m.shape != (4, 4) or not np.all(np.isfinite(m)):
        raise scene_error(path, "expected a finite 4x4 matrix")
    if not np.array_equal(m[3], [0.0, 0.0, 0.0, 1.0]):
        raise scene_error(path, f"the last row must be [0, 0, 0, 1] (an affine transform), got {m[3].tolist()}")
    a = m[:3, :3]
    # Relative to the columns' lengths: a transform that flattens space to a plane or a line.
    scale = float(np.prod(np.linalg.norm(a, axis=0)))
    if not scale > 0 or abs(float(np.linalg.det(a))) <= 1e-9 * scale:
        raise scene_error(path, "the matrix is singular (it flattens the shape)")


def _row4(row, path):
    if isinstance(row, (str, bytes)) or not hasattr(row, "__len__") or len(row) != 4:
        raise ValueError(f"{path}: expected a row of 4 numbers, got {_shown(row)}")
    return [check_scalar(x, f"{path}[{j}]") for j, x in enumerate(row)]


# ---------------------------------------------------------------------------------------------
# File references
# ---------------------------------------------------------------------------------------------

def path_inside(real: str, root: str) -> bool:
    """Whether the resolved file name ``real`` is ``root`` or lies under it."""
    return real == root or real.startswith(root.rstrip(os.sep) + os.sep)


def check_file(value, path: str, fmt: str, files: FileAccess | None) -> FileRef:
    """The checked absolute name of a file a scene references (see the module docstring)."""
    if not isinstance(value, str) or not value:
        raise scene_error(path, f"expected a file name, got {json_kind(value)}")
    if "\0" in value:
        raise scene_error(path, "file names cannot contain NUL characters")
    access = files or FileAccess(os.getcwd())
    real = os.path.realpath(os.path.join(access.base, os.path.expanduser(value) if files is None else value))
    if access.roots is not None and not any(path_inside(real, r) for r in access.roots):
        raise scene_error(path, f"{value!r} is outside the scene's folder; a scene file may only reference files "
                         "inside its own folder (allow another folder with allow_paths= or --allow-path)")
    suffixes = FILE_FORMATS[fmt]
    ext = os.path.splitext(real)[1].lower()
    if ext not in suffixes:
        raise scene_error(path, f"{value!r}: expected a {'/'.join(sorted(suffixes))} file")
    try:
        # O_NONBLOCK: a FIFO swapped in after the checks above must not block the open.
        fd = os.open(real, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError:
        raise scene_error(path, f"{value!r}: no such file") from None
    except OSError as e:
        raise scene_error(path, f"{value!r}: cannot open the file ({e.strerror or e})") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise scene_error(path, f"{value!r}: not a regular file")
        if st.st_size > access.max_bytes:
            raise scene_error(path, f"{value!r}: the file has {st.st_size} bytes, more than the limit of "
                             f"{access.max_bytes}")
        magic = suffixes[ext]
        if magic is not None:
            head = os.read(fd, max(len(m) for m in magic))
            if not any(head.startswith(m) for m in magic):
                raise scene_error(path, f"{value!r}: not a {ext[1:].upper()} file (it does not start like one)")
    finally:
        os.close(fd)
    return FileRef(real)


def file_refs(obj, path: str = ""):
    """(JSON path, :class:`FileRef`) of every checked file name in a validated dict or list."""
    if isinstance(obj, FileRef):
        yield path, obj
    elif isinstance(obj, dict):
        for k, v in obj.items():
            yield from file_refs(v, key_path(path, str(k)))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from file_refs(v, f"{path}[{i}]")
