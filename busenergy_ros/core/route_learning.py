"""Learn how a route is really driven from recorded trips on it (the core of ``learn_route``).

For every trip (speed samples, measured power, weather):

1. **Match the route.** Position = the integrated speed; a trip whose distance is more than
   :data:`LENGTH_TOLERANCE` off the route length, or that stands still at fewer than
   :data:`MIN_DECLARED_STOP_SHARE` of the declared stops (within :data:`STOP_MATCH_M`), is
   refused with the reason. Positions are then scaled onto the route length (odometry scale).
2. **Stop events**: every standstill (speed below :data:`STANDSTILL_MPS` for at least
   :data:`MIN_STANDSTILL_S`) away from the terminals, with its position and duration: declared
   stops, signals, congestion queues alike.
3. **Cruise speed per distance bin** (``energy_to_go.step_m``): the trip's speed at each bin,
   leaving out the bins on the deceleration into and the acceleration out of its own stop
   events (walking away from each standstill while the speed keeps rising): what the route is
   driven at where the bus does not stop.
4. **Acceleration and deceleration** between 1.5 and 8 m/s: the mean of the samples above
   0.25 m/s^2 and below -0.25 m/s^2 (1 s smoothed derivative).
5. **Energy through the model on the trip's own driving** (the vectorised estimator on the
   trip's speed, its weather and the route grade), as energy from each bin to the end.

Then, per driving class (:data:`~busenergy_ros.core.energy_to_go.ALL_CLASS` with every trip,
and the time-of-day classes when they differ, below), across its trips: the mean cruise speed
and its spread; the stop events clustered (events within :data:`CLUSTER_SPAN_M` of a cluster's
first one, snapped to a declared stop within :data:`STOP_MATCH_M`), each with the share of
trips that stopped there, the mean dwell and its spread; and the spread of the energy to go
between the trips (``std * sqrt(1 + 1/K)``, the predictive spread for a new trip; unknown with
one trip).

**Classes.** The trips that start (first speed sample, UTC) inside the candidate peak hours
(``learn_route --peak-hours``, default :data:`DEFAULT_PEAK_HOURS`) are compared with the others
by their durations: when they differ systematically (Welch t >= :data:`SPLIT_MIN_T` for this
split fixed in advance, the means more than :data:`SPLIT_MIN_SHARE` apart, at least two trips
each) they are learned apart as ``peak`` (those windows) and ``offpeak`` (the rest of the day):
``energy_to_go.classes``. Otherwise one class.

**Leave-one-out** (:func:`leave_one_out`): each learning trip is predicted, as the node would
predict it, from its class learned without it. That chooses the gain on the trip's mass offset
(:func:`mass_gain`), the observed-ratio weight (:func:`prior_fraction`) and the band's scale:
the nominal quantile of ``|error| / half width`` over the trips of every class together
(:func:`calibrate_bands`, one ``band_scale`` per route).
"""
from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from busenergy_ros.core.constants import J_PER_KWH
from busenergy_ros.core.energy_to_go import (ALL_CLASS, DrivingClass, EnergyToGoPredictor,
                                             ProfileSettings, coverage_z,
                                             format_class_schedule, observed_ratio,
                                             route_with_classes)
from busenergy_ros.core.adaptation import (MIN_DRIVE_POWER_W, MIN_SPEED_MPS, WARMUP_SAMPLES,
                                           OnlineAdapter)
from busenergy_ros.core.estimator import (FilterSettings, accept_speed_samples, predict_trip,
                                          rho_at)
from busenergy_ros.core.model import VehicleModel
from busenergy_ros.core.plausibility import (ROUTE_MIN_STOP_SHARE, ROUTE_STANDSTILL_MPS,
                                            ROUTE_STANDSTILL_S, ROUTE_STOP_MATCH_M,
                                            ROUTE_TERMINAL_M, STANDSTILL_REGEN_MIN_S,
                                            arange_within_runs, covered_by_power,
                                            energy_checks, median,
                                            route_stop_match,
                                            speed_sign_check, speed_sources, stamp_clock,
                                            standstill_regen, standstill_regen_note,
                                            standstills)
from busenergy_ros.core.replay import TripSignals
from busenergy_ros.core.route import Route

FloatArray = npt.NDArray[np.float64]

LENGTH_TOLERANCE = 0.05
# The stop rules are replay's route check's (core.plausibility): one rule for both.
MIN_DECLARED_STOP_SHARE = ROUTE_MIN_STOP_SHARE
STOP_MATCH_M = ROUTE_STOP_MATCH_M
STANDSTILL_MPS = ROUTE_STANDSTILL_MPS
MIN_STANDSTILL_S = ROUTE_STANDSTILL_S
TERMINAL_M = ROUTE_TERMINAL_M
CLUSTER_SPAN_M = 40.0
RAMP_TOLERANCE_MPS = 0.25
RAMP_MAX_M = 400.0
#: learn_route feeds the adapter every second driving sample (forgetting factor squared).
ADAPT_STRIDE = 2
#: The leave-one-out band calibration looks at each learning trip every this often [s] (the
#: node recomputes its table every energy_to_go.recompute_period_s, 10 s by default).
EVAL_PERIOD_S = 10.0
#: ... but not inside a gap of more than this between two speed samples [s]: a minute without
#: speed is a logger outage, not driving to evaluate (and a stamp years off the others asked
#: for 1.7e8 points, 3.8 GiB per column, before this).
EVAL_MAX_GAP_S = 60.0
#: Fewest trips a class is learned from (classes with fewer are refused, with a note).
MIN_CLASS_TRIPS = 3
#: Fewest learning trips for the leave-one-out calibration of the band.
MIN_LOO_TRIPS = 3
SPLIT_MIN_T = 2.5
#: Significance level of a split found in the durations (see :func:`found_split_threshold`).
SPLIT_LEVEL = 0.05
SPLIT_MIN_SHARE = 0.08
#: Candidate peak hours (UTC): 06:30-09:30 and 15:30-19:00.
DEFAULT_PEAK_HOURS = [(6.5, 9.5), (15.5, 19.0)]
SECONDS_PER_DAY = 86400.0


class LearnError(ValueError):
    """No usable trip, or the trips cannot be learned from; the message says why."""


class RouteMismatchError(LearnError):
    """A trip does not match the route (its distance, its stops): a fault of the trip or of the
    route file, so the tool names both."""


class TripInput(TripSignals, Protocol):
    """What the learning needs of a trip: replay's signals and the bag's start time
    (``bagio.TripData`` satisfies it)."""

    t0_ns: int


@dataclass
class TripFeatures:
    """What one trip says about the route (see module docstring)."""

    name: str
    hour_of_day: float
    duration_s: float
    distance_m: float
    speed_bins_mps: FloatArray
    ramp_mask: npt.NDArray[np.bool_]
    events: list[tuple[float, float]]
    accel_mps2: float
    decel_mps2: float
    energy_to_go_j: FloatArray
    model_net_j: float
    measured_net_j: float | None
    rho_kg_m3: float
    measured_to_go_j: FloatArray | None
    adapted_mass_kg: float = math.nan
    adapted_rolling_resistance: float = math.nan
    #: The online mass estimate along the route (the grid; NaN: the adapter never warmed up).
    mass_bins_kg: FloatArray | None = None
    #: Mean variance of the online f_r estimate over the trip (its estimation noise) [-].
    rolling_resistance_noise_var: float = math.nan
    #: The node's view every EVAL_PERIOD_S: time [s], position [m], measured remaining energy
    #: [J], air density [kg/m^3] and the online (mass, mass std, f_r) then (NaN: cold).
    eval_points: FloatArray | None = None


@dataclass
class LearnResult:
    """The learned route, its classes and what to report."""

    route: Route
    classes: list[DrivingClass]
    schedule: list[tuple[str, list[tuple[float, float]]]]
    accel_mps2: float
    decel_mps2: float
    trips: list[TripFeatures]
    refused: list[tuple[str, str]]
    notes: list[str] = field(default_factory=list)
    class_trips: dict[str, list[str]] = field(default_factory=dict)
    loo: dict[str, LooResult] = field(default_factory=dict)
    mass_gain: float = 1.0
    #: ``energy_to_go.observed_ratio_prior_fraction`` chosen leave-one-out (0: off).
    observed_prior_fraction: float = 0.0

    @property
    def schedule_text(self) -> str:
        """``energy_to_go.classes`` for the learned parameters ('' with one class)."""
        return format_class_schedule(self.schedule)


def _smooth(x: FloatArray, width: int) -> FloatArray:
    if width <= 1 or len(x) < width:
        return x.copy()
    kernel = np.ones(width) / width
    pad = width // 2
    padded = np.concatenate((np.full(pad, x[0]), x, np.full(width - 1 - pad, x[-1])))
    out: FloatArray = np.convolve(padded, kernel, mode='valid')
    return out


def _ramp_mask(grid: FloatArray, v_bin: FloatArray, event_s: list[float]) -> npt.NDArray[np.bool_]:
    """Bins on the ramps into and out of each standstill (and the terminals)."""
    mask = np.zeros(len(grid), dtype=bool)
    n = len(grid)
    anchors = [0] + [int(np.searchsorted(grid, s)) for s in event_s] + [n - 1]
    vb = v_bin.tolist()
    gl = grid.tolist()
    for j in anchors:
        j = min(max(j, 0), n - 1)
        mask[j] = True
        i = j - 1
        while i >= 0 and gl[j] - gl[i] < RAMP_MAX_M and vb[i] >= vb[i + 1] - RAMP_TOLERANCE_MPS:
            mask[i] = True
            i -= 1
        i = j + 1
        while i < n and gl[i] - gl[j] < RAMP_MAX_M and vb[i] >= vb[i - 1] - RAMP_TOLERANCE_MPS:
            mask[i] = True
            i += 1
    return mask


def trip_features(name: str, trip: TripInput, route: Route, model: VehicleModel,
                  settings: FilterSettings, grid: FloatArray,
                  adapter: OnlineAdapter | None = None) -> TripFeatures:
    """What one trip says about the route (module docstring, steps 1-5).

    Raises:
        LearnError: The trip does not match the route (the message says how).
    """
    t_all = np.asarray(trip.velocity_t_s, dtype=np.float64)
    v_all = np.asarray(trip.velocity_mps, dtype=np.float64)
    ok = accept_speed_samples(t_all, v_all, settings)
    _, sign_note = speed_sign_check(t_all, v_all, settings.negative_speed_tolerance_mps)
    if sign_note is not None:
        raise LearnError(f'{name}: {sign_note}')
    # A step of the speed sensor's clock pairs speed and power off by it (replay's note).
    log_t = getattr(trip, 'velocity_log_t_s', None)
    clock = None if log_t is None else stamp_clock(t_all, log_t)
    clock_note = None if clock is None else clock.note()
    if clock_note is not None:
        raise LearnError(f'{name}: {clock_note}')
    t, v = t_all[ok], np.maximum(v_all[ok], 0.0)
    # Two speed sources on one topic: the speed along the route alternates between them.
    sources = speed_sources(t, v)
    sources_note = None if sources is None else sources.note()
    if sources_note is not None:
        raise LearnError(f'{name}: {sources_note}')
    if len(t) < 10:
        raise LearnError(f'{name}: fewer than 10 usable speed samples')
    found = standstills(t, v, settings.max_gap_s)
    length = route.length_m
    dist = found.distance_m
    if not abs(dist - length) <= LENGTH_TOLERANCE * length:
        raise RouteMismatchError(f'{name}: distance {dist / 1e3:.2f} km does not match the '
                                 f'route length {length / 1e3:.2f} km (more than '
                                 f'{100 * LENGTH_TOLERANCE:.0f} % off)')
    scale = length / dist
    s = found.s_m * scale
    # standstills away from the terminals
    events = [(pos, duration) for pos, duration in zip((found.start_m * scale).tolist(),
                                                       found.duration_s.tolist(), strict=True)
              if TERMINAL_M < pos < length - TERMINAL_M]
    inner_stops, hit, _ = route_stop_match(route.stops[0], length,
                                           np.array([e[0] for e in events]))
    if inner_stops and hit < MIN_DECLARED_STOP_SHARE * inner_stops:
        raise RouteMismatchError(f'{name}: stands still at only {hit} of the {inner_stops} '
                                 f'declared stops (within {STOP_MATCH_M:.0f} m): not this '
                                 'route?')
    # cruise speed per bin (moving samples, positions strictly increasing)
    moving = v >= STANDSTILL_MPS
    s_mov, v_mov = s[moving], v[moving]
    keep = np.concatenate(([True], np.diff(s_mov) > 0.0)) if len(s_mov) else moving[:0]
    s_mov, v_mov = s_mov[keep], v_mov[keep]
    if len(s_mov) < 2:
        raise LearnError(f'{name}: the bus never moves')
    v_bin = np.interp(grid, s_mov, v_mov)
    mask = _ramp_mask(grid, v_bin, [e[0] for e in events])
    # acceleration and deceleration away from and into standstills
    period = median(np.diff(t))
    win = max(int(round(1.0 / period)), 1)
    a = _smooth(np.gradient(_smooth(v, win), t), win)
    band = (v > 1.5) & (v < 8.0)
    acc = a[band & (a > 0.25)]
    dec = -a[band & (a < -0.25)]
    # energy through the model on the trip's own driving
    rho = rho_at(t_all, (trip.temperature_t_s, trip.temperature_c),
                 (trip.pressure_t_s, trip.pressure_pa), (trip.humidity_t_s, trip.humidity_rel))
    pred = predict_trip(model, t_all, v_all, rho, route, settings)
    held = np.where(pred.restarted, 0.0, np.diff(pred.t_s, prepend=pred.t_s[0]))
    cum = np.cumsum(pred.power_w * held)
    along = np.maximum.accumulate(pred.position_m * scale)
    total = float(cum[-1]) if len(cum) else 0.0
    etg = total - np.interp(grid, along, cum)
    measured = None
    measured_to_go = None
    if len(trip.power_t_s) > 1:
        pt = np.asarray(trip.power_t_s, dtype=np.float64)
        pw = np.asarray(trip.power_w, dtype=np.float64)
        good = np.isfinite(pt) & np.isfinite(pw)
        pt, pw = pt[good], pw[good]
        order = np.argsort(pt, kind='stable')
        pt, pw = pt[order], pw[order]
        pdt = np.diff(pt)
        e_cum = np.concatenate(([0.0], np.cumsum(pw[1:] * np.where(pdt <= settings.max_gap_s,
                                                                     pdt, 0.0))))
        measured = float(e_cum[-1])
        # A sign-inverted or wrongly scaled power is a logger fault: refused, not learned.
        # Both energies on the time the measured power covers, the estimator's rejections out.
        usable = np.abs(pw[1:]) <= settings.max_abs_power_w
        held_p = np.where((pdt <= settings.max_gap_s) & usable, pdt, 0.0)
        held_c = np.where(covered_by_power(pred.t_model_s, pt, settings.max_gap_s), held, 0.0)
        check = energy_checks(float(np.sum(np.maximum(pred.power_w, 0.0) * held_c)),
                              float(np.sum(np.maximum(-pred.power_w, 0.0) * held_c)),
                              float(np.sum(np.maximum(pw[1:], 0.0) * held_p)),
                              float(np.sum(np.maximum(-pw[1:], 0.0) * held_p)),
                              float(np.mean(pw[1:][usable] == 0.0)) if usable.any() else 0.0)
        if check is not None and check.logger_fault:
            raise LearnError(f'{name}: ' + '; '.join(check.problems))
        # A speed stuck at standstill while the bus drove (the power regenerates) is a
        # sensor fault too: the route's energy would be learned at the wrong places.
        ok_p = np.abs(pw) <= settings.max_abs_power_w
        regen_s, regen_j = standstill_regen(t, v, pt[ok_p], pw[ok_p], settings.max_gap_s)
        if regen_s >= STANDSTILL_REGEN_MIN_S:
            raise LearnError(f'{name}: ' + standstill_regen_note(regen_s, regen_j))
        # measured energy so far at each bin: at the time the trip first reaches it
        t_at = np.interp(grid, np.maximum.accumulate(s), t)
        measured_to_go = measured - np.interp(t_at, pt, e_cum)
    hour = ((trip.t0_ns * 1e-9 + float(t[0])) % SECONDS_PER_DAY) / 3600.0
    feats = TripFeatures(name, hour, float(t[-1] - t[0]), dist, v_bin, mask, events,
                         float(np.mean(acc)) if len(acc) > 20 else math.nan,
                         float(np.mean(dec)) if len(dec) > 20 else math.nan,
                         etg, total, measured, float(np.mean(rho)), measured_to_go)
    if adapter is not None and measured is not None:
        track = _adapt(adapter, pred.t_model_s, pred.speed_mps, pred.accel_mps2, pred.grade,
                       pred.rho_kg_m3, pt, pw)
        if track is not None:
            feats.adapted_mass_kg = float(np.mean(track[1]))
            feats.adapted_rolling_resistance = float(np.mean(track[3]))
            feats.rolling_resistance_noise_var = float(np.mean(track[4] ** 2))
            s_track = np.interp(track[0], t, np.maximum.accumulate(s))
            feats.mass_bins_kg = np.interp(grid, s_track, track[1])
        if measured_to_go is not None:
            # The node's view of this trip every EVAL_PERIOD_S (for the leave-one-out band).
            te = arange_within_runs(float(t[0]), float(t[-1]), EVAL_PERIOD_S, t,
                                    EVAL_MAX_GAP_S)
            se = np.interp(te, t, np.maximum.accumulate(s))
            actual = measured - np.interp(te, pt, e_cum)
            rho_e = np.interp(te, pred.t_model_s, pred.rho_kg_m3)
            est = np.full((len(te), 3), np.nan)
            if track is not None:
                # What the adapter had estimated by then (cold before its warm-up).
                k = np.searchsorted(track[0], te, side='right') - 1
                ok = k >= 0
                est[ok] = np.column_stack((track[1], track[2], track[3]))[k[ok]]
            feats.eval_points = np.column_stack((te, se, actual, rho_e, est))
    return feats


def _adapt(adapter: OnlineAdapter, t_s: FloatArray, v: FloatArray, a: FloatArray,
           grade: FloatArray, rho: FloatArray, power_t_s: FloatArray,
           power_w: FloatArray) -> tuple[FloatArray, ...] | None:
    """The online adapter's estimates over the trip (after its warm-up).

    The node's adapter, fed the vectorised estimator's samples with the measured power at
    their times: what it will typically estimate on this route, biases included.

    Returns:
        ``(t_s, mass_kg, mass_std_kg, rolling_resistance, rolling_resistance_std)`` at every
        sample it used once warm, or None (fewer than 10 such samples).
    """
    adapter.reset()
    p = np.interp(t_s, power_t_s, power_w)
    use = (p > MIN_DRIVE_POWER_W) & (v > MIN_SPEED_MPS)
    # Every ADAPT_STRIDE-th sample (the adapter's forgetting per update is raised to match,
    # see learn_route): the trip mean of the estimate barely changes, the cost halves.
    picked = np.flatnonzero(use)[::ADAPT_STRIDE]
    use[:] = False
    use[picked] = True
    rows: list[tuple[float, float, float, float, float]] = []
    for ti, vi, ai, gi, ri, pi in zip(t_s[use].tolist(), v[use].tolist(), a[use].tolist(),
                                      grade[use].tolist(), rho[use].tolist(), p[use].tolist(),
                                      strict=True):
        if adapter.update(vi, ai, gi, ri, pi) and adapter.samples_used >= WARMUP_SAMPLES:
            rows.append((ti, adapter.mass_kg, adapter.mass_std_kg, adapter.rolling_resistance,
                         adapter.rolling_resistance_std))
    if len(rows) < 10:
        return None
    out = np.array(rows)
    return tuple(out[:, j].copy() for j in range(5))


def _cluster(events: list[tuple[int, float, float]], n_trips: int, declared: FloatArray
             ) -> list[tuple[float, float, float, float]]:
    """Cluster ``(trip, s, dwell)`` events: ``(s, probability, mean dwell, dwell std)``."""
    out: list[tuple[float, float, float, float]] = []
    events = sorted(events, key=lambda e: e[1])
    k = 0
    while k < len(events):
        first = events[k][1]
        group = []
        while k < len(events) and events[k][1] - first <= CLUSTER_SPAN_M:
            group.append(events[k])
            k += 1
        per_trip: dict[int, float] = {}
        for trip, _, dwell in group:
            per_trip[trip] = per_trip.get(trip, 0.0) + dwell
        pos = float(np.mean([e[1] for e in group]))
        if len(declared):
            near = int(np.argmin(np.abs(declared - pos)))
            if abs(declared[near] - pos) <= STOP_MATCH_M:
                pos = float(declared[near])
        dwells = np.array(list(per_trip.values()))
        std = float(np.std(dwells, ddof=1)) if len(dwells) > 1 else math.nan
        out.append((pos, min(len(per_trip) / n_trips, 1.0), float(dwells.mean()), std))
    # Two clusters snapped onto one declared stop: merge them.
    merged: dict[float, tuple[float, float, float]] = {}
    for pos, p, dwell, std in out:
        if pos in merged:
            p0, d0, s0 = merged[pos]
            p_new = min(p0 + p, 1.0)
            merged[pos] = (p_new, (p0 * d0 + p * dwell) / (p0 + p), s0)
        else:
            merged[pos] = (p, dwell, std)
    return [(pos, p, d, s) for pos, (p, d, s) in sorted(merged.items())]


def _class_columns(name: str, feats: list[TripFeatures], grid: FloatArray, route: Route
                   ) -> tuple[FloatArray, FloatArray, list[tuple[float, float, float, float]],
                              FloatArray]:
    """Cruise speed and spread on ``grid``, clustered events, energy spread on ``grid``."""
    speed = np.stack([f.speed_bins_mps for f in feats])
    valid = ~np.stack([f.ramp_mask for f in feats])
    count = valid.sum(axis=0)
    total = np.where(valid, speed, 0.0).sum(axis=0)
    with np.errstate(invalid='ignore', divide='ignore'):
        mean = total / count
        sq = np.where(valid, (speed - mean) ** 2, 0.0).sum(axis=0)
        std = np.where(count > 1, np.sqrt(sq / np.maximum(count - 1, 1)), np.nan)
    have = count > 0
    mean = (np.interp(grid, grid[have], mean[have]) if have.sum() >= 2
            else np.mean(speed, axis=0))
    mean = _smooth(np.maximum(mean, 0.5), 3)
    declared = route.stops[0]
    events = [(k, s, d) for k, f in enumerate(feats) for s, d in f.events]
    clusters = _cluster(events, len(feats), declared)
    if len(feats) > 1:
        measured = [f.measured_to_go_j for f in feats]
        etg = np.stack([m for m in measured if m is not None]
                       if all(m is not None for m in measured)
                       else [f.energy_to_go_j for f in feats])
        spread = np.std(etg, axis=0, ddof=1) * math.sqrt(1.0 + 1.0 / len(feats))
    else:
        spread = np.full(len(grid), np.nan)
    return mean, std, clusters, spread


def in_windows(hour: float, windows: list[tuple[float, float]]) -> bool:
    """Whether ``hour`` [h] lies in one of the ``[start, end)`` windows (``end < start`` wraps)."""
    h = hour % 24.0
    return any((a <= h < b) if a <= b else (h >= a or h < b) for a, b in windows)


def complement(windows: list[tuple[float, float]]) -> list[tuple[float, float]]:
    """The hours of the day outside ``windows``, as windows."""
    edges = sorted((a % 24.0, b % 24.0 if b < 24.0 else 24.0) for a, b in windows)
    out: list[tuple[float, float]] = []
    t = 0.0
    for a, b in edges:
        if b < a:  # wraps: covers [a, 24) and [0, b)
            out = [(x, y) for x, y in out if x >= b]
            t = max(t, b)
            if a > t:
                out.append((t, a))
            t = 24.0
            continue
        if a > t:
            out.append((t, a))
        t = max(t, b)
    if t < 24.0:
        out.append((t, 24.0))
    if len(out) > 1 and out[0][0] == 0.0 and out[-1][1] == 24.0:
        out = [(out[-1][0], out[0][1])] + out[1:-1]
    return [(a, b) for a, b in out if b != a]


def _welch(d: FloatArray, a_idx: list[int], b_idx: list[int]) -> tuple[float, float]:
    """Welch t of the durations of two groups and their relative difference."""
    a, b = d[a_idx], d[b_idx]
    floor = (0.01 * d.mean()) ** 2
    se = math.sqrt(max(float(np.var(a, ddof=1)), floor) / len(a)
                   + max(float(np.var(b, ddof=1)), floor) / len(b))
    diff = abs(float(a.mean() - b.mean()))
    return diff / se, diff / float(min(a.mean(), b.mean()))


def split_by_time_of_day(feats: list[TripFeatures], peak: list[tuple[float, float]],
                         min_trips: int = MIN_CLASS_TRIPS
                         ) -> tuple[list[int], list[int], float] | None:
    """Peak / off-peak trips of given peak windows when they differ systematically.

    Returns:
        ``(peak indices, off-peak indices, Welch t)`` or None (no split, fewer than
        ``min_trips`` either side, or not significant).
    """
    if not peak:
        return None
    inside = [k for k, f in enumerate(feats) if in_windows(f.hour_of_day, peak)]
    outside = [k for k in range(len(feats)) if k not in inside]
    if len(inside) < min_trips or len(outside) < min_trips:
        return None
    d = np.array([f.duration_s for f in feats])
    t, share = _welch(d, inside, outside)
    if t < SPLIT_MIN_T or share < SPLIT_MIN_SHARE:
        return None
    return inside, outside, t


def discover_split(feats: list[TripFeatures], min_trips: int = MIN_CLASS_TRIPS
                   ) -> tuple[list[int], list[int], float] | None:
    """Two driving classes found in the trips' durations (no peak hours given).

    The durations sorted, every cut with at least ``min_trips`` trips on either side is tried
    and the one with the largest Welch t kept; it counts when t exceeds what the best cut of
    as many trips from one normal population reaches with probability :data:`SPLIT_LEVEL`
    (:func:`found_split_threshold`: sorting alone separates a sample, so this is far above
    the fixed-split :data:`SPLIT_MIN_T`) and the means differ by more than
    :data:`SPLIT_MIN_SHARE`.

    Returns:
        ``(slow indices, fast indices, Welch t)`` or None.
    """
    if len(feats) < 2 * min_trips:
        return None
    d = np.array([f.duration_s for f in feats])
    order = np.argsort(d, kind='stable').tolist()
    best: tuple[list[int], list[int], float] | None = None
    threshold = found_split_threshold(len(d), min_trips)
    for cut in range(min_trips, len(d) - min_trips + 1):
        fast, slow = order[:cut], order[cut:]
        t, share = _welch(d, slow, fast)
        if share >= SPLIT_MIN_SHARE and t >= threshold and (best is None or t > best[2]):
            best = (sorted(slow), sorted(fast), t)
    return best


@functools.lru_cache(maxsize=64)
def found_split_threshold(n: int, min_trips: int = MIN_CLASS_TRIPS,
                          level: float = SPLIT_LEVEL) -> float:
    """The ``1 - level`` quantile of the best cut's Welch t for ``n`` normal samples.

    Monte Carlo (4000 samples, fixed seed, vectorised): what :func:`discover_split` finds in
    trips that do not differ systematically, in ``level`` of the cases.
    """
    rng = np.random.default_rng(20260302)
    x = np.sort(rng.standard_normal((4000, n)), axis=1)
    best = np.zeros(len(x))
    for cut in range(min_trips, n - min_trips + 1):
        a, b = x[:, :cut], x[:, cut:]
        se = np.sqrt(a.var(axis=1, ddof=1) / cut + b.var(axis=1, ddof=1) / (n - cut))
        best = np.maximum(best, (b.mean(axis=1) - a.mean(axis=1)) / se)
    return float(np.quantile(best, 1.0 - level))


def windows_from_trips(hours: list[float], labels: list[str]
                       ) -> list[tuple[str, list[tuple[float, float]]]]:
    """Time-of-day windows of each class: every hour of the day goes to the class of the
    trip nearest in time of day (boundaries half-way between neighbouring trips of different
    classes, around the clock).

    Returns:
        ``[(class, [(start_h, end_h), ...]), ...]`` (a window with end < start wraps).
    """
    order = sorted(range(len(hours)), key=lambda k: hours[k] % 24.0)
    h = [hours[k] % 24.0 for k in order]
    lab = [labels[k] for k in order]
    n = len(h)
    out: dict[str, list[tuple[float, float]]] = {name: [] for name in dict.fromkeys(labels)}
    if len(out) == 1:
        return [(lab[0], [(0.0, 24.0)])]
    # Boundaries between consecutive trips (cyclically) of different classes.
    bounds = []
    for i in range(n):
        j = (i + 1) % n
        if lab[i] != lab[j]:
            gap = (h[j] - h[i]) % 24.0
            bounds.append(((h[i] + 0.5 * gap) % 24.0, lab[j]))
    bounds.sort()
    for b, (start, name) in enumerate(bounds):
        end = bounds[(b + 1) % len(bounds)][0]
        out[name].append((round(start, 4), round(end, 4)))
    return list(out.items())


def mass_persistence(groups: list[list[TripFeatures]], grid: FloatArray) -> FloatArray:
    """How much of a trip's offset from its class's load profile persists, by distance ahead.

    The offsets ``d_k(s)`` of the online mass estimates from their class's mean profile,
    pooled over the classes: ``psi(L) = sum d_k(s) d_k(s + L) / sum d_k(s)^2`` (the least
    squares regression of the offset ``L`` ahead on the present one; the estimation noise in
    the present offset shrinks it as it should), smoothed, clipped to [0, 1] and made
    non-increasing. On ``grid`` read as distances ahead [m]; 1 at 0. Fewer than two trips
    in every class: 1 everywhere (the offset is carried to the end, as without it).
    """
    n = len(grid)
    num = np.zeros(n)
    den = np.zeros(n)
    for members in groups:
        tracks = [f.mass_bins_kg for f in members if f.mass_bins_kg is not None]
        if len(tracks) < 2:
            continue
        dev = np.stack(tracks)
        dev = dev - dev.mean(axis=0)
        for row in dev:
            num += np.correlate(row, row, mode='full')[n - 1:]
            den += np.cumsum(row ** 2)[::-1]   # at L: the sum over s <= n - 1 - L of d(s)^2
    if not np.any(den > 0.0):
        return np.ones(n)
    with np.errstate(invalid='ignore', divide='ignore'):
        psi = np.where(den > 0.0, num / den, 0.0)
    psi = np.minimum.accumulate(np.clip(_smooth(psi, 21), 0.0, 1.0))
    psi[0] = 1.0
    return psi


def _class_arrays(members: list[TripFeatures], grid: FloatArray, route: Route,
                  rows: FloatArray, name: str, model: VehicleModel,
                  profile: ProfileSettings, base: Route,
                  persistence: FloatArray) -> DrivingClass:
    """One driving class learned from ``members`` on the learned rows."""
    mean, std, clusters, spread = _class_columns(name, members, grid, route)
    p = np.zeros(len(rows))
    dwell = np.zeros(len(rows))
    dwell_std = np.full(len(rows), np.nan)
    for pos, prob, d, sd in clusters:
        i = int(np.searchsorted(rows, pos))
        p[i], dwell[i], dwell_std[i] = prob, d, sd
    ref_m = [f.adapted_mass_kg for f in members if math.isfinite(f.adapted_mass_kg)]
    ref_f = [f.adapted_rolling_resistance for f in members
             if math.isfinite(f.adapted_rolling_resistance)]
    ref_mass = float(np.mean(ref_m)) if ref_m else model.mass_kg
    ref_fr = float(np.mean(ref_f)) if ref_f else model.rolling_resistance_coefficient
    # Load profile: the mean online mass estimate along the route, relative to ref_mass.
    tracks = [f.mass_bins_kg for f in members if f.mass_bins_kg is not None]
    offset = (np.interp(rows, grid, _smooth(np.mean(np.stack(tracks), axis=0), 11)) - ref_mass
              if tracks else np.zeros(len(rows)))
    cls = DrivingClass(name, rows, np.interp(rows, grid, mean), np.interp(rows, grid, std),
                       p, dwell, dwell_std, np.interp(rows, grid, spread), np.ones(len(rows)),
                       ref_mass, ref_fr, offset, np.interp(rows, grid, persistence), 1.0,
                       rolling_resistance_weight(members))
    return _with_energy_scale(cls, base, model, profile, members, grid)


def rolling_resistance_weight(members: list[TripFeatures]) -> float:
    """Weight of a trip's online f_r estimate against the class reference [0..1].

    ``tau^2 / (tau^2 + sigma^2)`` with ``sigma^2`` the mean variance the adapter states for
    its f_r estimate and ``tau^2`` the between-trip variance of the trips' mean estimates
    beyond it (``max(0, var - sigma^2)``): 0 when the trips' f_r estimates differ no more than
    their noise (the estimate then says nothing about this trip), near 1 when the rolling
    resistance really changes from trip to trip (wet roads, tyres). Fewer than three trips: 0.
    """
    frs = [f.adapted_rolling_resistance for f in members
           if math.isfinite(f.adapted_rolling_resistance)
           and math.isfinite(f.rolling_resistance_noise_var)]
    if len(frs) < 3:
        return 0.0
    noise = float(np.mean([f.rolling_resistance_noise_var for f in members
                           if math.isfinite(f.rolling_resistance_noise_var)]))
    tau2 = max(float(np.var(frs, ddof=1)) - noise, 0.0)
    return tau2 / (tau2 + noise) if tau2 + noise > 0.0 else 0.0


@dataclass
class LooResult:
    """Leave-one-out check of one class: each member trip predicted from the others."""

    band_scale: float
    trips: dict[str, dict[str, float]]


@dataclass
class LooTrip:
    """One trip's leave-one-out predictions at its evaluation points (:func:`leave_one_out`).

    Attributes:
        name: The trip.
        actual_j: Measured remaining energy [J].
        without_j: Prediction without the trip's mass offset carried forward [J].
        with_j: With it [J].
        total_without_j: The table's energy from the route start, without [J].
        total_with_j: With [J].
        half_j: Band half width (band_scale 1) [J].
        share: Covered share of the route [-].
        energy_j: The trip's measured net energy [J].
    """

    name: str
    actual_j: FloatArray
    without_j: FloatArray
    with_j: FloatArray
    total_without_j: FloatArray
    total_with_j: FloatArray
    half_j: FloatArray
    share: FloatArray
    energy_j: float

    def errors_j(self, gain: float, prior_fraction: float) -> tuple[FloatArray, FloatArray]:
        """(error [J], half width [J]) at the mass ``gain`` with the observed ratio of
        ``prior_fraction`` applied as the node applies it."""
        e = self.without_j + gain * (self.with_j - self.without_j)
        total = self.total_without_j + gain * (self.total_with_j - self.total_without_j)
        measured = self.energy_j - self.actual_j
        ratio = np.array([observed_ratio(m, t - x, f, prior_fraction) for m, t, x, f in
                          zip(measured.tolist(), total.tolist(), e.tolist(),
                              self.share.tolist(), strict=True)])
        return e * ratio - self.actual_j, self.half_j * ratio


@dataclass
class LooPoints:
    """Leave-one-out predictions of one class's member trips; ``size`` members."""

    size: int
    trips: list[LooTrip]


def leave_one_out(name: str, members: list[TripFeatures], build: Any, base: Route,
                  model: VehicleModel, profile: ProfileSettings, model_error_share: float,
                  nominal: float) -> LooPoints | None:
    """Predict each member trip of class ``name`` from the others (module docstring).

    Each member trip is predicted, every :data:`EVAL_PERIOD_S` of its own run, by the
    predictor of the class learned from the other members, with what the node would know
    then (position, air density, the online mass estimate), twice: with the trip's mass
    offset from the load profile carried forward and without it (the class's load profile
    alone). None with fewer than :data:`MIN_LOO_TRIPS` members or no measured power.
    """
    if len(members) < MIN_LOO_TRIPS or any(f.eval_points is None for f in members):
        return None
    z = coverage_z(nominal)
    out = []
    for k, trip in enumerate(members):
        fold = build(name, [f for j, f in enumerate(members) if j != k])
        pred = EnergyToGoPredictor(base, model, profile, fold)
        plain = EnergyToGoPredictor(base, model, profile, fold)
        assert pred.learned is not None and trip.eval_points is not None
        reference = pred.learned.reference
        with_mass, without, halves, t_with, t_without = [], [], [], [], []
        rho_plain = math.nan
        for _t, pos, _actual, rho, mass, mass_std, fr in trip.eval_points.tolist():
            warm = math.isfinite(mass)
            pred.recompute_learned(reference, rho, (mass, mass_std, fr) if warm else None, pos)
            e = pred.energy_to_go_j(pos)
            lo, hi = pred.learned_band_j(pos, e, warm, model_error_share, z)
            if not abs(rho - rho_plain) <= 1e-3 * rho:   # the profile alone: rho only
                plain.recompute_learned(reference, rho, None, pos)
                rho_plain = rho
            with_mass.append(e)
            without.append(plain.energy_to_go_j(pos))
            t_with.append(pred.total_j)
            t_without.append(plain.total_j)
            halves.append(max(0.5 * (hi - lo), 1e-9))
        points = trip.eval_points
        out.append(LooTrip(trip.name, points[:, 2].copy(), np.array(without),
                           np.array(with_mass), np.array(t_without), np.array(t_with),
                           np.array(halves), points[:, 1] / base.length_m,
                           float(trip.measured_net_j or 0.0)))
    return LooPoints(len(members), out)


def mass_gain(points: list[LooPoints]) -> float:
    """How much of the trip's mass offset to carry forward [0..1], from leave-one-out.

    The prediction is close to linear in the carried offset, so the error at gain ``g`` is
    ``e0 + g (e1 - e0)``; the least-squares ``g`` over every point of every class, clipped.
    1 without leave-one-out points (the offset as estimated).
    """
    trips = [t for p in points for t in p.trips]
    if not trips:
        return 1.0
    e0 = np.concatenate([(t.without_j - t.actual_j) / _norm(t) for t in trips])
    e1 = np.concatenate([(t.with_j - t.actual_j) / _norm(t) for t in trips])
    d = e1 - e0
    den = float(d @ d)
    return float(np.clip(-float(e0 @ d) / den, 0.0, 1.0)) if den > 0.0 else 1.0


def _norm(trip: LooTrip) -> float:
    return abs(trip.energy_j) if trip.energy_j else 1.0


#: Candidate weights of the plan in the observed ratio (0: off), chosen leave-one-out.
PRIOR_FRACTIONS = (0.0, 2.0, 1.0, 0.5, 0.3, 0.2, 0.1)


def prior_fraction(points: list[LooPoints], gain: float) -> tuple[float, dict[float, float]]:
    """``energy_to_go.observed_ratio_prior_fraction`` for the learned route, leave-one-out.

    The candidate of :data:`PRIOR_FRACTIONS` with the lowest mean leave-one-out MAE (% of the
    trip energy) over the learning trips (ties to the larger weight of the learned profile);
    with the MAE of each. 0 (off) without points.
    """
    trips = [t for p in points for t in p.trips]
    if not trips:
        return 0.0, {}
    mae = {f0: float(np.mean([100.0 * float(np.mean(np.abs(t.errors_j(gain, f0)[0])))
                              / _norm(t) for t in trips])) for f0 in PRIOR_FRACTIONS}
    best = min(PRIOR_FRACTIONS, key=lambda f0: (round(mae[f0], 3), -(f0 or math.inf)))
    return best, mae


def calibrate_band(points: LooPoints | list[LooPoints], gain: float, nominal: float,
                   prior: float = 0.0) -> LooResult:
    """``band_scale``: the ``nominal`` quantile of ``|error| / half width`` over the points
    (errors at the mass ``gain`` and observed-ratio weight ``prior``), so that the band covers
    the nominal share of them, each class's points times its fold-to-class factor; with the
    per-trip MAE, coverage and width it gives.

    A list of classes' points gives one scale for them all (:func:`calibrate_bands`)."""
    groups = points if isinstance(points, list) else [points]
    errs = []
    adjusted = []
    for group in groups:
        # A fold learns from K - 1 trips, the class from K: its prediction error variance is
        # ~(1 + 1/K) / (1 + 1/(K - 1)) of the folds' (the mean of K trips vs K - 1).
        k = group.size
        fold_to_class = math.sqrt((1.0 + 1.0 / k) / (1.0 + 1.0 / (k - 1)))
        for t in group.trips:
            err, half = t.errors_j(gain, prior)
            errs.append((t.name, err, half, _norm(t)))
            adjusted.append(np.abs(err) / half * fold_to_class)
    scale = float(np.clip(np.quantile(np.concatenate(adjusted), nominal), 0.1, 10.0))
    trips = {}
    for trip_name, err, half, total in errs:
        trips[trip_name] = {
            'mae_pct_of_trip': 100.0 * float(np.mean(np.abs(err))) / total,
            'band_coverage': float(np.mean(np.abs(err) <= scale * half)),
            'band_mean_width_pct_of_trip': 100.0 * float(np.mean(2.0 * scale * half)) / total}
    return LooResult(scale, trips)


def calibrate_bands(points: dict[str, LooPoints], gain: float, nominal: float,
                    prior: float = 0.0) -> dict[str, LooResult]:
    """One ``band_scale`` for every class of the route, from all their leave-one-out points.

    The ratio ``|error| / half width`` is the error in units of each class's own band (its
    trip-to-trip spread, the adaptation and the model error): if those are right, it has one
    distribution in every class, and its nominal quantile is better estimated from the six
    learning trips together than from the three of one class (per class the scales of one
    route ranged 1.09-1.95 on a held-out draw of the SYNTHETIC set, with the same coverage
    pooled). Each class's result holds its own trips' coverage and width at that scale.
    """
    if not points:
        return {}
    pooled = calibrate_band(list(points.values()), gain, nominal, prior)
    return {name: LooResult(pooled.band_scale, {t.name: pooled.trips[t.name] for t in group.trips})
            for name, group in points.items()}


def learn(route: Route, trips: list[tuple[str, TripInput]], model: VehicleModel,
          settings: FilterSettings, profile: ProfileSettings,
          peak_hours: list[tuple[float, float]] | None = None,
          adapter: OnlineAdapter | None = None, model_error_share: float = 0.05,
          nominal_coverage: float = 0.9) -> LearnResult:
    """Learn the route's driving classes from trips (see module docstring).

    Args:
        route: The declared route.
        trips: ``(name, trip)`` pairs.
        model: The vehicle model (energy through the model on each trip's driving).
        settings: Speed-sample acceptance and filter settings.
        profile: Profile settings (grid step; fallback acceleration and deceleration).
        peak_hours: Peak windows of the time of day [h, UTC] to split the trips by (an
            override); None: the classes are found in the trips' durations
            (:func:`discover_split`) and their time-of-day windows from the trips' start
            times; empty: one class.
        adapter: The node's online adapter (``adaptation.*``) to learn what it estimates on
            these trips (the reference model of each class, the load profile); None: the
            declared model.
        model_error_share: ``energy_to_go.model_error_pct`` / 100 (the band's model term).
        nominal_coverage: ``energy_to_go.band_coverage_nominal`` (the leave-one-out target).

    Trips that do not match the route are left out and listed in ``refused`` with the reason.

    Raises:
        LearnError: No trip matches the route (the first reason is named).
    """
    length = route.length_m
    step_m = profile.step_m
    grid = np.unique(np.concatenate((np.arange(0.0, length, step_m), [length])))
    feats: list[TripFeatures] = []
    refused: list[tuple[str, str]] = []
    first: LearnError | None = None
    for name, trip in trips:
        try:
            feats.append(trip_features(name, trip, route, model, settings, grid, adapter))
        except LearnError as err:
            refused.append((name, str(err)))
            first = first or err
    if not feats:
        raise first or LearnError('no trips given')
    notes: list[str] = []
    if len(feats) == 1:
        notes.append('one trip: the spread between trips is unknown (the band uses the model '
                     'error only)')
    groups: dict[str, list[int]] = {ALL_CLASS: list(range(len(feats)))}
    schedule: list[tuple[str, list[tuple[float, float]]]] = []
    hours = [f.hour_of_day for f in feats]
    if peak_hours is not None:
        split = split_by_time_of_day(feats, peak_hours)
        how = 'the given peak hours'
    else:
        split = discover_split(feats)
        how = 'their durations (found, no peak hours given)'
    if split is not None:
        groups['peak'], groups['offpeak'] = split[0], split[1]
        if peak_hours is not None:
            schedule = [('peak', list(peak_hours)), ('offpeak', complement(peak_hours))]
        else:
            labels = ['peak' if k in split[0] else 'offpeak' for k in range(len(feats))]
            schedule = windows_from_trips(hours, labels)
        notes.append(f'trips differ systematically ({how}): peak ({len(split[0])} trips, mean '
                     f'{np.mean([feats[k].duration_s for k in split[0]]):.0f} s) and offpeak '
                     f'({len(split[1])} trips, mean '
                     f'{np.mean([feats[k].duration_s for k in split[1]]):.0f} s), Welch t '
                     f'{split[2]:.1f}: learned apart, by the time of day '
                     f'{format_class_schedule(schedule)}')
    elif len(feats) < 2 * MIN_CLASS_TRIPS:
        notes.append(f'{len(feats)} trips: too few to learn driving classes apart (at least '
                     f'{MIN_CLASS_TRIPS} trips per class): one class')
    elif peak_hours is None or peak_hours:
        notes.append(f'the trips do not differ systematically by {how} (or fewer than '
                     f'{MIN_CLASS_TRIPS} trips in a class): one class')
    # Rows: the route's own rows, the grid, and every class's event positions.
    event_s = [c[0] for idx in groups.values()
               for c in _class_columns('', [feats[k] for k in idx], grid, route)[2]]
    rows = np.unique(np.concatenate((route.s_m, grid, np.array(event_s, dtype=np.float64))))
    rows = rows[(rows >= 0.0) & (rows <= length)]
    base = _resample_route(route, rows)
    acc = [f.accel_mps2 for f in feats if math.isfinite(f.accel_mps2)]
    dec = [f.decel_mps2 for f in feats if math.isfinite(f.decel_mps2)]
    accel = float(np.median(acc)) if acc else math.nan
    decel = float(np.median(dec)) if dec else math.nan
    learned_profile = ProfileSettings(
        accel_mps2=accel if math.isfinite(accel) else profile.accel_mps2,
        decel_mps2=decel if math.isfinite(decel) else profile.decel_mps2,
        step_m=profile.step_m, stop_dwell_scale=profile.stop_dwell_scale)

    class_groups = [[feats[k] for k in idx] for name, idx in groups.items()
                    if name != ALL_CLASS or len(groups) == 1]
    persistence = mass_persistence(class_groups, grid)

    def build(name: str, members: list[TripFeatures]) -> DrivingClass:
        return _class_arrays(members, grid, route, rows, name, model, learned_profile, base,
                             persistence)

    classes = []
    points: dict[str, LooPoints] = {}
    for name, idx in groups.items():
        members = [feats[k] for k in idx]
        classes.append(build(name, members))
        check = (leave_one_out(name, members, build, base, model, learned_profile,
                               model_error_share, nominal_coverage)
                 if name != ALL_CLASS or len(groups) == 1 else None)
        if check is not None:
            points[name] = check
    gain = mass_gain(list(points.values()))
    prior, prior_mae = prior_fraction(list(points.values()), gain)
    loo = calibrate_bands(points, gain, nominal_coverage, prior)
    classes = [dataclasses.replace(c, mass_persistence=gain * np.asarray(c.mass_persistence),
                                   band_scale=loo[c.name].band_scale if c.name in loo
                                   else c.band_scale)
               for c in classes]
    if points:
        notes.append(f'leave-one-out over the learning trips: the online mass offset is '
                     f'carried forward with gain {gain:.2f}; observed-ratio prior fraction '
                     f'{prior:g} (MAE ' + ', '.join(f'{f0:g}: {m:.2f} %'
                                                    for f0, m in prior_mae.items())
                     + f'); band scale {next(iter(loo.values())).band_scale:.2f} (from '
                     + ('the ' + ' and '.join(loo) + ' trips together' if len(loo) > 1
                        else f'its {len(next(iter(points.values())).trips)} trips') + ')')
    if len(groups) > 1:
        # 'all' is only the fallback outside every class window: the widest class band.
        widest = max((c.band_scale for c in classes if c.name != ALL_CLASS), default=1.0)
        classes = [dataclasses.replace(c, band_scale=widest) if c.name == ALL_CLASS else c
                   for c in classes]
    if not loo and len(feats) > 1:
        notes.append(f'fewer than {MIN_LOO_TRIPS} trips per class (or no measured power): '
                     'the band is not calibrated leave-one-out (band_scale 1)')
    learned = route_with_classes(base, classes)
    result = LearnResult(learned, classes, schedule, accel, decel, feats, refused, notes,
                         {name: [feats[k].name for k in idx] for name, idx in groups.items()})
    result.loo = loo
    result.mass_gain = gain
    result.observed_prior_fraction = prior
    return result


def _with_energy_scale(cls: DrivingClass, route: Route, model: VehicleModel,
                       profile: ProfileSettings, members: list[TripFeatures],
                       grid: FloatArray) -> DrivingClass:
    """The class with ``energy_scale``: mean trip energy to go / the profile's (held at the end).

    Where the profile's energy to go falls below 5 % of the route's the last ratio is held
    (the ratio of two small numbers is noise).
    """
    rho = float(np.mean([f.rho_kg_m3 for f in members]))
    typical = cls.reference_model(model)
    pred = EnergyToGoPredictor(route, typical, profile, cls, rho_kg_m3=rho)
    profile_j = pred.table_j(typical, rho)
    assert pred.learned is not None
    own = np.interp(cls.s_m, pred.learned.s, profile_j / pred.learned.scale)
    measured = [f.measured_to_go_j for f in members]
    ref = ([m for m in measured if m is not None] if all(m is not None for m in measured)
           else [f.energy_to_go_j for f in members])
    trips = np.interp(cls.s_m, grid, np.mean(np.stack(ref), axis=0))
    reliable = own > 0.05 * max(float(own[0]), 1.0)
    scale = np.where(reliable, trips / np.where(reliable, own, 1.0), np.nan)
    last = np.maximum.accumulate(np.where(reliable, np.arange(len(scale)), 0))
    scale = np.clip(scale[last] if reliable.any() else np.ones(len(scale)), 0.5, 2.0)
    return dataclasses.replace(cls, energy_scale=_smooth(scale, 5))


def _resample_route(route: Route, rows: FloatArray) -> Route:
    """The declared route on new rows: same grade, limits and declared stops."""
    known = np.isfinite(route.elevation_m)
    elev = np.full(len(rows), np.nan)
    if known.sum() >= 2:
        elev = np.interp(rows, route.s_m[known], route.elevation_m[known])
        seg = np.clip(np.searchsorted(route.s_m, rows, side='right') - 1, 0, len(route.s_m) - 2)
        on_row = np.isin(rows, route.s_m)
        ok = (known[seg] & known[seg + 1]) | (on_row & known[np.searchsorted(route.s_m, rows)
                                                             .clip(0, len(route.s_m) - 1)])
        elev = np.where(ok, elev, np.nan)
    limit = route.speed_limit_at(rows)
    limit[-1] = route.speed_limit_mps[-1]
    dwell = np.zeros(len(rows))
    stop_s, stop_d = route.stops
    dwell[np.searchsorted(rows, stop_s)] = stop_d
    return Route(rows, elev, limit, dwell, grade_smoothing_m=route.grade_smoothing_m,
                 source=route.source)


def summary(result: LearnResult) -> dict[str, Any]:
    """JSON-ready summary of a learning run (``learn_route.json``)."""
    def finite(x: float | None) -> float | None:
        return None if x is None or not math.isfinite(x) else float(x)

    classes = {}
    for cls in result.classes:
        events = cls.stop_probability > 0.0
        trips = result.class_trips.get(cls.name, [])
        durations = [f.duration_s for f in result.trips if f.name in trips]
        classes[cls.name] = {
            'trips': trips,
            'mean_duration_s': finite(float(np.mean(durations))) if durations else None,
            'stop_events': int(events.sum()),
            'expected_stops': float(cls.stop_probability.sum()),
            'expected_dwell_s': float(np.sum(cls.stop_probability * cls.dwell_s)),
            'mean_cruise_speed_mps': float(np.mean(cls.speed_mps)),
            'energy_to_go_std_at_start_kwh': finite(float(cls.energy_std_j[0]) / J_PER_KWH),
            'spread_known': cls.spread_known,
            'ref_mass_kg': cls.ref_mass_kg,
            'load_change_along_route_kg': [float(np.min(cls.mass_offset_kg)),
                                           float(np.max(cls.mass_offset_kg))],
            'ref_rolling_resistance': cls.ref_rolling_resistance,
            'rolling_resistance_weight': cls.rolling_resistance_weight,
            'band_scale': cls.band_scale,
            'leave_one_out': (None if cls.name not in result.loo
                              else result.loo[cls.name].trips),
        }
    return {
        'route_length_m': result.route.length_m,
        'trips': [{'bag': f.name, 'hour_of_day_utc': f.hour_of_day, 'duration_s': f.duration_s,
                   'distance_m': f.distance_m, 'stop_events': len(f.events),
                   'model_net_kwh': f.model_net_j / J_PER_KWH,
                   'measured_net_kwh': None if f.measured_net_j is None
                   else f.measured_net_j / J_PER_KWH,
                   'class': next((c for c in ('peak', 'offpeak')
                                  if f.name in result.class_trips.get(c, [])), ALL_CLASS),
                   'adapted_mass_kg': finite(f.adapted_mass_kg),
                   'adapted_rolling_resistance': finite(f.adapted_rolling_resistance)}
                  for f in result.trips],
        'refused': [{'bag': b, 'reason': r} for b, r in result.refused],
        'classes': classes,
        'energy_to_go.classes': result.schedule_text,
        'accel_mps2': finite(result.accel_mps2),
        'decel_mps2': finite(result.decel_mps2),
        'mass_offset_gain': result.mass_gain,
        'energy_to_go.observed_ratio_prior_fraction': result.observed_prior_fraction,
        'notes': list(result.notes),
    }
