"""Parameter checks and conversions: the rules every node parameter is stored under.

Parameters are float32 Dr.Jit variables. :func:`check_scalar`/:func:`check_vec3` validate a value
by the rules a node's ``constraints`` name, on the float32 value that will be stored: lengths and
coordinates within +-:data:`MAX_LENGTH`, positive lengths at least :data:`MIN_LENGTH`, so that the
formulas' float32 squares stay finite and the smallest solid has an inside. :func:`to_numpy` reads
a parameter back (kept until its variable changes, see :func:`cached`).
"""

from __future__ import annotations

import math

import drjit as dr
import numpy as np

from ..backend import Array3f, Array3f64, Float, Float64

FLOAT32_MAX = float(np.finfo(np.float32).max)
#: Smallest normal float32: a non-zero parameter below it would be stored as a subnormal or 0.
FLOAT32_TINY = float(np.finfo(np.float32).tiny)
#: Largest magnitude of a length or coordinate parameter (radii, sizes, centres, offsets, ...).
#: The formulas square coordinates in float32 (squared norms of differences of a few such
#: values): ``3 * (4 * MAX_LENGTH)**2`` stays far below ``FLOAT32_MAX`` (3.4e38).
MAX_LENGTH = 1e18
#: Smallest positive length (radii, sizes, smooth radius ``k``, shell thickness, scale factor):
#: well above :func:`safe_norm`'s floor (1e-15), which would leave a smaller solid no inside,
#: and with a square (1e-24) in float32's normal range.
MIN_LENGTH = 1e-12


def _as_float(value, name: str) -> float:
    if isinstance(value, (Float, Float64)):
        value = dr.detach(value)
        if dr.width(value) != 1:
            raise ValueError(f"{name}: expected a scalar, got an array of width {dr.width(value)}")
        value = value[0]
    if value is None:
        raise TypeError(f"{name}: expected a number, got null/None")
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise TypeError(f"{name}: expected a number, got {type(value).__name__}")
    try:
        v = float(value)
    except OverflowError:  # a Python int beyond float64
        raise ValueError(f"{name}: {_digits(value)} is out of float32 range (|x| <= {FLOAT32_MAX:.3g})") from None
    if not math.isfinite(v):
        raise ValueError(f"{name}: expected a finite number, got {v}")
    if abs(v) > FLOAT32_MAX:
        # Parameters are float32: a larger value would silently become infinite.
        raise ValueError(f"{name}: {v} is out of float32 range (|x| <= {FLOAT32_MAX:.3g})")
    return v


def _tiny(v: np.ndarray) -> np.ndarray:
    """Where a non-zero value would be stored as a float32 subnormal or 0."""
    return (v != 0) & (np.abs(v) < FLOAT32_TINY)


def _refuse_tiny(v, name: str) -> None:
    # A positive parameter stored as 0 or a subnormal: a radius of 0, a blend radius dividing by 0.
    raise ValueError(f"{name}: {v} rounds to 0 or a subnormal in float32 (positive values need "
                     f">= {FLOAT32_TINY:.3g})")


def _digits(value) -> str:
    return f"an integer of {len(str(abs(int(value))))} digits"


def _as_vec3(value, name: str) -> np.ndarray:
    if isinstance(value, (Array3f, Array3f64)):
        if dr.width(value) != 1:
            raise ValueError(f"{name}: expected one 3-vector, got an array of width {dr.width(value)}")
        value = np.array(dr.detach(value), dtype=np.float64).reshape(3)
    if isinstance(value, (str, bytes)) or not hasattr(value, "__len__"):
        raise TypeError(f"{name}: expected 3 numbers, got {type(value).__name__}")
    if len(value) != 3:
        raise ValueError(f"{name}: expected 3 numbers, got {len(value)}")
    return np.array([_as_float(v, f"{name}[{i}]") for i, v in enumerate(value)])


def _check_length(v32: np.ndarray, v, name: str, positive: bool, what: str) -> None:
    if np.any(np.abs(v32) > MAX_LENGTH):
        raise ValueError(f"{name}: {what} must lie within +-{MAX_LENGTH:g} (MAX_LENGTH: float32 squares of "
                         f"coordinates must stay finite), got {v}")
    if positive and np.any(v32 < float(np.float32(MIN_LENGTH))):  # MIN_LENGTH itself passes
        raise ValueError(f"{name}: {what} must be >= {MIN_LENGTH:g} (MIN_LENGTH: smaller solids have no "
                         f"float32 inside), got {v}")


def check_scalar(value, name: str, *, positive=False, nonnegative=False, length=False) -> float:
    """Validate a scalar parameter; errors name ``name``.

    Every number must be finite and within the float32 range; the rules hold for the float32
    value a parameter stores. A non-zero value below the normal float32 range is refused where it
    must be positive, and returned as 0 elsewhere (not stored as a subnormal). ``length``: a
    length or coordinate, within +-:data:`MAX_LENGTH`, and with ``positive`` at least
    :data:`MIN_LENGTH`.
    """
    v = _as_float(value, name)
    if _tiny(np.array(v)):
        if positive:
            _refuse_tiny(v, name)
        v = 0.0  # closer to 0 than any normal float32: stored as 0, not as a subnormal
    v32 = float(np.float32(v))
    if positive and not v32 > 0:
        raise ValueError(f"{name}: must be > 0, got {v}")
    if nonnegative and not v32 >= 0:
        raise ValueError(f"{name}: must be >= 0, got {v}")
    if length:
        _check_length(np.array(v32), v, name, positive, "the value")
    return v


def check_vec3(value, name: str, *, positive=False, unit_interval=False, nonzero=False,
               scalar_ok=False, length=False) -> np.ndarray:
    """Validate a 3-vector parameter (``scalar_ok`` broadcasts a number); errors name ``name``.

    The rules hold for the float32 values stored, as in :func:`check_scalar` (``length``:
    every component; the components of a ``nonzero`` direction are returned as given).
    """
    if scalar_ok and isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool):
        value = [value] * 3
    v = _as_vec3(value, name)
    tiny = _tiny(v)
    if positive and np.any(tiny):
        _refuse_tiny(v.tolist(), name)
    if not nonzero:  # (a direction is normalized from its float64 components)
        v[tiny] = 0.0
    v32 = v.astype(np.float32).astype(np.float64)
    if positive and not np.all(v32 > 0):
        raise ValueError(f"{name}: all components must be > 0, got {v.tolist()}")
    if unit_interval and not np.all((v32 >= 0) & (v32 <= 1)):
        raise ValueError(f"{name}: components must lie in [0, 1], got {v.tolist()}")
    if nonzero and not np.linalg.norm(v) > 0:
        raise ValueError(f"{name}: must be a non-zero vector")
    if length:
        _check_length(v32, v.tolist(), name, positive, "components")
    return v


def unit_vector(v) -> np.ndarray:
    """``v / |v|`` computed in float64 (a float32 norm of tiny or huge components underflows or
    overflows). A vector already unit to float32 precision is kept as it is: normalizing a stored
    float32 unit vector again can move its last bit, and a saved scene must reload exactly."""
    v = np.asarray(v, dtype=np.float64)
    n = float(np.linalg.norm(v))
    if abs(n - 1.0) <= 1e-6:
        return v
    u = v / n
    u[np.abs(u) < FLOAT32_TINY] = 0.0  # would be float32 subnormals
    return u


def scalar_param(v: float) -> Float:
    """An opaque (never baked into kernels) float32 Dr.Jit scalar."""
    return dr.opaque(Float, float(v))


def vec3_param(v) -> Array3f:
    a = Array3f(*[float(x) for x in v])
    dr.make_opaque(a)
    return a


def value_key(arrays) -> tuple[list, list]:
    """``(kept, indices)``: references to the Dr.Jit variables of ``arrays`` and their JIT indices.

    While ``kept`` lives, equal indices mean equal values: the kept references stop the indices
    from being recycled, and make in-place writes (``x[0] = v`` writes in place when nothing else
    holds the variable) copy to a new index instead."""
    kept = [type(a)(dr.detach(a)) for a in arrays]
    return kept, dr.detail.collect_indices(kept)


def _current_indices(arrays) -> list:
    # AD + JIT indices: equal to the kept JIT indices only for the same variables (where no
    # gradients are enabled); with gradients a key misses, which is safe.
    return dr.detail.collect_indices(arrays)



#: Variable indices -> (kept variables, their indices, value): reads of unchanged parameters
#: (every frame reads every parameter for bounds and boxes). The entry keeps the variables, so
#: their indices are not reused while it lives (see :func:`value_key`).
_READS: dict = {}
_READS_MAX = 1 << 14


def cached(store: dict, key, arrays, compute, current=None):
    """``compute()`` kept in ``store[key]`` until one of the Dr.Jit ``arrays`` it derives from
    changes (see :func:`value_key`). ``current``: ``value_key(arrays)`` where the caller keeps
    one for these arrays (it is then only made once for several memos of the same values)."""
    hit = store.get(key)
    idx = _current_indices(arrays) if current is None else current[1]
    if hit is not None and hit[1] == idx:
        return hit[2]
    kept, idx = value_key(arrays) if current is None else current
    value = compute()
    store[key] = (kept, idx, value)
    return value


def to_numpy(x) -> np.ndarray | float:
    """Detached numpy copy of a parameter (float for scalars, shape (3,) for vectors)."""
    if dr.width(x) == 1 and isinstance(x, (Float, Float64, Array3f, Array3f64)):
        if len(_READS) >= _READS_MAX:
            _READS.clear()
        v = cached(_READS, tuple(_current_indices((x,))), (x,), lambda: _read(x))
        return v if isinstance(v, float) else v.copy()
    return _read(x)


def _read(x):
    x = dr.detach(x)
    if isinstance(x, (Float, Float64)):
        return float(x[0])
    if dr.width(x) == 1:  # per-component reads: faster than np.array (per-frame box refits)
        return np.array([x.x[0], x.y[0], x.z[0]], dtype=np.float64)
    return np.array(x, dtype=np.float64).reshape(3)

