"""The estimator shared by the live node and ``replay``: state, filtering, energy accounting.

:class:`StreamingEstimator` takes one message at a time (speed, measured DC power, weather),
exactly as the node's callbacks deliver them, and keeps everything the node needs: the causal
derivative filter, the position along the route, cumulative predicted and measured energies and
rejection counters. :func:`predict_trip` evaluates a whole trip at once with numpy and gives the
same predictions and energies (test: equal to 1e-9 relative).

**Speed and acceleration filter** (a linear-phase FIR, justified by ``bench/bench_fidelity.py``,
whose table is in the README). At each accepted speed sample, the last ``n = min(N, samples
in the segment)`` accepted samples (``N`` = ``estimator.filter_window_samples``) are fitted
by local polynomials in the sample index (Savitzky-Golay weights): the speed is the value of a
quadratic at the window centre, the acceleration the slope of a polynomial of order ``p``
(``estimator.filter_polynomial_order``) at the centre::

    v_hat = sum(h_k v_k)        t_model = sum(h_k t_k)        a_hat = sum(g_k v_k) / sum(g_k t_k)

Dividing by ``sum(g_k t_k)`` (the slope of the sample times themselves, = the sample period on
a regular grid) makes ``a_hat`` exact for a constant acceleration whatever the timing (jitter,
dropped samples). Both kernels are symmetric about the centre, so speed and acceleration refer
to the *same* instant ``t_model``, a constant ``(N - 1)/2`` sample periods before the newest
sample: a consistent delay shifts the predicted power in time without biasing the energy,
whereas pairing a delayed acceleration with the current speed adds ``m_eff * lag * sum(a^2 dt)``
of phantom energy. The polynomial slope (``p`` = 5) follows jerk corners more sharply than the
least-squares line (``p`` = 1) of the same length: at equal noise it smears less of the power
across the driving/braking sign changes, which is what biased the discharged and regenerated
energies low.

**Noise level from the data.** Third differences of the raw speed while moving (above
:data:`NOISE_MIN_SPEED_MPS`, on a regular grid) have variance ``20 sigma^2`` for white sensor
noise (quantisation included) and almost no signal at 10 Hz; their running mean, started from the
prior ``estimator.speed_noise_mps`` with the weight of :data:`NOISE_PRIOR_SAMPLES` samples, is the
noise estimate ``sigma_v``. The acceleration noise follows as ``sigma_a = sigma_v * |g| / sum(g_k
t_k)``.

**Variance correction of the energy split** (``estimator.energy_variance_correction``). Noise in
``a_hat`` adds energy in both directions at once: ``max(P, 0)`` and ``max(-P, 0)`` both grow
with its variance, and the model's own kinks (regeneration cut and cap, standstill, the loss
map's curvature) rectify it. Each moving sample's contributions to the discharged and regenerated
energy are therefore taken as ``2 f(P) - (f(P+) + f(P-)) / 2`` with ``P+-`` = the model at
``a_hat +- sigma_a``: the two-point estimate of the noise bias ``E[f(P(a + e))] - f(P(a))``,
removed through the full model (exact for a locally quadratic ``f``). ``predicted_power`` itself
stays the model at ``(v_hat, a_hat)``.

**The published power's slope order** (``estimator.power_order_selection``). The energy split
needs the order-``p`` slope (above), but how much smoothing gives the least power error depends
on how the bus is driven: a smooth driver's acceleration is resolved by the least-squares line
over the same window, whose noise gain is several times lower, while a driver who modulates the
pedal within a few tenths of a second needs order 5 (``bench_fidelity.py``,
``bench_sumo_plant.py``; README). So the ring product also gives the slopes of orders 3 and 1
over the same samples, at the same ``t_model``, and the published power is
``P + dP/da (a_order - a_hat)``, with ``dP/da`` the model's slope from the variance probe
(every second moving sample; held in between). Every fourth sample with a probe pairs each
candidate with the measured sample held over its time (:meth:`StreamingEstimator._measured_at`)
and :class:`OrderSelector` leaves order ``p`` for the order whose mean squared error over the
trip is lower by :data:`SELECT_Z` standard errors of the paired difference (from
:data:`SELECT_MIN_PAIRS` pairs on), and takes ``p`` back as soon as its error is the lower.
Without measured power the published power is the order-``p`` one. The energies, the trackers,
the adaptation and the input checks always use order ``p``; :func:`published_power` is the
vectorised twin.

Every prediction carries its ``t_model_s`` (plus ``estimator.power_lag_s`` when the measured
power is known to lag the speed signal); comparisons with measured power are made at that time.
The predicted energy is integrated over the prediction's own time: each prediction holds from
the previous prediction's ``t_model`` to its own. A new segment (filter restart) begins after a
gap longer than ``estimator.max_gap_s``; nothing is integrated across a gap.

Position along the route: trapezoidal integral of the accepted (clamped) speed samples; the
model's position is that at ``t_model``.

Energy accounting (paper section 5): positive parts add to ``discharged``, negative parts to
``regenerated`` (kept as a positive magnitude); ``net = discharged - regenerated``. Measured
power samples hold over the interval since the previous sample of their stream (bridged up to
``estimator.max_gap_s``, a longer gap is not integrated).

**One gap rule for both bases** (the comparison in ``compared_*``): every prediction interval
``(t_model_prev, t_model]`` (shifted by ``estimator.power_lag_s``: the time of the power it
predicts) is compared with the measured energy over exactly that interval, or, where the
measured power does not cover it (a logger gap longer than ``max_gap_s``, before the first or
after the last power sample), left out of *both*; ``compared_s`` is the time compared, and the
rest of the trip's span is excluded time. A velocity gap is excluded for both alike, since no
prediction interval spans it. ``predicted`` and ``measured`` keep the totals over all of each
stream's own time.
"""
from __future__ import annotations

import copy
import dataclasses
import functools
import math
import os
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from busenergy_ros.core.atmosphere import (STANDARD_PRESSURE_PA, STANDARD_RELATIVE_HUMIDITY,
                                           STANDARD_TEMPERATURE_C, air_density_kg_m3,
                                           air_density_scalar)
from busenergy_ros.core.constants import (HUMIDITY_RANGE, NOISE_MAX_DT_RATIO, NOISE_MIN_SPEED_MPS,
                                          PRESSURE_RANGE_PA, TEMPERATURE_RANGE_C,
                                          THIRD_DIFF_VARIANCE)
from busenergy_ros.core.model import STANDSTILL_SPEED_MPS, VehicleModel
from busenergy_ros.core.plausibility import (STANDSTILL_EDGE_S, STANDSTILL_READ_MPS,
                                            STANDSTILL_REGEN_W)
from busenergy_ros.core.route import Route

if TYPE_CHECKING:
    from busenergy_ros.core.settings import EstimatorSettings, Settings

FloatArray = npt.NDArray[np.float64]

def read_route_cached(path: str | Path, grade_smoothing_m: float) -> Route:
    """``Route.from_csv``, read once per process while the file is unchanged (a batch worker
    builds an estimator per trip from the same parameters file; nothing changes a Route)."""
    try:
        st = os.stat(path)
    except OSError:
        return Route.from_csv(path, grade_smoothing_m)  # raises the loader's one-line error
    return _route_cached(os.fspath(path), float(grade_smoothing_m), st.st_mtime_ns, st.st_size)


@functools.lru_cache(maxsize=8)
def _route_cached(path: str, grade_smoothing_m: float, mtime_ns: int, size: int) -> Route:
    del mtime_ns, size  # part of the cache key only: a changed file is read again
    return Route.from_csv(path, grade_smoothing_m)




@dataclass(frozen=True)
class FilterSettings:
    """Sample acceptance and filter settings (``estimator.*`` parameters).

    ``filter_window_samples`` and ``polynomial_order`` set the live speed/acceleration filter;
    ``window_samples`` (``estimator.derivative_window_samples``) is the window of the centred,
    zero-lag least-squares line that ``diagnose`` fits its effects through.
    """

    window_samples: int = 11
    filter_window_samples: int = 27
    polynomial_order: int = 5
    speed_noise_mps: float = 0.03
    variance_correction: bool = True
    power_order_selection: bool = True
    max_gap_s: float = 1.0
    max_speed_mps: float = 40.0
    negative_speed_tolerance_mps: float = 0.2
    max_abs_power_w: float = 1.0e6
    power_lag_s: float = 0.0

    @classmethod
    def from_settings(cls, est: EstimatorSettings) -> FilterSettings:
        """The filter's part of the typed ``estimator`` section."""
        return cls(window_samples=est.derivative_window_samples,
                   filter_window_samples=est.filter_window_samples,
                   polynomial_order=est.filter_polynomial_order,
                   speed_noise_mps=est.speed_noise_mps,
                   variance_correction=est.energy_variance_correction,
                   power_order_selection=est.power_order_selection,
                   max_gap_s=est.max_gap_s,
                   max_speed_mps=est.max_speed_mps,
                   negative_speed_tolerance_mps=est.negative_speed_tolerance_mps,
                   max_abs_power_w=est.max_abs_power_w,
                   power_lag_s=est.power_lag_s)


#: Weight of the prior ``estimator.speed_noise_mps``, in samples of the running estimate.
#: (The noise rule's NOISE_MIN_SPEED_MPS, NOISE_MAX_DT_RATIO and THIRD_DIFF_VARIANCE are in
#: ``core.constants``, shared with the two-sources check of ``core.plausibility``.)
NOISE_PRIOR_SAMPLES = 600.0
_INF = math.inf
#: Prediction intervals kept waiting for measured power (at 10 Hz: 7 min); older ones are left
#: out of the comparison.
MAX_PENDING_INTERVALS = 4096
# Time differences below this are ties when pairing a model time with a measured sample
# (nearest_samples) [s]: 1 ns, the stamp resolution of a bag.
PAIRING_TIE_S = 1e-9
#: The published power's order selection (``estimator.power_order_selection``): the lower
#: candidate orders beside the filter's, a pair every SELECT_EVERY_SAMPLES samples of a
#: segment, no choice before SELECT_MIN_PAIRS pairs (30 s at 10 Hz). Leaving the filter's
#: order needs evidence: another order's mean squared error over the trip's pairs lower than
#: the current order's by SELECT_Z standard errors of the paired difference; the filter's
#: order is taken back as soon as its own is the lower. Justified by ``bench_fidelity.py``
#: and ``bench_sumo_plant.py`` (README: a plain lowest-error rule switched on noise and
#: raised the RMSE of some generated trips).
SELECT_LOWER_ORDERS = (3, 1)
SELECT_EVERY_SAMPLES = 4
SELECT_MIN_PAIRS = 75
SELECT_Z = 3.0


def power_orders(order: int, selection: bool) -> tuple[int, ...]:
    """The published power's candidate slope orders: the filter's first, then the lower ones
    of :data:`SELECT_LOWER_ORDERS` (just the filter's without selection)."""
    if not selection:
        return (order,)
    return (order,) + tuple(o for o in SELECT_LOWER_ORDERS if o < order)


class OrderSelector:
    """Which slope order the published power takes: another than the filter's only where its
    power fits the measured power better by a paired comparison of the squared errors (see
    :data:`SELECT_Z`). One rule for the streaming estimator and the vectorised replay
    (:func:`published_power`)."""

    __slots__ = ('orders', 'sse', 'cross', 'pairs', 'choice')

    def __init__(self, orders: tuple[int, ...]) -> None:
        k = len(orders)
        self.orders = orders
        self.sse = [0.0] * k  # sums of each order's squared error [W^2]
        self.cross = [[0.0] * k for _ in range(k)]  # sums of e_j^2 e_k^2 [W^4]
        self.pairs = 0
        self.choice = 0  # index into orders; 0: the filter's own order

    def __copy__(self) -> OrderSelector:
        out = OrderSelector(self.orders)
        out.sse = list(self.sse)
        out.cross = [list(row) for row in self.cross]
        out.pairs, out.choice = self.pairs, self.choice
        return out

    def add(self, errors_w: list[float]) -> None:
        """One pair: each candidate's prediction minus the measured power [W]."""
        sq = [e * e for e in errors_w]
        sse, cross = self.sse, self.cross
        for j, qj in enumerate(sq):
            sse[j] += qj
            row = cross[j]
            for k, qk in enumerate(sq):
                row[k] += qj * qk
        self.pairs = n = self.pairs + 1
        if n < SELECT_MIN_PAIRS:
            return
        c = self.choice
        if c and sse[0] < sse[c]:  # the filter's own order back in front over the trip
            self.choice = 0
            return
        best, best_gain = c, 0.0
        for k in range(1, len(sq)):  # leaving the filter's order needs evidence
            if k == c:
                continue
            gain = (sse[c] - sse[k]) / n  # mean of e_c^2 - e_k^2
            var = (cross[c][c] - 2.0 * cross[c][k] + cross[k][k]) / n - gain * gain
            # gain > SELECT_Z standard errors, sqrt(var / n)
            if gain > best_gain and gain * gain * n > SELECT_Z * SELECT_Z * max(var, 0.0):
                best, best_gain = k, gain
        self.choice = best

    @property
    def order(self) -> int:
        """The slope order the published power takes now."""
        return self.orders[self.choice]

    def rmse_kw(self) -> dict[str, float | None]:
        """Each candidate order's RMSE against the measured power over the pairs [kW]."""
        return {str(o): (math.sqrt(e / self.pairs) / 1e3 if self.pairs else None)
                for o, e in zip(self.orders, self.sse, strict=True)}


@dataclass(frozen=True)
class FilterKernel:
    """Savitzky-Golay weights for a window of ``n`` samples (oldest first), at its centre.

    Attributes:
        value: ``h``: speed at the centre = ``sum(h_k v_k)`` (local quadratic; sums to 1).
        slope: ``g``: slope per sample step = ``sum(g_k v_k)`` (local polynomial of the
            filter's order; sums to 0, ``sum(g_k k) = 1``).
        slope_norm: ``|g|``, the white-noise gain of the slope per sample step.
    """

    value: tuple[float, ...]
    slope: tuple[float, ...]
    slope_norm: float


@functools.lru_cache(maxsize=16)
def filter_kernels(window_samples: int, order: int) -> tuple[FilterKernel, ...]:
    """The kernels for windows of 1..N samples (index n - 1 holds the n-sample kernel).

    Computed once per ``(window_samples, order)`` (31 pseudo-inverses cost more than a whole
    36-minute trip's filtering) and shared: the kernels are immutable.
    """
    return tuple(_compute_kernels(window_samples, order))


@functools.lru_cache(maxsize=16)
def ring_kernel_matrices(window_samples: int, order: int) -> tuple[FloatArray, ...]:
    """The filter's kernels laid out for a ring buffer of ``N`` samples, one matrix a slot.

    The streaming filter keeps its window as a ``(2, N)`` ring (row 0: sample times since the
    segment start [s], row 1: speeds [m/s]), writing the ``c``-th sample of a segment
    (``c`` = 0, 1, ...) into column ``c mod N``. One product ``ring @ K`` then gives, per row,
    the three sums ``(sum(h_k w_k), sum(g_k w_k), w_newest - w_oldest)`` over the window in
    time order: for the time row the model time, the fitted step and the window's span; for the
    speed row the speed, the slope per step and a difference that is not used.

    Matrix ``c`` (``c < N``) serves the growing window of ``c + 1`` samples after a segment
    start (those samples in columns ``0..c``, the kernel of that length there, zeros below:
    the rest of the ring does not enter); matrix ``N + i`` serves a full window whose newest
    sample is in column ``i`` (the ``N``-sample kernel rotated so that its oldest weight meets
    column ``i + 1 mod N``). The span column holds only +1 and -1, so it is exactly the
    difference of the two samples whatever the order of summation.

    Computed once per ``(window_samples, order)`` and shared (read-only arrays).
    """
    return _compute_ring_matrices(filter_kernels(window_samples, order))


@functools.lru_cache(maxsize=16)
def ring_kernel_matrices_with(window_samples: int, order: int, extra_orders: tuple[int, ...]
                              ) -> tuple[FloatArray, ...]:
    """:func:`ring_kernel_matrices` with one slope column more per order of
    ``extra_orders`` (columns 3, 4, ...: that order's slope kernel, laid out alike), so that the
    one ring product also gives the published power's candidate slopes and their steps."""
    base = ring_kernel_matrices(window_samples, order)
    if not extra_orders:
        return base
    extra = [ring_kernel_matrices(window_samples, o) for o in extra_orders]
    out = []
    for k, mat in enumerate(base):
        combined = np.hstack([mat] + [e[k][:, 1:2] for e in extra])
        combined.setflags(write=False)
        out.append(combined)
    return tuple(out)


# Outputs per block of the whole-trip filter's banded product (see full_window_sums): 16 was
# the fastest with this numpy/OpenBLAS on a 2-core x86 (8: 1.3x slower, 32: 1.3x, 64: 1.5x).
FILTER_BLOCK_SAMPLES = 16


@functools.lru_cache(maxsize=16)
def banded_kernel_matrix(window_samples: int, order: int,
                         block: int = FILTER_BLOCK_SAMPLES) -> FloatArray:
    """The full-window kernels as one banded ``(block + N - 1, 2 block)`` matrix.

    Column ``j`` holds the ``N``-sample value kernel and column ``block + j`` the slope kernel,
    both in rows ``j .. j + N - 1``: a row of ``block + N - 1`` consecutive samples times the
    matrix gives the value and slope sums of the ``block`` windows that end in its last
    ``block`` samples. Read-only, shared.
    """
    kern = filter_kernels(window_samples, order)[-1]
    n = window_samples
    mat = np.zeros((block + n - 1, 2 * block))
    for j in range(block):
        mat[j:j + n, j] = kern.value
        mat[j:j + n, block + j] = kern.slope
    mat.setflags(write=False)
    return mat


def full_window_sums(rows: FloatArray, window_samples: int, order: int
                     ) -> tuple[FloatArray, FloatArray]:
    """``sum(h_k w_k)`` and ``sum(g_k w_k)`` over every full window of each row of ``rows``.

    ``rows`` is ``(r, n)`` with ``n >= N``; the results are ``(r, n - N + 1)``, column ``c`` for
    the window of samples ``c .. c + N - 1`` (what ``np.convolve(row, kernel[::-1], 'valid')``
    gives). The windows are cut into blocks of :data:`FILTER_BLOCK_SAMPLES` consecutive
    outputs; each block is one row of a strided view of the samples times
    :func:`banded_kernel_matrix`, so one matrix product serves all rows and both kernels
    instead of ``2 r`` convolutions: ~3x faster on a 3 h trip (numpy's convolution takes one
    short dot product per output). The sums agree with the convolutions and with the
    streaming ring's products to rounding (~1e-11 relative for the fitted step of a 3 h
    segment's times, whose terms are ~1e4 s).
    """
    mat = banded_kernel_matrix(window_samples, order)
    block = mat.shape[1] // 2
    r, n = rows.shape
    n_out = n - window_samples + 1
    blocks = -(-n_out // block)
    padded = np.zeros((r, blocks * block + window_samples - 1))
    padded[:, :n] = rows
    item = padded.strides[1]
    windows = np.lib.stride_tricks.as_strided(
        padded, (r, blocks, block + window_samples - 1),
        (padded.strides[0], block * item, item), writeable=False)
    sums = np.matmul(windows, mat)  # (r, blocks, 2 block): value sums, then slope sums
    value = sums[:, :, :block].reshape(r, blocks * block)[:, :n_out]
    slope = sums[:, :, block:].reshape(r, blocks * block)[:, :n_out]
    return value, slope


def _compute_ring_matrices(kernels: tuple[FilterKernel, ...]) -> tuple[FloatArray, ...]:
    n = len(kernels)
    out = []
    for m, kern in enumerate(kernels, start=1):  # growing windows: columns 0..m-1
        mat = np.zeros((n, 3))
        mat[:m, 0] = kern.value
        mat[:m, 1] = kern.slope
        if m > 1:
            mat[m - 1, 2] = 1.0
            mat[0, 2] = -1.0
        out.append(mat)
    full = kernels[-1]
    for i in range(n):  # full windows, newest sample in column i
        mat = np.zeros((n, 3))
        cols = (np.arange(n) + i + 1) % n  # column of the k-th oldest sample
        mat[cols, 0] = full.value
        mat[cols, 1] = full.slope
        if n > 1:
            mat[i, 2] = 1.0
            mat[(i + 1) % n, 2] = -1.0
        out.append(mat)
    for mat in out:
        mat.setflags(write=False)
    return tuple(out)


def _compute_kernels(window_samples: int, order: int) -> list[FilterKernel]:
    out = []
    for n in range(1, window_samples + 1):
        if n == 1:
            out.append(FilterKernel((1.0,), (0.0,), 0.0))
            continue
        k = np.arange(n, dtype=np.float64) - 0.5 * (n - 1)
        value = np.linalg.pinv(np.vander(k, min(2, n - 1) + 1, increasing=True))[0]
        slope = np.linalg.pinv(np.vander(k, max(1, min(order, n - 1)) + 1, increasing=True))[1]
        out.append(FilterKernel(tuple(value.tolist()), tuple(slope.tolist()),
                                float(np.sqrt(np.sum(slope * slope)))))
    return out


@dataclass
class EnergyTotals:
    """Cumulative energy [J]: discharged and regenerated (positive magnitude) kept apart."""

    discharged_j: float = 0.0
    regenerated_j: float = 0.0

    @property
    def net_j(self) -> float:
        """Discharged minus regenerated [J]."""
        return self.discharged_j - self.regenerated_j

    def add(self, power_w: float, dt_s: float) -> None:
        """Add ``power_w`` held for ``dt_s``."""
        if power_w >= 0.0:
            self.discharged_j += power_w * dt_s
        else:
            self.regenerated_j -= power_w * dt_s

    def add_corrected(self, power_w: float, probe_w: float, dt_s: float) -> None:
        """Add ``power_w`` held for ``dt_s`` plus the noise-bias correction of a probe sample.

        ``probe_w`` is the model at the acceleration plus (or minus: the sign alternates) its
        noise std; on every second sample the correction ``2 (f(P) - f(P_probe))`` of each
        direction ``f`` is added: on average over the alternating pairs it is twice
        ``f(P) - (f(P+) + f(P-)) / 2``, the two-point noise bias, once per two samples.
        """
        pos = power_w if power_w > 0.0 else 0.0
        neg = -power_w if power_w < 0.0 else 0.0
        pos_p = probe_w if probe_w > 0.0 else 0.0
        neg_p = -probe_w if probe_w < 0.0 else 0.0
        self.discharged_j += (3.0 * pos - 2.0 * pos_p) * dt_s
        self.regenerated_j += (3.0 * neg - 2.0 * neg_p) * dt_s


@dataclass
class Counters:
    """Rejected and otherwise notable samples since the start (or the last reset)."""

    velocity_accepted: int = 0
    velocity_rejected: int = 0
    power_accepted: int = 0
    power_rejected: int = 0
    weather_rejected: int = 0
    gaps: int = 0
    last_reject_reason: str = ''
    #: Velocity samples rejected as negative (see ``plausibility.speed_sign_inverted``).
    negative_speed: int = 0
    #: Accepted power samples that are exactly 0 (a logger clipping negative values).
    power_zero: int = 0
    #: Time the measured power regenerated while the speed read standstill [s]
    #: (``plausibility.standstill_regen``, summed as the samples come).
    standstill_regen_s: float = 0.0

    @property
    def rejected(self) -> int:
        """All rejected samples."""
        return self.velocity_rejected + self.power_rejected + self.weather_rejected


#: Unit mix-ups of the weather inputs, per input: (unit, conversion to the expected unit).
_WEATHER_UNITS: dict[str, tuple[tuple[str, Callable[[float], float]], ...]] = {
    'temperature': (('kelvin', lambda x: x - 273.15),
                    ('degrees Fahrenheit', lambda x: (x - 32.0) * 5.0 / 9.0)),
    'pressure': (('hPa', lambda x: 100.0 * x), ('kPa', lambda x: 1000.0 * x),
                 ('bar', lambda x: 1.0e5 * x)),
    # A fraction a little above 1 is a saturated sensor (fog), not percent.
    'relative humidity': (('percent', lambda x: x / 100.0 if x > 1.5 else math.nan),),
}


def weather_unit_hint(what: str, value: float, bounds: tuple[float, float]) -> str:
    """``' (in kelvin?)'`` etc. when a rejected weather value converted from a common wrong
    unit would lie inside ``bounds`` ('' otherwise): temperature in K or degF (degC expected),
    pressure in hPa, kPa or bar (Pa), humidity in percent (a fraction, as
    ``sensor_msgs/RelativeHumidity``)."""
    if not math.isfinite(value):
        return ''
    for unit, convert in _WEATHER_UNITS.get(what, ()):
        if bounds[0] <= convert(value) <= bounds[1]:
            return f' (in {unit}?)'
    return ''


def reject_speed_reason(t_s: float, v_mps: float, settings: FilterSettings) -> str:
    """Why a speed sample is unusable on its own ('' if it is usable)."""
    if not math.isfinite(t_s):
        return 'non-finite velocity stamp'
    if not math.isfinite(v_mps):
        return 'non-finite speed'
    if v_mps <= -settings.negative_speed_tolerance_mps:
        return f'negative speed {v_mps:.3g} m/s'
    if v_mps > settings.max_speed_mps:
        return f'absurd speed {v_mps:.3g} m/s'
    return ''


@dataclass(slots=True)
class SampleResult:
    """What one accepted speed sample produced (the model is evaluated at ``t_model_s``)."""

    t_s: float
    t_model_s: float
    predicted_power_w: float
    speed_mps: float
    accel_mps2: float
    position_m: float
    grade: float
    restarted: bool
    #: The filter's own power (order ``estimator.filter_polynomial_order``), that of the
    #: energies; ``predicted_power_w`` is the published one (see the module docstring).
    filter_power_w: float


@dataclass
class StreamingEstimator:
    """One-sample-at-a-time estimator with the node's state (see module docstring)."""

    model: VehicleModel
    route: Route | None = None
    settings: FilterSettings = field(default_factory=FilterSettings)

    def __post_init__(self) -> None:
        self._temperature_c: float | None = None
        self._pressure_pa: float | None = None
        self._humidity: float | None = None
        self.rho_kg_m3 = air_density_scalar(STANDARD_TEMPERATURE_C, STANDARD_PRESSURE_PA,
                                            STANDARD_RELATIVE_HUMIDITY)
        self.reset()

    @classmethod
    def from_settings(cls, settings: Settings) -> StreamingEstimator:
        """Build model, route and filter settings from typed settings (no I/O)."""
        return cls(model=VehicleModel.from_settings(settings), route=settings.route.route,
                   settings=FilterSettings.from_settings(settings.estimator))

    # ---- state -------------------------------------------------------------------------
    _SHARED = ('model', 'route', 'settings')

    def snapshot(self) -> dict[str, Any]:
        """A copy of the trip state (filter, position, energies, counters, weather).

        Model, route and settings are shared, not copied. :meth:`restore` undoes every sample
        processed since (the live estimator uses it to take back an outlier stamp).
        """
        return {k: copy.copy(v) for k, v in self.__dict__.items() if k not in self._SHARED}

    def restore(self, state: dict[str, Any]) -> None:
        """Return to a :meth:`snapshot` (which stays usable)."""
        self.__dict__.update({k: copy.copy(v) for k, v in state.items()})

    def reset(self) -> None:
        """Forget the trip: filter, noise estimate, position, energies, counters (weather kept)."""
        n = self.settings.filter_window_samples
        order = self.settings.polynomial_order
        self._kernels = filter_kernels(n, order)
        orders = power_orders(order, self.settings.power_order_selection)
        # The ring product's columns 3, ...: the published power's candidate slopes.
        self._ring_kernels = ring_kernel_matrices_with(n, order, orders[1:])
        self._selector = OrderSelector(orders)
        self._selecting = len(orders) > 1
        self._dpda = 0.0  # the model's dP/da at the last variance probe [W s^2/m]
        # The filter's window (see ring_kernel_matrices): row 0 the sample times minus the
        # segment start [s], row 1 the accepted (clamped) speeds [m/s].
        self._ring: FloatArray = np.zeros((2, n))
        self._t_segment = 0.0
        self._t_model_last: float | None = None
        self._seg_count = 0  # accepted samples in the segment before this one
        # For the noise estimate: the two intervals and the two speeds before the newest sample
        # (d1, d2, v0, v1 of the third difference; valid from the segment's 4th sample on).
        self._noise_state = (0.0, 0.0, 0.0, 0.0)
        self._noise_sum = 0.0
        self._noise_count = 0
        self.t_last_s: float | None = None
        self.filter_lag_s = 0.0  # newest sample time - the time its prediction refers to
        self.v_last_mps = 0.0
        self.t_moving_s = -_INF  # the last speed sample that did not read standstill
        self.position_m = 0.0
        self.distance_m = 0.0
        self.predicted = EnergyTotals()
        self.measured = EnergyTotals()
        self.compared_predicted = EnergyTotals()
        self.compared_measured = EnergyTotals()
        self.compared_s = 0.0
        self.predicted_s = 0.0
        # Prediction intervals awaiting the measured power that covers them:
        # (t_start, t_end, discharged_j, regenerated_j), in measured-power time.
        self._pending: deque[tuple[float, float, float, float]] = deque()
        # Bridged measured hold intervals (t_start, t_end, power_w) and gaps (t_start, t_end).
        self._holds: deque[tuple[float, float, float]] = deque()
        self._power_gaps: deque[tuple[float, float]] = deque()
        self.power_t_first_s: float | None = None
        self.power_t_last_s: float | None = None
        self.last_measured_power_w: float | None = None
        self.last_predicted_power_w: float | None = None
        self.counters = Counters()

    @property
    def window_full(self) -> bool:
        """True once the derivative filter holds N samples since its last restart."""
        return self._seg_count >= self.settings.filter_window_samples

    @property
    def speed_noise_std_mps(self) -> float:
        """Speed noise std [m/s] estimated from the data so far (prior-weighted)."""
        prior = self.settings.speed_noise_mps
        var = ((NOISE_PRIOR_SAMPLES * prior * prior + self._noise_sum / THIRD_DIFF_VARIANCE)
               / (NOISE_PRIOR_SAMPLES + self._noise_count))
        return math.sqrt(var)

    @property
    def noise_samples(self) -> int:
        """Third differences that entered the noise estimate."""
        return self._noise_count

    # ---- weather -----------------------------------------------------------------------
    @property
    def weather_source(self) -> str:
        """'measured' (all three), 'partial' (some: standard values for the rest), 'standard'."""
        have = [x is not None for x in (self._temperature_c, self._pressure_pa, self._humidity)]
        return 'measured' if all(have) else ('partial' if any(have) else 'standard')

    def _update_rho(self) -> None:
        self.rho_kg_m3 = air_density_scalar(
            STANDARD_TEMPERATURE_C if self._temperature_c is None else self._temperature_c,
            STANDARD_PRESSURE_PA if self._pressure_pa is None else self._pressure_pa,
            STANDARD_RELATIVE_HUMIDITY if self._humidity is None else self._humidity)

    def _weather_ok(self, value: float, bounds: tuple[float, float], what: str) -> bool:
        if math.isfinite(value) and bounds[0] <= value <= bounds[1]:
            return True
        self.counters.weather_rejected += 1
        self.counters.last_reject_reason = (f'{what} {value!r} outside {bounds}'
                                            + weather_unit_hint(what, value, bounds))
        return False

    def on_temperature(self, temperature_c: float) -> bool:
        """Ambient temperature [degC]; False (counted) if implausible."""
        if not self._weather_ok(temperature_c, TEMPERATURE_RANGE_C, 'temperature'):
            return False
        self._temperature_c = temperature_c
        self._update_rho()
        return True

    def on_pressure(self, pressure_pa: float) -> bool:
        """Ambient static pressure [Pa]; False (counted) if implausible."""
        if not self._weather_ok(pressure_pa, PRESSURE_RANGE_PA, 'pressure'):
            return False
        self._pressure_pa = pressure_pa
        self._update_rho()
        return True

    def on_humidity(self, relative_humidity: float) -> bool:
        """Relative humidity [0..1]; False (counted) if implausible."""
        if not self._weather_ok(relative_humidity, HUMIDITY_RANGE, 'relative humidity'):
            return False
        self._humidity = relative_humidity
        self._update_rho()
        return True

    # ---- measured power ----------------------------------------------------------------
    def on_power(self, t_s: float, power_w: float) -> bool:
        """Measured DC power [W] at ``t_s``; accumulates measured energy. False if rejected."""
        reason = ''
        if not (math.isfinite(t_s) and math.isfinite(power_w)):
            reason = 'non-finite dc_power sample'
        elif abs(power_w) > self.settings.max_abs_power_w:
            reason = f'dc_power spike {power_w:.3g} W'
        elif self.power_t_last_s is not None and t_s < self.power_t_last_s:
            # Equal times are kept (dt = 0): a Float64 has no stamp, and two samples received
            # between two ticks of a simulated clock share one receive time.
            reason = 'dc_power time going backwards'
        if reason:
            self.counters.power_rejected += 1
            self.counters.last_reject_reason = reason
            return False
        t_prev = self.power_t_last_s
        if t_prev is not None:
            dt = t_s - t_prev
            if dt <= self.settings.max_gap_s:
                self.measured.add(power_w, dt)
                if dt > 0.0:
                    self._holds.append((t_prev, t_s, power_w))
                if power_w < -STANDSTILL_REGEN_W:
                    self._standstill_regen(t_s, dt)
            else:
                self._power_gaps.append((t_prev, t_s))
        else:
            self.power_t_first_s = t_s
        self.power_t_last_s = t_s
        if self._pending:
            self._settle(t_s)
        self.last_measured_power_w = power_w
        self.counters.power_accepted += 1
        if power_w == 0.0:
            self.counters.power_zero += 1
        return True

    def _standstill_regen(self, t_s: float, dt_s: float) -> None:
        """Count a regenerating power sample if the speed reads standstill (the streaming twin
        of :func:`busenergy_ros.core.plausibility.standstill_regen`)."""
        t_v = self.t_last_s
        if (t_v is not None and self.v_last_mps < STANDSTILL_READ_MPS
                and t_v <= t_s and t_s - t_v <= self.settings.max_gap_s
                and t_s - self.t_moving_s >= STANDSTILL_EDGE_S):
            self.counters.standstill_regen_s += dt_s

    # ---- speed -------------------------------------------------------------------------
    def _speed_reject(self, t_s: float, v_mps: float) -> None:
        """Count a rejected speed sample with its reason (the fast check failed)."""
        reason = reject_speed_reason(t_s, v_mps, self.settings)
        if not reason:
            reason = 'velocity stamp not increasing'
        self.counters.velocity_rejected += 1
        self.counters.last_reject_reason = reason
        if math.isfinite(t_s) and v_mps <= -self.settings.negative_speed_tolerance_mps:
            self.counters.negative_speed += 1  # (a NaN speed fails the comparison)

    def on_velocity(self, t_s: float, v_mps: float) -> SampleResult | None:
        """Process one speed sample; the prediction, or None if the sample was rejected.

        Plain float arithmetic except for one numpy call, the window's dot products (a single
        ``(2, N) @ (N, 3)`` product, see :func:`ring_kernel_matrices`): the node calls this
        for every ``velocity`` message.
        """
        settings = self.settings
        t_last = self.t_last_s
        # Accepted iff the stamp is finite and after the last one and the speed is finite and
        # plausible (NaN fails every comparison); the reason is worked out only on rejection.
        if not (-settings.negative_speed_tolerance_mps < v_mps <= settings.max_speed_mps
                and -_INF < t_s < _INF and (t_last is None or t_s > t_last)):
            self._speed_reject(t_s, v_mps)
            return None
        v = v_mps if v_mps > 0.0 else 0.0
        v_prev = self.v_last_mps
        if t_last is None or t_s - t_last > settings.max_gap_s:
            restarted = True
            if t_last is not None:
                self.counters.gaps += 1
            self._ring.fill(0.0)
            self._t_segment = t_seg = t_s
            self._t_model_last = None
            self._dpda = 0.0
            count = 0
            dt = 0.0
        else:
            restarted = False
            dt = t_s - t_last
            step = 0.5 * (v_prev + v) * dt
            self.position_m += step
            self.distance_m += step
            t_seg = self._t_segment
            count = self._seg_count  # accepted samples in the segment before this one
        self._seg_count = count + 1
        n = len(self._kernels)
        slot = count % n  # the ring's column of this sample
        ring = self._ring
        ring[0, slot] = t_s - t_seg
        ring[1, slot] = v
        # The newest third difference v - 3 v_prev + 3 v1 - v0, moving and on a regular grid.
        d1, d2, v0, v1 = self._noise_state
        self._noise_state = (d2, dt, v1, v_prev)
        if (count >= 3 and v0 > NOISE_MIN_SPEED_MPS and v1 > NOISE_MIN_SPEED_MPS
                and v_prev > NOISE_MIN_SPEED_MPS and v > NOISE_MIN_SPEED_MPS
                and not max(d1, d2, dt) > NOISE_MAX_DT_RATIO * min(d1, d2, dt)):
            d = v - 3.0 * v_prev + 3.0 * v1 - v0
            self._noise_sum += d * d
            self._noise_count += 1
        # The filter: the window's dot products as one product with the slot's kernel matrix.
        if count < n:  # growing window after a segment start
            size = count + 1
            kernels = self._ring_kernels[count]
        else:
            size = n
            kernels = self._ring_kernels[n + slot]
        # Row 0: model time, fitted step, span (then the candidate slopes' steps); row 1:
        # speed, slope, - (then the candidate slopes).
        sums_x, sums_v = ring.dot(kernels).tolist()
        x_model, step_s, span_s = sums_x[0], sums_x[1], sums_x[2]
        v_hat, slope_v = sums_v[0], sums_v[1]
        if size > 1:
            mean_step_s = span_s / (size - 1)
            if step_s < 0.5 * mean_step_s:  # pathological timing: use the mean period
                step_s = mean_step_s
            a_hat = slope_v / step_s
        else:
            mean_step_s = 1.0
            a_hat = 0.0
        if v_hat < 0.0:
            v_hat = 0.0
        t_model = t_seg + x_model
        s_model = self.position_m + (t_model - t_s) * v_hat
        route = self.route
        grade = route.grade_scalar(s_model) if route is not None else 0.0
        rho = self.rho_kg_m3
        if (count & 1 == 0 and size > 1 and v_hat >= STANDSTILL_SPEED_MPS
                and (settings.variance_correction or self._selecting)):
            prior = settings.speed_noise_mps
            sigma_a = (math.sqrt((NOISE_PRIOR_SAMPLES * prior * prior
                                  + self._noise_sum / THIRD_DIFF_VARIANCE)
                                 / (NOISE_PRIOR_SAMPLES + self._noise_count))
                       * self._kernels[size - 1].slope_norm / step_s)
            probed = sigma_a > 0.0
        else:
            probed = False
        if probed:
            delta = sigma_a if count & 2 == 0 else -sigma_a
            power, probe = self.model.power_probe_scalar(v_hat, a_hat, delta, grade, rho)
            self._dpda = dpda = (probe - power) / delta
        else:
            power = self.model.power_scalar(v_hat, a_hat, grade, rho)
            dpda = self._dpda
        corrected = probed and settings.variance_correction
        lag = settings.power_lag_s
        published = power
        if self._selecting:  # the published power's order (see published_power, its twin)
            selector = self._selector
            if probed and count % SELECT_EVERY_SAMPLES == 0:
                p_meas = self._measured_at(t_model + lag)
                if p_meas is not None:
                    errors = [power - p_meas]
                    for col in range(3, len(sums_x)):
                        st = sums_x[col]
                        if st < 0.5 * mean_step_s:
                            st = mean_step_s
                        errors.append(power + dpda * (sums_v[col] / st - a_hat) - p_meas)
                    selector.add(errors)
            k = selector.choice
            if k and size > 1 and v_hat >= STANDSTILL_SPEED_MPS:
                st = sums_x[k + 2]
                if st < 0.5 * mean_step_s:
                    st = mean_step_s
                published = power + dpda * (sums_v[k + 2] / st - a_hat)
        t_prev = self._t_model_last
        if t_prev is not None:
            held = t_model - t_prev
            if held < 0.0:
                held = 0.0
            pos = power if power > 0.0 else 0.0
            neg = -power if power < 0.0 else 0.0
            if corrected:
                # EnergyTotals.add_corrected, inline.
                pos = 3.0 * pos - 2.0 * (probe if probe > 0.0 else 0.0)
                neg = 3.0 * neg - 2.0 * (-probe if probe < 0.0 else 0.0)
            e_pos = pos * held
            e_neg = neg * held
            pred = self.predicted
            d0, r0 = pred.discharged_j, pred.regenerated_j
            d_new = d0 + e_pos
            r_new = r0 + e_neg
            pred.discharged_j = d_new
            pred.regenerated_j = r_new
            if held > 0.0:
                self.predicted_s += held
                # Queued for the common basis (in measured-power time), settled at once if the
                # measured power covers it; the oldest is left out after MAX_PENDING_INTERVALS.
                pending = self._pending
                pending.append((t_prev + lag, t_model + lag, d_new - d0, r_new - r0))
                if len(pending) > MAX_PENDING_INTERVALS:
                    pending.popleft()
                t_power = self.power_t_last_s
                if t_power is not None:
                    self._settle(t_power)
        self._t_model_last = t_model
        self.filter_lag_s = t_s - t_model
        self.t_last_s = t_s
        self.v_last_mps = v
        if v >= STANDSTILL_READ_MPS:
            self.t_moving_s = t_s
        self.last_predicted_power_w = published
        self.counters.velocity_accepted += 1
        return SampleResult(t_s, t_model + lag, published, v_hat, a_hat, s_model, grade,
                            restarted, power)

    def _measured_at(self, t_s: float) -> float | None:
        """The measured power sample held over ``t_s`` (the first one at or after it, bridged
        from the one before), if it has arrived (None otherwise). A sample within
        :data:`PAIRING_TIE_S` before ``t_s`` counts as at it: on regular stamps a model time
        falls on a sample, and its last bit must not choose."""
        t_s -= PAIRING_TIE_S
        t_power = self.power_t_last_s
        if t_power is None or t_power < t_s:
            return None
        for t0, t1, p in reversed(self._holds):
            if t0 < t_s:
                return p if t_s <= t1 else None
        return None

    @property
    def power_order(self) -> int:
        """The slope order the published power takes now (``estimator.power_order_selection``)."""
        return self._selector.order

    @property
    def power_order_selector(self) -> OrderSelector:
        """The published power's order selection (candidates, squared errors, pairs)."""
        return self._selector

    def _settle(self, t_power_s: float) -> None:
        """Compare every pending interval that ends at or before the newest power sample.

        An interval counts for both bases if the measured power covers it whole (after the
        first power sample, no gap inside); its measured energy is the integral of the held
        power samples over it. Otherwise it is left out of both.
        """
        pending, holds, gaps = self._pending, self._holds, self._power_gaps
        t_first = self.power_t_first_s
        while pending and pending[0][1] <= t_power_s:
            t0, t1, e_pos, e_neg = pending.popleft()
            while holds and holds[0][1] <= t0:
                holds.popleft()
            while gaps and gaps[0][1] <= t0:
                gaps.popleft()
            if t_first is None or t0 < t_first or (gaps and gaps[0][0] < t1):
                continue
            m_pos = m_neg = 0.0
            for h0, h1, p in holds:
                if h0 >= t1:
                    break
                overlap = (h1 if h1 < t1 else t1) - (h0 if h0 > t0 else t0)
                if p >= 0.0:
                    m_pos += p * overlap
                else:
                    m_neg -= p * overlap
            self.compared_predicted.discharged_j += e_pos
            self.compared_predicted.regenerated_j += e_neg
            self.compared_measured.discharged_j += m_pos
            self.compared_measured.regenerated_j += m_neg
            self.compared_s += t1 - t0


# ---- whole-trip (vectorised) evaluation ----------------------------------------------------
@dataclass
class TripPrediction:
    """Per-sample results of :func:`predict_trip` (arrays over the accepted speed samples).

    ``t_model_s`` includes ``estimator.power_lag_s``; ``held_s`` is the model time each
    prediction holds (0 at a segment start); ``discharged_j`` and ``regenerated_j`` are each
    sample's (variance-corrected) contributions, whose sums are ``predicted``.
    """

    accepted: npt.NDArray[np.bool_]  # over the input samples
    t_s: FloatArray
    t_model_s: FloatArray
    speed_mps: FloatArray
    accel_mps2: FloatArray
    position_m: FloatArray
    grade: FloatArray
    rho_kg_m3: FloatArray
    power_w: FloatArray
    restarted: npt.NDArray[np.bool_]
    predicted: EnergyTotals
    held_s: FloatArray
    speed_noise_mps: FloatArray
    discharged_j: FloatArray
    regenerated_j: FloatArray
    distance_m: FloatArray  # trapezoidal integral of the accepted speed up to each sample
    position_in_segment: npt.NDArray[np.intp]
    #: With the published power's order selection on: the samples with a variance probe
    #: (every second one while moving), the model there at ``a + probe_delta_mps2`` [W] and
    #: that signed step [m/s^2] (empty otherwise; :func:`published_power` takes dP/da from them).
    probe_rows: npt.NDArray[np.intp]
    probe_w: FloatArray
    probe_delta_mps2: FloatArray


def accept_speed_samples(t_s: FloatArray, v_mps: FloatArray,
                         settings: FilterSettings) -> npt.NDArray[np.bool_]:
    """Vectorised twin of the streaming acceptance rule (validity and increasing stamps)."""
    with np.errstate(invalid='ignore'):
        valid = (np.isfinite(t_s) & np.isfinite(v_mps)
                 & (v_mps > -settings.negative_speed_tolerance_mps)
                 & (v_mps <= settings.max_speed_mps))
    if valid.all() and (t_s.size < 2 or bool((t_s[1:] > t_s[:-1]).all())):
        return valid  # every sample valid and the stamps strictly increasing: all accepted
    t_valid = np.where(valid, t_s, -np.inf)
    prior_max = np.concatenate(([-np.inf], np.maximum.accumulate(t_valid)[:-1]))
    accepted: npt.NDArray[np.bool_] = valid & (t_s > prior_max)
    return accepted


@dataclass
class FilterOutput:
    """Vectorised filter results over the accepted samples (see :func:`filter_vectorized`)."""

    speed_mps: FloatArray
    accel_mps2: FloatArray
    t_model_s: FloatArray  # without power_lag_s
    accel_std_mps2: FloatArray
    speed_noise_mps: FloatArray
    position_in_segment: npt.NDArray[np.intp]


def speed_noise_vectorized(t_s: FloatArray, v_mps: FloatArray, pos_in_segment: npt.NDArray[
        np.intp], prior_mps: float) -> FloatArray:
    """Vectorised twin of the streaming noise estimate (value after each sample) [m/s]."""
    n = len(t_s)
    # The running count in integers: exact, and its cumsum ~8x faster than one into floats.
    count = np.zeros(n, dtype=np.int64)
    total: FloatArray = np.zeros(n)
    if n >= 4:
        v0, v1, v2, v3 = v_mps[:-3], v_mps[1:-2], v_mps[2:-1], v_mps[3:]
        dt = np.diff(t_s)
        d1, dd2, d3 = dt[:-2], dt[1:-1], dt[2:]
        lo = np.minimum(np.minimum(d1, dd2), d3)
        hi = np.maximum(np.maximum(d1, dd2), d3)
        moving = v_mps > NOISE_MIN_SPEED_MPS
        ok = moving[:-3] & moving[1:-2]
        ok &= moving[2:-1]
        ok &= moving[3:]
        ok &= pos_in_segment[3:] >= 3
        lo *= NOISE_MAX_DT_RATIO
        ok &= ~(hi > lo)
        d = v3 - 3.0 * v2
        d += 3.0 * v1
        d -= v0
        d *= d
        d *= ok  # 0 where the third difference does not count
        np.cumsum(d, out=total[3:])
        np.cumsum(ok, out=count[3:])
    total /= THIRD_DIFF_VARIANCE
    total += NOISE_PRIOR_SAMPLES * prior_mps * prior_mps
    total /= count + NOISE_PRIOR_SAMPLES  # the count as float64 exactly (far below 2**53)
    out: FloatArray = np.sqrt(total, out=total)
    return out


def filter_vectorized(t_s: FloatArray, v_mps: FloatArray, restarted: npt.NDArray[np.bool_],
                      settings: FilterSettings) -> FilterOutput:
    """Vectorised twin of the streaming speed/acceleration filter (see module docstring).

    Full windows (the bulk of a trip) are one banded matrix product over the whole trip with
    the ``N``-sample kernels (:func:`full_window_sums`); the few samples near a segment start,
    whose windows are shorter, are then recomputed with their own kernels in one pass.
    """
    n = len(t_s)
    window = settings.filter_window_samples
    kernels = filter_kernels(window, settings.polynomial_order)
    idx = np.arange(n)
    starts = np.flatnonzero(restarted)  # restarted[0] is True: the trip starts a segment
    if len(starts) <= 1:  # one segment (the usual case)
        pos = idx
        t_seg: FloatArray | float = float(t_s[0]) if n else 0.0
    else:
        lengths = np.diff(starts, append=n)
        pos = idx - np.repeat(starts, lengths)
        t_seg = np.repeat(t_s[starts], lengths)
    x = t_s - t_seg
    v_hat = np.empty(n)
    x_model = np.empty(n)
    slope_v = np.empty(n)
    step = np.empty(n)
    mean_step = np.empty(n)
    norm = np.empty(n)
    full = window - 1  # rows from here on may hold a full window
    if window > 1 and n >= window:
        kern = kernels[window - 1]
        # Samples i - N + 1 .. i: column i - N + 1 of the full-window sums.
        value, slope = full_window_sums(np.stack((v_mps, x)), window,
                                        settings.polynomial_order)
        v_hat[full:] = value[0]
        x_model[full:] = value[1]
        slope_v[full:] = slope[0]
        step[full:] = slope[1]
        np.subtract(x[full:], x[:n - full], out=mean_step[full:])
        mean_step[full:] /= full
        norm[full:] = kern.slope_norm
    # Shorter windows (a segment's first N - 1 samples), all at once, as the streaming ring
    # computes them: the segment's first N samples times the growing-window matrix of the
    # row's size (ring_kernel_matrices; the samples after the row get zero weight), which
    # gives the value and slope sums and the span.
    part = np.flatnonzero(pos < full) if window > 1 else idx
    if part.size:
        size = pos[part] + 1  # 1 .. N - 1 samples (N = 1: 1)
        growing = np.stack(ring_kernel_matrices(window, settings.polynomial_order)[:window])
        cols = (part - pos[part])[:, None] + np.arange(window)[None, :]
        np.minimum(cols, n - 1, out=cols)  # beyond the trip end (weight 0)
        mats = growing[size - 1]  # (rows, N, 3)
        sums_x = np.einsum('ij,ijk->ik', x[cols], mats)
        sums_v = np.einsum('ij,ijk->ik', v_mps[cols], mats)
        v_hat[part] = sums_v[:, 0]
        slope_v[part] = sums_v[:, 1]
        x_model[part] = sums_x[:, 0]
        single = size == 1  # the segment's first sample: speed as is, no slope
        step[part] = np.where(single, 1.0, sums_x[:, 1])
        mean_step[part] = np.where(single, 1.0, sums_x[:, 2] / np.maximum(size - 1, 1))
        norm[part] = np.array([kern.slope_norm for kern in kernels])[size - 1]
    # Pathological timing: the mean period instead of the fitted one.
    np.copyto(step, mean_step, where=step < 0.5 * mean_step)
    accel = np.divide(slope_v, step, out=slope_v)  # 0 / 1 = 0 for single samples
    noise = speed_noise_vectorized(t_s, v_mps, pos, settings.speed_noise_mps)
    accel_std = noise * norm
    accel_std /= step  # 0 for single samples (norm 0, step 1)
    np.maximum(v_hat, 0.0, out=v_hat)
    x_model += t_seg
    return FilterOutput(v_hat, accel, x_model, accel_std, noise, pos)


def nearest_samples(t_query: FloatArray, t_s: FloatArray, values: FloatArray,
                    max_dt_s: float) -> FloatArray:
    """Value of the sample nearest in time to each query (NaN if none within ``max_dt_s``).

    Distances within :data:`PAIRING_TIE_S` count as equal: a query half-way between two
    samples takes the earlier one, and a sample ``max_dt_s`` away counts. Regular stamps
    (a simulator's, a generator's) put a model time exactly half-way or exactly ``max_dt_s``
    away, where the last bit of the model time -- which the streaming and the vectorised
    estimators round differently -- would otherwise pick the sample.
    """
    if len(t_s) == 0:
        return np.full(len(t_query), np.nan)
    limit = max_dt_s + PAIRING_TIE_S
    if len(t_s) == 1:
        single: FloatArray = np.where(np.abs(t_s[0] - t_query) <= limit, values[0], np.nan)
        return single
    hi = np.clip(np.searchsorted(t_s, t_query), 1, max(len(t_s) - 1, 1))
    lo = hi - 1
    pick = np.where(np.abs(t_s[hi] - t_query) < np.abs(t_query - t_s[lo]) - PAIRING_TIE_S, hi,
                    lo)
    out: FloatArray = np.where(np.abs(t_s[pick] - t_query) <= limit, values[pick], np.nan)
    return out


def weather_at(t_query_s: FloatArray, t_s: FloatArray, values: FloatArray,
               bounds: tuple[float, float], standard: float) -> FloatArray:
    """Zero-order hold of the latest plausible weather sample at or before each query time."""
    ok = np.isfinite(values) & (values >= bounds[0]) & (values <= bounds[1])
    t_ok, v_ok = t_s[ok], values[ok]
    if len(t_ok) == 0:
        return np.full(len(t_query_s), standard)
    idx = np.searchsorted(t_ok, t_query_s, side='right') - 1
    out: FloatArray = np.where(idx >= 0, v_ok[np.maximum(idx, 0)], standard)
    return out


def rho_at(t_query_s: FloatArray, temperature: tuple[FloatArray, FloatArray] | None = None,
           pressure: tuple[FloatArray, FloatArray] | None = None,
           humidity: tuple[FloatArray, FloatArray] | None = None) -> FloatArray:
    """Air density [kg/m^3] at query times from (times, values) weather series (held)."""
    empty = (np.empty(0), np.empty(0))
    temp = weather_at(t_query_s, *(temperature or empty), TEMPERATURE_RANGE_C,
                      STANDARD_TEMPERATURE_C)
    pres = weather_at(t_query_s, *(pressure or empty), PRESSURE_RANGE_PA, STANDARD_PRESSURE_PA)
    hum = weather_at(t_query_s, *(humidity or empty), HUMIDITY_RANGE,
                     STANDARD_RELATIVE_HUMIDITY)
    return air_density_kg_m3(temp, pres, hum)


def predict_trip(model: VehicleModel, t_s: npt.ArrayLike, v_mps: npt.ArrayLike,
                 rho_kg_m3: npt.ArrayLike | float, route: Route | None = None,
                 settings: FilterSettings | None = None) -> TripPrediction:
    """Evaluate a whole trip at once (vectorised twin of :class:`StreamingEstimator`).

    Args:
        model: The vehicle model.
        t_s: Speed sample times [s] (in arrival order).
        v_mps: Speed samples [m/s].
        rho_kg_m3: Air density per input sample [kg/m^3] or one value.
        route: Route for the grade, or None (flat).
        settings: Acceptance and filter settings.
    """
    settings = settings or FilterSettings()
    t_all = np.asarray(t_s, dtype=np.float64)
    v_all = np.asarray(v_mps, dtype=np.float64)
    accepted = accept_speed_samples(t_all, v_all, settings)
    rho_all = np.broadcast_to(np.asarray(rho_kg_m3, dtype=np.float64), t_all.shape)
    if accepted.all():  # the usual case: no copies
        t = t_all
        v = np.maximum(v_all, 0.0)
        rho = np.ascontiguousarray(rho_all)
    else:
        t = t_all[accepted]
        v = np.maximum(v_all[accepted], 0.0)
        rho = np.ascontiguousarray(rho_all[accepted])
    n = len(t)
    dt = np.diff(t, prepend=np.nan)
    restarted = ~(dt <= settings.max_gap_s)
    # Trapezoid per step, 0 at a segment start (the streaming twin adds nothing there).
    step = np.empty(n)
    if n:
        step[0] = 0.0
        np.add(v[:-1], v[1:], out=step[1:])
        step[1:] *= 0.5
        step[1:] *= dt[1:]
        np.copyto(step, 0.0, where=restarted)
    distance = np.cumsum(step)
    filt = filter_vectorized(t, v, restarted, settings)
    v_hat, a_hat, t_model = filt.speed_mps, filt.accel_mps2, filt.t_model_s
    position = t_model - t
    position *= v_hat
    position += distance
    grade = route.grade_at(position) if route is not None else np.zeros_like(t)
    power = model.power_w(v_hat, a_hat, grade, rho)
    held = np.diff(t_model, prepend=np.nan)
    np.maximum(held, 0.0, out=held)
    np.copyto(held, 0.0, where=restarted)
    pos_w = np.maximum(power, 0.0)
    neg_w = np.negative(power)
    np.maximum(neg_w, 0.0, out=neg_w)
    selecting = len(power_orders(settings.polynomial_order, settings.power_order_selection)) > 1
    corr = np.zeros(0, dtype=np.intp)
    probe = np.zeros(0)
    # published_power's dP/da: the probed samples, the probe power and its signed step.
    probes: tuple[npt.NDArray[np.intp], FloatArray, FloatArray] = (corr, probe, probe)
    if settings.variance_correction or selecting:
        pis = filt.position_in_segment
        corr = np.flatnonzero((pis & 1 == 0) & (filt.accel_std_mps2 > 0.0)
                              & (v_hat >= STANDSTILL_SPEED_MPS))
        if corr.size:
            delta = filt.accel_std_mps2.take(corr)
            np.copyto(delta, -delta, where=pis.take(corr) & 2 != 0)
            std = delta + a_hat.take(corr)  # the probe's acceleration: a_hat +- sigma_a
            probe = model.power_w(v_hat.take(corr), std, grade.take(corr), rho.take(corr))
            if selecting:  # (a copy: the correction below works on probe in place)
                probes = (corr, probe.copy(), delta)
    if settings.variance_correction and corr.size:
        probe_pos = np.maximum(probe, 0.0)
        probe_pos *= 2.0
        np.negative(probe, out=probe)
        np.maximum(probe, 0.0, out=probe)
        probe *= 2.0
        pos_c = pos_w.take(corr)
        pos_c *= 3.0
        pos_c -= probe_pos
        pos_w[corr] = pos_c
        neg_c = neg_w.take(corr)
        neg_c *= 3.0
        neg_c -= probe
        neg_w[corr] = neg_c
    e_pos = np.multiply(pos_w, held, out=pos_w)
    e_neg = np.multiply(neg_w, held, out=neg_w)
    totals = EnergyTotals(float(np.sum(e_pos)), float(np.sum(e_neg)))
    return TripPrediction(accepted, t, t_model + settings.power_lag_s, v_hat, a_hat, position,
                          grade, rho, power, restarted, totals, held, filt.speed_noise_mps,
                          e_pos, e_neg, distance, filt.position_in_segment, *probes)


def published_power(pred: TripPrediction, v_mps: FloatArray, settings: FilterSettings,
                    power_t_s: FloatArray, power_w: FloatArray,
                    n_received: npt.NDArray[np.intp]) -> tuple[FloatArray, OrderSelector]:
    """Vectorised twin of the streaming estimator's published power and its order selection.

    Args:
        pred: :func:`predict_trip` of the accepted speed samples ``v_mps`` [m/s].
        settings: The filter settings of ``pred``.
        power_t_s, power_w: The accepted measured power samples, in arrival order.
        n_received: Per accepted speed sample, the measured samples received before it.

    Returns:
        The published power per sample [W] and the final :class:`OrderSelector`.

    Every :data:`SELECT_EVERY_SAMPLES`-th sample of a segment that has a variance probe pairs
    each candidate's power, ``P + dP/da (a_order - a)``, with the measured sample held over its
    time if that has arrived; the selector's choice after a sample's pair serves that sample.
    """
    orders = power_orders(settings.polynomial_order, settings.power_order_selection)
    selector = OrderSelector(orders)
    power = pred.power_w
    n = len(power)
    if len(orders) == 1 or n == 0:
        return power, selector
    v = np.maximum(v_mps, 0.0)
    accels = [filter_vectorized(pred.t_s, v, pred.restarted,
                                dataclasses.replace(settings, polynomial_order=o)).accel_mps2
              for o in orders[1:]]
    a, pis = pred.accel_mps2, pred.position_in_segment
    # dP/da at each probe, held until the next one in the segment (0 before the first).
    probes = pred.probe_rows
    slope_at = np.zeros(n)
    slope_at[probes] = (pred.probe_w - power[probes]) / pred.probe_delta_mps2
    mark = pred.restarted.copy()
    mark[probes] = True
    dpda = slope_at[np.maximum.accumulate(np.where(mark, np.arange(n), 0))]
    rows = probes[pis[probes] % SELECT_EVERY_SAMPLES == 0]
    switches: list[tuple[int, int]] = []
    if rows.size and len(power_t_s):
        t = pred.t_model_s[rows] - PAIRING_TIE_S  # (a sample within the tie counts as at t)
        j = np.searchsorted(power_t_s, t, side='left')  # the sample held over t
        jc = np.clip(j, 1, len(power_t_s) - 1)
        ok = ((j >= 1) & (j < n_received[rows])
              & (power_t_s[jc] - power_t_s[jc - 1] <= settings.max_gap_s))
        rows, meas = rows[ok], power_w[j[ok]]
        p = power[rows]
        errors = np.stack([p - meas] + [p + dpda[rows] * (acc[rows] - a[rows]) - meas
                                        for acc in accels], axis=1)
        for row, err in zip(rows.tolist(), errors.tolist(), strict=True):
            before = selector.choice
            selector.add(err)
            if selector.choice != before:
                switches.append((row, selector.choice))
    if not switches:
        return power, selector
    choice = np.zeros(n, dtype=np.intp)
    for row, k in switches:
        choice[row:] = k
    out = power.copy()
    moving = (pis >= 1) & (pred.speed_mps >= STANDSTILL_SPEED_MPS)
    for k, acc in enumerate(accels, start=1):
        sel = np.flatnonzero((choice == k) & moving)
        out[sel] = power[sel] + dpda[sel] * (acc[sel] - a[sel])
    return out, selector


class ArrivalClock:
    """Sample times for a stream without stamps (``std_msgs/Float64``) from its receive times.

    A receive time carries the delivery jitter: under load, or with a simulated clock that
    advances in ticks, samples arrive in bursts and several share one receive time, so the
    energy integral ``sum(p_k (t_k - t_(k-1)))`` gives the wrong samples the time. This clock
    advances by the stream's own period instead — an exponential average (weight
    ``smoothing``) of the receive intervals — and stays within ``max_lag_s`` of the receive
    time (it is pulled back to that band, so it cannot drift). A receive time more than
    ``max_gap_s`` after the last one, or before it, restarts it at the receive time.
    """

    def __init__(self, smoothing: float = 1.0 / 16.0, max_lag_s: float = 0.5,
                 max_gap_s: float = 1.0) -> None:
        self.smoothing = smoothing
        self.max_lag_s = max_lag_s
        self.max_gap_s = max_gap_s
        self.reset()

    def reset(self) -> None:
        """Forget the stream (e.g. after a trip reset)."""
        self._t: float | None = None
        self._last_receive = 0.0
        self._period: float | None = None

    def stamp(self, receive_s: float) -> float:
        """The sample time [s] for a sample received at ``receive_s`` [s]."""
        t = self._t
        if (t is None or receive_s - self._last_receive > self.max_gap_s
                or receive_s < self._last_receive):
            self._t = receive_s
            self._last_receive = receive_s
            self._period = None
            return receive_s
        interval = receive_s - self._last_receive
        period = self._period
        period = interval if period is None else period + self.smoothing * (interval - period)
        self._period = period
        self._last_receive = receive_s
        t_new = t + period
        lo, hi = receive_s - self.max_lag_s, receive_s + self.max_lag_s
        t_new = lo if t_new < lo else (hi if t_new > hi else t_new)
        self._t = t_new
        return t_new
