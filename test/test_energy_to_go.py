"""Energy to go: speed profile against hand calculation, energy against hand integration."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from busenergy_ros.core.energy_to_go import (DrivingClass, EnergyToGoPredictor, ProfileSettings,
                                             band_j, coverage_z, driving_classes,
                                             format_class_schedule, parse_class_schedule,
                                             pick_class, route_with_classes, speed_profile)
from busenergy_ros.core.model import VehicleModel
from busenergy_ros.core.settings import settings_from_values
from busenergy_ros.core.route import Route, RouteError

BASE = {
    'vehicle.mass_kg': 15000.0, 'vehicle.frontal_area_m2': 8.2,
    'vehicle.drag_coefficient': 0.7, 'vehicle.rolling_resistance_coefficient': 0.0085,
    'vehicle.wheel_radius_m': 0.48, 'vehicle.gear_ratio': 6.2,
    'powertrain.max_regen_power_w': 2.0e6,
}


def model(**over: float) -> VehicleModel:
    """Constant-efficiency model from the parameter table (no files)."""
    return VehicleModel.from_settings(settings_from_values({**BASE, **over}))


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


# ---- learned driving profile (learn_route) ---------------------------------------------------
def _driving(r: Route, speed: float, events: dict[float, tuple[float, float]],
             mass_kg: float = 15000.0, fr: float = 0.0085) -> DrivingClass:
    """A learned class on the rows of ``r``: cruise ``speed``, events {s: (p, dwell)}."""
    n = len(r.s_m)
    p = np.zeros(n)
    dwell = np.zeros(n)
    for s, (prob, d) in events.items():
        i = int(np.searchsorted(r.s_m, s))
        p[i], dwell[i] = prob, d
    return DrivingClass('all', r.s_m, np.full(n, speed), np.full(n, np.nan), p, dwell,
                        np.full(n, np.nan), np.zeros(n), np.ones(n), mass_kg, fr)


def test_learned_profile_without_events_is_the_plan_at_the_cruise_speed() -> None:
    r = route([0.0, 500.0, 1500.0], [20.0, 20.0, 20.0], elevation=[0.0, 5.0, 0.0])
    plan = EnergyToGoPredictor(route([0.0, 500.0, 1500.0], [11.0, 11.0, 11.0],
                                     elevation=[0.0, 5.0, 0.0]), model(), ProfileSettings())
    learned = EnergyToGoPredictor(r, model(), ProfileSettings(), _driving(r, 11.0, {}))
    assert learned.class_name == 'all' and plan.class_name is None
    assert learned.total_j == pytest.approx(plan.total_j, rel=1e-12)
    assert learned.trip_time_s == pytest.approx(plan.trip_time_s, rel=1e-12)
    for x in (0.0, 333.0, 900.0, 1499.0):
        assert learned.energy_to_go_j(x) == pytest.approx(plan.energy_to_go_j(x), rel=1e-9)


def test_stop_probability_mixes_the_profiles_with_and_without_the_stop() -> None:
    s = [0.0, 700.0, 1400.0]
    r = route(s, [20.0] * 3)
    m = model(**{'powertrain.aux_power_w': 5000.0})
    stop = EnergyToGoPredictor(route(s, [11.0] * 3, dwell=[0.0, 30.0, 0.0]), m,
                               ProfileSettings())
    never = EnergyToGoPredictor(r, m, ProfileSettings(), _driving(r, 11.0, {700.0: (0.0, 30.0)}))
    always = EnergyToGoPredictor(r, m, ProfileSettings(), _driving(r, 11.0, {700.0: (1.0, 30.0)}))
    half = EnergyToGoPredictor(r, m, ProfileSettings(), _driving(r, 11.0, {700.0: (0.5, 30.0)}))
    # p = 1 is the planned profile with that stop and its dwell (aux while standing)
    assert always.total_j == pytest.approx(stop.total_j, rel=1e-12)
    assert always.trip_time_s == pytest.approx(stop.trip_time_s, rel=1e-12)
    assert always.total_j > never.total_j + 30.0 * 5000.0
    # p = 0.5: the mean of both, in energy and in time
    assert half.total_j == pytest.approx(0.5 * (always.total_j + never.total_j), rel=1e-12)
    assert half.trip_time_s == pytest.approx(0.5 * (always.trip_time_s + never.trip_time_s))
    # beyond the stop event nothing of it is left
    assert half.energy_to_go_j(1000.0) == pytest.approx(never.energy_to_go_j(1000.0), rel=1e-9)


def test_energy_scale_and_reference_model() -> None:
    r = route([0.0, 1000.0], [20.0, 20.0])
    base = _driving(r, 12.0, {})
    scaled = DrivingClass(**{**base.__dict__, 'energy_scale': np.full(2, 1.1)})
    a = EnergyToGoPredictor(r, model(), ProfileSettings(), base)
    b = EnergyToGoPredictor(r, model(), ProfileSettings(), scaled)
    assert b.total_j == pytest.approx(1.1 * a.total_j, rel=1e-12)
    heavy = _driving(r, 12.0, {}, mass_kg=16000.0, fr=0.009)
    ref = heavy.reference_model(model())
    assert (ref.mass_kg, ref.rolling_resistance_coefficient) == (16000.0, 0.009)


def test_route_csv_round_trip_with_learned_columns(tmp_path: Path) -> None:
    r = route([0.0, 400.0, 800.0], [12.0, 12.0, 12.0], dwell=[0.0, 20.0, 0.0])
    learned = route_with_classes(r, [_driving(r, 9.0, {400.0: (0.9, 25.0)})])
    path = tmp_path / 'learned.csv'
    learned.to_csv(path)
    back = Route.from_csv(path)
    classes = driving_classes(back)
    assert list(classes) == ['all']
    assert classes['all'].stop_probability[1] == pytest.approx(0.9)
    assert classes['all'].dwell_s[1] == pytest.approx(25.0)
    assert np.isnan(classes['all'].speed_std_mps).all()
    # the four contract columns read as before; an old file has no optional columns
    assert np.array_equal(back.stop_dwell_s, r.stop_dwell_s)
    old = tmp_path / 'old.csv'
    r.to_csv(old)
    assert Route.from_csv(old).extra == {} and driving_classes(Route.from_csv(old)) == {}
    # bad optional columns are refused with the reason
    text = path.read_text().splitlines()
    bad = tmp_path / 'bad.csv'
    bad.write_text('\n'.join([text[0] + ',speed_mps@all'] + [t + ',1' for t in text[1:]]))
    with pytest.raises(RouteError, match='unique'):
        Route.from_csv(bad)
    bad.write_text('\n'.join([text[0].replace('stop_probability@all', 'x')] + text[1:]))
    with pytest.raises(RouteError, match='lacks the column stop_probability@all'):
        driving_classes(Route.from_csv(bad))
    neg = text[0:2] + [text[2].replace(',0.9,', ',1.5,')] + text[3:]
    bad.write_text('\n'.join(neg))
    with pytest.raises(RouteError, match=r'stop_probability@all must lie in \[0, 1\]'):
        driving_classes(Route.from_csv(bad))


def test_class_schedule_and_band() -> None:
    text = 'peak@06:30-09:30+15:30-19:00;offpeak@19:00-06:30+09:30-15:30'
    schedule = parse_class_schedule(text)
    assert format_class_schedule(schedule) == text
    names = ['all', 'peak', 'offpeak']
    assert pick_class(schedule, names, 7.0) == 'peak'
    assert pick_class(schedule, names, 12.0) == 'offpeak'
    assert pick_class(schedule, names, 23.5) == 'offpeak'  # wraps past midnight
    assert pick_class(schedule, names, 2.0) == 'offpeak'
    assert pick_class([], names, 7.0) == 'all'
    assert pick_class(schedule, ['all'], 7.0) == 'all'
    for bad in ('peak', 'peak@7-9', '1x@07:00-09:00', 'peak@07:00-25:00'):
        with pytest.raises(ValueError):
            parse_class_schedule(bad)
    assert coverage_z(0.9) == pytest.approx(1.6449, abs=1e-4)
    lo, hi = band_j(100.0, 3.0, 4.0, 0.0, 2.0)
    assert (lo, hi) == pytest.approx((90.0, 110.0))
    lo, hi = band_j(100.0, 0.0, 0.0, 0.05, 1.0)
    assert (lo, hi) == pytest.approx((95.0, 105.0))


def test_load_profile_and_the_trips_mass_offset() -> None:
    import dataclasses
    r = route([0.0, 800.0, 1600.0], [20.0] * 3, elevation=[0.0, 8.0, 0.0])
    m = model()
    base = _driving(r, 11.0, {800.0: (1.0, 20.0)})
    plus = dataclasses.replace(base, mass_offset_kg=np.full(3, 1000.0))
    heavier = _driving(r, 11.0, {800.0: (1.0, 20.0)}, mass_kg=16000.0)
    # without an anchor the segments carry the load profile: a constant +1 t offset is the
    # class 1 t heavier (the tractive force is linear in the mass; same powertrain)
    a = EnergyToGoPredictor(r, m, ProfileSettings(), plus)
    b = EnergyToGoPredictor(r, m, ProfileSettings(), heavier)
    assert a.learned is not None and b.learned is not None
    ref_a = a.learned.reference
    assert a.table_j(ref_a, 1.2)[0] == pytest.approx(
        b.table_j(b.learned.reference, 1.2)[0], rel=1e-9)
    # a trip 500 kg above the profile at 100 m: persistence 1 carries all of it, 0 none
    ramp = dataclasses.replace(base, mass_offset_kg=np.array([0.0, 1000.0, -500.0]))
    for keep, expect_mass in ((1.0, 15500.0), (0.0, 15000.0)):
        cls = dataclasses.replace(ramp, mass_persistence=np.full(3, keep))
        pred = EnergyToGoPredictor(r, m, ProfileSettings(), cls)
        assert pred.learned is not None
        offset_here = pred.learned.offset_at(100.0)
        trip = pred.learned.reference.with_changes(mass_kg=15000.0 + offset_here + 500.0)
        got = pred.table_j(trip, 1.2, (100.0, 15000.0))
        same_as = EnergyToGoPredictor(r, m, ProfileSettings(), dataclasses.replace(
            ramp, ref_mass_kg=expect_mass))
        assert same_as.learned is not None
        want = same_as.table_j(same_as.learned.reference, 1.2)
        i = int(np.searchsorted(pred.learned.s, 100.0))
        assert got[i] == pytest.approx(want[i], rel=1e-9), keep
    # the one-sided band evaluation mirrors the two-sided one to within a per mille
    pred = EnergyToGoPredictor(r, m, ProfileSettings(), ramp)
    assert pred.learned is not None
    ref = pred.learned.reference
    lo_m, hi_m = ref.with_changes(mass_kg=14000.0), ref.with_changes(mass_kg=16000.0)
    pred.recompute(ref, 1.2, (lo_m, hi_m), anchor=(0.0, 15000.0))
    two = pred.energy_to_go_band_j(50.0)
    pred.recompute(ref, 1.2, (lo_m, hi_m), anchor=(0.0, 15000.0), symmetric_band=True)
    one = pred.energy_to_go_band_j(50.0)
    assert one == pytest.approx(two, rel=1e-3)


def test_observed_ratio_function() -> None:
    from busenergy_ros.core.energy_to_go import OBSERVED_MIN_PLANNED_J, observed_ratio
    planned = 2.0 * OBSERVED_MIN_PLANNED_J
    assert observed_ratio(1.2 * planned, planned, 0.5, 0.0) == 1.0            # off
    assert observed_ratio(1.2 * planned, 0.5 * OBSERVED_MIN_PLANNED_J, 0.5, 0.1) == 1.0
    # 1 + (r - 1) f / (f + f0): r = 1.2, f = 0.5, f0 = 0.5 -> 1.1
    assert observed_ratio(1.2 * planned, planned, 0.5, 0.5) == pytest.approx(1.1)
    assert observed_ratio(9.0 * planned, planned, 1.0, 1e-9) == pytest.approx(2.0)  # clamped
    assert observed_ratio(0.0, planned, 2.0, 1e-9) == pytest.approx(0.5)   # share clamped


def test_leave_one_out_errors_with_gain_and_ratio() -> None:
    from busenergy_ros.core.route_learning import LooTrip
    n = 5
    actual = np.linspace(8e6, 0.0, n)
    trip = LooTrip('t', actual, actual + 1e5, actual - 1e5, np.full(n, 8.1e6),
                   np.full(n, 7.9e6), np.full(n, 2e5), np.linspace(0.0, 1.0, n), 8e6)
    err, half = trip.errors_j(0.5, 0.0)   # halfway between the two: no error, ratio 1
    assert np.allclose(err, 0.0) and np.allclose(half, 2e5)
    err0, _ = trip.errors_j(0.0, 0.0)
    assert np.allclose(err0, 1e5)
