"""The SYNTHETIC plant: a 12 m battery-electric city bus with more physics than declared.

No measured data of a real bus is public, so every bundled trip of this package is
synthetic, produced by this plant. The plant is written independently of the estimator
(``busenergy_ros.core`` is not imported): its own moist-air density, its own loss model,
its own tyre model. It deliberately holds effects the estimator is not told about
(see ``bags/README.md``):

* mass = curb 13 600 kg + driver 80 kg + 75 kg per passenger, changing at every stop
  (declared: a constant 15 000 kg); rotating inertia 1.025 m (declared 1.02);
* C_d = 0.65 (declared 0.70); f_r per road surface (0.0072..0.0095; declared 0.0085),
  rising slightly with speed, ``f_r (1 + 0.05 (V / 30 m/s)^2)``;
* powertrain loss ``c0 + c_f w + c_i w^1.5 + c_cu T^2 + c_x w |T|`` with separate
  regeneration coefficients (the declared loss map is this function +3 %);
* regeneration fading linearly to zero between 2.5 and 1.0 m/s (declared: hard cut at
  1.5 m/s), capped at 150 kW net into the battery;
* an undeclared downhill ramp on the reference route (see :mod:`.route_gen`).

Everything is SI: speeds m/s, powers W, torques N m, motor speed rad/s.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

G_MPS2 = 9.80665
R_DRY_AIR = 287.058   # J/(kg K), specific gas constant of dry air
R_VAPOUR = 461.495    # J/(kg K), specific gas constant of water vapour

# ---- Declared vehicle (what config/estimator.yaml says) -------------------------------------
DECLARED = {
    'mass_kg': 15000.0,
    'rotating_mass_factor': 1.02,
    'frontal_area_m2': 8.2,
    'drag_coefficient': 0.70,
    'rolling_resistance_coefficient': 0.0085,
    'wheel_radius_m': 0.48,
    'gear_ratio': 6.2,
    'max_motor_torque_nm': 2500.0,
    'max_motor_power_w': 250e3,
    'max_regen_power_w': 150e3,
    'regen_min_speed_mps': 1.5,
    'aux_power_w': 0.0,
}

# ---- Plant truth ------------------------------------------------------------------------------
CURB_MASS_KG = 13600.0
DRIVER_MASS_KG = 80.0
PASSENGER_MASS_KG = 75.0
#: Load that makes the plant's mass equal to the declared 15 000 kg (passenger profile off).
DECLARED_LOAD_KG = DECLARED['mass_kg'] - CURB_MASS_KG - DRIVER_MASS_KG
ROTATING_MASS_FACTOR = 1.025
FRONTAL_AREA_M2 = 8.2
DRAG_COEFFICIENT = 0.65
WHEEL_RADIUS_M = 0.48
GEAR_RATIO = 6.2
MAX_TORQUE_NM = 2500.0
MAX_POWER_W = 250e3
ROLLING_SPEED_COEFF = 0.05   # f_r(V) = f_r0 (1 + 0.05 (V / 30)^2)
ROLLING_REF_SPEED_MPS = 30.0

#: True loss-model coefficients ``c0 [W], c_f [W s/rad], c_i [W (s/rad)^1.5],
#: c_cu [W/(N m)^2], c_x [-]`` (c_x multiplies |mechanical power|). Peak efficiency at the
#: shaft, inverter and gears included: drive 0.911, regeneration 0.870.
LOSS_DRIVE = {'c0_w': 300.0, 'friction': 2.0, 'iron': 0.9, 'copper': 0.010, 'cross': 0.050}
LOSS_REGEN = {'c0_w': 300.0, 'friction': 2.0, 'iron': 0.9, 'copper': 0.013, 'cross': 0.077}
#: Systematic error of the declared ("manufacturer") loss map relative to the truth.
LOSS_MAP_ERROR = 1.03


@dataclass
class PlantConfig:
    """Knobs of the synthetic plant; the defaults are the bundled reference trips' truth.

    Every field is a physical effect that can be switched on or off to make a trip with
    one undeclared effect (see :meth:`baseline`).

    Attributes:
        passenger_profile: Random boarding/alighting at stops (5..45 on board); when False
            the load is constant and the mass equals the declared 15 000 kg.
        extra_mass_kg: Constant mass added on top of the load [kg].
        aux_power_w: Constant auxiliary load (e.g. HVAC) in the measured DC power [W].
        rolling_resistance_scale: Multiplier on every surface's f_r [-].
        headwind_mps: Wind against the bus (positive = headwind) [m/s].
        max_regen_power_w: Cap on the net power into the battery [W].
        regen_fade_start_mps: Speed below which regeneration starts fading [m/s].
        regen_fade_end_mps: Speed at which regeneration is zero [m/s].
        drive_efficiency_scale: Multiplier on the drive efficiency (P_dc / k) [-].
        regen_efficiency_scale: Multiplier on the regeneration efficiency (P_dc * k) [-].
        power_lag_s: Extra pure delay of the measured power behind the speed [s].
        hidden_grades: Undeclared grade stretches ``(s_start_m, s_end_m, grade)``, added to
            the declared elevation; the route's own hidden ramp is in
            :attr:`use_route_hidden_grades`.
        use_route_hidden_grades: Apply the route's built-in undeclared ramp(s).
        drag_coefficient: True C_d [-].
        rotating_mass_factor: True m_eff / m [-].
        speed_noise_mps: Speed sensor noise sigma [m/s].
        speed_quantum_mps: Speed sensor quantization [m/s].
        power_noise_w: DC power sensor noise sigma [W].
        power_sensor_tau_s: First-order lag of the power sensor [s].
        stamp_jitter_s: Half-width of the uniform timestamp jitter [s].
        sample_period_s: Period of the velocity and DC power sensors [s] (10 Hz; other
            loggers: ``bench/bench_rates.py``).
        temperature_c: Mean ambient temperature [degC].
        pressure_pa: Mean ambient pressure [Pa].
        relative_humidity: Mean relative humidity [0..1].
        aux_steps: Steps of the aux load ``(t_s, delta_w)``: from ``t_s`` on, ``delta_w`` is
            added (negative: switched off) -- e.g. the HVAC switching on half-way [s, W].
        segment_loads_kg: Extra load per stop-to-stop segment between *bus* stops (entry k
            holds after the k-th bus stop, entry 0 from the start; the last entry holds to the
            end); boarding and alighting happen during the dwell [kg].
        curb_mass_kg: Curb mass of the bus [kg] (12 m: 13 600; 18 m articulated: 18 900).
        declared_mass_kg: Mass the declared parameters give (the baseline load makes the plant
            weigh this) [kg].
        frontal_area_m2: Frontal area [m^2].
        n_motors: Traction motors (each with the torque curve and loss model below, sharing
            the torque equally) [-].
        motor_max_torque_nm: Peak torque of one motor [N m].
        motor_max_power_w: Peak power of one motor [W].
        constant_efficiency: ``(drive, regen)``: a constant-efficiency powertrain instead of
            the loss model (None: the loss model).
    """

    passenger_profile: bool = True
    extra_mass_kg: float = 0.0
    aux_power_w: float = 0.0
    rolling_resistance_scale: float = 1.0
    headwind_mps: float = 0.0
    max_regen_power_w: float = 150e3
    regen_fade_start_mps: float = 2.5
    regen_fade_end_mps: float = 1.0
    drive_efficiency_scale: float = 1.0
    regen_efficiency_scale: float = 1.0
    power_lag_s: float = 0.0
    hidden_grades: tuple[tuple[float, float, float], ...] = field(default_factory=tuple)
    use_route_hidden_grades: bool = True
    drag_coefficient: float = DRAG_COEFFICIENT
    rotating_mass_factor: float = ROTATING_MASS_FACTOR
    speed_noise_mps: float = 0.03
    speed_quantum_mps: float = 0.01
    power_noise_w: float = 1000.0
    power_sensor_tau_s: float = 0.05
    stamp_jitter_s: float = 0.002
    sample_period_s: float = 0.1
    temperature_c: float = 12.0
    pressure_pa: float = 101200.0
    relative_humidity: float = 0.75
    aux_steps: tuple[tuple[float, float], ...] = field(default_factory=tuple)
    segment_loads_kg: tuple[float, ...] = field(default_factory=tuple)
    curb_mass_kg: float = 13600.0
    declared_mass_kg: float = 15000.0
    frontal_area_m2: float = 8.2
    n_motors: int = 1
    motor_max_torque_nm: float = 2500.0
    motor_max_power_w: float = 250e3
    constant_efficiency: tuple[float, float] | None = None

    def aux_at(self, t_s: float) -> float:
        """Aux load at time ``t_s`` [W]."""
        aux = self.aux_power_w
        for t_on, delta in self.aux_steps:
            if t_s >= t_on:
                aux += delta
        return aux

    def torque_limit_nm(self, motor_speed_rad_s: float) -> float:
        """Total torque limit of all motors at a motor speed [N m]."""
        w = max(motor_speed_rad_s, 1e-6)
        return self.n_motors * min(self.motor_max_torque_nm, self.motor_max_power_w / w)

    def loss_w(self, w: float, t: float) -> float:
        """Total powertrain loss at motor speed ``w`` and total torque ``t`` [W]."""
        if self.constant_efficiency is not None:
            p = w * t
            eta_d, eta_r = self.constant_efficiency
            return p * (1.0 / eta_d - 1.0) if t >= 0.0 else -p * (1.0 - eta_r)
        n = self.n_motors
        return n * loss_scalar_w(w, t / n) if n != 1 else loss_scalar_w(w, t)

    def regen_torque_at_dc_nm(self, w: float, raw_w: float) -> float:
        """Total regenerating torque whose powertrain DC power (no aux) is ``raw_w`` [N m]."""
        if self.constant_efficiency is not None:
            return raw_w / (self.constant_efficiency[1] * max(w, 1e-6))
        c, n = LOSS_REGEN, self.n_motors
        l0 = n * (c['c0_w'] + c['friction'] * w + c['iron'] * w ** 1.5)
        b = w * (1.0 - c['cross'])
        cu = c['copper'] / n
        disc = b * b - 4.0 * cu * (l0 - raw_w)
        return (-b + math.sqrt(max(disc, 0.0))) / (2.0 * cu)

    @classmethod
    def baseline(cls, **changes: object) -> PlantConfig:
        """Plant without the big undeclared effects: constant declared mass, no hidden grade.

        The small truth-vs-declared differences (C_d, f_r by surface, loss map +3 %, regen
        fade, rotating mass) remain. Keyword arguments then switch on ONE effect, e.g.
        ``PlantConfig.baseline(aux_power_w=8000.0)``.
        """
        base = cls(passenger_profile=False, use_route_hidden_grades=False)
        for key, value in changes.items():
            if not hasattr(base, key):
                raise TypeError(f'PlantConfig has no field {key!r}')
            setattr(base, key, value)
        return base


# ---- Air ------------------------------------------------------------------------------------

def saturation_vapour_pressure_pa(temperature_c: FloatArray | float) -> FloatArray:
    """Saturation vapour pressure over water, Buck (1996) equation [Pa]."""
    t = np.asarray(temperature_c, dtype=np.float64)
    return 611.21 * np.exp((18.678 - t / 234.5) * (t / (257.14 + t)))


def air_density_kg_m3(temperature_c: FloatArray | float, pressure_pa: FloatArray | float,
                      relative_humidity: FloatArray | float) -> FloatArray:
    """Moist-air density as a mixture of ideal gases (dry air + vapour) [kg/m^3]."""
    t_k = np.asarray(temperature_c, dtype=np.float64) + 273.15
    p_v = np.asarray(relative_humidity, dtype=np.float64) * saturation_vapour_pressure_pa(
        temperature_c)
    p_d = np.asarray(pressure_pa, dtype=np.float64) - p_v
    return np.asarray(p_d / (R_DRY_AIR * t_k) + p_v / (R_VAPOUR * t_k), dtype=np.float64)


# ---- Powertrain -----------------------------------------------------------------------------

def torque_limit_nm(motor_speed_rad_s: FloatArray | float) -> FloatArray:
    """Motor torque limit ``min(2500, 250 kW / w)`` [N m]."""
    w = np.maximum(np.asarray(motor_speed_rad_s, dtype=np.float64), 1e-9)
    return np.minimum(MAX_TORQUE_NM, MAX_POWER_W / w)


def true_loss_w(motor_speed_rad_s: FloatArray | float,
                motor_torque_nm: FloatArray | float) -> FloatArray:
    """True powertrain loss P_dc - P_wheel (inverter, motor, gears) [W].

    Args:
        motor_speed_rad_s: Motor shaft speed (>= 0) [rad/s].
        motor_torque_nm: Motor shaft torque, negative = regeneration [N m].
    """
    w, t = np.broadcast_arrays(np.abs(np.asarray(motor_speed_rad_s, dtype=np.float64)),
                               np.asarray(motor_torque_nm, dtype=np.float64))
    out = np.empty(w.shape)
    for coeff, mask in ((LOSS_DRIVE, t >= 0), (LOSS_REGEN, t < 0)):
        ww, tt = w[mask], t[mask]
        out[mask] = (coeff['c0_w'] + coeff['friction'] * ww + coeff['iron'] * ww ** 1.5
                     + coeff['copper'] * tt ** 2 + coeff['cross'] * ww * np.abs(tt))
    return out


def loss_scalar_w(w: float, t: float) -> float:
    """Scalar :func:`true_loss_w` for the simulation loop [W]."""
    c = LOSS_DRIVE if t >= 0.0 else LOSS_REGEN
    w = abs(w)
    return (c['c0_w'] + c['friction'] * w + c['iron'] * w * math.sqrt(w)
            + c['copper'] * t * t + c['cross'] * w * abs(t))


def regen_fade(speed_mps: float, plant: PlantConfig) -> float:
    """Share of the regenerative braking the powertrain may take at this speed [0..1]."""
    lo, hi = plant.regen_fade_end_mps, plant.regen_fade_start_mps
    if speed_mps >= hi:
        return 1.0
    if speed_mps <= lo:
        return 0.0
    return (speed_mps - lo) / (hi - lo)


def dc_power_w(wheel_power_w: float, loss_w: float, plant: PlantConfig,
               aux_w: float | None = None) -> float:
    """DC power for a motor-side wheel power and loss, with efficiency scales and aux [W].

    ``aux_w``: the aux load now (default ``plant.aux_power_w``).
    """
    aux = plant.aux_power_w if aux_w is None else aux_w
    raw = wheel_power_w + loss_w
    if raw >= 0.0:
        return raw / plant.drive_efficiency_scale + aux
    return raw * plant.regen_efficiency_scale + aux


def peak_efficiencies() -> tuple[float, float]:
    """Peak drive and regeneration efficiency of the true loss model within the limits."""
    w = np.linspace(5.0, 420.0, 300)[:, None]
    t = np.linspace(10.0, MAX_TORQUE_NM, 400)[None, :]
    inside = t <= torque_limit_nm(w)
    p = w * t
    eta_drv = np.where(inside, p / (p + true_loss_w(w, t)), np.nan)
    eta_brk = np.where(inside, (p - true_loss_w(w, -t)) / p, np.nan)
    return float(np.nanmax(eta_drv)), float(np.nanmax(eta_brk))
