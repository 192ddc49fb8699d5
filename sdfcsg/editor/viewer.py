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

The viewer is made of parts, one module each: :mod:`.scenes` (applying documents and loading
scenes), :mod:`.frames` (rendering, refining and sending frames), :mod:`.jobs` (pick, export,
screenshot, compare, fit) and :mod:`.pick` (the ray picking they use).
"""

from __future__ import annotations

import concurrent.futures
import threading
import time
from collections import OrderedDict, deque

import numpy as np

from ..mesh import FORMATS as EXPORT_FORMATS
from .checks import _camera_dict, _check_float, _check_int
from .frames import JPEG_QUALITY, PASS_BUDGET_MS, REFINE_SPP, Frame, FrameLoop
from .jobs import COMPARE_EDGE_FRACTION, EXPORT_MAX_SAMPLES, Jobs
from .pick import PICK_REFINE, PICK_ROUNDS, PICK_SAMPLES, pick_path, ray_hit, resolve_atom
from .scenes import SHELF, SceneLoading

__all__ = ["COMPARE_EDGE_FRACTION", "EXPORT_FORMATS", "EXPORT_MAX_SAMPLES", "JPEG_QUALITY", "MAX_FIT_TARGETS",
           "MAX_RESOLUTION", "PASS_BUDGET_MS", "PICK_REFINE", "PICK_ROUNDS", "PICK_SAMPLES", "REFINE_DELAY",
           "REFINE_SPP", "REST_SECONDS", "SHELF", "VIEW_AOVS", "Frame", "Viewer", "ViewerClosed", "pick_path",
           "ray_hit", "resolve_atom"]

#: Largest frame side (pixels): larger viewports are letterboxed by the page.
MAX_RESOLUTION = 2048
#: Refinement starts this many seconds after the last input (a slider drag sends edits every
#: few tens of ms: a refinement pass between two would delay the second by a pass) ...
REFINE_DELAY = 0.1
#: ... and after this many after an interactive camera change, in case the page's last
#: "interactive: false" message is lost.
REST_SECONDS = 0.3
#: AOVs the viewer can show (None: the shaded image).
VIEW_AOVS = (None, "normal", "depth", "ao", "mask", "albedo")
#: Largest fit target side and number of target views.
MAX_FIT_TARGETS = 16


class ViewerClosed(RuntimeError):
    """The viewer was closed before the work ran."""


class Viewer(SceneLoading, FrameLoop, Jobs):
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
                 on_status=None, warmup: bool = False):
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
        if not isinstance(warmup, bool):
            raise TypeError(f"warmup: expected true or false, got {warmup!r}")
        #: The helper process that compiles the shown structure's inlined kernels (sdfcsg.editor.warmup), or None.
        self.warmup = None
        if warmup:
            from .warmup import Warmup

            self.warmup = Warmup()
        self._warm_wanted = None  # the loaded scene's key, to warm up after its first frame
        self._warm_key = None  # the shown scene's warm-up key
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

    def warm_ready(self, timeout: float | None = None) -> bool:
        """With ``warmup``: block until the shown scene's inlined kernels are compiled by the
        helper (its frames then use them), its job failed, or ``timeout`` seconds passed; returns
        whether they are. False without a warm-up or a shown scene."""
        end = None if timeout is None else time.monotonic() + timeout
        while self.warmup is not None:
            key = self._warm_key
            if key is not None:
                left = None if end is None else max(end - time.monotonic(), 0.0)
                return self.warmup.wait(key, left)
            if end is not None and time.monotonic() >= end:
                break
            time.sleep(0.01)
        return False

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
        if self.warmup is not None:  # (first: its helper is of no use now, and the join may time out)
            self.warmup.close()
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

