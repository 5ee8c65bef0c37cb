"""Energy to go: speed profile against hand calculation, energy against hand integration."""
from __future__ import annotations

import math

import numpy as np
import pytest

from busenergy_ros.core.energy_to_go import EnergyToGoPredictor, ProfileSettings, speed_profile
from busenergy_ros.core.model import VehicleModel
from busenergy_ros.core.params import validate_params
from busenergy_ros.core.route import Route

BASE = {
    'vehicle.mass_kg': 15000.0, 'vehicle.frontal_area_m2': 8.2,
    'vehicle.drag_coefficient': 0.7, 'vehicle.rolling_resistance_coefficient': 0.0085,
    'vehicle.wheel_radius_m': 0.48, 'vehicle.gear_ratio': 6.2,
    'powertrain.max_regen_power_w': 2.0e6,
}


def model(**over: float) -> VehicleModel:
    """Constant-efficiency model from the parameter table (no files)."""
    return VehicleModel.from_params(validate_params({**BASE, **over}))


def route(s: list[float], limit: list[float], dwell: list[float] | None = None,
          elevation: list[float] | None = None) -> Route:
    n = len(s)
    return Route(np.array(s), np.array(elevation if elevation else [0.0] * n),
                 np.array(limit), np.array(dwell if dwell else [0.0] * n))


def trip_time(pred: EnergyToGoPredictor) -> float:
    return float(pred.profile_arrays()['segment_dt_s'].sum())


def test_trapezoid_stop_to_stop_time_and_speeds() -> None:
    a, d, vmax, length = 1.0, 1.1, 12.0, 1000.0
    r = route([0.0, length], [vmax, vmax])
    settings = ProfileSettings(accel_mps2=a, decel_mps2=d, step_m=10.0)
    s, v = speed_profile(r, settings)
    assert v[0] == 0.0 and v[-1] == 0.0
    # accel-limited from the start (v^2 = 2 a s), decel-limited into the end, limit between
    assert np.interp(50.0, s, v) == pytest.approx(math.sqrt(2 * a * 50.0), rel=1e-12)
    assert np.interp(980.0, s, v) == pytest.approx(math.sqrt(2 * d * 20.0), rel=1e-12)
    assert np.interp(500.0, s, v) == pytest.approx(vmax)
    d_acc, d_dec = vmax ** 2 / (2 * a), vmax ** 2 / (2 * d)
    hand_t = vmax / a + vmax / d + (length - d_acc - d_dec) / vmax  # 80.88 s
    pred = EnergyToGoPredictor(r, model(), settings)
    # exact on constant-acceleration segments; only the two corner segments are approximate
    assert trip_time(pred) == pytest.approx(hand_t, abs=0.15)


def test_triangle_when_the_limit_is_never_reached() -> None:
    a, d, length = 1.0, 1.1, 100.0
    r = route([0.0, length], [20.0, 20.0])
    settings = ProfileSettings(accel_mps2=a, decel_mps2=d, step_m=5.0)
    s, v = speed_profile(r, settings)
    v_peak = math.sqrt(2 * length * a * d / (a + d))  # 10.235 m/s at s = 52.4 m
    s_peak = length * d / (a + d)
    # the grid point nearest below the peak is on the acceleration branch
    assert v.max() >= math.sqrt(2 * a * (s_peak - 5.0)) - 1e-9
    assert v.max() <= v_peak + 1e-9
    hand_t = v_peak / a + v_peak / d  # 19.54 s
    assert trip_time(EnergyToGoPredictor(r, model(), settings)) == pytest.approx(hand_t,
                                                                                 abs=0.1)


def test_stops_and_lower_limit_are_respected() -> None:
    r = route([0.0, 400.0, 600.0, 1200.0], [15.0, 15.0, 6.0, 15.0], dwell=[0, 20.0, 0, 0])
    s, v = speed_profile(r, ProfileSettings(step_m=10.0))
    assert v[np.searchsorted(s, 400.0)] == 0.0  # the stop
    inside = (s >= 600.0) & (s <= 1200.0)
    # the 6 m/s stretch starts at 600 m: never faster there, and decelerating into it
    seg = (s > 600.0) & (s < 1200.0)
    assert np.all(v[seg] <= 6.0 + 1e-12)
    assert v[np.searchsorted(s, 590.0)] <= math.sqrt(36.0 + 2 * 1.1 * 10.0) + 1e-9
    assert inside.any()


def hand_energy_flat(m: VehicleModel, vmax: float, length: float, a: float, d: float,
                     rho: float) -> float:
    """Analytic DC energy of the trapezoid on the flat (constant efficiencies, no cap)."""
    g = m.gravity_mps2
    meff = m.rotating_mass_factor * m.mass_kg
    roll = m.rolling_resistance_coefficient * m.mass_kg * g
    k = 0.5 * rho * m.drag_coefficient * m.frontal_area_m2
    d_acc, d_dec = vmax ** 2 / (2 * a), vmax ** 2 / (2 * d)
    cruise = length - d_acc - d_dec
    # work = integral F ds; aero with v^2 = 2 a s (accel) and v^2 = 2 d x (decel, x to the end)
    w_acc = (meff * a + roll) * d_acc + k * a * d_acc ** 2
    w_cru = (roll + k * vmax ** 2) * cruise
    # braking: F < 0 throughout; regen only above regen_min_speed (x > v_min^2 / (2 d))
    x_min = m.regen_min_speed_mps ** 2 / (2 * d)
    w_dec = ((-meff * d + roll) * (d_dec - x_min) + k * d * (d_dec ** 2 - x_min ** 2))
    return (w_acc + w_cru) / m.drive_efficiency + w_dec * m.regen_efficiency


@pytest.mark.parametrize('regen_min_speed', [0.0, 1.5])
def test_energy_flat_constant_efficiency_matches_hand_integral(regen_min_speed: float) -> None:
    m = model(**{'powertrain.regen_min_speed_mps': regen_min_speed})
    r = route([0.0, 1000.0], [12.0, 12.0])
    settings = ProfileSettings(step_m=5.0)
    pred = EnergyToGoPredictor(r, m, settings)
    pred.recompute(m, 1.2)
    hand = hand_energy_flat(m, 12.0, 1000.0, 1.0, 1.1, 1.2)  # ~2.2 MJ net
    # with the regen cut-off the last 5 m segment (mean speed above the cut) regenerates
    # over its whole length where the hand integral stops at 1.0 m: 0.6 % of the net
    tol = 0.001 if regen_min_speed == 0.0 else 0.01
    assert pred.energy_to_go_j(0.0) == pytest.approx(hand, rel=tol)
    assert pred.total_j == pytest.approx(hand, rel=tol)


def test_energy_to_go_decreasing_zero_at_end_and_lookup_consistent() -> None:
    m = model(**{'powertrain.regen_efficiency': 0.0})
    r = route([0.0, 500.0, 1500.0, 3000.0], [12.0, 14.0, 10.0, 10.0],
              dwell=[0.0, 15.0, 20.0, 0.0], elevation=[0.0, 5.0, 2.0, 8.0])
    pred = EnergyToGoPredictor(r, m, ProfileSettings(step_m=10.0))
    pos = np.linspace(0.0, 3000.0, 601)
    etg = np.array([pred.energy_to_go_j(float(x)) for x in pos])
    # no regeneration and no aux: every metre ahead costs energy or nothing
    assert np.all(np.diff(etg) <= 1e-6)
    assert etg[0] > 0.0
    assert pred.energy_to_go_j(3000.0) == 0.0
    assert pred.energy_to_go_j(3500.0) == 0.0
    assert pred.energy_to_go_j(-5.0) == pytest.approx(etg[0])
    arrays = pred.profile_arrays()
    grid = arrays['s_m'][arrays['s_m'] % 10.0 == 0.0]
    table = np.interp(grid, arrays['s_m'], arrays['energy_to_go_j'])
    lookup = np.array([pred.energy_to_go_j(float(x)) for x in grid])
    np.testing.assert_allclose(lookup[:-1], table[:-1], rtol=1e-12, atol=1e-6)


def test_dwell_at_stops_adds_aux_energy() -> None:
    aux = 10_000.0
    m = model(**{'powertrain.aux_power_w': aux})
    r = route([0.0, 500.0, 1000.0], [12.0, 12.0, 12.0], dwell=[30.0, 40.0, 50.0])
    no_dwell = EnergyToGoPredictor(r, m, ProfileSettings(stop_dwell_scale=0.0))
    dwell = EnergyToGoPredictor(r, m, ProfileSettings(stop_dwell_scale=1.0))
    # only the interior stop counts (not the start terminal's nor the end's dwell)
    assert dwell.total_j - no_dwell.total_j == pytest.approx(aux * 40.0, rel=1e-9)
    assert dwell.trip_time_s - no_dwell.trip_time_s == pytest.approx(40.0)
    # past the stop the dwell is no longer ahead
    assert (dwell.energy_to_go_j(600.0) - no_dwell.energy_to_go_j(600.0)
            == pytest.approx(0.0, abs=1e-6))


def test_recompute_follows_the_model() -> None:
    m = model()
    r = route([0.0, 2000.0], [12.0, 12.0])
    pred = EnergyToGoPredictor(r, m, ProfileSettings())
    pred.recompute(m, 1.2)
    light = pred.energy_to_go_j(0.0)
    pred.recompute(m.with_changes(mass_kg=18000.0), 1.2)
    heavy = pred.energy_to_go_j(0.0)
    assert heavy > light * 1.05
    pred.recompute(m, 1.2, band_models=(m.with_changes(mass_kg=14000.0),
                                        m.with_changes(mass_kg=16000.0)))
    lo, hi = pred.energy_to_go_band_j(100.0)
    assert lo < pred.energy_to_go_j(100.0) < hi
