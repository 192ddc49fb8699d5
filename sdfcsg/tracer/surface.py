"""Surface tests, gradients and shading terms of an SDF at traced hits, as pure Dr.Jit functions.

An ``sdf`` is an :class:`sdfcsg.program.program.SDFProgram` or any callable mapping an ``Array3f``
of points to a ``Float`` of signed distances (e.g. ``node.distance``); the soft shadow's
``cutoff`` mode calls it as ``sdf(p, cutoff)``, as programs take it. :mod:`sdfcsg.tracer.trace`
re-exports these names.
"""

from __future__ import annotations

import drjit as dr

from ..backend import Array3f, Bool, Float, UInt32
from ..program.fastmath import fclip, fmax, fmin

#: Tetrahedral stencil for 4-tap gradients: sum_i k_i f(p + h k_i) ~= 4 h grad f(p).
_TETRA = ((1.0, -1.0, -1.0), (-1.0, -1.0, 1.0), (-1.0, 1.0, -1.0), (1.0, 1.0, 1.0))

def is_surface(sdf, o, d, t, hit, eps=1e-4, h=1e-3, loop=False, return_gradient=False):
    """Keep hits with solid behind them: f < 0 a little way inside along -grad f, or a little
    way further along the ray (the probe of :func:`surface_ahead`, for hits on creases and seams
    whose gradient straddles them).

    A zero set without interior (``a - a`` is ``|f_a|``: it touches zero on a's surface but is
    never negative) stops the march like a surface would; this probe rejects it. The probe depth
    ``(|f| + 4 eps t) / |grad f|`` reaches the inside also where smooth blends make |grad f| < 1.
    ``loop``: evaluate the SDF taps in symbolic loops (one SDF copy each, see :func:`gradient`).
    ``return_gradient``: also return the gradient estimate at the hit (for normals).
    """
    with dr.suspend_grad():
        p = dr.fma(dr.detach(d), dr.detach(t), dr.detach(o))
        g = gradient(sdf, p, h, loop=loop, active=hit)
        glen = dr.sqrt(fmax(dr.squared_norm(g), 1e-20))
        if loop:
            ok = hit & (_probe_loop(sdf, p, g, glen, eps * fmax(dr.detach(t), 1e-3), hit) < 0.0)
        else:
            f = sdf(p)
            delta = (dr.abs(f) + 4.0 * eps * fmax(dr.detach(t), 1e-3) + 1e-5) / fmax(glen, 0.1)
            ok = hit & (sdf(p - g * (delta / glen)) < 0.0)
        ahead = sdf(dr.fma(dr.detach(d), dr.detach(t) + _ahead_depth(eps, dr.detach(t)), dr.detach(o))) < 0.0
        ok |= hit & ahead
        return (ok, g) if return_gradient else ok


def _probe_loop(sdf, p, g, glen, tol, active):
    """``is_surface``'s two evaluations, f(p) then the probe below it, as one loop (one SDF copy)."""
    def body(i, f0, f):
        delta = (dr.abs(f0) + 4.0 * tol + 1e-5) / fmax(glen, 0.1)
        f = sdf(dr.select(i == 0, p, p - g * (delta / glen)))
        return i + 1, dr.select(i == 0, f, f0), f

    active = Bool(active)
    _, _, f = dr.while_loop((UInt32(0), Float(0.0), Float(0.0)), lambda i, f0, f: (i < 2) & active, body,
                            labels=("i", "f0", "f"), label="sdfcsg.probe")
    return f


#: Depth of the probe ahead of a hit (:func:`surface_ahead`), in hit tolerances (``eps t``).
AHEAD = 8.0


def _ahead_depth(eps, t):
    return dr.fma(AHEAD * eps, fmax(t, 1e-3), 1e-5)


def surface_loop(sdf, o, d, t, hit, eps=1e-4, h=1e-3, sdf_albedo=None, ahead=True):
    """:func:`is_surface`, the gradient there and (optionally) the albedo, in one symbolic loop.

    Six evaluations of one SDF copy: the four gradient taps, ``f(p)`` and the probe below ``p``.
    ``sdf_albedo``: a callable ``p -> (f, albedo)`` used instead of ``sdf``, so the albedo at ``p``
    comes from the same copy (no separate albedo evaluation in the kernel). Detached.

    ``ahead``: hits whose probe below ``p`` finds no solid get a seventh evaluation, the probe of
    :func:`surface_ahead` (solid a little way further along the ray), and are kept where it finds
    one. The taps of a hit on a crease or a CSG seam can straddle it: their gradient is short and
    turned, the probe along it then ends outside, and the tracer would leave a pinhole in the
    solid (where the mesh booleans' render has a surface). SIMD packets without such a lane skip
    the extra step.
    Returns ``(hit, gradient, albedo or None)``.
    """
    with dr.suspend_grad():
        o, d, t = dr.detach(o), dr.detach(d), Float(dr.detach(t))
        p = dr.fma(d, t, o)
        tol = eps * fmax(t, 1e-3)
        q_ahead = dr.fma(d, t + _ahead_depth(eps, t), o)
        active = Bool(hit)

        def body(i, g, f0, f, c):
            glen = dr.sqrt(fmax(dr.squared_norm(g), 1e-20))
            delta = (dr.abs(f0) + 4.0 * tol + 1e-5) / fmax(glen, 0.1)
            k = tetra(i)
            q = dr.select(i < 4, dr.fma(k, h, p), dr.select(i == 4, p, p - g * (delta / glen)))
            q = dr.select(i == 6, q_ahead, q)
            if sdf_albedo is None:
                fq, cq = sdf(q), c
            else:
                fq, cq = sdf_albedo(q)
            g = dr.select(i < 4, g + k * (fq * (0.25 / h)), g)
            return i + 1, g, dr.select(i == 4, fq, f0), fq, dr.select(i == 4, Array3f(cq), c)

        def cond(i, g, f0, f, c):
            return active & ((i < 6) | ((i == 6) & (f >= 0.0))) if ahead else active & (i < 6)

        state = (UInt32(0), Array3f(0.0), Float(0.0), Float(0.0), Array3f(0.0))
        _, g, _, f, c = dr.while_loop(state, cond, body, labels=("i", "g", "f0", "f", "c"), label="sdfcsg.surface")
        return hit & (f < 0.0), g, (c if sdf_albedo is not None else None)


def surface_ahead(sdf, o, d, t, hit, eps=1e-4, h=1e-3):
    """:func:`surface_loop`'s hit test, for frames that need no gradient (depth or mask only).

    The same hits (a probe below ``p`` along the gradient, or one a little way further along
    the ray: ``f < 0`` at ``t + AHEAD eps t + 1e-5``), tested in the other order: the probe
    ahead first, one evaluation, which a face hit at ``|cos| > 1 / AHEAD`` passes; only the
    other hits (grazing ones, parts thinner than the probe depth, zero sets without interior)
    take the gradient taps and the probe below, in a loop that SIMD packets without such a lane
    skip. Detached; returns ``(hit, None, None)``, as ``surface_loop`` without the gradient.
    """
    with dr.suspend_grad():
        o, d, t = dr.detach(o), dr.detach(d), Float(dr.detach(t))
        hit = Bool(hit)
        ahead = hit & (sdf(dr.fma(d, t + _ahead_depth(eps, t), o)) < 0.0)
        rest, _, _ = surface_loop(sdf, o, d, t, hit & ~ahead, eps, h, ahead=False)
        return ahead | rest, None, None


def tap_loop(point, weight, count, sdf, acc, label, active=True, cutoff=None):
    """``acc + sum_i weight(i, sdf(point(i)))`` for i < count in a symbolic loop (detached): the
    SDF is emitted once instead of once per tap, which keeps kernels of large trees small.
    Inactive lanes keep ``acc`` (SIMD packets without active lanes skip the loop). ``cutoff``:
    ``i -> c``, calls ``sdf(point(i), c)`` (the value only matters below ``c``)."""
    active = Bool(active)
    with dr.suspend_grad():
        def body(i, acc):
            f = sdf(point(i)) if cutoff is None else sdf(point(i), cutoff(i))
            return i + 1, acc + weight(i, f)

        _, acc = dr.while_loop((UInt32(0), acc), lambda i, acc: (i < count) & active, body, labels=("i", "acc"),
                               label=label)
    return acc


def tetra(i):
    """``_TETRA[i]`` for a Dr.Jit index."""
    return Array3f(dr.select((i == 0) | (i == 3), 1.0, -1.0), dr.select(i >= 2, 1.0, -1.0),
                   dr.select((i == 1) | (i == 3), 1.0, -1.0))


def gradient(sdf, p, h=1e-3, loop=False, active=True):
    """Tetrahedral 4-tap estimate of grad f(p) (not normalized); differentiable if ``sdf`` is.

    ``loop``: evaluate the taps in a symbolic loop, so the kernel holds one copy of the SDF
    instead of four (compile time of large trees); detached, no derivatives; lanes outside
    ``active`` get 0.
    """
    if loop:
        g = tap_loop(lambda i: dr.fma(tetra(i), h, p), lambda i, f: tetra(i) * f, 4, sdf, Array3f(0.0),
                      "sdfcsg.gradient", active)
        return g * (0.25 / h)
    g = Array3f(0.0)
    for k in _TETRA:
        kv = Array3f(*k)
        g += kv * sdf(dr.fma(kv, h, p))
    return g * (0.25 / h)


def unit(v):
    """``v / |v|``, finite (zero) where ``v`` vanishes."""
    return v * dr.rsqrt(fmax(dr.squared_norm(v), 1e-20))


def normal(sdf, p, h=1e-3, loop=False, active=True):
    """Unit outward surface normal from the tetrahedral gradient (``loop``, ``active``: see
    :func:`gradient`)."""
    return unit(gradient(sdf, p, h, loop=loop, active=active))


def reattach(sdf, o, d, t, h=1e-3, min_cos=0.05):
    """Hit distance with AD attached: ``t - (f(p) - detach f(p)) / dot(grad f, d)``.

    The primal value stays the traced ``t``; derivatives follow the implicit function theorem
    (dt/dθ = -∂f/∂θ / dot(∇f, d)). ``dot(∇f, d)`` is clamped to at most ``-min_cos`` so grazing
    hits (silhouettes) do not produce unbounded gradients; silhouette terms need other means.
    """
    t = dr.detach(t)
    p = dr.fma(dr.detach(d), t, dr.detach(o))
    with dr.suspend_grad():
        denom = fmin(dr.dot(gradient(sdf, p, h), dr.detach(d)), -min_cos)
    f = sdf(p)
    return t - (f - dr.detach(f)) / denom


def ambient_occlusion(sdf, p, n, samples=5, step=0.05, strength=1.0, loop=False, active=True, cutoff=False):
    """SDF ambient occlusion in [0, 1] from ``samples`` taps along the normal.

    Tap i at height h_i = i * step compares the free distance f(p + n h_i) with h_i: on an
    isolated convex surface they are equal (AO = 1), in creases f < h_i darkens.
    ``loop``: the taps run in a symbolic loop (one SDF copy in the kernel; detached; lanes
    outside ``active`` get 1). ``cutoff`` (with ``loop``): call ``sdf(p, h_i)``: a tap only
    needs f below its height (a lower bound at least h_i adds nothing either).
    """
    if loop:
        def weight(i, f):
            h = Float(i + 1) * step
            return fmax(h - f, 0.0) / h

        occ = tap_loop(lambda i: dr.fma(n, Float(i + 1) * step, p), weight, samples, sdf, Float(0.0), "sdfcsg.ao",
                        active, cutoff=(lambda i: Float(i + 1) * step) if cutoff else None)
        return fclip(1.0 - strength * occ / samples, 0.0, 1.0)
    occ = Float(0.0)
    for i in range(1, samples + 1):
        h = i * step
        occ += fmax(h - sdf(dr.fma(n, h, p)), 0.0) / h
    return fclip(1.0 - strength * occ / samples, 0.0, 1.0)


def penumbra(res):
    """Shadow factor from the raw soft-shadow minimum ``min(k f / t)``: clipped to [0, 1] and
    smoothstepped (a softer penumbra edge). Shared by the march and its derivative."""
    res = fclip(res, 0.0, 1.0)
    return res * res * (3.0 - 2.0 * res)


def soft_shadow(sdf, o, d, t_min, t_max, active=True, *, k=16.0, max_steps=64, min_step=1e-3, max_step=0.5,
                cutoff=False, return_argmin=False):
    """Soft shadow factor in [0, 1] toward ``d`` (1 = unoccluded), after Inigo Quilez.

    Marches o + t d for t in [t_min, t_max] and keeps ``min(k f / t)``: ``k`` is the hardness
    (larger = sharper penumbrae). Detached; returns 1 for inactive lanes.
    ``cutoff``: call ``sdf(p, t / k)``: the result only matters where ``f < t / k``, so a pruned
    evaluator (``sdfcsg.program.accel``) may return any lower bound ``>= t / k`` elsewhere.
    ``return_argmin``: also return the raw minimum ``min(k f / t)`` (before the clip and the
    smoothstep) and the step ``t*`` where it was taken (0 where no step set it), for
    :func:`sdfcsg.tracer.visibility.shadow_derivative`.
    """
    with dr.suspend_grad():
        o, d = Array3f(dr.detach(o)), Array3f(dr.detach(d))
        t = Float(dr.detach(t_min))
        t_max = Float(dr.detach(t_max))
        res = Float(1.0)
        t_arg = Float(0.0)
        active = Bool(active) & (t < t_max)
        i = UInt32(0)

        def cond(t, i, res, t_arg, active):
            return active

        def body(t, i, res, t_arg, active):
            f = sdf(dr.fma(d, t, o), t * (1.0 / k)) if cutoff else sdf(dr.fma(d, t, o))
            r = k * f / t
            better = active & (r < res)
            res = dr.select(better, r, res)
            t_arg = dr.select(better, t, t_arg)
            t = dr.select(active, t + fclip(f, min_step, max_step), t)
            i += 1
            active &= (t < t_max) & (i < max_steps) & (res > 1e-3)
            return t, i, res, t_arg, active

        t, i, res, t_arg, active = dr.while_loop((t, i, res, t_arg, active), cond, body,
                                                 labels=("t", "i", "res", "t_arg", "active"),
                                                 label="sdfcsg.soft_shadow")
        raw = res
        factor = penumbra(res)
    if return_argmin:
        return factor, raw, t_arg
    return factor
