"""Single-instruction min/max/clip (sdfcsg.program.fastmath) and the small box helpers of this round."""

import drjit as dr
import numpy as np

from sdfcsg.backend import Array3f, Float
from sdfcsg.program import accel, cast
from sdfcsg.program.fastmath import fclip, fmax, fmin
from sdfcsg.program.nodes import elementwise_max, elementwise_min


def test_fmin_fmax_fclip_match_numpy(rng):
    a, b = rng.normal(size=1000).astype(np.float32), rng.normal(size=1000).astype(np.float32)
    A, B = Float(a), Float(b)
    assert np.array_equal(np.array(fmin(A, B)), np.minimum(a, b))
    assert np.array_equal(np.array(fmax(A, B)), np.maximum(a, b))
    assert np.array_equal(np.array(fclip(A, -0.5, 0.25)), np.clip(a, -0.5, 0.25))
    assert np.array_equal(np.array(fmax(Array3f(A, B, A), 0.0)), np.maximum(np.stack([a, b, a]), 0.0))


def test_nan_propagates_from_the_first_argument_only():
    nan = Float(float("nan"), 1.0)
    assert np.isnan(np.array(fmax(nan, 0.0))[0]) and np.array(fmax(nan, 0.0))[1] == 1.0
    assert np.array(fmin(Float(2.0), Float(float("nan"))))[0] == 2.0
    assert np.isnan(np.array(fclip(nan, 0.0, 1.0))[0])


def test_gradients_follow_the_selected_argument():
    a, b = Float(1.0, 3.0), Float(2.0, 2.0)
    dr.enable_grad(a, b)
    dr.backward(dr.sum(fmax(a, b) + 10.0 * fmin(a, b)))
    assert np.array_equal(np.array(dr.grad(a)), [10.0, 1.0])
    assert np.array_equal(np.array(dr.grad(b)), [1.0, 10.0])


def test_elementwise_folds(rng):
    xs = [rng.normal(size=3) for _ in range(5)]
    assert np.array_equal(elementwise_min(iter(xs)), np.min(xs, axis=0))
    assert np.array_equal(elementwise_max(xs), np.max(xs, axis=0))
    assert elementwise_min(xs) is not xs[0]  # a new array: the inputs are not written


def test_padded_f32_boxes_hold_the_float64_boxes(rng):
    lo = rng.normal(size=(200, 3)) * 3
    hi = lo + rng.uniform(0, 1, size=(200, 3))
    flo, fhi = accel.padded_f32(lo, hi, pad=0.0)
    assert flo.dtype == np.float32 and np.all(flo.astype(np.float64) <= lo) and np.all(fhi.astype(np.float64) >= hi)
    glo, ghi = accel.padded_f32(lo, hi, pad=0.1)
    assert np.all(glo <= lo - 0.1 + 1e-6) and np.all(ghi >= hi + 0.1 - 1e-6)


def test_item_boxes_layout():
    boxes = [(np.zeros(3), np.ones(3), 0.5, 0.2), None]
    buf = cast.item_boxes(boxes).reshape(2, cast.STRIDE)
    assert np.all(buf[0, :3] <= 0) and np.all(buf[0, 3:6] >= 1)
    assert buf[0, 6] == 2.0 and np.isclose(buf[0, 7], 0.4)  # 1/alpha, beta/alpha
    assert np.all(buf[1, :3] == np.inf) and np.all(buf[1, 3:6] == -np.inf)  # empty


def test_safe_rcp_has_no_infinities():
    r = np.array(cast.safe_rcp(Array3f(Float(0.0, -0.0, 2.0), Float(1e-35, -1e-35, -4.0), Float(1.0))))
    assert np.all(np.isfinite(r))
    assert r[0, 0] > 0 and r[0, 1] < 0 and r[0, 2] == 0.5
    assert r[1, 0] > 0 and r[1, 1] < 0 and r[1, 2] == -0.25
