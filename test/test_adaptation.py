"""Online RLS adaptation of mass and rolling resistance, on data from the core model itself."""
from __future__ import annotations

import math
import random

import numpy as np
import pytest

from busenergy_ros.core.adaptation import OnlineAdapter
from busenergy_ros.core.model import VehicleModel
from busenergy_ros.core.settings import settings_from_values
from busenergy_ros.core.powertrain import LossMap

BASE = {
    'vehicle.mass_kg': 15000.0, 'vehicle.frontal_area_m2': 8.2,
    'vehicle.drag_coefficient': 0.7, 'vehicle.rolling_resistance_coefficient': 0.0085,
    'vehicle.wheel_radius_m': 0.48, 'vehicle.gear_ratio': 6.2,
}


def loss_map() -> LossMap:
    """A smooth synthetic loss map: constant + speed + copper (torque^2) terms."""
    w = np.linspace(0.0, 420.0, 22)
    t = np.linspace(-2500.0, 2500.0, 41)
    ww, tt = np.meshgrid(w, t, indexing='ij')
    return LossMap(w, t, 400.0 + 8.0 * ww + 0.0016 * tt ** 2 + 0.004 * ww * np.abs(tt))


def declared(with_map: bool) -> VehicleModel:
    settings = settings_from_values(BASE, load_loss_map=False)
    return VehicleModel.from_settings(settings.with_loss_map(loss_map() if with_map else None))


def drive_cycle(n: int, seed: int) -> list[tuple[float, float, float]]:
    """(speed, accel, grade) samples at 10 Hz: accelerate, cruise, brake, stand; hills."""
    rng = random.Random(seed)
    out = []
    v = 0.0
    for k in range(n):
        phase = (k // 150) % 4
        a = (0.8, 0.05, -0.9, 0.0)[phase] + rng.gauss(0.0, 0.15)
        if v <= 0.0 and a < 0.0:
            a = 0.0
        v = max(0.0, min(15.0, v + a * 0.1))
        out.append((v, a, 0.03 * math.sin(k / 300.0)))
    return out


@pytest.mark.parametrize('with_map', [False, True])
def test_converges_to_the_true_mass_and_rolling_resistance(with_map: bool) -> None:
    model = declared(with_map)
    true = model.with_changes(mass_kg=model.mass_kg + 2000.0,
                              rolling_resistance_coefficient=0.0102)
    adapter = OnlineAdapter(model, max_payload_kg=6000.0, forgetting_factor=0.999)
    rng = random.Random(3)
    last_outside = None
    for k, (v, a, grade) in enumerate(drive_cycle(4000, seed=2)):
        p = true.power_scalar(v, a, grade, 1.2) + rng.gauss(0.0, 2000.0)
        adapter.update(v, a, grade, 1.2, p)
        if abs(adapter.mass_kg / 17000.0 - 1.0) >= 0.03:
            last_outside = k
    # inside 3 % from the first acceleration on (~110 used samples) and staying there;
    # at the end about +1 % (noisy samples near the 5 kW threshold are a biased selection)
    assert last_outside is not None and last_outside < 400
    assert adapter.mass_kg == pytest.approx(17000.0, rel=0.015)
    assert adapter.rolling_resistance == pytest.approx(0.0102, rel=0.08)
    # sigma covers the noise only, not the selection bias above: error within 8 sigma
    assert abs(adapter.mass_kg - 17000.0) < 8.0 * adapter.mass_std_kg
    assert adapter.mass_std_kg < 100.0
    adapted = adapter.adapted_model()
    assert adapted.mass_kg == adapter.mass_kg
    assert adapted.drag_coefficient == model.drag_coefficient


def _diluted_cycle(model: VehicleModel, true: VehicleModel, seed: int
                   ) -> list[tuple[float, float, float, float]]:
    # (speed, filtered acceleration, grade, power): the power is the true model's at the
    # true acceleration, the adapter sees an acceleration with an error of its own
    # (sigma 0.1 m/s^2, like a filter's smoothing of jerk corners): regression dilution.
    rng = random.Random(seed)
    out = []
    for v, a, grade in drive_cycle(6000, seed=seed):
        p = true.power_scalar(v, a, grade, 1.2) + rng.gauss(0.0, 1000.0)
        out.append((v, a + rng.gauss(0.0, 0.1), grade, p))
    return out


def test_mass_only_keeps_the_declared_rolling_resistance_and_the_slope() -> None:
    # The tracker of a diagnosed mass effect estimates the mass alone. With f_r free the
    # intercept takes what the diluted slope loses (f_r high, mass low); with f_r at its
    # declared (here: true) value the mass is closer to the truth, and f_r stays exactly put.
    model = declared(True)
    true = model.with_changes(mass_kg=model.mass_kg + 2000.0)
    data = _diluted_cycle(model, true, seed=5)
    errors = {}
    for free in (True, False):
        adapter = OnlineAdapter(model, forgetting_factor=1.0,
                                estimate_rolling_resistance=free)
        for v, a, grade, p in data:
            adapter.update(v, a, grade, 1.2, p)
            if not free:
                assert adapter.rolling_resistance == model.rolling_resistance_coefficient
        errors[free] = adapter.mass_kg - true.mass_kg
        if free:
            assert adapter.rolling_resistance > 1.05 * model.rolling_resistance_coefficient
    # Measured: -1138 kg (f_r 1.51x) with f_r free, -327 kg with f_r fixed.
    assert errors[True] < -100.0
    assert abs(errors[False]) < 0.5 * abs(errors[True]), errors


def test_loss_map_inversion_recovers_the_wheel_force() -> None:
    model = declared(True)
    adapter = OnlineAdapter(model)
    ratio = model.gear_ratio / model.wheel_radius_m
    for v in (3.5, 6.0, 10.0, 16.0):
        for force in (3000.0, 9000.0, 20000.0):
            omega, torque = v * ratio, force / ratio
            if torque * omega > model.max_motor_power_w:
                continue
            p_dc = torque * omega + model.loss_map.loss_scalar(omega, torque)  # type: ignore
            assert adapter.measured_wheel_force_n(v, p_dc) == pytest.approx(force, rel=1e-5)


@pytest.mark.parametrize('with_map', [True, False])
@pytest.mark.parametrize('scale', [0.9, 1.07])
def test_inversion_undoes_the_models_drive_efficiency_scale(with_map: bool,
                                                            scale: float) -> None:
    # A model with drive_efficiency_scale != 1 (set by the user, or learned by diagnose's
    # `efficiency` effect) draws P_pt / scale at the battery. The adapter inverts exactly that
    # power to the wheel force the model was given, scalar and vectorised alike: before, it
    # ignored the scale, and a scale of 0.9 read every wheel force 11 % high (the online mass
    # +11 %, SYNTHETIC scenario `efficiency`: +15 % net on the evaluation trip).
    model = declared(with_map).with_changes(drive_efficiency_scale=scale)
    adapter = OnlineAdapter(model)
    speeds, forces, powers = [], [], []
    for v in (3.5, 6.0, 10.0, 16.0):
        for force in (3000.0, 9000.0, 20000.0):
            p_dc = model.power_from_force_scalar(v, force) + model.aux_power_w
            got = adapter.measured_wheel_force_n(v, p_dc)
            if got is None:   # beyond the torque limit or the map: not a usable sample
                continue
            assert got == pytest.approx(force, rel=1e-5)
            speeds.append(v)
            forces.append(force)
            powers.append(p_dc)
    assert len(forces) >= 8
    vec = adapter.measured_wheel_forces_n(speeds, powers)
    assert vec == pytest.approx(forces, rel=1e-5)


def test_no_update_on_regen_standstill_low_speed_or_low_power() -> None:
    adapter = OnlineAdapter(declared(False))
    before = (adapter.mass_kg, adapter.rolling_resistance, adapter.mass_std_kg)
    assert not adapter.update(8.0, -1.0, 0.0, 1.2, -80_000.0)  # regenerating
    assert not adapter.update(0.0, 0.0, 0.0, 1.2, 20_000.0)  # standstill
    assert not adapter.update(2.5, 0.5, 0.0, 1.2, 30_000.0)  # below 3 m/s
    assert not adapter.update(8.0, 0.0, 0.0, 1.2, 4_000.0)  # below 5 kW
    assert not adapter.update(8.0, math.nan, 0.0, 1.2, 40_000.0)  # non-finite
    assert (adapter.mass_kg, adapter.rolling_resistance, adapter.mass_std_kg) == before
    assert adapter.samples_used == 0 and adapter.samples_rejected == 5


@pytest.mark.parametrize('scale', [20.0, 0.05])
def test_bounds_hold_with_absurd_data(scale: float) -> None:
    model = declared(False)
    adapter = OnlineAdapter(model, max_payload_kg=6000.0)
    for v, a, grade in drive_cycle(3000, seed=2):
        p = model.power_scalar(v, a, grade, 1.2) * scale
        adapter.update(v, a, grade, 1.2, p if p > 6000.0 else 6000.0)
        assert 0.7 * 15000.0 - 1e-9 <= adapter.mass_kg <= 21000.0 + 1e-9
        assert 0.5 * 0.0085 - 1e-12 <= adapter.rolling_resistance <= 2.0 * 0.0085 + 1e-12
    # the absurd data pushes the estimate onto a bound (it cannot explain it inside them)
    at_bound = (adapter.mass_kg in (10500.0, 21000.0)
                or adapter.rolling_resistance in (pytest.approx(0.00425),
                                                  pytest.approx(0.017)))
    assert at_bound


def test_outlier_is_rejected_after_convergence() -> None:
    model = declared(False)
    adapter = OnlineAdapter(model)
    rng = random.Random(5)
    for v, a, grade in drive_cycle(1500, seed=4):
        adapter.update(v, a, grade, 1.2, model.power_scalar(v, a, grade, 1.2)
                       + rng.gauss(0.0, 1000.0))
    mass = adapter.mass_kg
    outliers = adapter.outliers
    # a +150 kW spike on a moderate driving sample (about 50 sigma of the residual)
    assert not adapter.update(10.0, 0.5, 0.0, 1.2,
                              model.power_scalar(10.0, 0.5, 0.0, 1.2) + 150_000.0)
    assert adapter.outliers == outliers + 1
    assert adapter.mass_kg == mass
