"""``diagnose BAG --params P --report OUT.json [--route R] [--learned DIR] [--evaluate BAG2]``.

Closes the loop (CONTRACT sections 4 and 5): finds where the power residual of trip ``BAG`` is
significant, attributes it to physical effects (method: :mod:`busenergy_ros.core.diagnose`),
adds them to the model and reports the error before and after, on ``BAG2`` when given.

- ``--learned DIR`` writes ``DIR/params.yaml``: the complete parameters file with the learned
  effect(s) added (loss map path made absolute), and ``DIR/route.csv`` (then ``route_file:
  route.csv``) when a grade was learned. ``estimator`` and ``replay`` load it as it is.
- ``--evaluate BAG2``: the learned model replayed on another trip over the same route.
  Route/vehicle effects (``road_grade``, ``regen_limit``, ``efficiency``, ``time_shift``)
  carry over with their values; trip effects (``mass``, ``aux_power``, ``headwind``,
  ``rolling_resistance``) carry over as structure: their value starts at the declared one and
  is re-estimated causally from ``BAG2``'s own measured power while it replays.
- ``--summary OUT.md``: a human summary with PNG figures beside it.

Before/after figures come from the replay harness (the node's estimator code), so they are
what the bus would see. All outputs are built in memory or a temporary directory and moved
into place at the end: on any error nothing is written.
"""
from __future__ import annotations

import json
import shutil
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from busenergy_ros import tempfiles
from busenergy_ros.core.constants import J_PER_KWH
from busenergy_ros.tools.common import (Outputs, ToolError, load_diagnose_trip, make_parser,
                                        run_tool, use_agg_backend)

PROG = 'diagnose'


def _parser() -> Any:
    p = make_parser(PROG, 'Find the physical effect behind the power residual of a trip, '
                    'learn it, and report the error before and after.')
    p.add_argument('bag', help='trip bag (rosbag2 directory)')
    p.add_argument('--params', required=True, help='parameters YAML (the declared model)')
    p.add_argument('--report', required=True, help='output JSON report (CONTRACT section 5)')
    p.add_argument('--route', default=None, help='route CSV (default: route_file of --params)')
    p.add_argument('--learned', default=None, metavar='DIR',
                   help='write DIR/params.yaml (+ DIR/route.csv) with the learned effects')
    p.add_argument('--evaluate', default=None, metavar='BAG2',
                   help='apply what was learned to this trip and report before/after on it')
    p.add_argument('--summary', default=None, metavar='OUT.md',
                   help='human summary (markdown) with PNG figures beside it')
    p.add_argument('--quiet', action='store_true', help='no summary on stdout')
    return p


def _body(argv: list[str]) -> int:
    args = _parser().parse_args(argv)

    from busenergy_ros.core import diagnose as D
    from busenergy_ros.core.diagnose_report import diagnose_trip
    from busenergy_ros.core.params import load_params_file, params_to_yaml
    from busenergy_ros.core.settings import load_settings

    params = load_params_file(args.params)
    settings = load_settings(params, route_override=args.route)
    trip = load_diagnose_trip(args.bag)
    trip2 = load_diagnose_trip(args.evaluate) if args.evaluate else None
    try:
        outcome = diagnose_trip(trip, settings, bag=args.bag, trip2=trip2,
                                evaluate=args.evaluate)
    except D.DiagnoseError as err:
        raise ToolError(str(err)) from err
    report, values, diag = outcome.report, outcome.values, outcome.diagnosis
    series, before_res, after_res = outcome.series, outcome.before, outcome.after
    route_changed, learned_route = outcome.route_changed, outcome.learned_route
    text = json.dumps(report, indent=2, allow_nan=False) + '\n'

    # ---- every output under a hidden name, all renamed into place together --------------
    from busenergy_ros.core.route import ROUTE_HEADER
    with Outputs(PROG, inputs=[args.bag, args.evaluate, args.params, args.route,
                               params.resolve('powertrain.loss_map_file'),
                               params.resolve('route_file')]) as out:
        out.file(args.report, 'json')
        if args.learned:
            learned_dir = Path(args.learned)
            params_tmp = out.file(learned_dir / 'params.yaml', 'yaml')
            comments = (f'Learned by diagnose from {args.bag}: '
                        + ', '.join(diag.names) + '\nbased on ' + str(args.params))
            params_tmp.write_text(params_to_yaml(values, comments=comments), encoding='utf-8')
            if route_changed and learned_route is not None:
                route_tmp = out.file(learned_dir / 'route.csv', 'csv', header=ROUTE_HEADER)
                learned_route.to_csv(route_tmp)
                # The file must load as it is (its route_file is the sibling route.csv).
                # (a killed run's check folder is removed here: no later run declares it)
                tempfiles.remove_stale(Path(params_tmp.parent), 'check')
                check = Path(params_tmp.parent) / tempfiles.temp_name('check')
                check.mkdir()
                try:
                    shutil.copy2(params_tmp, check / 'params.yaml')
                    shutil.copy2(route_tmp, check / 'route.csv')
                    load_params_file(check / 'params.yaml')
                finally:
                    shutil.rmtree(check, ignore_errors=True)
            else:
                load_params_file(params_tmp)
        if args.summary:
            # The figures are outputs like the others (declared, drawn into their hidden
            # temporaries next to the summary, renamed with the rest): nothing is staged
            # elsewhere, so a killed run leaves only temporaries the next run removes.
            summary = Path(args.summary)
            md_tmp = out.file(summary, 'text', signature='# diagnose')
            figures = {kind: out.file(summary.parent / f'{summary.stem}_{kind}.png', 'png')
                       for kind in SUMMARY_FIGURES}
            md = _summary(report, diag, series, before_res, after_res, figures, summary.stem)
            md_tmp.write_text(md, encoding='utf-8')
        out.write_text(args.report, text)
    if not args.quiet:
        print(_stdout_summary(report))
    return 0


def _stdout_summary(report: dict[str, Any]) -> str:
    lines = [f"diagnose {report['diagnosed_on']}: effects "
             + ', '.join(e['name'] for e in report['effects'])]
    for e in report['effects']:
        if e['name'] == 'none':
            continue
        par = ', '.join(f'{k}={v:.4g}' for k, v in e['parameters'].items())
        lines.append(f"  {e['name']} ({e['kind']}): {par}; {len(e['windows'])} window(s)")
    lines.append(f"evaluated on {report['evaluated_on']}:")
    lines.append(_table(report))
    lines += [f'note: {note}' for note in report['before'].get('notes') or []]
    return '\n'.join(lines)


def _fmt(x: Any, unit: str = '') -> str:
    return '—' if x is None else f'{x:+.1f}{unit}'


def _table(report: dict[str, Any]) -> str:
    b, a = report['before'], report['after']
    rows = ['| figure | before | after |', '|---|---:|---:|']
    for key, label in (('discharged_error_pct', 'discharged energy error'),
                       ('regenerated_error_pct', 'regenerated energy error'),
                       ('net_error_pct', 'net energy error')):
        rows.append(f"| {label} | {_fmt(b['energy'][key], ' %')} | "
                    f"{_fmt(a['energy'][key], ' %')} |")
    if b['power'] and a['power']:
        rows.append(f"| power RMSE | {b['power']['rmse_kw']:.2f} kW | "
                    f"{a['power']['rmse_kw']:.2f} kW |")
        rows.append(f"| power R² | {b['power']['r2']:.3f} | {a['power']['r2']:.3f} |")
    return '\n'.join(rows)


#: The figures of ``--summary``: ``<summary stem>_<kind>.png`` next to the summary.
SUMMARY_FIGURES = ('residual', 'energy', 'parameter')


def _summary(report: dict[str, Any], diag: Any, series: Any, before: Any, after: Any,
             figures: dict[str, Path], stem: str) -> str:
    """Draw the figures into ``figures`` (kind -> path) and return the markdown text.

    The markdown links the figures by their final names ``<stem>_<kind>.png``.
    """
    import numpy as np

    from busenergy_ros.core import diagnose as D
    plt = use_agg_backend()
    figs: list[tuple[str, str]] = []
    r0 = series.meas_w - D.predict(series, diag.base)
    r1 = series.meas_w - D.predict(series, diag.spec)
    s_windows = [(w['s_start_m'], w['s_end_m']) for f in diag.effects
                 for w in f.windows if f.effect.located_in_distance]
    t_windows = [(w['t_start_s'], w['t_end_s']) for f in diag.effects
                 for w in f.windows if len(f.windows) > 1 or f.effect.located_in_distance]

    # 1. Residual over time and over distance.
    fig, (ax_t, ax_s) = plt.subplots(2, 1, figsize=(10, 7))
    ok = series.ok
    ax_t.plot(series.t_s[ok], r0[ok] / 1e3, color='0.6', lw=0.4, label='residual, declared')
    ax_t.plot(series.t_s[ok], r1[ok] / 1e3, color='C0', lw=0.4, label='residual, learned')
    for seg in report['residual_segments']:
        ax_t.hlines(seg['mean_residual_w'] / 1e3, seg['t_start_s'], seg['t_end_s'],
                    colors='C3', lw=2)
    for a, b in t_windows:
        ax_t.axvspan(a, b, color='C1', alpha=0.15)
    ax_t.set_xlabel('time [s]')
    ax_t.set_ylabel('measured − predicted [kW]')
    ax_t.legend(loc='upper right', fontsize=8)
    ax_t.set_title('Residual (red: significant segments of the 1-s mean; shaded: windows)')
    dt = series.dt_s
    e0 = np.cumsum(np.nan_to_num(r0) * dt) / J_PER_KWH
    e1 = np.cumsum(np.nan_to_num(r1) * dt) / J_PER_KWH
    ax_s.plot(series.s_m, e0, color='0.4', label='declared')
    ax_s.plot(series.s_m, e1, color='C0', label='learned')
    for a, b in s_windows:
        ax_s.axvspan(a, b, color='C1', alpha=0.2)
    ax_s.set_xlabel('distance along the route [m]')
    ax_s.set_ylabel('cumulative residual energy [kWh]')
    ax_s.legend(fontsize=8)
    fig.tight_layout()
    name = f'{stem}_residual.png'
    fig.savefig(figures['residual'], dpi=110, format='png')
    plt.close(fig)
    figs.append((name, 'Residual over time and as energy over distance (diagnosed trip)'))

    # 2. Cumulative energies before/after on the evaluation trip.
    fig, ax = plt.subplots(figsize=(10, 4.5))
    kwh = 1 / J_PER_KWH
    ax.plot(before.power_t_s, before.cum_meas_discharged_j * kwh, 'k-', lw=1.5,
            label='discharged, measured')
    ax.plot(before.power_t_s, before.cum_meas_regenerated_j * kwh, 'k--', lw=1.5,
            label='regenerated, measured')
    ax.plot(before.t_s, before.cum_pred_discharged_j * kwh, color='C3', lw=1,
            label='discharged, before')
    ax.plot(before.t_s, before.cum_pred_regenerated_j * kwh, color='C3', ls='--', lw=1,
            label='regenerated, before')
    ax.plot(after.t_s, after.cum_pred_discharged_j * kwh, color='C2', lw=1,
            label='discharged, after')
    ax.plot(after.t_s, after.cum_pred_regenerated_j * kwh, color='C2', ls='--', lw=1,
            label='regenerated, after')
    ax.set_xlabel('time [s]')
    ax.set_ylabel('energy [kWh]')
    ax.set_title(f"Cumulative energy on {report['evaluated_on']}: before / after")
    ax.legend(fontsize=8, ncol=3)
    fig.tight_layout()
    name = f'{stem}_energy.png'
    fig.savefig(figures['energy'], dpi=110, format='png')
    plt.close(fig)
    figs.append((name, 'Cumulative discharged and regenerated energy, before and after'))

    # 3. The learned parameter against the data.
    fig, ax = plt.subplots(figsize=(10, 4))
    names = [e['name'] for e in report['effects']]
    window_keys = ('t_start_s', 't_end_s', 's_start_m', 's_end_m')
    varying = [(f, next(k for k in f.windows[0] if k not in window_keys)) for f in diag.effects
               if len(f.windows) > 1 and not f.effect.located_in_distance
               and any(k not in window_keys for k in f.windows[0])]
    if diag.profile is not None and any(f.effect.located_in_distance for f in diag.effects):
        c, g, info = diag.profile
        have = info > 0
        ax.plot(c[have], 100 * g[have], color='0.5', lw=0.8,
                label='grade correction the residual asks for (regularized profile)')
        for f in diag.effects:
            for a, b, gr in f.extra.get('stretches', []):
                ax.plot([a, a, b, b], [0, 100 * gr, 100 * gr, 0], color='C1', lw=2,
                        label='learned grade stretch')
        ax.set_xlabel('distance along the route [m]')
        ax.set_ylabel('grade correction [%]')
        ax.set_title('Grade: learned stretches against the profile from the data')
        ax.legend(fontsize=8)
    elif varying:
        # Values per window (per stop-to-stop segment, per aux piece) over time.
        for k, (f, key) in enumerate(varying):
            for w in f.windows:
                ax.plot([w['t_start_s'], w['t_end_s']], [w[key], w[key]], color=f'C{k}',
                        lw=2, label=f'{f.name}: {key}' if w is f.windows[0] else None)
        ax.set_xlabel('time [s]')
        ax.set_ylabel('value per window (SI)')
        ax.set_title('Learned values per window')
        ax.legend(fontsize=8)
    else:
        bins = np.arange(0.0, float(np.nanmax(series.v_mps)) + 1.0, 1.0)
        idx = np.digitize(series.v_mps, bins)
        for r, lab, col in ((r0, 'declared', '0.4'), (r1, 'learned', 'C0')):
            m = [np.nanmean(r[(idx == i) & ok]) / 1e3 if np.any((idx == i) & ok) else np.nan
                 for i in range(1, len(bins))]
            ax.plot(bins[:-1] + 0.5, m, 'o-', color=col, label=f'mean residual, {lab}')
        ax.axhline(0.0, color='k', lw=0.5)
        ax.set_xlabel('speed [m/s]')
        ax.set_ylabel('mean residual [kW]')
        ax.set_title('Residual against speed, before and after the learned effect')
        ax.legend(fontsize=8)
    fig.tight_layout()
    name = f'{stem}_parameter.png'
    fig.savefig(figures['parameter'], dpi=110, format='png')
    plt.close(fig)
    figs.append((name, 'The learned effect against the data'))

    lines = [f"# diagnose: {report['diagnosed_on']}", '',
             f"Effects found: **{', '.join(names)}**. Evaluated on `{report['evaluated_on']}`.",
             '']
    for e in report['effects']:
        if e['name'] == 'none':
            lines.append('Nothing significant: no candidate effect passed the cross-validated '
                         'and energy-relevance tests.')
            continue
        par = ', '.join(f'`{k}` = {v:.4g}' for k, v in e['parameters'].items())
        lines.append(f"- **{e['name']}** ({e['kind']}, carry-over: {e['carry_over']}): {par}")
        for w in e['windows'][:8]:
            lines.append(f"  - window t {w['t_start_s']:.1f}–{w['t_end_s']:.1f} s, "
                         f"s {w['s_start_m']:.0f}–{w['s_end_m']:.0f} m")
        ev = ', '.join(f'{k} {v:.3g}' for k, v in e['evidence'].items() if v is not None)
        lines.append(f'  - evidence: {ev}')
    if report['reestimated_on_evaluation']:
        lines.append('')
        lines.append('Re-estimated causally on the evaluation trip (final values): '
                     + ', '.join(f'`{k}` = {v:.4g}'
                                 for k, v in report['reestimated_on_evaluation'].items()
                                 if isinstance(v, float)))
    lines += ['', _table(report), '']
    for name, caption in figs:
        lines += [f'![{caption}]({name})', '']
    return '\n'.join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point (``ros2 run busenergy_ros diagnose`` / ``python -m busenergy_ros diagnose``)."""
    return run_tool(PROG, _body, argv)


if __name__ == '__main__':
    sys.exit(main())
