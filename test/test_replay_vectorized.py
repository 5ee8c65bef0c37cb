"""The vectorised replay path equals the streaming one (the node's code, sample by sample).

Every number of the report to 1e-9 relative, on the bundled SYNTHETIC reference trip and on
generated SYNTHETIC trips with gaps, dropped and rejected samples, bad weather and a reset.
"""
from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from busenergy_ros import bagio
from busenergy_ros.core.settings import load_settings
from busenergy_ros.core.replay import replay_report, replay_vectorized, run_replay, score
from busenergy_ros.synth.driver import generate_trip
from busenergy_ros.synth.plant import PlantConfig
from busenergy_ros.synth.route_gen import make_route

ROOT = Path(__file__).resolve().parents[1]
PARAMS = ROOT / 'config' / 'estimator.yaml'


def _flat(d: dict[str, Any], pre: str = '') -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f'{pre}{k}.'))
        else:
            out[pre + k] = v
    return out


def assert_same_report(a: dict[str, Any], b: dict[str, Any]) -> None:
    fa, fb = _flat(a), _flat(b)
    assert fa.keys() == fb.keys()
    for key, x in fa.items():
        y = fb[key]
        if isinstance(x, float) and isinstance(y, float):
            assert (x == y or (math.isnan(x) and math.isnan(y))
                    or abs(x - y) <= 1e-9 * max(abs(x), abs(y))), (key, x, y)
        else:
            assert x == y, (key, x, y)


def _both(trip: Any, params: Any, **kw: Any) -> tuple[dict[str, Any], dict[str, Any]]:
    return score(run_replay(trip, params, **kw), 'b'), replay_report(trip, params, bag='b', **kw)


def test_bundled_trip_same_report_with_and_without_adaptation() -> None:
    trip = bagio.read_trip(ROOT / 'bags' / 'reference_trip')
    params = load_settings(PARAMS)
    for adaptation in (None, False):
        stream, vec = _both(trip, params, adaptation=adaptation)
        assert_same_report(stream, vec)
        assert vec['energy_to_go'] is not None and vec['energy_to_go']['samples'] > 2000


@pytest.fixture(scope='module')
def generated() -> Any:
    trip, _ = generate_trip(make_route('short'), PlantConfig.baseline(speed_noise_mps=0.05),
                            seed=31)
    return trip


def test_generated_trip_with_gaps_drops_and_rejected_samples(generated: Any) -> None:
    params = load_settings(PARAMS, overrides={'route_file': ''})
    rng = np.random.default_rng(4)
    trip = generated
    keep_v = rng.random(len(trip.velocity_t_s)) > 0.05  # 5 % dropped
    keep_v[(trip.velocity_t_s > 100.0) & (trip.velocity_t_s < 112.0)] = False  # velocity gap
    keep_p = rng.random(len(trip.power_t_s)) > 0.05
    keep_p[(trip.power_t_s > 200.0) & (trip.power_t_s < 215.0)] = False  # power gap
    v = trip.velocity_mps[keep_v].copy()
    v[[10, 500, 1200]] = [np.nan, -4.0, 90.0]  # rejected speeds
    p = trip.power_w[keep_p].copy()
    p[[20, 700]] = [np.inf, 5e8]  # rejected powers
    temp = trip.temperature_c.copy()
    temp[[5, 50]] = [np.nan, 300.0]  # rejected weather
    bad = dataclasses.replace(trip, velocity_t_s=trip.velocity_t_s[keep_v], velocity_mps=v,
                              power_t_s=trip.power_t_s[keep_p], power_w=p, temperature_c=temp)
    stream, vec = _both(bad, params)
    assert stream['rejected'] == {'velocity': 3, 'dc_power': 2, 'weather': 2, 'gaps': 1}
    assert stream['energy']['excluded_s'] > 25.0
    assert_same_report(stream, vec)
    # With a route (energy to go at 1 Hz and the adaptation feeding it).
    route_params = load_settings(PARAMS, overrides={'route_file': ''})
    route_trip = dataclasses.replace(bad)
    stream, vec = _both(route_trip, route_params, adaptation=True)
    assert_same_report(stream, vec)


def test_generated_trip_with_route_and_reset(generated: Any, tmp_path: Path) -> None:
    make_route('short').write_csv(tmp_path / 'route.csv')
    params = load_settings(PARAMS, overrides={'route_file': str(tmp_path / 'route.csv')})
    stream, vec = _both(generated, params)
    assert vec['energy_to_go'] is not None
    assert_same_report(stream, vec)
    # Time going backwards (a restarted recording) resets the trip: the same report too (the
    # vectorised path hands such a trip to the streaming one).
    t, v = generated.velocity_t_s, generated.velocity_mps
    n = len(t)
    looped = dataclasses.replace(  # logged in order, stamps restarting after a third
        generated, velocity_t_s=np.concatenate([t[:n // 3], t]),
        velocity_mps=np.concatenate([v[:n // 3], v]),
        velocity_log_t_s=np.concatenate([t[:n // 3], t + t[n // 3]]))
    stream, vec = _both(looped, params)
    assert 'time went backwards' in ' '.join(stream['notes'])
    assert_same_report(stream, vec)


def test_vectorised_series_match_the_streaming_ones() -> None:
    trip = bagio.read_trip(ROOT / 'bags' / 'second_trip')
    params = load_settings(PARAMS)
    a = run_replay(trip, params)
    b = replay_vectorized(trip, params)
    for name in ('t_s', 'predicted_w', 'position_m', 'cum_pred_discharged_j', 'power_t_s',
                 'cum_meas_regenerated_j', 'etg_t_s', 'etg_predicted_j', 'etg_lower_j'):
        np.testing.assert_allclose(getattr(b, name), getattr(a, name), rtol=1e-9, atol=1e-6,
                                   err_msg=name)


def test_batched_energy_to_go_tables_equal_the_predictor_ones() -> None:
    """The batch replay's tables and lookups are the predictor's own numbers (bit for bit)."""
    from busenergy_ros.core.energy_to_go import (energy_to_go_at_j, planned_band_tables_j,
                                                 planned_tables_j)
    from busenergy_ros.core.live import LiveEstimator
    live = LiveEstimator(load_settings(PARAMS))
    predictor = live.predictor
    assert predictor is not None
    rng = np.random.default_rng(7)
    base = predictor.model
    models = [base.with_changes(mass_kg=float(rng.uniform(11000.0, 21000.0)),
                                rolling_resistance_coefficient=float(rng.uniform(0.004, 0.014)))
              for _ in range(24)]
    models += [models[3]] * 3  # repeated rows are evaluated once
    rhos = [float(rng.uniform(1.05, 1.35)) for _ in models]
    tables = planned_tables_j(predictor, models, rhos)
    expected = np.array([predictor.table_j(m, r) for m, r in zip(models, rhos, strict=True)])
    np.testing.assert_array_equal(tables, expected)
    # Tails only: from each row's first point on the same numbers, NaN before.
    first = rng.integers(0, tables.shape[1], len(models))
    tails = planned_tables_j(predictor, models, rhos, first)
    for row, k in enumerate(first.tolist()):
        np.testing.assert_array_equal(tails[row, k:], expected[row, k:])
        assert np.isnan(tails[row, :k]).all()
    length = predictor.route.length_m
    pos = np.concatenate([rng.uniform(-20.0, length + 20.0, 400),
                          [0.0, 5.0, 10.0, length - 3.0, length, length + 1.0, -1.0]])
    rows = rng.integers(0, len(models) - 1, len(pos))
    low = planned_tables_j(predictor, models[::-1], rhos)  # band models at each row's rho
    high = planned_tables_j(predictor, models[-1:] + models[:-1], rhos)
    lo_t, hi_t = planned_band_tables_j(tables, low, high)
    got = [energy_to_go_at_j(predictor, t, rows, pos) for t in (tables, lo_t, hi_t)]
    for i, (r, x) in enumerate(zip(rows.tolist(), pos.tolist(), strict=True)):
        predictor.recompute(models[r], rhos[r], band_models=(models[::-1][r],
                                                             models[r - 1]))
        assert got[0][i] == predictor.energy_to_go_j(x)
        assert (got[1][i], got[2][i]) == predictor.energy_to_go_band_j(x)
    # Models that differ in another parameter are refused (the replay evaluates them one by one).
    with pytest.raises(ValueError, match='more than mass'):
        planned_tables_j(predictor, [base, base.with_changes(aux_power_w=3000.0)], [1.2, 1.2])


def test_batch_replay_equals_streaming_without_observed_ratio_and_other_model() -> None:
    """Branches of the batch energy to go: no observed-ratio blend, a changed model, no power."""
    trip = bagio.read_trip(ROOT / 'bags' / 'second_trip')
    params = load_settings(PARAMS, overrides={'energy_to_go.observed_ratio_prior_fraction': 0.0,
                                              'powertrain.aux_power_w': 2500.0,
                                              'energy_to_go.model_error_pct': 0.0})
    stream, vec = _both(trip, params)
    assert vec['energy_to_go'] is not None
    assert_same_report(stream, vec)
    silent = dataclasses.replace(trip, power_t_s=trip.power_t_s[:0], power_w=trip.power_w[:0])
    stream, vec = _both(silent, load_settings(PARAMS))
    assert_same_report(stream, vec)


def test_adapter_update_many_equals_update_with_force() -> None:
    """The batch replay's RLS loop: the same state as update_with_force sample by sample,
    through warm-up, outliers (gated), rejected (NaN) samples and the mass and f_r clamps."""
    from busenergy_ros.core.adaptation import OnlineAdapter
    from busenergy_ros.core.model import VehicleModel
    model = VehicleModel.from_settings(load_settings(PARAMS))
    rng = np.random.default_rng(11)
    n = 3000
    v = rng.uniform(1.0, 20.0, n)
    a = rng.normal(0.0, 0.8, n)
    grade = rng.normal(0.0, 0.03, n)
    rho = rng.uniform(1.1, 1.3, n)
    force = (1.02 * 16000.0 * a + 16000.0 * 9.81 * (0.009 + grade) + 0.5 * 0.7 * 8.2 * rho * v * v
             + rng.normal(0.0, 300.0, n))
    force[rng.random(n) < 0.03] *= 8.0  # outliers
    force[rng.random(n) < 0.02] = np.nan  # rejected samples
    force[1500:1700] *= 3.0  # a load jump the mass clamp bounds
    one, many = OnlineAdapter(model), OnlineAdapter(model)
    for k in range(n):
        if force[k] == force[k]:
            one.update_with_force(float(v[k]), float(a[k]), float(grade[k]), float(rho[k]),
                                  float(force[k]))
        else:
            one.samples_rejected += 1
    phi0, phi1, y = many.regression_rows(v, a, grade, rho, force)
    for lo in range(0, n, 37):  # in pieces, as the replay calls it between its points
        many.update_many(phi0.tolist(), phi1.tolist(), y.tolist(), lo, min(lo + 37, n))
    assert one.outliers > 10 and one.samples_rejected > one.outliers
    assert vars(one) == vars(many)
