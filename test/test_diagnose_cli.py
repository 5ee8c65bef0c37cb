"""diagnose tool: CONTRACT report keys, learned params that replay loads, bad input -> exit 2.

SYNTHETIC short-route trips (``busenergy_ros.synth``) with the hidden -4 % ramp.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from busenergy_ros.bagio import write_trip_bag
from busenergy_ros.core.params import load_params_file, params_to_yaml
from busenergy_ros.synth.driver import generate_trip
from busenergy_ros.synth.plant import PlantConfig
from busenergy_ros.synth.route_gen import SHORT_HIDDEN_RAMP, make_route
from busenergy_ros.tools.diagnose import main

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope='module')
def bags(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp('cli')
    rt = make_route('short')
    rt.write_csv(d / 'route.csv')
    values = dict(load_params_file(ROOT / 'config' / 'estimator.yaml').values)
    values['powertrain.loss_map_file'] = str(ROOT / 'config' / 'loss_map.csv')
    values['route_file'] = 'route.csv'
    (d / 'params.yaml').write_text(params_to_yaml(values))
    out = {'dir': d, 'params': d / 'params.yaml'}
    for name, seed in (('trip1', 3), ('trip2', 11)):
        trip, _ = generate_trip(rt, PlantConfig.baseline(hidden_grades=(SHORT_HIDDEN_RAMP,)),
                                seed=seed)
        write_trip_bag(d / name, trip)
        out[name] = d / name
    trip, _ = generate_trip(rt, PlantConfig.baseline(), seed=5)
    still = trip.__class__(**{**trip.__dict__, 'velocity_mps': np.zeros_like(trip.velocity_mps)})
    write_trip_bag(d / 'still', still)
    out['still'] = d / 'still'
    # Standing for real (a parked bus with the HVAC on): no regeneration, so no logger fault.
    rng = np.random.default_rng(5)
    parked = trip.__class__(**{**still.__dict__, 'power_w': 5000.0 + 1000.0 * rng.standard_normal(
        len(trip.power_w))})
    write_trip_bag(d / 'parked', parked)
    out['parked'] = d / 'parked'
    speed_negated = trip.__class__(**{**trip.__dict__, 'velocity_mps': -trip.velocity_mps})
    write_trip_bag(d / 'speed_negated', speed_negated)
    out['speed_negated'] = d / 'speed_negated'
    nopower = trip.__class__(**{**trip.__dict__, 'power_t_s': np.empty(0),
                                'power_w': np.empty(0), 'has_power': False})
    write_trip_bag(d / 'nopower', nopower)
    out['nopower'] = d / 'nopower'
    # Logger faults: regeneration logged positive; the power logged in kW; as |P|.
    for name, power in (('negated', -trip.power_w), ('kw', trip.power_w / 1e3),
                        ('magnitude', np.abs(trip.power_w))):
        write_trip_bag(d / name, trip.__class__(**{**trip.__dict__, 'power_w': power}))
        out[name] = d / name
    mph = trip.__class__(**{**trip.__dict__, 'velocity_mps': trip.velocity_mps / 0.44704})
    write_trip_bag(d / 'mph', mph)
    out['mph'] = d / 'mph'
    return out


@pytest.mark.slow
def test_end_to_end_finds_the_ramp_and_learns_a_route(bags: dict[str, Path],
                                                      tmp_path: Path) -> None:
    rep, learned, summary = tmp_path / 'r.json', tmp_path / 'learned', tmp_path / 's' / 'sum.md'
    rc = main([str(bags['trip1']), '--params', str(bags['params']), '--report', str(rep),
               '--learned', str(learned), '--evaluate', str(bags['trip2']),
               '--summary', str(summary), '--quiet'])
    assert rc == 0
    r = json.loads(rep.read_text())
    assert set(r) >= {'before', 'after', 'evaluated_on', 'effects', 'carry_over'}
    assert r['evaluated_on'] == str(bags['trip2'])
    for block in (r['before'], r['after']):
        assert set(block['energy']) >= {'measured_discharged_kwh', 'measured_regenerated_kwh',
                                         'predicted_discharged_kwh',
                                         'predicted_regenerated_kwh', 'discharged_error_pct',
                                         'regenerated_error_pct', 'net_error_pct'}
        assert set(block['power']) >= {'rmse_kw', 'mae_kw', 'r2'}
    names = [e['name'] for e in r['effects']]
    assert 'road_grade' in names
    g = r['effects'][names.index('road_grade')]
    assert set(g['parameters']) >= {'grade_min', 'grade_max', 'elevation_change_m'}
    assert g['kind'] == 'route/vehicle' and r['carry_over']['road_grade'] == 'route/vehicle'
    assert -0.05 <= g['parameters']['grade_min'] <= -0.03
    w = g['windows'][0]
    assert w['s_start_m'] < SHORT_HIDDEN_RAMP[1] and w['s_end_m'] > SHORT_HIDDEN_RAMP[0]
    # The learned files load as they are, and the route holds the descent.
    lp = load_params_file(learned / 'params.yaml')
    assert lp.resolve('route_file') == learned / 'route.csv'
    assert lp.resolve('powertrain.loss_map_file').is_file()
    from busenergy_ros.core.route import Route
    route = Route.from_csv(learned / 'route.csv')
    s, z = route.s_m, route.elevation_m
    declared = Route.from_csv(bags['dir'] / 'route.csv')
    drop = (np.interp(2500.0, s, z) - np.interp(1700.0, s, z)) - (
        np.interp(2500.0, declared.s_m, declared.elevation_m)
        - np.interp(1700.0, declared.s_m, declared.elevation_m))
    assert drop == pytest.approx(g['parameters']['elevation_change_m'], abs=0.05)
    # Summary and figures.
    text = summary.read_text()
    assert 'road_grade' in text and '| net energy error |' in text
    for png in ('sum_residual.png', 'sum_energy.png', 'sum_parameter.png'):
        assert (summary.parent / png).stat().st_size > 5000
    # Regenerated-energy error on the second trip improves (the ramp is where it is made).
    assert abs(r['after']['energy']['regenerated_error_pct']) < abs(
        r['before']['energy']['regenerated_error_pct'])


@pytest.mark.parametrize('which,needle', [
    ('parked', 'no motion'), ('nopower', 'dc_power'),
    # The speed stuck at 0 while the bus drove (the power regenerates), or logged negated.
    ('still', 'while the velocity reads standstill: a standing bus cannot regenerate'),
    ('speed_negated', 'velocity looks sign-inverted'),
    ('negated', 'measured dc_power looks sign-inverted'),
    ('kw', 'logged in kW instead of W? -- not diagnosed: fix the logger first'),
    ('mph', 'velocity looks logged in mph'),
    ('magnitude', 'logged as a magnitude? (CONTRACT: W, negative while regenerating) -- not '
                  'diagnosed'),
])
def test_degenerate_trips_exit_2_and_write_nothing(bags: dict[str, Path], tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str],
                                                   which: str, needle: str) -> None:
    rep, learned = tmp_path / 'r.json', tmp_path / 'learned'
    rc = main([str(bags[which]), '--params', str(bags['params']), '--report', str(rep),
               '--learned', str(learned)])
    assert rc == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith('diagnose:') and needle in err and '\n' not in err
    assert not rep.exists() and not learned.exists()
    assert list(tmp_path.iterdir()) == []


def test_degenerate_evaluation_trip_is_named(bags: dict[str, Path], tmp_path: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    rep = tmp_path / 'r.json'
    rc = main([str(bags['trip1']), '--params', str(bags['params']), '--report', str(rep),
               '--evaluate', str(bags['parked'])])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and f"diagnose: {bags['parked']}: " in err and 'no motion' in err, err
    assert not rep.exists()
    rc = main([str(bags['trip1']), '--params', str(bags['params']), '--report', str(rep),
               '--evaluate', str(bags['negated'])])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and f"diagnose: {bags['negated']}: " in err and 'sign-inverted' in err, err
    assert not rep.exists()


def test_bad_usage_and_missing_files_exit_2(bags: dict[str, Path], tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    rep = tmp_path / 'r.json'
    assert main([str(bags['trip1']), '--report', str(rep)]) == 2  # no --params
    assert main([str(tmp_path / 'nope'), '--params', str(bags['params']),
                 '--report', str(rep)]) == 2
    bad = tmp_path / 'bad.yaml'
    bad.write_text('estimator:\n  ros__parameters:\n    vehicle:\n      mass: 1.0\n')
    assert main([str(bags['trip1']), '--params', str(bad), '--report', str(rep)]) == 2
    err = capsys.readouterr().err
    assert 'vehicle.mass' in err
    assert not rep.exists()
