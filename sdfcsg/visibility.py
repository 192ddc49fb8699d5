"""Visibility gradients of sphere-traced SDFs: silhouettes and soft shadows, as pure Dr.Jit.

The hit point re-attached with the implicit step (:func:`sdfcsg.trace.reattach`) differentiates
what a ray *sees*, but not *whether* it sees the body: when a sphere grows, pixels just outside
its silhouette switch from background to surface, a step in the image that point-sampled AD
misses entirely (for a bright sphere on a dark background the interior term even has the wrong
sign). This module supplies the missing boundary term.

**Soft silhouette term** (:func:`near_miss_trace`, :func:`silhouette_weight`). Every ray that
misses the body (or passes close to one part of it before hitting another) records the
smallest local minimum ``s = min_t f(o + t d)`` of the distance along it and where it occurs.
``s`` is a smooth, signed-distance-like function of the ray near the silhouette: for a sphere
``s = b - r`` exactly (``b``: distance from the ray to the centre). The term

    ``L += (w - detach(w)) * detach(L_surf - L)``,   ``w = exp(-s / width)``

adds nothing to the image, but its derivative ``w'(s) ds/dθ (L_surf - L)`` integrated over the
image plane across the edge equals ``(L_in - L_out) * (edge velocity)``, the exact boundary
derivative, for any kernel width (the width only trades variance for bias): with ``s`` linear
in the image-plane distance ``u`` from the edge, ``∫_0^∞ w'(s(u)) du = -1 / (ds/du)`` and the edge
moves by ``-(ds/dθ)/(ds/du)``. ``ds/dθ = ∂f/∂θ(p*)`` at the detached minimiser ``p*`` (envelope
theorem), so only one attached SDF evaluation per ray is needed and memory does not depend on
the number of tracing steps. ``L_surf`` is the radiance of the surface at the silhouette
(shading at ``p* - n s``) and ``L`` what the ray actually sees (background or a surface further
back). Bias is O(width) where the silhouette curves (``s`` not linear in ``u`` over the kernel) or
the surface radiance varies along the band; it vanishes for straight silhouettes.

Handled: primary-visibility silhouettes of the CSG bodies against the background or against
other surfaces behind them (occlusion contours in front of a further part of the same body).
Not handled: silhouettes of native Mitsuba shapes, hard (native) shadow boundaries and the
silhouette "hit side" bias of the clamped implicit step at grazing hits.

**Soft shadows** (:func:`soft_shadow_attached`). The renderer's SDF shadow is itself smooth
(``min_i k f(x_i) / t_i`` over the shadow march), so its derivative needs no boundary term:
re-attaching ``k f / t`` at the detached minimising step gives the derivative of the shadow
factor w.r.t. the SDF parameters and the shading point (envelope theorem), again with memory
independent of the step count.
"""

from __future__ import annotations

import drjit as dr
from drjit.llvm.ad import Array3f, Bool, Float, UInt32

from . import trace

#: Golden-section ratio for the minimiser refinement.
_INV_PHI = 0.6180339887498949
#: Rays whose near miss is farther than this many kernel widths get no silhouette term.
CUTOFF = 8.0


def near_miss_trace(sdf, o, d, t_min, t_max, active=True, *, max_steps=256, eps=1e-4, min_step=1e-4,
                    refine=8):
    """Sphere trace that also finds the ray's closest approach to the surface before any hit.

    Detached. Returns ``(t, hit, t_star, s, found)``: ``t, hit`` exactly as
    :func:`sdfcsg.trace.sphere_trace`; ``t_star`` the position of the smallest *local* minimum of
    ``f`` along the marched samples (the final approach to a hit is not a local minimum, so a hit
    ray only reports a graze in front of its hit), refined by ``refine`` golden-section steps in
    the bracketing samples; ``s = f(o + t_star d)``; ``found`` whether a minimum was seen.
    """
    with dr.suspend_grad():
        o, d = Array3f(dr.detach(o)), Array3f(dr.detach(d))
        t = Float(dr.detach(t_min))
        t_max = Float(dr.detach(t_max))
        active = Bool(active) & (t <= t_max)
        hit = Bool(False)
        i = UInt32(0)
        n = dr.width(t)
        f_prev = dr.full(Float, dr.inf, n)
        t_prev = Float(t)
        t_prev2 = Float(t)
        best = dr.full(Float, dr.inf, n)
        lo = Float(t)
        hi = Float(t)
        state = (t, i, hit, active, f_prev, t_prev, t_prev2, best, lo, hi)

        def cond(t, i, hit, active, f_prev, t_prev, t_prev2, best, lo, hi):
            return active

        def body(t, i, hit, active, f_prev, t_prev, t_prev2, best, lo, hi):
            dist = sdf(dr.fma(d, t, o))
            # The previous sample was a local minimum (f went down, now up): keep the smallest.
            commit = active & (dist > f_prev) & (f_prev < best)
            best = dr.select(commit, f_prev, best)
            lo = dr.select(commit, t_prev2, lo)
            hi = dr.select(commit, t, hi)
            h = dist < eps * dr.maximum(t, 1e-3)
            hit |= active & h
            t_prev2 = dr.select(active, t_prev, t_prev2)
            t_prev = dr.select(active, t, t_prev)
            f_prev = dr.select(active, dist, f_prev)
            t = dr.select(active & ~h, t + dr.maximum(dist, min_step), t)
            i += 1
            still = ~h & (t <= t_max) & (i < max_steps)
            # A lane leaving the box or out of steps (flat f along a face, long grazes) while f
            # still decreases or stays flat: its last sample is the minimum seen.
            last = active & ~h & ~still & (dist < best)
            best = dr.select(last, dist, best)
            lo = dr.select(last, t_prev2, lo)
            hi = dr.select(last, t, hi)
            active &= still
            return t, i, hit, active, f_prev, t_prev, t_prev2, best, lo, hi

        t, i, hit, active, f_prev, t_prev, t_prev2, best, lo, hi = dr.while_loop(
            state, cond, body, labels=("t", "i", "hit", "active", "f_prev", "t_prev", "t_prev2", "best", "lo", "hi"),
            label="sdfcsg.near_miss_trace")
        found = dr.isfinite(best)
        t_star, s = _golden_min(sdf, o, d, lo, hi, refine)
        # The refinement can only improve on the best sample; keep the sample if it did not.
        worse = s > best
        t_star = dr.select(worse, 0.5 * (lo + hi), t_star)
        s = dr.select(worse, best, s)
    return t, hit, t_star, s, found


def _golden_min(sdf, o, d, a, b, iterations):
    """Golden-section minimum of ``f(o + t d)`` for t in [a, b] (unrolled; detached)."""
    c = b - _INV_PHI * (b - a)
    e = a + _INV_PHI * (b - a)
    fc, fe = sdf(dr.fma(d, c, o)), sdf(dr.fma(d, e, o))
    for _ in range(iterations):
        left = fc < fe
        b = dr.select(left, e, b)
        a = dr.select(left, a, c)
        c_new = dr.select(left, b - _INV_PHI * (b - a), e)
        e_new = dr.select(left, c, a + _INV_PHI * (b - a))
        f_new = sdf(dr.fma(d, dr.select(left, c_new, e_new), o))
        fc, fe = dr.select(left, f_new, fe), dr.select(left, fc, f_new)
        c, e = c_new, e_new
    t = dr.select(fc < fe, c, e)
    return t, dr.minimum(fc, fe)


def pixel_width(ray_d, ray_dx, ray_dy):
    """Angular size of one pixel (radians) from a ray differential's directions."""
    return 0.5 * (dr.norm(ray_dx - ray_d) + dr.norm(ray_dy - ray_d))


def silhouette_weight(sdf, o, d, t_star, s, found, width, normal_eps=1e-3):
    """Zero-valued attached coverage ``w - detach(w)`` of near-miss rays, and where to shade.

    ``width``: kernel width in world units at the near-miss point (e.g. ``pixels * t_star *``
    :func:`pixel_width`). Returns ``(dw, band, p_surf, n_surf)``: ``dw`` has primal value 0 and the
    derivative of ``exp(-s/width)`` w.r.t. the SDF parameters; ``band`` marks the rays concerned
    (``found`` and ``s < CUTOFF * width``); ``p_surf, n_surf`` (detached) the silhouette point on
    the surface (``p* - n s``) and its normal, where the caller shades ``L_surf``.
    """
    band = Bool(found) & (dr.detach(s) < CUTOFF * dr.detach(width)) & (dr.detach(width) > 0)
    p_star = dr.fma(dr.detach(d), dr.detach(t_star), dr.detach(o))
    f = sdf(p_star)
    w = dr.exp(-dr.maximum(f, 0.0) / dr.detach(width))
    dw = dr.select(band, w - dr.detach(w), 0.0)
    with dr.suspend_grad():
        n = trace.normal(sdf, p_star, normal_eps)
        p_surf = p_star - n * dr.maximum(dr.detach(s), 0.0)
    return dw, band, p_surf, n


def soft_shadow_attached(sdf, o, d, t_min, t_max, active=True, *, k=16.0, max_steps=64, min_step=1e-3,
                         max_step=0.5):
    """:func:`sdfcsg.trace.soft_shadow` with derivatives w.r.t. the SDF parameters and ``o``.

    Same primal value (bit for bit); the derivative is that of ``k f(o + t* d) / t*`` at the
    detached minimising step ``t*`` (envelope theorem), through the clip and the smoothstep.
    """
    with dr.suspend_grad():
        od, dd = Array3f(dr.detach(o)), Array3f(dr.detach(d))
        t = Float(dr.detach(t_min))
        t_max = Float(dr.detach(t_max))
        res = Float(1.0)
        t_arg = Float(0.0)
        act = Bool(active) & (t < t_max)
        i = UInt32(0)

        def cond(t, i, res, t_arg, act):
            return act

        def body(t, i, res, t_arg, act):
            f = sdf(dr.fma(dd, t, od))
            r = k * f / t
            better = act & (r < res)
            res = dr.select(better, r, res)
            t_arg = dr.select(better, t, t_arg)
            t = dr.select(act, t + dr.clip(f, min_step, max_step), t)
            i += 1
            act &= (t < t_max) & (i < max_steps) & (res > 1e-3)
            return t, i, res, t_arg, act

        t, i, res, t_arg, act = dr.while_loop((t, i, res, t_arg, act), cond, body,
                                              labels=("t", "i", "res", "t_arg", "act"),
                                              label="sdfcsg.soft_shadow_attached")
    moved = t_arg > 0  # some step set the minimum (else res stays 1, a constant)
    ta = dr.maximum(t_arg, 1e-6)
    r_att = k * sdf(dr.fma(dr.detach(d), ta, o)) / ta
    res = dr.detach(res) + dr.select(moved, r_att - dr.detach(r_att), 0.0)
    res = dr.clip(res, 0.0, 1.0)
    return res * res * (3.0 - 2.0 * res)
