"""Size limits of a frame and the checks of the arguments that set it (resolution, spp, seed).

The rendering API (:mod:`sdfcsg.render`), recorded frames (:mod:`sdfcsg.frozen`), ``fit`` and
the CLI check the same arguments, so the checks live below all of them.
"""

from __future__ import annotations

import numpy as np

#: Largest image (pixels): the film holds 5-12 float32 channels per pixel.
MAX_PIXELS = 2**26
#: Most samples one frame may take (resolution x spp). Mitsuba refuses more than 2^32; this
#: bound keeps a single frame to minutes of rendering (the CLI renders larger counts in passes).
MAX_FRAME_SAMPLES = 2**30
#: Most samples per pixel of one render (the CLI's passes together).
MAX_SPP = 2**16


def check_resolution(resolution, name: str = "resolution") -> tuple[int, int]:
    try:
        w, h = resolution
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected (width, height), got {resolution!r}") from None
    for v in (w, h):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v <= 0:
            raise ValueError(f"{name}: expected two positive integers, got {resolution!r}")
    w, h = int(w), int(h)
    if w * h > MAX_PIXELS:
        raise ValueError(f"{name}: {w}x{h} is {w * h:,} pixels, more than the limit of {MAX_PIXELS:,} "
                         "(8192x8192; the film alone would take gigabytes)")
    return w, h


def check_spp(spp, name: str = "spp") -> int:
    if isinstance(spp, bool) or not isinstance(spp, (int, np.integer)) or spp <= 0:
        raise ValueError(f"{name}: expected a positive integer, got {spp!r}")
    if spp > MAX_SPP:
        raise ValueError(f"{name}: at most {MAX_SPP} samples per pixel, got {spp}")
    return int(spp)


def check_seed(seed, name: str = "seed") -> int:
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= seed < 2**32:
        raise ValueError(f"{name}: expected an integer in [0, 2^32), got {seed!r}")
    return int(seed)


def check_frame(resolution, spp, name: str = "spp") -> None:
    """Refuse a frame of more than :data:`MAX_FRAME_SAMPLES` samples before anything is traced
    (Mitsuba's own refusal comes from inside a recording, as a frozen-function error)."""
    w, h = resolution
    n = w * h * spp
    if n > MAX_FRAME_SAMPLES:
        raise ValueError(f"{name}: {w}x{h} pixels x {spp} spp = {n:,} samples in one frame, more than the limit "
                         f"of {MAX_FRAME_SAMPLES:,}; lower spp or the resolution, or render in passes "
                         "(as `sdfcsg render` does) and average them")
