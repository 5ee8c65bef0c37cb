"""Trip series: what the diagnosis sees of a trip, and the residual's statistics.

:func:`build_series` pairs each accepted speed sample with the measured DC power (within
:data:`POWER_PAIRING_S`), the position along the route (the estimator's trapezoid) and the air
density. Diagnosis is offline, so speed and acceleration come from a *centred* least-squares line
over the estimator's derivative window (zero lag) instead of the causal one: the causal filter's
own lag would otherwise look like a ``time_shift`` on every trip. Standstills of at least 2 s
are the stops where doors may open (the only places a passenger mass can change).

The statistics (:func:`noise_std_w`, :func:`autocorrelation_time_s`, :func:`segment_residual`)
are estimated from the data. Everything SI: W, s from the bag's first message, m along the trip.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from busenergy_ros.core.constants import NOISY_STILL_MAX_MPS
from busenergy_ros.core.constants import POWER_PAIRING_S as POWER_PAIRING_S
from busenergy_ros.core.estimator import FilterSettings, accept_speed_samples, rho_at
from busenergy_ros.core.model import STANDSTILL_SPEED_MPS

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

MIN_STOP_S = 2.0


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
        stops: Index ranges ``[i0, i1)`` of the standstills of at least :data:`MIN_STOP_S`.
        tau_s: Autocorrelation time of the declared model's residual [s] (set by the
            selection; sizes the effective sample count of the BIC).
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
    tau_s: float = 0.1

    @property
    def ok(self) -> npt.NDArray[np.bool_]:
        """Samples with a paired measured power."""
        return np.isfinite(self.meas_w)

    @property
    def moving(self) -> npt.NDArray[np.bool_]:
        """Samples above the standstill speed."""
        return self.v_mps >= STANDSTILL_SPEED_MPS

    def subset(self, mask: BoolArray) -> Series:
        """The samples in ``mask`` (stops dropped; for local fits)."""
        return Series(self.t_s[mask], self.v_mps[mask], self.a_mps2[mask], self.s_m[mask],
                      self.rho[mask], self.meas_w[mask], self.dt_s[mask], self.raw_v_mps[mask],
                      self.window_samples, tau_s=self.tau_s)

    def segments(self) -> list[tuple[int, int]]:
        """Stop-to-stop index ranges ``[i0, i1)`` (a segment ends where a standstill ends)."""
        bounds = [0] + [j for _, j in self.stops if 0 < j < len(self.t_s)] + [len(self.t_s)]
        out = []
        for a, b in zip(bounds[:-1], bounds[1:], strict=False):
            if b > a:
                out.append((a, b))
        return out

    def stop_times_s(self) -> list[float]:
        """Times where a stop-to-stop segment begins (the end of each standstill) [s]."""
        return [float(self.t_s[j]) for i0, j in self.stops if 0 < j < len(self.t_s)]

    def standstill_mask(self, settle_s: float = 1.0) -> BoolArray:
        """Samples inside a stop, ``settle_s`` after it began (the power has settled)."""
        out = np.zeros(len(self.t_s), dtype=bool)
        for i0, i1 in self.stops:
            out[i0:i1] = self.t_s[i0:i1] >= self.t_s[i0] + settle_s
        return out & self.ok


def centred_line(t: FloatArray, v: FloatArray, restarted: npt.NDArray[np.bool_],
                  window: int) -> tuple[FloatArray, FloatArray]:
    """Value and slope at each sample of a centred least-squares line (zero lag).

    Args:
        t: Sample times [s].
        v: Values (speed [m/s]).
        restarted: True where a new run starts (after a gap): the line does not cross it.
        window: Samples in the line (the estimator's derivative window).
    """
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
    vc, ac = centred_line(t, v, restarted, settings.window_samples)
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
    # Standstills: runs of at least 2 s of zero raw speed, or of speed noise around zero (the
    # centred line at standstill, the raw speed below NOISY_STILL_MAX_MPS; on SYNTHETIC SUMO
    # trips with sigma 0.05 m/s no run of raw zeros lasted 2 s, so no stop was found and an
    # aux load of +1.6 kW was named `none`; the centred line of 27 samples reads 0.02 +- 0.01
    # m/s there).
    still = (v <= 0.0) | ((vc < STANDSTILL_SPEED_MPS) & (v < NOISY_STILL_MAX_MPS))
    stops: list[tuple[int, int]] = []
    edges = np.flatnonzero(np.diff(np.concatenate(([0], still.astype(np.int8), [0]))))
    for a, b in zip(edges[::2], edges[1::2], strict=False):
        if t[b - 1] - t[a] >= MIN_STOP_S:
            stops.append((int(a), int(b)))
    return Series(t, vc, ac, pos, rho, meas, held, v, settings.window_samples, stops)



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


def _occupied_bins(t_s: FloatArray, t_used: FloatArray, bin_s: float) -> FloatArray:
    """The left edges of ``np.arange(t_s[0], t_s[-1] + bin_s, bin_s)`` (the same floats) that
    the times ``t_used`` can fall in, with their neighbours: at most three per time, whatever
    the trip's duration (one stamp years off the others made the full grid 12.7 GiB).

    Searching these edges puts each time in the bin the full grid would, so the occupied bins
    and their sums are the full grid's.
    """
    t0 = float(t_s[0])
    n = max(math.ceil((float(t_s[-1]) + bin_s - t0) / bin_s), 1)  # np.arange's length
    delta = (t0 + bin_s) - t0  # np.arange fills start + i * (second - first)
    with np.errstate(invalid='ignore'):
        k = np.floor((t_used - t0) / delta)
    k = np.clip(np.concatenate((k - 1.0, k, k + 1.0)), 0, n - 1).astype(np.int64)
    k = np.unique(k)
    edges: FloatArray = t0 + k * delta
    edges[k == 1] = t0 + bin_s  # np.arange's second element is start + step itself
    return edges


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
    edges = _occupied_bins(t_s, t_s[ok], bin_s)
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
        for a, b in zip(cuts[:-1], cuts[1:], strict=False):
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
    for a, b in zip(cuts[:-1], cuts[1:], strict=False):
        mean = float(np.mean(y[a:b]))
        se = sig_b / math.sqrt(b - a)
        out.append({'t_start_s': float(tb[a]), 't_end_s': float(tb[b - 1] + bin_s),
                    'mean_residual_w': mean, 'significant': float(abs(mean) > 3.0 * se)})
    return out


