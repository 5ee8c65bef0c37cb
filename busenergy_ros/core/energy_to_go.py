"""Energy to go: a planned speed profile over the route and the energy from each point to the end.

Speed profile (:func:`speed_profile`), the classic forward/backward pass on a distance grid:

    v(s)^2 = min( c_j^2 + 2 a (s - s_j)  for every constraint point s_j <= s,   (forward)
                  c_j^2 + 2 d (s_j - s)  for every constraint point s_j >= s )  (backward)

``c_j`` is the speed limit in force at grid point ``s_j`` (the lower of the limits on either
side of it), 0 at the start terminal, at every stop (``stop_dwell_s > 0``) and at the end of the
route. Because ``v^2`` is linear in ``s`` under constant acceleration, both passes are a
cumulative minimum (``np.minimum.accumulate``) and the profile is exact at the grid points: no
loop over the grid.

Energy (:meth:`EnergyToGoPredictor.recompute`): on each grid segment of length ``ds`` the
acceleration is constant, ``a = (v_1^2 - v_0^2) / (2 ds)`` (= ``v dv/ds``), the time is
``dt = ds / v_mean`` with ``v_mean = (v_0 + v_1) / 2`` (exact for constant acceleration), and
the DC power is the vehicle model's ``power_w(v_mean, a, grade(s_mid), rho)``. Standing at a
stop adds ``power_w(0) * stop_dwell_s * stop_dwell_scale`` (the auxiliary load); dwell at the
start terminal and at the end of the route is not part of the trip. The table holds, at each
grid point, the net energy from that point to the end of the route (a reverse cumulative sum)
and is resampled onto a uniform grid of ``step_m`` so that :meth:`energy_to_go_j` is an O(1)
interpolation in plain Python (no numpy per call).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np
import numpy.typing as npt

from busenergy_ros.core.model import VehicleModel
from busenergy_ros.core.params import ParamsFile
from busenergy_ros.core.route import Route

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class ProfileSettings:
    """Planned speed profile settings (``energy_to_go.*`` parameters).

    Attributes:
        accel_mps2: Acceleration away from stops and up to higher limits [m/s^2].
        decel_mps2: Deceleration into stops, lower limits and the route end [m/s^2].
        step_m: Distance grid step [m].
        stop_dwell_scale: Multiplier on the route's ``stop_dwell_s`` [-].
    """

    accel_mps2: float = 1.0
    decel_mps2: float = 1.1
    step_m: float = 10.0
    stop_dwell_scale: float = 1.0

    @classmethod
    def from_params(cls, params: ParamsFile | Mapping[str, Any]) -> ProfileSettings:
        """Read the ``energy_to_go.*`` parameters."""
        v = params.values if isinstance(params, ParamsFile) else params
        return cls(accel_mps2=v['energy_to_go.accel_mps2'],
                   decel_mps2=v['energy_to_go.decel_mps2'],
                   step_m=v['energy_to_go.step_m'],
                   stop_dwell_scale=v['energy_to_go.stop_dwell_scale'])


def _profile_grid(route: Route, step_m: float) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Grid positions, speed constraint [m/s] and dwell [s] at each grid point.

    The grid is the uniform ``step_m`` grid plus every route row (speed-limit changes, stops)
    and the route end, so stops and limit changes fall exactly on grid points.
    """
    length = route.length_m
    uniform = np.arange(0.0, length, step_m)
    s = np.unique(np.concatenate((uniform, route.s_m)))
    s = s[(s >= 0.0) & (s <= length)]
    # Limit on the interval after and before each point (a row's limit holds until the next).
    after = route.speed_limit_at(s)
    before = route.speed_limit_at(np.concatenate(([0.0], s[:-1])))
    limit = np.minimum(after, before)
    dwell = np.zeros_like(s)
    stop_s, stop_dwell = route.stops
    if len(stop_s):
        idx = np.searchsorted(s, stop_s)
        dwell[idx] = stop_dwell
        limit[idx] = 0.0
    limit[0] = 0.0
    limit[-1] = 0.0
    return s, limit, dwell


def _passes(s: FloatArray, limit: FloatArray, accel: float, decel: float) -> FloatArray:
    """Forward/backward pass as cumulative minima of ``v^2`` (see module docstring)."""
    c2 = limit * limit
    fwd = 2.0 * accel * s + np.minimum.accumulate(c2 - 2.0 * accel * s)
    bwd = -2.0 * decel * s + np.minimum.accumulate((c2 + 2.0 * decel * s)[::-1])[::-1]
    v2 = np.maximum(np.minimum(np.minimum(fwd, bwd), c2), 0.0)
    out: FloatArray = np.sqrt(v2)
    return out


def speed_profile(route: Route, settings: ProfileSettings) -> tuple[FloatArray, FloatArray]:
    """Planned speed over the route.

    Args:
        route: The route (speed limits, stops, length).
        settings: Acceleration, deceleration and grid step.

    Returns:
        ``(s_m, v_mps)``: grid positions [m] (uniform ``step_m`` grid plus every route row and the
        end) and the planned speed there [m/s]; 0 at the start, at stops and at the end.
    """
    s, limit, _ = _profile_grid(route, settings.step_m)
    return s, _passes(s, limit, settings.accel_mps2, settings.decel_mps2)


def _segment_times(s: FloatArray, v: FloatArray, accel: float,
                   decel: float) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Per-segment length [m], mean speed [m/s], acceleration [m/s^2] and time [s]."""
    ds = np.diff(s)
    v0, v1 = v[:-1], v[1:]
    v_mean = 0.5 * (v0 + v1)
    a = (v1 * v1 - v0 * v0) / (2.0 * ds)
    # Two adjacent zero-speed points (stops closer than one step): a triangle inside.
    both_zero = v_mean <= 0.0
    peak = np.sqrt(2.0 * ds * accel * decel / (accel + decel))
    dt = np.where(both_zero, peak / accel + peak / decel,
                  ds / np.where(both_zero, 1.0, v_mean))
    v_mean = np.where(both_zero, 0.5 * peak, v_mean)
    return ds, v_mean, a, dt


class EnergyToGoPredictor:
    """Energy-to-go table over a route for a vehicle model (see module docstring).

    Args:
        route: The route.
        model: The vehicle model for the first table (recomputed at 1.2 kg/m^3 until
            :meth:`recompute` is called with the measured density).
        settings: Profile settings.
    """

    def __init__(self, route: Route, model: VehicleModel, settings: ProfileSettings) -> None:
        self.route = route
        self.settings = settings
        s, limit, dwell = _profile_grid(route, settings.step_m)
        self._s = s
        self._dwell = dwell
        self._v = _passes(s, limit, settings.accel_mps2, settings.decel_mps2)
        ds, v_mean, a, dt = _segment_times(s, self._v, settings.accel_mps2, settings.decel_mps2)
        self._ds, self._v_mean, self._a, self._dt = ds, v_mean, a, dt
        self._grade = route.grade_at(s[:-1] + 0.5 * ds)
        # Dwell at interior stops only (not at the start terminal nor at the end).
        self._dwell_inner = dwell.copy()
        self._dwell_inner[0] = 0.0
        self._dwell_inner[-1] = 0.0
        self._dwell_inner *= settings.stop_dwell_scale
        n = int(math.ceil(route.length_m / settings.step_m)) + 1
        self._lookup_s = np.minimum(np.arange(n) * settings.step_m, route.length_m)
        self._step = settings.step_m
        self._length = route.length_m
        self.model = model
        self.rho_kg_m3 = 1.2
        self._power = np.zeros_like(ds)
        self._table = np.zeros_like(s)
        self._lookup: list[float] = [0.0] * n
        self._lookup_lo = self._lookup_hi = self._lookup
        self.recompute(model, 1.2)

    @property
    def total_j(self) -> float:
        """Predicted net energy of the whole route [J] (from the start)."""
        return float(self._table[0])

    @property
    def trip_time_s(self) -> float:
        """Planned trip time including interior dwells [s]."""
        return float(self._dt.sum() + self._dwell_inner.sum())

    def table_j(self, model: VehicleModel, rho_kg_m3: float) -> FloatArray:
        """Net energy [J] from each profile grid point to the end, for ``model`` (no state)."""
        power = model.power_w(self._v_mean, self._a, self._grade, rho_kg_m3)
        seg = power * self._dt
        standing = model.power_w(0.0, 0.0, 0.0, rho_kg_m3)[()]
        # dwell at point k counts from every grid point before it (k > i).
        after = np.concatenate((np.cumsum(seg[::-1])[::-1], [0.0]))
        dwell_e = self._dwell_inner * float(standing)
        dwell_after = np.concatenate((np.cumsum(dwell_e[::-1])[::-1][1:], [0.0]))
        out: FloatArray = after + dwell_after
        return out

    def recompute(self, model: VehicleModel, rho_kg_m3: float,
                  band_models: tuple[VehicleModel, VehicleModel] | None = None) -> None:
        """Rebuild the table for ``model`` at air density ``rho_kg_m3`` [kg/m^3].

        Args:
            model: The vehicle model (e.g. the online-adapted one).
            rho_kg_m3: Air density [kg/m^3].
            band_models: Optional (low, high) parameter variants whose tables bound
                :meth:`energy_to_go_band_j`; without them the band is the point estimate.
        """
        self.model = model
        self.rho_kg_m3 = rho_kg_m3
        self._power = model.power_w(self._v_mean, self._a, self._grade, rho_kg_m3)
        self._table = self.table_j(model, rho_kg_m3)
        self._lookup = np.interp(self._lookup_s, self._s, self._table).tolist()
        if band_models is None:
            self._lookup_lo = self._lookup_hi = self._lookup
        else:
            t_a = self.table_j(band_models[0], rho_kg_m3)
            t_b = self.table_j(band_models[1], rho_kg_m3)
            lo = np.minimum(np.minimum(t_a, t_b), self._table)
            hi = np.maximum(np.maximum(t_a, t_b), self._table)
            self._lookup_lo = np.interp(self._lookup_s, self._s, lo).tolist()
            self._lookup_hi = np.interp(self._lookup_s, self._s, hi).tolist()

    def _interp(self, table: list[float], position_m: float) -> float:
        if position_m >= self._length:
            return 0.0
        if position_m <= 0.0:
            return table[0]
        x = position_m / self._step
        i = int(x)
        if i >= len(table) - 1:
            return table[-1]
        s0 = i * self._step
        s1 = s0 + self._step
        if s1 > self._length:
            s1 = self._length
        f = (position_m - s0) / (s1 - s0)
        return table[i] * (1.0 - f) + table[i + 1] * f

    def energy_to_go_j(self, position_m: float) -> float:
        """Net energy from ``position_m`` to the end [J]: O(1) plain-Python interpolation.

        0 at and beyond the end; before the start, the whole route.
        """
        return self._interp(self._lookup, position_m)

    def energy_to_go_band_j(self, position_m: float) -> tuple[float, float]:
        """(lower, upper) energy to go [J] from the band models of the last recompute."""
        return (self._interp(self._lookup_lo, position_m),
                self._interp(self._lookup_hi, position_m))

    def profile_arrays(self) -> dict[str, FloatArray]:
        """Profile and table arrays for plots and tests.

        Keys: ``s_m``, ``v_mps``, ``energy_to_go_j``, ``dwell_s`` (grid points) and
        ``segment_ds_m``, ``segment_v_mps``, ``segment_accel_mps2``, ``segment_dt_s``,
        ``segment_grade``, ``segment_power_w`` (one per grid segment), ``time_s`` (planned
        time of arrival at each grid point, interior dwells included).
        """
        arrival = np.concatenate(([0.0], np.cumsum(self._dt + self._dwell_inner[:-1])))
        return {'s_m': self._s.copy(), 'v_mps': self._v.copy(),
                'energy_to_go_j': self._table.copy(), 'dwell_s': self._dwell.copy(),
                'segment_ds_m': self._ds.copy(), 'segment_v_mps': self._v_mean.copy(),
                'segment_accel_mps2': self._a.copy(), 'segment_dt_s': self._dt.copy(),
                'segment_grade': self._grade.copy(), 'segment_power_w': self._power.copy(),
                'time_s': arrival}
