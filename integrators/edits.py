"""Incremental frames of the ``sdfcsg`` integrator (for :class:`sdfcsg.incremental.EditView`):
which lanes an edit can reach, and ``sample()`` of only those."""

from __future__ import annotations

from dataclasses import dataclass

import drjit as dr
import mitsuba as mi

from sdfcsg.tracer import trace

from .frame import diagonal
from .shading import is_environment


@dataclass(eq=False)
class EditInput:
    """What an incremental frame keeps from the previous one (see :func:`affected`)."""

    data: object  #: the previous block's storage, or None (only the image is kept)
    image: object  #: the previous developed image, or None
    t: object  #: each lane's hit distance in the previous frame (inf: a miss)
    boxes: list  #: [(lo, hi)] holding everything the edit changed (grown by edit_margin)
    union: object  #: the previous frame's union box
    union_grown: list | None  #: it and this frame's, grown by the margin
    reach_t: object  #: shadow_softness times the margin


@dataclass(eq=False)
class EditOutput:
    """An incremental frame's block storage, image, lanes traced and hit distances."""

    data: object
    image: object
    mask: object
    t: object


def enters(o, d, lo, hi, t_max):
    """Lanes whose ray ``o + t d`` enters the box ``[lo, hi]`` at some ``0 <= t <= t_max``."""
    tn, tf = trace.ray_box(o, d, lo, hi)
    return (tn <= tf) & (tf >= 0.0) & (tn <= t_max)


def edit_margin(integ, frame) -> float:
    """How far outside a changed region pixels of a prepared frame can change: the AO taps,
    the soft shadows' reach (``t / k`` up to the bodies' diagonal), the normal stencil and the
    hit tolerance (for :func:`affected`)."""
    r = 4.0 * integ.normal_eps + 2e-3
    if integ.shading:
        reach = integ.ao_samples * integ.ao_step
        bounds = frame.union_bounds
        if integ.shadow_softness > 0 and bounds is not None:
            reach = max(reach, diagonal(*bounds) / integ.shadow_softness)
        r += reach
    return r


def affected(integ, frame, scene, ray, keep: EditInput):
    """Lanes of an incremental frame that a change inside ``keep.boxes`` can reach.

    A lane is affected when its primary ray enters a box before its previous hit, or when the
    shadow ray of that hit toward a delta emitter passes one or leaves the union box elsewhere
    than before (environment light only reaches through AO, which the margin covers). Other lanes
    see the same solid along their rays as before, and keep their values."""
    with dr.suspend_grad():
        o, d = mi.Point3f(dr.detach(ray.o)), mi.Vector3f(dr.detach(ray.d))
        t_prev = mi.Float(keep.t)
        out = mi.Bool(False)
        # Unused slots are empty boxes (lo > hi), which the slab test alone would not see.
        used = [(lo.x <= hi.x) & (lo.y <= hi.y) & (lo.z <= hi.z) for lo, hi in keep.boxes]
        for (lo, hi), ok in zip(keep.boxes, used):
            out |= ok & enters(o, d, lo, hi, t_prev)
        if not (integ.shading and integ.shadow_softness > 0):
            return out
        was_hit = dr.isfinite(t_prev)
        it = dr.zeros(mi.Interaction3f, dr.width(o))
        it.p = dr.fma(d, dr.select(was_hit, t_prev, 0.0), o)
        union = keep.union, frame.union_box
        for em in scene.emitters():
            if is_environment(em):
                continue
            ds, _ = em.sample_direction(it, mi.Point2f(0.5), was_hit)
            for (lo, hi), ok in zip(keep.boxes, used):
                out |= ok & was_hit & (ds.pdf > 0) & enters(it.p, ds.d, lo, hi, ds.dist)
            if None not in union:
                # The soft-shadow march ends where its ray leaves the bodies' union box: where
                # an edit moved that exit, the shadow's minimum may come out different, unless
                # the ray passes no box grown by the margin (then f >= margin on all of it)
                # and ends before t = k margin in both frames (then k f / t >= 1 throughout).
                (_, tf_old), (_, tf_new) = (trace.ray_box(it.p, ds.d, lo, hi) for lo, hi in union)
                near = mi.Bool(False)
                for lo, hi in keep.union_grown:
                    near |= enters(it.p, ds.d, lo, hi, dr.inf)
                short = dr.maximum(dr.minimum(tf_old, ds.dist), dr.minimum(tf_new, ds.dist)) <= keep.reach_t
                out |= was_hit & (ds.pdf > 0) & (tf_old != tf_new) & (near | ~short)
        return out


def sample_affected(integ, frame, scene, sampler, ray, active):
    """``sample()`` of an incremental frame's lanes inside a symbolic branch, so that SIMD
    packets without an affected lane skip the straight-line shading code too, not only the marches."""
    n_aov = len(integ.aov_names())

    def traced():
        L, valid, aovs, _ = integ.sample(dr.ADMode.Primal, scene, sampler, ray, active=active)
        lane_t, frame.lane_t = frame.lane_t, None
        return L, valid, list(aovs), lane_t

    def idle():
        return (mi.Color3f(0.0), mi.Bool(False), [mi.Float(0.0) for _ in range(n_aov)],
                dr.full(mi.Float, dr.inf, dr.width(active)))

    L, valid, aovs, lane_t = dr.if_stmt((), active, traced, idle, label="sdfcsg.affected")
    frame.lane_t = lane_t
    return L, valid, aovs
