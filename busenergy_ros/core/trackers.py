"""Online trackers of trip effects: causal estimates from the measured power up to now.

A trip effect (passenger mass, an aux load, wind, rolling resistance) has another value on
every trip, so what carries over from a diagnosis to another trip -- or to the bus, live -- is
its *structure*; its value is estimated while the trip runs, from the measured DC power up to
each instant only. :class:`~busenergy_ros.core.live.LiveEstimator.track_effects` feeds every
tracker on each accepted speed sample (once the derivative window is full) and predicts with
the model the trackers describe now. The ``diagnose`` tool's ``--evaluate`` and the node's
online adaptation use these same classes.

- :class:`ScalarTracker`: Kalman filter of one model field on the model's sensitivity
  ``J = dP/dtheta`` (central difference through the full model), with forgetting, an outlier
  gate on the innovations' own spread (:data:`GATE_SIGMAS`) and a CUSUM change detector: a
  run of innovations of one sign (a step: the HVAC switching on) re-opens the covariance so
  the estimate follows the step at once. A tracker of a steady regime (cruise: rolling
  resistance, wind) uses a sample only when every sample within ``steady_s`` of it is in that
  regime too, so it waits ``steady_s``: the filter's acceleration is a 2.6 s average (the
  defaults), and the first second of a launch or of a braking still reads as cruise
  (|a| < 0.3 m/s^2) while the power at that instant already climbs or falls.
- :class:`MassTracker`: an :class:`~busenergy_ros.core.adaptation.OnlineAdapter` (RLS on the
  wheel force; the ``mass`` effect's holds f_r at the model's value); doors open only at
  stops, so after every standstill of at least :data:`MIN_STOP_S` the mass covariance is
  re-opened (:meth:`OnlineAdapter.open_doors`): the estimate follows the load per
  stop-to-stop segment, and only there.

Per-sample work is plain Python arithmetic (three scalar model evaluations per tracker).
"""
from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

from busenergy_ros.core.adaptation import WARMUP_SAMPLES, OnlineAdapter
from busenergy_ros.core.model import VehicleModel

MIN_STOP_S = 2.0
CUSUM_DRIFT = 0.5      # per-sample allowance of the normalized innovation
CUSUM_LIMIT = 12.0     # alarm level of the CUSUM (normalized units)
DOOR_MASS_STD_KG = 2500.0
#: Outlier gate of a tracker without the change detector: an innovation beyond this many
#: standard deviations is skipped. The standard deviation is the larger of the Kalman one
#: (the power sensor's noise and the estimate's) and the innovations' own robust spread
#: (mean absolute innovation, each clipped at the gate, over the last
#: :data:`GATE_SPREAD_SAMPLES` used samples, times sqrt(pi/2)). On cruise the model's misfit
#: (acceleration noise and the transients that pass as cruise) is several times the sensor's
#: 1 kW and skewed: gated on the sensor's noise alone, the rolling-resistance tracker skipped
#: mostly the positive innovations and ended 5 % low (SYNTHETIC scenario
#: `rolling_resistance`, evaluation trip: net -2.6 % after the loop; -1.8 % with the spread).
GATE_SIGMAS = 5.0
GATE_SPREAD_SAMPLES = 200
_MEAN_ABS_TO_STD = math.sqrt(math.pi / 2.0)


@dataclass(frozen=True)
class TrackerSample:
    """One sample as the trackers see it (all at the estimator's window centre).

    Attributes:
        t_s: Time [s].
        speed_mps: Filtered speed (0 at standstill) [m/s].
        accel_mps2: Filtered acceleration [m/s^2].
        grade: Road grade (rise over run) [-].
        rho_kg_m3: Air density [kg/m^3].
        power_w: Measured DC power [W].
    """

    t_s: float
    speed_mps: float
    accel_mps2: float
    grade: float
    rho_kg_m3: float
    power_w: float


class EffectTracker(Protocol):
    """What :meth:`LiveEstimator.track_effects` needs of a tracker."""

    name: str
    #: Which measured power each sample carries: ``'centre'``, the power at the filter's window
    #: centre (the instant speed and acceleration refer to), or ``'newest'``, the newest power
    #: sample (:meth:`LiveEstimator.track_effects`; the choice is explained in ``live.py``).
    power_pairing: str

    def changes(self) -> dict[str, float]:
        """Model fields to predict with now (SI)."""

    def update(self, model: VehicleModel, sample: TrackerSample) -> None:
        """Use one sample; ``model`` is the model predicting now (all trackers applied)."""

    def reset(self) -> None:
        """Back to the starting value (a new trip)."""

    def change_times_s(self) -> list[float]:
        """Times a change (step, door opening) was detected [s]."""


class ScalarTracker:
    """Kalman estimate of one model field from the measured power (module docstring).

    Args:
        name: Effect name.
        field: The :class:`VehicleModel` field tracked.
        theta0: Starting value (SI).
        std0: Prior standard deviation (SI).
        step: Finite-difference step for the sensitivity (SI).
        noise_w: Power noise standard deviation [W].
        bounds: Clamp of the estimate.
        use: Which samples inform it: ``use(speed_mps, accel_mps2, power_w)``.
        forgetting: Covariance inflation ``1 / forgetting`` per used sample.
        detect_steps: Run the CUSUM change detector.
        power_pairing: ``'newest'`` or ``'centre'`` (:class:`EffectTracker`).
        steady_s: Use a sample only once every sample within this time of it [s] has passed
            ``use`` (0: each sample as it comes).
    """

    def __init__(self, name: str, field: str, theta0: float, std0: float, step: float,
                 noise_w: float, bounds: tuple[float, float],
                 use: Callable[[float, float, float], bool], forgetting: float = 0.9995,
                 detect_steps: bool = False, power_pairing: str = 'newest',
                 steady_s: float = 0.0) -> None:
        if power_pairing not in ('newest', 'centre'):
            raise ValueError(f"power_pairing must be 'newest' or 'centre', not {power_pairing!r}")
        self.power_pairing = power_pairing
        self.steady_s = steady_s
        self.name = name
        self.field = field
        self.theta0 = theta0
        self.std0 = std0
        self.step = step
        self.r = noise_w * noise_w
        self.bounds = bounds
        self.use = use
        self.forgetting = forgetting
        self.detect_steps = detect_steps
        self.reset()

    def reset(self) -> None:
        """Back to the starting value and the prior covariance."""
        self.theta = self.theta0
        self.p = self.std0 * self.std0
        self.samples = 0
        self._g_hi = self._g_lo = 0.0
        self._abs_innovation = 0.0
        self._changes: list[float] = []
        # Samples of the last 2 steady_s, whether each passed use(), and those not yet decided.
        self._recent: deque[tuple[float, bool]] = deque()
        self._waiting: deque[TrackerSample] = deque()

    def changes(self) -> dict[str, float]:
        """``{field: estimate}``."""
        return {self.field: self.theta}

    def change_times_s(self) -> list[float]:
        """Times the CUSUM detected a step [s]."""
        return list(self._changes)

    def update(self, model: VehicleModel, sample: TrackerSample) -> None:
        """One Kalman step on the sample (skipped when ``use`` says no); with ``steady_s``, on
        each waiting sample whose neighbours within ``steady_s`` are now all known."""
        ok = self.use(sample.speed_mps, sample.accel_mps2, sample.power_w)
        if self.steady_s <= 0.0:
            if ok:
                self._step(model, sample)
            return
        t_new, span = sample.t_s, self.steady_s
        recent, waiting = self._recent, self._waiting
        if recent and t_new < recent[-1][0]:  # time went back (a new timeline): start over
            recent.clear()
            waiting.clear()
        recent.append((t_new, ok))
        if ok:
            waiting.append(sample)
        while waiting and waiting[0].t_s <= t_new - span:
            cand = waiting.popleft()
            t_c = cand.t_s
            if all(o for t, o in recent if abs(t - t_c) <= span):
                self._step(model, cand)
        while recent and recent[0][0] < t_new - 2.0 * span:
            recent.popleft()

    def _step(self, model: VehicleModel, sample: TrackerSample) -> None:
        v, a, p_meas = sample.speed_mps, sample.accel_mps2, sample.power_w
        g, rho = sample.grade, sample.rho_kg_m3
        f, th, h = self.field, self.theta, self.step
        p_hi = model.with_changes(**{f: th + h}).power_scalar(v, a, g, rho)
        p_lo = model.with_changes(**{f: th - h}).power_scalar(v, a, g, rho)
        jac = (p_hi - p_lo) / (2.0 * h)
        if jac == 0.0:
            return
        p_pred = model.with_changes(**{f: th}).power_scalar(v, a, g, rho)
        self.p /= self.forgetting
        e = p_meas - p_pred
        s = jac * jac * self.p + self.r
        if self.detect_steps and self.samples > 20:
            z = e / math.sqrt(s)
            self._g_hi = max(0.0, self._g_hi + z - CUSUM_DRIFT)
            self._g_lo = max(0.0, self._g_lo - z - CUSUM_DRIFT)
            if self._g_hi > CUSUM_LIMIT or self._g_lo > CUSUM_LIMIT:
                self._g_hi = self._g_lo = 0.0
                self.p = max(self.p, self.std0 * self.std0)
                s = jac * jac * self.p + self.r
                self._changes.append(sample.t_s)
        else:
            # Outlier gate on the larger of the Kalman and the innovations' own spread (the
            # running mean of |e| starts at 0 and takes the first innovation whole).
            limit = GATE_SIGMAS * max(math.sqrt(s), _MEAN_ABS_TO_STD * self._abs_innovation)
            self._abs_innovation += ((min(abs(e), limit) - self._abs_innovation)
                                     / min(self.samples + 1, GATE_SPREAD_SAMPLES))
            if abs(e) > limit and self.samples > 50:
                return
        k = self.p * jac / s
        self.theta = min(max(self.theta + k * e, self.bounds[0]), self.bounds[1])
        self.p *= (1.0 - k * jac)
        self.samples += 1


class MassTracker:
    """Passenger mass per stop-to-stop segment: the node's RLS adapter, re-opened at stops.

    Args:
        adapter: The RLS estimator (owned by this tracker).
        door_std_kg: Standard deviation of the load change at one stop [kg] (0: a constant
            mass over the trip).
    """

    name = 'mass'
    power_pairing = 'centre'

    def __init__(self, adapter: OnlineAdapter, door_std_kg: float = DOOR_MASS_STD_KG) -> None:
        self.adapter = adapter
        self.door_std_kg = door_std_kg
        self.reset()

    def reset(self) -> None:
        """Back to the declared mass."""
        self.adapter.reset()
        self._still_since: float | None = None
        self._still_last = 0.0
        self._changes: list[float] = []

    def changes(self) -> dict[str, float]:
        """``{'mass_kg': estimate}`` once the adapter is warm."""
        if self.adapter.samples_used >= WARMUP_SAMPLES:
            return {'mass_kg': self.adapter.mass_kg}
        return {}

    def change_times_s(self) -> list[float]:
        """Departure times after the stops where the doors could open [s]."""
        return list(self._changes)

    def update(self, model: VehicleModel, sample: TrackerSample) -> None:
        """Watch for stops; feed driving samples to the RLS adapter."""
        v = sample.speed_mps
        if v <= 0.0:
            if self._still_since is None:
                self._still_since = sample.t_s
            self._still_last = sample.t_s
            return
        if self._still_since is not None:
            if self._still_last - self._still_since >= MIN_STOP_S and self.door_std_kg > 0.0:
                self.adapter.open_doors(self.door_std_kg)
                self._changes.append(sample.t_s)
            self._still_since = None
        self.adapter.update(v, sample.accel_mps2, sample.grade, sample.rho_kg_m3,
                            sample.power_w, model=model)
