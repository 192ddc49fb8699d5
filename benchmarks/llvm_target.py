"""Have Dr.Jit's LLVM backend generate AVX2 code on any x86 CPU, to measure the AVX2-only
machines' compile and run times (issue 21) on an AVX-512 one.

``jit_llvm_set_target`` of ``libdrjit-core`` is not exposed in Python, so it is called through
ctypes; call :func:`force_avx2` after ``import sdfcsg`` and before the first kernel.
"""

from __future__ import annotations

import ctypes
import os

#: CPU name, features and vector width of the generated code: a Haswell-class AVX2 machine.
AVX2_TARGET = (b"haswell", b"+avx,+avx2,+fma,+f16c,+bmi,+bmi2,+lzcnt,+popcnt,+sse4.2", 8)


def force_avx2() -> int:
    """Generate AVX2 code of width 8 from now on; returns the vector width the backend reports."""
    import drjit as dr

    lib = ctypes.CDLL(os.path.join(os.path.dirname(dr.__file__), "libdrjit-core.so"))
    set_target = lib._Z19jit_llvm_set_targetPKcS0_j  # jit_llvm_set_target(const char*, const char*, uint32_t)
    set_target.argtypes = [ctypes.c_char_p, ctypes.c_char_p, ctypes.c_uint32]
    set_target.restype = None
    width = lib._Z21jit_llvm_vector_widthv  # uint32_t jit_llvm_vector_width()
    width.restype = ctypes.c_uint32
    set_target(*AVX2_TARGET)
    return int(width())
