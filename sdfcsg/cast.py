"""First hits of a hard union by tracing its items one by one (ray casting through the hierarchy).

Sphere tracing a union steps by ``min_i f_i``: near the surface of a dense body every item within
the cutoff is evaluated at every step, although the ray only ever meets the few items whose boxes
it passes through. The first hit of a union is the nearest of its items' first hits, so
:func:`cast` walks the box hierarchy of :class:`sdfcsg.accel.PrunedSDF` with per-lane slab tests
(a subtree is skipped when no lane of the SIMD packet enters its box before the best hit so far)
and sphere-traces each entered item with its own SDF inside its box interval.

Same results as :func:`sdfcsg.trace.sphere_trace` on the union, up to the hit tolerance: an item can
only satisfy ``f < eps t`` inside its lower-bound box grown by ``(beta + eps t) / alpha``, and its
march covers that interval with empty spheres of its own SDF (a lower bound of the distance to
that item). Used by ``sphere_trace`` for evaluators whose root is a pruned union with no unboxed
item; anything else keeps the union march.
"""

from __future__ import annotations

import drjit as dr
import numpy as np
from drjit.llvm.ad import Array3f, Bool, Float, UInt32

from .fastmath import fmax, fmin

#: Values per item in the box buffer: lo (3), hi (3), 1 / alpha, beta / alpha.
STRIDE = 8


def item_boxes(boxes, pad: float) -> np.ndarray:
    """The flat float32 buffer of the items' lower-bound boxes (``accel.bound_box`` tuples),
    rounded outward and padded by ``pad``; unboxed items get an empty box."""
    out = np.zeros((len(boxes), STRIDE), np.float32)
    for i, b in enumerate(boxes):
        if b is None:
            out[i, :3], out[i, 3:6] = np.inf, -np.inf
            continue
        lo, hi, alpha, beta = b
        out[i, :3] = np.nextafter((np.asarray(lo, np.float64) - pad).astype(np.float32), np.float32(-np.inf))
        out[i, 3:6] = np.nextafter((np.asarray(hi, np.float64) + pad).astype(np.float32), np.float32(np.inf))
        out[i, 6], out[i, 7] = 1.0 / alpha, beta / alpha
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
    """Whether :func:`cast` can trace ``pr`` (a ``PrunedSDF``): its root is a pruned hard union
    whose items all have boxes."""
    plan = pr.plans.get(id(pr.body))
    return plan is not None and not plan.loose and plan.item_buf is not None


def cast(pr, o, d, t_min, t_max, active, *, max_steps=256, eps=1e-4, min_step=1e-4):
    """Detached ``(t, hit, steps)`` of the rays ``o + t d`` against the body of ``pr`` (see the
    module doc); ``t`` is the first hit where ``hit`` (``t_max`` elsewhere), ``steps`` the SDF
    evaluations of all item marches. Each item march takes at most ``max_steps`` steps.
    Requires :func:`applicable`."""
    plan = pr.plans[id(pr.body)]
    items, buf = plan.items, plan.item_buf
    with dr.suspend_grad():
        o, d = Array3f(o), Array3f(d)
        t_min, t_max, active = Float(t_min), Float(t_max), Bool(active)
        inv = safe_rcp(d)
        oi = o * inv  # slab planes as fma(plane, inv, -o inv)
        tol_far = eps * fmax(t_max, 1e-3)  # the largest hit tolerance of each lane
        D = pr._cutoff(o, None)

        def item_fn(i):
            return lambda p: pr._ev(items[i], p, D, False)[0]

        def leaf(i, best, hit, steps):
            k = UInt32(STRIDE * i)
            v = [dr.gather(Float, buf, k + j) for j in range(STRIDE)]
            grow = dr.fma(tol_far, v[6], v[7])  # (beta + eps t) / alpha
            tn, tf = _slab(oi, inv, Array3f(v[0], v[1], v[2]) - grow, Array3f(v[3], v[4], v[5]) + grow)
            t0, t1 = fmax(tn, t_min), fmin(tf, best)
            go = active & (t0 <= t1)
            return dr.if_stmt((best, hit, steps), go, lambda b, h, s: _march(item_fn(i), o, d, t0, t1, b, h, s,
                                                                             max_steps, eps, min_step),
                              lambda b, h, s: (b, h, s), arg_labels=("best", "hit", "steps"),
                              label="sdfcsg.cast_item")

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
                for i in b.items:
                    best, hit, steps = leaf(i, best, hit, steps)
                return best, hit, steps

            return dr.if_stmt((best, hit, steps), go, inner, lambda b_, h, s: (b_, h, s),
                              arg_labels=("best", "hit", "steps"), label="sdfcsg.cast_node")

        best, hit, steps = visit(plan.root, Float(t_max), Bool(False), UInt32(0))
        return best, hit, steps


def _march(f, o, d, t0, t1, best, hit, steps, max_steps, eps, min_step):
    """Plain sphere trace of one item from t0 to t1 (<= best); a hit replaces best."""

    def body(t, i, h, act):
        dist = f(dr.fma(d, t, o))
        h_now = dist < eps * fmax(t, 1e-3)
        h |= act & h_now
        t = dr.select(act & ~h_now, t + fmax(dist, min_step), t)
        i += 1
        act &= ~h_now & (t <= t1) & (i < max_steps)
        return t, i, h, act

    t, i, h, _ = dr.while_loop((Float(t0), UInt32(0), Bool(False), Bool(True)), lambda t, i, h, a: a, body,
                               labels=("t", "i", "h", "act"), label="sdfcsg.cast_march")
    return dr.select(h, t, best), hit | h, steps + i
