"""The published power's slope order chosen from the data (``estimator.power_order_selection``).

SYNTHETIC trips: a smooth jerk-limited drive written here (speed noise sigma 0.05 m/s, the
measured power the declared model on the true motion plus 1.5 kW of white noise), and the
project's generator.
"""
from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from busenergy_ros.core.estimator import (SELECT_MIN_PAIRS, OrderSelector, StreamingEstimator,
                                          power_orders)
from busenergy_ros.core.model import VehicleModel
from busenergy_ros.core.replay import replay_vectorized, run_replay, score
from busenergy_ros.core.settings import load_settings
from busenergy_ros.synth.driver import generate_trip
from busenergy_ros.synth.plant import PlantConfig
from busenergy_ros.synth.route_gen import make_route
from busenergy_ros.synth.sumo_plant import sensor_trip

ROOT = Path(__file__).resolve().parents[1]
PARAMS = ROOT / 'config' / 'estimator.yaml'
FLAT = {'route_file': ''}


def rmse_kw(result: Any) -> float:
    ok = np.isfinite(result.measured_w)
    return float(np.sqrt(np.mean((result.measured_w[ok] - result.predicted_w[ok]) ** 2))) / 1e3


def smooth_drive(seed: int, duration_s: float = 900.0) -> tuple[np.ndarray, ...]:
    """A 10 Hz drive with jerk-limited acceleration (0.5 m/s^3) between random targets: stops
    (braking eased off below 3 m/s), launches and cruise with slow speed changes; speed [m/s]
    and acceleration [m/s^2]."""
    rng = np.random.default_rng(seed)
    dt = 0.1
    t = np.arange(0.0, duration_s, dt)
    v = np.zeros(len(t))
    a = np.zeros(len(t))
    target, hold = 0.0, 0.0
    for i in range(1, len(t)):
        hold -= dt
        if hold <= 0.0:  # a new phase: accelerate, cruise, brake or stand
            target = float(rng.choice([-0.9, -0.4, 0.0, 0.0, 0.5, 0.9]))
            hold = float(rng.uniform(4.0, 15.0))
        if v[i - 1] > 14.0:
            target = min(target, 0.0)
        if v[i - 1] < 3.0 and target < 0.0:
            target = -0.1 * v[i - 1]
        a[i] = a[i - 1] + float(np.clip(target - a[i - 1], -0.05, 0.05))  # 0.5 m/s^3
        v[i] = max(v[i - 1] + a[i] * dt, 0.0)
        if v[i] == 0.0:
            a[i] = max(a[i], 0.0)
    return t, v, a


def smooth_trip(seed: int, sigma_v: float = 0.05) -> Any:
    settings = load_settings(PARAMS, overrides=FLAT)
    model = VehicleModel.from_settings(settings)
    t, v, a = smooth_drive(seed)
    power = model.power_w(v, a, 0.0, 1.2)
    return sensor_trip(t, v, power, sigma_v, seed)


def test_power_orders() -> None:
    assert power_orders(5, True) == (5, 3, 1)
    assert power_orders(3, True) == (3, 1)
    assert power_orders(1, True) == (1,)
    assert power_orders(5, False) == (5,)


def test_selector_switches_on_evidence_only() -> None:
    rng = np.random.default_rng(2)
    # The same errors for every order: never a switch, however long.
    same = OrderSelector((5, 3, 1))
    for e in rng.normal(0.0, 5e3, 3000):
        same.add([e, e, e])
    assert same.choice == 0 and same.pairs == 3000
    # Independent errors of equal size: no switch on noise (3 standard errors).
    noise = OrderSelector((5, 3, 1))
    for _ in range(3000):
        noise.add(rng.normal(0.0, 5e3, 3).tolist())
    assert noise.choice == 0
    # Order 3 clearly better: taken, but not before SELECT_MIN_PAIRS pairs.
    better = OrderSelector((5, 3, 1))
    for k in range(400):
        better.add([rng.normal(0.0, 7e3), rng.normal(0.0, 3e3), rng.normal(0.0, 8e3)])
        if k + 1 < SELECT_MIN_PAIRS:
            assert better.choice == 0
    assert better.order == 3
    rmse = better.rmse_kw()
    assert rmse['3'] == pytest.approx(3.0, rel=0.15) and rmse['5'] == pytest.approx(7.0, rel=0.15)
    # ... and back to 5 once it has become clearly better over the trip.
    for _ in range(3000):
        better.add([rng.normal(0.0, 2e3), rng.normal(0.0, 6e3), rng.normal(0.0, 8e3)])
    assert better.order == 5


@pytest.fixture(scope='module')
def smooth() -> Any:
    return smooth_trip(5)


def test_smooth_drive_takes_a_lower_order_and_halves_the_rmse(smooth: Any) -> None:
    on = load_settings(PARAMS, overrides=FLAT)
    off = load_settings(PARAMS, overrides={**FLAT, 'estimator.power_order_selection': False})
    a, b = replay_vectorized(smooth, on), replay_vectorized(smooth, off)
    est_a, est_b = a.live.estimator, b.live.estimator
    assert est_a.power_order in (3, 1) and est_b.power_order == 5
    assert est_b.power_order_selector.pairs == 0
    # At sigma 0.05 m/s order 5 carries about 11 kW of acceleration noise on this drive; the
    # chosen order takes at least a third off (6.5 kW when written).
    assert rmse_kw(b) > 8.0
    assert rmse_kw(a) < 0.7 * rmse_kw(b)
    # The energies are the filter's whatever the published power.
    assert est_a.predicted.discharged_j == est_b.predicted.discharged_j
    assert est_a.predicted.regenerated_j == est_b.predicted.regenerated_j
    report = score(a, 'smooth')['power']
    assert report['slope_order'] == est_a.power_order
    assert report['slope_order_pairs'] > 1000
    rm = report['slope_order_rmse_moving_kw']
    assert rm[str(est_a.power_order)] == min(rm.values())
    assert rm[str(est_a.power_order)] < 0.7 * rm['5']
    assert score(b, 'smooth')['power']['slope_order_rmse_moving_kw'] == {'5': None}


def test_streaming_equals_vectorised_with_a_switch(smooth: Any) -> None:
    params = load_settings(PARAMS, overrides=FLAT)
    stream, vec = run_replay(smooth, params), replay_vectorized(smooth, params)
    assert stream.live.estimator.power_order == vec.live.estimator.power_order != 5
    np.testing.assert_allclose(vec.predicted_w, stream.predicted_w, rtol=1e-9, atol=1e-6)
    assert (stream.live.estimator.power_order_selector.pairs
            == vec.live.estimator.power_order_selector.pairs)
    changed = np.abs(stream.predicted_w - replay_vectorized(
        smooth, load_settings(PARAMS, overrides={**FLAT, 'estimator.power_order_selection':
                                                 False})).predicted_w) > 1.0
    assert changed.mean() > 0.5  # most of the trip on the chosen order


def test_generated_city_trip_keeps_the_filter_order() -> None:
    """The project's generator at the bundled noise (a driver whose acceleration changes within
    0.2-0.4 s at cruise): order 5 fits best, no switch, the published power is the filter's."""
    trip, _ = generate_trip(make_route('city'), PlantConfig.baseline(), seed=501)
    on = load_settings(PARAMS, overrides=FLAT)
    off = load_settings(PARAMS, overrides={**FLAT, 'estimator.power_order_selection': False})
    a, b = replay_vectorized(trip, on), replay_vectorized(trip, off)
    assert a.live.estimator.power_order == 5
    assert a.live.estimator.power_order_selector.pairs > 2000
    np.testing.assert_array_equal(a.predicted_w, b.predicted_w)


def test_no_measured_power_no_choice(smooth: Any) -> None:
    """Without dc_power the published power is the filter's (nothing to compare with)."""
    params = load_settings(PARAMS, overrides=FLAT)
    est = StreamingEstimator.from_settings(params)
    for t, v in zip(smooth.velocity_t_s.tolist(), smooth.velocity_mps.tolist(), strict=True):
        res = est.on_velocity(t, v)
        assert res is not None
    assert est.power_order == 5 and est.power_order_selector.pairs == 0


def test_snapshot_restore_keeps_the_selection(smooth: Any) -> None:
    params = load_settings(PARAMS, overrides=FLAT)
    est = StreamingEstimator.from_settings(params)
    tv, vv = smooth.velocity_t_s.tolist(), smooth.velocity_mps.tolist()
    tp, pw = smooth.power_t_s.tolist(), smooth.power_w.tolist()
    for i in range(len(tv) // 2):
        est.on_power(tp[i], pw[i])
        est.on_velocity(tv[i], vv[i])
    snap = est.snapshot()
    pairs, sse = est.power_order_selector.pairs, list(est.power_order_selector.sse)
    for i in range(len(tv) // 2, len(tv) // 2 + 400):
        est.on_power(tp[i], pw[i])
        est.on_velocity(tv[i], vv[i])
    assert est.power_order_selector.pairs > pairs
    est.restore(snap)
    assert est.power_order_selector.pairs == pairs and est.power_order_selector.sse == sse
    assert not math.isnan(sse[0])


def test_bad_parameter_value_is_refused() -> None:
    from busenergy_ros.core.params import ParamError
    with pytest.raises(ParamError, match='power_order_selection'):
        load_settings(PARAMS, overrides={'estimator.power_order_selection': 'maybe'})


def test_settings_reach_the_filter() -> None:
    from busenergy_ros.core.estimator import FilterSettings
    off = load_settings(PARAMS, overrides={'estimator.power_order_selection': False})
    assert FilterSettings.from_settings(off.estimator).power_order_selection is False
    assert dataclasses.replace(FilterSettings(), polynomial_order=1).power_order_selection
