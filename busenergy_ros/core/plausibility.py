"""Is the measured DC power what the CONTRACT says it is? Sign, unit and time checks.

A wiring or logger configuration error does not make a bag unreadable: a DC power logged with
regeneration positive, in kW instead of W, or stamped a second late is read, compared and
reported like any other -- on the bundled SYNTHETIC trip as a net error of −208 % (sign),
+107 756 % (kW), or an RMSE of 37 kW instead of 11.6 (1 s late), each without a word of why.
The checks here compare the measured power with the physics prediction, which knows neither
sensor's convention, and name the likely cause:

- :func:`energy_checks`: from the energies on the common basis (also what the node has, at no
  per-message cost): the measured split *crossed* (measured discharged against predicted
  regenerated and vice versa) fits much better than the direct one -> the sign is inverted;
  the measured energy is a power of 1000 off the predicted -> a unit prefix (kW, MW, mW).
- :func:`speed_unit` (offline): when the energy is off by 2.5x or more and no unit prefix of
  the power explains it, the prediction with the speed read as km/h or mph: a match names the
  velocity's unit instead, and the power's prefix too when it is a power of 1000 off as well.
- :func:`lag_check` (offline, ``replay``): the shift of the measured power against the
  prediction that minimises the RMSE, from a coarse then a fine grid; when it is at least
  :data:`MIN_LAG_S` and lowers the RMSE by :data:`MIN_LAG_GAIN`, the note names
  ``estimator.power_lag_s`` (``diagnose`` learns it as ``time_shift`` too).

- :func:`speed_sign_inverted` and :func:`standstill_regen` (the speed sensor): a velocity
  that is negative on a large share of its samples (logged with the sign inverted; every such
  sample is rejected, so the trip reads as standing), and a measured power that *regenerates*
  while the speed reads standstill, which a standing bus cannot do (a speed sensor stuck at 0
  or dropping out while the bus drives). Without them a stuck speed gave a net error of
  −100 % and an inverted one the same, without a word.

A model that is wrong by tens of percent (a real effect: ``diagnose``'s job) passes: the sign
check needs the crossed split to fit at least :data:`SIGN_MARGIN` times better than the direct
one, the unit check a factor of :data:`UNIT_FACTOR` or more.
"""
from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import numpy.typing as npt

from busenergy_ros.core.constants import (NOISE_MAX_DT_RATIO, NOISE_MIN_SPEED_MPS,
                                          THIRD_DIFF_VARIANCE)
from busenergy_ros.core.model import STANDSTILL_SPEED_MPS

FloatArray = npt.NDArray[np.float64]

#: Least predicted and measured energy in each direction for the energy checks [J] (0.1 kWh).
MIN_ENERGY_J = 3.6e5
#: The crossed split must fit this many times better (sum of |log ratio|) than the direct one.
SIGN_MARGIN = 3.0
#: The direct split is off by at least this factor in one direction before a sign is doubted.
SIGN_MIN_OFF = 1.5
#: Measured / predicted energy beyond this factor (either way) is a unit error, not physics.
UNIT_FACTOR = 5.0
#: A measured regeneration below this share of the predicted one counts as none.
NO_REGEN_SHARE = 0.02
#: Logged as a magnitude: the measured discharged energy within this factor of the predicted
#: discharged + regenerated, and at least MAGNITUDE_MIN_OFF off the predicted discharged alone.
MAGNITUDE_MATCH = 1.08
MAGNITUDE_MIN_OFF = 1.2
#: Clipped at 0: at least this share of the measured samples exactly 0 (a sensor's noise
#: makes exact zeros rare; a bus whose regeneration is off draws its aux load while braking).
ZERO_SHARE = 0.05
#: Shortest lag worth a note [s], and the RMSE share it must save.
MIN_LAG_S = 0.3
MIN_LAG_GAIN = 0.2
#: Lags searched [s]: whole seconds over +-MAX_LAG_S on a 1 Hz grid, then a COARSE_STEP_S grid
#: over +-1 s around the best, then two parabola steps, rounded to FINE_STEP_S.
MAX_LAG_S = 60
COARSE_STEP_S = 0.25
FINE_STEP_S = 0.02
#: Predictions used by the quarter-second search and by the refinement (every k-th, for speed).
COARSE_POINTS = 2000
FINE_POINTS = 8000
#: A lag counts on the 1 Hz grid only where at least this share of the grid is paired.
MIN_OVERLAP = 0.5
#: Lags per block of the 1 Hz search (its memory: grid points x this).
LAG_CHUNK = 16
#: Longest gap between predictions the 1 Hz grid bridges [s]. A longer one (a logger pause, a
#: stamp years off the others) holds no prediction to compare, and a grid over it would cost
#: memory by the trip's duration instead of its samples (hypothesis: one velocity stamp
#: 1.7e9 s early asked the grid for 1.7e9 points, 12.7 GiB, and 16 times that for the lags).
MAX_GRID_GAP_S = 10.0
#: Largest lag ``estimator.power_lag_s`` takes [s] (its range in core.params).
MAX_POWER_LAG_S = 5.0

#: A scale counts as a unit prefix within this factor of a power of 1000 (the model's own error
#: and the physics the model lacks stay well inside it).
PREFIX_TOLERANCE = 2.0
_PREFIX = {3: 'kW', 6: 'MW', 9: 'GW', -3: 'mW', -6: 'uW'}
#: W per unit of each prefix (a value logged in kW is this many times too small).
_PREFIX_FACTOR = {name: 10.0 ** k for k, name in _PREFIX.items()}


@dataclass(frozen=True)
class EnergyCheck:
    """Sign and unit of the measured power from the energy split.

    Attributes:
        scale: Measured / predicted total (discharged + regenerated) energy [-].
        sign_inverted: The crossed split fits the prediction much better than the direct one.
        unit_hint: ``'kW'`` etc. when ``scale`` is a power of 1000 off, else None.
        problems: One clause per finding (empty: plausible).
        regen_missing: The measured power never regenerates where the prediction does, and
            the logger shows in it: ``'magnitude'`` (logged as ``|P|``: its discharged
            energy is the predicted discharged plus regenerated) or ``'clipped'`` (negative
            values logged as exactly 0); None otherwise. A bus whose regeneration is really
            off (a full battery) shows neither: its braking power is the aux load, with noise.
    """

    scale: float
    sign_inverted: bool
    unit_hint: str | None
    problems: tuple[str, ...]
    regen_missing: str | None = None

    @property
    def logger_fault(self) -> bool:
        """Sign, unit or a missing regeneration: the power is not what the CONTRACT says."""
        return self.sign_inverted or self.unit_error or self.regen_missing is not None

    @property
    def unit_error(self) -> bool:
        """The measured energy is :data:`UNIT_FACTOR` or more off the predicted."""
        return off_by_unit(self.scale)


def off_by_unit(scale: float) -> bool:
    """Measured / predicted energy ``scale`` is :data:`UNIT_FACTOR` or more off (either way):
    a unit or scale error, not physics."""
    return not 1.0 / UNIT_FACTOR <= scale <= UNIT_FACTOR


def unit_prefix(scale: float) -> str | None:
    """``'kW'`` etc. when ``scale`` (measured / predicted) lies within a factor of
    :data:`PREFIX_TOLERANCE` of a power of 1000 (a value logged in that unit instead of W),
    else None."""
    if not (scale > 0.0 and math.isfinite(scale)):
        return None
    exponent = math.log10(1.0 / scale)
    k = 3 * round(exponent / 3)
    if abs(exponent - k) > math.log10(PREFIX_TOLERANCE):
        return None
    return _PREFIX.get(k)


def energy_checks(pred_discharged_j: float, pred_regenerated_j: float,
                  meas_discharged_j: float, meas_regenerated_j: float,
                  zero_share: float = 0.0) -> EnergyCheck | None:
    """Sign and unit checks from the energies on one basis; None while the predicted energy is
    below :data:`MIN_ENERGY_J` in either direction (too little to tell). The sign is judged
    only once the measured energies are as large too. A measured power that never regenerates
    (under :data:`NO_REGEN_SHARE` of the predicted regeneration) is a logger fault when its
    discharged energy matches the predicted discharged *plus* regenerated one (within
    :data:`MAGNITUDE_MATCH`, at least :data:`MAGNITUDE_MIN_OFF` off the discharged alone and
    :data:`SIGN_MARGIN` times closer: logged as a magnitude), or when ``zero_share`` -- the
    share of the measured samples that are exactly 0 -- is :data:`ZERO_SHARE` or more
    (negative values clipped to 0)."""
    pd, pr, md, mr = (float(x) for x in (pred_discharged_j, pred_regenerated_j,
                                          meas_discharged_j, meas_regenerated_j))
    if not (pd >= MIN_ENERGY_J and pr >= MIN_ENERGY_J and math.isfinite(md + mr)):
        return None
    scale = (md + mr) / (pd + pr)
    problems: list[str] = []
    hint = None
    if off_by_unit(scale):
        hint = unit_prefix(scale)
        problems.append(f'measured dc_power energy is {scale:.3g} times the predicted'
                        + (f': logged in {hint} instead of W?' if hint else
                           ': a unit or scale error?'))
    if not problems and md >= MIN_ENERGY_J and mr <= NO_REGEN_SHARE * pr:
        direct = abs(math.log(md / pd))
        folded = abs(math.log(md / (pd + pr)))
        if (folded < math.log(MAGNITUDE_MATCH) and direct > math.log(MAGNITUDE_MIN_OFF)
                and folded * SIGN_MARGIN < direct):
            problems.append('measured dc_power never regenerates and its discharged energy '
                            'matches the predicted discharged plus regenerated '
                            f'({md / (pd + pr):.3f} times): logged as a magnitude? (CONTRACT: '
                            'W, negative while regenerating)')
            return EnergyCheck(scale, False, hint, tuple(problems), 'magnitude')
        if zero_share >= ZERO_SHARE:
            problems.append(f'measured dc_power is exactly 0 on {100.0 * zero_share:.0f} % of '
                            f'its samples and never negative while the prediction regenerates '
                            f'{pr / 3.6e6:.2f} kWh: negative values clipped to 0 by the logger? '
                            '(CONTRACT: W, negative while regenerating)')
            return EnergyCheck(scale, False, hint, tuple(problems), 'clipped')
    if min(md, mr) <= 0.0 or min(md, mr) < MIN_ENERGY_J * (scale if problems else 1.0):
        return EnergyCheck(scale, False, hint, tuple(problems))
    k = scale if problems else 1.0  # judge the sign on the split rescaled to the prediction's
    direct = abs(math.log(md / (k * pd))) + abs(math.log(mr / (k * pr)))
    crossed = abs(math.log(md / (k * pr))) + abs(math.log(mr / (k * pd)))
    inverted = (direct > math.log(SIGN_MIN_OFF) and crossed * SIGN_MARGIN < direct)
    if inverted:
        problems.append('measured dc_power looks sign-inverted: its discharged energy matches '
                        'the predicted regenerated one and vice versa (CONTRACT: W, positive '
                        'while discharging)')
    return EnergyCheck(scale, inverted, hint, tuple(problems))


class EnergySplit(Protocol):
    """Discharged and regenerated energy [J] (the estimator's ``EnergyTotals``)."""

    discharged_j: float
    regenerated_j: float


def split_checks(predicted: EnergySplit, measured: EnergySplit,
                 zero_share: float = 0.0) -> EnergyCheck | None:
    """:func:`energy_checks` of a predicted and a measured split on one basis (e.g. the
    estimator's ``compared_predicted`` and ``compared_measured``)."""
    return energy_checks(predicted.discharged_j, predicted.regenerated_j,
                         measured.discharged_j, measured.regenerated_j, zero_share)


#: Speeds logged in another unit than m/s: (unit, value in that unit per m/s).
SPEED_UNITS: tuple[tuple[str, float], ...] = (('km/h', 3.6), ('mph', 1.0 / 0.44704))
#: The speed's unit is questioned when the energy scale is off by this factor or more.
SPEED_CHECK_FACTOR = 2.5
#: Read in the other unit, the energy scale must come this close to 1 (either way). On the
#: bundled SYNTHETIC trips the right unit gives 0.985-1.017, the nearest wrong factors (a speed
#: doubled read as mph, tripled or quadrupled read as km/h) 1.20, 1.41 and 0.81.
SPEED_MATCH = 1.12


def covered_by_power(t_s: FloatArray, power_t_s: FloatArray, max_gap_s: float
                     ) -> npt.NDArray[np.bool_]:
    """Which times ``t_s`` lie inside the measured power's span and not in one of its gaps
    (an interval between power samples longer than ``max_gap_s``): the basis on which the
    two energies can be compared."""
    t = np.asarray(t_s, dtype=np.float64)
    tp = np.asarray(power_t_s, dtype=np.float64)
    if len(tp) < 2:
        return np.zeros(t.shape, dtype=bool)
    k = np.searchsorted(tp, t, side='right')
    inside = (k > 0) & (k < len(tp))
    kk = np.clip(k, 1, len(tp) - 1)
    return inside & ((tp[kk] - tp[kk - 1]) <= max_gap_s)


def speed_unit_scale(power_w: Callable[[FloatArray, FloatArray], FloatArray],
                     t_s: FloatArray, speed_mps: FloatArray, accel_mps2: FloatArray,
                     per_mps: float, max_gap_s: float, power_t_s: FloatArray,
                     meas_discharged_j: float, meas_regenerated_j: float) -> float | None:
    """Measured / predicted energy if the speed had been logged in a unit with ``per_mps``
    units per m/s (km/h: 3.6): the predictions' speed and acceleration divided by it
    (``power_w(speed, accel)``: the declared model at the samples' grade and air density),
    each held to the next prediction, on the time the measured power covers (gaps over
    ``max_gap_s`` in either stream left out, as the common basis does). None without two
    predictions or any predicted energy."""
    t = np.asarray(t_s, dtype=np.float64)
    if len(t) < 2:
        return None
    p = power_w(np.asarray(speed_mps) / per_mps, np.asarray(accel_mps2) / per_mps)
    dt = np.diff(t, append=t[-1])
    dt[(dt > max_gap_s) | ~covered_by_power(t, power_t_s, max_gap_s)] = 0.0
    total = float(np.sum(np.abs(p) * dt))
    if not total > 0.0:
        return None
    return (meas_discharged_j + meas_regenerated_j) / total


@dataclass(frozen=True)
class SpeedUnit:
    """The unit the speed looks logged in, and the power's with it.

    Attributes:
        unit: The speed's unit, from :data:`SPEED_UNITS` (``'km/h'``, ``'mph'``).
        scale: Measured / predicted energy with the speed read in ``unit`` [-] (as logged:
            with the power in kW too, about 0.001).
        power_unit: The power's unit prefix (``'kW'`` etc., as :func:`unit_prefix` names it)
            when the power is off by a power of 1000 as well, else None (in W).
    """

    unit: str
    scale: float
    power_unit: str | None = None

    @property
    def residual(self) -> float:
        """``scale`` with the power read in ``power_unit``: about 1 when both units fit."""
        return self.scale * (1.0 if self.power_unit is None else _PREFIX_FACTOR[self.power_unit])

    def note(self, energy_scale: float) -> str:
        """The report's note (``energy_scale``: the measured / predicted energy as logged)."""
        if self.power_unit is None:
            return (f'velocity looks logged in {self.unit}: read as {self.unit}, the predicted '
                    f'energy matches the measured (scale {self.residual:.2f} instead of '
                    f'{energy_scale:.2f}; CONTRACT: m/s)')
        return (f'velocity looks logged in {self.unit} and dc_power in {self.power_unit}: read '
                f'as {self.unit} and {self.power_unit}, the predicted energy matches the '
                f'measured (scale {self.residual:.2f} instead of {energy_scale:.3g}; CONTRACT: '
                'm/s and W)')


def speed_unit(check: EnergyCheck, scale_in: Callable[[float], float | None]
               ) -> SpeedUnit | None:
    """The unit of :data:`SPEED_UNITS` the speed looks logged in (``scale_in(per_mps)``:
    :func:`speed_unit_scale` of the trip), and the power's unit prefix when it is off by a
    power of 1000 as well (a logger that writes kW and km/h: the energy scale, about 1e-4, is
    neither a prefix nor a speed unit alone, and both had gone unnamed). None when the energy
    scale is within :data:`SPEED_CHECK_FACTOR`, the power is sign-inverted or a unit prefix of
    the power explains it alone (within :data:`PREFIX_TOLERANCE`: these speed units move the
    energy by 4 and 9 times, so they cannot hide behind it), or no unit brings the scale within
    :data:`SPEED_MATCH` of 1, or of a power of 1000."""
    if (check.sign_inverted or check.unit_hint is not None
            or 1.0 / SPEED_CHECK_FACTOR <= check.scale <= SPEED_CHECK_FACTOR):
        return None
    best: SpeedUnit | None = None
    for unit, per_mps in SPEED_UNITS:
        scale = scale_in(per_mps)
        if scale is None or not (scale > 0.0 and math.isfinite(scale)):
            continue
        k = 3 * round(math.log10(1.0 / scale) / 3)  # the nearest power of 1000
        if k != 0 and k not in _PREFIX:
            continue
        found = SpeedUnit(unit, scale, _PREFIX[k] if k else None)
        if 1.0 / SPEED_MATCH <= found.residual <= SPEED_MATCH and (
                best is None or abs(math.log(found.residual)) < abs(math.log(best.residual))):
            best = found
    return best


@dataclass(frozen=True)
class LagCheck:
    """The shift of the measured power against the prediction that fits best.

    Attributes:
        lag_s: Best shift [s]: the measured power at ``t + lag_s`` pairs with the prediction
            for ``t`` (positive: the measured power comes late), on top of the configured
            ``estimator.power_lag_s``.
        rmse_kw: RMSE at the configured pairing [kW] (by interpolation: this search's own).
        rmse_at_lag_kw: RMSE at the best shift [kW].
        significant: ``|lag_s| >= MIN_LAG_S`` and the RMSE drops by ``MIN_LAG_GAIN`` or more.
    """

    lag_s: float
    rmse_kw: float
    rmse_at_lag_kw: float
    significant: bool


def _rmse(t: FloatArray, pred: FloatArray, tp: FloatArray, pw: FloatArray, lag: float) -> float:
    meas = np.interp(t + lag, tp, pw)
    d = meas - pred
    return float(np.sqrt(np.dot(d, d) / len(d)))


def arange_within_runs(start: float, stop: float, step: float, t: FloatArray,
                       max_gap_s: float) -> FloatArray:
    """``np.arange(start, stop, step)`` (the same floats) without the points outside every
    interval ``[t[i], t[i + 1]]`` of at most ``max_gap_s`` (the sample times ``t``, sorted).

    A grid over a trip's time costs memory by its samples, not by its duration: a gap longer
    than ``max_gap_s`` (a logger pause, a stamp years off the others) holds no sample to
    evaluate, and is skipped (about ``max_gap_s / step + 3`` points per interval at most).
    """
    dt = np.diff(t)
    keep = dt <= max_gap_s
    if keep.all():
        whole: FloatArray = np.arange(start, stop, step)
        return whole
    n = max(math.ceil((stop - start) / step), 0)  # np.arange's length
    delta = (start + step) - start  # np.arange fills start + i * (second - first)
    lo = np.ceil((t[:-1] - start) / delta) - 1.0  # each kept interval's points, one more each side
    hi = np.floor((t[1:] - start) / delta) + 1.0
    count = np.where(keep, np.maximum(hi - lo + 1.0, 0.0), 0.0).astype(np.intp)
    k = np.repeat(lo, count) + (np.arange(int(count.sum()))
                                - np.repeat(np.cumsum(count) - count, count))
    k = np.unique(k[(k >= 0) & (k < n)]).astype(np.int64)
    grid: FloatArray = start + k * delta
    grid[k == 1] = start + step  # np.arange's second element is start + step itself
    # Only the points on a kept interval (a sample time ends one interval and starts the next).
    last = len(t) - 2
    right = np.clip(np.searchsorted(t, grid, side='right') - 1, 0, last)
    left = np.clip(np.searchsorted(t, grid, side='left') - 1, 0, last)
    out: FloatArray = grid[keep[right] | keep[left]]
    return out


def _seconds_grid(t: FloatArray) -> FloatArray:
    """Every whole second from ``t[0]`` to ``t[-1]`` (the prediction times) except those inside
    a gap of more than :data:`MAX_GRID_GAP_S` between consecutive predictions."""
    return arange_within_runs(math.ceil(t[0]), math.floor(t[-1]) + 1.0, 1.0, t, MAX_GRID_GAP_S)


def _whole_seconds_lag(t: FloatArray, p: FloatArray, tp: FloatArray, pw: FloatArray
                       ) -> int | None:
    """The whole-second lag in +-MAX_LAG_S with the least mean squared difference on a 1 Hz
    grid (:func:`_seconds_grid`; None: no lag pairs MIN_OVERLAP of the grid)."""
    grid = _seconds_grid(t)
    if len(grid) < 20:
        return None
    pred = np.interp(grid, t, p)
    lags = np.arange(-MAX_LAG_S, MAX_LAG_S + 1)
    mse = np.empty(len(lags))
    count = np.empty(len(lags))
    for k0 in range(0, len(lags), LAG_CHUNK):  # chunks of lags: memory ~ grid x LAG_CHUNK
        shifted = grid[:, None] + lags[None, k0:k0 + LAG_CHUNK]  # [i, k]: lag k
        d = np.interp(shifted, tp, pw)
        d[(shifted < tp[0]) | (shifted > tp[-1])] = np.nan
        d -= pred[:, None]
        valid = np.isfinite(d)
        count[k0:k0 + LAG_CHUNK] = valid.sum(axis=0)
        mse[k0:k0 + LAG_CHUNK] = np.where(valid, d * d, 0.0).sum(axis=0)
    mse /= np.maximum(count, 1.0)
    mse[count < MIN_OVERLAP * len(grid)] = np.inf
    best = float(np.min(mse))
    if not math.isfinite(best):
        return None
    # Of the lags as good as the best (within 0.1 %), the smallest shift.
    near = np.flatnonzero(mse <= best * 1.001)
    return int(lags[near[np.argmin(np.abs(lags[near]))]])


def lag_check(t_s: FloatArray, predicted_w: FloatArray, power_t_s: FloatArray,
              power_w: FloatArray) -> LagCheck | None:
    """Best shift of the measured power (accepted samples ``power_t_s``, ``power_w``) against
    the predictions ``predicted_w`` at ``t_s``, within +-:data:`MAX_LAG_S`; None with fewer than
    100 predictions inside the measured span, or none paired at any lag."""
    t = np.asarray(t_s, dtype=np.float64)
    p = np.asarray(predicted_w, dtype=np.float64)
    tp = np.asarray(power_t_s, dtype=np.float64)
    pw = np.asarray(power_w, dtype=np.float64)
    if len(tp) < 2 or len(t) < 100:
        return None
    ok = np.isfinite(p)
    t, p = t[ok], p[ok]
    if len(t) < 100:
        return None
    seconds = _whole_seconds_lag(t, p, tp, pw)
    if seconds is None:
        return None

    def paired(lag: float, points: int) -> tuple[FloatArray, FloatArray]:
        # Predictions whose shifted time lies inside the measured span (with a margin).
        inside = (t + lag - 1.5 >= tp[0]) & (t + lag + 1.5 <= tp[-1])
        step = max(int(np.count_nonzero(inside)) // points, 1)
        return t[inside][::step], p[inside][::step]

    tc, pc = paired(seconds, COARSE_POINTS)
    if len(tc) < 100:
        return None
    quarter = seconds + np.arange(-1.0, 1.0 + 1e-9, COARSE_STEP_S)
    quarter = quarter[np.abs(quarter) <= MAX_LAG_S]
    errs = np.array([_rmse(tc, pc, tp, pw, lag) for lag in quarter])
    near = np.flatnonzero(errs <= np.min(errs) * 1.0005)  # ties: the smallest shift
    lag = float(quarter[near[np.argmin(np.abs(quarter[near]))]])
    tf, pf = paired(lag, FINE_POINTS)
    # Refine: the vertex of a parabola through the mean squared error at lag - h, lag,
    # lag + h, twice (h = the quarter-second step, then a fifth of it).
    for h in (COARSE_STEP_S, COARSE_STEP_S / 5.0):
        e_lo, e_mid, e_hi = (_rmse(tf, pf, tp, pw, lag + d) ** 2 for d in (-h, 0.0, h))
        curve = e_lo - 2.0 * e_mid + e_hi
        if curve > 0.0:
            lag += min(max(0.5 * h * (e_lo - e_hi) / curve, -h), h)
    lag = round(round(min(max(lag, -MAX_LAG_S), MAX_LAG_S) / FINE_STEP_S) * FINE_STEP_S, 2)
    t0, p0 = paired(0.0, FINE_POINTS)
    if len(t0) < 100:  # no overlap at the configured pairing: nothing to compare it with
        return LagCheck(lag, math.nan, _rmse(tf, pf, tp, pw, lag) / 1e3, True)
    at_zero = _rmse(t0, p0, tp, pw, 0.0)
    at_lag = min(_rmse(tf, pf, tp, pw, lag), at_zero) if abs(lag) > 0.0 else at_zero
    # A lag must lower a real misfit: identical (or all-zero) signals fit at every lag.
    significant = (abs(lag) >= MIN_LAG_S and at_zero > 0.0
                   and at_lag < (1.0 - MIN_LAG_GAIN) * at_zero)
    return LagCheck(lag, at_zero / 1e3, at_lag / 1e3, significant)


#: A velocity looks logged with the sign inverted when at least this many of its samples are
#: at or below ``-estimator.negative_speed_tolerance_mps`` (each is rejected) and they make up
#: at least NEGATIVE_SPEED_SHARE of all its samples (a bus reversing out of a depot bay gives a
#: few seconds of negative speed, not a quarter of the trip).
NEGATIVE_SPEED_MIN_SAMPLES = 50
NEGATIVE_SPEED_SHARE = 0.25
#: Measured power below minus this [W] while the speed reads standstill is regeneration that a
#: standing bus cannot have: the sensor noise (1-3 kW) and any aux load stay far above it,
#: braking from speed gives -50 to -250 kW.
STANDSTILL_REGEN_W = 20.0e3
#: Speed below which a velocity sample reads standstill [m/s]: the model's own.
STANDSTILL_READ_MPS = STANDSTILL_SPEED_MPS
#: A power sample counts only this long after the last moving speed sample [s] (the sensor
#: lags, the pairing and the regeneration fading out at the stop stay inside it).
STANDSTILL_EDGE_S = 3.0
#: Time of such regeneration [s] that gets a note (replay) and a WARN (node).
STANDSTILL_REGEN_MIN_S = 2.0


def speed_sign_inverted(negative_samples: int, samples: int) -> bool:
    """Does a velocity with ``negative_samples`` of its ``samples`` at or below the negative
    tolerance look logged with the sign inverted (CONTRACT: m/s, positive forward)?"""
    return (negative_samples >= NEGATIVE_SPEED_MIN_SAMPLES
            and negative_samples >= NEGATIVE_SPEED_SHARE * samples)


def speed_sign_check(t_s: FloatArray, v_mps: FloatArray, tolerance_mps: float
                     ) -> tuple[int, str | None]:
    """The velocity samples rejected as negative (finite stamp and speed at or below
    ``-tolerance_mps``, as the estimator's rejection counts them) and, when
    :func:`speed_sign_inverted`, the note naming it (None otherwise)."""
    t = np.asarray(t_s, dtype=np.float64)
    v = np.asarray(v_mps, dtype=np.float64)
    with np.errstate(invalid='ignore'):
        negative = np.isfinite(t) & np.isfinite(v) & (v <= -tolerance_mps)
    count = int(np.count_nonzero(negative))
    if not speed_sign_inverted(count, len(v)):
        return count, None
    return count, (f'velocity looks sign-inverted: {count} of {len(v)} samples are negative '
                   f'(down to {float(np.min(v[negative])):.3g} m/s) and were rejected, so the '
                   'trip reads as standing (CONTRACT: m/s, positive forward)')


def standstill_regen(velocity_t_s: FloatArray, speed_mps: FloatArray, power_t_s: FloatArray,
                     power_w: FloatArray, max_gap_s: float) -> tuple[float, float]:
    """Time [s] and energy [J] of measured regeneration while the speed reads standstill.

    A power sample counts (its interval since the previous one, at most ``max_gap_s``) when it
    is below ``-STANDSTILL_REGEN_W``, the latest speed sample at or before it reads standstill
    (below :data:`STANDSTILL_READ_MPS`, at most ``max_gap_s`` old) and the last moving one is
    :data:`STANDSTILL_EDGE_S` or more older. Inputs are the accepted samples, each stream in
    time order. The streaming estimator keeps the same sum as it goes
    (``Counters.standstill_regen_s``): this is its twin for a whole trip.
    """
    tv = np.asarray(velocity_t_s, dtype=np.float64)
    v = np.asarray(speed_mps, dtype=np.float64)
    tp = np.asarray(power_t_s, dtype=np.float64)
    pw = np.asarray(power_w, dtype=np.float64)
    if len(tv) == 0 or len(tp) < 2:
        return 0.0, 0.0
    j = np.searchsorted(tv, tp, side='right') - 1
    jj = np.maximum(j, 0)
    last_moving = np.maximum.accumulate(np.where(v >= STANDSTILL_READ_MPS, tv, -np.inf))
    dt = np.concatenate(([np.inf], np.diff(tp)))
    hit = ((j >= 0) & (pw < -STANDSTILL_REGEN_W) & (v[jj] < STANDSTILL_READ_MPS)
           & (tp - tv[jj] <= max_gap_s) & (tp - last_moving[jj] >= STANDSTILL_EDGE_S)
           & (dt <= max_gap_s))
    return float(np.sum(dt[hit])), float(np.sum(-pw[hit] * dt[hit]))


def standstill_regen_note(seconds: float, energy_j: float) -> str:
    """The note for :func:`standstill_regen` beyond :data:`STANDSTILL_REGEN_MIN_S`."""
    return (f'measured dc_power regenerates for {seconds:.0f} s ({energy_j / 3.6e6:.2f} kWh, '
            f'below {-STANDSTILL_REGEN_W / 1e3:.0f} kW) while the velocity reads standstill: a '
            'standing bus cannot regenerate; velocity stuck at 0 or dropping out, or the two '
            'clocks apart?')


#: The velocity's header stamp against its log time (the recorder's clock): an offset that
#: changes by this much or more is a clock step [s] (a recorder's delivery latency and its jitter
#: stay far below it; an estimator.power_lag_s of 1 s is already a large delay).
STAMP_STEP_S = 1.0
#: A step counts when the offset holds for this many samples on both sides of it (one stamp far
#: off the others is an outlier, which the estimator rejects on its own).
STAMP_STEP_SAMPLES = 20
#: A constant offset of the stamps from their log times counts from this size on [s].
STAMP_OFFSET_S = 1.0


@dataclass(frozen=True)
class StampClock:
    """How the velocity's header stamps run against their log times (the recorder's clock,
    which also stamps every ``Float64`` sample, the DC power's among them).

    Attributes:
        offset_s: Median of stamp minus log time over the trip [s] (negative: stamps behind).
        steps: ``(log time [s], change of the offset [s])`` of each step of the offset by
            :data:`STAMP_STEP_S` or more that holds :data:`STAMP_STEP_SAMPLES` samples on both
            sides, in log order.
    """

    offset_s: float
    steps: tuple[tuple[float, float], ...]

    def note(self) -> str | None:
        """The note for a step (None without one)."""
        if not self.steps:
            return None
        t, delta = self.steps[0]
        more = f' and {len(self.steps) - 1} more time(s)' if len(self.steps) > 1 else ''
        return (f'velocity header stamps step {delta:+.4g} s against their log times at '
                f'{t:.0f} s{more}: the velocity sensor\'s clock stepped (NTP, a time zone)? '
                'speed and dc_power are paired off by it from there on')


def stamp_clock(stamp_t_s: FloatArray, log_t_s: FloatArray) -> StampClock | None:
    """:class:`StampClock` of the velocity's stamps and log times (same length, log order);
    None without :data:`STAMP_STEP_SAMPLES` finite pairs on both sides of a possible step."""
    stamp = np.asarray(stamp_t_s, dtype=np.float64)
    log = np.asarray(log_t_s, dtype=np.float64)
    if stamp.shape != log.shape:
        return None
    d = stamp - log
    ok = np.isfinite(d)
    d, log = d[ok], log[ok]
    if len(d) < 2 * STAMP_STEP_SAMPLES:
        return None
    jumps = (np.flatnonzero(np.abs(np.diff(d)) >= STAMP_STEP_S) + 1).tolist()
    bounds = [0, *jumps, len(d)]
    runs = [(a, b) for a, b in zip(bounds[:-1], bounds[1:], strict=True)
            if b - a >= STAMP_STEP_SAMPLES]  # shorter runs are outliers
    steps = []
    level = [median(d[a:b]) for a, b in runs]
    for k in range(1, len(runs)):
        delta = level[k] - level[k - 1]
        if abs(delta) >= STAMP_STEP_S:
            steps.append((float(log[runs[k][0]]), float(delta)))
    return StampClock(median(d), tuple(steps))


#: Two speed sources on one topic (:func:`speed_sources`): named when the speed's scatter
#: around its neighbours (all samples) is SOURCES_MIN_RATIO times the scatter of every other
#: sample's own stream, and at least SOURCES_MIN_SCATTER_MPS, over SOURCES_MIN_SAMPLES moving
#: samples (above SOURCES_MIN_SPEED_MPS). White sensor noise gives a ratio of 1 at any rate, a
#: second sensor of the same calibration too (a 20 Hz speed, for the estimator's purpose).
#: The streams' scatter is the estimator's noise rule (``core.constants``: third differences
#: on a regular grid while moving); a sample less the straight line through its two
#: neighbours has sum(w_k^2) times the noise variance (1.5 on a regular grid).
SOURCES_MIN_RATIO = 3.0
SOURCES_MIN_SCATTER_MPS = 0.1
SOURCES_MIN_SAMPLES = 200
SOURCES_MIN_SPEED_MPS = NOISE_MIN_SPEED_MPS


@dataclass(frozen=True)
class SpeedSources:
    """Does ``/velocity`` interleave two sources (two publishers on one topic, each with its
    own calibration, lag or stamps)?

    Attributes:
        scatter_mps: Noise level of the speed read from every sample and its two neighbours
            (the straight line through them, at the sample's time) [m/s].
        stream_scatter_mps: Noise level of every other sample's stream alone (third
            differences on its regular grid) [m/s].
        step_mps: Mean change between consecutive samples while moving [m/s].
        stream_step_mps: The same within every other sample's stream [m/s].
        two_sources: The rule of :data:`SOURCES_MIN_RATIO` holds.
    """

    scatter_mps: float
    stream_scatter_mps: float
    step_mps: float
    stream_step_mps: float
    two_sources: bool

    @classmethod
    def of(cls, scatter_mps: float, stream_scatter_mps: float, step_mps: float,
           stream_step_mps: float) -> SpeedSources:
        """The figures with the rule applied."""
        two = (scatter_mps >= SOURCES_MIN_SCATTER_MPS
               and scatter_mps >= SOURCES_MIN_RATIO * max(stream_scatter_mps, 1e-6))
        return cls(scatter_mps, stream_scatter_mps, step_mps, stream_step_mps, two)

    def note(self) -> str | None:
        """The note for two sources (None for one)."""
        if not self.two_sources:
            return None
        return (f'velocity looks published by two sources at once: consecutive samples '
                f'alternate between two readings (mean step {self.step_mps:.3g} m/s, '
                f'{self.stream_step_mps:.3g} m/s within every other sample; scatter '
                f'{self.scatter_mps:.3g} m/s against {self.stream_scatter_mps:.3g} m/s): '
                'the estimator takes the alternation for sensor noise, which its energy '
                'split\'s variance correction removes, and any rate advice is for one sensor '
                'at the combined rate; publish one speed on /velocity (CONTRACT section 1: the '
                'longitudinal vehicle speed)')


def _stream_d3(t: FloatArray, v: FloatArray) -> FloatArray:
    """Third differences of one stream where its grid is regular and it moves."""
    if len(t) < 4:
        return np.zeros(0)
    dt = np.diff(t)
    w = np.lib.stride_tricks.sliding_window_view(dt, 3)
    regular = (w.min(axis=1) > 0.0) & (w.max(axis=1) <= NOISE_MAX_DT_RATIO * w.min(axis=1))
    moving = np.lib.stride_tricks.sliding_window_view(v, 4).min(axis=1) > SOURCES_MIN_SPEED_MPS
    d3: FloatArray = (v[3:] - 3.0 * v[2:-1] + 3.0 * v[1:-2] - v[:-3])[regular & moving]
    return d3


class SpeedSourcesMeter:
    """:func:`speed_sources` one accepted sample at a time (the node): the same sums, so the
    same figures (to rounding). Plain scalars, no containers: about 1 us per sample."""

    __slots__ = ('_ta', '_va', '_tb', '_vb', '_streams', '_parity', '_n', '_z2', '_nz',
                 '_d3', '_nd3', '_step', '_nstep', '_within', '_nwithin')

    def __init__(self) -> None:
        self._ta = self._va = self._tb = self._vb = 0.0  # the two previous samples
        # Per stream (every other sample): [samples, t1, v1, t2, v2, t3, v3] (t3 the newest).
        self._streams = ([0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0], [0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
        self._parity = 0
        self._n = 0
        self._z2 = self._d3 = self._step = self._within = 0.0
        self._nz = self._nd3 = self._nstep = self._nwithin = 0

    def add(self, t_s: float, v_mps: float) -> None:
        """One accepted sample (finite, in time order)."""
        lo = SOURCES_MIN_SPEED_MPS
        n = self._n
        tb, vb = self._tb, self._vb
        if n and v_mps > lo and vb > lo:
            self._step += abs(v_mps - vb)
            self._nstep += 1
        if n >= 2:
            ta, va = self._ta, self._va
            span = t_s - ta
            if span > 0.0 and va > lo and vb > lo and v_mps > lo:
                w = (tb - ta) / span
                z = vb - ((1.0 - w) * va + w * v_mps)
                self._z2 += z * z / (1.0 + w * w + (1.0 - w) * (1.0 - w))
                self._nz += 1
        self._ta, self._va, self._tb, self._vb = tb, vb, t_s, v_mps
        st = self._streams[self._parity]
        self._parity ^= 1
        k = st[0]
        if k and v_mps > lo and st[6] > lo:
            self._within += abs(v_mps - st[6])
            self._nwithin += 1
        if k >= 3:
            a0, u0, a1, u1, a2, u2 = st[1], st[2], st[3], st[4], st[5], st[6]
            d0, d1, d2 = a1 - a0, a2 - a1, t_s - a2
            dmin = min(d0, d1, d2)
            if (dmin > 0.0 and max(d0, d1, d2) <= NOISE_MAX_DT_RATIO * dmin
                    and min(u0, u1, u2, v_mps) > lo):
                d3 = v_mps - 3.0 * u2 + 3.0 * u1 - u0
                self._d3 += d3 * d3
                self._nd3 += 1
        st[0] = k + 1
        st[1], st[2], st[3], st[4], st[5], st[6] = st[3], st[4], st[5], st[6], t_s, v_mps
        self._n = n + 1

    def result(self) -> SpeedSources | None:
        """The figures so far (None while :func:`speed_sources` would say None)."""
        if (self._n < 2 * SOURCES_MIN_SAMPLES or self._nz < SOURCES_MIN_SAMPLES
                or self._nd3 < SOURCES_MIN_SAMPLES):
            return None
        return SpeedSources.of(math.sqrt(self._z2 / self._nz),
                               math.sqrt(self._d3 / (THIRD_DIFF_VARIANCE * self._nd3)),
                               self._step / self._nstep if self._nstep else math.nan,
                               self._within / self._nwithin if self._nwithin else math.nan)


def speed_sources(t_s: FloatArray, v_mps: FloatArray) -> SpeedSources | None:
    """:class:`SpeedSources` of the accepted velocity samples (time order); None with fewer
    than :data:`SOURCES_MIN_SAMPLES` moving samples for either figure.

    Two sources on one topic alternate sample by sample, so each sample stands off the line
    through its neighbours by the difference of the sources (a calibration, a lag: 0.3-1 m/s),
    while every other sample on its own is one sensor with its own small noise. The grid may
    be irregular (two publishers a few ms apart): the neighbours' line is taken at the sample's
    own time."""
    t = np.asarray(t_s, dtype=np.float64)
    v = np.asarray(v_mps, dtype=np.float64)
    ok = np.isfinite(t) & np.isfinite(v)
    t, v = t[ok], v[ok]
    if len(t) < 2 * SOURCES_MIN_SAMPLES:
        return None
    span = t[2:] - t[:-2]
    w = np.divide(t[1:-1] - t[:-2], span, out=np.full(len(span), 0.5), where=span > 0.0)
    z = v[1:-1] - ((1.0 - w) * v[:-2] + w * v[2:])
    moving = (np.lib.stride_tricks.sliding_window_view(v, 3).min(axis=1)
              > SOURCES_MIN_SPEED_MPS) & (span > 0.0)
    if moving.sum() < SOURCES_MIN_SAMPLES:
        return None
    gain = 1.0 + w[moving] ** 2 + (1.0 - w[moving]) ** 2
    scatter = math.sqrt(float(np.mean(z[moving] ** 2 / gain)))
    streams = [_stream_d3(t[k::2], v[k::2]) for k in (0, 1)]
    n_streams = sum(len(d3) for d3 in streams)
    if n_streams < SOURCES_MIN_SAMPLES:
        return None
    stream = math.sqrt(sum(float(np.sum(d3 * d3)) for d3 in streams)
                       / (THIRD_DIFF_VARIANCE * n_streams))
    steps = np.abs(np.diff(v))[(v[1:] > SOURCES_MIN_SPEED_MPS)
                               & (v[:-1] > SOURCES_MIN_SPEED_MPS)]
    within = np.concatenate([np.abs(np.diff(v[k::2]))[(v[k::2][1:] > SOURCES_MIN_SPEED_MPS)
                                                      & (v[k::2][:-1] > SOURCES_MIN_SPEED_MPS)]
                             for k in (0, 1)])
    return SpeedSources.of(scatter, stream, float(np.mean(steps)) if len(steps) else math.nan,
                           float(np.mean(within)) if len(within) else math.nan)


def median(x: FloatArray) -> float:
    """``np.median`` of a non-empty 1-D array, the same number (NaN if any is NaN).

    ``np.median`` imports ``numpy.ma`` on its first call (~0.05 s of a replay process).
    """
    n = len(x)
    if n == 0 or np.isnan(x).any():
        return math.nan
    half = n // 2
    if n % 2:
        return float(np.partition(x, half)[half])
    part = np.partition(x, (half - 1, half))
    return float((part[half - 1] + part[half]) / 2.0)


#: The route check: a standstill of at least ROUTE_STANDSTILL_S below ROUTE_STANDSTILL_MPS
#: within ROUTE_STOP_MATCH_M of a declared stop counts as standing there (the values of
#: ``learn_route``'s own check). It judges a trip whose distance is within
#: ROUTE_MIN_COVERAGE .. 1 / ROUTE_MIN_COVERAGE of the length of a route with at least
#: ROUTE_MIN_STOPS inner stops, by the share of the stops with a standstill, for the declared
#: stops and for those counted from the route's end. A bus stands at lights and in queues too,
#: so the wrong set of stops still gets 30-70 % by chance (SYNTHETIC route set): the other
#: direction is named when its share is ROUTE_REVERSED_SHARE or more and ROUTE_REVERSED_MARGIN
#: above the declared one; another route when neither direction reaches ROUTE_UNMATCHED_SHARE
#: and ROUTE_MIN_STOP_SHARE. A bus skips request stops where nobody waits, so the declared share
#: alone is no evidence.
ROUTE_STANDSTILL_MPS = 0.3
ROUTE_STANDSTILL_S = 1.0
ROUTE_STOP_MATCH_M = 40.0
ROUTE_TERMINAL_M = 15.0
ROUTE_MIN_COVERAGE = 0.8
ROUTE_MIN_STOPS = 4
ROUTE_MIN_STOP_SHARE = 0.5
ROUTE_UNMATCHED_SHARE = 0.25
ROUTE_REVERSED_SHARE = 0.8
ROUTE_REVERSED_MARGIN = 0.25


@dataclass(frozen=True)
class Standstills:
    """Where and how long a bus stood, from its accepted speed samples (:func:`standstills`)."""

    s_m: FloatArray  # distance travelled at each sample (trapezoid, nothing across a gap)
    start_m: FloatArray  # distance at the start of each standstill
    duration_s: FloatArray  # each standstill's duration (its samples' span + one period)

    @property
    def distance_m(self) -> float:
        """The trip's distance [m]."""
        return float(self.s_m[-1]) if len(self.s_m) else 0.0


def standstills(t_s: FloatArray, speed_mps: FloatArray, max_gap_s: float) -> Standstills:
    """Runs below :data:`ROUTE_STANDSTILL_MPS` of at least :data:`ROUTE_STANDSTILL_S`.

    From accepted speed samples in time order; the distance is the trapezoidal integral of
    the speed, bridged over steps up to ``max_gap_s`` and not integrated over longer gaps, as
    the estimator integrates it. One scan for ``replay``'s route check and ``learn_route``.
    """
    t = np.asarray(t_s, dtype=np.float64)
    v = np.maximum(np.asarray(speed_mps, dtype=np.float64), 0.0)
    if len(t) < 2:
        return Standstills(np.zeros(len(t)), np.empty(0), np.empty(0))
    dt = np.diff(t)
    step = np.where(dt <= max_gap_s, 0.5 * (v[1:] + v[:-1]) * dt, 0.0)
    s = np.concatenate(([0.0], np.cumsum(step)))
    still = np.concatenate(([0], (v < ROUTE_STANDSTILL_MPS).astype(np.int8), [0]))
    edges = np.diff(still)
    i0, i1 = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    duration = t[i1 - 1] - t[i0] + median(dt)
    long = duration >= ROUTE_STANDSTILL_S
    return Standstills(s, s[i0[long]], duration[long])


def standstill_positions(t_s: FloatArray, speed_mps: FloatArray, max_gap_s: float,
                         length_m: float) -> tuple[FloatArray, float]:
    """Positions [m] where the bus stood (:func:`standstills`) and the trip's distance [m].

    The positions are scaled onto ``length_m`` when the distance is within 5 % of it (the
    odometry's scale error, as ``learn_route`` does).
    """
    found = standstills(t_s, speed_mps, max_gap_s)
    dist = found.distance_m
    if dist > 0.0 and abs(dist - length_m) <= 0.05 * length_m:
        return found.start_m * (length_m / dist), dist
    return found.start_m, dist


def route_stop_match(stop_s: FloatArray, length_m: float, stood_s: FloatArray
                     ) -> tuple[int, int, int]:
    """``(inner stops, stood at, stood at with the route reversed)``: the declared stops away
    from the terminals, how many have a standstill within :data:`ROUTE_STOP_MATCH_M`, and as
    many for the stops counted from the route's end (``length - s``: the other direction)."""
    stops = np.asarray(stop_s, dtype=np.float64)
    inner = stops[(stops > ROUTE_TERMINAL_M) & (stops < length_m - ROUTE_TERMINAL_M)]
    stood = np.sort(np.asarray(stood_s, dtype=np.float64))

    def hits(x: FloatArray) -> int:
        if not len(stood):
            return 0
        k = np.searchsorted(stood, x)
        last = len(stood) - 1
        near = np.minimum(np.abs(stood[np.clip(k - 1, 0, last)] - x),
                          np.abs(stood[np.clip(k, 0, last)] - x))
        return int(np.count_nonzero(near <= ROUTE_STOP_MATCH_M))

    return len(inner), hits(inner), hits(length_m - inner)


def route_verdict(inner: int, stood: int, reversed_stood: int) -> str | None:
    """``'reversed'`` (the stops of the other direction fit), ``'other'`` (neither direction
    fits) or None, by the counts of :func:`route_stop_match`."""
    if inner < ROUTE_MIN_STOPS:
        return None
    share, share_reversed = stood / inner, reversed_stood / inner
    if (share_reversed >= ROUTE_REVERSED_SHARE
            and share_reversed - share >= ROUTE_REVERSED_MARGIN):
        return 'reversed'
    if share < ROUTE_UNMATCHED_SHARE and share_reversed < ROUTE_MIN_STOP_SHARE:
        return 'other'
    return None


def route_note(inner: int, stood: int, reversed_stood: int, distance_m: float,
               length_m: float) -> str | None:
    """The note of the route check (None: the route fits, or the trip says too little)."""
    if not ROUTE_MIN_COVERAGE * length_m <= distance_m <= length_m / ROUTE_MIN_COVERAGE:
        return None
    verdict = route_verdict(inner, stood, reversed_stood)
    if verdict == 'reversed':
        return (f'route looks driven in the other direction: the bus stood at {reversed_stood} '
                f'of the route\'s {inner} stops counted from its end, at {stood} of them as '
                'declared (the route file of the opposite direction?); grade and energy to go '
                'are wrong')
    if verdict == 'other':
        return (f'the bus stood at only {stood} of the route\'s {inner} declared stops (within '
                f'{ROUTE_STOP_MATCH_M:.0f} m): not this route? grade and energy to go are wrong')
    return None
