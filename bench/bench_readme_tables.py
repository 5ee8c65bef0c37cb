"""The README tables that the tools and tests measure, printed by one script.

Run: ``python bench/bench_readme_tables.py [--only input_checks adaptation calibration]``.
Everything here is SYNTHETIC: the bundled bags and the city trips come from the project's
generator (``busenergy_ros.synth``); no figure was measured on a bus.

Three tables of the README that had been copied from a tool run or a test's print-out:

- ``input_checks`` (README *Input checks*): the bundled reference trip with a wiring or logger
  fault made from it (power negated, in kW, speed in km/h or mph, power stamped late, a power
  that stops early), replayed by the vectorised path that ``replay`` and ``fleet`` use; per
  fault the net error, the power RMSE, the report's energy scale and best lag, and the note;
  and the speed sensor's faults (negated, reading 0 while the bus drives, stopping early),
  and the route file of the other direction;
- ``adaptation`` (README *Energy to go, with and without online adaptation*): the bundled
  trips with adaptation on and off, and the city trips of ``test/test_adaptation_trips.py``
  (seed 303) with a plant load +4000 / -1500 kg off the declared mass;
- ``calibration`` (README *Calibration*): ``fit_coastdown`` and ``fit_loss_map`` on the
  bundled ``bags/coastdown`` and ``bags/dyno`` merged into ``config/estimator.yaml`` (as
  ``test/test_calibration_e2e.py`` does), then ``replay`` of ``bags/reference_trip`` with the
  hand-set and with the calibrated parameters.

The figures are deterministic (seeded data, no timing). The last lines are one JSON object
per figure (CONTRACT section 6).
"""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import io
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from busenergy_ros import bagio  # noqa: E402
from busenergy_ros.core.replay import energy_to_go_block, replay_report, run_replay  # noqa: E402
from busenergy_ros.core.settings import load_settings  # noqa: E402

CONFIG = ROOT / 'config' / 'estimator.yaml'
BAGS = ROOT / 'bags'
SECTIONS = ('input_checks', 'adaptation', 'calibration')


def _fmt(x: float | None, spec: str) -> str:
    return 'null' if x is None else format(x, spec)


def input_check_rows() -> tuple[list[str], list[dict[str, Any]]]:
    """The faulted reference trips: table lines and figures."""
    trip = bagio.read_trip(BAGS / 'reference_trip')
    params = load_settings(CONFIG)
    keep = trip.power_t_s < 700.0
    faults: tuple[tuple[str, str, Any], ...] = (
        ('none', 'none', trip),
        ('negated', 'power negated', dataclasses.replace(trip, power_w=-trip.power_w)),
        ('magnitude', 'power logged as a magnitude (abs)',
         dataclasses.replace(trip, power_w=np.abs(trip.power_w))),
        ('clipped', 'power clipped at 0 (negative values logged as 0)',
         dataclasses.replace(trip, power_w=np.maximum(trip.power_w, 0.0))),
        ('kw', 'power / 1000', dataclasses.replace(trip, power_w=trip.power_w / 1e3)),
        ('kmh', 'speed logged in km/h',
         dataclasses.replace(trip, velocity_mps=trip.velocity_mps * 3.6)),
        ('mph', 'speed logged in mph',
         dataclasses.replace(trip, velocity_mps=trip.velocity_mps * 2.23694)),
        ('late_1s', 'power stamped 1 s late',
         dataclasses.replace(trip, power_t_s=trip.power_t_s + 1.0)),
        ('late_30s', 'power stamped 30 s late',
         dataclasses.replace(trip, power_t_s=trip.power_t_s + 30.0)),
        ('late_3600s', 'power stamped an hour late',
         dataclasses.replace(trip, power_t_s=trip.power_t_s + 3600.0)),
        ('stops_700s', 'power stops after 700 s',
         dataclasses.replace(trip, power_t_s=trip.power_t_s[keep], power_w=trip.power_w[keep])),
        ('speed_negated', 'speed negated',
         dataclasses.replace(trip, velocity_mps=-trip.velocity_mps)),
        ('speed_stuck', 'speed reads 0 from 600 to 900 s',
         dataclasses.replace(trip, velocity_mps=np.where(
             (trip.velocity_t_s >= 600.0) & (trip.velocity_t_s < 900.0), 0.0,
             trip.velocity_mps))),
        ('speed_stops_700s', 'speed stops after 700 s',
         dataclasses.replace(trip, velocity_t_s=trip.velocity_t_s[trip.velocity_t_s < 700.0],
                             velocity_mps=trip.velocity_mps[trip.velocity_t_s < 700.0])),
    )
    route = params.route.route
    assert route is not None
    reversed_route = route.reversed()
    lines = ['| fault made from the bundled trip | net error [%] | power RMSE [kW] | '
             'energy scale | best lag [s] | note |', '|---|---:|---:|---:|---:|---|']
    figures: list[dict[str, Any]] = []
    runs = [(key, label, faulty, None) for key, label, faulty in faults]
    runs.append(('route_reversed', 'the route file of the other direction', trip,
                 reversed_route))
    for key, label, faulty, other_route in runs:
        report = replay_report(faulty, params, other_route, bag=key)
        checks = report['power_checks'] or {}
        notes = [n for n in report['notes']
                 if n.startswith(('measured dc_power', 'velocity looks', 'velocity and dc_power',
                                  'route looks', 'the bus stood'))]
        speed = report['speed_checks']
        net = report['energy']['net_error_pct']
        rmse = (report['power'] or {}).get('rmse_kw')
        lines.append(f"| {label} | {_fmt(net, '+.1f')} | {_fmt(rmse, '.1f')} | "
                     f"{_fmt(checks.get('energy_scale'), '.3f')} | "
                     f"{_fmt(checks.get('best_lag_s'), '+.2f')} | "
                     f"{'; '.join(f'`{n}`' for n in notes) or '(none)'} |")
        for name, value, unit in (('net_error_pct', net, '%'), ('rmse_kw', rmse, 'kW'),
                                  ('standstill_regen_s', speed['standstill_regen_s'], 's')):
            if value is not None:
                figures.append({'name': f'input_check_{key}_{name}', 'value': float(value),
                                'unit': unit})
    return lines, figures


def _etg_row(result: Any) -> dict[str, float]:
    block = energy_to_go_block(result)
    assert block is not None
    return {'mae': block['mae_pct_of_trip'], 'start': block['start_error_pct'],
            'max': block['max_abs_error_pct'], 'mass': float(result.live.adapter.mass_kg)}


def adaptation_rows() -> tuple[list[str], list[dict[str, Any]]]:
    """Energy to go with and without the online adaptation: table lines and figures."""
    from busenergy_ros.synth.driver import generate_trip
    from busenergy_ros.synth.plant import PlantConfig
    from busenergy_ros.synth.route_gen import make_route

    params = load_settings(CONFIG)
    lines = ['| trip | adaptation | MAE [% of trip] | error at the start | max error | '
             'mass estimate at the end |', '|---|---|---:|---:|---:|---:|']
    figures: list[dict[str, Any]] = []
    for bag in ('reference_trip', 'second_trip'):
        trip = bagio.read_trip(BAGS / bag)
        for adaptation in (True, False):
            row = _etg_row(run_replay(trip, params, adaptation=adaptation))
            onoff = 'on' if adaptation else 'off'
            lines.append(f"| {bag} | {onoff} | {row['mae']:.1f} | {row['start']:+.1f} % | "
                         f"{row['max']:.1f} % | {row['mass']:.0f} kg |")
            figures.append({'name': f'etg_{bag}_adaptation_{onoff}_mae_pct_of_trip',
                            'value': row['mae'], 'unit': '%'})
    lines += ['', '| plant load vs declared (city trip, seed 303) | adaptation | energy-to-go '
              'MAE | max error | mass estimate at the end |', '|---|---|---:|---:|---:|']
    for extra_kg in (4000.0, -1500.0):
        trip, truth = generate_trip(make_route('city'), PlantConfig(extra_mass_kg=extra_kg),
                                    seed=303)
        on = _etg_row(run_replay(trip, params, adaptation=True))
        off = _etg_row(run_replay(trip, params, adaptation=False))
        true_kg = float(truth.mass_kg[-1])
        lines.append(f"| {extra_kg:+.0f} kg | on / off | {on['mae']:.1f} / {off['mae']:.1f} % | "
                     f"{on['max']:.1f} / {off['max']:.1f} % | {on['mass']:.0f} / "
                     f"{off['mass']:.0f} kg (true {true_kg:.0f}) |")
        tag = f'{extra_kg:+.0f}kg'.replace('+', 'plus').replace('-', 'minus')
        for which, row in (('on', on), ('off', off)):
            figures.append({'name': f'etg_city303_{tag}_adaptation_{which}_mae_pct_of_trip',
                            'value': row['mae'], 'unit': '%'})
        figures.append({'name': f'etg_city303_{tag}_mass_error_at_end',
                        'value': 100.0 * (on['mass'] / true_kg - 1.0), 'unit': '%'})
    return lines, figures


def calibration_rows() -> tuple[list[str], list[dict[str, Any]]]:
    """Calibrate from the bundled coastdown and dyno data, replay hand-set vs calibrated."""
    from busenergy_ros.core.params import load_params_file
    from busenergy_ros.tools import fit_coastdown, fit_loss_map, replay

    lines = ['| parameters | discharged error | regenerated error | net error |',
             '|---|---|---|---|']
    figures: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        cd_dir, lm_dir = out / 'coastdown', out / 'loss_map'
        quiet = io.StringIO()
        with contextlib.redirect_stdout(quiet), contextlib.redirect_stderr(quiet):
            rc = fit_coastdown.main([str(BAGS / 'coastdown' / 'RUNS.csv'), '--params',
                                     str(CONFIG), '--out', str(cd_dir), '--manufacturer-fr',
                                     '0.0085', '--merge-into', str(CONFIG)])
            if rc == 0:
                rc = fit_loss_map.main([str(BAGS / 'dyno' / 'dyno_points.csv'), '--params',
                                        str(CONFIG), '--out', str(lm_dir), '--bag',
                                        str(BAGS / 'reference_trip'), '--merge-into',
                                        str(cd_dir / 'params.yaml')])
        if rc != 0:
            raise SystemExit(f'calibration failed: {quiet.getvalue().strip()}')
        calibrated = lm_dir / 'params.yaml'
        params = load_params_file(calibrated)
        share = json.loads((lm_dir / 'loss_map.json').read_text())[
            'extrapolated_share_of_trip_points']
        for key, label, path in (('hand_set', 'hand-set (`config/estimator.yaml`)', CONFIG),
                                 ('calibrated', None, calibrated)):
            report = out / f'{key}.json'
            if replay.main([str(BAGS / 'reference_trip'), '--params', str(path), '--report',
                            str(report), '--quiet']) != 0:
                raise SystemExit(f'replay with {path} failed')
            energy = json.loads(report.read_text())['energy']
            if label is None:
                label = (f"calibrated (C_d {params['vehicle.drag_coefficient']:.3f}, f_r "
                         f"{params['vehicle.rolling_resistance_coefficient']:.5f}, fitted map)")
            cells = [energy[k] for k in ('discharged_error_pct', 'regenerated_error_pct',
                                         'net_error_pct')]
            lines.append(f'| {label} | ' + ' | '.join(f'{c:+.2f} %' for c in cells) + ' |')
            for k, c in zip(('discharged', 'regenerated', 'net'), cells, strict=True):
                figures.append({'name': f'calibration_e2e_{key}_{k}_error_pct',
                                'value': float(c), 'unit': '%'})
    lines.append('')
    lines.append(f'reference-trip operating points in extrapolated loss-map cells: '
                 f'{100.0 * share:.1f} %')
    figures.append({'name': 'calibration_e2e_extrapolated_share', 'value': 100.0 * share,
                    'unit': '%'})
    return lines, figures


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--only', nargs='+', choices=SECTIONS, default=list(SECTIONS),
                    help='sections to run (default: all)')
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    np.seterr(all='ignore')
    titles = {'input_checks': 'Input checks on the bundled reference trip with a fault made '
                              'from it (SYNTHETIC)',
              'adaptation': 'Energy to go with and without online adaptation (SYNTHETIC)',
              'calibration': 'Calibration end to end: bundled coastdown and dyno data, then '
                             'replay of the reference trip (SYNTHETIC)'}
    builders = {'input_checks': input_check_rows, 'adaptation': adaptation_rows,
                'calibration': calibration_rows}
    figures: list[dict[str, Any]] = []
    for section in SECTIONS:
        if section not in args.only:
            continue
        lines, figs = builders[section]()
        print(f'## {titles[section]}')
        print()
        print('\n'.join(lines))
        print(flush=True)
        figures += figs
    print(f'({time.perf_counter() - t0:.0f} s)')
    for fig in figures:
        print(json.dumps(fig))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
