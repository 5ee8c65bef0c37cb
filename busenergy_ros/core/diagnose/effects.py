"""The effect library: one class per physical effect the declared model may lack.

Each :class:`Effect` owns everything about its effect -- nothing elsewhere asks for a name:

- what it changes in the model (:attr:`Effect.fields`, :meth:`Effect.undo`), and its
  parameter keys in a parameters file (:attr:`Effect.param_keys`, :meth:`Effect.learned`);
- its fit through the full model (:meth:`Effect.fit`), its evidence folds
  (:meth:`Effect.cv_folds`) and when it matters (:meth:`Effect.relevant`);
- its report entry: parameters, windows and per-window values (:meth:`Effect.finish`);
- whether it belongs to the route/vehicle (carries over with its value) or to the trip
  (carries over as structure), and for trip effects the online tracker that re-estimates it
  causally on another trip (:meth:`Effect.tracker`).

Adding an effect means adding one class here and listing it in :data:`EFFECTS`.

Signatures that tell the effects apart (identifiability, ``doc/diagnose.md``):
acceleration phases (mass: residual ~ m a V), cruise (rolling resistance ~ m g V, headwind
~ V ((V + w)^2 - V^2), grade), standstill (aux: the residual at standstill *is* the aux error),
regeneration (regen limits, regen efficiency), distance-fixed vs time-fixed (grade vs
everything else).
"""
from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from busenergy_ros.core.diagnose.grade import (
    GRADE_MIN_LENGTH_M,
    grade_pieces,
    grade_profile,
    grade_windows,
    merge_intervals,
    route_with_grades,
)
from busenergy_ros.core.diagnose.series import (
    BoolArray,
    FloatArray,
    Series,
    autocorrelation_time_s,
    energies_j,
    noise_std_w,
    segment_residual,
)
from busenergy_ros.core.diagnose.spec import Piecewise, Spec, predict, search, sse
from busenergy_ros.core.model import VehicleModel
from busenergy_ros.core.powertrain import torque_limit_scalar_nm
from busenergy_ros.core.settings import Settings
from busenergy_ros.core.trackers import EffectTracker, MassTracker, ScalarTracker

TRIP_KIND = 'trip'
ROUTE_KIND = 'route/vehicle'
GRADE_FIT_MARGIN_M = 300.0
MIN_LAG_S = 0.2
#: The cruise trackers (rolling resistance, wind) use a sample only when the speed has been in
#: cruise for this long before and after it [s] (ScalarTracker.steady_s).
CRUISE_STEADY_S = 1.0
#: The standstill tracker (aux) uses a sample only when the speed has read standstill for this
#: long before and after it [s] (ScalarTracker.steady_s).
STANDSTILL_STEADY_S = 1.0
MIN_SEGMENT_SAMPLES = 50
MIN_SEGMENT_SPEED_MPS = 3.0
MIN_DOOR_STD_KG = 300.0
MAX_STRETCHES = 6
#: Regenerative braking: deceleration beyond this [m/s^2] with the model regenerating. There a
#: regeneration cap acts too, so a grade must also be seen outside it on its stretch.
REGEN_BRAKING_MPS2 = 0.15
#: Data a grade stretch needs outside regenerative braking to be observable [s].
GRADE_MIN_DRIVE_S = 3.0
#: The grade fitted outside regenerative braking must be at least this share of the stretch's
#: grade (same sign): a grade changes the force on every sample of its stretch.
GRADE_DRIVE_AGREEMENT = 0.5
#: Data of its own regime an efficiency branch needs to be fitted [s].
MIN_BRANCH_S = 20.0


@dataclass
class Fit:
    """One fitted candidate effect.

    Attributes:
        effect: The effect that made it.
        spec: The spec with the effect applied.
        parameters: Reported parameters (SI; CONTRACT section 5 keys first).
        n_params: Free parameters of this fit (for the BIC).
        windows: Where it acts: ``{t_start_s, t_end_s, s_start_m, s_end_m}`` (+ per-window
            values for effects that change within the trip).
        evidence: Evidence figures (selection fills them).
        extra: Effect-specific data (e.g. grade stretches).
        report_extra: Extra keys of the report entry.
        free: Model fields fitted as free scalars (a joint fit of several effects may polish
            them together); empty for effects fitted otherwise (per segment, per place).
    """

    effect: Effect
    spec: Spec
    parameters: dict[str, float]
    n_params: int = 1
    windows: list[dict[str, float]] = field(default_factory=list)
    evidence: dict[str, float] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)
    report_extra: dict[str, Any] = field(default_factory=dict)
    free: tuple[str, ...] = ()

    @property
    def name(self) -> str:
        """The effect's name (CONTRACT section 5)."""
        return self.effect.name

    @property
    def kind(self) -> str:
        """``'trip'`` or ``'route/vehicle'``."""
        return self.effect.kind


def window_of(series: Series, i0: int, i1: int) -> dict[str, float]:
    """The window of samples ``[i0, i1)`` in time and distance."""
    i1 = max(i1 - 1, i0)
    return {'t_start_s': float(series.t_s[i0]), 't_end_s': float(series.t_s[i1]),
            's_start_m': float(series.s_m[i0]), 's_end_m': float(series.s_m[i1])}


def windows_in_time(series: Series, s_ranges: list[tuple[float, float]]
                    ) -> list[dict[str, float]]:
    """Windows of distance ranges, with the times the trip was in them."""
    out = []
    for s0, s1 in s_ranges:
        inside = np.flatnonzero((series.s_m >= s0) & (series.s_m <= s1))
        if inside.size == 0:
            continue
        out.append({'t_start_s': float(series.t_s[inside[0]]),
                    't_end_s': float(series.t_s[inside[-1]]),
                    's_start_m': float(s0), 's_end_m': float(s1)})
    return out


def time_window(series: Series, t0: float, t1: float) -> dict[str, float]:
    """The window between two times."""
    s0, s1 = np.interp([t0, t1], series.t_s, series.s_m)
    return {'t_start_s': float(t0), 't_end_s': float(t1), 's_start_m': float(s0),
            's_end_m': float(s1)}


class Effect:
    """A candidate effect (module docstring). Subclasses set the class attributes."""

    name = ''
    kind = ROUTE_KIND
    #: Model fields it changes.
    fields: tuple[str, ...] = ()
    #: Dotted parameter name of each field in a parameters file.
    param_keys: Mapping[str, str] = {}
    n_params = 1
    #: Cross-validated over time folds (a grade is not: one pass over each place).
    cross_validate = True
    #: Ranked by the speed-band CV (fit below 7 m/s, test above, and vice versa).
    speed_band_cv = True
    #: Located over distance (its windows are places on the route).
    located_in_distance = False
    #: Its residual looks like a calibration error of mass, C_d or f_r (so it must move the
    #: energy by more than the calibration uncertainty can).
    calibration_lookalike = False
    #: Calibrated model fields that the calibration refinement after the selection leaves as
    #: declared when this effect is found: its fit already absorbs them (besides the fields it
    #: owns, :attr:`fields`).
    absorbs: tuple[str, ...] = ()

    def fit(self, series: Series, spec: Spec, mask: BoolArray) -> Fit:
        """Fit on the samples in ``mask``; the returned spec includes the effect."""
        raise NotImplementedError

    def refit(self, series: Series, spec: Spec, mask: BoolArray, previous: Fit) -> Fit:
        """Fit again on ``spec`` (the other effects changed), knowing the ``previous`` fit;
        by default afresh (:meth:`RoadGrade.refit` keeps its stretches)."""
        return self.fit(series, spec, mask)

    def sole_signature(self, series: Series) -> BoolArray | None:
        """Samples where no other effect of the library acts (None: no such samples).

        A significant residual there can only be this effect, so the selection tries it before
        any other effect can absorb part of it elsewhere.
        """
        return None

    def undo(self, spec: Spec, base: Spec) -> Spec:
        """``spec`` with this effect removed (back to ``base``)."""
        out = spec.with_model(**{f: getattr(base.model, f) for f in self.fields})
        for f in self.fields:
            out = out.with_varying(base.varying_of(f), f)
        return out

    def relevant(self, fit: Fit, min_energy_pct: float,
                 calibration_floor_pct: float = 0.0) -> bool:
        """Does it matter: moves the trip's discharged or regenerated energy enough.

        Args:
            fit: The fit (``evidence['energy_change_pct']``).
            min_energy_pct: The floor for every effect [% of the measured energy].
            calibration_floor_pct: The floor for a look-alike of calibration error [%].
        """
        floor = max(min_energy_pct, calibration_floor_pct if self.calibration_lookalike
                    else 0.0)
        return fit.evidence.get('energy_change_pct', 0.0) >= floor

    def cv_folds(self, series: Series, time_folds: list[BoolArray]) -> list[BoolArray]:
        """The blocked CV folds for this effect (default: contiguous time folds)."""
        return time_folds

    def report(self, model: VehicleModel, base: VehicleModel) -> dict[str, float]:
        """Reported parameters of a constant effect."""
        return {f: float(getattr(model, f)) for f in self.fields}

    def finish(self, series: Series, base: Spec, spec: Spec, fit: Fit,
               mask: BoolArray) -> None:
        """Final parameters (from the joint spec ``spec``) and windows of the chosen fit."""
        fit.parameters = self.report(spec.model, base.model)
        fit.windows = [window_of(series, 0, len(series.t_s))]

    def learned(self, spec: Spec) -> dict[str, Any]:
        """Parameters-file values (dotted names) with the effect of ``spec``."""
        return {self.param_keys[f]: float(getattr(spec.model, f)) for f in self.fields}

    def tracker(self, start: VehicleModel, settings: Settings, noise_w: float,
                fit: Fit) -> EffectTracker | None:
        """Online tracker of a trip effect, starting at ``start``'s value; None: route effect.

        ``settings`` are the evaluation run's (adaptation settings, payload limit).
        """
        return None


class _ModelParamEffect(Effect):
    """Effects that are model parameters, fitted one at a time by bounded search."""

    bounds: tuple[Callable[[VehicleModel], tuple[float, float]], ...] = ()

    def fit(self, series: Series, spec: Spec, mask: BoolArray) -> Fit:
        cur = self._search(series, spec, mask, self.fields)
        return Fit(self, cur, self.report(cur.model, spec.model), n_params=self.n_params,
                   free=self.fields)

    def field_bounds(self, model: VehicleModel) -> dict[str, tuple[float, float]]:
        """Search bounds of each field (SI)."""
        return {f: b(model) for f, b in zip(self.fields, self.bounds, strict=False)}

    def _search(self, series: Series, spec: Spec, mask: BoolArray,
                names: tuple[str, ...]) -> Spec:
        """``spec`` with the fields ``names`` fitted (coordinate-wise, two passes if several)."""
        cur = spec
        bounds_of = dict(zip(self.fields, self.bounds, strict=False))
        for _ in range(2 if len(names) > 1 else 1):
            for name in names:
                lo, hi = bounds_of[name](spec.model)

                def f(x: float, name: str = name, cur: Spec = cur) -> float:
                    return sse(series, cur.with_model(**{name: x}), mask)
                x = search(f, lo, hi, x0=float(getattr(cur.model, name)))
                cur = cur.with_model(**{name: x})
        return cur


class AuxPower(Effect):
    """Extra DC load (HVAC, heating), possibly switching on and off at any time.

    Signature: at standstill the model predicts exactly the aux load, so the standstill
    residual *is* the aux error; steps are found by binary segmentation of the standstill
    residual (:func:`segment_residual`), and each step's time is then placed between the two
    stops by the full residual. Parameters per piece; the report's ``aux_power_w`` is the
    trip's time-weighted mean.
    """

    name = 'aux_power'
    kind = TRIP_KIND
    fields = ('aux_power_w',)
    param_keys = {'aux_power_w': 'powertrain.aux_power_w'}
    MAX_AUX_W = 2.0e5

    def sole_signature(self, series: Series) -> BoolArray | None:
        # At standstill the wheels deliver no power: mass, rolling resistance, wind, grade,
        # the powertrain's efficiency and the regeneration limits change nothing there; the
        # model predicts exactly the aux load.
        return series.standstill_mask()

    def fit(self, series: Series, spec: Spec, mask: BoolArray) -> Fit:
        base = spec.model.aux_power_w
        r = series.meas_w - predict(series, spec)
        still = series.standstill_mask() & mask
        if still.sum() < 30:
            def f(x: float) -> float:
                return sse(series, spec.with_model(aux_power_w=x), mask)
            x = search(f, 0.0, base + 60000.0)
            cur = spec.with_model(aux_power_w=x)
            return Fit(self, cur, self.report(cur.model, spec.model))
        ts, rs = series.t_s[still], r[still]
        segs = segment_residual(ts, rs, noise_std_w(series), max_segments=12)
        breaks: list[float] = []
        values: list[float] = []
        use = mask & series.ok
        for k, seg in enumerate(segs):
            inside = (ts >= seg['t_start_s']) & (ts < seg['t_end_s'] + 1e-9)
            values.append(base + float(np.mean(rs[inside])) if inside.any() else base)
            if k == 0:
                continue
            # The step lies between the last standstill sample before and the first after.
            before = ts[ts < seg['t_start_s']]
            lo = float(before[-1]) if before.size else float(series.t_s[0])
            hi = float(ts[inside][0]) if inside.any() else float(seg['t_start_s'])
            sel = use & (series.t_s >= lo) & (series.t_s <= hi)
            tt, rr = series.t_s[sel], r[sel]
            if tt.size >= 2:
                a, b = values[-2] - base, values[-1] - base
                cost = (np.concatenate(([0.0], np.cumsum((rr - a) ** 2)))
                        + np.concatenate((np.cumsum(((rr - b) ** 2)[::-1])[::-1], [0.0])))
                j = int(np.argmin(cost))
                breaks.append(float(tt[j]) if j < tt.size else hi)
            else:
                breaks.append(0.5 * (lo + hi))
        values = [min(max(v, 0.0), self.MAX_AUX_W) for v in values]
        if len(values) == 1:
            cur = spec.with_model(aux_power_w=values[0])
            return Fit(self, cur, self.report(cur.model, spec.model))
        piece = Piecewise('aux_power_w', tuple(breaks), tuple(values))
        mean = self._mean(series, piece)
        cur = spec.with_model(aux_power_w=mean).with_varying(piece, 'aux_power_w')
        return Fit(self, cur, self.report(cur.model, spec.model), n_params=2 * len(values) - 1)

    @staticmethod
    def _mean(series: Series, piece: Piecewise) -> float:
        w = series.dt_s
        return float(np.sum(piece.at(series.t_s) * w) / max(float(np.sum(w)), 1e-9))

    def report(self, model: VehicleModel, base: VehicleModel) -> dict[str, float]:
        return {'aux_power_w': model.aux_power_w,
                'delta_aux_power_w': model.aux_power_w - base.aux_power_w}

    def finish(self, series: Series, base: Spec, spec: Spec, fit: Fit,
               mask: BoolArray) -> None:
        fit.parameters = self.report(spec.model, base.model)
        piece = spec.varying_of('aux_power_w')
        if piece is None:
            fit.windows = [{**window_of(series, 0, len(series.t_s)),
                            'aux_power_w': spec.model.aux_power_w}]
            fit.parameters['steps'] = 0.0
            return
        fit.windows = [{**time_window(series, a, b), 'aux_power_w': v}
                       for a, b, v in piece.windows(float(series.t_s[0]),
                                                    float(series.t_s[-1]))]
        fit.parameters.update({'aux_power_min_w': min(piece.values),
                               'aux_power_max_w': max(piece.values),
                               'steps': float(len(piece.breaks_s))})

    def cv_folds(self, series: Series, time_folds: list[BoolArray]) -> list[BoolArray]:
        return within_stop_folds(series, len(time_folds))

    def tracker(self, start: VehicleModel, settings: Settings, noise_w: float,
                fit: Fit) -> EffectTracker | None:
        # A standstill sample counts only once the speed has read standstill for
        # STANDSTILL_STEADY_S before and after it: the motor's torque, and with it the newest
        # power, rises before the speed sensor reads the launch (SYNTHETIC hill + HVAC trip:
        # one such sample per launch set off the step detector, the estimate jumped to 14 kW
        # for a true 5.3 kW and held through the climb that followed, B +4.7 % net).
        return ScalarTracker(self.name, 'aux_power_w', start.aux_power_w, 20000.0, 100.0,
                             max(noise_w, 500.0), (0.0, self.MAX_AUX_W),
                             lambda v, a, p: v <= 0.0, forgetting=0.9999, detect_steps=True,
                             steady_s=STANDSTILL_STEADY_S)


def within_stop_folds(series: Series, k: int) -> list[BoolArray]:
    """Folds that hold the k-th share of every stop-to-stop segment (blocks in each one).

    For effects whose value changes at stops (mass, aux steps): each segment keeps training
    data in every fold, so the per-segment values can be cross-validated.
    """
    n = len(series.t_s)
    folds = [np.zeros(n, dtype=bool) for _ in range(k)]
    for i0, i1 in series.segments():
        edges = np.linspace(i0, i1, k + 1).astype(int)
        for j in range(k):
            folds[j][edges[j]:edges[j + 1]] = True
    return folds


class RollingResistance(_ModelParamEffect):
    """f_r off: residual ~ f_r m g V through the powertrain (cruise)."""

    name = 'rolling_resistance'
    calibration_lookalike = True
    kind = TRIP_KIND
    fields = ('rolling_resistance_coefficient',)
    param_keys = {'rolling_resistance_coefficient': 'vehicle.rolling_resistance_coefficient'}
    # The rolling force is f_r m g: with f_r fitted, a mass error is in it on every moving
    # sample, and the mass refined beside it is not identified apart from it (SUMO's loss-map
    # plant, f_r x 1.3 with the mass declared right: refined -1.0 %, B -1.8 -> -2.4 % net).
    absorbs = ('mass_kg',)
    bounds = (lambda m: (max(0.0005, 0.3 * m.rolling_resistance_coefficient),
                         min(0.05, 3.0 * m.rolling_resistance_coefficient)),)

    def report(self, model: VehicleModel, base: VehicleModel) -> dict[str, float]:
        return {'rolling_resistance_coefficient': model.rolling_resistance_coefficient,
                'scale': model.rolling_resistance_coefficient
                / base.rolling_resistance_coefficient}

    def tracker(self, start: VehicleModel, settings: Settings, noise_w: float,
                fit: Fit) -> EffectTracker | None:
        fr = start.rolling_resistance_coefficient
        return ScalarTracker(self.name, 'rolling_resistance_coefficient', fr, 0.5 * fr,
                             0.05 * fr, max(noise_w, 3000.0), (0.0005, 0.05),
                             lambda v, a, p: v > 3.0 and abs(a) < 0.3 and p > 0.0,
                             power_pairing='centre', steady_s=CRUISE_STEADY_S)


class Headwind(_ModelParamEffect):
    """Wind against the bus: residual ~ V ((V + w)^2 - V^2) (cruise, grows with speed)."""

    name = 'headwind'
    calibration_lookalike = True
    kind = TRIP_KIND
    fields = ('headwind_mps',)
    param_keys = {'headwind_mps': 'environment.headwind_mps'}
    bounds = (lambda m: (-15.0, 15.0),)

    def tracker(self, start: VehicleModel, settings: Settings, noise_w: float,
                fit: Fit) -> EffectTracker | None:
        return ScalarTracker(self.name, 'headwind_mps', start.headwind_mps, 5.0, 0.2,
                             max(noise_w, 3000.0), (-30.0, 30.0),
                             lambda v, a, p: v > 6.0 and abs(a) < 0.3 and p > 0.0,
                             power_pairing='centre', steady_s=CRUISE_STEADY_S)


class RegenLimit(_ModelParamEffect):
    """Regeneration capped lower, or cut at a higher speed, than declared (braking only)."""

    name = 'regen_limit'
    fields = ('max_regen_power_w', 'regen_min_speed_mps')
    param_keys = {'max_regen_power_w': 'powertrain.max_regen_power_w',
                  'regen_min_speed_mps': 'powertrain.regen_min_speed_mps'}
    bounds = (lambda m: (10000.0, max(2.0 * m.max_regen_power_w, 300000.0)),
              lambda m: (0.0, 10.0))
    n_params = 2
    speed_band_cv = False

    def finish(self, series: Series, base: Spec, spec: Spec, fit: Fit,
               mask: BoolArray) -> None:
        super().finish(series, base, spec, fit, mask)
        # Where regeneration is actually limited: samples the base model regenerates more.
        p0 = predict(series, self.undo(spec, base))
        hot = np.abs(predict(series, spec) - p0) > 1000.0
        fit.evidence['limited_share_of_samples'] = float(hot.mean())


class Efficiency(_ModelParamEffect):
    """Powertrain efficiency off: multiplicative on the driving and/or regenerating branch."""

    name = 'efficiency'
    calibration_lookalike = True
    fields = ('drive_efficiency_scale', 'regen_efficiency_scale')
    param_keys = {'drive_efficiency_scale': 'powertrain.drive_efficiency_scale',
                  'regen_efficiency_scale': 'powertrain.regen_efficiency_scale'}
    bounds = (lambda m: (0.6, 1.4), lambda m: (0.3, 1.4))
    n_params = 2

    def fit(self, series: Series, spec: Spec, mask: BoolArray) -> Fit:
        """The driving branch, the regenerating branch, or both: the nested BIC decides.

        The two branches act in different regimes (traction and regeneration), so a loss on
        one of them must not be fitted with a free scale on the other: where the data hold
        little regeneration (or it is left out, as in the regime CV) a free regen scale
        follows the noise and extrapolates badly. The second scale is kept only when the BIC
        with the effective sample size (autocorrelation of what the one-branch fit leaves)
        prefers it.
        """
        # Each branch is observed in its own regime: the driving branch where the wheels
        # drive, the regenerating branch in regenerative braking. Without enough of that
        # regime in ``mask`` (e.g. braking left out) a branch keeps its declared scale.
        p = predict(series, spec)
        moving = mask & series.ok & series.moving
        seen = [float(np.sum(series.dt_s[moving & (p > 0.0)])),
                float(np.sum(series.dt_s[moving & (p < 0.0)
                                         & (series.a_mps2 < -REGEN_BRAKING_MPS2)]))]
        names = tuple(f for f, t in zip(self.fields, seen, strict=True)
                      if t >= MIN_BRANCH_S)
        if not names:
            return Fit(self, spec, self.report(spec.model, spec.model), n_params=0)
        singles = [self._search(series, spec, mask, (f,)) for f in names]
        costs = [sse(series, c, mask) for c in singles]
        k = int(np.argmin(costs))
        if len(names) == 1:
            return Fit(self, singles[0], self.report(singles[0].model, spec.model),
                       n_params=1, free=names)
        both = self._search(series, singles[k], mask, self.fields)
        sse_both = sse(series, both, mask)
        dt = float(np.median(np.diff(series.t_s)))
        r1 = series.meas_w - predict(series, singles[k])
        tau = autocorrelation_time_s(np.where(mask, r1, np.nan), dt)
        n_eff = max(float(mask.sum()) * dt / max(tau, dt), 10.0)
        if n_eff * math.log(max(costs[k], 1e-9) / max(sse_both, 1e-9)) > math.log(n_eff):
            return Fit(self, both, self.report(both.model, spec.model), n_params=2,
                       free=self.fields)
        return Fit(self, singles[k], self.report(singles[k].model, spec.model), n_params=1,
                   free=(names[k],))

    def report(self, model: VehicleModel, base: VehicleModel) -> dict[str, float]:
        out = {'drive_efficiency_scale': model.drive_efficiency_scale,
               'regen_efficiency_scale': model.regen_efficiency_scale}
        out.update(effective_efficiencies(model))
        return out


def effective_efficiencies(model: VehicleModel) -> dict[str, float]:
    """Effective drive and regeneration efficiency of the model at 10 m/s, 30 % torque."""
    omega = 10.0 * model.gear_ratio / model.wheel_radius_m
    torque = 0.3 * torque_limit_scalar_nm(omega, model.max_motor_torque_nm,
                                          model.max_motor_power_w)
    force = torque * model.gear_ratio / model.wheel_radius_m
    m = model.with_changes(aux_power_w=0.0, max_regen_power_w=1e12)
    p_drv = float(m.powertrain_dc_w(np.array([10.0]), np.array([force]))[0])
    p_reg = float(m.powertrain_dc_w(np.array([10.0]), np.array([-force]))[0])
    p_mech = force * 10.0
    return {'drive_efficiency': p_mech / p_drv if p_drv > 0 else 0.0,
            'regen_efficiency': -p_reg / p_mech}


class Mass(Effect):
    """Mass off (passengers): residual ~ (k a + g f_r) V m, strongest in acceleration phases.

    Doors open only at stops, so the load is piecewise constant between stops: each
    stop-to-stop segment gets its own mass, and the BIC (effective sample size) decides between
    one mass for the trip and one per segment. ``delta_mass_kg`` is the trip's mean (moving
    time weighted); the windows hold each segment's ``delta_mass_kg``.
    """

    name = 'mass'
    calibration_lookalike = True
    kind = TRIP_KIND
    fields = ('mass_kg',)
    param_keys = {'mass_kg': 'vehicle.mass_kg'}

    def fit(self, series: Series, spec: Spec, mask: BoolArray) -> Fit:
        m0 = spec.model.mass_kg
        lo, hi = 0.6 * m0, m0 + 15000.0

        def f(x: float) -> float:
            return sse(series, spec.with_model(mass_kg=x), mask)
        m = search(f, lo, hi)
        const = spec.with_model(mass_kg=m)
        sse_const = f(m)
        segs = series.segments()
        if len(segs) < 2:
            return Fit(self, const, {'delta_mass_kg': m - m0, 'mass_kg': m})
        values = []
        sse_seg = 0.0
        fitted = 0
        for i0, i1 in segs:
            seg = np.zeros_like(mask)
            seg[i0:i1] = True
            seg &= mask & series.moving
            if (seg.sum() < MIN_SEGMENT_SAMPLES
                    or float(np.max(series.v_mps[i0:i1])) < MIN_SEGMENT_SPEED_MPS):
                values.append(m)
                continue
            local = series.subset(seg)
            ok = np.ones(len(local.t_s), dtype=bool)

            def g(x: float, local: Series = local, ok: BoolArray = ok) -> float:
                return sse(local, const.with_model(mass_kg=x), ok)
            x = search(g, lo, hi, grid=11)
            values.append(x)
            fitted += 1
        breaks = tuple(series.stop_times_s())
        piece = Piecewise('mass_kg', breaks, tuple(values))
        cand = const.with_varying(piece, 'mass_kg')
        r_seg = series.meas_w - predict(series, cand)
        sse_seg = float(np.dot(r_seg[mask], r_seg[mask]))
        # Effective samples from the autocorrelation of what the per-segment model leaves.
        dt = float(np.median(np.diff(series.t_s)))
        tau = autocorrelation_time_s(np.where(mask, r_seg, np.nan), dt)
        n_eff = max(float(mask.sum()) * dt / max(tau, dt), 10.0)
        bic_const = n_eff * math.log(max(sse_const, 1e-9)) + math.log(n_eff)
        bic_seg = n_eff * math.log(max(sse_seg, 1e-9)) + (fitted + 1) * math.log(n_eff)
        if fitted >= 2 and bic_seg < bic_const:
            mean = self._mean(series, piece)
            cur = cand.with_model(mass_kg=mean)
            return Fit(self, cur, {'delta_mass_kg': mean - m0, 'mass_kg': mean},
                       n_params=fitted + 1)
        return Fit(self, const, {'delta_mass_kg': m - m0, 'mass_kg': m})

    @staticmethod
    def _mean(series: Series, piece: Piecewise) -> float:
        w = series.dt_s * series.moving
        return float(np.sum(piece.at(series.t_s) * w) / max(float(np.sum(w)), 1e-9))

    def cv_folds(self, series: Series, time_folds: list[BoolArray]) -> list[BoolArray]:
        return within_stop_folds(series, len(time_folds))

    def finish(self, series: Series, base: Spec, spec: Spec, fit: Fit,
               mask: BoolArray) -> None:
        b = base.model.mass_kg
        piece = spec.varying_of('mass_kg')
        segs = series.segments()
        if piece is None:
            deltas = [spec.model.mass_kg - b] * len(segs)
        else:
            deltas = [float(piece.at(series.t_s[i0:i0 + 1])[0]) - b for i0, _ in segs]
        fit.parameters = {'delta_mass_kg': spec.model.mass_kg - b, 'mass_kg': spec.model.mass_kg,
                          'segments': float(len(segs)),
                          'varies_per_segment': float(piece is not None)}
        if piece is not None:
            fit.parameters['delta_mass_min_kg'] = min(deltas)
            fit.parameters['delta_mass_max_kg'] = max(deltas)
        fit.windows = [{**window_of(series, i0, i1), 'delta_mass_kg': d}
                       for (i0, i1), d in zip(segs, deltas, strict=False)
                       if float(np.max(series.v_mps[i0:i1])) >= 1.0]
        fit.report_extra['segment_delta_mass_kg'] = deltas

    def tracker(self, start: VehicleModel, settings: Settings, noise_w: float,
                fit: Fit) -> EffectTracker | None:
        from busenergy_ros.core.adaptation import OnlineAdapter
        deltas = fit.report_extra.get('segment_delta_mass_kg', [])
        spread = float(np.std(deltas)) if len(deltas) >= 2 else 0.0
        ad = settings.adaptation
        # Mass only: f_r is not this effect (rolling_resistance has its own tracker). With f_r
        # free the regression dilution of the filtered acceleration moved into the intercept:
        # on the SYNTHETIC suite's B trips f_r came out 20-30 % high and the mass 2-5 % low.
        adapter = OnlineAdapter(start, settings.vehicle.max_payload_kg, ad.forgetting_factor,
                                ad.initial_mass_std_kg, estimate_rolling_resistance=False)
        return MassTracker(adapter, door_std_kg=max(spread, MIN_DOOR_STD_KG))


def lag_misfit(series: Series, spec: Spec, mask: BoolArray) -> Callable[[float], float]:
    """SSE of the measured power against ``spec``'s prediction shifted by a lag [s] (linear
    between samples; ``spec``'s own lag left out), for :class:`TimeShift` and the timing
    nuisance (:func:`~busenergy_ros.core.diagnose.selection.timing_nuisance`)."""
    p0 = predict(series, replace(spec, lag_s=0.0))
    t = series.t_s
    meas = series.meas_w[mask]

    def f(lag: float) -> float:
        r = meas - np.interp(t - lag, t, p0)[mask]
        return float(np.dot(r, r))
    return f


class TimeShift(Effect):
    """Measured power lags (or leads) the speed: residual = P(t - L) - P(t); moves no energy."""

    name = 'time_shift'
    param_keys = {'lag_s': 'estimator.power_lag_s'}

    def fit(self, series: Series, spec: Spec, mask: BoolArray) -> Fit:
        lag = search(lag_misfit(series, spec, mask), -2.0, 3.0, grid=51)
        return Fit(self, replace(spec, lag_s=lag), {'lag_s': lag})

    def undo(self, spec: Spec, base: Spec) -> Spec:
        return replace(spec, lag_s=base.lag_s)

    def relevant(self, fit: Fit, min_energy_pct: float,
                 calibration_floor_pct: float = 0.0) -> bool:
        return abs(fit.parameters['lag_s']) >= MIN_LAG_S   # at least 2 samples at 10 Hz

    def finish(self, series: Series, base: Spec, spec: Spec, fit: Fit,
               mask: BoolArray) -> None:
        fit.parameters = {'lag_s': spec.lag_s}
        fit.windows = [window_of(series, 0, len(series.t_s))]

    def learned(self, spec: Spec) -> dict[str, Any]:
        # The diagnosis measures the lag against a prediction at the state's own time; the
        # estimator labels each prediction with its state time plus estimator.power_lag_s.
        return {'estimator.power_lag_s': float(min(max(spec.lag_s, -5.0), 5.0))}


class RoadGrade(Effect):
    """Undeclared grade tied to a place on the route (distance-fixed, repeats every trip).

    Located by :func:`grade_profile` + :func:`grade_windows`; each stretch then gets a
    constant grade, and its ends are refined, by fits through the full model on the samples
    around it. Learned as a route (``route.csv``), not as a parameter.
    """

    name = 'road_grade'
    cross_validate = False
    n_params = 3
    located_in_distance = True
    changes_route = True

    def undo(self, spec: Spec, base: Spec) -> Spec:
        return replace(spec, route=base.route)

    def relevant(self, fit: Fit, min_energy_pct: float,
                 calibration_floor_pct: float = 0.0) -> bool:
        """Does it matter: moves the trip's energy, or the energy to go along the route.

        A grade that climbs and descends again moves the trip's totals little but the energy
        to go by the potential energy of its elevation swing (``elevation_swing_energy_pct``,
        of the measured discharged energy); either must reach the floor.
        """
        share = max(fit.evidence.get('energy_change_pct', 0.0),
                    fit.evidence.get('elevation_swing_energy_pct', 0.0))
        return share >= min_energy_pct

    def learned(self, spec: Spec) -> dict[str, Any]:
        return {}

    def fit(self, series: Series, spec: Spec, mask: BoolArray) -> Fit:
        return self._fit(series, spec, mask, ())

    def refit(self, series: Series, spec: Spec, mask: BoolArray, previous: Fit) -> Fit:
        """The previous fit's stretches re-fitted (grade and ends) on ``spec``, plus any
        stretch the profile finds elsewhere.

        With another effect now in place (a passenger mass), the profile's spread, which
        holds the model's misfit, can rise and hide a stretch that is there (SUMO hill with
        passengers: the -2.3 % descent under a 2.8 % threshold once a trip-mean mass was
        added), so a stretch once found is not dropped by the threshold again; it still must
        be seen outside regenerative braking. Overlapping stretches are re-fitted as one.
        """
        # overlapping stretches: one, re-fitted whole
        return self._fit(series, spec, mask,
                         tuple(merge_intervals(previous.extra.get('windows', ()))))

    def _fit(self, series: Series, spec: Spec, mask: BoolArray,
             keep: tuple[tuple[float, float], ...]) -> Fit:
        if spec.route is None:
            return Fit(self, spec, {}, evidence={'no_route': 1.0})
        centres, g, info = grade_profile(series, spec, mask)
        wins, sigma, thr = grade_windows(centres, g, info)
        stretches: list[tuple[float, float, float]] = []
        dropped: list[tuple[float, float, float]] = []
        route0 = spec.route
        # The largest elevation changes first (what a stretch moves the energy by; a long
        # descent at 2 % before a short bump at 3 %); at most MAX_STRETCHES. Stretches to keep
        # come first, new ones only where none is kept.
        wins = [w for w in wins if not any(w[0] < b and a < w[1] for a, b in keep)]
        wins = list(keep) + sorted(wins, key=lambda w: -float(np.sum(np.abs(
            g[(centres >= w[0]) & (centres <= w[1])]))))[:max(MAX_STRETCHES - len(keep), 0)]
        for s0, s1 in wins:
            near = mask & (series.s_m > s0 - GRADE_FIT_MARGIN_M) & (
                series.s_m < s1 + GRADE_FIT_MARGIN_M)
            local = series.subset(near)
            local_ok = local.ok
            # Earlier stretches are in the route; this one is a grade offset on [a, b] (the
            # route's grade smoothing is applied once, when the route is built).
            local_spec = replace(spec, route=route_with_grades(route0, stretches)
                                 if stretches else route0)

            # Without a time shift a grade offset on [a, b] changes the prediction there only:
            # the SSE is that of the samples outside (fixed) plus the inside's, which alone are
            # evaluated per trial grade (the end moves take ~2,000 evaluations per stretch).
            local_r = (None if local_spec.lag_s
                       else local.meas_w - predict(local, local_spec))

            def fit_grade(a: float, b: float, local: Series = local,
                          local_ok: BoolArray = local_ok, local_r: FloatArray | None = local_r,
                          local_spec: Spec = local_spec) -> tuple[float, float]:
                inside = (local.s_m >= a) & (local.s_m <= b)
                if local_r is None:   # a time shift moves samples across the ends
                    delta = inside.astype(np.float64)

                    def f(x: float) -> float:
                        r = local.meas_w - predict(local, local_spec, grade_delta=x * delta)
                        return float(np.dot(r[local_ok], r[local_ok]))
                else:
                    out_r = local_r[local_ok & ~inside]
                    out_sse = float(np.dot(out_r, out_r))
                    sub = local.subset(inside & local_ok)

                    def f(x: float) -> float:
                        r = sub.meas_w - predict(sub, local_spec, grade_delta=x)
                        return out_sse + float(np.dot(r, r))
                x = search(f, -0.12, 0.12, grid=13)
                return x, f(x)
            gr, best = fit_grade(s0, s1)
            for _ in range(8):  # move the ends while the fit improves
                moves = []
                for d in (-40.0, -20.0, -10.0, 10.0, 20.0, 40.0):
                    for a, b in ((s0 + d, s1), (s0, s1 + d)):
                        if (b - a >= GRADE_MIN_LENGTH_M / 2 and a > s0 - GRADE_FIT_MARGIN_M + 20
                                and b < s1 + GRADE_FIT_MARGIN_M - 20):
                            x, val = fit_grade(a, b)
                            moves.append((val, x, a, b))
                if not moves:
                    break
                val, x, a, b = min(moves)
                if val >= best * (1.0 - 1e-4):
                    break
                best, gr, s0, s1 = val, x, a, b
            if not grade_seen_outside_braking(local, local_spec, s0, s1, gr):
                dropped.append((s0, s1, gr))
                continue
            stretches.append((s0, s1, gr))
        windows = [(a, b) for a, b, _ in stretches]
        # Reported and applied as the road's grade per piece: the offsets may overlap.
        stretches = grade_pieces(stretches)
        route = route_with_grades(route0, stretches) if stretches else route0
        cur = replace(spec, route=route)
        params: dict[str, float] = {}
        if stretches:
            grades = [x for _, _, x in stretches]
            params = {'grade_min': min(grades), 'grade_max': max(grades),
                      'elevation_change_m': float(sum((b - a) * x for a, b, x in stretches))}
        # Up and down a hill, the trip's totals hardly move (what the climb costs the descent
        # largely returns), but the energy to go along the route does: by the potential
        # energy of the elevation swing between the stretches' lowest and highest point.
        rise = np.cumsum([0.0] + [(b - a) * x for a, b, x in stretches])
        swing_j = (spec.model.mass_kg * spec.model.gravity_mps2
                   * float(np.max(rise) - np.min(rise)))
        discharged = energies_j(np.nan_to_num(series.meas_w) * mask, series.dt_s)[0]
        return Fit(self, cur, params, n_params=3 * max(len(stretches), 1),
                   evidence={'elevation_swing_energy_pct': 100.0 * swing_j / max(discharged,
                                                                                 1.0),
                             'profile_sigma': sigma, 'profile_threshold': thr,
                             'stretches_only_in_braking': float(len(dropped)),
                             'profile_peak_z': (float(np.max(np.abs(g[info > 0]))) / sigma
                                                if sigma > 0 else 0.0)},
                   extra={'stretches': stretches, 'windows': windows,
                          'profile': (centres, g, info)})

    def finish(self, series: Series, base: Spec, spec: Spec, fit: Fit,
               mask: BoolArray) -> None:
        fit.windows = [{**w, 'grade': gr} for a, c, gr in fit.extra['stretches']
                       for w in windows_in_time(series, [(a, c)])]


def grade_seen_outside_braking(local: Series, spec: Spec, s0: float, s1: float,
                               grade: float) -> bool:
    """Is a grade stretch also seen where no regeneration cap can act (traction, cruise)?

    A grade changes the force on every sample of its stretch -- in acceleration, in cruise and
    in braking alike, on every pass. A regeneration cap changes only samples where the model
    regenerates more than the cap, i.e. in regenerative braking. A stretch whose grade is
    carried by regenerative braking alone is therefore no evidence of a grade: its grade,
    re-fitted on the stretch's other samples, must have the same sign and at least
    :data:`GRADE_DRIVE_AGREEMENT` of the magnitude; with less than :data:`GRADE_MIN_DRIVE_S`
    of such samples the grade is unobservable there.

    Args:
        local: The samples around the stretch.
        spec: The model without this stretch.
        s0: Start of the stretch [m].
        s1: End of the stretch [m].
        grade: Its grade fitted on all samples (rise over run).
    """
    p = predict(local, spec)
    inside = (local.s_m >= s0) & (local.s_m <= s1)
    regen_braking = (local.a_mps2 < -REGEN_BRAKING_MPS2) & (p < 0.0)
    drive = inside & local.ok & local.moving & ~regen_braking
    if float(np.sum(local.dt_s[drive])) < GRADE_MIN_DRIVE_S:
        return False
    delta = inside.astype(np.float64)

    def f(x: float) -> float:
        r = local.meas_w - predict(local, spec, grade_delta=x * delta)
        return float(np.dot(r[drive], r[drive]))
    x = search(f, -0.12, 0.12, grid=13)
    return x * grade > 0.0 and abs(x) >= GRADE_DRIVE_AGREEMENT * abs(grade)


EFFECTS: tuple[Effect, ...] = (RoadGrade(), Mass(), AuxPower(), RollingResistance(),
                               Headwind(), RegenLimit(), Efficiency(), TimeShift())
EFFECT_NAMES = tuple(e.name for e in EFFECTS)

__all__ = ['EFFECTS', 'EFFECT_NAMES', 'ROUTE_KIND', 'TRIP_KIND', 'Effect', 'Fit',
           'autocorrelation_time_s', 'effective_efficiencies']
