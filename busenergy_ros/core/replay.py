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
- energy: discharged and regenerated (positive magnitude) energy, measured and predicted, on
  one basis: the prediction intervals the measured power covers (the estimator's gap rule:
  a logger gap in either stream is left out of both, see ``core.estimator``);
  ``error_pct = 100 (predicted - measured) / measured``; net likewise. ``compared_s`` is the
  time compared, ``excluded_s`` the rest of the trip's span; ``all_time`` holds each stream's
  totals over all of its own time.
- power: residual ``measured - predicted`` at each prediction's own time ``t_model_s`` (the
  filter's window centre, plus ``estimator.power_lag_s``), against the measured power sample
  nearest to it (at most :data:`POWER_PAIRING_S` away); RMSE, MAE [kW] and R^2;
  ``filter_lag_s`` is the median delay of the prediction behind its newest speed sample.
- energy_to_go: at 1 Hz, predicted energy to the end of the route vs the measured net energy
  from then to the end of the trip; mean absolute error as a percentage of the trip's
  measured net energy; ``band_coverage`` = share of those points whose measured remaining
  energy lies inside the published ``[lower, upper]`` band, and the band's mean width.
"""
from __future__ import annotations

import bisect
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from busenergy_ros.core.constants import J_PER_KWH, POWER_PAIRING_S
from busenergy_ros.core.estimator import SampleResult, accept_speed_samples, nearest_samples
from busenergy_ros.core.live import LiveEstimator
from busenergy_ros.core.model import STANDSTILL_SPEED_MPS, VehicleModel
from busenergy_ros.core.plausibility import (MAX_POWER_LAG_S, STAMP_OFFSET_S, STAMP_STEP_S,
                                            STANDSTILL_REGEN_MIN_S, StampClock, lag_check,
                                            median, route_note, route_stop_match,
                                            speed_sign_check, speed_unit, speed_unit_scale,
                                            speed_sources, split_checks, stamp_clock,
                                            standstill_positions,
                                            standstill_regen, standstill_regen_note)
from busenergy_ros.core.sampling import MIN_INTERVALS, WindowFit, window_fit
from busenergy_ros.core.settings import Settings
from busenergy_ros.core.route import Route

FloatArray = npt.NDArray[np.float64]

ENERGY_TO_GO_PERIOD_S = 1.0
NOISE_MIN_DIFFERENCES = 30     # standstill differences needed for the power noise estimate
NOISE_MAX_SPACING_S = 0.5      # two samples further apart are not a noise difference
NOISE_MEDIAN_SAMPLES = 31      # running median (3 s at 10 Hz): the true power near each sample
MAD_TO_STD = 1.4826            # std of a Gaussian per median absolute deviation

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
    sample_t_s: FloatArray = field(default_factory=lambda: np.empty(0))  # speed sample times
    power_w: FloatArray = field(default_factory=lambda: np.empty(0))  # at power_t_s
    # Every velocity sample of the trip as read (stamps and speeds), for the speed checks.
    velocity_raw_t_s: FloatArray = field(default_factory=lambda: np.empty(0))
    velocity_raw_mps: FloatArray = field(default_factory=lambda: np.empty(0))
    # Their log times (empty when the trip has none), for the stamps' clock check.
    velocity_raw_log_t_s: FloatArray = field(default_factory=lambda: np.empty(0))
    # The filter's own power (order estimator.filter_polynomial_order; predicted_w is the
    # published one, whose slope order may be chosen from the data): the input checks use it.
    filter_power_w: FloatArray = field(default_factory=lambda: np.empty(0))
    _raw_accepted: npt.NDArray[np.bool_] | None = field(default=None, init=False, repr=False,
                                                        compare=False)
    # stamp_clock()'s answer once computed (a 1-tuple: the answer itself may be None).
    _stamp_clock: tuple[StampClock | None] | None = field(default=None, init=False, repr=False,
                                                          compare=False)

    def raw_accepted(self) -> npt.NDArray[np.bool_]:
        """Which of the raw velocity samples the estimator's acceptance keeps (the speed and
        the route checks both need it; computed once)."""
        if self._raw_accepted is None:
            self._raw_accepted = accept_speed_samples(self.velocity_raw_t_s,
                                                      self.velocity_raw_mps,
                                                      self.live.estimator.settings)
        return self._raw_accepted

    def stamp_clock(self) -> StampClock | None:
        """How the velocity's header stamps run against their log times (None without log
        times, :func:`~busenergy_ros.core.plausibility.stamp_clock`; the power and the speed
        checks both need it: computed once)."""
        if self._stamp_clock is None:
            self._stamp_clock = (stamp_clock(self.velocity_raw_t_s, self.velocity_raw_log_t_s),)
        return self._stamp_clock[0]

    @property
    def duration_s(self) -> float:
        """Span of the accepted speed samples [s]."""
        t = self.sample_t_s if len(self.sample_t_s) == len(self.t_s) else self.t_s
        return float(t[-1] - t[0]) if len(t) > 1 else 0.0


def _velocity_log_t_s(trip: TripSignals) -> FloatArray:
    log_t = getattr(trip, 'velocity_log_t_s', None)
    if log_t is None or len(log_t) != len(trip.velocity_t_s):
        return np.empty(0)
    return np.asarray(log_t, dtype=np.float64)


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


def run_replay(trip: TripSignals, settings: Settings,
               route: Route | None = None, *,
               adaptation: bool | None = None,
               progress: Callable[[float], None] | None = None,
               live: LiveEstimator | None = None,
               on_tick: Callable[[float], None] | None = None) -> ReplayResult:
    """Feed a trip through the node's estimator in time order (see module docstring).

    Args:
        trip: The trip's input signals.
        settings: The typed settings, loss map and route loaded
            (:func:`~busenergy_ros.core.settings.load_settings`, the node's
            :func:`~busenergy_ros.core.settings.settings_from_values`).
        route: Route to use instead of the settings' one.
        adaptation: Force online adaptation on/off (None: ``adaptation.enabled``).
        progress: Called with the fraction done, about 100 times.
        live: An already configured estimator to use (e.g. with learned effects).
        on_tick: Called with the trip time [s] at each 1 Hz energy-to-go point, after the
            table was brought up to date (``replay --output-bag`` records the node's 1 Hz
            outputs there).
    """
    if live is None:
        live = LiveEstimator(settings, route, adaptation=adaptation)
    # Sample times are relative to the bag start: the time of day (driving class) needs it.
    live.clock_offset_s = float(getattr(trip, 't0_ns', 0) or 0) * 1e-9
    est = live.estimator
    kinds, index, times = merged_order(trip)
    velocity = trip.velocity_mps.tolist()
    log_t = getattr(trip, 'velocity_log_t_s', None)
    # The receiver's clock for the future-stamp check: the log time (when the recorder got it).
    velocity_log = (log_t.tolist() if log_t is not None and len(log_t) == len(velocity)
                    else None)
    power = trip.power_w.tolist()
    weather = [trip.temperature_c.tolist(), trip.pressure_pa.tolist(),
               trip.humidity_rel.tolist()]
    handlers = [live.on_temperature, live.on_pressure, live.on_humidity]
    # One list per recorded series; cleared when the trip resets (time went backwards), so the
    # series and the estimator's totals always cover the same pass.
    names = ('ts', 't', 'pred', 'filt', 'pos', 'spd', 'acc', 'grd', 'rho', 'cum_pd', 'cum_pr',
             'pw_t', 'pw_v', 'cum_md', 'cum_mr', 'etg_t', 'etg_pred', 'etg_meas', 'etg_lo',
             'etg_hi')
    col: dict[str, list[float]] = {name: [] for name in names}
    state = {'resets': live.resets, 'next_etg': -math.inf}

    def record(kind: str, t: float, value: float, res: SampleResult | None) -> None:
        if live.resets != state['resets']:  # a new pass starts with this sample
            state['resets'] = live.resets
            state['next_etg'] = -math.inf
            for values in col.values():
                values.clear()
        if res is not None:
            col['ts'].append(res.t_s)
            col['t'].append(res.t_model_s)
            col['pred'].append(res.predicted_power_w)
            col['filt'].append(res.filter_power_w)
            col['pos'].append(res.position_m)
            col['spd'].append(res.speed_mps)
            col['acc'].append(res.accel_mps2)
            col['grd'].append(res.grade)
            col['rho'].append(est.rho_kg_m3)
            col['cum_pd'].append(est.predicted.discharged_j)
            col['cum_pr'].append(est.predicted.regenerated_j)
            if t >= state['next_etg']:
                live.maybe_recompute(t)
                etg = live.energy_to_go_j()
                if etg is not None:
                    band = live.energy_to_go_band_j()
                    col['etg_t'].append(t)
                    col['etg_pred'].append(etg)
                    col['etg_meas'].append(est.measured.net_j)
                    col['etg_lo'].append(etg if band is None else band[0])
                    col['etg_hi'].append(etg if band is None else band[1])
                state['next_etg'] = t + ENERGY_TO_GO_PERIOD_S
                if on_tick is not None:
                    on_tick(t)
        elif kind == 'dc_power':
            col['pw_t'].append(t)
            col['pw_v'].append(value)
            col['cum_md'].append(est.measured.discharged_j)
            col['cum_mr'].append(est.measured.regenerated_j)

    live.sample_listener = record
    n = len(kinds)
    step = max(1, n // 100)
    kinds_l, index_l, times_l = kinds.tolist(), index.tolist(), times.tolist()
    try:
        for k in range(n):
            if progress is not None and k % step == 0:
                progress(k / n)
            kind, i, t = kinds_l[k], index_l[k], times_l[k]
            if kind == _VELOCITY:
                live.on_velocity(t, velocity[i],
                                 now_s=velocity_log[i] if velocity_log is not None else None)
            elif kind == _POWER:
                live.on_power(t, power[i])
            else:
                handlers[kind](t, weather[kind][i])
    finally:
        live.sample_listener = None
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
                        has_power, notes, etg_lower_j=a['etg_lo'], etg_upper_j=a['etg_hi'],
                        sample_t_s=a['ts'], power_w=a['pw_v'],
                        velocity_raw_t_s=np.asarray(trip.velocity_t_s, dtype=np.float64),
                        velocity_raw_mps=np.asarray(trip.velocity_mps, dtype=np.float64),
                        velocity_raw_log_t_s=_velocity_log_t_s(trip),
                        filter_power_w=a['filt'])


def _pct(predicted: float, measured: float) -> float | None:
    return None if measured == 0.0 else 100.0 * (predicted - measured) / measured


def energy_block(result: ReplayResult) -> dict[str, Any]:
    """CONTRACT ``energy`` block [kWh, %] on the common basis (see module docstring).

    Without a power topic the measured values and errors are None and the predicted values
    cover all predicted time.
    """
    est = result.live.estimator
    # The noise-bias correction (EnergyTotals.add_corrected) is unbiased over a trip, but a few
    # samples can sum below zero; an energy in one direction is never negative, so the report
    # floors each at 0 (the running totals stay as they are: the correction keeps working).
    all_pd = max(est.predicted.discharged_j, 0.0)
    all_pr = max(est.predicted.regenerated_j, 0.0)
    all_time: dict[str, Any] = {
        'predicted_discharged_kwh': all_pd / J_PER_KWH,
        'predicted_regenerated_kwh': all_pr / J_PER_KWH,
        'predicted_s': est.predicted_s,
    }
    if result.has_power:
        pd = max(est.compared_predicted.discharged_j, 0.0)
        pr = max(est.compared_predicted.regenerated_j, 0.0)
        md, mr = est.compared_measured.discharged_j, est.compared_measured.regenerated_j
        block: dict[str, Any] = {
            'predicted_discharged_kwh': pd / J_PER_KWH,
            'predicted_regenerated_kwh': pr / J_PER_KWH,
            'predicted_net_kwh': (pd - pr) / J_PER_KWH,
            'measured_discharged_kwh': md / J_PER_KWH,
            'measured_regenerated_kwh': mr / J_PER_KWH,
            'measured_net_kwh': (md - mr) / J_PER_KWH,
            'discharged_error_pct': _pct(pd, md),
            'regenerated_error_pct': _pct(pr, mr),
            'net_error_pct': _pct(pd - pr, md - mr),
            'basis': 'prediction intervals covered by measured power (gaps > '
                     f'{est.settings.max_gap_s:g} s in either stream left out of both)',
            'compared_s': est.compared_s,
            'excluded_s': max(result.duration_s - est.compared_s, 0.0),
        }
        all_time.update({
            'measured_discharged_kwh': est.measured.discharged_j / J_PER_KWH,
            'measured_regenerated_kwh': est.measured.regenerated_j / J_PER_KWH,
        })
    else:
        block = {
            'predicted_discharged_kwh': all_pd / J_PER_KWH,
            'predicted_regenerated_kwh': all_pr / J_PER_KWH,
            'predicted_net_kwh': (all_pd - all_pr) / J_PER_KWH,
            'basis': 'all predicted time (no measured power)',
            'compared_s': 0.0,
            'excluded_s': result.duration_s,
        }
        block.update({k: None for k in ('measured_discharged_kwh', 'measured_regenerated_kwh',
                                        'measured_net_kwh', 'discharged_error_pct',
                                        'regenerated_error_pct', 'net_error_pct')})
    block['all_time'] = all_time
    if result.has_power:
        block['measured_noise'] = measured_noise_block(result, block)
    return block


def _standstill_noise_std_w(t_s: FloatArray, p_w: FloatArray, still: npt.NDArray[np.bool_]
                            ) -> tuple[float | None, int]:
    """Noise std [W] of the measured power from its first differences at standstill.

    At standstill the true DC power is the aux load, nearly constant, so the difference of two
    consecutive samples is the noise's (std ``sqrt(2) sigma``); the median absolute deviation
    keeps an aux step or a door cycle from counting. None below
    :data:`NOISE_MIN_DIFFERENCES` usable differences.
    """
    pair = still[1:] & still[:-1] & (np.diff(t_s) <= NOISE_MAX_SPACING_S)
    d = np.diff(p_w)[pair]
    if d.size < NOISE_MIN_DIFFERENCES:
        return None, int(d.size)
    mad = median(np.abs(d - median(d)))
    return MAD_TO_STD * mad / math.sqrt(2.0), int(d.size)


def _rectified_noise_w(mu_w: FloatArray, sigma_w: float) -> FloatArray:
    """``E[max(P + n, 0)] - max(P, 0)`` for Gaussian noise ``n`` of std ``sigma_w`` [W].

    ``sigma h(|P| / sigma)`` with ``h(z) = phi(z) - z Phi(-z)`` (0.399 sigma at ``P = 0``, below
    1e-6 sigma beyond 5 sigma); the same for ``max(-P - n, 0)``. ``Phi(-z) = erfc(z / sqrt 2) / 2``
    by Abramowitz & Stegun 7.1.26 (absolute error below 1.5e-7, i.e. h within 1e-6; numpy has
    no erfc and scipy stays off this path), vectorised over the samples within 6 sigma.
    """
    out = np.zeros_like(mu_w)
    z = np.abs(mu_w) / sigma_w
    near = np.flatnonzero(z < 6.0)
    zk = z[near]
    x = zk / math.sqrt(2.0)
    t = 1.0 / (1.0 + 0.3275911 * x)
    poly = t * (0.254829592 + t * (-0.284496736 + t * (1.421413741
                                                        + t * (-1.453152027
                                                               + t * 1.061405429))))
    gauss = np.exp(-x * x)  # = exp(-z^2 / 2)
    out[near] = sigma_w * (gauss / math.sqrt(2.0 * math.pi) - zk * 0.5 * poly * gauss)
    return out


def measured_noise_block(result: ReplayResult, energy: dict[str, Any]) -> dict[str, Any]:
    """How much of the measured discharged and regenerated energy is the sensor's noise.

    Splitting a noisy power into ``max(P, 0)`` and ``max(-P, 0)`` adds energy to *both*
    directions wherever the true power is near zero (at standstill with a small aux load, at
    every change between driving and braking): ``sigma h(|P| / sigma)`` per sample and
    direction (:func:`_rectified_noise_w`), the net unchanged. The noise std comes from the
    measured power at standstill (:func:`_standstill_noise_std_w`, the filtered speed 0 at both
    samples); the true power near each sample from a centred running median of
    :data:`NOISE_MEDIAN_SAMPLES` measured samples, at a standstill of at least that many samples
    the median of the whole stop. The correction is summed as the measured energy is (each
    sample held back to the previous one, gaps over ``max_gap_s`` left out) and scaled to the
    compared time; ``*_error_pct`` are the errors against the corrected measured energies.
    None values with a ``note`` when the trip has too little standstill.
    """
    est = result.live.estimator
    t = np.asarray(result.power_t_s, dtype=np.float64)
    none: dict[str, Any] = {'power_noise_std_w': None, 'standstill_differences': 0,
                            'rectified_kwh_each_direction': None,
                            'measured_discharged_kwh': None, 'measured_regenerated_kwh': None,
                            'discharged_error_pct': None, 'regenerated_error_pct': None,
                            'net_error_pct': energy['net_error_pct']}
    if len(t) < NOISE_MEDIAN_SAMPLES or len(result.t_s) < 2:
        return {**none, 'note': 'too few measured power samples'}
    e_d = np.diff(np.asarray(result.cum_meas_discharged_j, dtype=np.float64), prepend=0.0)
    e_r = np.diff(np.asarray(result.cum_meas_regenerated_j, dtype=np.float64), prepend=0.0)
    dt = np.diff(t, prepend=t[0])
    held = (dt > 0.0) & (dt <= est.settings.max_gap_s)
    p = np.zeros_like(t)
    np.divide(e_d - e_r, dt, out=p, where=held)
    # Samples without a hold (first, gaps, equal times) carry no energy; give them the
    # neighbour's value so the running median and the differences do not see a false zero.
    if not held.all():
        idx = np.where(held, np.arange(len(t)), 0)
        np.maximum.accumulate(idx, out=idx)
        p = p[idx]
    speed = np.interp(t, result.t_s, result.speed_mps)
    still = speed < STANDSTILL_SPEED_MPS
    sigma, n_diff = _standstill_noise_std_w(t, p, still)
    none['standstill_differences'] = n_diff
    if sigma is None:
        return {**none, 'note': f'noise not estimated: {n_diff} standstill differences '
                                f'(at least {NOISE_MIN_DIFFERENCES} needed)'}
    if sigma <= 0.0:  # e.g. a coarsely quantised sensor and a constant aux load
        return {**none, 'note': f'no noise seen: the measured power does not vary at standstill '
                                f'({n_diff} differences); no correction'}
    # At standstill the true power is the aux load for the whole stop: the median of the stop
    # is a far less noisy proxy than 31 samples (a proxy's own spread lowers h's mean: by ~20 %
    # at standstill with a 31-sample median). Elsewhere a centred running median.
    mu = np.empty_like(p)
    rest = np.ones(len(p), dtype=bool)
    edges = np.flatnonzero(np.diff(np.concatenate(([0], still.view(np.int8), [0]))))
    for a, b in zip(edges[::2].tolist(), edges[1::2].tolist(), strict=True):
        if b - a >= NOISE_MEDIAN_SAMPLES:
            mu[a:b] = median(p[a:b])
            rest[a:b] = False
    half = NOISE_MEDIAN_SAMPLES // 2
    windows = np.lib.stride_tricks.sliding_window_view(np.pad(p, half, mode='edge'),
                                                       NOISE_MEDIAN_SAMPLES)
    mu[rest] = median_rows(windows[rest])
    rect = _rectified_noise_w(mu, sigma)
    rect_all_j = float(np.sum(rect[held] * dt[held]))
    covered_s = float(np.sum(dt[held]))
    rect_j = rect_all_j * min(1.0, est.compared_s / covered_s) if covered_s > 0.0 else 0.0
    pd = est.compared_predicted.discharged_j
    pr = est.compared_predicted.regenerated_j
    md = est.compared_measured.discharged_j - rect_j
    mr = est.compared_measured.regenerated_j - rect_j
    return {'power_noise_std_w': sigma, 'standstill_differences': n_diff,
            'rectified_kwh_each_direction': rect_j / J_PER_KWH,
            'measured_discharged_kwh': md / J_PER_KWH,
            'measured_regenerated_kwh': mr / J_PER_KWH,
            'discharged_error_pct': _pct(pd, md), 'regenerated_error_pct': _pct(pr, mr),
            'net_error_pct': energy['net_error_pct'],
            'note': 'measured energies less the rectified sensor noise (net unchanged)'}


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
            'paired_samples': int(ok.sum()),
            'filter_lag_s': filter_lag_s(result),
            'power_lag_s': result.live.estimator.settings.power_lag_s,
            **power_order_block(result)}


def power_order_block(result: ReplayResult) -> dict[str, Any]:
    """The published power's slope order at the trip end (``estimator.power_order_selection``)
    and each candidate's RMSE over the selection's pairs (moving samples only) [kW]."""
    selector = result.live.estimator.power_order_selector
    return {'slope_order': selector.order, 'slope_order_pairs': selector.pairs,
            'slope_order_rmse_moving_kw': selector.rmse_kw()}


def filter_lag_s(result: ReplayResult) -> float:
    """Median delay [s] of the predictions behind their newest speed sample (the filter's)."""
    if len(result.sample_t_s) != len(result.t_s) or len(result.t_s) == 0:
        return 0.0
    lag = result.live.estimator.settings.power_lag_s
    return median(result.sample_t_s - (result.t_s - lag))


def median_rows(x: FloatArray) -> FloatArray:
    """``np.median(x, axis=1)`` of a 2-D array, the same numbers (without ``numpy.ma``)."""
    n = x.shape[1]
    if n == 0 or np.isnan(x).any():
        out: FloatArray = np.median(x, axis=1)
        return out
    half = n // 2
    if n % 2:
        odd: FloatArray = np.partition(x, half, axis=1)[:, half]
        return odd
    part = np.partition(x, (half - 1, half), axis=1)
    even: FloatArray = (part[:, half - 1] + part[:, half]) / 2.0
    return even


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


def sampling_fit(result: ReplayResult) -> WindowFit | None:
    """Do the estimator's windows fit the rates the trip's velocity and DC power came at
    (:mod:`busenergy_ros.core.sampling`)? None with fewer than
    :data:`~busenergy_ros.core.sampling.MIN_INTERVALS` positive intervals between the speed
    samples that were predicted; the power is checked from as many accepted samples."""
    dt = np.diff(result.sample_t_s)
    dt = dt[dt > 0.0]
    if len(dt) < MIN_INTERVALS:
        return None
    dtp = np.diff(result.power_t_s)
    dtp = dtp[dtp > 0.0]
    s = result.live.estimator.settings
    return window_fit(median(dt), s.filter_window_samples, s.polynomial_order,
                      s.window_samples, s.max_gap_s,
                      median(dtp) if len(dtp) >= MIN_INTERVALS else None)


#: The velocity and dc_power time spans overlapping less than this share of the velocity's
#: get a note (a clock offset between the loggers).
MIN_OVERLAP_SHARE = 0.5


def power_checks(result: ReplayResult) -> tuple[dict[str, Any] | None, list[str]]:
    """The report's ``power_checks`` block and its notes: is the measured power in W, with
    the CONTRACT's sign, and stamped in time with the speed
    (:mod:`busenergy_ros.core.plausibility`)? None without measured power."""
    if not result.has_power:
        return None, []
    est = result.live.estimator
    zeros = float(np.mean(result.power_w == 0.0)) if len(result.power_w) else 0.0
    energy = split_checks(est.compared_predicted, est.compared_measured, zeros)
    md, mr = est.compared_measured.discharged_j, est.compared_measured.regenerated_j
    lag = lag_check(result.t_s, result.filter_power_w, result.power_t_s, result.power_w)
    notes = [] if energy is None else list(energy.problems)
    unit = None
    if energy is not None:
        model, n = result.live.model, len(result.t_s)
        grade, rho = result.grade[:n], result.rho_kg_m3[:n]
        unit = speed_unit(energy, lambda per_mps: speed_unit_scale(
            lambda v, a: model.power_w(v, a, grade, rho), result.t_s, result.speed_mps[:n],
            result.accel_mps2[:n], per_mps, est.settings.max_gap_s, result.power_t_s, md, mr))
        if unit is not None:
            notes = [unit.note(energy.scale)]
    # A lag means something only for a power with the right sign and unit.
    lag_counts = lag is not None and lag.significant and not notes
    clock = result.stamp_clock()
    if lag is not None and lag_counts:
        configured = est.settings.power_lag_s
        when = 'later' if lag.lag_s > 0.0 else 'earlier'
        total = configured + lag.lag_s
        fix = (f'set estimator.power_lag_s {total:g}' if abs(total) <= MAX_POWER_LAG_S else
               f'correct the dc_power clock (estimator.power_lag_s covers '
               f'+-{MAX_POWER_LAG_S:g} s)')
        if (clock is not None and not clock.steps and abs(clock.offset_s) >= STAMP_OFFSET_S
                and abs(lag.lag_s + clock.offset_s) < STAMP_STEP_S):
            # The velocity's own stamps are that far off their log times (the recorder's
            # clock, which stamps the power too): the speed sensor's clock is the one off.
            side = 'behind' if clock.offset_s < 0.0 else 'ahead of'
            fix = (f'the velocity header stamps are {abs(clock.offset_s):.3g} s {side} their '
                   'log times (the recorder\'s clock, which also times dc_power): correct the '
                   'velocity sensor\'s clock' + (f' or set estimator.power_lag_s {total:g}'
                                                 if abs(total) <= MAX_POWER_LAG_S else ''))
        rmse = (f'RMSE {lag.rmse_kw:.1f} -> {lag.rmse_at_lag_kw:.1f} kW'
                if math.isfinite(lag.rmse_kw) else
                f'RMSE {lag.rmse_at_lag_kw:.1f} kW there, no overlap without it')
        notes.append(f'measured dc_power fits the prediction best paired {abs(lag.lag_s):.2f} s '
                     f'{when} ({rmse}): a logger or clock delay? {fix}')
    if len(result.power_t_s) > 1 and len(result.t_s) > 1:
        tv0, tv1 = float(result.t_s[0]), float(result.t_s[-1])
        tp0, tp1 = float(result.power_t_s[0]), float(result.power_t_s[-1])
        overlap = max(min(tv1, tp1) - max(tv0, tp0), 0.0)
        if overlap < MIN_OVERLAP_SHARE * (tv1 - tv0):
            # Both ends shifted alike: one clock is off; otherwise the power stopped early or
            # started late (the HV system off while the speed kept coming).
            shift = tp0 - tv0
            alike = abs(shift - (tp1 - tv1)) <= max(60.0, 0.1 * (tv1 - tv0))
            why = (f'clocks {shift:+.0f} s apart?' if alike else
                   'dc_power covers only part of the trip;')
            notes.append(f'velocity and dc_power overlap for {overlap:.0f} of {tv1 - tv0:.0f} s '
                         f'(velocity {tv0:.0f}..{tv1:.0f} s, dc_power {tp0:.0f}..{tp1:.0f} s):'
                         f' {why} only the overlap is compared')
        elif overlap < MIN_OVERLAP_SHARE * (tp1 - tp0):
            # The mirror case: the speed stopped early or started late (its logger or sensor
            # failed) while the power kept coming; the report's duration is the speed's.
            why = 'velocity covers only part of the trip'
            rejected = est.counters.velocity_rejected
            if clock is not None and clock.steps and rejected:
                t_step, delta = clock.steps[0]
                why += (f' ({rejected} samples rejected: its header stamps step {delta:+.4g} s '
                        f'against their log times at {t_step:.0f} s)')
            notes.append(f'velocity and dc_power overlap for {overlap:.0f} of {tp1 - tp0:.0f} s '
                         f'of dc_power (velocity {tv0:.0f}..{tv1:.0f} s, dc_power '
                         f'{tp0:.0f}..{tp1:.0f} s): {why}; only the overlap is compared')
    block = {
        'energy_scale': None if energy is None else energy.scale,
        'sign_inverted': None if energy is None else energy.sign_inverted,
        # The power's unit prefix alone, or the one found with the speed's unit.
        'unit_hint': (None if energy is None else
                      energy.unit_hint if unit is None else unit.power_unit),
        'regen_missing': None if energy is None else energy.regen_missing,
        'speed_unit_hint': None if unit is None else unit.unit,
        'energy_scale_in_speed_unit': None if unit is None else unit.scale,
        'best_lag_s': None if lag is None else lag.lag_s,
        'rmse_at_best_lag_kw': None if lag is None else lag.rmse_at_lag_kw,
        'lag_significant': None if lag is None else lag_counts,
    }
    return block, notes


def speed_checks(result: ReplayResult, power_notes: list[str]
                 ) -> tuple[dict[str, Any], list[str]]:
    """The report's ``speed_checks`` block and its notes: a velocity logged with the sign
    inverted, header stamps that step against their log times (a clock step of the speed
    sensor, :func:`~busenergy_ros.core.plausibility.stamp_clock`), two sources interleaved on
    the topic (:func:`~busenergy_ros.core.plausibility.speed_sources`), a measured power that
    regenerates while the speed reads standstill
    (:func:`~busenergy_ros.core.plausibility.standstill_regen`; its note only when the power
    checks found nothing, whose causes -- a clock offset, a sign -- come first)."""
    settings = result.live.estimator.settings
    t, v = result.velocity_raw_t_s, result.velocity_raw_mps
    n_negative, sign_note = speed_sign_check(t, v, settings.negative_speed_tolerance_mps)
    inverted = sign_note is not None
    notes = [sign_note] if sign_note is not None else []
    clock = result.stamp_clock()
    clock_note = None if clock is None else clock.note()
    if clock_note is not None:
        notes.append(clock_note)
    accepted = result.raw_accepted()
    sources = speed_sources(t[accepted], v[accepted])  # None for too few samples
    sources_note = None if sources is None or inverted else sources.note()
    if sources_note is not None:
        notes.append(sources_note)
    regen_s: float | None = None
    regen_j: float | None = None
    if result.has_power and len(t):
        regen_s, regen_j = standstill_regen(t[accepted], v[accepted], result.power_t_s,
                                            result.power_w, settings.max_gap_s)
        if regen_s >= STANDSTILL_REGEN_MIN_S and not power_notes and not inverted:
            notes.append(standstill_regen_note(regen_s, regen_j))
    block = {'negative_samples': n_negative, 'sign_inverted': inverted,
             'stamp_offset_s': None if clock is None else clock.offset_s,
             'stamp_steps': None if clock is None else len(clock.steps),
             'two_sources': None if sources is None else sources.two_sources,
             'scatter_mps': None if sources is None else sources.scatter_mps,
             'stream_scatter_mps': None if sources is None else sources.stream_scatter_mps,
             'standstill_regen_s': regen_s,
             'standstill_regen_kwh': None if regen_j is None else regen_j / J_PER_KWH}
    return block, notes


def route_checks(result: ReplayResult, input_notes: list[str] | None = None
                 ) -> tuple[dict[str, Any] | None, list[str]]:
    """The report's ``route_checks`` block and its notes: did the bus stand at the route's
    declared stops, or at the stops counted from the route's end (the route of the other
    direction)? None without a route (:func:`~busenergy_ros.core.plausibility.route_note`).
    And did the position along the route pass its end (:func:`route_end_note`)? No notes
    (``fits`` stays true) when ``input_notes`` already name a fault of the speed or the power,
    which comes first (a speed in km/h puts every standstill elsewhere and the route's end
    at a third of the trip)."""
    route = result.live.route
    if route is None or not len(result.velocity_raw_t_s):
        return None, []
    settings = result.live.estimator.settings
    t, v = result.velocity_raw_t_s, result.velocity_raw_mps
    accepted = result.raw_accepted()
    stood, distance = standstill_positions(t[accepted], v[accepted], settings.max_gap_s,
                                           route.length_m)
    inner, hits, hits_reversed = route_stop_match(route.stops[0], route.length_m, stood)
    note = None if input_notes else route_note(inner, hits, hits_reversed, distance,
                                                route.length_m)
    past = np.flatnonzero(result.position_m > route.end_limit_m)
    beyond_at = float(result.t_s[past[0]]) if len(past) and not input_notes else None
    block = {'declared_stops': inner, 'stood_at_declared_stops': hits,
             'stood_at_reversed_stops': hits_reversed, 'fits': note is None,
             'max_position_m': (float(np.max(result.position_m)) if len(result.position_m)
                                else None),
             'beyond_route_end_at_s': beyond_at}
    notes = [] if note is None else [note]
    if beyond_at is not None:
        notes.append(route_end_note(result, route, beyond_at))
    return block, notes


def route_end_note(result: ReplayResult, route: Route, beyond_at_s: float) -> str:
    """The note for a position along the route past its end (:attr:`Route.end_limit_m`) from
    ``beyond_at_s`` on: the node's WARN in its diagnostics (``energy to go``), and what it
    means for the report's figures. Energy to go is the prediction to the *route's* end against
    the measured energy to the end of the *bag*: with several trips in one bag (a service day
    never reset) or the wrong route, it is compared with energy the route does not hold (on ten
    laps of the SYNTHETIC reference route read as one: 49 % of the trip, band coverage 0)."""
    etg_t = result.etg_t_s
    share = (f' ({100.0 * float(np.mean(etg_t >= beyond_at_s)):.0f} % of its 1 Hz points)'
             if len(etg_t) else '')
    return (f'position beyond the route end (wrong route or the trip was not reset): it passes '
            f'the route\'s {route.length_m / 1e3:.3g} km at {beyond_at_s:.0f} s and reaches '
            f'{float(np.max(result.position_m)) / 1e3:.4g} km (several trips in one bag?); '
            f'energy to go is not meaningful past the route end{share}')


def score(result: ReplayResult, bag: str) -> dict[str, Any]:
    """The CONTRACT section 5 replay report for a result."""
    est = result.live.estimator
    fit = sampling_fit(result)
    notes = list(result.notes)
    note = fit.note() if fit is not None else None
    if note is not None:
        notes.append(note)
    checks, check_notes = power_checks(result)
    notes += check_notes
    speed, speed_notes = speed_checks(result, check_notes)
    notes += speed_notes
    route_block, route_notes = route_checks(result, check_notes + speed_notes)
    notes += route_notes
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
        'sampling': fit.block() if fit is not None else None,
        'power_checks': checks,
        'speed_checks': speed,
        'route_checks': route_block,
        'notes': notes,
    }


# ---- the vectorised replay path ----------------------------------------------------------------
def _stream_positions(kinds: npt.NDArray[np.int8], index: npt.NDArray[np.intp], kind: int
                      ) -> tuple[npt.NDArray[np.intp], npt.NDArray[np.intp]]:
    """Indices (into the stream) and merged positions of one stream's samples, merged order."""
    pos = np.flatnonzero(kinds == kind)
    return index[pos], pos


def _prior_max(t: FloatArray, ok: npt.NDArray[np.bool_]) -> FloatArray:
    """Running maximum of ``t`` over the earlier samples where ``ok`` (-inf before any)."""
    vals = np.where(ok, t, -np.inf)
    return np.concatenate(([-np.inf], np.maximum.accumulate(vals)[:-1])) if len(t) else vals


def _weather_held(kinds: npt.NDArray[np.int8], index: npt.NDArray[np.intp], kind: int,
                  values: FloatArray, bounds: tuple[float, float], q_velocity: npt.NDArray[
                      np.intp]) -> tuple[FloatArray, FloatArray, int]:
    """Latest accepted weather value before each velocity merged position (NaN: none yet)."""
    idx, pos = _stream_positions(kinds, index, kind)
    v = values[idx]
    with np.errstate(invalid='ignore'):
        ok = np.isfinite(v) & (v >= bounds[0]) & (v <= bounds[1])
    pos_ok, v_ok = pos[ok], v[ok]
    j = np.searchsorted(pos_ok, q_velocity) - 1
    held = np.where(j >= 0, v_ok[np.maximum(j, 0)] if len(v_ok) else np.nan, np.nan)
    last = v_ok[-1] if len(v_ok) else np.nan
    return held, np.asarray([last]), int((~ok).sum())


def _power_at_vectorized(t_query: FloatArray, n_received: npt.NDArray[np.intp],
                         tp: FloatArray, pw: FloatArray) -> FloatArray:
    """Twin of ``LiveEstimator._power_at`` for many queries (NaN where it gives None).

    ``n_received``: accepted power samples received before each query (the buffer holds the
    last :data:`~busenergy_ros.core.live.POWER_BUFFER` of them).
    """
    from busenergy_ros.core.live import POWER_BUFFER
    out = np.full(len(t_query), np.nan)
    if len(tp) == 0:
        return out
    lo = np.maximum(n_received - POWER_BUFFER, 0)
    j = np.minimum(np.searchsorted(tp, t_query, side='right') - 1, n_received - 1)
    has_before = (j >= lo) & (n_received > 0)
    after = np.where(has_before, j + 1, lo)
    has_after = after < n_received
    jc = np.clip(j, 0, len(tp) - 1)
    ac = np.clip(after, 0, len(tp) - 1)
    t0, p0, t1, p1 = tp[jc], pw[jc], tp[ac], pw[ac]
    both = has_before & has_after & (t1 - t0 <= 2.0 * POWER_PAIRING_S)
    with np.errstate(invalid='ignore', divide='ignore'):
        interp = p0 + (p1 - p0) * (t_query - t0) / (t1 - t0)
    d0 = np.where(has_before, np.abs(t0 - t_query), np.inf)
    d1 = np.where(has_after, np.abs(t1 - t_query), np.inf)
    near_before = has_before & (d0 <= POWER_PAIRING_S)
    near_after = has_after & (d1 <= POWER_PAIRING_S) & ~(near_before & ~(d1 < d0))
    out = np.where(near_after, p1, np.where(near_before, p0, np.nan))
    out = np.where(both, interp, out)
    return out


def _timeline_rules_apply(trip: TripSignals, v_idx: npt.NDArray[np.intp], t_v: FloatArray,
                          v_v: FloatArray, acc_v: npt.NDArray[np.bool_], max_future_s: float,
                          settings: Any) -> bool:
    """True if the streaming timeline rules could act on this trip (see core.live): a
    velocity stamp ahead of its log time by more than ``max_future_s``, or a valid velocity
    sample that does not continue the timeline (it would be weighed as an outlier or the start
    of a new timeline). Such trips are replayed by the streaming path, which owns those rules."""
    log_t = getattr(trip, 'velocity_log_t_s', None)
    if log_t is not None and len(log_t) == len(trip.velocity_t_s) and len(t_v):
        with np.errstate(invalid='ignore'):
            if np.any(t_v > np.asarray(log_t, dtype=np.float64)[v_idx] + max_future_s):
                return True
    with np.errstate(invalid='ignore'):
        valid = (np.isfinite(t_v) & np.isfinite(v_v)
                 & (v_v > -settings.negative_speed_tolerance_mps)
                 & (v_v <= settings.max_speed_mps))
    return bool(np.any(valid & ~acc_v))


def _batch_energy_to_go(live: LiveEstimator,
                        deferred: list[tuple[VehicleModel, tuple[VehicleModel, VehicleModel],
                                             float]],
                        table_of: npt.NDArray[np.intp], position_m: FloatArray,
                        n_power: npt.NDArray[np.intp], meas_cum_net_j: FloatArray
                        ) -> tuple[list[float], list[float], list[float], list[float]]:
    """The 1 Hz energy-to-go points of a declared route from deferred recomputes, at once.

    ``deferred``: the inputs of each recompute (``LiveEstimator.maybe_recompute(defer=...)``);
    per point: the recompute whose table it reads, the position and the accepted power samples
    so far. Returns the predicted energy to go, the measured net energy so far and the band, as
    ``LiveEstimator.energy_to_go_j`` / ``energy_to_go_band_j`` give them point by point (the
    same arithmetic, vectorised); the predictor is left with the last recompute's table.
    """
    from busenergy_ros.core.energy_to_go import (OBSERVED_MIN_PLANNED_J, energy_to_go_at_j,
                                                 first_grid_points, planned_band_tables_j,
                                                 planned_tables_j)
    predictor = live.predictor
    assert predictor is not None and live.route is not None
    if len(table_of) and table_of[0] < 0:  # a point before any recompute: not expected
        raise ValueError('batch energy to go: a point before the first recompute')
    models = [m for model, bands, _ in deferred for m in (model, *bands)]
    rhos = [rho for _, _, rho in deferred for _ in range(3)]
    # The band tables are read only from the first point after their recompute on; the point
    # table whole (its total, for the observed ratio).
    starts = np.flatnonzero(np.diff(table_of, prepend=-1))
    first = np.zeros((len(deferred), 3), dtype=np.intp)
    if len(starts) == len(deferred):  # every recompute is read (it is: at its own point)
        first[:, 1:] = np.minimum.reduceat(first_grid_points(predictor, position_m),
                                           starts)[:, None]
    try:
        tables = planned_tables_j(predictor, models, rhos, first.reshape(-1))
    except ValueError:  # models that differ in more than the adapted parameters
        tables = np.array([predictor.table_j(m, rho) for m, rho in zip(models, rhos,
                                                                       strict=True)])
    point, low, high = tables[0::3], tables[1::3], tables[2::3]
    lo_t, hi_t = planned_band_tables_j(point, low, high)
    e = energy_to_go_at_j(predictor, point, table_of, position_m)
    lo = energy_to_go_at_j(predictor, lo_t, table_of, position_m)
    hi = energy_to_go_at_j(predictor, hi_t, table_of, position_m)
    # LiveEstimator.observed_ratio, element by element.
    measured = np.where(n_power > 0, meas_cum_net_j[np.maximum(n_power - 1, 0)], 0.0)
    f0 = live.observed_prior_fraction
    ratio = np.ones(len(e))
    if f0 > 0.0:
        planned = point[table_of, 0] - e
        use = (n_power > 0) & ~(planned < OBSERVED_MIN_PLANNED_J)
        with np.errstate(invalid='ignore', divide='ignore'):
            rr = np.clip(measured / planned, 0.5, 2.0)
            f = np.clip(position_m / live.route.length_m, 0.0, 1.0)
            ratio = np.where(use, 1.0 + (rr - 1.0) * f / (f + f0), 1.0)
    e, lo, hi = e * ratio, lo * ratio, hi * ratio
    floor = np.abs(e) * live.model_error_pct / 100.0
    lo = np.minimum(lo, e - floor)
    hi = np.maximum(hi, e + floor)
    last_model, last_bands, last_rho = deferred[-1]
    predictor.recompute(last_model, last_rho, band_models=last_bands)
    return e.tolist(), measured.tolist(), lo.tolist(), hi.tolist()


def replay_vectorized(trip: TripSignals, settings: Settings,
                      route: Route | None = None, *,
                      adaptation: bool | None = None) -> ReplayResult:
    """The replay of :func:`run_replay`, computed with whole-trip numpy (same report to 1e-9).

    The filter, model, energies and the common comparison basis are evaluated at once
    (:func:`~busenergy_ros.core.estimator.predict_trip` and interval integrals of the measured
    power); only the sequential parts run sample by sample in plain Python: the online
    adaptation (RLS, on the samples it uses) and the 1 Hz energy-to-go points. A trip whose
    time goes backwards (a trip reset), or whose measured power stops for so long that the
    streaming estimator would drop waiting intervals, is replayed by :func:`run_replay`.
    """
    from busenergy_ros.core.atmosphere import (STANDARD_PRESSURE_PA, STANDARD_RELATIVE_HUMIDITY,
                                               STANDARD_TEMPERATURE_C, air_density_kg_m3)
    from busenergy_ros.core.constants import (HUMIDITY_RANGE, PRESSURE_RANGE_PA,
                                              TEMPERATURE_RANGE_C)
    from busenergy_ros.core.estimator import (MAX_PENDING_INTERVALS, Counters, EnergyTotals,
                                              accept_speed_samples, predict_trip,
                                              published_power)
    live = LiveEstimator(settings, route, adaptation=adaptation)
    live.clock_offset_s = float(getattr(trip, 't0_ns', 0) or 0) * 1e-9
    est = live.estimator
    filt = est.settings
    kinds, index, _ = merged_order(trip)
    v_idx, q_v = _stream_positions(kinds, index, _VELOCITY)
    p_idx, q_p = _stream_positions(kinds, index, _POWER)
    t_v = np.asarray(trip.velocity_t_s, dtype=np.float64)[v_idx]
    v_v = np.asarray(trip.velocity_mps, dtype=np.float64)[v_idx]
    t_p = np.asarray(trip.power_t_s, dtype=np.float64)[p_idx]
    p_p = np.asarray(trip.power_w, dtype=np.float64)[p_idx]
    # Acceptance (no reset before a sample: the same rules as the streaming estimator).
    acc_v = accept_speed_samples(t_v, v_v, filt)
    with np.errstate(invalid='ignore'):
        valid_p = (np.isfinite(t_p) & np.isfinite(p_p)
                   & (np.abs(p_p) <= filt.max_abs_power_w))
    prior_p = _prior_max(t_p, valid_p)
    acc_p = valid_p & ~(t_p < prior_p)
    back = live.reset_backwards_s
    with np.errstate(invalid='ignore'):
        resets = (np.any(np.isfinite(t_v) & (t_v < _prior_max(t_v, acc_v) - back))
                  or np.any(np.isfinite(t_p) & (t_p < prior_p - back)))
    if resets or _timeline_rules_apply(trip, v_idx, t_v, v_v, acc_v, live.max_future_s,
                                       filt):
        return run_replay(trip, settings, route, adaptation=adaptation)
    # Weather, held in merged order.
    temp, temp_last, rej_t = _weather_held(kinds, index, _TEMPERATURE,
                                           np.asarray(trip.temperature_c, dtype=np.float64),
                                           TEMPERATURE_RANGE_C, q_v)
    pres, pres_last, rej_p = _weather_held(kinds, index, _PRESSURE,
                                           np.asarray(trip.pressure_pa, dtype=np.float64),
                                           PRESSURE_RANGE_PA, q_v)
    hum, hum_last, rej_h = _weather_held(kinds, index, _HUMIDITY,
                                         np.asarray(trip.humidity_rel, dtype=np.float64),
                                         HUMIDITY_RANGE, q_v)
    rho_in = air_density_kg_m3(np.where(np.isnan(temp), STANDARD_TEMPERATURE_C, temp),
                               np.where(np.isnan(pres), STANDARD_PRESSURE_PA, pres),
                               np.where(np.isnan(hum), STANDARD_RELATIVE_HUMIDITY, hum))
    pred = predict_trip(est.model, t_v, v_v, rho_in, live.route, filt)
    q_acc = q_v[acc_v]
    n = len(pred.t_s)
    # Measured power: all-time totals and the hold function's cumulative integral.
    tpa, ppa, q_pa = t_p[acc_p], p_p[acc_p], q_p[acc_p]
    dt_p = np.diff(tpa)
    bridged = dt_p <= filt.max_gap_s
    held_p = np.where(bridged, dt_p, 0.0)
    e_mpos = np.maximum(ppa[1:], 0.0) * held_p
    e_mneg = np.maximum(-ppa[1:], 0.0) * held_p
    cum_mpos = np.concatenate(([0.0], np.cumsum(e_mpos)))
    cum_mneg = np.concatenate(([0.0], np.cumsum(e_mneg)))
    # The common basis: prediction intervals the measured power covers whole.
    k1 = np.flatnonzero(pred.held_s > 0.0)
    t0, t1 = pred.t_model_s[k1 - 1], pred.t_model_s[k1]
    covered = np.zeros(len(k1), dtype=bool)
    m_pos = m_neg = np.zeros(0)
    if len(tpa):
        n_q = np.searchsorted(q_pa, q_acc[k1])  # power received when the interval is queued
        first_after = np.searchsorted(tpa, t1, side='left')  # first power with t >= t1
        settle_q = np.maximum(q_acc[k1], np.where(first_after < len(tpa),
                                                  q_pa[np.minimum(first_after,
                                                                  len(tpa) - 1)], -1))
        waiting = np.searchsorted(q_acc[k1], settle_q, side='left') - np.arange(len(k1))
        if len(waiting) and (np.max(waiting) >= MAX_PENDING_INTERVALS - 1):
            return run_replay(trip, settings, route, adaptation=adaptation)
        del n_q
        gaps = np.flatnonzero(~bridged)
        g0, g1 = tpa[gaps], tpa[gaps + 1]
        gi = np.searchsorted(g1, t0, side='right')
        hit = (gi < len(g0)) & (g0[np.minimum(gi, max(len(g0) - 1, 0))] < t1) if len(g0) \
            else np.zeros(len(k1), dtype=bool)
        covered = (t1 <= tpa[-1]) & (t0 >= tpa[0]) & ~hit
        m_pos = np.interp(t1, tpa, cum_mpos) - np.interp(t0, tpa, cum_mpos)
        m_neg = np.interp(t1, tpa, cum_mneg) - np.interp(t0, tpa, cum_mneg)
    kc = k1[covered]
    est.compared_predicted = EnergyTotals(float(np.sum(pred.discharged_j[kc])),
                                          float(np.sum(pred.regenerated_j[kc])))
    est.compared_measured = EnergyTotals(float(np.sum(m_pos[covered])) if len(kc) else 0.0,
                                         float(np.sum(m_neg[covered])) if len(kc) else 0.0)
    est.compared_s = float(np.sum(t1[covered] - t0[covered]))
    est.predicted_s = float(np.sum(pred.held_s))
    # Sequential parts: the adaptation (RLS) and the 1 Hz energy to go, sample by sample.
    n_recv = np.searchsorted(q_pa, q_acc)
    published_w, est._selector = published_power(pred, v_v[acc_v], filt, tpa, ppa, n_recv)
    window_full = pred.position_in_segment >= filt.filter_window_samples - 1
    adapt = np.zeros(n, dtype=bool)
    p_meas = np.full(n, np.nan)
    if live.adaptation_enabled and len(tpa):
        rows = np.flatnonzero(window_full)
        p_meas[rows] = _power_at_vectorized(pred.t_model_s[rows], n_recv[rows], tpa, ppa)
        adapt = np.isfinite(p_meas)
    meas_cum_net = cum_mpos - cum_mneg  # after accepted power sample j (index j)
    etg_t: list[float] = []
    etg_pred: list[float] = []
    etg_meas: list[float] = []
    etg_lo: list[float] = []
    etg_hi: list[float] = []
    t_acc = pred.t_s.tolist()
    used_rows = np.flatnonzero(adapt)
    used: list[int] = used_rows.tolist()
    adapter = live.adapter
    update_many = adapter.update_many
    rho_l = pred.rho_kg_m3.tolist()
    # OnlineAdapter.update's input checks and measured wheel force for every used sample at
    # once (NaN: the sample is rejected); the regression itself runs in order below.
    with np.errstate(invalid='ignore'):
        force_ok = (np.isfinite(pred.speed_mps[used_rows]) & np.isfinite(pred.accel_mps2[
            used_rows]) & np.isfinite(pred.grade[used_rows])
            & np.isfinite(pred.rho_kg_m3[used_rows]) & np.isfinite(p_meas[used_rows]))
    forces = np.full(len(used_rows), np.nan)
    forces[force_ok] = adapter.measured_wheel_forces_n(pred.speed_mps[used_rows[force_ok]],
                                                      p_meas[used_rows[force_ok]])
    with np.errstate(invalid='ignore'):
        phi0, phi1, target = adapter.regression_rows(
            pred.speed_mps[used_rows], pred.accel_mps2[used_rows], pred.grade[used_rows],
            pred.rho_kg_m3[used_rows], forces)
    phi0_l, phi1_l, target_l = phi0.tolist(), phi1.tolist(), target.tolist()
    n_recv_l = n_recv.tolist()
    dist_l = pred.distance_m.tolist()
    cum_pos_l, cum_neg_l = cum_mpos.tolist(), cum_mneg.tolist()
    if n:  # the streaming path picks the driving class on the first accepted speed sample
        live.select_class(t_acc[0])
    have_route = live.predictor is not None
    counters = est.counters
    # The 1 Hz energy-to-go points: the first sample, then each first sample at least
    # ENERGY_TO_GO_PERIOD_S after the previous point (accepted stamps increase strictly).
    etg_at: list[int] = []
    k = 0
    while have_route and k < n:
        etg_at.append(k)
        k = bisect.bisect_left(t_acc, t_acc[k] + ENERGY_TO_GO_PERIOD_S, k + 1)
    # A declared route: the tables of the recomputes are evaluated afterwards, all at once
    # (they depend on the adapter's state at each recompute, not on each other).
    batch = have_route and live.predictor is not None and live.predictor.learned is None
    deferred: list[tuple[VehicleModel, tuple[VehicleModel, VehicleModel], float]] = []
    point_table: list[int] = []  # per point: the recompute whose table it reads
    point_pos: list[float] = []
    point_m: list[int] = []
    defer = deferred if batch else None
    # In sample order: every adapter update at or before a point, then the point.
    r = 0
    for k in etg_at + [n]:
        r_end = bisect.bisect_right(used, k, r)
        if r_end > r:  # OnlineAdapter.update_with_force on each, in order
            update_many(phi0_l, phi1_l, target_l, r, r_end)
            r = r_end
        if k == n:
            break
        t = t_acc[k]
        m = n_recv_l[k]
        est.position_m = dist_l[k]
        est.rho_kg_m3 = rho_l[k]
        est.measured = EnergyTotals(cum_pos_l[m - 1] if m else 0.0,
                                    cum_neg_l[m - 1] if m else 0.0)
        counters.power_accepted = m
        live.maybe_recompute(t, defer)
        if batch:
            point_table.append(len(deferred) - 1)
            point_pos.append(dist_l[k])
            point_m.append(m)
            etg_t.append(t)
            continue
        value = live.energy_to_go_j()
        if value is not None:
            band = live.energy_to_go_band_j()
            etg_t.append(t)
            etg_pred.append(value)
            etg_meas.append(est.measured.net_j)
            etg_lo.append(value if band is None else band[0])
            etg_hi.append(value if band is None else band[1])
    if batch and etg_t:
        etg_pred, etg_meas, etg_lo, etg_hi = _batch_energy_to_go(
            live, deferred, np.asarray(point_table, dtype=np.intp), np.asarray(point_pos),
            np.asarray(point_m, dtype=np.intp), meas_cum_net)
    del meas_cum_net
    # Final state of the estimator, as the streaming pass leaves it.
    est.predicted = pred.predicted
    est.measured = EnergyTotals(float(np.sum(e_mpos)), float(np.sum(e_mneg)))
    est.position_m = est.distance_m = float(pred.distance_m[-1]) if n else 0.0
    est.counters = Counters(velocity_accepted=n, velocity_rejected=int((~acc_v).sum()),
                            power_accepted=int(acc_p.sum()),
                            power_rejected=int((~acc_p).sum()),
                            weather_rejected=rej_t + rej_p + rej_h,
                            gaps=max(int(pred.restarted.sum()) - 1, 0))
    for name, last in (('_temperature_c', temp_last), ('_pressure_pa', pres_last),
                       ('_humidity', hum_last)):
        setattr(est, name, None if np.isnan(last[0]) else float(last[0]))
    if n:
        est.rho_kg_m3 = float(pred.rho_kg_m3[-1])
        est.t_last_s = float(pred.t_s[-1])
        est.filter_lag_s = float(pred.t_s[-1] - (pred.t_model_s[-1] - filt.power_lag_s))
    notes: list[str] = []
    has_power = bool(acc_p.any())
    if not has_power:
        notes.append('no usable /powertrain/dc_power: power and energy comparisons skipped')
    measured_w = nearest_samples(pred.t_model_s, tpa, ppa, POWER_PAIRING_S)
    del q_acc
    if n:
        est.last_predicted_power_w = float(published_w[-1])
    return ReplayResult(pred.t_model_s, published_w, measured_w, pred.position_m,
                        pred.speed_mps, pred.accel_mps2, pred.grade, pred.rho_kg_m3,
                        np.cumsum(pred.discharged_j), np.cumsum(pred.regenerated_j), tpa,
                        cum_mpos[:len(tpa)], cum_mneg[:len(tpa)], np.asarray(etg_t),
                        np.asarray(etg_pred),
                        np.asarray(etg_meas), live, has_power, notes,
                        etg_lower_j=np.asarray(etg_lo), etg_upper_j=np.asarray(etg_hi),
                        sample_t_s=pred.t_s, power_w=ppa,
                        velocity_raw_t_s=np.asarray(trip.velocity_t_s, dtype=np.float64),
                        velocity_raw_mps=np.asarray(trip.velocity_mps, dtype=np.float64),
                        velocity_raw_log_t_s=_velocity_log_t_s(trip),
                        filter_power_w=pred.power_w)


class UnusableTripError(ValueError):
    """A trip with fewer than two usable speed samples: there is nothing to replay."""


def unusable_speed(trip: TripSignals, result: ReplayResult) -> str | None:
    """Why a replayed trip cannot be scored, or None: fewer than two usable speed samples
    (the rule of ``replay``, ``fleet`` and ``diagnose``), with the count and the last rejected
    sample's reason (the vectorised path counts rejections without reasons: then the streaming
    path's checks are run backwards over the raw samples for it)."""
    if len(result.t_s) >= 2:
        return None
    counters = result.live.estimator.counters
    return (f'no usable /velocity samples ({len(trip.velocity_t_s)} messages, '
            f'{counters.velocity_rejected} rejected; last: '
            f'{counters.last_reject_reason or _last_speed_reason(trip, result)})')


def _last_speed_reason(trip: TripSignals, result: ReplayResult) -> str:
    from busenergy_ros.core.estimator import reject_speed_reason
    settings = result.live.estimator.settings
    for t_s, v_mps in zip(reversed(trip.velocity_t_s.tolist()),
                          reversed(trip.velocity_mps.tolist()), strict=True):
        reason = reject_speed_reason(t_s, v_mps, settings)
        if reason:
            return reason
    return 'velocity stamp not increasing' if len(trip.velocity_t_s) else 'none'


def replay_report(trip: TripSignals, settings: Settings,
                  route: Route | None = None, *,
                  adaptation: bool | None = None, bag: str = '') -> dict[str, Any]:
    """The CONTRACT section 5 replay report of a decoded trip (the vectorised path).

    The function for batch use (``fleet``): ``trip`` as :func:`busenergy_ros.bagio.read_trip`
    returns it, ``settings`` loaded; equal to ``score(run_replay(...), bag)`` to 1e-9.

    Raises:
        UnusableTripError: fewer than two usable speed samples (:func:`unusable_speed`), as
            the ``replay`` tool refuses them; ``fleet`` makes it the row's status.
    """
    result = replay_vectorized(trip, settings, route, adaptation=adaptation)
    problem = unusable_speed(trip, result)
    if problem is not None:
        raise UnusableTripError(f'{bag}: {problem}' if bag else problem)
    return score(result, bag)
