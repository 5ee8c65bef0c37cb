"""``fleet.html``: one self-contained page of the fleet's plots (no network, PNG data URIs).

Per vehicle: energy per km over time (measured and predicted), predicted against measured
energy per trip, the distribution of the energy errors, and with ``--diagnose`` the effects
found per trip and the tracked parameters over time with the health verdict. Built by the
client from the trip table and ``fleet.json`` only (matplotlib, Agg backend).
"""
from __future__ import annotations

import base64
import html
import io
import math
from collections.abc import Mapping, Sequence
from datetime import datetime, timezone
from typing import Any

from busenergy_ros.tools.common import use_agg_backend

_CSS = """
body{font-family:sans-serif;margin:1.5em;max-width:1300px;color:#222}
table{border-collapse:collapse;margin:0.6em 0;font-size:0.9em}
td,th{border:1px solid #bbb;padding:2px 7px;text-align:right}
td.l,th.l{text-align:left}
.flag{color:#b00;font-weight:bold}.ok{color:#070}.note{background:#fff3cd;padding:0.5em}
img{max-width:100%;display:block;margin:0.4em 0}
"""


def _png(fig: Any) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format='png', dpi=80)
    return 'data:image/png;base64,' + base64.b64encode(buf.getvalue()).decode('ascii')


def _dates(values: Sequence[float]) -> list[datetime]:
    utc = timezone.utc  # noqa: UP017 (datetime.UTC is Python 3.11+)
    return [datetime.fromtimestamp(v, tz=utc) for v in values]


def _fmt(x: Any, spec: str = '.2f') -> str:
    return '—' if x is None else format(x, spec)


#: Errors beyond this [%] are drawn in the histogram's end bins (a trip with almost no measured
#: energy has an error of any size; the table keeps the value).
HISTOGRAM_CLIP_PCT = 1000.0


def histogram_groups(groups: Sequence[Sequence[float]]
                     ) -> tuple[list[list[float]], tuple[float, float], bool]:
    """The error histogram's groups clipped to +-:data:`HISTOGRAM_CLIP_PCT`, their common value
    range, and whether anything was clipped. The range is the groups' min and max, widened about
    the centre when they (almost) coincide: numpy's automatic range fails for values closer
    together than its bins can resolve (two trips whose errors differ in the last bits: "Too
    many bins for data range", found by hypothesis)."""
    c = HISTOGRAM_CLIP_PCT
    clipped = [[min(max(x, -c), c) for x in group] for group in groups]
    changed = any(abs(x) > c for group in groups for x in group)
    values = [x for group in clipped for x in group]
    lo, hi = min(values), max(values)
    if hi - lo <= 1e-9 * max(1.0, abs(lo), abs(hi)):
        centre = 0.5 * (lo + hi)
        return clipped, (centre - 0.5, centre + 0.5), changed
    return clipped, (lo, hi), changed


def _energy_figure(plt: Any, rows: Sequence[Mapping[str, Any]], vid: str) -> str:
    good = [r for r in rows if r.get('measured_kwh_per_km') is not None
            and r.get('start_unix_s') is not None]
    pred_only = [r for r in rows if r.get('predicted_kwh_per_km') is not None
                 and r.get('start_unix_s') is not None]
    fig, (ax_t, ax_s, ax_h) = plt.subplots(1, 3, figsize=(15, 3.8))
    if pred_only:
        ax_t.plot(_dates([r['start_unix_s'] for r in pred_only]),
                  [r['predicted_kwh_per_km'] for r in pred_only], 's--', color='tab:red',
                  ms=4, lw=0.8, label='predicted')
    if good:
        ax_t.plot(_dates([r['start_unix_s'] for r in good]),
                  [r['measured_kwh_per_km'] for r in good], 'o-', color='k', ms=4, lw=0.8,
                  label='measured')
    ax_t.set_ylabel('net energy per km [kWh/km]')
    ax_t.set_title(f'{vid}: energy per km over time', fontsize=9)
    if pred_only:
        ax_t.legend(fontsize=7)
    else:
        ax_t.text(0.5, 0.5, 'no trip with energy', ha='center', transform=ax_t.transAxes)
    ax_t.grid(alpha=0.3)
    ax_t.tick_params(axis='x', labelsize=7, rotation=30)
    pairs = [(r['measured_net_kwh'], r['predicted_net_kwh'],
              r['measured_discharged_kwh'], r['predicted_discharged_kwh'])
             for r in rows if r.get('measured_net_kwh') is not None
             and r.get('predicted_net_kwh') is not None]
    if pairs:
        mn, pn, md, pd = zip(*pairs, strict=True)
        ax_s.plot(md, pd, '^', color='tab:orange', ms=5, label='discharged')
        ax_s.plot(mn, pn, 'o', color='tab:blue', ms=5, label='net')
        lo = min(min(mn), min(pn), 0.0)
        hi = max(max(md), max(pd), max(mn), max(pn))
        ax_s.plot([lo, hi], [lo, hi], 'k-', lw=0.6, label='predicted = measured')
        ax_s.legend(fontsize=7)
    else:
        ax_s.text(0.5, 0.5, 'no measured energy', ha='center', transform=ax_s.transAxes)
    ax_s.set_xlabel('measured energy per trip [kWh]')
    ax_s.set_ylabel('predicted [kWh]')
    ax_s.set_title('predicted vs measured energy', fontsize=9)
    ax_s.grid(alpha=0.3)
    errors = {name: [float(r[key]) for r in rows if r.get(key) is not None
                     and math.isfinite(r[key])]
              for name, key in (('net', 'net_error_pct'), ('discharged', 'discharged_error_pct'),
                                ('regenerated', 'regenerated_error_pct'))}
    clipped = False
    if any(errors.values()):
        groups, value_range, clipped = histogram_groups(
            [errors['net'], errors['discharged'], errors['regenerated']])
        ax_h.hist(groups, bins=min(20, max(5, len(rows))), range=value_range,
                  label=list(errors), color=['tab:blue', 'tab:orange', 'tab:green'])
        ax_h.legend(fontsize=7)
    ax_h.axvline(0.0, color='k', lw=0.6)
    ax_h.set_xlabel('energy error per trip [%] (predicted - measured)/measured')
    ax_h.set_ylabel('trips')
    ax_h.set_title('error distribution' + (f' (clipped at ±{HISTOGRAM_CLIP_PCT:g} %)'
                                            if clipped else ''), fontsize=9)
    fig.tight_layout()
    uri = _png(fig)
    plt.close(fig)
    return uri


def _health_figure(plt: Any, rows: Sequence[Mapping[str, Any]], health: Mapping[str, Any],
                   vid: str) -> str | None:
    series = health.get('series') or {}
    times = series.get('start_unix_s') or []
    values = series.get('values') or {}
    params = health.get('parameters') or {}
    shown = [name for name, item in params.items()
             if item.get('flagged') or item.get('found_in_trips')]
    effect_rows = [(r['start_unix_s'], r['effects']) for r in rows
                   if r.get('start_unix_s') is not None and r.get('effects')]
    if not times and not effect_rows:
        return None
    ncols = 1 + len(shown)
    fig, axes = plt.subplots(1, ncols, figsize=(min(15.0, 4.2 * ncols), 3.4), squeeze=False)
    ax = axes[0][0]
    names = sorted({n for _, e in effect_rows for n in e.split(';') if n})
    for t, e in effect_rows:
        for n in e.split(';'):
            if n:
                ax.plot(_dates([t]), [names.index(n)], 'o',
                        color='0.6' if n == 'none' else 'tab:purple', ms=6)
    ax.set_yticks(range(len(names)))
    ax.set_yticklabels(names, fontsize=7)
    ax.set_ylim(-0.5, max(len(names) - 0.5, 0.5))
    ax.set_title(f'{vid}: effects found per trip', fontsize=9)
    ax.tick_params(axis='x', labelsize=7, rotation=30)
    ax.grid(alpha=0.3)
    for k, name in enumerate(shown, start=1):
        ax = axes[0][k]
        item = params[name]
        v = values.get(name) or []
        dates = _dates(times)
        ax.plot(dates, v, 'o-', color='tab:red' if item['flagged'] else 'tab:blue', ms=4, lw=0.8,
                label='per trip (declared where not found)')
        ax.axhline(item['declared'], color='0.5', ls='--', lw=0.8, label='declared')
        if dates:
            third = max(1, len(dates) // 3)
            ax.hlines([item['early_median']], dates[0], dates[min(third, len(dates)) - 1],
                      colors='k', lw=2)
            ax.hlines([item['late_median']], dates[-third], dates[-1], colors='k', lw=2,
                      label='first / last third median')
        verdict = 'FLAGGED' if item['flagged'] else 'ok'
        ax.set_title(f"{name} [{item['unit']}]: {verdict}", fontsize=8,
                     color='#b00' if item['flagged'] else 'k')
        ax.tick_params(axis='x', labelsize=7, rotation=30)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6)
    fig.tight_layout()
    uri = _png(fig)
    plt.close(fig)
    return uri


def build_page(summary: Mapping[str, Any], table: Sequence[Mapping[str, Any]]) -> str:
    """The whole page as one HTML string (every plot embedded)."""
    plt = use_agg_backend()
    e = html.escape
    diagnose = bool(summary.get('diagnose'))
    out = ['<!DOCTYPE html><html><head><meta charset="utf-8">',
           '<title>busenergy_ros fleet</title>', f'<style>{_CSS}</style></head><body>',
           '<h1>busenergy_ros fleet</h1>']
    if summary.get('data'):
        out.append(f"<p class=note><b>{e(summary['data'])}</b></p>")
    out.append(f"<p>Manifest <code>{e(str(summary['manifest']))}</code>: {summary['rows']} "
               f"trip(s), {summary['ok']} ok, {summary['failed']} failed, "
               f"{len(summary['vehicles'])} vehicle(s).</p>")
    head = ['vehicle', 'trips', 'ok', 'failed', 'km', 'measured kWh/km', 'predicted kWh/km',
            'net error mean [%]', 'net error std [%]', 'RMSE mean [kW]']
    if diagnose:
        head += ['health']
    out.append('<table><tr>' + ''.join(f'<th>{e(h)}</th>' for h in head) + '</tr>')
    for vid, v in summary['vehicles'].items():
        ne = v.get('net_error_pct') or {}
        rm = v.get('rmse_kw') or {}
        cells = [f'<td class=l><a href="#v-{e(vid)}">{e(vid)}</a></td>',
                 f"<td>{v['trips']}</td>", f"<td>{v['ok']}</td>", f"<td>{v['failed']}</td>",
                 f"<td>{_fmt(v.get('distance_km'), '.1f')}</td>",
                 f"<td>{_fmt(v.get('measured_kwh_per_km'), '.3f')}</td>",
                 f"<td>{_fmt(v.get('predicted_kwh_per_km'), '.3f')}</td>",
                 f"<td>{_fmt(ne.get('mean'), '+.2f')}</td>",
                 f"<td>{_fmt(ne.get('std'), '.2f')}</td>",
                 f"<td>{_fmt(rm.get('mean'), '.2f')}</td>"]
        if diagnose:
            h = v['health']
            flags = ', '.join(f['parameter'] for f in h['flags'])
            cls = 'flag' if h['status'] == 'flagged' else 'ok'
            cells.append(f"<td class=l><span class={cls}>{e(h['status'])}</span>"
                         f"{': ' + e(flags) if flags else ''}</td>")
        out.append('<tr>' + ''.join(cells) + '</tr>')
    out.append('</table>')
    if summary.get('health_method'):
        out.append(f"<p><small>Fleet health: {e(summary['health_method'])}.</small></p>")
    by_vehicle: dict[str, list[Mapping[str, Any]]] = {}
    for row in table:
        by_vehicle.setdefault(str(row['vehicle_id']), []).append(row)
    for vid, v in summary['vehicles'].items():
        rows = by_vehicle.get(vid, [])
        out.append(f'<h2 id="v-{e(vid)}">{e(vid)}</h2>')
        out.append(f'<img alt="energy plots of {e(vid)}" src="{_energy_figure(plt, rows, vid)}">')
        if diagnose:
            h = v['health']
            if h['status'] == 'not assessed':
                out.append(f"<p>Health: not assessed ({e(h.get('reason', ''))}).</p>")
            elif not h['flags']:
                out.append(f"<p class=ok>Health: ok ({h['trips']} diagnosed trips; no learned "
                           'parameter drifted beyond its trip-to-trip spread).</p>')
            for f in h['flags']:
                out.append(f"<p class=flag>FLAG {e(f['parameter'])}: {f['early_median']:.5g} → "
                           f"{f['late_median']:.5g} {e(f['unit'])} (drift {f['drift']:+.4g}, "
                           f"trip-to-trip spread {f['spread']:.3g}): {e(f['meaning'])}</p>")
            uri = _health_figure(plt, rows, h, vid)
            if uri:
                out.append(f'<img alt="effects and parameters of {e(vid)}" src="{uri}">')
        warned = [r for r in rows if r.get('input_warnings')]
        if warned:
            counts = ', '.join(f'{e(code)} ×{n}' for code, n in
                               (v.get('input_warnings') or {}).items())
            out.append(f'<p class=flag>Input checks failed on {len(warned)} trip(s): {counts} '
                       '(the replay reports\' notes say what to fix).</p>')
            out.append('<table><tr><th>row</th><th class=l>bag</th>'
                       '<th class=l>input checks</th></tr>')
            for r in warned:
                out.append(f"<tr><td>{r['row']}</td><td class=l>{e(str(r['bag']))}</td>"
                           f"<td class=l>{e(str(r['input_warnings']))}</td></tr>")
            out.append('</table>')
        failed = [r for r in rows if r['status'] != 'ok']
        if failed:
            out.append('<table><tr><th>row</th><th class=l>bag</th><th class=l>status</th></tr>')
            for r in failed:
                out.append(f"<tr><td>{r['row']}</td><td class=l>{e(str(r['bag']))}</td>"
                           f"<td class=l>{e(str(r['status']))}</td></tr>")
            out.append('</table>')
    out.append('</body></html>')
    return '\n'.join(out) + '\n'
