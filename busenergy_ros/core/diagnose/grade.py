"""Grade located over distance: a regularized grade-correction profile and its stretches.

Grade is the one effect tied to a *place* (distance-fixed, repeats on every trip of the route);
every other effect is tied to time or to the vehicle. The profile regresses the residual on the
model's sensitivity ``dP/dgrade`` per bin of distance; significant stretches then get their own
constant grade (``effects.RoadGrade``).
"""
from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from busenergy_ros.core.diagnose.series import FloatArray, Series
from busenergy_ros.core.diagnose.spec import Spec, predict
from busenergy_ros.core.route import Route

GRADE_BIN_M = 10.0
GRADE_Z = 6.0
#: Hysteresis of the stretches (:func:`grade_windows`): a stretch is found where the profile
#: passes GRADE_Z sigma and extends while it stays beyond GRADE_Z_LOW sigma.
GRADE_Z_LOW = 3.0
GRADE_MIN = 0.012
GRADE_MIN_LENGTH_M = 40.0
#: Least share of the profile's bins left to estimate its spread from (:func:`grade_windows`).
GRADE_QUIET_SHARE = 0.25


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


def _hot_runs(centres: FloatArray, g: FloatArray, have: npt.NDArray[np.bool_], thr: float,
              thr_low: float | None = None) -> list[tuple[int, int]]:
    """Bin ranges ``[a, b)`` of one sign beyond ``thr``, at least GRADE_MIN_LENGTH_M long and
    peaking at GRADE_MIN or more.

    ``thr_low`` (hysteresis, :data:`GRADE_Z_LOW`): a run is the range beyond ``thr_low``
    around its bins beyond ``thr``, and bins without samples inside it (a stop on the hill:
    the regularized profile carries the grade across) do not cut it; its ends are bins with
    samples. A hill whose profile dips under ``thr`` here and there stays one stretch. The
    length rule applies to the span of the bins beyond ``thr``.
    """
    bin_m = float(centres[1] - centres[0])
    out: list[tuple[int, int]] = []
    for sign in (1.0, -1.0):
        x = sign * g
        hot = x > (thr if thr_low is None else thr_low)
        if thr_low is None:
            hot &= have
        edges = np.flatnonzero(np.diff(np.concatenate(([0], hot.astype(np.int8), [0]))))
        for a, b in zip(edges[::2], edges[1::2], strict=False):
            inside = np.flatnonzero(have[a:b])
            if inside.size == 0:
                continue
            a, b = a + int(inside[0]), a + int(inside[-1]) + 1  # ends with samples
            core = np.flatnonzero((x[a:b] > thr) & have[a:b])
            if (core.size == 0 or (core[-1] - core[0] + 1) * bin_m < GRADE_MIN_LENGTH_M
                    or float(np.max(x[a:b][have[a:b]])) < GRADE_MIN):
                continue
            out.append((int(a), int(b)))
    return out


def _mad_sigma(x: FloatArray) -> float:
    return 1.4826 * float(np.median(np.abs(x - np.median(x))))


def grade_windows(centres: FloatArray, g: FloatArray, info: FloatArray
                  ) -> tuple[list[tuple[float, float]], float, float]:
    """Stretches where the grade correction is significant.

    Significant: ``|g| > max(GRADE_Z sigma, GRADE_MIN / 2)`` with sigma the robust (MAD) spread
    of the profile over the bins with data, the peak above ``GRADE_MIN``, one sign, at least
    :data:`GRADE_MIN_LENGTH_M` long.

    The spread is taken without the bins of the stretches that stand out at the floor
    (``GRADE_MIN / 2``), when at least :data:`GRADE_QUIET_SHARE` of the bins remain: a hill
    over a large share of the route is itself most of the profile's spread, and would
    otherwise raise the threshold above its own grade (a 2.5 % climb and descent over half of
    a 3 km route: sigma 0.024, nothing found; ``test/test_sumo_plant.py``).

    Returns:
        ``(windows [(s_start, s_end)], sigma, threshold)``.
    """
    have = info > 0
    if have.sum() < 10:
        return [], 0.0, 0.0
    sigma = _mad_sigma(g[have])
    quiet = have.copy()
    for a, b in _hot_runs(centres, g, have, 0.5 * GRADE_MIN):
        quiet[a:b] = False
    if quiet.sum() >= max(10, GRADE_QUIET_SHARE * have.sum()):
        sigma = min(sigma, _mad_sigma(g[quiet]))
    thr = max(GRADE_Z * sigma, 0.5 * GRADE_MIN)
    thr_low = max(GRADE_Z_LOW * sigma, 0.25 * GRADE_MIN)
    bin_m = float(centres[1] - centres[0])
    out = [(float(centres[a] - 0.5 * bin_m), float(centres[b - 1] + 0.5 * bin_m))
           for a, b in _hot_runs(centres, g, have, thr, thr_low)]
    out.sort()
    return out, sigma, thr


def merge_intervals(intervals: Sequence[tuple[float, float]]) -> list[tuple[float, float]]:
    """Intervals [m] sorted, overlapping (or touching) ones merged; empty ones dropped."""
    out: list[tuple[float, float]] = []
    for a, b in sorted(intervals):
        if out and a <= out[-1][1]:
            out[-1] = (out[-1][0], max(out[-1][1], b))
        elif b > a:
            out.append((a, b))
    return out


def grade_pieces(stretches: Sequence[tuple[float, float, float]]
                 ) -> list[tuple[float, float, float]]:
    """Grade offsets ``(s0, s1, grade)`` as non-overlapping pieces of the road's grade.

    The stretches of a fit are offsets added one after another, and their ends may overlap
    (each stretch's ends are moved while its fit improves): 740-870 m at +2.5 % and 770-840 m
    at +0.6 % is a road at +2.5, +3.1 and +2.5 %. The pieces are the ranges between all
    the ends, each with the sum of the offsets over it; pieces where they sum to zero are
    left out, touching pieces of the same grade are joined. The elevation they give is the
    stretches' (:func:`route_with_grades` of either is the same route).
    """
    ends = sorted({x for s0, s1, _ in stretches for x in (s0, s1)})
    out: list[tuple[float, float, float]] = []
    for a, b in zip(ends[:-1], ends[1:], strict=True):
        mid = 0.5 * (a + b)
        gr = math.fsum(x for s0, s1, x in stretches if s0 <= mid <= s1)
        if gr == 0.0:
            continue
        if out and out[-1][1] == a and out[-1][2] == gr:
            out[-1] = (out[-1][0], b, gr)
        else:
            out.append((a, b, gr))
    return out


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


