"""The libLLVM check that runs at ``import sdfcsg``."""

# Private module: sdfcsg._llvm, the libLLVM loader that runs at import (no public interface).

import os
import subprocess
import sys

import pytest

from sdfcsg import _llvm


@pytest.mark.parametrize("path, version", [
    ("/usr/lib/x86_64-linux-gnu/libLLVM-19.so", 19),
    ("/lib/x86_64-linux-gnu/libLLVM.so.19.1", 19),
    ("/usr/lib/x86_64-linux-gnu/libLLVM-15.so.1", 15),
    ("/usr/lib/llvm-18/lib/libLLVM.so", 18),
    ("/opt/homebrew/opt/llvm/lib/libLLVM.20.dylib", 20),
    ("/usr/lib/libfoo.so", None),
])
def test_version_from_file_name(path, version):
    assert _llvm.llvm_version(path) == version


def test_best_candidate_prefers_19_and_rejects_old(monkeypatch):
    monkeypatch.setattr(_llvm, "candidates", lambda ldconfig=True: ["/x/libLLVM-15.so", "/x/libLLVM-14.so",
                                                                    "/x/libLLVM-20.so", "/x/libLLVM-19.so"])
    assert _llvm.best_candidate() == "/x/libLLVM-19.so"
    monkeypatch.setattr(_llvm, "candidates", lambda ldconfig=True: ["/x/libLLVM-15.so", "/x/libLLVM-16.so"])
    assert _llvm.best_candidate() is None


def test_ldconfig_only_when_the_usual_folders_have_none(monkeypatch):
    asked = []

    def found(ldconfig=True):
        asked.append(ldconfig)
        return ["/x/libLLVM-15.so"] + (["/y/libLLVM-19.so"] if ldconfig else [])
    monkeypatch.setattr(_llvm, "candidates", found)
    assert _llvm.best_candidate() == "/y/libLLVM-19.so" and asked == [False, True]
    asked.clear()
    monkeypatch.setattr(_llvm, "candidates", lambda ldconfig=True: asked.append(ldconfig) or ["/x/libLLVM-19.so"])
    assert _llvm.best_candidate() == "/x/libLLVM-19.so" and asked == [False]


def test_process_uses_a_good_llvm():
    path = _llvm.loaded_llvm()
    assert path is not None and _llvm.llvm_version(path) >= _llvm.MIN_VERSION


def _import_in_fresh_process(env_extra):
    env = {k: v for k, v in os.environ.items() if k != "DRJIT_LIBLLVM_PATH"}
    env.update(env_extra)
    return subprocess.run([sys.executable, "-c", "import sdfcsg"], capture_output=True, text=True, env=env,
                          timeout=120)


def test_too_old_llvm_gives_one_clear_error(tmp_path):
    fake = tmp_path / "libLLVM-15.so.1"
    fake.write_bytes(b"")
    r = _import_in_fresh_process({"DRJIT_LIBLLVM_PATH": str(fake)})
    assert r.returncode != 0
    assert "LLVMError" in r.stderr and "libllvm19" in r.stderr and "LLVM 15" in r.stderr
    assert "LLVM ERROR" not in r.stderr  # refused before drjit could load it


def test_missing_llvm_path_gives_clear_error(tmp_path):
    r = _import_in_fresh_process({"DRJIT_LIBLLVM_PATH": str(tmp_path / "libLLVM-19.so")})
    assert r.returncode != 0 and "does not exist" in r.stderr and "libllvm19" in r.stderr


def test_no_llvm_found(monkeypatch):
    monkeypatch.delenv("DRJIT_LIBLLVM_PATH", raising=False)
    monkeypatch.setattr(_llvm, "candidates", lambda ldconfig=True: ["/x/libLLVM-15.so"])
    with pytest.raises(_llvm.LLVMError, match="apt-get install -y libllvm19"):
        _llvm.ensure_llvm(drjit_loaded=False)
