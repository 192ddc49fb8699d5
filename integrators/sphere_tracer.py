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
     ``a - a``) is not a hit: the ray marches on, up to 16 times (``RETRIES``).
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
     items they pass through (``sdfcsg.program.cast``; depth frames 1.2-1.45x faster at 12-190 items,
     but the kernel takes about twice as long to compile); false: march the union (default: true).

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
steps (``PRECISION_CELLS``), e.g. a unit sphere 1e6 from the origin. Hit distances are
re-attached with a refined implicit step, so ``mi.render`` differentiates w.r.t. those
parameters; silhouettes (and the mask AOV) get the soft boundary term of
:mod:`sdfcsg.tracer.visibility`, creases a pixel-wide normal for the shading's derivative,
SDF soft shadows a re-attached minimum, so forward and reverse mode
(``render_forward`` / ``render_backward``) include visibility changes; AO is differentiated
through its taps.
"""

from __future__ import annotations

import math
import weakref

import drjit as dr
import mitsuba as mi
import numpy as np

from sdfcsg.backend import ArrayXf
from sdfcsg.program import atoms
from sdfcsg.program.nodes import cached
from sdfcsg.tracer import trace, visibility

from .csg_shape import BOUNDS_PAD, lookup_body, proxies_in, shape_index

#: Restarts of a primary ray past a stop with no solid behind it (a graze within the hit tolerance,
#: a zero set without interior): the ray sees what lies behind instead of the background
#: (``trace.sphere_trace``'s ``retries``).
RETRIES = 16
#: Frames of at most this many atoms (sdfcsg.program.atoms) unroll the attached pixel-normal and AO taps
#: in recordings: faster kernels (about 11 ms a step at 64 atoms, 512^2), a longer compile.
UNROLL_ATOMS = 64
#: ... and of at most this many atoms whose parameters carry gradients: each unrolled tap holds
#: their parameter derivatives, and the backward kernel's compile grows faster than its size.
#: First one-pass step (cold kernel cache; 32^2, compile-bound) with gradients on every centre,
#: unrolled -> batched: 15.0 -> 4.4 s at 32 atoms, 49.8 -> 12.7 s at 64; the steps (512^2) 4.5 and
#: ~8 ms slower. At 16 atoms unrolled steps are 13 ms faster for 3.9 s more compile.
UNROLL_GRAD_ATOMS = 16
#: Bodies with at most this many atoms carrying gradients skip derivative work on lanes that are
#: provably far from all of them (their boxes are tested per lane); more: every lane does it.
#: (N=64 one-pass step, 16 of 64 centres with gradients: 47 ms with the boxes, 53-62 without; 32
#: of 64: 58 with, 54 without.)
GRAD_BOXES = 16
#: ... unless their boxes (clipped to the body's) fill more than this fraction of the body's box.
GRAD_BOXES_FILL = 0.5
#: Lanes whose pixel-normal taps (offset sqrt(3) h) can see an atom with gradients lie within this
#: many h of its bound (twice the offset for the tap values, with slack for SDFs that are not quite
#: 1-Lipschitz).
NORMAL_REACH = 8.0

#: Extent of an unbounded box side in _diagonal (the reach of soft shadows of half-spaces).
UNBOUNDED_DIAGONAL = 1e5
#: Bodies must span at least this many float32 ulps of their coordinates (see _precision_floors).
PRECISION_CELLS = 256

#: AOV name -> channel names.
AOV_CHANNELS = {"depth": ("depth",), "normal": ("normal.X", "normal.Y", "normal.Z"), "mask": ("mask",),
                "albedo": ("albedo.R", "albedo.G", "albedo.B"), "ao": ("ao",)}


# ---------------------------------------------------------------------------------------------
# Property parsing (errors name the property)
# ---------------------------------------------------------------------------------------------

#: Largest march step counts (``max_steps``, ``shadow_max_steps``): loop counters are 32-bit and
#: a ray never needs more (a march that does not converge in this many steps is a graze).
MAX_STEPS = 2**16
#: Largest ``ao_samples``: the taps are unrolled into the kernels.
MAX_AO_SAMPLES = 64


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


def _bodies_prop(props):
    text = props.get("bodies", "")
    out = []
    for item in filter(None, (s.strip() for s in text.split(","))):
        shape_id, sep, key = item.partition("=")
        if not sep or not shape_id or not key:
            raise ValueError(f"bodies: expected 'shape_id=key' pairs, got {item!r}")
        out.append((shape_id, key, lookup_body(key)))
    return out


def _wavefront_size(scene):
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


def _structure(node) -> tuple:
    """Node types and child counts in walk order: what the traced kernels depend on."""
    return tuple((n.type_name, len(n.children), getattr(n, "smooth", False)) for n in node.walk())


def _is_environment(emitter) -> bool:
    """Infinite and not a delta (constant, envmap): lights every surface, attenuated by AO."""
    f = emitter.flags()
    return mi.has_flag(f, mi.EmitterFlags.Infinite) and not mi.has_flag(f, mi.EmitterFlags.Delta)


def _diagonal(lo, hi) -> float:
    """Length of the box's diagonal, unbounded extents taken as :data:`UNBOUNDED_DIAGONAL`."""
    ext = np.asarray(hi, dtype=np.float64) - np.asarray(lo, dtype=np.float64)
    return float(np.linalg.norm(np.clip(np.where(np.isfinite(ext), ext, UNBOUNDED_DIAGONAL), 0.0, None)))


def _enters(o, d, lo, hi, t_max):
    """Lanes whose ray ``o + t d`` enters the box ``[lo, hi]`` at some ``0 <= t <= t_max``."""
    tn, tf = trace.ray_box(o, d, lo, hi)
    return (tn <= tf) & (tf >= 0.0) & (tn <= t_max)


#: id(integrator) -> its prepared frame (see SphereTracer.prepare_frame). Kept off the integrator's
#: attributes: dr.freeze traverses those on every call of a frozen frame, and the frame's inputs
#: are passed to it explicitly (SphereTracer.frame_state).
_FRAMES: dict = {}
_FLOORS: dict = {}  # id(integrator) -> the frame's length floors (see SphereTracer._precision_floors)
_CAMERAS: dict = {}  # id(integrator) -> its sensor's position, while the sensor's transform is the same
#: id(integrator) -> (bounds key, opaque box) of the bodies' union box in its last prepared frame.
_UNION_BOXES: dict = {}
#: AttachedSDF -> (bounds key, box variables) of its atoms with gradients (weak: ids are reused).
_GRAD_BOXES = weakref.WeakKeyDictionary()
#: integrator -> [body, parameter key, the variable mi.traverse was handed, its indices then].
_TRAVERSED = weakref.WeakKeyDictionary()


class SphereTracer(mi.ad.integrators.common.ADIntegrator):
    __doc__ = __doc__

    @property
    def _frame(self):
        return _FRAMES.get(id(self))

    @_frame.setter
    def _frame(self, value):
        if value is None:
            _FRAMES.pop(id(self), None)
        else:
            _FRAMES[id(self)] = value

    def __init__(self, props):
        super().__init__(props)
        self.max_steps = _int_prop(props, "max_steps", 256, maximum=MAX_STEPS)
        # The lengths below are floored per frame by the float32 resolution of the scene's
        # coordinates (see _precision_floors); these are the values asked for.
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
        self._frame = None  # per-frame values (boxes, evaluators), see prepare_frame()
        _FLOORS.pop(id(self), None)  # (of a dead integrator with the same id)
        _CAMERAS.pop(id(self), None)
        self._reach = {}  # id(PrunedSDF) -> cutoff of the AO/shadow evaluations
        self._pix = None  # during a differentiable sample(): normal stencil width / distance
        self._lanes_tiled = False  # whether sample_rays generated the lanes in 4x4 tiles
        self._derivative_only = False  # inside Mitsuba's render_backward / render_forward

    # -- lengths floored by the float32 resolution of the frame ---------------------------------
    def _length(self, name):
        floor = _FLOORS.get(id(self))
        return max(self._lengths[name], floor[name]) if floor is not None else self._lengths[name]

    eps = property(lambda self: self._length("eps"))
    min_step = property(lambda self: self._length("min_step"))
    normal_eps = property(lambda self: self._length("normal_eps"))
    shadow_bias = property(lambda self: self._length("shadow_bias"))

    def _precision_floors(self, scene, union_bounds):
        """Floors of the hit tolerance, steps, normal stencil and shadow offset for this frame:
        far from the world origin float32 coordinates are coarse (ulp 0.008 at 1e5), and a tolerance
        or stencil below a few ulps of them never converges or gives zero normals (a unit sphere
        at 1e5 lost a fifth of its pixels, at 1e6 all). Raises ValueError for bodies too small for
        float32 where they are. Scenes within ~100 units of the origin are not affected."""
        if union_bounds is None:
            return None
        lo, hi = union_bounds
        fin = np.isfinite(lo) & np.isfinite(hi)
        sensors = scene.sensors()
        cam = self._camera_position(sensors[0]) if sensors else np.zeros(3)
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

    def _camera_position(self, sensor) -> np.ndarray:
        # Reading the sensor's (unevaluated) transform costs a kernel: once per transform, not
        # per frame (kept until its variables change, see sdfcsg.program.nodes.cached).
        m = sensor.world_transform().matrix
        return cached(_CAMERAS, id(self), (m,),
                      lambda: np.array(m, dtype=np.float64).reshape(4, 4)[:3, 3].copy())

    # -- Mitsuba object protocol ----------------------------------------------------------------
    def aov_names(self):
        return [c for a in self.aovs for c in AOV_CHANNELS[a]]

    def traverse(self, callback):
        # The live Dr.Jit variables of the node: SceneParameters assigns into them in place.
        handed = _TRAVERSED[self] = []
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
        for entry in _TRAVERSED.get(self, ()):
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
                f"eps={self.eps}, aovs={self.aovs}]")

    # -- scene binding ---------------------------------------------------------------------------
    def _bind(self, scene):
        """[(node, proxy registry index)] of the bodies in ``scene``."""
        if self._frame is not None:
            return self._frame["bodies"]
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

    # -- per-frame state ---------------------------------------------------------------------------
    def prepare_frame(self, scene):
        """Compute what a frame reads from parameter values (bounds, pruning boxes) outside the
        kernels, so that a frozen render (``sdfcsg.frozen.render_frame``) replays without Python."""
        self._frame = None
        bodies = self._bind(scene)
        fast = [self._fast_body(body) for body, _ in bodies]
        union_box = union_bounds = None
        if bodies:
            los, his = zip(*[q["bounds"] for q in fast])
            union_bounds = (np.min(los, axis=0) - BOUNDS_PAD, np.max(his, axis=0) + BOUNDS_PAD)
            # The same variables while the box is the same (an unchanged body, camera moves).
            # (Kept off the integrator's attributes, which dr.freeze traverses, as _FRAMES.)
            key = (union_bounds[0].tobytes(), union_bounds[1].tobytes())
            held = _UNION_BOXES.get(id(self))
            if held is None or held[0] != key:
                held = _UNION_BOXES[id(self)] = (key, trace.box_param(*union_bounds))
            union_box = held[1]
        floors = self._precision_floors(scene, union_bounds)
        if floors is None:
            _FLOORS.pop(id(self), None)
        else:
            _FLOORS[id(self)] = floors
        ids = {pid for _, pid in bodies}
        only_proxies = all(shape_index(sh) in ids for sh in scene.shapes())
        for q in fast:
            q["grad_boxes"] = self._grad_boxes(q) if q["grad"] else None
        self._frame = {"bodies": bodies, "fast": fast, "union_box": union_box, "union_bounds": union_bounds,
                       "only_proxies": only_proxies,
                       "image": _wavefront_size(scene)}
        return self._frame

    def frame_state(self) -> list:
        """The Dr.Jit variables a prepared frame reads (the inputs of a frozen render)."""
        out = list(self._frame["union_box"] or ())
        for (body, _), q in zip(self._frame["bodies"], self._frame["fast"]):
            out += body.param_values() + list(q["box"]) + q["vars"]
            for b in q["grad_boxes"] or ():
                out += list(b)
        return out

    def _grad_boxes(self, q):
        """Opaque ``(lo, hi, alpha, beta)`` bounds (:func:`sdfcsg.program.accel.atom_bounds`) of the atoms of
        frame body ``q`` with a parameter that carries gradients, or None (too many of them, or one
        without a bound): derivative work can skip lanes that are provably far from all of them
        (:func:`sdfcsg.tracer.visibility.near_boxes`)."""
        from sdfcsg.program import accel

        att = self.attached_sdf(q)
        want = att.param_atoms()
        if not want or len(want) > GRAD_BOXES:
            return None
        body = q["body"]
        every = body.subtree_memo("atom_bounds", lambda: accel.atom_bounds(body), body.param_values())
        bounds = []
        for i in want:
            b = every[i]
            if b is None or not np.all(np.isfinite(b[0])) or not np.all(np.isfinite(b[1])) or b[2] <= 0:
                return None
            bounds.append(b)
        # Boxes that fill most of the body's own skip little and cost their tests (a subtracted
        # part's box is the kept part's): then every lane does the work.
        lo, hi = q["bounds"]
        whole = float(np.prod(np.maximum(hi - lo, 0.0)))
        if whole > 0 and sum(float(np.prod(np.maximum(np.minimum(b[1], hi) - np.maximum(b[0], lo), 0.0)))
                             for b in bounds) > GRAD_BOXES_FILL * whole:
            return None
        # The same variables while the bounds are (re-renders, steps that do not move them).
        key = tuple((lo.tobytes(), hi.tobytes(), float(a), float(beta)) for lo, hi, a, beta in bounds)
        held = _GRAD_BOXES.get(att)
        if held is None or held[0] != key or dr.flag(dr.JitFlag.FreezingScope):
            out = []
            for lo, hi, a, beta in bounds:
                lo32, hi32 = accel.padded_f32(lo, hi)
                v = (mi.Point3f(*lo32.tolist()), mi.Point3f(*hi32.tolist()), dr.opaque(mi.Float, float(a)),
                     dr.opaque(mi.Float, float(beta)))
                dr.make_opaque(v[0], v[1])
                out.append(v)
            held = (key, out)
            if not dr.flag(dr.JitFlag.FreezingScope):  # variables made in a recording are its own
                _GRAD_BOXES[att] = held
        return held[1]

    def frame_key(self) -> tuple:
        """Hashable structure of the prepared frame (bodies and the settings baked into kernels): a
        frozen render re-traces when it changes."""
        settings = (self.max_steps, self.eps, self.min_step, self.normal_eps, self.ao_samples, self.ao_step,
                    self.ao_strength, self.shadow_softness, self.shadow_max_steps, self.shadow_bias,
                    tuple(self.background or ()), tuple(self.aovs), self.prune, self.shading, self.cast,
                    self._frame["image"])
        return settings + tuple((id(body), _structure(body)) for body, _ in self._frame["bodies"])

    def _fast_body(self, body):
        # Bounds and their box are kept with the body while its parameters are the same variables
        # (camera moves, new seeds, re-renders skip the tree walk; edits recompute them).
        values = body.param_values()
        key = body.values_key(values)
        bounds = body.subtree_memo("bounds", body.bounds, values, key)
        lo, hi = np.asarray(bounds[0]), np.asarray(bounds[1])
        box = body.subtree_memo("frame_box", lambda: trace.box_param(lo - BOUNDS_PAD, hi + BOUNDS_PAD), values, key)
        q = {"bounds": (lo, hi), "box": box, "nonempty": bool(np.all(lo <= hi)), "grad": body.grad_enabled(values),
             "body": body}
        q["attached"] = q["grad"]  # per sample() call: only where derivatives are wanted
        if not self.prune:
            q.update(sdf=body.distance, reach=body.distance, reach_cutoff=None, albedo=body.sdf_albedo, vars=[])
            return q
        from sdfcsg.program import accel

        pr = accel.tracing_sdf(body, bounds=bounds, values_key=key)
        # AO taps need f exactly below their height, soft shadows below t / k (t < the diagonal).
        # Fixed when first computed: it is a literal of the kernels, which edits should not change.
        reach = self._reach.get(id(pr))
        if reach is None:
            reach = self._reach[id(pr)] = max(pr.cutoff, self.ao_samples * self.ao_step,
                                              (_diagonal(lo, hi) if q["nonempty"] else 0.0)
                                              / max(self.shadow_softness, 1.0))
        q.update(sdf=pr, reach=lambda p: pr(p, cutoff=reach), reach_cutoff=reach, albedo=pr.sdf_albedo,
                 vars=pr.box_variables())
        return q

    @staticmethod
    def attached_sdf(q):
        """The differentiable evaluator of a frame body ``q`` (``self._frame["fast"][i]``): the
        value of its frame evaluator, derivatives from the atom selected (sdfcsg.program.atoms)."""
        att = q.get("att")
        if att is None:
            att = q["att"] = atoms.attached(q["body"], q["sdf"] if callable(getattr(q["sdf"], "sdf_index", None))
                                            else None)
        return att

    # -- primary rays ----------------------------------------------------------------------------
    def sample_rays(self, scene, sensor, sampler):
        """Mitsuba's primary rays (``ADIntegrator.sample_rays``), generated with the lanes walking
        4x4-pixel tiles (:func:`sdfcsg.tracer.trace.tile_order`), so a SIMD packet holds neighbouring
        rays from the start: the tiled march needs no regrouping kernel and no scatter back (the
        film splats by position, in any lane order). Falls back to Mitsuba's order when the
        sampled size is not a multiple of the tile."""
        self._lanes_tiled = False
        film = sensor.film()
        size = film.crop_size()
        border = film.rfilter().border_size() if film.sample_border() else 0
        w, h = int(size[0]) + 2 * border, int(size[1]) + 2 * border
        spp = sampler.sample_count()
        src = trace.tile_order(w * h * spp, (w, h))
        if src is None:
            return super().sample_rays(scene, sensor, sampler)
        self._lanes_tiled = True
        pixel = src // spp
        y = pixel // w
        pos = mi.Vector2i(mi.Int32(pixel - y * w), mi.Int32(y)) - border + mi.Vector2i(film.crop_offset())
        pos_f = mi.Vector2f(pos) + sampler.next_2d()
        scale = dr.rcp(mi.ScalarVector2f(size))
        uv = dr.fma(pos_f, scale, -mi.ScalarVector2f(film.crop_offset()) * scale)
        aperture = sampler.next_2d() if sensor.needs_aperture_sample() else mi.Vector2f(0.0)
        time = sensor.shutter_open()
        if sensor.shutter_open_time() > 0:
            time += sampler.next_1d() * sensor.shutter_open_time()
        wavelength = sampler.next_1d() if mi.is_spectral else 0.0
        with dr.resume_grad():
            ray, weight = sensor.sample_ray_differential(time=time, sample1=wavelength, sample2=uv,
                                                         sample3=aperture)
        # A box filter splats at the pixel itself (as Mitsuba does: no random offset).
        return ray, weight, (mi.Vector2f(pos) if film.rfilter().is_box_filter() else pos_f)

    # -- differentiable frames -------------------------------------------------------------------
    def render_backward(self, scene, params, grad_in, sensor=0, seed=0, spp=0):
        """Mitsuba's ``render_backward``. Its pass needs the image's derivative, not its value: it
        shades only the lanes a derivative can come from (:meth:`_shading_lanes`)."""
        self._derivative_only = True
        try:
            return super().render_backward(scene, params, grad_in, sensor, seed, spp)
        finally:
            self._derivative_only = False

    def render_forward(self, scene, params, sensor=0, seed=0, spp=0):
        """Mitsuba's ``render_forward``, shading as :meth:`render_backward`."""
        self._derivative_only = True
        try:
            return super().render_forward(scene, params, sensor, seed, spp)
        finally:
            self._derivative_only = False

    def render_attached(self, scene, sensor=0, seed=0, spp=0):
        """The image with its AD graph attached, from one pass (``render_backward``'s pass).

        ``mi.render(scene, params)`` renders the image detached and differentiates a second pass
        with another seed (``seed_grad``), so that the loss gradient and the image derivative use
        independent samples. This is one pass for both: about one frame less per step, at the
        price of that correlation (see ``sdfcsg.frozen.backward_frame``'s ``decorrelate``)."""
        if isinstance(sensor, int):
            sensor = scene.sensors()[sensor]
        film = sensor.film()
        with dr.suspend_grad():
            sampler, spp = self.prepare(sensor, seed, spp, self.aov_names())
            ray, weight, pos = self.sample_rays(scene, sensor, sampler)
            with dr.resume_grad():
                L, valid, aovs, _ = self.sample(mode=dr.ADMode.Backward, scene=scene, sampler=sampler, ray=ray,
                                                active=mi.Bool(True))
                block = film.create_block()
                block.set_coalesce(block.coalesce() and spp >= 4)
                mi.ad.integrators.common.ADIntegrator._splat_to_block(
                    block, film, pos, value=L * weight, weight=1, alpha=dr.select(valid, mi.Float(1), mi.Float(0)),
                    aovs=aovs, wavelengths=ray.wavelengths)
                film.put_block(block)
                return film.develop()

    # -- primal frames ---------------------------------------------------------------------------
    def render(self, scene, sensor=0, seed=0, spp=0, develop=True, evaluate=True):
        """Mitsuba's ``ADIntegrator.render``; one sample per pixel of a box-filtered ``hdrfilm`` on
        tiled lanes (the usual case here) is written into the image block directly (one scatter
        of all channels, every pixel exactly once) instead of ``ImageBlock.put``'s filter weights
        and atomic adds: the same values, about 1 ms less per 512^2 frame. Other films, filters
        and sample counts go through ``ImageBlock.put``."""
        if not develop:
            raise ValueError("develop: must be true for this integrator (an AD integrator)")
        if isinstance(sensor, int):
            sensor = scene.sensors()[sensor]
        film = sensor.film()
        keep = self._frame.get("keep") if self._frame is not None else None
        with dr.suspend_grad():
            if keep is not None and keep["data"] is None:  # the film is left as it was (_direct_block)
                sampler, spp = self._sampler(sensor, seed, spp)
            else:
                sampler, spp = self.prepare(sensor=sensor, seed=seed, spp=spp, aovs=self.aov_names())
            ray, weight, pos = self.sample_rays(scene, sensor, sampler)
            direct = self._lanes_tiled and spp == 1 and self._direct_film(film)
            if keep is not None and not direct:
                raise ValueError("incremental frame: needs one sample per pixel of a box-filtered hdrfilm "
                                 "without border (sdfcsg.EditView checks this first)")
            if keep is None:
                active = mi.Bool(True)
                L, valid, aovs, _ = self.sample(dr.ADMode.Primal, scene, sampler, ray, active=active)
            else:
                active = self._affected(scene, ray, keep)
                L, valid, aovs = self._sample_affected(scene, sampler, ray, active)
            alpha = dr.select(valid, mi.Float(1), mi.Float(0))
            image = None
            if direct:
                block, image = self._direct_block(film, pos, L * weight, alpha, aovs, keep, active)
            else:
                block = film.create_block()
                block.set_coalesce(block.coalesce() and spp >= 4)
                mi.ad.integrators.common.ADIntegrator._splat_to_block(
                    block, film, pos, value=L * weight, weight=1.0, alpha=alpha, aovs=aovs,
                    wavelengths=ray.wavelengths)
            del sampler, ray, weight, pos, L, valid
            if block is None:  # an incremental frame that only keeps its image (see _direct_block)
                return image
            film.put_block(block)  # (the film holds the frame too, as after Mitsuba's render)
            return film.develop() if image is None else image

    def _sample_affected(self, scene, sampler, ray, active):
        """``sample()`` of an incremental frame's lanes inside a symbolic branch, so that SIMD
        packets without an affected lane skip the straight-line shading code too (~0.6 ms of
        the 512^2 frame at N=64), not only the marches."""
        n_aov = len(self.aov_names())

        def traced():
            L, valid, aovs, _ = self.sample(dr.ADMode.Primal, scene, sampler, ray, active=active)
            return L, valid, list(aovs), self._frame.pop("lane_t")

        def idle():
            return (mi.Color3f(0.0), mi.Bool(False), [mi.Float(0.0) for _ in range(n_aov)],
                    dr.full(mi.Float, dr.inf, dr.width(active)))

        L, valid, aovs, lane_t = dr.if_stmt((), active, traced, idle, label="sdfcsg.affected")
        self._frame["lane_t"] = lane_t
        return L, valid, aovs

    @staticmethod
    def _sampler(sensor, seed, spp):
        """``ADIntegrator.prepare`` without ``film.prepare``: the same seeded sampler (the same
        samples per lane), the film untouched (clearing it costs a memset per channel group when
        a frozen frame records the film's state)."""
        sampler = sensor.sampler().clone()
        if spp != 0:
            sampler.set_sample_count(spp)
        spp = sampler.sample_count()
        sampler.set_samples_per_wavefront(spp)
        film = sensor.film()
        size = film.crop_size()
        if film.sample_border():
            size += 2 * film.rfilter().border_size()
        sampler.seed(seed, dr.prod(size) * spp)
        return sampler, spp

    @staticmethod
    def _direct_film(film) -> bool:
        # An RGB hdrfilm with a box filter and no border: a sample at integer pixel coordinates
        # lands on its pixel with weight 1 (channels R, G, B, [A], W, AOVs).
        return (mi.is_rgb and not mi.is_polarized and str(film).startswith("HDRFilm[")
                and not mi.has_flag(film.flags(), mi.FilmFlags.Special) and film.rfilter().is_box_filter()
                and not film.sample_border())

    def _direct_block(self, film, pos, value, alpha, aovs, keep=None, active=True):
        """The image block of one sample per pixel: ``ImageBlock.put`` of a box filter without its
        weights and atomics. Every pixel of the crop gets exactly one lane (tiled lanes, spp=1),
        so the storage needs no clearing. ``keep``: an incremental frame (see :meth:`_affected`):
        only the ``active`` lanes are written, into copies of the previous frame's block and image;
        with ``keep["data"]`` None it keeps only the image (no block: the film is left as it was).

        Returns the block and, for an RGB(A) film outside incremental frames, the developed
        image too, written by the same kernel: ``film.develop()`` would divide by the weights
        (all 1) in a pass of its own (0.4-0.5 ms at 512^2)."""
        w, h = (int(v) for v in film.crop_size())
        off = mi.ScalarPoint2i(film.crop_offset())
        chans = [value[0], value[1], value[2]]
        if mi.has_flag(film.flags(), mi.FilmFlags.Alpha):
            chans.append(alpha)
        chans += [mi.Float(1.0)] + list(aovs)
        c = len(chans)
        assert c == self.direct_channels(film)
        p = mi.Vector2i(pos) - mi.Vector2i(off)
        data = None
        if keep is None or keep["data"] is not None:
            data = dr.empty(mi.Float, w * h * c) if keep is None else mi.Float(keep["data"])  # (copied on write)
            # One scatter of all channels (interleaved, as the block stores them): separate scatters
            # into one target would each end the kernel.
            dr.scatter(data, ArrayXf(*chans), mi.UInt32(p.y * w + p.x), active)
        image = None
        if self.develops_directly(film):
            shown = chans[:c - 1 - len(aovs)] + list(aovs)  # all but the weight
            image = dr.empty(mi.Float, w * h * len(shown)) if keep is None else mi.Float(keep["image"])
            dr.scatter(image, ArrayXf(*shown), mi.UInt32(p.y * w + p.x), active)
        if keep is not None:
            out = self._frame["keep_out"] = {"data": data, "image": image, "mask": mi.Bool(active),
                                             "t": dr.select(active, self._frame.pop("lane_t"), keep["t"])}
            dr.schedule(out["t"], out["mask"])  # with the block's scatter (not a second trace)
        if image is not None:
            image = mi.TensorXf(image, (h, w, len(shown)))
        if data is None:
            return None, image
        block = mi.ImageBlock(mi.TensorXf(data, (h, w, c)), offset=off, rfilter=film.rfilter(), border=False,
                              normalize=False, coalesce=False)
        return block, image

    @staticmethod
    def develops_directly(film) -> bool:
        """Whether a direct frame's kernel also writes the developed image (an RGB(A) film:
        ``develop()`` only divides by the weights, all 1; other pixel formats convert colours)."""
        return any(f"pixel_format = {pf}," in str(film) for pf in ("rgb", "rgba"))

    def direct_channels(self, film) -> int:
        """Channels of a directly written block (:meth:`_direct_block`): R, G, B, [A], W, AOVs."""
        return 4 + int(mi.has_flag(film.flags(), mi.FilmFlags.Alpha)) + len(self.aov_names())

    def _affected(self, scene, ray, keep):
        """Lanes of an incremental frame that a change inside ``keep["boxes"]`` can reach.

        ``keep["boxes"]``: ``[(lo, hi)]`` holding everything an edit changed (the old and new boxes
        of the changed parts, grown by :meth:`edit_margin`); ``keep["t"]``: each lane's hit distance
        in the previous frame (inf: a miss); ``keep["union"]``: the previous frame's union box,
        ``keep["union_grown"]`` it and this frame's grown by the margin, ``keep["reach_t"]``:
        ``shadow_softness`` times the margin.
        A lane is affected when its primary ray enters a box before that hit, or when the shadow
        ray of that hit toward a delta emitter passes one or leaves the union box elsewhere than
        before (environment light only reaches through AO, which the margin covers). Other lanes
        see the same solid along their rays as before, and keep their values."""
        with dr.suspend_grad():
            o, d = mi.Point3f(dr.detach(ray.o)), mi.Vector3f(dr.detach(ray.d))
            t_prev = mi.Float(keep["t"])
            out = mi.Bool(False)
            # Unused slots are empty boxes (lo > hi), which the slab test alone would not see.
            used = [(lo.x <= hi.x) & (lo.y <= hi.y) & (lo.z <= hi.z) for lo, hi in keep["boxes"]]
            for (lo, hi), ok in zip(keep["boxes"], used):
                out |= ok & _enters(o, d, lo, hi, t_prev)
            if not (self.shading and self.shadow_softness > 0):
                return out
            was_hit = dr.isfinite(t_prev)
            it = dr.zeros(mi.Interaction3f, dr.width(o))
            it.p = dr.fma(d, dr.select(was_hit, t_prev, 0.0), o)
            union = keep.get("union"), self._frame["union_box"]
            for em in scene.emitters():
                if _is_environment(em):
                    continue
                ds, _ = em.sample_direction(it, mi.Point2f(0.5), was_hit)
                for (lo, hi), ok in zip(keep["boxes"], used):
                    out |= ok & was_hit & (ds.pdf > 0) & _enters(it.p, ds.d, lo, hi, ds.dist)
                if None not in union:
                    # The soft-shadow march ends where its ray leaves the bodies' union box: where
                    # an edit moved that exit, the shadow's minimum may come out different, unless
                    # the ray passes no box grown by the margin (then f >= margin on all of it)
                    # and ends before t = k margin in both frames (then k f / t >= 1 throughout).
                    (_, tf_old), (_, tf_new) = (trace.ray_box(it.p, ds.d, lo, hi) for lo, hi in union)
                    near = mi.Bool(False)
                    for lo, hi in keep["union_grown"]:
                        near |= _enters(it.p, ds.d, lo, hi, dr.inf)
                    short = dr.maximum(dr.minimum(tf_old, ds.dist), dr.minimum(tf_new, ds.dist)) <= keep["reach_t"]
                    out |= was_hit & (ds.pdf > 0) & (tf_old != tf_new) & (near | ~short)
            return out

    def edit_margin(self) -> float:
        """How far outside a changed region pixels of a prepared frame can change: the AO taps,
        the soft shadows' reach (``t / k`` up to the bodies' diagonal), the normal stencil and the
        hit tolerance (for :meth:`_affected`)."""
        r = 4.0 * self.normal_eps + 2e-3
        if self.shading:
            reach = self.ao_samples * self.ao_step
            bounds = self._frame["union_bounds"]
            if self.shadow_softness > 0 and bounds is not None:
                reach = max(reach, _diagonal(*bounds) / self.shadow_softness)
            r += reach
        return r

    # -- tracing ---------------------------------------------------------------------------------
    @staticmethod
    def _body_box(body):
        lo, hi = body.bounds()
        return trace.box_param(np.asarray(lo) - BOUNDS_PAD, np.asarray(hi) + BOUNDS_PAD), bool(np.all(lo <= hi))

    def _trace_bodies(self, bodies, o, d, maxt, active):
        """Nearest CSG hit: (hit mask, detached t, index of the body hit, gradient of f there, albedo
        there or None)."""
        t_best = dr.full(mi.Float, dr.inf, dr.width(o))
        which = mi.UInt32(0)
        hit = mi.Bool(False)
        grad = mi.Vector3f(0.0)
        albedo = None
        for i, fast in enumerate(self._frame["fast"]):
            if not fast["nonempty"]:
                continue
            lo, hi = fast["box"]
            tn, tf = trace.ray_box(o, d, lo, hi)
            t0, t1 = dr.maximum(tn, 0.0), dr.minimum(tf, maxt)
            # Surface test, gradient (the shading normal) and albedo from one loop: one SDF copy; run
            # by sphere_trace on its (tiled) lanes.
            with_albedo = self.shading and not fast["attached"]

            def surface(o_, d_, t_, h_, fast=fast, with_albedo=with_albedo):
                if not self.shading:  # no normal wanted: most hits need one probe, not six taps
                    return trace.surface_ahead(fast["sdf"], o_, d_, t_, h_, self.eps, self.normal_eps)
                return trace.surface_loop(fast["sdf"], o_, d_, t_, h_, self.eps, self.normal_eps,
                                          sdf_albedo=fast["albedo"] if with_albedo else None)

            t, _, (h, g, a) = trace.sphere_trace(fast["sdf"], o, d, t0, t1, active & (t0 <= t1),
                                                 max_steps=self.max_steps, eps=self.eps, min_step=self.min_step,
                                                 image_size=None if self._lanes_tiled else self._frame["image"],
                                                 then=surface, by_items=self.cast, retries=RETRIES)
            h &= t < t_best
            t_best = dr.select(h, t, t_best)
            if g is not None:
                grad = dr.select(h, g, grad)
            if a is not None:
                albedo = dr.select(h, mi.Color3f(a), mi.Color3f(0.0) if albedo is None else albedo)
            which = dr.select(h, i, which)
            hit |= h
        self._store(hit, t_best, which, grad, albedo)  # not re-marched by each backward kernel
        return hit, t_best, which, grad, albedo

    def _csg_surface(self, bodies, o, d, t, which, hit, grad=None, hit_albedo=None):
        """Attached (t, p, n, albedo) of the CSG hit of body ``which``, the mask of hits whose shading
        carries derivatives and their derivative-carrying normal."""
        t_att, n, albedo = mi.Float(t), mi.Vector3f(0.0), mi.Color3f(0.0)
        smooth = mi.Bool(False)  # hits whose shading carries derivatives
        deriv = mi.Bool(False)  # hits whose point or normal can carry one
        n_grad = mi.Vector3f(0.0)
        for i, fast in enumerate(self._frame["fast"]):
            sel = hit & (which == i)
            if fast["attached"]:
                # Values from the pruned evaluator (exact at these points, |f| << its cutoff),
                # derivatives from the atom each value belongs to (sdfcsg.program.atoms).
                # Refined, faded implicit step (sdfcsg.tracer.visibility.reattach); rays that only graze
                # an edge within the hit tolerance shade detached (the silhouette term moves them).
                att = self.attached_sdf(fast)
                sdf_a = self._storing(att)  # every attached tap's value stored once
                def f_lanes(p, att=att):
                    g, _, carries = att.evaluate(p, lanes=True)
                    self._store(g)
                    return g, carries
                # Other lanes evaluate at the ray origin, finite and (for a camera outside the
                # body) pruned at the root: 70% of the lanes at N=64, whose results are dropped.
                # ``moving``: the lanes whose hit point can move (its atom has gradients).
                ti, on, moving = visibility.reattach(sdf_a, o, d, dr.select(sel, t, 0.0), active=sel, f_lanes=f_lanes)
                if dr.grad_enabled(o) or dr.grad_enabled(d):
                    moving = mi.Bool(sel)  # a moving camera moves every hit point
                p = dr.fma(d, ti, o)
                if self._pix is not None and "normal" not in self.aovs:
                    # The shading's derivative goes through the pixel-wide normal: no attached taps,
                    # and the value is the tracer's (its surface test's gradient at this point;
                    # without shading it has none).
                    if self.shading:
                        ni = trace.unit(mi.Vector3f(dr.detach(grad)))
                    else:
                        with dr.suspend_grad():
                            ni = trace.normal(fast["sdf"], dr.detach(p), self.normal_eps)
                else:
                    ni = trace.normal(sdf_a, p, self.normal_eps)
                self._store(ti, p, ni)  # primal values the backward kernels would recompute
                need = sel & on  # lanes whose point or normal can carry a derivative
                if self._pix is not None:  # derivative-carrying normal (sdfcsg.tracer.visibility.pixel_normal)
                    h = visibility.pixel_stencil(self._pix, ti, ni, d)
                    self._store(h)
                    if fast["grad_boxes"] is not None:
                        # Its derivative is that of the taps' atoms and of the hit point: none on
                        # lanes whose point is fixed and whose taps (within sqrt(3) h, so of values
                        # within about that) reach no atom with gradients. Those evaluate at the
                        # ray origin (pruned at the root box), as the misses.
                        reach = NORMAL_REACH * dr.maximum(dr.detach(h), self.normal_eps)
                        need &= moving | visibility.near_boxes(dr.detach(p), fast["grad_boxes"], reach)
                        p_n = dr.select(need, p, dr.detach(o))
                        self._store(need, p_n)  # (batched taps gather p_n: one kernel, not three)
                    else:
                        p_n = p
                    ng = visibility.pixel_normal(sdf_a, p_n, h, self.normal_eps, batched=self._batched_taps())
                    n_grad = dr.select(need, ng, n_grad)  # (other lanes: no derivative, any value)
                _, ai = att.sdf_albedo(p)
                self._store(ai)
                ni, ai = dr.select(on, ni, dr.detach(ni)), dr.select(on, ai, dr.detach(ai))
                smooth = dr.select(sel, on, smooth)
                deriv = dr.select(sel, need, deriv)
            else:  # no derivatives wanted: the primal t, detached pruned evaluations
                ti = mi.Float(t)
                if not self.shading:
                    t_att = dr.select(sel, ti, t_att)
                    continue
                p = dr.fma(d, ti, o)
                ni = trace.unit(grad)
                ai = hit_albedo if hit_albedo is not None else fast["albedo"](p)[1]
            t_att = dr.select(sel, ti, t_att)
            n = dr.select(sel, mi.Vector3f(ni), n)
            albedo = dr.select(sel, mi.Color3f(ai), albedo)
        return t_att, dr.fma(d, t_att, o), n, albedo, smooth, n_grad, deriv

    @staticmethod
    def _is_proxy(shape_ptr, proxy_ids):
        rid = dr.reinterpret_array(mi.UInt32, shape_ptr)
        m = mi.Bool(False)
        for pid in proxy_ids:
            m |= rid == pid
        return m

    def _native_hit(self, scene, o, d, maxt, active, proxy_ids):
        """Nearest native intersection, skipping proxies (each can be crossed twice)."""
        if self._frame is not None and self._frame["only_proxies"]:
            return None, mi.Bool(False)  # nothing native to hit: no ray casts at all
        ray = mi.Ray3f(o, d, maxt, 0.0, mi.Color0f())
        si = scene.ray_intersect(ray, active)
        for _ in range(2 * len(proxy_ids)):
            skip = active & si.is_valid() & self._is_proxy(si.shape, proxy_ids)
            r2 = si.spawn_ray(d)
            r2.maxt = dr.maximum(maxt - dr.norm(si.p - o), 0.0)
            si = dr.select(skip, scene.ray_intersect(r2, skip), si)
        valid = active & si.is_valid() & ~self._is_proxy(si.shape, proxy_ids)
        return si, valid

    def _native_surface(self, scene, ray_o, ray_d, maxt, active, proxy_ids):
        if self._frame is not None and self._frame["only_proxies"]:
            z = mi.Vector3f(0.0)
            return trace.Hit(mi.Bool(False), dr.full(mi.Float, dr.inf, dr.width(ray_d)), z, z, mi.Color3f(0.0),
                        mi.Color3f(0.0))
        si, valid = self._native_hit(scene, ray_o, ray_d, maxt, active, proxy_ids)
        with dr.suspend_grad():
            n = si.sh_frame.n
            n = dr.select(dr.dot(n, ray_d) > 0, -n, n)  # two-sided shading
            bsdf = si.bsdf()
            albedo = dr.select(valid, bsdf.eval_diffuse_reflectance(si, valid), 0.0)
            emitted = dr.select(valid, si.emitter(scene).eval(si, valid), 0.0)
            t = dr.select(valid, dr.norm(si.p - ray_o), dr.inf)
        return trace.Hit(valid, t, si.p, n, albedo, emitted)

    def first_hit(self, scene, bodies, o, d, maxt, active):
        """Nearest surface of CSG bodies and native shapes along the rays (CSG part attached)."""
        proxy_ids = [pid for _, pid in bodies]
        native = self._native_surface(scene, o, d, maxt, active, proxy_ids)
        hit, t, which, grad, hit_albedo = self._trace_bodies(bodies, o, d, dr.minimum(maxt, native.t), active)
        hit &= t < native.t
        t_c, p_c, n_c, a_c, smooth, n_grad, deriv = self._csg_surface(bodies, o, d, t, which, hit, grad, hit_albedo)
        # Lanes without a hit get the ray origin: attached evaluations there (shadow and AO
        # derivatives, masked out) are finite and cheap.
        out = trace.Hit(hit | native.valid, dr.select(hit, t_c, native.t),
                   dr.select(hit, p_c, dr.select(native.valid, native.p, o)),
                   dr.select(hit, n_c, native.n), dr.select(hit, a_c, native.albedo),
                   dr.select(hit, 0.0, native.emitted), csg=hit)
        out.smooth = hit & smooth
        out.deriv = hit & deriv
        # Points that stay where they are as parameters change (native surfaces, bodies without
        # gradients): receivers of moving shadows and occlusion.
        moving = mi.Bool(False)
        for i, q in enumerate(self._frame["fast"]):
            if q["attached"]:
                moving |= which == i
        out.fixed = out.valid & ~(hit & moving)
        if self._pix is not None:
            out.n_grad = dr.select(out.smooth, n_grad, dr.detach(out.n))
        return out

    def _batched_taps(self):
        """Whether the attached taps of the pixel normal and AO are batched (one dispatch over
        the atoms) rather than unrolled: outside recordings (Python tracing dominates), and for
        frames of more than UNROLL_ATOMS atoms or more than UNROLL_GRAD_ATOMS atoms with
        gradients, whose unrolled dispatches would dominate the compile (N=256: 148 s to the first
        differentiable step, 36 s batched; N=64 with gradients on every centre: 49.8 s, 12.7 s)."""
        if not dr.flag(dr.JitFlag.FreezingScope):
            return True
        atts = [self.attached_sdf(q) for q in self._frame["fast"]]
        return (sum(len(a.atoms) for a in atts) > UNROLL_ATOMS
                or sum(len(a.param_atoms()) for a in atts) > UNROLL_GRAD_ATOMS)

    def _store(self, *values):
        """In differentiable frames, store these detached values with the primal kernel.

        A backward kernel recomputes every unevaluated value it reads: a weight left so (a shadow
        factor, AO, the silhouette's radiance jump) would be recomputed, marches and all, in
        each backward kernel that reads it."""
        # (Not inside symbolic loops: their values are per iteration, and cannot be stored.)
        if self._frame is not None and self._frame.get("ad") and not dr.flag(dr.JitFlag.SymbolicScope):
            dr.schedule(*values)

    def _storing(self, sdf):
        """``sdf`` whose results are stored as by :meth:`_store` (for attached evaluations)."""
        def f(*args):
            v = sdf(*args)
            self._store(v)
            return v
        return f

    # -- shading ---------------------------------------------------------------------------------
    def _scene_sdf(self, bodies, attached=False):
        """Union of the bodies for AO and shadows, exact below their reach; ``attached``: with
        derivatives (:meth:`attached_sdf`), for the zero-valued AO and shadow terms."""
        fast = self._frame["fast"]

        def f(p, cutoff=None):  # cutoff (per lane): exact only below it, as PrunedSDF
            d = None
            for q in fast:
                if attached:
                    e = self.attached_sdf(q)(p, q["reach_cutoff"] if cutoff is None or not self.prune else cutoff)
                else:
                    e = q["reach"](p) if cutoff is None or not self.prune else q["sdf"](p, cutoff)
                d = e if d is None else dr.minimum(d, e)
            return d
        return f

    def _union_box(self, bodies):
        if self._frame is not None and self._frame["union_box"] is not None:
            return self._frame["union_box"]
        los, his = zip(*[b.bounds() for b, _ in bodies])
        lo, hi = np.min(los, axis=0) - BOUNDS_PAD, np.max(his, axis=0) + BOUNDS_PAD
        return trace.box_param(lo, hi)

    def _visibility(self, scene, bodies, sdf, p, n, wo, dist, active):
        """Fraction of light arriving from direction ``wo`` at distance ``dist`` (soft SDF x native),
        and the soft march's raw minimum and its step (None without SDF shadows)."""
        o = dr.fma(n, self.shadow_bias, p)
        proxy_ids = [pid for _, pid in bodies]
        _, blocked = self._native_hit(scene, o, wo, dist * (1.0 - 1e-4), active, proxy_ids)
        vis = dr.select(blocked, 0.0, 1.0)
        argmin = None
        if bodies and self.shadow_softness > 0:
            _, t1 = self._shadow_segment(bodies, p, n, wo, dist)
            soft, res, t_arg = trace.soft_shadow(sdf, o, wo, self.shadow_bias, t1, active & ~blocked,
                                                 k=self.shadow_softness, max_steps=self.shadow_max_steps, cutoff=True,
                                                 min_step=max(self.min_step, 1e-3), return_argmin=True)
            vis *= soft
            argmin = (res, t_arg)
        return vis, argmin

    def _shadow_segment(self, bodies, p, n, wo, dist):
        """Origin and end of the soft-shadow march from ``p`` towards ``wo``: off the surface by the
        bias, up to the light at ``dist`` or out of the bodies' union box."""
        o = dr.fma(n, self.shadow_bias, p)
        lo, hi = self._union_box(bodies)
        _, tf = trace.ray_box(o, wo, lo, hi)
        return o, dr.minimum(tf, dist)

    def _shadow_derivative(self, bodies, hit, wo, argmin, active):
        """Zero-valued term carrying d(soft shadow)/d(parameters, shading point); 0 without AD.

        Re-attaches the primal shadow march's minimum (``argmin``: its raw value and step, from
        :meth:`_visibility`): one attached SDF evaluation per lane, no second march."""
        smooth = getattr(hit, "smooth", None)
        if smooth is None or argmin is None or not any(q["attached"] for q in self._frame["fast"]):
            return mi.Float(0.0)
        # Differentiable CSG hits, and fixed receivers of moving SDF shadows (native surfaces,
        # bodies without gradients).
        smooth = smooth | hit.fixed
        n = hit.n
        n_grad = getattr(hit, "n_grad", None)
        if n_grad is not None:  # the fine normal's motion across a crease band is a spike (see shade)
            n = dr.detach(n) + (n_grad - dr.detach(n_grad))
        o = dr.fma(n, self.shadow_bias, hit.p)
        k = self.shadow_softness
        # Exact below t / k, where the clip passes a derivative.
        sdf_att = self._scene_sdf(bodies, attached=True)
        attached = self._storing(lambda p, t: sdf_att(p, t * (1.0 / k)))
        res, t_arg = argmin
        # The clip passes a derivative where f < t / k at the minimum's point.
        ta = dr.maximum(dr.detach(t_arg), 1e-6)
        idle = self._derivative_lanes(hit, dr.fma(wo, ta, dr.detach(o)), ta * (1.0 / k) + 1e-3)
        att = visibility.shadow_derivative(attached, o, wo, res, t_arg, k=k, idle=idle)
        return dr.select(active & smooth, att - dr.detach(att), 0.0)

    def _ao_derivative(self, sdf, hit, valid):
        """Zero-valued term carrying d(AO)/d(parameters, shading point); 0 without AD."""
        smooth = getattr(hit, "smooth", None)
        if smooth is None or sdf is None or self.ao_samples <= 0 or self.ao_strength <= 0 or not any(
                q["attached"] for q in self._frame["fast"]):
            return mi.Float(0.0)
        n = hit.n
        n_grad = getattr(hit, "n_grad", None)
        if n_grad is not None:  # as the shadow term: the fine normal's motion across a crease is a spike
            n = dr.detach(n) + (n_grad - dr.detach(n_grad))
        sdf_att = self._storing(self._scene_sdf(self._frame["bodies"], attached=True))
        # A tap at height h passes a derivative where f < h: within 2 h of the point.
        p, need = hit.p, mi.Bool(valid)  # (a copy: &= below works in place)
        idle = self._derivative_lanes(hit, hit.p, 2.0 * self.ao_samples * self.ao_step + 1e-3)
        if idle is not None:
            need = need & idle[0]
            p = dr.select(need, p, idle[1])
        att = visibility.ambient_occlusion_attached(sdf_att, p, n, self.ao_samples, self.ao_step, self.ao_strength,
                                                    batched=self._batched_taps())
        # As the shadow term: fixed receivers (native surfaces, bodies without gradients) too.
        return dr.select(need & (smooth | hit.fixed), att - dr.detach(att), 0.0)

    def _derivative_lanes(self, hit, p, reach):
        """``(mask, point)``: the lanes where an attached evaluation at ``p`` that passes a
        derivative only for values below ``reach`` can carry one (the shading point or normal
        moves, or an atom with gradients may be selected there: :func:`sdfcsg.tracer.visibility.near_boxes`),
        and a point outside every body where the others can evaluate (pruned at the root); None
        when that is not known (a body with too many such atoms, or unbounded ones)."""
        deriv = getattr(hit, "deriv", None)
        if deriv is None or self._frame["union_box"] is None:
            return None
        boxes = self._all_grad_boxes()
        if boxes is None:
            return None
        return deriv | visibility.near_boxes(dr.detach(p), boxes, reach), self._frame["union_box"][0] - 1.0

    def _shading_lanes(self, hit, parts, ray):
        """``(mask, boxes)`` for a derivative-only pass (:meth:`shade`), or None (every lane):
        ``mask`` holds the lanes whose radiance can carry a derivative apart from shadows cast on
        them (the point or normal moves, the albedo, AO or shading point's atom may carry a
        gradient, a silhouette band needs the ray's radiance); ``boxes`` the bounds of the atoms
        with gradients, for the shadow rays' test. None when a body has too many such atoms or
        unbounded ones, or the camera moves."""
        if dr.grad_enabled(ray.o) or dr.grad_enabled(ray.d):
            return None
        # The hit's own atom (albedo) within the hit tolerance; AO taps within twice their height.
        r = 1e-3 + self.eps * dr.maximum(dr.detach(hit.t), 1e-3)
        if self.ao_samples > 0 and self.ao_strength > 0:
            r = dr.maximum(r, 2.0 * self.ao_samples * self.ao_step + 1e-3)
        near = self._derivative_lanes(hit, hit.p, r)
        if near is None:
            return None
        mask = near[0]
        for part in parts:
            mask |= part[1]
        return mask, self._all_grad_boxes()

    def _shadow_near(self, bodies, p, n, wo, dist, boxes):
        """Lanes whose soft shadow ray towards ``wo`` can pass a derivative from an atom bounded by
        ``boxes``: only where ``f < t / k`` at its minimum (:func:`visibility.shadow_derivative`)."""
        if not bodies or self.shadow_softness <= 0:
            return mi.Bool(False)
        o, t1 = self._shadow_segment(bodies, p, n, wo, dist)
        return visibility.ray_near_boxes(o, wo, mi.Float(0.0), t1, boxes, t1 * (1.0 / self.shadow_softness) + 1e-3)

    def _all_grad_boxes(self):
        """The atom bounds of every body with gradients in this pass (``q["grad_boxes"]``), or None
        when one of them has none."""
        boxes = []
        for q in self._frame["fast"]:
            if q["attached"]:
                if q["grad_boxes"] is None:
                    return None
                boxes += q["grad_boxes"]
        return boxes

    def _env_radiance(self, scene, direction, active):
        L = mi.Color3f(0.0)
        si = dr.zeros(mi.SurfaceInteraction3f, dr.width(direction))
        si.wi = -direction
        for em in scene.emitters():
            if _is_environment(em):
                L += em.eval(si, active)
        return L

    def shade(self, scene, sampler, bodies, hit, active, lanes=None):
        """Lambert radiance at the hit points, and the AO factor. ``lanes`` (a derivative-only
        pass, :meth:`_shading_lanes`): ``(mask, boxes)``; the AO and shadow marches run only on
        ``mask`` and the lanes whose shadow ray passes near ``boxes``; the others' values are
        not needed (their derivatives are 0)."""
        if not self.shading:
            return mi.Color3f(0.0), mi.Float(1.0)
        valid = active & hit.valid
        sdf = self._scene_sdf(bodies) if bodies else None
        with dr.suspend_grad():
            p_d, n_d = dr.detach(hit.p), dr.detach(hit.n)
            ao = mi.Float(1.0)
            if sdf is not None and self.ao_samples > 0:
                marched = valid if lanes is None else valid & lanes[0]
                ao = dr.select(valid, trace.ambient_occlusion(sdf, p_d, n_d, self.ao_samples, self.ao_step,
                                                              self.ao_strength, loop=True, active=marched), 1.0)
                self._store(ao)
        if any(_is_environment(em) for em in scene.emitters()):  # AO only scales the environment's light
            ao = ao + self._ao_derivative(sdf, hit, valid)
        L = mi.Color3f(hit.emitted)
        it = dr.zeros(mi.Interaction3f, dr.width(p_d))
        it.p = p_d
        for em in scene.emitters():
            f = em.flags()
            if _is_environment(em):
                with dr.suspend_grad():
                    si = dr.zeros(mi.SurfaceInteraction3f, dr.width(p_d))
                    si.wi = -n_d
                    L_env = em.eval(si, valid)
                L += hit.albedo * L_env * ao
                continue
            sample = mi.Point2f(0.5) if mi.has_flag(f, mi.EmitterFlags.Delta) else sampler.next_2d(valid)
            with dr.suspend_grad():
                ds, weight = em.sample_direction(it, sample, valid)
                ok = valid & (ds.pdf > 0)
                # A face turned away from the light gets nothing from it whatever its shadow (below,
                # its visibility only ever multiplies cos = 0): no shadow ray.
                facing = ok & (dr.dot(dr.detach(hit.n), ds.d) > 0)
                if lanes is not None:
                    facing &= lanes[0] | self._shadow_near(bodies, p_d, n_d, ds.d, ds.dist, lanes[1])
                vis, argmin = self._visibility(scene, bodies, sdf, p_d, n_d, ds.d, ds.dist, facing)
                self._store(vis, weight, ok, *(argmin or ()))
            vis = vis + self._shadow_derivative(bodies, hit, ds.d, argmin, facing & (vis > 0))
            cos = dr.maximum(dr.dot(hit.n, ds.d), 0.0)
            n_grad = getattr(hit, "n_grad", None)
            if n_grad is None:  # primal renders: this exact expression (bit-identical images)
                L += dr.select(ok, hit.albedo * (weight * vis) * (cos * dr.inv_pi), 0.0)
                continue
            # Same value; the normal's derivative is the pixel-wide normal's (visibility.pixel_normal).
            cos_g = dr.maximum(dr.dot(n_grad, ds.d), 0.0)
            # A face turned away is black whatever its shadow: count it unshadowed, so that the
            # blend across a crease to it is continuous with the lit side.
            vis_g = dr.detach(dr.select(cos > 0, vis, 1.0))
            lit = vis * dr.detach(cos) + vis_g * (cos_g - dr.detach(cos_g))
            L += dr.select(ok, hit.albedo * weight * (lit * dr.inv_pi), 0.0)
        return L, ao

    def sample(self, mode, scene, sampler, ray, δL=None, state_in=None, active=True, **kwargs):
        prepared_here = self._frame is None  # not prepared by sdfcsg.frozen.render_frame: do it here
        if prepared_here:
            self.prepare_frame(scene)
        try:
            return self._sample(mode, scene, sampler, ray, mi.Bool(active))
        finally:
            if prepared_here:
                self._frame = None
            # Nothing of this frame stays on the integrator: dr.freeze compares its attributes
            # between calls, and a leftover would make the next frame record again.
            self._pix = None
            self._lanes_tiled = False

    def _sample(self, mode, scene, sampler, ray, active):
        bodies = self._bind(scene)
        o, d = mi.Point3f(ray.o), mi.Vector3f(ray.d)
        self._pix = None
        # A primal pass (mi.render's image, also with grad-enabled parameters, which a frame prepared
        # outside mi.render sees) takes the detached path: plain normals, no stored AD values.
        for q in self._frame["fast"]:
            q["attached"] = q["grad"] and mode != dr.ADMode.Primal
        self._frame["ad"] = any(q["attached"] for q in self._frame["fast"])
        if self._frame["ad"] and getattr(ray, "has_differentials", False):
            self._pix = visibility.NORMAL_PX * visibility.pixel_width(
                dr.detach(d), mi.Vector3f(dr.detach(ray.d_x)), mi.Vector3f(dr.detach(ray.d_y)))
        hit = self.first_hit(scene, bodies, o, d, mi.Float(ray.maxt), active)
        self._pix = None
        if self._frame.get("keep") is not None:  # an incremental frame keeps the hit distances
            self._frame["lane_t"] = dr.select(hit.valid, dr.detach(hit.t), dr.inf)
        t_first = dr.select(hit.valid, dr.detach(hit.t), dr.inf)
        parts, lanes = None, None
        if self._frame["ad"]:
            # Visibility derivatives at silhouettes (zero-valued; see sdfcsg.tracer.visibility): the
            # near misses first, so that a derivative-only pass knows which rays need shading.
            parts = visibility.silhouette_bands(self, bodies, ray, t_first, active)
            if self._derivative_only and mode != dr.ADMode.Primal:
                lanes = self._shading_lanes(hit, parts, ray)
        L, ao = self.shade(scene, sampler, bodies, hit, active, lanes=lanes)
        if self.background is not None:
            miss = mi.Color3f(*self.background)
        else:
            with dr.suspend_grad():
                miss = self._env_radiance(scene, d, active)
        L = dr.select(hit.valid, L, miss)
        dmask = mi.Float(0.0)
        if parts is not None:
            dL, dmask = visibility.silhouette_apply(self, scene, sampler, bodies, parts, t_first, L)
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
