"""Sign, unit and time checks of the measured DC power (replay report and node diagnostics).

The bundled reference trip is SYNTHETIC (the project's generator); the faults are made from it:
the power negated, divided by 1000, stamped late or early.
"""
from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given
from hypothesis import settings as hyp_settings
from hypothesis import strategies as st

from busenergy_ros import bagio
from busenergy_ros.core.live import LiveEstimator
from busenergy_ros.core.plausibility import (MIN_ENERGY_J, energy_checks, lag_check, speed_sources,
                                            unit_prefix)
from busenergy_ros.core.replay import replay_report, run_replay, score
from busenergy_ros.core.settings import load_settings

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / 'config' / 'estimator.yaml'
KWH = 3.6e6
UNIT_WARN = ('measured dc_power and the prediction differ by a unit factor (dc_power in W? '
             'velocity in m/s?)')


@pytest.fixture(scope='module')
def trip() -> Any:
    return bagio.read_trip(ROOT / 'bags' / 'reference_trip')


@pytest.fixture(scope='module')
def params() -> Any:
    return load_settings(CONFIG)


def _checks(report: dict[str, Any]) -> list[str]:
    return [n for n in report['notes'] if n.startswith('measured dc_power')]


def test_the_bundled_trip_passes(trip: Any, params: Any) -> None:
    report = replay_report(trip, params, bag='reference_trip')
    block = report['power_checks']
    assert _checks(report) == []
    assert block['energy_scale'] == pytest.approx(0.995, abs=0.01)
    assert block['sign_inverted'] is False and block['unit_hint'] is None
    # The sensor's 0.05 s first-order lag is all the lag there is.
    assert block['best_lag_s'] == pytest.approx(0.05, abs=0.05)
    assert block['lag_significant'] is False


@pytest.mark.parametrize(('fault', 'expect'), [
    ('negated', 'measured dc_power looks sign-inverted'),
    ('kW', 'measured dc_power energy is 0.000993 times the predicted: logged in kW instead of W?'),
    ('MW', 'logged in MW instead of W?'),
    ('negated kW', 'logged in kW instead of W?'),
])
def test_sign_and_unit_faults_are_named(trip: Any, params: Any, fault: str, expect: str) -> None:
    power = trip.power_w
    if 'negated' in fault:
        power = -power
    if 'kW' in fault:
        power = power / 1e3
    if 'MW' in fault:
        power = power / 1e6
    report = replay_report(dataclasses.replace(trip, power_w=power), params, bag='faulty')
    notes = _checks(report)
    assert any(expect in n for n in notes), notes
    block = report['power_checks']
    assert block['sign_inverted'] is ('negated' in fault)
    assert block['unit_hint'] == ('kW' if 'kW' in fault else 'MW' if 'MW' in fault else None)


@pytest.mark.parametrize(('unit', 'per_mps', 'scale'), [('km/h', 3.6, 0.11),
                                                         ('mph', 2.23694, 0.25)])
def test_a_speed_in_another_unit_is_named_instead_of_the_power(trip: Any, params: Any,
                                                               unit: str, per_mps: float,
                                                               scale: float) -> None:
    report = replay_report(dataclasses.replace(trip, velocity_mps=trip.velocity_mps * per_mps),
                           params, bag=unit)
    block = report['power_checks']
    assert block['energy_scale'] == pytest.approx(scale, abs=0.02)
    # Read in that unit the prediction matches the measurement (SYNTHETIC: 1.02 for km/h).
    assert block['speed_unit_hint'] == unit
    assert block['energy_scale_in_speed_unit'] == pytest.approx(1.0, abs=0.1)
    notes = [n for n in report['notes'] if unit in n or 'dc_power' in n]
    assert len(notes) == 1 and notes[0].startswith(f'velocity looks logged in {unit}'), notes


@pytest.mark.parametrize(('unit', 'per_mps', 'scale'), [('km/h', 3.6, 1.09e-4),
                                                         ('mph', 2.23694, 2.49e-4)])
def test_a_speed_and_a_power_both_in_other_units_are_both_named(
        trip: Any, params: Any, unit: str, per_mps: float, scale: float) -> None:
    # A logger writing kW and km/h: the energy scale (1e-4) is neither a unit prefix nor a speed
    # unit alone, and the note said only "a unit or scale error?" without naming either.
    report = replay_report(dataclasses.replace(trip, velocity_mps=trip.velocity_mps * per_mps,
                                               power_w=trip.power_w / 1e3), params, bag=unit)
    block = report['power_checks']
    assert block['energy_scale'] == pytest.approx(scale, rel=0.05)
    assert block['speed_unit_hint'] == unit and block['unit_hint'] == 'kW'
    # As logged (the power in kW) the energy scale read in that unit is 1e-3 (SYNTHETIC: 1.02e-3).
    assert block['energy_scale_in_speed_unit'] == pytest.approx(1e-3, rel=0.1)
    notes = [n for n in report['notes'] if unit in n or 'dc_power' in n]
    assert len(notes) == 1 and notes[0].startswith(
        f'velocity looks logged in {unit} and dc_power in kW: read as {unit} and kW, the '
        'predicted energy matches the measured (scale '), notes
    from busenergy_ros.tools.fleet import input_warnings
    assert input_warnings(report) == ['velocity_unit', 'dc_power_unit']


def test_a_factor_that_is_no_unit_is_not_named(trip: Any, params: Any) -> None:
    double = replay_report(dataclasses.replace(trip, velocity_mps=trip.velocity_mps * 2.0),
                           params, bag='double')
    assert double['power_checks']['speed_unit_hint'] is None
    assert not any('logged in' in n for n in double['notes'])


@pytest.mark.parametrize('shift_s', [0.4, 1.0, -0.7, 3.0])
def test_a_late_or_early_power_is_named_and_the_suggestion_fixes_it(
        trip: Any, shift_s: float) -> None:
    shifted = dataclasses.replace(trip, power_t_s=trip.power_t_s + shift_s)
    report = replay_report(shifted, load_settings(CONFIG), bag='shifted')
    block = report['power_checks']
    # The best lag is the shift plus the trip's own 0.05 s (sensor lag), to 0.03 s.
    assert block['best_lag_s'] == pytest.approx(shift_s + 0.05, abs=0.03)
    assert block['lag_significant'] is True
    notes = _checks(report)
    assert len(notes) == 1
    assert ('later' in notes[0]) == (shift_s > 0)
    suggested = float(notes[0].rsplit('estimator.power_lag_s ', 1)[1])
    fixed = replay_report(shifted, load_settings(
        CONFIG, overrides={'estimator.power_lag_s': suggested}), bag='shifted')
    assert _checks(fixed) == []
    base = replay_report(trip, load_settings(CONFIG), bag='reference_trip')
    # Paired at the suggested lag the RMSE is the unshifted trip's, within 0.3 kW (11.6 kW).
    assert fixed['power']['rmse_kw'] == pytest.approx(base['power']['rmse_kw'], abs=0.3)
    assert report['power']['rmse_kw'] > base['power']['rmse_kw'] + 3.0


def test_a_clock_offset_beyond_the_lag_parameter_or_the_trip_is_named(trip: Any,
                                                                      params: Any) -> None:
    late = replay_report(dataclasses.replace(trip, power_t_s=trip.power_t_s + 30.0), params,
                         bag='late')
    assert late['power_checks']['best_lag_s'] == pytest.approx(30.05, abs=0.03)
    notes = _checks(late)
    assert len(notes) == 1 and notes[0].endswith(
        'correct the dc_power clock (estimator.power_lag_s covers +-5 s)')
    # An hour off (a time zone): nothing overlaps, nothing is compared, and the note says why.
    hour = replay_report(dataclasses.replace(trip, power_t_s=trip.power_t_s + 3600.0), params,
                         bag='hour')
    assert hour['energy']['net_error_pct'] is None
    assert hour['power_checks']['best_lag_s'] is None
    overlap = [n for n in hour['notes'] if n.startswith('velocity and dc_power overlap')]
    assert len(overlap) == 1 and 'overlap for 0 of 2167 s' in overlap[0]
    assert 'clocks +3600 s apart?' in overlap[0]


def test_streaming_and_vectorised_reports_carry_the_same_checks(trip: Any, params: Any) -> None:
    shifted = dataclasses.replace(trip, power_t_s=trip.power_t_s + 1.0, power_w=-trip.power_w)
    stream = score(run_replay(shifted, params), 'b')
    vec = replay_report(shifted, params, bag='b')
    assert stream['notes'] == vec['notes']
    assert stream['power_checks']['sign_inverted'] is True
    for key, value in stream['power_checks'].items():
        if isinstance(value, float):
            assert vec['power_checks'][key] == pytest.approx(value, rel=1e-9), key
        else:
            assert vec['power_checks'][key] == value, key


def test_energy_checks_thresholds() -> None:
    kwh = KWH
    # Too little energy to tell: no verdict.
    assert energy_checks(0.5 * MIN_ENERGY_J, kwh, kwh, kwh) is None
    # A model 40 % off (a real effect, diagnose's job) is not a fault.
    ok = energy_checks(10 * kwh, 4 * kwh, 14 * kwh, 2.5 * kwh)
    assert ok is not None and ok.problems == () and not ok.sign_inverted and not ok.unit_error
    # Predicted 10 / 4 kWh, measured 4.2 / 9.6: crossed.
    inv = energy_checks(10 * kwh, 4 * kwh, 4.2 * kwh, 9.6 * kwh)
    assert inv is not None and inv.sign_inverted and len(inv.problems) == 1
    # A dead sensor (all zeros) is a scale fault without a prefix.
    dead = energy_checks(10 * kwh, 4 * kwh, 0.0, 0.0)
    assert dead is not None and dead.unit_error and dead.unit_hint is None
    assert 'a unit or scale error?' in dead.problems[0]
    # Five times off but no power of 1000: named as a scale error.
    five = energy_checks(10 * kwh, 4 * kwh, 70 * kwh, 30 * kwh)
    assert five is not None and five.unit_error and five.unit_hint is None


def test_lag_check_needs_enough_predictions_and_a_misfit() -> None:
    t = np.arange(50) * 0.1
    assert lag_check(t, np.ones(50), t, np.ones(50)) is None
    assert lag_check(t, np.ones(50), t[:1], np.ones(1)) is None
    # Identical or all-zero signals fit at every lag: no lag, nothing significant.
    t = np.arange(3000) * 0.1
    for signal in (np.zeros(3000), np.sin(t)):
        check = lag_check(t, signal, t, signal)
        assert check is not None and check.lag_s == 0.0 and not check.significant


def test_unit_prefix_only_near_a_power_of_1000() -> None:
    assert unit_prefix(0.000995) == 'kW' and unit_prefix(1.0e-6) == 'MW'
    assert unit_prefix(1.0e3) == 'mW'
    for scale in (0.003, 0.03, 0.1, 0.3, 1.0, 30.0, 0.0, math.nan):
        assert unit_prefix(scale) is None, scale


def test_a_power_that_stops_early_is_not_called_a_clock_offset(trip: Any, params: Any) -> None:
    keep = trip.power_t_s < 700.0
    early = replay_report(dataclasses.replace(trip, power_t_s=trip.power_t_s[keep],
                                              power_w=trip.power_w[keep]), params, bag='early')
    overlap = [n for n in early['notes'] if n.startswith('velocity and dc_power overlap')]
    assert len(overlap) == 1
    assert 'dc_power covers only part of the trip; only the overlap is compared' in overlap[0]
    assert 'clocks' not in overlap[0]


def _node_estimation(trip: Any, params: Any, power_w: Any) -> Any:
    live = LiveEstimator(params)
    events = sorted([(t, 0, v) for t, v in zip(trip.velocity_t_s.tolist(),
                                                trip.velocity_mps.tolist(), strict=True)]
                    + [(t, 1, p) for t, p in zip(trip.power_t_s.tolist(), power_w.tolist(),
                                                  strict=True)])
    for t, kind, value in events[:len(events) // 3]:
        if kind == 0:
            live.on_velocity(t, value)
        else:
            live.on_power(t, value)
    return live.task_statuses(events[len(events) // 3][0])['estimation']


@pytest.mark.parametrize(('scale', 'message', 'hint'), [
    (1.0, None, None),
    (-1.0, 'measured dc_power looks sign-inverted', None),
    (1e-3, UNIT_WARN, 'kW'),
])
def test_node_diagnostics_warn(trip: Any, params: Any, scale: float, message: str | None,
                               hint: str | None) -> None:
    status = _node_estimation(trip, params, trip.power_w * scale)
    for text in ('measured dc_power looks sign-inverted', UNIT_WARN):
        assert (text in status.message) == (text == message), status.message
    assert status.values.get('dc_power_unit_hint') == hint
    assert float(status.values['dc_power_energy_scale']) == pytest.approx(abs(scale), rel=0.1)


def test_fleet_rows_carry_the_failed_checks(trip: Any, params: Any) -> None:
    from busenergy_ros.tools.fleet import COLUMN_NAMES, input_warnings
    assert 'input_warnings' in COLUMN_NAMES
    ok = replay_report(trip, params, bag='ok')
    faulty = replay_report(dataclasses.replace(trip, power_w=-trip.power_w / 1e3), params,
                           bag='faulty')
    late = replay_report(dataclasses.replace(trip, power_t_s=trip.power_t_s + 1.0), params,
                         bag='late')
    assert input_warnings(ok) == []
    assert input_warnings(faulty) == ['dc_power_sign', 'dc_power_unit']
    assert input_warnings(late) == ['dc_power_lag']
    assert input_warnings({'sampling': {'fits': False}, 'power_checks': None}) == ['input_rates']
    kmh = replay_report(dataclasses.replace(trip, velocity_mps=trip.velocity_mps * 3.6), params,
                        bag='kmh')
    assert input_warnings(kmh) == ['velocity_unit']


@pytest.mark.parametrize(('method', 'value', 'hint'), [
    ('on_temperature', 285.15, ' (in kelvin?)'),
    ('on_temperature', 100.0, ' (in degrees Fahrenheit?)'),
    ('on_pressure', 1012.5, ' (in hPa?)'),
    ('on_pressure', 101.25, ' (in kPa?)'),
    ('on_humidity', 75.0, ' (in percent?)'),
    ('on_humidity', 1.03, ''),  # a saturated sensor in fog, not percent
    ('on_pressure', 3.0e6, ''),
])
def test_a_weather_value_in_another_unit_is_rejected_with_a_hint(params: Any, method: str,
                                                                  value: float,
                                                                  hint: str) -> None:
    from busenergy_ros.core.estimator import FilterSettings, StreamingEstimator
    from busenergy_ros.core.model import VehicleModel
    est = StreamingEstimator(VehicleModel.from_settings(params), None, FilterSettings())
    assert getattr(est, method)(value) is False
    reason = est.counters.last_reject_reason
    assert f'{value!r} outside (' in reason
    assert reason.endswith(')' + hint)  # the bounds, then the hint (none for 3e6 Pa)
    assert est.counters.weather_rejected == 1


# ---- the speed sensor: negated, stuck at standstill, stopping early --------------------------
def test_speed_sign_rule() -> None:
    from busenergy_ros.core.model import STANDSTILL_SPEED_MPS
    from busenergy_ros.core.plausibility import STANDSTILL_READ_MPS, speed_sign_inverted
    assert STANDSTILL_READ_MPS == STANDSTILL_SPEED_MPS  # "standstill" means one thing
    assert speed_sign_inverted(13671, 21682)
    assert not speed_sign_inverted(49, 100)       # too few to tell
    assert not speed_sign_inverted(200, 20000)    # reversing out of a bay: 1 % of the trip
    assert speed_sign_inverted(5000, 20000)       # a quarter of the trip


def test_standstill_regen_counts_only_standing_samples_away_from_motion() -> None:
    from busenergy_ros.core.plausibility import standstill_regen
    tv = np.arange(0.0, 60.0, 0.1)
    v = np.where((tv >= 10.0) & (tv < 40.0), 0.0, 8.0)  # reads standstill 10..40 s
    tp = tv + 0.01
    pw = np.full(len(tp), -50e3)  # regenerating throughout
    seconds, energy = standstill_regen(tv, v, tp, pw, 1.0)
    # Counted from 3 s after the last moving sample (9.9 s) to the end of the standstill.
    assert seconds == pytest.approx(40.0 - 12.9, abs=0.15)
    assert energy == pytest.approx(50e3 * seconds, rel=1e-9)
    # Noise and a large aux load at standstill are no regeneration.
    quiet = np.where(v == 0.0, 8e3 + 3e3 * np.sin(tp * 7.0), -50e3)
    assert standstill_regen(tv, v, tp, quiet, 1.0) == (0.0, 0.0)
    # A velocity more than max_gap_s old does not read standstill (the velocity stopped).
    assert standstill_regen(tv[:100], v[:100], tp[200:], pw[200:], 1.0) == (0.0, 0.0)


@pytest.mark.parametrize('window', [(600.0, 900.0), (1000.0, 1060.0)])
def test_a_speed_stuck_at_0_while_driving_is_named(trip: Any, params: Any,
                                                   window: tuple[float, float]) -> None:
    v = trip.velocity_mps.copy()
    v[(trip.velocity_t_s >= window[0]) & (trip.velocity_t_s < window[1])] = 0.0
    stuck = dataclasses.replace(trip, velocity_mps=v)
    report = replay_report(stuck, params, bag='stuck')
    block = report['speed_checks']
    # SYNTHETIC reference trip: it brakes 47 s (1.09 kWh) and 15 s (0.42 kWh) below -20 kW
    # inside these windows, away from the stops.
    assert block['standstill_regen_s'] > 10.0 and block['standstill_regen_kwh'] > 0.3
    notes = [n for n in report['notes'] if 'reads standstill' in n]
    assert len(notes) == 1 and 'velocity stuck at 0 or dropping out' in notes[0]
    # The streaming path (the node's code) gives the same block, and its counter the same sum.
    streamed = run_replay(stuck, params)
    assert score(streamed, 'stuck')['speed_checks'] == block
    assert streamed.live.estimator.counters.standstill_regen_s == pytest.approx(
        block['standstill_regen_s'], rel=1e-9)
    status = _node_estimation_all(stuck, params)
    assert 'measured dc_power regenerates while the velocity reads standstill' in status.message
    assert float(status.values['standstill_regen_s']) == pytest.approx(  # printed rounded
        block['standstill_regen_s'], rel=1e-4)
    from busenergy_ros.tools.fleet import input_warnings
    assert input_warnings(report) == ['velocity_stuck']


def _node_estimation_all(trip: Any, params: Any) -> Any:
    live = LiveEstimator(params)
    events = sorted([(t, 0, v) for t, v in zip(trip.velocity_t_s.tolist(),
                                                trip.velocity_mps.tolist(), strict=True)]
                    + [(t, 1, p) for t, p in zip(trip.power_t_s.tolist(),
                                                  trip.power_w.tolist(), strict=True)])
    for t, kind, value in events:
        (live.on_velocity if kind == 0 else live.on_power)(t, value)
    return live.task_statuses(events[-1][0])['estimation']


def test_the_bundled_trips_and_a_late_power_have_no_speed_fault(trip: Any, params: Any) -> None:
    for bag in ('reference_trip', 'second_trip'):
        report = replay_report(bagio.read_trip(ROOT / 'bags' / bag), params, bag=bag)
        assert report['speed_checks'] == {'negative_samples': 0, 'sign_inverted': False,
                                          'stamp_offset_s': 0.0, 'stamp_steps': 0,
                                          'two_sources': False,
                                          'scatter_mps': pytest.approx(0.030, abs=0.002),
                                          'stream_scatter_mps': pytest.approx(0.030,
                                                                              abs=0.002),
                                          'standstill_regen_s': 0.0,
                                          'standstill_regen_kwh': 0.0}
    status = _node_estimation_all(trip, params)
    assert 'velocity' not in status.message, status.message
    # 30 s late, braking falls into the next standstill: the clock is named, not the speed.
    late = replay_report(dataclasses.replace(trip, power_t_s=trip.power_t_s + 30.0), params,
                         bag='late')
    assert late['speed_checks']['standstill_regen_s'] > 60.0
    assert [n for n in late['notes'] if 'reads standstill' in n] == []
    assert any('paired 30.04 s later' in n for n in late['notes'])


def test_a_negated_speed_is_named(trip: Any, params: Any) -> None:
    negated = dataclasses.replace(trip, velocity_mps=-trip.velocity_mps)
    report = replay_report(negated, params, bag='negated')
    block = report['speed_checks']
    assert block['sign_inverted'] is True
    assert block['negative_samples'] == report['rejected']['velocity'] > 10000
    notes = [n for n in report['notes'] if n.startswith('velocity looks sign-inverted')]
    assert len(notes) == 1 and 'positive forward' in notes[0]
    assert score(run_replay(negated, params), 'negated')['speed_checks'] == block
    status = _node_estimation_all(negated, params)
    assert 'velocity looks sign-inverted' in status.message
    assert int(status.values['negative_speed_samples']) == block['negative_samples']
    from busenergy_ros.tools.fleet import input_warnings
    assert 'velocity_sign' in input_warnings(report)


def test_a_speed_that_stops_early_is_named(trip: Any, params: Any) -> None:
    keep = trip.velocity_t_s < 700.0
    early = replay_report(dataclasses.replace(trip, velocity_t_s=trip.velocity_t_s[keep],
                                              velocity_mps=trip.velocity_mps[keep]),
                          params, bag='early')
    overlap = [n for n in early['notes'] if n.startswith('velocity and dc_power overlap')]
    assert len(overlap) == 1
    assert 'of 2168 s of dc_power' in overlap[0]
    assert 'velocity covers only part of the trip; only the overlap is compared' in overlap[0]


# ---- the route: the stops of the other direction --------------------------------------------
def test_route_stop_match_counts_both_directions() -> None:
    from busenergy_ros.core.plausibility import route_note, route_stop_match
    stops = np.array([0.0, 300.0, 700.0, 1200.0, 1500.0, 2000.0])  # terminals at 0 and 2000
    assert route_stop_match(stops, 2000.0, np.array([310.0, 690.0, 1230.0, 1500.0])) == (
        4, 4, 0)
    assert route_stop_match(stops, 2000.0, 2000.0 - np.array([300.0, 700.0, 1200.0])) == (
        4, 0, 3)
    assert route_stop_match(stops, 2000.0, np.empty(0)) == (4, 0, 0)
    assert route_note(4, 4, 0, 2000.0, 2000.0) is None
    assert 'other direction' in str(route_note(4, 0, 4, 2000.0, 2000.0))
    # The wrong direction still stands at many stops by chance (lights, queues) ...
    assert 'other direction' in str(route_note(20, 13, 20, 2000.0, 2000.0))
    assert route_note(20, 16, 20, 2000.0, 2000.0) is None  # ... too close to tell
    assert 'not this route?' in str(route_note(8, 1, 2, 2000.0, 2000.0))
    # Skipped request stops on the right route (a quarter or more stood at), no note ...
    assert route_note(8, 2, 1, 2000.0, 2000.0) is None
    # ... nor for a trip that covers too little of the route, or a route of few stops.
    assert route_note(4, 0, 0, 1000.0, 2000.0) is None
    assert route_note(3, 0, 0, 2000.0, 2000.0) is None


def test_a_route_of_the_other_direction_is_named(trip: Any, params: Any, tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    ok = replay_report(trip, params, bag='ok')
    # SYNTHETIC reference trip: it stands at all 24 declared stops (and at lights).
    assert ok['route_checks'] == {'declared_stops': 24, 'stood_at_declared_stops': 24,
                                  'stood_at_reversed_stops': 6, 'fits': True,
                                  'max_position_m': pytest.approx(11199.6, abs=0.1),
                                  'beyond_route_end_at_s': None}
    rev = tmp_path / 'reversed.csv'
    params.route.route.reversed().to_csv(rev)
    wrong = load_settings(CONFIG, overrides={'route_file': str(rev)})
    report = replay_report(trip, wrong, bag='reversed')
    assert report['route_checks'] == {'declared_stops': 24, 'stood_at_declared_stops': 6,
                                      'stood_at_reversed_stops': 24, 'fits': False,
                                      'max_position_m': pytest.approx(11199.6, abs=0.1),
                                      'beyond_route_end_at_s': None}
    notes = [n for n in report['notes'] if n.startswith('route looks driven in the other')]
    assert 'stood at 24 of the route\'s 24 stops counted from its end, at 6' in notes[0]
    assert len(notes) == 1 and 'the route file of the opposite direction?' in notes[0]
    assert score(run_replay(trip, wrong), 'reversed')['route_checks'] == report['route_checks']
    from busenergy_ros.tools.fleet import input_warnings
    assert input_warnings(report) == ['route_mismatch'] and input_warnings(ok) == []
    # diagnose refuses it (its grade windows would be the route's, not an effect).
    from busenergy_ros.tools.diagnose import main as diagnose_main
    out = tmp_path / 'r.json'
    params_file = tmp_path / 'params.yaml'
    from busenergy_ros.core.params import load_params_file, params_to_yaml
    values = dict(load_params_file(CONFIG).values)
    values['route_file'] = str(rev)
    values['powertrain.loss_map_file'] = str(ROOT / 'config' / 'loss_map.csv')
    params_file.write_text(params_to_yaml(values))
    assert diagnose_main([str(ROOT / 'bags' / 'reference_trip'), '--params', str(params_file),
                          '--report', str(out), '--quiet']) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith('diagnose:') and '\n' not in err
    assert 'route looks driven in the other direction' in err and not out.exists()


def _diagnose_refuses(trip: Any, bag: Path, capsys: pytest.CaptureFixture[str]) -> str:
    """Write ``trip`` to ``bag``; ``diagnose`` must refuse it with one line on stderr and
    write nothing. Returns that line."""
    bagio.write_trip_bag(bag, trip)
    out = bag.parent / f'{bag.name}_diagnose.json'
    from busenergy_ros.tools.diagnose import main as diagnose_main
    assert diagnose_main([str(bag), '--params', str(CONFIG), '--report', str(out),
                          '--quiet']) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith('diagnose:') and '\n' not in err and not out.exists()
    return err


def _laps(trip: Any, n: int) -> Any:
    """``n`` copies of the trip one after the other (0.1 s apart): a service day never reset."""
    end = max(float(trip.velocity_t_s[-1]), float(trip.power_t_s[-1])) + 0.1
    fields = {}
    for name, value in (('velocity', 'velocity_mps'), ('power', 'power_w'),
                        ('temperature', 'temperature_c'), ('pressure', 'pressure_pa'),
                        ('humidity', 'humidity_rel')):
        t = getattr(trip, f'{name}_t_s')
        fields[f'{name}_t_s'] = np.concatenate([t + k * end for k in range(n)])
        fields[value] = np.tile(getattr(trip, value), n)
    fields['velocity_log_t_s'] = fields['velocity_t_s'].copy()
    return dataclasses.replace(trip, **fields)


def test_a_bag_of_several_trips_on_a_one_lap_route_is_named(
        trip: Any, params: Any, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # Two laps of the reference trip with its one-lap route: the node warned (diagnostics
    # 'energy to go'), replay reported energy-to-go figures against the route's end without a
    # word (on ten laps: an error of 49 % of the trip, band coverage 0).
    two = _laps(trip, 2)
    report = replay_report(two, params, bag='two laps')
    block = report['route_checks']
    assert block['fits'] is True  # it did stand at every stop, twice
    assert block['max_position_m'] == pytest.approx(2 * 11199.6, abs=1.0)
    # 11.2 km and 2 % + 50 m: past 11.474 km, 2167 s + the first minute of the second lap.
    assert 2168.0 < block['beyond_route_end_at_s'] < 2300.0
    notes = [n for n in report['notes'] if 'route end' in n]
    assert len(notes) == 1 and notes[0].startswith(
        "position beyond the route end (wrong route or the trip was not reset): it passes the "
        "route's 11.2 km at 22"), notes
    assert notes[0].endswith('energy to go is not meaningful past the route end (49 % of its '
                             '1 Hz points)'), notes
    assert score(run_replay(two, params), 'two laps')['route_checks'] == block
    from busenergy_ros.tools.fleet import input_warnings
    assert input_warnings(report) == ['beyond_route_end']
    # The node's diagnostics by the same rule (Route.end_limit_m).
    live = LiveEstimator(params)
    for t, v in zip(two.velocity_t_s.tolist(), two.velocity_mps.tolist(), strict=True):
        live.on_velocity(t, v)
    assert 'position beyond the route end' in live.task_statuses(
        float(two.velocity_t_s[-1]))['energy to go'].message
    # diagnose refuses it: past the route's end its grade is no road's (it learned a tailwind
    # of 5.2 m/s from the ten laps instead of the downhill).
    assert 'position beyond the route end' in _diagnose_refuses(two, tmp_path / 'two_laps',
                                                               capsys)


# ---- a power that never regenerates: logged as a magnitude, or clipped at 0 ------------------
@pytest.mark.parametrize(('fault', 'expect', 'warn'), [
    ('magnitude', 'matches the predicted discharged plus regenerated (0.993 times): logged as '
                  'a magnitude?', '(logged as a magnitude?)'),
    ('clipped', 'is exactly 0 on 37 % of its samples and never negative while the prediction '
                'regenerates 8.03 kWh: negative values clipped to 0', '(negative values '
                                                                      'clipped to 0?)'),
])
def test_a_power_that_never_regenerates_is_named(trip: Any, params: Any, fault: str,
                                                 expect: str, warn: str) -> None:
    power = np.abs(trip.power_w) if fault == 'magnitude' else np.maximum(trip.power_w, 0.0)
    faulty = dataclasses.replace(trip, power_w=power)
    report = replay_report(faulty, params, bag=fault)
    # SYNTHETIC reference trip: net -57 % (magnitude) and -39 % (clipped), without a word before.
    assert report['power_checks']['regen_missing'] == fault
    notes = _checks(report)
    assert len(notes) == 1 and expect in notes[0], notes
    assert score(run_replay(faulty, params), fault)['power_checks']['regen_missing'] == fault
    from busenergy_ros.tools.fleet import input_warnings
    assert input_warnings(report) == ['dc_power_never_negative']
    status = _node_estimation_all(faulty, params)
    assert f'measured dc_power never regenerates where the prediction does {warn}' in \
        status.message


def test_regeneration_really_off_is_no_logger_fault() -> None:
    # Regeneration off (a full battery): the braking power is the aux load, no zeros; the
    # discharged energy is the predicted discharged one, not discharged + regenerated.
    kwh = 3.6e6
    assert energy_checks(19.8 * kwh, 8.0 * kwh, 19.3 * kwh, 0.0, 0.0).regen_missing is None
    assert energy_checks(19.8 * kwh, 8.0 * kwh, 27.7 * kwh, 0.0).regen_missing == 'magnitude'
    assert energy_checks(19.8 * kwh, 8.0 * kwh, 19.3 * kwh, 0.0, 0.3).regen_missing == 'clipped'
    # 30 % more energy with the regeneration off is physics (an aux load), not |P|.
    assert energy_checks(19.8 * kwh, 8.0 * kwh, 25.7 * kwh, 0.0).regen_missing is None
    # Some regeneration measured: no finding.
    assert energy_checks(19.8 * kwh, 8.0 * kwh, 27.7 * kwh, 1.0 * kwh, 0.3).regen_missing is None


def _stepped(trip: Any, step_s: float, at_s: float = 1000.0) -> Any:
    """The trip with the speed sensor's clock stepping by ``step_s`` at ``at_s``: the velocity
    header stamps from there on, not their log times (the recorder's clock)."""
    stamps = np.where(trip.velocity_log_t_s >= at_s, trip.velocity_t_s + step_s,
                      trip.velocity_t_s)
    return dataclasses.replace(trip, velocity_t_s=stamps)


def _clock_notes(report: dict[str, Any]) -> list[str]:
    return [n for n in report['notes'] if n.startswith('velocity header stamps step')]


def test_stamp_clock_finds_steps_not_outliers_or_latency() -> None:
    from busenergy_ros.core.plausibility import stamp_clock
    rng = np.random.default_rng(5)
    log = np.arange(2000) * 0.1
    stamp = log - rng.uniform(0.0, 0.05, log.size)  # delivery latency
    clock = stamp_clock(stamp, log)
    assert clock is not None and clock.steps == () and abs(clock.offset_s) < 0.05
    assert clock.note() is None
    outlier = stamp.copy()
    outlier[700] += 1e6  # one stamp far off: the estimator rejects it, no clock step
    assert stamp_clock(outlier, log).steps == ()  # type: ignore[union-attr]
    stepped = np.where(log >= 100.0, stamp - 2.0, stamp)
    clock = stamp_clock(stepped, log)
    assert clock is not None and len(clock.steps) == 1
    assert clock.steps[0][0] == pytest.approx(100.0)
    assert clock.steps[0][1] == pytest.approx(-2.0, abs=0.05)
    assert stamp_clock(stamp[:30], log[:30]) is None  # too few to tell
    assert stamp_clock(stamp, log[:-1]) is None


def _two_sources(trip: Any, second: Any, offset_s: float) -> Any:
    """The trip's velocity with a second publisher's samples ``offset_s`` after each one."""
    t, v = np.asarray(trip.velocity_t_s), np.asarray(trip.velocity_mps)
    tt = np.concatenate([t, t + offset_s])
    vv = np.concatenate([v, second(t, v)])
    order = np.argsort(tt, kind='stable')
    return dataclasses.replace(trip, velocity_t_s=tt[order], velocity_mps=vv[order],
                               velocity_log_t_s=tt[order])


@pytest.mark.parametrize(('second', 'offset_s', 'named'), [
    ('lagged 0.6 s', 0.05, True), ('scaled 1.04', 0.05, True), ('scaled 1.04', 0.02, True),
    ('same sensor, own noise', 0.05, False)])
def test_two_publishers_on_velocity_are_named(trip: Any, params: Any, tmp_path: Path,
                                              capsys: pytest.CaptureFixture[str], second: str,
                                              offset_s: float, named: bool) -> None:
    # A second publisher on /velocity (another speed sensor, a bridge that republishes) puts
    # two readings on the topic that alternate sample by sample. Nothing was said: the speed
    # noise estimate took the alternation for noise (0.40 m/s for 0.03) and the energy split's
    # variance correction removed it (lagged 0.6 s: discharged -59 %, regenerated -49 %;
    # scaled: -32 / -29 %), and at 0.02 s apart the only note advised a 131-sample filter for
    # a "50 Hz" speed. A second sensor of the same calibration is a faster speed, not a fault.
    rng = np.random.default_rng(3)
    make = {'lagged 0.6 s': lambda t, v: np.interp(t - 0.6, t, v),
            'scaled 1.04': lambda t, v: 1.04 * v,
            'same sensor, own noise': lambda t, v: np.maximum(
                v + (v > 0) * np.round(rng.normal(0.0, 0.03, len(v)) / 0.01) * 0.01, 0.0)}
    two = _two_sources(trip, make[second], offset_s)
    report = replay_report(two, params, bag='two')
    block = report['speed_checks']
    notes = [n for n in report['notes'] if n.startswith('velocity looks published by two')]
    from busenergy_ros.tools.fleet import input_warnings
    assert block['two_sources'] is named
    assert block['stream_scatter_mps'] == pytest.approx(0.03, abs=0.01)
    if not named:
        assert notes == [] and block['scatter_mps'] < 0.06
        assert 'velocity_sources' not in input_warnings(report)
        return
    assert block['scatter_mps'] > 0.25
    assert len(notes) == 1 and 'publish one speed on /velocity' in notes[0], report['notes']
    assert 'velocity_sources' in input_warnings(report)
    # diagnose and learn_route refuse such a trip (one line, nothing written).
    bag = tmp_path / 'two'
    assert 'velocity looks published by two sources' in _diagnose_refuses(two, bag, capsys)
    from busenergy_ros.tools.learn_route import main as learn_main
    learned = tmp_path / 'learned'
    assert learn_main([str(bag), '--params', str(CONFIG), '--out', str(learned)]) == 2
    err = capsys.readouterr().err.strip()
    assert 'velocity looks published by two sources' in err and not learned.exists()


def test_speed_sources_on_a_regular_and_an_irregular_grid() -> None:
    # White noise at 10 Hz and at 20 Hz: one source. Two sensors 0.5 m/s apart: two, with
    # the grid regular (0.05 s apart) or not (0.02 / 0.08 s); too few moving samples: None.
    rng = np.random.default_rng(5)
    t = np.arange(0.0, 300.0, 0.1)
    v = 8.0 + 2.0 * np.sin(t / 20.0)
    one = speed_sources(t, v + rng.normal(0.0, 0.03, len(t)))
    assert one is not None and not one.two_sources
    assert one.scatter_mps == pytest.approx(0.03, rel=0.1)
    assert one.stream_scatter_mps == pytest.approx(0.03, rel=0.1)
    t2 = np.arange(0.0, 300.0, 0.05)
    fast = speed_sources(t2, 8.0 + 2.0 * np.sin(t2 / 20.0) + rng.normal(0.0, 0.03, len(t2)))
    assert fast is not None and not fast.two_sources
    for offset in (0.05, 0.02):
        tt = np.sort(np.concatenate([t, t + offset]))
        vv = 8.0 + 2.0 * np.sin(tt / 20.0) + rng.normal(0.0, 0.03, len(tt))
        vv[1::2] += 0.5
        two = speed_sources(tt, vv)
        assert two is not None and two.two_sources, offset
        assert two.stream_scatter_mps == pytest.approx(0.03, rel=0.15)
        assert two.step_mps == pytest.approx(0.5, abs=0.05)
    assert speed_sources(t[:300], v[:300]) is None
    assert speed_sources(t, np.zeros(len(t))) is None  # standing all the time


def test_the_nodes_speed_sources_meter_equals_the_offline_check(trip: Any, params: Any) -> None:
    # One rule: the node's streaming meter (LiveEstimator.speed_sources_meter, fed the accepted
    # samples) gives replay's figures to 1e-9, on the bundled trip and with a second publisher;
    # the node's diagnostics warn on the second.
    from busenergy_ros.core.estimator import accept_speed_samples
    from busenergy_ros.core.plausibility import SpeedSourcesMeter
    for data, two in ((trip, False), (_two_sources(trip, lambda t, v: 1.04 * v, 0.02), True)):
        t, v = np.asarray(data.velocity_t_s), np.asarray(data.velocity_mps)
        keep = accept_speed_samples(t, v, LiveEstimator(params).estimator.settings)
        offline = speed_sources(t[keep], v[keep])
        meter = SpeedSourcesMeter()
        for x, y in zip(t[keep].tolist(), v[keep].tolist(), strict=True):
            meter.add(x, y)
        streamed = meter.result()
        assert offline is not None and streamed is not None and offline.two_sources is two
        for name in ('scatter_mps', 'stream_scatter_mps', 'step_mps', 'stream_step_mps'):
            assert getattr(streamed, name) == pytest.approx(getattr(offline, name), rel=1e-9)
        assert streamed.two_sources is two
        live = LiveEstimator(params)
        for x, y in zip(t.tolist(), v.tolist(), strict=True):
            live.on_velocity(x, y)
        status = live.task_statuses(float(t[-1]))['estimation']
        assert ('velocity looks published by two sources' in status.message) is two
        assert float(status.values['velocity_scatter_mps']) == pytest.approx(
            offline.scatter_mps, rel=1e-3)


@pytest.mark.parametrize('step_s', [-2.0, 3600.0])
def test_a_step_of_the_speed_sensors_clock_is_named(trip: Any, params: Any,
                                                    step_s: float) -> None:
    # The velocity's header stamps stepping mid-trip against their log times (an NTP step or a
    # time zone on the speed sensor). Back 2 s: 19 samples rejected and the rest paired 2 s off
    # (RMSE 38.6 kW instead of 11.6) without a word, and diagnose learned a mass of -1933 kg
    # (net error -8.7 % after instead of +8.0 % before). Forward 1 h: every later sample was
    # rejected as stamped ahead, and the only note said the velocity covered part of the trip.
    from busenergy_ros.tools.fleet import input_warnings
    ok = replay_report(trip, params, bag='ok')
    assert _clock_notes(ok) == [] and ok['speed_checks']['stamp_steps'] == 0
    report = replay_report(_stepped(trip, step_s), params, bag='stepped')
    notes = _clock_notes(report)
    assert len(notes) == 1, report['notes']
    assert notes[0].startswith(f'velocity header stamps step {step_s:+.4g} s against their log '
                               'times at 1000 s')
    assert report['speed_checks']['stamp_steps'] == 1
    assert 'velocity_clock' in input_warnings(report)
    if step_s > 0:
        overlap = [n for n in report['notes'] if n.startswith('velocity and dc_power overlap')]
        assert len(overlap) == 1
        assert ('samples rejected: its header stamps step +3600 s against their log times at '
                '1000 s') in overlap[0]


def test_a_speed_sensor_clock_off_by_a_constant_is_named_not_the_power_clock(
        trip: Any, params: Any) -> None:
    # Header stamps 18 s behind their log times (a GPS-timed sensor, 18 leap seconds): the note
    # said "correct the dc_power clock", whose log times are the recorder's and right.
    report = replay_report(dataclasses.replace(trip, velocity_t_s=trip.velocity_t_s - 18.0),
                           params, bag='gps')
    notes = _checks(report)
    assert len(notes) == 1, report['notes']
    assert 'best paired 18.0' in notes[0]
    assert notes[0].endswith('the velocity header stamps are 18 s behind their log times (the '
                             "recorder's clock, which also times dc_power): correct the "
                             "velocity sensor's clock")
    assert report['speed_checks']['stamp_offset_s'] == pytest.approx(-18.0, abs=0.01)


def _write_stamped_bag(path: Path, trip: Any) -> Path:
    """``trip`` as a bag whose velocity header stamps are ``velocity_t_s`` and log times
    ``velocity_log_t_s`` (``bagio.write_trip_bag`` stamps at the log time)."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    from busenergy_ros import cdr
    events: list[tuple[int, int, bytes]] = []
    for t, log, v in zip(trip.velocity_t_s.tolist(), trip.velocity_log_t_s.tolist(),
                         trip.velocity_mps.tolist(), strict=True):
        events.append((trip.t0_ns + round(log * 1e9), 0,
                       bagio.encode_twist_stamped(trip.t0_ns + round(t * 1e9), v)))
    for t, p in zip(trip.power_t_s.tolist(), trip.power_w.tolist(), strict=True):
        events.append((trip.t0_ns + round(t * 1e9), 1, cdr.encode_float64(p)))
    events.sort(key=lambda e: (e[0], e[1]))
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        conns = [writer.add_connection(bagio.VELOCITY_TOPIC, bagio.TWIST_STAMPED,
                                       typestore=bagio.typestore()),
                 writer.add_connection(bagio.POWER_TOPIC, bagio.FLOAT64,
                                       typestore=bagio.typestore())]
        for log_ns, k, raw in events:
            writer.write(conns[k], log_ns, raw)
    return path


def test_diagnose_and_learn_route_refuse_a_step_of_the_speed_sensors_clock(
        trip: Any, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import json

    from busenergy_ros.tools import diagnose, learn_route
    bag = _write_stamped_bag(tmp_path / 'stepped', _stepped(trip, -2.0))
    assert bagio.read_trip(bag).velocity_t_s[-1] == pytest.approx(trip.velocity_t_s[-1] - 2.0)
    capsys.readouterr()
    assert diagnose.main([str(bag), '--params', str(CONFIG), '--report',
                          str(tmp_path / 'd.json')]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and 'velocity header stamps step -2 s' in err[0], err
    assert 'not diagnosed: fix the logger first' in err[0]
    assert not (tmp_path / 'd.json').exists()
    assert learn_route.main([str(bag), str(ROOT / 'bags' / 'reference_trip'), '--params',
                             str(CONFIG), '--out', str(tmp_path / 'lr'), '--quiet']) == 0
    refused = json.loads((tmp_path / 'lr' / 'learn_route.json').read_text())['refused']
    assert [r['bag'] for r in refused] == [str(bag)]
    assert 'velocity header stamps step -2 s' in refused[0]['reason']


@hyp_settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(0, 2500),
       offset=st.floats(0.0, 0.6), jitter=st.floats(0.0, 0.5), standing=st.floats(0.0, 0.5))
def test_speed_sources_meter_equals_the_vectorised_check_on_any_sequence(
        seed: int, n: int, offset: float, jitter: float, standing: float) -> None:
    # Random time grids (regular, jittered, duplicated stamps), speeds that stand, crawl and
    # drive, with or without a second source's offset: the streaming meter and the vectorised
    # check agree on None, on the verdict and on every figure (1e-9 relative).
    from busenergy_ros.core.plausibility import SpeedSourcesMeter
    rng = np.random.default_rng(seed)
    dt = 0.1 * (1.0 + jitter * rng.uniform(-1.0, 1.0, n))
    dt[rng.uniform(size=n) < 0.02] = 0.0  # repeated stamps
    t = np.cumsum(dt)
    v = np.clip(6.0 + 5.0 * np.sin(t / 15.0) + rng.normal(0.0, 0.05, n), 0.0, None)
    v[rng.uniform(size=n) < standing] = 0.0
    v[1::2] += offset
    offline = speed_sources(t, v)
    meter = SpeedSourcesMeter()
    for x, y in zip(t.tolist(), v.tolist(), strict=True):
        meter.add(x, y)
    streamed = meter.result()
    assert (offline is None) == (streamed is None)
    if offline is None or streamed is None:
        return
    assert streamed.two_sources is offline.two_sources
    for name in ('scatter_mps', 'stream_scatter_mps', 'step_mps', 'stream_step_mps'):
        a, b = getattr(streamed, name), getattr(offline, name)
        assert (math.isnan(a) and math.isnan(b)) or a == pytest.approx(b, rel=1e-9, abs=1e-12)
