"""Powertrain loss map from steady-state dynamometer points (paper section 4.1, eqs. 7-8).

``P_ptloss = P_DC - P_wheel`` (eq. 7) is fitted, separately for driving (``T >= 0``) and
regenerating (``T < 0``), by a smooth, physically shaped model of the motor speed ``w`` [rad/s]
and torque ``T`` [N m]::

    P_loss = c0 + c_f w + c_i w^k + c_cu T^2 + c_x w |T| + c_I |T|

(constant: inverter/auxiliaries; friction ~ w; iron ~ w^k with k in {1.5, 2}; copper ~ T^2,
i.e. current squared; switching ~ w |T|, i.e. power; conduction ~ |T|, i.e. current). The
coefficients are non-negative (non-negative least squares), so the loss is >= 0 everywhere and
grows the physical way when extrapolated. Which terms enter is chosen per branch by k-fold
cross-validation among all subsets that contain the copper term (which carries the
extrapolation to high torque); the lowest mean out-of-fold squared error wins.

The fitted model is evaluated on a rectangular grid up to ``max_motor_torque_nm`` (the
torque-limit curve ``min(T_max, P_max / w)`` is drawn and reported, cells beyond it are still
filled because the CONTRACT section 3 map is rectangular). A grid cell or an operating point is
*extrapolated* when it lies outside the convex hull of the measured points of its branch in the
axes (speed, torque / torque limit at that speed), the axes dynamometer plans are laid out in.
Efficiencies follow eq. 8:
``eta_drv = P_wheel / (P_wheel + P_loss)``, ``eta_brk = (|P_wheel| - P_loss) / |P_wheel|``.
"""
from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from typing import Any
from collections.abc import Callable

import numpy as np
import numpy.typing as npt

from busenergy_ros.core.constants import POWER_PAIRING_S
from busenergy_ros.core.powertrain import LossMap
from busenergy_ros.core.powertrain import torque_limit_nm as torque_limit_nm

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

TERMS = ('const', 'friction', 'iron', 'copper', 'cross', 'current')
TERM_FORMULA = {'const': '1', 'friction': 'w', 'iron': 'w^k', 'copper': 'T^2',
                'cross': 'w*|T|', 'current': '|T|'}
IRON_EXPONENTS = (1.5, 2.0)
MIN_POINTS_PER_BRANCH = 10
DEFAULT_FOLDS = 5

#: Consistency tolerance of P_wheel against w*T: relative part and part of the rated power.
POWER_REL_TOL = 0.05
POWER_RATED_TOL = 0.01
#: Largest negative loss accepted (noise): relative to |P_wheel| and to the rated power.
NEG_LOSS_REL_TOL = 0.02
NEG_LOSS_RATED_TOL = 0.005
#: Measured torque may exceed the declared torque-limit curve by this factor (tolerance).
TORQUE_LIMIT_TOL = 1.05


class LossFitError(ValueError):
    """Dynamometer points that cannot be fitted (too few, NaN, inconsistent or swapped)."""


def design_matrix(omega_rad_s: npt.ArrayLike, torque_nm: npt.ArrayLike,
                  terms: tuple[str, ...], iron_exponent: float) -> FloatArray:
    """Columns of the loss basis for the given terms (see the module docstring)."""
    w = np.abs(np.asarray(omega_rad_s, dtype=np.float64))
    t = np.abs(np.asarray(torque_nm, dtype=np.float64))
    cols: dict[str, Callable[[], FloatArray]] = {
        'const': lambda: np.ones_like(w), 'friction': lambda: w,
        'iron': lambda: w ** iron_exponent, 'copper': lambda: t * t,
        'cross': lambda: w * t, 'current': lambda: t}
    out: FloatArray = np.column_stack([cols[name]() for name in terms])
    return out


def _nnls(a: FloatArray, b: FloatArray) -> FloatArray:
    from scipy.optimize import nnls

    scale = np.linalg.norm(a, axis=0)
    scale[scale == 0] = 1.0
    coef, _ = nnls(a / scale, b, maxiter=50 * a.shape[1])
    out: FloatArray = coef / scale
    return out


@dataclass
class BranchModel:
    """Fitted loss model of one branch (driving or regenerating)."""

    terms: tuple[str, ...]
    iron_exponent: float
    coef: FloatArray

    def predict(self, omega_rad_s: npt.ArrayLike, torque_nm: npt.ArrayLike) -> FloatArray:
        """Loss [W] at operating points (the branch is the caller's choice)."""
        w, t = np.broadcast_arrays(np.asarray(omega_rad_s, dtype=np.float64),
                                   np.asarray(torque_nm, dtype=np.float64))
        out: FloatArray = (design_matrix(w.ravel(), t.ravel(), self.terms, self.iron_exponent)
                           @ self.coef).reshape(w.shape)
        return out

    def describe(self) -> dict[str, Any]:
        """JSON form: term -> coefficient (SI, W per unit of the term)."""
        return {'terms': {f'{n} ({TERM_FORMULA[n]})': float(c)
                          for n, c in zip(self.terms, self.coef, strict=True)},
                'iron_exponent': self.iron_exponent if 'iron' in self.terms else None}


def _candidates() -> list[tuple[tuple[str, ...], float]]:
    others = [n for n in TERMS if n != 'copper']
    out: list[tuple[tuple[str, ...], float]] = []
    for r in range(len(others) + 1):
        for combo in itertools.combinations(others, r):
            terms = tuple(n for n in TERMS if n in combo or n == 'copper')
            exps = IRON_EXPONENTS if 'iron' in terms else (IRON_EXPONENTS[0],)
            out.extend((terms, k) for k in exps)
    return out


def fit_branch(omega_rad_s: FloatArray, torque_nm: FloatArray, loss_w: FloatArray,
               folds: int = DEFAULT_FOLDS, seed: int = 0
               ) -> tuple[BranchModel, list[dict[str, Any]]]:
    """Choose terms by k-fold CV, then fit them on all points (non-negative coefficients).

    Returns:
        The model and the CV table (candidates sorted by CV RMSE, best first).
    """
    n = loss_w.size
    k = max(2, min(folds, n))
    order = np.random.default_rng(seed).permutation(n)
    fold_of = np.empty(n, dtype=np.intp)
    fold_of[order] = np.arange(n) % k
    table: list[dict[str, Any]] = []
    for terms, expo in _candidates():
        a = design_matrix(omega_rad_s, torque_nm, terms, expo)
        sq = 0.0
        for f in range(k):
            test = fold_of == f
            coef = _nnls(a[~test], loss_w[~test])
            err = a[test] @ coef - loss_w[test]
            sq += float(err @ err)
        table.append({'terms': list(terms), 'iron_exponent': expo if 'iron' in terms else None,
                      'cv_rmse_w': math.sqrt(sq / n)})
    # Lowest CV error; among (near-)ties the one with fewer terms.
    table.sort(key=lambda row: (round(row['cv_rmse_w'], 6), len(row['terms'])))
    best = table[0]
    terms = tuple(best['terms'])
    expo = best['iron_exponent'] or IRON_EXPONENTS[0]
    coef = _nnls(design_matrix(omega_rad_s, torque_nm, terms, expo), loss_w)
    return BranchModel(terms, float(expo), coef), table


class MeasuredRegion:
    """Convex hull of the measured points of one branch in (speed, torque / torque limit).

    Dynamometer plans are laid out in fractions of the torque limit; in those axes the
    measured area is convex, while in plain torque the hyperbolic power limit would make a hull
    reach far beyond the measured points. Speed is scaled to the measured range.
    """

    def __init__(self, omega_rad_s: FloatArray, torque_nm: FloatArray, max_torque_nm: float,
                 max_power_w: float) -> None:
        from scipy.spatial import ConvexHull, Delaunay, QhullError

        self.max_torque_nm = max_torque_nm
        self.max_power_w = max_power_w
        self.w_scale = max(float(np.ptp(omega_rad_s)), 1e-9)
        pts = self._scaled(omega_rad_s, torque_nm)
        try:
            self._tri = Delaunay(pts)
            hull = ConvexHull(pts)
        except QhullError as err:
            raise LossFitError('the measured points of a branch are collinear (no speed or '
                               'torque range)') from err
        verts = pts[hull.vertices]
        closed = np.vstack([verts, verts[:1]])
        dense = np.vstack([np.linspace(a, b, 25, endpoint=False)
                           for a, b in zip(closed[:-1], closed[1:], strict=True)] + [closed[:1]])
        w = dense[:, 0] * self.w_scale
        #: Closed outline (speed [rad/s], torque [N m]) of the region, for plots.
        self.outline = np.column_stack([w, dense[:, 1] * self._limit(w)])

    def _limit(self, w: FloatArray) -> FloatArray:
        return torque_limit_nm(w, self.max_torque_nm, self.max_power_w)

    def _scaled(self, w: FloatArray, t: FloatArray) -> FloatArray:
        return np.column_stack([w / self.w_scale, t / self._limit(w)])

    def contains(self, omega_rad_s: npt.ArrayLike, torque_nm: npt.ArrayLike) -> BoolArray:
        """True where a point lies inside (or on) the hull."""
        w, t = np.broadcast_arrays(np.asarray(omega_rad_s, dtype=np.float64),
                                   np.asarray(torque_nm, dtype=np.float64))
        pts = self._scaled(w.ravel(), t.ravel())
        inside: BoolArray = (self._tri.find_simplex(pts, tol=1e-9) >= 0).reshape(w.shape)
        return inside


@dataclass
class LossFit:
    """Both branches, their measured regions and fit statistics."""

    drive: BranchModel
    regen: BranchModel
    drive_region: MeasuredRegion
    regen_region: MeasuredRegion
    rmse_w: dict[str, float]
    max_abs_residual_w: dict[str, float]
    cv_table: dict[str, list[dict[str, Any]]]
    points: dict[str, int]
    measured_speed_max_rad_s: float
    extra: dict[str, Any] = field(default_factory=dict)

    def loss(self, omega_rad_s: npt.ArrayLike, torque_nm: npt.ArrayLike) -> FloatArray:
        """Fitted loss [W]; driving model for T >= 0, regenerating for T < 0."""
        w, t = np.broadcast_arrays(np.asarray(omega_rad_s, dtype=np.float64),
                                   np.asarray(torque_nm, dtype=np.float64))
        out: FloatArray = np.where(t >= 0, self.drive.predict(w, t), self.regen.predict(w, t))
        return out

    def measured(self, omega_rad_s: npt.ArrayLike, torque_nm: npt.ArrayLike) -> BoolArray:
        """True where a point is inside the measured region of its branch."""
        w, t = np.broadcast_arrays(np.asarray(omega_rad_s, dtype=np.float64),
                                   np.asarray(torque_nm, dtype=np.float64))
        out: BoolArray = np.where(t >= 0, self.drive_region.contains(w, t),
                                  self.regen_region.contains(w, t))
        return out


def check_points(omega_rad_s: FloatArray, torque_nm: FloatArray, p_dc_w: FloatArray,
                 p_wheel_w: FloatArray, max_torque_nm: float, max_power_w: float,
                 max_speed_rad_s: float | None = None) -> None:
    """Refuse points that are NaN, too few, physically impossible or inconsistent.

    Speed and torque swapped keep ``w T`` (and so the power) unchanged; they show up as a
    negative speed (regenerating points), a speed the vehicle cannot reach
    (``max_speed_rad_s``: top vehicle speed through the gear ratio) or a torque beyond the
    torque-limit curve.

    Raises:
        LossFitError: naming the first offending point (0-based index) and the problem;
            swapped or mislabelled columns show up as 'columns look swapped / inconsistent'.
    """
    cols = {'motor_speed_rad_s': omega_rad_s, 'motor_torque_nm': torque_nm,
            'p_dc_w': p_dc_w, 'p_wheel_w': p_wheel_w}
    for name, col in cols.items():
        bad = ~np.isfinite(col)
        if bad.any():
            raise LossFitError(f'point {int(np.argmax(bad))}: {name} is NaN or inf')
    w, t = omega_rad_s, torque_nm
    if (w < 0).any():
        i = int(np.argmax(w < 0))
        raise LossFitError(f'point {i}: negative motor speed {w[i]:g} rad/s (negative torque '
                           'is regeneration, speed is >= 0): columns look swapped / '
                           'inconsistent')
    if max_speed_rad_s is not None and (w > max_speed_rad_s * TORQUE_LIMIT_TOL).any():
        i = int(np.argmax(w > max_speed_rad_s * TORQUE_LIMIT_TOL))
        raise LossFitError(f'point {i}: motor speed {w[i]:g} rad/s is above the top motor '
                           f'speed of the vehicle ({max_speed_rad_s:.0f} rad/s; impossible '
                           'operating point): columns look swapped / inconsistent')
    limit = torque_limit_nm(w, max_torque_nm, max_power_w) * TORQUE_LIMIT_TOL
    over = np.abs(t) > limit
    if over.any():
        i = int(np.argmax(over))
        raise LossFitError(f'point {i}: torque {t[i]:g} N m at {w[i]:g} rad/s is beyond the '
                           f'torque-limit curve ({limit[i] / TORQUE_LIMIT_TOL:.0f} N m; '
                           'impossible power): columns look swapped / inconsistent')
    mech = w * t
    tol = POWER_REL_TOL * np.abs(mech) + POWER_RATED_TOL * max_power_w
    off = np.abs(p_wheel_w - mech) > tol
    if off.any():
        i = int(np.argmax(off))
        raise LossFitError(f'point {i}: p_wheel_w {p_wheel_w[i]:.0f} W differs from '
                           f'motor_speed*torque {mech[i]:.0f} W: columns look swapped / '
                           'inconsistent')
    loss = p_dc_w - p_wheel_w
    neg = loss < -(NEG_LOSS_REL_TOL * np.abs(p_wheel_w) + NEG_LOSS_RATED_TOL * max_power_w)
    if neg.any():
        i = int(np.argmax(neg))
        raise LossFitError(f'point {i}: p_dc_w - p_wheel_w = {loss[i]:.0f} W is a negative '
                           'loss (efficiency above 1): columns look swapped / inconsistent')
    for label, mask in (('driving (torque >= 0)', t >= 0), ('regenerating (torque < 0)', t < 0)):
        n = int(mask.sum())
        if n < MIN_POINTS_PER_BRANCH:
            raise LossFitError(f'too few points: {n} {label} points, need '
                               f'{MIN_POINTS_PER_BRANCH}')
        speeds = np.unique(np.round(w[mask], 3))
        torques = np.unique(np.round(np.abs(t[mask]), 3))
        if speeds.size < 3:
            raise LossFitError(f'no speed range: {label} points at only {speeds.size} '
                               'distinct motor speed(s); need 3')
        if torques.size < 3:
            raise LossFitError(f'no torque range: {label} points at only {torques.size} '
                               'distinct torque(s); need 3')


def fit_loss(omega_rad_s: npt.ArrayLike, torque_nm: npt.ArrayLike, p_dc_w: npt.ArrayLike,
             p_wheel_w: npt.ArrayLike, max_torque_nm: float, max_power_w: float,
             folds: int = DEFAULT_FOLDS, max_speed_rad_s: float | None = None) -> LossFit:
    """Check the points and fit both branches (see the module docstring).

    Args:
        omega_rad_s: Motor speeds [rad/s].
        torque_nm: Motor torques [N m] (negative = regeneration).
        p_dc_w: DC power [W] (negative = into the battery).
        p_wheel_w: Wheel power [W] (= w T at steady state).
        max_torque_nm: Peak motor torque of the torque-limit curve [N m].
        max_power_w: Peak motor power of the torque-limit curve [W].
        folds: Number of cross-validation folds.
        max_speed_rad_s: Top motor speed the vehicle can reach [rad/s] (None: not checked).
    """
    w = np.asarray(omega_rad_s, dtype=np.float64)
    t = np.asarray(torque_nm, dtype=np.float64)
    pdc = np.asarray(p_dc_w, dtype=np.float64)
    pwh = np.asarray(p_wheel_w, dtype=np.float64)
    if not (w.shape == t.shape == pdc.shape == pwh.shape) or w.ndim != 1:
        raise LossFitError('speed, torque and power columns differ in length')
    check_points(w, t, pdc, pwh, max_torque_nm, max_power_w, max_speed_rad_s)
    loss = pdc - pwh
    models: dict[str, BranchModel] = {}
    regions: dict[str, MeasuredRegion] = {}
    tables: dict[str, list[dict[str, Any]]] = {}
    rmse: dict[str, float] = {}
    worst: dict[str, float] = {}
    points: dict[str, int] = {}
    for name, mask in (('drive', t >= 0), ('regen', t < 0)):
        model, table = fit_branch(w[mask], t[mask], loss[mask], folds)
        res = model.predict(w[mask], t[mask]) - loss[mask]
        models[name], tables[name] = model, table
        regions[name] = MeasuredRegion(w[mask], t[mask], max_torque_nm, max_power_w)
        rmse[name] = float(np.sqrt(np.mean(res ** 2)))
        worst[name] = float(np.max(np.abs(res)))
        points[name] = int(mask.sum())
    return LossFit(models['drive'], models['regen'], regions['drive'], regions['regen'], rmse,
                   worst, tables, points, float(w.max()))


def efficiency(omega_rad_s: npt.ArrayLike, torque_nm: npt.ArrayLike,
               loss_w: npt.ArrayLike) -> FloatArray:
    """Paper eq. 8: eta_drv for T > 0, eta_brk for T < 0 (NaN where w T = 0)."""
    w, t, loss = np.broadcast_arrays(np.asarray(omega_rad_s, dtype=np.float64),
                                     np.asarray(torque_nm, dtype=np.float64),
                                     np.asarray(loss_w, dtype=np.float64))
    p = w * t
    with np.errstate(divide='ignore', invalid='ignore'):
        eta = np.where(p > 0, p / (p + loss), np.where(p < 0, (np.abs(p) - loss) / np.abs(p),
                                                       np.nan))
    out: FloatArray = eta
    return out


@dataclass
class LossGrid:
    """The fitted model on the CONTRACT section 3 grid, with flags per cell."""

    loss_map: LossMap
    extrapolated: BoolArray          # outside the measured region of the cell's branch
    beyond_torque_limit: BoolArray   # |T| above the torque-limit curve
    efficiency: FloatArray           # eq. 8 (NaN at w = 0 or T = 0)

    @property
    def extrapolated_share_of_feasible_cells(self) -> float:
        """Share of the cells within the torque limit that are extrapolated."""
        feasible = ~self.beyond_torque_limit
        return float(self.extrapolated[feasible].mean()) if feasible.any() else 0.0


def build_grid(fit: LossFit, speed_max_rad_s: float, max_torque_nm: float,
               max_power_w: float, n_speeds: int = 43, n_torques: int = 41) -> LossGrid:
    """Evaluate the fit on ``0..speed_max`` x ``-T_max..T_max`` (odd n_torques keeps T = 0)."""
    speeds = np.linspace(0.0, speed_max_rad_s, n_speeds)
    torques = np.linspace(-max_torque_nm, max_torque_nm, n_torques)
    ww, tt = np.meshgrid(speeds, torques, indexing='ij')
    loss = np.maximum(fit.loss(ww, tt), 0.0)
    extrap = ~fit.measured(ww, tt)
    beyond = np.abs(tt) > torque_limit_nm(ww, max_torque_nm, max_power_w) * (1 + 1e-9)
    return LossGrid(LossMap(speeds, torques, loss), extrap, beyond,
                    efficiency(ww, tt, loss))


def peak_efficiency(fit: LossFit, speed_max_rad_s: float, max_torque_nm: float,
                    max_power_w: float, measured_only: bool = False) -> dict[str, float]:
    """Largest eta_drv and eta_brk of the fitted model within the torque limit (fine grid)."""
    w = np.linspace(speed_max_rad_s / 300.0, speed_max_rad_s, 300)[:, None]
    t = np.linspace(max_torque_nm / 400.0, max_torque_nm, 400)[None, :]
    ww, tt = np.broadcast_arrays(w, t)
    inside = tt <= torque_limit_nm(ww, max_torque_nm, max_power_w)
    out = {}
    for name, sign in (('drive', 1.0), ('regen', -1.0)):
        ok = inside & fit.measured(ww, sign * tt) if measured_only else inside
        eta = efficiency(ww, sign * tt, fit.loss(ww, sign * tt))
        out[name] = float(np.nanmax(np.where(ok, eta, np.nan))) if ok.any() else math.nan
    return out


# ---- steady-state points from a recorded dyno run -------------------------------------------
DYNO_TOPICS = {'motor_speed_rad_s': '/motor/speed', 'motor_torque_nm': '/motor/torque',
               'p_dc_w': '/powertrain/dc_power', 'p_wheel_w': '/dyno/wheel_power'}


def steady_state_points(series: dict[str, tuple[FloatArray, FloatArray]],
                        min_steady_s: float = 2.0, settle_s: float = 0.5,
                        speed_tol_rad_s: float = 1.0, speed_tol_rel: float = 0.01,
                        torque_tol_nm: float = 10.0, torque_tol_rel: float = 0.02,
                        pairing_s: float = POWER_PAIRING_S) -> dict[str, FloatArray]:
    """Average the steady-state holds of a dyno run into points (``fit_loss`` input).

    All four signals (keys of :data:`DYNO_TOPICS`: ``(t_s, values)``) are put on the speed
    signal's time base (nearest sample within ``pairing_s``). A hold is a run of samples whose
    speed and torque stay within ``max(tol, rel * |value|, 5 sigma)`` of the hold's first
    samples (median of the first ``settle_s``; sigma = the sensor noise, from the median
    absolute first difference); a hold of at least ``settle_s + min_steady_s`` gives one point:
    the means after the first ``settle_s`` (the transient) and before the last 0.2 s (where
    the next ramp may begin within the tolerance).

    Raises:
        LossFitError: a signal is missing or no hold is long enough.
    """
    from busenergy_ros.core.estimator import nearest_samples
    t, w = series['motor_speed_rad_s']
    if len(t) < 2:
        raise LossFitError('dyno run: fewer than two motor speed samples')
    cols = {'motor_speed_rad_s': w}
    for key in ('motor_torque_nm', 'p_dc_w', 'p_wheel_w'):
        ts, vs = series[key]
        cols[key] = nearest_samples(t, ts, vs, pairing_s)
    ok = np.all([np.isfinite(c) for c in cols.values()], axis=0)
    points: dict[str, list[float]] = {k: [] for k in cols}
    speed, torque = cols['motor_speed_rad_s'], cols['motor_torque_nm']
    # Sensor noise from the data (MAD of first differences): holds are not broken by noise.
    sigma_w = 1.4826 * float(np.median(np.abs(np.diff(speed[ok])))) / math.sqrt(2.0)
    sigma_t = 1.4826 * float(np.median(np.abs(np.diff(torque[ok])))) / math.sqrt(2.0)
    start = 0
    n = len(t)
    while start < n:
        if not ok[start]:
            start += 1
            continue
        ref_end = start
        while ref_end < n and t[ref_end] - t[start] < settle_s and ok[ref_end]:
            ref_end += 1
        w_ref = float(np.median(speed[start:max(ref_end, start + 1)]))
        t_ref = float(np.median(torque[start:max(ref_end, start + 1)]))
        w_tol = max(speed_tol_rad_s, speed_tol_rel * abs(w_ref), 5.0 * sigma_w)
        t_tol = max(torque_tol_nm, torque_tol_rel * abs(t_ref), 5.0 * sigma_t)
        end = start
        while (end < n and ok[end] and abs(speed[end] - w_ref) <= w_tol
               and abs(torque[end] - t_ref) <= t_tol):
            end += 1
        if end - 1 > start and t[end - 1] - t[start] >= settle_s + min_steady_s:
            seg = np.arange(start, end)
            keep = seg[(t[seg] - t[start] >= settle_s) & (t[end - 1] - t[seg] >= 0.2)]
            for key, col in cols.items():
                points[key].append(float(np.mean(col[keep])))
        start = max(end, start + 1)
    if not points['motor_speed_rad_s']:
        raise LossFitError(f'dyno run: no steady hold of at least {settle_s + min_steady_s:g} s '
                           '(speed and torque constant within tolerance)')
    return {k: np.asarray(v, dtype=np.float64) for k, v in points.items()}
