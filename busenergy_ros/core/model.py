"""Longitudinal dynamics to DC power: the paper's equation (6) with a loss-map powertrain.

    F_wheel = m_eff a + f_r m g cos(alpha) + 1/2 rho C_d A_f (V + w)|V + w| + m g sin(alpha)
    P_wheel = F_wheel V

(paper eqs. 1-6; ``m_eff = rotating_mass_factor * m``; ``w`` = headwind, 0 by default; the grade
``alpha`` comes from the route as rise over run). ``P_wheel`` goes through the powertrain
(:mod:`busenergy_ros.core.powertrain`): a loss map or two constant efficiencies, the torque-limit
curve, and the regeneration limits:

- below ``regen_min_speed_mps`` nothing is regenerated (friction brakes);
- regenerating motor torque is limited by the torque-limit curve (friction brakes take the rest),
  and below ``regen_fade_speed_mps`` (when it is above ``regen_min_speed_mps``) by that curve
  times ``(V - regen_min_speed_mps) / (regen_fade_speed_mps - regen_min_speed_mps)``: the
  linear low-speed fade of a drive controller, which hands the braking over to the friction
  brakes gradually instead of at one speed;
- braking, ``P_DC = P_wheel + P_loss`` as when driving (paper eq. 7): where the powertrain's
  losses exceed the recoverable wheel power (gentle braking, or full torque at low speed) the
  difference is drawn, continuous with driving at zero wheel power;
- the net power into the battery as ``dc_power`` measures it (powertrain + ``aux_power_w``) is
  capped at ``max_regen_power_w``.

Sign: positive = drawn from the battery, negative = regenerated into it (CONTRACT section 1).
At standstill (speed below :data:`STANDSTILL_SPEED_MPS`) the prediction is exactly
``aux_power_w``.

Term-by-term vectorised functions follow the FASTSim road-load split; :meth:`VehicleModel.power_w`
(arrays) and :meth:`VehicleModel.power_scalar` (floats) perform the same arithmetic.
"""
from __future__ import annotations

import functools
import math
import os
from dataclasses import dataclass, fields
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from busenergy_ros.core.powertrain import LossMap, torque_limit_nm, torque_limit_scalar_nm

if TYPE_CHECKING:
    from busenergy_ros.core.settings import Settings

FloatArray = npt.NDArray[np.float64]

STANDSTILL_SPEED_MPS = 0.05


def load_loss_map(path: str | Path) -> LossMap:
    """``LossMap.from_csv(path)``, read once per process while the file is unchanged.

    A batch worker builds a model per trip from the same parameters file: the map is parsed
    once (keyed on the path, its modification time and size) and shared; its arrays are made
    read-only, so a shared map cannot be changed behind another model's back.
    """
    try:
        st = os.stat(path)
    except OSError:
        return LossMap.from_csv(path)  # raises the loader's own one-line error
    return _loss_map_cached(os.fspath(path), st.st_mtime_ns, st.st_size)


@functools.lru_cache(maxsize=8)
def _loss_map_cached(path: str, mtime_ns: int, size: int) -> LossMap:
    del mtime_ns, size  # part of the cache key only: a changed file is read again
    loss_map = LossMap.from_csv(path)
    for array in (loss_map.speeds_rad_s, loss_map.torques_nm, loss_map.loss_w):
        array.flags.writeable = False
    return loss_map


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
    regen_fade_speed_mps: float = 0.0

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
            regen_fade_speed_mps=p.regen_fade_speed_mps,
        )

    def with_changes(self, **changes: Any) -> VehicleModel:
        """A copy with some parameters replaced (e.g. an adapted mass).

        What :func:`dataclasses.replace` does (the class has no ``__post_init__`` and no
        ``InitVar``), without re-running the generated ``__init__`` over all 20 fields: the
        online adaptation builds ~600 models per 36-minute replay, where ``replace`` was ~8 %
        of a fleet job.

        Raises:
            TypeError: A name that is not a field (as ``replace``).
        """
        unknown = changes.keys() - _MODEL_FIELDS
        if unknown:
            raise TypeError(f'VehicleModel has no field(s) {sorted(unknown)}')
        new = object.__new__(type(self))
        state = new.__dict__
        state.update(self.__dict__)
        state.update(changes)
        return new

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
        v, f = np.broadcast_arrays(v, f)
        out: FloatArray = self._powertrain_dc_chunk(np.ascontiguousarray(v).reshape(-1),
                                                    np.array(f, dtype=np.float64).reshape(-1))
        return out.reshape(v.shape)

    def _powertrain_dc_chunk(self, v: FloatArray, force: FloatArray) -> FloatArray:
        """:meth:`powertrain_dc_w` on 1-D arrays (``v`` >= 0); ``force`` is overwritten.

        The same arithmetic as :meth:`power_from_force_scalar`, element by element, with
        in-place temporaries (the operations, not the arithmetic, are what cost here).
        """
        ratio = self.gear_ratio / self.wheel_radius_m
        omega = v * ratio
        braking = force <= 0.0
        torque = np.divide(force, ratio, out=force)
        # Regenerating torque beyond the torque-limit curve goes to the friction brakes;
        # driving torque is never below -t_lim, so one maximum serves both branches:
        # -t_lim = max(-P_max / omega, -T_max). At standstill P_max / omega is huge, so the
        # peak torque applies.
        t_lim = np.maximum(omega, 1e-300)
        np.divide(-self.max_motor_power_w, t_lim, out=t_lim)
        np.maximum(t_lim, -self.max_motor_torque_nm, out=t_lim)
        v_min, v_fade = self.regen_min_speed_mps, self.regen_fade_speed_mps
        if v_fade > v_min:
            # The low-speed fade: the limit times (v - v_min) / (v_fade - v_min) in [0, 1].
            share = np.subtract(v, v_min)
            share *= 1.0 / (v_fade - v_min)
            np.clip(share, 0.0, 1.0, out=share)
            t_lim *= share
        t_motor = np.maximum(torque, t_lim, out=torque)
        p_pt = np.multiply(t_motor, omega, out=t_lim)  # p_mech
        if self.loss_map is not None:
            # P_DC = P_wheel + P_loss on both sides of zero (paper eq. 7): a braking whose
            # losses exceed the recoverable power draws the difference.
            p_pt += self.loss_map.loss(omega, t_motor)
            np.copyto(t_motor, p_pt)
            regen = t_motor
        else:
            regen = np.multiply(p_pt, self.regen_efficiency, out=t_motor)
            p_pt /= self.drive_efficiency
        np.copyto(regen, 0.0, where=v < self.regen_min_speed_mps)
        if self.drive_efficiency_scale != 1.0:
            p_pt /= self.drive_efficiency_scale
            # a braking that draws (its losses above the wheel power) is drawn power
            np.divide(regen, self.drive_efficiency_scale, out=regen, where=regen > 0.0)
        if self.regen_efficiency_scale != 1.0:
            np.multiply(regen, self.regen_efficiency_scale, out=regen, where=regen < 0.0)
        np.copyto(p_pt, regen, where=braking)
        np.copyto(p_pt, 0.0, where=v < STANDSTILL_SPEED_MPS)
        return p_pt

    def power_w(self, speed_mps: npt.ArrayLike, accel_mps2: npt.ArrayLike,
                grade: npt.ArrayLike, rho_kg_m3: npt.ArrayLike,
                chunk: int = 16384) -> FloatArray:
        """Predicted DC power [W] at the battery (powertrain + aux, regen cap applied).

        Evaluated in chunks of ``chunk`` samples so the temporaries stay in the CPU cache.
        All-scalar input at standstill (e.g. the standing power of the energy-to-go table)
        takes the scalar path: it returns ``aux_power_w`` exactly as the array path does.
        """
        if (isinstance(speed_mps, float) and speed_mps < STANDSTILL_SPEED_MPS
                and isinstance(accel_mps2, float) and isinstance(grade, float)
                and isinstance(rho_kg_m3, float) and self.aux_power_w > -self.max_regen_power_w):
            return np.asarray(self.aux_power_w + 0.0)
        inputs = [np.asarray(x, dtype=np.float64) for x in (speed_mps, accel_mps2, grade,
                                                             rho_kg_m3)]
        shape = max((x.shape for x in inputs), key=len)
        flats: list[Any]
        if all(x.ndim == 0 or x.shape == shape for x in inputs):
            # Arrays of one shape and scalars (the usual calls): no broadcast copies; a
            # scalar stays a float, which every operation below broadcasts.
            flats = [x.reshape(-1) if x.ndim else float(x) for x in inputs]
        else:
            arrays = np.broadcast_arrays(*inputs)
            shape = arrays[0].shape
            flats = [x.reshape(-1) for x in arrays]
        out = np.empty(shape, dtype=np.float64)
        flat_out = out.reshape(-1)
        if not isinstance(flats[0], np.ndarray):  # the speed sets the length of every chunk
            flats[0] = np.full(flat_out.size, flats[0])
        m, g_acc = self.mass_kg, self.gravity_mps2
        k_inertia = self.rotating_mass_factor * m
        k_roll = self.rolling_resistance_coefficient * m * g_acc
        k_aero = 0.5 * self.drag_coefficient * self.frontal_area_m2
        k_grade = m * g_acc
        wind = self.headwind_mps
        for lo in range(0, flat_out.size, chunk):
            v, a, g, r = (x[lo:lo + chunk] if isinstance(x, np.ndarray) else x for x in flats)
            v = np.maximum(v, 0.0)
            # F_wheel = inertia + (rolling + grade) + aero: f_r m g cos(alpha) + m g sin(alpha)
            # = (f_r m g + m g tan(alpha)) / sqrt(1 + tan^2(alpha)), with the grade as tan.
            size = len(v)
            root = np.multiply(g, g, out=np.empty(size))  # (grade or accel may be scalars)
            root += 1.0
            np.sqrt(root, out=root)
            slope_force = np.multiply(g, k_grade, out=np.empty(size))
            slope_force += k_roll
            slope_force /= root
            force = np.multiply(a, k_inertia, out=root)
            force += slope_force
            rel = v + wind if wind != 0.0 else v
            aero = np.multiply(r, k_aero, out=slope_force)
            aero *= rel
            aero *= np.abs(rel) if wind != 0.0 else rel  # (v >= 0 here)
            force += aero
            p_dc = self._powertrain_dc_chunk(v, force)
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
        m, g = self.mass_kg, self.gravity_mps2
        rel = v + self.headwind_mps
        # power_w's terms in its order: f_r m g cos(alpha) + m g sin(alpha) as one quotient.
        force = (accel_mps2 * (self.rotating_mass_factor * m)
                 + (grade * (m * g) + self.rolling_resistance_coefficient * m * g)
                 / math.sqrt(1.0 + grade * grade)
                 + rho_kg_m3 * (0.5 * self.drag_coefficient * self.frontal_area_m2) * rel
                 * abs(rel))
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
        m, g = self.mass_kg, self.gravity_mps2
        rel = v + self.headwind_mps
        m_eff = self.rotating_mass_factor * m
        resist = ((grade * (m * g) + self.rolling_resistance_coefficient * m * g)
                  / math.sqrt(1.0 + grade * grade)
                  + rho_kg_m3 * (0.5 * self.drag_coefficient * self.frontal_area_m2) * rel
                  * abs(rel))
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
            if v < self.regen_fade_speed_mps:  # the low-speed fade (power_w's arithmetic)
                t_lim *= min((v - self.regen_min_speed_mps)
                             * (1.0 / (self.regen_fade_speed_mps - self.regen_min_speed_mps)),
                             1.0)
            t_brake = torque if torque > -t_lim else -t_lim
            if self.loss_map is not None:
                p_pt = t_brake * omega + self.loss_map.loss_scalar(omega, t_brake)
            else:
                p_pt = t_brake * omega * self.regen_efficiency
            if p_pt > 0.0:   # the losses exceed the recoverable power: drawn
                if self.drive_efficiency_scale != 1.0:
                    p_pt = p_pt / self.drive_efficiency_scale
            elif self.regen_efficiency_scale != 1.0:
                p_pt = p_pt * self.regen_efficiency_scale
        else:
            p_pt = 0.0
        p_dc = p_pt + self.aux_power_w
        return p_dc if p_dc > -self.max_regen_power_w else -self.max_regen_power_w


#: The field names of :class:`VehicleModel` (what :meth:`VehicleModel.with_changes` accepts).
_MODEL_FIELDS = frozenset(f.name for f in fields(VehicleModel))
