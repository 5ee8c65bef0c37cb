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

Learned driving profile (``learn_route``, :class:`DrivingClass`): instead of the speed limits, the
profile follows the *learned cruise speed* (how fast the route is really driven where the bus
does not stop), with the learned acceleration and deceleration, and the learned stop events
(declared stops, signals, congestion queues) each with its probability ``p_k`` of a standstill
and its mean dwell. The expected energy is a mixture of two profiles over the same grid: A
without any stop event and B with a standstill at every event (both by the passes above). Every
grid segment belongs to the zone of its nearest event ``k`` (zones meet half-way between
events), where the expected segment energy (and time) is ``e_A + p_k (e_B - e_A)``; outside
the ramps of an event A and B agree. Standing at event ``k`` adds ``p_k dwell_k P(0)``. The
band (:func:`band_j`) combines, in quadrature, the learned trip-to-trip spread of the remaining
energy (``energy_std_j``), the online adaptation's uncertainty and the stated model error.
"""
from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from busenergy_ros.core.constants import ISA_AIR_DENSITY_KG_M3
from busenergy_ros.core.model import VehicleModel, grade_sin_cos
from busenergy_ros.core.route import Route, RouteError

if TYPE_CHECKING:
    from busenergy_ros.core.settings import EnergyToGoSettings

FloatArray = npt.NDArray[np.float64]

#: Learned columns of a route CSV, per driving class ``<column>@<class>`` (see learn_route).
LEARNED_COLUMNS = ('speed_mps', 'speed_std_mps', 'stop_probability', 'dwell_s', 'dwell_std_s',
                   'energy_std_j', 'energy_scale', 'ref_mass_kg', 'ref_rolling_resistance')
#: Optional learned columns and the value when a learned route file lacks one (older files):
#: the load change along the route and the band's leave-one-out calibration factor.
OPTIONAL_COLUMNS = {'mass_offset_kg': 0.0, 'mass_persistence': 1.0, 'band_scale': 1.0,
                    'rolling_resistance_weight': 0.0}
#: The class learned from every trip; used when no other class matches the time of day.
ALL_CLASS = 'all'
MIN_CRUISE_MPS = 0.5
#: The adaptation band of a learned profile: the tables at the mass estimate -+ this many sigma.
BAND_SIGMA = 2.0
#: A learned profile's band sensitivity (energy to go per kg) is re-evaluated when the air
#: density, the mass estimate or the position moved by more than these since (it changes
#: little: the energy is near linear in the mass).
SENSITIVITY_RHO_SHARE = 0.01
SENSITIVITY_MASS_SHARE = 0.03
SENSITIVITY_MOVE_M = 300.0
_CLASS_NAME = re.compile(r'^[A-Za-z][A-Za-z0-9_]*$')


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
    def from_settings(cls, etg: EnergyToGoSettings) -> ProfileSettings:
        """The profile's part of the typed ``energy_to_go`` section."""
        return cls(accel_mps2=etg.accel_mps2, decel_mps2=etg.decel_mps2, step_m=etg.step_m,
                   stop_dwell_scale=etg.stop_dwell_scale)

def unique_sorted(x: FloatArray) -> FloatArray:
    """``np.unique`` of a 1-D float array, the same array (sorted, each value once).

    ``np.unique`` imports ``numpy.ma`` on its first call (~0.05 s of a process start).
    """
    if np.isnan(x).any():
        out: FloatArray = np.unique(x)
        return out
    s = np.sort(x)
    if len(s) < 2:
        return s
    keep = np.empty(len(s), dtype=bool)
    keep[0] = True
    np.not_equal(s[1:], s[:-1], out=keep[1:])
    result: FloatArray = s[keep]
    return result


def _profile_grid(route: Route, step_m: float) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Grid positions, speed constraint [m/s] and dwell [s] at each grid point.

    The grid is the uniform ``step_m`` grid plus every route row (speed-limit changes, stops)
    and the route end, so stops and limit changes fall exactly on grid points.
    """
    length = route.length_m
    uniform = np.arange(0.0, length, step_m)
    s = unique_sorted(np.concatenate((uniform, route.s_m)))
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
        model: The vehicle model for the first table.
        settings: Profile settings.
        driving: A learned driving class of the route (learn_route); None: the planned
            profile from the speed limits and the declared stops.
        rho_kg_m3: Air density of the first table [kg/m^3]: the caller passes its
            estimator's current density (from the weather, or the ISA atmosphere before any
            weather); the default is the ISA sea-level density
            (:data:`~busenergy_ros.core.constants.ISA_AIR_DENSITY_KG_M3`). :meth:`recompute`
            replaces it with the measured density.
    """

    def __init__(self, route: Route, model: VehicleModel, settings: ProfileSettings,
                 driving: DrivingClass | None = None,
                 rho_kg_m3: float = ISA_AIR_DENSITY_KG_M3) -> None:
        self.route = route
        self.settings = settings
        self.learned = (None if driving is None
                        else LearnedProfile(route, driving, settings, model))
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
        self._drive_std: list[float] = [0.0] * n
        if self.learned is not None:
            self._drive_std = np.interp(self._lookup_s, self.learned.s,
                                        self.learned.drive_std_j).tolist()
        self.model = model
        self.rho_kg_m3 = rho_kg_m3
        self._power = np.zeros_like(ds)
        self._table = np.zeros_like(s)
        self._lookup: list[float] = [0.0] * n
        self._lookup_lo = self._lookup_hi = self._lookup
        #: Last full band evaluation of a learned profile: (rho, mass, position, f_r, d table /
        #: d mass [J/kg] on the lookup grid), see :meth:`recompute_learned`.
        self._sensitivity: tuple[float, float, float, float, FloatArray] | None = None
        self.recompute(model, rho_kg_m3)

    @property
    def total_j(self) -> float:
        """Predicted net energy of the whole route [J] (from the start)."""
        return float(self._table[0])

    @property
    def class_name(self) -> str | None:
        """The learned driving class in use, None for the planned profile."""
        return None if self.learned is None else self.learned.name

    @property
    def trip_time_s(self) -> float:
        """Planned (learned: expected) trip time including interior dwells [s]."""
        if self.learned is not None:
            return float(self.learned.expected_dt.sum() + self.learned.standing_s.sum())
        return float(self._dt.sum() + self._dwell_inner.sum())

    def table_j(self, model: VehicleModel, rho_kg_m3: float,
                anchor: tuple[float, float] | None = None) -> FloatArray:
        """Net energy [J] from each profile grid point to the end, for ``model`` (no state).

        On the learned profile's grid when the predictor has one (``anchor``: see
        :meth:`LearnedProfile.table_j`), else on the planned one.
        """
        if self.learned is not None:
            return self.learned.table_j(model, rho_kg_m3, anchor)
        return self._planned_table_j(
            model.power_w(self._v_mean, self._a, self._grade, rho_kg_m3), model, rho_kg_m3)

    def _planned_table_j(self, power: FloatArray, model: VehicleModel,
                         rho_kg_m3: float) -> FloatArray:
        """:meth:`table_j` on the planned profile from its segment powers ``power`` [W]."""
        seg = power * self._dt
        standing = model.power_w(0.0, 0.0, 0.0, rho_kg_m3)[()]
        # dwell at point k counts from every grid point before it (k > i).
        after = np.concatenate((np.cumsum(seg[::-1])[::-1], [0.0]))
        dwell_e = self._dwell_inner * float(standing)
        dwell_after = np.concatenate((np.cumsum(dwell_e[::-1])[::-1][1:], [0.0]))
        out: FloatArray = after + dwell_after
        return out

    def recompute(self, model: VehicleModel, rho_kg_m3: float,
                  band_models: tuple[VehicleModel, VehicleModel] | None = None, *,
                  anchor: tuple[float, float] | None = None,
                  symmetric_band: bool = False) -> None:
        """Rebuild the table for ``model`` at air density ``rho_kg_m3`` [kg/m^3].

        Args:
            model: The vehicle model (e.g. the online-adapted one).
            rho_kg_m3: Air density [kg/m^3].
            band_models: Optional (low, high) parameter variants whose tables bound
                :meth:`energy_to_go_band_j`; without them the band is the point estimate.
            anchor: Learned profile: where the model's mass was estimated and the class's
                reference mass (:meth:`LearnedProfile.table_j`).
            symmetric_band: The band models lie symmetrically about ``model`` (e.g. mass
                -+ 2 sigma): only the high one is evaluated, the low table is its mirror
                about the point table (the energy is linear in the mass to well within the
                band's own accuracy); one model evaluation less.
        """
        self.model = model
        self.rho_kg_m3 = rho_kg_m3
        grid = self._s if self.learned is None else self.learned.s
        if self.learned is None:
            self._power = model.power_w(self._v_mean, self._a, self._grade, rho_kg_m3)
            self._table = self._planned_table_j(self._power, model, rho_kg_m3)  # (power once)
        else:
            self._table = self.table_j(model, rho_kg_m3, anchor)
        self._lookup = np.interp(self._lookup_s, grid, self._table).tolist()
        if band_models is None:
            self._lookup_lo = self._lookup_hi = self._lookup
        else:
            t_b = self.table_j(band_models[1], rho_kg_m3, anchor)
            t_a = (2.0 * self._table - t_b if symmetric_band
                   else self.table_j(band_models[0], rho_kg_m3, anchor))
            lo = np.minimum(np.minimum(t_a, t_b), self._table)
            hi = np.maximum(np.maximum(t_a, t_b), self._table)
            self._lookup_lo = np.interp(self._lookup_s, grid, lo).tolist()
            self._lookup_hi = np.interp(self._lookup_s, grid, hi).tolist()

    def recompute_learned(self, reference: VehicleModel, rho_kg_m3: float,
                          estimate: tuple[float, float, float] | None,
                          position_m: float) -> VehicleModel:
        """Recompute a learned-profile table for a trip (the node's and learn_route's path).

        Args:
            reference: The class's reference model (:attr:`LearnedProfile.reference`).
            rho_kg_m3: Air density [kg/m^3].
            estimate: The online ``(mass_kg, mass_std_kg, rolling_resistance)`` once the
                adapter is warm, else None (the class reference, no adaptation band).
            position_m: Where the estimate was made [m]: the trip's offset from the class's
                load profile there is carried along the rest of the route.

        Returns:
            The model of the table (reference with the trip's mass and weighted f_r).
        """
        learned = self.learned
        assert learned is not None
        if estimate is None:
            self.recompute(reference, rho_kg_m3)
            return reference
        mass, mass_std, fr_now = estimate
        fr_ref = reference.rolling_resistance_coefficient
        fr = fr_ref + learned.rolling_resistance_weight * (fr_now - fr_ref)
        model = reference.with_changes(mass_kg=mass, rolling_resistance_coefficient=fr)
        sd = min(BAND_SIGMA * mass_std, 0.5 * mass)
        anchor = (position_m, reference.mass_kg)
        cached = self._sensitivity
        if (cached is not None and abs(rho_kg_m3 - cached[0]) <= SENSITIVITY_RHO_SHARE * rho_kg_m3
                and abs(mass - cached[1]) <= SENSITIVITY_MASS_SHARE * mass
                and abs(position_m - cached[2]) <= SENSITIVITY_MOVE_M and fr == cached[3]):
            # The band's mass sensitivity of the last full evaluation still holds: only the
            # point table is evaluated (the node's usual recompute, every 10 s).
            self.recompute(model, rho_kg_m3, anchor=anchor)
            half = (sd * cached[4]).tolist()
            self._lookup_lo = [e - h for e, h in zip(self._lookup, half, strict=True)]
            self._lookup_hi = [e + h for e, h in zip(self._lookup, half, strict=True)]
            return model
        self.recompute(model, rho_kg_m3, (model.with_changes(mass_kg=mass - sd),
                                          model.with_changes(mass_kg=mass + sd)),
                       anchor=anchor, symmetric_band=True)
        if sd > 0.0:
            per_kg = (np.asarray(self._lookup_hi) - np.asarray(self._lookup)) / sd
            self._sensitivity = (rho_kg_m3, mass, position_m, fr, per_kg)
        return model

    def learned_band_j(self, position_m: float, energy_j: float, warm: bool,
                       model_error_share: float, z: float, ratio: float = 1.0
                       ) -> tuple[float, float]:
        """The learned-profile band at ``position_m`` around ``energy_j`` [J] (:func:`band_j`).

        ``adapt_std`` is a quarter of the +-2 sigma mass tables' span once ``warm``; the learned
        trip-to-trip spread and the band tables are scaled by ``ratio`` (the observed ratio
        applied to the prediction); the half width is times the class's ``band_scale``.
        """
        learned = self.learned
        assert learned is not None
        lo, hi = self.energy_to_go_band_j(position_m)
        adapt_std = abs(hi - lo) * ratio / (2.0 * BAND_SIGMA) if warm else 0.0
        return band_j(energy_j, adapt_std, self.drive_std_j(position_m) * ratio,
                      model_error_share, z * learned.band_scale)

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

    def drive_std_j(self, position_m: float) -> float:
        """Learned trip-to-trip spread of the energy to go at ``position_m`` [J] (0: none)."""
        return self._interp(self._drive_std, position_m)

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


# ---- learned driving profile ------------------------------------------------------------------
@dataclass(frozen=True)
class DrivingClass:
    """How a route is driven in one class of conditions, at the route's rows (learn_route).

    Attributes:
        name: Class name (``all``, ``peak``, ``offpeak``, ...).
        s_m: Route row positions [m].
        speed_mps: Learned cruise speed (where the bus does not stop) [m/s].
        speed_std_mps: Its spread between trips [m/s] (NaN: unknown).
        stop_probability: Share of the trips with a standstill at this row's event [0..1].
        dwell_s: Mean standstill of the trips that stop there [s].
        dwell_std_s: Its spread between trips [s] (NaN: unknown).
        energy_std_j: Spread between trips of the energy from this row to the end, through the
            learning model on each trip's own driving [J] (NaN: unknown, one trip).
        energy_scale: Mean over the trips of their measured energy from this row to the end,
            divided by the profile's energy to go through the reference model [-]: it
            carries what the two-profile mixture does not (speed changes in traffic that are no
            standstill) and what the model misses on this route; NaN: 1.
        ref_mass_kg: The class's reference mass: the mean of what the online adapter
            estimated on its trips [kg] (a constant column).
        ref_rolling_resistance: The reference f_r likewise [-].
        mass_offset_kg: How the load changes along the route: the class's mean online mass
            estimate at each row minus ``ref_mass_kg`` [kg] (passengers boarding and
            alighting); the prediction carries the trip's own offset from it forward.
        mass_persistence: How much of the trip's offset from that load profile is still
            there this far (the row's position read as a distance) ahead [0..1]: the
            regression of the trips' later offsets on their present ones (learn_route); 1
            everywhere (older files): the offset holds to the route end.
        band_scale: Leave-one-out calibration factor of the band's half width [-] (learn_route:
            the nominal quantile of |error| / half width over the learning trips, each
            predicted from a route learned without it).
        rolling_resistance_weight: Weight of the trip's online f_r estimate against the
            class reference [0..1]: the share of the between-trip spread of the trips' f_r
            estimates that is not their estimation noise (0: the estimate carries no
            information about the trip on this route).
    """

    name: str
    s_m: FloatArray
    speed_mps: FloatArray
    speed_std_mps: FloatArray
    stop_probability: FloatArray
    dwell_s: FloatArray
    dwell_std_s: FloatArray
    energy_std_j: FloatArray
    energy_scale: FloatArray
    ref_mass_kg: float
    ref_rolling_resistance: float
    mass_offset_kg: FloatArray | float = 0.0
    mass_persistence: FloatArray | float = 1.0
    band_scale: float = 1.0
    rolling_resistance_weight: float = 0.0

    def columns(self) -> dict[str, FloatArray]:
        """The route-CSV columns ``<name>@<class>`` of this class."""
        n = len(self.s_m)
        return {f'{col}@{self.name}': np.broadcast_to(np.asarray(getattr(self, col),
                                                                 dtype=np.float64), (n,)).copy()
                for col in (*LEARNED_COLUMNS, *OPTIONAL_COLUMNS)}

    def reference_model(self, model: VehicleModel) -> VehicleModel:
        """``model`` at the class's reference mass and f_r (what energy_scale refers to)."""
        return model.with_changes(mass_kg=self.ref_mass_kg,
                                  rolling_resistance_coefficient=self.ref_rolling_resistance)

    @property
    def spread_known(self) -> bool:
        """True when the trip-to-trip energy spread was learned (two or more trips)."""
        return bool(np.any(np.isfinite(self.energy_std_j)))


def driving_classes(route: Route) -> dict[str, DrivingClass]:
    """The learned driving classes in a route's optional columns (empty: a declared route).

    Raises:
        RouteError: A class lacks one of :data:`LEARNED_COLUMNS`, or a value is out of range.
    """
    names: list[str] = []
    for column in route.extra:
        base, sep, cls = column.partition('@')
        if sep and base in LEARNED_COLUMNS and cls not in names:
            names.append(cls)
    where = f'route {route.source}: ' if route.source else 'route: '
    out: dict[str, DrivingClass] = {}
    for cls in names:
        missing = [c for c in LEARNED_COLUMNS if f'{c}@{cls}' not in route.extra]
        if missing:
            raise RouteError(where + f'driving class {cls!r} lacks the column {missing[0]}@{cls}')
        cols = {c: route.extra[f'{c}@{cls}'] for c in LEARNED_COLUMNS}
        speed = cols['speed_mps']
        if not np.all(np.isfinite(speed[:-1])) or np.any(speed[:-1] <= 0.0):
            raise RouteError(where + f'speed_mps@{cls} must be > 0 on every row but the last')
        p = np.nan_to_num(cols['stop_probability'], nan=0.0)
        if np.any((p < 0.0) | (p > 1.0)):
            raise RouteError(where + f'stop_probability@{cls} must lie in [0, 1]')
        dwell = np.nan_to_num(cols['dwell_s'], nan=0.0)
        if np.any(dwell < 0.0):
            raise RouteError(where + f'dwell_s@{cls} must be >= 0')
        scale = np.nan_to_num(cols['energy_scale'], nan=1.0)
        if np.any((scale < 0.2) | (scale > 5.0)):
            raise RouteError(where + f'energy_scale@{cls} must lie in [0.2, 5]')
        ref_m = cols['ref_mass_kg'][np.isfinite(cols['ref_mass_kg'])]
        ref_f = cols['ref_rolling_resistance'][np.isfinite(cols['ref_rolling_resistance'])]
        if not (len(ref_m) and len(ref_f) and ref_m[0] > 0.0 and 0.0 < ref_f[0] < 0.2):
            raise RouteError(where + f'ref_mass_kg@{cls} and ref_rolling_resistance@{cls} need '
                             'a positive value (mass in kg, f_r below 0.2)')
        opt = {c: np.nan_to_num(route.extra.get(f'{c}@{cls}', np.full(len(route.s_m), d)),
                                nan=d) for c, d in OPTIONAL_COLUMNS.items()}
        if np.any(np.abs(opt['mass_offset_kg']) > 0.9 * ref_m[0]):
            raise RouteError(where + f'mass_offset_kg@{cls} must stay within 90 % of '
                             f'ref_mass_kg@{cls}')
        persistence = opt['mass_persistence']
        if np.any((persistence < 0.0) | (persistence > 1.0)):
            raise RouteError(where + f'mass_persistence@{cls} must lie in [0, 1]')
        band_scale = float(opt['band_scale'][0])
        if not 0.1 <= band_scale <= 10.0:
            raise RouteError(where + f'band_scale@{cls} must lie in [0.1, 10]')
        weight = float(opt['rolling_resistance_weight'][0])
        if not 0.0 <= weight <= 1.0:
            raise RouteError(where + f'rolling_resistance_weight@{cls} must lie in [0, 1]')
        out[cls] = DrivingClass(cls, route.s_m, speed, cols['speed_std_mps'], p, dwell,
                                cols['dwell_std_s'], cols['energy_std_j'], scale,
                                float(ref_m[0]), float(ref_f[0]), opt['mass_offset_kg'],
                                persistence, band_scale, weight)
    return out


def route_with_classes(route: Route, classes: list[DrivingClass]) -> Route:
    """A copy of ``route`` with the classes' columns (they must share the route's rows)."""
    extra = dict(route.extra)
    for cls in classes:
        if cls.s_m.shape != route.s_m.shape:
            raise RouteError(f'driving class {cls.name!r} has other rows than the route')
        extra.update(cls.columns())
    return Route(route.s_m, route.elevation_m, route.speed_limit_mps, route.stop_dwell_s,
                 grade_smoothing_m=route.grade_smoothing_m, source=route.source, extra=extra)


def parse_class_schedule(text: str) -> list[tuple[str, list[tuple[float, float]]]]:
    """Parse ``energy_to_go.classes``: ``name@HH:MM-HH:MM+HH:MM-HH:MM;name2@...`` (UTC).

    A window ``a-b`` with ``b < a`` wraps past midnight. Empty text: no schedule.

    Returns:
        ``[(name, [(start_h, end_h), ...]), ...]`` in the order given.

    Raises:
        ValueError: naming the malformed part.
    """
    out: list[tuple[str, list[tuple[float, float]]]] = []
    for part in (p.strip() for p in text.split(';')):
        if not part:
            continue
        name, sep, spans = part.partition('@')
        name = name.strip()
        if not sep or not _CLASS_NAME.match(name):
            raise ValueError(f'class {part!r}: expected name@HH:MM-HH:MM[+HH:MM-HH:MM...]')
        windows = []
        for span in spans.split('+'):
            try:
                a, b = (x.strip() for x in span.split('-'))
                windows.append((_hours(a), _hours(b)))
            except ValueError as err:
                raise ValueError(f'class {name!r}: time window {span!r} is not '
                                 'HH:MM-HH:MM') from err
        out.append((name, windows))
    return out


def _hours(text: str) -> float:
    hh, mm = text.split(':')
    h, m = int(hh), int(mm)
    if not (0 <= h <= 24 and 0 <= m < 60) or h * 60 + m > 24 * 60:
        raise ValueError(text)
    return h + m / 60.0


def format_class_schedule(schedule: list[tuple[str, list[tuple[float, float]]]]) -> str:
    """Inverse of :func:`parse_class_schedule` (minutes rounded)."""
    def hhmm(h: float) -> str:
        minutes = int(round(h * 60.0)) % (24 * 60) if h < 24.0 else 24 * 60
        return f'{minutes // 60:02d}:{minutes % 60:02d}'
    return ';'.join(f'{name}@' + '+'.join(f'{hhmm(a)}-{hhmm(b)}' for a, b in windows)
                    for name, windows in schedule)


def pick_class(schedule: list[tuple[str, list[tuple[float, float]]]], available: list[str],
               hour_of_day: float) -> str:
    """The class whose time window holds ``hour_of_day`` [h, UTC] (first match).

    Falls back to :data:`ALL_CLASS` (or the first available class) when none matches.
    """
    h = hour_of_day % 24.0
    for name, windows in schedule:
        if name not in available:
            continue
        for a, b in windows:
            inside = (a <= h < b) if a <= b else (h >= a or h < b)
            if inside:
                return name
    return ALL_CLASS if ALL_CLASS in available else available[0]


#: The observed ratio is 1 until this much net energy was planned from the start [J].
OBSERVED_MIN_PLANNED_J = 0.2 * 3.6e6


def observed_ratio(measured_so_far_j: float, planned_so_far_j: float, covered_share: float,
                   prior_fraction: float) -> float:
    """Scale for the energy to go from the consumption observed so far [-].

    ``r`` = measured net energy since the trip start / planned (predicted) net energy from the
    route start to here, clamped to [0.5, 2], shrunk towards 1 by the covered share ``f``
    of the route: ``1 + (r - 1) f / (f + f0)`` (``f0`` = ``prior_fraction``, the weight of
    the plan, ``energy_to_go.observed_ratio_prior_fraction``). 1 with ``f0 <= 0`` or before
    :data:`OBSERVED_MIN_PLANNED_J` was planned. Plain Python (per published value).
    """
    if prior_fraction <= 0.0 or planned_so_far_j < OBSERVED_MIN_PLANNED_J:
        return 1.0
    r = measured_so_far_j / planned_so_far_j
    r = 0.5 if r < 0.5 else (2.0 if r > 2.0 else r)
    f = 0.0 if covered_share < 0.0 else (1.0 if covered_share > 1.0 else covered_share)
    return 1.0 + (r - 1.0) * f / (f + prior_fraction)


def band_j(energy_j: float, adapt_std_j: float, drive_std_j: float, model_error_share: float,
           z: float) -> tuple[float, float]:
    """The learned-profile band: ``E -+ z sqrt(s_adapt^2 + s_drive^2 + (c E)^2)`` [J].

    Args:
        energy_j: Expected energy to go [J].
        adapt_std_j: One-sigma effect of the online mass and f_r uncertainty [J].
        drive_std_j: Learned trip-to-trip spread of the remaining energy [J].
        model_error_share: Stated model error share ``c`` [-].
        z: Normal quantile of the nominal coverage (1.645 for 90 %).
    """
    half = z * math.sqrt(adapt_std_j * adapt_std_j + drive_std_j * drive_std_j
                         + (model_error_share * energy_j) ** 2)
    return energy_j - half, energy_j + half


def coverage_z(nominal: float) -> float:
    """Two-sided normal quantile for a nominal coverage (0.9 -> 1.645).

    ``statistics.NormalDist().inv_cdf``; its C implementation directly when there is one (the
    same function, without importing ``statistics``, ``fractions`` and ``decimal`` at the
    node's and every tool's start).
    """
    p = 0.5 + 0.5 * nominal
    if 0.0 < p < 1.0:
        try:
            from _statistics import _normal_dist_inv_cdf
        except ImportError:
            pass
        else:
            return float(_normal_dist_inv_cdf(p, 0.0, 1.0))
    from statistics import NormalDist
    return NormalDist().inv_cdf(p)


class LearnedProfile:
    """Geometry of a learned driving class on the predictor's grid (see module docstring).

    Args:
        route: The route (grid, grade).
        driving: The learned class.
        settings: Acceleration, deceleration and grid step of the profile.
    """

    def __init__(self, route: Route, driving: DrivingClass, settings: ProfileSettings,
                 model: VehicleModel) -> None:
        self.name = driving.name
        self.reference = driving.reference_model(model)
        length = route.length_m
        uniform = np.arange(0.0, length, settings.step_m)
        s = np.unique(np.concatenate((uniform, route.s_m)))
        s = s[(s >= 0.0) & (s <= length)]
        cruise = np.maximum(np.interp(s, driving.s_m, np.nan_to_num(driving.speed_mps,
                                                                    nan=MIN_CRUISE_MPS)),
                            MIN_CRUISE_MPS)
        event = (driving.stop_probability > 0.0) & (driving.s_m > 0.0) & (driving.s_m < length)
        ev_s = driving.s_m[event]
        ev_p = driving.stop_probability[event]
        ev_d = driving.dwell_s[event]
        idx = np.searchsorted(s, ev_s)
        lim_a = cruise.copy()
        lim_a[0] = lim_a[-1] = 0.0
        lim_b = lim_a.copy()
        lim_b[idx] = 0.0
        a, d = settings.accel_mps2, settings.decel_mps2
        v_a = _passes(s, lim_a, a, d)
        v_b = _passes(s, lim_b, a, d)
        ds, vm_a, acc_a, dt_a = _segment_times(s, v_a, a, d)
        _, vm_b, acc_b, dt_b = _segment_times(s, v_b, a, d)
        mid = s[:-1] + 0.5 * ds
        # Zone of each segment: its nearest event (zones meet half-way between events).
        if len(ev_s):
            k = np.clip(np.searchsorted(ev_s, mid), 1, max(len(ev_s) - 1, 1))
            if len(ev_s) > 1:
                k = np.where(np.abs(ev_s[k] - mid) < np.abs(mid - ev_s[k - 1]), k, k - 1)
            else:
                k = np.zeros_like(mid, dtype=np.intp)
            weight = ev_p[k]
        else:
            weight = np.zeros_like(mid)
        self.s = s
        self.ds = ds
        self.weight = weight
        self.dt_a, self.dt_b = dt_a, dt_b
        self.v_a, self.v_b = v_a, v_b
        self.grade = route.grade_at(mid)
        n = len(ds)
        # One model call for both profiles: every A segment, then the B segments that differ
        # from A (on the ramps into and out of the stop events; elsewhere B is A).
        self.differs = np.flatnonzero((vm_a != vm_b) | (acc_a != acc_b))
        diff = self.differs
        self.v_cat = np.concatenate((vm_a, vm_b[diff]))
        self.a_cat = np.concatenate((acc_a, acc_b[diff]))
        self.g_cat = np.concatenate((self.grade, self.grade[diff]))
        self.dt_cat = np.concatenate((dt_a, dt_b[diff]))
        self.sin_cat, self.cos_cat = grade_sin_cos(self.g_cat)
        # Load change along the route (learned): per grid point and per segment of v_cat.
        offset = np.broadcast_to(np.asarray(driving.mass_offset_kg, dtype=np.float64),
                                 driving.s_m.shape)
        self.mass_offset_kg = np.interp(s, driving.s_m, offset)
        seg_offset = np.interp(mid, driving.s_m, offset)
        self.offset_cat = np.concatenate((seg_offset, seg_offset[diff]))
        self.mid_cat = np.concatenate((mid, mid[diff]))
        self.persistence_lag_m = driving.s_m
        self.persistence = np.broadcast_to(np.asarray(driving.mass_persistence,
                                                      dtype=np.float64), driving.s_m.shape)
        self.has_offset = bool(np.any(self.offset_cat != 0.0))
        self.band_scale = driving.band_scale
        self.rolling_resistance_weight = driving.rolling_resistance_weight
        self.n = n
        # Expected standing time at each grid point (events only, not the terminals).
        stand = np.zeros_like(s)
        np.add.at(stand, idx, ev_p * ev_d)
        stand[0] = stand[-1] = 0.0
        self.standing_s = stand
        self.expected_dt = dt_a + weight * (dt_b - dt_a)
        self.drive_std_j = np.interp(s, driving.s_m, np.nan_to_num(driving.energy_std_j,
                                                                   nan=0.0))
        self.spread_known = driving.spread_known
        self.scale = np.interp(s, driving.s_m, np.nan_to_num(driving.energy_scale, nan=1.0))

    def offset_at(self, position_m: float) -> float:
        """The learned load offset at ``position_m`` [kg] (see :class:`DrivingClass`)."""
        return float(np.interp(position_m, self.s, self.mass_offset_kg))

    def table_j(self, model: VehicleModel, rho_kg_m3: float,
                anchor: tuple[float, float] | None = None) -> FloatArray:
        """Expected net energy [J] from each grid point to the end for ``model``.

        Without ``anchor`` the mass on each segment is the class's load profile,
        ``model.mass_kg + mass_offset(s)`` (``model`` at the reference mass). With
        ``anchor = (position_m, reference_mass_kg)``, ``model.mass_kg`` is the trip's estimate
        there: its offset from the profile, ``d = model.mass_kg - reference - offset(position)``,
        persists ahead as ``d * persistence(s - position)`` on top of the profile.
        """
        if self.has_offset or anchor is not None:
            # The tractive force is linear in the mass: add (dm) (k a + g (f_r cos + sin)).
            force = model.tractive_force_n(self.v_cat, self.a_cat, self.g_cat, rho_kg_m3)
            if anchor is None:
                dm = self.offset_cat
            else:
                pos, reference = anchor
                d = model.mass_kg - reference - self.offset_at(pos)
                keep = np.interp(self.mid_cat - pos, self.persistence_lag_m, self.persistence)
                dm = reference + self.offset_cat + d * keep - model.mass_kg
            force += dm * (model.rotating_mass_factor * self.a_cat + model.gravity_mps2
                           * (model.rolling_resistance_coefficient * self.cos_cat
                              + self.sin_cat))
            p = np.maximum(model.powertrain_dc_w(self.v_cat, force) + model.aux_power_w,
                           -model.max_regen_power_w)
        else:
            p = model.power_w(self.v_cat, self.a_cat, self.g_cat, rho_kg_m3)
        e = p * self.dt_cat
        seg = e[:self.n].copy()
        diff = self.differs
        seg[diff] += self.weight[diff] * (e[self.n:] - seg[diff])
        standing = float(model.power_w(0.0, 0.0, 0.0, rho_kg_m3)[()])
        after = np.concatenate((np.cumsum(seg[::-1])[::-1], [0.0]))
        dwell_e = self.standing_s * standing
        dwell_after = np.concatenate((np.cumsum(dwell_e[::-1])[::-1][1:], [0.0]))
        out: FloatArray = (after + dwell_after) * self.scale
        return out


# ---- many recomputes at once (the vectorised replay) ------------------------------------------
#: The parameters the online adaptation changes; :func:`planned_tables_j` batches models that
#: differ in these only.
_ADAPTED_FIELDS = ('mass_kg', 'rolling_resistance_coefficient')
_SHARED_FIELDS = tuple(f.name for f in dataclasses.fields(VehicleModel)
                       if f.name not in _ADAPTED_FIELDS)


def planned_tables_j(predictor: EnergyToGoPredictor, models: Sequence[VehicleModel],
                     rho_kg_m3: Sequence[float],
                     first_point: npt.ArrayLike | None = None,
                     chunk: int = 16384) -> FloatArray:
    """Planned-profile tables of many models at once (the batch twin of :meth:`table_j`).

    Row ``k`` is ``predictor.table_j(models[k], rho_kg_m3[k])`` on a declared route, computed
    with the same arithmetic element by element (:meth:`VehicleModel.power_w`'s force terms in
    its order, the same powertrain, the same reverse cumulative sums), so equal to it. Rows
    with the same mass, f_r, air density and first point are evaluated once.

    Args:
        predictor: A predictor on a declared route (no learned profile).
        models: The models; they may differ from ``models[0]`` only in the mass and the rolling
            resistance (the online adaptation's models).
        rho_kg_m3: Air density of each row [kg/m^3].
        first_point: Per row, the first grid point whose value is wanted (None: all). The
            table from there to the end only needs the segments from there on (the reverse sums
            start at the end: the values are the full table's); the points before are NaN.
        chunk: Elements per model evaluation: the temporaries stay in the L2/L3 cache, and the
            ~45 numpy calls per chunk cost little against its elements (on the reference trip's
            557 k elements: 4096 -> 16384 took the function from 71 to 54 ms here).

    Returns:
        ``(len(models), grid points)`` net energy from each grid point to the end [J].

    Raises:
        ValueError: A learned predictor, or models that differ in another parameter.
    """
    if predictor.learned is not None:
        raise ValueError('planned_tables_j: the predictor has a learned profile')
    n_out = len(models)
    n_grid = len(predictor._s)
    n_seg = n_grid - 1
    if n_out == 0:
        return np.zeros((0, n_grid))
    first = (np.zeros(n_out, dtype=np.intp) if first_point is None
             else np.clip(np.asarray(first_point, dtype=np.intp), 0, n_seg))
    base = models[0]
    shared = tuple(getattr(base, f) for f in _SHARED_FIELDS)
    keys: dict[tuple[float, float, float, int], int] = {}
    which = np.empty(n_out, dtype=np.intp)
    for k, (model, rho) in enumerate(zip(models, rho_kg_m3, strict=True)):
        if model is not base and tuple(getattr(model, f) for f in _SHARED_FIELDS) != shared:
            raise ValueError('planned_tables_j: the models differ in more than mass and f_r')
        key = (float(model.mass_kg), float(model.rolling_resistance_coefficient), float(rho),
               int(first[k]))
        which[k] = keys.setdefault(key, len(keys))
    uniq = np.array(list(keys), dtype=np.float64).reshape(-1, 4)
    n_u = len(uniq)
    start = uniq[:, 3].astype(np.intp)
    # The segments evaluated, row after row: row u holds segments start[u] .. n_seg - 1.
    count = n_seg - start
    offset = np.concatenate(([0], np.cumsum(count)))
    total = int(offset[-1])
    row_of = np.repeat(np.arange(n_u), count)
    seg_of = np.arange(total) - np.repeat(offset[:-1] - start, count)
    v_all = np.maximum(predictor._v_mean, 0.0)
    g_all = predictor._grade
    root_all = np.multiply(g_all, g_all)
    root_all += 1.0
    np.sqrt(root_all, out=root_all)  # sqrt(1 + tan^2(alpha)), as power_w
    g_acc = base.gravity_mps2
    mass, f_r, rho_u = uniq[:, 0], uniq[:, 1], uniq[:, 2]
    # power_w's constants per row, its terms in its order.
    k_inertia = base.rotating_mass_factor * mass
    k_roll = f_r * mass * g_acc
    k_aero = 0.5 * base.drag_coefficient * base.frontal_area_m2
    k_rho = rho_u * k_aero
    k_grade = mass * g_acc
    wind = base.headwind_mps
    power = np.empty(total)
    for lo in range(0, total, chunk):
        hi = min(lo + chunk, total)
        seg, row = seg_of[lo:hi], row_of[lo:hi]
        v = v_all.take(seg)
        slope_force = g_all.take(seg)
        slope_force *= k_grade.take(row)
        slope_force += k_roll.take(row)
        slope_force /= root_all.take(seg)
        force = predictor._a.take(seg)
        force *= k_inertia.take(row)
        force += slope_force
        rel = v + wind if wind != 0.0 else v
        aero = k_rho.take(row, out=slope_force)
        aero *= rel
        aero *= np.abs(rel) if wind != 0.0 else rel
        force += aero
        p_dc = base.powertrain_dc_w(v, force)
        p_dc += base.aux_power_w
        np.maximum(p_dc, -base.max_regen_power_w, out=power[lo:hi])
    # _planned_table_j, every row at once: segment energies right-aligned in a NaN-padded
    # array (the reverse sums from the end see the same numbers in the same order; the
    # padding makes the points before a row's first point NaN), summed straight into place.
    seg_e = np.full((n_u, n_seg), np.nan)
    power *= predictor._dt.take(seg_of)
    seg_e[np.arange(n_seg)[None, :] >= start[:, None]] = power  # row after row, as ``power``
    tables = np.empty((n_u, n_grid))
    tables[:, -1] = 0.0
    np.cumsum(seg_e[:, ::-1], axis=1, out=tables[:, -2::-1])
    # The dwell energies depend on the row only through the standing power (the aux load):
    # their reverse sums once per distinct standing power.
    dwell_rows: dict[float, list[int]] = {}
    for u, r in enumerate(rho_u.tolist()):
        dwell_rows.setdefault(float(base.power_w(0.0, 0.0, 0.0, r)[()]), []).append(u)
    for standing, rows in dwell_rows.items():
        dwell_e = predictor._dwell_inner * standing
        dwell_after = np.zeros(n_grid)
        dwell_after[:-1] = np.cumsum(dwell_e[::-1])[::-1][1:]
        if len(rows) == n_u:
            tables += dwell_after
        else:
            tables[rows] += dwell_after
    if n_u == n_out:  # every row distinct: ``which`` is 0, 1, 2, ...
        return tables
    out: FloatArray = tables[which]
    return out


def first_grid_points(predictor: EnergyToGoPredictor, positions_m: FloatArray
                      ) -> npt.NDArray[np.intp]:
    """The first grid point whose table value :func:`energy_to_go_at_j` reads at each position.

    (:func:`planned_tables_j`'s ``first_point`` for tables read at these positions only.)
    """
    grid = predictor.learned.s if predictor.learned is not None else predictor._s
    i0 = _lookup_cells(predictor, np.asarray(positions_m, dtype=np.float64))[0]
    j = np.searchsorted(grid, predictor._lookup_s[i0], side='right') - 1
    out: npt.NDArray[np.intp] = np.clip(j, 0, len(grid) - 1)
    return out


def _lookup_cells(predictor: EnergyToGoPredictor, pos: FloatArray
                  ) -> tuple[npt.NDArray[np.intp], npt.NDArray[np.intp], npt.NDArray[np.bool_]]:
    """:meth:`_interp`'s lookup cells ``(i0, i1)`` at ``pos`` and where it interpolates."""
    n_lookup = len(predictor._lookup_s)
    inside = (pos > 0.0) & (pos < predictor._length)
    idx = np.where(inside, pos / predictor._step, 0.0).astype(np.intp)
    last = inside & (idx >= n_lookup - 1)
    mid = inside & ~last
    i0 = np.where(mid, idx, np.where(last, n_lookup - 1, 0))
    i1 = np.minimum(i0 + 1, n_lookup - 1)
    return i0, i1, mid


def planned_band_tables_j(point_j: FloatArray, low_j: FloatArray,
                          high_j: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Lower and upper band tables from the point and band-model tables (as :meth:`recompute`)."""
    lo: FloatArray = np.minimum(np.minimum(low_j, high_j), point_j)
    hi: FloatArray = np.maximum(np.maximum(low_j, high_j), point_j)
    return lo, hi


def energy_to_go_at_j(predictor: EnergyToGoPredictor, tables_j: FloatArray,
                      rows: npt.NDArray[np.intp], positions_m: FloatArray) -> FloatArray:
    """Energy to go [J] at many positions, each from its own table (batch :meth:`energy_to_go_j`).

    Element ``i`` equals ``predictor.energy_to_go_j(positions_m[i])`` after a recompute whose
    table (or band table) was ``tables_j[rows[i]]``: the table resampled onto the lookup grid
    with ``np.interp``'s arithmetic, then :meth:`_interp`'s, so the same numbers.

    Args:
        predictor: The predictor the tables belong to (its grid and lookup grid).
        tables_j: ``(tables, grid points)`` tables [J] (:func:`planned_tables_j`).
        rows: The table of each position.
        positions_m: Positions along the route [m].
    """
    grid = predictor.learned.s if predictor.learned is not None else predictor._s
    xs = predictor._lookup_s
    step, length = predictor._step, predictor._length
    n_grid = len(grid)
    pos = np.asarray(positions_m, dtype=np.float64)
    rows = np.asarray(rows, dtype=np.intp)
    i0, i1, mid = _lookup_cells(predictor, pos)
    j_of = np.searchsorted(grid, xs, side='right') - 1  # np.interp's interval of each x

    def lookup(i: npt.NDArray[np.intp]) -> FloatArray:
        x = xs[i]
        j = j_of[i]
        jc = np.clip(j, 0, n_grid - 1)
        y0 = tables_j[rows, jc]
        value: FloatArray = y0.copy()
        inner = (j >= 0) & (j < n_grid - 1) & (grid[jc] != x)
        if np.any(inner):
            jj = jc[inner]
            y1 = tables_j[rows[inner], jj + 1]
            slope = (y1 - y0[inner]) / (grid[jj + 1] - grid[jj])
            value[inner] = slope * (x[inner] - grid[jj]) + y0[inner]
        return value

    e0, e1 = lookup(i0), lookup(i1)
    s0 = i0.astype(np.float64) * step
    s1 = np.minimum(s0 + step, length)
    with np.errstate(invalid='ignore', divide='ignore'):
        f = (pos - s0) / (s1 - s0)
        between = e0 * (1.0 - f) + e1 * f
    out: FloatArray = np.where(mid, between, np.where(pos >= length, 0.0, e0))
    return out
