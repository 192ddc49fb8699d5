"""First hits of a hard union by marching only the items a ray passes through.

Sphere tracing a union steps by ``min_i f_i``: near the surface of a dense body every item within
the cutoff is evaluated at every step, although the ray only ever meets the few items whose boxes
it passes through. :func:`cast` walks the box hierarchy of :class:`sdfcsg.program.accel.PrunedSDF` with
per-lane slab tests (a subtree is skipped when no lane of the SIMD packet enters its box before
the best hit so far); in each entered leaf one march covers the intervals of the leaf's items
along the ray, and a step takes the smallest distance of the items whose interval holds it.

Same results as :func:`sdfcsg.tracer.trace.sphere_trace` on the union, up to the hit tolerance: an item can
only satisfy ``f < eps t`` inside its lower-bound box grown by ``(beta + eps t) / alpha``, a step is
covered by the empty spheres of the items whose interval holds it, and it never passes the start
of a later interval.

It pays in dense bodies (many items near the surface); its cost is compile time: the kernel
holds each item's SDF twice (the cast and the union for the surface test). The hierarchy is
walked in a fixed order, not front to back; :data:`MAX_ITEMS` keeps larger unions, not measured,
on the union march.
"""

from __future__ import annotations

import drjit as dr
import numpy as np

from ..backend import Array3f, Bool, Float, UInt32
from .fastmath import fmax, fmin

#: Unions with more items keep the union march (see the module doc).
MAX_ITEMS = 256
#: Values per item in the box buffer: lo (3), hi (3), 1 / alpha, beta / alpha.
STRIDE = 8
#: Absolute padding of every box (float32 rounding of the primitive evaluation).
PAD = 1e-5


def padded_f32(lo, hi, pad: float = PAD):
    """float32 corners of the boxes ``[lo, hi]`` (any shape ending in 3) grown by ``pad`` and
    rounded outward, so the float32 box still holds the float64 one."""
    lo = (np.asarray(lo, np.float64) - pad).astype(np.float32)
    hi = (np.asarray(hi, np.float64) + pad).astype(np.float32)
    return np.nextafter(lo, np.float32(-np.inf)), np.nextafter(hi, np.float32(np.inf))


def item_boxes(boxes) -> np.ndarray:
    """The flat float32 buffer of the items' lower-bound boxes (``accel.bound_box`` tuples),
    padded and rounded outward (:func:`padded_f32`); unboxed items get an empty box."""
    out = np.zeros((len(boxes), STRIDE), np.float32)
    ok = np.array([b is not None for b in boxes])
    out[~ok, :3], out[~ok, 3:6] = np.inf, -np.inf
    if ok.any():
        bs = [b for b in boxes if b is not None]
        out[ok, :3], out[ok, 3:6] = padded_f32([b[0] for b in bs], [b[1] for b in bs])
        ab = np.array([(b[2], b[3]) for b in bs], np.float64)
        out[ok, 6], out[ok, 7] = 1.0 / ab[:, 0], ab[:, 1] / ab[:, 0]
    return out.ravel()


def safe_rcp(d):
    """``1 / d`` with zero components replaced by +-1e-30, so slab products are never 0 * inf."""
    return dr.rcp(dr.select(dr.abs(d) < 1e-30, dr.copysign(1e-30, d), d))


def _slab(oi, inv, lo, hi):
    t0 = dr.fma(lo, inv, -oi)  # (lo - o) / d
    t1 = dr.fma(hi, inv, -oi)
    tn, tf = fmin(t0, t1), fmax(t0, t1)
    return fmax(fmax(tn.x, tn.y), tn.z), fmin(fmin(tf.x, tf.y), tf.z)


def applicable(pr) -> bool:
    """Whether :func:`cast` should trace ``pr`` (a ``PrunedSDF``): its root is a pruned hard union
    of at most :data:`MAX_ITEMS` items, all with boxes."""
    plan = pr.plans.get(id(pr.body))
    return (plan is not None and not plan.loose and plan.item_buf is not None
            and len(plan.items) <= MAX_ITEMS)


def cast(pr, o, d, t_min, t_max, active, *, max_steps=256, eps=1e-4, min_step=1e-4):
    """Detached ``(t, hit, steps)`` of the rays ``o + t d`` against the body of ``pr`` (see the
    module doc); ``t`` is the first hit where ``hit`` (``t_max`` elsewhere), ``steps`` the
    marching steps of all leaves. Each leaf's march takes at most ``max_steps`` steps.
    Requires :func:`applicable`."""
    plan = pr.plans[id(pr.body)]
    with dr.suspend_grad():
        o, d = Array3f(o), Array3f(d)
        t_min, t_max, active = Float(t_min), Float(t_max), Bool(active)
        inv = safe_rcp(d)
        oi = o * inv  # slab planes as fma(plane, inv, -o inv)
        tol_far = eps * fmax(t_max, 1e-3)  # the largest hit tolerance of each lane
        D = pr.cutoff_at(o)
        ray = (o, d, inv, oi, t_min, tol_far)

        def visit(b, best, hit, steps):
            lo, hi, alpha, beta = b.vars
            grow = tol_far if beta is None else tol_far + beta
            if alpha is not None:
                grow = grow / alpha
            tn, tf = _slab(oi, inv, lo - grow, hi + grow)
            go = active & (fmax(tn, t_min) <= fmin(tf, best))

            def inner(best, hit, steps):
                for k in b.kids:
                    best, hit, steps = visit(k, best, hit, steps)
                if b.items:
                    best, hit, steps = _leaf(pr, plan, b.items, ray, D, best, hit, steps, max_steps, eps, min_step)
                return best, hit, steps

            return dr.if_stmt((best, hit, steps), go, inner, lambda b_, h, s: (b_, h, s),
                              arg_labels=("best", "hit", "steps"), label="sdfcsg.cast_node")

        return visit(plan.root, Float(t_max), Bool(False), UInt32(0))


def _leaf(pr, plan, idx, ray, D, best, hit, steps, max_steps, eps, min_step):
    """One march over the entered intervals of a leaf's items; a step takes the smallest distance
    of the items whose interval holds ``t``.

    Safe: an item can only be hit inside its interval (its grown box); steps are the smallest
    distance of the items holding ``t`` and never pass the start of a later interval (they jump
    onto it). So the first ``t`` with ``f < eps t`` is this leaf's first hit before ``best``."""
    o, d, inv, oi, t_min, tol_far = ray
    buf = plan.item_buf
    spans = []
    for i in idx:
        v = [dr.gather(Float, buf, UInt32(STRIDE * i + j)) for j in range(STRIDE)]
        grow = dr.fma(tol_far, v[6], v[7])  # (beta + eps t) / alpha
        tn, tf = _slab(oi, inv, Array3f(v[0], v[1], v[2]) - grow, Array3f(v[3], v[4], v[5]) + grow)
        t0, t1 = fmax(tn, t_min), fmin(tf, best)
        spans.append((i, dr.select(t0 <= t1, t0, dr.inf), t1))
    start = spans[0][1]
    end = spans[0][2]
    for _, t0, t1 in spans[1:]:
        start, end = fmin(start, t0), fmax(end, dr.select(dr.isinf(t0), -dr.inf, t1))

    def body(t, n, h, act):
        p = dr.fma(d, t, o)
        dist = dr.full(Float, dr.inf, dr.width(t))
        nxt = dr.full(Float, dr.inf, dr.width(t))
        for i, t0, t1 in spans:
            inside = (t0 <= t) & (t <= t1)
            # Blended, not branched: as fast (the items of a leaf are cheap against a branch per
            # item), and less LLVM time.
            dist = dr.select(inside, fmin(dist, pr.visit(plan.items[i], p, D, False, None)[0]), dist)
            nxt = dr.select(t0 > t, fmin(nxt, t0), nxt)
        h_now = act & (dist < eps * fmax(t, 1e-3))
        h |= h_now
        step = fmax(dist, min_step)
        t = dr.select(act & ~h_now, dr.select(nxt - t < step, nxt, t + step), t)
        n += 1
        act &= ~h_now & (t <= end) & (n < max_steps)
        return t, n, h, act

    go = start <= end
    t, n, h, _ = dr.while_loop((Float(start), UInt32(0), Bool(False), Bool(go)), lambda t, n, h, a: a, body,
                               labels=("t", "n", "h", "act"), label="sdfcsg.cast_leaf")
    return dr.select(h, t, best), hit | h, steps + n
