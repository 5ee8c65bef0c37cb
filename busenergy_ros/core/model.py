"""Longitudinal dynamics to DC power: the paper's equation (6) with a loss-map powertrain.

    F_wheel = m_eff a + f_r m g cos(alpha) + 1/2 rho C_d A_f (V + w)|V + w| + m g sin(alpha)
    P_wheel = F_wheel V

(paper eqs. 1-6; ``m_eff = rotating_mass_factor * m``; ``w`` = headwind, 0 by default; the grade
``alpha`` comes from the route as rise over run). ``P_wheel`` goes through the powertrain
(:mod:`busenergy_ros.core.powertrain`): a loss map or two constant efficiencies, the torque-limit
curve, and the regeneration limits:

- below ``regen_min_speed_mps`` nothing is regenerated (friction brakes);
- regenerating motor torque is limited by the torque-limit curve (friction brakes take the rest);
- if the powertrain's losses exceed the recoverable wheel power, nothing returns (``P_DC = 0``);
- the net power into the battery as ``dc_power`` measures it (powertrain + ``aux_power_w``) is
  capped at ``max_regen_power_w``.

Sign: positive = drawn from the battery, negative = regenerated into it (CONTRACT section 1).
At standstill (speed below :data:`STANDSTILL_SPEED_MPS`) the prediction is exactly
``aux_power_w``.

Term-by-term vectorised functions follow the FASTSim road-load split; :meth:`VehicleModel.power_w`
(arrays) and :meth:`VehicleModel.power_scalar` (floats) perform the same arithmetic.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any, Mapping

import numpy as np
import numpy.typing as npt

from busenergy_ros.core.params import ParamsFile
from busenergy_ros.core.powertrain import LossMap, torque_limit_nm, torque_limit_scalar_nm

if TYPE_CHECKING:
    from busenergy_ros.core.settings import Settings

FloatArray = npt.NDArray[np.float64]

STANDSTILL_SPEED_MPS = 0.05


def inertia_force_n(mass_kg: float, rotating_mass_factor: float,
                    accel_mps2: npt.ArrayLike) -> FloatArray:
    """m_eff a [N]."""
    return np.asarray(accel_mps2, dtype=np.float64) * (rotating_mass_factor * mass_kg)


def rolling_force_n(mass_kg: float, f_r: float, g_mps2: float,
                    cos_alpha: npt.ArrayLike) -> FloatArray:
    """f_r m g cos(alpha) [N] (paper eq. 3)."""
    return np.asarray(cos_alpha, dtype=np.float64) * (f_r * mass_kg * g_mps2)


def aero_force_n(rho_kg_m3: npt.ArrayLike, c_d: float, area_m2: float,
                 speed_mps: npt.ArrayLike, headwind_mps: float = 0.0) -> FloatArray:
    """1/2 rho C_d A_f (V + w)|V + w| [N] (paper eq. 5, with an optional headwind w)."""
    rel = np.asarray(speed_mps, dtype=np.float64) + headwind_mps
    return (0.5 * c_d * area_m2) * np.asarray(rho_kg_m3, dtype=np.float64) * rel * np.abs(rel)


def grade_force_n(mass_kg: float, g_mps2: float, sin_alpha: npt.ArrayLike) -> FloatArray:
    """m g sin(alpha) [N]."""
    return np.asarray(sin_alpha, dtype=np.float64) * (mass_kg * g_mps2)


def grade_sin_cos(grade: npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
    """sin and cos of the road angle from a grade given as rise over run."""
    g = np.asarray(grade, dtype=np.float64)
    inv = 1.0 / np.sqrt(1.0 + g * g)
    return g * inv, inv


@dataclass(frozen=True)
class VehicleModel:
    """Vehicle and powertrain parameters (SI) and the DC-power model built on them."""

    mass_kg: float
    rotating_mass_factor: float
    frontal_area_m2: float
    drag_coefficient: float
    rolling_resistance_coefficient: float
    wheel_radius_m: float
    gear_ratio: float
    drive_efficiency: float
    regen_efficiency: float
    max_regen_power_w: float
    regen_min_speed_mps: float
    aux_power_w: float
    max_motor_torque_nm: float
    max_motor_power_w: float
    headwind_mps: float = 0.0
    gravity_mps2: float = 9.81
    loss_map: LossMap | None = None
    drive_efficiency_scale: float = 1.0
    regen_efficiency_scale: float = 1.0

    @classmethod
    def from_settings(cls, settings: Settings) -> VehicleModel:
        """Build from typed settings: vehicle, powertrain (with its loaded loss map), environment.
        """
        v, p, e = settings.vehicle, settings.powertrain, settings.environment
        return cls(
            mass_kg=v.mass_kg,
            rotating_mass_factor=v.rotating_mass_factor,
            frontal_area_m2=v.frontal_area_m2,
            drag_coefficient=v.drag_coefficient,
            rolling_resistance_coefficient=v.rolling_resistance_coefficient,
            wheel_radius_m=v.wheel_radius_m,
            gear_ratio=v.gear_ratio,
            drive_efficiency=p.drive_efficiency,
            regen_efficiency=p.regen_efficiency,
            max_regen_power_w=p.max_regen_power_w,
            regen_min_speed_mps=p.regen_min_speed_mps,
            aux_power_w=p.aux_power_w,
            max_motor_torque_nm=p.max_motor_torque_nm,
            max_motor_power_w=p.max_motor_power_w,
            headwind_mps=e.headwind_mps,
            gravity_mps2=e.gravity_mps2,
            loss_map=p.loss_map,
            drive_efficiency_scale=p.drive_efficiency_scale,
            regen_efficiency_scale=p.regen_efficiency_scale,
        )

    @classmethod
    def from_params(cls, params: ParamsFile | Mapping[str, Any],
                    loss_map: LossMap | None = None) -> VehicleModel:
        """Build from dotted parameters (older callers; new code: :meth:`from_settings`).

        A :class:`ParamsFile` without ``loss_map`` is resolved through
        :func:`~busenergy_ros.core.settings.load_settings` (which reads its loss map).
        """
        if loss_map is None and isinstance(params, ParamsFile):
            from busenergy_ros.core.settings import load_settings
            return cls.from_settings(load_settings(params, load_route=False))
        v = params.values if isinstance(params, ParamsFile) else params
        return cls(
            mass_kg=v['vehicle.mass_kg'],
            rotating_mass_factor=v['vehicle.rotating_mass_factor'],
            frontal_area_m2=v['vehicle.frontal_area_m2'],
            drag_coefficient=v['vehicle.drag_coefficient'],
            rolling_resistance_coefficient=v['vehicle.rolling_resistance_coefficient'],
            wheel_radius_m=v['vehicle.wheel_radius_m'],
            gear_ratio=v['vehicle.gear_ratio'],
            drive_efficiency=v['powertrain.drive_efficiency'],
            regen_efficiency=v['powertrain.regen_efficiency'],
            max_regen_power_w=v['powertrain.max_regen_power_w'],
            regen_min_speed_mps=v['powertrain.regen_min_speed_mps'],
            aux_power_w=v['powertrain.aux_power_w'],
            max_motor_torque_nm=v['powertrain.max_motor_torque_nm'],
            max_motor_power_w=v['powertrain.max_motor_power_w'],
            headwind_mps=v['environment.headwind_mps'],
            gravity_mps2=v['environment.gravity_mps2'],
            loss_map=loss_map,
            drive_efficiency_scale=v.get('powertrain.drive_efficiency_scale', 1.0),
            regen_efficiency_scale=v.get('powertrain.regen_efficiency_scale', 1.0),
        )

    def with_changes(self, **changes: Any) -> VehicleModel:
        """A copy with some parameters replaced (e.g. an adapted mass)."""
        return replace(self, **changes)

    # ---- torque limit ------------------------------------------------------------------
    def torque_limit_nm(self, omega_rad_s: npt.ArrayLike) -> FloatArray:
        """Torque-limit curve min(T_max, P_max / omega) [N m] (:func:`torque_limit_nm`)."""
        return torque_limit_nm(omega_rad_s, self.max_motor_torque_nm, self.max_motor_power_w)

    def motor_operating_point(self, speed_mps: npt.ArrayLike,
                              force_n: npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Motor speed [rad/s] and torque [N m] from wheel speed and tractive force."""
        v = np.asarray(speed_mps, dtype=np.float64)
        f = np.asarray(force_n, dtype=np.float64)
        return v * (self.gear_ratio / self.wheel_radius_m), f * (self.wheel_radius_m /
                                                                  self.gear_ratio)

    # ---- forces ------------------------------------------------------------------------
    def tractive_force_n(self, speed_mps: npt.ArrayLike, accel_mps2: npt.ArrayLike,
                         grade: npt.ArrayLike, rho_kg_m3: npt.ArrayLike) -> FloatArray:
        """F_wheel [N]: inertia + rolling + aero + grade (paper eq. 6 without V / eta)."""
        sin_a, cos_a = grade_sin_cos(grade)
        m, g = self.mass_kg, self.gravity_mps2
        force: FloatArray = (inertia_force_n(m, self.rotating_mass_factor, accel_mps2)
                             + rolling_force_n(m, self.rolling_resistance_coefficient, g, cos_a)
                             + aero_force_n(rho_kg_m3, self.drag_coefficient,
                                            self.frontal_area_m2, speed_mps, self.headwind_mps)
                             + grade_force_n(m, g, sin_a))
        return force

    # ---- vectorised DC power -----------------------------------------------------------
    def powertrain_dc_w(self, speed_mps: npt.ArrayLike, force_n: npt.ArrayLike) -> FloatArray:
        """Powertrain DC power [W] (without aux) from wheel speed and tractive force."""
        v = np.maximum(np.asarray(speed_mps, dtype=np.float64), 0.0)
        f = np.asarray(force_n, dtype=np.float64)
        ratio = self.gear_ratio / self.wheel_radius_m
        omega = v * ratio
        torque = f / ratio
        # Regenerating torque beyond the torque-limit curve goes to the friction brakes;
        # driving torque is never below -t_lim, so one maximum serves both branches.
        t_motor = np.maximum(torque, -self.torque_limit_nm(omega))
        p_mech = t_motor * omega
        driving = f > 0.0
        if self.loss_map is not None:
            p_pt = p_mech + self.loss_map.loss(omega, t_motor)
            regen = np.minimum(p_pt, 0.0)
        else:
            p_pt = p_mech / self.drive_efficiency
            regen = p_mech * self.regen_efficiency
        regen[v < self.regen_min_speed_mps] = 0.0
        if self.drive_efficiency_scale != 1.0:
            p_pt = p_pt / self.drive_efficiency_scale
        if self.regen_efficiency_scale != 1.0:
            regen = regen * self.regen_efficiency_scale
        out: FloatArray = np.where(driving, p_pt, regen)
        out[v < STANDSTILL_SPEED_MPS] = 0.0
        return out

    def power_w(self, speed_mps: npt.ArrayLike, accel_mps2: npt.ArrayLike,
                grade: npt.ArrayLike, rho_kg_m3: npt.ArrayLike,
                chunk: int = 16384) -> FloatArray:
        """Predicted DC power [W] at the battery (powertrain + aux, regen cap applied).

        Evaluated in chunks of ``chunk`` samples so the temporaries stay in the CPU cache.
        """
        v_all, a_all, g_all, r_all = np.broadcast_arrays(
            np.asarray(speed_mps, dtype=np.float64), np.asarray(accel_mps2, dtype=np.float64),
            np.asarray(grade, dtype=np.float64), np.asarray(rho_kg_m3, dtype=np.float64))
        out = np.empty(v_all.shape, dtype=np.float64)
        flat_out = out.reshape(-1)
        flats = [x.reshape(-1) for x in (v_all, a_all, g_all, r_all)]
        for lo in range(0, flat_out.size, chunk):
            v, a, g, r = (x[lo:lo + chunk] for x in flats)
            v = np.maximum(v, 0.0)
            force = self.tractive_force_n(v, a, g, r)
            p_dc = self.powertrain_dc_w(v, force)
            p_dc += self.aux_power_w
            np.maximum(p_dc, -self.max_regen_power_w, out=flat_out[lo:lo + chunk])
        return out

    # ---- scalar DC power (the streaming twin) ------------------------------------------
    def power_scalar(self, speed_mps: float, accel_mps2: float, grade: float,
                     rho_kg_m3: float) -> float:
        """Predicted DC power [W] for one sample; same arithmetic as :meth:`power_w`."""
        v = speed_mps if speed_mps > 0.0 else 0.0
        if v < STANDSTILL_SPEED_MPS:
            return self.aux_power_w
        inv = 1.0 / math.sqrt(1.0 + grade * grade)
        sin_a, cos_a = grade * inv, inv
        m, g = self.mass_kg, self.gravity_mps2
        rel = v + self.headwind_mps
        force = (accel_mps2 * (self.rotating_mass_factor * m)
                 + cos_a * (self.rolling_resistance_coefficient * m * g)
                 + (0.5 * self.drag_coefficient * self.frontal_area_m2) * rho_kg_m3 * rel
                 * abs(rel)
                 + sin_a * (m * g))
        return self.power_from_force_scalar(v, force)

    def power_probe_scalar(self, speed_mps: float, accel_mps2: float, delta_mps2: float,
                           grade: float, rho_kg_m3: float) -> tuple[float, float]:
        """DC power [W] at ``accel`` and at ``accel + delta`` (one sample).

        The resistive forces are computed once; each value equals :meth:`power_scalar` at that
        acceleration to rounding.
        """
        v = speed_mps if speed_mps > 0.0 else 0.0
        if v < STANDSTILL_SPEED_MPS:
            return self.aux_power_w, self.aux_power_w
        inv = 1.0 / math.sqrt(1.0 + grade * grade)
        m, g = self.mass_kg, self.gravity_mps2
        rel = v + self.headwind_mps
        m_eff = self.rotating_mass_factor * m
        resist = (inv * (self.rolling_resistance_coefficient * m * g)
                  + (0.5 * self.drag_coefficient * self.frontal_area_m2) * rho_kg_m3 * rel
                  * abs(rel)
                  + grade * inv * (m * g))
        dc = self.power_from_force_scalar
        return (dc(v, accel_mps2 * m_eff + resist),
                dc(v, (accel_mps2 + delta_mps2) * m_eff + resist))

    def power_from_force_scalar(self, v: float, force: float) -> float:
        """DC power [W] at the battery for a moving speed ``v`` [m/s] and wheel force [N]."""
        ratio = self.gear_ratio / self.wheel_radius_m
        omega = v * ratio
        torque = force / ratio
        t_lim = torque_limit_scalar_nm(omega, self.max_motor_torque_nm, self.max_motor_power_w)
        if force > 0.0:
            if self.loss_map is not None:
                p_pt = torque * omega + self.loss_map.loss_scalar(omega, torque)
            else:
                p_pt = torque * omega / self.drive_efficiency
            if self.drive_efficiency_scale != 1.0:
                p_pt = p_pt / self.drive_efficiency_scale
        elif v >= self.regen_min_speed_mps:
            t_brake = torque if torque > -t_lim else -t_lim
            if self.loss_map is not None:
                p_pt = t_brake * omega + self.loss_map.loss_scalar(omega, t_brake)
                if p_pt > 0.0:
                    p_pt = 0.0
            else:
                p_pt = t_brake * omega * self.regen_efficiency
            if self.regen_efficiency_scale != 1.0:
                p_pt = p_pt * self.regen_efficiency_scale
        else:
            p_pt = 0.0
        p_dc = p_pt + self.aux_power_w
        return p_dc if p_dc > -self.max_regen_power_w else -self.max_regen_power_w
