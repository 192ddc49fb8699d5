"""Sphere tracing as pure Dr.Jit functions: the march, its ray helpers, the first-hit query.

Nothing here knows about Mitsuba scene objects: an ``sdf`` is an
:class:`sdfcsg.program.program.SDFProgram` (a body compiled for kernels, possibly pruned) or any
callable mapping a Dr.Jit ``Array3f`` of points to a ``Float`` of signed distances (e.g.
``node.distance``); rays are given as origin/direction arrays. :func:`first_hit` is the ray
query a shape needs (a future native Mitsuba shape's ``ray_intersect`` can call it directly).

Tracing runs detached (``dr.suspend_grad``) in symbolic loops, so its memory does not grow with the
step count; :func:`reattach` then re-introduces the dependence of the hit distance on the SDF
parameters with one implicit-function (Newton) step. The surface tests and shading terms live in
:mod:`sdfcsg.tracer.surface` and are re-exported here.
"""
from __future__ import annotations

import drjit as dr
import numpy as np

from ..backend import Array3f, Bool, Float, UInt32
from ..program.fastmath import fclip, fmax, fmin
from .surface import (  # noqa: F401  (re-exported)
    _TETRA,
    AHEAD,
    _ahead_depth,
    _probe_loop,
    ambient_occlusion,
    gradient,
    is_surface,
    normal,
    penumbra,
    reattach,
    soft_shadow,
    surface_ahead,
    surface_loop,
    tap_loop,
    tetra,
    unit,
)

#: Bounds beyond this are treated as infinite (float32 range; scenes far from the origin are
#: traced with the float32 resolution there, see the sdfcsg integrator's precision floors).
BIG = 1e30


class Hit:
    """Nearest surface along a ray batch: a few arrays, no Mitsuba interaction record."""

    def __init__(self, valid, t, p, n, albedo, emitted, csg=False):
        self.valid, self.t, self.p, self.n, self.albedo, self.emitted = valid, t, p, n, albedo, emitted
        self.csg = csg  # mask: the hit is on a CSG body


def box_param(lo, hi) -> tuple[Array3f, Array3f]:
    """Opaque Dr.Jit corners of a (possibly infinite) numpy AABB, clipped to +-BIG.

    Opaque so that a moving body changes variables, not kernels.
    """
    lo = np.clip(np.asarray(lo, dtype=np.float64), -BIG, BIG)
    hi = np.clip(np.asarray(hi, dtype=np.float64), -BIG, BIG)
    a, b = Array3f(*lo.tolist()), Array3f(*hi.tolist())
    dr.make_opaque(a, b)
    return a, b


def ray_box(o, d, lo, hi):
    """Slab test: (t_near, t_far) of the ray o + t d against the box [lo, hi]; empty when t_near > t_far."""
    inv = dr.rcp(d)  # +-inf for axis-parallel rays; the min/max below handle them
    t0 = (lo - o) * inv
    t1 = (hi - o) * inv
    tn = dr.minimum(t0, t1)
    tf = dr.maximum(t0, t1)
    # 0 * inf = NaN when the origin lies on a slab plane: treat such axes as unconstrained.
    tn = dr.select(dr.isnan(tn), -dr.inf, tn)
    tf = dr.select(dr.isnan(tf), dr.inf, tf)
    t_near = dr.maximum(dr.maximum(tn.x, tn.y), tn.z)
    t_far = dr.minimum(dr.minimum(tf.x, tf.y), tf.z)
    return t_near, t_far


#: Largest over-relaxation factor of :func:`sphere_trace` (after Keinert et al. 2014, "Enhanced
#: Sphere Tracing").
OMEGA = 1.8
#: Fraction of the longest covered step (``2 f / (1 + c)``) that an over-relaxed step takes.
RELAX_SAFETY = 0.95


def sphere_trace(sdf, o, d, t_min, t_max, active=True, *, max_steps=256, eps=1e-4, min_step=1e-4, omega=None,
                 return_steps=False, image_size=None, then=None, by_items=True, retries=0):
    """March o + t d from ``t_min`` to ``t_max``; returns detached (t, hit) (and the step count per
    lane with ``return_steps``).

    A lane stops with a hit when ``f < eps * max(t, 1e-3)`` (relative precision, so far surfaces
    cost no more steps than near ones), with a miss past ``t_max`` or after ``max_steps``.
    Steps are at least ``min_step`` so grazing rays make progress.

    Over-relaxed (``omega`` > 1, default :data:`OMEGA`): steps are ``w f`` with
    ``w = RELAX_SAFETY * 2 / (1 + c)`` clipped to ``[1, omega]``, ``c`` the slope of f along the
    ray from the last two points (where f falls linearly, ``2 f / (1 + c)`` is the longest step the
    two empty spheres still cover). The step from ``t_prev`` to ``t`` is accepted when the spheres
    of radius ``f(t_prev)`` and ``f(t)`` cover it (``f(t_prev) + f(t) >= t - t_prev``); otherwise
    the lane goes back to the plain step ``t_prev + f(t_prev)``. So every stretch a lane passes is
    covered by empty spheres (no thin part is tunnelled through), and hits are only accepted at
    covered points. ``sdf`` may return any lower bound of the distance (``sdfcsg.program.accel.PrunedSDF``):
    its spheres are still empty. ``omega=1`` is the plain march.

    ``image_size``: ``(width, height)`` when the lanes are the pixels of an image in row-major
    order (``spp`` consecutive lanes per pixel, as Mitsuba's wavefront lays them out): the march
    then runs on the lanes regrouped into 4x4-pixel tiles, so a SIMD packet holds rays that are
    near each other in space and a pruned SDF (one with ``prunes`` true) skips more (results are
    put back in the original order; any other layout only costs coherence, never correctness).
    ``then``: a callable ``(o, d, t, hit) -> tuple`` of per-lane work on the result (e.g. the
    surface test) run on the same, regrouped lanes; its tuple (``None`` entries allowed) comes
    back last, in the caller's order.

    ``retries``: with ``then`` (whose first entry is then the mask of hits it keeps), a lane whose
    stop ``then`` rejects (a graze within the hit tolerance, a zero set without interior: no
    solid there) marches on from a little way past it, up to ``retries`` times, instead of
    ending as a miss: the ray sees what is behind. One loop around the march and ``then`` (one
    copy of each in the kernel); SIMD packets without a rejected lane leave it after one round.
    The restart is ``RETRY_STEP eps t`` past the stop, so a graze along a face as long as
    ``retries * RETRY_STEP eps t`` is passed. Returns the kept hits' ``t`` and the last round's
    raw hit mask.

    ``by_items``: when ``sdf`` has a ``cast`` method (``sdfcsg.program.accel.PrunedSDF`` of a hard union),
    the first hit is found by marching only the items each ray passes through instead
    (:mod:`sdfcsg.program.cast`: the same hits up to the tolerance, less work in dense bodies); the steps
    it reports are those of its leaf marches. ``omega`` does not apply there (they are plain).
    """
    omega = OMEGA if omega is None else float(omega)
    if not omega >= 1.0:
        raise ValueError(f"omega: expected >= 1, got {omega!r}")
    with dr.suspend_grad():
        o, d = Array3f(dr.detach(o)), Array3f(dr.detach(d))
        t = Float(dr.detach(t_min))
        t_max = Float(dr.detach(t_max))
        active = Bool(active)
        n = max(dr.width(o), dr.width(d), dr.width(t), dr.width(t_max), dr.width(active))
        # Regrouping costs a kernel boundary: only worth it for an SDF whose cost per packet
        # depends on coherence (``PrunedSDF.prunes``).
        tiled = image_size is not None and getattr(sdf, "prunes", False) and not dr.flag(dr.JitFlag.SymbolicScope)
        src = tile_order(n, image_size) if tiled else None
        if src is not None:
            dr.eval(o, d, t, t_max, active)  # one kernel for the inputs, then gathered by the march
            o, d, t, t_max, active = (dr.gather(type(x), x, src) if dr.width(x) == n else x
                                      for x in (o, d, t, t_max, active))
        active &= t <= t_max
        cast = getattr(sdf, "cast", None) if by_items else None

        def march(t, active):
            return _march(sdf, cast, o, d, t, t_max, active, max_steps, eps, min_step, omega)

        if then is not None and retries > 0:
            t, hit, i, tested = _march_retrying(march, then, o, d, t, t_max, active, eps, int(retries))
        else:
            t, hit, i = march(t, active)
            tested = None
        out = (t, hit, i) if return_steps else (t, hit)
    if then is not None:
        out += (tuple(then(o, d, t, hit)) if tested is None else tested,)
    if src is not None:  # back to the caller's lane order
        out = tuple(_unpermute(x, src) for x in out)
    return out


#: Restart of a rejected stop (:func:`sphere_trace`'s ``retries``), in hit tolerances past it.
RETRY_STEP = 4.0


def _march_retrying(march, then, o, d, t, t_max, active, eps, retries):
    """``march`` and ``then`` in a loop: lanes whose stop ``then`` rejects march on from
    ``RETRY_STEP eps t`` past it (see :func:`sphere_trace`). Returns ``(t, hit, steps, then's
    tuple)``, the last round's values of each lane."""
    n = max(dr.width(t), dr.width(o), dr.width(d), dr.width(active))
    # then's output types, from a call on no hit lanes (its results are dropped: none of it reaches a kernel).
    shapes = tuple(then(o, d, t, Bool(False)))
    keep = [i for i, x in enumerate(shapes) if x is not None]
    init = tuple(dr.zeros(type(shapes[i]), n) for i in keep)

    def body(t_start, t_out, hit_out, steps, k, again, *vals):
        t, hit, i = march(t_start, again)
        res = tuple(then(o, d, t, hit))
        rejected = again & hit & ~Bool(res[0])
        t_out = dr.select(again, t, t_out)
        hit_out = dr.select(again, hit, hit_out)
        steps = steps + dr.select(again, i, 0)
        vals = tuple(dr.select(again, type(v)(res[j]), v) for j, v in zip(keep, vals))
        nxt = dr.fma(RETRY_STEP * eps, fmax(t, 1e-3), t)
        again = rejected & (k < retries) & (nxt <= t_max)
        return (dr.select(again, nxt, t_start), t_out, hit_out, steps, k + 1, again) + vals

    # (Every state variable at the lanes' width: a width-1 state would stay width 1.)
    t = Float(t) + dr.zeros(Float, n)
    state = (t, Float(t), dr.zeros(Bool, n), dr.zeros(UInt32, n), dr.zeros(UInt32, n),
             Bool(active) | dr.zeros(Bool, n)) + init
    labels = ("t_start", "t", "hit", "steps", "k", "again") + tuple(f"then_{i}" for i in keep)
    out = dr.while_loop(state, lambda *s: s[5], body, labels=labels, label="sdfcsg.retrying")
    t, hit, steps = out[1], out[2], out[3]
    tested = [None] * len(shapes)
    for j, v in zip(keep, out[6:]):
        tested[j] = v
    return t, hit, steps, tuple(tested)


def _march(sdf, cast, o, d, t, t_max, active, max_steps, eps, min_step, omega):
    """The march of :func:`sphere_trace` from ``t``: detached ``(t, hit, steps)``."""
    active = Bool(active)  # a copy: the loops update it in place, and callers read theirs afterwards
    hit = Bool(False)
    i = UInt32(0)
    res = cast(o, d, t, t_max, active, max_steps=max_steps, eps=eps, min_step=min_step) if cast else None
    if res is not None:
        return res
    if omega == 1.0:
        def cond(t, i, hit, active):
            return active

        def body(t, i, hit, active):
            dist = sdf(dr.fma(d, t, o))
            h = dist < eps * fmax(t, 1e-3)
            hit |= active & h
            t = dr.select(active & ~h, t + fmax(dist, min_step), t)
            i += 1
            active &= ~h & (t <= t_max) & (i < max_steps)
            return t, i, hit, active

        t, i, hit, active = dr.while_loop((t, i, hit, active), cond, body, labels=("t", "i", "hit", "active"),
                                          label="sdfcsg.sphere_trace")
        return t, hit, i
    # State: the previous covered point t_prev, its distance f_prev, and whether the step to t
    # was a plain one (covered by f_prev alone, no check needed). The first point is covered
    # (f_prev = inf).
    t_prev, f_prev = Float(t), dr.full(Float, dr.inf, dr.width(t))
    plain = Bool(True)

    def cond(t, i, hit, active, t_prev, f_prev, plain):
        return active

    def body(t, i, hit, active, t_prev, f_prev, plain):
        dist = sdf(dr.fma(d, t, o))
        step = t - t_prev
        ok = plain | (f_prev + dist >= step)
        h = ok & (dist < eps * fmax(t, 1e-3))
        hit |= active & h
        go = active & ~h
        # The largest covered step where f falls linearly with slope c along the ray is
        # 2 f / (1 + c); c from the last two points (f = distance with slope <= 1).
        c = fclip((f_prev - dist) / fmax(step, 1e-20), 0.0, 1.0)
        w_new = fclip(RELAX_SAFETY * 2.0 / (1.0 + c), 1.0, omega)
        # Past t_max only where the plain step gets there (an over-relaxed step that would
        # leave stops at t_max, so the stretch before it is still checked).
        t_plain = t + fmax(dist, min_step)
        t_relax = dr.select(t_plain > t_max, t_plain, fmin(t + fmax(w_new * dist, min_step), t_max))
        t_new = dr.select(ok, t_relax, t_prev + fmax(f_prev, min_step))
        t_prev = dr.select(go & ok, t, t_prev)
        f_prev = dr.select(go & ok, dist, f_prev)
        plain = dr.select(ok, (w_new == 1.0) | (t_plain > t_max), True)
        t = dr.select(go, t_new, t)
        i += 1
        active &= ~h & (t <= t_max) & (i < max_steps)
        return t, i, hit, active, t_prev, f_prev, plain

    t, i, hit, active, _, _, _ = dr.while_loop(
        (t, i, hit, active, t_prev, f_prev, plain), cond, body,
        labels=("t", "i", "hit", "active", "t_prev", "f_prev", "plain"), label="sdfcsg.sphere_trace")
    return t, hit, i


#: Pixels per tile side of :func:`tile_order`.
TILE = 4


def tile_order(n, image_size, tile=TILE):
    """``UInt32`` permutation of ``n`` lanes: lane ``j`` of the tiled order reads lane ``src[j]``
    of a row-major image of ``image_size`` pixels with ``spp = n / (w h)`` consecutive lanes per
    pixel, so that consecutive lanes walk ``tile x tile`` pixel tiles. None when the lane count
    or the size does not fit (then the caller keeps its order)."""
    w, h = (int(x) for x in image_size)
    spp = n // max(w * h, 1)
    if w < 1 or h < 1 or spp < 1 or w * h * spp != n or w % tile or h % tile:
        return None
    j = dr.arange(UInt32, n)
    band = tile * w * spp  # lanes of one row of tiles
    b = j // band
    r = j - b * band
    k = r // (tile * tile * spp)  # tile within the band
    q = r - k * (tile * tile * spp)
    iy = q // (tile * spp)
    rest = q - iy * (tile * spp)
    ix = rest // spp
    s = rest - ix * spp
    return ((b * tile + iy) * w + k * tile + ix) * spp + s


def _unpermute(x, src):
    if x is None:
        return None
    if isinstance(x, tuple):
        return tuple(_unpermute(y, src) for y in x)
    out = dr.empty(type(x), dr.width(src))
    dr.scatter(out, x, src)
    return out


#: Restarts of a ray past a stop with no solid behind it (:func:`first_hit`'s default ``retries``).
RETRIES = 16


def first_hit(program, o, d, t_min, t_max, active=True, *, max_steps=256, eps=1e-4, min_step=1e-4, h=1e-3,
              retries=RETRIES, image_size=None, by_items=True):
    """Detached ``(t, hit)``: the first surface of ``program`` (an
    :class:`sdfcsg.program.program.SDFProgram` or an SDF callable) along the rays ``o + t d``,
    ``t`` in ``[t_min, t_max]``: :func:`sphere_trace` with the hit test of :func:`surface_ahead`
    (solid behind the stop), marching on past up to ``retries`` rejected stops. ``t`` is the
    hit distance where ``hit``. The other arguments are :func:`sphere_trace`'s (``h``: the
    gradient step of the hit test)."""
    def then(o_, d_, t_, h_):
        return surface_ahead(program, o_, d_, t_, h_, eps, h)

    t, _, (hit, _, _) = sphere_trace(program, o, d, t_min, t_max, active, max_steps=max_steps, eps=eps,
                                     min_step=min_step, image_size=image_size, then=then, by_items=by_items,
                                     retries=retries)
    return t, hit
