"""Minimum, maximum and clamp that compile to single ``vminps``/``vmaxps`` instructions.

``dr.minimum``/``dr.maximum`` follow IEEE 754-2019 (``llvm.minimum``/``llvm.maximum``: NaN
propagating, ``-0 < +0``), which the x86 backend expands to several instructions per call; in the
SDF kernels, made of little else, that is measurable. These helpers are that compare + blend.
A NaN in the second argument returns the first; a NaN in the first propagates. Gradients follow
the selected argument, as for ``dr.minimum``/``dr.maximum`` (at exact ties the first argument).
"""

from __future__ import annotations

import drjit as dr


def fmin(a, b):
    """``min(a, b)`` (see the module doc)."""
    return dr.select(b < a, b, a)


def fmax(a, b):
    """``max(a, b)`` (see the module doc)."""
    return dr.select(b > a, b, a)


def fclip(x, lo, hi):
    """``x`` clamped to ``[lo, hi]``; a NaN ``x`` stays NaN."""
    return fmin(fmax(x, lo), hi)
