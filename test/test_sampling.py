"""The rate check: do the estimator's sample-counted windows fit the logger's rate?

Trips are SYNTHETIC (the project's generator, its sensors sampled at other rates through
``PlantConfig.sample_period_s``).
"""
from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from busenergy_ros.core.live import LiveEstimator
from busenergy_ros.core.params import PARAMS_BY_NAME
from busenergy_ros.core.replay import replay_report, run_replay, score
from busenergy_ros.core.sampling import (DESIGN_FILTER_SPAN_S, MAX_WINDOW_SAMPLES, odd_window,
                                         window_fit)
from busenergy_ros.core.settings import load_settings
from busenergy_ros.synth.driver import generate_trip
from busenergy_ros.synth.plant import PlantConfig
from busenergy_ros.synth.route_gen import make_route

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / 'config' / 'estimator.yaml'


def _defaults() -> tuple[int, int, int, float]:
    return tuple(PARAMS_BY_NAME[f'estimator.{k}'].default for k in (  # type: ignore[return-value]
        'filter_window_samples', 'filter_polynomial_order', 'derivative_window_samples',
        'max_gap_s'))


def test_the_defaults_are_the_design_spans_at_10_hz() -> None:
    n, order, deriv, gap = _defaults()
    fit = window_fit(0.1, n, order, deriv, gap)
    assert fit.fits and fit.note() is None and fit.problems == ()
    assert fit.filter_window_span_s == pytest.approx(DESIGN_FILTER_SPAN_S)
    # Asked what would fit 10 Hz, it names the defaults themselves.
    assert fit.suggested == {'filter_window_samples': n, 'filter_polynomial_order': order,
                             'derivative_window_samples': deriv, 'max_gap_s': gap}
    # Jitter of a few ms does not matter; 20 Hz (1.3 s) still fits, 50 Hz (0.52 s) and 5 Hz
    # (5.2 s) do not.
    assert window_fit(0.1025, n, order, deriv, gap).fits
    assert window_fit(0.05, n, order, deriv, gap).fits
    assert not window_fit(0.02, n, order, deriv, gap).fits
    assert not window_fit(0.2, n, order, deriv, gap).fits


@pytest.mark.parametrize(('interval_s', 'window', 'order', 'deriv', 'gap'), [
    (1.0, 5, 3, 3, 2.5),      # 1 Hz: 5 samples at least, order capped at window - 2, gaps widened
    (0.5, 7, 5, 3, 1.25),
    (0.2, 13, 5, 5, 1.0),
    (0.02, 131, 5, 51, 1.0),
    (0.005, 199, 5, 199, 1.0),  # 200 Hz: the parameters' bound, not 601
])
def test_suggestions_give_the_design_spans(interval_s: float, window: int, order: int,
                                           deriv: int, gap: float) -> None:
    fit = window_fit(interval_s, *_defaults())
    assert fit.suggested == {'filter_window_samples': window, 'filter_polynomial_order': order,
                             'derivative_window_samples': deriv, 'max_gap_s': gap}
    # A suggestion is a valid parameter set, and it fits (at 200 Hz the bound of 199 samples,
    # 1 s, is as close as the parameters get and counts as fitting).
    for key, value in fit.suggested.items():
        spec = PARAMS_BY_NAME[f'estimator.{key}']
        assert spec.min <= value <= spec.max, key
    again = window_fit(interval_s, window, order, deriv, gap)
    assert again.fits
    note = fit.note()
    assert note is not None and f'estimator.filter_window_samples {window}' in note
    assert ('max_gap_s 1 s is shorter' in note) == (interval_s > 1.0 / 1.5)
    # The note names only what changes.
    assert ('estimator.filter_polynomial_order' in note) == (order != 5)
    assert ('estimator.max_gap_s' in note) == (gap != 1.0)


def test_every_rate_from_250_hz_to_a_third_of_a_hz_fits_with_its_suggestion() -> None:
    """Round trip over a sweep of intervals: the suggested values fit when checked again, and a
    misfit always names a change (at the slowest and fastest rates the nearest window is as
    good as it gets and counts as fitting)."""
    for dt in np.exp(np.linspace(np.log(0.004), np.log(3.0), 400)):
        fit = window_fit(float(dt), *_defaults())
        s = fit.suggested
        again = window_fit(float(dt), int(s['filter_window_samples']),
                           int(s['filter_polynomial_order']),
                           int(s['derivative_window_samples']), float(s['max_gap_s']))
        assert again.fits, (dt, again.problems)
        assert fit.fits or fit.changes(), dt
        note = fit.note()
        assert note is None or not note.endswith('set '), note


def test_window_bound_is_the_parameters_bound() -> None:
    for key in ('filter_window_samples', 'derivative_window_samples'):
        assert PARAMS_BY_NAME[f'estimator.{key}'].max == MAX_WINDOW_SAMPLES
    assert odd_window(3.0, 1e-6) == MAX_WINDOW_SAMPLES - 1
    assert odd_window(3.0, 100.0) == 3
    assert odd_window(3.0, 100.0, 5) == 5 and odd_window(2.6, 1.0, 5) == 5


def test_power_interval_widens_the_gap_rule() -> None:
    fit = window_fit(0.1, *_defaults(), power_median_interval_s=2.0)
    assert not fit.fits
    assert fit.changes() == {'max_gap_s': 5.0}
    note = fit.note()
    assert note is not None and note.startswith('velocity every 0.1 s, dc_power every 2 s: ')
    assert 'shorter than 1.5 dc_power intervals' in note and note.endswith('estimator.max_gap_s 5')
    assert window_fit(0.1, *_defaults(), power_median_interval_s=0.5).fits


@pytest.mark.parametrize('bad', [0.0, -0.1, float('nan'), float('inf')])
def test_bad_interval_is_refused_by_name(bad: float) -> None:
    with pytest.raises(ValueError, match='median sample interval'):
        window_fit(bad, *_defaults())
    with pytest.raises(ValueError, match='median dc_power interval'):
        window_fit(0.1, *_defaults(), power_median_interval_s=bad)


@pytest.fixture(scope='module')
def two_hz() -> tuple[Any, Any, Any]:
    """A 2 Hz trip on the short route, its truth, and the declared parameters without route."""
    trip, truth = generate_trip(make_route('short'), PlantConfig.baseline(sample_period_s=0.5),
                                seed=31)
    return trip, truth, load_settings(CONFIG, overrides={'route_file': ''})


def _bias_pct(result: Any, truth: Any) -> tuple[float, float]:
    """Predicted discharged / regenerated energy against the declared model on the plant's
    100 Hz true motion (flat: the parameters carry no route), in %."""
    live = result.live
    fine = truth.fine
    rho = np.interp(fine['t_s'], truth.t_s, truth.air_density_kg_m3)
    p = live.model.power_w(fine['speed_mps'], fine['accel_mps2'], 0.0, rho)
    dt = np.diff(fine['t_s'], append=fine['t_s'][-1])
    floor = (np.sum(np.maximum(p, 0.0) * dt), np.sum(np.maximum(-p, 0.0) * dt))
    pred = live.estimator.predicted
    return (100.0 * (pred.discharged_j / floor[0] - 1.0),
            100.0 * (pred.regenerated_j / floor[1] - 1.0))


def test_replay_names_the_misfit_and_the_suggestion_removes_the_bias(
        two_hz: tuple[Any, Any, Any]) -> None:
    trip, truth, params = two_hz
    result = run_replay(trip, params, adaptation=False)
    report = score(result, 'synthetic')
    block = report['sampling']
    assert block['velocity_median_interval_s'] == pytest.approx(0.5, abs=0.005)
    assert block['filter_window_span_s'] == pytest.approx(13.0, abs=0.2)
    assert block['fits'] is False
    assert block['suggested']['filter_window_samples'] == 7
    assert any('estimator.filter_window_samples 7' in note for note in report['notes'])
    # The vectorised path reports the same block and note.
    vec = replay_report(trip, params, bag='synthetic', adaptation=False)
    assert vec['sampling'] == block and vec['notes'] == report['notes']
    # With the suggested values the 15 s smear is gone (SYNTHETIC, seed 31: discharged /
    # regenerated -3.5 / -5.4 % by default, +0.15 / +0.43 % suggested; tolerance: the
    # suggestion removes at least 3/4 of the regenerated bias and leaves less than 1.5 %).
    tuned = load_settings(CONFIG, overrides={'route_file': '', **{
        f'estimator.{k}': v for k, v in block['suggested'].items()}})
    tuned_result = run_replay(trip, tuned, adaptation=False)
    d0, r0 = _bias_pct(result, truth)
    d1, r1 = _bias_pct(tuned_result, truth)
    assert r0 < -3.0 and d0 < -2.0
    assert abs(r1) < min(1.5, 0.25 * abs(r0)) and abs(d1) < 1.0
    assert score(tuned_result, 'synthetic')['sampling']['fits'] is True


def test_ten_hz_trip_fits_without_a_note() -> None:
    trip, _ = generate_trip(make_route('short'), PlantConfig.baseline(), seed=32)
    report = replay_report(trip, load_settings(CONFIG, overrides={'route_file': ''}),
                           bag='synthetic', adaptation=False)
    assert report['sampling']['fits'] is True
    assert report['sampling']['velocity_median_interval_s'] == pytest.approx(0.1, abs=0.002)
    assert not any('velocity every' in note for note in report['notes'])


def test_too_few_samples_give_no_verdict() -> None:
    trip, _ = generate_trip(make_route('short'), PlantConfig.baseline(), seed=33)
    short = dataclasses.replace(trip, velocity_t_s=trip.velocity_t_s[:15],
                                velocity_mps=trip.velocity_mps[:15])
    report = replay_report(short, load_settings(CONFIG, overrides={'route_file': ''}),
                           bag='synthetic', adaptation=False)
    assert report['sampling'] is None


def test_node_diagnostics_warn_with_the_suggestion(two_hz: tuple[Any, Any, Any]) -> None:
    trip, _, params = two_hz
    for period_trip, expect_warn in ((trip, True), (generate_trip(
            make_route('short'), PlantConfig.baseline(), seed=34)[0], False)):
        live = LiveEstimator(params)
        t = period_trip.velocity_t_s[:120]
        for ti, vi in zip(t.tolist(), period_trip.velocity_mps[:120].tolist(), strict=True):
            live.on_velocity(ti, vi)
        inputs = live.task_statuses(t[-1])['inputs']
        warned = 'estimator windows do not fit the input rates' in inputs.message
        assert warned == expect_warn
        assert float(inputs.values['filter_window_span_s']) == pytest.approx(
            13.0 if expect_warn else 2.6, rel=0.02)
        if expect_warn:
            assert inputs.values['sampling_suggested'] == (
                'estimator.filter_window_samples=7, estimator.derivative_window_samples=3, '
                'estimator.max_gap_s=1.25')
        else:
            assert 'sampling_suggested' not in inputs.values


def test_sparse_power_is_named_and_the_suggested_gap_rule_compares_the_trip() -> None:
    """dc_power every 2 s (a telematics logger) and velocity at 10 Hz: with max_gap_s 1 s every
    power interval is a gap, nothing is compared and the errors are null; the note says so and
    the suggested max_gap_s compares the whole trip."""
    trip, _ = generate_trip(make_route('short'), PlantConfig.baseline(), seed=35)
    sparse = dataclasses.replace(trip, power_t_s=trip.power_t_s[::20], power_w=trip.power_w[::20])
    params = load_settings(CONFIG, overrides={'route_file': ''})
    report = replay_report(sparse, params, bag='synthetic', adaptation=False)
    assert report['energy']['net_error_pct'] is None
    assert report['sampling']['dc_power_median_interval_s'] == pytest.approx(2.0, abs=0.01)
    assert report['sampling']['suggested']['max_gap_s'] == 5.0
    notes = [n for n in report['notes'] if 'dc_power every 2 s' in n]
    assert len(notes) == 1 and notes[0].endswith('set estimator.max_gap_s 5')
    tuned = load_settings(CONFIG, overrides={'route_file': '', 'estimator.max_gap_s': 5.0})
    fixed = replay_report(sparse, tuned, bag='synthetic', adaptation=False)
    full = replay_report(trip, params, bag='synthetic', adaptation=False)
    assert fixed['sampling']['fits'] is True
    assert fixed['energy']['excluded_s'] < 0.01 * fixed['duration_s'] + 2.0
    assert fixed['energy']['predicted_net_kwh'] == pytest.approx(
        full['energy']['predicted_net_kwh'], rel=1e-9)
    # Instants 2 s apart are a coarse measurement of a power that changes within a second: the
    # measured net energy is 4.4 % below the 10 Hz one on this 10-minute trip (SYNTHETIC,
    # seed 35; 1 Hz: +1.5 %), so the tolerance is 6 %.
    assert fixed['energy']['measured_net_kwh'] == pytest.approx(
        full['energy']['measured_net_kwh'], rel=0.06)


def test_diagnose_reports_the_misfit_with_its_before_figures(two_hz: tuple[Any, Any, Any]
                                                             ) -> None:
    from busenergy_ros.core.diagnose_report import diagnose_trip
    from busenergy_ros.tools.diagnose import _stdout_summary
    trip, _, params = two_hz
    report = diagnose_trip(trip, params, bag='two_hz').report
    notes = [n for n in report['before']['notes'] if n.startswith('velocity every 0.5 s')]
    assert len(notes) == 1 and 'estimator.derivative_window_samples 3' in notes[0]
    assert f'note: {notes[0]}' in _stdout_summary(report)
