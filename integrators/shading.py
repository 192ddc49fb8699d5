"""Lambert shading of the ``sdfcsg`` integrator: emitters, SDF ambient occlusion and soft shadows,
and the zero-valued terms carrying their derivatives."""

from __future__ import annotations

import drjit as dr
import mitsuba as mi

from sdfcsg.tracer import trace, visibility

from .frame import all_grad_boxes, store, storing
from .surface import batched_taps, native_hit


def is_environment(emitter) -> bool:
    """Infinite and not a delta (constant, envmap): lights every surface, attenuated by AO."""
    f = emitter.flags()
    return mi.has_flag(f, mi.EmitterFlags.Infinite) and not mi.has_flag(f, mi.EmitterFlags.Delta)


def scene_sdf(integ, frame, attached=False):
    """Union of the bodies for AO and shadows, exact below their reach; ``attached``: with
    derivatives (:meth:`BodyFrame.attached_sdf`), for the zero-valued AO and shadow terms."""
    fast = frame.bodies

    def f(p, cutoff=None):  # cutoff (per lane): exact only below it, as PrunedSDF
        d = None
        for q in fast:
            if attached:
                e = q.attached_sdf()(p, q.reach_cutoff if cutoff is None or not integ.prune else cutoff)
            else:
                e = q.reach(p) if cutoff is None or not integ.prune else q.sdf(p, cutoff)
            d = e if d is None else dr.minimum(d, e)
        return d
    return f


def shadow_segment(integ, frame, p, n, wo, dist):
    """Origin and end of the soft-shadow march from ``p`` towards ``wo``: off the surface by the
    bias, up to the light at ``dist`` or out of the bodies' union box."""
    o = dr.fma(n, integ.shadow_bias, p)
    lo, hi = frame.union_box
    _, tf = trace.ray_box(o, wo, lo, hi)
    return o, dr.minimum(tf, dist)


def light_visibility(integ, frame, scene, sdf, p, n, wo, dist, active):
    """Fraction of light arriving from direction ``wo`` at distance ``dist`` (soft SDF x native),
    and the soft march's raw minimum and its step (None without SDF shadows)."""
    o = dr.fma(n, integ.shadow_bias, p)
    _, blocked = native_hit(frame, scene, o, wo, dist * (1.0 - 1e-4), active)
    vis = dr.select(blocked, 0.0, 1.0)
    argmin = None
    if frame.bodies and integ.shadow_softness > 0:
        _, t1 = shadow_segment(integ, frame, p, n, wo, dist)
        soft, res, t_arg = trace.soft_shadow(sdf, o, wo, integ.shadow_bias, t1, active & ~blocked,
                                             k=integ.shadow_softness, max_steps=integ.shadow_max_steps, cutoff=True,
                                             min_step=max(integ.min_step, 1e-3), return_argmin=True)
        vis *= soft
        argmin = (res, t_arg)
    return vis, argmin


def derivative_lanes(frame, hit, p, reach):
    """``(mask, point)``: the lanes where an attached evaluation at ``p`` that passes a
    derivative only for values below ``reach`` can carry one (the shading point or normal
    moves, or an atom with gradients may be selected there: :func:`sdfcsg.tracer.visibility.near_boxes`),
    and a point outside every body where the others can evaluate (pruned at the root); None
    when that is not known (a body with too many such atoms, or unbounded ones)."""
    deriv = getattr(hit, "deriv", None)
    if deriv is None or frame.union_box is None:
        return None
    boxes = all_grad_boxes(frame)
    if boxes is None:
        return None
    return deriv | visibility.near_boxes(dr.detach(p), boxes, reach), frame.union_box[0] - 1.0


def shadow_derivative(integ, frame, hit, wo, argmin, active):
    """Zero-valued term carrying d(soft shadow)/d(parameters, shading point); 0 without AD.

    Re-attaches the primal shadow march's minimum (``argmin``: its raw value and step, from
    :func:`light_visibility`): one attached SDF evaluation per lane, no second march."""
    smooth = getattr(hit, "smooth", None)
    if smooth is None or argmin is None or not any(q.attached for q in frame.bodies):
        return mi.Float(0.0)
    # Differentiable CSG hits, and fixed receivers of moving SDF shadows (native surfaces,
    # bodies without gradients).
    smooth = smooth | hit.fixed
    n = hit.n
    n_grad = getattr(hit, "n_grad", None)
    if n_grad is not None:  # the fine normal's motion across a crease band is a spike (see shade)
        n = dr.detach(n) + (n_grad - dr.detach(n_grad))
    o = dr.fma(n, integ.shadow_bias, hit.p)
    k = integ.shadow_softness
    # Exact below t / k, where the clip passes a derivative.
    sdf_att = scene_sdf(integ, frame, attached=True)
    attached = storing(frame, lambda p, t: sdf_att(p, t * (1.0 / k)))
    res, t_arg = argmin
    # The clip passes a derivative where f < t / k at the minimum's point.
    ta = dr.maximum(dr.detach(t_arg), 1e-6)
    idle = derivative_lanes(frame, hit, dr.fma(wo, ta, dr.detach(o)), ta * (1.0 / k) + 1e-3)
    att = visibility.shadow_derivative(attached, o, wo, res, t_arg, k=k, idle=idle)
    return dr.select(active & smooth, att - dr.detach(att), 0.0)


def ao_derivative(integ, frame, sdf, hit, valid):
    """Zero-valued term carrying d(AO)/d(parameters, shading point); 0 without AD."""
    smooth = getattr(hit, "smooth", None)
    if smooth is None or sdf is None or integ.ao_samples <= 0 or integ.ao_strength <= 0 or not any(
            q.attached for q in frame.bodies):
        return mi.Float(0.0)
    n = hit.n
    n_grad = getattr(hit, "n_grad", None)
    if n_grad is not None:  # as the shadow term: the fine normal's motion across a crease is a spike
        n = dr.detach(n) + (n_grad - dr.detach(n_grad))
    sdf_att = storing(frame, scene_sdf(integ, frame, attached=True))
    # A tap at height h passes a derivative where f < h: within 2 h of the point.
    p, need = hit.p, mi.Bool(valid)  # (a copy: &= below works in place)
    idle = derivative_lanes(frame, hit, hit.p, 2.0 * integ.ao_samples * integ.ao_step + 1e-3)
    if idle is not None:
        need = need & idle[0]
        p = dr.select(need, p, idle[1])
    att = visibility.ambient_occlusion_attached(sdf_att, p, n, integ.ao_samples, integ.ao_step, integ.ao_strength,
                                                batched=batched_taps(frame))
    # As the shadow term: fixed receivers (native surfaces, bodies without gradients) too.
    return dr.select(need & (smooth | hit.fixed), att - dr.detach(att), 0.0)


def shading_lanes(integ, frame, hit, parts, ray):
    """``(mask, boxes)`` for a derivative-only pass (:func:`shade`), or None (every lane):
    ``mask`` holds the lanes whose radiance can carry a derivative apart from shadows cast on
    them (the point or normal moves, the albedo, AO or shading point's atom may carry a
    gradient, a silhouette band needs the ray's radiance); ``boxes`` the bounds of the atoms
    with gradients, for the shadow rays' test. None when a body has too many such atoms or
    unbounded ones, or the camera moves."""
    if dr.grad_enabled(ray.o) or dr.grad_enabled(ray.d):
        return None
    # The hit's own atom (albedo) within the hit tolerance; AO taps within twice their height.
    r = 1e-3 + integ.eps * dr.maximum(dr.detach(hit.t), 1e-3)
    if integ.ao_samples > 0 and integ.ao_strength > 0:
        r = dr.maximum(r, 2.0 * integ.ao_samples * integ.ao_step + 1e-3)
    near = derivative_lanes(frame, hit, hit.p, r)
    if near is None:
        return None
    mask = near[0]
    for part in parts:
        mask |= part[1]
    return mask, all_grad_boxes(frame)


def shadow_near(integ, frame, p, n, wo, dist, boxes):
    """Lanes whose soft shadow ray towards ``wo`` can pass a derivative from an atom bounded by
    ``boxes``: only where ``f < t / k`` at its minimum (:func:`visibility.shadow_derivative`)."""
    if not frame.bodies or integ.shadow_softness <= 0:
        return mi.Bool(False)
    o, t1 = shadow_segment(integ, frame, p, n, wo, dist)
    return visibility.ray_near_boxes(o, wo, mi.Float(0.0), t1, boxes, t1 * (1.0 / integ.shadow_softness) + 1e-3)


def env_radiance(scene, direction, active):
    L = mi.Color3f(0.0)
    si = dr.zeros(mi.SurfaceInteraction3f, dr.width(direction))
    si.wi = -direction
    for em in scene.emitters():
        if is_environment(em):
            L += em.eval(si, active)
    return L


def shade(integ, frame, scene, sampler, hit, active, lanes=None):
    """Lambert radiance at the hit points, and the AO factor. ``lanes`` (a derivative-only
    pass, :func:`shading_lanes`): ``(mask, boxes)``; the AO and shadow marches run only on
    ``mask`` and the lanes whose shadow ray passes near ``boxes``; the others' values are
    not needed (their derivatives are 0)."""
    if not integ.shading:
        return mi.Color3f(0.0), mi.Float(1.0)
    valid = active & hit.valid
    sdf = scene_sdf(integ, frame) if frame.bodies else None
    with dr.suspend_grad():
        p_d, n_d = dr.detach(hit.p), dr.detach(hit.n)
        ao = mi.Float(1.0)
        if sdf is not None and integ.ao_samples > 0:
            marched = valid if lanes is None else valid & lanes[0]
            # (Taps with their height as the cutoff on the tape: its grids of smaller margins.)
            tape = integ.prune and any(q.tape for q in frame.bodies)
            ao = dr.select(valid, trace.ambient_occlusion(sdf, p_d, n_d, integ.ao_samples, integ.ao_step,
                                                          integ.ao_strength, loop=True, active=marched, cutoff=tape),
                           1.0)
            store(frame, ao)
    if any(is_environment(em) for em in scene.emitters()):  # AO only scales the environment's light
        ao = ao + ao_derivative(integ, frame, sdf, hit, valid)
    L = mi.Color3f(hit.emitted)
    it = dr.zeros(mi.Interaction3f, dr.width(p_d))
    it.p = p_d
    for em in scene.emitters():
        f = em.flags()
        if is_environment(em):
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
                facing &= lanes[0] | shadow_near(integ, frame, p_d, n_d, ds.d, ds.dist, lanes[1])
            vis, argmin = light_visibility(integ, frame, scene, sdf, p_d, n_d, ds.d, ds.dist, facing)
            store(frame, vis, weight, ok, *(argmin or ()))
        vis = vis + shadow_derivative(integ, frame, hit, ds.d, argmin, facing & (vis > 0))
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
