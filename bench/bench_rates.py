"""The estimator at other logger rates: the default windows against the ones the report suggests.

Run: ``python bench/bench_rates.py [--seeds N] [--rates HZ ...]``. Everything here is
SYNTHETIC: trips from the project's generator (``busenergy_ros.synth``) on the city route with
the *baseline* plant (as ``bench_fidelity.py``), its velocity and DC power sensors sampled at
each rate (``PlantConfig.sample_period_s``; the plant itself runs at 100 Hz, its noise,
quantisation and jitter as bundled).

The estimator's windows are counted in samples and were chosen at 10 Hz
(:mod:`busenergy_ros.core.sampling`). Each trip is replayed (``replay --no-adaptation``, the
node's streaming code) twice: with the default parameters, and with the values the report's
``sampling.suggested`` names for the trip's rate (the design spans: a 3 s filter, a 1 s centred
line, gaps longer than 2.5 sample intervals). Printed per rate, mean (worst trip):

- the report's discharged / regenerated / net energy error against the measured energy (on the
  report's basis: the time that both cover);
- the *bias*: the predicted discharged / regenerated energy against the declared model on the
  plant's true 100 Hz speed and acceleration (route grade at the true position, the trip's air
  density), in % of that floor: what the filter loses or adds, whatever the rate;
- the power RMSE at the prediction's own time against the nearest measured sample, and the
  share of the trip's time that the comparison covers.

The last lines are one JSON object per figure (CONTRACT section 6).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_fidelity import mean_worst, split_j  # noqa: E402
from busenergy_ros.core.replay import run_replay, score  # noqa: E402
from busenergy_ros.core.settings import Settings, load_settings  # noqa: E402
from busenergy_ros.synth.driver import GroundTruth, generate_trip  # noqa: E402
from busenergy_ros.synth.plant import PlantConfig  # noqa: E402
from busenergy_ros.synth.route_gen import make_route  # noqa: E402

RATES_HZ = (1.0, 2.0, 5.0, 10.0, 20.0, 50.0)


def floor_j(truth: GroundTruth, settings: Settings) -> tuple[float, float]:
    """Discharged and regenerated energy [J] of the declared model on the plant's 100 Hz
    true speed and acceleration."""
    from busenergy_ros.core.model import VehicleModel
    fine = truth.fine
    model = VehicleModel.from_settings(settings)
    route = settings.route.route
    grade = route.grade_at(fine['s_m']) if route is not None else 0.0
    rho = np.interp(fine['t_s'], truth.t_s, truth.air_density_kg_m3)
    p = model.power_w(fine['speed_mps'], fine['accel_mps2'], grade, rho)
    return split_j(p, np.diff(fine['t_s'], append=fine['t_s'][-1]))


def one_run(trip: Any, settings: Settings, floor: tuple[float, float]) -> dict[str, Any]:
    """Replay one trip with one parameter set; the figures of the table."""
    result = run_replay(trip, settings, adaptation=False)
    report = score(result, 'synthetic')
    e, est = report['energy'], result.live.estimator
    return {'discharged_error_pct': e['discharged_error_pct'],
            'regenerated_error_pct': e['regenerated_error_pct'],
            'net_error_pct': e['net_error_pct'],
            'bias_discharged_pct': 100.0 * (est.predicted.discharged_j / floor[0] - 1.0),
            'bias_regenerated_pct': 100.0 * (est.predicted.regenerated_j / floor[1] - 1.0),
            'rmse_kw': report['power']['rmse_kw'],
            'compared_share': est.compared_s / result.duration_s,
            'sampling': report['sampling']}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--seeds', type=int, default=2, help='trips per rate (default 2)')
    parser.add_argument('--rates', type=float, nargs='+', default=list(RATES_HZ),
                        help='logger rates [Hz]')
    args = parser.parse_args(argv)
    config = ROOT / 'config' / 'estimator.yaml'
    default = load_settings(config)
    route = make_route('city')
    t0 = time.perf_counter()
    rows: list[dict[str, Any]] = []
    for rate in args.rates:
        for seed in range(501, 501 + args.seeds):
            plant = PlantConfig.baseline(sample_period_s=1.0 / rate)
            trip, truth = generate_trip(route, plant, seed=seed)
            floor = floor_j(truth, default)
            base = one_run(trip, default, floor)
            suggested = base['sampling']['suggested']
            tuned_settings = load_settings(config, overrides={
                f'estimator.{k}': v for k, v in suggested.items()})
            tuned = one_run(trip, tuned_settings, floor)
            rows.append({'rate_hz': rate, 'seed': seed, 'default': base, 'suggested': tuned})
            print(f'# {rate:g} Hz seed {seed}: default bias '
                  f'{base["bias_discharged_pct"]:+.2f} / {base["bias_regenerated_pct"]:+.2f} %, '
                  f'suggested {tuned["bias_discharged_pct"]:+.2f} / '
                  f'{tuned["bias_regenerated_pct"]:+.2f} %', file=sys.stderr, flush=True)
    print('## The estimator at other logger rates (SYNTHETIC baseline trips, city route)')
    print(f'{args.seeds} trips per rate; mean (worst trip)')
    print()
    print('| rate | parameters | report error d / r / n [%] | bias vs the declared model on '
          'the true 100 Hz motion d / r [%] | power RMSE [kW] | time compared |')
    print('|---|---|---|---|---|---|')
    figures: list[dict[str, Any]] = []
    for rate in args.rates:
        sel = [r for r in rows if r['rate_hz'] == rate]
        for which in ('default', 'suggested'):
            runs = [r[which] for r in sel]
            sugg = sel[0]['default']['sampling']['suggested']
            label = ('default' if which == 'default' else
                     f"N={sugg['filter_window_samples']} p={sugg['filter_polynomial_order']} "
                     f"max_gap {sugg['max_gap_s']:g} s")
            errors = ' / '.join(mean_worst(np.array([x[k] for x in runs])) for k in (
                'discharged_error_pct', 'regenerated_error_pct', 'net_error_pct'))
            bias = ' / '.join(mean_worst(np.array([x[k] for x in runs])) for k in (
                'bias_discharged_pct', 'bias_regenerated_pct'))
            rmse = float(np.mean([x['rmse_kw'] for x in runs]))
            share = float(np.mean([x['compared_share'] for x in runs]))
            print(f'| {rate:g} Hz | {label} | {errors} | {bias} | {rmse:.2f} | '
                  f'{100.0 * share:.0f} % |')
            for key in ('bias_discharged_pct', 'bias_regenerated_pct', 'rmse_kw'):
                figures.append({'name': f'rates_{rate:g}hz_{which}_{key}',
                                'value': float(np.mean([x[key] for x in runs])),
                                'unit': 'kW' if key == 'rmse_kw' else '%'})
    print()
    print(f'({time.perf_counter() - t0:.0f} s)')
    for fig in figures:
        print(json.dumps(fig))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
