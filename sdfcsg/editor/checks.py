"""Checks of the :class:`.viewer.Viewer`'s arguments (input from other threads, the page's
through the server) and of camera dicts."""

from __future__ import annotations

import math

import numpy as np


def _check_int(v, name: str, lo: int = 0, hi: int | None = None) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo or (hi is not None and v > hi):
        rng = f"in [{lo}, {hi}]" if hi is not None else f">= {lo}"
        raise ValueError(f"{name}: expected an integer {rng}, got {v!r}")
    return int(v)


def _check_float(v, name: str, lo: float, hi: float) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name}: expected a number in [{lo}, {hi}], got {v!r}")
    v = float(v)
    if not (math.isfinite(v) and lo <= v <= hi):
        raise ValueError(f"{name}: expected a number in [{lo}, {hi}], got {v!r}")
    return v


def _camera_dict(camera) -> dict:
    """A checked camera dict (``origin``/``target``/``up``/``fov``, clip planes optional), as the
    scene file's ``camera`` (its messages: ``camera.fov: ...``)."""
    from ..scene import camera_from_dict

    return camera_from_dict(camera).to_dict()
