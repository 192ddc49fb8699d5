"""Rendering API: Mitsuba scene dictionaries for CSG bodies and ``render`` (image I/O: :mod:`sdfcsg.images`).

>>> img = render(body, camera=Camera(origin=(4, 3, 2)), resolution=(512, 384), spp=4)
>>> save_image("out.png", img)

A body enters a Mitsuba scene as an ``sdfcsg_body`` shape (:func:`csg_shape`) rendered by the
``sdfcsg`` integrator (see ``sdfcsg/integrators/sphere_tracer.py`` for its parameters); both can
be mixed with native Mitsuba shapes and emitters in a hand-written dictionary.
"""

from __future__ import annotations

import atexit
import dataclasses
import math
import os

import numpy as np

from .backend import mitsuba
from .camera import Camera
from .frozen import render_frame
from .images import aov_for_display, load_image, save_image, srgb_decode, srgb_encode  # noqa: F401  (re-exported)
from .limits import (  # noqa: F401  (re-exported: render.MAX_*)
    MAX_FRAME_SAMPLES,
    MAX_PIXELS,
    MAX_SPP,
    check_frame,
    check_resolution,
    check_seed,
    check_spp,
)
from .program.nodes import PARAMS_LOCK, Node
from .render_cache import SceneCache, Unkeyable, body_key, plain_key
from .scene import Scene
from .scene_checks import FileRef, SceneError, check_ids, check_lights, check_shapes, file_refs, key_path

#: Output names of ``render(aov=...)`` and their channel counts.
AOVS = {"depth": 1, "normal": 3, "mask": 1, "albedo": 3, "ao": 1}
#: Shape and integrator ids used by :func:`scene_dict`.
BODY_ID = "body"
INTEGRATOR_ID = "integrator"
#: Lighting of a bare body: a dim sky and a key light from the upper front.
DEFAULT_LIGHTS = (
    {"type": "constant", "radiance": {"type": "rgb", "value": [0.2, 0.22, 0.25]}},
    {"type": "directional", "direction": [-0.45, -0.3, -0.84],
     "irradiance": {"type": "rgb", "value": [2.3, 2.2, 2.05]}},
)
DEFAULT_RESOLUTION = (512, 384)


# ---------------------------------------------------------------------------------------------
# Argument checks
# ---------------------------------------------------------------------------------------------

def check_aov(aov):
    """``aov`` if it is None or a name in :data:`AOVS`, else a ValueError."""
    if aov is not None and (not isinstance(aov, str) or aov not in AOVS):
        raise ValueError(f"aov: unknown output {aov!r} (expected None or one of the names {', '.join(AOVS)})")
    return aov


# ---------------------------------------------------------------------------------------------
# Scene dictionaries
# ---------------------------------------------------------------------------------------------

class BodyDict(dict):
    """A Mitsuba shape dict that also holds its node, so the (weak) body registry keeps it while
    the dict lives: ``mi.load_dict(scene_dict(sc.sphere(1)))`` works without a named variable."""

    body: Node


def csg_shape(body: Node, bsdf: dict | None = None) -> dict:
    """Mitsuba dict of an ``sdfcsg_body`` shape showing ``body`` (the node itself, not a copy).

    The body must stay alive until the scene is loaded (the returned dict keeps it); the loaded
    scene's ``sdfcsg`` integrator then holds it.
    """
    mitsuba()
    from sdfcsg.integrators.csg_shape import SHAPE_TYPE, register_body

    d = BodyDict({"type": SHAPE_TYPE, "body": register_body(body)})
    d.body = body
    if bsdf is not None:
        d["bsdf"] = bsdf
    return d


def _transform(value):
    """A checked ``to_world`` (:func:`~sdfcsg.scene_checks.check_transform`) as a Mitsuba transform."""
    mi = mitsuba()
    if not isinstance(value, (dict, list)):
        return value  # already a Mitsuba transform
    if isinstance(value, list):
        return mi.ScalarTransform4f(value)
    T = mi.ScalarTransform4f()
    if "translate" in value:
        T = T.translate(value["translate"])
    if "rotate" in value:
        T = T.rotate(axis=value["rotate"]["axis"], angle=value["rotate"]["angle"])
    if "scale" in value:
        s = value["scale"]
        T = T.scale([s] * 3 if np.isscalar(s) else s)
    return T


def _mitsuba_value(value):
    """A checked light or shape dict in Mitsuba's form: transforms as objects, file names as str."""
    if isinstance(value, dict):
        return {k: (_transform(v) if k == "to_world" else _mitsuba_value(v)) for k, v in value.items()}
    return str(value) if isinstance(value, FileRef) else value


def _native_shape(shape: dict, path: str, sid: str):
    """A checked native shape, loaded on its own (the camera's clip planes need its box). A file
    Mitsuba cannot read is named by its JSON path; Mitsuba's message is not shown, since it can
    quote the file's contents."""
    try:
        return mitsuba().load_dict({**_mitsuba_value(shape), "id": sid})
    except RuntimeError:
        refs = list(file_refs(shape, path))
        if not refs:
            raise
        names = ", ".join(f"{p} ({os.path.basename(r)!r})" for p, r in refs)
        raise SceneError(f"{path}: Mitsuba could not read the file(s) {names}: not a valid mesh or image "
                         f"of its format", refs[0][0]) from None


def _as_scene(body_or_scene) -> Scene:
    if isinstance(body_or_scene, Scene):
        return body_or_scene
    if isinstance(body_or_scene, Node):
        return Scene(body=body_or_scene)
    raise TypeError(f"body: expected an sdfcsg node or Scene, got {type(body_or_scene).__name__}")


def integrator_dict(aov: str | None = None, bodies: dict[str, Node] | None = None, background=None,
                    **options) -> dict:
    """The ``sdfcsg`` integrator dict; ``options`` are its plugin parameters (``max_steps=...``)."""
    from sdfcsg.integrators.csg_shape import register_body

    mitsuba()
    d = {"type": "sdfcsg", **options}
    if aov is not None:
        d["aovs"] = check_aov(aov)
    if bodies:
        d["bodies"] = ",".join(f"{sid}={register_body(b)}" for sid, b in bodies.items())
    if background is not None:
        d["background"] = _background(background)
    return d


def _background(value):
    try:
        c = [float(v) for v in (value if np.ndim(value) else [value] * 3)]
    except (TypeError, ValueError):
        raise ValueError(f"background: expected an RGB color, got {value!r}") from None
    if len(c) != 3 or not all(math.isfinite(v) and v >= 0 for v in c):
        raise ValueError(f"background: expected 3 finite non-negative numbers, got {value!r}")
    return c


def _settings(body_or_scene, camera, lights, background, shapes) -> tuple:
    """``(scene, camera, lights, background, shapes)`` of a :func:`scene_dict` call: the explicit
    arguments, else the Scene's fields, else the renderer's defaults (a TypeError naming the
    camera when it is not an sdfcsg.Camera)."""
    scene = _as_scene(body_or_scene)
    camera = camera if camera is not None else (scene.camera or Camera())
    if not isinstance(camera, Camera):
        raise TypeError(f"camera: expected sdfcsg.Camera, got {type(camera).__name__}")
    lights = lights if lights is not None else scene.lights
    if lights is None:
        lights = [dict(x) for x in DEFAULT_LIGHTS]
    background = background if background is not None else scene.background
    shapes = scene.extra_shapes if shapes is None else shapes
    return scene, camera, lights, background, shapes


def scene_dict(body_or_scene, camera: Camera | None = None, resolution=DEFAULT_RESOLUTION, spp: int = 4,
               lights: list[dict] | None = None, background=None, shapes: dict[str, dict] | None = None,
               aov: str | None = None, integrator: dict | None = None) -> dict:
    """The Mitsuba scene dictionary that :func:`render` loads.

    Explicit arguments override the Scene's fields. The body is the shape ``"body"``; its
    parameters show in ``mi.traverse`` as ``integrator.body.<key>`` (see :func:`param_key`).
    ``integrator``: extra sphere-tracer plugin parameters, e.g. ``{"max_steps": 128}``.
    """
    mi = mitsuba()
    scene, camera, lights, background, shapes = _settings(body_or_scene, camera, lights, background, shapes)
    if not isinstance(shapes, dict):
        check_shapes(shapes, "shapes")  # raises, naming the argument
    if not isinstance(integrator or {}, dict):
        raise TypeError(f"integrator: expected a dict of plugin parameters, got {type(integrator).__name__}")
    resolution, spp = check_resolution(resolution), check_spp(spp)
    check_frame(resolution, spp)
    lights = check_lights(lights, "lights")
    bodies = {sid: s for sid, s in shapes.items() if isinstance(s, BodyDict)}  # csg_shape() of other bodies
    native = {sid: _native_shape(shape, key_path("shapes", sid), sid) for sid, shape in
              check_shapes({sid: s for sid, s in shapes.items() if sid not in bodies}, "shapes").items()}
    bounds = None if None not in (camera.near_clip, camera.far_clip) else scene_bounds(scene.body, native)
    d = {"type": "scene",
         INTEGRATOR_ID: integrator_dict(aov, {BODY_ID: scene.body}, background, **(integrator or {})),
         "sensor": camera.sensor_dict(resolution, spp, bounds=bounds),
         BODY_ID: csg_shape(scene.body)}
    ids = {f"{INTEGRATOR_ID} (the integrator)": INTEGRATOR_ID, f"{BODY_ID} (the body)": BODY_ID,
           "sensor": "sensor"}
    for i, light in enumerate(lights):
        key = f"light{i}"
        ids[f"lights[{i}]" + (".id" if "id" in light else "")] = light.get("id", key)
        d[key] = _mitsuba_value(light)
    for sid, shape in {**bodies, **native}.items():
        if sid in d:
            raise SceneError(f"shapes.{sid}: id {sid!r} is reserved by the renderer", f"shapes.{sid}")
        ids[key_path("shapes", sid)] = sid
        d[sid] = shape
    check_ids(ids)
    del mi
    return d


def load_dict(d: dict):
    """``mi.load_dict(d)``; a plugin's own ValueError (``max_steps: must be ...``), which Mitsuba
    wraps in a RuntimeError with its traceback, comes out as a ValueError naming the node."""
    import re

    mi = mitsuba()
    try:
        return mi.load_dict(d)
    except RuntimeError as e:
        text = str(e)
        m = re.search(r'At dictionary node "([^"]*)".*\n(?:ValueError|TypeError): ([^\n]*)\s*$', text, re.S)
        if m is None:
            raise
        raise ValueError(f"{m.group(1)}.{m.group(2)}") from None


def scene_bounds(body: Node, shapes: dict) -> tuple[np.ndarray, np.ndarray]:
    """Box around the body (its SDF bounds, infinite for a half-space) and the loaded native
    ``shapes``, from which the camera's clip planes follow."""
    lo, hi = (np.asarray(v, dtype=np.float64) for v in body.bounds())
    for shape in shapes.values():
        box = shape.bbox()
        if box.valid():
            lo = np.minimum(lo, np.array(box.min, dtype=np.float64))
            hi = np.maximum(hi, np.array(box.max, dtype=np.float64))
    return lo, hi


def param_key(key: str, shape_id: str = BODY_ID, integrator_id: str = INTEGRATOR_ID) -> str:
    """``mi.traverse`` key of the body parameter ``key`` (``"ball.radius"``)."""
    return f"{integrator_id}.{shape_id}.{key}"


def load_mitsuba_scene(d: dict):
    """``mi.load_dict`` for hand-written dicts with ``sdfcsg`` shapes.

    Fills in the ``bodies`` list of ``sdfcsg`` integrators from the ``sdfcsg_body`` shapes, so body parameters are in
    ``mi.traverse`` right away (not only after the first render).
    """
    mi = mitsuba()
    from sdfcsg.integrators.csg_shape import SHAPE_TYPE, lookup_body

    d = dict(d)
    shapes = {k: v for k, v in d.items() if isinstance(v, dict) and v.get("type") == SHAPE_TYPE}
    for k, v in d.items():
        if isinstance(v, dict) and v.get("type") == "sdfcsg" and "bodies" not in v:
            d[k] = {**v, "bodies": ",".join(f"{sid}={s['body']}" for sid, s in shapes.items())}
    for s in shapes.values():
        lookup_body(s["body"])
    return mi.load_dict(d)


# ---------------------------------------------------------------------------------------------
# Rendering
# ---------------------------------------------------------------------------------------------

def render(body_or_scene, camera: Camera | None = None, resolution=DEFAULT_RESOLUTION, spp: int = 4,
           seed: int = 0, aov: str | None = None, lights=None, background=None, shapes=None,
           integrator: dict | None = None) -> np.ndarray:
    """Render a node or :class:`~sdfcsg.scene.Scene`; numpy float32 (H, W, C), linear.

    C is 3 (RGB radiance) or the channel count of ``aov`` (depth: ray distance, 0 on a miss;
    normal; mask; albedo; ao). See :func:`scene_dict` for the other arguments.

    Loaded scenes are reused (``render.cache``, a :class:`sdfcsg.render_cache.SceneCache`): a call
    with a body of the same structure as an earlier one (node types, tree shape, names, fields
    such as a boolean's smoothness or a rotation's axis) and the same settings (camera,
    resolution, spp, aov, lights, background, native shapes, integrator options) writes the new
    values into the scene loaded for the earlier one and replays its recorded frame. The image
    is the one a fresh scene gives, bit for bit: values that change what the loaded scene holds
    beyond them (the body's bounds, the pruning hierarchy) load a scene afresh. The cache holds
    copies of bodies, never the user's nodes. ``render.cache_clear()`` empties it,
    ``render.cache.size = 0`` turns it off, ``render.cache.info()`` counts hits and misses.
    Bodies with parameters carrying gradients, lights or shapes holding Mitsuba objects or
    naming files, and other bodies given through ``shapes`` bypass it.
    """
    seed = check_seed(seed)
    if aov in ("depth", "mask") and isinstance(integrator or {}, dict):
        integrator = {"shading": False, **(integrator or {})}  # only the AOV is returned
    args = (camera, resolution, spp, lights, background, shapes, aov, integrator)
    with PARAMS_LOCK:  # the body's parameters stay as they are from the dict to the image
        key = _cache_key(body_or_scene, *args) if SCENE_CACHE.size > 0 else None
        if key is not None:
            scene_obj = _as_scene(body_or_scene)

            def load(copy):
                own = copy if isinstance(body_or_scene, Node) else dataclasses.replace(scene_obj, body=copy)
                return load_dict(scene_dict(own, *args))

            return SCENE_CACHE.render(scene_obj.body, key, load,
                                      lambda scene: render_loaded(scene, spp=check_spp(spp), seed=seed, aov=aov))
        scene = load_dict(scene_dict(body_or_scene, *args))
        return render_loaded(scene, spp=check_spp(spp), seed=seed, aov=aov)


def _cache_key(body_or_scene, camera, resolution, spp, lights, background, shapes, aov, integrator) -> tuple | None:
    """The :data:`SCENE_CACHE` key of a :func:`render` call, or None where it cannot be cached (or
    the arguments are bad: :func:`scene_dict` then says why)."""
    try:
        scene, camera, lights, background, shapes = _settings(body_or_scene, camera, lights, background, shapes)
        body = scene.body
        if not isinstance(integrator or {}, dict):
            return None
        resolution, spp = check_resolution(resolution), check_spp(spp)
        check_frame(resolution, spp)
        check_aov(aov)
        if body.grad_enabled() or any(isinstance(s, BodyDict) for s in (shapes or {}).values()):
            return None
        cam = tuple(getattr(camera, f.name) for f in dataclasses.fields(camera))
        return (body_key(body), type(camera), plain_key(cam), resolution, spp, aov, plain_key(lights),
                plain_key(background), plain_key(shapes), plain_key(integrator or {}))
    except (Unkeyable, TypeError, ValueError, AttributeError):
        return None


def render_loaded(scene, spp: int, seed: int = 0, aov: str | None = None, params=None) -> np.ndarray:
    """Render an already loaded scene (from :func:`scene_dict`) to numpy, as :func:`render`.

    Repeated calls on the same scene replay frozen kernels (see :func:`render_frame`).
    """
    img = render_frame(scene, spp=spp, seed=seed, params=params)
    arr = np.asarray(img, dtype=np.float32)
    return (arr[..., 3:3 + AOVS[aov]] if aov else arr[..., :3]).copy()  # (the channels alone, contiguous)


#: The one :class:`sdfcsg.render_cache.SceneCache` of :func:`render`.
SCENE_CACHE = SceneCache()
render.cache = SCENE_CACHE
render.cache_clear = SCENE_CACHE.clear


@atexit.register
def _drop_kept_scenes():
    # Before Dr.Jit shuts down, which reports variables still alive as leaks (a scene holds
    # reference cycles: collected here too).
    import gc

    SCENE_CACHE.clear()
    gc.collect()
