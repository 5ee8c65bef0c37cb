"""Benchmark and study: energy to go, declared route vs the route learned by ``learn_route``.

1. **Recompute cost** of the energy-to-go table for a SYNTHETIC 30 km route (no real map
   data): a stop every ~400 m (20-40 s dwell), speed limits 8.3 / 13.9 / 16.7 m/s changing
   every 1.5 km, a gently rolling elevation; the bundled loss map. Both the planned profile
   (declared route) and a learned driving class on the same route (every declared stop plus a
   signal every ~700 m with a stop probability, cruise below the limits), point + band tables,
   as the node recomputes them.
2. **The multi-trip study** on the SYNTHETIC route set (``busenergy_ros.synth.route_set``:
   flat, hilly, congested x 8 trips; generated here from fixed seeds into a temporary folder,
   not bundled): ``learn_route`` on the six learning trips of each route (timed, the whole
   command in-process), then ``replay`` of the two held-out evaluation trips (one peak, one
   off-peak) with the declared route and with the learned one. Prints a table per evaluation
   trip and writes ``--figure`` (predicted vs actual remaining energy with the band).
3. **The design's own bound** (``--design-trips N``): N further trips of each evaluation trip's
   class from fresh draws of the set design (``route_set.design_energy_to_go``, set seeds
   1000..); the MAE of their mean remaining energy on the evaluation trip (what a predictor
   that knows the class's true expectation, but nothing of the trip, reaches), and the share of
   those design trips on which the mean of the others misses 3 % (how often the target is out
   of reach of any class-mean prediction).
4. **Per distance bin** (``--bins M``): for each evaluation trip, per M metres, its standstills
   and measured energy against the mean of the six learning trips (``learn_route``'s own trip
   features), to see where and why a trip departs from what was learned.

Prints, as its last lines, one JSON object per figure (CONTRACT section 6).

Usage: ``python bench/bench_energy_to_go.py [--routes flat,hilly,congested] [--figure F.png]
[--json OUT.json] [--no-study] [--set-seed S] [--design-trips N] [--bins M]``
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from busenergy_ros.core.constants import J_PER_KWH  # noqa: E402
from busenergy_ros.core.energy_to_go import (DrivingClass, EnergyToGoPredictor,  # noqa: E402
                                             ProfileSettings)
from busenergy_ros.core.model import VehicleModel  # noqa: E402
from busenergy_ros.core.params import ParamError, load_params_file  # noqa: E402
from busenergy_ros.core.powertrain import LossMapError  # noqa: E402
from busenergy_ros.core.route import Route  # noqa: E402
from busenergy_ros.core.settings import load_settings, settings_from_values  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / 'config' / 'estimator.yaml'


def synthetic_route(length_m: float = 30_000.0, seed: int = 7) -> Route:
    """A 30 km SYNTHETIC route with stops, limit changes and rolling elevation."""
    rng = np.random.default_rng(seed)
    s = np.arange(0.0, length_m + 1.0, 25.0)
    elevation = 20.0 * np.sin(s / 1800.0) + 6.0 * np.sin(s / 430.0 + 1.0)
    limits = np.array([8.33, 13.9, 16.7])[((s // 1500.0) % 3).astype(int)]
    dwell = np.zeros_like(s)
    stop_idx = np.arange(16, len(s) - 1, 16)  # every 400 m
    dwell[stop_idx] = rng.uniform(20.0, 40.0, len(stop_idx))
    return Route(s, elevation, limits, dwell, source='synthetic-30km')


def learned_class(route: Route, seed: int = 8) -> DrivingClass:
    """A learned-looking driving class on ``route``: every stop, signals every ~700 m."""
    rng = np.random.default_rng(seed)
    n = len(route.s_m)
    p = np.where(route.stop_dwell_s > 0, rng.uniform(0.8, 1.0, n), 0.0)
    signals = np.arange(28, n - 1, 28)
    p[signals] = np.maximum(p[signals], rng.uniform(0.2, 0.6, len(signals)))
    dwell = np.where(p > 0, np.where(route.stop_dwell_s > 0, route.stop_dwell_s, 25.0), 0.0)
    speed = route.speed_limit_mps * rng.uniform(0.8, 0.95, n)
    speed[-1] = speed[-2]
    std = 0.1 * speed
    e_std = np.linspace(0.4, 0.0, n) * J_PER_KWH
    # a load profile (boarding in the first third, alighting after) and its persistence
    load = 1500.0 * np.sin(np.pi * route.s_m / route.length_m) - 500.0
    keep = np.exp(-route.s_m / 3000.0)
    return DrivingClass('all', route.s_m, speed, std, p, dwell, 0.2 * dwell, e_std, np.ones(n),
                        15500.0, 0.009, load, keep, 1.2, 0.3)


def load_model() -> VehicleModel:
    """The bundled vehicle with its loss map (constant efficiencies without the file)."""
    try:
        return VehicleModel.from_settings(load_settings(CONFIG, load_route=False))
    except (ParamError, LossMapError, OSError):
        return VehicleModel.from_settings(settings_from_values({
            'vehicle.mass_kg': 15000.0, 'vehicle.frontal_area_m2': 8.2,
            'vehicle.drag_coefficient': 0.7, 'vehicle.rolling_resistance_coefficient': 0.0085,
            'vehicle.wheel_radius_m': 0.48, 'vehicle.gear_ratio': 6.2}))


def recompute_bench() -> list[dict[str, Any]]:
    """Median recompute time (point + band tables) and lookup cost on the 30 km route."""
    route = synthetic_route()
    model = load_model()
    heavy = model.with_changes(mass_kg=model.mass_kg + 1000.0)
    light = model.with_changes(mass_kg=model.mass_kg - 1000.0)
    figures = []
    for label, driving in (('energy_to_go_recompute_30km', None),
                           ('energy_to_go_recompute_30km_learned', learned_class(route))):
        pred = EnergyToGoPredictor(route, model, ProfileSettings(), driving)
        times = []
        full = []
        for i in range(90):
            forced = pred.learned is not None and i >= 60
            t0 = time.perf_counter()
            if pred.learned is None:
                pred.recompute(model, 1.2, band_models=(light, heavy))
            else:
                # The node's cadence (first 60): every 10 s, ~100 m further, the mass estimate
                # drifting; the band's mass sensitivity is re-evaluated only when the position
                # moved 300 m (or mass, rho moved), the point table every time. The last 30:
                # the worst case, a full evaluation (point and band tables) each time.
                if forced:
                    pred._sensitivity = None
                pred.recompute_learned(pred.learned.reference, 1.2,
                                       (16000.0 + 5.0 * i, 400.0, 0.0088), 100.0 * i)
            (full if forced else times).append(time.perf_counter() - t0)
        print(f'{label}: route {route.length_m / 1000:.0f} km (synthetic), '
              f'{len(route.stops[0])} stops, loss map: '
              f'{"yes" if model.loss_map is not None else "no"}; energy to go from the start '
              f'{pred.total_j / J_PER_KWH:.1f} kWh, trip time {pred.trip_time_s:.0f} s')
        figures.append({'name': label, 'value': round(float(np.median(times)) * 1e3, 3),
                        'unit': 'ms'})
        if full:
            figures.append({'name': label + '_full_band', 'unit': 'ms',
                            'value': round(float(np.median(full)) * 1e3, 3)})
    lookups = 100_000
    positions = np.linspace(0.0, route.length_m, lookups).tolist()
    t0 = time.perf_counter()
    for x in positions:
        pred.energy_to_go_j(x)
    figures.append({'name': 'energy_to_go_lookup',
                    'value': round((time.perf_counter() - t0) / lookups * 1e6, 3), 'unit': 'us'})
    return figures


# ---- the multi-trip study ---------------------------------------------------------------------
def _write_params(folder: Path, route_csv: Path) -> Path:
    """config/estimator.yaml with the route and the loss map as absolute paths."""
    from busenergy_ros.core.params import params_to_yaml
    params = load_params_file(CONFIG)
    values = dict(params.values)
    lm = params.resolve('powertrain.loss_map_file')
    values['powertrain.loss_map_file'] = str(lm) if lm is not None else ''
    values['route_file'] = str(route_csv)
    path = folder / 'params.yaml'
    path.write_text(params_to_yaml(values), encoding='utf-8')
    return path


def _replay(bag: Path, params_path: Path) -> tuple[dict[str, Any], Any]:
    from busenergy_ros import bagio
    from busenergy_ros.core.replay import replay_vectorized, score
    params = load_settings(params_path)
    trip = bagio.read_trip(bag)
    result = replay_vectorized(trip, params)   # the same report as the streaming replay
    return score(result, str(bag)), result


def _positions_m(bag: Path, t_s: np.ndarray, length_m: float) -> np.ndarray:
    """The trip's position at ``t_s`` [m]: its integrated speed, scaled onto the route."""
    from busenergy_ros import bagio
    trip = bagio.read_trip(bag)
    t = np.asarray(trip.velocity_t_s, dtype=np.float64)
    v = np.maximum(np.asarray(trip.velocity_mps, dtype=np.float64), 0.0)
    s = np.concatenate(([0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * np.diff(t))))
    return np.interp(t_s, t, s * (length_m / s[-1]))


def design_bound(curves: np.ndarray, positions: list[np.ndarray], grid: np.ndarray,
                 trip_positions_m: np.ndarray, trip_actual_j: np.ndarray
                 ) -> tuple[float, float, float]:
    """MAE [% of the trip] of the design's mean remaining energy on a trip, and over the design
    trips themselves (each against the mean of the others): the median MAE and the share above
    3 % (see module docstring, part 3)."""
    total = float(trip_actual_j[0]) if len(trip_actual_j) else 1.0
    pred = np.interp(trip_positions_m, grid, curves.mean(axis=0))
    mae = 100.0 * float(np.mean(np.abs(pred - trip_actual_j))) / abs(total)
    own = []
    for j in range(len(curves)):
        others = np.delete(curves, j, axis=0).mean(axis=0)
        err = np.interp(positions[j], grid, others) - np.interp(positions[j], grid, curves[j])
        own.append(100.0 * float(np.mean(np.abs(err))) / abs(float(curves[j, 0])))
    return mae, float(np.median(own)), float(np.mean(np.array(own) > 3.0))


def _bin_stats(f: Any, a: float, b: float, ia: int, ib: int) -> tuple[float, float, float]:
    """Standstills, their time [s] and the measured energy [kWh] of trip features ``f`` in
    ``[a, b)`` (grid indices ``ia``, ``ib``)."""
    ev = [d for x, d in f.events if a <= x < b]
    to_go = f.measured_to_go_j
    energy = math.nan if to_go is None else float(to_go[ia] - to_go[ib]) / J_PER_KWH
    return float(len(ev)), float(sum(ev)), energy


def bin_table(route_csv: Path, params_path: Path, bags: dict[int, Path], trip: int,
              bin_m: float) -> list[str]:
    """Lines of the per-bin comparison of evaluation ``trip`` with the learning trips."""
    from busenergy_ros import bagio
    from busenergy_ros.core.estimator import FilterSettings
    from busenergy_ros.core.route_learning import trip_features
    from busenergy_ros.synth import route_set
    settings = load_settings(params_path)
    model = VehicleModel.from_settings(settings)
    route = Route.from_csv(route_csv)
    grid = np.unique(np.concatenate((np.arange(0.0, route.length_m, 10.0), [route.length_m])))
    filt = FilterSettings.from_settings(settings.estimator)
    feats = {k: trip_features(str(bags[k]), bagio.read_trip(bags[k]), route, model, filt, grid)
             for k in (*route_set.LEARN, trip)}
    edges = np.append(np.arange(0.0, route.length_m, bin_m), route.length_m)
    lines = [f'{bags[trip].name}: per {bin_m:.0f} m, trip vs the mean of the 6 learning trips '
             '(standstills, standstill time [s], measured energy [kWh])']
    for a, b in zip(edges[:-1], edges[1:], strict=True):
        ia, ib = int(np.searchsorted(grid, a)), min(int(np.searchsorted(grid, b)), len(grid) - 1)
        own = _bin_stats(feats[trip], a, b, ia, ib)
        mean = np.mean([_bin_stats(feats[k], a, b, ia, ib) for k in route_set.LEARN], axis=0)
        lines.append(f'  {a / 1e3:5.1f}-{b / 1e3:4.1f} km  standstills {own[0]:3.0f} / '
                     f'{mean[0]:4.1f}  time {own[1]:4.0f} / {mean[1]:4.0f}  energy '
                     f'{own[2]:6.3f} / {mean[2]:6.3f}')
    return lines


def study(routes: list[str], work: Path, set_seed: int = 0, design_trips: int = 0,
          bin_m: float = 0.0) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Learn on six trips per route, evaluate two; rows of the README table and series."""
    from busenergy_ros.synth import route_set
    from busenergy_ros.synth.route_gen import make_route
    from busenergy_ros.tools import learn_route
    rows: list[dict[str, Any]] = []
    series: dict[str, Any] = {}
    design: dict[tuple[str, bool], tuple[np.ndarray, list[np.ndarray]]] = {}
    for name in routes:
        folder = work / name
        folder.mkdir(parents=True)
        truth_route = make_route(name)
        route_csv = route_set.write_route(name, folder)
        params_path = _write_params(folder, route_csv)
        bags = {}
        for k in range(len(route_set.TRIP_TIMES)):
            spec = route_set.trip_spec(name, k, set_seed)
            bags[k] = folder / spec.name
            route_set.write_trip(spec, bags[k], truth_route)
        t0 = time.perf_counter()
        rc = learn_route.main([str(bags[k]) for k in route_set.LEARN]
                              + ['--params', str(params_path), '--out', str(folder / 'learned'),
                                 '--quiet'])
        learn_s = time.perf_counter() - t0
        if rc != 0:
            raise RuntimeError(f'learn_route failed on {name}')
        learned = json.loads((folder / 'learned' / 'learn_route.json').read_text())
        for k in route_set.EVALUATE:
            spec = route_set.trip_spec(name, k, set_seed)
            declared, _ = _replay(bags[k], params_path)
            if bin_m > 0.0:
                print('\n'.join(bin_table(route_csv, params_path, bags, k, bin_m)))
            rep, result = _replay(bags[k], folder / 'learned' / 'params.yaml')
            d, lrn = declared['energy_to_go'], rep['energy_to_go']
            rows.append({'trip': spec.name, 'route': name, 'peak': spec.peak,
                         'trip_kwh': rep['energy']['measured_net_kwh'],
                         'declared_mae_pct': d['mae_pct_of_trip'],
                         'declared_start_error_pct': d['start_error_pct'],
                         'declared_band_coverage': d['band_coverage'],
                         'declared_band_width_pct': d['band_mean_width_pct_of_trip'],
                         'learned_mae_pct': lrn['mae_pct_of_trip'],
                         'learned_start_error_pct': lrn['start_error_pct'],
                         'learned_band_coverage': lrn['band_coverage'],
                         'learned_band_width_pct': lrn['band_mean_width_pct_of_trip'],
                         'class': lrn['class'], 'learn_route_s': learn_s,
                         'mass_offset_gain': learned['mass_offset_gain'],
                         'classes_learned': learned['energy_to_go.classes']})
            total = result.live.estimator.measured.net_j
            if design_trips > 0:
                grid = np.linspace(0.0, truth_route.length_m, 841)
                if (name, spec.peak) not in design:
                    design[(name, spec.peak)] = route_set.design_energy_to_go(
                        name, spec.peak, grid, design_trips)
                curves, positions = design[(name, spec.peak)]
                where = _positions_m(bags[k], result.etg_t_s, truth_route.length_m)
                mae, median, share = design_bound(curves, positions, grid, where,
                                                  total - result.etg_measured_net_so_far_j)
                rows[-1].update({'design_mean_mae_pct': mae, 'design_trips': design_trips,
                                 'design_median_mae_pct': median,
                                 'design_share_above_3pct': share})
            series[spec.name] = {'t_s': result.etg_t_s,
                                 'actual_j': total - result.etg_measured_net_so_far_j,
                                 'predicted_j': result.etg_predicted_j,
                                 'lower_j': result.etg_lower_j, 'upper_j': result.etg_upper_j}
    return rows, series


def plot(series: dict[str, Any], rows: list[dict[str, Any]], path: Path) -> None:
    """Predicted vs actual remaining energy with the band, one panel per evaluation trip."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    n = len(series)
    cols = 2
    fig, axes = plt.subplots((n + 1) // cols, cols, figsize=(11, 2.6 * ((n + 1) // cols)),
                             squeeze=False)
    by_trip = {r['trip']: r for r in rows}
    for ax, (trip, s) in zip(axes.flat, series.items(), strict=False):
        kwh = 1 / J_PER_KWH
        ax.fill_between(s['t_s'], s['lower_j'] * kwh, s['upper_j'] * kwh, color='tab:blue',
                        alpha=0.25, lw=0, label='band (learned)')
        ax.plot(s['t_s'], s['predicted_j'] * kwh, color='tab:blue', lw=1.2,
                label='predicted (learned route)')
        ax.plot(s['t_s'], s['actual_j'] * kwh, 'k-', lw=1.0, label='actual remaining')
        r = by_trip[trip]
        ax.set_title(f'{trip} (class {r["class"]}): MAE {r["learned_mae_pct"]:.1f} %, '
                     f'coverage {r["learned_band_coverage"]:.2f}', fontsize=9)
        ax.set_ylabel('energy to go [kWh]', fontsize=8)
        ax.grid(alpha=0.3)
    for ax in axes.flat[n:]:
        ax.axis('off')
    axes.flat[0].legend(fontsize=7, loc='upper right')
    for ax in axes[-1]:
        ax.set_xlabel('time since the trip start [s]', fontsize=8)
    fig.suptitle('SYNTHETIC route set (generated, not measured): energy to go on held-out trips',
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark; print the figures."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--routes', default='flat,hilly,congested')
    parser.add_argument('--figure', help='PNG of predicted vs actual remaining energy')
    parser.add_argument('--json', help='write the study rows as JSON')
    parser.add_argument('--no-study', action='store_true', help='only the recompute timing')
    parser.add_argument('--set-seed', type=int, default=0,
                        help='draw of the SYNTHETIC route set (0: the development set; 1..: '
                             'held-out sets of the same design)')
    parser.add_argument('--design-trips', type=int, default=0,
                        help='N further trips per evaluation class from fresh draws: the MAE '
                             'of their mean on each evaluation trip (0: off)')
    parser.add_argument('--bins', type=float, default=0.0, metavar='M',
                        help='print each evaluation trip against the learning trips per M '
                             'metres (standstills, their time, energy; 0: off)')
    args = parser.parse_args(argv)
    figures = recompute_bench()
    if not args.no_study:
        with tempfile.TemporaryDirectory(prefix='etg_study_') as tmp:
            rows, series = study(args.routes.split(','), Path(tmp), args.set_seed,
                                 args.design_trips, args.bins)
        print(f'{"trip":<22}{"class":<9}{"kWh":>6}  {"MAE decl":>8}{"MAE lrn":>8}'
              f'{"ratio":>6}  {"cov decl":>8}{"cov lrn":>8}{"width lrn":>10}')
        for r in rows:
            print(f'{r["trip"]:<22}{str(r["class"]):<9}{r["trip_kwh"]:6.2f}  '
                  f'{r["declared_mae_pct"]:7.2f}%{r["learned_mae_pct"]:7.2f}%'
                  f'{r["learned_mae_pct"] / r["declared_mae_pct"]:6.2f}  '
                  f'{r["declared_band_coverage"]:8.2f}{r["learned_band_coverage"]:8.2f}'
                  f'{r["learned_band_width_pct"]:9.1f}%'
                  + (f'  design mean {r["design_mean_mae_pct"]:.2f}% (design trips: median '
                     f'{r["design_median_mae_pct"]:.2f}%, {100 * r["design_share_above_3pct"]:.0f}'
                     '% above 3%)' if 'design_mean_mae_pct' in r else ''))
        if args.json:
            Path(args.json).write_text(json.dumps(rows, indent=1) + '\n')
        if args.figure:
            plot(series, rows, Path(args.figure))
        learned = np.array([r['learned_mae_pct'] for r in rows])
        ratio = learned / np.array([r['declared_mae_pct'] for r in rows])
        cover = np.array([r['learned_band_coverage'] for r in rows])
        figures += [
            {'name': 'energy_to_go_learned_mae_max', 'value': round(float(learned.max()), 3),
             'unit': '% of trip energy'},
            {'name': 'energy_to_go_learned_vs_declared_mae_ratio_max',
             'value': round(float(ratio.max()), 3), 'unit': '-'},
            {'name': 'energy_to_go_band_coverage_min', 'value': round(float(cover.min()), 3),
             'unit': '-'},
            {'name': 'energy_to_go_band_coverage_trips_at_least_0.8',
             'value': float(np.sum(cover >= 0.8)), 'unit': f'of {len(rows)} trips'},
            {'name': 'energy_to_go_band_mean_width',
             'value': round(float(np.mean([r['learned_band_width_pct'] for r in rows])), 2),
             'unit': '% of trip energy'},
            {'name': 'learn_route_6_trips_max',
             'value': round(max(r['learn_route_s'] for r in rows), 2), 'unit': 's'}]
        if args.design_trips > 0:
            figures += [
                {'name': 'energy_to_go_design_mean_mae_max', 'unit': '% of trip energy',
                 'value': round(max(r['design_mean_mae_pct'] for r in rows), 3)},
                {'name': 'energy_to_go_design_share_above_3pct_max', 'unit': '-',
                 'value': round(max(r['design_share_above_3pct'] for r in rows), 3)}]
    for fig in figures:
        print(json.dumps(fig))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
