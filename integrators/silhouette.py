"""The silhouette term of the ``sdfcsg`` integrator (:mod:`sdfcsg.tracer.visibility` on a frame).

Zero-valued radiance and coverage terms carrying the derivative of what a ray sees at the
silhouettes of the CSG bodies: :func:`silhouette_bands` finds the near misses before the
shading (a derivative-only pass then knows which rays need shading), :func:`silhouette_apply`
weighs the radiance jump at each after it. Silhouettes of native Mitsuba shapes and hard
(native) shadow boundaries get no such term.
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi

from sdfcsg.tracer import trace, visibility
from sdfcsg.tracer.visibility import CUTOFF, WIDTH_PX

from .frame import store
from .shading import shade


def silhouette_bands(integ, frame, ray, t_first, active, *, width_px=WIDTH_PX, fallback_width=0.01):
    """Per body ``(dw, band, p_surf, n_surf, t_star, width, sdf, sdf_albedo)``, where ``band``
    marks the rays whose silhouette weight ``dw`` can carry a derivative (see
    :func:`sdfcsg.tracer.visibility.silhouette_weight`). ``t_first``: detached distance of what
    each ray sees (inf on a miss). The kernel width is ``width_px`` pixels at the near-miss
    distance (from the ray differential; ``fallback_width`` world units without one)."""
    o, d = mi.Point3f(dr.detach(ray.o)), mi.Vector3f(dr.detach(ray.d))
    pix = None
    if getattr(ray, "has_differentials", False):
        pix = visibility.pixel_width(d, mi.Vector3f(ray.d_x), mi.Vector3f(ray.d_y))
    t_first = dr.detach(t_first)
    parts = []
    for q in frame.bodies:
        if not q.nonempty:
            continue
        blo, bhi = q.box  # the per-frame boxes (opaque variables: fine for frozen renders)
        sdf, sdf_albedo, cutoff = _near_miss_sdf(q.sdf, q.body, o, pix, width_px, fallback_width)
        # The weight's one attached evaluation: derivatives from the atom selected, and the
        # lanes where there is one.
        att = q.attached_sdf()

        def f_lanes(p, att=att, cutoff=cutoff):
            g, _, carries = att.evaluate(p, None if cutoff is None else cutoff(p), lanes=True)
            store(frame, g)  # not re-evaluated by the backward kernels
            return g, carries
        tn, tf = trace.ray_box(o, d, blo, bhi)
        # Near misses lie up to CUTOFF widths outside the body: grow the box by that much.
        far = dr.minimum(dr.maximum(tf, 0.0), trace.BIG)
        pad = CUTOFF * (width_px * pix * far if pix is not None else mi.Float(fallback_width)) + 1e-3
        tn, tf = trace.ray_box(o, d, blo - pad, bhi + pad)
        t0, t1 = dr.maximum(tn, 0.0), dr.minimum(tf, t_first)
        if pix is not None:  # only near misses closer than CUTOFF kernel widths count (the band)
            def reach(t):
                return (CUTOFF * width_px) * pix * t
        else:
            def reach(t):
                return mi.Float(CUTOFF * fallback_width)
        marched = active & (t0 <= t1)
        if q.grad_boxes is not None:
            # Only grazes of atoms with gradients count (the weight's lanes): a ray that passes
            # none of their boxes within the band has no derivative here, whatever it grazes.
            marched &= visibility.ray_near_boxes(o, d, t0, t1, q.grad_boxes, reach(t1) + 1e-3)
        _, hit, t_star, s, found = visibility.near_miss_trace(sdf, o, d, t0, t1, marched, max_steps=integ.max_steps,
                                                              eps=integ.eps, min_step=integ.min_step, t_hit=t_first,
                                                              reach=reach)
        width = width_px * pix * t_star if pix is not None else mi.Float(fallback_width)
        found &= t_star < t_first  # a graze in front of what the ray sees (a miss: inf)
        dw, band, p_surf, n_surf = visibility.silhouette_weight(sdf, o, d, t_star, s, found, width, eps=integ.eps,
                                                                normal_eps=integ.normal_eps, f_lanes=f_lanes)
        parts.append((dw, band, p_surf, n_surf, t_star, width, sdf, sdf_albedo))
    return parts


def silhouette_apply(integ, frame, scene, sampler, parts, t_first, L):
    """``(dL, dmask)``, both 0 in value (add them to the radiance and to the mask AOV), from the
    bands of :func:`silhouette_bands` and the radiance ``L`` of each ray (read on the band lanes
    only). ``L_surf`` is the primal shading of the silhouette point (see :func:`_surface_radiance`)."""
    dL, dmask = mi.Color3f(0.0), mi.Float(0.0)
    L_d = dr.detach(L)
    t_first = dr.detach(t_first)
    for dw, band, p_surf, n_surf, t_star, width, sdf, sdf_albedo in parts:
        with dr.suspend_grad():
            L_surf, ok = _surface_radiance(integ, frame, scene, sampler, sdf, sdf_albedo, p_surf, n_surf, t_star,
                                           dr.detach(width), band)
        band = band & ok
        jump = dr.select(band, L_surf - L_d, 0.0)
        store(frame, jump, band, width)
        dL += dr.select(band, dw * jump, 0.0)
        dmask += dr.select(band & ~dr.isfinite(t_first), dw, 0.0)
    return dL, dmask


def _near_miss_sdf(pruned, body, o, pix, width_px, fallback_width):
    """The frame's evaluator for the silhouette term, exact wherever a near miss can count:
    ``(sdf, sdf_albedo, cutoff)``, ``cutoff``: its per-lane cutoff ``p -> Float`` (None: exact).

    A near miss counts below ``CUTOFF`` kernel widths, ``CUTOFF * width_px * pix * t`` at distance
    ``t`` from the ray origin; the pruned evaluator with a per-lane cutoff above that (and above
    its own tracing cutoff, for the normals) returns the exact distance there and a lower bound
    elsewhere, which keeps the march safe and adds no minimum that could count.
    """
    if not callable(getattr(pruned, "box_variables", None)):
        return body.distance, body.sdf_albedo, None  # not pruned (``prune=false``): the plain tree

    c = pruned.cutoff
    base = mi.Float(c) if isinstance(c, (int, float)) else mi.Float(0.0)
    o = dr.detach(o)

    def reach(p):
        if pix is None:
            r = mi.Float(2.0 * CUTOFF * fallback_width)
        else:
            r = 2.0 * CUTOFF * width_px * dr.detach(pix) * dr.norm(dr.detach(p) - o)
        return dr.maximum(r, base)
    return (lambda p: pruned(p, cutoff=reach(p))), (lambda p: pruned.sdf_albedo(p, cutoff=reach(p))), reach


def _surface_radiance(integ, frame, scene, sampler, sdf, sdf_albedo, p_surf, n_surf, t_star, width, active):
    """Detached radiance of the silhouette's near side: the primal shading where it begins.

    The boundary term needs the limit of the image from inside the silhouette: the shading of
    the outermost rays the tracer counts as hits, which stop ``eps t`` off the surface, radially
    out of it (``p_surf + n eps t``), with the renderer's own stencil normal there. On a smooth
    silhouette the normal turns like the square root of the depth, so a companion ray shifted
    by any finite amount would shade the wrong normal. The normal is :func:`sdfcsg.tracer.visibility.pixel_normal`'s
    (widest stencil): the limit of the image whose derivative the interior term takes, which at
    a sharp edge blends the visible face with the hidden one.
    """
    p_in = p_surf + n_surf * (integ.eps * dr.maximum(t_star, 1e-3))
    # The interior derivative is that of the shading with pixel-wide normals (pixel_normal):
    # the silhouette's jump is from that image's limit, the blend of the faces at an edge.
    h = width * (visibility.NORMAL_PX * visibility.OBLIQUE_MAX / WIDTH_PX)
    n = visibility.pixel_normal(sdf, p_in, h, integ.normal_eps, active=mi.Bool(active))
    _, albedo = sdf_albedo(p_in)
    point = trace.Hit(mi.Bool(active), mi.Float(t_star), mi.Point3f(p_in), mi.Vector3f(n), mi.Color3f(albedo),
                      mi.Color3f(0.0))
    L, _ = shade(integ, frame, scene, sampler, point, mi.Bool(active))
    return L, mi.Bool(active)
