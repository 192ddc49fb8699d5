"""The per-frame state of the ``sdfcsg`` integrator, as explicit objects.

:func:`prepare_frame` computes what a frame reads from parameter values (bounds, pruning boxes,
precision floors) outside the kernels and returns a :class:`Frame` of :class:`BodyFrame` s, which
the tracing, shading and silhouette code take as an argument. A frozen render
(``sdfcsg.frozen.render_frame``) prepares it first, so the render itself replays without Python.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass, field

import drjit as dr
import mitsuba as mi
import numpy as np

from sdfcsg.backend import Array3f
from sdfcsg.program import accel, atoms
from sdfcsg.program.nodes import cached
from sdfcsg.program.tape import TapeProgram
from sdfcsg.program.tape_grid import GridTapeProgram, LeveledTapeProgram
from sdfcsg.tracer import trace

from .csg_shape import BOUNDS_PAD, shape_index

#: Bodies with at most this many atoms carrying gradients skip derivative work on lanes that are
#: provably far from all of them (their boxes are tested per lane); more: every lane does it.
GRAD_BOXES = 16
#: ... unless their boxes (clipped to the body's) fill more than this fraction of the body's box.
GRAD_BOXES_FILL = 0.5
#: Extent of an unbounded box side in :func:`diagonal` (the reach of soft shadows of half-spaces).
UNBOUNDED_DIAGONAL = 1e5
#: Bodies must span at least this many float32 ulps of their coordinates (see :func:`precision_floors`).
PRECISION_CELLS = 256


#: The structure-independent evaluator's class: the one place that names it, so that a variant
#: with the same interface (``cls(body, margin=...)``: exact below ``margin`` (its ``cutoff``),
#: ``rebuild``, ``refresh``, ``param_values``, ``sdf_albedo``, ``sdf_index``, called with points,
#: the per-call cutoff ignored) can replace it. The grid variant: each point runs the items of its
#: cell only (:mod:`sdfcsg.program.tape_grid`).
TAPE_PROGRAM = GridTapeProgram
#: ... and the one for calls with a cutoff (AO, soft shadows, near misses): grids at several
#: margins up to the reach of AO and shadows, chosen per point by the cutoff.
REACH_PROGRAM = LeveledTapeProgram
#: Values of the integrator's ``evaluator`` property.
EVALUATORS = ("auto", "inlined", "tape")


class EvaluatorPolicy:
    """Which evaluator traces and shades a body: the structure-independent tape
    (:data:`TAPE_PROGRAM`: one kernel for every tree, so a new structure's first frame needs no
    LLVM compile, but slower frames) or the inlined kernels (compiled per structure, faster).

    ``"tape"`` / ``"inlined"``: always that one. ``"auto"``: the tape for the first
    :attr:`STABLE_FRAMES` interactive frames of a structure (``sdfcsg.incremental.EditView``'s,
    the editor's; counted per body node: a structural edit makes a new one) and for bodies of
    more than :attr:`TAPE_ATOMS` atoms (whose inlined kernels take minutes to compile); the
    inlined kernels for other frames (``mi.render``, ``sc.render``, once an interactive structure
    is stable) and for bodies with gradients (their derivative kernels are specialised on the
    tree anyway)."""

    #: Interactive frames of one structure that "auto" traces with the tape before it compiles the
    #: inlined kernels (the tape's frames are slower: few).
    STABLE_FRAMES = 8
    #: Bodies with more atoms than this stay on the tape under "auto".
    TAPE_ATOMS = 256

    def __init__(self, mode: str):
        if mode not in EVALUATORS:
            raise ValueError(f"evaluator: expected one of {', '.join(map(repr, EVALUATORS))}, got {mode!r}")
        self.mode = mode

    def use_tape(self, body, grad: bool, interactive: bool, ready=None) -> bool:
        """Whether this frame of ``body`` uses the tape (counts an interactive frame under "auto").
        ``ready``: for interactive frames, a callable ``body -> bool`` that says whether the
        inlined kernels of the frame are compiled (a warm-up elsewhere filled the kernel cache):
        the tape until it says so, instead of :attr:`STABLE_FRAMES` frames."""
        if self.mode != "auto":
            return self.mode == "tape"
        if grad:
            return False
        if _atoms(body) > self.TAPE_ATOMS:
            return True
        if not interactive:
            return False
        if ready is not None:
            return not ready(body)
        seen = body._memo.get(("interactive_frames", id(body)), 0)
        body._memo[("interactive_frames", id(body))] = seen + 1
        return seen < self.STABLE_FRAMES


def _atoms(body) -> int:
    k = ("atom_count", id(body))
    n = body._memo.get(k)
    if n is None:
        n = body._memo[k] = atoms.atom_count(body)
    return n


def tape_sdf(integ, body, values, key, grad=False) -> "TapeSDF":
    """The body's :class:`TapeSDF` (:data:`TAPE_PROGRAM` s), kept with the node (built for its
    structure: children are fixed at construction), its buffers refreshed when a parameter changed.
    ``grad``: the plain tape (exact everywhere, no cells) of the body instead: with the grid's
    march, image gradients came out wrong (albedo derivatives several times too small; not
    understood yet), with the plain tape they are the inlined kernels'."""
    if grad:
        plain = body.__dict__.get("_tape_plain")
        if plain is None or plain.prog.body is not body:
            plain = body.__dict__["_tape_plain"] = TapeSDF(TapeProgram(body))
        else:
            body.subtree_memo("tape_plain_refresh", plain.refresh, values, key)
        return plain
    # (Without shading and AO nothing evaluates with a cutoff: no second grid.)
    needed = integ.shading or "ao" in integ.aovs
    sdf = body.__dict__.get("_tape_program")
    if sdf is None or sdf.prog.body is not body or type(sdf.prog) is not TAPE_PROGRAM:
        sdf = body.__dict__["_tape_program"] = TapeSDF(TAPE_PROGRAM(body))
    else:
        body.subtree_memo("tape_refresh", sdf.refresh, values, key)
    prog = sdf.prog
    if needed and sdf.exact is prog and prog.cutoff is not None:
        lo, hi = body.subtree_memo("bounds", body.bounds, values, key)
        lo, hi = np.asarray(lo), np.asarray(hi)
        # AO taps need f exactly below their height, soft shadows below t / k (t < the diagonal).
        # Fixed when first computed (as the inlined kernels' reach): a larger margin keeps more
        # items per cell, and edits only change the buffers.
        reach = max(prog.cutoff, integ.ao_samples * integ.ao_step,
                    (diagonal(lo, hi) if np.all(lo <= hi) else 0.0) / max(integ.shadow_softness, 1.0))
        if reach > prog.cutoff:
            # Margins from the march's to the reach, evenly in ratio: each call with a cutoff
            # (an AO tap's height, a shadow step's t / k) runs the cells of the smallest margin
            # that covers it.
            r = reach / prog.cutoff
            sdf.exact = REACH_PROGRAM(body, margins=[prog.cutoff * r ** ((k + 1) / REACH_PROGRAM.LEVELS)
                                                     for k in range(REACH_PROGRAM.LEVELS)])
    return sdf


def tape_buffers(prog, values) -> list:
    """The variables a tape's kernels read besides the body's parameters ``values`` (its
    ``param_values()`` lists those first)."""
    return prog.param_values()[len(values):]


class TapeSDF:
    """Tape programs as the frame's evaluator: ``prog`` for the march (exact below its
    ``cutoff``) and ``exact`` for calls with a cutoff (AO, soft shadows, near misses: exact below
    ``exact.cutoff``, the reach of AO and shadows), Mitsuba's points (``mi.Point3f``) taken as the
    ``Array3f`` they evaluate; everything else is ``prog``'s."""

    def __init__(self, prog, exact=None):
        self.prog = prog
        self.exact = prog if exact is None else exact

    def __getattr__(self, name):
        return getattr(self.prog, name)

    @property
    def cutoff(self):
        return self.prog.cutoff

    @property
    def reach(self):
        """Below this, calls with a cutoff are exact (None: everywhere)."""
        return self.exact.cutoff

    @property
    def prunes(self) -> bool:
        return self.prog.prunes

    def programs(self) -> list:
        return [self.prog] if self.exact is self.prog else [self.prog, self.exact]

    def refresh(self) -> None:
        for prog in self.programs():
            prog.refresh()

    def buffers(self, values) -> list:
        """The variables its kernels read besides the body's parameters ``values``."""
        return [v for prog in self.programs() for v in tape_buffers(prog, values)]

    def __call__(self, p, cutoff=None):
        return self.prog(Array3f(p)) if cutoff is None else self.exact(Array3f(p), cutoff)

    def distance(self, p, cutoff=None):
        return self(p, cutoff)

    def sdf_albedo(self, p, cutoff=None):
        return self.prog.sdf_albedo(Array3f(p)) if cutoff is None else self.exact.sdf_albedo(Array3f(p), cutoff)

    def sdf_index(self, p, cutoff=None, albedo=False):
        if cutoff is None:
            return self.prog.sdf_index(Array3f(p), albedo=albedo)
        return self.exact.sdf_index(Array3f(p), cutoff, albedo=albedo)

    def cast(self, *args, **kw):
        return None


def tape_layout(sdf) -> tuple:
    """What a tape's kernels depend on besides the node types: its classes, its buffers' sizes
    (capacities) and its stack sizes. Equal for a new structure within those capacities, whose
    recorded frames then replay with the new buffers."""
    progs = sdf.programs() if isinstance(sdf, TapeSDF) else [sdf]
    return tuple((type(prog).__name__, tuple(dr.width(v) for v in tape_buffers(prog, prog.body.param_values())),
                  getattr(prog, "_stack", None), getattr(prog, "_points", None)) for prog in progs)


@dataclass(eq=False)
class BodyFrame:
    """One body of a prepared frame: its bounds, tracing box and evaluators."""

    body: object  #: the user's node
    proxy: int  #: Mitsuba registry index of its proxy shape
    bounds: tuple  #: (lo, hi) float64 bounds of the body
    box: tuple  #: opaque (lo, hi) tracing box (bounds padded by BOUNDS_PAD)
    nonempty: bool
    grad: bool  #: a parameter carries gradients
    sdf: object  #: the frame's evaluator (pruned, or the plain tree)
    reach: object  #: ``p -> f``, exact below ``reach_cutoff`` (AO, shadows)
    reach_cutoff: object
    albedo: object  #: ``p -> (f, albedo)``
    vars: list  #: the pruning boxes' variables
    grad_boxes: list | None = None  #: bounds of the atoms with gradients (see :func:`grad_boxes`)
    attached: bool = False  #: per sample() call: derivatives wanted from this body
    tape: bool = False  #: ``sdf`` is a structure-independent tape (:data:`TAPE_PROGRAM`)
    _att: object = None

    def attached_sdf(self):
        """The differentiable evaluator: the value of the frame's evaluator, derivatives from the
        atom selected (sdfcsg.program.atoms)."""
        if self._att is None:
            self._att = atoms.attached(self.body, self.sdf if callable(getattr(self.sdf, "sdf_index", None))
                                       else None)
        return self._att


@dataclass(eq=False)
class Frame:
    """A prepared frame (:func:`prepare_frame`)."""

    bodies: list  #: [BodyFrame]
    union_box: tuple | None  #: opaque box of the bodies' union (None without bodies)
    union_bounds: tuple | None
    only_proxies: bool  #: the scene has no native shape besides the proxies
    image: tuple | None  #: wavefront (width, height), see :func:`wavefront_size`
    ad: bool = False  #: per sample() call: a body carries derivatives in this pass
    keep: object = None  #: an incremental frame's input (edits.EditInput, sdfcsg.incremental)
    keep_out: object = None  #: ... and its output (edits.EditOutput)
    lane_t: object = None  #: an incremental frame's hit distances per lane

    def proxy_ids(self) -> list:
        return [q.proxy for q in self.bodies]


@dataclass(eq=False)
class IntegratorState:
    """What an integrator keeps between and during frames (see :func:`state_of`)."""

    frame: Frame | None = None  #: the prepared frame, while one is under way
    floors: dict | None = None  #: the lengths' floors of the last prepared frame (precision_floors)
    camera: dict = field(default_factory=dict)  #: memo of the sensor's position (nodes.cached)
    union_box: tuple | None = None  #: (bounds key, opaque box) of the last union box
    grad_boxes: dict = field(default_factory=dict)  #: body index -> (AttachedSDF, bounds key, boxes)
    reach: dict = field(default_factory=dict)  #: body index -> (PrunedSDF, cutoff of AO/shadows)
    traversed: list = field(default_factory=list)  #: [body, key, variable handed to mi.traverse, indices]
    lanes_tiled: bool = False  #: sample_rays generated the lanes in 4x4 tiles (this pass)
    derivative_only: bool = False  #: inside render_backward / render_forward
    frozen: dict = field(default_factory=dict)  #: kind -> dr.freeze function (sdfcsg.frozen)
    frozen_finalizer: bool = False  #: sdfcsg.frozen parks ``frozen`` when the integrator dies
    interactive: bool = False  #: frames of an edit loop (SphereTracer.interactive_frames)
    ready: object = None  #: body -> whether its inlined kernels are compiled (interactive_frames' ``ready``)
    keys: dict = field(default_factory=dict)  #: frame key -> int (sdfcsg.frozen.frame_int)
    key_count: int = 0  #: the next int of ``keys``


#: integrator -> its :class:`IntegratorState`. The one registry of the integrators: dr.freeze
#: traverses an integrator's attributes (Dr.Jit variables, nested objects) on every call of a frozen
#: frame and compares them, so the state a frame changes stays off them (weak: dropped with it).
_STATES: "weakref.WeakKeyDictionary[object, IntegratorState]" = weakref.WeakKeyDictionary()


def state_of(integ) -> IntegratorState:
    st = _STATES.get(integ)
    if st is None:
        st = _STATES[integ] = IntegratorState()
    return st


def store(frame, *values):
    """In differentiable frames, store these detached values with the primal kernel.

    A backward kernel recomputes every unevaluated value it reads: a weight left so (a shadow
    factor, AO, the silhouette's radiance jump) would be recomputed, marches and all, in
    each backward kernel that reads it."""
    # (Not inside symbolic loops: their values are per iteration, and cannot be stored.)
    if frame is not None and frame.ad and not dr.flag(dr.JitFlag.SymbolicScope):
        dr.schedule(*values)


def storing(frame, sdf):
    """``sdf`` whose results are stored as by :func:`store` (for attached evaluations)."""
    def f(*args):
        v = sdf(*args)
        store(frame, v)
        return v
    return f


def wavefront_size(scene):
    """(width, height) of the pixel grid of Mitsuba's wavefront (film crop, plus the filter border
    when sampled), for the tiled march (``trace.sphere_trace(image_size=...)``); None without one."""
    try:
        film = scene.sensors()[0].film()
        w, h = (int(x) for x in film.crop_size())
        if film.sample_border():
            b = int(film.rfilter().border_size())
            w, h = w + 2 * b, h + 2 * b
        return w, h
    except (IndexError, AttributeError):
        return None


def structure(node) -> tuple:
    """Node types and child counts in walk order: what the traced kernels depend on."""
    return tuple((n.type_name, len(n.children), getattr(n, "smooth", False)) for n in node.walk())


def diagonal(lo, hi) -> float:
    """Length of the box's diagonal, unbounded extents taken as :data:`UNBOUNDED_DIAGONAL`."""
    ext = np.asarray(hi, dtype=np.float64) - np.asarray(lo, dtype=np.float64)
    return float(np.linalg.norm(np.clip(np.where(np.isfinite(ext), ext, UNBOUNDED_DIAGONAL), 0.0, None)))


def precision_floors(integ, st, scene, union_bounds):
    """Floors of the hit tolerance, steps, normal stencil and shadow offset for this frame: far
    from the world origin float32 coordinates are coarse, and a tolerance or stencil below a few
    ulps of them never converges or gives zero normals. Raises ValueError for bodies too small for
    float32 where they are. Scenes within ~100 units of the origin are not affected."""
    if union_bounds is None:
        return None
    lo, hi = union_bounds
    fin = np.isfinite(lo) & np.isfinite(hi)
    sensors = scene.sensors()
    cam = camera_position(st, sensors[0]) if sensors else np.zeros(3)
    if not fin.any():
        return None
    mag = max(float(np.max(np.abs(np.concatenate([lo[fin], hi[fin]])))), float(np.max(np.abs(cam))))
    ulp = float(np.spacing(np.float32(mag)))
    size = float(np.linalg.norm(np.where(fin, hi - lo, 0.0)))
    if size < PRECISION_CELLS * ulp:
        raise ValueError(f"bodies: a body of size {size:.3g} at {mag:.3g} from the world origin is below the "
                         f"resolution of float32 coordinates there ({ulp:.3g}); move the scene and the camera "
                         "nearer to the origin")
    near = float(np.linalg.norm(cam - np.clip(cam, np.where(fin, lo, cam), np.where(fin, hi, cam))))
    # f is computed to about half an ulp: the tolerance must reach that, the stencil and the
    # shadow offset must span many ulps (normals to ~3%).
    return {"eps": 0.5 * ulp / max(near, 0.01 * size), "min_step": ulp, "normal_eps": 16.0 * ulp,
            "shadow_bias": 4.0 * ulp}


def camera_position(st, sensor) -> np.ndarray:
    # Reading the sensor's (unevaluated) transform costs a kernel: once per transform, not
    # per frame (kept until its variables change, see sdfcsg.program.nodes.cached).
    m = sensor.world_transform().matrix
    return cached(st.camera, 0, (m,), lambda: np.array(m, dtype=np.float64).reshape(4, 4)[:3, 3].copy())


def prepare_frame(integ, scene, bodies) -> Frame:
    """The :class:`Frame` of ``scene`` for ``integ``; ``bodies``: ``[(node, proxy registry index)]``."""
    st = state_of(integ)
    fast = [body_frame(integ, st, i, body, pid) for i, (body, pid) in enumerate(bodies)]
    union_box = union_bounds = None
    if bodies:
        los, his = zip(*[q.bounds for q in fast])
        union_bounds = (np.min(los, axis=0) - BOUNDS_PAD, np.max(his, axis=0) + BOUNDS_PAD)
        # The same variables while the box is the same (an unchanged body, camera moves).
        key = (union_bounds[0].tobytes(), union_bounds[1].tobytes())
        if st.union_box is None or st.union_box[0] != key:
            st.union_box = (key, trace.box_param(*union_bounds))
        union_box = st.union_box[1]
    st.floors = precision_floors(integ, st, scene, union_bounds)
    ids = {pid for _, pid in bodies}
    only_proxies = all(shape_index(sh) in ids for sh in scene.shapes())
    for i, q in enumerate(fast):
        q.grad_boxes = grad_boxes(st, i, q) if q.grad else None
    return Frame(fast, union_box, union_bounds, only_proxies, wavefront_size(scene))


def body_state(body) -> tuple:
    """``(parameter variables, their values key, bounds)`` of ``body``: the bounds are kept with
    the body while its parameters are the same variables (camera moves, new seeds, re-renders
    skip the tree walk; edits recompute them)."""
    values = body.param_values()
    key = body.values_key(values)
    return values, key, body.subtree_memo("bounds", body.bounds, values, key)


def body_frame(integ, st, i, body, proxy) -> BodyFrame:
    values, key, bounds = body_state(body)
    lo, hi = np.asarray(bounds[0]), np.asarray(bounds[1])
    box = body.subtree_memo("frame_box", lambda: trace.box_param(lo - BOUNDS_PAD, hi + BOUNDS_PAD), values, key)
    nonempty, grad = bool(np.all(lo <= hi)), body.grad_enabled(values)
    if integ.evaluator_policy.use_tape(body, grad, st.interactive, st.ready):
        # No structure- or bounds-derived literal in its kernels (margins are buffer entries).
        sdf = tape_sdf(integ, body, values, key, grad)
        return BodyFrame(body, proxy, (lo, hi), box, nonempty, grad, sdf, lambda p: sdf(p, cutoff=sdf.reach),
                         sdf.reach, sdf.sdf_albedo, sdf.buffers(values), attached=grad, tape=True)
    if not integ.prune:
        return BodyFrame(body, proxy, (lo, hi), box, nonempty, grad, body.distance, body.distance, None,
                         body.sdf_albedo, [], attached=grad)
    pr, reach = inlined_programs(integ, st, i, body, bounds, key)
    return BodyFrame(body, proxy, (lo, hi), box, nonempty, grad, pr, lambda p: pr(p, cutoff=reach), reach,
                     pr.sdf_albedo, pr.box_variables(), attached=grad)


def inlined_programs(integ, st, i, body, bounds, key):
    """``(PrunedSDF, reach)`` of body ``i`` for the inlined kernels. Both are fixed when first
    computed, from the values then (the cutoff and the reach are literals of the kernels, which
    edits should not change): kernels compiled elsewhere from the same values are these."""
    pr = accel.tracing_sdf(body, bounds=bounds, values_key=key)
    # AO taps need f exactly below their height, soft shadows below t / k (t < the diagonal).
    held = st.reach.get(i)
    if held is None or held[0] is not pr:
        lo, hi = np.asarray(bounds[0]), np.asarray(bounds[1])
        held = st.reach[i] = (pr, max(pr.cutoff, integ.ao_samples * integ.ao_step,
                                      (diagonal(lo, hi) if np.all(lo <= hi) else 0.0)
                                      / max(integ.shadow_softness, 1.0)))
    return held


def grad_boxes(st, i, q):
    """Opaque ``(lo, hi, alpha, beta)`` bounds (:func:`sdfcsg.program.accel.atom_bounds`) of the atoms of
    frame body ``q`` with a parameter that carries gradients, or None (too many of them, or one
    without a bound): derivative work can skip lanes that are provably far from all of them
    (:func:`sdfcsg.tracer.visibility.near_boxes`)."""
    att = q.attached_sdf()
    want = att.param_atoms()
    if not want or len(want) > GRAD_BOXES:
        return None
    body = q.body
    every = body.subtree_memo("atom_bounds", lambda: accel.atom_bounds(body), body.param_values())
    bounds = []
    for j in want:
        b = every[j]
        if b is None or not np.all(np.isfinite(b[0])) or not np.all(np.isfinite(b[1])) or b[2] <= 0:
            return None
        bounds.append(b)
    # Boxes that fill most of the body's own skip little and cost their tests (a subtracted
    # part's box is the kept part's): then every lane does the work.
    lo, hi = q.bounds
    whole = float(np.prod(np.maximum(hi - lo, 0.0)))
    if whole > 0 and sum(float(np.prod(np.maximum(np.minimum(b[1], hi) - np.maximum(b[0], lo), 0.0)))
                         for b in bounds) > GRAD_BOXES_FILL * whole:
        return None
    # The same variables while the bounds are (re-renders, steps that do not move them).
    key = tuple((lo.tobytes(), hi.tobytes(), float(a), float(beta)) for lo, hi, a, beta in bounds)
    held = st.grad_boxes.get(i)
    if held is None or held[0] is not att or held[1] != key or dr.flag(dr.JitFlag.FreezingScope):
        out = []
        for lo, hi, a, beta in bounds:
            lo32, hi32 = accel.padded_f32(lo, hi)
            v = (mi.Point3f(*lo32.tolist()), mi.Point3f(*hi32.tolist()), dr.opaque(mi.Float, float(a)),
                 dr.opaque(mi.Float, float(beta)))
            dr.make_opaque(v[0], v[1])
            out.append(v)
        held = (att, key, out)
        if not dr.flag(dr.JitFlag.FreezingScope):  # variables made in a recording are its own
            st.grad_boxes[i] = held
    return held[2]


def frame_state(frame) -> list:
    """The Dr.Jit variables a prepared frame reads (the inputs of a frozen render)."""
    out = list(frame.union_box or ())
    for q in frame.bodies:
        # (A tape's kernels read its buffers, not the parameters, unless derivatives are wanted:
        # a new structure of the same capacities is then the same list of inputs.)
        out += ([] if q.tape and not q.grad else q.body.param_values()) + list(q.box) + q.vars
        for b in q.grad_boxes or ():
            out += list(b)
    return out


def all_grad_boxes(frame):
    """The atom bounds of every body with gradients in this pass, or None when one of them has none."""
    boxes = []
    for q in frame.bodies:
        if q.attached:
            if q.grad_boxes is None:
                return None
            boxes += q.grad_boxes
    return boxes
