"""Power fidelity on an independent plant: a bus driven and powered by Eclipse SUMO.

Run: ``python bench/bench_sumo_plant.py [--seeds N] [--quick] [--workdir DIR] [--events-only]
[--power-windows] [--set KEY=VALUE ...]``. Needs Eclipse
SUMO's PyPI wheel (``pip install -r requirements-test.txt``). Everything here is SYNTHETIC:
SUMO simulates the trips (``busenergy_ros/synth/sumo_plant.py``: the corridor, the four
drivers, SUMO's Energy model or its loss-map model MMPEVEM as the plant, the sensors); nothing
is measured on a bus.

``bench_fidelity.py`` measures the estimator on the project's own generator, whose driver is
jerk-limited. The issues' held-out trips come from another plant (SUMO's EV model); this
benchmark asks the same question there. For every trip the energies are compared with the same
measured ``dc_power`` energy, on the time the estimator predicts (from its first to its last
prediction: the trip ends at speed where the bus leaves the network, and the last (N - 1)/2
samples have no prediction yet):

- **floor**: the declared model on SUMO's noise-free speed and step acceleration
  (:func:`~busenergy_ros.synth.sumo_plant.floor_power_w`);
- **streaming**: ``replay --no-adaptation`` (the node's own estimator, sample by sample);
- **windows**: :func:`predict_trip` (the vectorised twin) with other filter windows.

Bias = (estimator error - floor error) in percentage points of the measured energy, discharged /
regenerated / net. Power RMSE is taken at each prediction's own time against the nearest measured
sample, as ``replay`` pairs them; the floor's at the sample times; the *noise floor* is the
measured power against SUMO's own (the sensor's white noise).

A second part (skip it with ``--no-diagnose``) runs ``diagnose A --evaluate B --quiet`` as a
user does on SUMO trip pairs (:data:`DIAGNOSE_CASES`: a control and four effects SUMO's Energy
model can express -- on MMPEVEM all but the efficiency --, with both the IDM and the Krauss
driver; the declared vehicle with a seeded calibration error within +-1.5 % on mass, C_d and
f_r; and :data:`HILL_CASES`, the corridor with a hill that the declared route holds or not)
and prints what was named, the evaluation trip's energy errors before and after, whether the
parameter is within 25 % and the grade windows' IoU with the true stretches; the figures add
the mean absolute discharged, regenerated and net error on B before and after the loop.

With ``--power-windows`` the fidelity part adds the power RMSE of wider and adaptive (ICI)
windows (``bench_fidelity.power_window_study``; tried offline, not the estimator).

The fidelity part also runs the hill (IDM, Energy plant) with the hill declared: the estimator
takes its grade from the declared route (its own position along it, the route's 40 m
smoothing), the floor SUMO's lane grade.

The last lines are one JSON object per figure (CONTRACT section 6).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from busenergy_ros.bagio import SYNTHETIC_KEY, write_trip_bag  # noqa: E402
from busenergy_ros.core.estimator import FilterSettings, predict_trip  # noqa: E402
from busenergy_ros.core.params import params_to_yaml  # noqa: E402
from busenergy_ros.core.powertrain import LossMap  # noqa: E402
from busenergy_ros.core.replay import run_replay  # noqa: E402
from busenergy_ros.core.settings import load_settings  # noqa: E402
from busenergy_ros.synth.scenarios import calibration_draw  # noqa: E402
from busenergy_ros.synth.sumo_plant import (DRIVERS, HILL_STRETCHES, SUMO_RHO,  # noqa: E402
                                            VEHICLE, PlantEvent, SumoMissing, build_network,
                                            declared_overrides, floor_power_w, sensor_trip,
                                            simulate_trip, simulate_trip_with_events,
                                            sumo_home, write_route)
from bench_diagnose import (  # noqa: E402 (bench/)
    PARAM_TOLERANCE,
    declared_base,
    iou,
    param_of,
    run_diagnose,
)
from bench_fidelity import (mean_worst, paired_rmse_kw, power_window_study,  # noqa: E402
                            power_window_table, split_j)

SPEED_NOISE = (0.0, 0.03, 0.05)
WINDOWS = (11, 15, 19, 23, 27, 31)


#: ``diagnose A --evaluate B`` on SUMO trips: (case, expected names, plant change on trip A,
#: on trip B, (reported parameter, its true value on A)). The declared vehicle carries a
#: calibration error as in ``synth/scenarios.py`` (mass, C_d, f_r each within +-1.5 %).
DIAGNOSE_CASES: tuple[tuple[str, tuple[str, ...], dict[str, float], dict[str, float],
                            tuple[tuple[str, float], ...]], ...] = (
    ('control', ('none',), {}, {}, ()),
    ('mass', ('mass',), {'mass_kg': 17500.0}, {'mass_kg': 16800.0}, (('mass_kg', 17500.0),)),
    ('aux', ('aux_power',), {'aux_power_w': 9000.0}, {'aux_power_w': 7000.0},
     (('aux_power_w', 9000.0),)),
    ('rolling', ('rolling_resistance',), {'rolling_resistance': 0.0085 * 1.30},
     {'rolling_resistance': 0.0085 * 1.25}, (('rolling_resistance_coefficient', 0.0085 * 1.30),)),
    ('efficiency', ('efficiency',), {'drive_efficiency': 0.81}, {'drive_efficiency': 0.81},
     (('one_minus:drive_efficiency_scale', 0.10),)),
)
DIAGNOSE_DRIVERS = DRIVERS[:2]

#: Effects that change within the trip and small ones, as issue 10 lists them for its held-out
#: trips (``--events``): the plant changes at the stops (passengers board and alight; SUMO
#: under TraCI, :class:`~busenergy_ros.synth.sumo_plant.PlantEvent`) or at a time (the HVAC),
#: or carries a small constant effect. Same layout as :data:`DIAGNOSE_CASES`; a change may hold
#: ``events``, and a check's truth may be ``'moving_mass_delta'`` (trip A's mass while moving,
#: mean, minus the declared mass) or ``'mean_aux'`` (trip A's mean aux load).
M0 = VEHICLE['mass_kg']
A0 = VEHICLE['aux_power_w']


def _per_stop(loads_kg: tuple[float, ...]) -> tuple[PlantEvent, ...]:
    return tuple(PlantEvent(k, None, {'mass_kg': M0 + x}) for k, x in enumerate(loads_kg, 1))


EVENT_CASES: tuple[tuple[str, tuple[str, ...], dict[str, Any], dict[str, Any],
                         tuple[tuple[str, Any], ...]], ...] = (
    ('passengers per stop', ('mass',),
     {'mass_kg': M0 + 500.0, 'events': _per_stop((2500.0, 4000.0, 3000.0, 1500.0, 2500.0,
                                                  1000.0))},
     {'mass_kg': M0 + 1000.0, 'events': _per_stop((3000.0, 3500.0, 2000.0, 2500.0, 1500.0,
                                                   500.0))},
     (('delta_mass_kg', 'moving_mass_delta'),)),
    ('group rides stops 2-5', ('mass',),
     {'events': (PlantEvent(2, None, {'mass_kg': M0 + 3000.0}),
                 PlantEvent(5, None, {'mass_kg': M0}))},
     {'events': (PlantEvent(1, None, {'mass_kg': M0 + 3000.0}),
                 PlantEvent(4, None, {'mass_kg': M0}))},
     (('delta_mass_kg', 'moving_mass_delta'),)),
    ('HVAC on half-way', ('aux_power',),
     {'events': (PlantEvent(None, 300.0, {'aux_power_w': A0 + 6000.0}),)},
     {'events': (PlantEvent(None, 250.0, {'aux_power_w': A0 + 5000.0}),)},
     (('aux_power_w', 'mean_aux'),)),
    ('small mass +440 kg', ('mass',), {'mass_kg': M0 + 440.0}, {'mass_kg': M0 + 600.0},
     (('delta_mass_kg', 'moving_mass_delta'),)),
    ('small aux +1.6 kW', ('aux_power',), {'aux_power_w': A0 + 1600.0},
     {'aux_power_w': A0 + 2000.0}, (('aux_power_w', 'mean_aux'),)),
)
#: The pair on the hill corridor (Energy plant, the hill missing from the declared route).
EVENT_HILL_CASE = ('hill + passengers per stop', ('mass', 'road_grade'),
                   EVENT_CASES[0][2], EVENT_CASES[0][3], EVENT_CASES[0][4])
#: The two SUMO powertrain models: (label, the loss map of MMPEVEM or None for Energy). The
#: MMPEVEM plant uses the project's dynamometer map, so the declared map is the plant's.
LOSS_MAP_CSV = ROOT / 'config' / 'loss_map.csv'
PLANTS: tuple[tuple[str, Path | None], ...] = (('Energy', None), ('MMPEVEM', LOSS_MAP_CSV))
#: The MMPEVEM plant runs the smooth and the instant-step driver, and every diagnose case but
#: the drive efficiency (its map has no efficiency to change).
MMPEVEM_DRIVERS = DRIVERS[:2]
DIAGNOSE_SPEED_NOISE_MPS = 0.05


#: The hill cases (SUMO's corridor with :data:`~busenergy_ros.synth.sumo_plant.HILL_ELEVATION_M`,
#: Energy plant): (case, expected names, whether the declared route holds the hill).
HILL_CASES = (('hill', ('road_grade',), False), ('hill, declared', ('none',), True))


def diagnose_case(work: Path, home: Path, plant: tuple[str, Path | None],
                  driver: tuple[str, str, float, float],
                  case: tuple[str, tuple[str, ...], dict[str, Any], dict[str, Any],
                              tuple[tuple[str, Any], ...]], calibration_seed: int,
                  network: Path | None = None, route_csv: Path | None = None,
                  base_values: dict[str, Any] | None = None) -> dict[str, Any]:
    """Write trips A and B and the declared parameters of one case; diagnose as a user does.

    ``network``: the folder of the SUMO network to drive (default ``work``'s); ``route_csv``:
    the declared route (default none: flat); ``base_values``: the parameters the declared
    vehicle goes into (default ``config/estimator.yaml``'s, :func:`declared_base`).
    """
    plant_label, map_csv = plant
    loss_map = LossMap.from_csv(map_csv) if map_csv is not None else None
    label, follow, sigma, action = driver
    name, expected, change_a, change_b, case_checks = case
    d = work / f'diagnose_{plant_label}_{follow}_{name.replace(", ", "_").replace(" ", "_")}'
    d.mkdir(parents=True, exist_ok=True)
    err = calibration_draw(calibration_seed)
    declared = {**VEHICLE, 'mass_kg': round(VEHICLE['mass_kg'] * (1.0 + err['mass']), 1),
                'drag_coefficient': round(VEHICLE['drag_coefficient'] * (1.0 + err['drag']), 5),
                'rolling_resistance': round(VEHICLE['rolling_resistance']
                                            * (1.0 + err['rolling']), 6)}
    truth_a: dict[str, float] = {}
    for which, seed, change in (('A', 11, change_a), ('B', 12, change_b)):
        plant_change = {k: x for k, x in change.items() if k != 'events'}
        sim, states = simulate_trip_with_events(network or work, home, seed, follow, sigma,
                                                action, {**VEHICLE, **plant_change}, loss_map,
                                                change.get('events', ()))
        if which == 'A':
            moving = sim.speed_mps > 0.5
            truth_a = {'moving_mass_delta': float(np.mean(states.mass_kg[moving]))
                       - declared['mass_kg'],
                       'mean_aux': float(np.mean(states.aux_power_w))}
        trip = sensor_trip(sim.t_s, sim.speed_mps, sim.power_w, DIAGNOSE_SPEED_NOISE_MPS, seed)
        write_trip_bag(d / which, trip, overwrite=True, custom_data={
                           SYNTHETIC_KEY: 'true',
                           'busenergy_ros.generator': f'Eclipse SUMO 1.28, {label}, case {name} '
                                                      f'{which} (simulated, not a measurement)'})
    checks = tuple((key, truth_a[true] if isinstance(true, str) else float(true))
                   for key, true in case_checks)
    values = {**(declared_base([]) if base_values is None else base_values),
              **declared_overrides(declared, map_csv)}
    if route_csv is not None:
        values['route_file'] = str(route_csv)
    (d / 'params.yaml').write_text(params_to_yaml(
        values, comments=f'SYNTHETIC SUMO case {name}: declared vehicle with calibration error'))
    report, seconds, rc = run_diagnose(d)
    if report is None:
        raise RuntimeError(f'diagnose of SUMO case {name} ({label}) exited {rc}')
    found = sorted(e['name'] for e in report['effects'])
    params = {key: param_of(report, key) for key, _ in checks}
    ok = [params[key] is not None and abs(params[key] - true) <= PARAM_TOLERANCE * abs(true)
          for key, true in checks]
    found_windows = [(w['s_start_m'], w['s_end_m']) for e in report['effects']
                     if e['name'] == 'road_grade' for w in e['windows']]
    b, a = report['before']['energy'], report['after']['energy']
    return {'plant': plant_label, 'driver': label, 'case': name,
            'grade_iou': (iou(found_windows, [(x, y) for x, y, _ in HILL_STRETCHES])
                          if 'road_grade' in expected else None),
            'expected': sorted(expected), 'found': found,
            'exact': found == sorted(expected),
            'partly': bool(set(found) & set(expected)) and found != sorted(expected),
            'calibration_pct': [round(100.0 * err[k], 2) for k in ('mass', 'drag', 'rolling')],
            'net_before': b['net_error_pct'], 'net_after': a['net_error_pct'],
            'disch_before': b['discharged_error_pct'],
            'disch_after': a['discharged_error_pct'],
            'regen_before': b['regenerated_error_pct'],
            'regen_after': a['regenerated_error_pct'],
            'params_ok': all(ok) if ok else None,
            'params': params,
            'truth': dict(checks), 'seconds': seconds}


def diagnose_table(rows: list[dict[str, Any]]) -> list[str]:
    out = ['| plant | driver | case | calibration error mass / C_d / f_r [%] | expected | '
           'found | net % on B before → after | regen % on B before → after | params ±25 % | '
           'grade IoU |', '|---|---|---|---|---|---|---|---|---|---|']
    for r in rows:
        par = '—' if r['params_ok'] is None else ('yes' if r['params_ok'] else 'no')
        cal = ' / '.join(f'{x:+.1f}' for x in r['calibration_pct'])
        out.append(f"| {r['plant']} | {r['driver']} | {r['case']} | {cal} | "
                   f"{', '.join(r['expected'])} | "
                   f"{', '.join(r['found'])} | {r['net_before']:+.1f} → {r['net_after']:+.1f} | "
                   f"{r['regen_before']:+.1f} → {r['regen_after']:+.1f} | {par} | "
                   f"{'—' if r['grade_iou'] is None else format(r['grade_iou'], '.2f')} |")
    return out


def diagnose_figures(rows: list[dict[str, Any]], prefix: str) -> list[dict[str, Any]]:
    """The JSON figures of a diagnose table: shares named exactly, within +-2 % on B (net and
    regenerated), with the parameter within 25 %, the mean absolute energy errors on B before
    and after the loop, the smallest grade IoU, the slowest run."""
    within = [abs(r['net_after']) <= 2.0 and abs(r['regen_after']) <= 2.0 for r in rows]
    with_params = [r for r in rows if r['params_ok'] is not None]
    ious = [r['grade_iou'] for r in rows if r['grade_iou'] is not None]
    return [
        {'name': f'{prefix}_named_exactly_share',
         'value': round(sum(r['exact'] for r in rows) / len(rows), 3), 'unit': ''},
        {'name': f'{prefix}_within_2pct_share', 'value': round(sum(within) / len(rows), 3),
         'unit': ''},
        {'name': f'{prefix}_params_within_25pct_share',
         'value': round(sum(bool(r['params_ok']) for r in with_params) / len(with_params), 3)
         if with_params else None, 'unit': ''},
        *({'name': f'{prefix}_mean_abs_{what}_error_{when}_pct',
           'value': round(sum(abs(r[f'{what}_{when}']) for r in rows) / len(rows), 3),
           'unit': '%'}
          for what in ('net', 'disch', 'regen') for when in ('before', 'after')),
        {'name': f'{prefix}_grade_iou_min', 'value': min(ious) if ious else None, 'unit': ''},
        {'name': f'{prefix}_seconds_max', 'value': round(max(r['seconds'] for r in rows), 1),
         'unit': 's'}]


def bias_pp(d: float, r: float, ref: tuple[float, float], meas: tuple[float, float]
            ) -> tuple[float, float, float]:
    md, mr = meas
    return (100.0 * (d - ref[0]) / md, 100.0 * (r - ref[1]) / mr,
            100.0 * ((d - r) - (ref[0] - ref[1])) / (md - mr))


def fidelity_row(t: np.ndarray, v: np.ndarray, a: np.ndarray, p: np.ndarray, sigma_v: float,
                 seed: int, settings: Any, base: FilterSettings, group: str,
                 grade: np.ndarray | None = None, power_windows: bool = False
                 ) -> dict[str, Any]:
    """One trip at one speed-noise level: the streaming estimator's and the windows' bias.

    ``grade``: SUMO's lane grade for the floor (the estimator takes its own from the declared
    route of ``settings``); None: flat. ``power_windows``: add
    :func:`~bench_fidelity.power_window_study` (row key ``power_windows``)."""
    trip = sensor_trip(t, v, p, sigma_v, seed)
    result = run_replay(trip, settings, adaptation=False)
    if not np.all(np.isfinite(result.t_s)):
        raise RuntimeError('non-finite prediction time')
    # The basis: the time the estimator predicts, from its first to its last prediction's
    # t_model (the trip ends at speed where the bus leaves the network; the last (N - 1)/2
    # samples have no prediction yet).
    first, last = float(result.t_s[0]), float(result.t_s[-1])
    held = np.where((t[:-1] >= first - 1e-9) & (t[1:] <= last + 1e-9), np.diff(t), 0.0)
    meas = split_j(trip.power_w[1:], held)
    model = result.live.model
    rho = np.full(len(t), SUMO_RHO)
    floor_w = floor_power_w(model, v, a, grade)
    floor = split_j(floor_w[1:], held)
    plant = split_j(p[1:], held)
    est = result.live.estimator
    row: dict[str, Any] = {
        'group': group, 'seed': seed, 'sigma_v': sigma_v, 'duration_s': float(t[-1]),
        'measured_kwh': [x / 3.6e6 for x in meas],
        'floor_err_pct': [100.0 * (f - m) / m for f, m in zip(floor, meas, strict=True)],
        'floor_vs_plant_pct': [100.0 * (f - q) / q for f, q in zip(floor, plant, strict=True)],
        'streaming': bias_pp(est.predicted.discharged_j, est.predicted.regenerated_j, floor,
                             meas),
        # Power RMSE at each prediction's own time against the nearest measured sample (as
        # replay pairs them); the floor's at the sample times; the noise floor: the measured
        # power against SUMO's own.
        'rmse_kw': paired_rmse_kw(trip, result.t_s, result.predicted_w),
        'floor_rmse_kw': paired_rmse_kw(trip, t, floor_w),
        'noise_floor_kw': float(np.sqrt(np.mean((trip.power_w - p) ** 2))) / 1e3}
    for window in WINDOWS:
        fs = dataclasses.replace(base, filter_window_samples=window)
        pred = predict_trip(model, t, trip.velocity_mps, rho, result.live.route, fs)
        row[f'N={window}'] = bias_pp(pred.predicted.discharged_j, pred.predicted.regenerated_j,
                                     floor, meas)
        row[f'rmse N={window}'] = paired_rmse_kw(trip, pred.t_model_s, pred.power_w)
    if power_windows:
        row['power_windows'] = power_window_study(trip, result.live, rho, base)
    d, r, n = row['streaming']
    print(f'# {group}, seed {seed}, speed noise {sigma_v:.2f}: {t[-1]:.0f} s, floor vs plant '
          f'{row["floor_vs_plant_pct"][0]:+.2f} / {row["floor_vs_plant_pct"][1]:+.2f} %, '
          f'streaming bias {d:+.2f} / {r:+.2f} / {n:+.2f} pp', file=sys.stderr, flush=True)
    return row


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--seeds', type=int, default=3, help='trips per driver (default 3)')
    parser.add_argument('--quick', action='store_true',
                        help='2 seeds, without the 0.1 s dawdling driver')
    parser.add_argument('--workdir', help='keep SUMO\'s files here (default: a temporary dir)')
    parser.add_argument('--no-diagnose', action='store_true',
                        help='skip diagnose A --evaluate B on the SUMO cases')
    parser.add_argument('--events-only', action='store_true',
                        help='only diagnose A --evaluate B on the cases that change within the '
                             'trip, the small ones and the pair (EVENT_CASES)')
    parser.add_argument('--power-windows', action='store_true',
                        help='add the power RMSE of wider and adaptive (ICI) windows (tried '
                             'offline, not the estimator)')
    parser.add_argument('--set', action='append', default=[], metavar='KEY=VALUE',
                        help="a parameter of the diagnose cases' declared files instead of "
                             "config/estimator.yaml's (repeatable; e.g. "
                             'diagnose.refine_calibration=false)')
    args = parser.parse_args(argv)
    try:
        case_base = declared_base(args.set)
    except ValueError as err:
        parser.error(str(err))
    try:
        home = sumo_home()
    except SumoMissing as exc:
        print(f'bench_sumo_plant: {exc}', file=sys.stderr)
        return 2
    seeds = list(range(11, 11 + (2 if args.quick else args.seeds)))
    drivers = DRIVERS[:3] if args.quick else DRIVERS
    rows: list[dict[str, Any]] = []
    groups: list[str] = []  # the table rows' labels, in order
    started = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix='bench_sumo_') as tmp:
        work = Path(args.workdir) if args.workdir else Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        build_network(work, home)
        for plant_label, map_csv in (() if args.events_only else PLANTS):
            loss_map = LossMap.from_csv(map_csv) if map_csv is not None else None
            settings = load_settings(ROOT / 'config' / 'estimator.yaml',
                                     overrides=declared_overrides(loss_map_file=map_csv))
            base = FilterSettings.from_settings(settings.estimator)
            for label, follow, sigma, action in (drivers if map_csv is None
                                                 else MMPEVEM_DRIVERS):
                group = f'{plant_label}, {label}'
                groups.append(group)
                for seed in seeds:
                    sim = simulate_trip(work, home, seed, follow, sigma, action,
                                        loss_map=loss_map)
                    for sigma_v in SPEED_NOISE:
                        rows.append(fidelity_row(sim.t_s, sim.speed_mps, sim.accel_mps2,
                                                 sim.power_w, sigma_v, seed, settings, base,
                                                 group, power_windows=args.power_windows))
        # The hill: the Energy plant and the IDM driver, the declared route with the hill.
        hill_dir = work / 'hill'
        hill_dir.mkdir(exist_ok=True)
        build_network(hill_dir, home, hill=True)
        write_route(hill_dir / 'route_hill.csv', True)
        settings = load_settings(ROOT / 'config' / 'estimator.yaml', overrides={
            **declared_overrides(), 'route_file': str(hill_dir / 'route_hill.csv')})
        base = FilterSettings.from_settings(settings.estimator)
        label, follow, sigma, action = DRIVERS[0]
        group = f'{PLANTS[0][0]}, {label}, hill (declared)'
        if not args.events_only:
            groups.append(group)
        for seed in (() if args.events_only else seeds):
            hill = simulate_trip(hill_dir, home, seed, follow, sigma, action)
            for sigma_v in SPEED_NOISE:
                rows.append(fidelity_row(hill.t_s, hill.speed_mps, hill.accel_mps2,
                                         hill.power_w, sigma_v, seed, settings, base, group,
                                         hill.grade, power_windows=args.power_windows))
        elapsed = time.perf_counter() - started
        diagnosed: list[dict[str, Any]] = []
        changing: list[dict[str, Any]] = []  # EVENT_CASES
        if not args.no_diagnose and not args.events_only:
            for plant in PLANTS:
                for k, case in enumerate(DIAGNOSE_CASES):
                    if plant[1] is not None and case[0] == 'efficiency':
                        continue
                    for driver in DIAGNOSE_DRIVERS:
                        diagnosed.append(diagnose_case(work, home, plant, driver, case, 31 + k,
                                                       base_values=case_base))
                        r = diagnosed[-1]
                        print(f"# diagnose {r['plant']}, {r['driver']}, {r['case']}: "
                              f"{', '.join(r['found'])}, net on B {r['net_before']:+.2f} -> "
                              f"{r['net_after']:+.2f} %", file=sys.stderr, flush=True)
            for k, (name, expected, declared_hill) in enumerate(HILL_CASES):
                route_csv = hill_dir / f'route_{"hill" if declared_hill else "flat"}.csv'
                write_route(route_csv, declared_hill)
                for driver in DIAGNOSE_DRIVERS:
                    diagnosed.append(diagnose_case(
                        work, home, PLANTS[0], driver, (name, expected, {}, {}, ()),
                        41 + k, network=hill_dir, route_csv=route_csv, base_values=case_base))
                    r = diagnosed[-1]
                    print(f"# diagnose hill, {r['driver']}, {r['case']}: "
                          f"{', '.join(r['found'])}, net on B {r['net_before']:+.2f} -> "
                          f"{r['net_after']:+.2f} %", file=sys.stderr, flush=True)
        if not args.no_diagnose:
            flat_route = hill_dir / 'route_flat.csv'
            write_route(flat_route, False)
            jobs = [(plant, driver, case, 51 + k, None, None) for plant in PLANTS
                    for k, case in enumerate(EVENT_CASES) for driver in DIAGNOSE_DRIVERS]
            jobs += [(PLANTS[0], driver, EVENT_HILL_CASE, 61, hill_dir, flat_route)
                     for driver in DIAGNOSE_DRIVERS]
            for plant, driver, case, cal_seed, network, route_csv in jobs:
                changing.append(diagnose_case(work, home, plant, driver, case, cal_seed,
                                              network=network, route_csv=route_csv,
                                              base_values=case_base))
                r = changing[-1]
                print(f"# diagnose {r['plant']}, {r['driver']}, {r['case']}: "
                      f"{', '.join(r['found'])}, net on B {r['net_before']:+.2f} -> "
                      f"{r['net_after']:+.2f} %", file=sys.stderr, flush=True)

    print('## The estimator on an Eclipse SUMO plant (SYNTHETIC; SUMO 1.28 Energy and MMPEVEM '
          'models, IDM and Krauss drivers, 3 km signalised corridor)')
    print(f'{len(seeds)} trips per row and noise level; bias = estimator error - floor error '
          '[pp], mean (worst trip); the last column: the floor (the declared model on SUMO\'s '
          'speed) against SUMO\'s own power')
    print()
    print('| plant, driver | speed noise [m/s] | discharged | regenerated | net | '
          'floor vs plant d / r [%] | power RMSE [kW] | floor RMSE [kW] | noise floor [kW] |')
    print('|---|---|---|---|---|---|---|---|---|')
    figures: list[dict[str, Any]] = []
    for label in groups:
        for sigma_v in SPEED_NOISE:
            sel = [x for x in rows if x['group'] == label and x['sigma_v'] == sigma_v]
            vals = np.array([x['streaming'] for x in sel])
            fl = np.array([x['floor_vs_plant_pct'] for x in sel])
            print(f'| {label} | {sigma_v:.2f} | ' + ' | '.join(mean_worst(vals[:, k])
                                                            for k in range(3))
                  + f' | {np.mean(fl[:, 0]):+.2f} / {np.mean(fl[:, 1]):+.2f} | '
                  + ' | '.join(f'{np.mean([x[k] for x in sel]):.2f}'
                               for k in ('rmse_kw', 'floor_rmse_kw', 'noise_floor_kw'))
                  + ' |')
            for k, what in enumerate(('discharged', 'regenerated', 'net')):
                figures.append({'name': f'sumo_bias_{what}_pp', 'plant_driver': label,
                                'speed_noise_mps': sigma_v,
                                'value': round(float(np.mean(vals[:, k])), 3),
                                'worst': round(float(vals[np.argmax(np.abs(vals[:, k])), k]),
                                               3), 'unit': 'pp'})
            for key in ('rmse_kw', 'floor_rmse_kw', 'noise_floor_kw'):
                figures.append({'name': f'sumo_{key[:-3]}', 'plant_driver': label,
                                'speed_noise_mps': sigma_v,
                                'value': round(float(np.mean([x[key] for x in sel])), 3),
                                'unit': 'kW'})
    print()
    print('Filter window (order 5, variance correction on; `predict_trip`, equal to the '
          'streaming estimator at N=27): bias discharged / regenerated / net [pp] and power '
          'RMSE [kW], mean of the trips; the lag is (N - 1)/2 samples (0.1 s each)')
    print()
    print('| plant, driver | speed noise [m/s] | ' + ' | '.join(f'N={w}' for w in WINDOWS)
          + ' |')
    print('|---|---|' + '---|' * len(WINDOWS))
    for label in groups:
        for sigma_v in SPEED_NOISE:
            sel = [x for x in rows if x['group'] == label and x['sigma_v'] == sigma_v]
            cells = []
            for window in WINDOWS:
                m = np.mean(np.array([x[f'N={window}'] for x in sel]), axis=0)
                rmse = float(np.mean([x[f'rmse N={window}'] for x in sel]))
                cells.append(f'{m[0]:+.2f} / {m[1]:+.2f} / {m[2]:+.2f}; {rmse:.2f}')
            print(f'| {label} | {sigma_v:.2f} | ' + ' | '.join(cells) + ' |')
    if args.power_windows:
        power_window_table(
            'Power RMSE [kW] with wider or adaptive acceleration windows (tried offline, not '
            'the estimator; bench_fidelity.power_window_study)',
            {f'{label}, {sigma_v:.2f}': [x['power_windows'] for x in rows
                                         if x['group'] == label and x['sigma_v'] == sigma_v
                                         and 'power_windows' in x]
             for label in groups for sigma_v in SPEED_NOISE
             if any('power_windows' in x and x['group'] == label for x in rows)})
    print()
    print(f'({len(rows)} trips x noise levels in {elapsed:.0f} s)')
    for rows_d, prefix, title in (
            (diagnosed, 'sumo_diagnose', 'diagnose A --evaluate B on SUMO trips'),
            (changing, 'sumo_events_diagnose', 'diagnose A --evaluate B on SUMO trips: effects '
             'that change within the trip (TraCI), small effects, a pair')):
        if not rows_d:
            continue
        print()
        print(f'## {title} (SYNTHETIC; speed noise {DIAGNOSE_SPEED_NOISE_MPS} m/s, declared '
              'vehicle with calibration error)')
        print()
        print('\n'.join(diagnose_table(rows_d)))
        figures += diagnose_figures(rows_d, prefix)
    for fig in figures:
        print(json.dumps(fig))
    return 0


if __name__ == '__main__':
    sys.exit(main())
