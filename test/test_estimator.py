"""Streaming estimator vs its vectorised twin; acceptance, gaps and energy accounting."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from busenergy_ros.core.estimator import (EnergyTotals, FilterSettings, StreamingEstimator,
                                          predict_trip, rho_at)
from busenergy_ros.core.model import VehicleModel
from busenergy_ros.core.powertrain import LossMap
from busenergy_ros.core.route import Route

ROOT = Path(__file__).resolve().parents[1]


def model_with_map(**changes: float) -> VehicleModel:
    w = np.linspace(0.0, 420.0, 22)
    t = np.linspace(-2500.0, 2500.0, 41)
    ww, tt = np.meshgrid(w, t, indexing='ij')
    lm = LossMap(w, t, 400.0 + 6.0 * ww + 0.15 * ww ** 1.5 + 0.004 * tt ** 2)
    base = dict(mass_kg=15000.0, rotating_mass_factor=1.02, frontal_area_m2=8.2,
                drag_coefficient=0.7, rolling_resistance_coefficient=0.0085,
                wheel_radius_m=0.48, gear_ratio=6.2, drive_efficiency=0.9,
                regen_efficiency=0.85, max_regen_power_w=150e3, regen_min_speed_mps=1.5,
                aux_power_w=2000.0, max_motor_torque_nm=2500.0, max_motor_power_w=250e3,
                loss_map=lm)
    base.update(changes)
    return VehicleModel(**base)  # type: ignore[arg-type]


def hilly_route() -> Route:
    s = np.arange(0.0, 12001.0, 25.0)
    elev = 5.0 * np.sin(s / 700.0) - np.clip((s - 6000.0) * 0.04, 0.0, 14.0)
    elev[(s > 9000) & (s < 9500)] = np.nan  # an unknown stretch: flat
    limit = np.where((s // 1000) % 2 == 0, 13.89, 8.33)
    dwell = np.where(s % 500 == 0, 20.0, 0.0)
    return Route(s, elev, limit, dwell)


def synthetic_trip(n: int = 30000, seed: int = 4) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    t = np.cumsum(0.1 + rng.uniform(-0.003, 0.003, n))
    v = np.clip(7.0 + 7.5 * np.sin(t / 25.0) + 2 * np.sin(t / 3.0), 0.0, None)
    v = v + rng.normal(0.0, 0.03, n)
    v[(t > 600) & (t < 640)] = 0.0  # a stop
    # Bad samples the estimator must reject identically in both modes.
    v[[50, 777, 4000]] = [np.nan, -3.0, 99.0]
    t[9000] = t[8990]  # stamp going backwards
    t[15000:] += 5.0  # a gap longer than max_gap_s
    # Dropped samples (single and in pairs) the filter must bridge identically.
    keep = np.ones(n, dtype=bool)
    keep[rng.choice(np.arange(100, n - 100), 600, replace=False)] = False
    keep[[50, 777, 4000, 9000]] = True
    return t[keep], v[keep]


def test_streaming_equals_vectorised_over_a_trip() -> None:
    model = model_with_map()
    route = hilly_route()
    settings = FilterSettings()
    t, v = synthetic_trip()
    w_t = np.arange(0.0, t[-1], 1.0)  # weather at 1 Hz
    temp = 12.0 + 3.0 * np.sin(w_t / 500.0)
    pres = 101200.0 + 50.0 * np.cos(w_t / 300.0)
    hum = 0.7 + 0.1 * np.sin(w_t / 200.0)
    temp[100] = np.nan  # rejected weather sample, both modes hold the previous value
    est = StreamingEstimator(model, route, settings)
    out = []
    k = 0
    for ti, vi in zip(t.tolist(), v.tolist(), strict=True):
        while k < len(w_t) and w_t[k] <= ti:
            est.on_temperature(float(temp[k]))
            est.on_pressure(float(pres[k]))
            est.on_humidity(float(hum[k]))
            k += 1
        res = est.on_velocity(ti, vi)
        if res is not None:
            out.append((res.predicted_power_w, res.position_m, res.accel_mps2, res.t_model_s))
    rho = rho_at(t, (w_t, temp), (w_t, pres), (w_t, hum))
    vec = predict_trip(model, t, v, rho, route, settings)
    stream = np.array(out)
    assert len(stream) == len(vec.power_w) == len(t) - 4
    # The variance correction was active (the noise estimate is the data's).
    assert est.speed_noise_std_mps == pytest.approx(vec.speed_noise_mps[-1], rel=1e-12)
    np.testing.assert_allclose(stream[:, 0], vec.power_w, rtol=1e-9, atol=1e-6)
    np.testing.assert_allclose(stream[:, 1], vec.position_m, rtol=1e-12)
    np.testing.assert_allclose(stream[:, 2], vec.accel_mps2, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(stream[:, 3], vec.t_model_s, rtol=1e-12)
    assert est.predicted.discharged_j == pytest.approx(vec.predicted.discharged_j, rel=1e-9)
    assert est.predicted.regenerated_j == pytest.approx(vec.predicted.regenerated_j, rel=1e-9)
    assert est.counters.velocity_rejected == 4
    assert est.counters.weather_rejected == 1
    assert est.counters.gaps == 1 and int(vec.restarted.sum()) == 2
    # The route grade really entered the prediction (downhill at 6-6.35 km).
    assert vec.grade.min() < -0.03


def test_streaming_equals_vectorised_over_one_3h_segment() -> None:
    """Three hours without a gap: the window sums of the sample times (since the segment
    start, ~1e4 s at the end) come from a banded matrix product in the vectorised path and
    from the ring buffer's products in the streaming one; they must still agree to 1e-9."""
    model = model_with_map()
    rng = np.random.default_rng(11)
    n = 108_000
    t = np.cumsum(0.1 + rng.uniform(-0.002, 0.002, n))
    v = np.clip(8.0 + 7.0 * np.sin(t / 40.0) + 3.0 * np.sin(t / 7.0), 0.0, None)
    v = np.maximum(np.round((v + rng.normal(0.0, 0.03, n)) / 0.01) * 0.01, 0.0)
    est = StreamingEstimator(model, hilly_route(), FilterSettings())
    on_velocity = est.on_velocity
    out = [(r.predicted_power_w, r.accel_mps2) for r in
           (on_velocity(ti, vi) for ti, vi in zip(t.tolist(), v.tolist(), strict=True))
           if r is not None]
    vec = predict_trip(model, t, v, est.rho_kg_m3, hilly_route(), FilterSettings())
    stream = np.array(out)
    assert len(stream) == n and int(vec.restarted.sum()) == 1
    np.testing.assert_allclose(stream[:, 1], vec.accel_mps2, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(stream[:, 0], vec.power_w, rtol=1e-9, atol=1e-6)
    assert est.predicted.discharged_j == pytest.approx(vec.predicted.discharged_j, rel=1e-9)
    assert est.predicted.regenerated_j == pytest.approx(vec.predicted.regenerated_j, rel=1e-9)


def test_snapshot_restore_replays_the_filter_noise_and_energy_state_exactly() -> None:
    # Everything on_velocity carries from sample to sample (windows, the noise estimate's
    # last intervals and speeds, the segment count of the variance correction's alternation,
    # energies, the queue of compared intervals) is in the snapshot: replaying the same samples
    # after restore gives the same results bit for bit, across a gap and a segment restart.
    est = StreamingEstimator(model_with_map(), hilly_route(), FilterSettings())
    t, v = synthetic_trip(n=16000)
    samples = list(zip(t.tolist(), v.tolist(), strict=True))
    for ti, vi in samples[:14990]:
        est.on_velocity(ti, vi)
        est.on_power(ti + 0.02, 25e3 * math.sin(ti / 9.0))
    state = est.snapshot()

    def rest() -> tuple[object, ...]:
        out = []
        for ti, vi in samples[14990:]:
            out.append(est.on_velocity(ti, vi))
            est.on_power(ti + 0.02, 25e3 * math.sin(ti / 9.0))
        return (out, est.predicted, est.compared_predicted, est.compared_measured,
                est.speed_noise_std_mps, est.noise_samples, est.position_m, est.counters)

    first = rest()
    assert est.counters.gaps == 1  # the 5 s gap at sample 15000 restarted the filter
    est.restore(state)
    assert rest() == first


def test_derivative_filter_is_exact_for_constant_acceleration() -> None:
    est = StreamingEstimator(model_with_map())
    for k in range(60):
        if k in (41, 47, 48):
            continue  # dropped samples: the slope is normalised by the times' own slope
        t = 0.1 * k + 0.002 * (k % 3)
        res = est.on_velocity(t, 2.0 + 0.8 * t)
        assert res is not None
    assert res.accel_mps2 == pytest.approx(0.8, rel=1e-9)
    # Speed is exact at the window's weighted centre time: (27 - 1)/2 = 13 samples back on a
    # regular grid, here a little more (3 of the window's samples were dropped).
    n = est.settings.filter_window_samples
    assert n == 27
    assert t - 0.1 * (n - 1) / 2 - 0.35 < res.t_model_s < t - 0.1 * (n - 1) / 2
    assert res.speed_mps == pytest.approx(2.0 + 0.8 * res.t_model_s, rel=1e-12)
    assert est.position_m == pytest.approx(2.0 * t + 0.4 * t * t, rel=1e-3)


def test_speed_noise_is_estimated_from_the_data() -> None:
    rng = np.random.default_rng(8)
    t = np.arange(20000) * 0.1 + rng.uniform(-0.002, 0.002, 20000)
    clean = np.clip(8.0 + 6.0 * np.sin(t / 15.0), 0.0, None)
    for sigma in (0.0, 0.05, 0.15):
        est = StreamingEstimator(model_with_map(),
                                 settings=FilterSettings(speed_noise_mps=0.3))
        noisy = clean + rng.normal(0.0, sigma, t.size)
        for ti, vi in zip(t.tolist(), noisy.tolist(), strict=True):
            est.on_velocity(ti, vi)
        assert est.noise_samples > 15000
        # The prior (0.3 m/s, weight 600 samples) is forgotten; the signal adds almost nothing.
        assert est.speed_noise_std_mps == pytest.approx(math.hypot(sigma, 0.0), abs=0.07 * sigma
                                                        + 0.06)


def test_variance_correction_removes_the_noise_bias_of_the_energy_split() -> None:
    # Drive/brake cycles through every kink of the model (regen cut and cap, standstill).
    model = model_with_map(aux_power_w=0.0, max_regen_power_w=90e3)
    t = np.arange(0.0, 4000.0, 0.1)
    clean = np.clip(9.0 + 9.5 * np.sin(2 * np.pi * t / 60.0) + np.sin(t / 3.0), 0.0, None)
    rng = np.random.default_rng(3)
    noisy = np.maximum(clean + rng.normal(0.0, 0.1, t.size), 0.0)
    ref = predict_trip(model, t, clean, 1.2, None, FilterSettings(speed_noise_mps=0.0))
    raw = predict_trip(model, t, noisy, 1.2, None, FilterSettings(variance_correction=False))
    fixed = predict_trip(model, t, noisy, 1.2, None, FilterSettings())

    def pct(pred: float, want: float) -> float:
        return 100.0 * (pred - want) / want

    e_ref = ref.predicted
    # Noise biases the split: more discharged energy, and less regenerated here because the
    # regeneration cap clips the noise (measured: +0.41 / -0.40 %); the two-point correction
    # through the model removes most of both (measured: +0.11 / +0.12 %).
    raw_d = pct(raw.predicted.discharged_j, e_ref.discharged_j)
    raw_r = pct(raw.predicted.regenerated_j, e_ref.regenerated_j)
    fix_d = pct(fixed.predicted.discharged_j, e_ref.discharged_j)
    fix_r = pct(fixed.predicted.regenerated_j, e_ref.regenerated_j)
    assert raw_d > 0.3 and raw_r < -0.3
    assert abs(fix_d) < 0.2 and abs(fix_r) < 0.2
    assert fixed.speed_noise_mps[-1] == pytest.approx(0.1, rel=0.05)
    # The published power is the model at (v_hat, a_hat): the correction does not touch it.
    np.testing.assert_array_equal(raw.power_w, fixed.power_w)


def test_rejections_are_counted_and_never_raise() -> None:
    est = StreamingEstimator(model_with_map())
    for t, v in [(0.0, 5.0), (0.1, math.nan), (0.2, math.inf), (0.3, -1.0), (0.4, 500.0),
                 (math.nan, 5.0), (0.0, 5.0), (0.1, 5.0), (0.2, -0.05)]:
        est.on_velocity(t, v)
    assert est.counters.velocity_rejected == 6
    assert est.counters.velocity_accepted == 3  # -0.05 m/s is standstill noise -> 0
    assert not est.on_power(0.0, math.nan)
    assert not est.on_power(0.0, 5e7)
    assert est.on_power(0.0, 1000.0)
    assert est.on_power(0.0, 1000.0)  # same receive time (a slow sim clock): kept, dt = 0
    assert not est.on_power(-0.5, 1000.0)
    assert est.counters.power_rejected == 3
    assert not est.on_pressure(5.0) and not est.on_humidity(1.5)
    assert not est.on_temperature(math.inf)
    assert est.weather_source == 'standard'
    assert est.on_temperature(20.0) and est.weather_source == 'partial'


def test_energy_accounting_keeps_discharge_and_regen_apart() -> None:
    est = StreamingEstimator(model_with_map())
    # Measured power: +50 kW for 10 s, then -20 kW for 5 s, at 10 Hz.
    t = 0.0
    est.on_power(t, 50e3)
    for _ in range(100):
        t += 0.1
        est.on_power(t, 50e3)
    for _ in range(50):
        t += 0.1
        est.on_power(t, -20e3)
    # A gap is not integrated across.
    est.on_power(t + 10.0, -20e3)
    assert est.measured.discharged_j == pytest.approx(500e3, rel=1e-9)
    assert est.measured.regenerated_j == pytest.approx(100e3, rel=1e-9)
    assert est.measured.net_j == pytest.approx(400e3, rel=1e-9)
    totals = EnergyTotals()
    totals.add(-10.0, 2.0)
    assert totals.regenerated_j == 20.0 and totals.net_j == -20.0


def test_standstill_predicts_aux_power_from_the_bundled_params() -> None:
    from busenergy_ros.core.settings import load_settings
    settings = load_settings(ROOT / 'config' / 'estimator.yaml',
                             overrides={'powertrain.aux_power_w': 4000.0}, load_route=False)
    est = StreamingEstimator.from_settings(settings)
    for k in range(20):
        res = est.on_velocity(0.1 * k, 0.0)
    assert res is not None and res.predicted_power_w == 4000.0


def test_arrival_clock_removes_delivery_jitter_from_the_energy() -> None:
    from busenergy_ros.core.estimator import ArrivalClock
    rng = np.random.default_rng(5)
    n = 3000
    t_true = np.arange(n) * 0.1
    power = 60e3 + 50e3 * np.sin(t_true / 3.0)
    # Delivered in bursts: each sample's receive time is the next 0.4 s tick of a clock.
    receive = np.ceil((t_true + rng.uniform(0.0, 0.05, n)) / 0.4) * 0.4
    exact = StreamingEstimator(model_with_map())
    raw = StreamingEstimator(model_with_map())
    smooth = StreamingEstimator(model_with_map())
    clock = ArrivalClock()
    for t, r, p in zip(t_true.tolist(), receive.tolist(), power.tolist(), strict=True):
        exact.on_power(t, p)
        raw.on_power(r, p)
        stamped = clock.stamp(r)
        assert abs(stamped - r) <= 0.5 + 1e-12
        smooth.on_power(stamped, p)
    e_exact = exact.measured.discharged_j
    assert smooth.measured.discharged_j == pytest.approx(e_exact, rel=0.005)
    # Per sample, raw receive times give a whole tick to one sample of each burst and nothing
    # to the others; the clock gives each sample about its period.
    raw_dt = np.diff(receive)
    assert np.mean(raw_dt == 0.0) > 0.5
    stamps = []
    clock.reset()
    for r in receive.tolist():
        stamps.append(clock.stamp(r))
    assert np.std(np.diff(stamps)[100:]) < 0.5 * np.std(raw_dt[100:])
    # A gap or a step back restarts the clock at the receive time.
    assert clock.stamp(receive[-1] + 5.0) == receive[-1] + 5.0
    assert clock.stamp(1.0) == 1.0
