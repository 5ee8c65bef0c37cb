"""Fleet health core: a parameter is flagged when it drifts beyond its own trip-to-trip spread.

Pure numpy (no cluster, no bags): hand-made parameter series with known drift and noise.
"""
from __future__ import annotations

import numpy as np
import pytest

from busenergy_ros.core import fleet_health as H
from busenergy_ros.core.settings import Settings, settings_from_values

DAY_S = 86400.0
FR = next(hp for hp in H.HEALTH_PARAMETERS if hp.key == 'rolling_resistance_coefficient')
AUX = next(hp for hp in H.HEALTH_PARAMETERS if hp.key == 'aux_power_w')


#: The required vehicle parameters (any plausible values: the tests set what they use).
VEHICLE = {'vehicle.mass_kg': 15000.0, 'vehicle.frontal_area_m2': 8.0,
           'vehicle.drag_coefficient': 0.7, 'vehicle.rolling_resistance_coefficient': 0.008,
           'vehicle.wheel_radius_m': 0.48, 'vehicle.gear_ratio': 10.0}


def _settings(**values: float) -> Settings:
    return settings_from_values({**VEHICLE, **values}, load_route=False, load_loss_map=False)


def _days(n: int) -> np.ndarray:
    return 1.7e9 + DAY_S * np.arange(n, dtype=np.float64)


def test_slow_ramp_is_flagged_with_its_size_and_trend() -> None:
    rng = np.random.default_rng(1)
    v = 0.0080 + 0.0004 * np.arange(12) + 0.0001 * rng.standard_normal(12)
    out = H.assess_parameter(FR, _days(12), v, 0.0080)
    assert out['flagged']
    assert 'rising' in out['meaning']
    # drift between the medians of the first and last thirds: 8 days x 0.0004
    assert out['drift'] == pytest.approx(8 * 0.0004, rel=0.25)
    assert out['trend_per_day'] == pytest.approx(0.0004, rel=0.2)
    assert out['spread'] < 0.0004


def test_step_is_flagged_and_a_falling_parameter_says_so() -> None:
    v = np.r_[np.zeros(5), np.full(5, 6000.0)] + np.tile([20.0, -20.0], 5)
    out = H.assess_parameter(AUX, _days(10), v, 0.0)
    assert out['flagged'] and out['drift'] == pytest.approx(6000.0, abs=50.0)
    fall = H.assess_parameter(AUX, _days(10), 6000.0 - v, 6000.0)
    assert fall['flagged'] and 'falling' in fall['meaning']


def test_noise_alone_is_not_flagged_however_large() -> None:
    rng = np.random.default_rng(2)
    for _ in range(20):
        v = 3000.0 + 800.0 * rng.standard_normal(15)
        assert not H.assess_parameter(AUX, _days(15), v, 0.0)['flagged']


def test_one_odd_trip_is_not_a_drift() -> None:
    v = np.zeros(10)
    v[4] = 5000.0  # one trip where diagnose found an aux load
    assert not H.assess_parameter(AUX, _days(10), v, 0.0)['flagged']
    v = np.zeros(10)
    v[-1] = 5000.0  # ... even the last one
    assert not H.assess_parameter(AUX, _days(10), v, 0.0)['flagged']


def test_a_change_below_the_physical_floor_is_not_flagged() -> None:
    # Never found: constant at the declared value, spread 0; a 2 % change is below the 5 % floor.
    v = np.r_[np.full(5, 0.0080), np.full(5, 0.00816)]
    assert not H.assess_parameter(FR, _days(10), v, 0.0080)['flagged']


def test_order_is_by_time_not_by_input_order() -> None:
    t = _days(10)
    v = np.r_[np.zeros(5), np.full(5, 6000.0)]
    perm = np.random.default_rng(3).permutation(10)
    assert H.assess_parameter(AUX, t[perm], v[perm], 0.0)['drift'] == pytest.approx(6000.0)


def test_trip_values_take_the_learned_value_else_the_declared() -> None:
    declared = H.declared_values(_settings(**{'vehicle.rolling_resistance_coefficient': 0.0079,
                                              'powertrain.aux_power_w': 500.0}))
    none = H.trip_values([{'name': 'none', 'parameters': {}}], declared)
    assert none['rolling_resistance.rolling_resistance_coefficient'] == 0.0079
    assert none['aux_power.aux_power_w'] == 500.0
    assert none['mass.delta_mass_kg'] == 0.0
    found = H.trip_values([{'name': 'aux_power', 'parameters': {'aux_power_w': 7000.0}},
                           {'name': 'mass', 'parameters': {'delta_mass_kg': 1200.0}}], declared)
    assert found['aux_power.aux_power_w'] == 7000.0
    assert found['mass.delta_mass_kg'] == 1200.0
    assert found['rolling_resistance.rolling_resistance_coefficient'] == 0.0079


def test_vehicle_health_lists_flags_and_needs_enough_trips() -> None:
    declared = H.declared_values(_settings(**{'vehicle.rolling_resistance_coefficient': 0.0079}))
    base = H.trip_values([], declared)
    trips = [dict(base, **{'aux_power.aux_power_w': 6000.0 if k >= 5 else 0.0})
             for k in range(10)]
    out = H.vehicle_health(list(_days(10)), trips, declared)
    assert out['status'] == 'flagged'
    assert [f['parameter'] for f in out['flags']] == ['aux_power.aux_power_w']
    healthy = H.vehicle_health(list(_days(10)), [base] * 10, declared)
    assert healthy['status'] == 'ok' and healthy['flags'] == []
    few = H.vehicle_health(list(_days(3)), trips[:3], declared)
    assert few['status'] == 'not assessed' and few['flags'] == []


def test_a_drift_split_between_look_alikes_is_one_road_load_drift() -> None:
    # f_r rising 0.0080 -> 0.0120 over 10 trips, but diagnose names headwind on odd trips:
    # neither series is clean, their sum in wheel force at 10 m/s is.
    params = {'vehicle.rolling_resistance_coefficient': 0.0080, 'vehicle.mass_kg': 15000.0,
              'vehicle.drag_coefficient': 0.65, 'vehicle.frontal_area_m2': 8.2}
    declared = H.declared_values(_settings(**params))
    trips = []
    for k in range(10):
        fr = 0.0080 + 0.0040 * k / 9
        force = (fr - 0.0080) * 15000.0 * 9.81
        if k % 2:  # the same force as a headwind w: 1/2 rho CdA ((10 + w)^2 - 100) = force
            cda = 0.65 * 8.2
            w = float(np.sqrt(100.0 + force / (0.5 * H.RHO_STD_KG_M3 * cda)) - 10.0)
            effects = [{'name': 'headwind', 'parameters': {'headwind_mps': w}}]
        else:
            effects = [{'name': 'rolling_resistance',
                        'parameters': {'rolling_resistance_coefficient': fr}}]
        values = H.trip_values(effects, declared)
        assert values['road_load.extra_force_at_10_mps_n'] == pytest.approx(force, abs=1e-6)
        trips.append(values)
    out = H.vehicle_health(list(_days(10)), trips, declared)
    road = out['parameters']['road_load.extra_force_at_10_mps_n']
    assert road['flagged'] and road['drift'] == pytest.approx(0.0040 * 15000 * 9.81 * 7 / 9,
                                                              rel=0.15)
    assert road['spread'] < 0.1 * road['drift']
