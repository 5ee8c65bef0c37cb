"""Route: distance along the route -> elevation, grade, speed limit and stops.

The route CSV (CONTRACT section 3) has header ``s_m,elevation_m,speed_limit_mps,stop_dwell_s``,
rows ordered by ``s_m`` from the start terminal (``s_m = 0``) to the end of the route.
Optional further columns may follow the four (``learn_route`` writes the learned driving
profile there, see :mod:`busenergy_ros.core.energy_to_go`): each has a unique name, and each cell
is a number or empty (NaN). They are kept in :attr:`Route.extra`; a reader that does not know
them ignores them, so older route files and older readers stay valid.

Grade: the known elevations are interpolated linearly onto a uniform grid of
:data:`GRADE_GRID_STEP_M`, smoothed with a centred moving average of ``route.grade_smoothing_m``
(height maps and GPS have steps that would otherwise become spikes in the grade), and
differentiated; a grade steeper than :data:`~busenergy_ros.core.constants.MAX_ROUTE_GRADE`
is refused (no road is that steep; an elevation in the wrong unit is). Where an elevation is
unknown (empty cell) the road is treated as flat: the grade there is 0. Beyond either end the
grade is 0. The grade at a position is interpolated linearly between grid points, by
:meth:`Route.grade_at` (vectorised) and :meth:`Route.grade_scalar`
(plain floats) with the same arithmetic.
"""
from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import numpy.typing as npt

from busenergy_ros.core.constants import CSV_BOUNDS, MAX_ROUTE_GRADE
from busenergy_ros.core.csvfile import check_bounds, read_csv_rows

FloatArray = npt.NDArray[np.float64]

ROUTE_HEADER = ('s_m', 'elevation_m', 'speed_limit_mps', 'stop_dwell_s')
GRADE_GRID_STEP_M = 5.0
#: A position counts as beyond the route's end past this share of its length plus
#: END_MARGIN_M: the odometry's scale error (per mille) and a bus pulling up past the terminal
#: stop stay inside, a second lap of a bag that holds several trips does not.
END_MARGIN_SHARE = 0.02
END_MARGIN_M = 50.0


class RouteError(ValueError):
    """The route file is missing or malformed; the message names the file and the line."""


def _moving_average(values: FloatArray, width: int) -> FloatArray:
    """Centred moving average over ``width`` samples (odd), window shrunk at the ends."""
    if width <= 1 or len(values) < 3:
        return values.copy()
    half = width // 2
    csum = np.concatenate(([0.0], np.cumsum(values)))
    idx = np.arange(len(values))
    lo = np.maximum(idx - half, 0)
    hi = np.minimum(idx + half + 1, len(values))
    out: FloatArray = (csum[hi] - csum[lo]) / (hi - lo)
    return out


@dataclass
class Route:
    """A route profile over distance with its derived grade grid."""

    s_m: FloatArray
    elevation_m: FloatArray  # NaN = unknown
    speed_limit_mps: FloatArray
    stop_dwell_s: FloatArray
    grade_smoothing_m: float = 40.0
    source: str = ''
    extra: dict[str, FloatArray] = field(default_factory=dict)
    grade_grid: FloatArray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.s_m = np.asarray(self.s_m, dtype=np.float64)
        self.elevation_m = np.asarray(self.elevation_m, dtype=np.float64)
        self.speed_limit_mps = np.asarray(self.speed_limit_mps, dtype=np.float64)
        self.stop_dwell_s = np.asarray(self.stop_dwell_s, dtype=np.float64)
        where = f'route {self.source}: ' if self.source else 'route: '
        self.extra = {name: np.asarray(col, dtype=np.float64) for name, col in self.extra.items()}
        for name, col in self.extra.items():
            if col.shape != self.s_m.shape:
                raise RouteError(where + f'optional column {name!r} has {col.size} values for '
                                 f'{self.s_m.size} rows')
        if len(self.s_m) < 2:
            raise RouteError(where + 'needs at least two rows (start and end)')
        if not np.all(np.isfinite(self.s_m)) or self.s_m[-1] > CSV_BOUNDS['s_m'][1]:
            raise RouteError(where + f'length must be finite and at most '
                             f'{CSV_BOUNDS["s_m"][1]:g} m')
        if self.s_m[0] != 0.0:
            raise RouteError(where + f'first row must be s_m = 0, got {self.s_m[0]:g}')
        if np.any(np.diff(self.s_m) <= 0):
            bad = int(np.argmax(np.diff(self.s_m) <= 0)) + 1
            raise RouteError(where + f'row {bad + 2}: s_m must increase '
                             f'({self.s_m[bad - 1]:g} then {self.s_m[bad]:g})')
        if np.any(~np.isfinite(self.speed_limit_mps[:-1])) or np.any(
                self.speed_limit_mps[:-1] <= 0):
            raise RouteError(where + 'speed_limit_mps must be > 0 on every row but the last')
        if np.any(~np.isfinite(self.stop_dwell_s)) or np.any(self.stop_dwell_s < 0):
            raise RouteError(where + 'stop_dwell_s must be >= 0')
        self._build_grade()

    @property
    def length_m(self) -> float:
        """Length of the route [m]."""
        return float(self.s_m[-1])

    @property
    def end_limit_m(self) -> float:
        """Position [m] beyond which a trip has left the route (:data:`END_MARGIN_SHARE`):
        the wrong route, or a trip that was not reset (a bag of several trips). The node warns
        of it and ``replay`` notes it, by this one rule; energy to go means nothing there."""
        return (1.0 + END_MARGIN_SHARE) * self.length_m + END_MARGIN_M

    def _build_grade(self) -> None:
        n = int(math.ceil(self.length_m / GRADE_GRID_STEP_M)) + 1
        grid_s = np.arange(n) * GRADE_GRID_STEP_M
        known = np.isfinite(self.elevation_m)
        grade = np.zeros(n)
        if known.sum() >= 2:
            elev = np.interp(grid_s, self.s_m[known], self.elevation_m[known])
            width = int(round(self.grade_smoothing_m / GRADE_GRID_STEP_M)) | 1
            smooth = _moving_average(elev, width)
            grade = np.gradient(smooth, GRADE_GRID_STEP_M)
            # Unknown stretches (a row with empty elevation on either side) are flat.
            row = np.clip(np.searchsorted(self.s_m, grid_s, side='right') - 1, 0,
                          len(self.s_m) - 2)
            both_known = known[row] & known[row + 1]
            grade[~both_known] = 0.0
        k = int(np.argmax(np.abs(grade)))  # the steepest point
        if abs(grade[k]) > MAX_ROUTE_GRADE:
            where = f'route {self.source}: ' if self.source else 'route: '
            raise RouteError(where + f'grade {grade[k]:.3g} at s_m = {grid_s[k]:g} (elevation_m '
                             f'smoothed over route.grade_smoothing_m = '
                             f'{self.grade_smoothing_m:g} m) is steeper than any road '
                             f'(|grade| <= {MAX_ROUTE_GRADE:g}): elevation in the wrong unit?')
        self.grade_grid = grade
        self._grade_above = np.ascontiguousarray(grade[1:])  # grid point i + 1, at index i
        self._grade_list = grade.tolist()
        self._n = n

    def grade_scalar(self, s_m: float) -> float:
        """Grade (rise over run) at one position; 0 outside the route."""
        x = s_m / GRADE_GRID_STEP_M
        if x < 0.0 or x >= self._n - 1:
            return 0.0
        i = int(x)
        f = x - i
        g = self._grade_list
        return g[i] * (1.0 - f) + g[i + 1] * f

    def grade_at(self, s_m: npt.ArrayLike) -> FloatArray:
        """Grade (rise over run) at positions (vectorised twin of :meth:`grade_scalar`)."""
        x = np.asarray(s_m, dtype=np.float64) / GRADE_GRID_STEP_M
        if x.ndim == 1 and x.size and x.min() >= 0.0 and x.max() < self._n - 1:
            # The usual case, every position on the route: no masks (the same arithmetic).
            i = x.astype(np.intp)
            f = x - i
            below: FloatArray = self.grade_grid.take(i)
            below *= 1.0 - f
            above = self._grade_above.take(i)
            above *= f
            below += above
            return below
        inside = (x >= 0.0) & (x < self._n - 1)
        xc = np.where(inside, x, 0.0)
        i = xc.astype(np.intp)
        f = xc - i
        g = self.grade_grid
        out: FloatArray = np.where(inside, g[i] * (1.0 - f) + g[np.minimum(i + 1, self._n - 1)]
                                   * f, 0.0)
        return out

    def elevation_profile(self) -> tuple[FloatArray, FloatArray]:
        """Smoothed elevation implied by the grade grid (integrated), for plots [m]."""
        grid_s: FloatArray = np.arange(self._n, dtype=np.float64) * GRADE_GRID_STEP_M
        elev: FloatArray = np.concatenate(([0.0], np.cumsum(0.5 * (self.grade_grid[1:] +
                                                       self.grade_grid[:-1]))
                               * GRADE_GRID_STEP_M))
        return grid_s, elev

    def speed_limit_at(self, s_m: npt.ArrayLike) -> FloatArray:
        """Speed limit [m/s] in force at positions (a row's limit holds until the next row)."""
        idx = np.clip(np.searchsorted(self.s_m, np.asarray(s_m, dtype=np.float64),
                                      side='right') - 1, 0, len(self.s_m) - 2)
        out: FloatArray = self.speed_limit_mps[idx]
        return out

    @property
    def stops(self) -> tuple[FloatArray, FloatArray]:
        """Positions [m] and planned dwell times [s] of the stops (stop_dwell_s > 0)."""
        mask = self.stop_dwell_s > 0
        return self.s_m[mask], self.stop_dwell_s[mask]

    def reversed(self) -> Route:
        """The same road driven the other way: the route file of the other direction.

        Positions are measured from the other end, elevation and stops are mirrored, and each
        row's speed limit is that of the segment it now starts (the original segment ending
        there). Optional learned columns describe how one direction is driven and do not
        carry over: a route with :attr:`extra` columns is refused.
        """
        if self.extra:
            raise RouteError(f'route {self.source or "(unnamed)"}: cannot reverse a route with '
                             f'learned columns ({", ".join(self.extra)}); they hold for one '
                             'direction only')
        limit = np.empty_like(self.speed_limit_mps)
        limit[:-1] = self.speed_limit_mps[-2::-1]  # segment k of the reversed route
        limit[-1] = self.speed_limit_mps[0]
        source = f'{self.source} (reversed)' if self.source else ''
        return Route((self.length_m - self.s_m)[::-1].copy(), self.elevation_m[::-1].copy(),
                     limit, self.stop_dwell_s[::-1].copy(),
                     grade_smoothing_m=self.grade_smoothing_m, source=source)

    @classmethod
    def from_csv(cls, path: str | Path, grade_smoothing_m: float = 40.0) -> Route:
        """Read a CONTRACT section 3 route CSV.

        Raises:
            RouteError: naming the file and the bad line.
        """
        file_path = Path(path)
        rows = read_csv_rows(file_path, None, RouteError, 'route ')
        header = tuple(c.strip() for c in rows[0]) if rows else ()
        names = header[len(ROUTE_HEADER):]
        if header[:len(ROUTE_HEADER)] != ROUTE_HEADER:
            raise RouteError(f'route {file_path}: header must be {",".join(ROUTE_HEADER)} '
                             '(optional columns may follow)')
        for k, name in enumerate(names):
            if not name or name in header[:len(ROUTE_HEADER) + k]:
                raise RouteError(f'route {file_path}: optional column {k + 5} needs a unique, '
                                 f'non-empty name (got {name!r})')
        width = len(header)
        cols: list[list[float]] = [[] for _ in range(width)]
        for line_no, row in enumerate(rows[1:], start=2):
            if not row or all(not c.strip() for c in row):
                continue
            if len(row) != width:
                raise RouteError(f'route {file_path}: line {line_no}: expected {width} fields, '
                                 f'got {len(row)}')
            for k, cell in enumerate(row):
                cell = cell.strip()
                if (k == 1 or k >= len(ROUTE_HEADER)) and cell == '':
                    cols[k].append(math.nan)
                    continue
                try:
                    value = float(cell)
                except ValueError as err:
                    raise RouteError(f'route {file_path}: line {line_no}: '
                                     f'{header[k]} {cell!r} is not a number') from err
                if not math.isfinite(value):
                    raise RouteError(f'route {file_path}: line {line_no}: '
                                     f'{header[k]} must be finite')
                check_bounds(value, header[k], f'route {file_path}: line {line_no}',
                             RouteError)
                cols[k].append(value)
        extra = {name: np.array(cols[len(ROUTE_HEADER) + k]) for k, name in enumerate(names)}
        return cls(np.array(cols[0]), np.array(cols[1]), np.array(cols[2]), np.array(cols[3]),
                   grade_smoothing_m=grade_smoothing_m, source=str(file_path), extra=extra)

    def to_csv(self, path: str | Path) -> None:
        """Write the route in the CONTRACT format (NaN elevation as an empty cell).

        Optional columns (:attr:`extra`) follow the four, NaN as an empty cell.
        """
        names = list(self.extra)
        with Path(path).open('w', newline='', encoding='utf-8') as handle:
            writer = csv.writer(handle)
            writer.writerow(ROUTE_HEADER + tuple(names))
            for k, (s, e, v, d) in enumerate(zip(self.s_m, self.elevation_m,
                                                 self.speed_limit_mps, self.stop_dwell_s,
                                                 strict=True)):
                more = [f'{x:.6g}' if math.isfinite(x) else ''
                        for x in (float(self.extra[n][k]) for n in names)]
                writer.writerow([f'{s:.3f}', '' if not math.isfinite(e) else f'{e:.3f}',
                                 f'{v:.4f}', f'{d:.1f}'] + more)
