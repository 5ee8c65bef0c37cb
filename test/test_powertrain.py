"""Loss-map interpolation, extrapolation rule, and file errors."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from busenergy_ros.core.powertrain import LossMap, LossMapError


def bilinear_map(uniform: bool = True) -> LossMap:
    w = np.linspace(0.0, 400.0, 11) if uniform else np.array([0, 30, 80, 150, 260, 400.0])
    t = np.linspace(-2000.0, 2000.0, 9) if uniform else np.array([-2000, -500, 0, 700, 2000.0])
    ww, tt = np.meshgrid(w, t, indexing='ij')
    return LossMap(w, t, 500.0 + 3.0 * ww + 0.2 * tt + 0.001 * ww * tt + 1000.0)


def truth(w: np.ndarray, t: np.ndarray) -> np.ndarray:
    return 1500.0 + 3.0 * w + 0.2 * t + 0.001 * w * t


@pytest.mark.parametrize('uniform', [True, False])
def test_bilinear_reproduces_bilinear_function_inside(uniform: bool) -> None:
    lm = bilinear_map(uniform)
    rng = np.random.default_rng(3)
    w = rng.uniform(0, 400, 500)
    t = rng.uniform(-2000, 2000, 500)
    np.testing.assert_allclose(lm.loss(w, t), truth(w, t), rtol=1e-12)
    scal = [lm.loss_scalar(a, b) for a, b in zip(w.tolist(), t.tolist(), strict=True)]
    np.testing.assert_allclose(scal, lm.loss(w, t), rtol=1e-13)
    assert not lm.outside(w, t).any()


@pytest.mark.parametrize('uniform', [True, False])
def test_vector_and_scalar_paths_agree_exactly_everywhere(uniform: bool) -> None:
    """The two paths share their arithmetic: equal bit for bit inside, on cell edges and grid
    lines, outside (extrapolated) and at the corners; NaN gives NaN, never an index error."""
    lm = bilinear_map(uniform)
    rng = np.random.default_rng(5)
    w = np.concatenate((rng.uniform(-50, 600, 400), lm.speeds_rad_s, [0.0, 400.0, 650.0]))
    t = np.concatenate((rng.uniform(-3500, 3500, 400), np.resize(lm.torques_nm, 11 if uniform
                                                                 else 6), [-2000.0, 2000.0,
                                                                           -3000.0]))
    vec = lm.loss(w, t)
    scal = [lm.loss_scalar(a, b) for a, b in zip(w.tolist(), t.tolist(), strict=True)]
    np.testing.assert_array_equal(vec, scal)
    inside = ~lm.outside(w, t)
    np.testing.assert_allclose(vec[inside], truth(np.clip(w, 0, None), t)[inside], rtol=1e-12)
    # One NaN in a batch: its loss is NaN, the others are unchanged.
    w_nan, t_nan = w.copy(), t.copy()
    w_nan[3], t_nan[7] = np.nan, np.nan
    out = lm.loss(w_nan, t_nan)
    assert np.isnan(out[[3, 7]]).all()
    keep = np.ones(len(w), dtype=bool)
    keep[[3, 7]] = False
    np.testing.assert_array_equal(out[keep], vec[keep])


def test_extrapolation_rule_and_flag() -> None:
    lm = bilinear_map()
    edge = float(truth(np.array([200.0]), np.array([2000.0]))[0])
    # Beyond the top torque: edge loss x (T / T_edge)^2.
    assert lm.loss_scalar(200.0, 3000.0) == pytest.approx(edge * 1.5 ** 2)
    assert lm.loss(np.array([200.0]), np.array([3000.0]))[0] == pytest.approx(edge * 2.25)
    low = float(truth(np.array([200.0]), np.array([-2000.0]))[0])
    assert lm.loss_scalar(200.0, -2500.0) == pytest.approx(low * 1.25 ** 2)
    top = float(truth(np.array([400.0]), np.array([0.0]))[0])
    assert lm.loss_scalar(500.0, 0.0) == pytest.approx(top * 1.25)
    assert lm.outside([200.0, 500.0, 100.0], [3000.0, 0.0, 0.0]).tolist() == [True, True, False]


def test_csv_round_trip_and_errors(tmp_path: Path) -> None:
    lm = bilinear_map()
    path = tmp_path / 'map.csv'
    lm.to_csv(path)
    again = LossMap.from_csv(path)
    np.testing.assert_allclose(again.loss_w, lm.loss_w, rtol=1e-5)
    bad = tmp_path / 'bad.csv'
    bad.write_text('speed,torque,loss\n0,0,1\n')
    with pytest.raises(LossMapError, match='header must be'):
        LossMap.from_csv(bad)
    lines = path.read_text().splitlines()
    bad.write_text('\n'.join(lines[:-1]) + '\n')
    with pytest.raises(LossMapError, match='not a rectangular grid'):
        LossMap.from_csv(bad)
    bad.write_text(lines[0] + '\n0,-1,5\n0,1,5\n1,-1,-5\n1,1,5\n')
    with pytest.raises(LossMapError, match='loss_w -5 is outside the physical range'):
        LossMap.from_csv(bad)
    bad.write_text(lines[0] + '\n0,-1,5\n0,1,x\n')
    with pytest.raises(LossMapError, match='line 3'):
        LossMap.from_csv(bad)
    with pytest.raises(LossMapError, match='cannot read'):
        LossMap.from_csv(tmp_path / 'nope.csv')
