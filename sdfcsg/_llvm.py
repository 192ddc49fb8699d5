"""Pick a working system libLLVM for Dr.Jit's LLVM backend before drjit is imported.

Dr.Jit loads libLLVM when it is first imported. On Debian 12 the default LLVM 15/16 abort the
process on ``dr.minimum``/``dr.maximum`` ("Cannot select ... fminimum") and LLVM 14 is refused,
so sdfcsg looks for LLVM >= 17 (19 preferred), points ``DRJIT_LIBLLVM_PATH`` at it, and
otherwise raises one clear error instead of letting the process crash later.
"""

from __future__ import annotations

import glob
import os
import re
import sys

MIN_VERSION = 17
PREFERRED = 19
FIX = ("install a newer libLLVM, e.g. `apt-get install -y libllvm19` (Debian 12), "
       "or set DRJIT_LIBLLVM_PATH to a libLLVM.so of version >= 17")

_SEARCH_DIRS = [
    "/usr/lib/x86_64-linux-gnu", "/usr/lib/aarch64-linux-gnu", "/lib/x86_64-linux-gnu",
    "/usr/lib64", "/usr/lib", "/usr/local/lib", "/opt/homebrew/opt/llvm/lib", "/usr/local/opt/llvm/lib",
]


class LLVMError(ImportError):
    """No usable libLLVM for Dr.Jit's LLVM backend."""


def llvm_version(path: str) -> int | None:
    """Major version encoded in a libLLVM file name (``libLLVM-19.so``, ``libLLVM.so.19.1``)."""
    name = os.path.basename(os.path.realpath(path))
    for pat in (r"libLLVM-(\d+)", r"libLLVM\.so\.(\d+)", r"libLLVM\.(\d+)\.dylib"):
        m = re.search(pat, name)
        if m:
            return int(m.group(1))
    m = re.search(r"llvm-(\d+)", path)
    return int(m.group(1)) if m else None


def candidates(ldconfig: bool = True) -> list[str]:
    """All libLLVM shared libraries found on this system (``ldconfig=False``: the usual folders only)."""
    found = set()
    for d in _SEARCH_DIRS + sorted(glob.glob("/usr/lib/llvm-*/lib")):
        found.update(glob.glob(os.path.join(d, "libLLVM*.so*")))
        found.update(glob.glob(os.path.join(d, "libLLVM*.dylib")))
    if ldconfig:
        import subprocess  # only here: it costs a few ms of every import

        try:
            out = subprocess.run(["ldconfig", "-p"], capture_output=True, text=True, timeout=5).stdout
            found.update(re.findall(r"=>\s*(\S*libLLVM\S*)", out))
        except (OSError, subprocess.SubprocessError):
            pass
    return sorted(p for p in found if os.path.exists(p))


def _best(paths: list[str]) -> str | None:
    good = [(p, llvm_version(p)) for p in paths]
    good = [(p, v) for p, v in good if v is not None and v >= MIN_VERSION]
    if not good:
        return None
    # Prefer the measured-good version, then the newest.
    good.sort(key=lambda pv: (pv[1] != PREFERRED, -pv[1], len(pv[0])))
    return good[0][0]


def best_candidate() -> str | None:
    # The usual folders first: asking ldconfig starts a process at every import.
    return _best(candidates(ldconfig=False)) or _best(candidates())


def loaded_llvm() -> str | None:
    """Path of the libLLVM mapped into this process, if any (Linux only)."""
    try:
        with open("/proc/self/maps") as f:
            maps = f.read()
    except OSError:
        return None
    m = re.search(r"(/\S*libLLVM\S*)", maps)
    return m.group(1) if m else None


def ensure_llvm(drjit_loaded: bool | None = None) -> str | None:
    """Make sure drjit will use (or already uses) libLLVM >= 17; return its path."""
    if drjit_loaded is None:
        drjit_loaded = "drjit" in sys.modules
    if drjit_loaded:
        path = loaded_llvm()
        v = llvm_version(path) if path else None
        if path is not None and v is not None and v < MIN_VERSION:
            raise LLVMError(f"sdfcsg: drjit was imported before sdfcsg and loaded {path} (LLVM {v}), "
                            f"which crashes on dr.minimum/dr.maximum; {FIX}, and import sdfcsg first.")
        return path
    env = os.environ.get("DRJIT_LIBLLVM_PATH")
    if env:
        v = llvm_version(env)
        if not os.path.exists(env):
            raise LLVMError(f"sdfcsg: DRJIT_LIBLLVM_PATH={env} does not exist; {FIX}.")
        if v is not None and v < MIN_VERSION:
            raise LLVMError(f"sdfcsg: DRJIT_LIBLLVM_PATH={env} is LLVM {v}, which Dr.Jit cannot use "
                            f"safely (needs >= {MIN_VERSION}); {FIX}.")
        return env
    path = best_candidate()
    if path is None:
        have = ", ".join(f"{os.path.basename(p)}" for p in candidates()) or "none"
        raise LLVMError(f"sdfcsg: no usable libLLVM found (found: {have}; need version >= {MIN_VERSION}); {FIX}.")
    os.environ["DRJIT_LIBLLVM_PATH"] = path
    return path
