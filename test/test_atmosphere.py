"""CIPM-2007 moist-air density against published reference values."""
from __future__ import annotations

import numpy as np
import pytest

from busenergy_ros.core.atmosphere import (M_A_KG_MOL, R_J_MOL_K, STANDARD_AIR_DENSITY_KG_M3,
                                           air_density_kg_m3, air_density_scalar)

MMHG_PA = 133.322387415

# Reference values computed with CIPM-2007 in S. V. Gupta, "Mass Metrology" (Springer, 2012),
# appendix worked examples, 6 significant digits; as used by the R package masscor's tests.
REFERENCE = [
    (10.0, 730.0 * MMHG_PA, 0.40, 1.19569),
    (40.0, 760.0 * MMHG_PA, 0.40, 1.11497),
]


@pytest.mark.parametrize(('t_c', 'p_pa', 'rh', 'rho_ref'), REFERENCE)
def test_published_humid_values(t_c: float, p_pa: float, rh: float, rho_ref: float) -> None:
    assert air_density_scalar(t_c, p_pa, rh) == pytest.approx(rho_ref, rel=1e-4)


def test_dry_air_20c_matches_ideal_gas_with_cipm_compressibility() -> None:
    # Dry air, 20 degC, 101325 Pa: Z = 1 - p/T (a0 + a1 t + a2 t^2) + p^2/T^2 d (Picard 2008 eq.
    # A1.4 with x_v = 0), worked by hand here, gives Z = 0.999 64; rho = 1.204 56 kg/m^3.
    t, big_t, p = 20.0, 293.15, 101325.0
    z = 1 - p / big_t * (1.58123e-6 - 2.9331e-8 * t + 1.1043e-10 * t * t) + (p / big_t) ** 2 \
        * 1.83e-11
    rho_hand = p * M_A_KG_MOL / (z * R_J_MOL_K * big_t)
    assert z == pytest.approx(0.99964, abs=1e-5)
    assert air_density_scalar(20.0, 101325.0, 0.0) == pytest.approx(rho_hand, rel=1e-12)
    assert air_density_scalar(20.0, 101325.0, 0.0) == pytest.approx(1.2046, rel=1e-4)


def test_humidity_lowers_density_and_standard_atmosphere() -> None:
    # Water vapour is lighter than dry air: at 20 degC, 50 % RH lowers rho by ~0.44 %.
    dry = air_density_scalar(20.0, 101325.0, 0.0)
    humid = air_density_scalar(20.0, 101325.0, 0.5)
    assert humid / dry - 1 == pytest.approx(-0.0044, abs=3e-4)
    # ISA sea level (15 degC, 101325 Pa, dry) is 1.2250 kg/m^3 for the ideal gas; CIPM ~1.2255.
    assert pytest.approx(1.2255, rel=2e-4) == STANDARD_AIR_DENSITY_KG_M3


def test_vector_equals_scalar() -> None:
    rng = np.random.default_rng(0)
    t = rng.uniform(-20, 40, 200)
    p = rng.uniform(90e3, 105e3, 200)
    h = rng.uniform(0, 1, 200)
    vec = air_density_kg_m3(t, p, h)
    scal = np.array([air_density_scalar(*x)
                     for x in zip(t.tolist(), p.tolist(), h.tolist(), strict=True)])
    np.testing.assert_allclose(vec, scal, rtol=1e-14)
