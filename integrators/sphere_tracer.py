"""The ``sdfcsg`` integrator: sphere-traced CSG bodies mixed with native Mitsuba shapes.

.. pluginparameters::

 * - max_steps
   - |int|
   - Sphere-tracing steps of a primary ray's march (default: 256; with ``cast``, of each leaf's
     march; a restart past a stop with no solid behind it marches again).
 * - eps
   - |float|
   - Relative hit tolerance: a ray stops when ``f < eps * t`` (default: 1e-4). A stop with no
     solid just behind it (a graze within the tolerance, a zero set without interior such as
     ``a - a``) is not a hit: the ray marches on, up to 16 times (``surface.RETRIES``).
 * - min_step
   - |float|
   - Smallest march step, so grazing rays make progress (default: 1e-4).
 * - normal_eps
   - |float|
   - Offset of the tetrahedral normal stencil (default: 1e-3).
 * - ao_samples, ao_step, ao_strength
   - |int|, |float|, |float|
   - SDF ambient occlusion: taps along the normal, their spacing and the darkening strength;
     ``ao_samples = 0`` disables AO (defaults: 5, 0.05, 1.0).
 * - shadow_softness
   - |float|
   - Hardness ``k`` of SDF soft shadows, larger is sharper; 0 disables SDF shadows (default: 16).
 * - shadow_max_steps
   - |int|
   - March steps of a shadow ray (default: 96).
 * - shadow_bias
   - |float|
   - Offset of shadow rays off the surface (default: 2e-3).
 * - background
   - |color|
   - Radiance of rays that miss everything; default: the scene's environment emitters.
 * - aovs
   - |string|
   - Comma-separated extra outputs from ``depth, normal, mask, albedo, ao`` (default: none).
 * - bodies
   - |string|
   - ``shape_id=key`` pairs naming the scene's ``sdfcsg_body`` shapes (``sdfcsg.render.scene_dict``
     fills it in). Without it the bodies are found when the scene is first rendered, so their
     parameters only show in ``mi.traverse`` after that.
 * - evaluator
   - |string|
   - How bodies are evaluated: ``"inlined"``, kernels with the tree's formulas inlined (compiled
     per structure: fast frames, a compile after every structural edit); ``"tape"``, the
     structure-independent evaluator (``sdfcsg.program.tape``: one kernel for every tree, so a
     new structure's first frame needs no new LLVM compile; slower frames; ``prune`` and ``cast``
     do not apply); ``"auto"``, the renderer's choice (``frame.EvaluatorPolicy``: the tape for a
     structure's first frames in an edit loop, ``sdfcsg.EditView`` and the editor, and for
     bodies too large to inline; the inlined kernels for other frames, once the structure is
     stable and for bodies with gradients). Default: ``"auto"``.
 * - prune
   - |bool|
   - Trace with the pruned evaluator (``sdfcsg.program.accel``: far subtrees are skipped, same image up to
     rays grazing a surface within the hit tolerance); false: evaluate the whole tree (default: true).
 * - shading
   - |bool|
   - false: skip normals, albedo and lighting (radiance 0), for depth/mask-only renders (default: true).
 * - cast
   - |bool|
   - Primary rays of a pruned hard union of at most ``sdfcsg.program.cast.MAX_ITEMS`` items march only the
     items they pass through (``sdfcsg.program.cast``: faster frames of many items, a longer
     compile); false: march the union (default: true).

Shading is Lambertian: CSG surfaces take the albedo of the primitive they show
(``node.sdf_albedo``), native shapes the diffuse reflectance of their BSDF. Delta emitters
(``directional``, ``point``, ``spot``) are evaluated with their own ``sample_direction``; area
emitters are sampled once per path; environment emitters light the surface as ``albedo * L(n) * AO``
(exact for a constant environment without occlusion). CSG bodies cast SDF soft shadows, native
shapes cast hard shadows (native shadow rays); AO comes from the CSG bodies only.

Body parameters appear in ``mi.traverse`` as ``<integrator id>.<shape id>.<node key>``, e.g.
``integrator.body.ball.radius``; writing them and calling ``params.update()`` changes the user's node
in place (also after a ``body.set_params`` gave it new variables: those take the written values).
AOV ``depth`` is the distance along the ray from its origin (Mitsuba's perspective sensor starts
rays on its near plane: ``sdfcsg.Camera`` puts it at a thousandth of the distance to the scene
unless ``near_clip`` is set; Mitsuba's own default is 0.01), 0 on a miss.
Far from the world origin float32 coordinates are coarse: each frame floors ``eps``,
``min_step``, ``normal_eps`` and ``shadow_bias`` by the resolution of the scene's coordinates
(no change within about 100 units of the origin) and refuses bodies smaller than 256 of its
steps (``frame.PRECISION_CELLS``), e.g. a unit sphere 1e6 from the origin. Hit distances are
re-attached with a refined implicit step, so ``mi.render`` differentiates w.r.t. those
parameters; silhouettes (and the mask AOV) get the soft boundary term of
:mod:`sdfcsg.tracer.visibility`, creases a pixel-wide normal for the shading's derivative,
SDF soft shadows a re-attached minimum, so forward and reverse mode
(``render_forward`` / ``render_backward``) include visibility changes; AO is differentiated
through its taps.
"""

from __future__ import annotations

import contextlib
import math

import drjit as dr
import mitsuba as mi

from sdfcsg.tracer import visibility

from . import mitsuba_fork
from .csg_shape import lookup_body, proxies_in, shape_index
from .edits import EditInput, edit_margin
from .frame import (
    EVALUATORS,
    EvaluatorPolicy,
    Frame,
    body_state,
    frame_state,
    inlined_programs,
    state_of,
    structure,
    tape_layout,
)
from .frame import prepare_frame as _prepare_frame
from .shading import env_radiance, shade, shading_lanes
from .silhouette import silhouette_apply, silhouette_bands
from .surface import first_hit

#: AOV name -> channel names.
AOV_CHANNELS = {"depth": ("depth",), "normal": ("normal.X", "normal.Y", "normal.Z"), "mask": ("mask",),
                "albedo": ("albedo.R", "albedo.G", "albedo.B"), "ao": ("ao",)}
#: Largest march step counts (``max_steps``, ``shadow_max_steps``): loop counters are 32-bit and
#: a ray never needs more (a march that does not converge in this many steps is a graze).
MAX_STEPS = 2**16
#: Largest ``ao_samples``: the taps are unrolled into the kernels.
MAX_AO_SAMPLES = 64


# -- property parsing (errors name the property) --------------------------------------------------
def _int_prop(props, name, default, minimum=1, maximum=None):
    v = props.get(name, default)
    if isinstance(v, bool) or not isinstance(v, int) or v < minimum or (maximum is not None and v > maximum):
        what = "a positive integer" if minimum == 1 else f"an integer >= {minimum}"
        if maximum is not None:
            what += f" and <= {maximum}"
        raise ValueError(f"{name}: must be {what}, got {v!r}")
    return v


def _float_prop(props, name, default, *, positive=False, nonnegative=False):
    v = props.get(name, default)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ValueError(f"{name}: must be a finite number, got {v!r}")
    if positive and not v > 0:
        raise ValueError(f"{name}: must be > 0, got {v!r}")
    if nonnegative and not v >= 0:
        raise ValueError(f"{name}: must be >= 0, got {v!r}")
    return float(v)


def _color_prop(props, name):
    if name not in props:
        return None
    v = props[name]
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        v = [v] * 3
    try:
        c = [float(x) for x in v]
    except TypeError:
        raise ValueError(f"{name}: must be an RGB color, got {v!r}") from None
    if len(c) != 3 or not all(math.isfinite(x) and x >= 0 for x in c):
        raise ValueError(f"{name}: must be 3 finite non-negative numbers, got {c}")
    return c


def _aovs_prop(props):
    text = props.get("aovs", "")
    names = [s.strip() for s in text.split(",") if s.strip()]
    for n in names:
        if n not in AOV_CHANNELS:
            raise ValueError(f"aovs: unknown output {n!r} (expected some of {', '.join(AOV_CHANNELS)})")
    return names


def _bool_prop(props, name, default):
    v = props.get(name, default)
    if not isinstance(v, bool):
        raise ValueError(f"{name}: must be true or false, got {v!r}")
    return v


def _choice_prop(props, name, default, choices):
    v = props.get(name, default)
    if v not in choices:
        raise ValueError(f"{name}: must be one of {', '.join(map(repr, choices))}, got {v!r}")
    return v


def _bodies_prop(props):
    text = props.get("bodies", "")
    out = []
    for item in filter(None, (s.strip() for s in text.split(","))):
        shape_id, sep, key = item.partition("=")
        if not sep or not shape_id or not key:
            raise ValueError(f"bodies: expected 'shape_id=key' pairs, got {item!r}")
        out.append((shape_id, key, lookup_body(key)))
    return out


class SphereTracer(mi.ad.integrators.common.ADIntegrator):
    __doc__ = __doc__

    def __init__(self, props):
        super().__init__(props)
        self.max_steps = _int_prop(props, "max_steps", 256, maximum=MAX_STEPS)
        # The lengths below are floored per frame by the float32 resolution of the scene's
        # coordinates (see frame.precision_floors); these are the values asked for.
        self._lengths = {"eps": _float_prop(props, "eps", 1e-4, positive=True),
                         "min_step": _float_prop(props, "min_step", 1e-4, positive=True),
                         "normal_eps": _float_prop(props, "normal_eps", 1e-3, positive=True),
                         "shadow_bias": _float_prop(props, "shadow_bias", 2e-3, positive=True)}
        self.ao_samples = _int_prop(props, "ao_samples", 5, minimum=0, maximum=MAX_AO_SAMPLES)
        self.ao_step = _float_prop(props, "ao_step", 0.05, positive=True)
        self.ao_strength = _float_prop(props, "ao_strength", 1.0, nonnegative=True)
        self.shadow_softness = _float_prop(props, "shadow_softness", 16.0, nonnegative=True)
        self.shadow_max_steps = _int_prop(props, "shadow_max_steps", 96, maximum=MAX_STEPS)
        self.background = _color_prop(props, "background")
        self.aovs = _aovs_prop(props)
        self.bodies = _bodies_prop(props)  # [(shape id, key, node)]; strong refs keep the nodes alive
        self._bound = bool(self.bodies)
        self.prune = _bool_prop(props, "prune", True)
        self.shading = _bool_prop(props, "shading", True)
        self.cast = _bool_prop(props, "cast", True)
        self.evaluator = _choice_prop(props, "evaluator", "auto", EVALUATORS)
        self.evaluator_policy = EvaluatorPolicy(self.evaluator)

    # -- lengths floored by the float32 resolution of the frame ---------------------------------
    def _length(self, name):
        floor = state_of(self).floors
        return max(self._lengths[name], floor[name]) if floor is not None else self._lengths[name]

    eps = property(lambda self: self._length("eps"))
    min_step = property(lambda self: self._length("min_step"))
    normal_eps = property(lambda self: self._length("normal_eps"))
    shadow_bias = property(lambda self: self._length("shadow_bias"))

    # -- Mitsuba object protocol ----------------------------------------------------------------
    def aov_names(self):
        return [c for a in self.aovs for c in AOV_CHANNELS[a]]

    def traverse(self, callback):
        # The live Dr.Jit variables of the node: SceneParameters assigns into them in place.
        handed = state_of(self).traversed = []
        for shape_id, _, body in self.bodies:
            for k, v in body.params().items():
                handed.append([body, k, v, dr.detail.collect_indices(v)])
                callback.put(f"{shape_id}.{k}", v, mi.ParamFlags.Differentiable)

    def parameters_changed(self, keys):
        # SceneParameters wrote into the variables it was handed (each write is a new index; the
        # keys it passes here are only the last names). Where a set_params after mi.traverse gave
        # the node new variables, the node takes the written values through set_params. (The
        # node's own variables are not re-checked: reading an optimizer's values here would cost
        # every step a kernel of its own.)
        written: dict = {}  # id(body) -> (body, {parameter key: variable})
        current: dict = {}  # id(body) -> body.params(), read once per body
        for entry in state_of(self).traversed:
            body, k, v, idx = entry
            now = dr.detail.collect_indices(v)
            if now != idx:
                entry[3] = now
                if current.setdefault(id(body), body.params()).get(k) is not v:
                    written.setdefault(id(body), (body, {}))[1][k] = v
        for body, values in written.values():
            body.set_params(values)
        # In-place writes leave literal constants; opaque keeps one kernel for all values.
        for _, _, body in self.bodies:
            for v in body.params().values():
                if not dr.grad_enabled(v):
                    dr.make_opaque(v)

    def to_string(self):
        return (f"SphereTracer[bodies={[s for s, _, _ in self.bodies]}, max_steps={self.max_steps}, "
                f"eps={self.eps}, aovs={self.aovs}, evaluator={self.evaluator!r}]")

    # -- frames -----------------------------------------------------------------------------------
    def _bind(self, scene):
        """[(node, proxy registry index)] of the bodies in ``scene``."""
        found = {s.id(): (s, key) for s, key in proxies_in(scene)}
        if not self._bound:
            self.bodies = [(sid, key, lookup_body(key)) for sid, (_, key) in found.items()]
            self._bound = True
        by_id = {s.id(): s for s in scene.shapes()}
        out = []
        for shape_id, _, body in self.bodies:
            if shape_id not in by_id:
                raise ValueError(f"bodies: the scene has no shape {shape_id!r}")
            out.append((body, shape_index(by_id[shape_id])))
        return out

    def prepare_frame(self, scene) -> Frame:
        """Compute what a frame reads from parameter values (bounds, pruning boxes) outside the
        kernels, so that a frozen render (``sdfcsg.frozen.render_frame``) replays without Python.
        The frame is this integrator's current one until :meth:`end_frame`."""
        st = state_of(self)
        st.frame = None
        st.frame = _prepare_frame(self, scene, self._bind(scene))
        return st.frame

    @contextlib.contextmanager
    def interactive_frames(self, ready=None):
        """Frames prepared inside are an edit loop's (``sdfcsg.incremental.EditView``): with
        ``evaluator="auto"`` a new structure's first ones use the tape (``frame.EvaluatorPolicy``).
        ``ready``: a callable ``body -> bool``, true once the inlined kernels of the frame are
        compiled (by a warm-up in another process, into the shared kernel cache): the tape until
        then, so that the switch compiles nothing here."""
        if ready is not None and not callable(ready):
            raise TypeError(f"ready: expected a callable body -> bool, got {type(ready).__name__}")
        st = state_of(self)
        was = st.interactive, st.ready
        st.interactive, st.ready = True, ready
        try:
            yield
        finally:
            st.interactive, st.ready = was

    def pin_inlined(self, scene) -> None:
        """Fix the inlined kernels' literals of the scene's bodies (their pruning cutoffs and the
        reach of AO and shadows) from the current values, as a first inlined frame would: a
        warm-up that compiles those kernels elsewhere from these values then compiles the ones
        this integrator's frames will run."""
        st = state_of(self)
        for i, (body, _) in enumerate(self._bind(scene)):
            _, key, bounds = body_state(body)
            inlined_programs(self, st, i, body, bounds, key)

    def end_frame(self) -> None:
        """Forget the prepared frame (the next render prepares its own)."""
        state_of(self).frame = None

    def frame_state(self) -> list:
        """The Dr.Jit variables the prepared frame reads (the inputs of a frozen render)."""
        return frame_state(state_of(self).frame)

    def frame_key(self) -> tuple:
        """Hashable structure of the prepared frame (bodies and the settings baked into kernels): a
        frozen render re-traces when it changes."""
        frame = state_of(self).frame
        settings = (self.max_steps, self.eps, self.min_step, self.normal_eps, self.ao_samples, self.ao_step,
                    self.ao_strength, self.shadow_softness, self.shadow_max_steps, self.shadow_bias,
                    tuple(self.background or ()), tuple(self.aovs), self.prune, self.shading, self.cast,
                    frame.image)
        # A tape's kernels depend on its capacities, not on the tree: a new structure within them
        # replays the recorded frame with the new buffers.
        return settings + tuple(("tape", tape_layout(q.sdf)) if q.tape and not q.grad
                                else (id(q.body), structure(q.body)) for q in frame.bodies)

    def edit_margin(self) -> float:
        """How far outside a changed region pixels of the prepared frame can change
        (:func:`sdfcsg.integrators.edits.edit_margin`)."""
        return edit_margin(self, state_of(self).frame)

    def render_edit(self, scene, keep: EditInput, seed=0):
        """An incremental frame of the prepared frame (``sdfcsg.incremental.EditView``): the
        image and the :class:`~sdfcsg.integrators.edits.EditOutput` to keep for the next one."""
        frame = state_of(self).frame
        frame.keep = keep
        try:
            img = mi.render(scene, spp=1, seed=seed)
            out, frame.keep_out = frame.keep_out, None
        finally:
            frame.keep = None
        return img, out

    # -- rendering (Mitsuba's ADIntegrator protocol) ---------------------------------------------
    def sample_rays(self, scene, sensor, sampler):
        out = mitsuba_fork.sample_rays(self, scene, sensor, sampler)
        return super().sample_rays(scene, sensor, sampler) if out is None else out

    def render(self, scene, sensor=0, seed=0, spp=0, develop=True, evaluate=True):
        return mitsuba_fork.render(self, scene, sensor, seed, spp, develop)

    def render_attached(self, scene, sensor=0, seed=0, spp=0):
        """The image with its AD graph attached, from one pass (``render_backward``'s pass).

        ``mi.render(scene, params)`` renders the image detached and differentiates a second pass
        with another seed (``seed_grad``), so that the loss gradient and the image derivative use
        independent samples. This is one pass for both: about one frame less per step, at the
        price of that correlation (see ``sdfcsg.frozen.backward_frame``'s ``decorrelate``)."""
        return mitsuba_fork.render_attached(self, scene, sensor, seed, spp)

    def render_backward(self, scene, params, grad_in, sensor=0, seed=0, spp=0):
        """Mitsuba's ``render_backward``. Its pass needs the image's derivative, not its value: it
        shades only the lanes a derivative can come from (:func:`shading.shading_lanes`)."""
        st = state_of(self)
        st.derivative_only = True
        try:
            return super().render_backward(scene, params, grad_in, sensor, seed, spp)
        finally:
            st.derivative_only = False

    def render_forward(self, scene, params, sensor=0, seed=0, spp=0):
        """Mitsuba's ``render_forward``, shading as :meth:`render_backward`."""
        st = state_of(self)
        st.derivative_only = True
        try:
            return super().render_forward(scene, params, sensor, seed, spp)
        finally:
            st.derivative_only = False

    def sample(self, mode, scene, sampler, ray, δL=None, state_in=None, active=True, **kwargs):
        st = state_of(self)
        prepared_here = st.frame is None  # not prepared by sdfcsg.frozen.render_frame: do it here
        if prepared_here:
            self.prepare_frame(scene)
        try:
            return self._sample(st, st.frame, mode, scene, sampler, ray, mi.Bool(active))
        finally:
            if prepared_here:
                st.frame = None
            st.lanes_tiled = False  # (set by sample_rays for this pass)

    def _sample(self, st, frame, mode, scene, sampler, ray, active):
        o, d = mi.Point3f(ray.o), mi.Vector3f(ray.d)
        # A primal pass (mi.render's image, also with grad-enabled parameters, which a frame prepared
        # outside mi.render sees) takes the detached path: plain normals, no stored AD values.
        for q in frame.bodies:
            q.attached = q.grad and mode != dr.ADMode.Primal
        frame.ad = any(q.attached for q in frame.bodies)
        pix = None  # the pixel-normal stencil's angular size (differentiable passes)
        if frame.ad and getattr(ray, "has_differentials", False):
            pix = visibility.NORMAL_PX * visibility.pixel_width(
                dr.detach(d), mi.Vector3f(dr.detach(ray.d_x)), mi.Vector3f(dr.detach(ray.d_y)))
        hit = first_hit(self, frame, scene, o, d, mi.Float(ray.maxt), active, pix, st.lanes_tiled)
        if frame.keep is not None:  # an incremental frame keeps the hit distances
            frame.lane_t = dr.select(hit.valid, dr.detach(hit.t), dr.inf)
        t_first = dr.select(hit.valid, dr.detach(hit.t), dr.inf)
        parts, lanes = None, None
        if frame.ad:
            # Visibility derivatives at silhouettes (zero-valued; see sdfcsg.tracer.visibility): the
            # near misses first, so that a derivative-only pass knows which rays need shading.
            parts = silhouette_bands(self, frame, ray, t_first, active)
            if st.derivative_only and mode != dr.ADMode.Primal:
                lanes = shading_lanes(self, frame, hit, parts, ray)
        L, ao = shade(self, frame, scene, sampler, hit, active, lanes=lanes)
        if self.background is not None:
            miss = mi.Color3f(*self.background)
        else:
            with dr.suspend_grad():
                miss = env_radiance(scene, d, active)
        L = dr.select(hit.valid, L, miss)
        dmask = mi.Float(0.0)
        if parts is not None:
            dL, dmask = silhouette_apply(self, frame, scene, sampler, parts, t_first, L)
            L = L + dL
        aovs = []
        for name in self.aovs:
            if name == "depth":
                aovs.append(dr.select(hit.valid, hit.t, 0.0))
            elif name == "mask":
                aovs.append(dr.select(hit.valid, mi.Float(1.0), 0.0) + dmask)
            elif name == "ao":
                aovs.append(dr.select(hit.valid, ao, 0.0))
            else:
                v = hit.n if name == "normal" else hit.albedo
                aovs.extend(dr.select(hit.valid, v[i], 0.0) for i in range(3))
        return L, hit.valid, aovs, None


mi.register_integrator("sdfcsg", lambda props: SphereTracer(props))
