"""Visibility gradients of sphere-traced SDFs: silhouettes, hit points, creases and soft shadows.

Pure Dr.Jit. The soft silhouette term (:func:`near_miss_trace`, :func:`silhouette_weight`) adds a
zero-valued coverage ``w(s) - detach(w(s))`` of near-miss rays whose derivative is the boundary
derivative of what they see; :func:`reattach` differentiates hit distances (the implicit step at a
refined hit point); :func:`pixel_normal` gives creases a pixel-wide normal for the shading's
derivative; :func:`shadow_derivative` re-attaches a soft shadow's minimum. The ``sdfcsg``
integrator applies them to a frame (``sdfcsg.integrators.silhouette``).
"""

from __future__ import annotations

import drjit as dr

from ..backend import Array3f, Bool, Float, UInt32
from ..program.accel import box_distance
from . import trace

#: Golden-section ratio for the minimiser refinement.
_INV_PHI = 0.6180339887498949
#: Rays whose near miss is farther than this many kernel widths get no silhouette term.
CUTOFF = 8.0
#: Default kernel width of the silhouette term, in pixels at the near-miss distance.
WIDTH_PX = 1.0
#: Offset of the derivative-carrying normal stencil, in pixels at the hit (see :func:`pixel_normal`).
NORMAL_PX = 0.5


#: Largest widening of the pixel-wide stencil on oblique faces (see :func:`pixel_stencil`).
OBLIQUE_MAX = 2.0


def pixel_stencil(pix, t, n, d):
    """Offset of :func:`pixel_normal` at a hit: ``pix * t`` (``pix``: the stencil's angular size),
    widened by ``1 / |cos|`` up to ``OBLIQUE_MAX`` so that a crease band on an oblique face spans
    as many pixels in the image as on a frontal one (foreshortening would make it sub-pixel
    again). Detached."""
    with dr.suspend_grad():
        c = dr.abs(dr.dot(dr.detach(n), dr.detach(d)))
        return dr.detach(pix) * dr.detach(t) / dr.maximum(c, 1.0 / OBLIQUE_MAX)


def pixel_normal(sdf, p, h, min_h=1e-3, active=None, batched=None):
    """Unit normal from the tetrahedral stencil of offset ``max(h, min_h)`` (``h``: per lane).

    ``active`` (detached ``p`` only): evaluate the taps in a symbolic loop for these lanes (one
    SDF copy; the others get 0). ``batched`` (attached ``p``): the taps in one call on 8 lanes per
    point (see :func:`_batched_gradient`), or unrolled; default: batched unless a ``dr.freeze``
    recording is under way.

    The derivative of the shading goes through this normal, its value through the renderer's
    fine one. At a crease (box edge, CSG seam, the rim of a silhouette edge) the fine stencil
    blends the faces over a band ``normal_eps`` wide, a sub-pixel step of the image: its motion,
    differentiated pointwise, is an almost unbiased but very high-variance edge estimator (a pixel
    hits the band with probability ``normal_eps / pixel``, each hit weighing ``pixel /
    normal_eps``); box gradients were 3x off and flipped sign from seed to seed. A stencil about a
    pixel wide spreads the same edge derivative ``(L_a - L_b) * velocity`` over a pixel, like the
    silhouette kernel; on smooth surfaces it changes the normal by O(h^2 curvature).
    """
    h = dr.maximum(Float(dr.detach(h)), min_h)
    if batched is None:
        batched = not dr.flag(dr.JitFlag.FreezingScope)
    if dr.grad_enabled(p) and batched:
        return trace.unit(_batched_gradient(sdf, p, h))
    if active is not None and not dr.grad_enabled(p):
        def point(i):
            return dr.fma(trace.tetra(i >> 1), dr.select((i & 1) == 0, h, -h), p)

        def weight(i, f):
            return trace.tetra(i >> 1) * dr.select((i & 1) == 0, f, -f)
        return trace.unit(trace.tap_loop(point, weight, 8, sdf, Array3f(0.0), "sdfcsg.pixel_normal", active))
    # Attached taps unrolled (in recordings, for bodies of few atoms): with atom-wise derivatives
    # (sdfcsg.program.atoms) each tap is one small dispatch; batched on 8 lanes per point they cost more
    # in the kernels (gathers, 8x wide gradient buffers), unrolled more Python to trace (which
    # replays skip) and eight dispatches over all atoms to compile.
    g = Array3f(0.0)
    # Both tetrahedra (central differences along the four diagonals): the single tetrahedron's
    # error is O(h |f_xy|), which at a pixel-wide offset tilts a sphere's normal by ~1%.
    for k in trace._TETRA:
        kv = Array3f(*k)
        g += kv * (sdf(dr.fma(kv, h, p)) - sdf(dr.fma(kv, -h, p)))
    return trace.unit(g)


def _batched_gradient(sdf, p, h):
    """The 8-tap gradient of :func:`pixel_normal` (unnormalised) from one evaluation of ``sdf`` on
    8 lanes per point. Same values; for attached evaluations traced in Python (not recorded by
    ``dr.freeze``), where tracing the attached evaluator dominates, and for bodies of many atoms,
    whose eight dispatches would dominate the compile: one call instead of eight."""
    n = dr.width(p)
    tap, src = _tap_lanes(n, 8)  # lanes [2j n, (2j+1) n): +k_j taps, then the -k_j taps
    sign = dr.select((tap & 1) == 0, 1.0, -1.0)
    off = trace.tetra(tap >> 1) * (sign * dr.gather(Float, h, src))
    y = sdf(_gather3(p, src) + off)
    g = Array3f(0.0)
    for j, k in enumerate(trace._TETRA):
        g += Array3f(*k) * (_tap(y, 2 * j, n) - _tap(y, 2 * j + 1, n))
    return g


def _tap_lanes(n, m):
    """``(tap, src)`` of ``m`` taps for each of ``n`` points, tap-major: lane ``j n + i`` is tap
    ``j`` of point ``i``. Each tap's lanes stay in the points' order (as coherent as they are)."""
    idx = dr.arange(UInt32, m * n)
    tap = idx // n
    return tap, idx - tap * n


def _gather3(v, src):
    n = max(dr.width(v[c]) for c in range(3))
    return Array3f(*(dr.gather(Float, Float(v[c]) + dr.zeros(Float, n), src) for c in range(3)))


def _tap(y, j, n):
    """Tap ``j`` of the ``n`` points from a tap-major evaluation (see :func:`_tap_lanes`)."""
    return dr.gather(Float, y, dr.arange(UInt32, n) + j * n)


def near_miss_trace(sdf, o, d, t_min, t_max, active=True, *, max_steps=256, eps=1e-4, min_step=1e-4,
                    refine=8, t_hit=None, reach=None):
    """Sphere trace that also finds the ray's closest approach to the surface before any hit.

    Detached. Returns ``(t, hit, t_star, s, found)``: ``t, hit`` exactly as the plain
    (not over-relaxed, ``omega=1``) :func:`sdfcsg.tracer.trace.sphere_trace`; ``t_star`` the position
    of the smallest *local* minimum of
    ``f`` along the marched samples (the final approach to a hit is not a local minimum, so a hit
    ray only reports a graze in front of its hit), refined by ``refine`` golden-section steps in
    the bracketing samples; ``s = f(o + t_star d)``; ``found`` whether a minimum was seen.
    ``t_hit``: where the ray is known to hit a surface behind (e.g. the first tracer's hit, inf
    on a miss; ``t_max`` should not exceed it). A lane that stops there is approaching that hit,
    not grazing: its last sample is not reported as a minimum.

    ``reach`` (optional, ``t -> Float``): the caller only wants minima below ``reach(t)``. Minima
    whose best sample is at least ``2 reach`` are then not refined (they keep that sample): a
    1-Lipschitz ``f`` sampled at steps of ``f`` stays above half the best sample between the
    samples that bracket it, so the refined value could not fall below ``reach`` either.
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
        t_hit = dr.full(Float, dr.inf, n) if t_hit is None else Float(dr.detach(t_hit))
        best = dr.full(Float, dr.inf, n)
        lo = Float(t)
        hi = Float(t)
        tb = Float(t)  # where the best sample was taken
        state = (t, i, hit, active, f_prev, t_prev, t_prev2, best, lo, hi, tb)

        def cond(t, i, hit, active, f_prev, t_prev, t_prev2, best, lo, hi, tb):
            return active

        def body(t, i, hit, active, f_prev, t_prev, t_prev2, best, lo, hi, tb):
            dist = sdf(dr.fma(d, t, o))
            # The previous sample was a local minimum (f went down, now up): keep the smallest.
            commit = active & (dist > f_prev) & (f_prev < best)
            best = dr.select(commit, f_prev, best)
            lo = dr.select(commit, t_prev2, lo)
            hi = dr.select(commit, t, hi)
            tb = dr.select(commit, t_prev, tb)
            h = dist < eps * dr.maximum(t, 1e-3)
            hit |= active & h
            t_prev2 = dr.select(active, t_prev, t_prev2)
            t_prev = dr.select(active, t, t_prev)
            f_prev = dr.select(active, dist, f_prev)
            t = dr.select(active & ~h, t + dr.maximum(dist, min_step), t)
            i += 1
            still = ~h & (t <= t_max) & (i < max_steps)
            # A lane leaving the box or out of steps (flat f along a face, long grazes) while f
            # still decreases or stays flat: its last sample is the minimum seen. Not a lane
            # running into the surface it hits (f falls to the hit tolerance there).
            last = active & ~h & ~still & (dist < best) & (t < t_hit)
            best = dr.select(last, dist, best)
            lo = dr.select(last, t_prev2, lo)
            hi = dr.select(last, t, hi)
            tb = dr.select(last, t_prev, tb)
            active &= still
            return t, i, hit, active, f_prev, t_prev, t_prev2, best, lo, hi, tb

        t, i, hit, active, f_prev, t_prev, t_prev2, best, lo, hi, tb = dr.while_loop(
            state, cond, body,
            labels=("t", "i", "hit", "active", "f_prev", "t_prev", "t_prev2", "best", "lo", "hi", "tb"),
            label="sdfcsg.near_miss_trace")
        found = dr.isfinite(best)
        wanted = found if reach is None else found & (best < dr.fma(2.0, reach(hi), min_step))
        t_star, s = _golden_min(sdf, o, d, lo, hi, refine, active=wanted)
        t_star, s = dr.select(wanted, t_star, tb), dr.select(wanted, s, best)
        # The refinement can only improve on the best sample; keep the sample (value and place:
        # the attached evaluation must see the same point) if it did not.
        worse = s > best
        t_star = dr.select(worse, tb, t_star)
        s = dr.select(worse, best, s)
        # Stored once: the attached terms (and every kernel of a backward pass) read these.
        dr.schedule(t, hit, t_star, s, found)
    return t, hit, t_star, s, found


def _golden_min(sdf, o, d, a, b, iterations, active=True):
    """Golden-section minimum ``(t, f)`` of ``f(o + t d)`` for t in [a, b] (detached).

    One symbolic loop (one SDF copy; packets without ``active`` lanes skip it); lanes outside
    ``active`` return ``(a, 0)`` (finite, so that unselected lanes carry no NaN into derivatives)."""
    active = Bool(active)
    c = b - _INV_PHI * (b - a)
    e = a + _INV_PHI * (b - a)

    def body(i, a, b, c, e, fc, fe):
        # Iteration 0 and 1 evaluate the two interior points; each later one a new point.
        first = i < 2
        left = fc < fe
        b_n = dr.select(left, e, b)
        a_n = dr.select(left, a, c)
        c_n = dr.select(left, b_n - _INV_PHI * (b_n - a_n), e)
        e_n = dr.select(left, c, a_n + _INV_PHI * (b_n - a_n))
        x = dr.select(first, dr.select(i == 0, c, e), dr.select(left, c_n, e_n))
        f = sdf(dr.fma(d, x, o))
        fc_n, fe_n = dr.select(left, f, fe), dr.select(left, fc, f)
        fc = dr.select(first, dr.select(i == 0, f, fc), fc_n)
        fe = dr.select(first, dr.select(i == 1, f, fe), fe_n)
        a, b = dr.select(first, a, a_n), dr.select(first, b, b_n)
        c, e = dr.select(first, c, c_n), dr.select(first, e, e_n)
        return i + 1, a, b, c, e, fc, fe

    n = dr.width(a)
    inf = dr.full(Float, dr.inf, n)
    state = (UInt32(0), Float(a), Float(b), Float(c), Float(e), Float(inf), Float(inf))
    _, a, b, c, e, fc, fe = dr.while_loop(state, lambda i, *_: active & (i < iterations + 2), body,
                                          labels=("i", "a", "b", "c", "e", "fc", "fe"), label="sdfcsg.golden")
    t = dr.select(fc < fe, c, e)
    return dr.select(active, t, a), dr.select(active, dr.minimum(fc, fe), 0.0)


def pixel_width(ray_d, ray_dx, ray_dy):
    """Angular size of one pixel (radians) from a ray differential's directions."""
    return 0.5 * (dr.norm(ray_dx - ray_d) + dr.norm(ray_dy - ray_d))


def silhouette_weight(sdf, o, d, t_star, s, found, width, eps=1e-4, normal_eps=1e-3, f_lanes=None):
    """Zero-valued attached coverage ``w - detach(w)`` of near-miss rays, and where to shade.

    ``width``: kernel width in world units at the near-miss point (e.g. ``pixels * t_star *``
    :func:`pixel_width`). Returns ``(dw, band, p_surf, n_surf)``: ``dw`` has primal value 0 and the
    derivative of ``w`` w.r.t. the SDF parameters; ``band`` marks the rays concerned
    (``found`` and ``s < CUTOFF * width``); ``p_surf, n_surf`` (detached) the silhouette point on
    the surface (``p* - n s``) and its normal, where the caller shades ``L_surf``. ``eps``: the
    tracer's relative hit tolerance; rays closer than ``eps * t`` count as hits, so the primal
    silhouette lies at ``s = eps * t`` and the kernel starts there (else it loses ``1 - exp(-eps t /
    width)`` of its mass, a few percent for narrow kernels).

    Integrated across the edge, ``w'(s) ds/dθ`` gives the exact boundary derivative
    ``(L_in - L_out) * (edge velocity)``: the kernel ``-w' = (2 - x) exp(-x) / width`` has unit mass
    and zero first moment, so what varies linearly across the band cancels (bias O(width^2)), and
    ``ds/dθ = ∂f/∂θ(p*)`` at the detached minimiser (envelope theorem): one attached evaluation.

    ``f_lanes`` (optional, ``p -> (f, mask)``): the attached evaluation and the lanes whose ``f``
    carries a derivative (:meth:`sdfcsg.program.atoms.AttachedSDF.evaluate` with ``lanes``). ``band`` then
    leaves out the others: their ``dw`` has no derivative whatever the radiance jump, so nobody
    needs to shade their silhouette point (most of a scene, when few parts carry gradients).
    """
    band = Bool(found) & (dr.detach(s) < CUTOFF * dr.detach(width)) & (dr.detach(width) > 0)
    p_star = dr.fma(dr.detach(d), dr.detach(t_star), dr.detach(o))
    # The other lanes evaluate at the ray origin (for a camera outside the body a pruned
    # evaluator stops at its root box there, and no atom's derivative runs): their dw is 0 anyway.
    p_eval = dr.select(band, p_star, dr.detach(o))
    if f_lanes is None:
        f = sdf(p_eval)
    else:
        f, carries = f_lanes(p_eval)
        band &= carries
    s0 = eps * dr.maximum(dr.detach(t_star), 1e-3)
    x = dr.maximum(f - s0, 0.0) / dr.detach(width)
    w = (1.0 - x) * dr.exp(-x)
    dw = dr.select(band, w - dr.detach(w), 0.0)
    with dr.suspend_grad():
        n = trace.normal(sdf, p_star, normal_eps, loop=True, active=band)
        p_surf = p_star - n * dr.maximum(dr.detach(s), 0.0)
    return dw, band, p_surf, n


def reattach(sdf, o, d, t, h=1e-4, min_cos=0.02, fade_cos=0.05, newton=3, tight=2e-5, active=True, f_lanes=None):
    """Hit distance with AD attached by the implicit step at a refined hit point; same value as ``t``.

    Returns ``(t_attached, on_surface)``, and with ``f_lanes`` (``p -> (f, mask)``, the attached
    evaluation and the lanes whose ``f`` carries a derivative, as :func:`silhouette_weight`'s) a
    third mask: the lanes whose ``t_attached`` can carry one. ``on_surface`` is False for rays that
    the tracer counts as hits but that pass an edge within its tolerance: their normal (radial about the edge,
    turning at a rate ``1/(eps t)``) and shading should be used detached, or each of them adds
    a spike that grows as the normal stencil shrinks.

    The tracer stops up to ``eps * t`` before the surface, where the nearest feature may be an
    edge rather than the face the ray hits: :func:`sdfcsg.tracer.trace.reattach` then differentiates the
    edge, and at silhouette edges (grazing, ``dot(grad f, d)`` clamped to ``-min_cos``) each such
    ray carries a spike of ``1/min_cos`` that dominates the image gradient along every edge.
    Here up to ``newton`` detached Newton steps along the ray first move the point onto the surface
    (fewer where ``|f| < tight * max(t, 1)`` is reached; lanes outside ``active`` take none);
    the implicit step ``dt/dθ = -∂f/∂θ / dot(grad f, d)`` is taken there, faded smoothly to 0 for
    ``|cos| < fade_cos`` (zero below ``min_cos``) and dropped where the refinement does not reach
    ``|f| < tight * max(t, 1)`` (rays that pass an edge within the hit tolerance but miss the
    true surface). Those rays' motion is the silhouette term's business (:func:`silhouette_weight`).
    ``h``: offset of the gradient stencil, smaller than the shading normal's so that within a
    millimetre of an edge ``dot(grad f, d)`` is the face's, not a blend with the hidden face.
    """
    t = dr.detach(t)
    od, dd = dr.detach(o), dr.detach(d)
    with dr.suspend_grad():
        p, f, g = _refine(sdf, od, dd, t, h, newton, min_cos, tight * dr.maximum(t, 1.0), active)
        gd = dr.dot(g, dd)
        cos = gd * dr.rsqrt(dr.maximum(dr.squared_norm(g), 1e-20))
        a = dr.clip((-cos - min_cos) / (fade_cos - min_cos), 0.0, 1.0)
        w = a * a * (3.0 - 2.0 * a)
        on_surface = Bool(active) & (dr.abs(f) < tight * dr.maximum(t, 1.0))
        w = dr.select(on_surface, w, 0.0)
        scale = w / dr.minimum(gd, -min_cos)
        # Stored once: else each kernel of a backward pass re-runs the Newton steps.
        dr.schedule(p, scale, on_surface)
    if f_lanes is None:
        f = sdf(p)
        return t - (f - dr.detach(f)) * scale, on_surface
    f, carries = f_lanes(p)
    return t - (f - dr.detach(f)) * scale, on_surface, on_surface & carries & (scale != 0)


def _refine(sdf, o, d, t, h, newton, min_cos, tol, active):
    """``(p, f(p), grad f(p))`` after up to ``newton`` Newton steps along the ray from ``o + t d``,
    stopping where ``|f| < tol``. One symbolic loop of rounds of five taps (``f`` and the four
    tetrahedral gradient taps at offset ``h``), so the kernel holds one copy of the SDF, and SIMD
    packets without active lanes (misses) skip it. Detached."""
    active = Bool(active)

    def body(i, tr, p, f, g, go):
        tap = i % 5  # 0: f(p); 1-4: the gradient taps
        k = trace.tetra(tap - 1)
        q = dr.select(tap == 0, p, dr.fma(k, h, p))
        fq = sdf(q)
        f = dr.select(tap == 0, fq, f)
        g = dr.select(tap == 0, Array3f(0.0), g + k * (fq * (0.25 / h)))
        # After a round's last tap: step, unless converged (its gradient is the one wanted there)
        # or out of steps.
        last = tap == 4
        step = last & (dr.abs(f) >= tol) & (i // 5 < newton)
        tr = dr.select(step, tr - f / dr.minimum(dr.dot(g, d), -min_cos), tr)
        p = dr.select(step, dr.fma(d, tr, o), p)
        go = go & ~(last & ~step)
        return i + 1, tr, p, f, g, go

    p0 = dr.fma(d, t, o)
    state = (UInt32(0), Float(t), Array3f(p0), Float(0.0), Array3f(0.0), Bool(active))
    _, _, p, f, g, _ = dr.while_loop(state, lambda i, tr, p, f, g, go: go, body,
                                     labels=("i", "tr", "p", "f", "g", "go"), label="sdfcsg.refine")
    return p, f, g


def ambient_occlusion_attached(sdf, p, n, samples=5, step=0.05, strength=1.0, batched=None):
    """:func:`sdfcsg.tracer.trace.ambient_occlusion` with derivatives w.r.t. the SDF parameters, ``p`` and
    ``n``: the taps ``f(p + n h_i)`` of ``sdf(q, cutoff)`` (cutoff ``h_i``: a tap only counts
    where ``f < h_i``, so a pruned evaluator may return any lower bound above it); ``batched``: in
    one call on ``samples`` lanes per point, or unrolled (default as :func:`pixel_normal`).
    Same value up to the evaluator's rounding; the integrator adds it as a zero-valued term. In
    concave places (smooth blends, CSG seams) AO changes with the shape: detached, it biases
    gradients such as a smooth union's blend radius."""
    m = int(samples)
    if m < 1:
        return Float(1.0)
    occ = Float(0.0)
    if batched is None:  # as pixel_normal's taps
        batched = not dr.flag(dr.JitFlag.FreezingScope)
    if not batched:
        taps = [sdf(dr.fma(n, (i + 1) * step, p), Float((i + 1) * step)) for i in range(m)]
    else:
        w = max(dr.width(p), dr.width(n))
        tap, src = _tap_lanes(w, m)
        h = Float(tap + 1) * step
        y = sdf(dr.fma(_gather3(n, src), h, _gather3(p, src)), h)
        taps = [_tap(y, i, w) for i in range(m)]
    for i in range(m):
        hi = (i + 1) * step
        occ += dr.maximum(hi - taps[i], 0.0) / hi
    return dr.clip(1.0 - strength * occ / m, 0.0, 1.0)


#: Shadow minima closer than this to the shading point stay detached (see :func:`shadow_derivative`).
ATTACH_MIN_T = 0.05


def shadow_derivative(sdf_attached, o, d, res, t_arg, *, k=16.0, attach_min_t=ATTACH_MIN_T, idle=None):
    """The soft shadow factor ``smoothstep(clip(res))`` with the derivative of ``k f(o + t* d) / t*``
    at the detached minimising step ``t* = t_arg`` (envelope theorem), through the clip and the
    smoothstep; ``res, t_arg``: the raw minimum and its step from
    ``trace.soft_shadow(..., return_argmin=True)``. Same value as that march's factor.

    Minima closer than ``attach_min_t`` to the shading point stay detached: there the shadow ray
    grazes the receiver's own surface next to an edge, ``k / t*`` is huge and the term is a
    sub-pixel self-shadowing band whose derivative is all variance and no signal.
    ``idle`` (optional ``(mask, point)``): lanes outside ``mask`` carry no derivative and
    evaluate at ``point`` instead (somewhere cheap).
    ``sdf_attached``: the exact, differentiable SDF (exact wherever ``f < t / k`` is enough: only
    there does the clip pass a derivative). One attached evaluation per lane.
    """
    t_arg = dr.detach(t_arg)
    moved = t_arg > attach_min_t  # 0: no step set the minimum (res stays 1, a constant)
    ta = dr.maximum(t_arg, 1e-6)
    q = dr.fma(dr.detach(d), ta, o)
    if idle is not None:
        moved &= idle[0]
        q = dr.select(idle[0], q, idle[1])
    r_att = k * sdf_attached(q, ta) / ta
    return trace.penumbra(dr.detach(res) + dr.select(moved, r_att - dr.detach(r_att), 0.0))


def near_boxes(p, boxes, r):
    """Lanes where an atom bounded by one of ``boxes`` may be selected with a value below ``r``
    (``>= 0``): ``alpha dist(p, [lo, hi]) - beta <= r`` for some ``(lo, hi, alpha, beta)``
    (:func:`sdfcsg.program.accel.atom_bounds`). Elsewhere an evaluation that passes a derivative only for
    values below ``r`` gets none from those atoms."""
    m = Bool(False)
    for lo, hi, a, beta in boxes:
        m |= a * box_distance(p, lo, hi) <= r + beta
    return m


def ray_near_boxes(o, d, t0, t1, boxes, r):
    """Lanes whose segment ``o + t d``, ``t`` in ``[t0, t1]``, meets one of ``boxes`` grown by
    ``(r + beta) / alpha``: every lane with a point that :func:`near_boxes` counts (and a few
    more, near the grown boxes' corners)."""
    m = Bool(False)
    for lo, hi, a, beta in boxes:
        pad = (r + beta) / a
        tn, tf = trace.ray_box(o, d, lo - pad, hi + pad)
        m |= dr.maximum(tn, t0) <= dr.minimum(tf, t1)
    return m
