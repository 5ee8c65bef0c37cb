"""Powertrain: wheel force and speed to DC power, through a loss map or constant efficiencies.

The loss map gives ``P_ptloss(omega_m, T_m) = P_DC - P_wheel`` (inverter, motor, gears and axle
together; paper eq. 7) on a rectangular grid at the motor shaft. Motor speed and torque follow
from the wheel through ``gear_ratio`` G and ``wheel_radius_m`` r: ``omega_m = V G / r``,
``T_m = F r / G``, so that ``P_wheel = T_m omega_m`` exactly.

Branches (paper eq. 8): driving (``P_wheel > 0``) ``P_DC = P_wheel + P_loss`` so
``eta_drv = P_wheel / (P_wheel + P_loss)``; regenerating (``P_wheel < 0``)
``P_DC = -(|P_wheel| - P_loss)`` so ``eta_brk = (|P_wheel| - P_loss) / |P_wheel|``. Both are
eq. 7 read on one side of zero: where the losses exceed the recoverable power ``eta_brk < 0``
and the braking draws the difference (:mod:`busenergy_ros.core.model`).

Outside the measured grid (flagged by :meth:`LossMap.outside`):
- torque beyond the grid's largest |torque| on that side: the loss at the edge torque, scaled by
  ``(T / T_edge)^2`` (copper losses, which grow with the square of the current, dominate there);
- speed above the grid's highest speed: the loss at the top speed, scaled by ``omega / omega_max``;
- speed below the lowest grid speed: held at the lowest speed's value.

Every function has a scalar twin (plain floats) for per-message use; both perform the same
arithmetic in the same order, so streaming and vectorised results agree to rounding.
"""
from __future__ import annotations

import bisect
import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from busenergy_ros.core.constants import CSV_BOUNDS
from busenergy_ros.core.csvfile import check_bounds, read_csv_rows

FloatArray = npt.NDArray[np.float64]

LOSS_MAP_HEADER = ('motor_speed_rad_s', 'motor_torque_nm', 'loss_w')


def torque_limit_nm(omega_rad_s: npt.ArrayLike, max_torque_nm: float,
                    max_power_w: float) -> FloatArray:
    """Torque-limit curve ``min(T_max, P_max / w)`` at the motor shaft [N m] (vectorised).

    Constant peak torque up to the base speed, constant peak power above it (the usual
    traction-motor envelope); at standstill and for ``w <= 0`` the peak torque applies.
    :func:`torque_limit_scalar_nm` is its per-sample twin.

    Args:
        omega_rad_s: Motor speed [rad/s].
        max_torque_nm: Peak motor torque ``T_max`` [N m].
        max_power_w: Peak motor power ``P_max`` [W].
    """
    w = np.asarray(omega_rad_s, dtype=np.float64)
    with np.errstate(divide='ignore'):
        by_power = np.where(w > 0.0, max_power_w / np.maximum(w, 1e-300), np.inf)
    limit: FloatArray = np.minimum(max_torque_nm, by_power)
    return limit


def torque_limit_scalar_nm(omega_rad_s: float, max_torque_nm: float,
                           max_power_w: float) -> float:
    """:func:`torque_limit_nm` for one sample (plain floats, for per-message code) [N m]."""
    if omega_rad_s > 0.0:
        by_power = max_power_w / omega_rad_s
        if by_power < max_torque_nm:
            return by_power
    return max_torque_nm


class LossMapError(ValueError):
    """The loss-map file is missing, malformed, not a rectangular grid, or has bad values."""


def _uniform_step(axis: FloatArray) -> float:
    """Return the grid step if ``axis`` is uniformly spaced (to 1e-9 relative), else 0."""
    steps = np.diff(axis)
    step = float(steps.mean())
    if np.all(np.abs(steps - step) <= 1e-9 * max(abs(step), 1.0)):
        return step
    return 0.0


@dataclass
class LossMap:
    """Powertrain loss P_ptloss [W] on a grid of motor speed [rad/s] x motor torque [N m]."""

    speeds_rad_s: FloatArray
    torques_nm: FloatArray
    loss_w: FloatArray  # shape (len(speeds), len(torques))

    def __post_init__(self) -> None:
        self.speeds_rad_s = np.ascontiguousarray(self.speeds_rad_s, dtype=np.float64)
        self.torques_nm = np.ascontiguousarray(self.torques_nm, dtype=np.float64)
        self.loss_w = np.ascontiguousarray(self.loss_w, dtype=np.float64)
        ns, nt = len(self.speeds_rad_s), len(self.torques_nm)
        if ns < 2 or nt < 2:
            raise LossMapError('loss map: needs at least 2 speeds and 2 torques')
        if self.loss_w.shape != (ns, nt):
            raise LossMapError(f'loss map: loss grid has shape {self.loss_w.shape}, '
                               f'expected ({ns}, {nt})')
        if np.any(np.diff(self.speeds_rad_s) <= 0) or np.any(np.diff(self.torques_nm) <= 0):
            raise LossMapError('loss map: speeds and torques must be strictly increasing')
        lo, hi = CSV_BOUNDS['loss_w']
        if not np.all(np.isfinite(self.loss_w)) or np.any(self.loss_w < lo) or np.any(
                self.loss_w > hi):
            raise LossMapError(f'loss map: every loss_w must be finite and in [{lo:g}, {hi:g}] W')
        if self.speeds_rad_s[0] < 0:
            raise LossMapError('loss map: motor speeds must be >= 0')
        if not (self.torques_nm[0] < 0 < self.torques_nm[-1]):
            raise LossMapError('loss map: torques must span regeneration (< 0) and driving (> 0)')
        self._w = self.speeds_rad_s.tolist()
        self._t = self.torques_nm.tolist()
        self._l = self.loss_w.tolist()
        self._w0, self._w_max = self._w[0], self._w[-1]
        self._t_min, self._t_max = self._t[0], self._t[-1]
        self._dw = _uniform_step(self.speeds_rad_s)
        self._dt = _uniform_step(self.torques_nm)
        self._flat = self.loss_w.ravel()
        # For the vector path: each cell's lower corner and span per axis, and its four corner
        # losses, indexed by cell ``i * (nt - 1) + j`` (the same values the scalar path reads).
        self._w_lo = np.ascontiguousarray(self.speeds_rad_s[:-1])
        self._w_span = np.diff(self.speeds_rad_s)
        self._t_lo = np.ascontiguousarray(self.torques_nm[:-1])
        self._t_span = np.diff(self.torques_nm)
        grid = self.loss_w
        self._corners = tuple(np.ascontiguousarray(c).ravel() for c in (
            grid[:-1, :-1], grid[1:, :-1], grid[:-1, 1:], grid[1:, 1:]))
        # For a uniform grid: the inverse steps, and each cell's bilinear coefficients
        # (c00, d10, d01, d11) of ``c00 + fx d10 + fy (d01 + fx d11)``.
        self._inv_dw = 1.0 / self._dw if self._dw > 0.0 else 0.0
        self._inv_dt = 1.0 / self._dt if self._dt > 0.0 else 0.0
        c00, c10, c01, c11 = self._corners
        self._cell_coefficients = (c00, c10 - c00, c01 - c00, c11 - c10 - c01 + c00)
        self._coefficient_lists = tuple(c.tolist() for c in self._cell_coefficients)
        self._regular = self._dw > 0.0 and self._dt > 0.0

    # ---- scalar path -------------------------------------------------------------------
    def loss_scalar(self, omega_rad_s: float, torque_nm: float) -> float:
        """Loss [W] at one operating point (plain floats); see module docstring outside grid.

        The same arithmetic as the vector path (:meth:`_bilinear_regular` on a uniform grid,
        :meth:`_bilinear_irregular` otherwise), written out for plain floats: this runs up to
        three times per speed message.
        """
        w = omega_rad_s
        scale = 1.0
        if w > self._w_max:
            scale = w / self._w_max
            w = self._w_max
        elif w < self._w0:
            w = self._w0
        t = torque_nm
        if t > self._t_max:
            r = t / self._t_max
            scale *= r * r
            t = self._t_max
        elif t < self._t_min:
            r = t / self._t_min
            scale *= r * r
            t = self._t_min
        if self._regular:
            # _bilinear_regular's arithmetic, element for element.
            q = (w - self._w0) * self._inv_dw
            i = int(q)
            last = len(self._w) - 2
            i = 0 if i < 0 else (last if i > last else i)
            fx = q - i
            q = (t - self._t_min) * self._inv_dt
            j = int(q)
            last = len(self._t) - 2
            j = 0 if j < 0 else (last if j > last else j)
            fy = q - j
            k = i * (last + 1) + j
            c00, d10, d01, d11 = self._coefficient_lists
            value: float = (d11[k] * fx + d01[k]) * fy + d10[k] * fx + c00[k]
            return value * scale
        # _bilinear_irregular's arithmetic.
        axis_w, axis_t = self._w, self._t
        i = bisect.bisect_right(axis_w, w) - 1
        last = len(axis_w) - 2
        i = 0 if i < 0 else (last if i > last else i)
        j = bisect.bisect_right(axis_t, t) - 1
        last = len(axis_t) - 2
        j = 0 if j < 0 else (last if j > last else j)
        w_lo = axis_w[i]
        t_lo = axis_t[j]
        fx = (w - w_lo) / (axis_w[i + 1] - w_lo)
        fy = (t - t_lo) / (axis_t[j + 1] - t_lo)
        row0, row1 = self._l[i], self._l[i + 1]
        value = ((row0[j] * (1.0 - fx) + row1[j] * fx) * (1.0 - fy)
                 + (row0[j + 1] * (1.0 - fx) + row1[j + 1] * fx) * fy)
        return value * scale

    # ---- vector path -------------------------------------------------------------------
    @staticmethod
    def _cell(axis: FloatArray, step: float, x: FloatArray) -> npt.NDArray[np.intp]:
        """Cell index of each (already clipped) ``x``: the scalar path's :meth:`_index`."""
        n = len(axis)
        idx: npt.NDArray[np.intp]
        if step > 0.0:
            q = x - axis[0]
            q /= step
            idx = q.astype(np.intp)
        else:
            idx = np.searchsorted(axis, x, side='right') - 1
        np.maximum(idx, 0, out=idx)
        np.minimum(idx, n - 2, out=idx)
        return idx

    @staticmethod
    def _uniform_cell(x: FloatArray, origin: float, inv_step: float, cells: int,
                      guard: bool) -> tuple[npt.NDArray[np.intp], FloatArray]:
        """Cell index (``0 .. cells - 1``) and fraction of each ``x`` on a uniform axis.

        ``guard``: also clamp the indices below (a NaN ``x`` casts to any index; its fraction
        stays NaN, and so does its loss).
        """
        q = x - origin
        q *= inv_step
        if guard:
            with np.errstate(invalid='ignore'):
                idx = q.astype(np.intp)
            np.maximum(idx, 0, out=idx)
        else:
            idx = q.astype(np.intp)
        np.minimum(idx, cells - 1, out=idx)
        frac = np.subtract(q, idx, out=q)
        return idx, frac

    def _bilinear_regular(self, w: FloatArray, t: FloatArray, guard: bool) -> FloatArray:
        """Bilinear loss [W] on a uniform grid at points inside it (``w``, ``t`` not changed).

        The cell and the fractions come from one scaled coordinate per axis, and each cell's
        bilinear form is ``c00 + fx d10 + fy (d01 + fx d11)`` with its coefficients tabled:
        about half the array operations of the corner-by-corner form
        (:meth:`_bilinear_irregular`); :meth:`loss_scalar` does the same arithmetic.
        ``guard``: see :meth:`_uniform_cell`.
        """
        i, fx = self._uniform_cell(w, self._w0, self._inv_dw, len(self._w) - 1, guard)
        j, fy = self._uniform_cell(t, self._t_min, self._inv_dt, len(self._t) - 1, guard)
        k = i
        k *= len(self._t) - 1
        k += j
        c00, d10, d01, d11 = self._cell_coefficients
        a: FloatArray = d11.take(k)
        a *= fx
        tmp = d01.take(k)
        a += tmp
        a *= fy
        d10.take(k, out=tmp)
        tmp *= fx
        a += tmp
        c00.take(k, out=tmp)
        a += tmp
        return a

    def _bilinear_irregular(self, w: FloatArray, t: FloatArray) -> FloatArray:
        """Bilinear loss [W] at points inside a non-uniform grid (``w``, ``t`` overwritten)."""
        i = self._cell(self.speeds_rad_s, self._dw, w)
        j = self._cell(self.torques_nm, self._dt, t)
        # fx = (w - w_lo) / (w_hi - w_lo), fy likewise (the scalar path's arithmetic).
        fx = w
        fx -= self._w_lo.take(i)
        fx /= self._w_span.take(i)
        fy = t
        fy -= self._t_lo.take(j)
        fy /= self._t_span.take(j)
        k = i
        k *= len(self.torques_nm) - 1
        k += j
        c00, c10, c01, c11 = self._corners
        gx = 1.0 - fx
        a = c00.take(k)
        a *= gx
        tmp = c10.take(k)
        tmp *= fx
        a += tmp
        gy = 1.0 - fy
        a *= gy
        b = c01.take(k)
        b *= gx
        c11.take(k, out=tmp)
        tmp *= fx
        b += tmp
        b *= fy
        a += b
        return a

    def loss(self, omega_rad_s: npt.ArrayLike, torque_nm: npt.ArrayLike) -> FloatArray:
        """Loss [W] at arrays of operating points (vectorised twin of :meth:`loss_scalar`)."""
        w_in = np.asarray(omega_rad_s, dtype=np.float64)
        t_in = np.asarray(torque_nm, dtype=np.float64)
        if w_in.shape != t_in.shape:
            w_in, t_in = np.broadcast_arrays(w_in, t_in)
        shape = w_in.shape
        if w_in.ndim != 1:
            w_in, t_in = w_in.reshape(-1), t_in.reshape(-1)
        if w_in.size == 0:
            return np.zeros(shape)
        # Outside the grid (rare): extrapolation scale; NaN inputs take this path too.
        extrapolate = not (w_in.max() <= self._w_max and self._t_min <= t_in.min()
                           and t_in.max() <= self._t_max)
        if extrapolate:
            w_hi = w_in > self._w_max
            t_hi = t_in > self._t_max
            t_lo = t_in < self._t_min
            scale = np.where(w_hi, w_in / self._w_max, 1.0)
            r_hi = t_in / self._t_max
            r_lo = t_in / self._t_min
            scale = np.where(t_hi, scale * (r_hi * r_hi),
                             np.where(t_lo, scale * (r_lo * r_lo), scale))
        if extrapolate or w_in.min() < self._w0:
            w = np.maximum(w_in, self._w0)
            np.minimum(w, self._w_max, out=w)
        else:
            w = w_in
        if extrapolate:
            t = np.maximum(t_in, self._t_min)
            np.minimum(t, self._t_max, out=t)
        else:
            t = t_in
        if self._regular:
            a = self._bilinear_regular(w, t, extrapolate)
        else:
            a = self._bilinear_irregular(w.copy() if w is w_in else w,
                                         t.copy() if t is t_in else t)
        if extrapolate:
            a *= scale
        out: FloatArray = a.reshape(shape)
        return out

    def outside(self, omega_rad_s: npt.ArrayLike,
                torque_nm: npt.ArrayLike) -> npt.NDArray[np.bool_]:
        """True where an operating point lies outside the measured grid (extrapolated)."""
        w = np.asarray(omega_rad_s, dtype=np.float64)
        t = np.asarray(torque_nm, dtype=np.float64)
        flag: npt.NDArray[np.bool_] = ((w < self._w0) | (w > self._w_max) | (t < self._t_min)
                                       | (t > self._t_max))
        return flag

    # ---- files -------------------------------------------------------------------------
    @classmethod
    def from_csv(cls, path: str | Path) -> LossMap:
        """Read the CONTRACT section 3 CSV ``motor_speed_rad_s,motor_torque_nm,loss_w``.

        Raises:
            LossMapError: naming the file and what is wrong with it.
        """
        file_path = Path(path)
        rows = read_csv_rows(file_path, LOSS_MAP_HEADER, LossMapError, 'loss map ')
        points: dict[tuple[float, float], float] = {}
        for line_no, row in enumerate(rows[1:], start=2):
            if not row or all(not c.strip() for c in row):
                continue
            try:
                w, t, loss = (float(c) for c in row)
            except ValueError as err:
                raise LossMapError(f'loss map {file_path}: line {line_no}: expected three '
                                   f'numbers, got {row!r}') from err
            if not (math.isfinite(w) and math.isfinite(t) and math.isfinite(loss)):
                raise LossMapError(f'loss map {file_path}: line {line_no}: non-finite value')
            for column, value in zip(LOSS_MAP_HEADER, (w, t, loss), strict=True):
                check_bounds(value, column, f'loss map {file_path}: line {line_no}',
                             LossMapError)
            points[(w, t)] = loss
        speeds = sorted({k[0] for k in points})
        torques = sorted({k[1] for k in points})
        if len(points) != len(speeds) * len(torques):
            raise LossMapError(f'loss map {file_path}: not a rectangular grid '
                               f'({len(points)} points for {len(speeds)} speeds x '
                               f'{len(torques)} torques)')
        grid = np.array([[points[(w, t)] for t in torques] for w in speeds])
        try:
            return cls(np.array(speeds), np.array(torques), grid)
        except LossMapError as err:
            raise LossMapError(f'{err} (file {file_path})') from err

    def to_csv(self, path: str | Path) -> None:
        """Write the map in the CONTRACT section 3 format (caller handles atomic rename)."""
        with Path(path).open('w', newline='', encoding='utf-8') as handle:
            writer = csv.writer(handle)
            writer.writerow(LOSS_MAP_HEADER)
            for i, w in enumerate(self._w):
                for j, t in enumerate(self._t):
                    writer.writerow([f'{w:.6g}', f'{t:.6g}', f'{self._l[i][j]:.6g}'])
