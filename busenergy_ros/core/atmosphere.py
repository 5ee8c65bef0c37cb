"""Density of moist air from temperature, pressure and relative humidity.

Implements the CIPM-2007 equation for the density of moist air:

    A. Picard, R. S. Davis, M. Gläser, K. Fujii, "Revised formula for the density of moist air
    (CIPM-2007)", Metrologia 45 (2008) 149-155, doi:10.1088/0026-1394/45/2/004.

    rho = p * M_a / (Z * R * T) * (1 - x_v * (1 - M_v / M_a))

with the saturation vapour pressure p_sv(T), the enhancement factor f(p, t), the mole fraction
of water vapour x_v = h * f * p_sv / p and the compressibility factor Z(p, T, x_v). The mole
fraction of CO2 is fixed at 400 µmol/mol (its effect on a road-load model is negligible).

Two entry points with identical arithmetic: :func:`air_density_kg_m3` (numpy, vectorised) and
:func:`air_density_scalar` (plain Python floats, for per-message use in the node).
"""
from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

# Molar gas constant [J mol^-1 K^-1] and molar masses [kg mol^-1] (Picard et al. 2008, Table 1).
R_J_MOL_K = 8.314472
X_CO2 = 0.0004
M_A_KG_MOL = (28.96546 + 12.011 * (X_CO2 - 0.0004)) * 1e-3
M_V_KG_MOL = 18.01528e-3

# Saturation vapour pressure over water, p_sv = exp(A T^2 + B T + C + D / T) Pa.
_A = 1.2378847e-5
_B = -1.9121316e-2
_C = 33.93711047
_D = -6.3431645e3
# Enhancement factor f = alpha + beta p + gamma t^2 (t in degC).
_ALPHA = 1.00062
_BETA = 3.14e-8
_GAMMA = 5.6e-7
# Compressibility factor coefficients.
_A0 = 1.58123e-6
_A1 = -2.9331e-8
_A2 = 1.1043e-10
_B0 = 5.707e-6
_B1 = -2.051e-8
_C0 = 1.9898e-4
_C1 = -2.376e-6
_D0 = 1.83e-11
_E0 = -0.765e-8

KELVIN_OFFSET = 273.15

# ISA sea-level standard atmosphere, used when no weather is measured.
STANDARD_TEMPERATURE_C = 15.0
STANDARD_PRESSURE_PA = 101325.0
STANDARD_RELATIVE_HUMIDITY = 0.0

# Validity of the CIPM-2007 formula (Picard et al. 2008, section 2).
VALID_TEMPERATURE_C = (-40.0, 60.0)
VALID_PRESSURE_PA = (50_000.0, 115_000.0)


def air_density_scalar(temperature_c: float, pressure_pa: float,
                       relative_humidity: float) -> float:
    """Moist-air density [kg/m^3] for one sample (plain floats, no numpy).

    Args:
        temperature_c: Ambient temperature [degC].
        pressure_pa: Ambient static pressure [Pa].
        relative_humidity: Relative humidity [0..1].
    """
    t = temperature_c
    big_t = t + KELVIN_OFFSET
    p = pressure_pa
    p_sv = math.exp(_A * big_t * big_t + _B * big_t + _C + _D / big_t)
    f = _ALPHA + _BETA * p + _GAMMA * t * t
    x_v = relative_humidity * f * p_sv / p
    z = (1.0 - p / big_t * (_A0 + _A1 * t + _A2 * t * t + (_B0 + _B1 * t) * x_v
                            + (_C0 + _C1 * t) * x_v * x_v)
         + p * p / (big_t * big_t) * (_D0 + _E0 * x_v * x_v))
    return p * M_A_KG_MOL / (z * R_J_MOL_K * big_t) * (1.0 - x_v * (1.0 - M_V_KG_MOL / M_A_KG_MOL))


def air_density_kg_m3(temperature_c: npt.ArrayLike, pressure_pa: npt.ArrayLike,
                      relative_humidity: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """Moist-air density [kg/m^3], vectorised over numpy arrays (broadcasting).

    Args:
        temperature_c: Ambient temperature [degC].
        pressure_pa: Ambient static pressure [Pa].
        relative_humidity: Relative humidity [0..1].
    """
    t = np.asarray(temperature_c, dtype=np.float64)
    p = np.asarray(pressure_pa, dtype=np.float64)
    h = np.asarray(relative_humidity, dtype=np.float64)
    big_t = t + KELVIN_OFFSET
    p_sv = np.exp(_A * big_t * big_t + _B * big_t + _C + _D / big_t)
    f = _ALPHA + _BETA * p + _GAMMA * t * t
    x_v = h * f * p_sv / p
    z = (1.0 - p / big_t * (_A0 + _A1 * t + _A2 * t * t + (_B0 + _B1 * t) * x_v
                            + (_C0 + _C1 * t) * x_v * x_v)
         + p * p / (big_t * big_t) * (_D0 + _E0 * x_v * x_v))
    rho: npt.NDArray[np.float64] = (
        p * M_A_KG_MOL / (z * R_J_MOL_K * big_t) * (1.0 - x_v * (1.0 - M_V_KG_MOL / M_A_KG_MOL)))
    return rho


STANDARD_AIR_DENSITY_KG_M3 = air_density_scalar(
    STANDARD_TEMPERATURE_C, STANDARD_PRESSURE_PA, STANDARD_RELATIVE_HUMIDITY)
