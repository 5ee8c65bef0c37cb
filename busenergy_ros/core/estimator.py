"""The estimator shared by the live node and ``replay``: state, filtering, energy accounting.

:class:`StreamingEstimator` takes one message at a time (speed, measured DC power, weather),
exactly as the node's callbacks deliver them, and keeps everything the node needs: the causal
derivative filter, the position along the route, cumulative predicted and measured energies and
rejection counters. :func:`predict_trip` evaluates a whole trip at once with numpy and gives the
same predictions (test: equal to 1e-9 relative).

Causal derivative filter: at each accepted speed sample k, fit a least-squares line through
the last N accepted samples of the current segment (``estimator.derivative_window_samples``).
The model is evaluated at the centre of that window, ``t_model = mean(t_window)``: speed = the
window's mean speed, acceleration = the line's slope, position = the position at ``t_model``.
Speed and acceleration are then exact for a constant acceleration, and they belong to the same
instant: a causal filter cannot avoid a delay, but a *consistent* delay of (N - 1)/2 sample
periods (0.5 s with N = 11 at 10 Hz) shifts the predicted power in time without biasing the
energy. Pairing the end-of-window speed with the (necessarily delayed) slope instead was measured
on the bundled synthetic trip to over-predict discharged energy by +7.2 % and under-predict
regenerated energy by -11.5 % (centre: +2.1 % and -4.7 %; power RMSE 21 vs 12 kW): at a braking
onset the stale acceleration is paired with the high current speed. Every prediction carries
its ``t_model_s`` (plus ``estimator.power_lag_s`` when the measured power is known to lag the
speed signal); comparisons with measured power are made at that time.
A new segment (filter restart) begins after a gap longer than ``estimator.max_gap_s``; nothing
is integrated across a gap.

Position along the route: trapezoidal integral of the accepted (clamped) speed samples.

Energy accounting (paper section 5): each predicted or measured power sample holds over the
interval since the previous sample of its stream; positive parts add to ``discharged``, negative
parts to ``regenerated`` (kept as a positive magnitude); ``net = discharged - regenerated``.
"""
from __future__ import annotations

import copy
import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np
import numpy.typing as npt

from busenergy_ros.core.atmosphere import (STANDARD_PRESSURE_PA, STANDARD_RELATIVE_HUMIDITY,
                                           STANDARD_TEMPERATURE_C, air_density_kg_m3,
                                           air_density_scalar)
from busenergy_ros.core.model import VehicleModel
from busenergy_ros.core.params import ParamsFile
from busenergy_ros.core.route import Route

FloatArray = npt.NDArray[np.float64]

# Plausibility bounds for weather samples (outside: rejected and counted).
TEMPERATURE_RANGE_C = (-60.0, 70.0)
PRESSURE_RANGE_PA = (50_000.0, 115_000.0)
HUMIDITY_RANGE = (0.0, 1.0)


@dataclass(frozen=True)
class FilterSettings:
    """Sample acceptance and derivative-filter settings (``estimator.*`` parameters)."""

    window_samples: int = 11
    max_gap_s: float = 1.0
    max_speed_mps: float = 40.0
    negative_speed_tolerance_mps: float = 0.2
    max_abs_power_w: float = 1.0e6
    power_lag_s: float = 0.0

    @classmethod
    def from_params(cls, params: ParamsFile | Mapping[str, Any]) -> FilterSettings:
        """Read the ``estimator.*`` parameters."""
        v = params.values if isinstance(params, ParamsFile) else params
        return cls(window_samples=v['estimator.derivative_window_samples'],
                   max_gap_s=v['estimator.max_gap_s'],
                   max_speed_mps=v['estimator.max_speed_mps'],
                   negative_speed_tolerance_mps=v['estimator.negative_speed_tolerance_mps'],
                   max_abs_power_w=v['estimator.max_abs_power_w'],
                   power_lag_s=v['estimator.power_lag_s'])


@dataclass
class EnergyTotals:
    """Cumulative energy [J]: discharged and regenerated (positive magnitude) kept apart."""

    discharged_j: float = 0.0
    regenerated_j: float = 0.0

    @property
    def net_j(self) -> float:
        """Discharged minus regenerated [J]."""
        return self.discharged_j - self.regenerated_j

    def add(self, power_w: float, dt_s: float) -> None:
        """Add ``power_w`` held for ``dt_s``."""
        if power_w >= 0.0:
            self.discharged_j += power_w * dt_s
        else:
            self.regenerated_j -= power_w * dt_s


@dataclass
class Counters:
    """Rejected and otherwise notable samples since the start (or the last reset)."""

    velocity_accepted: int = 0
    velocity_rejected: int = 0
    power_accepted: int = 0
    power_rejected: int = 0
    weather_rejected: int = 0
    gaps: int = 0
    last_reject_reason: str = ''

    @property
    def rejected(self) -> int:
        """All rejected samples."""
        return self.velocity_rejected + self.power_rejected + self.weather_rejected


def reject_speed_reason(t_s: float, v_mps: float, settings: FilterSettings) -> str:
    """Why a speed sample is unusable on its own ('' if it is usable)."""
    if not math.isfinite(t_s):
        return 'non-finite velocity stamp'
    if not math.isfinite(v_mps):
        return 'non-finite speed'
    if v_mps <= -settings.negative_speed_tolerance_mps:
        return f'negative speed {v_mps:.3g} m/s'
    if v_mps > settings.max_speed_mps:
        return f'absurd speed {v_mps:.3g} m/s'
    return ''


@dataclass
class SampleResult:
    """What one accepted speed sample produced (the model is evaluated at ``t_model_s``)."""

    t_s: float
    t_model_s: float
    predicted_power_w: float
    speed_mps: float
    accel_mps2: float
    position_m: float
    grade: float
    restarted: bool


@dataclass
class StreamingEstimator:
    """One-sample-at-a-time estimator with the node's state (see module docstring)."""

    model: VehicleModel
    route: Route | None = None
    settings: FilterSettings = field(default_factory=FilterSettings)

    def __post_init__(self) -> None:
        self._temperature_c: float | None = None
        self._pressure_pa: float | None = None
        self._humidity: float | None = None
        self.rho_kg_m3 = air_density_scalar(STANDARD_TEMPERATURE_C, STANDARD_PRESSURE_PA,
                                            STANDARD_RELATIVE_HUMIDITY)
        self.reset()

    @classmethod
    def from_params(cls, params: ParamsFile, route: Route | None = None,
                    load_route: bool = True) -> StreamingEstimator:
        """Build model, route (from ``route_file`` unless given) and settings from parameters."""
        model = VehicleModel.from_params(params)
        if route is None and load_route:
            path = params.resolve('route_file')
            if path is not None:
                route = Route.from_csv(path, params['route.grade_smoothing_m'])
        return cls(model=model, route=route, settings=FilterSettings.from_params(params))

    # ---- state -------------------------------------------------------------------------
    _SHARED = ('model', 'route', 'settings')

    def snapshot(self) -> dict[str, Any]:
        """A copy of the trip state (filter, position, energies, counters, weather).

        Model, route and settings are shared, not copied. :meth:`restore` undoes every sample
        processed since (the live estimator uses it to take back an outlier stamp).
        """
        return {k: copy.copy(v) for k, v in self.__dict__.items() if k not in self._SHARED}

    def restore(self, state: dict[str, Any]) -> None:
        """Return to a :meth:`snapshot` (which stays usable)."""
        self.__dict__.update({k: copy.copy(v) for k, v in state.items()})

    def reset(self) -> None:
        """Forget the trip: filter, position, energies, counters (weather is kept)."""
        self._window: deque[tuple[float, float]] = deque(maxlen=self.settings.window_samples)
        self.t_last_s: float | None = None
        self.v_last_mps = 0.0
        self.position_m = 0.0
        self.distance_m = 0.0
        self.predicted = EnergyTotals()
        self.measured = EnergyTotals()
        self.power_t_last_s: float | None = None
        self.last_measured_power_w: float | None = None
        self.last_predicted_power_w: float | None = None
        self.counters = Counters()

    @property
    def window_full(self) -> bool:
        """True once the derivative filter holds N samples since its last restart."""
        return len(self._window) == self.settings.window_samples

    # ---- weather -----------------------------------------------------------------------
    @property
    def weather_source(self) -> str:
        """'measured' (all three), 'partial' (some: standard values for the rest), 'standard'."""
        have = [x is not None for x in (self._temperature_c, self._pressure_pa, self._humidity)]
        return 'measured' if all(have) else ('partial' if any(have) else 'standard')

    def _update_rho(self) -> None:
        self.rho_kg_m3 = air_density_scalar(
            STANDARD_TEMPERATURE_C if self._temperature_c is None else self._temperature_c,
            STANDARD_PRESSURE_PA if self._pressure_pa is None else self._pressure_pa,
            STANDARD_RELATIVE_HUMIDITY if self._humidity is None else self._humidity)

    def _weather_ok(self, value: float, bounds: tuple[float, float], what: str) -> bool:
        if math.isfinite(value) and bounds[0] <= value <= bounds[1]:
            return True
        self.counters.weather_rejected += 1
        self.counters.last_reject_reason = f'{what} {value!r} outside {bounds}'
        return False

    def on_temperature(self, temperature_c: float) -> bool:
        """Ambient temperature [degC]; False (counted) if implausible."""
        if not self._weather_ok(temperature_c, TEMPERATURE_RANGE_C, 'temperature'):
            return False
        self._temperature_c = temperature_c
        self._update_rho()
        return True

    def on_pressure(self, pressure_pa: float) -> bool:
        """Ambient static pressure [Pa]; False (counted) if implausible."""
        if not self._weather_ok(pressure_pa, PRESSURE_RANGE_PA, 'pressure'):
            return False
        self._pressure_pa = pressure_pa
        self._update_rho()
        return True

    def on_humidity(self, relative_humidity: float) -> bool:
        """Relative humidity [0..1]; False (counted) if implausible."""
        if not self._weather_ok(relative_humidity, HUMIDITY_RANGE, 'relative humidity'):
            return False
        self._humidity = relative_humidity
        self._update_rho()
        return True

    # ---- measured power ----------------------------------------------------------------
    def on_power(self, t_s: float, power_w: float) -> bool:
        """Measured DC power [W] at ``t_s``; accumulates measured energy. False if rejected."""
        reason = ''
        if not (math.isfinite(t_s) and math.isfinite(power_w)):
            reason = 'non-finite dc_power sample'
        elif abs(power_w) > self.settings.max_abs_power_w:
            reason = f'dc_power spike {power_w:.3g} W'
        elif self.power_t_last_s is not None and t_s < self.power_t_last_s:
            # Equal times are kept (dt = 0): a Float64 has no stamp, and two samples received
            # between two ticks of a simulated clock share one receive time.
            reason = 'dc_power time going backwards'
        if reason:
            self.counters.power_rejected += 1
            self.counters.last_reject_reason = reason
            return False
        if self.power_t_last_s is not None:
            dt = t_s - self.power_t_last_s
            if dt <= self.settings.max_gap_s:
                self.measured.add(power_w, dt)
        self.power_t_last_s = t_s
        self.last_measured_power_w = power_w
        self.counters.power_accepted += 1
        return True

    # ---- speed -------------------------------------------------------------------------
    def on_velocity(self, t_s: float, v_mps: float) -> SampleResult | None:
        """Process one speed sample; the prediction, or None if the sample was rejected."""
        reason = reject_speed_reason(t_s, v_mps, self.settings)
        if not reason and self.t_last_s is not None and t_s <= self.t_last_s:
            reason = 'velocity stamp not increasing'
        if reason:
            self.counters.velocity_rejected += 1
            self.counters.last_reject_reason = reason
            return None
        v = v_mps if v_mps > 0.0 else 0.0
        dt = 0.0 if self.t_last_s is None else t_s - self.t_last_s
        restarted = self.t_last_s is None or dt > self.settings.max_gap_s
        if restarted:
            if self.t_last_s is not None:
                self.counters.gaps += 1
            self._window.clear()
        else:
            step = 0.5 * (self.v_last_mps + v) * dt
            self.position_m += step
            self.distance_m += step
        self._window.append((t_s, v))
        v_hat, a_hat, lag = _line_fit_centre(self._window, t_s)
        s_model = self.position_m + lag * v_hat
        grade = self.route.grade_scalar(s_model) if self.route is not None else 0.0
        power = self.model.power_scalar(v_hat, a_hat, grade, self.rho_kg_m3)
        if not restarted:
            self.predicted.add(power, dt)
        self.t_last_s = t_s
        self.v_last_mps = v
        self.last_predicted_power_w = power
        self.counters.velocity_accepted += 1
        return SampleResult(t_s, t_s + lag + self.settings.power_lag_s, power, v_hat, a_hat,
                            s_model, grade, restarted)


def _line_fit_centre(window: deque[tuple[float, float]],
                     t_end: float) -> tuple[float, float, float]:
    """Mean speed, least-squares slope and centre time (relative to ``t_end``, <= 0) of a window.

    One pass over the window with times taken relative to ``t_end`` (so the sums stay small
    and the single-pass variance formula loses no precision).
    """
    n = len(window)
    if n == 1:
        return window[0][1], 0.0, 0.0
    sx = sy = sxx = sxy = 0.0
    for t, v in window:
        x = t - t_end
        sx += x
        sy += v
        sxx += x * x
        sxy += x * v
    mean_x = sx / n
    mean_y = sy / n
    return mean_y, (sxy - sx * mean_y) / (sxx - sx * mean_x), mean_x


# ---- whole-trip (vectorised) evaluation ----------------------------------------------------
@dataclass
class TripPrediction:
    """Per-sample results of :func:`predict_trip` (arrays over the accepted speed samples)."""

    accepted: npt.NDArray[np.bool_]  # over the input samples
    t_s: FloatArray
    t_model_s: FloatArray
    speed_mps: FloatArray
    accel_mps2: FloatArray
    position_m: FloatArray
    grade: FloatArray
    rho_kg_m3: FloatArray
    power_w: FloatArray
    restarted: npt.NDArray[np.bool_]
    predicted: EnergyTotals


def accept_speed_samples(t_s: FloatArray, v_mps: FloatArray,
                         settings: FilterSettings) -> npt.NDArray[np.bool_]:
    """Vectorised twin of the streaming acceptance rule (validity and increasing stamps)."""
    with np.errstate(invalid='ignore'):
        valid = (np.isfinite(t_s) & np.isfinite(v_mps)
                 & (v_mps > -settings.negative_speed_tolerance_mps)
                 & (v_mps <= settings.max_speed_mps))
    t_valid = np.where(valid, t_s, -np.inf)
    prior_max = np.concatenate(([-np.inf], np.maximum.accumulate(t_valid)[:-1]))
    accepted: npt.NDArray[np.bool_] = valid & (t_s > prior_max)
    return accepted


def line_fit_centre_vectorized(t_s: FloatArray, v_mps: FloatArray,
                               restarted: npt.NDArray[np.bool_],
                               window: int) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Vectorised twin of the streaming derivative filter: mean speed, slope, centre offset."""
    n = len(t_s)
    seg_start = np.maximum.accumulate(np.where(restarted, np.arange(n), 0))
    offsets = np.arange(window - 1, -1, -1)  # oldest first, newest last
    idx = np.arange(n)[:, None] - offsets[None, :]
    member = idx >= seg_start[:, None]
    idx_c = np.maximum(idx, 0)
    x = np.where(member, t_s[idx_c] - t_s[:, None], 0.0)
    y = np.where(member, v_mps[idx_c], 0.0)
    count = member.sum(axis=1).astype(np.float64)
    sx = x.sum(axis=1)
    sy = y.sum(axis=1)
    sxx = (x * x).sum(axis=1)
    sxy = (x * y).sum(axis=1)
    mean_x = sx / count
    mean_y = sy / count
    single = count < 2
    denom = np.where(single, 1.0, sxx - sx * mean_x)
    slope = np.where(single, 0.0, (sxy - sx * mean_y) / denom)
    return mean_y, slope, np.where(single, 0.0, mean_x)


def nearest_samples(t_query: FloatArray, t_s: FloatArray, values: FloatArray,
                    max_dt_s: float) -> FloatArray:
    """Value of the sample nearest in time to each query (NaN if none within ``max_dt_s``)."""
    if len(t_s) == 0:
        return np.full(len(t_query), np.nan)
    if len(t_s) == 1:
        single: FloatArray = np.where(np.abs(t_s[0] - t_query) <= max_dt_s, values[0], np.nan)
        return single
    hi = np.clip(np.searchsorted(t_s, t_query), 1, max(len(t_s) - 1, 1))
    lo = hi - 1
    pick = np.where(np.abs(t_s[hi] - t_query) < np.abs(t_query - t_s[lo]), hi, lo)
    out: FloatArray = np.where(np.abs(t_s[pick] - t_query) <= max_dt_s, values[pick], np.nan)
    return out


def weather_at(t_query_s: FloatArray, t_s: FloatArray, values: FloatArray,
               bounds: tuple[float, float], standard: float) -> FloatArray:
    """Zero-order hold of the latest plausible weather sample at or before each query time."""
    ok = np.isfinite(values) & (values >= bounds[0]) & (values <= bounds[1])
    t_ok, v_ok = t_s[ok], values[ok]
    if len(t_ok) == 0:
        return np.full(len(t_query_s), standard)
    idx = np.searchsorted(t_ok, t_query_s, side='right') - 1
    out: FloatArray = np.where(idx >= 0, v_ok[np.maximum(idx, 0)], standard)
    return out


def rho_at(t_query_s: FloatArray, temperature: tuple[FloatArray, FloatArray] | None = None,
           pressure: tuple[FloatArray, FloatArray] | None = None,
           humidity: tuple[FloatArray, FloatArray] | None = None) -> FloatArray:
    """Air density [kg/m^3] at query times from (times, values) weather series (held)."""
    empty = (np.empty(0), np.empty(0))
    temp = weather_at(t_query_s, *(temperature or empty), TEMPERATURE_RANGE_C,
                      STANDARD_TEMPERATURE_C)
    pres = weather_at(t_query_s, *(pressure or empty), PRESSURE_RANGE_PA, STANDARD_PRESSURE_PA)
    hum = weather_at(t_query_s, *(humidity or empty), HUMIDITY_RANGE,
                     STANDARD_RELATIVE_HUMIDITY)
    return air_density_kg_m3(temp, pres, hum)


def predict_trip(model: VehicleModel, t_s: npt.ArrayLike, v_mps: npt.ArrayLike,
                 rho_kg_m3: npt.ArrayLike | float, route: Route | None = None,
                 settings: FilterSettings | None = None) -> TripPrediction:
    """Evaluate a whole trip at once (vectorised twin of :class:`StreamingEstimator`).

    Args:
        model: The vehicle model.
        t_s: Speed sample times [s] (in arrival order).
        v_mps: Speed samples [m/s].
        rho_kg_m3: Air density per input sample [kg/m^3] or one value.
        route: Route for the grade, or None (flat).
        settings: Acceptance and filter settings.
    """
    settings = settings or FilterSettings()
    t_all = np.asarray(t_s, dtype=np.float64)
    v_all = np.asarray(v_mps, dtype=np.float64)
    accepted = accept_speed_samples(t_all, v_all, settings)
    t = t_all[accepted]
    v = np.maximum(v_all[accepted], 0.0)
    rho_all = np.broadcast_to(np.asarray(rho_kg_m3, dtype=np.float64), t_all.shape)
    rho = np.ascontiguousarray(rho_all[accepted])
    dt = np.diff(t, prepend=np.nan)
    restarted = ~(dt <= settings.max_gap_s)
    step = np.where(restarted, 0.0, 0.5 * (np.concatenate(([0.0], v[:-1])) + v)
                    * np.where(restarted, 0.0, dt))
    position = np.cumsum(step)
    v_hat, a_hat, lag = line_fit_centre_vectorized(t, v, restarted, settings.window_samples)
    position = position + lag * v_hat
    grade = route.grade_at(position) if route is not None else np.zeros_like(t)
    power = model.power_w(v_hat, a_hat, grade, rho)
    held = np.where(restarted, 0.0, dt)
    totals = EnergyTotals(float(np.sum(np.maximum(power, 0.0) * held)),
                          float(np.sum(np.maximum(-power, 0.0) * held)))
    return TripPrediction(accepted, t, t + lag + settings.power_lag_s, v_hat, a_hat, position,
                          grade, rho, power, restarted, totals)


class ArrivalClock:
    """Sample times for a stream without stamps (``std_msgs/Float64``) from its receive times.

    A receive time carries the delivery jitter: under load, or with a simulated clock that
    advances in ticks, samples arrive in bursts and several share one receive time, so the
    energy integral ``sum(p_k (t_k - t_(k-1)))`` gives the wrong samples the time. This clock
    advances by the stream's own period instead — an exponential average (weight
    ``smoothing``) of the receive intervals — and stays within ``max_lag_s`` of the receive
    time (it is pulled back to that band, so it cannot drift). A receive time more than
    ``max_gap_s`` after the last one, or before it, restarts it at the receive time.
    """

    def __init__(self, smoothing: float = 1.0 / 16.0, max_lag_s: float = 0.5,
                 max_gap_s: float = 1.0) -> None:
        self.smoothing = smoothing
        self.max_lag_s = max_lag_s
        self.max_gap_s = max_gap_s
        self.reset()

    def reset(self) -> None:
        """Forget the stream (e.g. after a trip reset)."""
        self._t: float | None = None
        self._last_receive = 0.0
        self._period: float | None = None

    def stamp(self, receive_s: float) -> float:
        """The sample time [s] for a sample received at ``receive_s`` [s]."""
        t = self._t
        if (t is None or receive_s - self._last_receive > self.max_gap_s
                or receive_s < self._last_receive):
            self._t = receive_s
            self._last_receive = receive_s
            self._period = None
            return receive_s
        interval = receive_s - self._last_receive
        period = self._period
        period = interval if period is None else period + self.smoothing * (interval - period)
        self._period = period
        self._last_receive = receive_s
        t_new = t + period
        lo, hi = receive_s - self.max_lag_s, receive_s + self.max_lag_s
        t_new = lo if t_new < lo else (hi if t_new > hi else t_new)
        self._t = t_new
        return t_new
