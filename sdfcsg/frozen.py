"""Frames and differentiable steps of the ``sdfcsg`` integrator replayed through ``dr.freeze``.

Tracing a frame in Python costs more than its kernels (a differentiable step's AD graph more
still). The integrator's
``prepare_frame`` computes what a frame reads from parameter values (bounds, pruning boxes)
outside the kernels, so the render itself can be recorded once and replayed with new values:

* :func:`render_frame`: ``mi.render`` of a loaded scene (``sdfcsg.render`` and the CLI use it);
* :func:`backward_frame`: ``mi.render(scene, params)``, an image loss and its ``dr.backward``,
  one recorded step of a fitting loop (``sdfcsg.fit`` uses it).
"""

from __future__ import annotations

import atexit
import contextlib
import gc
import sys
import threading
import time
import weakref

from .backend import mitsuba
from .limits import check_frame, check_spp
from .program.nodes import PARAMS_LOCK, deep_tree

#: Freeze frames and steps of the sdfcsg integrator (set False to trace each one in Python).
FREEZE = True
#: Frozen configurations kept per integrator (body structures, spp, AD status); older ones are dropped.
FREEZE_LIMIT = 4
#: Bodies of at least this many primitives get a one-line notice on stderr before the first
#: frame of a new structure, whose kernels can take minutes to compile.
COMPILE_NOTICE_PRIMITIVES = 200
#: How long a frozen call waits for a garbage collection that another thread has under way.
COLLECTION_WAIT_S = 5.0
_DROPPED: list = []  # frozen functions of dead integrators, freed outside any recording


def _park(functions: dict) -> None:
    # A finalizer may run from the garbage collector in the middle of another recording, where
    # destroying a frozen function aborts: park them until the next frame starts.
    _DROPPED.extend(functions.values())
    functions.clear()


def _functions(integ) -> dict:
    """kind -> frozen function of this integrator: kept in its state (``IntegratorState.frozen``,
    off its attributes, which dr.freeze traverses with the scene), parked when it dies."""
    from .integrators.frame import state_of

    st = state_of(integ)
    if not st.frozen_finalizer:
        st.frozen_finalizer = True
        weakref.finalize(integ, _park, st.frozen)
    return st.frozen


def drop_frozen(integ, kind: str) -> None:
    f = _functions(integ).pop(kind, None)
    if f is not None:
        _DROPPED.append(f)


def frozen_function(kind: str, integ, fn):
    """The frozen version of ``fn`` for this integrator (one per integrator, so per scene, dropped
    with it).

    All inputs are opaque from the first call: parameter values, refitted boxes and seeds change
    between calls, and each literal found to change would cost another recording."""
    import drjit as dr

    functions = _functions(integ)
    f = functions.get(kind)
    if f is None:
        f = functions[kind] = dr.freeze(fn, limit=FREEZE_LIMIT, warn_after=10**9, auto_opaque=False)
    return f


def recordings(scene, kind: str = "frame") -> int:
    """How many times the frozen ``kind`` ("frame", "backward" or "edit") of the scene's
    integrator has recorded (0 before its first call)."""
    f = _functions(scene.integrator()).get(kind)
    return 0 if f is None else f.n_recordings


#: Frame keys an integrator's table holds before it is cleared (see frame_int).
KEY_TABLE_SIZE = 4096


def frame_int(integ, key) -> int:
    """An int standing for the hashable ``key`` in the integrator's frozen functions (the frame's
    structure: hundreds of Python values, which dr.freeze would otherwise traverse and compare on
    every call). Never reused for another key of this integrator: when its table
    (``IntegratorState.keys``) is cleared, keys seen again get new ints (and record once more)."""
    from .integrators.frame import state_of

    st = state_of(integ)
    k = st.keys.get(key)
    if k is None:
        if len(st.keys) >= KEY_TABLE_SIZE:
            st.keys.clear()
        k = st.keys[key] = st.key_count
        st.key_count += 1
    return k


_NOTICED: set = set()  # (kind, structure) pairs announced by compile_notice


def compile_notice(kind: str, integ, frame) -> None:
    """Say on stderr that a large body's kernels are about to compile (once per structure and
    kind of frame), so a first frame that takes minutes is not a silent hang."""
    from .program.atoms import atom_count

    # (Bodies traced by the tape, ``evaluator``, compile no kernel of their structure.)
    n = sum(atom_count(q.body) for q in frame.bodies if not getattr(q, "tape", False))
    if n < COMPILE_NOTICE_PRIMITIVES:
        return
    fk, nb = integ.frame_key(), len(frame.bodies)
    key = (kind, fk[:len(fk) - nb], tuple(st for _, st in fk[len(fk) - nb:]))  # structures, not ids
    if key in _NOTICED:
        return
    if len(_NOTICED) >= 4096:
        _NOTICED.clear()
    _NOTICED.add(key)
    # The range of tracing and compiling times seen per primitive, growing beyond ~1,000.
    grow = max(1.0, n / 1000) ** 0.5
    lo, hi = 0.03 * n * grow, 0.08 * n * grow
    when = f"{lo:.0f}-{hi:.0f} s" if hi < 120 else f"{lo / 60:.0f}-{hi / 60:.0f} minutes"
    print(f"sdfcsg: compiling the {'step' if kind == 'backward' else 'frame'} kernels of a new body structure "
          f"({n:,} primitives): this can take {when} (once per structure)", file=sys.stderr, flush=True)


#: Dr.Jit's messages for inputs of a frozen call that differ from its recording's: the registry's
#: entries, their variables or their layout (seen when another thread loads a scene meanwhile).
_RACE_MESSAGES = ("registry entries", "number of variables to assign", "different input layout")


def _chain(e: BaseException):
    """``e`` and the errors it was raised from (``__cause__``, else ``__context__``), in order."""
    seen = set()
    while e is not None and id(e) not in seen:
        seen.add(id(e))
        yield e
        e = e.__cause__ or e.__context__


def registry_race(e: BaseException) -> bool:
    """Whether ``e`` is one of Dr.Jit's input mismatches of a frozen call (:data:`_RACE_MESSAGES`):
    Mitsuba objects were made or freed in another thread while it ran."""
    return any(m in str(x) for x in _chain(e) for m in _RACE_MESSAGES)


def recording_error(e: BaseException, what: str) -> BaseException:
    """The error to raise for a failed recording or frozen call ``e``: Dr.Jit's wrappers say
    "(see above)" with nothing above; the cause is at the end of their chain. Our own checks
    (ValueError, TypeError) come out as they are, anything else as RuntimeError naming ``what``."""
    for cause in _chain(e):
        if "see above" not in str(cause):
            break
    if isinstance(cause, (ValueError, TypeError)):
        return cause
    if cause is e:
        return e
    return RuntimeError(f"{what}: {type(cause).__name__}: {cause}")


@contextlib.contextmanager
def prepared(integ, scene):
    """The integrator's prepared frame (``prepare_frame``), cleared again afterwards."""
    _DROPPED.clear()
    frame = integ.prepare_frame(scene)
    try:
        yield frame
    finally:
        integ.end_frame()


def has_gradients(frame) -> bool:
    """Whether a body of the prepared frame has a parameter with gradients enabled."""
    return any(q.grad for q in frame.bodies)


class _NoCycleCollection:
    """No cyclic garbage collection while any thread is inside a frozen call: freeing some Dr.Jit
    objects (numpy-mapped buffers of dead scenes) enqueues host callbacks, which abort a recording,
    and freeing Mitsuba objects changes the registry another thread's frozen call reads. Counted,
    so the first call to end does not switch collection back on under a call still running."""

    def __init__(self):
        self._lock = threading.Lock()
        self._inside = 0
        self._was_on = False
        # Collections under way (gc.disable does not stop one that another thread started, and
        # its finalizers can switch threads): counted by a gc callback, waited for on entry.
        self._collecting = 0
        gc.callbacks.append(self._track)
        # (Removed at exit: Python keeps gc.callbacks to the end, and with them this module's
        # globals, whose Dr.Jit objects nanobind then reports as leaked.)
        atexit.register(gc.callbacks.remove, self._track)

    def _track(self, phase, info):
        self._collecting += 1 if phase == "start" else -1

    def __enter__(self):
        with self._lock:
            if self._inside == 0:
                self._was_on = gc.isenabled()
                gc.disable()
            self._inside += 1
        deadline = time.monotonic() + COLLECTION_WAIT_S
        while self._collecting > 0 and time.monotonic() < deadline:
            time.sleep(0.001)

    def __exit__(self, *exc):
        with self._lock:
            self._inside -= 1
            if self._inside == 0 and self._was_on:
                gc.enable()


_NO_GC = _NoCycleCollection()


def call_frozen(f, *args):
    with _NO_GC:
        return f(*args)


def _render_frozen(key, scene, state, seed, spp):
    # ``key`` (an int standing for the scene and the frame's structure, see frame_int) and ``state``
    # (the variables the frame reads) are inputs only, so that dr.freeze re-traces when they change.
    return mitsuba().render(scene, spp=spp, seed=seed)


@deep_tree()  # the integrator's walks of deep bodies (see sdfcsg.program.nodes.MAX_DEPTH)
def render_frame(scene, spp: int = 1, seed: int = 0, params=None):
    """One frame of a loaded scene as a Dr.Jit tensor, like ``mi.render``, without per-frame Python.

    With the ``sdfcsg`` integrator, values the frame needs from parameters (bounds, pruning boxes)
    are computed first and the render itself runs through ``dr.freeze``: after the first frame of
    a scene, calls replay the recorded kernels with the current parameter values (edits through
    ``set_params`` or ``mi.traverse`` included). Differentiable renders (``params`` given or
    gradients enabled on a body parameter) and other integrators use ``mi.render`` directly
    (see :func:`backward_frame` for differentiable steps).

    Frames, steps and ``set_params`` hold :data:`sdfcsg.program.nodes.PARAMS_LOCK`, so threads rendering
    or editing the same bodies take turns (Dr.Jit recordings cannot interleave). Mitsuba objects
    made or freed by another thread during a frame (``mi.load_dict`` outside the lock, a dropped
    scene) make Dr.Jit refuse the frozen call: the frame is then rendered by ``mi.render``, as
    without freezing. Load scenes through ``sdfcsg.render`` or while holding the lock to keep
    the fast path.
    """
    mi = mitsuba()
    _check_loaded_frame(scene, spp)
    with PARAMS_LOCK:  # one frame at a time; set_params waits (see sdfcsg.program.nodes.PARAMS_LOCK)
        integ = scene.integrator()
        if params is not None or not FREEZE or not hasattr(integ, "prepare_frame"):
            return mi.render(scene, params=params, spp=spp, seed=seed)
        with prepared(integ, scene) as frame:
            if has_gradients(frame):
                return mi.render(scene, spp=spp, seed=seed)
            frozen = frozen_function("frame", integ, _render_frozen)
            compile_notice("frame", integ, frame)
            try:
                return call_frozen(frozen, frame_int(integ, (id(scene), integ.frame_key())), scene, integ.frame_state(),
                             mi.UInt32(seed), spp)
            except RuntimeError as e:
                drop_frozen(integ, "frame")
                _reset_films(scene)
                if registry_race(e):  # the frame has no side effect: render it in Python
                    try:
                        return mi.render(scene, spp=spp, seed=seed)
                    except RuntimeError as e2:
                        e = e2  # (its cause named as a failed recording's is)
                err = recording_error(e, "render_frame()")
                if err is e:
                    raise
                raise err from (None if isinstance(err, (ValueError, TypeError)) else e)


def _check_loaded_frame(scene, spp) -> None:
    """The frame-size checks of :func:`sdfcsg.render` for an already loaded scene."""
    spp = check_spp(spp) if spp else None
    for sensor in scene.sensors()[:1]:
        w, h = (int(v) for v in sensor.film().crop_size())
        check_frame((w, h), spp or int(sensor.sampler().sample_count()))


def _backward_frozen(key, scene, params, state, seed, spp, loss, args, decorrelate=True):
    import drjit as dr

    if decorrelate:
        # seed_grad left to mi.render, which derives it from seed without reading it (a recording
        # cannot read variables).
        img = mitsuba().render(scene, params=params, spp=spp, seed=seed)
    else:
        img = scene.integrator().render_attached(scene, seed=seed, spp=spp)
    value = loss(img, *args)
    _check_loss_value(value)
    dr.backward(value)
    return dr.detach(value)


def _gradients(params) -> list:
    """``[(variable, its gradient)]`` of the grad-enabled entries of ``params`` (a ``mi.traverse``)."""
    import drjit as dr

    props = getattr(params, "properties", None)
    values = (v[0] for v in props.values()) if isinstance(props, dict) else (v for _, v in params.items())
    return [(v, dr.grad(v)) for v in values if dr.grad_enabled(v)]


def _restore_gradients(saved: list) -> None:
    import drjit as dr

    for v, g in saved:
        dr.set_grad(v, g)


def _check_loss_value(value):
    import drjit as dr

    if not (dr.is_array_v(value) and dr.is_float_v(value) and dr.width(value) == 1):
        # (No repr of the value: a recording cannot read it.)
        what = f"{type(value).__name__} of width {dr.width(value)}" if dr.is_array_v(value) else type(value).__name__
        raise ValueError(f"loss: must return one Dr.Jit float (e.g. dr.mean(..., axis=None)), got a {what}")


def _reset_films(scene):
    """Clear the films of ``scene``: a recording that failed after ``mi.render`` (a bad loss) leaves
    a film holding one of its variables, and every later frozen call on the scene then failed
    (Dr.Jit 1.5: "collect(): found variable ... in unsupported state")."""
    for sensor in scene.sensors():
        film = sensor.film()
        film.clear()


def backward_frame(scene, params, loss, args=(), spp: int = 1, seed: int = 0, decorrelate: bool = True):
    """``value = loss(mi.render(scene, params, spp=spp, seed=seed), *args)``
    and ``dr.backward(value)``, replayed without per-step Python; returns ``value`` (detached).

    One step of a fitting loop: gradients accumulate on the grad-enabled scene parameters (set
    through ``params``, a ``mi.traverse`` of ``scene``, and ``params.update()``) exactly as with
    the plain calls. With the ``sdfcsg`` integrator the step runs through ``dr.freeze``: the first
    call records it (kernels of the primal render, its AD graph and the backward pass), later
    calls replay it with the current parameter values, so the step costs kernel time only
    (see ``benchmarks/``; the first two or three calls record). It re-records when the
    body's structure, the integrator settings, ``spp``, ``decorrelate``, which parameters carry
    gradients, ``params`` or ``loss`` (compared by identity: pass the same objects each step) or
    the types and sizes of ``args`` change.

    ``loss(image, *args)`` must return one Dr.Jit float (e.g. ``dr.mean(..., axis=None)``) and read
    only the image and ``args`` (Dr.Jit arrays such as the target image: their values may change
    between steps; Python values captured by ``loss`` are baked into the recording).

    ``decorrelate=True`` (Mitsuba's way): the differential phase samples with ``mi.render``'s
    default ``seed_grad``, derived from ``seed``, independently of the image, so the step
    estimates the gradient of the loss of the expected image. ``False``: one pass gives the image
    and its derivative (``render_attached`` of the ``sdfcsg`` integrator), about one frame less per
    step; with the same samples in both, the step estimates the gradient of the expected loss,
    which adds the image's sampling variance (``Var/spp`` per pixel: at edges, pixel jitter) to
    what is minimised.

    When Dr.Jit refuses the frozen call because another thread made or freed Mitsuba objects
    meanwhile (see :func:`render_frame`), the gradients of ``params`` are put back as they were
    and the step is taken by the plain calls.
    """
    mi = mitsuba()
    if not callable(loss):
        raise TypeError(f"loss: expected a function of the image, got {type(loss).__name__}")
    if not isinstance(decorrelate, bool):
        raise TypeError(f"decorrelate: expected True or False, got {decorrelate!r}")
    args = tuple(args)
    integ = scene.integrator()
    if not decorrelate and not hasattr(integ, "render_attached"):
        raise ValueError(f"decorrelate: False needs the sdfcsg integrator, the scene has {type(integ).__name__}")
    _check_loaded_frame(scene, spp)
    with PARAMS_LOCK:
        if not FREEZE or not hasattr(integ, "prepare_frame"):  # traced in Python, as the plain calls
            return _backward_frozen(None, scene, params, None, seed, spp, loss, args, decorrelate)
        with prepared(integ, scene) as frame:
            if not has_gradients(frame):
                raise ValueError("params: no body parameter has gradients enabled (dr.enable_grad(params[key]) and "
                                 "params.update() before the step)")
            frozen = frozen_function("backward", integ, _backward_frozen)
            compile_notice("backward", integ, frame)
            before = _gradients(params)
            try:
                value = call_frozen(frozen, frame_int(integ, (id(scene), id(params), integ.frame_key())), scene, params,
                              integ.frame_state(), mi.UInt32(seed), spp, loss, args, decorrelate)
            except RuntimeError as e:
                # Nothing of a failed recording is kept: the next step records afresh, on clean films.
                drop_frozen(integ, "backward")
                _reset_films(scene)
                if registry_race(e):
                    # A recording may have accumulated gradients before it failed: put them back
                    # and take the step in Python, as the plain calls do.
                    _restore_gradients(before)
                    try:
                        return _backward_frozen(None, scene, params, None, seed, spp, loss, args, decorrelate)
                    except RuntimeError as e2:
                        e = e2
                err = recording_error(e, "backward_frame()")
                raise err from (None if isinstance(err, (ValueError, TypeError)) else e)
    return value
