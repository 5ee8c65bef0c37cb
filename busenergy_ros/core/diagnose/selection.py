"""Selection: which effects the evidence supports, and their joint parameters.

Greedy forward selection over :data:`~busenergy_ros.core.diagnose.effects.EFFECTS`. A candidate
is accepted only if

(a) its blocked cross-validated SSE drops by at least :data:`MIN_CV_GAIN` and it improves at
    least :data:`MIN_FOLDS_IMPROVED` of :data:`CV_FOLDS` folds (contiguous time folds cut at
    stops; an effect that changes at stops is validated on blocks inside every segment);
(b) its BIC, with the effective sample size from the residual's autocorrelation time, drops;
(c) it matters: it changes the trip's predicted discharged or regenerated energy by at least
    :data:`MIN_ENERGY_SHARE` of the measured one (small, realistic model errors remain in every
    model and must not be named).

``road_grade`` cannot be cross-validated over time on one pass of the route; it needs a robust
z-score of its profile and an SSE drop of at least half :data:`MIN_CV_GAIN`. Among accepted
candidates the rank is time-CV + speed-band CV (fit below 7 m/s, test above and vice versa: a
physical effect extrapolates across speeds, a look-alike does not). Up to :data:`MAX_EFFECTS`
effects; after the selection every chosen effect is re-fitted with the others in place.
"""
from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from busenergy_ros.core.diagnose.effects import EFFECTS, Effect, Fit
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
from busenergy_ros.core.diagnose.spec import Spec, predict, sse

MIN_CV_GAIN = 0.03          # share of the cross-validated SSE an effect must remove
MIN_ENERGY_SHARE = 0.02     # share of measured discharged or regenerated energy it must move
MIN_FOLDS_IMPROVED = 4      # of CV_FOLDS
CV_FOLDS = 5
MAX_EFFECTS = 3
SPEED_BAND_MPS = 7.0
TOP_CANDIDATES = 4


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
    sse0 = sse1 = 0.0
    better = 0
    p0 = predict(series, spec)
    for fm in folds:
        test = fm & base_mask
        train = ~fm & base_mask
        fit = effect.fit(series, spec, train)
        p1 = predict(series, fit.spec)
        a = float(np.sum((series.meas_w[test] - p0[test]) ** 2))
        b = float(np.sum((series.meas_w[test] - p1[test]) ** 2))
        sse0 += a
        sse1 += b
        better += int(b < a)
    return sse0, sse1, better


@dataclass
class Diagnosis:
    """The outcome of :func:`diagnose`."""

    effects: list[Fit]
    spec: Spec
    base: Spec
    noise_w: float
    tau_s: float
    candidates: list[dict[str, Any]]
    residual_segments: list[dict[str, float]]
    profile: tuple[FloatArray, FloatArray, FloatArray] | None = None
    profile_windows: list[tuple[float, float]] = field(default_factory=list)

    @property
    def names(self) -> list[str]:
        """Names of the effects found (``['none']`` if none)."""
        return [f.name for f in self.effects] or ['none']


def diagnose(series: Series, base: Spec, effects: Sequence[Effect] = EFFECTS,
             max_effects: int = MAX_EFFECTS,
             progress: Callable[[str], None] | None = None) -> Diagnosis:
    """Greedy forward selection of effects that explain the residual (module docstring)."""
    ok = series.ok
    dt_med = float(np.median(np.diff(series.t_s)))
    noise = noise_std_w(series)
    meas_dis, meas_reg = energies_j(np.nan_to_num(series.meas_w) * ok, series.dt_s)
    r0 = series.meas_w - predict(series, base)
    tau = autocorrelation_time_s(r0, dt_med)
    series.tau_s = tau
    segs = segment_residual(series.t_s, r0, noise)
    folds = time_folds(series, CV_FOLDS)
    speed_bands = [ok & (series.v_mps < SPEED_BAND_MPS), ok & (series.v_mps >= SPEED_BAND_MPS)]
    spec = base
    chosen: list[Fit] = []
    candidates: list[dict[str, Any]] = []
    remaining = list(effects)
    profile = None
    pwins: list[tuple[float, float]] = []
    if base.route is not None:
        profile = grade_profile(series, base)
        pwins = grade_windows(*profile)[0]
    n = int(ok.sum())
    for round_no in range(max_effects):
        sse_cur = sse(series, spec, ok)
        p_cur = predict(series, spec)
        e_cur = energies_j(p_cur * ok, series.dt_s)
        n_eff = max(n * dt_med / max(tau, dt_med), 10.0)
        scored = []
        for eff in remaining:
            fit = eff.fit(series, spec, ok)
            if not fit.parameters:
                continue
            p1 = predict(series, fit.spec)
            sse1 = float(np.sum((series.meas_w[ok] - p1[ok]) ** 2))
            e1 = energies_j(p1 * ok, series.dt_s)
            gain = (sse_cur - sse1) / sse_cur if sse_cur > 0 else 0.0
            dbic = n_eff * math.log(sse_cur / max(sse1, 1e-9)) - fit.n_params * math.log(n_eff)
            share = max(abs(e1[0] - e_cur[0]) / max(meas_dis, 1.0),
                        abs(e1[1] - e_cur[1]) / max(meas_reg, 1.0))
            fit.evidence.update({'sse_drop_pct': 100.0 * gain, 'bic_drop': dbic,
                                 'energy_change_pct': 100.0 * share,
                                 'explained_variance': gain, 'effective_samples': n_eff})
            scored.append((gain, eff, fit))
        scored.sort(key=lambda x: -x[0])
        accepted: list[tuple[float, Effect, Fit]] = []
        for gain, eff, fit in scored[:TOP_CANDIDATES]:
            ev = fit.evidence
            passes = ev['bic_drop'] > 0.0 and eff.relevant(fit, 100 * MIN_ENERGY_SHARE)
            if eff.cross_validate:
                if passes:
                    c0, c1, better = cross_validate(series, eff, spec, ok,
                                                    eff.cv_folds(series, folds))
                    cv_gain = (c0 - c1) / c0 if c0 > 0 else 0.0
                    ev.update({'cv_sse_drop_pct': 100.0 * cv_gain,
                               'cv_folds_improved': float(better)})
                    passes = cv_gain >= MIN_CV_GAIN and better >= MIN_FOLDS_IMPROVED
                    if passes and eff.speed_band_cv:
                        s0_, s1_, _ = cross_validate(series, eff, spec, ok, speed_bands)
                        ev['speed_cv_sse_drop_pct'] = 100.0 * (s0_ - s1_) / s0_
                    else:
                        ev['speed_cv_sse_drop_pct'] = ev['cv_sse_drop_pct']
                score = (ev.get('cv_sse_drop_pct', 0.0)
                         + ev.get('speed_cv_sse_drop_pct', 0.0)) / 200.0
            else:
                passes = passes and gain >= MIN_CV_GAIN / 2
                score = gain
            candidates.append({'round': round_no, 'name': eff.name, 'accepted': False,
                               'parameters': dict(fit.parameters),
                               'evidence': dict(ev)})
            if passes:
                accepted.append((score, eff, fit))
        if progress is not None:
            progress(f'round {round_no}: ' + ', '.join(f'{e.name} {100 * g:.1f} %'
                                                       for g, e, _ in scored))
        if not accepted:
            break
        accepted.sort(key=lambda x: -x[0])
        _, eff, fit = accepted[0]
        for c in candidates:
            if c['round'] == round_no and c['name'] == eff.name:
                c['accepted'] = True
        chosen.append(fit)
        spec = fit.spec
        remaining = [e for e in remaining if e is not eff]
    if chosen:
        spec = refine(series, base, chosen, ok)
    for fit in chosen:
        fit.effect.finish(series, base, spec, fit, ok)
    return Diagnosis(chosen, spec, base, noise, tau, candidates, segs, profile, pwins)


def refine(series: Series, base: Spec, chosen: list[Fit], mask: BoolArray) -> Spec:
    """Re-fit every chosen effect with the others in place (one pass, in the found order)."""
    spec = chosen[-1].spec
    if len(chosen) == 1:
        return spec
    for k, fit in enumerate(chosen):
        if not fit.effect.cross_validate:   # a located effect keeps its places
            continue
        new = fit.effect.fit(series, fit.effect.undo(spec, base), mask)
        new.evidence = fit.evidence
        chosen[k] = new
        spec = new.spec
    return spec


def learned_values(values: dict[str, Any], diag: Diagnosis) -> dict[str, Any]:
    """The parameters with the found effects added (dotted names; a route: the caller)."""
    out = dict(values)
    for fit in diag.effects:
        out.update(fit.effect.learned(diag.spec))
    return out
