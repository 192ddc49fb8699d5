"""Forks of Mitsuba 3.9.1 code (``mitsuba/python/ad/integrators/common.py``, class ``ADIntegrator``)
used by the ``sdfcsg`` integrator, and its calls of Mitsuba's private block functions. Each
function names the one it forks; a Mitsuba upgrade must re-check them all here.
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi

from sdfcsg.backend import ArrayXf
from sdfcsg.tracer import trace

from .edits import EditOutput, affected, sample_affected
from .frame import state_of


def _splat_to_block(block, film, pos, **kw):
    # Mitsuba 3.9.1's private ADIntegrator._splat_to_block, as its render() calls it.
    mi.ad.integrators.common.ADIntegrator._splat_to_block(block, film, pos, **kw)


def sample_rays(integ, scene, sensor, sampler):
    """Fork of Mitsuba 3.9.1 ``ADIntegrator.sample_rays``: the same primary rays, generated with
    the lanes walking 4x4-pixel tiles (:func:`sdfcsg.tracer.trace.tile_order`), so a SIMD packet
    holds neighbouring rays from the start: the tiled march needs no regrouping kernel and no
    scatter back (the film splats by position, in any lane order). Falls back to Mitsuba's order
    (None) when the sampled size is not a multiple of the tile."""
    st = state_of(integ)
    st.lanes_tiled = False
    film = sensor.film()
    size = film.crop_size()
    border = film.rfilter().border_size() if film.sample_border() else 0
    w, h = int(size[0]) + 2 * border, int(size[1]) + 2 * border
    spp = sampler.sample_count()
    src = trace.tile_order(w * h * spp, (w, h))
    if src is None:
        return None
    st.lanes_tiled = True
    pixel = src // spp
    y = pixel // w
    pos = mi.Vector2i(mi.Int32(pixel - y * w), mi.Int32(y)) - border + mi.Vector2i(film.crop_offset())
    pos_f = mi.Vector2f(pos) + sampler.next_2d()
    scale = dr.rcp(mi.ScalarVector2f(size))
    uv = dr.fma(pos_f, scale, -mi.ScalarVector2f(film.crop_offset()) * scale)
    aperture = sampler.next_2d() if sensor.needs_aperture_sample() else mi.Vector2f(0.0)
    time = sensor.shutter_open()
    if sensor.shutter_open_time() > 0:
        time += sampler.next_1d() * sensor.shutter_open_time()
    wavelength = sampler.next_1d() if mi.is_spectral else 0.0
    with dr.resume_grad():
        ray, weight = sensor.sample_ray_differential(time=time, sample1=wavelength, sample2=uv, sample3=aperture)
    # A box filter splats at the pixel itself (as Mitsuba does: no random offset).
    return ray, weight, (mi.Vector2f(pos) if film.rfilter().is_box_filter() else pos_f)


def render(integ, scene, sensor=0, seed=0, spp=0, develop=True):
    """Fork of Mitsuba 3.9.1 ``ADIntegrator.render``; one sample per pixel of a box-filtered
    ``hdrfilm`` on tiled lanes (the usual case here) is written into the image block directly
    (:func:`direct_block`: one scatter of all channels, every pixel exactly once) instead of
    ``ImageBlock.put``'s filter weights and atomic adds. Other films, filters and sample counts
    go through ``ImageBlock.put``. An incremental frame (``Frame.keep``) traces only the lanes
    an edit can reach."""
    if not develop:
        raise ValueError("develop: must be true for this integrator (an AD integrator)")
    if isinstance(sensor, int):
        sensor = scene.sensors()[sensor]
    film = sensor.film()
    st = state_of(integ)
    frame = st.frame
    keep = frame.keep if frame is not None else None
    with dr.suspend_grad():
        if keep is not None and keep.data is None:  # the film is left as it was (direct_block)
            sampler, spp = prepare_sampler(sensor, seed, spp)
        else:
            sampler, spp = integ.prepare(sensor=sensor, seed=seed, spp=spp, aovs=integ.aov_names())
        ray, weight, pos = integ.sample_rays(scene, sensor, sampler)
        direct = st.lanes_tiled and spp == 1 and direct_film(film)
        if keep is not None and not direct:
            raise ValueError("incremental frame: needs one sample per pixel of a box-filtered hdrfilm "
                             "without border (sdfcsg.EditView checks this first)")
        if keep is None:
            active = mi.Bool(True)
            L, valid, aovs, _ = integ.sample(dr.ADMode.Primal, scene, sampler, ray, active=active)
        else:
            active = affected(integ, frame, scene, ray, keep)
            L, valid, aovs = sample_affected(integ, frame, scene, sampler, ray, active)
        alpha = dr.select(valid, mi.Float(1), mi.Float(0))
        image = None
        if direct:
            block, image = direct_block(integ, film, pos, L * weight, alpha, aovs, frame if keep is not None else None,
                                        active)
        else:
            block = film.create_block()
            block.set_coalesce(block.coalesce() and spp >= 4)
            _splat_to_block(block, film, pos, value=L * weight, weight=1.0, alpha=alpha, aovs=aovs,
                            wavelengths=ray.wavelengths)
        del sampler, ray, weight, pos, L, valid
        if block is None:  # an incremental frame that only keeps its image (see direct_block)
            return image
        film.put_block(block)  # (the film holds the frame too, as after Mitsuba's render)
        return film.develop() if image is None else image


def render_attached(integ, scene, sensor=0, seed=0, spp=0):
    """The first half of Mitsuba 3.9.1 ``ADIntegrator.render_backward`` (its pass, up to the
    developed image, with the AD graph attached), as a function of its own."""
    if isinstance(sensor, int):
        sensor = scene.sensors()[sensor]
    film = sensor.film()
    with dr.suspend_grad():
        sampler, spp = integ.prepare(sensor, seed, spp, integ.aov_names())
        ray, weight, pos = integ.sample_rays(scene, sensor, sampler)
        with dr.resume_grad():
            L, valid, aovs, _ = integ.sample(mode=dr.ADMode.Backward, scene=scene, sampler=sampler, ray=ray,
                                             active=mi.Bool(True))
            block = film.create_block()
            block.set_coalesce(block.coalesce() and spp >= 4)
            _splat_to_block(block, film, pos, value=L * weight, weight=1,
                            alpha=dr.select(valid, mi.Float(1), mi.Float(0)), aovs=aovs, wavelengths=ray.wavelengths)
            film.put_block(block)
            return film.develop()


def prepare_sampler(sensor, seed, spp):
    """Mitsuba 3.9.1 ``ADIntegrator.prepare`` without ``film.prepare``: the same seeded sampler
    (the same samples per lane), the film untouched (clearing it costs a memset per channel
    group when a frozen frame records the film's state)."""
    sampler = sensor.sampler().clone()
    if spp != 0:
        sampler.set_sample_count(spp)
    spp = sampler.sample_count()
    sampler.set_samples_per_wavefront(spp)
    film = sensor.film()
    size = film.crop_size()
    if film.sample_border():
        size += 2 * film.rfilter().border_size()
    sampler.seed(seed, dr.prod(size) * spp)
    return sampler, spp


def direct_film(film) -> bool:
    """Whether samples at integer pixel coordinates land on their pixel with weight 1 (an RGB
    hdrfilm with a box filter and no border: channels R, G, B, [A], W, AOVs)."""
    return (mi.is_rgb and not mi.is_polarized and str(film).startswith("HDRFilm[")
            and not mi.has_flag(film.flags(), mi.FilmFlags.Special) and film.rfilter().is_box_filter()
            and not film.sample_border())


def develops_directly(film) -> bool:
    """Whether a direct frame's kernel also writes the developed image (an RGB(A) film:
    ``develop()`` only divides by the weights, all 1; other pixel formats convert colours)."""
    return any(f"pixel_format = {pf}," in str(film) for pf in ("rgb", "rgba"))


def direct_channels(integ, film) -> int:
    """Channels of a directly written block (:func:`direct_block`): R, G, B, [A], W, AOVs."""
    return 4 + int(mi.has_flag(film.flags(), mi.FilmFlags.Alpha)) + len(integ.aov_names())


def direct_block(integ, film, pos, value, alpha, aovs, frame=None, active=True):
    """Mitsuba 3.9.1 ``ImageBlock.put`` of one sample per pixel with a box filter, without its
    weights and atomics. Every pixel of the crop gets exactly one lane (tiled lanes, spp=1), so
    the storage needs no clearing. ``frame``: an incremental frame (``frame.keep``, see
    :func:`sdfcsg.integrators.edits.affected`): only the ``active`` lanes are written, into copies
    of the previous frame's block and image; with ``keep.data`` None it keeps only the image (no
    block: the film is left as it was); the result goes to ``frame.keep_out``.

    Returns the block and, for an RGB(A) film outside incremental frames, the developed
    image too, written by the same kernel: ``film.develop()`` would divide by the weights
    (all 1) in a pass of its own."""
    keep = frame.keep if frame is not None else None
    w, h = (int(v) for v in film.crop_size())
    off = mi.ScalarPoint2i(film.crop_offset())
    chans = [value[0], value[1], value[2]]
    if mi.has_flag(film.flags(), mi.FilmFlags.Alpha):
        chans.append(alpha)
    chans += [mi.Float(1.0)] + list(aovs)
    c = len(chans)
    assert c == direct_channels(integ, film)
    p = mi.Vector2i(pos) - mi.Vector2i(off)
    data = None
    if keep is None or keep.data is not None:
        data = dr.empty(mi.Float, w * h * c) if keep is None else mi.Float(keep.data)  # (copied on write)
        # One scatter of all channels (interleaved, as the block stores them): separate scatters
        # into one target would each end the kernel.
        dr.scatter(data, ArrayXf(*chans), mi.UInt32(p.y * w + p.x), active)
    image = None
    if develops_directly(film):
        shown = chans[:c - 1 - len(aovs)] + list(aovs)  # all but the weight
        image = dr.empty(mi.Float, w * h * len(shown)) if keep is None else mi.Float(keep.image)
        dr.scatter(image, ArrayXf(*shown), mi.UInt32(p.y * w + p.x), active)
    if keep is not None:
        lane_t, frame.lane_t = frame.lane_t, None
        out = frame.keep_out = EditOutput(data, image, mi.Bool(active), dr.select(active, lane_t, keep.t))
        dr.schedule(out.t, out.mask)  # with the block's scatter (not a second trace)
    if image is not None:
        image = mi.TensorXf(image, (h, w, len(shown)))
    if data is None:
        return None, image
    block = mi.ImageBlock(mi.TensorXf(data, (h, w, c)), offset=off, rfilter=film.rfilter(), border=False,
                          normalize=False, coalesce=False)
    return block, image
