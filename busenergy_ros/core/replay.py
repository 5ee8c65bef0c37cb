"""The replay harness core: feed a recorded trip through the node's estimator, score it.

:func:`run_replay` takes the trip's signals (arrays, as :func:`busenergy_ros.bagio.read_trip`
returns them), merges every input into one stream in time order, and feeds it message by
message through :class:`busenergy_ros.core.live.LiveEstimator` — the class the ROS node runs —
so a replayed bag and the live bus execute the same code. :func:`score` turns the result into
the CONTRACT section 5 report blocks.

Order of the stream: log time (the velocity messages' log times when the bag has them, else
their stamps); at equal times weather first, then measured power, then speed (a prediction at
time t sees every input logged up to t). The estimator itself gets each sample's own time
(``header.stamp`` for speed, log time for ``Float64``), as the node does.

Metrics:
- energy: cumulative discharged and regenerated (positive magnitude) energy, measured and
  predicted, ``error_pct = 100 (predicted - measured) / measured``; net likewise.
- power: residual ``measured - predicted`` at each speed sample, against the measured power
  sample nearest in time (at most :data:`POWER_PAIRING_S` away); RMSE, MAE [kW] and R^2.
- energy_to_go: at 1 Hz, predicted energy to the end of the route vs the measured net energy
  from then to the end of the trip; mean absolute error as a percentage of the trip's
  measured net energy; ``band_coverage`` = share of those points whose measured remaining
  energy lies inside the published ``[lower, upper]`` band, and the band's mean width.
"""
from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from busenergy_ros.core.estimator import nearest_samples
from busenergy_ros.core.live import LiveEstimator
from busenergy_ros.core.params import ParamsFile
from busenergy_ros.core.route import Route

FloatArray = npt.NDArray[np.float64]

POWER_PAIRING_S = 0.15
ENERGY_TO_GO_PERIOD_S = 1.0
J_PER_KWH = 3.6e6

_TEMPERATURE, _PRESSURE, _HUMIDITY, _POWER, _VELOCITY = range(5)


class TripSignals(Protocol):
    """What :func:`run_replay` needs of a trip (``bagio.TripData`` satisfies it)."""

    velocity_t_s: FloatArray
    velocity_mps: FloatArray
    power_t_s: FloatArray
    power_w: FloatArray
    temperature_t_s: FloatArray
    temperature_c: FloatArray
    pressure_t_s: FloatArray
    pressure_pa: FloatArray
    humidity_t_s: FloatArray
    humidity_rel: FloatArray


@dataclass
class ReplayResult:
    """Time series and totals of one replay (arrays over the accepted speed samples).

    ``t_s`` holds the times the predictions refer to (each sample's ``t_model_s``, the centre
    of the derivative window); ``measured_w`` is the measured power nearest to them.
    """

    t_s: FloatArray
    predicted_w: FloatArray
    measured_w: FloatArray  # NaN where no measured sample is close enough
    position_m: FloatArray
    speed_mps: FloatArray
    accel_mps2: FloatArray
    grade: FloatArray
    rho_kg_m3: FloatArray
    cum_pred_discharged_j: FloatArray
    cum_pred_regenerated_j: FloatArray
    power_t_s: FloatArray  # accepted measured power samples
    cum_meas_discharged_j: FloatArray
    cum_meas_regenerated_j: FloatArray
    etg_t_s: FloatArray
    etg_predicted_j: FloatArray
    etg_measured_net_so_far_j: FloatArray
    live: LiveEstimator
    has_power: bool
    notes: list[str] = field(default_factory=list)
    etg_lower_j: FloatArray = field(default_factory=lambda: np.empty(0))
    etg_upper_j: FloatArray = field(default_factory=lambda: np.empty(0))

    @property
    def duration_s(self) -> float:
        """Span of the accepted speed samples [s]."""
        return float(self.t_s[-1] - self.t_s[0]) if len(self.t_s) > 1 else 0.0


def merged_order(trip: TripSignals) -> tuple[npt.NDArray[np.int8], npt.NDArray[np.intp],
                                             FloatArray]:
    """Kinds, per-stream indices and sample times of every input, merged in log order."""
    log_t = getattr(trip, 'velocity_log_t_s', None)
    velocity_order_t = (log_t if log_t is not None and len(log_t) == len(trip.velocity_t_s)
                        else trip.velocity_t_s)
    streams = [trip.temperature_t_s, trip.pressure_t_s, trip.humidity_t_s, trip.power_t_s,
               velocity_order_t]
    kinds = np.concatenate([np.full(len(s), k, dtype=np.int8) for k, s in enumerate(streams)])
    index = np.concatenate([np.arange(len(s)) for s in streams])
    times = np.concatenate([np.asarray(s, dtype=np.float64) for s in streams])
    # NaN stamps sort last; the estimator rejects them and counts them.
    order = np.lexsort((kinds, np.where(np.isfinite(times), times, np.inf)))
    sample_times = np.concatenate([np.asarray(s, dtype=np.float64) for s in streams[:-1]]
                                  + [np.asarray(trip.velocity_t_s, dtype=np.float64)])
    return kinds[order], index[order], sample_times[order]


def run_replay(trip: TripSignals, params: ParamsFile, route: Route | None = None, *,
               adaptation: bool | None = None,
               progress: Callable[[float], None] | None = None,
               live: LiveEstimator | None = None,
               on_tick: Callable[[float], None] | None = None) -> ReplayResult:
    """Feed a trip through the node's estimator in time order (see module docstring).

    Args:
        trip: The trip's input signals.
        params: Validated parameters (the node's).
        route: Route to use instead of the parameters' ``route_file``.
        adaptation: Force online adaptation on/off (None: ``adaptation.enabled``).
        progress: Called with the fraction done, about 100 times.
        live: An already configured estimator to use (e.g. with learned effects).
        on_tick: Called with the trip time [s] at each 1 Hz energy-to-go point, after the
            table was brought up to date (``replay --output-bag`` records the node's 1 Hz
            outputs there).
    """
    if live is None:
        live = LiveEstimator(params, route, adaptation=adaptation)
    # Sample times are relative to the bag start: the time of day (driving class) needs it.
    live.clock_offset_s = float(getattr(trip, 't0_ns', 0) or 0) * 1e-9
    est = live.estimator
    kinds, index, times = merged_order(trip)
    velocity = trip.velocity_mps.tolist()
    power = trip.power_w.tolist()
    weather = [trip.temperature_c.tolist(), trip.pressure_pa.tolist(),
               trip.humidity_rel.tolist()]
    handlers = [live.on_temperature, live.on_pressure, live.on_humidity]
    # One list per recorded series; cleared when the trip resets (time went backwards), so the
    # series and the estimator's totals always cover the same pass.
    names = ('t', 'pred', 'pos', 'spd', 'acc', 'grd', 'rho', 'cum_pd', 'cum_pr', 'pw_t', 'pw_v',
             'cum_md', 'cum_mr', 'etg_t', 'etg_pred', 'etg_meas', 'etg_lo', 'etg_hi')
    col: dict[str, list[float]] = {name: [] for name in names}
    next_etg = -math.inf
    resets_seen = live.resets
    n = len(kinds)
    step = max(1, n // 100)
    kinds_l, index_l, times_l = kinds.tolist(), index.tolist(), times.tolist()
    for k in range(n):
        if progress is not None and k % step == 0:
            progress(k / n)
        kind, i, t = kinds_l[k], index_l[k], times_l[k]
        if kind == _VELOCITY:
            res = live.on_velocity(t, velocity[i])
        elif kind == _POWER:
            ok = live.on_power(t, power[i])
        else:
            handlers[kind](t, weather[kind][i])
            continue
        if live.resets != resets_seen:  # a new pass starts with this sample
            resets_seen = live.resets
            next_etg = -math.inf
            for values in col.values():
                values.clear()
        if kind == _VELOCITY:
            if res is None:
                continue
            col['t'].append(res.t_model_s)
            col['pred'].append(res.predicted_power_w)
            col['pos'].append(res.position_m)
            col['spd'].append(res.speed_mps)
            col['acc'].append(res.accel_mps2)
            col['grd'].append(res.grade)
            col['rho'].append(est.rho_kg_m3)
            col['cum_pd'].append(est.predicted.discharged_j)
            col['cum_pr'].append(est.predicted.regenerated_j)
            if t >= next_etg:
                live.maybe_recompute(t)
                value = live.energy_to_go_j()
                if value is not None:
                    band = live.energy_to_go_band_j()
                    col['etg_t'].append(t)
                    col['etg_pred'].append(value)
                    col['etg_meas'].append(est.measured.net_j)
                    col['etg_lo'].append(value if band is None else band[0])
                    col['etg_hi'].append(value if band is None else band[1])
                next_etg = t + ENERGY_TO_GO_PERIOD_S
                if on_tick is not None:
                    on_tick(t)
        elif ok:
            col['pw_t'].append(t)
            col['pw_v'].append(power[i])
            col['cum_md'].append(est.measured.discharged_j)
            col['cum_mr'].append(est.measured.regenerated_j)
    if progress is not None:
        progress(1.0)
    a = {name: np.asarray(values, dtype=np.float64) for name, values in col.items()}

    notes: list[str] = []
    has_power = est.counters.power_accepted > 0
    if not has_power:
        notes.append('no usable /powertrain/dc_power: power and energy comparisons skipped')
    if live.resets:
        notes.append(f'time went backwards {live.resets} time(s): trip state reset; '
                     'the figures cover the last pass')
    measured = nearest_samples(a['t'], a['pw_t'], a['pw_v'], POWER_PAIRING_S)
    return ReplayResult(a['t'], a['pred'], measured, a['pos'], a['spd'], a['acc'], a['grd'],
                        a['rho'], a['cum_pd'], a['cum_pr'], a['pw_t'], a['cum_md'],
                        a['cum_mr'], a['etg_t'], a['etg_pred'], a['etg_meas'], live,
                        has_power, notes, etg_lower_j=a['etg_lo'], etg_upper_j=a['etg_hi'])


def _pct(predicted: float, measured: float) -> float | None:
    return None if measured == 0.0 else 100.0 * (predicted - measured) / measured


def energy_block(result: ReplayResult) -> dict[str, Any]:
    """CONTRACT ``energy`` block [kWh, %] (measured values None without a power topic)."""
    est = result.live.estimator
    pd, pr = est.predicted.discharged_j, est.predicted.regenerated_j
    block: dict[str, Any] = {
        'predicted_discharged_kwh': pd / J_PER_KWH,
        'predicted_regenerated_kwh': pr / J_PER_KWH,
        'predicted_net_kwh': (pd - pr) / J_PER_KWH,
    }
    if result.has_power:
        md, mr = est.measured.discharged_j, est.measured.regenerated_j
        block.update({
            'measured_discharged_kwh': md / J_PER_KWH,
            'measured_regenerated_kwh': mr / J_PER_KWH,
            'measured_net_kwh': (md - mr) / J_PER_KWH,
            'discharged_error_pct': _pct(pd, md),
            'regenerated_error_pct': _pct(pr, mr),
            'net_error_pct': _pct(pd - pr, md - mr),
        })
    else:
        block.update({k: None for k in ('measured_discharged_kwh', 'measured_regenerated_kwh',
                                        'measured_net_kwh', 'discharged_error_pct',
                                        'regenerated_error_pct', 'net_error_pct')})
    return block


def power_block(result: ReplayResult) -> dict[str, Any] | None:
    """CONTRACT ``power`` block: RMSE, MAE [kW] and R^2 of the paired samples."""
    ok = np.isfinite(result.measured_w)
    if not result.has_power or ok.sum() < 2:
        return None
    meas = result.measured_w[ok]
    resid = meas - result.predicted_w[ok]
    ss_tot = float(np.sum((meas - meas.mean()) ** 2))
    return {'rmse_kw': float(np.sqrt(np.mean(resid ** 2))) / 1e3,
            'mae_kw': float(np.mean(np.abs(resid))) / 1e3,
            'bias_kw': float(np.mean(resid)) / 1e3,
            'r2': 1.0 - float(np.sum(resid ** 2)) / ss_tot if ss_tot > 0 else None,
            'paired_samples': int(ok.sum())}


def energy_to_go_block(result: ReplayResult) -> dict[str, Any] | None:
    """CONTRACT ``energy_to_go`` block, None without a route or measured power."""
    if not result.has_power or len(result.etg_t_s) == 0:
        return None
    total = result.live.estimator.measured.net_j
    if total == 0.0:
        return None
    actual = total - result.etg_measured_net_so_far_j
    err = result.etg_predicted_j - actual
    block: dict[str, Any] = {
        'mae_pct_of_trip': 100.0 * float(np.mean(np.abs(err))) / abs(total),
        'start_error_pct': 100.0 * float(err[0]) / abs(total),
        'max_abs_error_pct': 100.0 * float(np.max(np.abs(err))) / abs(total),
        'samples': int(len(err))}
    block.update(band_block(actual, result.etg_lower_j, result.etg_upper_j, total))
    live = result.live
    block['profile'] = ('planned' if live.predictor is None or live.predictor.learned is None
                        else 'learned')
    block['class'] = live.class_name
    return block


def band_block(actual_j: FloatArray, lower_j: FloatArray, upper_j: FloatArray,
               total_j: float) -> dict[str, Any]:
    """``band_coverage`` (share of points inside ``[lower, upper]``) and the mean band width.

    Args:
        actual_j: Measured remaining energy at each 1 Hz point [J].
        lower_j: Published lower bound at the same points [J].
        upper_j: Published upper bound [J].
        total_j: The trip's measured net energy [J] (the width is reported as a share of it).
    """
    if len(lower_j) != len(actual_j) or len(actual_j) == 0:
        return {'band_coverage': None, 'band_mean_width_pct_of_trip': None}
    inside = (actual_j >= lower_j) & (actual_j <= upper_j)
    return {'band_coverage': float(np.mean(inside)),
            'band_mean_width_pct_of_trip': 100.0 * float(np.mean(upper_j - lower_j))
            / abs(total_j)}


def operating_point_block(result: ReplayResult) -> dict[str, Any]:
    """Where the trip's motor operating points lie: loss-map extrapolation, torque limit.

    Shares of the moving samples (speed above 0.5 m/s) whose operating point lies outside the
    loss map's grid (the loss there is extrapolated, see ``core.powertrain``) and whose
    demanded driving torque exceeds the torque-limit curve (the measured speed then asks for
    more than the declared motor can give: a sign of a wrong mass, grade or limit).
    """
    model = result.live.estimator.model
    moving = result.speed_mps > 0.5
    n = int(moving.sum())
    if n == 0:
        return {'moving_samples': 0, 'loss_map_extrapolated_share': None,
                'torque_limit_exceeded_share': None}
    v = result.speed_mps[moving]
    force = model.tractive_force_n(v, result.accel_mps2[moving], result.grade[moving],
                                   result.rho_kg_m3[moving])
    omega, torque = model.motor_operating_point(v, force)
    limit = model.torque_limit_nm(omega)
    outside = (model.loss_map.outside(omega, np.maximum(torque, -limit))
               if model.loss_map is not None else None)
    return {'moving_samples': n,
            'loss_map_extrapolated_share': None if outside is None else float(outside.mean()),
            'torque_limit_exceeded_share': float(np.mean(torque > limit))}


def score(result: ReplayResult, bag: str) -> dict[str, Any]:
    """The CONTRACT section 5 replay report for a result."""
    est = result.live.estimator
    return {
        'bag': bag,
        'duration_s': result.duration_s,
        'distance_m': est.distance_m,
        'samples': int(len(result.t_s)),
        'energy': energy_block(result),
        'power': power_block(result),
        'energy_to_go': energy_to_go_block(result),
        'rejected_samples': int(est.counters.rejected),
        'rejected': {'velocity': est.counters.velocity_rejected,
                     'dc_power': est.counters.power_rejected,
                     'weather': est.counters.weather_rejected,
                     'gaps': est.counters.gaps},
        'weather_source': est.weather_source,
        'operating_points': operating_point_block(result),
        'notes': list(result.notes),
    }
