"""learn_route end to end on short SYNTHETIC trips: learned files, classes, refusals, band.

The trips come from the multi-trip generator (``synth.route_set``) on the 3 km ``short`` route
(its peak trips with a heavy congestion stretch), generated once per module: the full 3 x 8
study is ``bench/bench_energy_to_go.py``.
"""
from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from busenergy_ros.core.energy_to_go import driving_classes, parse_class_schedule
from busenergy_ros.core.live import LiveEstimator
from busenergy_ros.core.params import load_params_file, params_to_yaml
from busenergy_ros.core.settings import load_settings
from busenergy_ros.core.route import Route
from busenergy_ros.synth import route_set
from busenergy_ros.synth.route_gen import make_route
from busenergy_ros.tools import learn_route

ROOT = Path(__file__).resolve().parents[1]
LEARN = (0, 1, 2, 3, 4, 5)     # peak, offpeak, peak, offpeak, peak, offpeak
EVAL_PEAK, EVAL_OFFPEAK = 6, 7


@pytest.fixture(scope='module')
def trips(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    folder = tmp_path_factory.mktemp('short_set')
    truth = make_route('short')
    route_csv = route_set.write_route('short', folder)
    base = load_params_file(ROOT / 'config' / 'estimator.yaml')
    values = dict(base.values)
    lm = base.resolve('powertrain.loss_map_file')
    values['powertrain.loss_map_file'] = str(lm) if lm else ''
    values['route_file'] = str(route_csv)
    params = folder / 'params.yaml'
    params.write_text(params_to_yaml(values))
    bags = {}
    for k in LEARN + (EVAL_PEAK, EVAL_OFFPEAK):
        spec = route_set.trip_spec('short', k)
        bags[k] = folder / spec.name
        route_set.write_trip(spec, bags[k], truth)
    other = folder / 'flat_trip'
    route_set.write_trip(route_set.trip_spec('flat', 1), other)
    # a held-out pair from another draw of the set (set seed 1: other traffic, passengers,
    # weather and start times than the seed-0 trips learned from and developed on)
    held_out = {}
    for k in (EVAL_PEAK, EVAL_OFFPEAK):
        spec = route_set.trip_spec('short', k, set_seed=1)
        held_out[k] = folder / f'held_out_{spec.name}'
        route_set.write_trip(spec, held_out[k], truth)
    return {'folder': folder, 'params': params, 'bags': bags, 'other': other,
            'route_csv': route_csv, 'held_out': held_out}


def _learn(trips: dict[str, Any], out: Path, ks: tuple[int, ...], *extra: str) -> int:
    return learn_route.main([str(trips['bags'][k]) for k in ks] + list(extra)
                            + ['--params', str(trips['params']), '--out', str(out), '--quiet'])


#: The peak windows of the generator's schedule, given as the override (the 3 km trips are
#: too few and too noisy for the classes to be found in their durations alone, below).
PEAK_HOURS = '06:30-09:30+15:30-19:00'


@pytest.fixture(scope='module')
def learned(trips: dict[str, Any]) -> Path:
    out = trips['folder'] / 'learned'
    assert _learn(trips, out, LEARN, '--peak-hours', PEAK_HOURS) == 0
    return out


def test_classes_not_found_without_evidence_one_class_with_the_reason(
        trips: dict[str, Any], tmp_path: Path) -> None:
    # No peak hours given: the short route's durations (436..650 s off-peak, 762..1119 s peak)
    # do not separate beyond what sorting six trips of one population does (t 3.0 < 5.6).
    out = tmp_path / 'found'
    assert _learn(trips, out, LEARN) == 0
    report = json.loads((out / 'learn_route.json').read_text())
    assert report['energy_to_go.classes'] == ''
    assert any('do not differ systematically' in n for n in report['notes'])
    # too few trips for two classes of three: said so
    out5 = tmp_path / 'five'
    assert _learn(trips, out5, LEARN[:5], '--peak-hours', PEAK_HOURS) == 0
    report5 = json.loads((out5 / 'learn_route.json').read_text())
    assert report5['energy_to_go.classes'] == ''
    assert any('too few' in n or 'fewer than 3 trips in a class' in n
               for n in report5['notes'])


def test_writes_route_params_and_report(learned: Path, trips: dict[str, Any]) -> None:
    report = json.loads((learned / 'learn_route.json').read_text())
    assert [t['bag'] for t in report['trips']] == [str(trips['bags'][k]) for k in LEARN]
    assert report['refused'] == []
    assert 'SYNTHETIC' in report['data']
    # complete parameters file pointing at the learned route, loadable as it is
    params = load_params_file(learned / 'params.yaml')
    assert params.resolve('route_file') == learned / 'route.csv'
    # the observed ratio's weight: chosen leave-one-out among the candidates (0 = off)
    from busenergy_ros.core.route_learning import PRIOR_FRACTIONS
    prior = params['energy_to_go.observed_ratio_prior_fraction']
    assert prior in PRIOR_FRACTIONS
    assert prior == report['energy_to_go.observed_ratio_prior_fraction']
    assert 0.5 < params['energy_to_go.accel_mps2'] < 1.2
    assert 0.6 < params['energy_to_go.decel_mps2'] < 1.5
    route = Route.from_csv(learned / 'route.csv')
    declared = Route.from_csv(trips['route_csv'])
    assert route.length_m == declared.length_m
    # the declared columns keep their meaning: same grade and limits, same declared stops
    s = np.linspace(0.0, declared.length_m, 301)
    assert np.allclose(route.grade_at(s), declared.grade_at(s), atol=2e-3)
    assert np.array_equal(route.speed_limit_at(s), declared.speed_limit_at(s))
    assert np.array_equal(route.stops[0], declared.stops[0])
    classes = driving_classes(route)
    assert 'all' in classes
    every = classes['all']
    # every declared stop is a stop event with a high probability and a plausible dwell
    for stop in declared.stops[0]:
        i = int(np.searchsorted(route.s_m, stop))
        assert every.stop_probability[i] >= 0.75, stop
        assert 8.0 < every.dwell_s[i] < 90.0
    # signals and congestion queues are stop events too (more events than declared stops)
    assert np.sum(every.stop_probability > 0) > len(declared.stops[0])
    # cruise speed below the limit (the driver keeps under it), spread known from 4 trips
    inner = (route.s_m > 300.0) & (route.s_m < 2700.0)
    assert np.all(every.speed_mps[inner] <= route.speed_limit_at(route.s_m[inner]) * 1.06)
    assert every.spread_known
    assert every.energy_std_j[0] > 0.0 and every.energy_std_j[-1] == pytest.approx(0.0, abs=1e3)


def test_peak_and_offpeak_learned_apart(learned: Path) -> None:
    params = load_params_file(learned / 'params.yaml')
    schedule = dict(parse_class_schedule(params['energy_to_go.classes']))
    assert set(schedule) == {'peak', 'offpeak'}
    classes = driving_classes(Route.from_csv(learned / 'route.csv'))
    peak, off = classes['peak'], classes['offpeak']
    # peak trips are slower (traffic, congestion) and stand longer (more passengers)
    assert np.mean(peak.speed_mps) < np.mean(off.speed_mps)
    assert np.sum(peak.stop_probability * peak.dwell_s) > np.sum(off.stop_probability
                                                                  * off.dwell_s)
    report = json.loads((learned / 'learn_route.json').read_text())
    assert sorted(t['class'] for t in report['trips']) == ['offpeak'] * 3 + ['peak'] * 3
    # calibrated leave-one-out on the learning trips, three per class: near the nominal 0.9
    for name in ('peak', 'offpeak'):
        loo = report['classes'][name]['leave_one_out']
        assert len(loo) == 3
        coverage = np.mean([t['band_coverage'] for t in loo.values()])
        assert 0.75 <= coverage <= 1.0, (name, loo)
        assert 0.1 <= report['classes'][name]['band_scale'] <= 10.0
    # the load profile along the route is learned (passengers board early, alight later)
    lo, hi = report['classes']['peak']['load_change_along_route_kg']
    assert lo < -100.0 and hi > 100.0


def _replay(bag: Path, params: Path) -> dict[str, Any]:
    from busenergy_ros import bagio
    from busenergy_ros.core.replay import run_replay, score
    result = run_replay(bagio.read_trip(bag), load_settings(params))
    out: dict[str, Any] = score(result, str(bag))
    return out


@pytest.mark.parametrize('k, cls', [(EVAL_PEAK, 'peak'), (EVAL_OFFPEAK, 'offpeak')])
def test_held_out_trip_better_than_declared(learned: Path, trips: dict[str, Any], k: int,
                                            cls: str) -> None:
    declared = _replay(trips['bags'][k], trips['params'])['energy_to_go']
    rep = _replay(trips['bags'][k], learned / 'params.yaml')['energy_to_go']
    assert rep['class'] == cls and rep['profile'] == 'learned'
    assert declared['profile'] == 'planned' and declared['class'] is None
    assert 0.0 <= declared['band_coverage'] <= 1.0
    # 3 km, three trips per class, a single acceleration is ~10 % of the trip energy: looser
    # than the 3 x 8 study's targets (bench/bench_energy_to_go.py), still a gain
    assert rep['mae_pct_of_trip'] < 0.9 * declared['mae_pct_of_trip']
    assert rep['mae_pct_of_trip'] < 8.0
    assert rep['band_coverage'] >= 0.6
    assert 0.0 < rep['band_mean_width_pct_of_trip'] < 40.0


@pytest.mark.parametrize('k, cls', [(EVAL_PEAK, 'peak'), (EVAL_OFFPEAK, 'offpeak')])
def test_held_out_set_seed_1(learned: Path, trips: dict[str, Any], k: int, cls: str) -> None:
    # Trips of another draw of the generator than the learning (and development) trips.
    bag = trips['held_out'][k]
    declared = _replay(bag, trips['params'])['energy_to_go']
    rep = _replay(bag, learned / 'params.yaml')['energy_to_go']
    assert rep['class'] == cls
    assert rep['mae_pct_of_trip'] < 0.8 * declared['mae_pct_of_trip']
    assert rep['mae_pct_of_trip'] < 6.0
    # the band calibrated leave-one-out on three trips per class, nominal 0.9
    assert rep['band_coverage'] >= 0.7
    assert rep['band_mean_width_pct_of_trip'] < 40.0


def test_one_trip_works_with_a_note(trips: dict[str, Any], tmp_path: Path) -> None:
    out = tmp_path / 'one'
    assert _learn(trips, out, (1,)) == 0
    report = json.loads((out / 'learn_route.json').read_text())
    assert any('spread between trips is unknown' in n for n in report['notes'])
    assert report['energy_to_go.classes'] == ''
    every = driving_classes(Route.from_csv(out / 'route.csv'))['all']
    assert not every.spread_known
    assert report['classes']['all']['energy_to_go_std_at_start_kwh'] is None
    live = LiveEstimator(load_settings(out / 'params.yaml'))
    assert live.class_name == 'all'
    band = live.energy_to_go_band_j()
    e = live.energy_to_go_j()
    assert band is not None and e is not None and band[0] < e < band[1]


def test_trip_of_another_route_is_refused(trips: dict[str, Any], tmp_path: Path,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / 'mixed'
    rc = learn_route.main([str(trips['bags'][0]), str(trips['other']), '--params',
                           str(trips['params']), '--out', str(out), '--quiet'])
    assert rc == 0
    err = capsys.readouterr().err
    assert 'flat_trip' in err and 'does not match the route length' in err
    report = json.loads((out / 'learn_route.json').read_text())
    assert [r['bag'] for r in report['refused']] == [str(trips['other'])]
    # only that trip: exit 2, one line, nothing written
    out2 = tmp_path / 'none'
    rc = learn_route.main([str(trips['other']), '--params', str(trips['params']), '--out',
                           str(out2)])
    err = capsys.readouterr().err
    assert rc == 2 and len(err.strip().splitlines()) == 1
    assert err.startswith('learn_route:') and 'km' in err
    # A mismatch is the trip's fault or the route file's: the line names both.
    assert str(trips['other']) in err and '[route ' in err and 'route.csv]' in err, err
    assert not out2.exists()


def test_trip_with_a_sign_inverted_power_is_refused(trips: dict[str, Any], tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    from busenergy_ros.bagio import read_trip, write_trip_bag
    trip = read_trip(trips['bags'][2])
    negated = tmp_path / 'negated'
    write_trip_bag(negated, dataclasses.replace(trip, power_w=-trip.power_w))
    out = tmp_path / 'learned'
    rc = learn_route.main([str(trips['bags'][0]), str(negated), '--params',
                           str(trips['params']), '--out', str(out), '--quiet'])
    assert rc == 0
    err = capsys.readouterr().err
    assert 'negated' in err and 'looks sign-inverted' in err
    report = json.loads((out / 'learn_route.json').read_text())
    assert [r['bag'] for r in report['refused']] == [str(negated)]


def test_bad_inputs_exit_2_and_write_nothing(trips: dict[str, Any], tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / 'out'
    cases = [
        [str(tmp_path / 'missing_bag'), '--params', str(trips['params']), '--out', str(out)],
        [str(trips['bags'][0]), '--params', str(tmp_path / 'missing.yaml'), '--out', str(out)],
        [str(trips['bags'][0]), str(trips['bags'][0]), '--params', str(trips['params']),
         '--out', str(out)],
        ['--params', str(trips['params']), '--out', str(out)],
    ]
    for argv in cases:
        assert learn_route.main(argv) == 2, argv
        err = capsys.readouterr().err
        assert len(err.strip().splitlines()) == 1 and err.startswith('learn_route'), err
        assert not out.exists()


def test_class_picked_by_time_of_day(learned: Path) -> None:
    params = load_params_file(learned / 'params.yaml')
    schedule = parse_class_schedule(params['energy_to_go.classes'])
    live = LiveEstimator(load_settings(params))
    assert live.class_name == 'all'  # before the first speed sample
    peak_hour = next(a for name, w in schedule if name == 'peak' for a, _ in w)
    live.clock_offset_s = 86400.0 * 20000 + (peak_hour + 0.1) * 3600.0
    live.on_velocity(0.0, 0.0)
    assert live.class_name == 'peak'
    assert live.status(1.0).values['energy_to_go_class'] == 'peak'
    # a new trip picks again at its first sample
    live.reset('test')
    live.clock_offset_s += 86400.0 - 0.2 * 3600.0 + 12 * 3600.0
    off = live.class_name
    live.on_velocity(0.0, 0.0)
    hour = (live.clock_offset_s % 86400.0) / 3600.0
    expected = next((n for n, w in schedule for a, b in w
                     if (a <= hour < b if a <= b else hour >= a or hour < b)), 'all')
    assert live.class_name == expected
    assert off == 'peak'
    assert math.isfinite(live.predictor.total_j if live.predictor else math.nan)


def test_classes_found_in_durations_and_windows_from_start_times() -> None:
    from types import SimpleNamespace
    from typing import cast

    from busenergy_ros.core.route_learning import (TripFeatures, discover_split,
                                                   found_split_threshold, windows_from_trips)
    hours = [7.25, 10.5, 8.08, 13.0, 17.0, 20.0]
    durations = [2392.0, 1399.0, 2270.0, 1395.0, 2123.0, 1487.0]   # flat route, SYNTHETIC
    feats = cast('list[TripFeatures]', [SimpleNamespace(duration_s=d, hour_of_day=h)
                                        for d, h in zip(durations, hours, strict=True)])
    split = discover_split(feats)
    assert split is not None
    slow, fast, t = split
    assert slow == [0, 2, 4] and fast == [1, 3, 5] and t > found_split_threshold(6)
    schedule = dict(windows_from_trips(hours, ['peak' if k in slow else 'offpeak'
                                               for k in range(6)]))
    # every hour of the day belongs to exactly one class; each trip to its own class
    for h in np.arange(0.0, 24.0, 0.25):
        owners = [n for n, w in schedule.items()
                  if any((a <= h < b) if a <= b else (h >= a or h < b) for a, b in w)]
        assert len(owners) == 1, h
    for k, h in enumerate(hours):
        assert any((a <= h < b) if a <= b else (h >= a or h < b)
                   for a, b in schedule['peak' if k in slow else 'offpeak'])
    # one population (the same spread, no split): nothing found in 95 % of the cases
    rng = np.random.default_rng(5)
    found = 0
    for _ in range(200):
        same = cast('list[TripFeatures]', [SimpleNamespace(duration_s=d, hour_of_day=0.0)
                                           for d in 1800.0 + 150.0 * rng.standard_normal(6)])
        found += discover_split(same) is not None
    assert found <= 20   # nominal 5 % (10 of 200); binomial 99.9 % bound ~21


def test_vectorised_replay_picks_the_class_as_the_streaming_one(learned: Path,
                                                                 trips: dict[str, Any]) -> None:
    from busenergy_ros import bagio
    from busenergy_ros.core.replay import replay_report, run_replay, score
    trip = bagio.read_trip(trips['bags'][EVAL_PEAK])
    params = load_params_file(learned / 'params.yaml')
    settings = load_settings(params)
    fast = replay_report(trip, settings)['energy_to_go']
    slow = score(run_replay(trip, settings), '')['energy_to_go']
    assert fast['class'] == slow['class'] == 'peak'
    for key in ('mae_pct_of_trip', 'band_coverage', 'band_mean_width_pct_of_trip'):
        assert fast[key] == pytest.approx(slow[key], rel=1e-6, abs=1e-9), key


def test_design_trips_are_fresh_draws_of_the_class_with_the_set_trips_energy() -> None:
    # The design's own trips (bench --design-trips): the class's start times in turn from set
    # seeds 1000.. (never the learned or evaluated draws 0, 1, 2), each the plant's true DC
    # energy from each position to the end.
    grid = np.linspace(0.0, make_route('short').length_m, 61)
    energy, positions = route_set.design_energy_to_go('short', True, grid, 2, first_set_seed=1)
    assert energy.shape == (2, 61) and len(positions) == 2
    # trip 0 of the design = the peak trip 0 of set seed 1 (same seed, same plant): its truth
    _, truth = route_set.make_trip(route_set.trip_spec('short', 0, set_seed=1))
    dt = np.diff(truth.t_s)
    net_j = float(np.sum(0.5 * (truth.dc_power_w[1:] + truth.dc_power_w[:-1]) * dt))
    # the truth at the velocity samples (10 Hz) vs the 100 Hz plant the design integrates
    assert energy[0, 0] == pytest.approx(net_j, rel=0.01)
    assert energy[0, -1] == 0.0 and energy[1, -1] == 0.0
    assert energy[0, 0] != energy[1, 0]    # trip 1: the next peak start time, other draw
    # 1 Hz positions along the route, from the start to the end terminal
    assert positions[0][0] == pytest.approx(0.0, abs=1.0)
    assert positions[0][-1] == pytest.approx(grid[-1], abs=20.0)
    assert np.all(np.diff(positions[0]) >= 0.0)
    with pytest.raises(ValueError, match='n_trips'):
        route_set.design_energy_to_go('short', True, grid, 0)


def test_band_scale_pooled_over_the_classes_covers_the_nominal_share() -> None:
    # Two classes of three leave-one-out trips whose errors are a known multiple of the band's
    # half width: one scale for both, the nominal quantile of all their |error| / half width
    # (each times the fold-to-class factor of three trips, sqrt((1 + 1/3) / (1 + 1/2))).
    from busenergy_ros.core.route_learning import LooPoints, LooTrip, calibrate_bands
    rng = np.random.default_rng(5)

    def trip(name: str, spread: float) -> LooTrip:
        n = 200
        actual = np.linspace(8.0e6, 0.0, n)
        half = np.full(n, 0.3e6)
        pred = actual + spread * half * rng.standard_normal(n)
        return LooTrip(name, actual, pred, pred, np.full(n, 8.0e6), np.full(n, 8.0e6), half,
                       np.linspace(0.0, 1.0, n), 8.0e6)

    points = {'peak': LooPoints(3, [trip(f'p{k}', 0.5) for k in range(3)]),
              'offpeak': LooPoints(3, [trip(f'o{k}', 1.0) for k in range(3)])}
    result = calibrate_bands(points, 1.0, 0.9)
    factor = math.sqrt((1.0 + 1.0 / 3.0) / (1.0 + 1.0 / 2.0))
    ratios = np.concatenate([np.abs(t.with_j - t.actual_j) / t.half_j
                             for p in points.values() for t in p.trips])
    scale = float(np.quantile(ratios * factor, 0.9))
    assert result['peak'].band_scale == pytest.approx(scale, rel=1e-12)
    assert result['offpeak'].band_scale == result['peak'].band_scale
    # each class's trips at that scale: the tight class covered more, the wide one less, and
    # all points together the nominal share (times the fold factor's narrowing)
    cov = {name: np.mean([r['band_coverage'] for r in res.trips.values()])
           for name, res in result.items()}
    assert cov['peak'] > 0.9 > cov['offpeak']
    assert np.mean(ratios <= scale) == pytest.approx(0.9, abs=0.03)
    for res in result.values():
        for r in res.trips.values():
            assert r['band_mean_width_pct_of_trip'] == pytest.approx(
                100.0 * 2.0 * scale * 0.3e6 / 8.0e6, rel=1e-9)
    assert calibrate_bands({}, 1.0, 0.9) == {}


def test_trip_with_a_speed_dropping_out_or_negated_is_refused(
        trips: dict[str, Any], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from busenergy_ros.bagio import read_trip, write_trip_bag
    trip = read_trip(trips['bags'][2])
    # The speed reads 0 for 12 s from the first hard braking on (a sensor dropping out): the
    # distance stays within the route's tolerance, the regeneration meanwhile does not fit.
    t_brake = float(trip.power_t_s[(trip.power_w < -60e3) & (trip.power_t_s > 100.0)][0])
    v = trip.velocity_mps.copy()
    v[(trip.velocity_t_s >= t_brake - 2.0) & (trip.velocity_t_s < t_brake + 10.0)] = 0.0
    faults = {'dropout': dataclasses.replace(trip, velocity_mps=v),
              'speed_negated': dataclasses.replace(trip, velocity_mps=-trip.velocity_mps)}
    for name, faulty in faults.items():
        write_trip_bag(tmp_path / name, faulty)
    out = tmp_path / 'learned'
    rc = learn_route.main([str(trips['bags'][0])] + [str(tmp_path / n) for n in faults]
                          + ['--params', str(trips['params']), '--out', str(out), '--quiet'])
    assert rc == 0
    report = json.loads((out / 'learn_route.json').read_text())
    reasons = {Path(r['bag']).name: r['reason'] for r in report['refused']}
    assert set(reasons) == set(faults)
    assert 'while the velocity reads standstill' in reasons['dropout']
    assert 'velocity looks sign-inverted' in reasons['speed_negated']
