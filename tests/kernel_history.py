"""The JIT kernels a piece of code launches (Dr.Jit's kernel history), for the tests that check
that a new structure reuses compiled kernels."""

import drjit as dr


def jit_kernels(f):
    """``(f(), [kernel history entries of type JIT])`` of one call of ``f`` (entries carry
    ``hash`` and ``cache_hit``)."""
    was = dr.flag(dr.JitFlag.KernelHistory)
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        dr.kernel_history()
        out = f()
        return out, [k for k in dr.kernel_history() if k["type"] == dr.KernelType.JIT]
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, was)
