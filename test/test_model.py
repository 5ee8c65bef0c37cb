"""Every physical term of the DC-power model against hand calculations."""
from __future__ import annotations

import math

import numpy as np
import pytest

from busenergy_ros.core.model import STANDSTILL_SPEED_MPS, VehicleModel
from busenergy_ros.core.powertrain import LossMap

G = 9.81
RHO = 1.2


def const_eff_model(**changes: float) -> VehicleModel:
    base = dict(mass_kg=15000.0, rotating_mass_factor=1.02, frontal_area_m2=8.2,
                drag_coefficient=0.7, rolling_resistance_coefficient=0.008, wheel_radius_m=0.5,
                gear_ratio=10.0, drive_efficiency=0.9, regen_efficiency=0.8,
                max_regen_power_w=150e3, regen_min_speed_mps=1.5, aux_power_w=0.0,
                max_motor_torque_nm=2500.0, max_motor_power_w=250e3)
    base.update(changes)
    return VehicleModel(**base)  # type: ignore[arg-type]


def both(model: VehicleModel, v: float, a: float, grade: float = 0.0) -> float:
    """Evaluate vector and scalar paths; they must agree; return the value."""
    vec = float(model.power_w(np.array([v]), np.array([a]), np.array([grade]),
                              np.array([RHO]))[0])
    scal = model.power_scalar(v, a, grade, RHO)
    assert vec == pytest.approx(scal, rel=1e-12, abs=1e-9)
    return scal


def test_constant_speed_flat() -> None:
    m = const_eff_model()
    v = 10.0
    force = 0.008 * 15000 * G + 0.5 * RHO * 0.7 * 8.2 * v * v  # 1177.2 + 344.4 = 1521.6 N
    assert force == pytest.approx(1521.6, abs=1e-9)
    assert both(m, v, 0.0) == pytest.approx(force * v / 0.9, rel=1e-12)  # 16 906.7 W


def test_constant_acceleration_uses_effective_mass() -> None:
    m = const_eff_model()
    v, a = 5.0, 1.0
    force = 1.02 * 15000 * a + 0.008 * 15000 * G + 0.5 * RHO * 0.7 * 8.2 * v * v
    assert both(m, v, a) == pytest.approx(force * v / 0.9, rel=1e-12)


def test_known_slope() -> None:
    m = const_eff_model()
    v, grade = 8.0, 0.05
    alpha = math.atan(grade)
    force = (0.008 * 15000 * G * math.cos(alpha) + 0.5 * RHO * 0.7 * 8.2 * v * v
             + 15000 * G * math.sin(alpha))
    assert both(m, v, 0.0, grade) == pytest.approx(force * v / 0.9, rel=1e-12)
    # Downhill at 4 %: gravity exceeds rolling + aero -> regeneration at regen_efficiency.
    force_down = (0.008 * 15000 * G * math.cos(math.atan(-0.04)) + 0.5 * RHO * 0.7 * 8.2 * 64
                  + 15000 * G * math.sin(math.atan(-0.04)))
    assert force_down < 0
    assert both(m, v, 0.0, -0.04) == pytest.approx(force_down * v * 0.8, rel=1e-12)


def test_regen_cap_includes_aux() -> None:
    m = const_eff_model(aux_power_w=5000.0, max_regen_power_w=100e3, max_motor_power_w=1e6,
                        max_motor_torque_nm=1e5)
    # Hard braking at 15 m/s: wheel power about -15000*1.02*2*15 = -459 kW -> capped.
    assert both(m, 15.0, -2.0) == pytest.approx(-100e3)
    # Gentle braking stays below the cap: powertrain regen + aux.
    v, a = 10.0, -0.3
    force = 1.02 * 15000 * a + 0.008 * 15000 * G + 0.5 * RHO * 0.7 * 8.2 * v * v
    assert both(m, v, a) == pytest.approx(force * v * 0.8 + 5000.0, rel=1e-12)


def test_regen_speed_cut_and_torque_limit() -> None:
    m = const_eff_model(aux_power_w=1000.0)
    assert both(m, 1.4, -1.0) == pytest.approx(1000.0)  # below 1.5 m/s: friction brakes only
    assert both(m, 1.6, -1.0) < 1000.0
    # Torque limit: at 5 m/s omega = 100 rad/s, T_lim = min(2500, 2500) = 2500 N m
    # -> at most 2500 * 100 * 0.8 = 200 kW of regeneration; then the 150 kW cap applies.
    assert both(m, 5.0, -3.0) == pytest.approx(-150e3)
    m2 = const_eff_model(max_regen_power_w=1e6, max_motor_torque_nm=1000.0)
    assert both(m2, 5.0, -3.0) == pytest.approx(-1000.0 * 100.0 * 0.8)


def test_regen_fade_scales_the_torque_limit_between_the_two_speeds() -> None:
    """The low-speed fade: between regen_min_speed_mps (1.0) and regen_fade_speed_mps (2.5)
    the regenerating torque limit is the curve times (V - 1.0) / 1.5; the friction brakes take
    the rest. Hand values at 1.75 m/s (half the limit) for a braking beyond it."""
    m = const_eff_model(regen_min_speed_mps=1.0, regen_fade_speed_mps=2.5, max_regen_power_w=1e6)
    ratio = 10.0 / 0.5
    v, a = 1.75, -2.0  # wheel torque 1.02 * 15000 * 2 * 0.5 / 10 = 1530 N m (minus road load)
    force = 1.02 * 15000 * a + 0.008 * 15000 * G + 0.5 * RHO * 0.7 * 8.2 * v * v
    assert -force / ratio > 0.5 * 2500.0  # beyond the faded limit of 1250 N m
    assert both(m, v, a) == pytest.approx(-0.5 * 2500.0 * v * ratio * 0.8, rel=1e-12)
    # A braking within the faded limit is not touched: as without the fade.
    hard_cut = m.with_changes(regen_fade_speed_mps=0.0)
    assert both(m, v, -0.5) == pytest.approx(both(hard_cut, v, -0.5), rel=1e-12)
    # Continuous at both ends: full limit from 2.5 m/s up, nothing at 1.0 m/s and below.
    assert both(m, 2.5, -4.0) == pytest.approx(both(hard_cut, 2.5, -4.0), rel=1e-12)
    assert both(m, 2.5 - 1e-9, -4.0) == pytest.approx(both(hard_cut, 2.5, -4.0), rel=1e-6)
    assert both(m, 1.0 + 1e-9, -4.0) == pytest.approx(0.0, abs=1e-3)
    assert both(m, 0.9, -4.0) == 0.0
    # At most the hard cut's limit, above it nowhere: the fade only ever takes regeneration away.
    speeds = np.linspace(0.0, 4.0, 81)
    for acc in (-0.3, -1.0, -3.0):
        faded = m.power_w(speeds, np.full_like(speeds, acc), 0.0, RHO)
        cut = hard_cut.power_w(speeds, np.full_like(speeds, acc), 0.0, RHO)
        assert np.all(faded >= cut - 1e-9)
    # A fade speed at or below the cut speed is the hard cut alone.
    for fade in (0.0, 0.5, 1.0):
        same = m.with_changes(regen_fade_speed_mps=fade)
        np.testing.assert_array_equal(same.power_w(speeds, np.full_like(speeds, -1.0), 0.0, RHO),
                                      hard_cut.power_w(speeds, np.full_like(speeds, -1.0), 0.0,
                                                       RHO))


def test_regen_fade_on_the_loss_map_and_vector_equals_scalar() -> None:
    """The fade on the loss-map branch, and power_w equal to power_scalar over a grid of
    braking states inside and around the fade (1e-12 relative)."""
    m = const_eff_model(loss_map=_linear_loss_map(), regen_min_speed_mps=0.8,
                        regen_fade_speed_mps=3.0, max_regen_power_w=1e6, aux_power_w=2000.0)
    ratio = 10.0 / 0.5
    v, a = 2.0, -3.0
    t_lim = 2500.0 * (2.0 - 0.8) / (3.0 - 0.8)
    w = v * ratio
    expected = -t_lim * w + 300.0 + 4.0 * w + 0.5 * t_lim + 2000.0
    assert both(m, v, a) == pytest.approx(expected, rel=1e-12)
    speeds, accels = np.meshgrid(np.linspace(0.0, 4.0, 41), np.linspace(-3.0, 0.5, 15))
    vec = m.power_w(speeds.ravel(), accels.ravel(), 0.01, RHO)
    scal = [m.power_scalar(float(s), float(x), 0.01, RHO)
            for s, x in zip(speeds.ravel(), accels.ravel(), strict=True)]
    np.testing.assert_allclose(vec, scal, rtol=1e-12, atol=1e-9)


def test_standstill_is_aux_power() -> None:
    m = const_eff_model(aux_power_w=7500.0)
    assert both(m, 0.0, 0.0) == 7500.0
    assert both(m, STANDSTILL_SPEED_MPS / 2, 0.3) == 7500.0
    assert both(m, -0.1, 0.0) == 7500.0


def test_headwind_adds_relative_air_speed() -> None:
    m = const_eff_model(headwind_mps=3.0)
    v = 10.0
    force = 0.008 * 15000 * G + 0.5 * RHO * 0.7 * 8.2 * 13.0 * 13.0
    assert both(m, v, 0.0) == pytest.approx(force * v / 0.9, rel=1e-12)


def _linear_loss_map() -> LossMap:
    w = np.linspace(0.0, 400.0, 9)
    t = np.linspace(-2000.0, 2000.0, 9)
    ww, tt = np.meshgrid(w, t, indexing='ij')
    return LossMap(w, t, 300.0 + 4.0 * ww + 0.5 * np.abs(tt))  # piecewise linear: exact


def test_loss_map_driving_and_regenerating_branches() -> None:
    m = const_eff_model(loss_map=_linear_loss_map(), max_regen_power_w=1e6)
    ratio = 10.0 / 0.5
    v, a = 10.0, 0.5
    force = 1.02 * 15000 * a + 0.008 * 15000 * G + 0.5 * RHO * 0.7 * 8.2 * v * v
    w, t = v * ratio, force / ratio
    loss = 300 + 4 * w + 0.5 * abs(t)
    p = both(m, v, a)
    assert p == pytest.approx(force * v + loss, rel=1e-12)
    eta_drv = force * v / p  # paper eq. 8
    assert 0.8 < eta_drv < 1.0
    a = -0.8
    force = 1.02 * 15000 * a + 0.008 * 15000 * G + 0.5 * RHO * 0.7 * 8.2 * v * v
    t = force / ratio
    loss = 300 + 4 * w + 0.5 * abs(t)
    p = both(m, v, a)
    assert p == pytest.approx(force * v + loss, rel=1e-12)  # = -(|P_wheel| - P_loss)
    eta_brk = -p / abs(force * v)
    assert eta_brk == pytest.approx((abs(force * v) - loss) / abs(force * v))


def test_loss_map_braking_below_the_losses_draws_them() -> None:
    """Paper eq. 7 on both sides of zero: P_DC = P_wheel + P_loss, braking as driving.

    A braking whose wheel power is smaller than the losses draws the difference (it is not
    clamped to 0: the inverter and motor losses do not vanish because the torque is
    negative), so the DC power is continuous where the wheel power crosses zero.
    """
    m = const_eff_model(loss_map=_linear_loss_map())
    ratio = 10.0 / 0.5
    v = 15.0
    drag = 0.008 * 15000 * G + 0.5 * RHO * 0.7 * 8.2 * v * v
    a = -(drag + 50.0) / (1.02 * 15000)  # P_wheel = -750 W, loss 300 + 4 w + 0.5 |T| = 1501.25
    w, t = v * ratio, -50.0 / ratio
    assert both(m, v, a) == pytest.approx(-750.0 + 300.0 + 4.0 * w + 0.5 * abs(t), rel=1e-9)
    # Continuous at zero wheel power: just below and just above give the idle loss.
    a0 = -drag / (1.02 * 15000)
    idle = 300.0 + 4.0 * w
    assert both(m, v, a0 - 1e-7) == pytest.approx(idle, abs=0.1)  # the old clamp: 0
    assert both(m, v, a0 + 1e-7) == pytest.approx(idle, abs=0.1)
    # The efficiency scales act on the sign of the DC power: a drawing braking is drawn power.
    scaled = m.with_changes(drive_efficiency_scale=0.9, regen_efficiency_scale=1.1)
    assert both(scaled, v, a) == pytest.approx(both(m, v, a) / 0.9, rel=1e-12)
    hard = -0.5  # a real braking returns power (below the cap): the regeneration scale applies
    assert both(scaled, v, hard) == pytest.approx(1.1 * both(m, v, hard), rel=1e-12)
    # Below regen_min_speed_mps the friction brakes stop the bus: the motor is off.
    assert both(m, 1.0, -1.0) == pytest.approx(m.aux_power_w)


def test_torque_limit_curve() -> None:
    m = const_eff_model()
    np.testing.assert_allclose(m.torque_limit_nm([0.0, 50.0, 100.0, 200.0]),
                               [2500.0, 2500.0, 2500.0, 1250.0])


def test_with_changes_is_dataclasses_replace() -> None:
    import dataclasses
    m = const_eff_model()
    for f in dataclasses.fields(VehicleModel):
        value = getattr(m, f.name)
        new_value = None if f.name == 'loss_map' else (
            (value or 0.0) * 1.25 + 1.0 if isinstance(value, float) else value)
        changed = m.with_changes(**{f.name: new_value})
        assert changed == dataclasses.replace(m, **{f.name: new_value})
        assert getattr(changed, f.name) == new_value and changed is not m
    two = m.with_changes(mass_kg=18000.0, aux_power_w=3000.0)
    assert (two.mass_kg, two.aux_power_w, m.mass_kg, m.aux_power_w) == (18000.0, 3000.0,
                                                                         15000.0, 0.0)
    assert hash(two) == hash(dataclasses.replace(m, mass_kg=18000.0, aux_power_w=3000.0))
    with pytest.raises(dataclasses.FrozenInstanceError):
        two.mass_kg = 1.0  # type: ignore[misc]
    with pytest.raises(TypeError, match='no field'):
        m.with_changes(mass=1.0)
