"""A SYNTHETIC fleet for ``fleet``: several buses, many trips each, some with a developing fault.

Usage::

    python -m busenergy_ros.synth.fleet --out DIR [--trips 10] [--route fleet]

writes ``DIR/MANIFEST.csv`` (``bag,params,vehicle_id``), ``DIR/params.yaml`` (the declared
model of the bus type, calibrated to the plant's small known differences as ``fit_coastdown``
and ``fit_loss_map`` would: C_d 0.65, f_r 0.0079, rotating mass 1.025, the loss map without its
+3 % error, the regeneration cut at the fade's middle), ``DIR/route.csv``, ``DIR/loss_map.csv``,
one trip bag per bus and day under ``DIR/<bus>/<day>/`` and ``DIR/truth.json`` (the plant knobs
of every trip). Every trip runs on the plant of :mod:`busenergy_ros.synth.plant` (its own
physics, not the estimator's) with :meth:`PlantConfig.baseline` (constant declared mass, no
hidden grade) plus the bus's condition on that day (:data:`BUSES`):

- ``bus_healthy``: nothing changes;
- ``bus_fr_drift``: the rolling resistance rises slowly, linearly from x1.0 on the first day to
  x1.6 on the last (under-inflated tyres, a dragging brake);
- ``bus_aux_step``: from the middle day on, a 6 kW auxiliary load that was 0 before (an HVAC
  fault).

One trip per bus per day at 07:30 UTC, consecutive days from 2024-11-04. Nothing here is
measured on a real bus: every bag carries ``busenergy_ros.synthetic: true``.
"""
from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Any

from busenergy_ros.bagio import SYNTHETIC_KEY, write_trip_bag
from busenergy_ros.synth import calibration_data
from busenergy_ros.synth.driver import generate_trip
from busenergy_ros.synth.plant import LOSS_MAP_ERROR, PlantConfig
from busenergy_ros.synth.route_gen import FR_COBBLES, LIMITS_MPS, RouteTruth, _build, make_route

#: 2024-11-04T07:30:00Z, the first day's departure [ns since the epoch].
T0_NS_FLEET = 1_730_705_400_000_000_000
DAY_NS = 86_400 * 1_000_000_000
#: Declared-model values calibrated to the plant (see the module docstring).
CALIBRATED = {'vehicle.drag_coefficient': 0.65, 'vehicle.rolling_resistance_coefficient': 0.0079,
              'vehicle.rotating_mass_factor': 1.025, 'powertrain.regen_min_speed_mps': 1.75}
FR_DRIFT_END_SCALE = 1.6
AUX_STEP_W = 6000.0


def make_fleet_route(kind: str = 'fleet') -> RouteTruth:
    """The fleet's route: ``fleet`` (1.6 km, 3 stops, 2 lights: about 5 min) or a
    :func:`~busenergy_ros.synth.route_gen.make_route` kind (``short``, ``city``)."""
    if kind != 'fleet':
        return make_route(kind)
    v30, v50, v70 = LIMITS_MPS
    plan = [(0.0, v30), (200.0, v50), (700.0, v70), (1200.0, v50), (1450.0, v30)]
    return _build('fleet', 1600.0, 3, 2, plan, [(500.0, 650.0, 'cobbles', FR_COBBLES)], (),
                  20241104)


def _healthy(day: int, days: int) -> dict[str, Any]:
    return {}


def _fr_drift(day: int, days: int) -> dict[str, Any]:
    return {'rolling_resistance_scale': 1.0 + (FR_DRIFT_END_SCALE - 1.0) * day
            / max(days - 1, 1)}


def _aux_step(day: int, days: int) -> dict[str, Any]:
    return {'aux_power_w': AUX_STEP_W if day >= days // 2 else 0.0}


#: Bus name -> (plant changes on day k of n, the fault the fleet health must see or None).
BUSES: dict[str, tuple[Callable[[int, int], dict[str, Any]], str | None]] = {
    'bus_healthy': (_healthy, None),
    'bus_fr_drift': (_fr_drift, 'rolling_resistance.rolling_resistance_coefficient'),
    'bus_aux_step': (_aux_step, 'aux_power.aux_power_w'),
}


def write_declared_model(out: Path, route_kind: str) -> Path:
    """Write ``params.yaml``, ``route.csv`` and ``loss_map.csv`` of the bus type; the params."""
    from busenergy_ros.core.params import load_params_file, params_to_yaml
    from busenergy_ros.core.powertrain import LossMap
    root = Path(__file__).resolve().parents[2]
    out.mkdir(parents=True, exist_ok=True)
    make_fleet_route(route_kind).write_csv(out / 'route.csv')
    calibration_data.write_loss_map(out / 'loss_map.csv')
    lm = LossMap.from_csv(out / 'loss_map.csv')
    LossMap(lm.speeds_rad_s, lm.torques_nm, lm.loss_w / LOSS_MAP_ERROR).to_csv(
        out / 'loss_map.csv')
    values = dict(load_params_file(root / 'config' / 'estimator.yaml').values)
    values.update(CALIBRATED)
    values['powertrain.loss_map_file'] = 'loss_map.csv'
    values['route_file'] = 'route.csv'
    (out / 'params.yaml').write_text(params_to_yaml(
        values, comments='SYNTHETIC fleet (busenergy_ros.synth.fleet): the declared model of '
                         'the bus type, calibrated to the plant'), encoding='utf-8')
    return out / 'params.yaml'


def generate_fleet(out: str | Path, trips: int = 10, route_kind: str = 'fleet',
                   seed: int = 900, buses: tuple[str, ...] = tuple(BUSES),
                   log: bool = False) -> dict[str, Any]:
    """Write the SYNTHETIC fleet (module docstring) under ``out``; return its truth.

    Args:
        out: Folder to write.
        trips: Trips (days) per bus.
        route_kind: :func:`make_fleet_route` kind (``fleet``: 1.6 km, about 5 min per trip;
            ``short``: 3 km, about 10 min).
        seed: Base seed; trip k of bus b uses ``seed + 100 b + k``.
        buses: Which of :data:`BUSES` to generate.
        log: Print one line per trip.
    """
    folder = Path(out)
    write_declared_model(folder, route_kind)
    route = make_fleet_route(route_kind)
    lines = ['bag,params,vehicle_id']
    truth: dict[str, Any] = {
        'note': 'SYNTHETIC fleet from the busenergy_ros plant; not measured on a real bus',
        'route': route_kind, 'trips_per_bus': trips, 'buses': {}}
    for b, name in enumerate(buses):
        condition, fault = BUSES[name]
        days = []
        for k in range(trips):
            changes = condition(k, trips)
            plant = PlantConfig.baseline(**changes)
            trip_seed = seed + 100 * b + k
            trip, _ = generate_trip(route, plant, seed=trip_seed, t0_ns=T0_NS_FLEET + k * DAY_NS)
            rel = f'{name}/day{k + 1:03d}'
            write_trip_bag(folder / rel, trip, overwrite=True, custom_data={
                SYNTHETIC_KEY: 'true',
                'busenergy_ros.generator': f'busenergy_ros.synth.fleet {name} day {k + 1} seed '
                                           f'{trip_seed} (synthetic plant, not a measurement)'})
            lines.append(f'{rel},params.yaml,{name}')
            days.append({'bag': rel, 'seed': trip_seed, 'changes': changes,
                         'duration_s': trip.duration_s})
            if log:
                print(f'{rel}: {trip.duration_s:.0f} s, {changes or "healthy"}')
        truth['buses'][name] = {'fault': fault, 'trips': days,
                                'plant_baseline': asdict(PlantConfig.baseline())}
    (folder / 'MANIFEST.csv').write_text('\n'.join(lines) + '\n', encoding='utf-8')
    (folder / 'truth.json').write_text(json.dumps(truth, indent=1) + '\n', encoding='utf-8')
    return truth


def main(argv: list[str] | None = None) -> int:
    """Command line entry point; returns the exit code."""
    parser = argparse.ArgumentParser(prog='python -m busenergy_ros.synth.fleet',
                                     description='Write a SYNTHETIC fleet (manifest, bags, '
                                                 'declared model, truth) for the fleet tool.')
    parser.add_argument('--out', required=True, help='folder to write')
    parser.add_argument('--trips', type=int, default=10, help='trips (days) per bus')
    parser.add_argument('--route', default='fleet', choices=('fleet', 'short', 'city'))
    parser.add_argument('--seed', type=int, default=900)
    args = parser.parse_args(argv)
    generate_fleet(args.out, args.trips, args.route, args.seed, log=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
