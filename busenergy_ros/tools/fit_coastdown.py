"""``fit_coastdown RUNS.csv --params P --out DIR``: C_d and f_r from coastdown runs.

``RUNS.csv`` has the header ``file,surface,direction``; ``file`` is relative to ``RUNS.csv`` and
is a trip bag directory (``/velocity`` and the weather topics) or a CSV
``t_s,speed_mps[,temperature_c,pressure_pa,relative_humidity]``. Runs on one surface with
different ``direction`` labels are paired (their grade and wind offsets cancel). The method is
in :mod:`busenergy_ros.core.coastdown`.

Writes (atomically, all or nothing) ``DIR/coastdown.json`` (CONTRACT section 5),
``DIR/coastdown_params.yaml`` (a ROS 2 parameters fragment with ``vehicle.drag_coefficient``
and ``vehicle.rolling_resistance_coefficient``; the per-surface table as comments),
``DIR/coastdown.png``, and with ``--merge-into P2`` also ``DIR/params.yaml``: the complete
parameters file ``P2`` with the two fitted values replaced.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any
from collections.abc import Sequence

import numpy as np

from busenergy_ros.tools.common import (Outputs, ToolError, make_parser, merged_params,
                                        read_numeric_csv, run_tool, use_agg_backend)

PROG = 'fit_coastdown'
RUNS_HEADER = ('file', 'surface', 'direction')
CSV_REQUIRED = ('t_s', 'speed_mps')
CSV_WEATHER = ('temperature_c', 'pressure_pa', 'relative_humidity')


def _parser() -> Any:
    parser = make_parser(PROG, 'Fit C_d (shared) and f_r (per surface) to coastdown runs; '
                         'write coastdown.json, coastdown_params.yaml and coastdown.png.')
    parser.add_argument('runs', help='RUNS.csv with header file,surface,direction')
    parser.add_argument('--params', required=True,
                        help='parameters YAML giving mass, frontal area, rotating mass factor')
    parser.add_argument('--out', required=True, help='output directory')
    parser.add_argument('--manufacturer-fr', type=float, default=None,
                        help='tyre manufacturer f_r [-]; per-surface ratios are reported and '
                        'plotted relative to it')
    parser.add_argument('--mass-kg', type=float, default=None,
                        help='test mass [kg] if the coastdown vehicle differs from '
                        'vehicle.mass_kg')
    parser.add_argument('--min-speed-mps', type=float, default=1.0,
                        help='samples below this speed are not fitted (default 1.0)')
    parser.add_argument('--merge-into', default=None, metavar='P2',
                        help='also write DIR/params.yaml: the complete parameters file P2 with '
                        'the fitted C_d and f_r')
    return parser


def read_run_csv(path: Path) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """Read ``t_s,speed_mps[,weather...]``; every value must be a finite number.

    Raises:
        ToolError: naming the file, line and column of the first problem.
    """
    cols = read_numeric_csv(path, CSV_REQUIRED, CSV_WEATHER, header_hint='must start')
    weather = {c: v for c, v in cols.items() if c in CSV_WEATHER}
    return cols[CSV_REQUIRED[0]], cols[CSV_REQUIRED[1]], weather


def load_runs(runs_csv: Path) -> list[Any]:
    """Read ``RUNS.csv`` and every run it lists into :class:`CoastdownRun` objects."""
    from busenergy_ros.core.atmosphere import (STANDARD_PRESSURE_PA, STANDARD_RELATIVE_HUMIDITY,
                                               STANDARD_TEMPERATURE_C, air_density_kg_m3)
    from busenergy_ros.core.coastdown import CoastdownRun
    from busenergy_ros.core.estimator import rho_at

    from busenergy_ros.core.csvfile import read_csv_rows
    rows = read_csv_rows(runs_csv, RUNS_HEADER, ToolError)
    runs = []
    base = runs_csv.parent
    for line_no, row in enumerate(rows[1:], start=2):
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) != 3 or not all(c.strip() for c in row):
            raise ToolError(f'{runs_csv}: line {line_no}: expected file,surface,direction')
        name, surface, direction = (c.strip() for c in row)
        path = base / name
        if path.is_dir() or path.suffix in ('.mcap', '.db3'):
            from busenergy_ros.bagio import read_trip
            trip = read_trip(path)
            t, v = trip.velocity_t_s, trip.velocity_mps
            series = [(trip.temperature_t_s, trip.temperature_c),
                      (trip.pressure_t_s, trip.pressure_pa),
                      (trip.humidity_t_s, trip.humidity_rel)]
            have = [s[0].size > 0 for s in series]
            order = np.argsort(t, kind='stable')
            rho = rho_at(t[order], *series)
            rho_mean = float(np.mean(rho)) if rho.size else math.nan
        elif path.exists():
            t, v, weather = read_run_csv(path)
            have = [c in weather for c in CSV_WEATHER]
            rho_mean = float(np.mean(air_density_kg_m3(
                weather.get('temperature_c', STANDARD_TEMPERATURE_C),
                weather.get('pressure_pa', STANDARD_PRESSURE_PA),
                weather.get('relative_humidity', STANDARD_RELATIVE_HUMIDITY))))
        else:
            raise ToolError(f'{runs_csv}: line {line_no}: run file {name!r} not found')
        source = 'measured' if all(have) else ('partial' if any(have) else 'standard')
        runs.append(CoastdownRun(name, surface, direction, np.asarray(t, dtype=np.float64),
                                 np.asarray(v, dtype=np.float64), rho_mean, source))
    if not runs:
        raise ToolError(f'{runs_csv}: lists no runs')
    return runs


def _fmt(x: float) -> str:
    return f'{x:.6g}'


def build_report(result: Any, runs: list[Any], fixed: dict[str, float],
                 manufacturer_fr: float | None) -> dict[str, Any]:
    """The coastdown.json content (CONTRACT section 5 keys plus details)."""
    surfaces: dict[str, Any] = {}
    for s, e in result.surfaces.items():
        entry: dict[str, Any] = {'rolling_resistance_coefficient': e.as_dict(),
                                 'runs': result.surface_runs[s], 'paired': result.paired[s],
                                 'direction_offsets': {
                                     lab: {'offset_force_n': o['force_n'],
                                           'equivalent_grade': o['force_n'] / (
                                               fixed['mass_kg'] * fixed['gravity_mps2']),
                                           'headwind_mps': o['wind_mps']}
                                     for lab, o in result.offsets[s].items()}}
        if manufacturer_fr is not None:
            entry['ratio_to_manufacturer'] = {
                'value': e.value / manufacturer_fr,
                'ci95': [e.ci95[0] / manufacturer_fr, e.ci95[1] / manufacturer_fr]}
        surfaces[s] = entry
    pooled = result.rolling_resistance_pooled
    report: dict[str, Any] = {
        'drag_coefficient': result.drag_coefficient.as_dict(),
        'rolling_resistance_coefficient': {**pooled.as_dict(),
                                           'pooling': 'mean of the per-surface values'},
        'surfaces': surfaces,
        'runs': [{'file': r.name, 'surface': r.surface, 'direction': r.direction,
                  'rmse_speed_mps': rmse, 'air_density_kg_m3': r.rho_kg_m3,
                  'weather_source': r.weather_source, 'samples_fitted': int(fit[1].size)}
                 for r, rmse, fit in zip(runs, result.run_rmse_mps, result.run_fitted,
                                         strict=True)],
        'manufacturer_rolling_resistance_coefficient': manufacturer_fr,
        'fit': {'samples': result.samples, 'parameters': result.extra['parameters'],
                'dof': result.dof, 'residual_std_mps': result.residual_std_mps,
                'lag1_autocorrelation': result.lag1_autocorrelation,
                'ci_inflation_factor': result.ci_inflation,
                'method': 'least squares on the analytically integrated speed curve; '
                          'C_d shared, f_r per surface, sum-to-zero offset force and wind per '
                          'direction label on each surface, V0 per run; CI from s^2 (J^T J)^-1'},
        'fixed_parameters': fixed,
    }
    if manufacturer_fr is not None:
        report['rolling_resistance_coefficient']['ratio_to_manufacturer'] = (
            pooled.value / manufacturer_fr)
    return report


def params_fragment(result: Any, manufacturer_fr: float | None) -> str:
    """The coastdown_params.yaml text: loadable fragment, per-surface table as comments."""
    from busenergy_ros.core.params import params_to_yaml

    cd, fr = result.drag_coefficient, result.rolling_resistance_pooled
    lines = ['Coastdown calibration (fit_coastdown). Use together with a complete parameters',
             'file (ros2 ... --params-file base.yaml --params-file coastdown_params.yaml).',
             f'C_d = {_fmt(cd.value)}  95% CI [{_fmt(cd.ci95[0])}, {_fmt(cd.ci95[1])}]',
             f'f_r (mean over surfaces) = {_fmt(fr.value)}  95% CI '
             f'[{_fmt(fr.ci95[0])}, {_fmt(fr.ci95[1])}]',
             'Per-surface rolling resistance coefficient f_r:',
             'surface, f_r, ci95_low, ci95_high, runs'
             + (', ratio_to_manufacturer' if manufacturer_fr else '')]
    for s, e in result.surfaces.items():
        row = (f'  {s}, {_fmt(e.value)}, {_fmt(e.ci95[0])}, {_fmt(e.ci95[1])}, '
               f'{result.surface_runs[s]}')
        if manufacturer_fr:
            row += f', {e.value / manufacturer_fr:.3f}'
        lines.append(row)
    return params_to_yaml({'vehicle.drag_coefficient': cd.value,
                           'vehicle.rolling_resistance_coefficient': fr.value},
                          comments='\n'.join(lines))


def plot(path: Path, result: Any, runs: list[Any], manufacturer_fr: float | None) -> None:
    """Measured vs fitted speed per run; f_r per surface (normalized to the manufacturer)."""
    plt = use_agg_backend()
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(12, 4.8),
                                   gridspec_kw={'width_ratios': [1.6, 1.0]})
    colors = plt.rcParams['axes.prop_cycle'].by_key()['color']
    surfaces = list(result.surfaces)
    for run, (t, v, f) in zip(runs, result.run_fitted, strict=True):
        c = colors[surfaces.index(run.surface) % len(colors)]
        ax1.plot(t - t[0], v, '.', ms=1.5, color=c, alpha=0.35)
        ax1.plot(t - t[0], f, '-', lw=1.0, color=c)
    for i, s in enumerate(surfaces):
        ax1.plot([], [], '-', color=colors[i % len(colors)], label=s)
    ax1.plot([], [], '.', color='gray', label='measured')
    ax1.plot([], [], '-', color='gray', label='fitted')
    ax1.set_xlabel('time since start of run [s]')
    ax1.set_ylabel('speed [m/s]')
    ax1.set_title(f'Coastdown runs: measured vs fitted (C_d = '
                  f'{result.drag_coefficient.value:.3f})')
    ax1.legend(fontsize=8)
    ax1.grid(alpha=0.3)
    norm = manufacturer_fr if manufacturer_fr else 1.0
    for i, s in enumerate(surfaces):
        e = result.surfaces[s]
        lo, hi = e.ci95[0] / norm, e.ci95[1] / norm
        ax2.errorbar([i], [e.value / norm], yerr=[[e.value / norm - lo], [hi - e.value / norm]],
                     fmt='o', capsize=6, color=colors[i % len(colors)])
    pooled = result.rolling_resistance_pooled
    ax2.axhline(pooled.value / norm, color='k', ls='--', lw=1, label='mean over surfaces')
    if manufacturer_fr:
        ax2.axhline(1.0, color='tab:red', lw=1, label='manufacturer value')
        ax2.set_ylabel('f_r / f_r,manufacturer [-]')
    else:
        ax2.set_ylabel('f_r [-] (no manufacturer value given)')
    ax2.set_xticks(range(len(surfaces)))
    ax2.set_xticklabels(surfaces, rotation=20, fontsize=8)
    ax2.set_title('Rolling resistance per surface (95 % CI)')
    ax2.legend(fontsize=8)
    ax2.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _body(argv: list[str]) -> int:
    from busenergy_ros.core.coastdown import CoastdownError, fit_coastdown
    from busenergy_ros.core.settings import load_settings

    args = _parser().parse_args(argv)
    # The vehicle only: the coastdown needs neither the loss map nor the route.
    settings = load_settings(args.params, load_route=False, load_loss_map=False)
    vehicle = settings.vehicle
    if args.manufacturer_fr is not None and not 0.0 < args.manufacturer_fr < 0.1:
        raise ToolError(f'--manufacturer-fr: {args.manufacturer_fr!r} is not a plausible f_r '
                        '(0 < f_r < 0.1)')
    if args.mass_kg is not None and not 500.0 <= args.mass_kg <= 100000.0:
        raise ToolError(f'--mass-kg: {args.mass_kg!r} is not a plausible vehicle mass')
    runs = load_runs(Path(args.runs))
    fixed = {'mass_kg': args.mass_kg if args.mass_kg is not None else vehicle.mass_kg,
             'rotating_mass_factor': vehicle.rotating_mass_factor,
             'frontal_area_m2': vehicle.frontal_area_m2,
             'gravity_mps2': settings.environment.gravity_mps2}
    out = Path(args.out)
    inputs = [args.runs, args.params, args.merge_into,
              *(Path(args.runs).parent / run.name for run in runs)]
    with Outputs(PROG, inputs=inputs) as outputs:
        outputs.file(out / 'coastdown.json', 'json')
        outputs.file(out / 'coastdown_params.yaml', 'yaml')
        png = outputs.file(out / 'coastdown.png', 'png')
        if args.merge_into:
            outputs.file(out / 'params.yaml', 'yaml')
        try:
            with np.errstate(all='ignore'):
                result = fit_coastdown(runs, fixed['mass_kg'], fixed['rotating_mass_factor'],
                                       fixed['frontal_area_m2'], fixed['gravity_mps2'],
                                       args.min_speed_mps)
        except CoastdownError as err:
            # A run's fault names the run; one of the whole set names the runs file.
            message = str(err)
            if not any(message.startswith(f'{run.name}:') for run in runs):
                message = f'{args.runs}: {message}'
            raise ToolError(message) from err
        report = build_report(result, runs, fixed, args.manufacturer_fr)
        outputs.write_json(out / 'coastdown.json', report)
        outputs.write_text(out / 'coastdown_params.yaml',
                           params_fragment(result, args.manufacturer_fr))
        if args.merge_into:
            outputs.write_text(out / 'params.yaml', merged_params(
                Path(args.merge_into),
                {'vehicle.drag_coefficient': result.drag_coefficient.value,
                 'vehicle.rolling_resistance_coefficient':
                     result.rolling_resistance_pooled.value},
                out, f'{Path(args.merge_into).name} with C_d and f_r from fit_coastdown '
                     f'({Path(args.runs).name}).'))
        with np.errstate(all='ignore'):
            plot(png, result, runs, args.manufacturer_fr)
    cd, fr = result.drag_coefficient, result.rolling_resistance_pooled
    print(f'C_d = {cd.value:.4f} [{cd.ci95[0]:.4f}, {cd.ci95[1]:.4f}]; '
          f'f_r = {fr.value:.5f} [{fr.ci95[0]:.5f}, {fr.ci95[1]:.5f}] '
          f'({len(runs)} runs, {len(result.surfaces)} surfaces) -> {out}')
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point (``ros2 run busenergy_ros fit_coastdown`` / ``python -m busenergy_ros``)."""
    return run_tool(PROG, _body, argv)


if __name__ == '__main__':
    raise SystemExit(main())
