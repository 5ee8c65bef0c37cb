"""Diagnose the power residual of a trip, attribute it to a missing physical effect, learn it.

Pipeline (the ``diagnose`` tool, CONTRACT sections 4 and 5):

1. **Series** (:func:`build_series`): the trip's accepted speed samples, the position along the
   route (the estimator's trapezoidal integral) and the measured DC power paired to each speed
   sample. Diagnosis is offline, so speed and acceleration come from a *centred* least-squares
   line over the estimator's derivative window (zero lag) instead of the causal one: the
   causal filter's own lag ((N - 1) / 2 samples on the acceleration) would otherwise look like
   a ``time_shift`` on every trip.
2. **Residual** ``r = measured - predicted`` over time and, integrated, as energy over distance;
   the noise level is estimated from the data (:func:`noise_std_w`: MAD of the first
   differences at standstill) and the residual is segmented (:func:`segment_residual`, binary
   segmentation of the 1-s mean residual with a BIC-type penalty from that noise level).
3. **Effect library** (:data:`EFFECTS`): each candidate has a physical signature and is fitted
   by bounded one-dimensional searches of its parameter(s) through the *full* model (loss map,
   torque limit, regeneration cap), so the fit sees exactly what the estimator will do.
   ``road_grade`` is localized: a regularized grade-correction profile over distance
   (:func:`grade_profile`) finds the stretches, each one then gets its own constant grade.
4. **Selection** (:func:`diagnose`): greedy forward selection. A candidate is accepted only if
   (a) its blocked cross-validated SSE (K contiguous time folds) drops by at least
   :data:`MIN_CV_GAIN` and it improves most folds, (b) its BIC, with the effective sample size
   from the residual's autocorrelation time, drops, and (c) it matters: it changes the trip's
   predicted discharged or regenerated energy by at least :data:`MIN_ENERGY_SHARE` of the
   measured one (small, realistic model errors remain in every model and must not be named).
   ``road_grade`` cannot be cross-validated over time on one pass of the route; it needs a
   robust z-score of the profile above :data:`GRADE_Z` and a grade of at least
   :data:`GRADE_MIN`. Up to :data:`MAX_EFFECTS` effects; none accepted -> ``none``.
5. **Causal re-estimation** (:class:`CausalLive`): on an evaluation trip, trip-tied effects
   (mass, aux power, headwind, rolling resistance) keep their structure but their value is
   re-estimated from the trip's own measured power, using only past samples, while the replay
   runs (mass through the live node's :class:`~busenergy_ros.core.adaptation.OnlineAdapter`).

Everything is SI; powers in W (positive = drawn from the battery), times in s from the bag's
first message, distances in m along the trip.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any, Callable, Sequence

import numpy as np
import numpy.typing as npt

from busenergy_ros.core.estimator import (FilterSettings, accept_speed_samples, rho_at)
from busenergy_ros.core.model import STANDSTILL_SPEED_MPS, VehicleModel
from busenergy_ros.core.route import Route

FloatArray = npt.NDArray[np.float64]

POWER_PAIRING_S = 0.15
MIN_CV_GAIN = 0.03          # share of the cross-validated SSE an effect must remove
MIN_ENERGY_SHARE = 0.02     # share of measured discharged or regenerated energy it must move
MIN_FOLDS_IMPROVED = 4      # of CV_FOLDS
CV_FOLDS = 5
MAX_EFFECTS = 3
MIN_LAG_S = 0.2
SPEED_BAND_MPS = 7.0             # a time shift must be at least this (2 samples at 10 Hz)
GRADE_BIN_M = 10.0
GRADE_Z = 6.0
GRADE_MIN = 0.012
GRADE_MIN_LENGTH_M = 40.0
GRADE_FIT_MARGIN_M = 300.0
TRIP_KIND = 'trip'
ROUTE_KIND = 'route/vehicle'


class DiagnoseError(ValueError):
    """The trip cannot be diagnosed (no motion, no power, too short); the message says why."""


# ---- series ----------------------------------------------------------------------------------
@dataclass
class Series:
    """A trip as the diagnosis sees it (arrays over the accepted speed samples).

    Attributes:
        t_s: Sample times [s].
        v_mps: Zero-lag speed (centred least-squares line) [m/s].
        a_mps2: Zero-lag acceleration [m/s^2].
        s_m: Position along the route (trapezoidal integral of the speed) [m].
        rho: Air density [kg/m^3].
        meas_w: Measured DC power paired to the sample [W] (NaN if none within 0.15 s).
        dt_s: Time each sample holds (0 after a gap) [s].
        raw_v_mps: Speed as measured [m/s].
        window_samples: The estimator's derivative window N.
    """

    t_s: FloatArray
    v_mps: FloatArray
    a_mps2: FloatArray
    s_m: FloatArray
    rho: FloatArray
    meas_w: FloatArray
    dt_s: FloatArray
    raw_v_mps: FloatArray
    window_samples: int
    stops: list[tuple[int, int]] = field(default_factory=list)

    @property
    def ok(self) -> npt.NDArray[np.bool_]:
        """Samples with a paired measured power."""
        return np.isfinite(self.meas_w)

    @property
    def moving(self) -> npt.NDArray[np.bool_]:
        """Samples above the standstill speed."""
        return self.v_mps >= STANDSTILL_SPEED_MPS

    def subset(self, mask: npt.NDArray[np.bool_]) -> Series:
        """The samples in ``mask`` (stops dropped; for local fits)."""
        return Series(self.t_s[mask], self.v_mps[mask], self.a_mps2[mask], self.s_m[mask],
                      self.rho[mask], self.meas_w[mask], self.dt_s[mask], self.raw_v_mps[mask],
                      self.window_samples)

    def segments(self) -> list[tuple[int, int]]:
        """Stop-to-stop index ranges ``[i0, i1)`` (a segment ends where a standstill ends)."""
        bounds = [0] + [j for _, j in self.stops if 0 < j < len(self.t_s)] + [len(self.t_s)]
        out = []
        for a, b in zip(bounds[:-1], bounds[1:]):
            if b > a:
                out.append((a, b))
        return out


def _centred_line(t: FloatArray, v: FloatArray, restarted: npt.NDArray[np.bool_],
                  window: int) -> tuple[FloatArray, FloatArray]:
    """Value and slope at each sample of a centred least-squares line (zero lag)."""
    n = len(t)
    half = max(1, window // 2)
    seg_id = np.cumsum(restarted) - 1
    seg_start = np.flatnonzero(restarted)
    seg_end = np.append(seg_start[1:], n)
    idx = np.arange(n)
    lo = np.maximum(idx - half, seg_start[seg_id])
    hi = np.minimum(idx + half + 1, seg_end[seg_id])
    tc = t - t[0]

    def csum(x: FloatArray) -> FloatArray:
        return np.concatenate(([0.0], np.cumsum(x)))

    c1, ct, cv, ctt, ctv = csum(np.ones(n)), csum(tc), csum(v), csum(tc * tc), csum(tc * v)
    cnt = c1[hi] - c1[lo]
    st, sv = ct[hi] - ct[lo], cv[hi] - cv[lo]
    stt, stv = ctt[hi] - ctt[lo], ctv[hi] - ctv[lo]
    mt, mv = st / cnt, sv / cnt
    var = stt - st * mt
    slope = np.where((cnt >= 2) & (var > 1e-12), (stv - st * mv) / np.where(var > 1e-12, var,
                                                                            1.0), 0.0)
    value = mv + slope * (tc - mt)
    return value, slope


def build_series(trip: Any, settings: FilterSettings) -> Series:
    """The diagnosis series of a trip (``bagio.TripData`` or anything with its arrays).

    Raises:
        DiagnoseError: no usable speed samples, no motion, or no usable measured power.
    """
    t_all = np.asarray(trip.velocity_t_s, dtype=np.float64)
    v_all = np.asarray(trip.velocity_mps, dtype=np.float64)
    if t_all.size == 0:
        raise DiagnoseError('no /velocity samples in the trip')
    acc = accept_speed_samples(t_all, v_all, settings)
    t, v = t_all[acc], np.maximum(v_all[acc], 0.0)
    if t.size < 100:
        raise DiagnoseError(f'only {t.size} usable /velocity samples (need at least 100)')
    if float(np.max(v)) < 1.0:
        raise DiagnoseError('the trip has no motion (speed never above 1 m/s)')
    dt = np.diff(t, prepend=np.nan)
    restarted = ~(dt <= settings.max_gap_s)
    step = np.where(restarted, 0.0, 0.5 * (np.concatenate(([0.0], v[:-1])) + v)
                    * np.where(restarted, 0.0, dt))
    pos = np.cumsum(step)
    vc, ac = _centred_line(t, v, restarted, settings.window_samples)
    vc = np.where(v <= 0.0, 0.0, np.maximum(vc, 0.0))
    held = np.where(restarted, 0.0, dt)
    # Measured power paired by interpolation between accepted samples within 0.15 s.
    pt = np.asarray(trip.power_t_s, dtype=np.float64)
    pw = np.asarray(trip.power_w, dtype=np.float64)
    good = np.isfinite(pt) & np.isfinite(pw) & (np.abs(pw) <= settings.max_abs_power_w)
    pt, pw = pt[good], pw[good]
    if pt.size:
        keep = np.concatenate(([True], pt[1:] > np.maximum.accumulate(pt)[:-1]))
        pt, pw = pt[keep], pw[keep]
    if pt.size < 100:
        raise DiagnoseError('no usable /powertrain/dc_power samples: nothing to diagnose '
                            f'({pt.size} samples)')
    meas = np.interp(t, pt, pw)
    j = np.clip(np.searchsorted(pt, t), 1, pt.size - 1)
    near = np.minimum(np.abs(pt[j] - t), np.abs(pt[j - 1] - t))
    meas[near > POWER_PAIRING_S] = np.nan
    if np.isfinite(meas).sum() < 100:
        raise DiagnoseError('measured power and speed do not overlap in time')
    rho = rho_at(t, (np.asarray(trip.temperature_t_s), np.asarray(trip.temperature_c)),
                 (np.asarray(trip.pressure_t_s), np.asarray(trip.pressure_pa)),
                 (np.asarray(trip.humidity_t_s), np.asarray(trip.humidity_rel)))
    # Standstills: runs of zero raw speed of at least 2 s.
    still = v <= 0.0
    stops: list[tuple[int, int]] = []
    k = 0
    n = len(v)
    edges = np.flatnonzero(np.diff(np.concatenate(([0], still.astype(np.int8), [0]))))
    for a, b in zip(edges[::2], edges[1::2]):
        if t[b - 1] - t[a] >= 2.0:
            stops.append((int(a), int(b)))
    del k, n
    return Series(t, vc, ac, pos, rho, meas, held, v, settings.window_samples, stops)


# ---- model spec and prediction ---------------------------------------------------------------
@dataclass(frozen=True)
class Spec:
    """What the diagnosis predicts with: model, route, and effects the model has no slot for.

    Attributes:
        model: The vehicle model (mass, aux, f_r, wind, regen limits, efficiency scales).
        route: Route for the grade (None: flat).
        lag_s: Measured power lags the (zero-lag) prediction by this [s].
        segment_mass_kg: Mass per stop-to-stop segment (overrides ``model.mass_kg``).
    """

    model: VehicleModel
    route: Route | None = None
    lag_s: float = 0.0
    segment_mass_kg: tuple[float, ...] | None = None


def predict(series: Series, spec: Spec, grade_delta: float = 0.0) -> FloatArray:
    """Zero-lag DC-power prediction [W] of ``spec`` at the series samples."""
    grade = (spec.route.grade_at(series.s_m) if spec.route is not None
             else np.zeros_like(series.s_m))
    if grade_delta:
        grade = grade + grade_delta
    if spec.segment_mass_kg is None:
        p = spec.model.power_w(series.v_mps, series.a_mps2, grade, series.rho)
    else:
        p = np.empty_like(series.t_s)
        for (i0, i1), m in zip(series.segments(), spec.segment_mass_kg):
            p[i0:i1] = spec.model.with_changes(mass_kg=m).power_w(
                series.v_mps[i0:i1], series.a_mps2[i0:i1], grade[i0:i1], series.rho[i0:i1])
    if spec.lag_s:
        p = np.interp(series.t_s - spec.lag_s, series.t_s, p)
    return p


def energies_j(p_w: FloatArray, dt_s: FloatArray) -> tuple[float, float]:
    """Discharged and regenerated (positive) energy [J] of a power series."""
    return (float(np.sum(np.maximum(p_w, 0.0) * dt_s)),
            float(np.sum(np.maximum(-p_w, 0.0) * dt_s)))


def noise_std_w(series: Series) -> float:
    """Measurement noise of the power [W]: robust std of first differences at standstill / sqrt 2.

    Falls back to all samples when the trip has too few standstill samples.
    """
    still = (series.raw_v_mps <= 0.0) & series.ok
    both = still[1:] & still[:-1]
    d = np.diff(series.meas_w)
    use = d[both] if both.sum() >= 50 else d[np.isfinite(d)]
    mad = float(np.median(np.abs(use - np.median(use))))
    return max(1.4826 * mad / math.sqrt(2.0), 1.0)


def autocorrelation_time_s(r: FloatArray, dt_s: float) -> float:
    """Integrated autocorrelation time of a residual series [s] (>= one sample)."""
    x = r[np.isfinite(r)]
    x = x - x.mean()
    if x.size < 20 or not np.any(x):
        return dt_s
    n = min(x.size, 1 << 15)
    x = x[:n]
    f = np.fft.rfft(x, 2 * n)
    acf = np.fft.irfft(f * np.conj(f))[:n]
    acf = acf / acf[0]
    below = np.flatnonzero(acf < 0.05)
    cut = int(below[0]) if below.size else n
    tau = 1.0 + 2.0 * float(np.sum(acf[1:cut]))
    return max(tau, 1.0) * dt_s


def segment_residual(t_s: FloatArray, r_w: FloatArray, noise_w: float,
                     bin_s: float = 1.0, max_segments: int = 40) -> list[dict[str, float]]:
    """Binary segmentation of the 1-s mean residual into segments of constant mean.

    The penalty of a split is ``2 ln(n) sigma_b^2`` with ``sigma_b`` the std of the 1-s means
    estimated from the data (MAD of their differences), so a segment is only cut off when its
    mean differs from the rest by much more than the bin noise.

    Returns:
        Segments ``{t_start_s, t_end_s, mean_residual_w, significant}``; ``significant`` (0/1)
        when the mean is beyond 3 standard errors of zero.
    """
    ok = np.isfinite(r_w)
    if ok.sum() < 10:
        return []
    edges = np.arange(t_s[0], t_s[-1] + bin_s, bin_s)
    idx = np.clip(np.searchsorted(edges, t_s[ok], side='right') - 1, 0, len(edges) - 1)
    sums = np.bincount(idx, r_w[ok], minlength=len(edges))
    cnt = np.bincount(idx, minlength=len(edges))
    have = cnt > 0
    y = sums[have] / cnt[have]
    tb = edges[have]
    if y.size < 4:
        return []
    d = np.diff(y)
    sig_b = max(1.4826 * float(np.median(np.abs(d - np.median(d)))) / math.sqrt(2.0),
                noise_w / math.sqrt(max(float(np.median(cnt[have])), 1.0)))
    pen = 2.0 * math.log(y.size) * sig_b ** 2
    cs = np.concatenate(([0.0], np.cumsum(y)))
    cuts = [0, y.size]

    def cost(a: int, b: int) -> float:
        s = float(cs[b] - cs[a])
        return -s * s / (b - a)

    changed = True
    while changed and len(cuts) < max_segments + 1:
        changed = False
        best = (0.0, -1)
        for a, b in zip(cuts[:-1], cuts[1:]):
            if b - a < 6:
                continue
            ks = np.arange(a + 3, b - 2)
            left = cs[ks] - cs[a]
            right = cs[b] - cs[ks]
            gain = cost(a, b) + left ** 2 / (ks - a) + right ** 2 / (b - ks)
            j = int(np.argmax(gain))
            if gain[j] > pen and gain[j] > best[0]:
                best = (float(gain[j]), int(ks[j]))
        if best[1] > 0:
            cuts = sorted(cuts + [best[1]])
            changed = True
    out = []
    for a, b in zip(cuts[:-1], cuts[1:]):
        mean = float(np.mean(y[a:b]))
        se = sig_b / math.sqrt(b - a)
        out.append({'t_start_s': float(tb[a]), 't_end_s': float(tb[b - 1] + bin_s),
                    'mean_residual_w': mean, 'significant': float(abs(mean) > 3.0 * se)})
    return out


# ---- grade profile ---------------------------------------------------------------------------
def grade_profile(series: Series, spec: Spec, mask: npt.NDArray[np.bool_] | None = None,
                  bin_m: float = GRADE_BIN_M, smooth: float = 0.3
                  ) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Regularized grade correction over distance that explains the residual.

    Per bin of ``bin_m`` metres, the residual is regressed on the model's sensitivity
    ``dP/dgrade`` (finite difference through the full model); the bins are tied together by a
    first-difference penalty (weight ``smooth`` x median bin information) and a small ridge.

    Returns:
        ``(bin_centres_m, grade_correction, information)`` (information = sum of J^2 per bin).
    """
    eps = 0.005
    p0 = predict(series, spec)
    jac = (predict(series, spec, eps) - predict(series, spec, -eps)) / (2 * eps)
    r = series.meas_w - p0
    use = series.ok & series.moving & np.isfinite(jac)
    if mask is not None:
        use &= mask
    length = float(np.nanmax(series.s_m)) + bin_m
    nb = int(math.ceil(length / bin_m))
    b = np.clip((series.s_m / bin_m).astype(np.intp), 0, nb - 1)
    info: FloatArray = np.bincount(b[use], jac[use] ** 2, minlength=nb).astype(np.float64)
    rhs = np.bincount(b[use], (jac * np.nan_to_num(r))[use], minlength=nb)
    med = float(np.median(info[info > 0])) if np.any(info > 0) else 1.0
    lam = smooth * med
    ridge = 1e-3 * med
    diag = info + ridge + lam * 2.0
    diag[0] -= lam
    diag[-1] -= lam
    off = -lam * np.ones(nb - 1)
    from scipy.linalg import solve_banded
    ab = np.zeros((3, nb))
    ab[0, 1:] = off
    ab[1] = diag
    ab[2, :-1] = off
    g: FloatArray = solve_banded((1, 1), ab, rhs)
    centres: FloatArray = (np.arange(nb, dtype=np.float64) + 0.5) * bin_m
    return centres, g, info


def grade_windows(centres: FloatArray, g: FloatArray, info: FloatArray
                  ) -> tuple[list[tuple[float, float]], float, float]:
    """Stretches where the grade correction is significant.

    Significant: ``|g| > max(GRADE_Z sigma, GRADE_MIN / 2)`` with sigma the robust (MAD) spread
    of the profile over the bins with data, the peak above ``GRADE_MIN``, one sign, at least
    :data:`GRADE_MIN_LENGTH_M` long.

    Returns:
        ``(windows [(s_start, s_end)], sigma, threshold)``.
    """
    have = info > 0
    if have.sum() < 10:
        return [], 0.0, 0.0
    gh = g[have]
    sigma = 1.4826 * float(np.median(np.abs(gh - np.median(gh))))
    thr = max(GRADE_Z * sigma, 0.5 * GRADE_MIN)
    bin_m = float(centres[1] - centres[0])
    out: list[tuple[float, float]] = []
    for sign in (1.0, -1.0):
        hot = (sign * g > thr) & have
        edges = np.flatnonzero(np.diff(np.concatenate(([0], hot.astype(np.int8), [0]))))
        for a, b in zip(edges[::2], edges[1::2]):
            s0, s1 = centres[a] - 0.5 * bin_m, centres[b - 1] + 0.5 * bin_m
            if s1 - s0 >= GRADE_MIN_LENGTH_M and float(np.max(sign * g[a:b])) >= GRADE_MIN:
                out.append((float(s0), float(s1)))
    out.sort()
    return out, sigma, thr


def route_with_grades(route: Route, windows: Sequence[tuple[float, float, float]]) -> Route:
    """The route with undeclared grade stretches ``(s0, s1, grade)`` added to its elevation."""
    extra = [x for s0, s1, _ in windows for x in (s0, s1)]
    s = np.unique(np.concatenate((route.s_m, np.clip(extra, 0.0, route.length_m))))
    known = np.isfinite(route.elevation_m)
    if known.sum() >= 2:
        elev = np.interp(s, route.s_m[known], route.elevation_m[known])
    else:
        elev = np.zeros_like(s)
    for s0, s1, gr in windows:
        elev = elev + gr * np.clip(s - s0, 0.0, s1 - s0)
    limit = route.speed_limit_at(s)
    limit[-1] = route.speed_limit_mps[-1] if np.isfinite(route.speed_limit_mps[-1]) else 0.0
    dwell = np.zeros_like(s)
    where = np.searchsorted(s, route.s_m)
    dwell[where] = route.stop_dwell_s
    return Route(s, elev, limit, dwell, grade_smoothing_m=route.grade_smoothing_m,
                 source=route.source)


# ---- the effect library ----------------------------------------------------------------------
def _search(fun: Callable[[float], float], lo: float, hi: float, grid: int = 13) -> float:
    """Minimize ``fun`` on [lo, hi]: coarse grid, then bounded Brent around the best point."""
    from scipy.optimize import minimize_scalar
    xs = np.linspace(lo, hi, grid)
    fs = [fun(float(x)) for x in xs]
    k = int(np.argmin(fs))
    a, b = xs[max(k - 1, 0)], xs[min(k + 1, grid - 1)]
    if b <= a:
        return float(xs[k])
    res = minimize_scalar(fun, bounds=(float(a), float(b)), method='bounded',
                          options={'xatol': (hi - lo) * 1e-4})
    return float(res.x) if res.fun <= fs[k] else float(xs[k])


@dataclass
class Fit:
    """One fitted candidate effect."""

    name: str
    kind: str
    spec: Spec
    parameters: dict[str, float]
    windows: list[dict[str, float]] = field(default_factory=list)
    evidence: dict[str, float] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)


class Effect:
    """A candidate effect: fit its parameter(s) given a current spec."""

    name = ''
    kind = ROUTE_KIND
    n_params = 1
    cross_validate = True

    def fit(self, series: Series, spec: Spec, mask: npt.NDArray[np.bool_]) -> Fit:
        """Fit on the samples in ``mask``; the returned spec includes the effect."""
        raise NotImplementedError


def _sse(series: Series, spec: Spec, mask: npt.NDArray[np.bool_]) -> float:
    r = series.meas_w[mask] - predict(series, spec)[mask]
    return float(np.dot(r, r))


class _ModelParamEffect(Effect):
    """Effects that are model parameters, fitted one at a time by bounded search."""

    fields: tuple[tuple[str, Callable[[VehicleModel], tuple[float, float]]], ...] = ()

    def report(self, model: VehicleModel, base: VehicleModel) -> dict[str, float]:
        raise NotImplementedError

    def fit(self, series: Series, spec: Spec, mask: npt.NDArray[np.bool_]) -> Fit:
        cur = spec
        for _ in range(2 if len(self.fields) > 1 else 1):
            for name, bounds in self.fields:
                lo, hi = bounds(spec.model)

                def f(x: float, name: str = name) -> float:
                    return _sse(series, replace(cur, model=cur.model.with_changes(**{name: x})),
                                mask)
                x = _search(f, lo, hi)
                cur = replace(cur, model=cur.model.with_changes(**{name: x}))
        return Fit(self.name, self.kind, cur, self.report(cur.model, spec.model))


class AuxPower(_ModelParamEffect):
    """Constant extra DC load, present at standstill too: r = P_aux everywhere."""

    name = 'aux_power'
    kind = TRIP_KIND
    fields = (('aux_power_w', lambda m: (0.0, m.aux_power_w + 60000.0)),)

    def report(self, model: VehicleModel, base: VehicleModel) -> dict[str, float]:
        return {'aux_power_w': model.aux_power_w,
                'delta_aux_power_w': model.aux_power_w - base.aux_power_w}


class RollingResistance(_ModelParamEffect):
    """f_r off: r proportional to m g V through the powertrain."""

    name = 'rolling_resistance'
    kind = TRIP_KIND
    fields = (('rolling_resistance_coefficient',
               lambda m: (max(0.0005, 0.3 * m.rolling_resistance_coefficient),
                          min(0.05, 3.0 * m.rolling_resistance_coefficient))),)

    def report(self, model: VehicleModel, base: VehicleModel) -> dict[str, float]:
        return {'rolling_resistance_coefficient': model.rolling_resistance_coefficient,
                'scale': model.rolling_resistance_coefficient
                / base.rolling_resistance_coefficient}


class Headwind(_ModelParamEffect):
    """Wind against the bus: r proportional to V ((V + w)^2 - V^2)."""

    name = 'headwind'
    kind = TRIP_KIND
    fields = (('headwind_mps', lambda m: (-15.0, 15.0)),)

    def report(self, model: VehicleModel, base: VehicleModel) -> dict[str, float]:
        return {'headwind_mps': model.headwind_mps}


class RegenLimit(_ModelParamEffect):
    """Regeneration capped lower, or cut at a higher speed, than declared."""

    name = 'regen_limit'
    fields = (('max_regen_power_w', lambda m: (10000.0, max(2.0 * m.max_regen_power_w,
                                                            300000.0))),
              ('regen_min_speed_mps', lambda m: (0.0, 10.0)))
    n_params = 2

    def report(self, model: VehicleModel, base: VehicleModel) -> dict[str, float]:
        return {'max_regen_power_w': model.max_regen_power_w,
                'regen_min_speed_mps': model.regen_min_speed_mps}


class Efficiency(_ModelParamEffect):
    """Powertrain efficiency off: multiplicative on the driving and/or regenerating branch."""

    name = 'efficiency'
    fields = (('drive_efficiency_scale', lambda m: (0.6, 1.4)),
              ('regen_efficiency_scale', lambda m: (0.3, 1.4)))
    n_params = 2

    def report(self, model: VehicleModel, base: VehicleModel) -> dict[str, float]:
        out = {'drive_efficiency_scale': model.drive_efficiency_scale,
               'regen_efficiency_scale': model.regen_efficiency_scale}
        out.update(effective_efficiencies(model))
        return out


_EFF_CACHE: dict[int, tuple[float, float]] = {}


def effective_efficiencies(model: VehicleModel) -> dict[str, float]:
    """Effective drive and regeneration efficiency of the model at 10 m/s, 30 % torque."""
    omega = 10.0 * model.gear_ratio / model.wheel_radius_m
    torque = 0.3 * min(model.max_motor_torque_nm, model.max_motor_power_w / omega)
    force = torque * model.gear_ratio / model.wheel_radius_m
    m = model.with_changes(aux_power_w=0.0, max_regen_power_w=1e12)
    p_drv = float(m.powertrain_dc_w(np.array([10.0]), np.array([force]))[0])
    p_reg = float(m.powertrain_dc_w(np.array([10.0]), np.array([-force]))[0])
    p_mech = force * 10.0
    return {'drive_efficiency': p_mech / p_drv if p_drv > 0 else 0.0,
            'regen_efficiency': -p_reg / p_mech}


class Mass(Effect):
    """Mass off: r proportional to (k a + g f_r) V m; piecewise constant between stops."""

    name = 'mass'
    kind = TRIP_KIND

    def fit(self, series: Series, spec: Spec, mask: npt.NDArray[np.bool_]) -> Fit:
        base_m = spec.model.mass_kg
        lo, hi = 0.6 * base_m, base_m + 15000.0

        def f(x: float) -> float:
            return _sse(series, replace(spec, model=spec.model.with_changes(mass_kg=x)), mask)
        m = _search(f, lo, hi)
        cur = replace(spec, model=spec.model.with_changes(mass_kg=m))
        return Fit(self.name, self.kind, cur, {'delta_mass_kg': m - base_m, 'mass_kg': m})


class TimeShift(Effect):
    """Measured power lags (or leads) the speed: r = P(t - L) - P(t)."""

    name = 'time_shift'

    def fit(self, series: Series, spec: Spec, mask: npt.NDArray[np.bool_]) -> Fit:
        p0 = predict(series, replace(spec, lag_s=0.0))
        t = series.t_s
        meas = series.meas_w[mask]

        def f(lag: float) -> float:
            r = meas - np.interp(t - lag, t, p0)[mask]
            return float(np.dot(r, r))
        lag = _search(f, -2.0, 3.0, grid=51)
        cur = replace(spec, lag_s=lag)
        return Fit(self.name, self.kind, cur, {'lag_s': lag})


class RoadGrade(Effect):
    """Undeclared grade tied to a place on the route: r ~ m g V sin(alpha) through the powertrain.

    Located by :func:`grade_profile` + :func:`grade_windows`; each stretch then gets a
    constant grade, and its ends are refined, by fits through the full model on the samples
    around it.
    """

    name = 'road_grade'
    cross_validate = False
    n_params = 3

    def fit(self, series: Series, spec: Spec, mask: npt.NDArray[np.bool_]) -> Fit:
        if spec.route is None:
            return Fit(self.name, self.kind, spec, {}, evidence={'no_route': 1.0})
        centres, g, info = grade_profile(series, spec, mask)
        wins, sigma, thr = grade_windows(centres, g, info)
        stretches: list[tuple[float, float, float]] = []
        route0 = spec.route
        for s0, s1 in wins:
            near = mask & (series.s_m > s0 - GRADE_FIT_MARGIN_M) & (
                series.s_m < s1 + GRADE_FIT_MARGIN_M)
            local = series.subset(near)
            local_ok = local.ok

            def fit_grade(a: float, b: float) -> tuple[float, float]:
                def f(x: float) -> float:
                    rt = route_with_grades(route0, stretches + [(a, b, x)])
                    return _sse(local, replace(spec, route=rt), local_ok)
                x = _search(f, -0.12, 0.12, grid=13)
                return x, f(x)
            gr, best = fit_grade(s0, s1)
            for _ in range(8):  # move the ends while the fit improves
                moves = []
                for d in (-40.0, -20.0, -10.0, -5.0, 5.0, 10.0, 20.0, 40.0):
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
            stretches.append((s0, s1, gr))
        route = route_with_grades(route0, stretches) if stretches else route0
        cur = replace(spec, route=route)
        params: dict[str, float] = {}
        if stretches:
            grades = [x for _, _, x in stretches]
            params = {'grade_min': min(grades), 'grade_max': max(grades),
                      'elevation_change_m': float(sum((b - a) * x for a, b, x in stretches))}
        fit = Fit(self.name, self.kind, cur, params,
                  evidence={'profile_sigma': sigma, 'profile_threshold': thr,
                            'profile_peak_z': (float(np.max(np.abs(g[info > 0]))) / sigma
                                               if sigma > 0 else 0.0)},
                  extra={'stretches': stretches, 'profile': (centres, g, info)})
        return fit


EFFECTS: tuple[Effect, ...] = (RoadGrade(), Mass(), AuxPower(), RollingResistance(),
                               Headwind(), RegenLimit(), Efficiency(), TimeShift())
EFFECT_NAMES = tuple(e.name for e in EFFECTS)


# ---- selection -------------------------------------------------------------------------------
def _folds(series: Series, k: int) -> list[npt.NDArray[np.bool_]]:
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
    for a, b in zip(cuts[:-1], cuts[1:]):
        m = np.zeros(n, dtype=bool)
        m[a:b] = True
        out.append(m)
    return out


def _cv(series: Series, effect: Effect, spec: Spec, base_mask: npt.NDArray[np.bool_],
        folds: list[npt.NDArray[np.bool_]]) -> tuple[float, float, int]:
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


def _windows_in_time(series: Series, s_ranges: Sequence[tuple[float, float]]
                     ) -> list[dict[str, float]]:
    out = []
    for s0, s1 in s_ranges:
        inside = np.flatnonzero((series.s_m >= s0) & (series.s_m <= s1))
        if inside.size == 0:
            continue
        out.append({'t_start_s': float(series.t_s[inside[0]]),
                    't_end_s': float(series.t_s[inside[-1]]),
                    's_start_m': float(s0), 's_end_m': float(s1)})
    return out


def _window_of(series: Series, i0: int, i1: int) -> dict[str, float]:
    i1 = max(i1 - 1, i0)
    return {'t_start_s': float(series.t_s[i0]), 't_end_s': float(series.t_s[i1]),
            's_start_m': float(series.s_m[i0]), 's_end_m': float(series.s_m[i1])}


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
    n = int(ok.sum())
    dt_med = float(np.median(np.diff(series.t_s)))
    noise = noise_std_w(series)
    meas_dis, meas_reg = energies_j(np.nan_to_num(series.meas_w) * ok, series.dt_s)
    r0 = series.meas_w - predict(series, base)
    tau = autocorrelation_time_s(r0, dt_med)
    segs = segment_residual(series.t_s, r0, noise)
    folds = _folds(series, CV_FOLDS)
    # Speed-band folds: fit below SPEED_BAND_MPS, test above, and vice versa. They rank the
    # accepted candidates: a physical effect extrapolates across speeds, a look-alike
    # (headwind vs rolling resistance, mass vs efficiency) does not.
    speed_bands = [ok & (series.v_mps < SPEED_BAND_MPS), ok & (series.v_mps >= SPEED_BAND_MPS)]
    spec = base
    chosen: list[Fit] = []
    candidates: list[dict[str, Any]] = []
    remaining = list(effects)
    # Profile of the declared model (for the report's figure).
    profile = None
    pwins: list[tuple[float, float]] = []
    if base.route is not None:
        profile = grade_profile(series, base)
        pwins = grade_windows(*profile)[0]
    for round_no in range(max_effects):
        sse_cur = _sse(series, spec, ok)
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
            k = eff.n_params
            dbic = n_eff * math.log(sse_cur / max(sse1, 1e-9)) - k * math.log(n_eff)
            share = max(abs(e1[0] - e_cur[0]) / max(meas_dis, 1.0),
                        abs(e1[1] - e_cur[1]) / max(meas_reg, 1.0))
            fit.evidence.update({'sse_drop_pct': 100.0 * gain, 'bic_drop': dbic,
                                 'energy_change_pct': 100.0 * share,
                                 'explained_variance': gain, 'effective_samples': n_eff})
            scored.append((gain, eff, fit))
        scored.sort(key=lambda x: -x[0])
        accepted: list[tuple[float, Effect, Fit]] = []
        for gain, eff, fit in scored[:4]:
            ev = fit.evidence
            if eff.name == 'time_shift':  # moves no energy: relevant when >= 2 samples
                relevant = abs(fit.parameters['lag_s']) >= MIN_LAG_S
            else:
                relevant = ev['energy_change_pct'] >= 100 * MIN_ENERGY_SHARE
            passes = ev['bic_drop'] > 0.0 and relevant
            if eff.cross_validate:
                if passes:
                    c0, c1, better = _cv(series, eff, spec, ok, folds)
                    cv_gain = (c0 - c1) / c0 if c0 > 0 else 0.0
                    ev.update({'cv_sse_drop_pct': 100.0 * cv_gain,
                               'cv_folds_improved': float(better)})
                    passes = cv_gain >= MIN_CV_GAIN and better >= MIN_FOLDS_IMPROVED
                    if passes and eff.name != 'regen_limit':
                        s0_, s1_, _ = _cv(series, eff, spec, ok, speed_bands)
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
        spec = _refine(series, base, chosen, ok)
    for fit in chosen:
        _finish(series, base, spec, fit, ok)
    return Diagnosis(chosen, spec, base, noise, tau, candidates, segs, profile, pwins)


def _refine(series: Series, base: Spec, chosen: list[Fit], mask: npt.NDArray[np.bool_]) -> Spec:
    """Re-fit every chosen effect with the others in place (one pass, in the found order)."""
    effects = {e.name: e for e in EFFECTS}
    spec = chosen[-1].spec
    for k, fit in enumerate(chosen):
        if fit.name == 'road_grade' or len(chosen) == 1:
            continue
        # Undo this effect (back to the base value) and fit it again on top of the others.
        undo = _undo(spec, base, fit.name)
        new = effects[fit.name].fit(series, undo, mask)
        new.evidence = fit.evidence
        chosen[k] = new
        spec = new.spec
    return spec


def _undo(spec: Spec, base: Spec, name: str) -> Spec:
    m, b = spec.model, base.model
    if name == 'mass':
        return replace(spec, model=m.with_changes(mass_kg=b.mass_kg), segment_mass_kg=None)
    if name == 'aux_power':
        return replace(spec, model=m.with_changes(aux_power_w=b.aux_power_w))
    if name == 'rolling_resistance':
        return replace(spec, model=m.with_changes(
            rolling_resistance_coefficient=b.rolling_resistance_coefficient))
    if name == 'headwind':
        return replace(spec, model=m.with_changes(headwind_mps=b.headwind_mps))
    if name == 'regen_limit':
        return replace(spec, model=m.with_changes(max_regen_power_w=b.max_regen_power_w,
                                                  regen_min_speed_mps=b.regen_min_speed_mps))
    if name == 'efficiency':
        return replace(spec, model=m.with_changes(
            drive_efficiency_scale=b.drive_efficiency_scale,
            regen_efficiency_scale=b.regen_efficiency_scale))
    if name == 'time_shift':
        return replace(spec, lag_s=base.lag_s)
    return spec


def _finish(series: Series, base: Spec, spec: Spec, fit: Fit,
            mask: npt.NDArray[np.bool_]) -> None:
    """Final parameters (from the joint spec), windows and per-effect extras."""
    m, b = spec.model, base.model
    name = fit.name
    if name == 'road_grade':
        fit.windows = _windows_in_time(series, [(a, c) for a, c, _ in fit.extra['stretches']])
        return
    if name == 'mass':
        # Per stop-to-stop segment, fit the mass (same search) to show where it changes.
        segs = series.segments()
        masses = []
        for i0, i1 in segs:
            seg = np.zeros_like(mask)
            seg[i0:i1] = True
            seg &= mask
            if seg.sum() < 50 or float(np.max(series.v_mps[i0:i1])) < 3.0:
                masses.append(m.mass_kg)
                continue

            def f(x: float, seg: npt.NDArray[np.bool_] = seg) -> float:
                return _sse(series, replace(spec, model=m.with_changes(mass_kg=x)), seg)
            masses.append(_search(f, 0.6 * b.mass_kg, b.mass_kg + 15000.0, grid=15))
        w = np.array([float(np.sum(series.dt_s[i0:i1] * series.moving[i0:i1]))
                      for i0, i1 in segs])
        mean = float(np.sum(w * np.array(masses)) / max(np.sum(w), 1e-9))
        fit.parameters = {'delta_mass_kg': m.mass_kg - b.mass_kg, 'mass_kg': m.mass_kg,
                          'segment_mean_delta_mass_kg': mean - b.mass_kg}
        fit.windows = [_window_of(series, i0, i1) for i0, i1 in segs
                       if float(np.max(series.v_mps[i0:i1])) >= 1.0]
        fit.extra['segment_delta_mass_kg'] = [x - b.mass_kg for x in masses]
        return
    eff = {e.name: e for e in EFFECTS}[name]
    if isinstance(eff, _ModelParamEffect):
        fit.parameters = eff.report(m, b)
    elif name == 'time_shift':
        fit.parameters = {'lag_s': spec.lag_s}
    fit.windows = [_window_of(series, 0, len(series.t_s))]
    if name == 'regen_limit':
        # Where regeneration is actually limited: samples the base model regenerates more.
        p0 = predict(series, replace(spec, model=m.with_changes(
            max_regen_power_w=b.max_regen_power_w, regen_min_speed_mps=b.regen_min_speed_mps)))
        p1 = predict(series, spec)
        hot = np.abs(p1 - p0) > 1000.0
        fit.evidence['limited_share_of_samples'] = float(hot.mean())


# ---- learned parameters ----------------------------------------------------------------------
def learned_values(values: dict[str, Any], diag: Diagnosis) -> dict[str, Any]:
    """The parameters with the found effects added (dotted names; route handled by caller)."""
    out = dict(values)
    m = diag.spec.model
    for fit in diag.effects:
        if fit.name == 'mass':
            out['vehicle.mass_kg'] = float(m.mass_kg)
        elif fit.name == 'aux_power':
            out['powertrain.aux_power_w'] = float(m.aux_power_w)
        elif fit.name == 'rolling_resistance':
            out['vehicle.rolling_resistance_coefficient'] = float(
                m.rolling_resistance_coefficient)
        elif fit.name == 'headwind':
            out['environment.headwind_mps'] = float(m.headwind_mps)
        elif fit.name == 'regen_limit':
            out['powertrain.max_regen_power_w'] = float(m.max_regen_power_w)
            out['powertrain.regen_min_speed_mps'] = float(m.regen_min_speed_mps)
        elif fit.name == 'efficiency':
            out['powertrain.drive_efficiency_scale'] = float(m.drive_efficiency_scale)
            out['powertrain.regen_efficiency_scale'] = float(m.regen_efficiency_scale)
        elif fit.name == 'time_shift':
            # The diagnosis measures the lag against a prediction at the state's own time; the
            # estimator labels each prediction with its state time plus estimator.power_lag_s.
            out['estimator.power_lag_s'] = float(min(max(diag.spec.lag_s, -5.0), 5.0))
    return out


# ---- causal re-estimation of trip-tied effects on an evaluation trip -------------------------
class _Tracker:
    """Scalar Kalman filter of one model parameter from the measured power (causal).

    At each usable sample: ``J = dP/dtheta`` (central difference through the model), innovation
    ``e = p_meas - p_pred``, gain ``K = P J / (J^2 P + R)``; ``P`` is inflated by
    ``1 / forgetting`` per sample so the estimate can follow slow changes.
    """

    def __init__(self, name: str, field_name: str, theta0: float, std0: float, step: float,
                 noise_w: float, bounds: tuple[float, float],
                 use: Callable[[float, float, float], bool], forgetting: float = 0.9995) -> None:
        self.name = name
        self.field = field_name
        self.theta = theta0
        self.p = std0 * std0
        self.step = step
        self.r = noise_w * noise_w
        self.bounds = bounds
        self.use = use
        self.forgetting = forgetting
        self.samples = 0

    def update(self, model: VehicleModel, v: float, a: float, grade: float, rho: float,
               p_meas: float) -> None:
        if not self.use(v, a, p_meas):
            return
        m_hi = model.with_changes(**{self.field: self.theta + self.step})
        m_lo = model.with_changes(**{self.field: self.theta - self.step})
        p_hi = m_hi.power_scalar(v, a, grade, rho)
        p_lo = m_lo.power_scalar(v, a, grade, rho)
        jac = (p_hi - p_lo) / (2.0 * self.step)
        if jac == 0.0:
            return
        p_pred = model.with_changes(**{self.field: self.theta}).power_scalar(v, a, grade, rho)
        self.p /= self.forgetting
        e = p_meas - p_pred
        s = jac * jac * self.p + self.r
        if e * e > 25.0 * s and self.samples > 50:
            return
        k = self.p * jac / s
        self.theta = min(max(self.theta + k * e, self.bounds[0]), self.bounds[1])
        self.p *= (1.0 - k * jac)
        self.samples += 1


def make_trackers(names: Sequence[str], model: VehicleModel, declared: VehicleModel,
                  noise_w: float) -> list[_Tracker]:
    """Trackers for the trip-tied effects other than mass (mass: the OnlineAdapter)."""
    out = []
    for name in names:
        if name == 'aux_power':
            out.append(_Tracker(name, 'aux_power_w', declared.aux_power_w, 20000.0, 100.0,
                                max(noise_w, 500.0), (0.0, 2.0e5),
                                lambda v, a, p: v <= 0.0, forgetting=0.9999))
        elif name == 'headwind':
            out.append(_Tracker(name, 'headwind_mps', declared.headwind_mps, 5.0, 0.2,
                                max(noise_w, 3000.0), (-30.0, 30.0),
                                lambda v, a, p: v > 6.0 and abs(a) < 0.3 and p > 0.0))
        elif name == 'rolling_resistance':
            fr = declared.rolling_resistance_coefficient
            out.append(_Tracker(name, 'rolling_resistance_coefficient', fr, 0.5 * fr,
                                0.05 * fr, max(noise_w, 3000.0), (0.0005, 0.05),
                                lambda v, a, p: v > 3.0 and abs(a) < 0.3 and p > 0.0))
    return out


def causal_live(params: Any, route: Route | None, trip_effects: Sequence[str],
                noise_w: float, declared: VehicleModel | None = None) -> Any:
    """A :class:`~busenergy_ros.core.live.LiveEstimator` that re-estimates trip effects causally.

    Args:
        params: The learned parameters (their trip-effect values are only the starting point
            when ``declared`` is None).
        route: Route (learned) or None for the parameters' ``route_file``.
        trip_effects: Names of the trip-tied effects to re-estimate.
        noise_w: Residual noise level for the trackers [W].
        declared: Starting values of the trip effects (e.g. the declared model: structure
            only); None = start from the learned values.
    """
    from busenergy_ros.core.adaptation import WARMUP_SAMPLES
    from busenergy_ros.core.live import LiveEstimator

    class CausalLive(LiveEstimator):
        """LiveEstimator whose predicting model follows the causal trip-effect estimates."""

        def __init__(self) -> None:
            super().__init__(params, route, adaptation=True)
            self.base_model = self.estimator.model
            start = declared if declared is not None else self.base_model
            if declared is not None:
                changes = {}
                for name in trip_effects:
                    if name == 'aux_power':
                        changes['aux_power_w'] = start.aux_power_w
                    elif name == 'headwind':
                        changes['headwind_mps'] = start.headwind_mps
                    elif name == 'rolling_resistance':
                        changes['rolling_resistance_coefficient'] = \
                            start.rolling_resistance_coefficient
                    elif name == 'mass':
                        changes['mass_kg'] = start.mass_kg
                if changes:
                    self.base_model = self.base_model.with_changes(**changes)
                    self.estimator.model = self.base_model
                    self.adapter.declared = self.base_model
                    self.adapter.reset()
            self.trackers = make_trackers([n for n in trip_effects if n != 'mass'],
                                          self.base_model, self.base_model, noise_w)
            self.track_mass = 'mass' in trip_effects
            self.history: list[tuple[float, dict[str, float]]] = []

        def _current(self) -> VehicleModel:
            changes = {tr.field: tr.theta for tr in self.trackers}
            if self.track_mass and self.adapter.samples_used >= WARMUP_SAMPLES:
                changes['mass_kg'] = self.adapter.mass_kg
            return self.base_model.with_changes(**changes) if changes else self.base_model

        def on_velocity(self, t_s: float, v_mps: float) -> Any:
            est = self.estimator
            est.model = self._current()
            res = super().on_velocity(t_s, v_mps)
            if res is None:
                return None
            p = est.last_measured_power_w
            tp = est.power_t_last_s
            if p is not None and tp is not None and abs(t_s - tp) <= POWER_PAIRING_S:
                raw_v = v_mps if v_mps > 0.0 else 0.0
                for tr in self.trackers:
                    model = self._current()
                    # Moving now but still standing at the filter's (delayed) window centre:
                    # not a standstill sample (the aux tracker must not see the start-up power).
                    vv = 0.0 if raw_v <= 0.0 else max(res.speed_mps, STANDSTILL_SPEED_MPS)
                    tr.update(model, vv, res.accel_mps2, res.grade, est.rho_kg_m3, p)
            if len(self.history) == 0 or t_s - self.history[-1][0] >= 10.0:
                vals = {tr.field: tr.theta for tr in self.trackers}
                if self.track_mass:
                    vals['mass_kg'] = self.adapter.mass_kg
                self.history.append((t_s, vals))
            return res

    return CausalLive()


def before_after(trip: Any, params: Any, route: Route | None, learned: Any,
                 learned_route: Route | None, diag: Diagnosis, causal: bool
                 ) -> tuple[Any, Any, dict[str, float]]:
    """Replay ``trip`` with the declared and with the learned parameters (the node's code).

    Args:
        trip: The trip to evaluate on.
        params: Declared parameters (``ParamsFile``).
        route: Declared route.
        learned: Learned parameters (``ParamsFile``).
        learned_route: Learned route (or the declared one).
        diag: The diagnosis (which effects are trip-tied).
        causal: Re-estimate the trip-tied effects causally on ``trip`` (an evaluation trip),
            starting from the declared values; False: use the learned values as they are.

    Returns:
        ``(before, after, reestimated)``: two ``ReplayResult`` and the trip effects' final
        causal estimates.
    """
    from busenergy_ros.core.replay import run_replay
    before = run_replay(trip, params, route)
    trip_names = [f.name for f in diag.effects if f.kind == TRIP_KIND]
    reestimated: dict[str, float] = {}
    if causal and trip_names:
        resid = before.predicted_w - before.measured_w
        resid = resid[np.isfinite(resid)]
        noise = float(np.sqrt(np.mean(resid ** 2))) if resid.size else 5000.0
        live = causal_live(learned, learned_route, trip_names, noise,
                           declared=diag.base.model)
        after = run_replay(trip, learned, learned_route, live=live)
        for tr in live.trackers:
            reestimated[tr.field] = float(tr.theta)
        if live.track_mass:
            reestimated['mass_kg'] = float(live.adapter.mass_kg)
    else:
        after = run_replay(trip, learned, learned_route)
    return before, after, reestimated
