"""The report's estimate of the sensor noise in the measured discharged/regenerated energy.

SYNTHETIC trips from the project's generator: the same plant run (same seed) with the power
sensor's noise at 0, 1 and 2 kW, so the noise-free measured energy is known.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from busenergy_ros import bagio
from busenergy_ros.core.replay import _rectified_noise_w, replay_report
from busenergy_ros.core.settings import load_settings
from busenergy_ros.synth.driver import generate_trip
from busenergy_ros.synth.plant import PlantConfig
from busenergy_ros.synth.route_gen import make_route

ROOT = Path(__file__).resolve().parents[1]
PARAMS = ROOT / 'config' / 'estimator.yaml'


@pytest.fixture(scope='module')
def reports() -> dict[tuple[float, float], dict[str, Any]]:
    """Energy blocks by (aux load [W], power noise [W]), one plant run per aux load."""
    settings = load_settings(PARAMS, overrides={'route_file': ''})
    out = {}
    for aux in (0.0, 8000.0):
        for noise in (0.0, 1000.0, 2000.0):
            plant = PlantConfig.baseline(aux_power_w=aux, power_noise_w=noise)
            trip, _ = generate_trip(make_route('short'), plant, seed=41)
            out[(aux, noise)] = replay_report(trip, settings)['energy']
    return out


def test_rectification_formula_against_monte_carlo() -> None:
    rng = np.random.default_rng(3)
    n = rng.standard_normal(400_000) * 1000.0
    for p in (0.0, 300.0, -700.0, 2500.0):
        mc = float(np.mean(np.maximum(p + n, 0.0)) - max(p, 0.0))
        mc_neg = float(np.mean(np.maximum(-p - n, 0.0)) - max(-p, 0.0))
        got = float(_rectified_noise_w(np.array([p]), 1000.0)[0])
        assert got == pytest.approx(mc, abs=4.0)       # ~1.6 W Monte-Carlo std
        assert got == pytest.approx(mc_neg, abs=4.0)   # the same for the other direction
    assert float(_rectified_noise_w(np.array([0.0]), 1000.0)[0]) == pytest.approx(398.94, abs=0.01)


def test_noise_std_is_estimated_from_standstill(reports: dict[tuple[float, float],
                                                                dict[str, Any]]) -> None:
    for (aux, noise), energy in reports.items():
        block = energy['measured_noise']
        assert block['standstill_differences'] > 500
        assert block['power_noise_std_w'] == pytest.approx(noise, rel=0.06, abs=5.0), (aux, noise)


def test_corrected_measured_regen_matches_the_noise_free_sensor(
        reports: dict[tuple[float, float], dict[str, Any]]) -> None:
    clean = reports[(0.0, 0.0)]['measured_regenerated_kwh']
    clean_d = reports[(0.0, 0.0)]['measured_discharged_kwh']
    for noise in (1000.0, 2000.0):
        energy = reports[(0.0, noise)]
        raw, block = energy['measured_regenerated_kwh'], energy['measured_noise']
        # Zero aux at standstill: the raw split carries the rectified noise in both directions.
        assert raw / clean - 1.0 > 4e-3 * noise / 1000.0
        # Measured (seeds 41 and 42): raw +0.6 ... +1.9 %, corrected within 0.13 %.
        assert block['measured_regenerated_kwh'] == pytest.approx(clean, rel=2e-3)
        assert block['measured_discharged_kwh'] == pytest.approx(clean_d, rel=2.5e-3)
        # The same joules leave both directions: the net is unchanged.
        assert (energy['measured_discharged_kwh'] - block['measured_discharged_kwh']
                == pytest.approx(raw - block['measured_regenerated_kwh'], rel=1e-9))
        assert block['net_error_pct'] == energy['net_error_pct']
        measured = block['measured_regenerated_kwh']
        corrected = 100.0 * (energy['predicted_regenerated_kwh'] - measured) / measured
        assert block['regenerated_error_pct'] == pytest.approx(corrected, rel=1e-9)


def test_no_correction_when_the_aux_load_keeps_the_power_away_from_zero(
        reports: dict[tuple[float, float], dict[str, Any]]) -> None:
    # 8 kW at standstill, 1-2 kW of noise: the standstill samples never change sign.
    clean = reports[(8000.0, 0.0)]['measured_regenerated_kwh']
    for noise in (1000.0, 2000.0):
        block = reports[(8000.0, noise)]['measured_noise']
        assert block['rectified_kwh_each_direction'] < 2e-3 * clean
        assert block['measured_regenerated_kwh'] == pytest.approx(clean, rel=3e-3)


def test_without_standstill_the_block_says_why() -> None:
    t = np.arange(0.0, 120.0, 0.1)
    v = 8.0 + 0.5 * np.sin(t / 5.0)
    rng = np.random.default_rng(0)
    p = 20_000.0 + 1000.0 * rng.standard_normal(len(t))
    trip = bagio.TripData(velocity_t_s=t, velocity_mps=v, power_t_s=t + 0.01, power_w=p)
    energy = replay_report(trip, load_settings(PARAMS, overrides={'route_file': ''}))['energy']
    block = energy['measured_noise']
    assert block['power_noise_std_w'] is None and block['measured_regenerated_kwh'] is None
    assert 'standstill' in block['note'] and block['standstill_differences'] == 0
    assert block['net_error_pct'] == energy['net_error_pct']


def test_a_noise_free_power_at_standstill_is_said_so() -> None:
    t = np.arange(0.0, 200.0, 0.1)
    v = np.where((t > 50.0) & (t < 150.0), 8.0, 0.0)
    p = np.where(v > 0.0, 20_000.0, 3000.0)  # constant aux, no sensor noise
    trip = bagio.TripData(velocity_t_s=t, velocity_mps=v, power_t_s=t + 0.01, power_w=p)
    energy = replay_report(trip, load_settings(PARAMS, overrides={'route_file': ''}))['energy']
    block = energy['measured_noise']
    assert block['standstill_differences'] > 500
    assert block['power_noise_std_w'] is None and block['measured_regenerated_kwh'] is None
    assert block['note'].startswith('no noise seen')
