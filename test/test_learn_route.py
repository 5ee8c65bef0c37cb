"""learn_route end to end on short SYNTHETIC trips: learned files, classes, refusals, band.

The trips come from the multi-trip generator (``synth.route_set``) on the 3 km ``short`` route
(its peak trips with a heavy congestion stretch), generated once per module: the full 3 x 8
study is ``bench/bench_energy_to_go.py``.
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from busenergy_ros.core.energy_to_go import driving_classes, parse_class_schedule
from busenergy_ros.core.live import LiveEstimator
from busenergy_ros.core.params import load_params_file, params_to_yaml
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
    return {'folder': folder, 'params': params, 'bags': bags, 'other': other,
            'route_csv': route_csv}


def _learn(trips: dict[str, Any], out: Path, ks: tuple[int, ...], *extra: str) -> int:
    return learn_route.main([str(trips['bags'][k]) for k in ks] + list(extra)
                            + ['--params', str(trips['params']), '--out', str(out), '--quiet'])


@pytest.fixture(scope='module')
def learned(trips: dict[str, Any]) -> Path:
    out = trips['folder'] / 'learned'
    assert _learn(trips, out, LEARN) == 0
    return out


def test_writes_route_params_and_report(learned: Path, trips: dict[str, Any]) -> None:
    report = json.loads((learned / 'learn_route.json').read_text())
    assert [t['bag'] for t in report['trips']] == [str(trips['bags'][k]) for k in LEARN]
    assert report['refused'] == []
    assert 'SYNTHETIC' in report['data']
    # complete parameters file pointing at the learned route, loadable as it is
    params = load_params_file(learned / 'params.yaml')
    assert params.resolve('route_file') == learned / 'route.csv'
    assert params['energy_to_go.observed_ratio_prior_fraction'] == 0.0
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


def _replay(bag: Path, params: Path) -> dict[str, Any]:
    from busenergy_ros import bagio
    from busenergy_ros.core.replay import run_replay, score
    result = run_replay(bagio.read_trip(bag), load_params_file(params))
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


def test_one_trip_works_with_a_note(trips: dict[str, Any], tmp_path: Path) -> None:
    out = tmp_path / 'one'
    assert _learn(trips, out, (1,)) == 0
    report = json.loads((out / 'learn_route.json').read_text())
    assert any('spread between trips is unknown' in n for n in report['notes'])
    assert report['energy_to_go.classes'] == ''
    every = driving_classes(Route.from_csv(out / 'route.csv'))['all']
    assert not every.spread_known
    assert report['classes']['all']['energy_to_go_std_at_start_kwh'] is None
    live = LiveEstimator(load_params_file(out / 'params.yaml'))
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
    assert not out2.exists()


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
    live = LiveEstimator(params)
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
