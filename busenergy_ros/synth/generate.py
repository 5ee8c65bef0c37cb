"""Regenerate every bundled SYNTHETIC data file, bit for bit, from fixed seeds.

Usage::

    python -m busenergy_ros.synth.generate --out .

writes (relative to ``--out``, normally the package root):

* ``config/reference_route.csv`` -- the declared city route (no hidden ramp in it);
* ``config/loss_map.csv`` -- the declared loss map (true loss x 1.03);
* ``bags/reference_trip/``, ``bags/second_trip/`` -- trip bags (MCAP), synthetic;
* ``bags/<trip>_truth.csv.gz`` and ``bags/<trip>_truth.json`` -- their ground truth;
* ``bags/coastdown/`` -- ``RUNS.csv``, 12 run CSVs, ``truth.json``;
* ``bags/dyno/`` -- ``dyno_points.csv``, ``truth.json``.
"""
from __future__ import annotations

import argparse
import dataclasses
import gzip
import io
import json
import sys
from pathlib import Path

import numpy as np

from busenergy_ros.core.constants import J_PER_KWH
from busenergy_ros.bagio import SYNTHETIC_KEY, write_float64_topics, write_trip_bag
from busenergy_ros.synth import calibration_data
from busenergy_ros.synth.driver import GroundTruth, T0_NS_REFERENCE, generate_trip, truth_table
from busenergy_ros.synth.plant import PlantConfig
from busenergy_ros.synth.route_gen import RouteTruth, make_route

#: Bundled trips: name -> (seed, t0_ns). Both on the city route with the reference plant.
TRIPS = {
    'reference_trip': (101, T0_NS_REFERENCE),
    'second_trip': (202, T0_NS_REFERENCE + 6_120 * 1_000_000_000),  # 09:12 the same day
}


def trip_summary(name: str, route: RouteTruth, truth: GroundTruth, power_w: np.ndarray,
                 power_t_s: np.ndarray) -> dict[str, object]:
    """Statistics and truth facts of one synthetic trip (JSON-ready)."""
    dt = np.diff(power_t_s, append=power_t_s[-1] + 0.1)
    fine = truth.fine
    hidden = list(route.hidden_grades) if truth.plant.use_route_hidden_grades else []
    hidden += list(truth.plant.hidden_grades)
    return {
        'note': f'SYNTHETIC trip {name!r} from the busenergy_ros plant (seed {truth.seed}); '
                'not measured on a real bus',
        'route': route.name,
        'seed': truth.seed,
        'duration_s': float(fine['t_s'][-1]),
        'distance_m': float(fine['s_m'][-1]),
        'measured_discharged_kwh': float(np.sum(np.clip(power_w, 0, None) * dt) / J_PER_KWH),
        'measured_regenerated_kwh': float(np.sum(np.clip(-power_w, 0, None) * dt) / J_PER_KWH),
        'true_dc_discharged_kwh': float(np.sum(np.clip(fine['dc_power_w'], 0, None)) * 0.01
                                        / J_PER_KWH),
        'true_dc_regenerated_kwh': float(np.sum(np.clip(-fine['dc_power_w'], 0, None)) * 0.01
                                         / J_PER_KWH),
        'friction_brake_kwh': float(-np.sum(fine['friction_brake_power_w']) * 0.01 / J_PER_KWH),
        'mass_kg': {'mean': float(np.mean(fine['mass_kg'])), 'min': float(np.min(
            fine['mass_kg'])), 'max': float(np.max(fine['mass_kg']))},
        'hidden_grades': [{'s_start_m': a, 's_end_m': b, 'grade': g} for a, b, g in hidden],
        'stops': [{'t_arrive_s': a, 't_depart_s': b, 's_m': s, 'kind': k}
                  for a, b, s, k in truth.stops],
        'plant': dataclasses.asdict(truth.plant),
        'truth_columns': list(GroundTruth.COLUMNS),
    }


def _write_truth_csv(path: Path, truth: GroundTruth) -> None:
    header, table = truth_table(truth)
    buf = io.StringIO()
    np.savetxt(buf, table, delimiter=',', fmt='%.7g', header=header, comments='')
    with path.open('wb') as raw, gzip.GzipFile(filename='', mode='wb', fileobj=raw,
                                               mtime=0) as gz:
        gz.write(buf.getvalue().encode())


def generate_all(out: Path, log: bool = True) -> dict[str, dict[str, object]]:
    """Write all bundled files under ``out``; return the trips' summaries."""
    (out / 'config').mkdir(parents=True, exist_ok=True)
    (out / 'bags').mkdir(parents=True, exist_ok=True)
    route = make_route('city')
    route.write_csv(out / 'config' / 'reference_route.csv')
    calibration_data.write_loss_map(out / 'config' / 'loss_map.csv')
    summaries = {}
    for name, (seed, t0_ns) in TRIPS.items():
        trip, truth = generate_trip(route, PlantConfig(), seed=seed, t0_ns=t0_ns)
        write_trip_bag(out / 'bags' / name, trip, overwrite=True, custom_data={
            SYNTHETIC_KEY: 'true',
            'busenergy_ros.generator': f'busenergy_ros.synth.generate seed {seed} '
                                       '(synthetic plant, not a measurement)'})
        _write_truth_csv(out / 'bags' / f'{name}_truth.csv.gz', truth)
        summary = trip_summary(name, route, truth, trip.power_w, trip.power_t_s)
        (out / 'bags' / f'{name}_truth.json').write_text(json.dumps(summary, indent=1) + '\n')
        summaries[name] = summary
        if log:
            print(f'{name}: {summary["duration_s"]:.0f} s, {summary["distance_m"]:.0f} m, '
                  f'discharged {summary["measured_discharged_kwh"]:.2f} kWh, regenerated '
                  f'{summary["measured_regenerated_kwh"]:.2f} kWh, mean mass '
                  f'{summary["mass_kg"]["mean"]:.0f} kg')  # type: ignore[index]
    calibration_data.write_coastdown(out / 'bags' / 'coastdown')
    calibration_data.write_dyno(out / 'bags' / 'dyno')
    write_float64_topics(out / 'bags' / 'dyno' / 'dyno_run', T0_NS_REFERENCE - 86_400 * 10**9,
                         calibration_data.dyno_run(), overwrite=True,
                         custom_data={SYNTHETIC_KEY: 'true',
                                      'busenergy_ros.generator': 'busenergy_ros.synth dyno_run '
                                      'seed 778 (synthetic plant, not a measurement)'})
    return summaries


def main(argv: list[str] | None = None) -> int:
    """Command line entry point; returns the exit code."""
    parser = argparse.ArgumentParser(
        prog='python -m busenergy_ros.synth.generate',
        description='Regenerate the bundled SYNTHETIC trips, route, loss map, coastdown and '
                    'dyno data from fixed seeds.')
    parser.add_argument('--out', default='.', help='package root to write into (default .)')
    args = parser.parse_args(argv)
    generate_all(Path(args.out))
    return 0


if __name__ == '__main__':
    sys.exit(main())
