"""The Dr.Jit backend and the Mitsuba variant sdfcsg computes with: the one module that names them.

``SDFCSG_VARIANT`` chooses the variant when sdfcsg is imported: ``llvm_ad_rgb`` (the default,
CPU) or ``cuda_ad_rgb`` (GPU). Other modules take their array types (``Float``, ``Array3f``, ...)
from here and Mitsuba from :func:`mitsuba`, so the choice reaches every kernel.
"""

from __future__ import annotations

import importlib
import os

import drjit as dr

ENV = "SDFCSG_VARIANT"
DEFAULT = "llvm_ad_rgb"
#: Supported variants and the Dr.Jit backend of each.
VARIANTS = {"llvm_ad_rgb": "llvm", "cuda_ad_rgb": "cuda"}
#: The Mitsuba plugins of sdfcsg: they register themselves when imported, so they are found by
#: name, as Mitsuba finds its own, and the backend depends on none of their code.
PLUGINS = "sdfcsg.integrators"


class VariantError(ImportError):
    """``SDFCSG_VARIANT`` names an unknown or unavailable variant."""


def _choose(value: str | None) -> str:
    name = (value or "").strip() or DEFAULT
    if name not in VARIANTS:
        raise VariantError(f"sdfcsg: {ENV}={value!r} is not a supported variant; expected one of "
                           f"{', '.join(VARIANTS)} (unset: {DEFAULT})")
    if VARIANTS[name] == "cuda" and not dr.has_backend(dr.JitBackend.CUDA):
        raise VariantError(f"sdfcsg: {ENV}={name} asks for Dr.Jit's CUDA backend, which is not available "
                           "here (no CUDA driver or GPU found); unset it to use llvm_ad_rgb on the CPU")
    return name


VARIANT = _choose(os.environ.get(ENV))
#: The Dr.Jit backend of :data:`VARIANT`: ``"llvm"`` or ``"cuda"``.
BACKEND = VARIANTS[VARIANT]
JIT_BACKEND = dr.JitBackend.CUDA if BACKEND == "cuda" else dr.JitBackend.LLVM

if BACKEND == "cuda":
    from drjit.cuda.ad import Array3f, Array3f64, ArrayXf, Bool, Float, Float64, Int32, UInt32
else:
    from drjit.llvm.ad import Array3f, Array3f64, ArrayXf, Bool, Float, Float64, Int32, UInt32

__all__ = ["ENV", "DEFAULT", "VARIANTS", "VARIANT", "BACKEND", "JIT_BACKEND", "VariantError", "variant",
           "set_default_variant", "mitsuba", "Array3f", "Array3f64", "ArrayXf", "Bool", "Float", "Float64",
           "Int32", "UInt32"]


def variant() -> str:
    """The Mitsuba variant sdfcsg renders with (``llvm_ad_rgb`` or ``cuda_ad_rgb``)."""
    return VARIANT


def set_default_variant():
    """``mitsuba`` with sdfcsg's variant set, unless the user chose a variant already."""
    import mitsuba as mi

    if mi.variant() is None:
        mi.set_variant(VARIANT)
    return mi


def mitsuba():
    """``mitsuba`` with sdfcsg's variant set and the sdfcsg plugins registered."""
    import mitsuba as mi

    if mi.variant() != VARIANT:
        mi.set_variant(VARIANT)
    importlib.import_module(PLUGINS)
    return mi
