"""Frames and differentiable steps of the ``sdfcsg`` integrator replayed through ``dr.freeze``.

Tracing a frame in Python costs more than its kernels (about 15 ms of Python per 20 ms frame at
64 primitives; a differentiable step's AD graph costs over 100 ms to build). The integrator's
``prepare_frame`` computes what a frame reads from parameter values (bounds, pruning boxes)
outside the kernels, so the render itself can be recorded once and replayed with new values:

* :func:`render_frame`: ``mi.render`` of a loaded scene (``sdfcsg.render`` and the CLI use it);
* :func:`backward_frame`: ``mi.render(scene, params)``, an image loss and its ``dr.backward``,
  one recorded step of a fitting loop (``sdfcsg.fit`` uses it).
"""

from __future__ import annotations

import contextlib
import gc
import weakref

from .nodes import deep_tree

#: Freeze frames and steps of the sdfcsg integrator (set False to trace each one in Python).
FREEZE = True
#: Frozen configurations kept per integrator (body structures, spp, AD status); older ones are dropped.
FREEZE_LIMIT = 4
_FROZEN: dict = {}  # (kind, id(integrator)) -> frozen function
_DROPPED: list = []  # frozen functions of dead integrators, freed outside any recording


def _drop_frozen(key):
    # A finalizer may run from the garbage collector in the middle of another recording, where
    # destroying a frozen function aborts: park it until the next frame starts.
    f = _FROZEN.pop(key, None)
    if f is not None:
        _DROPPED.append(f)


def _frozen(kind: str, integ, fn):
    """The frozen version of ``fn`` for this integrator (one per integrator, so per scene, dropped
    with it; kept off the integrator's attributes, which dr.freeze traverses with the scene).

    All inputs are opaque from the first call: parameter values, refitted boxes and seeds change
    between calls, and each literal found to change would cost another recording (0.1-1 s; frame
    times measured the same either way)."""
    import drjit as dr

    key = (kind, id(integ))
    f = _FROZEN.get(key)
    if f is None:
        f = _FROZEN[key] = dr.freeze(fn, limit=FREEZE_LIMIT, warn_after=10**9, auto_opaque=False)
        weakref.finalize(integ, _drop_frozen, key)
    return f


_KEYS: dict = {}  # frame key -> int (see _key)
_KEY_COUNT = [0]


def _key(key) -> int:
    """An int standing for the hashable ``key`` (the frame's structure: hundreds of Python values,
    which dr.freeze would otherwise traverse and compare on every call). Never reused for another
    key: when the table is cleared, keys seen again get new ints (and record once more)."""
    k = _KEYS.get(key)
    if k is None:
        if len(_KEYS) >= 4096:
            _KEYS.clear()
        k = _KEYS[key] = _KEY_COUNT[0]
        _KEY_COUNT[0] += 1
    return k


@contextlib.contextmanager
def _prepared(integ, scene):
    """The integrator's prepared frame (``prepare_frame``), cleared again afterwards."""
    _DROPPED.clear()
    frame = integ.prepare_frame(scene)
    try:
        yield frame
    finally:
        integ._frame = None


def _attached(frame) -> bool:
    """Whether a body of the prepared frame has a parameter with gradients enabled."""
    return any(q["grad"] for q in frame["fast"])


def _call(f, *args):
    # No cyclic garbage collection inside the call: freeing some Dr.Jit objects (numpy-mapped
    # buffers of dead scenes) enqueues host callbacks, which abort a recording.
    gc_was_on = gc.isenabled()
    gc.disable()
    try:
        return f(*args)
    finally:
        if gc_was_on:
            gc.enable()


def _render_frozen(key, scene, state, seed, spp):
    # ``key`` (an int standing for the scene and the frame's structure, see _key) and ``state``
    # (the variables the frame reads) are inputs only, so that dr.freeze re-traces when they change.
    from .render import mitsuba

    return mitsuba().render(scene, spp=spp, seed=seed)


@deep_tree()  # the integrator's walks of deep bodies (see sdfcsg.nodes.MAX_DEPTH)
def render_frame(scene, spp: int = 1, seed: int = 0, params=None):
    """One frame of a loaded scene as a Dr.Jit tensor, like ``mi.render``, without per-frame Python.

    With the ``sdfcsg`` integrator, values the frame needs from parameters (bounds, pruning boxes)
    are computed first and the render itself runs through ``dr.freeze``: after the first frame of
    a scene, calls replay the recorded kernels with the current parameter values (edits through
    ``set_params`` or ``mi.traverse`` included). Differentiable renders (``params`` given or
    gradients enabled on a body parameter) and other integrators use ``mi.render`` directly
    (see :func:`backward_frame` for differentiable steps).
    """
    from .render import mitsuba

    mi = mitsuba()
    integ = scene.integrator()
    if params is not None or not FREEZE or not hasattr(integ, "prepare_frame"):
        return mi.render(scene, params=params, spp=spp, seed=seed)
    with _prepared(integ, scene) as frame:
        if _attached(frame):
            return mi.render(scene, spp=spp, seed=seed)
        frozen = _frozen("frame", integ, _render_frozen)
        return _call(frozen, _key((id(scene), integ.frame_key())), scene, integ.frame_state(), mi.UInt32(seed),
                     spp)


def _backward_frozen(key, scene, params, state, seed, spp, loss, args, decorrelate=True):
    import drjit as dr

    from .render import mitsuba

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
    (N=64, 512^2, gradients on one centre: about 2.8x the frame decorrelated and 2.2x in one pass,
    against 9x for the plain calls, see ``benchmarks/``; the first two or three calls record). It re-records when the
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
    """
    from .render import mitsuba

    mi = mitsuba()
    if not callable(loss):
        raise TypeError(f"loss: expected a function of the image, got {type(loss).__name__}")
    if not isinstance(decorrelate, bool):
        raise TypeError(f"decorrelate: expected True or False, got {decorrelate!r}")
    args = tuple(args)
    integ = scene.integrator()
    if not decorrelate and not hasattr(integ, "render_attached"):
        raise ValueError(f"decorrelate: False needs the sdfcsg integrator, the scene has {type(integ).__name__}")
    if not FREEZE or not hasattr(integ, "prepare_frame"):  # traced in Python, as the plain calls
        return _backward_frozen(None, scene, params, None, seed, spp, loss, args, decorrelate)
    with _prepared(integ, scene) as frame:
        if not _attached(frame):
            raise ValueError("params: no body parameter has gradients enabled (dr.enable_grad(params[key]) and "
                             "params.update() before the step)")
        frozen = _frozen("backward", integ, _backward_frozen)
        try:
            value = _call(frozen, _key((id(scene), id(params), integ.frame_key())), scene, params,
                          integ.frame_state(), mi.UInt32(seed), spp, loss, args, decorrelate)
        except RuntimeError as e:
            # Nothing of a failed recording is kept: the next step records afresh, on clean films.
            _drop_frozen(("backward", id(integ)))
            _reset_films(scene)
            cause = e.__cause__
            while isinstance(cause, RuntimeError) and cause.__cause__ is not None:
                cause = cause.__cause__
            if isinstance(cause, (ValueError, TypeError)):  # our own check, under dr.freeze's wrappers
                raise cause from None
            raise RuntimeError(f"backward_frame(): {cause}") from e
    return value
