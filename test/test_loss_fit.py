"""Loss-map calibration: parameter recovery, measured region, bad input, the fit_loss_map tool.

Dynamometer points are generated here from a known loss function (not the package's synthetic
plant) with realistic noise: 0.5 % of |power| + 150 W (1 sigma) on P_DC and on P_wheel.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from busenergy_ros.core.loss_fit import (LossFitError, build_grid, efficiency, fit_loss,
                                         torque_limit_nm)
from busenergy_ros.core.powertrain import LossMap
from busenergy_ros.tools import fit_loss_map as tool

T_MAX = 2500.0
P_MAX = 250e3
TOP_SPEED = 40.0 * 6.2 / 0.48  # estimator.max_speed_mps through the bundled gear and wheel
CONFIG = Path(__file__).resolve().parents[1] / 'config' / 'estimator.yaml'


def true_loss(w: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Test truth: regen has no friction term, an iron exponent 2 and a conduction term."""
    w, t = np.broadcast_arrays(np.asarray(w, float), np.asarray(t, float))
    drive = 400.0 + 3.0 * w + 0.6 * w ** 1.5 + 0.011 * t ** 2 + 0.04 * w * np.abs(t)
    regen = 250.0 + 0.05 * w ** 2 + 0.014 * t ** 2 + 0.07 * w * np.abs(t) + 0.8 * np.abs(t)
    return np.where(t >= 0, drive, regen)


def dyno_points(rng: np.random.Generator, fractions: tuple[float, ...] = (
        0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6), speeds: np.ndarray | None = None,
        noise: bool = True) -> dict[str, np.ndarray]:
    rows = []
    for w in (np.arange(20.0, 381.0, 30.0) if speeds is None else speeds):
        lim = float(torque_limit_nm(w, T_MAX, P_MAX))
        for sign in (1.0, -1.0):
            for f in fractions:
                t = sign * f * lim
                p_wheel = w * t
                p_dc = p_wheel + float(true_loss(w, t))
                if noise:
                    p_dc += (0.005 * abs(p_dc) + 150.0) * rng.standard_normal()
                    p_wheel += (0.005 * abs(p_wheel) + 150.0) * rng.standard_normal()
                rows.append((w, t, p_dc, p_wheel))
    arr = np.asarray(rows)
    return {'motor_speed_rad_s': arr[:, 0], 'motor_torque_nm': arr[:, 1], 'p_dc_w': arr[:, 2],
            'p_wheel_w': arr[:, 3]}


def _fit(pts: dict[str, np.ndarray]) -> object:
    return fit_loss(pts['motor_speed_rad_s'], pts['motor_torque_nm'], pts['p_dc_w'],
                    pts['p_wheel_w'], T_MAX, P_MAX, max_speed_rad_s=TOP_SPEED)


def _eval_grid() -> tuple[np.ndarray, np.ndarray]:
    w = np.linspace(5.0, 400.0, 120)[:, None]
    t = np.linspace(-1.0, 1.0, 161)[None, :] * torque_limit_nm(w, T_MAX, P_MAX)
    return np.broadcast_arrays(w, t)


def test_recovers_loss_within_2pct_of_rated_power_on_measured_region() -> None:
    worst_measured, worst_full = [], []
    for seed in range(5):
        fit = _fit(dyno_points(np.random.default_rng(seed)))
        ww, tt = _eval_grid()
        err = np.abs(fit.loss(ww, tt) - true_loss(ww, tt))
        inside = fit.measured(ww, tt)
        assert 0.3 < inside.mean() < 0.8
        worst_measured.append(err[inside].max() / P_MAX)
        worst_full.append(err.max() / P_MAX)
    # Stated tolerance: 2 % of rated power on the measured region; measured ~0.3 %.
    assert max(worst_measured) < 0.02
    assert max(worst_measured) < 0.006
    # Extrapolated up to the full torque-limit curve: the physical terms keep it within 2 %.
    assert max(worst_full) < 0.02


def test_rmse_matches_the_injected_noise() -> None:
    pts = dyno_points(np.random.default_rng(3))
    fit = _fit(pts)
    loss = pts['p_dc_w'] - pts['p_wheel_w']
    p = np.abs(pts['p_wheel_w'])
    sd = np.sqrt((0.005 * (p + loss) + 150.0) ** 2 + (0.005 * p + 150.0) ** 2)
    drive = pts['motor_torque_nm'] >= 0
    for name, mask in (('drive', drive), ('regen', ~drive)):
        expected = float(np.sqrt(np.mean(sd[mask] ** 2)))
        assert fit.rmse_w[name] == pytest.approx(expected, rel=0.25)
        assert fit.cv_table[name][0]['cv_rmse_w'] >= fit.rmse_w[name]


def test_cv_drops_terms_the_truth_does_not_have() -> None:
    """Low-noise points of a loss with no cross, friction or |T| term: CV leaves them out."""
    rng = np.random.default_rng(4)
    w = np.repeat(np.linspace(20.0, 380.0, 13), 14)
    t = np.tile(np.r_[np.linspace(100.0, 1000.0, 7), -np.linspace(100.0, 1000.0, 7)], 13)
    t = np.minimum(np.abs(t), 0.6 * torque_limit_nm(w, T_MAX, P_MAX)) * np.sign(t)
    loss = 300.0 + 0.04 * w ** 2 + 0.012 * t ** 2
    p_wheel = w * t
    p_dc = p_wheel + loss + 5.0 * rng.standard_normal(w.size)
    fit = fit_loss(w, t, p_dc, p_wheel, T_MAX, P_MAX)
    for model in (fit.drive, fit.regen):
        assert 'iron' in model.terms and model.iron_exponent == 2.0
        coef = dict(zip(model.terms, model.coef, strict=True))
        assert coef['copper'] == pytest.approx(0.012, rel=0.01)
        assert coef['iron'] == pytest.approx(0.04, rel=0.02)
        assert coef.get('cross', 0.0) < 1e-3


def test_grid_is_a_valid_loss_map_with_flags() -> None:
    fit = _fit(dyno_points(np.random.default_rng(1)))
    grid = build_grid(fit, 420.0, T_MAX, P_MAX)
    lm = grid.loss_map
    assert 0.0 in lm.torques_nm and lm.speeds_rad_s[0] == 0.0
    assert lm.torques_nm[0] == -T_MAX and lm.torques_nm[-1] == T_MAX
    assert np.all(lm.loss_w >= 0.0)
    # Measured region: 5..60 % of the torque limit, 20..380 rad/s.
    ww, tt = np.meshgrid(lm.speeds_rad_s, lm.torques_nm, indexing='ij')
    lim = torque_limit_nm(ww, T_MAX, P_MAX)
    clearly_in = (ww > 40) & (ww < 360) & (np.abs(tt) > 0.1 * lim) & (np.abs(tt) < 0.55 * lim)
    clearly_out = (ww < 15) | (np.abs(tt) > 0.65 * lim) | (np.abs(tt) < 0.04 * lim)
    assert not grid.extrapolated[clearly_in].any()
    assert grid.extrapolated[clearly_out].all()
    assert grid.beyond_torque_limit[(ww > 120) & (np.abs(tt) > 2400)].all()
    assert 0.2 < grid.extrapolated_share_of_feasible_cells < 0.8
    # The loss map interpolates the fit between nodes (bilinear; close to the smooth fit).
    w_q, t_q = np.array([150.0, 250.0]), np.array([600.0, -400.0])
    assert lm.loss(w_q, t_q) == pytest.approx(fit.loss(w_q, t_q), rel=0.03)


def test_efficiency_follows_paper_eq_8() -> None:
    eta = efficiency(np.array([100.0, 100.0, 100.0]), np.array([1000.0, -1000.0, 0.0]),
                     np.array([10e3, 10e3, 500.0]))
    assert eta[0] == pytest.approx(100e3 / 110e3)
    assert eta[1] == pytest.approx(90e3 / 100e3)
    assert np.isnan(eta[2])


@pytest.mark.parametrize('case, match', [
    ('swap_speed_torque', 'negative motor speed.*columns look swapped'),
    ('swap_drive_only', 'above the top motor speed.*columns look swapped'),
    ('over_limit', 'beyond the torque-limit curve.*columns look swapped'),
    ('swap_powers', 'columns look swapped'),
    ('negative_loss', 'negative loss.*columns look swapped'),
    ('wheel_kw', 'differs from motor_speed\\*torque.*columns look swapped'),
    ('few', 'too few points'),
    ('one_speed', 'no speed range'),
    ('nan', 'p_dc_w is NaN'),
])
def test_bad_points_are_refused(case: str, match: str) -> None:
    pts = dyno_points(np.random.default_rng(2))
    w, t = pts['motor_speed_rad_s'].copy(), pts['motor_torque_nm'].copy()
    p_dc, p_wh = pts['p_dc_w'].copy(), pts['p_wheel_w'].copy()
    if case == 'swap_speed_torque':
        w, t = t, w
    elif case == 'swap_drive_only':
        keep = t > 0
        w, t, p_dc, p_wh = t[keep], w[keep], p_dc[keep], p_wh[keep]
    elif case == 'over_limit':
        t = t * 2.0
        p_wh, p_dc = p_wh * 2.0, p_dc * 2.0
    elif case == 'swap_powers':
        p_dc, p_wh = p_wh, p_dc
    elif case == 'negative_loss':
        p_dc = p_wh - (p_dc - p_wh)
    elif case == 'wheel_kw':
        p_wh = p_wh / 1000.0
    elif case == 'few':
        keep = (t < 0) | (np.arange(t.size) < 8)
        w, t, p_dc, p_wh = w[keep], t[keep], p_dc[keep], p_wh[keep]
    elif case == 'one_speed':
        keep = np.isin(w, (20.0, 50.0)) | (t > 0)
        w, t, p_dc, p_wh = w[keep], t[keep], p_dc[keep], p_wh[keep]
    elif case == 'nan':
        p_dc[5] = np.nan
    with pytest.raises(LossFitError, match=match):
        fit_loss(w, t, p_dc, p_wh, T_MAX, P_MAX, max_speed_rad_s=TOP_SPEED)


# ---- the tool ---------------------------------------------------------------------------

def _write(path: Path, pts: dict[str, np.ndarray], order: tuple[str, ...] = tool.POINTS_HEADER
           ) -> Path:
    lines = [','.join(order)]
    for row in zip(*(pts[c] for c in order), strict=True):
        lines.append(','.join(f'{x:.3f}' for x in row))
    path.write_text('\n'.join(lines) + '\n')
    return path


def _cruise_bag(path: Path, speed_mps: float) -> Path:
    from busenergy_ros.bagio import TripData, write_trip_bag
    t = np.arange(0.0, 60.0, 0.1)
    v = np.full(t.size, speed_mps)
    write_trip_bag(path, TripData(velocity_t_s=t, velocity_mps=v), t0_ns=1_700_000_000 * 10**9)
    return path


def _flat_params(tmp_path: Path) -> Path:
    """The bundled parameters without a route (a flat road for the cruise bag)."""
    from busenergy_ros.core.params import load_params_file, params_to_yaml
    values = dict(load_params_file(CONFIG).values)
    values['route_file'] = ''
    values['powertrain.loss_map_file'] = str(CONFIG.parent / 'loss_map.csv')
    path = tmp_path / 'flat.yaml'
    path.write_text(params_to_yaml(values))
    return path


def test_tool_writes_map_report_plot_and_trip_share(tmp_path: Path) -> None:
    pts = dyno_points(np.random.default_rng(6), fractions=(0.02, 0.1, 0.3, 0.5))
    points_csv = _write(tmp_path / 'dyno.csv', pts)
    bag = _cruise_bag(tmp_path / 'cruise', 10.0)
    out = tmp_path / 'out'
    flat = _flat_params(tmp_path)
    rc = tool.main([str(points_csv), '--params', str(flat), '--out', str(out), '--bag',
                    str(bag), '--merge-into', str(CONFIG)])
    assert rc == 0
    report = json.loads((out / 'loss_map.json').read_text())
    assert report['points'] == pts['p_dc_w'].size
    assert set(report['rmse_loss_w']) == {'drive', 'regen'}
    assert report['rmse_loss_w']['drive'] < 1500.0
    assert 0.85 < report['max_efficiency']['drive'] < 0.97
    assert 0.75 < report['max_efficiency']['regen'] < report['max_efficiency']['drive']
    # Cruising at 10 m/s (about 130 rad/s, 125 N m) is inside the measured region.
    assert report['extrapolated_share_of_trip_points'] == 0.0
    assert report['trip']['points'] == 600
    lm = LossMap.from_csv(out / 'loss_map.csv')
    assert lm.loss_w.shape == (43, 41)
    assert (out / 'efficiency_map.png').stat().st_size > 20000
    from busenergy_ros.core.params import load_params_file
    merged = load_params_file(out / 'params.yaml')
    assert merged.resolve('powertrain.loss_map_file').resolve() == (out / 'loss_map.csv')
    # Dyno points only from 30 % of the torque limit up: the cruise is all extrapolated.
    pts2 = dyno_points(np.random.default_rng(6), fractions=(0.3, 0.4, 0.5))
    out2 = tmp_path / 'out2'
    assert tool.main([str(_write(tmp_path / 'd2.csv', pts2)), '--params', str(flat),
                      '--out', str(out2), '--bag', str(bag)]) == 0
    assert json.loads((out2 / 'loss_map.json').read_text())[
        'extrapolated_share_of_trip_points'] > 0.9


def test_tool_bad_input_exits_2_and_writes_nothing(tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    pts = dyno_points(np.random.default_rng(7))
    swapped = dict(pts)
    swapped['motor_speed_rad_s'], swapped['motor_torque_nm'] = (pts['motor_torque_nm'],
                                                                pts['motor_speed_rad_s'])
    out = tmp_path / 'out'
    rc = tool.main([str(_write(tmp_path / 'sw.csv', swapped)), '--params', str(CONFIG),
                    '--out', str(out)])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1
    # A negative motor speed is outside the physical range of the column: refused at reading.
    assert err.startswith('fit_loss_map: ') and 'motor_speed_rad_s -' in err
    assert 'outside the physical range' in err and 'line ' in err
    assert not out.exists()
    text = _write(tmp_path / 'nan.csv', pts).read_text().splitlines()
    text[4] = 'nan,' + text[4].split(',', 1)[1]
    (tmp_path / 'nan.csv').write_text('\n'.join(text) + '\n')
    assert tool.main([str(tmp_path / 'nan.csv'), '--params', str(CONFIG), '--out',
                      str(out)]) == 2
    assert 'line 5: column motor_speed_rad_s' in capsys.readouterr().err
    (tmp_path / 'hdr.csv').write_text('speed,torque,p_dc_w,p_wheel_w\n1,2,3,4\n')
    assert tool.main([str(tmp_path / 'hdr.csv'), '--params', str(CONFIG), '--out',
                      str(out)]) == 2
    assert "missing column 'motor_speed_rad_s'" in capsys.readouterr().err
    assert not out.exists()
    # A set too small to fit names the file (hypothesis found it said only "too few points").
    few = {k: v[:1] for k, v in pts.items()}
    assert tool.main([str(_write(tmp_path / 'one.csv', few)), '--params', str(CONFIG),
                      '--out', str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f'fit_loss_map: {tmp_path / "one.csv"}: too few points'), err
    assert not out.exists()
