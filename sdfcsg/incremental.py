"""Edit loops that re-trace only the pixels an edit can change (:class:`EditView`).

Editing one part of a solid changes the solid only inside that part's old and new bounds: the
union of the other parts is the same. A frame after such an edit only needs the pixels whose
rays (or their shadow rays, or AO taps) come near those boxes; the others see the same solid
along their rays and keep their values. With a 4x4-tiled wavefront most SIMD packets then have
no active lane at all and skip every march.
"""

from __future__ import annotations

from dataclasses import dataclass

import drjit as dr
import numpy as np

from . import frozen
from .tracer import trace

#: Boxes per incremental frame; more changed parts are merged into one box.
SLOTS = 1


@dataclass(eq=False)
class _ViewState:
    """What an :class:`EditView` keeps of its last frame for the next one."""

    key: int  #: the frame's structure (sdfcsg.frozen.frame_int)
    outside: tuple  #: the sensors', emitters' and native shapes' parameters (_outside_key)
    keys: list  #: per body, per part: the JIT indices of its parameters
    kept: tuple  #: the variables those keys refer to, held
    part_boxes: list  #: per body, per part: its bounds (_bounds)
    data: object  #: the block's storage (None: only the image is kept)
    image: object  #: the developed image (RGB(A) films)
    t: object  #: each lane's hit distance
    union: object  #: the union box
    union_bounds: object
    margin: float  #: the frame's edit margin


class EditView:
    """Frames of a loaded ``sdfcsg`` scene for an edit loop: after the first, each frame re-traces
    only the pixels that the body parameter changes since the previous frame can reach.

    >>> view = sc.EditView(scene)
    >>> img = view.render()                       # a full frame
    >>> body.set_params({"ball.radius": 0.6})
    >>> img = view.render()                       # the pixels near the ball and its shadow

    Changes are located by the parts of each body's top-level hard union (``a | b | c``, nested
    hard unions flattened; a body of another kind is one part): the old and new bounds of every
    changed part, grown by the reach of AO, soft shadows and the normal stencil
    (``SphereTracer.edit_margin``). A pixel is re-traced when its camera ray enters such a box
    before its previous hit, or when the shadow ray of that hit toward a delta emitter passes
    one or leaves the bodies' union box elsewhere than before (``sdfcsg.integrators.edits.affected``). Kept
    pixels may differ from a fresh render within the march's tolerance (a march starts at its
    body's box, which an edit may move), not more; re-traced ones are the fresh render's.

    Frames are those of the scene's first sensor, one sample per pixel, ``seed`` fixed. Full
    frames: the first one, after :meth:`reset`, after any change of the sensors, emitters,
    native shapes, integrator settings, film or body structure (checked every frame), and for
    set-ups this does not cover (a film other than a box-filtered ``hdrfilm`` whose size is a
    multiple of 4, area emitters, gradients enabled on a body parameter), which render through
    :func:`sdfcsg.frozen.render_frame`. With an RGB(A) film its frames leave the scene's film as
    it was (the image is what :meth:`render` returns). Its frames are interactive: with the
    integrator's ``evaluator="auto"`` (the default) a new structure's first ones are traced by the
    structure-independent tape, which needs no new compile (``sdfcsg.integrators.frame.EvaluatorPolicy``).
    ``ready``: a callable ``body -> bool`` that says when the inlined kernels of the scene are
    compiled (``sdfcsg.editor.warmup`` compiles them in another process): the tape until then,
    instead of a fixed number of frames, so the switch compiles nothing.
    """

    def __init__(self, scene, seed: int = 0, ready=None):
        from .render import mitsuba

        if not isinstance(scene, mitsuba().Scene):
            raise TypeError(f"scene: EditView needs a loaded Mitsuba scene (mi.load_dict(sc.scene_dict(...))), "
                            f"got {type(scene).__name__}")
        integ = scene.integrator()
        if not hasattr(integ, "prepare_frame"):
            raise TypeError(f"scene: EditView needs the sdfcsg integrator, got {type(integ).__name__}")
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"seed: expected an integer >= 0, got {seed!r}")
        if ready is not None and not callable(ready):
            raise TypeError(f"ready: expected a callable body -> bool or None, got {type(ready).__name__}")
        self.scene = scene
        self.seed = int(seed)
        self.ready = ready
        self._state = None
        self._mask = None
        #: Whether the last frame was incremental (False: a full frame), None before the first.
        self.incremental = None

    def reset(self) -> None:
        """Make the next frame a full one."""
        self._state = None

    @property
    def fraction(self) -> float:
        """Share of the pixels the last frame traced (1 for full frames)."""
        if self._mask is None:
            return 1.0
        return float(dr.count(self._mask)[0]) / max(dr.width(self._mask), 1)

    def render(self):
        """The next frame, as a Dr.Jit tensor like ``mi.render``'s."""
        with frozen.PARAMS_LOCK:  # against renders and set_params from other threads
            scene, integ = self.scene, self.scene.integrator()
            # (Edit-loop frames: "auto" shows a new structure's first ones without a new compile.)
            with integ.interactive_frames(self.ready):
                with frozen.prepared(integ, scene) as frame:
                    if self._supported(integ, frame):
                        return self._render(integ, frame)
                self._state = self._mask = None
                self.incremental = False
                return frozen.render_frame(scene, spp=1, seed=self.seed)

    # -- internals -------------------------------------------------------------------------------
    def _supported(self, integ, frame) -> bool:
        from .integrators.mitsuba_fork import direct_film
        from .integrators.shading import is_environment
        from .render import mitsuba
        from .tracer.trace import TILE

        mi = mitsuba()
        film = self.scene.sensors()[0].film()
        w, h = (int(v) for v in film.crop_size())
        ok_emitters = all(mi.has_flag(em.flags(), mi.EmitterFlags.Delta) or is_environment(em)
                          for em in self.scene.emitters())
        return (not frozen.has_gradients(frame) and direct_film(film) and w % TILE == 0 and h % TILE == 0
                and ok_emitters)

    def _render(self, integ, frame):
        from .render import mitsuba

        mi = mitsuba()
        scene = self.scene
        key = frozen.frame_int(integ, (id(scene), integ.frame_key()))
        outside, outside_kept = _outside_key(mi, scene, frame)
        parts = [_parts(q.body) for q in frame.bodies]
        kept, keys = [], []
        for q, (_, sizes) in zip(frame.bodies, parts):
            k, idx = q.body.values_key()
            kept.append(k)
            keys.append(_split(idx, sizes))
        st = self._state
        margin = new_margin = integ.edit_margin()
        incremental = st is not None and st.key == key and st.outside == outside
        if incremental:
            # The reach of both frames: the old pixels saw the old solid, the new ones the new.
            margin = max(margin, st.margin)
            boxes, part_boxes = _changed_boxes(parts, keys, st)
            slots = _slots([_grown(box, margin) for box in boxes])
            data, image, t, union = st.data, st.image, st.t, st.union
            grown = [st.union_bounds, frame.union_bounds]
        else:  # a full frame: one box around everything, nothing to keep
            part_boxes = [[_bounds(item) for item in items] for items, _ in parts]
            slots = _slots([(-np.full(3, trace.BIG), np.full(3, trace.BIG))])
            data, image, t = _blank(mi, integ, scene.sensors()[0].film())
            union = frame.union_box
            grown = [frame.union_bounds] * 2
        shadow = {"union": union, "union_grown": None, "reach_t": mi.Float(max(integ.shadow_softness, 1.0) * margin)}
        dr.make_opaque(shadow["reach_t"])
        if frame.union_bounds is not None:
            from .tracer.trace import box_param

            shadow["union_grown"] = [box_param(lo - margin, hi + margin) for lo, hi in grown]
        f = frozen.frozen_function("edit", integ, _edit_frozen) if frozen.FREEZE else _edit_frozen
        if not incremental:
            frozen.compile_notice("edit", integ, frame)
        try:
            img, data, image, t, mask = frozen.call_frozen(f, key, scene, integ.frame_state(), data, image, t, slots,
                                                     shadow, mi.UInt32(self.seed))
        except RuntimeError as e:
            frozen.drop_frozen(integ, "edit")
            if not frozen.registry_race(e):
                err = frozen.recording_error(e, "EditView.render()")
                if err is e:
                    raise
                raise err from (None if isinstance(err, (ValueError, TypeError)) else e)
            # Objects made in another thread meanwhile: this frame traced in Python (no side effect).
            img, data, image, t, mask = _edit_frozen(key, scene, integ.frame_state(), data, image, t, slots, shadow,
                                                     mi.UInt32(self.seed))
        self._state = _ViewState(key, outside, keys, (kept, outside_kept), part_boxes, data, image, t,
                                 frame.union_box, frame.union_bounds, new_margin)
        self._mask = mask
        self.incremental = incremental
        return img


def _changed_boxes(parts, keys, st):
    """(old and new boxes of the parts whose parameters changed since the state ``st``, the
    parts' boxes now); ``st`` itself is left as it was until the frame succeeds."""
    part_boxes = [list(b) for b in st.part_boxes]
    boxes = []
    for b, (items, _) in enumerate(parts):
        for i, item in enumerate(items):
            if keys[b][i] != st.keys[b][i]:
                boxes.append(part_boxes[b][i])
                part_boxes[b][i] = _bounds(item)
                boxes.append(part_boxes[b][i])
    return boxes, part_boxes


def _blank(mi, integ, film):
    """(block, image, hit distances) before a full frame. An RGB(A) film's image comes out of
    the kernel and only it is kept (the block, for the film, would cost another copy of the
    image per frame)."""
    w, h = (int(v) for v in film.crop_size())
    from .integrators.mitsuba_fork import develops_directly, direct_channels

    c = direct_channels(integ, film)
    direct = develops_directly(film)
    data = None if direct else dr.zeros(mi.Float, w * h * c)
    image = dr.zeros(mi.Float, w * h * (c - 1)) if direct else None
    return data, image, dr.full(mi.Float, dr.inf, w * h)


def _edit_frozen(key, scene, state, data, image, t, boxes, shadow, seed):
    # ``shadow``: the previous union box and what the affected lanes' test needs with it
    # (sdfcsg.integrators.edits.affected). ``key`` and ``state`` as in
    # sdfcsg.frozen._render_frozen: inputs only, so that a new structure or new variables re-trace.
    from .integrators.edits import EditInput

    img, out = scene.integrator().render_edit(scene, EditInput(data, image, t, boxes, **shadow), seed)
    return img, out.data, out.image, out.t, out.mask


def _parts(body):
    """(parts, number of JIT indices of each part's parameters): the items of the top-level hard
    union, or the whole body; kept with the body while its structure is the same."""
    from .program.accel import union_items
    from .program.ops import Union

    def compute():
        items = union_items(body) if isinstance(body, Union) and not body.smooth else [body]
        sizes = [len(dr.detail.collect_indices(item.param_values())) for item in items]
        # Parameters shared between parts (a node used twice) break the split: one part then.
        if sum(sizes) != len(dr.detail.collect_indices(body.param_values())):
            items, sizes = [body], [sum(sizes)]
        return items, sizes
    memo = body._memo
    hit = memo.get(("edit_parts", id(body)))
    if hit is None:
        hit = memo[("edit_parts", id(body))] = compute()
    return hit


def _split(idx, sizes) -> list[tuple]:
    out, i = [], 0
    for n in sizes:
        out.append(tuple(idx[i:i + n]))
        i += n
    return out


def _bounds(node):
    """``(lo, hi, alpha, beta)`` with ``f >= alpha dist(p, [lo, hi]) - beta`` outside the box
    (``sdfcsg.program.accel.bound_box``: a part whose SDF is only a bound, an ellipsoid or a smooth
    blend, reaches further than its bounds); everywhere for a part that gives no such bound."""
    from .program.accel import bound_box

    b = bound_box(node)
    if b is None:
        return -np.full(3, trace.BIG), np.full(3, trace.BIG), 1.0, 0.0
    lo, hi, alpha, beta = b
    return np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64), float(alpha), float(beta)


def _grown(box, margin: float):
    """The part's box grown to where its SDF can be below ``margin``: ``(margin + beta) / alpha``."""
    lo, hi, alpha, beta = box
    g = (margin + beta) / alpha
    return lo - g, hi + g


def _slots(boxes):
    """:data:`SLOTS` opaque ``(lo, hi)`` pairs holding ``boxes``; unused slots are empty (lo > hi)."""
    from .program.accel import padded_f32
    from .tracer.trace import box_param

    boxes = [(lo, hi) for lo, hi in boxes if np.all(lo <= hi)]
    if len(boxes) > SLOTS:
        boxes = [(np.min([b[0] for b in boxes], axis=0), np.max([b[1] for b in boxes], axis=0))]
    out = []
    for i in range(SLOTS):
        if i < len(boxes):
            lo, hi = padded_f32(*boxes[i], pad=0.0)
        else:
            lo, hi = np.ones(3), -np.ones(3)
        out.append(box_param(lo, hi))
    return out


def _outside_key(mi, scene, frame) -> tuple:
    """What an incremental frame assumes unchanged besides the bodies: the sensors', emitters'
    and native shapes' parameters (variables by JIT index, other values by value), and the
    variables to hold while the key is kept."""
    proxies = {q.proxy for q in frame.bodies}
    from .integrators.csg_shape import shape_index

    objs = list(scene.sensors()) + list(scene.emitters())
    objs += [s for s in scene.shapes() if shape_index(s) not in proxies]
    out, kept = [], []
    for obj in objs:
        params = mi.traverse(obj)
        for k in params.keys():
            v = params[k]
            m = getattr(v, "matrix", None)
            if dr.is_array_v(v) and dr.is_jit_v(v):
                kept.append(v)  # held, so an in-place write copies to a new index
                out.append((k, tuple(dr.detail.collect_indices(v))))
            elif dr.is_array_v(m) and dr.is_jit_v(m):
                out.append((k, _Transform(m)))
            else:
                out.append((k, repr(v)))
    return tuple(out), kept


class _Transform:
    """A transform in the key: equal to another with the same matrix variables, or (read back
    only then: 16 scalars from the device) the same values; some objects make a new matrix
    every time they are traversed. Holds a copy of the matrix: the traversed transform is a
    view that later updates of the object write into."""
    __slots__ = ("matrix", "idx", "_text")

    def __init__(self, matrix):
        self.matrix = type(matrix)(matrix)
        self.idx, self._text = tuple(dr.detail.collect_indices(self.matrix)), None

    def text(self) -> str:
        if self._text is None:
            self._text = repr(self.matrix)
        return self._text

    def __eq__(self, other):
        return isinstance(other, _Transform) and (self.idx == other.idx or self.text() == other.text())

    __hash__ = None
