"""Benchmark: detection limits of ``diagnose`` per effect, and its false-alarm rate (SYNTHETIC).

For each effect, a ladder of magnitudes; for each magnitude, ``--seeds`` learning trips on the
3 km short route (12 m bus, loss-map plant), each with its **own calibration error** (declared
mass, C_d and f_r off by a seeded uniform draw in +-1.5 %, as after a real calibration). A run
*detects* the effect when ``diagnose`` names it (other names may come with it; they are counted
as confusions). Controls: trips without an effect, same calibration noise; a false alarm is
any name but ``none``.

Figures: per effect the smallest magnitude detected with >= 90 % probability (None if no rung
of the ladder reached it) and the false-alarm rate on the controls. Results are appended to
``--results`` (JSON lines) as they come, so a long study can be stopped and resumed.

Usage: ``python bench/bench_detection_limits.py [--effects aux_power mass ...] [--seeds 20]
[--results FILE] [--jobs N]``. CPU-heavy: ~8 s per run on one core (short route).
All data SYNTHETIC (busenergy_ros plant), nothing measured.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

#: effect -> (plant knob builder description, magnitudes, unit)
LADDERS: dict[str, tuple[list[float], str]] = {
    'aux_power': ([1000.0, 1600.0, 2500.0, 4000.0], 'W'),
    'mass': ([440.0, 1000.0, 2000.0, 3000.0], 'kg'),
    'road_grade': ([0.008, 0.010, 0.014, 0.02], 'rise/run'),
    'headwind': ([2.0, 3.0, 4.0, 6.0], 'm/s'),
    'rolling_resistance': ([1.1, 1.2, 1.3], 'x f_r'),
    'regen_limit': ([120e3, 100e3, 80e3], 'W cap'),
    'efficiency': ([0.97, 0.95, 0.92], 'x drive eff.'),
    'time_shift': ([0.2, 0.4, 0.6], 's'),
}
HILL_S = (700.0, 1000.0)


def knobs(effect: str, magnitude: float) -> dict[str, Any]:
    """Plant knobs of one effect at one magnitude."""
    return {'aux_power': {'aux_power_w': magnitude},
            'mass': {'extra_mass_kg': magnitude},
            'road_grade': {'hidden_grades': ((HILL_S[0], HILL_S[1], magnitude),)},
            'headwind': {'headwind_mps': magnitude},
            'rolling_resistance': {'rolling_resistance_scale': magnitude},
            'regen_limit': {'max_regen_power_w': magnitude},
            'efficiency': {'drive_efficiency_scale': magnitude},
            'time_shift': {'power_lag_s': magnitude},
            'none': {}}[effect]


def run_one(job: tuple[str, float, int]) -> dict[str, Any]:
    """Generate one trip, diagnose it, return the names found."""
    effect, magnitude, seed = job
    from busenergy_ros.core import diagnose as D
    from busenergy_ros.core.estimator import FilterSettings
    from busenergy_ros.core.model import VehicleModel
    from busenergy_ros.core.params import load_params_file
    from busenergy_ros.core.settings import settings_from_values
    from busenergy_ros.synth.driver import generate_trip
    from busenergy_ros.synth.plant import PlantConfig
    from busenergy_ros.synth.route_gen import make_route
    from busenergy_ros.synth.scenarios import Scenario, declared_values, write_loss_map
    sc = Scenario(f'{effect}_{magnitude}_{seed}', '', (effect,), seed=10_000 + seed)
    base = dict(load_params_file(ROOT / 'config' / 'estimator.yaml').values)
    values = declared_values(sc, base)
    with tempfile.TemporaryDirectory() as tmp:
        rt = make_route('short')
        rt.write_csv(Path(tmp) / 'route.csv')
        write_loss_map(Path(tmp) / 'loss_map.csv', 1, 2500.0)
        values['powertrain.loss_map_file'] = 'loss_map.csv'
        values['route_file'] = 'route.csv'
        settings = settings_from_values(values, Path(tmp))
        model = VehicleModel.from_settings(settings)
        trip, _ = generate_trip(rt, PlantConfig.baseline(**knobs(effect, magnitude)),
                                seed=sc.seed)
        series = D.build_series(trip, FilterSettings.from_settings(settings.estimator))
        diag = D.diagnose(series, D.Spec(model, settings.route.route),
                          calibration_uncertainty=settings.diagnose.calibration_uncertainty)
    return {'effect': effect, 'magnitude': magnitude, 'seed': seed, 'names': diag.names}


def analyse(rows: list[dict[str, Any]]) -> tuple[str, dict[str, Any]]:
    """Table (markdown) and figures from the result rows."""
    out = ['| effect | magnitude | runs | detected | confused with |', '|---|---:|---:|---:|---|']
    limits: dict[str, Any] = {}
    for effect, (ladder, unit) in LADDERS.items():
        for mag in ladder:
            rs = [r for r in rows if r['effect'] == effect and r['magnitude'] == mag]
            if not rs:
                continue
            hit = sum(effect in r['names'] for r in rs) / len(rs)
            other: dict[str, int] = {}
            for r in rs:
                for nm in r['names']:
                    if nm != effect:
                        other[nm] = other.get(nm, 0) + 1
            out.append(f'| {effect} | {mag:g} {unit} | {len(rs)} | {100 * hit:.0f} % | '
                       + ', '.join(f'{k} {v}' for k, v in sorted(other.items())) + ' |')
            if hit >= 0.9 and effect not in limits:
                limits[effect] = mag
    controls = [r for r in rows if r['effect'] == 'none']
    fa = sum(r['names'] != ['none'] for r in controls) / max(len(controls), 1)
    out.append(f'| control (none) | — | {len(controls)} | false alarms {100 * fa:.0f} % | '
               + ', '.join(sorted({n for r in controls for n in r['names'] if n != 'none'}))
               + ' |')
    return '\n'.join(out), {'limits': limits, 'false_alarm_rate': fa,
                            'controls': len(controls)}


def main() -> int:
    """Run (or resume) the study, print the table and JSON figures."""
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--effects', nargs='*', default=['none', *LADDERS])
    ap.add_argument('--seeds', type=int, default=20)
    ap.add_argument('--results', default='detection_limits.jsonl')
    ap.add_argument('--jobs', type=int, default=1)
    ap.add_argument('--report-only', action='store_true')
    args = ap.parse_args()
    path = Path(args.results)
    rows = [json.loads(x) for x in path.read_text().splitlines()] if path.exists() else []
    done = {(r['effect'], r['magnitude'], r['seed']) for r in rows}
    jobs = []
    for effect in args.effects:
        mags = [0.0] if effect == 'none' else LADDERS[effect][0]
        for mag in mags:
            for seed in range(args.seeds):
                if (effect, mag, seed) not in done:
                    jobs.append((effect, mag, seed))
    if not args.report_only:
        with path.open('a') as fh, ProcessPoolExecutor(max_workers=args.jobs) as pool:
            for r in pool.map(run_one, jobs):
                rows.append(r)
                fh.write(json.dumps(r) + '\n')
                fh.flush()
                print(r, flush=True)
    text, figures = analyse(rows)
    print('SYNTHETIC detection-limit study (busenergy_ros plant; calibration noise on)')
    print(text)
    for effect, mag in figures['limits'].items():
        print(json.dumps({'name': f'detection_limit_{effect}', 'value': mag,
                          'unit': LADDERS[effect][1]}))
    print(json.dumps({'name': 'false_alarm_rate_controls', 'value': figures['false_alarm_rate'],
                      'unit': 'share'}))
    return 0


if __name__ == '__main__':
    sys.exit(main())
