import os

import numpy as np
import pytest

# isort: off
import sdfcsg  # noqa: F401  (picks libLLVM before drjit/mitsuba load)
import mitsuba as mi
from sdfcsg import backend
# isort: on

mi.set_variant(backend.variant())

OUTPUT_DIR = os.path.join(os.path.dirname(__file__), "..", "test_output")


@pytest.fixture(scope="session")
def variant():
    """The variant sdfcsg renders with (``SDFCSG_VARIANT``: the suite runs on CUDA when it asks)."""
    mi.set_variant(backend.variant())
    return backend.variant()


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


@pytest.fixture
def output_dir():
    os.makedirs(OUTPUT_DIR, exist_ok=True)
    return OUTPUT_DIR
