"""replay's comparison basis: one gap rule for measured and predicted energy (SYNTHETIC trips)."""
from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from busenergy_ros.core.settings import load_settings
from busenergy_ros.core.replay import run_replay, score
from busenergy_ros.synth.driver import generate_trip
from busenergy_ros.synth.plant import PlantConfig
from busenergy_ros.synth.route_gen import make_route

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope='module')
def trip_and_params() -> tuple[Any, Any]:
    trip, _ = generate_trip(make_route('short'), PlantConfig.baseline(), seed=21)
    params = load_settings(ROOT / 'config' / 'estimator.yaml', overrides={'route_file': ''})
    return trip, params


def _report(trip: Any, params: Any) -> dict[str, Any]:
    return score(run_replay(trip, params, adaptation=False), 'synthetic')


def test_rejected_power_block_is_left_out_of_both_bases(trip_and_params: tuple[Any, Any]
                                                        ) -> None:
    trip, params = trip_and_params
    base = _report(trip, params)
    # Issue 9: 100 of 600 dc_power samples rejected (a 10 s block of NaN while driving).
    cut = trip.power_t_s[:600]
    power = trip.power_w.copy()
    start = int(np.argmax(np.abs(power[:600]) > 50e3))  # inside a high-power phase
    start = min(start, 490)
    power[start:start + 100] = np.nan
    short = dataclasses.replace(trip, velocity_t_s=trip.velocity_t_s[trip.velocity_t_s <= cut[-1]],
                                velocity_mps=trip.velocity_mps[trip.velocity_t_s <= cut[-1]],
                                power_t_s=cut, power_w=power[:600])
    clean = dataclasses.replace(short, power_w=trip.power_w[:600])
    r_clean, r_cut = _report(clean, params), _report(short, params)
    e_clean, e_cut = r_clean['energy'], r_cut['energy']
    assert r_cut['rejected']['dc_power'] == 100
    # The errors stay those of the clean trip: both bases lose the same 10 s.
    for key in ('discharged_error_pct', 'net_error_pct'):
        assert e_cut[key] == pytest.approx(e_clean[key], abs=3.0), key
    assert e_cut['excluded_s'] == pytest.approx(e_clean['excluded_s'] + 10.0, abs=0.5)
    assert e_cut['compared_s'] == pytest.approx(e_clean['compared_s'] - 10.0, abs=0.5)
    # Integrated each over its own time, the bases differ by the block (what issue 9 saw).
    all_time = e_cut['all_time']
    assert all_time['predicted_discharged_kwh'] > 1.1 * all_time['measured_discharged_kwh']
    assert base['energy']['excluded_s'] < 5.0


def test_scattered_rejections_are_bridged_and_gaps_excluded(trip_and_params: tuple[Any, Any]
                                                           ) -> None:
    trip, params = trip_and_params
    base = _report(trip, params)['energy']
    # Every 6th power sample rejected: bridged (the next sample holds over the gap).
    power = trip.power_w.copy()
    power[::6] = np.inf
    bridged = _report(dataclasses.replace(trip, power_w=power), params)['energy']
    assert bridged['compared_s'] == pytest.approx(base['compared_s'], abs=1.0)
    assert bridged['net_error_pct'] == pytest.approx(base['net_error_pct'], abs=0.5)
    # A 30 s velocity gap: no prediction spans it, so the measured power there is left out.
    t, v = trip.velocity_t_s, trip.velocity_mps
    keep = ~((t > 150.0) & (t < 180.0))
    gapped = _report(dataclasses.replace(trip, velocity_t_s=t[keep], velocity_mps=v[keep]),
                     params)['energy']
    assert gapped['excluded_s'] == pytest.approx(base['excluded_s'] + 30.0, abs=2.0)
    assert gapped['net_error_pct'] == pytest.approx(base['net_error_pct'], abs=3.0)
    # The power stream ends 60 s before the speed: that minute is excluded for both (it holds
    # the 1.3 s at the end that no prediction reaches anyway).
    end = trip.power_t_s < trip.power_t_s[-1] - 60.0
    early = _report(dataclasses.replace(trip, power_t_s=trip.power_t_s[end],
                                        power_w=trip.power_w[end]), params)['energy']
    assert 59.5 < early['excluded_s'] < base['excluded_s'] + 60.5


def test_prediction_time_and_filter_lag_are_reported(trip_and_params: tuple[Any, Any]) -> None:
    trip, params = trip_and_params
    result = run_replay(trip, params, adaptation=False)
    report = score(result, 'synthetic')
    # 27-sample window at 10 Hz: the prediction refers to 13 samples before its newest.
    assert report['power']['filter_lag_s'] == pytest.approx(1.3, abs=0.02)
    assert report['duration_s'] == pytest.approx(trip.velocity_t_s[-1] - trip.velocity_t_s[0])
    assert np.all(result.t_s <= result.sample_t_s)
