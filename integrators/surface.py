"""First hits of the ``sdfcsg`` integrator: sphere-traced CSG bodies and native Mitsuba shapes.

The CSG part of a hit is re-attached (:func:`sdfcsg.tracer.visibility.reattach`) where a body
carries gradients, with the pixel-wide normal that the shading differentiates.
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi

from sdfcsg.tracer import trace, visibility

from .frame import store, storing

#: Restarts of a primary ray past a stop with no solid behind it (a graze within the hit tolerance,
#: a zero set without interior): the ray sees what lies behind instead of the background
#: (``trace.sphere_trace``'s ``retries``).
RETRIES = 16
#: Lanes whose pixel-normal taps (offset sqrt(3) h) can see an atom with gradients lie within this
#: many h of its bound (twice the offset for the tap values, with slack for SDFs that are not quite
#: 1-Lipschitz).
NORMAL_REACH = 8.0
#: Frames of at most this many atoms (sdfcsg.program.atoms) unroll the attached pixel-normal and AO
#: taps in recordings: faster kernels, a longer compile.
UNROLL_ATOMS = 64
#: ... and of at most this many atoms whose parameters carry gradients: each unrolled tap holds
#: their parameter derivatives, and the backward kernel's compile grows faster than its size.
UNROLL_GRAD_ATOMS = 16


def batched_taps(frame) -> bool:
    """Whether the attached taps of the pixel normal and AO are batched (one dispatch over the
    atoms) rather than unrolled: outside recordings (Python tracing dominates), and for frames of
    more than UNROLL_ATOMS atoms or more than UNROLL_GRAD_ATOMS atoms with gradients, whose
    unrolled dispatches would dominate the compile."""
    if not dr.flag(dr.JitFlag.FreezingScope):
        return True
    atts = [q.attached_sdf() for q in frame.bodies]
    return (sum(len(a.atoms) for a in atts) > UNROLL_ATOMS
            or sum(len(a.param_atoms()) for a in atts) > UNROLL_GRAD_ATOMS)


def trace_bodies(integ, frame, o, d, maxt, active, lanes_tiled):
    """Nearest CSG hit: (hit mask, detached t, index of the body hit, gradient of f there, albedo
    there or None)."""
    t_best = dr.full(mi.Float, dr.inf, dr.width(o))
    which = mi.UInt32(0)
    hit = mi.Bool(False)
    grad = mi.Vector3f(0.0)
    albedo = None
    for i, fast in enumerate(frame.bodies):
        if not fast.nonempty:
            continue
        lo, hi = fast.box
        tn, tf = trace.ray_box(o, d, lo, hi)
        t0, t1 = dr.maximum(tn, 0.0), dr.minimum(tf, maxt)
        # Surface test, gradient (the shading normal) and albedo from one loop: one SDF copy; run
        # by sphere_trace on its (tiled) lanes.
        with_albedo = integ.shading and not fast.attached

        def surface(o_, d_, t_, h_, fast=fast, with_albedo=with_albedo):
            if not integ.shading:  # no normal wanted: most hits need one probe, not six taps
                return trace.surface_ahead(fast.sdf, o_, d_, t_, h_, integ.eps, integ.normal_eps)
            return trace.surface_loop(fast.sdf, o_, d_, t_, h_, integ.eps, integ.normal_eps,
                                      sdf_albedo=fast.albedo if with_albedo else None)

        t, _, (h, g, a) = trace.sphere_trace(fast.sdf, o, d, t0, t1, active & (t0 <= t1),
                                             max_steps=integ.max_steps, eps=integ.eps, min_step=integ.min_step,
                                             image_size=None if lanes_tiled else frame.image,
                                             then=surface, by_items=integ.cast, retries=RETRIES)
        h &= t < t_best
        t_best = dr.select(h, t, t_best)
        if g is not None:
            grad = dr.select(h, g, grad)
        if a is not None:
            albedo = dr.select(h, mi.Color3f(a), mi.Color3f(0.0) if albedo is None else albedo)
        which = dr.select(h, i, which)
        hit |= h
    store(frame, hit, t_best, which, grad, albedo)  # not re-marched by each backward kernel
    return hit, t_best, which, grad, albedo


def csg_surface(integ, frame, o, d, t, which, hit, grad, hit_albedo, pix):
    """Attached (t, p, n, albedo) of the CSG hit of body ``which``, the mask of hits whose shading
    carries derivatives and their derivative-carrying normal. ``pix``: the pixel-normal stencil's
    angular size in a differentiable pass with ray differentials, else None."""
    t_att, n, albedo = mi.Float(t), mi.Vector3f(0.0), mi.Color3f(0.0)
    smooth = mi.Bool(False)  # hits whose shading carries derivatives
    deriv = mi.Bool(False)  # hits whose point or normal can carry one
    n_grad = mi.Vector3f(0.0)
    for i, fast in enumerate(frame.bodies):
        sel = hit & (which == i)
        if fast.attached:
            # Values from the pruned evaluator (exact at these points, |f| << its cutoff),
            # derivatives from the atom each value belongs to (sdfcsg.program.atoms).
            # Refined, faded implicit step (sdfcsg.tracer.visibility.reattach); rays that only graze
            # an edge within the hit tolerance shade detached (the silhouette term moves them).
            att = fast.attached_sdf()
            sdf_a = storing(frame, att)  # every attached tap's value stored once

            def f_lanes(p, att=att):
                g, _, carries = att.evaluate(p, lanes=True)
                store(frame, g)
                return g, carries
            # Other lanes evaluate at the ray origin, finite and (for a camera outside the
            # body) pruned at the root, their results dropped.
            # ``moving``: the lanes whose hit point can move (its atom has gradients).
            ti, on, moving = visibility.reattach(sdf_a, o, d, dr.select(sel, t, 0.0), active=sel, f_lanes=f_lanes)
            if dr.grad_enabled(o) or dr.grad_enabled(d):
                moving = mi.Bool(sel)  # a moving camera moves every hit point
            p = dr.fma(d, ti, o)
            if pix is not None and "normal" not in integ.aovs:
                # The shading's derivative goes through the pixel-wide normal: no attached taps,
                # and the value is the tracer's (its surface test's gradient at this point;
                # without shading it has none).
                if integ.shading:
                    ni = trace.unit(mi.Vector3f(dr.detach(grad)))
                else:
                    with dr.suspend_grad():
                        ni = trace.normal(fast.sdf, dr.detach(p), integ.normal_eps)
            else:
                ni = trace.normal(sdf_a, p, integ.normal_eps)
            store(frame, ti, p, ni)  # primal values the backward kernels would recompute
            need = sel & on  # lanes whose point or normal can carry a derivative
            if pix is not None:  # derivative-carrying normal (sdfcsg.tracer.visibility.pixel_normal)
                h = visibility.pixel_stencil(pix, ti, ni, d)
                store(frame, h)
                if fast.grad_boxes is not None:
                    # Its derivative is that of the taps' atoms and of the hit point: none on
                    # lanes whose point is fixed and whose taps (within sqrt(3) h, so of values
                    # within about that) reach no atom with gradients. Those evaluate at the
                    # ray origin (pruned at the root box), as the misses.
                    reach = NORMAL_REACH * dr.maximum(dr.detach(h), integ.normal_eps)
                    need &= moving | visibility.near_boxes(dr.detach(p), fast.grad_boxes, reach)
                    p_n = dr.select(need, p, dr.detach(o))
                    store(frame, need, p_n)  # (batched taps gather p_n: one kernel, not three)
                else:
                    p_n = p
                ng = visibility.pixel_normal(sdf_a, p_n, h, integ.normal_eps, batched=batched_taps(frame))
                n_grad = dr.select(need, ng, n_grad)  # (other lanes: no derivative, any value)
            _, ai = att.sdf_albedo(p)
            store(frame, ai)
            ni, ai = dr.select(on, ni, dr.detach(ni)), dr.select(on, ai, dr.detach(ai))
            smooth = dr.select(sel, on, smooth)
            deriv = dr.select(sel, need, deriv)
        else:  # no derivatives wanted: the primal t, detached pruned evaluations
            ti = mi.Float(t)
            if not integ.shading:
                t_att = dr.select(sel, ti, t_att)
                continue
            p = dr.fma(d, ti, o)
            ni = trace.unit(grad)
            ai = hit_albedo if hit_albedo is not None else fast.albedo(p)[1]
        t_att = dr.select(sel, ti, t_att)
        n = dr.select(sel, mi.Vector3f(ni), n)
        albedo = dr.select(sel, mi.Color3f(ai), albedo)
    return t_att, dr.fma(d, t_att, o), n, albedo, smooth, n_grad, deriv


def is_proxy(shape_ptr, proxy_ids):
    rid = dr.reinterpret_array(mi.UInt32, shape_ptr)
    m = mi.Bool(False)
    for pid in proxy_ids:
        m |= rid == pid
    return m


def native_hit(frame, scene, o, d, maxt, active):
    """Nearest native intersection, skipping proxies (each can be crossed twice)."""
    if frame.only_proxies:
        return None, mi.Bool(False)  # nothing native to hit: no ray casts at all
    proxy_ids = frame.proxy_ids()
    ray = mi.Ray3f(o, d, maxt, 0.0, mi.Color0f())
    si = scene.ray_intersect(ray, active)
    for _ in range(2 * len(proxy_ids)):
        skip = active & si.is_valid() & is_proxy(si.shape, proxy_ids)
        r2 = si.spawn_ray(d)
        r2.maxt = dr.maximum(maxt - dr.norm(si.p - o), 0.0)
        si = dr.select(skip, scene.ray_intersect(r2, skip), si)
    valid = active & si.is_valid() & ~is_proxy(si.shape, proxy_ids)
    return si, valid


def native_surface(frame, scene, ray_o, ray_d, maxt, active):
    if frame.only_proxies:
        z = mi.Vector3f(0.0)
        return trace.Hit(mi.Bool(False), dr.full(mi.Float, dr.inf, dr.width(ray_d)), z, z, mi.Color3f(0.0),
                         mi.Color3f(0.0))
    si, valid = native_hit(frame, scene, ray_o, ray_d, maxt, active)
    with dr.suspend_grad():
        n = si.sh_frame.n
        n = dr.select(dr.dot(n, ray_d) > 0, -n, n)  # two-sided shading
        bsdf = si.bsdf()
        albedo = dr.select(valid, bsdf.eval_diffuse_reflectance(si, valid), 0.0)
        emitted = dr.select(valid, si.emitter(scene).eval(si, valid), 0.0)
        t = dr.select(valid, dr.norm(si.p - ray_o), dr.inf)
    return trace.Hit(valid, t, si.p, n, albedo, emitted)


def first_hit(integ, frame, scene, o, d, maxt, active, pix=None, lanes_tiled=False):
    """Nearest surface of CSG bodies and native shapes along the rays (CSG part attached)."""
    native = native_surface(frame, scene, o, d, maxt, active)
    hit, t, which, grad, hit_albedo = trace_bodies(integ, frame, o, d, dr.minimum(maxt, native.t), active,
                                                   lanes_tiled)
    hit &= t < native.t
    t_c, p_c, n_c, a_c, smooth, n_grad, deriv = csg_surface(integ, frame, o, d, t, which, hit, grad, hit_albedo, pix)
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
    for i, q in enumerate(frame.bodies):
        if q.attached:
            moving |= which == i
    out.fixed = out.valid & ~(hit & moving)
    if pix is not None:
        out.n_grad = dr.select(out.smooth, n_grad, dr.detach(out.n))
    return out
