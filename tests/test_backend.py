"""sdfcsg.backend: the variant ``SDFCSG_VARIANT`` chooses, its array types, and the clear errors."""

import os
import subprocess
import sys

import drjit as dr
import pytest

import sdfcsg
from sdfcsg import backend

TYPES = ("Array3f", "Array3f64", "ArrayXf", "Bool", "Float", "Float64", "Int32", "UInt32")


def _python(code: str, variant: str | None):
    env = {k: v for k, v in os.environ.items() if k != backend.ENV}
    if variant is not None:
        env[backend.ENV] = variant
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env)


def test_types_are_those_of_the_mitsuba_variant(variant):
    mi = backend.mitsuba()
    assert mi.variant() == variant == backend.variant()
    for name in TYPES:
        assert getattr(backend, name) is getattr(mi, name), name
    assert dr.backend_v(backend.Float(1.0)) == backend.JIT_BACKEND


def test_the_loader_keeps_its_old_home():
    assert sys.modules["sdfcsg.render"].mitsuba is backend.mitsuba


@pytest.mark.parametrize("value", [None, "", " llvm_ad_rgb "])
def test_default_is_llvm(value):
    code = ("import sdfcsg, mitsuba as mi; from sdfcsg import backend; "
            "print(backend.variant(), backend.BACKEND, mi.variant(), backend.Float.__module__)")
    r = _python(code, value)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["llvm_ad_rgb", "llvm", "llvm_ad_rgb", "drjit.llvm.ad"]


@pytest.mark.parametrize("value", ["bogus", "scalar_rgb", "cuda_ad_mono"])
def test_bad_variant_is_a_clear_error(value):
    r = _python("import sdfcsg", value)
    assert r.returncode != 0
    assert "VariantError" in r.stderr and f"SDFCSG_VARIANT={value!r}" in r.stderr
    assert "llvm_ad_rgb, cuda_ad_rgb" in r.stderr


def test_cuda_variant_without_cuda_says_so():
    if dr.has_backend(dr.JitBackend.CUDA):
        pytest.skip("CUDA is available here: the cuda_ad_rgb variant loads")
    r = _python("import sdfcsg", "cuda_ad_rgb")
    assert r.returncode != 0
    assert "VariantError" in r.stderr and "SDFCSG_VARIANT=cuda_ad_rgb" in r.stderr and "CUDA" in r.stderr


def test_cuda_variant_renders_on_the_gpu():
    if not dr.has_backend(dr.JitBackend.CUDA):
        pytest.skip("no CUDA device here")
    code = ("import sdfcsg as sc; from sdfcsg import backend; img = sc.render(sc.sphere(1.0), resolution=(32, 24), "
            "spp=1); print(backend.variant(), type(backend.Float(0)).__module__, img.shape)")
    r = _python(code, "cuda_ad_rgb")
    assert r.returncode == 0, r.stderr
    assert r.stdout.split()[:2] == ["cuda_ad_rgb", "drjit.cuda.ad"]


def test_info_prints_the_variant_and_backend(variant):
    r = subprocess.run([sys.executable, "-m", "sdfcsg.cli", "info"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert f"(variant {variant})" in r.stdout
    assert any(line.split()[:2] == ["backend", backend.BACKEND] for line in r.stdout.splitlines())


def test_variant_error_is_exported():
    assert sdfcsg.VariantError is backend.VariantError and issubclass(backend.VariantError, ImportError)
