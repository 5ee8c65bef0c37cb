"""Coastdown calibration: C_d and per-surface f_r from speed traces of a bus in neutral.

Model (paper section 4.2, eqs. 1, 3, 5), one run r on surface s, driveline in neutral::

    m_eff dV/dt = -(f_r,s m g + d_r + 1/2 rho_r C_d A_f (V + w_r)^2)

``m_eff = rotating_mass_factor * m``; ``rho_r`` is the run's air density (from its weather);
``d_r`` is a constant offset force (grade: ``m g sin(alpha)``) and ``w_r`` a wind speed
(positive = headwind). The equation is integrated **analytically** (``u = V + w`` obeys
``du/dt = -(a + b u^2)``, a tangent law), and the parameters are fitted by
``scipy.optimize.least_squares`` on the measured speed curve itself (never on a differentiated,
noisy acceleration).

Pairing of opposite directions: on one surface, every direction label ``l`` gets an offset
force ``d_l`` and a wind ``w_l`` with **sum-to-zero coding** over the labels of that surface
(two labels: ``+d, +w`` one way and ``-d, -w`` the other), so a constant grade and a steady
wind cancel between the directions while C_d (shared by all runs) and f_r (one per surface)
stay identifiable. A surface driven in one direction only gets no offsets (assumed flat and
calm) and is flagged ``paired: false``. Each run also has its own initial speed ``V0_r``.

Confidence intervals (95 %): covariance ``s^2 (J^T J)^-1`` from the Jacobian at the optimum,
``s^2 = SSR / (N - p)``, inflated by ``(1 + r1) / (1 - r1)`` when the residuals' lag-1
autocorrelation ``r1`` is positive (model error makes residuals correlated; for white noise
the factor is ~1), Student-t quantile with ``N - p`` degrees of freedom. The pooled f_r is the
plain mean of the per-surface values (the paper uses the average over its surfaces); its CI
follows from the covariance of the per-surface estimates.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

#: Highest speed a coastdown of a bus can start from [m/s] (144 km/h; city buses are limited to
#: ~25 m/s): above it the speed column is in another unit.
MAX_COASTDOWN_SPEED_MPS = 40.0
#: Samples below this speed are not fitted (creeping to a stop, brake drag, wheel-speed dropout).
DEFAULT_MIN_SPEED_MPS = 1.0
#: A run needs at least this many samples in the fitted speed window.
MIN_SAMPLES_PER_RUN = 20
#: A run's fitted samples must span at least this speed range [m/s].
MIN_SPEED_SPAN_MPS = 3.0
#: A run "accelerates" when its 1-s moving average rises this much above its running minimum.
ACCELERATION_TOLERANCE_MPS = 0.3
#: A coasting vehicle's mean deceleration over a run lies in this range [m/s^2]: rolling
#: resistance alone gives ~0.06-0.1 (f_r 0.006-0.01), drag adds up to ~0.5 at 40 m/s; far below
#: the times are not in seconds (ms, us), far above the vehicle brakes.
COAST_DECELERATION_RANGE_MPS2 = (0.01, 3.0)


class CoastdownError(ValueError):
    """Coastdown input cannot be fitted (too few points, no speed range, accelerating, NaN)."""


@dataclass
class CoastdownRun:
    """One coastdown run: speed trace, air density and its tags.

    Attributes:
        name: A label for messages and the report (usually the file name).
        surface: Road surface tag.
        direction: Direction label (runs with different labels on one surface are paired).
        t_s: Sample times [s] (strictly increasing).
        speed_mps: Measured speed [m/s].
        rho_kg_m3: Mean air density during the run [kg/m^3].
        weather_source: 'measured', 'partial' or 'standard'.
    """

    name: str
    surface: str
    direction: str
    t_s: FloatArray
    speed_mps: FloatArray
    rho_kg_m3: float
    weather_source: str = 'measured'


@dataclass(frozen=True)
class Estimate:
    """A fitted value with its standard error and 95 % confidence interval."""

    value: float
    std_err: float
    ci95: tuple[float, float]

    def as_dict(self) -> dict[str, Any]:
        """JSON form ``{"value", "ci95", "std_err"}``."""
        return {'value': self.value, 'ci95': [self.ci95[0], self.ci95[1]],
                'std_err': self.std_err}


@dataclass
class CoastdownResult:
    """Everything :func:`fit_coastdown` found (see the module docstring for the method)."""

    drag_coefficient: Estimate
    rolling_resistance_pooled: Estimate
    surfaces: dict[str, Estimate]
    surface_runs: dict[str, int]
    paired: dict[str, bool]
    offsets: dict[str, dict[str, dict[str, float]]]  # surface -> label -> {force_n, wind_mps}
    run_rmse_mps: list[float]
    run_fitted: list[tuple[FloatArray, FloatArray, FloatArray]]  # (t, measured, fitted)
    dof: int
    residual_std_mps: float
    lag1_autocorrelation: float
    ci_inflation: float
    samples: int
    extra: dict[str, Any] = field(default_factory=dict)


def coast_speed(t_s: FloatArray, u0: float, a: float, b: float) -> FloatArray:
    """Solution of ``du/dt = -(a + b u^2)``, ``u(0) = u0`` (b > 0); clamped at u = 0.

    Args:
        t_s: Times since the start [s].
        u0: Initial value (airspeed-like, m/s).
        a: Constant deceleration term [m/s^2] (rolling resistance + grade over m_eff).
        b: Quadratic term [1/m] (1/2 rho C_d A_f / m_eff).
    """
    t = np.asarray(t_s, dtype=np.float64)
    if a > 1e-9:
        c = math.sqrt(a / b)
        k = math.sqrt(a * b)
        phase = np.maximum(math.atan(u0 / c) - k * t, 0.0)
        return c * np.tan(phase)
    if a < -1e-9:
        c = math.sqrt(-a / b)
        k = math.sqrt(-a * b)
        x0 = u0 / c
        if x0 > 1.0 + 1e-12:
            arg = k * t + 0.5 * math.log((x0 + 1.0) / (x0 - 1.0))
            return c / np.tanh(arg)
        x0 = min(max(x0, -1.0 + 1e-12), 1.0 - 1e-12)
        return c * np.tanh(k * t + math.atanh(x0))
    out: FloatArray = u0 / (1.0 + b * u0 * t)
    return out


def check_run(run: CoastdownRun, min_speed_mps: float = DEFAULT_MIN_SPEED_MPS) -> None:
    """Refuse a run that cannot be fitted; the message names the run and the problem.

    Raises:
        CoastdownError: NaN/inf, times not increasing, too few points, too small a speed range,
            a mean deceleration no coasting vehicle has (times not in seconds), or the
            vehicle accelerates during the run.
    """
    t, v = run.t_s, run.speed_mps
    if t.shape != v.shape:
        raise CoastdownError(f'{run.name}: times and speeds differ in length')
    bad = ~(np.isfinite(t) & np.isfinite(v))
    if bad.any():
        i = int(np.argmax(bad))
        raise CoastdownError(f'{run.name}: NaN or inf in time or speed at sample {i} '
                             f'(t={t[i]!r}, v={v[i]!r})')
    if not math.isfinite(run.rho_kg_m3) or not 0.5 < run.rho_kg_m3 < 2.0:
        raise CoastdownError(f'{run.name}: implausible air density {run.rho_kg_m3!r} kg/m^3 '
                             '(check the weather columns)')
    if t.size >= 2 and np.any(np.diff(t) <= 0):
        i = int(np.argmax(np.diff(t) <= 0)) + 1
        raise CoastdownError(f'{run.name}: sample times not strictly increasing at sample {i}')
    top = float(v.max()) if v.size else 0.0
    if top > MAX_COASTDOWN_SPEED_MPS:
        hint = next((f' (logged in {unit}? {top / per:.1f} m/s then)'
                     for unit, per in (('km/h', 3.6), ('mph', 2.23694))
                     if top / per <= MAX_COASTDOWN_SPEED_MPS), '')
        raise CoastdownError(f'{run.name}: speed up to {top:.1f} m/s, above the '
                             f'{MAX_COASTDOWN_SPEED_MPS:g} m/s a bus reaches{hint}; '
                             'speed_mps must be in m/s')
    keep = v >= min_speed_mps
    n = int(keep.sum())
    if n < MIN_SAMPLES_PER_RUN:
        raise CoastdownError(f'{run.name}: too few points ({n} samples at or above '
                             f'{min_speed_mps:g} m/s; need {MIN_SAMPLES_PER_RUN})')
    span = float(v[keep].max() - v[keep].min())
    if span < MIN_SPEED_SPAN_MPS:
        raise CoastdownError(f'{run.name}: no speed range (speed spans only {span:.2f} m/s; '
                             f'need {MIN_SPEED_SPAN_MPS:g} m/s to separate rolling and drag)')
    t_fit, v_fit = t[keep], v[keep]
    decel = float(v_fit[0] - v_fit[-1]) / float(t_fit[-1] - t_fit[0])
    lo, hi = COAST_DECELERATION_RANGE_MPS2
    if decel > 0.0 and not lo <= decel <= hi:
        raise CoastdownError(f'{run.name}: mean deceleration {decel:.3g} m/s^2 is not a '
                             f"coastdown's ({lo:g}-{hi:g} m/s^2): t_s must be in seconds and "
                             'speed_mps in m/s')
    dt = float(np.median(np.diff(t)))
    width = max(1, int(round(1.0 / dt)))
    smooth = np.convolve(v, np.ones(width) / width, mode='valid')
    rise = smooth - np.minimum.accumulate(smooth)
    if rise.max() > ACCELERATION_TOLERANCE_MPS:
        i = int(np.argmax(rise > ACCELERATION_TOLERANCE_MPS))
        raise CoastdownError(f'{run.name}: the run accelerates (speed rises by more than '
                             f'{ACCELERATION_TOLERANCE_MPS:g} m/s near t={t[i]:.1f} s); '
                             'not a coastdown')


def _fit_window(run: CoastdownRun, min_speed_mps: float) -> tuple[FloatArray, FloatArray]:
    """Samples from the start until the speed first falls below ``min_speed_mps``."""
    below = np.nonzero(run.speed_mps < min_speed_mps)[0]
    end = int(below[0]) if below.size else run.t_s.size
    t = run.t_s[:end] - run.t_s[0]
    return t, run.speed_mps[:end]


@dataclass
class _Layout:
    surfaces: list[str]
    labels: dict[str, list[str]]
    n_offsets: dict[str, int]
    offset_start: dict[str, int]
    v0_start: int
    n_params: int


def _layout(runs: list[CoastdownRun]) -> _Layout:
    surfaces = sorted({r.surface for r in runs})
    labels = {s: sorted({r.direction for r in runs if r.surface == s}) for s in surfaces}
    idx = 1 + len(surfaces)
    n_offsets: dict[str, int] = {}
    offset_start: dict[str, int] = {}
    for s in surfaces:
        n_offsets[s] = len(labels[s]) - 1  # sum-to-zero contrasts (0 when unpaired)
        offset_start[s] = idx
        idx += 2 * n_offsets[s]
    return _Layout(surfaces, labels, n_offsets, offset_start, idx, idx + len(runs))


def _run_offsets(theta: FloatArray, lay: _Layout, surface: str,
                 label: str) -> tuple[float, float]:
    """(offset force [N], wind [m/s]) of a run from the sum-to-zero contrast parameters."""
    n = lay.n_offsets[surface]
    if n == 0:
        return 0.0, 0.0
    start = lay.offset_start[surface]
    forces = theta[start:start + n]
    winds = theta[start + n:start + 2 * n]
    k = lay.labels[surface].index(label)
    if k < n:
        return float(forces[k]), float(winds[k])
    return float(-forces.sum()), float(-winds.sum())


def _initial_guess(windows: list[tuple[FloatArray, FloatArray]], runs: list[CoastdownRun],
                   lay: _Layout, mass_kg: float, m_eff_kg: float, area_m2: float,
                   g_mps2: float) -> FloatArray:
    """Start values from a rough regression of the smoothed deceleration on V^2."""
    theta = np.zeros(lay.n_params)
    rows, rhs, surf_of_row = [], [], []
    for (t, v), run in zip(windows, runs, strict=True):
        width = max(3, int(round(2.0 / max(float(np.median(np.diff(t))), 1e-3))))
        if v.size <= 2 * width:
            continue
        kernel = np.ones(width) / width
        vs = np.convolve(v, kernel, mode='valid')
        ts = np.convolve(t, kernel, mode='valid')
        dv = np.gradient(vs, ts)
        rows.append(np.column_stack([np.ones_like(vs), run.rho_kg_m3 * vs ** 2]))
        rhs.append(-dv * m_eff_kg)
        surf_of_row.append(np.full(vs.size, lay.surfaces.index(run.surface)))
    cd0, fr0 = 0.6, np.full(len(lay.surfaces), 0.008)
    if rows:
        x = np.vstack(rows)
        y = np.concatenate(rhs)
        si = np.concatenate(surf_of_row)
        design = np.zeros((x.shape[0], len(lay.surfaces) + 1))
        design[np.arange(x.shape[0]), si] = 1.0
        design[:, -1] = x[:, 1]
        coef, *_ = np.linalg.lstsq(design, y, rcond=None)
        cd_try = 2.0 * coef[-1] / area_m2
        if 0.05 < cd_try < 3.0:
            cd0 = cd_try
        fr_try = coef[:-1] / (mass_kg * g_mps2)
        fr0 = np.where((fr_try > 1e-4) & (fr_try < 0.05), fr_try, 0.008)
    theta[0] = cd0
    theta[1:1 + len(lay.surfaces)] = fr0
    for i, (_, v) in enumerate(windows):
        theta[lay.v0_start + i] = float(np.median(v[:5]))
    return theta


def fit_coastdown(runs: list[CoastdownRun], mass_kg: float, rotating_mass_factor: float,
                  frontal_area_m2: float, gravity_mps2: float = 9.81,
                  min_speed_mps: float = DEFAULT_MIN_SPEED_MPS) -> CoastdownResult:
    """Fit C_d (shared) and f_r (per surface) to coastdown runs; see the module docstring.

    Args:
        runs: The runs (checked with :func:`check_run`).
        mass_kg: Test mass m [kg].
        rotating_mass_factor: m_eff / m [-].
        frontal_area_m2: Frontal area A_f [m^2].
        gravity_mps2: g [m/s^2].
        min_speed_mps: Samples below this speed are not fitted [m/s].

    Raises:
        CoastdownError: bad runs, or parameters that the runs cannot determine.
    """
    from scipy import optimize, stats

    if not runs:
        raise CoastdownError('no coastdown runs given')
    for run in runs:
        check_run(run, min_speed_mps)
    lay = _layout(runs)
    m_eff = rotating_mass_factor * mass_kg
    mg = mass_kg * gravity_mps2
    windows = [_fit_window(r, min_speed_mps) for r in runs]
    meas = np.concatenate([v for _, v in windows])
    n_total = meas.size
    if n_total <= lay.n_params + 2:
        raise CoastdownError(f'too few points ({n_total}) for {lay.n_params} parameters')

    def model_speeds(theta: FloatArray) -> list[FloatArray]:
        cd = theta[0]
        out = []
        for i, (run, (t, _)) in enumerate(zip(runs, windows, strict=True)):
            fr = theta[1 + lay.surfaces.index(run.surface)]
            force, wind = _run_offsets(theta, lay, run.surface, run.direction)
            a = (fr * mg + force) / m_eff
            b = 0.5 * run.rho_kg_m3 * cd * frontal_area_m2 / m_eff
            u = coast_speed(t, theta[lay.v0_start + i] + wind, a, b)
            out.append(u - wind)
        return out

    def residuals(theta: FloatArray) -> FloatArray:
        res: FloatArray = np.concatenate(model_speeds(theta)) - meas
        return res

    theta0 = _initial_guess(windows, runs, lay, mass_kg, m_eff, frontal_area_m2, gravity_mps2)
    lo = np.full(lay.n_params, -np.inf)
    hi = np.full(lay.n_params, np.inf)
    lo[0], hi[0] = 1e-3, 5.0
    lo[1:1 + len(lay.surfaces)], hi[1:1 + len(lay.surfaces)] = 1e-5, 0.1
    for s in lay.surfaces:
        n, start = lay.n_offsets[s], lay.offset_start[s]
        lo[start:start + n], hi[start:start + n] = -0.1 * mg, 0.1 * mg
        lo[start + n:start + 2 * n], hi[start + n:start + 2 * n] = -15.0, 15.0
    lo[lay.v0_start:], hi[lay.v0_start:] = 0.0, 100.0
    theta0 = np.clip(theta0, lo + 1e-9 * np.abs(lo), hi - 1e-9 * np.abs(hi))
    sol = optimize.least_squares(residuals, theta0, bounds=(lo, hi), jac='3-point',
                                 x_scale='jac', method='trf', xtol=1e-12, ftol=1e-12,
                                 gtol=1e-12, max_nfev=200)
    theta = sol.x
    res = sol.fun
    jac = np.asarray(sol.jac)
    dof = n_total - lay.n_params
    ssr = float(res @ res)
    s2 = ssr / dof
    # Lag-1 autocorrelation of the residuals within runs.
    num = den = 0.0
    start = 0
    for _, v in windows:
        r = res[start:start + v.size]
        start += v.size
        num += float(r[1:] @ r[:-1])
        den += float(r @ r)
    r1 = num / den if den > 0 else 0.0
    inflation = (1.0 + r1) / (1.0 - r1) if 0.0 < r1 < 1.0 else 1.0
    _, sv, vt = np.linalg.svd(jac, full_matrices=False)
    if sv[-1] <= sv[0] * 1e-12:
        raise CoastdownError('the runs cannot separate rolling resistance, drag and the '
                             'direction offsets (singular fit; add runs with a wider speed '
                             'range or in both directions)')
    cov = (vt.T / sv ** 2) @ vt * s2 * inflation
    tq = float(stats.t.ppf(0.975, dof))

    def est(value: float, var: float) -> Estimate:
        se = math.sqrt(max(var, 0.0))
        return Estimate(float(value), se, (float(value - tq * se), float(value + tq * se)))

    ns = len(lay.surfaces)
    cd_est = est(theta[0], cov[0, 0])
    surf_est = {s: est(theta[1 + i], cov[1 + i, 1 + i]) for i, s in enumerate(lay.surfaces)}
    weights = np.zeros(lay.n_params)
    weights[1:1 + ns] = 1.0 / ns
    pooled = est(float(weights @ theta), float(weights @ cov @ weights))
    fitted = model_speeds(theta)
    rmse = [float(np.sqrt(np.mean((f - v) ** 2)))
            for f, (_, v) in zip(fitted, windows, strict=True)]
    offsets = {s: {lab: dict(zip(('force_n', 'wind_mps'), _run_offsets(theta, lay, s, lab),
                                 strict=True))
                   for lab in lay.labels[s]} for s in lay.surfaces}
    return CoastdownResult(
        drag_coefficient=cd_est, rolling_resistance_pooled=pooled, surfaces=surf_est,
        surface_runs={s: sum(r.surface == s for r in runs) for s in lay.surfaces},
        paired={s: lay.n_offsets[s] > 0 for s in lay.surfaces}, offsets=offsets,
        run_rmse_mps=rmse,
        run_fitted=[(t + r.t_s[0], v, f)
                    for (t, v), f, r in zip(windows, fitted, runs, strict=True)],
        dof=dof, residual_std_mps=math.sqrt(s2), lag1_autocorrelation=r1,
        ci_inflation=inflation, samples=n_total,
        extra={'optimizer_status': int(sol.status), 'optimizer_nfev': int(sol.nfev),
               'parameters': int(lay.n_params), 't_quantile': tq})
