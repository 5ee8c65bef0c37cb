"""The SYNTHETIC scenario suite of diagnose (busenergy_ros.synth.scenarios)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from busenergy_ros.core.params import load_params_file
from busenergy_ros.synth import scenarios as S
from busenergy_ros.synth.driver import generate_trip
from busenergy_ros.synth.plant import PlantConfig
from busenergy_ros.synth.route_gen import make_route

ROOT = Path(__file__).resolve().parents[1]


def test_suite_covers_every_kind() -> None:
    suite = S.SCENARIOS
    assert len(suite) >= 24
    assert len({s.name for s in suite}) == len(suite)
    named = {n for s in suite for n in s.expected}
    from busenergy_ros.core.diagnose import EFFECT_NAMES
    assert named >= set(EFFECT_NAMES) | {'none'}
    assert sum(s.expected == ('none',) for s in suite) >= 2
    assert {s.vehicle for s in suite} == {'12m', '18m'}
    assert {s.powertrain for s in suite} == {'loss_map', 'constant'}
    assert sum(len(s.expected) == 2 for s in suite) >= 4          # pairs
    assert any('aux_steps' in s.learn for s in suite)               # HVAC switching
    assert any('segment_loads_kg' in s.learn for s in suite)        # passengers per segment
    for s in suite:   # calibration error within +-1.5 %, seeded
        assert all(abs(e) <= 0.015 for e in S.calibration_errors(s).values())


def test_build_writes_a_labelled_synthetic_scenario(tmp_path: Path) -> None:
    base = dict(load_params_file(ROOT / 'config' / 'estimator.yaml').values)
    truth = S.build(S.by_name('aux_step_18m'), tmp_path, base)
    assert 'SYNTHETIC' in truth['note']
    assert json.loads((tmp_path / 'truth.json').read_text())['expected'] == ['aux_power']
    params = load_params_file(tmp_path / 'params.yaml')
    assert params['powertrain.max_motor_torque_nm'] == 3600.0          # two motors
    assert (tmp_path / 'A' / 'metadata.yaml').is_file() and (tmp_path / 'B').is_dir()
    assert 'SYNTHETIC' in (tmp_path / 'params.yaml').read_text()


def test_plant_aux_steps_and_segment_loads() -> None:
    route = make_route('short')
    trip, truth = generate_trip(route, PlantConfig.baseline(
        aux_steps=((100.0, 5000.0),), segment_loads_kg=(0.0, 2000.0)), seed=3)
    t, p = trip.power_t_s, trip.power_w
    still = np.interp(t, truth.t_s, truth.speed_mps) == 0.0
    before = np.median(p[still & (t < 95.0)])
    after = np.median(p[still & (t > 105.0)])
    assert after - before == pytest.approx(5000.0, abs=300.0)
    first_stop = route.stops[0][0]
    m = truth.mass_kg
    assert m[truth.s_m < first_stop - 10].max() == pytest.approx(15000.0)
    assert m[truth.s_m > first_stop + 10].min() == pytest.approx(17000.0, abs=5.0)
