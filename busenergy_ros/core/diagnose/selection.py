"""Selection: which effects the evidence supports, and their joint parameters.

Forward selection over single effects and pairs of :data:`~busenergy_ros.core.diagnose.effects.
EFFECTS`. A candidate is accepted only if

(a) its blocked cross-validated SSE drops by at least :data:`MIN_CV_GAIN` and it improves at
    least :data:`MIN_FOLDS_IMPROVED` of :data:`CV_FOLDS` folds (contiguous time folds cut at
    stops; an effect that changes at stops is validated on blocks inside every segment);
(b) its BIC, with the effective sample size from the autocorrelation time of what it leaves,
    drops;
(c) it matters: it changes the trip's predicted discharged or regenerated energy by at least
    :data:`MIN_ENERGY_SHARE` of the measured one -- and a look-alike of calibration error
    (mass, f_r, wind, efficiency) by more than mass, C_d and f_r within their calibration
    uncertainty can, and it explains more of the residual than they can (the nuisance fit).

``road_grade`` cannot be cross-validated over time on one pass of the route; it needs a robust
z-score of its profile and an SSE drop of at least half :data:`MIN_CV_GAIN`. Among accepted
candidates the rank is the mean of the time-CV, the speed-band CV (fit below 7 m/s, test above
and vice versa) and the regime CV (fit on all but one of acceleration, cruise, braking and
standstill, test on that one): a physical effect extrapolates across speeds and regimes, a
look-alike does not. Pairs of the best single candidates are fitted jointly; a pair must beat
the best single by :data:`MIN_CV_GAIN` / 2 on that rank and, when both members are validated
over time, take :data:`MIN_CV_GAIN` of the time-blocked CV SSE the best accepted single leaves
(what a second effect must take in a later round). Up to :data:`MAX_EFFECTS` effects; after
the selection every chosen effect is re-fitted with the others in place, and one that no
longer matters is dropped.

Identifiability (``doc/diagnose.md``): an effect that alone acts on some samples (aux at
standstill, :meth:`Effect.sole_signature`) is tried first when its residual there is
significant (:func:`signature_significant`), and may pass (a) by the blocked CV on those
samples (:data:`SIGNATURE_MIN_CV_GAIN`) when the driving samples' misfit drowns it in the
whole trip's; the free scalars of a pair are polished jointly
(:func:`polish_jointly`); the other member of a pair with a located effect must pass the
blocked CV on top of it; a located effect and the others are alternated to their joint fit
(:func:`alternate`, in a pair and in :func:`refine`, whose first pass re-fits the located
effect against the trip means of the piecewise effects).

After the selection (which is unchanged by it), the declared mass, unless a chosen effect owns
it, is refined on the diagnosed model within the calibration uncertainty
(:func:`calibration_refinement`) and carried into the learned values: the calibration error is
not named, but it is the same on every trip of the bus.
"""
from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from busenergy_ros.core.diagnose.effects import (EFFECTS, MIN_LAG_S, Effect, Fit, TimeShift,
                                                 lag_misfit)
from busenergy_ros.core.diagnose.grade import grade_profile, grade_windows
from busenergy_ros.core.diagnose.series import (
    BoolArray,
    FloatArray,
    Series,
    autocorrelation_time_s,
    energies_j,
    noise_std_w,
    segment_residual,
)
from busenergy_ros.core.diagnose.spec import Spec, predict, search, sse

MIN_CV_GAIN = 0.03          # share of the cross-validated SSE an effect must remove
MIN_ENERGY_SHARE = 0.02     # share of measured discharged or regenerated energy it must move
MIN_FOLDS_IMPROVED = 4      # of CV_FOLDS
CV_FOLDS = 5
MAX_EFFECTS = 3
SPEED_BAND_MPS = 7.0
TOP_CANDIDATES = 4
PAIR_POOL = 4
PAIR_MIN_GAIN = 0.01
CALIBRATION_UNCERTAINTY = 0.015
CALIBRATION_SSE_FACTOR = 1.0
CALIBRATION_FLOOR_FACTOR = 1.5
CALIBRATED_FIELDS = ('mass_kg', 'drag_coefficient', 'rolling_resistance_coefficient')
#: The calibrated fields refined after the selection (:func:`calibration_refinement`): the
#: mass only. C_d and f_r trade against each other on a city trip and against what the
#: declared model lacks structurally: refined as well, both sat at their +1.5 % bound on
#: nearly every trip of the generator's suite and of SUMO, and carried to the evaluation trip
#: they took SUMO's constant-effect cases within +-2 % from 22 to 19 of 22 (doc/diagnose.md).
#: Model field -> its parameter name.
REFINED_FIELDS = {'mass_kg': 'vehicle.mass_kg'}
#: A sub-sample lag of the measured power at least this far from the declared
#: ``estimator.power_lag_s`` is carried over as the logger's timing (:func:`timing_nuisance`) [s].
TIMING_MIN_S = 0.01


def time_folds(series: Series, k: int) -> list[BoolArray]:
    """K contiguous time folds, cut at the standstill nearest each 1/K of the trip."""
    n = len(series.t_s)
    cuts = [0]
    mids = [(a + b) // 2 for a, b in series.stops]
    for j in range(1, k):
        target = j * n // k
        if mids:
            c = min(mids, key=lambda m: abs(m - target))
            if abs(c - target) > n // (3 * k):
                c = target
        else:
            c = target
        cuts.append(max(c, cuts[-1] + 1))
    cuts.append(n)
    out = []
    for a, b in zip(cuts[:-1], cuts[1:], strict=False):
        m = np.zeros(n, dtype=bool)
        m[a:b] = True
        out.append(m)
    return out


def cross_validate(series: Series, effect: Effect, spec: Spec, base_mask: BoolArray,
                   folds: list[BoolArray]) -> tuple[float, float, int]:
    """Cross-validated SSE of ``spec`` and of ``spec`` + effect; folds improved."""
    return _blocked_cv(series, spec, base_mask, folds,
                       lambda train: effect.fit(series, spec, train).spec)


def _blocked_cv(series: Series, spec: Spec, mask: BoolArray, folds: list[BoolArray],
                fit_on: Callable[[BoolArray], Spec], test_within: BoolArray | None = None
                ) -> tuple[float, float, int]:
    """SSE on each held-out fold of ``spec`` and of ``fit_on(training mask)``, summed; and the
    number of folds the fitted spec improved. With ``test_within`` the held-out SSE is taken on
    those samples of each fold only."""
    sse0 = sse1 = 0.0
    better = 0
    p0 = predict(series, spec)
    for fm in folds:
        test = fm & mask if test_within is None else fm & mask & test_within
        p1 = predict(series, fit_on(~fm & mask))
        a = float(np.sum((series.meas_w[test] - p0[test]) ** 2))
        b = float(np.sum((series.meas_w[test] - p1[test]) ** 2))
        sse0 += a
        sse1 += b
        better += int(b < a)
    return sse0, sse1, better


@dataclass
class Diagnosis:
    """The outcome of :func:`diagnose`.

    Attributes:
        effects: The chosen fits (joint parameters).
        spec: The declared model with the chosen effects (and the calibration refinement).
        base: The declared model.
        noise_w: Power noise [W].
        tau_s: Autocorrelation time of the declared model's residual [s].
        candidates: Every tested candidate (singles and pairs) with its evidence.
        residual_segments: Segments of the declared model's residual.
        profile: The declared model's grade-correction profile (or None).
        profile_windows: Its significant stretches.
        calibration: The nuisance fit within the calibration uncertainty: relative change of
            mass, C_d and f_r, the uncertainty, and the energy floor it sets [%].
        start: The declared model with the calibration nuisance (where selection starts).
        timing: The sub-sample lag of the measured power behind the diagnosed model
            (:func:`timing_nuisance`); empty when ``time_shift`` was named.
        refinement: The calibration refined on the diagnosed model
            (:func:`calibration_refinement`): relative change of each refined field (the mass
            unless an effect owns it), in ``spec`` and carried into the learned values; empty
            when off, owned or absorbed (:attr:`Effect.absorbs`).
    """

    effects: list[Fit]
    spec: Spec
    base: Spec
    noise_w: float
    tau_s: float
    candidates: list[dict[str, Any]]
    residual_segments: list[dict[str, float]]
    profile: tuple[FloatArray, FloatArray, FloatArray] | None = None
    profile_windows: list[tuple[float, float]] = field(default_factory=list)
    calibration: dict[str, float] = field(default_factory=dict)
    start: Spec | None = None
    timing: dict[str, float] = field(default_factory=dict)
    refinement: dict[str, float] = field(default_factory=dict)

    @property
    def names(self) -> list[str]:
        """Names of the effects found (``['none']`` if none)."""
        return [f.name for f in self.effects] or ['none']


def calibration_nuisance(series: Series, base: Spec, uncertainty: float,
                         mask: BoolArray, *, declared: Spec | None = None,
                         fields: Sequence[str] = CALIBRATED_FIELDS
                         ) -> tuple[Spec, dict[str, float]]:
    """Fit mass, C_d and f_r within ``+-uncertainty`` of the declared values (not an effect).

    A calibration is never exact; what is left of it must not be named as an effect, nor stop
    a real effect from being seen. Returns the adjusted spec and the relative adjustments.

    Args:
        series: The trip.
        base: The model the adjustment is fitted on top of.
        uncertainty: Relative uncertainty of the declared values.
        mask: Samples to fit.
        declared: The model whose values the bounds and the relative changes refer to
            (default ``base``).
        fields: The model fields to adjust (any of :data:`CALIBRATED_FIELDS`).
    """
    ref = base if declared is None else declared
    spec = base
    out: dict[str, float] = {f: 0.0 for f in fields}
    if uncertainty <= 0.0 or not fields:
        return spec, out
    for _ in range(2 if len(fields) > 1 else 1):
        for f in fields:
            b = float(getattr(ref.model, f))

            def cost(x: float, f: str = f, spec: Spec = spec) -> float:
                return sse(series, spec.with_model(**{f: x}), mask)
            x = search(cost, b * (1.0 - uncertainty), b * (1.0 + uncertainty), grid=7)
            spec = spec.with_model(**{f: x})
            out[f] = x / b - 1.0
    return spec, out


def calibration_refinement(series: Series, spec: Spec, base: Spec, chosen: Sequence[Fit],
                           uncertainty: float, mask: BoolArray
                           ) -> tuple[Spec, dict[str, float]]:
    """The declared calibration refined on the diagnosed model (carried into the learned values).

    After the selection, the fields of :data:`REFINED_FIELDS` (the mass) that no chosen effect
    owns (``Effect.fields``) are fitted on top of the diagnosed model ``spec``, within
    ``+-uncertainty`` of the declared value in ``base``: the calibration error the diagnosis
    trip shows, which is not an effect (never named, no evidence rules) but is the same on
    every trip of the bus. An owned field (a fitted passenger mass) is the effect's, and a trip
    effect's field is re-estimated on another trip anyway; a field an effect's fit absorbs
    (:attr:`Effect.absorbs`: the mass beside a fitted f_r) is left as declared.

    Returns:
        The spec with the refinement, and the relative change of each refined field.
    """
    owned = {f for fit in chosen for f in fit.effect.fields + fit.effect.absorbs}
    free = tuple(f for f in REFINED_FIELDS if f not in owned)
    return calibration_nuisance(series, spec, uncertainty, mask, declared=base, fields=free)


def calibration_floor_pct(series: Series, spec: Spec, uncertainty: float,
                          measured: tuple[float, float], mask: BoolArray) -> float:
    """Energy change [% of measured] that the calibration uncertainty alone can make.

    Mass, C_d and f_r all moved by ``+uncertainty`` (and all by ``-uncertainty``): the larger
    change of the discharged or regenerated energy.
    """
    p0 = predict(series, spec)
    e0 = energies_j(p0 * mask, series.dt_s)
    worst = 0.0
    for sign in (1.0, -1.0):
        moved = spec.with_model(**{f: float(getattr(spec.model, f)) * (1.0 + sign * uncertainty)
                                   for f in CALIBRATED_FIELDS})
        e1 = energies_j(predict(series, moved) * mask, series.dt_s)
        worst = max(worst, abs(e1[0] - e0[0]) / max(measured[0], 1.0),
                    abs(e1[1] - e0[1]) / max(measured[1], 1.0))
    return 100.0 * worst


def regimes(series: Series) -> dict[str, BoolArray]:
    """Sample masks of the driving regimes that separate the effects (identifiability)."""
    moving = series.moving & series.ok
    return {'accel': moving & (series.a_mps2 > 0.3),
            'cruise': moving & (np.abs(series.a_mps2) <= 0.3) & (series.v_mps > 3.0),
            'braking': moving & (series.a_mps2 < -0.3),
            'standstill': (series.raw_v_mps <= 0.0) & series.ok}


class _Candidate:
    """A single effect or a pair, fitted jointly, with its evidence."""

    def __init__(self, members: tuple[Effect, ...], fits: list[Fit], spec: Spec) -> None:
        self.members = members
        self.fits = fits          # one per member, in member order
        self.spec = spec          # the joint spec
        self.evidence: dict[str, float] = {}
        self.member_share: list[float] = []

    @property
    def name(self) -> str:
        return ' + '.join(e.name for e in self.members)

    @property
    def n_params(self) -> int:
        return sum(f.n_params for f in self.fits)


def fit_members(series: Series, spec: Spec, start: Spec, members: tuple[Effect, ...],
                mask: BoolArray) -> tuple[list[Fit], Spec]:
    """Fit one effect, or a pair jointly (second on top of the first, then the first again).

    Two effects whose signatures overlap (rolling resistance, a force constant in speed, and
    a headwind, ``(V + w)^2 - V^2``) have a long narrow SSE valley: fitting one after the
    other stops far from its bottom and the pair looks no better than the first alone. Their
    free scalar parameters are therefore polished together (:func:`polish_jointly`).

    Returns:
        The fits in member order and the joint spec.
    """
    first = members[0].fit(series, spec, mask)
    if len(members) == 1:
        return [first], first.spec
    second = members[1].fit(series, first.spec, mask)
    again = members[0].refit(series, members[0].undo(second.spec, start), mask, first)
    # The first again on top of the second, unless that fits worse (a grade re-fitted on a
    # trip mass may lose a stretch that the mass made look less significant).
    sse_again, sse_second = sse(series, again.spec, mask), sse(series, second.spec, mask)
    if sse_again <= sse_second:
        fits = [again, second]
        joint_spec, joint_sse = again.spec, sse_again
    else:
        fits = [first, second]
        joint_spec, joint_sse = second.spec, sse_second
    if any(not e.cross_validate for e in members):
        # A located member and a free one: alternate to the joint fit (alternate()).
        joint_spec = alternate(series, start, fits, joint_spec, mask, (1, 0),
                               sse_spec=joint_sse)
    joint = polish_jointly(series, joint_spec, fits, mask)
    if joint is not joint_spec:
        fits = [Fit(f.effect, joint, f.effect.report(joint.model, spec.model),
                    n_params=f.n_params, windows=f.windows, evidence=f.evidence,
                    extra=f.extra, report_extra=f.report_extra, free=f.free) for f in fits]
    return fits, joint


JOINT_MAX_EVALUATIONS = 120
SIGNATURE_Z = 5.0
#: An effect tried first for its significant sole signature (aux at standstill) whose CV gain
#: over the whole trip falls short of MIN_CV_GAIN (the driving samples' misfit dominates the
#: SSE) still passes (a) when the blocked CV on its signature samples drops by this share,
#: over as many folds, and the whole trip's CV SSE drops at all. On a SYNTHETIC SUMO trip
#: with Krauss's instant accelerations (power RMSE 18 kW) an aux load of +1.6 kW took 53 %
#: of the standstill SSE and 1.1 % of the trip's: it was named `none`, B's net -9.2 %.
SIGNATURE_MIN_CV_GAIN = 0.2


def polish_jointly(series: Series, spec: Spec, fits: Sequence[Fit], mask: BoolArray) -> Spec:
    """Minimize the SSE over the free scalar parameters of several fits together.

    Nelder-Mead in coordinates scaled to each parameter's search bounds, started at the
    one-after-the-other result; returns ``spec`` itself when fewer than two parameters are
    free or nothing improves.
    """
    names: list[str] = []
    bounds: list[tuple[float, float]] = []
    for f in fits:
        fb = getattr(f.effect, 'field_bounds', None)
        if not f.free or fb is None:
            return spec
        b = fb(spec.model)
        for name in f.free:
            names.append(name)
            bounds.append(b[name])
    if len(names) < 2 or len(fits) < 2:
        return spec
    from scipy.optimize import minimize
    lo = np.array([b[0] for b in bounds])
    span = np.array([b[1] - b[0] for b in bounds])
    x0 = np.array([float(getattr(spec.model, n)) for n in names])

    def at(u: FloatArray) -> Spec:
        x = lo + span * np.clip(u, 0.0, 1.0)
        return spec.with_model(**{n: float(v) for n, v in zip(names, x, strict=True)})

    def cost(u: FloatArray) -> float:
        return sse(series, at(u), mask)
    u0 = (x0 - lo) / span
    f0 = cost(u0)
    simplex = np.vstack([u0] + [u0 + 0.02 * np.eye(len(names))[i] for i in range(len(names))])
    res = minimize(cost, u0, method='Nelder-Mead',
                   options={'initial_simplex': simplex, 'maxfev': JOINT_MAX_EVALUATIONS,
                            'xatol': 1e-4, 'fatol': 1e-7 * max(f0, 1.0)})
    if not res.success and res.fun >= f0:
        return spec
    return at(res.x) if res.fun < f0 * (1.0 - 1e-6) else spec


def signature_significant(series: Series, residual_w: FloatArray, where: BoolArray,
                          z: float = SIGNATURE_Z) -> bool:
    """Is the residual on the samples ``where`` (e.g. standstills) different from zero?

    Chi-square over the contiguous runs of ``where`` (each stop apart, so a load switching
    between stops counts too): the run means against their standard errors (the spread of
    the residual around each run's mean, inflated by its autocorrelation time).
    Significant when the statistic exceeds its expectation by ``z`` standard deviations.
    """
    idx = np.flatnonzero(where & np.isfinite(residual_w))
    if idx.size < 20:
        return False
    runs = np.split(idx, np.flatnonzero(np.diff(idx) > 1) + 1)
    runs = [r for r in runs if r.size >= 5]
    if not runs:
        return False
    means = np.array([float(np.mean(residual_w[r])) for r in runs])
    centred = np.concatenate([residual_w[r] - m for r, m in zip(runs, means, strict=True)])
    dt = float(np.median(np.diff(series.t_s)))
    tau = autocorrelation_time_s(centred, dt)
    scale = max(float(np.std(centred)), 1.0) * math.sqrt(max(tau, dt) / dt)
    chi2 = float(sum((m / (scale / math.sqrt(r.size))) ** 2
                     for r, m in zip(runs, means, strict=True)))
    k = len(runs)
    return chi2 > k + z * math.sqrt(2.0 * k)


def member_relevant(effect: Effect, fit: Fit, share_pct: float,
                    floors: tuple[float, float]) -> bool:
    """Does ``effect`` matter when it moves the energy by ``share_pct`` (its own rule).

    ``floors``: the energy floor of every effect and that of a calibration look-alike [%].
    """
    probe = Fit(effect, fit.spec, fit.parameters,
                evidence={**fit.evidence, 'energy_change_pct': share_pct})
    return effect.relevant(probe, *floors)


def _cv_members(series: Series, members: tuple[Effect, ...], spec: Spec, start: Spec,
                mask: BoolArray, folds: list[BoolArray], test_within: BoolArray | None = None
                ) -> tuple[float, float, int]:
    return _blocked_cv(series, spec, mask, folds,
                       lambda train: fit_members(series, spec, start, members, train)[1],
                       test_within)


def diagnose(series: Series, base: Spec, effects: Sequence[Effect] = EFFECTS,
             max_effects: int = MAX_EFFECTS,
             progress: Callable[[str], None] | None = None,
             calibration_uncertainty: float = CALIBRATION_UNCERTAINTY,
             refine_calibration: bool = True) -> Diagnosis:
    """Forward selection over single effects and pairs (module docstring).

    Args:
        series: The trip.
        base: The declared model.
        effects: Candidate effects.
        max_effects: At most this many effects.
        progress: Called with a line per round.
        calibration_uncertainty: Relative uncertainty of the declared mass, C_d and f_r.
        refine_calibration: Refine the declared mass (unless an effect owns it) on the
            diagnosed model, within the uncertainty (:func:`calibration_refinement`).
    """
    ok = series.ok
    dt_med = float(np.median(np.diff(series.t_s)))
    noise = noise_std_w(series)
    measured = energies_j(np.nan_to_num(series.meas_w) * ok, series.dt_s)
    r0 = series.meas_w - predict(series, base)
    tau = autocorrelation_time_s(r0, dt_med)
    series.tau_s = tau
    segs = segment_residual(series.t_s, r0, noise)
    folds = time_folds(series, CV_FOLDS)
    speed_bands = [ok & (series.v_mps < SPEED_BAND_MPS), ok & (series.v_mps >= SPEED_BAND_MPS)]
    regime_masks = regimes(series)
    regime_folds = [m for m in regime_masks.values() if m.sum() >= 50]
    # Calibration error is not an effect: what mass, C_d and f_r within their uncertainty can
    # explain (SSE drop, energy change) is a floor every candidate must clear. The selection
    # itself starts from the declared model, so an effect's parameter is absolute.
    start = base
    sse_base = sse(series, base, ok)
    nuisance_spec, nuisance = calibration_nuisance(series, base, calibration_uncertainty, ok)
    nuisance_gain = (100.0 * (sse_base - sse(series, nuisance_spec, ok)) / sse_base
                     if sse_base > 0 else 0.0)
    floor_cal = calibration_floor_pct(series, start, calibration_uncertainty, measured, ok)
    floors = (100.0 * MIN_ENERGY_SHARE, CALIBRATION_FLOOR_FACTOR * floor_cal)
    calibration = {**{f'{k}_relative_change': v for k, v in nuisance.items()},
                   'uncertainty': calibration_uncertainty,
                   'sse_drop_by_calibration_pct': nuisance_gain,
                   'energy_floor_from_calibration_pct': floor_cal,
                   'energy_floor_pct': floors[0],
                   'energy_floor_lookalike_pct': max(floors)}
    spec = start
    chosen: list[Fit] = []
    candidates: list[dict[str, Any]] = []
    remaining = list(effects)
    profile = None
    pwins: list[tuple[float, float]] = []
    if base.route is not None:
        profile = grade_profile(series, base)
        pwins = grade_windows(*profile)[0]
    n = int(ok.sum())

    def energy_share(p_a: FloatArray, p_b: FloatArray) -> float:
        ea = energies_j(p_a * ok, series.dt_s)
        eb = energies_j(p_b * ok, series.dt_s)
        return 100.0 * max(abs(ea[0] - eb[0]) / max(measured[0], 1.0),
                           abs(ea[1] - eb[1]) / max(measured[1], 1.0))

    def evaluate(cand: _Candidate, sse_cur: float, p_cur: FloatArray) -> float:
        p1 = predict(series, cand.spec)
        sse1 = float(np.sum((series.meas_w[ok] - p1[ok]) ** 2))
        gain = (sse_cur - sse1) / sse_cur if sse_cur > 0 else 0.0
        # Effective sample size from the autocorrelation of what the candidate leaves: a
        # residual that still holds an effect is correlated over long spans.
        tau1 = autocorrelation_time_s(series.meas_w - p1, dt_med)
        n_eff = max(n * dt_med / max(tau1, dt_med), 10.0)
        dbic = n_eff * math.log(sse_cur / max(sse1, 1e-9)) - cand.n_params * math.log(n_eff)
        ev = cand.evidence
        ev.update({'sse_drop_pct': 100.0 * gain, 'bic_drop': dbic,
                   'energy_change_pct': energy_share(p1, p_cur),
                   'explained_variance': gain, 'effective_samples': n_eff})
        r_cur, r1 = series.meas_w - p_cur, series.meas_w - p1
        for key, m in regime_masks.items():
            a = float(np.sum(r_cur[m] ** 2))
            ev[f'sse_drop_{key}_pct'] = 100.0 * (a - float(np.sum(r1[m] ** 2))) / a if a else 0.0
        if len(cand.members) > 1:   # each member must matter with the other in place
            cand.member_share = [energy_share(p1, predict(series, e.undo(cand.spec, start)))
                                 for e in cand.members]
            ev['member_energy_change_pct'] = min(cand.member_share)
        else:
            cand.member_share = [ev['energy_change_pct']]
        return gain

    def passes(cand: _Candidate, sse_cur: float) -> tuple[bool, float]:
        ev = cand.evidence
        first = cand.members[0]
        relevant = all(member_relevant(e, f, share, floors) for e, f, share in zip(
            cand.members, cand.fits, cand.member_share, strict=True))
        lookalike = any(e.calibration_lookalike for e in cand.members)
        ok_ = (ev['bic_drop'] > 0.0 and relevant
               and (not lookalike
                    or ev['sse_drop_pct'] >= CALIBRATION_SSE_FACTOR * nuisance_gain))
        if not all(e.cross_validate for e in cand.members):
            ok_ = ok_ and ev['sse_drop_pct'] >= 100.0 * MIN_CV_GAIN / 2
            others = tuple(e for e in cand.members if e.cross_validate)
            if ok_ and others:
                # A located member (a grade: one pass over each place) cannot be validated
                # over time, and any extra parameter lowers the in-sample SSE; so the others
                # must earn their place by the blocked CV on top of it, as in a later round.
                located = cand.spec
                for e in others:
                    located = e.undo(located, start)
                c0, c1, better = _cv_members(series, others, located, start, ok,
                                             others[0].cv_folds(series, folds))
                cv_gain = (c0 - c1) / c0 if c0 > 0 else 0.0
                ev.update({'cv_sse_drop_pct': 100.0 * cv_gain,
                           'cv_folds_improved': float(better)})
                ok_ = cv_gain >= MIN_CV_GAIN and better >= MIN_FOLDS_IMPROVED
            return ok_, ev['sse_drop_pct'] / 100.0
        if ok_:
            c0, c1, better = _cv_members(series, cand.members, spec, start, ok,
                                         first.cv_folds(series, folds))
            cv_gain = (c0 - c1) / c0 if c0 > 0 else 0.0
            ev.update({'cv_sse_drop_pct': 100.0 * cv_gain, 'cv_folds_improved': float(better)})
            ok_ = cv_gain >= MIN_CV_GAIN and better >= MIN_FOLDS_IMPROVED
            where = (first.sole_signature(series) if len(cand.members) == 1
                     and ev.get('sole_signature_significant') else None)
            if not ok_ and where is not None and cv_gain > 0.0 and better >= MIN_FOLDS_IMPROVED:
                # Its own signature: where no other effect acts (aux at standstill), the
                # blocked CV on those samples is the test that the driving samples' misfit
                # cannot drown (SIGNATURE_MIN_CV_GAIN).
                w0, w1, w_better = _cv_members(series, cand.members, spec, start, ok,
                                               first.cv_folds(series, folds), where)
                sig_gain = (w0 - w1) / w0 if w0 > 0 else 0.0
                ev['signature_cv_sse_drop_pct'] = 100.0 * sig_gain
                ok_ = sig_gain >= SIGNATURE_MIN_CV_GAIN and w_better >= MIN_FOLDS_IMPROVED
            if ok_ and all(e.speed_band_cv for e in cand.members):
                s0_, s1_, _ = _cv_members(series, cand.members, spec, start, ok, speed_bands)
                ev['speed_cv_sse_drop_pct'] = 100.0 * (s0_ - s1_) / s0_
            else:
                ev['speed_cv_sse_drop_pct'] = ev['cv_sse_drop_pct']
            if ok_:
                # Identifiability: fit on all but one driving regime, test on that one.
                g0, g1, _ = _cv_members(series, cand.members, spec, start, ok, regime_folds)
                ev['regime_cv_sse_drop_pct'] = 100.0 * (g0 - g1) / g0 if g0 > 0 else 0.0
        score = (ev.get('cv_sse_drop_pct', 0.0) + ev.get('speed_cv_sse_drop_pct', 0.0)
                 + ev.get('regime_cv_sse_drop_pct', 0.0)) / 300.0
        return ok_, score

    for round_no in range(max_effects):
        sse_cur = sse(series, spec, ok)
        p_cur = predict(series, spec)
        # An effect that alone acts on some samples (aux at standstill) and whose residual is
        # significant there is tried first: otherwise mass or rolling resistance absorb its
        # share while driving and it no longer passes the CV on what is left.
        first_choice = []
        for eff in remaining:
            where = eff.sole_signature(series)
            if where is not None and signature_significant(series, series.meas_w - p_cur,
                                                           where & ok):
                first_choice.append(eff)
        singles: list[tuple[float, _Candidate]] = []
        for eff in remaining:
            cand = _Candidate((eff,), *fit_members(series, spec, start, (eff,), ok))
            if not cand.fits[0].parameters:
                continue
            singles.append((evaluate(cand, sse_cur, p_cur), cand))
        singles.sort(key=lambda x: -x[0])
        accepted: list[tuple[float, _Candidate]] = []

        def try_single(cand: _Candidate, sse: float = sse_cur, rnd: int = round_no,
                       out: list[tuple[float, _Candidate]] = accepted) -> None:
            """Test one single candidate of this round; record it; keep it if it passes."""
            good, score = passes(cand, sse)
            candidates.append({'round': rnd, 'name': cand.name, 'accepted': False,
                               'parameters': dict(cand.fits[0].parameters),
                               'evidence': dict(cand.evidence)})
            if good:
                out.append((score, cand))

        for _gain, cand in singles:
            if cand.members[0] in first_choice:
                cand.evidence['sole_signature_significant'] = 1.0
                try_single(cand)
        for _gain, cand in ([] if accepted else singles[:TOP_CANDIDATES]):
            if cand.members[0] not in first_choice:
                try_single(cand)
        # Pairs of the best single candidates, fitted jointly: one effect can absorb another
        # (an aux load absorbs a headwind), so a pair must beat the best single by a CV gain
        # of its own.
        best_single = max((sc for sc, _ in accepted), default=0.0)
        # What the best accepted single leaves of the time-blocked CV SSE: a pair's second
        # member must take MIN_CV_GAIN of that, as an effect added in a later round must.
        # (Pairs with a located member are validated on top of it instead, in passes().)
        best_left = min((1.0 - c.evidence['cv_sse_drop_pct'] / 100.0 for _, c in accepted
                         if c.members[0].cross_validate), default=1.0)
        if round_no + 1 < max_effects and not any(c.members[0] in first_choice
                                                  for _, c in accepted):
            pool = [c.members[0] for g, c in singles[:PAIR_POOL] if g >= PAIR_MIN_GAIN]
            pairs: list[tuple[float, _Candidate]] = []
            for i, e1 in enumerate(pool):
                for e2 in pool[i + 1:]:
                    cand = _Candidate((e1, e2), *fit_members(series, spec, start, (e1, e2), ok))
                    pairs.append((evaluate(cand, sse_cur, p_cur), cand))
            pairs.sort(key=lambda x: -x[0])
            for _gain, cand in pairs:
                good, score = passes(cand, sse_cur)
                good = good and score >= best_single + MIN_CV_GAIN / 2
                if good and all(e.cross_validate for e in cand.members):
                    left = 1.0 - cand.evidence['cv_sse_drop_pct'] / 100.0
                    good = left <= (1.0 - MIN_CV_GAIN) * best_left
                candidates.append({'round': round_no, 'name': cand.name, 'accepted': False,
                                   'parameters': {k: v for f in cand.fits
                                                  for k, v in f.parameters.items()},
                                   'evidence': dict(cand.evidence)})
                if good:
                    accepted.append((score, cand))
        if progress is not None:
            progress(f'round {round_no}: ' + ', '.join(f'{c.name} {100 * g:.1f} %'
                                                       for g, c in singles))
        if not accepted:
            break
        accepted.sort(key=lambda x: -x[0])
        best = _tie_break(accepted)
        for c in candidates:
            if c['round'] == round_no and c['name'] == best.name:
                c['accepted'] = True
        for fit, share in zip(best.fits, best.member_share, strict=True):
            fit.evidence = {**best.evidence, 'energy_change_pct': share}
            if len(best.members) > 1:
                fit.evidence['selected_as_pair'] = 1.0
            chosen.append(fit)
        spec = best.spec
        remaining = [e for e in remaining if e not in best.members]
        if len(chosen) >= max_effects:
            break
    if chosen:
        spec = refine(series, start, chosen, spec, ok)
        chosen, spec = prune(series, start, chosen, spec, ok, floors, energy_share)
    for fit in chosen:
        fit.effect.finish(series, base, spec, fit, ok)
    refinement: dict[str, float] = {}
    if refine_calibration and calibration_uncertainty > 0.0:
        spec, refinement = calibration_refinement(series, spec, base, chosen,
                                                  calibration_uncertainty, ok)
    timing = ({} if any(isinstance(f.effect, TimeShift) for f in chosen)
              else timing_nuisance(series, spec, ok))
    return Diagnosis(chosen, spec, base, noise, tau, candidates, segs, profile, pwins,
                     calibration, start, timing, refinement)


#: Pairs with a located member (a grade) are ranked by their in-sample SSE drop (the located
#: one cannot be cross-validated over time); within this many points of the best the SSE is
#: no evidence, and the pair with the larger autocorrelation-aware BIC drop is taken.
LOCATED_PAIR_TIE = 0.01


def _tie_break(accepted: Sequence[tuple[float, _Candidate]]) -> _Candidate:
    """The best of the accepted candidates (sorted by score, best first).

    Two pairs with the same located member whose SSE drops are within
    :data:`LOCATED_PAIR_TIE` differ in the other member only; their in-sample SSE cannot tell
    a look-alike from the effect (a passenger mass per segment and an efficiency scale on a
    hilly 36-min SYNTHETIC trip: 69.07 and 69.12 % with a grade, BIC drop 19 and 17), so the
    larger BIC drop decides.
    """
    score0, best = accepted[0]
    located = [e for e in best.members if not e.cross_validate]
    if len(best.members) < 2 or not located:
        return best
    ties = [c for sc, c in accepted
            if score0 - sc <= LOCATED_PAIR_TIE and len(c.members) == len(best.members)
            and [e for e in c.members if not e.cross_validate] == located]
    return max(ties, key=lambda c: c.evidence.get('bic_drop', -math.inf))


def timing_nuisance(series: Series, spec: Spec, mask: BoolArray) -> dict[str, float]:
    """The lag of the measured power behind the diagnosed model's prediction, below a sample.

    A lag under :data:`~busenergy_ros.core.diagnose.effects.MIN_LAG_S` moves no energy and is
    not named (``time_shift``), but it is the logger's timing -- the power sensor's own time
    constant, a CAN latency -- and it biases what pairs the power with the speed at one instant:
    the online mass adapter (the power of an acceleration onset read 0.05 s late gives about
    -1 % mass, doc/diagnose.md). Measured like ``time_shift`` (the SSE of the measured power
    against the prediction shifted, linear between samples; the series pairs them without a
    lag) within +-MIN_LAG_S of the spec's lag; :func:`learned_values` carries it over as
    ``estimator.power_lag_s`` when the declared value is below MIN_LAG_S and at least
    :data:`TIMING_MIN_S` away from it.

    Returns:
        ``power_lag_s`` (the lag found [s]) and ``sse_drop_pct`` (against no lag).
    """
    f = lag_misfit(series, spec, mask)
    lag = search(f, spec.lag_s - MIN_LAG_S, spec.lag_s + MIN_LAG_S, grid=21)
    at_zero = f(0.0)
    drop = 100.0 * (at_zero - f(lag)) / at_zero if at_zero > 0 else 0.0
    return {'power_lag_s': lag, 'sse_drop_pct': drop}


#: Alternating re-fits of a located effect and the others (:func:`alternate`, for a pair and
#: in :func:`refine`): at most this many rounds, and only while a round lowers the SSE by
#: this share.
REFINE_MAX_ROUNDS = 6
REFINE_MIN_GAIN = 0.002


def refine(series: Series, start: Spec, chosen: list[Fit], spec: Spec,
           mask: BoolArray) -> Spec:
    """Re-fit every chosen effect with the others in place, in the found order.

    A located effect (a grade stretch) found after a trip effect was fitted on what that
    effect left: a mass per stop-to-stop segment absorbs part of a grade inside its segment
    (and all of it when the segment is the graded stretch). So the located effect is
    re-fitted first with the others in place but with every per-segment value back at its
    trip mean (a grade is tied to a place, not to a segment), then the others with it; and
    then all are alternated to the joint fit (:func:`alternate`): where a hill spans several
    segments of different loads, the trip mean reads the heavier segments of a climb as a
    steeper climb (SYNTHETIC SUMO trip, 2.5 % hill, 1-4 t of passengers per segment: 4.0 %
    found with the first pass alone, 2.5 % alternated).
    """
    if len(chosen) == 1:
        return spec
    free = [k for k, f in enumerate(chosen) if f.effect.cross_validate]
    located = [k for k, f in enumerate(chosen) if not f.effect.cross_validate]
    order = located + free if located and free else free
    for k in order:
        fit = chosen[k]
        without = fit.effect.undo(spec, start)
        if fit.effect.cross_validate:
            new = fit.effect.fit(series, without, mask)
            spec = new.spec
        else:
            pieces = without.varying
            new = fit.effect.refit(series, replace(without, varying=()), mask, fit)
            spec = replace(new.spec, varying=pieces)
            new.spec = spec
        new.evidence = fit.evidence
        chosen[k] = new
    if located and free:
        spec = alternate(series, start, chosen, spec, mask, order, keep_evidence=True)
    return spec


def alternate(series: Series, start: Spec, fits: list[Fit], spec: Spec, mask: BoolArray,
              order: Sequence[int], keep_evidence: bool = False,
              sse_spec: float | None = None) -> Spec:
    """Re-fit ``fits`` in ``order``, each with the others in place, while it pays.

    A located effect and one that is free over time (a grade and the passengers) are
    coupled: the mass of a segment on a climb is fitted on what the grade left and the grade
    on what the mass left. One pass each stops short of the joint fit (SYNTHETIC SUMO trip,
    a 2.5 % hill with 1-4 t of passengers per segment: the climb found at 4.0 % and the
    descent in half, B's net energy +15 % after the loop). Each round re-fits every member
    with the others' values in place (per segment too; a grade keeps its stretches,
    :meth:`~busenergy_ros.core.diagnose.effects.Effect.refit`); a round is taken only if it
    lowers the SSE, at most :data:`REFINE_MAX_ROUNDS` rounds, and the next only while the
    last lowered it by :data:`REFINE_MIN_GAIN`. ``fits`` is updated in place; returns the
    joint spec. ``keep_evidence``: the new fits keep the old ones' evidence (the
    selection's). ``sse_spec``: ``spec``'s SSE on ``mask`` when the caller has it.
    """
    cur = sse(series, spec, mask) if sse_spec is None else sse_spec
    for _ in range(REFINE_MAX_ROUNDS):
        trial = list(fits)
        new_spec = spec
        for k in order:
            fit = trial[k]
            new = fit.effect.refit(series, fit.effect.undo(new_spec, start), mask, fit)
            if keep_evidence:
                new.evidence = fit.evidence
            new_spec = new.spec
            trial[k] = new
        val = sse(series, new_spec, mask)
        if not val < cur:
            break
        gain = (cur - val) / cur
        fits[:] = trial
        spec, cur = new_spec, val
        if gain < REFINE_MIN_GAIN:
            break
    return spec


def prune(series: Series, start: Spec, chosen: list[Fit], spec: Spec, mask: BoolArray,
          floors: tuple[float, float], energy_share: Callable[[FloatArray, FloatArray], float]
          ) -> tuple[list[Fit], Spec]:
    """Drop a chosen effect that no longer matters once the others are in place."""
    if len(chosen) < 2:
        return chosen, spec
    keep = []
    for fit in chosen:
        p = predict(series, spec)
        without = fit.effect.undo(spec, start)
        share = energy_share(p, predict(series, without))
        fit.evidence['joint_energy_change_pct'] = share
        if member_relevant(fit.effect, fit, share, floors):
            keep.append(fit)
        else:
            spec = without
    return keep, spec


def learned_values(values: dict[str, Any], diag: Diagnosis) -> dict[str, Any]:
    """The parameters with the found effects added (dotted names; a route: the caller)."""
    out = dict(values)
    for fit in diag.effects:
        out.update(fit.effect.learned(diag.spec))
    for f in diag.refinement:
        out[REFINED_FIELDS[f]] = float(getattr(diag.spec.model, f))
    lag = diag.timing.get('power_lag_s')
    declared = float(values.get('estimator.power_lag_s') or 0.0)
    if (lag is not None and abs(declared) < MIN_LAG_S
            and abs(lag - declared) >= TIMING_MIN_S):
        out['estimator.power_lag_s'] = float(lag)
    return out
