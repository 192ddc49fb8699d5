"""The editor's renderer: one worker thread that owns Dr.Jit and streams JPEG frames.

Every Dr.Jit and Mitsuba call of the editor happens on the :class:`Viewer`'s worker thread: it
builds the body from the submitted scene-file dict, keeps the loaded Mitsuba scene and an
:class:`sdfcsg.EditView` while the structure stays the same (then a parameter edit is only
``body.set_params``; camera changes, light intensities and the directional light's direction
are written through ``mi.traverse``), renders the first frame after a change at 1 spp and, at
rest, refines it progressively up to ``max_spp``. A new structure, other lights, AOV or frame
size load a new scene (a new kernel); the last few loaded scenes are kept, so an undo of a
structural edit shows its kept scene again. Other threads only hand it work (latest wins) and
get frames through ``on_frame`` and results through futures.

>>> viewer = Viewer(on_frame=lambda f: (send(f), viewer.ack(f.id)))
>>> viewer.submit(model.document(), model.version, model.structure, model.values())
>>> path = viewer.pick(0.5, 0.5).result()
>>> viewer.close()
"""

from __future__ import annotations

import concurrent.futures
import functools
import io
import json
import math
import os
import tempfile
import threading
import time
from collections import OrderedDict, deque
from dataclasses import dataclass

import numpy as np

from ..mesh import FORMATS as EXPORT_FORMATS

#: Largest frame side (pixels): larger viewports are letterboxed by the page.
MAX_RESOLUTION = 2048
#: Samples per refinement pass at rest (few distinct counts: each is a frozen recording) ...
REFINE_SPP = 4
#: ... halved (down to 2: each frame costs its encoding too) while a pass takes longer than
#: this, since a change waits for the pass under way (a kernel cannot be interrupted).
PASS_BUDGET_MS = 40.0
JPEG_QUALITY = 85
#: Refinement starts this many seconds after the last input (a slider drag sends edits every
#: few tens of ms: a refinement pass between two would delay the second by a pass) ...
REFINE_DELAY = 0.1
#: ... and after this many after an interactive camera change, in case the page's last
#: "interactive: false" message is lost.
REST_SECONDS = 0.3
#: Samples along a picking ray in the body's box, then per refinement round around the hit.
PICK_SAMPLES = 2048
PICK_REFINE = 64
PICK_ROUNDS = 4
#: Mesh formats of :meth:`Viewer.export`.
#: Largest sampling grid of an export from the page (256 MiB of float32): a small edge on a big
#: body is refused with the mesher's own message instead of holding the worker for minutes.
EXPORT_MAX_SAMPLES = 1 << 26
#: The compare job's grid edge as a share of the body's largest extent (about `sdfcsg compare`'s
#: 0.02 for the unit-scale examples), so its meshes have a bounded size at any scale.
COMPARE_EDGE_FRACTION = 0.01
#: AOVs the viewer can show (None: the shaded image).
VIEW_AOVS = (None, "normal", "depth", "ao", "mask", "albedo")
#: Loaded scenes kept besides the shown one (by structure, lights, AOV and size): an undo of a
#: structural edit or a switch back to an AOV shows a kept scene again without a new load.
SHELF = 3
#: Largest fit target side and number of target views.
MAX_FIT_TARGETS = 16


@dataclass
class Frame:
    """One rendered frame. ``version``: the document version it shows; ``spp``: samples averaged
    so far; ``render_ms``: time from taking the change to the image (edit, reload, render; not
    the JPEG encoding); ``compiled``: this frame needed a new scene (a new kernel); ``final``:
    refinement reached ``max_spp``; ``inputs``: the last input sequence number it reflects;
    ``error``: the message of a submitted document or change that was refused (the frame then
    shows the previous state), else None."""

    id: int
    version: int
    spp: int
    width: int
    height: int
    aov: str | None
    jpeg: bytes
    render_ms: float
    compiled: bool
    final: bool
    inputs: int
    error: str | None = None


class ViewerClosed(RuntimeError):
    """The viewer was closed before the work ran."""


def _check_int(v, name: str, lo: int = 0, hi: int | None = None) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo or (hi is not None and v > hi):
        rng = f"in [{lo}, {hi}]" if hi is not None else f">= {lo}"
        raise ValueError(f"{name}: expected an integer {rng}, got {v!r}")
    return int(v)


def _check_float(v, name: str, lo: float, hi: float) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name}: expected a number in [{lo}, {hi}], got {v!r}")
    v = float(v)
    if not (math.isfinite(v) and lo <= v <= hi):
        raise ValueError(f"{name}: expected a number in [{lo}, {hi}], got {v!r}")
    return v


def _camera_dict(camera) -> dict:
    """A checked camera dict (``origin``/``target``/``up``/``fov``, clip planes optional), as the
    scene file's ``camera`` (its messages: ``camera.fov: ...``)."""
    from ..scene import _camera_from_dict

    return _camera_from_dict(camera).to_dict()


def _plain_json(obj):
    """``obj`` with non-finite floats as None and tuples as lists (strict JSON)."""
    if isinstance(obj, dict):
        return {str(k): _plain_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain_json(v) for v in obj]
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


_LUT_SIZE = 1 << 14


@functools.cache
def _srgb_lut() -> np.ndarray:
    """8-bit ``srgb_encode`` of :data:`_LUT_SIZE` steps of [0, 1]: a table look-up per pixel
    instead of a power per channel (a step is 0.2 of an 8-bit level at most, at the steep start
    of the curve)."""
    from ..images import srgb_encode

    return np.round(srgb_encode(np.linspace(0.0, 1.0, _LUT_SIZE)) * 255.0).astype(np.uint8)


class _FitStopped(Exception):
    pass


class Viewer:
    """Frames of an edited scene from one worker thread that owns Dr.Jit (see the module doc).

    ``on_frame(frame)`` is called from the worker with each :class:`Frame`; one frame is in
    flight at a time: the next comes only after :meth:`ack` of this one (a change that comes
    meanwhile is rendered at once, and its frame sent at the ack). ``on_status(status)``
    (optional) is called from the worker with :attr:`status` whenever it changes (a compile
    starts or ends, a job, an error), so a page can show a busy mark. ``resolution``:
    ``(width, height)``, multiples of 4; ``max_spp``: samples per pixel refinement stops at;
    ``base``, ``allow_paths``: where file names in submitted documents may point (as
    :func:`sdfcsg.scene_from_dict`). Exceptions of the work never end the worker: a refused
    document is reported in ``status["error"]`` and on the next frame (``Frame.error``), and
    the previous scene keeps rendering; errors of jobs go to their futures.
    """

    def __init__(self, on_frame, resolution=(512, 384), max_spp: int = 64, base=None, allow_paths=(),
                 on_status=None):
        if not callable(on_frame):
            raise TypeError(f"on_frame: expected a function of the frame, got {type(on_frame).__name__}")
        if on_status is not None and not callable(on_status):
            raise TypeError(f"on_status: expected a function of the status or None, got {type(on_status).__name__}")
        self._on_frame = on_frame
        self._on_status = on_status
        self._res = self._check_resolution(*self._pair(resolution))
        self.max_spp = _check_int(max_spp, "max_spp", 1, 4096)
        self.base = base
        self.allow_paths = tuple(allow_paths)
        self._cond = threading.Condition()
        # Shared with the other threads (under _cond): what the worker is to do next.
        self._pending_doc = None  # (doc, version, structure, values, inputs), latest wins
        self._pending_camera = None  # (camera dict, interactive, inputs)
        self._aov = None
        self._camera: dict | None = None  # the latest camera asked for (or the document's)
        self._interactive = False
        self._last_input = 0.0
        self._in_flight: int | None = None
        self._held: Frame | None = None  # rendered while one was in flight: sent at its ack
        self._jobs: deque = deque()
        self._closed = False
        self._fit_stop = threading.Event()
        self._status = {"compiling": False, "job": None, "spp": 0, "error": None}
        # Worker-only state.
        self._scene = None  # sdfcsg Scene of the current document
        self._mi_scene = None
        self._view = None  # its EditView
        self._params = None  # mi.traverse of the Mitsuba scene
        self._structure = None
        self._outside = None  # background and shapes of the loaded document (JSON text)
        self._lights = None  # its lights (as in the document)
        self._values: dict = {}  # parameter values the body holds, by key
        self._version = -1
        self._inputs = 0
        self._loaded = None  # (aov, resolution) of the loaded scene
        self._acc = None  # the image so far (float32, H x W x C) and its samples
        self._acc_spp = 0
        self._failed = False  # the last render failed: wait for a change before trying again
        self._stale = False  # changes applied by a job that no frame shows yet
        self._stale_compiled = False
        self._refused = None  # (aov, resolution) whose load failed: not tried again
        self._pending_scene = None  # (scene, version, structure, outside, values, lights) being loaded
        self._shelf: OrderedDict = OrderedDict()  # key -> state of a loaded scene not shown (see SHELF)
        self._last_doc = None  # the last document applied (set again after a fit)
        self._took = False  # the last _apply took a document or a camera
        self._frame_id = 0
        self._pass_spp = REFINE_SPP  # samples of the next refinement pass (see PASS_BUDGET_MS)
        self._passes: set = set()  # pass sample counts run (recorded) on the loaded scene
        self._thread = threading.Thread(target=self._run, name="sdfcsg-viewer", daemon=True)
        self._thread.start()

    # -- the API other threads call -----------------------------------------------------------
    @staticmethod
    def _pair(resolution):
        try:
            w, h = resolution
        except (TypeError, ValueError):
            raise ValueError(f"resolution: expected (width, height), got {resolution!r}") from None
        return w, h

    @staticmethod
    def _check_resolution(width, height) -> tuple[int, int]:
        w = _check_int(width, "width", 4, MAX_RESOLUTION)
        h = _check_int(height, "height", 4, MAX_RESOLUTION)
        if w % 4 or h % 4:
            raise ValueError(f"resolution: width and height must be multiples of 4, got {w}x{h}")
        return w, h

    def submit(self, doc: dict, version: int, structure: int, values: dict, inputs: int = 0) -> None:
        """Show the scene-file dict ``doc`` (``version``/``structure``/``values`` as the model's).

        Latest wins: a document not yet taken by the worker is replaced. While ``structure``
        and the lights are the same as the shown one's, the worker only sets the changed
        ``values`` (fast path); otherwise it builds and loads a new scene. The first document's
        camera is the initial camera."""
        if not isinstance(doc, dict):
            raise TypeError(f"doc: expected a scene-file dict, got {type(doc).__name__}")
        if not isinstance(values, dict):
            raise TypeError(f"values: expected a dict of parameter values by key, got {type(values).__name__}")
        version = _check_int(version, "version")
        structure = _check_int(structure, "structure", -2**62)
        inputs = _check_int(inputs, "inputs")
        with self._cond:
            self._pending_doc = (doc, version, structure, dict(values), inputs)
            self._last_input = time.monotonic()
            self._cond.notify_all()

    @property
    def camera(self) -> dict | None:
        """The current camera dict (``origin``, ``target``, ``up``, ``fov``); None before the
        first document."""
        with self._cond:
            return None if self._camera is None else dict(self._camera)

    def set_camera(self, camera: dict, interactive: bool = False, inputs: int = 0) -> None:
        """View from ``camera`` (checked here: ValueError naming the field); ``interactive``: more
        changes follow (a drag), so no refinement until it ends. No reload: the sensor's
        transform, field of view and clip planes are written through ``mi.traverse``."""
        cam = _camera_dict(camera)
        if not isinstance(interactive, bool):
            raise ValueError(f"interactive: expected true or false, got {interactive!r}")
        inputs = _check_int(inputs, "inputs")
        with self._cond:
            self._pending_camera = (cam, interactive, inputs)
            self._camera = cam
            self._interactive = interactive
            self._last_input = time.monotonic()
            self._cond.notify_all()

    def set_aov(self, aov: str | None) -> None:
        """Show the shaded image (None) or an AOV: ``"normal"``, ``"depth"``, ``"ao"`` (also
        ``"mask"``, ``"albedo"``). A new AOV loads a new scene."""
        if aov not in VIEW_AOVS or not (aov is None or isinstance(aov, str)):
            raise ValueError(f"aov: expected null or one of {', '.join(a for a in VIEW_AOVS if a)}, got {aov!r}")
        with self._cond:
            self._aov = aov
            self._last_input = time.monotonic()
            self._cond.notify_all()

    def set_resolution(self, width: int, height: int) -> None:
        """Frame size: multiples of 4 up to :data:`MAX_RESOLUTION`; a new size loads a new scene."""
        res = self._check_resolution(width, height)
        with self._cond:
            self._res = res
            self._last_input = time.monotonic()
            self._cond.notify_all()

    def ack(self, frame_id: int) -> None:
        """The frame ``frame_id`` (or a later one) was shown: the next may come."""
        frame_id = _check_int(frame_id, "frame", 0, 2**62)
        with self._cond:
            if self._in_flight is not None and frame_id >= self._in_flight:
                self._in_flight = None
                self._cond.notify_all()

    @property
    def status(self) -> dict:
        """``{"compiling": bool, "job": str | None, "spp": int, "error": None | {"message",
        "key", "version"}}``: a new scene is being built, the job running, samples of the last
        frame, the last refused change."""
        with self._cond:
            return {**self._status}

    def job(self, fn, *args, name: str = "job") -> concurrent.futures.Future:
        """Run ``fn(*args)`` on the worker thread (after the frame it is rendering); its result
        or exception in the future."""
        if not callable(fn):
            raise TypeError(f"fn: expected a function, got {type(fn).__name__}")
        fut: concurrent.futures.Future = concurrent.futures.Future()
        with self._cond:
            if self._closed:
                fut.set_exception(ViewerClosed("the viewer is closed"))
                return fut
            self._jobs.append((fn, args, fut, name))
            self._cond.notify_all()
        return fut

    def pick(self, x: float, y: float) -> concurrent.futures.Future:
        """The tree path (list of child indices, see the editor brief) of the primitive occurrence
        whose surface is at ``(x, y)`` of the image (each in [0, 1], from the top left), or
        None where the ray hits nothing; as a future."""
        x = _check_float(x, "x", 0.0, 1.0)
        y = _check_float(y, "y", 0.0, 1.0)
        return self.job(self._pick, x, y, name="pick")

    def export(self, fmt: str, edge_length: float) -> concurrent.futures.Future:
        """The current body's mesh (``Node.export``) as the bytes of a ``fmt`` file (stl, obj,
        ply, glb, 3mf), sampled at ``edge_length``; as a future."""
        if not isinstance(fmt, str) or fmt.lower() not in EXPORT_FORMATS:
            raise ValueError(f"format: expected one of {', '.join(EXPORT_FORMATS)}, got {fmt!r}")
        edge = _check_float(edge_length, "edge_length", 0.0, 1e6)
        if edge <= 0:
            raise ValueError(f"edge_length: must be > 0, got {edge_length!r}")
        return self.job(self._export, fmt.lower(), edge, name="export")

    def screenshot(self) -> concurrent.futures.Future:
        """PNG bytes of the current view as refined so far; as a future."""
        return self.job(self._screenshot, name="screenshot")

    def compare(self) -> concurrent.futures.Future:
        """``sc.compare`` of the current body: its figures (JSON-ready, non-finite numbers as
        None) and ``"sheet_png"``: the image sheet's bytes; as a future."""
        return self.job(self._compare, name="compare")

    def fit(self, targets, keys, iterations: int = 100, lr: float = 0.02,
            on_progress=None) -> concurrent.futures.Future:
        """Fit the parameters ``keys`` of the current body to ``targets`` (``[(camera dict or None,
        H x W x 3 linear float image)]``; None: the document's camera) with ``sc.fit``.

        Frames keep coming during the fit, showing the fit's current values;
        ``on_progress(iteration, loss, values)`` is called from the worker after each step;
        :meth:`stop_fit` ends it. Result: ``{"values": the values of the lowest loss seen, by
        key, "loss": [loss per iteration], "stopped": bool}``. The document is not changed (apply
        the values as one edit)."""
        if not isinstance(targets, (list, tuple)) or not 1 <= len(targets) <= MAX_FIT_TARGETS:
            raise ValueError(f"targets: expected a list of 1 to {MAX_FIT_TARGETS} (camera, image) pairs")
        checked = []
        for i, t in enumerate(targets):
            if not isinstance(t, (list, tuple)) or len(t) != 2:
                raise ValueError(f"targets[{i}]: expected a (camera, image) pair")
            cam = None if t[0] is None else _camera_dict(t[0])
            img = np.asarray(t[1])
            if (img.ndim != 3 or img.shape[2] != 3 or not 4 <= img.shape[0] <= MAX_RESOLUTION
                    or not 4 <= img.shape[1] <= MAX_RESOLUTION or not np.issubdtype(img.dtype, np.number)):
                raise ValueError(f"targets[{i}].image: expected an H x W x 3 image of 4 to {MAX_RESOLUTION} pixels a "
                                 f"side, got shape {img.shape}")
            checked.append((cam, np.array(img, dtype=np.float32)))
        if not isinstance(keys, (list, tuple)) or not keys or not all(isinstance(k, str) for k in keys):
            raise ValueError("keys: expected a non-empty list of parameter keys")
        iterations = _check_int(iterations, "iterations", 1, 100_000)
        lr = _check_float(lr, "lr", 0.0, 1e3)
        if on_progress is not None and not callable(on_progress):
            raise TypeError("on_progress: expected a function or None")
        self._fit_stop.clear()
        return self.job(self._fit, checked, list(keys), iterations, lr, on_progress, name="fit")

    def stop_fit(self) -> None:
        """End the running fit after its current step (its result keeps the best values)."""
        self._fit_stop.set()

    def close(self, timeout: float | None = 30.0) -> None:
        """Stop the worker (after its current step), fail the jobs not started, join the thread."""
        with self._cond:
            self._closed = True
            jobs, self._jobs = list(self._jobs), deque()
            self._cond.notify_all()
        self._fit_stop.set()
        for _, _, fut, _ in jobs:
            if fut.set_running_or_notify_cancel():
                fut.set_exception(ViewerClosed("the viewer was closed before this ran"))
        if threading.current_thread() is not self._thread:
            self._thread.join(timeout)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # -- the worker ------------------------------------------------------------------------------
    def _run(self) -> None:
        while True:
            task = None
            with self._cond:
                while task is None:
                    if self._closed:
                        return
                    if self._in_flight is None and self._held is not None:
                        task = "send"
                        break
                    if self._jobs:
                        task = self._jobs.popleft()
                        break
                    wait = None
                    if self._changes_pending():  # (while one is in flight too: held until its ack)
                        task = "frame"
                        break
                    if self._in_flight is None and self._held is None:
                        if self._can_refine():
                            delay = REST_SECONDS if self._interactive else REFINE_DELAY
                            rest = self._last_input + delay - time.monotonic()
                            if rest <= 0:
                                task = "frame"
                                break
                            wait = rest
                    self._cond.wait(wait)
            if task == "send":
                with self._cond:
                    frame, self._held = self._held, None
                self._deliver(frame)
            elif task == "frame":
                try:
                    self._step()
                except Exception as e:  # never end the worker: say so and wait for the next change
                    self._failed = True
                    self._set_error(e, None)
                    self._set_status(compiling=False)
            else:
                fn, args, fut, name = task
                if fut.set_running_or_notify_cancel():
                    self._set_status(job=name)
                    try:
                        with self._deep(any_tree=True):  # (a job may load a new document first)
                            fut.set_result(fn(*args))
                    except BaseException as e:  # (a job's own error belongs to its future)
                        fut.set_exception(e)
                    self._set_status(job=None, compiling=False)

    def _deep(self, body=None, any_tree: bool = False):
        """``deep_tree`` of ``body`` or the shown body (``any_tree``: of any depth): walks of
        deep trees need a raised recursion limit (the node entry points raise it themselves,
        EditView and the atom walks do not)."""
        from ..program.nodes import deep_tree

        body = body if body is not None else (self._scene.body if self._scene is not None else None)
        return deep_tree(body) if body is not None and not any_tree else deep_tree()

    def _changes_pending(self) -> bool:
        want = (self._aov, self._res)
        return (self._pending_doc is not None or self._pending_camera is not None or self._stale
                or (self._scene is not None and self._loaded != want and want != self._refused))

    def _can_refine(self) -> bool:
        return self._view is not None and not self._failed and 0 < self._acc_spp < self.max_spp

    def _set_status(self, **changes) -> None:
        with self._cond:
            if all(self._status.get(k) == v for k, v in changes.items()):
                return
            self._status.update(changes)
            status = dict(self._status)
        if self._on_status is not None:
            try:
                self._on_status(status)
            except Exception:  # (a listener's failure is not the renderer's)
                pass

    def _set_error(self, e: BaseException | None, version) -> None:
        self._set_status(error=None if e is None else {
            "message": str(e) or type(e).__name__, "key": getattr(e, "path", None) or getattr(e, "key", None),
            "version": version})

    def _take(self):
        """Pending changes, taken from the shared state."""
        with self._cond:
            doc, cam = self._pending_doc, self._pending_camera
            self._pending_doc = self._pending_camera = None
            want = (self._aov, self._res)
        return doc, cam, want

    def _apply(self):
        """Apply the pending changes without rendering: ``(changed, compiled, error)``."""
        doc, cam, want = self._take()
        self._took = doc is not None or cam is not None
        changed = compiled = False
        error = None
        new_scene = None
        if doc is not None:
            d, version, structure, values, inputs = doc
            try:
                new_scene, changed = self._apply_doc(d, version, structure, values)
                if new_scene is None:
                    self._last_doc = doc
            except Exception as e:  # a refused document: the shown one stays
                error = e
                self._set_error(e, version)
            self._inputs = max(self._inputs, inputs)
        if cam is not None:
            self._inputs = max(self._inputs, cam[2])
            changed = True
            if new_scene is None and self._params is not None and self._loaded == want:
                self._write_camera(cam[0])
        reload = new_scene is not None or (self._scene is not None and self._loaded != want
                                           and want != self._refused)
        if reload:
            try:
                compiled = self._load(new_scene or self._scene, want)
                changed = True
                self._refused = None
                if new_scene is not None:
                    self._last_doc = doc
                    self._set_error(None, None)
            except Exception as e:  # the shown scene stays; this size/AOV is not tried again
                error = e
                self._pending_scene = None
                self._set_error(e, None if doc is None else doc[1])
                if new_scene is None:
                    self._refused = want
                elif cam is not None and self._params is not None and self._loaded == want:
                    self._write_camera(cam[0])  # (the shown scene, at the new camera)
        elif doc is not None and error is None:
            self._set_error(None, None)
        if changed:
            self._failed = False
        return changed, compiled, error

    def _apply_doc(self, doc, version, structure, values):
        """Set the document: ``(None, whether a value changed)`` after setting the changed values
        on the shown body, or ``(a new sdfcsg.Scene to load, True)`` where its structure or its
        lights differ."""
        from ..scene import scene_from_dict
        from ..scene_checks import check_lights

        outside = json.dumps({k: doc.get(k) for k in ("background", "shapes")}, sort_keys=True)
        lights = doc.get("lights")
        if self._scene is not None and structure == self._structure and outside == self._outside:
            writes = {} if lights == self._lights else _light_writes(self._lights, lights, self._params)
            if writes is not None:
                checked = check_lights(lights, "lights") if writes else None  # (raises before any change)
                changed = {k: v for k, v in values.items() if self._values.get(k) != v}
                if changed:
                    try:
                        self._scene.body.set_params(changed)
                    except KeyError:  # the keys are another structure's after all: build it
                        changed = None
                if changed is not None:
                    if writes:
                        for k, v in writes.items():
                            self._params[k] = v
                        self._params.update()
                        self._scene.lights, self._lights = checked, json.loads(json.dumps(lights))
                    self._values.update(changed)
                    self._version = version
                    return None, bool(changed) or bool(writes)
        scene = scene_from_dict(doc, self.base, self.allow_paths)
        with self._cond:
            if self._camera is None:
                self._camera = (scene.camera.to_dict() if scene.camera is not None else _camera_dict({}))
        self._pending_scene = (scene, version, structure, outside, values, json.loads(json.dumps(lights)))
        return scene, True

    _STATE = ("_scene", "_structure", "_outside", "_lights", "_values", "_mi_scene", "_view", "_params",
              "_loaded", "_pass_spp", "_passes")

    @staticmethod
    def _shelf_key(structure, outside, lights, loaded):
        return structure, outside, json.dumps(lights, sort_keys=True), loaded

    def _load(self, scene, want) -> bool:
        """Show ``scene`` (a new one from :meth:`_apply_doc` or the shown one at a new AOV or
        size) with the current camera: a kept scene of the same structure, lights, AOV and size
        with the new values (returns False), else a new load (True). The shown scene stays until
        this succeeded."""
        new_doc = scene is not self._scene
        if not new_doc:
            target = (self._structure, self._outside, self._lights, dict(self._values))
        else:
            _, _, structure, outside, values, lights = self._pending_scene
            target = (structure, outside, lights, dict(values))
        key = self._shelf_key(*target[:3], want)
        kept = self._shelf.get(key)
        # The same body at another AOV or size: its values are the shown ones.
        shared = not new_doc and kept is not None and kept["_scene"] is self._scene
        if kept is not None and (shared or target[3]):
            del self._shelf[key]
            old = {k: getattr(self, k) for k in self._STATE}
            try:
                for k, v in kept.items():
                    setattr(self, k, v)
                if shared:
                    self._values = old["_values"]
                else:  # (all of them: which changed since it was shown is not known)
                    self._scene.body.set_params(target[3])
                    self._values = dict(target[3])
                with self._cond:
                    cam = dict(self._camera)
                self._write_camera(cam)
            except Exception:
                for k, v in old.items():
                    setattr(self, k, v)
                self._shelve(kept)
                raise
            self._shelve(old)  # (the shown one)
            if new_doc:
                self._version = self._pending_scene[1]
            self._pending_scene = None
            with self._cond:
                self._loaded = want
            return False
        self._fresh_load(scene, want)
        return True

    def _shelve(self, state: dict) -> None:
        """Keep a loaded scene's state on the shelf (the oldest beyond :data:`SHELF` is dropped)."""
        if state["_mi_scene"] is None:
            return
        key = self._shelf_key(state["_structure"], state["_outside"], state["_lights"], state["_loaded"])
        self._shelf[key] = state
        self._shelf.move_to_end(key)
        while len(self._shelf) > SHELF:
            self._shelf.popitem(last=False)

    def _fresh_load(self, scene, want) -> None:
        from ..camera import Camera
        from ..incremental import EditView
        from ..program.nodes import PARAMS_LOCK
        from ..render import _load, mitsuba, scene_dict

        mi = mitsuba()
        aov, res = want
        with self._cond:
            cam = Camera(**self._camera)
        self._set_status(compiling=True)  # (the kernels compile at the first frame)
        try:
            integ = {"shading": False} if aov in ("depth", "mask") else None
            with self._deep(scene.body), PARAMS_LOCK:  # (loads change the registry that frozen calls check)
                ms = _load(scene_dict(scene, camera=cam, resolution=res, spp=1, aov=aov, integrator=integ))
            view = EditView(ms)
            params = mi.traverse(ms)
        except Exception:
            self._set_status(compiling=False)
            raise
        self._shelve({k: getattr(self, k) for k in self._STATE})
        if scene is not self._scene:
            _, version, structure, outside, values, lights = self._pending_scene
            self._scene, self._structure, self._outside, self._version = scene, structure, outside, version
            self._lights = lights
            self._values = dict(values)
        self._pending_scene = None
        self._mi_scene, self._view, self._params = ms, view, params
        self._pass_spp, self._passes = REFINE_SPP, set()
        with self._cond:
            self._loaded = want

    def _write_camera(self, cam: dict) -> None:
        """The camera through ``mi.traverse`` of the loaded sensor (no reload)."""
        from ..camera import Camera
        from ..render import _scene_bounds

        c = Camera(**cam)
        p = self._params
        p["sensor.to_world"] = c.look_at()
        p["sensor.x_fov"] = c.fov
        near, far = c.clip_range(*_scene_bounds(self._scene.body, {}))
        p["sensor.near_clip"] = near
        p["sensor.far_clip"] = far
        p.update()

    def _step(self) -> None:
        """One frame: the pending changes at 1 spp through the EditView, else a refinement pass."""

        t0 = time.perf_counter()
        changed, compiled, error = self._apply()
        if self._stale:
            changed, compiled = True, compiled or self._stale_compiled
            self._stale = self._stale_compiled = False
        if self._view is None:
            self._set_status(compiling=False)
            return
        with self._deep():
            self._render(changed, error)
        render_ms = 1e3 * (time.perf_counter() - t0)
        self._set_status(compiling=False, spp=self._acc_spp)
        with self._cond:
            if changed:  # the refinement delay counts from the change's frame (a slow frame is no pause)
                self._last_input = max(self._last_input, time.monotonic())
        self._emit(render_ms, compiled, None if error is None else str(error))

    def _render(self, changed: bool, error) -> None:
        """The image after a change at 1 spp, else the next refinement pass (into ``_acc``)."""
        from ..frozen import render_frame

        aov = self._loaded[0]
        if changed or self._acc is None:
            img = self._image(self._view.render(), aov)
            self._acc, self._acc_spp = img, 1
        elif error is None and self._took:
            pass  # a change that changed nothing (the same values): the image so far, new version
        elif error is None:
            # Passes of _pass_spp samples, new seeds each, averaged with the image so far.
            n = self._acc_spp
            if n == 1 and self._pass_spp == REFINE_SPP and self.max_spp >= REFINE_SPP:
                n = 0  # replaced by the first pass: whole passes to max_spp
            k = min(self._pass_spp, self.max_spp - n)
            t1 = time.perf_counter()
            img = self._image(render_frame(self._mi_scene, spp=k, seed=1 + n), aov)  # (seed 0: the 1-spp frame)
            slow = 1e3 * (time.perf_counter() - t1) > PASS_BUDGET_MS
            if slow and k == self._pass_spp > 2 and k in self._passes:  # (a first pass records)
                self._pass_spp //= 2
            self._passes.add(k)
            self._acc = img if n == 0 else (self._acc * n + img * k) / (n + k)
            self._acc_spp = n + k

    def _image(self, tensor, aov) -> np.ndarray:
        from ..render import AOVS

        arr = np.array(tensor, dtype=np.float32)
        return arr[..., 3:3 + AOVS[aov]] if aov else arr[..., :3]

    def _display(self) -> np.ndarray:
        """The image so far as H x W x 3 8-bit sRGB (AOVs as ``aov_for_display`` maps them)."""
        from ..render import aov_for_display

        shown, srgb = aov_for_display(self._acc, self._loaded[0])
        idx = (np.clip(shown, 0.0, 1.0) * (_LUT_SIZE - 1) + 0.5).astype(np.uint16)
        u8 = _srgb_lut()[idx] if srgb else np.round(idx * (255.0 / (_LUT_SIZE - 1))).astype(np.uint8)
        if u8.shape[2] == 1:
            u8 = np.repeat(u8, 3, axis=2)
        return np.ascontiguousarray(u8[..., :3])

    def _emit(self, render_ms: float, compiled: bool, error: str | None) -> None:
        from PIL import Image

        buf = io.BytesIO()
        Image.fromarray(self._display(), "RGB").save(buf, "JPEG", quality=JPEG_QUALITY)
        h, w = self._acc.shape[:2]
        frame = Frame(id=0, version=self._version, spp=self._acc_spp, width=w, height=h,
                      aov=self._loaded[0], jpeg=buf.getvalue(), render_ms=render_ms, compiled=compiled,
                      final=self._acc_spp >= self.max_spp, inputs=self._inputs, error=error)
        with self._cond:
            if self._in_flight is not None:  # the newest frame waits for the ack (a held one is replaced)
                if self._held is not None:
                    frame.compiled = frame.compiled or self._held.compiled
                    frame.error = frame.error or self._held.error
                self._held = frame
                return
            self._held = None
        self._deliver(frame)

    def _deliver(self, frame: Frame) -> None:
        """``on_frame(frame)`` with the next id; it is in flight until its ack."""
        with self._cond:
            self._frame_id += 1
            frame.id = self._frame_id
            self._in_flight = frame.id  # before on_frame, which may ack at once
        try:
            self._on_frame(frame)
        except Exception as e:  # not delivered: no ack will come
            with self._cond:
                if self._in_flight == frame.id:
                    self._in_flight = None
            self._set_error(RuntimeError(f"on_frame: {type(e).__name__}: {e}"), None)

    def _sync(self) -> None:
        """Before a job: the pending document and camera applied (the next frame shows them)."""
        changed, compiled, _ = self._apply()
        if changed:
            self._stale = True
            self._stale_compiled = self._stale_compiled or compiled
        if self._scene is None:
            raise RuntimeError("no scene yet: submit a document first")

    # -- jobs ------------------------------------------------------------------------------------
    def _pick(self, x: float, y: float):
        from ..render import mitsuba

        self._sync()
        if self._mi_scene is None:
            raise RuntimeError("no scene loaded yet")
        mi = mitsuba()
        sensor = self._mi_scene.sensors()[0]
        ray, _ = sensor.sample_ray(0.0, 0.5, mi.Point2f(x, y), mi.Point2f(0.5, 0.5))
        o = np.array(ray.o, dtype=np.float64).ravel()
        d = np.array(ray.d, dtype=np.float64).ravel()
        d /= np.linalg.norm(d)
        return pick_path(self._scene.body, o, d, float(np.array(ray.maxt).ravel()[0]))

    def _export(self, fmt: str, edge: float) -> bytes:
        self._sync()
        with tempfile.TemporaryDirectory(prefix="sdfcsg-export-") as tmp:
            path = os.path.join(tmp, "body." + fmt)
            try:
                self._scene.body.export(path, edge_length=edge, max_samples=EXPORT_MAX_SAMPLES)
            except ValueError as e:  # (its message names the file: here a temporary one)
                raise ValueError(str(e).replace(path, f"export {fmt}")) from None
            with open(path, "rb") as f:
                return f.read()

    def _screenshot(self) -> bytes:
        from PIL import Image

        self._sync()
        if self._stale or self._acc is None:  # (the next frame renders it again, at 1 spp)
            if self._view is None:
                raise RuntimeError("no scene loaded yet")
            self._acc = self._image(self._view.render(), self._loaded[0])
            self._acc_spp = 1
        buf = io.BytesIO()
        Image.fromarray(self._display(), "RGB").save(buf, "PNG")
        return buf.getvalue()

    def _compare(self) -> dict:
        from ..compare import compare

        self._sync()
        with tempfile.TemporaryDirectory(prefix="sdfcsg-compare-") as tmp:
            sheet = os.path.join(tmp, "sheet.png")
            body = self._scene.body
            lo, hi = (np.asarray(v, dtype=np.float64) for v in body.bounds())
            extent = float(np.max(hi - lo)) if np.all(np.isfinite(hi - lo)) and np.all(hi > lo) else 2.0
            report = compare(body, sheet=sheet, edge_length=COMPARE_EDGE_FRACTION * extent)
            out = _plain_json(report.to_dict())
            out.pop("sheet", None)
            if os.path.exists(sheet):
                with open(sheet, "rb") as f:
                    out["sheet_png"] = f.read()
            else:
                out["sheet_png"] = None
        return out

    def _fit(self, targets, keys, iterations, lr, on_progress) -> dict:
        from ..camera import Camera
        from ..fit import _value, fit
        from ..scene import Scene

        self._sync()
        body = self._scene.body
        params = body.params()
        for k in keys:
            if k not in params:
                raise KeyError(f"{k!r}: no such parameter (have {sorted(params)})")
        start = {k: (self._values[k] if self._values.get(k) is not None else _value(params[k])) for k in keys}
        scene = Scene(body=body, camera=self._scene.camera, lights=self._scene.lights,
                      background=self._scene.background, extra_shapes=dict(self._scene.extra_shapes))
        views = [(None if cam is None else Camera(**cam), img) for cam, img in targets]
        history: list[float] = []
        best = {"loss": math.inf, "values": dict(start)}
        prev = [dict(start)]

        def callback(it, loss, values):
            history.append(float(loss))
            if loss < best["loss"]:  # ``loss`` is that of the values before this step
                best["loss"], best["values"] = float(loss), dict(prev[0])
            prev[0] = dict(values)
            if on_progress is not None:
                try:
                    on_progress(it, float(loss), dict(values))
                except Exception as e:
                    self._set_error(RuntimeError(f"on_progress: {type(e).__name__}: {e}"), None)
            try:
                self._fit_frame(values)
            except Exception as e:  # (a frame that failed is no reason to end the fit)
                self._set_error(e, None)
            if self._fit_stop.is_set() or self._closed:
                raise _FitStopped()

        stopped = False
        try:
            fit(scene, views, keys, iterations=iterations, lr=lr, progress=False, callback=callback)
        except _FitStopped:
            stopped = True
        finally:
            self._restore_values()
        if not history:
            best["values"] = dict(start)
        return {"values": best["values"], "loss": history, "stopped": stopped}

    def _fit_frame(self, values) -> None:
        """A frame of the viewer's body with the fit's current values, unless one is in flight."""
        with self._cond:
            busy = self._in_flight is not None
            cam = self._pending_camera
            self._pending_camera = None
        if cam is not None and self._params is not None:
            self._inputs = max(self._inputs, cam[2])
            self._write_camera(cam[0])
        if busy:
            return
        t0 = time.perf_counter()
        self._scene.body.set_params(values)
        self._values.update(values)
        img = self._image(self._view.render(), self._loaded[0])
        self._acc, self._acc_spp = img, 1
        self._emit(1e3 * (time.perf_counter() - t0), False, None)

    def _restore_values(self) -> None:
        """After a fit: the document's values back on the body (the next frame shows them)."""
        self._values = {k: None for k in self._values}  # every value differs: all set again
        with self._cond:
            if self._pending_doc is None and self._last_doc is not None:
                self._pending_doc = self._last_doc
            self._cond.notify_all()


def _light_colour(v):
    """An emitter's radiance/irradiance in a document (a number, ``[r, g, b]`` or an ``rgb``
    dict) as 3 floats, or None for other forms (a texture: reload)."""
    if isinstance(v, dict):
        if set(v) != {"type", "value"} or v["type"] != "rgb":
            return None
        v = v["value"]
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        return [float(v)] * 3
    if isinstance(v, list) and len(v) == 3 and all(isinstance(c, (int, float)) and not isinstance(c, bool) for c in v):
        return [float(c) for c in v]
    return None


def _light_writes(old, new, params):
    """``{mi.traverse key: value}`` that turn the loaded lights ``old`` into ``new`` (the same
    lights with other intensities or directions), or None where the scene must be reloaded."""
    import mitsuba as mi

    if not isinstance(old, list) or not isinstance(new, list) or len(old) != len(new) or params is None:
        return None
    writes = {}
    for i, (a, b) in enumerate(zip(old, new)):
        if a == b:
            continue
        if not isinstance(b, dict) or set(a) != set(b) or a.get("type") != b.get("type") or a.get("id") != b.get("id"):
            return None
        lid = a.get("id", f"light{i}")
        for k in a:
            if a[k] == b[k]:
                continue
            if k in ("radiance", "irradiance", "intensity"):
                c = _light_colour(b[k])
                if c is None or _light_colour(a[k]) is None:
                    return None
                writes[f"{lid}.{k}.value"] = c
            elif k == "direction" and a["type"] == "directional":
                d = np.asarray(b[k], dtype=np.float64) if isinstance(b[k], list) and len(b[k]) == 3 else None
                if d is None or not np.all(np.isfinite(d)) or not np.linalg.norm(d) > 0:
                    return None  # (the reload's checks name the problem)
                up = [0.0, 0.0, 1.0] if abs(d[2]) < 0.9 * np.linalg.norm(d) else [0.0, 1.0, 0.0]
                writes[f"{lid}.to_world"] = mi.ScalarTransform4f().look_at(origin=[0, 0, 0], target=d.tolist(), up=up)
            else:
                return None
    if any(k not in params for k in writes):
        return None
    return writes


def _atom_paths(body):
    """``[(atom, tree path, maps on the way)]`` in the order of :func:`sdfcsg.program.atoms.atoms`."""
    from ..program.atoms import is_map, is_selector

    out = []
    stack = [(body, [], [])]
    while stack:
        node, path, maps = stack.pop()
        if is_selector(node):
            for j in reversed(range(len(node.children))):
                stack.append((node.children[j], path + [j], maps))
        elif is_map(node):
            stack.append((node.children[0], path + [0], maps + [node]))
        else:
            out.append((node, path, maps))
    return out


def _points(p):
    from ..backend import Array3f64

    p = np.atleast_2d(np.asarray(p, dtype=np.float64))
    return Array3f64(np.ascontiguousarray(p.T))


def _ray_box(o, d, lo, hi) -> tuple[float, float]:
    """Entry and exit distances of the ray ``o + t d`` through the box (may be empty: t0 > t1)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        a, b = (lo - o) * inv, (hi - o) * inv
    a = np.where(np.isnan(a), -np.inf, a)
    b = np.where(np.isnan(b), np.inf, b)
    t0 = float(np.max(np.minimum(a, b)))
    t1 = float(np.min(np.maximum(a, b)))
    return max(t0, 0.0), t1


def ray_hit(body, o, d, t_max: float = math.inf):
    """Distance along the ray ``o + t d`` (``d`` unit) to the body's first surface, or None:
    :data:`PICK_SAMPLES` samples of ``body.sdf`` in the body's box, the first sign change refined
    by rounds of :data:`PICK_REFINE` samples around it."""
    lo, hi = (np.asarray(v, dtype=np.float64) for v in body.bounds())
    if np.any(lo > hi):
        return None
    # Unbounded bodies (a half-space) are searched to a reach of the finite part or the camera.
    fin = np.isfinite(lo) & np.isfinite(hi)
    size = float(np.linalg.norm(np.where(fin, hi - lo, 0.0)))
    reach = 100.0 * max(size, float(np.linalg.norm(o - np.clip(o, np.where(fin, lo, o), np.where(fin, hi, o)))), 1.0)
    t0, t1 = _ray_box(o, d, lo, hi)
    t1 = min(t1, t_max, t0 + reach)
    if not t0 < t1:
        return None
    ts = np.linspace(t0, t1, PICK_SAMPLES)
    f = np.asarray(body.sdf(o + ts[:, None] * d))
    inside = f <= 0
    if inside[0]:
        return float(ts[0])
    idx = np.flatnonzero(inside)
    if not len(idx):
        return None
    a, b = ts[idx[0] - 1], ts[idx[0]]
    for _ in range(PICK_ROUNDS):
        ts = np.linspace(a, b, PICK_REFINE)
        inside = np.asarray(body.sdf(o + ts[:, None] * d)) <= 0
        j = int(np.argmax(inside)) if inside.any() else len(ts) - 1
        a, b = ts[max(j - 1, 0)], ts[j]
    return float(0.5 * (a + b))


def resolve_atom(node, p, path: list) -> list:
    """The tree path (below ``path``, the path of ``node``) of the primitive occurrence that owns
    the point ``p`` (numpy, in ``node``'s frame): the atom ``sdfcsg.program.atoms.indexed_eval`` selects,
    and inside a smooth boolean the child with the smallest ``|distance|``."""
    from ..program.atoms import indexed_eval, is_map, is_selector
    from ..program.ops import Boolean
    from ..program.transforms import Transform

    while True:
        if is_selector(node) or is_map(node):
            _, idx, _ = indexed_eval(node, _points(p))
            i = int(np.asarray(idx).ravel()[0])
            atoms = _atom_paths(node)
            if not 0 <= i < len(atoms):
                return path
            atom, sub, maps = atoms[i]
            q = _points(p)
            for m in maps:
                if isinstance(m, Transform):
                    q = m.child_point(q)
            p = np.asarray(q, dtype=np.float64).reshape(3, -1)[:, 0]
            node, path = atom, path + sub
        elif isinstance(node, Boolean) and node.smooth and node.children:
            dist = [abs(float(np.asarray(c.sdf(p[None, :])).ravel()[0])) for c in node.children]
            j = int(np.argmin(dist))
            node, path = node.children[j], path + [j]
        else:
            return path


def pick_path(body, o, d, t_max: float = math.inf):
    """The tree path of the primitive occurrence whose surface the ray ``o + t d`` meets first,
    or None (see :func:`ray_hit` and :func:`resolve_atom`)."""
    t = ray_hit(body, np.asarray(o, dtype=np.float64), np.asarray(d, dtype=np.float64), t_max)
    if t is None:
        return None
    return resolve_atom(body, np.asarray(o) + t * np.asarray(d), [])
