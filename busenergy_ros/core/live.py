"""The live core that the ``estimator`` node and ``replay`` both run (pure Python/numpy, no rclpy).

:class:`LiveEstimator` wraps the shared :class:`~busenergy_ros.core.estimator.StreamingEstimator`
(whose ``predicted_power`` is always the *declared* physics model) and adds:

- online adaptation of mass and rolling resistance from the measured ``dc_power``
  (:class:`~busenergy_ros.core.adaptation.OnlineAdapter`), fed on every accepted velocity sample
  that has a measured power sample within :data:`POWER_PAIRING_S`;
- energy to go along the route (:class:`~busenergy_ros.core.energy_to_go.EnergyToGoPredictor`),
  recomputed with the adapted model and the current air density every
  ``energy_to_go.recompute_period_s`` or when the mass estimate moved by more than 2 %; reading
  it at the current position is an O(1) plain-Python lookup;
- on a learned route (``learn_route``), the driving class that matches the time of day of the
  trip's first speed sample (``energy_to_go.classes``; :attr:`LiveEstimator.clock_offset_s`
  turns sample times into epoch seconds), and the band of :func:`energy_to_go.band_j
  <busenergy_ros.core.energy_to_go.band_j>`;
- the predicted state of charge at the route end from the ``battery`` topic, with its band;
- trip resets when the time goes backwards by more than ``estimator.reset_backwards_s`` (a bag
  restarted, a sim clock looped) -- but only on a consistent new timeline, never on one
  outlier: a sample that goes back that far is held until :data:`TIMELINE_CONFIRM_SAMPLES`
  consecutive samples continue from it (each after the previous by at most
  ``estimator.max_gap_s``); then the trip resets and the held samples are processed. Held
  samples followed by one that continues the old timeline were outliers: rejected, counted.
  A velocity sample that jumps forwards by more than ``max_gap_s`` is processed at once (a
  real gap: one prediction per message), but the estimator state before it is kept: if a
  later sample continues the old timeline (it lies between the two), the jump was an outlier
  and is taken back (:meth:`StreamingEstimator.restore`, the outlier counted as rejected).
  A velocity stamp more than ``estimator.max_future_s`` ahead of the clock (``now_s``) is
  rejected at once;
- the status record behind ``/diagnostics`` (:meth:`LiveEstimator.status`).

Per-message methods (``on_*``) are plain Python arithmetic; numpy runs only in
:meth:`LiveEstimator.maybe_recompute` when a recompute is due. No method raises on bad input:
bad samples are rejected, counted and reported.

Times: ``t_s`` of the ``on_*`` methods is the sample time the node has for the message (header
stamp, or the receive time for ``std_msgs/Float64``); ``now_s`` is the node clock (sim time in
replay). Staleness is ``now_s`` minus the last received sample time.
"""
from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

from busenergy_ros.core.adaptation import WARMUP_SAMPLES, OnlineAdapter
from busenergy_ros.core.constants import J_PER_KWH, NOISY_STILL_MAX_MPS, POWER_PAIRING_S
from busenergy_ros.core.energy_to_go import (ALL_CLASS, BAND_SIGMA, DrivingClass,
                                             EnergyToGoPredictor, ProfileSettings, coverage_z,
                                             driving_classes, observed_ratio,
                                             parse_class_schedule, pick_class)
from busenergy_ros.core.estimator import SampleResult, StreamingEstimator, reject_speed_reason
from busenergy_ros.core.model import STANDSTILL_SPEED_MPS, VehicleModel
from busenergy_ros.core.params import ParamError
from busenergy_ros.core.plausibility import (STANDSTILL_REGEN_MIN_S, SpeedSourcesMeter,
                                            speed_sign_inverted, split_checks)
from busenergy_ros.core.route import Route
from busenergy_ros.core.sampling import MIN_INTERVALS, WindowFit, window_fit
from busenergy_ros.core.settings import Settings
from busenergy_ros.core.trackers import EffectTracker, MassTracker, TrackerSample

OK, WARN, ERROR, STALE = 0, 1, 2, 3
#: The diagnostics tasks, one ``/diagnostics`` status each (``<node FQN>: <task>``).
TASKS = ('inputs', 'estimation', 'adaptation', 'energy to go')
POWER_BUFFER = 64
#: Intervals between predicted speed samples kept for the rate check of the diagnostics.
RATE_INTERVALS = 101
MASS_RECOMPUTE_SHARE = 0.02
INPUTS = ('velocity', 'dc_power', 'temperature', 'pressure', 'humidity', 'battery')
#: Consecutive samples that must continue a jumped-to timeline before it is believed.
TIMELINE_CONFIRM_SAMPLES = 3


def _median(values: Sequence[float] | deque[float]) -> float:
    """Median of a non-empty sequence (plain Python: no ``statistics`` import at start-up)."""
    xs = sorted(values)
    mid = len(xs) // 2
    return xs[mid] if len(xs) % 2 else 0.5 * (xs[mid - 1] + xs[mid])


@dataclass
class StatusRecord:
    """Data for one ``/diagnostics`` status.

    Attributes:
        level: 0 OK, 1 WARN, 2 ERROR, 3 STALE (the worst contributor; STALE ranks above
            ERROR as in ``diagnostic_msgs``).
        message: The non-OK reasons joined by ``'; '`` (``'OK'`` when there are none).
        values: Key values; every key carries its unit (``energy_used_kwh``); values are strings.
    """

    level: int
    message: str
    values: dict[str, str] = field(default_factory=dict)


def _fmt(x: float | None) -> str:
    if x is None or not math.isfinite(x):
        return 'nan'
    return f'{x:.6g}'


@dataclass
class _Snapshot:
    t_s: float
    received: tuple[int, ...]
    rejected: tuple[int, ...]
    resets: int


#: A charge / capacity this far above 1 still reads as full (a fresh pack's charge can exceed
#: its rated capacity a little); beyond it the message is rejected.
SOC_TOLERANCE = 0.05


class LiveEstimator:
    """Streaming estimator + adaptation + energy to go + status (see module docstring).

    Args:
        settings: The typed settings (:mod:`busenergy_ros.core.settings`), with the loss map
            and the route loaded (``settings.route.route``): no file is read here.
        route: Another route to use instead of the settings' one (named ``(given)``).
        adaptation: Override ``adaptation.enabled``.

    Raises:
        ParamError: ``energy_to_go.classes`` cannot be parsed.
    """

    def __init__(self, settings: Settings, route: Route | None = None, *,
                 adaptation: bool | None = None) -> None:
        if route is not None:
            settings = settings.with_route(route)
        self.settings = settings
        self.estimator = StreamingEstimator.from_settings(settings)
        self.route: Route | None = self.estimator.route
        self.model: VehicleModel = self.estimator.model
        ad, est, etg = settings.adaptation, settings.estimator, settings.energy_to_go
        self.adaptation_enabled = bool(ad.enabled if adaptation is None else adaptation)
        self.adapter = OnlineAdapter(self.model, settings.vehicle.max_payload_kg,
                                     ad.forgetting_factor, ad.initial_mass_std_kg)
        # The node's adaptation is the mass tracker diagnose uses (re-opened at stops).
        self.mass_tracker = MassTracker(self.adapter, ad.stop_mass_std_kg)
        self.reset_backwards_s: float = est.reset_backwards_s
        self.max_future_s: float = est.max_future_s
        # Samples held after a jump of their time, until the new timeline is confirmed.
        self._held_velocity: list[tuple[float, float]] = []
        self._held_power: list[tuple[float, float]] = []
        # After a forward jump of the velocity time: (state before it, time before it, time of
        # the jump, samples since that continued from the jump).
        self._jump: tuple[dict[str, Any], float, float, int] | None = None
        #: Called as ``listener(input, t_s, value, result)`` for every velocity sample the
        #: estimator accepted (``result``: its :class:`SampleResult`) and every accepted
        #: dc_power sample (``result`` None), in processing order -- including samples held
        #: and released at once when a new timeline is confirmed (replay records its series
        #: with it).
        self.sample_listener: Callable[[str, float, float, SampleResult | None], None] | None \
            = None
        self.recompute_period_s: float = etg.recompute_period_s
        self.model_error_pct: float = etg.model_error_pct
        self.observed_prior_fraction: float = etg.observed_ratio_prior_fraction
        self.stale_timeout_s: float = settings.diagnostics.stale_timeout_s
        self.window_s: float = settings.diagnostics.window_s
        usable_kwh = settings.battery.usable_energy_kwh
        self.usable_energy_j: float | None = (usable_kwh * J_PER_KWH if usable_kwh > 0.0
                                              else None)
        self.profile_settings = ProfileSettings.from_settings(etg)
        try:
            self.class_schedule = parse_class_schedule(etg.classes)
        except ValueError as err:
            raise ParamError(f'energy_to_go.classes: {err}') from err
        self.band_z = coverage_z(etg.band_coverage_nominal)
        #: Added to the sample times to get epoch seconds for the time of day (replay: the
        #: bag's start; the node's stamps are epoch times already).
        self.clock_offset_s = 0.0
        self.driving: dict[str, DrivingClass] = {}
        self._class_pending = True
        self.resets = 0
        self.trips_started = 1
        self.last_reset_reason = ''
        #: Where the route came from (diagnostics value ``route_file``): the file, '(given)'.
        self.route_source = ('' if self.route is None else '(given)' if route is not None
                             else str(settings.route.route_path))
        # Input bookkeeping (lasting, never reset).
        self._received = dict.fromkeys(INPUTS, 0)
        self._last_t: dict[str, float | None] = dict.fromkeys(INPUTS, None)
        self._t_first: float | None = None
        self._weather_ok = {'temperature': False, 'pressure': False, 'humidity': False}
        self._battery_rejected = 0
        self._offsets = [0, 0, 0]  # velocity, dc_power, weather rejected before resets
        self._gaps_offset = 0
        self._snapshots: deque[_Snapshot] = deque()
        # Recent accepted power samples (t, p) for pairing with the filter's centre time.
        self._power_buf: deque[tuple[float, float]] = deque(maxlen=POWER_BUFFER)
        # Intervals between the latest predicted speed samples: the rate check of the
        # diagnostics (sampling_fit).
        self._velocity_intervals: deque[float] = deque(maxlen=RATE_INTERVALS)
        self._velocity_prev_t: float | None = None
        # Two publishers interleaved on /velocity (replay's speed_checks.two_sources).
        self.speed_sources_meter = SpeedSourcesMeter()
        # Battery state.
        self.soc_now: float | None = None
        self.capacity_ah: float | None = None
        self.voltage_v: float | None = None
        # Energy to go.
        self.predictor: EnergyToGoPredictor | None = None
        self._t_recompute: float | None = None
        self._mass_used_kg = self.model.mass_kg
        self.recomputes = 0
        # Trip effects tracked online (track_effects): none by default.
        self._trackers: list[EffectTracker] = []
        #: Some tracker pairs its samples with the power at the window centre.
        self._centre_pairing = False
        if self.route is not None:
            self.predictor = self._make_predictor(self.route)
            self._recompute(None)

    # ---- learned driving classes -------------------------------------------------------
    def _make_predictor(self, route: Route) -> EnergyToGoPredictor:
        """The predictor for ``route``: its learned driving classes (if any) are read and,
        before the trip's first speed sample (no time of day yet), the class of every trip is
        used."""
        self.driving = driving_classes(route)
        first = ((ALL_CLASS if ALL_CLASS in self.driving else next(iter(self.driving)))
                 if self.driving else None)
        return EnergyToGoPredictor(route, self.model, self.profile_settings,
                                   self.driving[first] if first else None,
                                   rho_kg_m3=self.estimator.rho_kg_m3)

    @property
    def class_name(self) -> str | None:
        """The learned driving class in use (None: the planned profile of a declared route)."""
        return None if self.predictor is None else self.predictor.class_name

    def select_class(self, t_s: float) -> bool:
        """Use the driving class for the time of day of ``t_s + clock_offset_s``.

        Called on the first accepted speed sample of a trip; rebuilds and recomputes the table
        when the class changes. True if it changed.
        """
        self._class_pending = False
        if not self.driving or self.route is None or not math.isfinite(t_s):
            return False
        hour = ((t_s + self.clock_offset_s) % 86400.0) / 3600.0
        name = pick_class(self.class_schedule, list(self.driving), hour)
        if self.predictor is not None and name == self.predictor.class_name:
            return False
        self.predictor = EnergyToGoPredictor(self.route, self.model, self.profile_settings,
                                             self.driving[name],
                                             rho_kg_m3=self.estimator.rho_kg_m3)
        self._recompute(self._t_recompute)
        return True

    # ---- trip state --------------------------------------------------------------------
    def reset(self, reason: str) -> None:
        """Reset the trip state (filter, position, energies); the adaptation is kept.

        Rejection counts survive in the "since start" figures.
        """
        c = self.estimator.counters
        self._offsets[0] += c.velocity_rejected
        self._offsets[1] += c.power_rejected
        self._offsets[2] += c.weather_rejected
        self._gaps_offset += c.gaps
        self.estimator.reset()
        self._power_buf.clear()
        self._velocity_prev_t = None
        self.speed_sources_meter = SpeedSourcesMeter()
        self._jump = None  # the state before a jump belongs to the old trip
        self._class_pending = True
        for tracker in self._trackers:
            tracker.reset()
        if self._trackers:
            self.estimator.model = self.model
        self.resets += 1
        self.last_reset_reason = reason

    # ---- run-time control (``~/reset_trip`` and parameter changes of the node) ---------
    def reset_trip(self) -> None:
        """Start a new trip: position, energies and filter (as :meth:`reset`) and the
        trip-specific online estimates (mass and rolling resistance back to the declared
        values); the energy-to-go table is rebuilt for the whole route. Not counted in
        ``resets`` (those are unexpected time jumps)."""
        self.reset('new trip (reset_trip)')
        self.resets -= 1
        self.trips_started += 1
        self.adapter.reset()
        if self.predictor is not None:
            self._recompute(self._t_recompute)

    def set_aux_power_w(self, aux_power_w: float) -> None:
        """Change the constant auxiliary load [W] of the model (prediction, adaptation and
        energy to go); the energy-to-go table is rebuilt at once."""
        self._set_model(self.model.with_changes(aux_power_w=float(aux_power_w)))

    def _set_model(self, model: VehicleModel) -> None:
        self.model = model
        self.estimator.model = model
        self.adapter.declared = model
        if self.predictor is not None:
            self._recompute(self._t_recompute)

    def set_adaptation_enabled(self, enabled: bool) -> None:
        """Switch the online adaptation on or off (off: energy to go uses the declared model;
        the estimate is kept and resumes when switched on again)."""
        self.adaptation_enabled = bool(enabled)
        if self.predictor is not None:
            self._recompute(self._t_recompute)

    def set_route(self, route: Route | None, source: str = '') -> None:
        """Use another route (None: no route, no energy to go); the position along the route
        and the trip energies are kept. ``source`` names it in the diagnostics."""
        self.route = route
        self.estimator.route = route
        self.route_source = source
        self.predictor = None
        self.driving = {}
        if route is not None:
            self.predictor = self._make_predictor(route)
            self._recompute(self._t_recompute)
            t_last = self.estimator.t_last_s
            if t_last is not None:  # mid-trip: the class of this trip's time of day
                self.select_class(t_last)

    def set_profile_settings(self, settings: ProfileSettings) -> None:
        """New planned-speed-profile settings (``energy_to_go.accel_mps2`` ...): rebuilds the
        profile and the table."""
        self.profile_settings = settings
        self.set_route(self.route, self.route_source)

    def _timeline(self, held: list[tuple[float, float]], t_s: float, value: float,
                  t_last: float | None, forward_jump_s: float | None = None
                  ) -> tuple[list[tuple[float, float]], int, bool]:
        """Decide what to do with a sample at ``t_s`` given the stream's last accepted time.

        Returns:
            ``(samples to process now, outliers dropped, reset first)``; an empty list with
            ``reset first`` False means the sample is held.
        """
        gap_s = self.estimator.settings.max_gap_s
        back = t_last is not None and t_s < t_last - self.reset_backwards_s
        fwd = (t_last is not None and forward_jump_s is not None
               and t_s > t_last + forward_jump_s)
        dropped = 0
        if t_last is None and held:  # the trip was reset meanwhile: the held ones are kept
            if 0.0 < t_s - held[-1][0] <= gap_s:
                samples = [*held, (t_s, value)]
                held.clear()
                return samples, 0, False
            dropped = len(held)
            held.clear()
        if not (back or fwd):
            dropped = len(held)  # the held samples were outliers: the old timeline goes on
            held.clear()
            return [(t_s, value)], dropped, False
        if held and not 0.0 < t_s - held[-1][0] <= gap_s:
            dropped = len(held)
            held.clear()
        held.append((t_s, value))
        if len(held) < TIMELINE_CONFIRM_SAMPLES:
            return [], dropped, False
        samples = list(held)
        held.clear()
        return samples, dropped, back

    def _timeline_reset(self, t_last: float | None, t_new: float) -> None:
        if t_last is not None:
            self.reset(f'time went backwards by {t_last - t_new:.3g} s: trip state reset')

    def _seen(self, name: str, t_s: float) -> None:
        self._received[name] += 1
        if math.isfinite(t_s):
            self._last_t[name] = t_s
            if self._t_first is None:
                self._t_first = t_s

    # ---- trip effects tracked online ---------------------------------------------------
    def track_effects(self, trackers: Sequence[EffectTracker]) -> None:
        """Track trip effects online and predict with them (e.g. learned by ``diagnose``).

        From now on, each prediction uses the declared model with the trackers' current values
        (:meth:`tracked_changes`), and every accepted speed sample with a paired measured power
        (once the derivative window is full) updates each tracker -- causally, from the power
        measured up to that instant. :meth:`reset` resets them with the trip.

        Args:
            trackers: The trackers (:mod:`busenergy_ros.core.trackers`); empty = stop tracking.
        """
        self._trackers = list(trackers)
        self._centre_pairing = any(t.power_pairing == 'centre' for t in self._trackers)
        self.estimator.model = self._tracked_model()

    @property
    def trackers(self) -> tuple[EffectTracker, ...]:
        """The trip-effect trackers in use."""
        return tuple(self._trackers)

    def tracked_changes(self) -> dict[str, float]:
        """Model fields the trackers set now (SI; empty without trackers)."""
        out: dict[str, float] = {}
        for tracker in self._trackers:
            out.update(tracker.changes())
        return out

    def _tracked_model(self) -> VehicleModel:
        changes = self.tracked_changes()
        return self.model.with_changes(**changes) if changes else self.model

    # ---- inputs ------------------------------------------------------------------------
    def on_velocity(self, t_s: float, v_mps: float,
                    now_s: float | None = None) -> SampleResult | None:
        """One speed sample [m/s] at ``t_s`` [s]; the prediction, or None if rejected or held.

        ``now_s`` is the clock of the receiver (the node clock; the log time in replay): a
        stamp more than ``estimator.max_future_s`` ahead of it is rejected. A stamp that jumps
        is held until the new timeline is confirmed (module docstring).

        Once the derivative filter's window is full, also feeds the adapter: the estimator's
        speed, acceleration and grade (all at its window centre ``t_model_s``) with the measured
        power interpolated at ``t_model_s`` (a power sample within :data:`POWER_PAIRING_S` of it
        is needed).
        """
        est = self.estimator
        if self._stamp_ahead('velocity', t_s, now_s):
            return None
        if reject_speed_reason(t_s, v_mps, est.settings):
            self._seen('velocity', t_s)
            return est.on_velocity(t_s, v_mps)  # rejected and counted there
        if self._jump is not None:
            state, t_before, t_jump, continued = self._jump
            if t_s > t_jump:
                continued += 1
                self._jump = (None if continued >= TIMELINE_CONFIRM_SAMPLES - 1
                              else (state, t_before, t_jump, continued))
            elif t_s > t_before:  # back to the old timeline: the jump was one outlier
                c = est.counters  # rejections since the jump stay counted (all inputs)
                rejected = (c.velocity_rejected, c.power_rejected, c.weather_rejected)
                est.restore(state)
                est.counters.velocity_rejected = rejected[0] + 1
                est.counters.power_rejected = rejected[1]
                est.counters.weather_rejected = rejected[2]
                est.counters.last_reject_reason = 'velocity stamp off the timeline (outlier)'
                self._jump = None
        t_last = est.t_last_s
        samples, dropped, back = self._timeline(self._held_velocity, t_s, v_mps, t_last, None)
        if dropped:
            est.counters.velocity_rejected += dropped
            est.counters.last_reject_reason = 'velocity stamp off the timeline (outlier)'
        if not samples:
            self._received['velocity'] += 1
            return None
        if back:
            self._jump = None
            self._timeline_reset(t_last, samples[0][0])
        t_last = est.t_last_s
        if t_last is not None and samples[0][0] > t_last + est.settings.max_gap_s:
            self._jump = (est.snapshot(), t_last, samples[0][0], len(samples) - 1)
        for t, v in samples[:-1]:  # earlier samples of a confirmed timeline (already counted)
            self._velocity_sample(t, v)
        self._seen('velocity', samples[-1][0])
        return self._velocity_sample(*samples[-1])

    def _velocity_sample(self, t_s: float, v_mps: float) -> SampleResult | None:
        est = self.estimator
        trackers = self._trackers
        if trackers:
            est.model = self._tracked_model()
        res = est.on_velocity(t_s, v_mps)
        if res is None:
            return None
        self.speed_sources_meter.add(t_s, v_mps)
        t_prev = self._velocity_prev_t
        if t_prev is not None and t_s > t_prev:
            self._velocity_intervals.append(t_s - t_prev)
        self._velocity_prev_t = t_s
        if self._class_pending:
            self.select_class(t_s)
        if est.window_full:
            self._adapt(t_s, v_mps, res)
        if self.sample_listener is not None:  # after the adaptation, as the node publishes
            self.sample_listener('velocity', t_s, v_mps, res)
        return res

    def _adapt(self, t_s: float, v_mps: float, res: SampleResult) -> None:
        """Feed one sample (the derivative window full) to the adaptation and the trackers."""
        est, trackers = self.estimator, self._trackers
        # The estimator evaluates its line at the window centre t_model_s (mean speed and
        # slope belong to that instant): the sample with the power measured then, built once
        # for the node's adaptation and the trackers that pair with the centre.
        centre = None
        if self.adaptation_enabled or self._centre_pairing:
            p_then = self._power_at(res.t_model_s)
            if p_then is not None:
                centre = TrackerSample(res.t_model_s,
                                       res.speed_mps if res.speed_mps >= STANDSTILL_SPEED_MPS
                                       else 0.0, res.accel_mps2, res.grade, est.rho_kg_m3,
                                       p_then)
        if self.adaptation_enabled and centre is not None:
            self.mass_tracker.update(self.model, centre)
        if trackers:
            # Speed, acceleration and grade belong to the window centre t_model_s (1.3 s back
            # with the defaults). Each tracker says which power it pairs them with
            # (EffectTracker.power_pairing). The mass tracker takes the power measured at the
            # centre, as the node's own adaptation does: the newest power, 1.5 s later (N=31), set
            # against each acceleration was read as mass (+1950 kg on a +1950 kg trip:
            # SYNTHETIC scenario mass_const_ce, net energy +14.2 % after diagnose; -2.0 % with
            # the centre). The cruise trackers (f_r, wind) take the centre too, but only on
            # samples that stay in cruise for ScalarTracker.steady_s before and after: the
            # filter's 2.6 s acceleration lets the first second of a launch or a braking pass as
            # cruise while the power then already climbs or falls (on test_diagnose's
            # SYNTHETIC trips f_r ended at 0.0110 and the wind at 6.3 m/s for a true 0.0103
            # and 5 m/s with the centre alone, 0.0093 and 4.4 with the newest power; 0.0100
            # and 4.6 now). The standstill tracker (aux) keeps the newest power.
            p_new, t_p = est.last_measured_power_w, est.power_t_last_s
            newest = None
            if p_new is not None and t_p is not None and abs(t_s - t_p) <= POWER_PAIRING_S:
                # Standstill at the filter's (delayed) window centre but moving now: not a
                # standstill sample (the newest power is already the start-up's). A noisy
                # sensor reads around zero at standstill (NOISY_STILL_MAX_MPS); the first
                # samples of a launch that still read below it are left out by the aux
                # tracker's own rule (standstill for 1 s before and after, steady_s).
                v = (res.speed_mps if res.speed_mps >= STANDSTILL_SPEED_MPS
                     else (0.0 if v_mps < NOISY_STILL_MAX_MPS else STANDSTILL_SPEED_MPS))
                newest = TrackerSample(res.t_model_s, v, res.accel_mps2, res.grade,
                                       est.rho_kg_m3, p_new)
            for tracker in trackers:
                sample = centre if tracker.power_pairing == 'centre' else newest
                if sample is not None:
                    tracker.update(est.model, sample)
                    est.model = self._tracked_model()

    def _power_at(self, t_s: float) -> float | None:
        """Measured power at ``t_s``, linear between the buffered samples around it.

        None unless a buffered sample lies within :data:`POWER_PAIRING_S` of ``t_s``.
        """
        buf = self._power_buf
        k = len(buf) - 1
        while k >= 0 and buf[k][0] > t_s:
            k -= 1
        after = buf[k + 1] if k + 1 < len(buf) else None
        before = buf[k] if k >= 0 else None
        if before is not None and after is not None:
            t0, p0 = before
            t1, p1 = after
            if t1 - t0 <= 2.0 * POWER_PAIRING_S:
                return p0 + (p1 - p0) * (t_s - t0) / (t1 - t0)
        best = None
        for sample in (before, after):
            if (sample is not None and abs(sample[0] - t_s) <= POWER_PAIRING_S
                    and (best is None or abs(sample[0] - t_s) < abs(best[0] - t_s))):
                best = sample
        return None if best is None else best[1]

    def on_power(self, t_s: float, p_w: float, now_s: float | None = None) -> bool:
        """Measured DC power [W] at ``t_s``; False if rejected (counted) or held.

        A time going backwards by more than ``reset_backwards_s`` resets the trip only on a
        consistent new timeline (module docstring). ``now_s``: the receiver's clock, for a
        stamped power (``BatteryState``): a stamp more than ``estimator.max_future_s`` ahead
        of it is rejected, as for velocity.
        """
        est = self.estimator
        if self._stamp_ahead('dc_power', t_s, now_s):
            return False
        if not (math.isfinite(t_s) and math.isfinite(p_w)
                and abs(p_w) <= est.settings.max_abs_power_w):
            # Unusable on its own: rejected (and counted) now, never held as evidence of a
            # new timeline (three such samples stamped back would reset the trip).
            self._seen('dc_power', t_s)
            return est.on_power(t_s, p_w)
        t_last = est.power_t_last_s
        samples, dropped, back = self._timeline(self._held_power, t_s, p_w, t_last, None)
        if dropped:
            est.counters.power_rejected += dropped
            est.counters.last_reject_reason = 'dc_power stamp off the timeline (outlier)'
        if not samples:
            self._received['dc_power'] += 1
            return False
        if back:
            self._timeline_reset(t_last, samples[0][0])
        ok = False
        for k, (t, p) in enumerate(samples):
            if k == len(samples) - 1:
                self._seen('dc_power', t)
            ok = est.on_power(t, p)
            if ok:
                self._power_buf.append((t, p))
                if self.sample_listener is not None:
                    self.sample_listener('dc_power', t, p, None)
        return ok

    def _stamp_ahead(self, name: str, t_s: float, now_s: float | None) -> bool:
        """True (the sample counted as rejected, with a reason) if ``t_s`` lies more than
        ``estimator.max_future_s`` ahead of the receiver's clock ``now_s``.

        Such a stamp would mark the input fresh until the clock reaches it; the sample is
        seen at ``now_s`` (it did arrive) and its value is not used.
        """
        if not (now_s is not None and math.isfinite(t_s) and math.isfinite(now_s)
                and t_s > now_s + self.max_future_s):
            return False
        self._seen(name, now_s)
        counters = self.estimator.counters
        if name == 'velocity':
            counters.velocity_rejected += 1
        elif name == 'dc_power':
            counters.power_rejected += 1
        elif name == 'battery':
            self._battery_rejected += 1
        else:
            counters.weather_rejected += 1
        counters.last_reject_reason = f'{name} stamp {t_s - now_s:.3g} s ahead of the clock'
        return True

    def on_temperature(self, t_s: float, c: float, now_s: float | None = None) -> bool:
        """Ambient temperature [degC]; False if implausible or stamped ahead of ``now_s``
        (the receiver's clock; more than ``estimator.max_future_s``) (counted)."""
        if self._stamp_ahead('temperature', t_s, now_s):
            return False
        self._seen('temperature', t_s)
        ok = self.estimator.on_temperature(c)
        self._weather_ok['temperature'] |= ok
        return ok

    def on_pressure(self, t_s: float, pa: float, now_s: float | None = None) -> bool:
        """Ambient static pressure [Pa]; False if implausible or stamped ahead (counted)."""
        if self._stamp_ahead('pressure', t_s, now_s):
            return False
        self._seen('pressure', t_s)
        ok = self.estimator.on_pressure(pa)
        self._weather_ok['pressure'] |= ok
        return ok

    def on_humidity(self, t_s: float, rh: float, now_s: float | None = None) -> bool:
        """Relative humidity [0..1]; False if implausible or stamped ahead (counted)."""
        if self._stamp_ahead('humidity', t_s, now_s):
            return False
        self._seen('humidity', t_s)
        ok = self.estimator.on_humidity(rh)
        self._weather_ok['humidity'] |= ok
        return ok

    def on_battery(self, t_s: float, percentage: float | None, charge_ah: float | None,
                   capacity_ah: float | None, voltage_v: float | None,
                   now_s: float | None = None) -> bool:
        """Traction battery state (``sensor_msgs/BatteryState``: NaN or None = unknown).

        The state of charge is ``percentage`` [0..1] if known, else ``charge / capacity``.
        Known capacity [Ah] and voltage [V] are kept for the usable energy.

        Returns:
            False (counted as rejected) if no state of charge follows from the message, or
            if it is stamped more than ``estimator.max_future_s`` ahead of ``now_s`` (the
            receiver's clock).
        """
        if self._stamp_ahead('battery', t_s, now_s):
            return False
        self._seen('battery', t_s)

        def known(x: float | None, lo: float, hi: float) -> float | None:
            return x if (x is not None and math.isfinite(x) and lo <= x <= hi) else None

        pct = known(percentage, 0.0, 1.0)
        charge = known(charge_ah, 0.0, 1.0e6)
        capacity = known(capacity_ah, 1.0e-6, 1.0e6)
        voltage = known(voltage_v, 1.0e-3, 1.0e5)
        if capacity is not None:
            self.capacity_ah = capacity
        if voltage is not None:
            self.voltage_v = voltage
        soc = pct
        reason = ('battery: no state of charge (no percentage, no charge and capacity, or out '
                  'of range)')
        if soc is None and charge is not None and capacity is not None:
            ratio = charge / capacity
            if ratio <= 1.0 + SOC_TOLERANCE:
                soc = min(ratio, 1.0)
            else:  # a charge in coulombs against a capacity in Ah reads 3600 times too full
                reason = (f'battery: charge / capacity {ratio:.4g} above 1 (charge '
                          f'{charge:.4g} Ah for a capacity of {capacity:.4g} Ah'
                          + (': charge in coulombs?' if 1000.0 < ratio < 1.0e4 else '')
                          + ' sensor_msgs/BatteryState: both in Ah)')
        if soc is None:
            if (percentage is not None and math.isfinite(percentage)
                    and 1.0 < percentage <= 100.0):
                reason = (f'battery: percentage {percentage:.4g} outside [0, 1] (in percent? '
                          'sensor_msgs/BatteryState: 0..1)')
            self._battery_rejected += 1
            self.estimator.counters.last_reject_reason = reason
            return False
        self.soc_now = soc
        return True

    # ---- outputs -----------------------------------------------------------------------
    def energy_to_go_j(self) -> float | None:
        """Predicted net energy from the current position to the route end [J]; None: no route."""
        if self.predictor is None:
            return None
        pos = self.estimator.position_m
        e = self.predictor.energy_to_go_j(pos)
        return e * self.observed_ratio(pos, e)

    def observed_ratio(self, position_m: float, energy_to_go_j: float) -> float:
        """Scale for the planned energy to go from the consumption observed so far.

        ``r`` = measured net energy since the trip start / planned net energy from the route
        start to ``position_m`` (same model and table as ``energy_to_go_j``), clamped to
        [0.5, 2]; shrunk towards 1 by the covered share ``f`` of the route:
        ``1 + (r - 1) f / (f + f0)`` (``f0`` = ``energy_to_go.observed_ratio_prior_fraction``).
        1 without measured power, before 0.2 kWh of planned energy, or with ``f0 = 0``.
        """
        if (self.predictor is None or self.observed_prior_fraction <= 0.0
                or self.estimator.counters.power_accepted == 0 or self.route is None):
            return 1.0
        return observed_ratio(self.estimator.measured.net_j,
                              self.predictor.total_j - energy_to_go_j,
                              position_m / self.route.length_m, self.observed_prior_fraction)

    def energy_to_go_band_j(self) -> tuple[float, float] | None:
        """(lower, upper) energy to go [J]; None without a route.

        Declared route (planned profile): the tables of the adapted model at -2 sigma and
        +2 sigma of mass and f_r (both together) bound it, widened to at least
        ``energy_to_go.model_error_pct`` of the prediction on either side.

        Learned route: :func:`~busenergy_ros.core.energy_to_go.band_j` with the learned
        trip-to-trip spread of the measured remaining energy at the position (it holds the
        passenger-load spread), ``model_error_pct`` as the one-sigma model error and, once the
        adapter has warmed up, its one-sigma effect (a quarter of the +-2 sigma tables' span),
        at the nominal coverage ``energy_to_go.band_coverage_nominal``, times the class's
        leave-one-out calibration ``band_scale``; all scaled by the observed ratio like the
        prediction.
        """
        if self.predictor is None:
            return None
        pos = self.estimator.position_m
        e = self.predictor.energy_to_go_j(pos)
        ratio = self.observed_ratio(pos, e)
        if self.predictor.learned is not None:
            warm = self.adaptation_enabled and self.adapter.samples_used >= WARMUP_SAMPLES
            return self.predictor.learned_band_j(pos, e * ratio, warm,
                                                 self.model_error_pct / 100.0, self.band_z,
                                                 ratio)
        lo, hi = self.predictor.energy_to_go_band_j(pos)
        e, lo, hi = e * ratio, lo * ratio, hi * ratio
        floor = abs(e) * self.model_error_pct / 100.0
        return (min(lo, e - floor), max(hi, e + floor))

    def soc_at_route_end_band(self) -> tuple[float, float] | None:
        """(lower, upper) state of charge at the route end from the energy-to-go band.

        ``SoC_now - upper / E_usable`` and ``SoC_now - lower / E_usable``; None whenever
        :meth:`soc_at_route_end` is None.
        """
        band = self.energy_to_go_band_j()
        usable = self.usable_energy()
        if band is None or self.soc_now is None or usable is None:
            return None
        return self.soc_now - band[1] / usable, self.soc_now - band[0] / usable

    def usable_energy(self) -> float | None:
        """Usable battery energy [J]: the parameter, else capacity x voltage; None if unknown."""
        if self.usable_energy_j is not None:
            return self.usable_energy_j
        if self.capacity_ah is not None and self.voltage_v is not None:
            return self.capacity_ah * self.voltage_v * 3600.0
        return None

    def soc_at_route_end(self) -> float | None:
        """Predicted state of charge at the route end: ``SoC_now - E_to_go / E_usable``.

        Not clamped: a value below 0 means the battery will not make it to the end. None without
        a route, without a battery state of charge or without a usable energy.
        """
        e = self.energy_to_go_j()
        usable = self.usable_energy()
        if e is None or self.soc_now is None or usable is None:
            return None
        return self.soc_now - e / usable

    # ---- energy-to-go recompute --------------------------------------------------------
    def _model_for_prediction(self) -> VehicleModel:
        warm = self.adaptation_enabled and self.adapter.samples_used >= WARMUP_SAMPLES
        if warm:
            return self.adapter.adapted_model()
        return self.model

    def _recompute(self, now_s: float | None,
                   defer: list[tuple[VehicleModel, tuple[VehicleModel, VehicleModel], float]]
                   | None = None) -> None:
        assert self.predictor is not None
        learned = self.predictor.learned
        if learned is not None:
            # Learned route: the class's reference model (what the adapter typically estimates
            # on this route, the model energy_scale refers to) at this trip's mass estimate
            # (its offset from the class's load profile here carried along the rest of the
            # route) and its f_r estimate weighted against the reference by the learned
            # weight; the band takes the mass uncertainty, once the adapter has warmed up.
            warm = self.adaptation_enabled and self.adapter.samples_used >= WARMUP_SAMPLES
            a = self.adapter
            model = self.predictor.recompute_learned(
                learned.reference, self.estimator.rho_kg_m3,
                (a.mass_kg, a.mass_std_kg, a.rolling_resistance) if warm else None,
                self.estimator.position_m)
        else:
            model = self._model_for_prediction()
            a = self.adapter
            bands = (a.model_at_sigma(-BAND_SIGMA), a.model_at_sigma(BAND_SIGMA))
            if defer is not None:  # the caller evaluates the tables (batch replay)
                defer.append((model, bands, self.estimator.rho_kg_m3))
            else:
                self.predictor.recompute(model, self.estimator.rho_kg_m3, band_models=bands)
        self._mass_used_kg = model.mass_kg
        self._t_recompute = now_s
        self.recomputes += 1

    def maybe_recompute(self, now_s: float,
                        defer: list[tuple[VehicleModel, tuple[VehicleModel, VehicleModel],
                                          float]] | None = None) -> bool:
        """Recompute the energy-to-go table when due; True if it was recomputed.

        Due every ``energy_to_go.recompute_period_s`` of node time (and when the clock went
        backwards), or at once when the mass estimate moved by more than 2 % from the mass of
        the last table.

        ``defer`` (a declared route only; the batch replay): the table is not evaluated, its
        inputs ``(model, (low, high) band models, rho)`` are appended to ``defer`` instead
        (:func:`~busenergy_ros.core.energy_to_go.planned_tables_j` evaluates many at once);
        the bookkeeping of the recompute is the same.
        """
        if self.predictor is None:
            return False
        t_last = self._t_recompute
        due = (t_last is None or now_s - t_last >= self.recompute_period_s or now_s < t_last)
        if not due and self.adaptation_enabled and self.adapter.samples_used >= WARMUP_SAMPLES:
            due = (abs(self.adapter.mass_kg - self._mass_used_kg)
                   > MASS_RECOMPUTE_SHARE * self._mass_used_kg)
        if not due:
            return False
        self._recompute(now_s, defer)
        return True

    # ---- status ------------------------------------------------------------------------
    def _rejected_totals(self) -> tuple[int, int, int, int]:
        c = self.estimator.counters
        return (self._offsets[0] + c.velocity_rejected, self._offsets[1] + c.power_rejected,
                self._offsets[2] + c.weather_rejected, self._battery_rejected)

    def _window_reference(self, now_s: float) -> _Snapshot:
        snaps = self._snapshots
        if snaps and now_s < snaps[-1].t_s:  # node clock went backwards (sim time loop)
            snaps.clear()
        while len(snaps) >= 2 and snaps[1].t_s <= now_s - self.window_s:
            snaps.popleft()
        if snaps and snaps[0].t_s < now_s:
            return snaps[0]
        t0 = self._t_first if self._t_first is not None else now_s
        return _Snapshot(min(t0, now_s), (0,) * len(INPUTS), (0, 0, 0, 0), 0)

    def sampling_fit(self) -> WindowFit | None:
        """Do the filter's windows fit the rates the velocity and DC power arrive at? From the
        median of the last :data:`RATE_INTERVALS` intervals between predicted speed samples and
        of the intervals in the recent power buffer (:mod:`busenergy_ros.core.sampling`); None
        before :data:`~busenergy_ros.core.sampling.MIN_INTERVALS` speed intervals."""
        if len(self._velocity_intervals) < MIN_INTERVALS:
            return None
        buf = list(self._power_buf)
        power = [b[0] - a[0] for a, b in zip(buf[:-1], buf[1:], strict=True) if b[0] > a[0]]
        s = self.estimator.settings
        return window_fit(_median(self._velocity_intervals), s.filter_window_samples,
                          s.polynomial_order, s.window_samples, s.max_gap_s,
                          _median(power) if len(power) >= MIN_INTERVALS else None)

    def status(self, now_s: float) -> StatusRecord:
        """All tasks of :meth:`task_statuses` merged into one record (worst level, reasons
        joined by ``'; '``, values united)."""
        records = self.task_statuses(now_s).values()
        level = max(r.level for r in records)
        reasons = [part for r in records if r.level > OK for part in r.message.split('; ')]
        values = {k: v for r in records for k, v in r.values.items()}
        return StatusRecord(level=level, message='; '.join(reasons) or 'OK', values=values)

    def task_statuses(self, now_s: float) -> dict[str, StatusRecord]:
        """One status record per task of :data:`TASKS` at node time ``now_s`` [s].

        Messages are stable texts (a dashboard can match them); every number goes into the
        values. Windowed figures ("in window": input rates, rejected samples, resets) cover the
        time since the oldest call at least ``diagnostics.window_s`` ago (or since the first
        message); lasting figures count since start. An input never received or no longer
        arriving (silent for ``diagnostics.stale_timeout_s``) is STALE.
        """
        est = self.estimator
        ref = self._window_reference(now_s)
        span = now_s - ref.t_s
        received = tuple(self._received[name] for name in INPUTS)
        rejected = self._rejected_totals()
        tasks = {name: _Task() for name in TASKS}

        # ---- inputs
        inputs = tasks['inputs']
        iv = inputs.values
        iv['window_s'] = _fmt(span)
        for k, name in enumerate(INPUTS):
            rate = (received[k] - ref.received[k]) / span if span > 0.0 else 0.0
            iv[f'{name}_rate_hz'] = _fmt(rate)
            t_last = self._last_t[name]
            iv[f'{name}_staleness_s'] = _fmt(None if t_last is None
                                             else max(now_s - t_last, 0.0))
            iv[f'{name}_received'] = str(received[k])
        iv['stale_timeout_s'] = _fmt(self.stale_timeout_s)
        for name in ('velocity', 'dc_power'):
            t_last = self._last_t[name]
            if t_last is None:
                inputs.add(STALE, f'{name} never received')
            elif now_s - t_last > self.stale_timeout_s:
                inputs.add(STALE, f'{name} no longer arriving')
        source = est.weather_source
        iv['weather_source'] = source
        if source == 'standard':
            inputs.add(WARN, 'no weather: standard atmosphere')
        elif source == 'partial':
            missing = [k for k, ok in self._weather_ok.items() if not ok]
            iv['weather_missing'] = ','.join(missing)
            inputs.add(WARN, 'partial weather: standard values for the missing ones')
        names = ('velocity', 'dc_power', 'weather', 'battery')
        in_window = [rejected[k] - ref.rejected[k] for k in range(4)]
        for k, name in enumerate(names):
            iv[f'rejected_{name}_in_window'] = str(in_window[k])
            iv[f'rejected_{name}_since_start'] = str(rejected[k])
        iv['rejected_in_window'] = str(sum(in_window))
        iv['rejected_since_start'] = str(sum(rejected))
        iv['gaps_since_start'] = str(self._gaps_offset + est.counters.gaps)
        iv['last_reject_reason'] = (est.counters.last_reject_reason
                                    or ('battery state without a state of charge'
                                        if self._battery_rejected else ''))
        if sum(in_window) > 0:
            inputs.add(WARN, 'rejected samples in window')
        fit = self.sampling_fit()
        iv['velocity_median_interval_s'] = _fmt(None if fit is None else fit.median_interval_s)
        iv['dc_power_median_interval_s'] = _fmt(None if fit is None
                                                else fit.power_median_interval_s)
        iv['filter_window_span_s'] = _fmt(None if fit is None else fit.filter_window_span_s)
        if fit is not None and not fit.fits:
            iv['sampling_suggested'] = ', '.join(f'estimator.{k}={v:g}'
                                                 for k, v in fit.changes().items())
            inputs.add(WARN, 'estimator windows do not fit the input rates')

        # ---- estimation
        estimation = tasks['estimation']
        ev = estimation.values
        ev['resets'] = str(self.resets)
        ev['last_reset_reason'] = self.last_reset_reason
        ev['trips_started'] = str(self.trips_started)
        if self.resets - ref.resets > 0:
            estimation.add(WARN, 'trip state reset: time went backwards')
        if self._last_t['velocity'] is None:
            estimation.add(STALE, 'waiting for velocity')
        ev['route_position_m'] = _fmt(est.position_m)
        ev['distance_m'] = _fmt(est.distance_m)
        meas = est.measured.net_j
        pred = est.predicted.net_j
        ev['energy_used_kwh'] = _fmt(meas / J_PER_KWH)
        ev['energy_predicted_kwh'] = _fmt(pred / J_PER_KWH)
        # The error on one basis: the prediction intervals the measured power covers.
        c_meas, c_pred = est.compared_measured.net_j, est.compared_predicted.net_j
        have_meas = est.counters.power_accepted > 0 and abs(c_meas) > 1.0e3
        ev['energy_error_pct'] = _fmt(100.0 * (c_pred - c_meas) / c_meas if have_meas
                                      else None)
        ev['energy_compared_s'] = _fmt(est.compared_s)
        counters = est.counters
        check = split_checks(est.compared_predicted, est.compared_measured,
                             counters.power_zero / counters.power_accepted
                             if counters.power_accepted else 0.0)
        ev['dc_power_energy_scale'] = _fmt(None if check is None else check.scale)
        if check is not None and check.sign_inverted:
            estimation.add(WARN, 'measured dc_power looks sign-inverted')
        if check is not None and check.unit_hint is not None:
            ev['dc_power_unit_hint'] = check.unit_hint
        if check is not None and check.unit_error:
            estimation.add(WARN, 'measured dc_power and the prediction differ by a unit factor '
                                 '(dc_power in W? velocity in m/s?)')
        if check is not None and check.regen_missing is not None:
            estimation.add(WARN, 'measured dc_power never regenerates where the prediction does '
                                 + ('(logged as a magnitude?)' if check.regen_missing ==
                                    'magnitude' else '(negative values clipped to 0?)'))
        ev['negative_speed_samples'] = str(counters.negative_speed)
        ev['standstill_regen_s'] = _fmt(counters.standstill_regen_s)
        if speed_sign_inverted(counters.negative_speed,
                               counters.velocity_accepted + counters.velocity_rejected):
            estimation.add(WARN, 'velocity looks sign-inverted (mostly negative: rejected; '
                                 'CONTRACT: m/s, positive forward)')
        elif (counters.standstill_regen_s >= STANDSTILL_REGEN_MIN_S
              and not (check is not None and check.logger_fault)):
            estimation.add(WARN, 'measured dc_power regenerates while the velocity reads '
                                 'standstill (velocity stuck at 0?)')
        sources = self.speed_sources_meter.result()
        ev['velocity_scatter_mps'] = _fmt(None if sources is None else sources.scatter_mps)
        ev['velocity_stream_scatter_mps'] = _fmt(None if sources is None
                                                 else sources.stream_scatter_mps)
        if sources is not None and sources.two_sources:
            estimation.add(WARN, 'velocity looks published by two sources at once (samples '
                                 'alternate between two readings: two publishers on '
                                 '/velocity?)')
        ev['filter_lag_s'] = _fmt(est.filter_lag_s)
        selector = est.power_order_selector
        ev['power_slope_order'] = str(selector.order)
        ev['power_slope_order_pairs'] = str(selector.pairs)
        ev['air_density_kg_m3'] = _fmt(est.rho_kg_m3)
        ev['aux_power_w'] = _fmt(self.model.aux_power_w)

        # ---- adaptation
        adaptation = tasks['adaptation']
        av = adaptation.values
        ad = self.adapter
        av['adaptation_enabled'] = str(self.adaptation_enabled).lower()
        av['mass_declared_kg'] = _fmt(self.model.mass_kg)
        av['mass_estimate_kg'] = _fmt(ad.mass_kg)
        av['mass_std_kg'] = _fmt(ad.mass_std_kg)
        av['rolling_resistance_estimate'] = _fmt(ad.rolling_resistance)
        av['rolling_resistance_std'] = _fmt(ad.rolling_resistance_std)
        av['adaptation_samples_used'] = str(ad.samples_used)
        av['adaptation_outliers'] = str(ad.outliers)
        av['adaptation_residual_std_n'] = _fmt(ad.noise_std_n)
        t_p = self._last_t['dc_power']
        if not self.adaptation_enabled:
            adaptation.ok_message = 'disabled: declared model'
        elif t_p is None or now_s - t_p > self.stale_timeout_s:
            adaptation.add(WARN, 'no dc_power: not adapting')
        elif ad.samples_used < WARMUP_SAMPLES:
            adaptation.ok_message = 'warming up'

        # ---- energy to go
        etg_task = tasks['energy to go']
        gv = etg_task.values
        if self.route is None:
            etg_task.add(WARN, 'no route: no energy_to_go')
            gv['route_length_m'] = 'nan'
        else:
            length = self.route.length_m
            gv['route_length_m'] = _fmt(length)
            if est.position_m > self.route.end_limit_m:
                etg_task.add(WARN, 'position beyond the route end (wrong route or the trip '
                                   'was not reset)')
        gv['route_file'] = self.route_source
        etg = self.energy_to_go_j()
        band = self.energy_to_go_band_j()
        gv['energy_to_go_kwh'] = _fmt(None if etg is None else etg / J_PER_KWH)
        gv['energy_to_go_lower_kwh'] = _fmt(None if band is None else band[0] / J_PER_KWH)
        gv['energy_to_go_upper_kwh'] = _fmt(None if band is None else band[1] / J_PER_KWH)
        gv['energy_to_go_mass_kg'] = _fmt(self._mass_used_kg if self.predictor else None)
        gv['energy_to_go_profile'] = ('none' if self.predictor is None else
                                      'planned' if self.predictor.learned is None
                                      else 'learned')
        gv['energy_to_go_class'] = self.class_name or ''
        gv['soc_now'] = _fmt(self.soc_now)
        soc_end = self.soc_at_route_end()
        gv['soc_at_route_end'] = _fmt(soc_end)
        soc_band = self.soc_at_route_end_band()
        gv['soc_at_route_end_lower'] = _fmt(None if soc_band is None else soc_band[0])
        gv['soc_at_route_end_upper'] = _fmt(None if soc_band is None else soc_band[1])
        if soc_end is not None and soc_end < 0.0:
            etg_task.add(ERROR, 'predicted state of charge at the route end is below 0: '
                                'the route cannot be completed')

        # keep a snapshot for the windowed figures
        self._snapshots.append(_Snapshot(now_s, received, rejected, self.resets))
        return {name: task.record() for name, task in tasks.items()}


class _Task:
    """Collects one task's reasons and values; :meth:`record` makes the status record."""

    def __init__(self) -> None:
        self.reasons: list[tuple[int, str]] = []
        self.values: dict[str, str] = {}
        self.ok_message = 'OK'

    def add(self, level: int, text: str) -> None:
        self.reasons.append((level, text))

    def record(self) -> StatusRecord:
        level = max((lvl for lvl, _ in self.reasons), default=OK)
        message = '; '.join(text for _, text in self.reasons) or self.ok_message
        return StatusRecord(level=level, message=message, values=self.values)
