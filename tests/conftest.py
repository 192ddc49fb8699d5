import os

import numpy as np
import pytest

# isort: off
import sdfcsg  # noqa: F401  (picks libLLVM before drjit/mitsuba load)
import mitsuba as mi
# isort: on

mi.set_variant("llvm_ad_rgb")

OUTPUT_DIR = os.path.join(os.path.dirname(__file__), "..", "test_output")


@pytest.fixture
def variant_llvm_ad_rgb():
    mi.set_variant("llvm_ad_rgb")
    return "llvm_ad_rgb"


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


@pytest.fixture
def output_dir():
    os.makedirs(OUTPUT_DIR, exist_ok=True)
    return OUTPUT_DIR
