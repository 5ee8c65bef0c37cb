"""LiveEstimator: status levels and messages, trip resets, SoC arithmetic, energy-to-go band."""
from __future__ import annotations

import copy
import math
from pathlib import Path

import numpy as np
import pytest

from busenergy_ros.core.live import ERROR, OK, STALE, TASKS, WARN, LiveEstimator
from busenergy_ros.core.settings import Settings, settings_from_values
from busenergy_ros.core.route import Route

BASE = {
    'vehicle.mass_kg': 15000.0, 'vehicle.frontal_area_m2': 8.2,
    'vehicle.drag_coefficient': 0.7, 'vehicle.rolling_resistance_coefficient': 0.0085,
    'vehicle.wheel_radius_m': 0.48, 'vehicle.gear_ratio': 6.2,
}


def params(tmp_path: Path, **over: object) -> Settings:
    return settings_from_values({**BASE, **over}, tmp_path)


def flat_route(length: float = 2000.0) -> Route:
    return Route(np.array([0.0, 1000.0, length]), np.array([0.0, 0.0, 0.0]),
                 np.array([12.0, 12.0, 12.0]), np.array([0.0, 20.0, 0.0]))


def feed(live: LiveEstimator, t0: float, n: int, speed: float = 10.0, power: bool = True,
         weather: bool = True) -> float:
    """n samples at 10 Hz of constant speed (and power, weather); returns the last time."""
    t = t0
    for k in range(n):
        t = t0 + 0.1 * k
        if power:
            live.on_power(t, 40_000.0)
        live.on_velocity(t, speed)
        if weather and k % 10 == 0:
            live.on_temperature(t, 15.0)
            live.on_pressure(t, 101_325.0)
            live.on_humidity(t, 0.5)
    return t


def test_all_inputs_and_route_is_ok(tmp_path: Path) -> None:
    live = LiveEstimator(params(tmp_path), route=flat_route())
    t = feed(live, 0.0, 100)
    st = live.status(t)
    assert (st.level, st.message) == (OK, 'OK')
    assert st.values['weather_source'] == 'measured'
    assert float(st.values['velocity_rate_hz']) == pytest.approx(10.0, rel=0.05)
    assert float(st.values['route_position_m']) == pytest.approx(99.0, rel=1e-6)
    assert float(st.values['route_length_m']) == 2000.0
    assert float(st.values['energy_to_go_kwh']) > 0.0
    # Constant speed and power for 10 s: too few pairs to choose, the filter's own order.
    assert st.values['power_slope_order'] == '5'
    assert 0 < int(st.values['power_slope_order_pairs']) < 75
    # Every key carries its unit as a suffix, or is one of the named dimensionless keys (counts,
    # texts, flags, ratios). Whole suffixes, not substrings: 'used' must not pass as '_s'.
    unit_suffixes = ('_hz', '_s', '_m', '_kwh', '_pct', '_kg', '_n', '_kg_m3', '_w', '_mps')
    counts = ('_received', '_in_window', '_since_start')
    dimensionless = {'resets', 'trips_started', 'adaptation_samples_used', 'adaptation_outliers',
                     'last_reject_reason', 'last_reset_reason', 'weather_source', 'route_file',
                     'energy_to_go_class', 'energy_to_go_profile', 'adaptation_enabled',
                     'rolling_resistance_estimate', 'rolling_resistance_std', 'soc_now',
                     'soc_at_route_end', 'soc_at_route_end_lower', 'soc_at_route_end_upper',
                     'dc_power_energy_scale', 'dc_power_unit_hint', 'sampling_suggested',
                     'negative_speed_samples', 'power_slope_order', 'power_slope_order_pairs'}
    unlabelled = [key for key in st.values
                  if not (key.endswith(unit_suffixes) or key.endswith(counts)
                          or key in dimensionless)]
    assert unlabelled == []


def test_missing_weather_is_a_lasting_warn(tmp_path: Path) -> None:
    live = LiveEstimator(params(tmp_path), route=flat_route())
    t = feed(live, 0.0, 50, weather=False)
    st = live.status(t)
    assert st.level == WARN
    assert st.message == 'no weather: standard atmosphere'
    assert st.values['weather_source'] == 'standard'
    assert float(st.values['air_density_kg_m3']) == pytest.approx(1.2, abs=0.03)
    live.on_temperature(t, 10.0)
    st = live.status(t + 1.0)
    assert 'partial weather: standard values for the missing ones' in st.message
    assert st.values['weather_missing'] == 'pressure,humidity'


def test_no_power_and_no_route(tmp_path: Path) -> None:
    live = LiveEstimator(params(tmp_path))
    t = feed(live, 0.0, 50, power=False)
    st = live.status(t)
    assert st.message == ('dc_power never received; no dc_power: not adapting; '
                          'no route: no energy_to_go')
    assert st.level == STALE
    assert live.energy_to_go_j() is None and live.energy_to_go_band_j() is None
    assert st.values['energy_to_go_kwh'] == 'nan' and st.values['energy_error_pct'] == 'nan'
    assert live.adapter.samples_used == 0


def test_stale_and_never_received_velocity(tmp_path: Path) -> None:
    live = LiveEstimator(params(tmp_path), route=flat_route())
    tasks = live.task_statuses(5.0)
    assert tuple(tasks) == TASKS
    assert tasks['inputs'].level == STALE  # never received: STALE, not ERROR
    assert tasks['inputs'].message == ('velocity never received; dc_power never received; '
                                       'no weather: standard atmosphere')
    assert tasks['estimation'].level == STALE
    t = feed(live, 0.0, 20)
    assert live.status(t + 1.0).level == OK
    tasks = live.task_statuses(t + 3.0)  # timeout 2 s
    assert tasks['inputs'].level == STALE
    assert tasks['inputs'].message == 'velocity no longer arriving; dc_power no longer arriving'
    assert tasks['adaptation'].level == WARN
    assert tasks['estimation'].level == OK
    assert float(tasks['inputs'].values['velocity_staleness_s']) == pytest.approx(3.0)
    # the messages are stable: the numbers are in the values only
    later = live.task_statuses(t + 7.5)
    assert later['inputs'].message == tasks['inputs'].message
    assert float(later['inputs'].values['velocity_staleness_s']) == pytest.approx(7.5)


def test_rejected_samples_in_window_then_only_since_start(tmp_path: Path) -> None:
    live = LiveEstimator(params(tmp_path, **{'diagnostics.window_s': 5.0}), route=flat_route())
    t = feed(live, 0.0, 20)
    live.on_velocity(t + 0.05, math.nan)
    live.on_velocity(t + 0.06, -5.0)
    st = live.status(t + 0.1)
    assert st.level == WARN and st.message == 'rejected samples in window'
    assert st.values['last_reject_reason']
    assert st.values['rejected_velocity_in_window'] == '2'
    t = feed(live, t + 0.1, 100)  # 10 s of good data; status calls every second
    for k in range(1, 11):
        st = live.status(t - 10.0 + k)
    assert st.level == OK
    assert st.values['rejected_in_window'] == '0'
    assert st.values['rejected_since_start'] == '2'


def test_time_going_backwards_resets_the_trip(tmp_path: Path) -> None:
    live = LiveEstimator(params(tmp_path), route=flat_route())
    t = feed(live, 100.0, 50)
    assert live.estimator.position_m > 40.0
    # a small backwards step is a rejected sample
    assert live.on_velocity(t - 1.0, 10.0) is None
    assert live.resets == 0
    # a large one (bag restarted) resets position and energies, once three consecutive
    # samples confirm the new timeline
    assert live.on_velocity(10.0, 10.0) is None
    assert live.on_velocity(10.1, 10.0) is None
    assert live.resets == 0
    assert live.on_velocity(10.2, 10.0) is not None
    assert live.resets == 1
    assert live.last_reset_reason == f'time went backwards by {t - 10.0:.3g} s: trip state reset'
    assert live.estimator.position_m == pytest.approx(2.0)  # 10.0 -> 10.2 s at 10 m/s
    st = live.status(10.2)
    assert 'trip state reset: time went backwards' in st.message
    assert st.values['resets'] == '1'
    assert st.values['rejected_since_start'] == '1'  # survives the reset


def test_soc_at_route_end_arithmetic(tmp_path: Path) -> None:
    live = LiveEstimator(params(tmp_path), route=flat_route())
    etg = live.energy_to_go_j()
    assert etg is not None and etg > 0.0
    assert live.soc_at_route_end() is None  # no battery yet
    # percentage unknown (NaN): charge / capacity, energy from capacity x voltage
    assert live.on_battery(0.0, math.nan, 150.0, 300.0, 600.0)
    usable = 300.0 * 600.0 * 3600.0
    assert live.soc_at_route_end() == pytest.approx(0.5 - etg / usable, rel=1e-12)
    assert live.on_battery(1.0, 0.8, math.nan, math.nan, math.nan)  # keeps capacity, voltage
    assert live.soc_at_route_end() == pytest.approx(0.8 - etg / usable, rel=1e-12)
    assert not live.on_battery(2.0, math.nan, math.nan, math.nan, math.nan)
    # A percentage in percent, a charge in coulombs: rejected with the likely unit, SoC kept.
    assert not live.on_battery(3.0, 80.0, math.nan, math.nan, math.nan)
    reason = live.estimator.counters.last_reject_reason
    assert reason == ('battery: percentage 80 outside [0, 1] (in percent? '
                      'sensor_msgs/BatteryState: 0..1)')
    assert not live.on_battery(4.0, math.nan, 150.0 * 3600.0, 300.0, math.nan)
    assert 'charge / capacity 1800 above 1' in live.estimator.counters.last_reject_reason
    assert 'charge in coulombs?' in live.estimator.counters.last_reject_reason
    assert live.soc_now == 0.8
    # A charge a little above the rated capacity reads full.
    assert live.on_battery(5.0, math.nan, 306.0, 300.0, math.nan) and live.soc_now == 1.0
    # usable energy from the parameter; below 0 = will not make it (not clamped)
    small = LiveEstimator(params(tmp_path, **{'battery.usable_energy_kwh': 0.5}),
                          route=flat_route())
    assert small.on_battery(0.0, 0.1, math.nan, math.nan, math.nan)
    soc_end = small.soc_at_route_end()
    assert soc_end == pytest.approx(0.1 - etg / 1.8e6, rel=1e-12) and soc_end < 0.0
    etg_status = small.task_statuses(0.0)['energy to go']
    assert etg_status.level == ERROR and 'cannot be completed' in etg_status.message


def test_energy_to_go_band_contains_the_point_estimate(tmp_path: Path) -> None:
    live = LiveEstimator(params(tmp_path), route=flat_route())
    feed(live, 0.0, 30)
    e = live.energy_to_go_j()
    band = live.energy_to_go_band_j()
    assert e is not None and band is not None
    lo, hi = band
    assert lo < e < hi
    # at least the stated model error share on each side
    assert e - lo >= 0.05 * e - 1e-6 and hi - e >= 0.05 * e - 1e-6


def test_energy_to_go_band_is_the_table_at_two_sigma_of_mass_and_rolling_resistance(
        tmp_path: Path) -> None:
    """Declared route: the band is the energy to go of the adapted model at -2 and +2 sigma of
    the mass and f_r estimates (both together), never narrower than the model error share.
    With the adapter's prior mass sigma (3 t) it is clearly wider than that floor, so a band
    that dropped the sigma tables would fail here."""
    live = LiveEstimator(params(tmp_path), route=flat_route())
    t = feed(live, 0.0, 30)
    assert live.maybe_recompute(t + 3600.0)  # the tables of the present state
    pos = live.estimator.position_m
    e = live.energy_to_go_j()
    band = live.energy_to_go_band_j()
    assert e is not None and band is not None and live.predictor is not None
    ratio = live.observed_ratio(pos, live.predictor.energy_to_go_j(pos))
    at_sigma = []
    for n_sigma in (-2.0, 2.0):
        ref = copy.deepcopy(live.predictor)
        ref.recompute(live.adapter.model_at_sigma(n_sigma), live.estimator.rho_kg_m3)
        at_sigma.append(ref.energy_to_go_j(pos) * ratio)
    floor = 0.05 * e
    assert band[0] == pytest.approx(min(at_sigma[0], e - floor), rel=1e-9)
    assert band[1] == pytest.approx(max(at_sigma[1], e + floor), rel=1e-9)
    assert at_sigma[0] < e - 1.5 * floor and at_sigma[1] > e + 1.5 * floor


def test_maybe_recompute_period_and_mass_change(tmp_path: Path) -> None:
    live = LiveEstimator(params(tmp_path), route=flat_route())
    assert live.maybe_recompute(0.0)  # first call: no table time yet
    assert not live.maybe_recompute(5.0)
    assert live.maybe_recompute(10.0)
    assert not live.maybe_recompute(11.0)
    # a mass estimate 5 % away from the table's mass triggers at once
    live.adapter.samples_used = 100
    live.adapter._th0 = 15750.0
    live.adapter._th1 = 15750.0 * 0.0085
    assert live.maybe_recompute(12.0)
    assert live._mass_used_kg == 15750.0
    assert not live.maybe_recompute(13.0)


def test_adaptation_runs_on_live_data(tmp_path: Path) -> None:
    p = params(tmp_path)
    live = LiveEstimator(p)
    true = live.model.with_changes(mass_kg=17000.0)
    # smooth stop-and-go (finite jerk): v = 7.5 (1 - cos(2 pi t / 60)), 0..15 m/s
    w = 2.0 * math.pi / 60.0
    for k in range(3000):
        t = 0.1 * k
        v = 7.5 * (1.0 - math.cos(w * t))
        a = 7.5 * w * math.sin(w * t)
        live.on_power(t, true.power_scalar(v, a, 0.0, live.estimator.rho_kg_m3))
        live.on_velocity(t, v)
    assert live.adapter.samples_used > 500
    # the filter's line at its window centroid has no lag: the only error is the line fit's
    # curvature bias over 1 s of a 60 s cycle
    assert live.adapter.mass_kg == pytest.approx(17000.0, rel=0.01)
    off = LiveEstimator(p, adaptation=False)
    assert not off.adaptation_enabled


def test_observed_consumption_ratio_scales_the_remaining_energy(tmp_path: Path) -> None:
    off = LiveEstimator(params(tmp_path, **{'energy_to_go.observed_ratio_prior_fraction': 0.0,
                                            'adaptation.enabled': False}), route=flat_route())
    on = LiveEstimator(params(tmp_path, **{'adaptation.enabled': False}), route=flat_route())
    for live in (off, on):
        feed(live, 0.0, 1000)  # 999 m at 10 m/s with a measured 40 kW
        live.maybe_recompute(100.0)
    pos = on.estimator.position_m
    planned = on.predictor.energy_to_go_j(pos)
    planned_so_far = on.predictor.total_j - planned
    r = on.estimator.measured.net_j / planned_so_far
    assert on.estimator.measured.net_j == pytest.approx(40e3 * 99.9, rel=1e-6)
    f = pos / 2000.0
    expected = 1.0 + (min(max(r, 0.5), 2.0) - 1.0) * f / (f + 0.1)
    assert on.observed_ratio(pos, planned) == pytest.approx(expected, rel=1e-12)
    assert on.energy_to_go_j() == pytest.approx(planned * expected, rel=1e-12)
    assert off.energy_to_go_j() == pytest.approx(planned, rel=1e-12)
    lo, hi = on.energy_to_go_band_j()
    assert lo <= on.energy_to_go_j() <= hi
    # Without measured power there is nothing to learn from: ratio 1.
    quiet = LiveEstimator(params(tmp_path), route=flat_route())
    feed(quiet, 0.0, 1000, power=False)
    assert quiet.observed_ratio(quiet.estimator.position_m, 1e6) == 1.0


def test_one_outlier_stamp_does_not_reset_the_trip(tmp_path: Path) -> None:
    """Issue 9: one stamp in the future (or the past) must not reset the trip."""
    for jump_s in (3.0, 1e6, -1e6, -50.0):
        live = LiveEstimator(params(tmp_path), route=flat_route())
        t = feed(live, 100.0, 50)
        position, energy = live.estimator.position_m, live.estimator.predicted.net_j
        live.on_velocity(t + jump_s, 10.0)  # a jump: taken back when the old timeline goes on
        t = feed(live, t + 0.1, 20)
        assert live.resets == 0, jump_s
        assert live.estimator.position_m > position + 15.0
        assert live.estimator.predicted.net_j > energy
        assert live.estimator.counters.velocity_rejected == 1
        assert 'outlier' in live.estimator.counters.last_reject_reason


def test_weather_and_battery_stamped_ahead_of_the_clock_are_rejected(tmp_path: Path) -> None:
    """A weather or battery stamp far in the future is not used and does not freeze the
    staleness at 0 (it would read "fresh" until the clock caught up with the stamp)."""
    live = LiveEstimator(params(tmp_path), route=flat_route())
    rho = live.estimator.rho_kg_m3
    assert not live.on_temperature(1.0e6, -30.0, now_s=10.0)
    assert 'temperature stamp' in live.estimator.counters.last_reject_reason
    assert not live.on_pressure(1.0e6, 80000.0, now_s=10.0)
    assert not live.on_humidity(1.0e6, 0.9, now_s=10.0)
    assert not live.on_battery(1.0e6, 0.4, None, None, None, now_s=10.0)
    assert 'battery stamp' in live.estimator.counters.last_reject_reason
    assert live.estimator.rho_kg_m3 == rho and live.soc_now is None  # values not used
    values = live.task_statuses(40.0)['inputs'].values
    assert values['rejected_weather_since_start'] == '3'
    assert values['rejected_battery_since_start'] == '1'
    assert float(values['temperature_staleness_s']) == pytest.approx(30.0)  # seen at 10 s
    assert float(values['battery_staleness_s']) == pytest.approx(30.0)
    # within estimator.max_future_s (5 s): used
    assert live.on_temperature(14.0, -30.0, now_s=10.0)
    assert live.on_battery(14.0, 0.4, None, None, None, now_s=10.0)
    assert live.estimator.rho_kg_m3 != rho and live.soc_now == 0.4


def test_stamp_ahead_of_the_clock_is_rejected(tmp_path: Path) -> None:
    live = LiveEstimator(params(tmp_path), route=flat_route())
    t = feed(live, 100.0, 20)
    assert live.on_velocity(t + 5.2, 10.0, now_s=t) is None
    assert 'ahead of the clock' in live.estimator.counters.last_reject_reason
    # within estimator.max_future_s (5 s) of the clock: accepted
    assert live.on_velocity(t + 0.1, 10.0, now_s=t - 4.0) is not None
    # a forward gap that the following samples confirm is a real gap, not an outlier: every
    # sample gets its prediction at once
    assert live.on_velocity(t + 30.0, 10.0, now_s=t + 30.0) is not None
    assert live.on_velocity(t + 30.1, 10.0, now_s=t + 30.1) is not None
    assert live.on_velocity(t + 30.2, 10.0, now_s=t + 30.2) is not None
    assert live.on_velocity(t + 0.2, 10.0, now_s=t + 30.3) is None  # the old timeline is over
    assert live.estimator.counters.gaps == 1
    assert live.estimator.counters.velocity_rejected == 1
    assert live.resets == 0
