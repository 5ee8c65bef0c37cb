"""The streaming filter's ring buffer: its kernel matrices and its results against the definition.

``StreamingEstimator.on_velocity`` computes the window's four dot products (and the window's
span) as one ``(2, N) @ (N, 3)`` product with a kernel matrix per ring slot
(:func:`ring_kernel_matrices`). Checked here against the filter written from its definition
(the last ``min(N, samples in the segment)`` samples, oldest first, the kernels of that length,
exactly rounded sums by ``math.fsum``) for several window lengths and orders, across segment
restarts, with a large time base.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from busenergy_ros.core.estimator import (FilterSettings, StreamingEstimator, filter_kernels,
                                          ring_kernel_matrices)
from test_estimator import model_with_map

CASES = [(2, 1), (3, 2), (7, 5), (8, 3), (31, 5), (30, 1)]


@pytest.mark.parametrize(('window', 'order'), CASES)
def test_ring_matrices_hold_each_kernel_in_time_order(window: int, order: int) -> None:
    kernels = filter_kernels(window, order)
    mats = ring_kernel_matrices(window, order)
    assert len(mats) == 2 * window
    assert ring_kernel_matrices(window, order) is mats  # cached, shared
    for mat in mats:
        assert mat.shape == (window, 3) and not mat.flags.writeable
    for count in range(3 * window):  # the count-th sample of a segment (0 = the first)
        size = min(count + 1, window)
        mat = mats[count] if count < window else mats[window + count % window]
        # Ring column of the k-th oldest sample in the window.
        cols = [(count - size + 1 + k) % window for k in range(size)]
        unused = sorted(set(range(window)) - set(cols))
        assert mat[cols, 0].tolist() == list(kernels[size - 1].value)
        assert mat[cols, 1].tolist() == list(kernels[size - 1].slope)
        assert not mat[unused].any()  # the rest of the ring does not enter
        span = np.zeros(size)
        if size > 1:
            span[[0, -1]] = (-1.0, 1.0)
        assert mat[cols, 2].tolist() == span.tolist()


def _reference(xs: list[float], vs: list[float], window: int, order: int
               ) -> tuple[float, float, float]:
    """Speed, acceleration and model time offset of one window, from the definition."""
    size = len(vs)
    kern = filter_kernels(window, order)[size - 1]
    v_hat = math.fsum(h * v for h, v in zip(kern.value, vs, strict=True))
    x_model = math.fsum(h * x for h, x in zip(kern.value, xs, strict=True))
    if size == 1:
        return max(v_hat, 0.0), 0.0, x_model
    step = math.fsum(g * x for g, x in zip(kern.slope, xs, strict=True))
    mean_step = (xs[-1] - xs[0]) / (size - 1)
    if step < 0.5 * mean_step:
        step = mean_step
    accel = math.fsum(g * v for g, v in zip(kern.slope, vs, strict=True)) / step
    return max(v_hat, 0.0), accel, x_model


@pytest.mark.parametrize(('window', 'order'), CASES)
def test_streaming_filter_equals_its_definition_across_restarts(window: int, order: int
                                                                ) -> None:
    rng = np.random.default_rng(window * 10 + order)
    n = 900
    dt = 0.1 + rng.uniform(-0.004, 0.004, n)
    # Gaps longer than max_gap_s: the filter restarts (200 and 201: a one-sample segment).
    dt[[200, 201, 650]] = 2.5
    dt[400:404] = 0.002  # near-duplicate stamps, then a long step: the pathological-timing
    dt[404] = 0.95  # fallback (the mean period instead of the fitted one) acts in some cases
    t = 1.7e6 + np.cumsum(dt)  # a large time base: the window holds times since the segment
    v = np.clip(6.0 + 5.0 * np.sin(t / 7.0) + rng.normal(0.0, 0.05, n), 0.0, None)
    v[300:330] = 0.0
    est = StreamingEstimator(model_with_map(),
                             settings=FilterSettings(filter_window_samples=window,
                                                     polynomial_order=order))
    xs: list[float] = []
    vs: list[float] = []
    t_seg = 0.0
    restarts = 0
    for ti, vi in zip(t.tolist(), v.tolist(), strict=True):
        res = est.on_velocity(ti, vi)
        assert res is not None
        if res.restarted:
            restarts += 1
            t_seg, xs, vs = ti, [], []
        xs = [*xs, ti - t_seg][-window:]
        vs = [*vs, vi][-window:]
        assert est.window_full == (len(vs) == window)
        v_ref, a_ref, x_ref = _reference(xs, vs, window, order)
        # Only the order of summation differs: a few ulps of the terms' magnitude.
        assert res.speed_mps == pytest.approx(v_ref, rel=1e-12, abs=1e-12)
        assert res.accel_mps2 == pytest.approx(a_ref, rel=1e-9, abs=1e-9)
        assert res.t_model_s - t_seg == pytest.approx(x_ref, rel=1e-12, abs=1e-9)
    assert restarts == 4  # the first sample and the three gaps


def test_a_segment_after_a_restart_does_not_see_the_previous_one() -> None:
    # The ring's columns beyond a growing window hold the previous segment's samples until
    # they are overwritten: the filter's results must be exactly those of a fresh estimator.
    rng = np.random.default_rng(3)
    t = np.cumsum(0.1 + rng.uniform(-0.003, 0.003, 200))
    v = 8.0 + rng.normal(0.0, 0.05, 200)
    t[120:] += 4.0
    est, fresh = StreamingEstimator(model_with_map()), StreamingEstimator(model_with_map())
    for ti, vi in zip(t[:120].tolist(), v[:120].tolist(), strict=True):
        est.on_velocity(ti, vi)
    for ti, vi in zip(t[120:].tolist(), v[120:].tolist(), strict=True):
        a, b = est.on_velocity(ti, vi), fresh.on_velocity(ti, vi)
        assert a is not None and b is not None
        assert (a.speed_mps, a.accel_mps2, a.t_model_s) == (b.speed_mps, b.accel_mps2,
                                                             b.t_model_s)


@pytest.mark.parametrize(('window', 'order'), [(31, 5), (11, 2), (15, 3), (2, 5), (1, 5)])
def test_kernels_are_each_windows_own_least_squares_fit(window: int, order: int) -> None:
    """The kernels come from pseudo-inverses batched by shape over zero-padded Vandermonde
    matrices; each must equal its own window's fit (one pinv per window), and keep the
    defining sums: the value kernel sums to 1, the slope kernel to 0 with sum(g_k k) = 1."""
    for n, kern in enumerate(filter_kernels(window, order), start=1):
        if n == 1:
            assert kern.value == (1.0,) and kern.slope == (0.0,) and kern.slope_norm == 0.0
            continue
        k = np.arange(n, dtype=np.float64) - 0.5 * (n - 1)
        value = np.linalg.pinv(np.vander(k, min(2, n - 1) + 1, increasing=True))[0]
        slope = np.linalg.pinv(np.vander(k, max(1, min(order, n - 1)) + 1, increasing=True))[1]
        np.testing.assert_allclose(kern.value, value, rtol=0, atol=1e-13)
        np.testing.assert_allclose(kern.slope, slope, rtol=0, atol=1e-13)
        assert math.fsum(kern.value) == pytest.approx(1.0, abs=1e-13)
        assert math.fsum(kern.slope) == pytest.approx(0.0, abs=1e-13)
        assert math.fsum(g * i for i, g in enumerate(kern.slope)) == pytest.approx(1.0, abs=1e-12)
        assert kern.slope_norm == pytest.approx(float(np.sqrt(np.sum(slope * slope))), rel=1e-12)
