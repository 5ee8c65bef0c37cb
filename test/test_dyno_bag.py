"""fit_loss_map from a recorded dyno run (rosbag2): steady holds become points (SYNTHETIC)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from busenergy_ros import bagio
from busenergy_ros.core.loss_fit import DYNO_TOPICS, LossFitError, steady_state_points
from busenergy_ros.synth import calibration_data, plant
from busenergy_ros.tools import fit_loss_map

ROOT = Path(__file__).resolve().parents[1]
PARAMS = ROOT / 'config' / 'estimator.yaml'
T0 = 1_728_900_000_000_000_000


def _series(run: dict[str, tuple[np.ndarray, np.ndarray]]) -> dict:
    return {key: run[topic] for key, topic in DYNO_TOPICS.items()}


def test_steady_holds_recover_the_setpoints_and_losses() -> None:
    run = calibration_data.dyno_run()
    pts = steady_state_points(_series(run))
    n_setpoints = 19 * 2 * 7
    assert len(pts['motor_speed_rad_s']) >= 0.95 * n_setpoints
    # Each point sits on a setpoint: speed on the 20 rad/s grid, torque a fraction of the limit.
    w = pts['motor_speed_rad_s']
    assert np.max(np.abs(w - 20.0 * np.round(w / 20.0))) < 0.5
    frac = np.abs(pts['motor_torque_nm']) / plant.torque_limit_nm(20.0 * np.round(w / 20.0))
    fractions = np.array([0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6])
    assert np.max(np.min(np.abs(frac[:, None] - fractions[None, :]), axis=1)) < 0.01
    # The averaged loss is the plant's true loss within the averaged sensor noise.
    loss = pts['p_dc_w'] - pts['p_wheel_w']
    truth = plant.true_loss_w(pts['motor_speed_rad_s'], pts['motor_torque_nm'])
    assert np.sqrt(np.mean((loss - truth) ** 2)) < 500.0  # W, vs 250 kW rated


def test_no_steady_hold_is_an_error() -> None:
    t = np.arange(0.0, 30.0, 0.1)
    ramp = {'motor_speed_rad_s': (t, 10.0 * t), 'motor_torque_nm': (t, 40.0 * t),
            'p_dc_w': (t, 400.0 * t * t + 1000.0), 'p_wheel_w': (t, 400.0 * t * t)}
    with pytest.raises(LossFitError, match='no steady hold'):
        steady_state_points(ramp)


def test_cli_on_the_bundled_dyno_bag_matches_the_csv(tmp_path: Path) -> None:
    assert fit_loss_map.main([str(ROOT / 'bags' / 'dyno' / 'dyno_run'), '--params', str(PARAMS),
                              '--out', str(tmp_path / 'bag')]) == 0
    assert fit_loss_map.main([str(ROOT / 'bags' / 'dyno' / 'dyno_points.csv'), '--params',
                              str(PARAMS), '--out', str(tmp_path / 'csv')]) == 0
    from_bag = json.loads((tmp_path / 'bag' / 'loss_map.json').read_text())
    from_csv = json.loads((tmp_path / 'csv' / 'loss_map.json').read_text())
    assert from_bag['points'] >= 250
    for branch in ('drive', 'regen'):
        assert from_bag['max_efficiency'][branch] == pytest.approx(
            from_csv['max_efficiency'][branch], abs=0.005)
    w = np.linspace(30.0, 370.0, 12)
    t = 0.5 * plant.torque_limit_nm(w)
    from busenergy_ros.core.powertrain import LossMap
    lm = LossMap.from_csv(tmp_path / 'bag' / 'loss_map.csv')
    assert np.max(np.abs(lm.loss(w, t) - plant.true_loss_w(w, t))) < 0.02 * 250e3


def test_cli_bag_without_wheel_power(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    run = calibration_data.dyno_run()
    del run['/dyno/wheel_power']
    bag = tmp_path / 'partial'
    bagio.write_float64_topics(bag, T0, run)
    code = fit_loss_map.main([str(bag), '--params', str(PARAMS), '--out', str(tmp_path / 'o')])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and '/dyno/wheel_power' in err
    assert not (tmp_path / 'o').exists()
