"""Power fidelity benchmark: energy bias and power RMSE of the estimator from noisy speed.

Run: ``python bench/bench_fidelity.py [--seeds N] [--quick] [--power-windows]
[--restoration]``. Everything here is SYNTHETIC:
trips from the project's generator (``busenergy_ros.synth``) on the city route, with the
*baseline* plant (no undeclared effect beyond the small declared-vs-true differences: C_d, f_r,
loss map +3 %, regen fade, rotating mass), so the declared model is as right as it gets and
what is left is the estimator.

For every trip, three predictions are compared with the same measured ``dc_power`` energy:

- **floor**: the declared model on the plant's *noise-free* speed and true acceleration at the
  speed sample times (declared route grade at the true position, air density from the trip's
  weather, each sample held until the next);
- **streaming**: ``replay --no-adaptation`` (the node's own :class:`LiveEstimator`, sample by
  sample) on the noisy, quantised speed;
- **filter variants** (third table): :func:`predict_trip` (the vectorised twin, equal to the
  streaming estimator to 1e-9) with other filter settings, for the lag/RMSE/bias trade-off.

A second table gives what the speed noise alone costs: each noisy case against the clean
case's prediction of the same trip (the generator drives a seed's trip alike in every case).

A fourth table splits the bias of the default filter on the cases without dropped samples
(:func:`bias_sources`): the declared model at the true speed, acceleration and position at the
prediction's own time (``t_model``, each prediction held as the estimator holds it) against the
same with one input at a time taken from the filter, and the whole filter's difference per band
of the true speed.

A fifth table (:func:`resolution_bound`, the clean trips) asks what the 10 Hz samples can
give at all: the floor with only its acceleration replaced by the slope of the noise-free speed
samples (differentiators down to the centred difference), with each one's noise gain.

With ``--power-windows``, a table of the power RMSE with wider fixed windows and the adaptive
ICI rule (:func:`power_window_study`; tried offline, not the estimator). With
``--restoration``, a last table (:func:`restoration_study`; clean, bundled and sigma 0.05
trips) tries to add the filter's smoothing loss back as a variance through the model, with
two oracles that know the true acceleration (tried and not adopted; README).

Bias = (estimator error - floor error) in percentage points of the measured energy, for the
discharged, regenerated and net energy. Power RMSE is taken at the prediction's own time
(``t_model``) against the measured sample nearest to it, as ``replay`` pairs them. The *noise
floor* is the RMSE of the measured power against the plant's true DC power at the measured
times (sensor noise, sensor lag and the plant's fast torque ripple); the *floor RMSE* is that
of the declared model on the noise-free speed against the measured power, paired the same way.

The last lines are one JSON object per figure (CONTRACT section 6).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from busenergy_ros.core.constants import POWER_PAIRING_S  # noqa: E402
from busenergy_ros.core.estimator import (FilterSettings, filter_kernels,  # noqa: E402
                                          nearest_samples, predict_trip, rho_at)
from busenergy_ros.core.model import STANDSTILL_SPEED_MPS  # noqa: E402
from busenergy_ros.core.replay import run_replay, score  # noqa: E402
from busenergy_ros.core.settings import Settings, load_settings  # noqa: E402
from busenergy_ros.synth.driver import generate_trip  # noqa: E402
from busenergy_ros.synth.plant import PlantConfig  # noqa: E402
from busenergy_ros.synth.route_gen import make_route  # noqa: E402

#: (label, speed noise sigma [m/s], speed quantum [m/s], share of dropped samples)
CASES = (
    ('clean', 0.0, 0.0, 0.0),
    ('bundled', 0.03, 0.01, 0.0),
    ('0.05', 0.05, 0.01, 0.0),
    ('0.10', 0.10, 0.01, 0.0),
    ('0.15', 0.15, 0.01, 0.0),
    ('bundled + 5 % dropped', 0.03, 0.01, 0.05),
    ('clean + 5 % dropped', 0.0, 0.0, 0.05),
    ('bundled, 0.1 km/h quantum', 0.03, 0.1 / 3.6, 0.0),
)
#: Filter variants of the trade-off table: (label, window N, polynomial order, correction).
VARIANTS = (
    ('line N=11 (before)', 11, 1, False),
    ('line N=11 + correction', 11, 1, True),
    ('p=5 N=11 + correction', 11, 5, True),
    ('p=5 N=15 + correction', 15, 5, True),
    ('p=3 N=15 + correction', 15, 3, True),
    ('p=5 N=19 + correction', 19, 5, True),
    ('p=5 N=23 + correction', 23, 5, True),
    ('p=5 N=27, no correction', 27, 5, False),
    ('p=5 N=27 + correction (default)', 27, 5, True),
    ('p=5 N=31, no correction', 31, 5, False),
    ('p=5 N=31 + correction (default until 17 Dec 2026)', 31, 5, True),
    ('p=5 N=41 + correction', 41, 5, True),
)


def drop_samples(trip: Any, share: float, seed: int) -> Any:
    """A copy of the trip with ``share`` of the speed and power samples dropped at random."""
    if share <= 0.0:
        return trip
    rng = np.random.default_rng([seed, 77])
    keep_v = rng.random(len(trip.velocity_t_s)) >= share
    keep_p = rng.random(len(trip.power_t_s)) >= share
    keep_v[0] = keep_p[0] = True
    return dataclasses.replace(trip, velocity_t_s=trip.velocity_t_s[keep_v],
                               velocity_mps=trip.velocity_mps[keep_v],
                               power_t_s=trip.power_t_s[keep_p], power_w=trip.power_w[keep_p])


def trip_rho(trip: Any, t: np.ndarray) -> np.ndarray:
    return rho_at(t, (trip.temperature_t_s, trip.temperature_c),
                  (trip.pressure_t_s, trip.pressure_pa), (trip.humidity_t_s, trip.humidity_rel))


def split_j(power_w: np.ndarray, held_s: np.ndarray) -> tuple[float, float]:
    return (float(np.sum(np.maximum(power_w, 0.0) * held_s)),
            float(np.sum(np.maximum(-power_w, 0.0) * held_s)))


def measured_j(trip: Any, max_gap_s: float) -> tuple[float, float]:
    """Measured energies with the estimator's hold rule (gaps > max_gap_s excluded)."""
    dt = np.diff(trip.power_t_s, prepend=np.nan)
    held = np.where(dt <= max_gap_s, dt, 0.0)
    return split_j(trip.power_w, held)


def floor_prediction(trip: Any, truth: Any, params: Settings, live: Any) -> dict[str, float]:
    """The declared model on the noise-free speed and true acceleration."""
    model, route = live.model, live.route
    t = truth.t_s
    p = model.power_w(truth.speed_mps, truth.accel_mps2,
                      route.grade_at(truth.s_m) if route is not None else 0.0, trip_rho(trip, t))
    held = np.diff(t, prepend=t[0])
    d, r = split_j(p, held)
    return {'d': d, 'r': r, 'rmse_kw': paired_rmse_kw(trip, t, p)}


def paired_rmse_kw(trip: Any, t_s: np.ndarray, power_w: np.ndarray) -> float:
    """RMSE [kW] of predictions at ``t_s`` against the measured power sample nearest in time
    (within POWER_PAIRING_S, as ``replay`` pairs them; interpolating would average the
    measured power's noise and understate the RMSE)."""
    meas = nearest_samples(t_s, trip.power_t_s, trip.power_w, POWER_PAIRING_S)
    ok = np.isfinite(meas)
    return float(np.sqrt(np.mean((meas[ok] - power_w[ok]) ** 2))) / 1e3


def noise_floor_kw(trip: Any, truth: Any) -> float:
    true_p = np.interp(trip.power_t_s, truth.fine['t_s'], truth.fine['dc_power_w'])
    return float(np.sqrt(np.mean((trip.power_w - true_p) ** 2))) / 1e3


def bias_pp(pred_d: float, pred_r: float, floor: dict[str, float],
            meas: tuple[float, float]) -> tuple[float, float, float]:
    md, mr = meas
    return (100.0 * (pred_d - floor['d']) / md, 100.0 * (pred_r - floor['r']) / mr,
            100.0 * ((pred_d - pred_r) - (floor['d'] - floor['r'])) / (md - mr))


def variant_row(trip: Any, params: Settings, live: Any, settings: FilterSettings,
                floor: dict[str, float], meas: tuple[float, float]) -> dict[str, float]:
    t = trip.velocity_t_s
    pred = predict_trip(live.model, t, trip.velocity_mps, trip_rho(trip, t), live.route,
                        settings)
    d, r, n = bias_pp(pred.predicted.discharged_j, pred.predicted.regenerated_j, floor, meas)
    rmse = paired_rmse_kw(trip, pred.t_model_s, pred.power_w)
    lag = float(np.median(pred.t_s - pred.t_model_s))
    return {'d': d, 'r': r, 'n': n, 'rmse_kw': rmse, 'lag_s': lag}


#: Bands of the true speed for the bias split [m/s].
SPEED_BANDS_MPS = ((0.0, 3.0), (3.0, 6.0), (6.0, 10.0), (10.0, 40.0))


def bias_sources(trip: Any, truth: Any, live: Any, settings: FilterSettings,
                 meas: tuple[float, float]) -> dict[str, tuple[float, float]]:
    """Where the default filter's bias comes from (discharged, regenerated) [pp].

    The reference is the declared model on the true speed, acceleration and position at each
    prediction's own time ``t_model`` with the estimator's holds (equal to the floor to a few
    0.001 pp); each entry replaces one input by the filter's, or splits the whole filter's
    difference (variance correction off) by the true speed at ``t_model``.
    """
    model, route = live.model, live.route
    t = trip.velocity_t_s
    rho = trip_rho(trip, t)
    plain = dataclasses.replace(settings, variance_correction=False)
    pred = predict_trip(model, t, trip.velocity_mps, rho, route, plain)
    corrected = predict_trip(model, t, trip.velocity_mps, rho, route, settings)
    tm = pred.t_model_s - settings.power_lag_s
    v_true = np.interp(tm, truth.t_s, truth.speed_mps)
    a_true = np.interp(tm, truth.t_s, truth.accel_mps2)
    grade = (route.grade_at(np.interp(tm, truth.t_s, truth.s_m)) if route is not None
             else np.zeros_like(tm))
    rho_m = np.interp(tm, t, pred.rho_kg_m3)
    ref = model.power_w(v_true, a_true, grade, rho_m)
    held = pred.held_s
    ref_d, ref_r = split_j(ref, held)
    md, mr = meas

    def pp(power_w: np.ndarray, sel: np.ndarray | None = None) -> tuple[float, float]:
        w = held if sel is None else held * sel
        d, r = split_j(power_w, w)
        rd, rr = (ref_d, ref_r) if sel is None else split_j(ref, w)
        return 100.0 * (d - rd) / md, 100.0 * (r - rr) / mr

    out = {'filtered speed only': pp(model.power_w(pred.speed_mps, a_true, grade, rho_m)),
           'filtered acceleration only': pp(model.power_w(v_true, pred.accel_mps2, grade,
                                                          rho_m)),
           'estimated position (grade) only': pp(model.power_w(v_true, a_true, pred.grade,
                                                               rho_m)),
           'whole filter, no correction': pp(pred.power_w)}
    for lo, hi in SPEED_BANDS_MPS:
        sel = ((v_true >= lo) & (v_true < hi)).astype(np.float64)
        out[f'  of which true speed {lo:g}-{hi:g} m/s'] = pp(pred.power_w, sel)
    out['variance correction (its change)'] = (
        100.0 * (corrected.predicted.discharged_j - pred.predicted.discharged_j) / md,
        100.0 * (corrected.predicted.regenerated_j - pred.predicted.regenerated_j) / mr)
    return out


#: Differentiators of the resolution table: (label, window N, polynomial order); N = 3 with
#: order 1 is the centred difference (v[i+1] - v[i-1]) / (t[i+1] - t[i-1]).
DIFFERENTIATORS = (
    ('centred difference (3 samples)', 3, 1),
    ('p=5 N=11', 11, 5),
    ('p=5 N=15', 15, 5),
    ('p=9 N=31', 31, 9),
    ('p=5 N=27 (the default)', 27, 5),
    ('p=5 N=31', 31, 5),
)


def resolution_bound(trip: Any, truth: Any, live: Any, floor: dict[str, float],
                     meas: tuple[float, float]) -> dict[str, tuple[float, float, float, float]]:
    """What the 10 Hz speed samples can give at all: the floor with its acceleration replaced.

    The declared model on the *noise-free* speed at the sample times, with the plant's true
    acceleration replaced by the least-squares slope (centred window of N samples, order p) of
    that same noise-free speed; everything else as the floor. Returns per differentiator the
    bias against the floor (discharged, regenerated, net) [pp] and its noise gain: the
    acceleration's std per m/s of white speed noise at the mean sample step [1/s].
    """
    model, route = live.model, live.route
    t, v = truth.t_s, truth.speed_mps
    grade = route.grade_at(truth.s_m) if route is not None else 0.0
    rho = trip_rho(trip, t)
    held = np.diff(t, prepend=t[0])
    step = float(np.mean(np.diff(t)))
    out = {}
    for label, n, order in DIFFERENTIATORS:
        k = np.arange(n, dtype=np.float64) - 0.5 * (n - 1)
        g = np.linalg.pinv(np.vander(k, order + 1, increasing=True))[1]
        if n == 3:
            accel = np.gradient(v, t)
        else:
            accel = np.convolve(v, g[::-1], mode='same') / step
            half = n // 2  # the ends, where the window does not fit: the centred difference
            ends = np.gradient(v, t)
            accel[:half], accel[-half:] = ends[:half], ends[-half:]
        d, r = split_j(model.power_w(v, accel, grade, rho), held)
        out[label] = (*bias_pp(d, r, floor, meas), float(np.sqrt(np.sum(g * g))) / step)
    return out


#: Window [samples] over which the restoration study averages the lost variance.
RESTORATION_WINDOW = 27


def restoration_study(trip: Any, truth: Any, live: Any, settings: FilterSettings,
                      meas: tuple[float, float]) -> dict[str, tuple[float, float, float]]:
    """Can the smoothing loss be added back as variance? (Tried, not adopted; README.)

    The filter removes the true acceleration's fast content ``r = a_true - a_hat``; if that
    loss were a variance, the energy split could be restored as the noise is removed, with the
    two-point probe through the model at ``sqrt(|delta|)`` and ``delta = var(r) - sigma_a^2``.
    ``var(r)`` is estimated without the speed noise's bias from the product of two
    differentiators with disjoint samples, ``d1 = a(c-1, c+1) - a_hat`` and
    ``d2 = a(c-2, c+2) - a_hat`` (their noise covariance, known from the kernels and the noise
    estimate, subtracted), averaged over :data:`RESTORATION_WINDOW` samples, trailing (causal)
    or centred. Two oracles bound what any such estimate can do: the true local variance of
    ``r`` (centred window) and each sample's own ``|r|``. Bias [pp] against the declared model
    at the true inputs at ``t_model`` (as :func:`bias_sources`); the last entry is the
    regenerated energy the filter loses within 1.5 s of braking spans (true power < 0 while
    moving) shorter than 1 s.
    """
    model, route = live.model, live.route
    t = trip.velocity_t_s
    pred = predict_trip(model, t, trip.velocity_mps, trip_rho(trip, t), route, settings)
    tm = pred.t_model_s - settings.power_lag_s
    v_true = np.interp(tm, truth.t_s, truth.speed_mps)
    a_true = np.interp(tm, truth.t_s, truth.accel_mps2)
    grade = (route.grade_at(np.interp(tm, truth.t_s, truth.s_m)) if route is not None
             else np.zeros_like(tm))
    v_hat, a_hat, rho, held = pred.speed_mps, pred.accel_mps2, pred.rho_kg_m3, pred.held_s
    ref = model.power_w(v_true, a_true, grade, rho)
    ref_d, ref_r = split_j(ref, held)
    md, mr = meas

    def bias(d: float, r: float) -> tuple[float, float, float]:
        return (100.0 * (d - ref_d) / md, 100.0 * (r - ref_r) / mr,
                100.0 * ((d - r) - (ref_d - ref_r)) / (md - mr))

    n, window, m = len(tm), settings.filter_window_samples, RESTORATION_WINDOW
    c = (window - 1) // 2
    g_h = np.array(filter_kernels(window, settings.polynomial_order)[window - 1].slope)
    g_1, g_2 = np.zeros(window), np.zeros(window)
    g_1[[c - 1, c + 1]] = -0.5, 0.5
    g_2[[c - 2, c + 2]] = -0.25, 0.25
    v = np.maximum(trip.velocity_mps[pred.accepted], 0.0)
    vw = np.lib.stride_tricks.sliding_window_view(v, window)
    tw = np.lib.stride_tricks.sliding_window_view(pred.t_s, window)
    prod = np.zeros(n)  # d1 * d2 on full windows (row i: newest sample i)
    prod[window - 1:] = (((vw @ g_1) / (tw @ g_1) - a_hat[window - 1:])
                         * ((vw @ g_2) / (tw @ g_2) - a_hat[window - 1:]))
    step = np.ones(n)
    step[window - 1:] = tw @ g_h
    noise_var = pred.speed_noise_mps ** 2 / step ** 2
    sigma_a2 = noise_var * float(g_h @ g_h)
    cov_noise = noise_var * float((g_1 - g_h) @ (g_2 - g_h))
    trailing = np.zeros(n)
    cs = np.cumsum(np.r_[0.0, prod])
    trailing[m:] = (cs[m + 1:] - cs[1:n - m + 1]) / m
    valid = ((pred.position_in_segment >= window - 1 + m) & (v_hat >= STANDSTILL_SPEED_MPS)
             & (np.arange(n) % 2 == 0))
    sign = np.where(np.arange(n) % 4 == 0, 1.0, -1.0)
    pos, neg = np.maximum(pred.power_w, 0.0), np.maximum(-pred.power_w, 0.0)

    def restored(delta: np.ndarray) -> tuple[float, float]:
        """Energy with the two-point change of variance ``delta`` on every second sample."""
        probe = model.power_w(v_hat, a_hat + sign * np.sqrt(np.abs(delta)), grade, rho)
        w = 2.0 * np.sign(delta) * valid
        d = pos + w * (np.maximum(probe, 0.0) - pos)
        r = neg + w * (np.maximum(-probe, 0.0) - neg)
        return float(np.sum(d * held)), float(np.sum(r * held))

    kernel = np.ones(m) / m
    resid = a_true - a_hat
    out = {'filter as is (variance correction)':
           bias(pred.predicted.discharged_j, pred.predicted.regenerated_j),
           'restored, var(r) from d1 d2, trailing': restored(trailing - cov_noise - sigma_a2),
           'restored, var(r) from d1 d2, centred (not causal)':
           restored(np.roll(trailing, -(m // 2)) - cov_noise - sigma_a2),
           'oracle: true local var(r), centred':
           restored(np.convolve(resid * resid, kernel, mode='same') - sigma_a2)}
    for key in list(out)[1:]:
        out[key] = bias(*out[key])
    plus = model.power_w(v_hat, a_hat + np.abs(resid), grade, rho)
    minus = model.power_w(v_hat, a_hat - np.abs(resid), grade, rho)
    (dp, rp), (dm, rm) = split_j(plus, held), split_j(minus, held)
    out["oracle: each sample's own |r|, +- (no noise term)"] = bias(0.5 * (dp + dm),
                                                                     0.5 * (rp + rm))
    braking = (ref < 0.0) & (v_true > 0.5)
    edges = np.flatnonzero(np.diff(np.r_[0, braking.astype(np.int8), 0]))
    near = np.zeros(n)
    for s0, e0 in zip(edges[::2], edges[1::2], strict=True):
        if tm[e0 - 1] - tm[s0] < 1.0:
            near[max(s0 - 15, 0):e0 + 15] = 1.0
    lost = split_j(pred.power_w, held * near)[1] - split_j(ref, held * near)[1]
    out['regenerated lost near braking spans < 1 s'] = (float('nan'), 100.0 * lost / mr,
                                                         float('nan'))
    return out


#: Windows of the power-window study's ICI rule (odd, order 5; the largest sets the common
#: centre), its confidence multipliers, and the fixed (window, order) pairs beside it.
POWER_WINDOWS = (11, 15, 19, 27, 35, 43, 51)
ICI_GAMMAS = (2.0, 3.0)
POWER_STUDY_FIXED = ((27, 5), (27, 3), (27, 1), (35, 5), (43, 5), (51, 5))


def power_window_study(trip: Any, live: Any, rho: np.ndarray, settings: FilterSettings
                       ) -> dict[str, float]:
    """Power RMSE [kW] of the published power with wider or adaptive acceleration windows.

    Not what the estimator does (tried offline, README): every window is centred at one
    instant, ``(max(POWER_WINDOWS) - 1) / 2`` samples before the newest, with the filter's own
    speed, grade and air density there (the default filter's ``predict_trip`` row of that
    centre); the acceleration is the slope of a fixed window and order
    (:data:`POWER_STUDY_FIXED`; a lower order over the default's 27 samples keeps its lag), or
    the ICI rule over order-5 windows
    (intersection of confidence intervals, Katkovnik): going from the shortest window up, the
    largest window whose interval ``a_N +- gamma * sigma_a(N)`` (the filter's noise estimate)
    still meets every shorter one's. Paired with the nearest measured sample at the centre's
    ``t_model``, as ``replay`` pairs. Also the mean window the ICI rule picks. (The estimator's
    own published power, whose slope order is chosen from the data among the 27-sample ones,
    is the main table's power RMSE.)
    """
    base = predict_trip(live.model, trip.velocity_t_s, trip.velocity_mps, rho, live.route,
                        settings)
    t = base.t_s
    v = np.maximum(trip.velocity_mps[base.accepted], 0.0)
    wmax = max(POWER_WINDOWS)
    half = (wmax - 1) // 2
    rows = np.arange(wmax - 1, len(t))
    # The default filter's row whose window centre is the same sample (full windows, one
    # segment: the study runs on trips without gaps).
    centre = rows - (half - (settings.filter_window_samples - 1) // 2)
    vw = np.lib.stride_tricks.sliding_window_view(v, wmax)
    tw = np.lib.stride_tricks.sliding_window_view(t, wmax)
    sigma_v = base.speed_noise_mps[centre]
    est, std = {}, {}
    for window, order in {*((w, 5) for w in POWER_WINDOWS), *POWER_STUDY_FIXED}:
        g = np.zeros(wmax)
        k = (window - 1) // 2
        g[half - k:half + k + 1] = filter_kernels(window, order)[window - 1].slope
        step = tw @ g
        est[window, order] = (vw @ g) / step
        std[window, order] = sigma_v * float(np.sqrt(g @ g)) / step
    speed, grade = base.speed_mps[centre], base.grade[centre]
    rho_c, t_model = base.rho_kg_m3[centre], base.t_model_s[centre]

    def rmse(accel: np.ndarray) -> float:
        return paired_rmse_kw(trip, t_model, live.model.power_w(speed, accel, grade, rho_c))

    out = {f'N={w} p={p}': rmse(est[w, p]) for w, p in POWER_STUDY_FIXED}
    for gamma in ICI_GAMMAS:
        lo = np.full(len(rows), -np.inf)
        hi = np.full(len(rows), np.inf)
        alive = np.ones(len(rows), dtype=bool)
        chosen = np.zeros(len(rows), dtype=np.intp)
        for j, window in enumerate(POWER_WINDOWS):
            np.maximum(lo, est[window, 5] - gamma * std[window, 5], out=lo)
            np.minimum(hi, est[window, 5] + gamma * std[window, 5], out=hi)
            alive &= lo <= hi
            chosen[alive] = j
        accel = np.choose(chosen, [est[w, 5] for w in POWER_WINDOWS])
        out[f'ICI gamma={gamma:g}'] = rmse(accel)
        out[f'ICI gamma={gamma:g}: mean N'] = float(np.mean(np.array(POWER_WINDOWS)[chosen]))
    return out


def power_window_table(title: str, studies: dict[str, list[dict[str, float]]]) -> None:
    """Print :func:`power_window_study`'s results, mean over the trips of each case."""
    keys = [k for k in next(iter(studies.values()))[0] if not k.endswith('mean N')]
    table_head(title, 'case | ' + ' | '.join(keys) + ' | ICI mean N (' +
               ', '.join(f'gamma={g:g}' for g in ICI_GAMMAS) + ')')
    for case, sel in studies.items():
        cells = [f'{np.mean([x[k] for x in sel]):.2f}' for k in keys]
        picked = ' / '.join(f"{np.mean([x[f'ICI gamma={g:g}: mean N'] for x in sel]):.0f}"
                            for g in ICI_GAMMAS)
        print(f'| {case} | ' + ' | '.join(cells) + f' | {picked} |')


def table_head(title: str, header: str) -> None:
    """Print a markdown table's title, header row and separator (``header``: cells by ``|``)."""
    print()
    print(f'## {title}')
    print()
    print(f'| {header} |')
    print('|' + '---|' * (header.count('|') + 1))


def mean_worst(vals: np.ndarray) -> str:
    """``mean (worst trip)``: the mean and the value largest in magnitude."""
    return f'{vals.mean():+.2f} ({vals[np.argmax(np.abs(vals))]:+.2f})'


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--seeds', type=int, default=3, help='trips per case (default 3)')
    parser.add_argument('--quick', action='store_true', help='2 seeds, fewer cases')
    parser.add_argument('--power-windows', action='store_true',
                        help='add the power RMSE of wider and adaptive (ICI) windows (tried '
                             'offline, not the estimator)')
    parser.add_argument('--restoration', action='store_true',
                        help='add the smoothing-loss restoration study (tried, not adopted)')
    args = parser.parse_args(argv)
    seeds = list(range(501, 501 + (2 if args.quick else args.seeds)))
    cases = CASES[:3] + CASES[5:6] if args.quick else CASES
    params = load_settings(ROOT / 'config' / 'estimator.yaml')
    base_settings = FilterSettings.from_settings(params.estimator)
    route_truth = make_route('city')
    t_start = time.perf_counter()
    rows: list[dict[str, Any]] = []
    variants: dict[tuple[str, str], list[dict[str, float]]] = {}
    sources: dict[str, list[dict[str, tuple[float, float]]]] = {}
    resolution: list[dict[str, tuple[float, float, float, float]]] = []
    restoration: dict[str, list[dict[str, tuple[float, float, float]]]] = {}
    power_windows: dict[str, list[dict[str, float]]] = {}
    for label, sigma, quantum, dropped in cases:
        for seed in seeds:
            plant = PlantConfig.baseline(speed_noise_mps=sigma, speed_quantum_mps=quantum)
            trip, truth = generate_trip(route_truth, plant, seed=seed)
            trip = drop_samples(trip, dropped, seed)
            result = run_replay(trip, params, adaptation=False)
            report = score(result, 'synthetic')
            live = result.live
            meas = measured_j(trip, base_settings.max_gap_s)
            floor = floor_prediction(trip, truth, params, live)
            est = live.estimator
            d, r, n = bias_pp(est.predicted.discharged_j, est.predicted.regenerated_j, floor,
                              meas)
            rows.append({'case': label, 'seed': seed, 'd': d, 'r': r, 'n': n,
                         'rmse_kw': report['power']['rmse_kw'], 'floor_rmse_kw': floor['rmse_kw'],
                         'noise_floor_kw': noise_floor_kw(trip, truth),
                         'noise_est_mps': est.speed_noise_std_mps,
                         'noise_true_mps': float(np.sqrt(sigma ** 2 + quantum ** 2 / 12.0)),
                         'floor_err_d_pct': 100.0 * (floor['d'] - meas[0]) / meas[0],
                         'floor_err_r_pct': 100.0 * (floor['r'] - meas[1]) / meas[1]})
            if dropped == 0.0 and quantum <= 0.01:
                sources.setdefault(label, []).append(
                    bias_sources(trip, truth, live, base_settings, meas))
            if args.power_windows and dropped == 0.0 and quantum <= 0.01:
                power_windows.setdefault(label, []).append(
                    power_window_study(trip, live, trip_rho(trip, trip.velocity_t_s),
                                       base_settings))
            if args.restoration and label in ('clean', 'bundled', '0.05'):
                restoration.setdefault(label, []).append(
                    restoration_study(trip, truth, live, base_settings, meas))
            if label == 'clean':
                resolution.append(resolution_bound(trip, truth, live, floor, meas))
            if label in ('bundled', '0.05'):
                for vlabel, window, order, corr in VARIANTS:
                    settings = dataclasses.replace(base_settings, filter_window_samples=window,
                                                   polynomial_order=order,
                                                   variance_correction=corr)
                    variants.setdefault((vlabel, label), []).append(
                        variant_row(trip, params, live, settings, floor, meas))
            print(f'# {label:26s} seed {seed}: bias {d:+.2f} / {r:+.2f} / {n:+.2f} pp, '
                  f'RMSE {report["power"]["rmse_kw"]:.2f} kW', file=sys.stderr, flush=True)

    print('## Streaming estimator (replay --no-adaptation) vs the declared model on the '
          'noise-free speed (SYNTHETIC baseline trips, city route)')
    print(f'{len(seeds)} trips per case; bias = estimator error - floor error [pp], '
          'mean (worst trip)')
    print()
    print('| speed noise case | discharged | regenerated | net | power RMSE [kW] | '
          'floor RMSE [kW] | noise floor [kW] | noise est. / true [m/s] |')
    print('|---|---|---|---|---|---|---|---|')
    summary: dict[str, dict[str, float]] = {}
    for label, *_ in cases:
        sel = [x for x in rows if x['case'] == label]
        cells = []
        for key in ('d', 'r', 'n'):
            cells.append(mean_worst(np.array([x[key] for x in sel])))
        mean = {k: float(np.mean([x[k] for x in sel])) for k in sel[0] if k not in ('case',)}
        worst_abs = max(abs(x[k]) for x in sel for k in ('d', 'r', 'n'))
        summary[label] = {**mean, 'worst_abs_pp': worst_abs}
        print(f"| {label} | {' | '.join(cells)} | {mean['rmse_kw']:.2f} | "
              f"{mean['floor_rmse_kw']:.2f} | {mean['noise_floor_kw']:.2f} | "
              f"{mean['noise_est_mps']:.3f} / {mean['noise_true_mps']:.3f} |")
    # The same trip (seed) is driven alike in every case; only its speed noise, quantum and
    # dropped samples differ. Against the clean case's prediction of that trip, the bias is
    # what the speed noise costs, apart from the filter's smoothing on perfect samples.
    clean = {x['seed']: x for x in rows if x['case'] == 'clean'}
    noise_cost: dict[str, float] = {}
    if clean:
        table_head('What the speed noise costs: bias against the same estimator on the same '
                   "trip's noise-free speed (the clean row) [pp], mean (worst trip)",
                   'speed noise case | discharged | regenerated | net')
        for label, *_ in cases:
            sel = [x for x in rows if x['case'] == label and x['seed'] in clean]
            if label == 'clean' or not sel:
                continue
            cells = [mean_worst(np.array([x[k] - clean[x['seed']][k] for x in sel]))
                     for k in ('d', 'r', 'n')]
            noise_cost[label] = max(abs(x[k] - clean[x['seed']][k]) for x in sel
                                    for k in ('d', 'r', 'n'))
            print(f"| {label} | {' | '.join(cells)} |")
    table_head('Filter variants: lag vs power RMSE vs energy bias (predict_trip, same trips)',
               'filter | lag [s] | bundled noise: bias d / r / n [pp] | RMSE [kW] | '
               'σ 0.05 m/s: bias d / r / n [pp] | RMSE [kW]')
    for vlabel, *_ in VARIANTS:
        cells = []
        lag = 0.0
        for case in ('bundled', '0.05'):
            sel = variants.get((vlabel, case), [])
            if not sel:
                cells += ['—', '—']
                continue
            m = {k: float(np.mean([x[k] for x in sel])) for k in sel[0]}
            lag = m['lag_s']
            cells += [f"{m['d']:+.2f} / {m['r']:+.2f} / {m['n']:+.2f}", f"{m['rmse_kw']:.2f}"]
        print(f'| {vlabel} | {lag:.2f} | ' + ' | '.join(cells) + ' |')
    labels = [lab for lab, *_ in cases if lab in sources]
    table_head('Where the bias comes from (default filter; declared model at the true inputs at '
               't_model = reference) [pp], discharged / regenerated, mean of the trips',
               'source | ' + ' | '.join(labels))
    for key in sources[labels[0]][0]:
        cells = []
        for lab in labels:
            d = float(np.mean([x[key][0] for x in sources[lab]]))
            r = float(np.mean([x[key][1] for x in sources[lab]]))
            cells.append(f'{d:+.2f} / {r:+.2f}')
        print(f'| {key} | ' + ' | '.join(cells) + ' |')
    table_head('What the 10 Hz speed can give: the floor with its acceleration taken from the '
               'noise-free speed samples [pp], mean (worst trip)',
               'differentiator | discharged | regenerated | net | noise gain [1/s] | '
               'σ_a at σ_v 0.03 / 0.05 m/s [m/s²]')
    for dlabel, *_ in DIFFERENTIATORS:
        cells = []
        for j in range(3):
            cells.append(mean_worst(np.array([x[dlabel][j] for x in resolution])))
        gain = resolution[0][dlabel][3]
        print(f"| {dlabel} | {' | '.join(cells)} | {gain:.2f} | "
              f"{0.03 * gain:.3f} / {0.05 * gain:.3f} |")
    if power_windows:
        power_window_table('Power RMSE [kW] with wider or adaptive acceleration windows, all '
                           f'centred {(max(POWER_WINDOWS) - 1) // 2} samples back (tried '
                           'offline, not the estimator)', power_windows)
    if restoration:
        labels = list(restoration)
        table_head('The smoothing loss restored as a variance (tried, not adopted; default '
                   'filter; declared model at the true inputs at t_model = reference) [pp], '
                   'discharged / regenerated / net, mean of the trips',
                   'restoration | ' + ' | '.join(labels))
        for key in restoration[labels[0]][0]:
            cells = []
            for lab in labels:
                m = np.mean([x[key] for x in restoration[lab]], axis=0)
                cells.append(' / '.join('—' if np.isnan(x) else f'{x:+.2f}' for x in m))
            print(f'| {key} | ' + ' | '.join(cells) + ' |')
    print(f'\n# {len(rows)} trips in {time.perf_counter() - t_start:.0f} s')
    figures = [
        ('fidelity_bias_worst_abs_bundled_noise', summary['bundled']['worst_abs_pp'], 'pp'),
        ('fidelity_bias_worst_abs_noise_0.05', summary['0.05']['worst_abs_pp'], 'pp'),
        ('fidelity_power_rmse_bundled_noise', summary['bundled']['rmse_kw'], 'kW'),
        ('fidelity_floor_rmse_bundled_noise', summary['bundled']['floor_rmse_kw'], 'kW'),
        ('fidelity_power_noise_floor', summary['bundled']['noise_floor_kw'], 'kW'),
        ('fidelity_noise_cost_worst_abs_bundled_noise',
         noise_cost.get('bundled', float('nan')), 'pp'),
        ('fidelity_noise_cost_worst_abs_noise_0.05', noise_cost.get('0.05', float('nan')), 'pp'),
        ('fidelity_resolution_bound_regen_centred_difference',
         float(np.mean([x[DIFFERENTIATORS[0][0]][1] for x in resolution])), 'pp'),
    ]
    for name, value, unit in figures:
        print(json.dumps({'name': name, 'value': float(f'{value:.4g}'), 'unit': unit}))
    return 0


if __name__ == '__main__':
    sys.exit(main())
