"""End to end: calibrate from the bundled SYNTHETIC coastdown and dyno data, replay the trip.

fit_coastdown -> fit_loss_map (both with ``--merge-into``, so the result is
``config/estimator.yaml`` with C_d, f_r and the loss map replaced) -> replay of
``bags/reference_trip``; the calibrated energy errors must be no worse than the hand-set ones.
The recovered values are also checked against the generator's ``truth.json``.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / 'config' / 'estimator.yaml'
COASTDOWN = ROOT / 'bags' / 'coastdown' / 'RUNS.csv'
DYNO = ROOT / 'bags' / 'dyno' / 'dyno_points.csv'
TRIP = ROOT / 'bags' / 'reference_trip'

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(not (COASTDOWN.exists() and DYNO.exists() and TRIP.exists()),
                       reason='bundled calibration data not generated'),
]


def _replay(params: Path, report: Path) -> dict[str, float]:
    from busenergy_ros.tools import replay
    assert replay.main([str(TRIP), '--params', str(params), '--report', str(report),
                        '--quiet']) == 0
    energy: dict[str, float] = json.loads(report.read_text())['energy']
    return energy


def test_calibration_from_bundled_data_is_no_worse_than_hand_set(tmp_path: Path) -> None:
    from busenergy_ros.core.params import load_params_file
    from busenergy_ros.tools import fit_coastdown, fit_loss_map

    cd_dir, lm_dir = tmp_path / 'coastdown', tmp_path / 'loss_map'
    assert fit_coastdown.main([str(COASTDOWN), '--params', str(CONFIG), '--out', str(cd_dir),
                               '--manufacturer-fr', '0.0085', '--merge-into',
                               str(CONFIG)]) == 0
    assert fit_loss_map.main([str(DYNO), '--params', str(CONFIG), '--out', str(lm_dir),
                              '--bag', str(TRIP), '--merge-into',
                              str(cd_dir / 'params.yaml')]) == 0
    calibrated = lm_dir / 'params.yaml'
    params = load_params_file(calibrated)
    cd_report = json.loads((cd_dir / 'coastdown.json').read_text())
    lm_report = json.loads((lm_dir / 'loss_map.json').read_text())
    assert params['vehicle.drag_coefficient'] == cd_report['drag_coefficient']['value']
    assert params['vehicle.rolling_resistance_coefficient'] == \
        cd_report['rolling_resistance_coefficient']['value']
    assert params.resolve('powertrain.loss_map_file').resolve() == lm_dir / 'loss_map.csv'

    # Recovered vs the generator's truth (SYNTHETIC): within 5 %.
    truth_cd = json.loads((COASTDOWN.parent / 'truth.json').read_text())
    assert cd_report['drag_coefficient']['value'] == pytest.approx(
        truth_cd['drag_coefficient'], rel=0.05)
    for surface, f_r in truth_cd['rolling_resistance_coefficient'].items():
        got = cd_report['surfaces'][surface]['rolling_resistance_coefficient']['value']
        assert got == pytest.approx(f_r, rel=0.05), surface
    # Loss map vs the truth on the measured region: within 2 % of rated power.
    truth_lm = json.loads((DYNO.parent / 'truth.json').read_text())
    from busenergy_ros.core.powertrain import LossMap
    lm = LossMap.from_csv(lm_dir / 'loss_map.csv')
    w = np.linspace(20.0, 380.0, 60)[:, None]
    lim = np.minimum(2500.0, 250e3 / w)
    t = np.linspace(-0.6, 0.6, 61)[None, :] * lim
    w, t = np.broadcast_arrays(w, t)
    coef = np.where(t >= 0, 1.0, 0.0)
    true = sum(
        (coef * truth_lm['drive'][k] + (1 - coef) * truth_lm['regen'][k]) * basis
        for k, basis in (('c0_w', 1.0), ('friction', w), ('iron', w ** 1.5),
                         ('copper', t ** 2), ('cross', w * np.abs(t))))
    rated = params['powertrain.max_motor_power_w']
    assert np.max(np.abs(lm.loss(w, t) - true)) < 0.02 * rated
    assert lm_report['max_efficiency']['drive'] == pytest.approx(
        truth_lm['peak_efficiency']['drive'], abs=0.01)
    assert lm_report['max_efficiency']['regen'] == pytest.approx(
        truth_lm['peak_efficiency']['regen'], abs=0.01)
    share = lm_report['extrapolated_share_of_trip_points']
    assert 0.0 < share < 0.5

    hand = _replay(CONFIG, tmp_path / 'hand.json')
    cal = _replay(calibrated, tmp_path / 'cal.json')
    for key in ('net_error_pct', 'discharged_error_pct'):
        assert abs(cal[key]) <= abs(hand[key]), (key, hand[key], cal[key])
    print(json.dumps({'hand_set': hand, 'calibrated': cal}))
