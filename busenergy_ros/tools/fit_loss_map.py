"""``fit_loss_map POINTS.csv --params P --out DIR [--bag TRIP]``: loss map from dyno points.

``POINTS.csv`` has the header ``motor_speed_rad_s,motor_torque_nm,p_dc_w,p_wheel_w`` (steady
state, driving and regenerating points). Instead of the CSV, a rosbag2 of the dyno run may be
given (an extension of the CONTRACT: ``std_msgs/msg/Float64`` topics ``/motor/speed``
[rad/s], ``/motor/torque`` [N m], ``/powertrain/dc_power`` [W], ``/dyno/wheel_power`` [W]);
its steady holds are averaged into points (``core.loss_fit.steady_state_points``). The
method is in :mod:`busenergy_ros.core.loss_fit`.
``P`` gives the torque-limit curve (``powertrain.max_motor_torque_nm``,
``powertrain.max_motor_power_w``) and, for ``--bag``, the vehicle and route used to turn the
trip's speed into motor operating points.

Writes (atomically, all or nothing) ``DIR/loss_map.csv`` (CONTRACT section 3),
``DIR/loss_map.json`` (CONTRACT section 5), ``DIR/efficiency_map.png``, and with
``--merge-into P2`` also ``DIR/params.yaml``: the complete parameters file ``P2`` with
``powertrain.loss_map_file: loss_map.csv``.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any
from collections.abc import Sequence

import numpy as np

from busenergy_ros.core.powertrain import LOSS_MAP_HEADER
from busenergy_ros.tools.common import (Outputs, ToolError, make_parser, merged_params,
                                        read_numeric_csv, run_tool, use_agg_backend)

PROG = 'fit_loss_map'
POINTS_HEADER = ('motor_speed_rad_s', 'motor_torque_nm', 'p_dc_w', 'p_wheel_w')


def _parser() -> Any:
    parser = make_parser(PROG, 'Fit the powertrain loss P_DC - P_wheel to dynamometer points; '
                         'write loss_map.csv, loss_map.json and efficiency_map.png.')
    parser.add_argument('points', help='CSV motor_speed_rad_s,motor_torque_nm,p_dc_w,p_wheel_w, '
                        'or a rosbag2 of a dyno run (Float64 /motor/speed [rad/s], '
                        '/motor/torque [N m], /powertrain/dc_power [W], /dyno/wheel_power [W]) '
                        'whose steady holds become the points')
    parser.add_argument('--min-steady-s', type=float, default=2.0,
                        help='bag input: shortest steady hold used as a point, after a 0.5 s '
                        'settling time (default 2.0)')
    parser.add_argument('--params', required=True,
                        help='parameters YAML (torque-limit curve; vehicle and route for --bag)')
    parser.add_argument('--out', required=True, help='output directory')
    parser.add_argument('--bag', default=None,
                        help='trip bag whose motor operating points are checked against the '
                        'measured region and drawn on the map')
    parser.add_argument('--max-speed-rad-s', type=float, default=None,
                        help='top motor speed of the grid (default: 1.1 x the highest measured '
                        'speed, rounded up to 10 rad/s)')
    parser.add_argument('--folds', type=int, default=5,
                        help='cross-validation folds for the choice of loss terms (default 5)')
    parser.add_argument('--merge-into', default=None, metavar='P2',
                        help='also write DIR/params.yaml: the complete parameters file P2 using '
                        'the new loss map')
    return parser


def read_points(path: Path) -> dict[str, np.ndarray]:
    """Read the dyno points CSV; every value must be a finite number (line named otherwise)."""
    return read_numeric_csv(path, POINTS_HEADER, header_hint='must be')


def read_dyno_bag(path: Path, min_steady_s: float) -> dict[str, np.ndarray]:
    """Steady-state points of a recorded dyno run (see ``core.loss_fit.steady_state_points``)."""
    from busenergy_ros import bagio
    from busenergy_ros.core.loss_fit import DYNO_TOPICS, LossFitError, steady_state_points
    if not min_steady_s > 0:
        raise ToolError(f'--min-steady-s: must be > 0, got {min_steady_s!r}')
    topics = bagio.read_float64_topics(path, tuple(DYNO_TOPICS.values()))
    try:
        return steady_state_points({key: topics[topic] for key, topic in DYNO_TOPICS.items()},
                                   min_steady_s=min_steady_s)
    except LossFitError as err:
        raise ToolError(f'{path}: {err}') from err


def trip_operating_points(bag: Path, settings: Any) -> dict[str, np.ndarray]:
    """Motor speed, torque and wheel power of a trip, as the core model sees them.

    The trip's speed goes through the estimator's own filter (:func:`predict_trip`), the
    tractive force through :meth:`VehicleModel.tractive_force_n`; regenerating torque is
    limited by the torque-limit curve (the friction brakes take the rest). Kept: samples where
    the powertrain works (moving; driving, or regenerating above ``regen_min_speed_mps``).
    """
    from busenergy_ros.bagio import read_trip
    from busenergy_ros.core.estimator import FilterSettings, predict_trip, rho_at
    from busenergy_ros.core.model import STANDSTILL_SPEED_MPS, VehicleModel

    trip = read_trip(bag)
    model = VehicleModel.from_settings(settings)  # operating points need no loss map
    route = settings.route.route
    rho = rho_at(trip.velocity_t_s, (trip.temperature_t_s, trip.temperature_c),
                 (trip.pressure_t_s, trip.pressure_pa), (trip.humidity_t_s, trip.humidity_rel))
    pred = predict_trip(model, trip.velocity_t_s, trip.velocity_mps, rho, route,
                        FilterSettings.from_settings(settings.estimator))
    v = np.maximum(pred.speed_mps, 0.0)
    force = model.tractive_force_n(v, pred.accel_mps2, pred.grade, pred.rho_kg_m3)
    omega, torque = model.motor_operating_point(v, force)
    torque = np.maximum(torque, -model.torque_limit_nm(omega))
    dt = np.where(pred.restarted, 0.0, np.diff(pred.t_s, prepend=pred.t_s[:1]))
    keep = (v >= STANDSTILL_SPEED_MPS) & ((force > 0) | (v >= model.regen_min_speed_mps))
    return {'omega_rad_s': omega[keep], 'torque_nm': torque[keep],
            'p_wheel_w': (omega * torque)[keep], 'dt_s': dt[keep]}


def build_report(fit: Any, grid: Any, rated_power_w: float, trip: dict[str, Any] | None,
                 peak: dict[str, float], peak_measured: dict[str, float]) -> dict[str, Any]:
    """The loss_map.json content (CONTRACT section 5 keys plus details)."""
    feasible = ~grid.beyond_torque_limit
    report: dict[str, Any] = {
        'points': int(fit.points['drive'] + fit.points['regen']),
        'points_by_branch': fit.points,
        'rmse_loss_w': fit.rmse_w,
        'max_abs_residual_w': fit.max_abs_residual_w,
        'rmse_loss_pct_of_rated_power': {k: 100.0 * v / rated_power_w
                                         for k, v in fit.rmse_w.items()},
        'cv_rmse_loss_w': {k: fit.cv_table[k][0]['cv_rmse_w'] for k in ('drive', 'regen')},
        'max_efficiency': peak,
        'max_efficiency_measured_region': peak_measured,
        'model': {'drive': fit.drive.describe(), 'regen': fit.regen.describe(),
                  'units': 'P_loss [W]; w motor speed [rad/s], T motor torque [N m]',
                  'term_choice': f'{len(fit.cv_table["drive"])} candidate term sets, '
                                 'lowest k-fold CV RMSE',
                  'cv_best_candidates': {k: fit.cv_table[k][:5] for k in ('drive', 'regen')}},
        'grid': {'speeds': int(grid.loss_map.speeds_rad_s.size),
                 'torques': int(grid.loss_map.torques_nm.size),
                 'speed_max_rad_s': float(grid.loss_map.speeds_rad_s[-1]),
                 'torque_max_nm': float(grid.loss_map.torques_nm[-1]),
                 'measured_speed_max_rad_s': fit.measured_speed_max_rad_s,
                 'cells_beyond_torque_limit': int(grid.beyond_torque_limit.sum()),
                 'extrapolated_share_of_grid_cells': float(grid.extrapolated[feasible].mean()),
                 'extrapolated_rule': 'outside the convex hull of the measured points of '
                                      'the branch in (speed, torque / torque limit); share '
                                      'among the cells within the torque-limit curve'},
        'extrapolated_share_of_trip_points': None,
        'trip': None,
    }
    if trip is not None:
        report['extrapolated_share_of_trip_points'] = trip['share_points']
        report['trip'] = {k: trip[k] for k in ('bag', 'points', 'share_points',
                                               'share_wheel_energy')}
    return report


def plot(path: Path, fit: Any, speed_max: float, t_max: float, p_max: float,
         trip_pts: dict[str, np.ndarray] | None, dyno: dict[str, np.ndarray]) -> None:
    """Normalized efficiency map (paper Fig. 4): eta / max eta over speed x T / T_max."""
    from busenergy_ros.core.loss_fit import efficiency
    from busenergy_ros.core.powertrain import torque_limit_nm

    plt = use_agg_backend()
    w = np.linspace(speed_max / 200.0, speed_max, 200)
    tn = np.linspace(-1.0, 1.0, 201)
    ww, nn = np.meshgrid(w, tn, indexing='xy')
    tt = nn * t_max
    eta = efficiency(ww, tt, fit.loss(ww, tt))
    lim = torque_limit_nm(ww, t_max, p_max)
    eta = np.where(np.abs(tt) <= lim, eta, np.nan)
    eta_norm = np.clip(eta / np.nanmax(eta), 0.0, 1.0)
    measured = fit.measured(ww, tt)
    fig, ax = plt.subplots(figsize=(9, 6))
    mesh = ax.pcolormesh(ww, nn, eta_norm, shading='auto', cmap='viridis', vmin=0.5, vmax=1.0)
    fig.colorbar(mesh, ax=ax, label='eta / max(eta) [-] (eq. 8-9; clipped at 0.5)')
    levels = [0.8, 0.9, 0.95, 0.98]
    cs = ax.contour(ww, nn, eta_norm, levels=levels, colors='w', linewidths=0.6)
    ax.clabel(cs, fontsize=7, fmt='%.2f')
    extrap = np.where(np.isfinite(eta_norm) & ~measured, 1.0, np.nan)
    ax.contourf(ww, nn, extrap, levels=[0.5, 1.5], colors='none', hatches=['///'])
    lim_line = torque_limit_nm(w, t_max, p_max) / t_max
    ax.plot(w, lim_line, 'k-', lw=2, label='torque limit')
    ax.plot(w, -lim_line, 'k-', lw=2)
    for region, lab in ((fit.drive_region, 'measured region'), (fit.regen_region, None)):
        o = np.vstack([region.outline, region.outline[:1]])
        ax.plot(o[:, 0], o[:, 1] / t_max, 'r--', lw=1.2, label=lab)
    ax.plot(dyno['motor_speed_rad_s'], dyno['motor_torque_nm'] / t_max, 'r+', ms=4,
            label='dyno points')
    if trip_pts is not None and trip_pts['omega_rad_s'].size:
        step = max(1, trip_pts['omega_rad_s'].size // 4000)
        ax.plot(trip_pts['omega_rad_s'][::step], trip_pts['torque_nm'][::step] / t_max, '.',
                color='orange', ms=1.5, alpha=0.5, label='trip operating points')
    ax.plot([], [], ' ', label='hatched: extrapolated')
    ax.set_xlim(0, speed_max)
    ax.set_ylim(-1.05, 1.05)
    ax.set_xlabel('motor speed [rad/s]')
    ax.set_ylabel('motor torque / max motor torque [-]')
    ax.set_title('Normalized powertrain efficiency (fitted loss model)')
    ax.legend(loc='lower right', fontsize=8, framealpha=0.8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _body(argv: list[str]) -> int:
    from busenergy_ros.core.loss_fit import (LossFitError, build_grid, fit_loss,
                                             peak_efficiency)
    from busenergy_ros.core.settings import load_settings

    args = _parser().parse_args(argv)
    # The torque-limit curve and the vehicle; the route only for --bag, the loss map never
    # (this tool makes one).
    settings = load_settings(args.params, load_route=args.bag is not None, load_loss_map=False)
    if args.folds < 2:
        raise ToolError(f'--folds: need at least 2, got {args.folds}')
    source = Path(args.points)
    if source.is_dir() or source.suffix in ('.mcap', '.db3'):
        pts = read_dyno_bag(source, args.min_steady_s)
    else:
        pts = read_points(source)
    t_max = settings.powertrain.max_motor_torque_nm
    p_max = settings.powertrain.max_motor_power_w
    top_speed = (settings.estimator.max_speed_mps * settings.vehicle.gear_ratio
                 / settings.vehicle.wheel_radius_m)
    try:
        fit = fit_loss(pts['motor_speed_rad_s'], pts['motor_torque_nm'], pts['p_dc_w'],
                       pts['p_wheel_w'], t_max, p_max, args.folds, top_speed)
    except LossFitError as err:
        # Every message names the input: the point's row, or the file for the whole set
        # ("too few points", "no speed range").
        message = str(err)
        if message.startswith('point '):
            index = int(message.split()[1].rstrip(':'))
            message = f'{args.points}: data row {index + 1} (line {index + 2}):' + \
                message.split(':', 1)[1]
        else:
            message = f'{args.points}: {message}'
        raise ToolError(message) from err
    if args.max_speed_rad_s is not None:
        if not args.max_speed_rad_s > 0:
            raise ToolError(f'--max-speed-rad-s: must be > 0, got {args.max_speed_rad_s!r}')
        speed_max = args.max_speed_rad_s
    else:
        speed_max = 10.0 * math.ceil(1.1 * fit.measured_speed_max_rad_s / 10.0)
    grid = build_grid(fit, speed_max, t_max, p_max)
    trip = None
    trip_pts = None
    if args.bag:
        trip_pts = trip_operating_points(Path(args.bag), settings)
        n = int(trip_pts['omega_rad_s'].size)
        outside = ~fit.measured(trip_pts['omega_rad_s'], trip_pts['torque_nm'])
        energy = np.abs(trip_pts['p_wheel_w']) * trip_pts['dt_s']
        trip = {'bag': str(args.bag), 'points': n,
                'share_points': float(outside.mean()) if n else 0.0,
                'share_wheel_energy': float(energy[outside].sum() / energy.sum())
                if energy.sum() > 0 else 0.0}
    peak = peak_efficiency(fit, speed_max, t_max, p_max)
    peak_measured = peak_efficiency(fit, speed_max, t_max, p_max, measured_only=True)
    report = build_report(fit, grid, p_max, trip, peak, peak_measured)
    out = Path(args.out)
    with Outputs(PROG, inputs=[args.points, args.params, args.bag, args.merge_into]) as outputs:
        csv_tmp = outputs.file(out / 'loss_map.csv', 'csv', header=LOSS_MAP_HEADER)
        outputs.file(out / 'loss_map.json', 'json')
        png = outputs.file(out / 'efficiency_map.png', 'png')
        if args.merge_into:
            outputs.file(out / 'params.yaml', 'yaml')
            outputs.write_text(out / 'params.yaml', merged_params(
                Path(args.merge_into), {'powertrain.loss_map_file': 'loss_map.csv'}, out,
                f'{Path(args.merge_into).name} with the loss map from fit_loss_map '
                f'({Path(args.points).name}).'))
        grid.loss_map.to_csv(csv_tmp)
        outputs.write_json(out / 'loss_map.json', report)
        plot(png, fit, speed_max, t_max, p_max, trip_pts, pts)
    share = report['extrapolated_share_of_trip_points']
    print(f'loss map: rmse drive {fit.rmse_w["drive"]:.0f} W, regen {fit.rmse_w["regen"]:.0f} W'
          f'; peak efficiency drive {peak["drive"]:.3f}, regen {peak["regen"]:.3f}'
          + (f'; {100 * share:.1f} % of trip points extrapolated' if share is not None else '')
          + f' -> {out}')
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point (``ros2 run busenergy_ros fit_loss_map`` / ``python -m busenergy_ros``)."""
    return run_tool(PROG, _body, argv)


if __name__ == '__main__':
    raise SystemExit(main())
