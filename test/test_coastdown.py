"""Coastdown calibration: parameter recovery, CI coverage, bad input, the fit_coastdown tool.

Synthetic runs are simulated here, independently of the code under test (RK4 on the force
balance with a fine step), from known truth with realistic sensor noise.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from busenergy_ros.core.coastdown import (CoastdownError, CoastdownRun, coast_speed,
                                          fit_coastdown)
from busenergy_ros.core.params import load_params_file
from busenergy_ros.tools import fit_coastdown as tool

MASS_KG = 15000.0
FACTOR = 1.02
AREA_M2 = 8.2
G = 9.81
CONFIG = Path(__file__).resolve().parents[1] / 'config' / 'estimator.yaml'


def simulate(f_r: float, c_d: float, rho: float, grade: float, wind_mps: float,
             rng: np.random.Generator, v0: float = 21.0, v_end: float = 4.0,
             rate_hz: float = 10.0, noise_mps: float = 0.03,
             quantum_mps: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """RK4 integration of the coastdown force balance, sampled with noise and quantization."""
    m_eff = FACTOR * MASS_KG
    cos_a = 1.0 / math.sqrt(1.0 + grade * grade)
    sin_a = grade * cos_a

    def decel(v: float) -> float:
        air = v + wind_mps
        return -(f_r * MASS_KG * G * cos_a + MASS_KG * G * sin_a
                 + 0.5 * rho * c_d * AREA_M2 * air * abs(air)) / m_eff

    h = 0.01
    per_sample = int(round(1.0 / (rate_hz * h)))
    v = v0
    out = [v]
    k = 0
    while v > v_end:
        k1 = decel(v)
        k2 = decel(v + 0.5 * h * k1)
        k3 = decel(v + 0.5 * h * k2)
        k4 = decel(v + h * k3)
        v += h * (k1 + 2 * k2 + 2 * k3 + k4) / 6.0
        k += 1
        if k % per_sample == 0:
            out.append(v)
    speeds = np.asarray(out) + noise_mps * rng.standard_normal(len(out))
    if quantum_mps:
        speeds = np.round(speeds / quantum_mps) * quantum_mps
    return np.arange(len(out)) / rate_hz, speeds


def make_runs(rng: np.random.Generator, truth_fr: dict[str, float], c_d: float,
              runs_per_direction: int = 1, **kw: float) -> list[CoastdownRun]:
    runs = []
    for surface, f_r in truth_fr.items():
        grade = rng.uniform(-0.004, 0.004)
        wind = rng.uniform(-2.5, 2.5)
        for label, sign in (('east', 1.0), ('west', -1.0)):
            for k in range(runs_per_direction):
                rho = 1.2 + rng.uniform(-0.04, 0.04)
                t, v = simulate(f_r, c_d, rho, sign * grade, sign * wind, rng, **kw)
                runs.append(CoastdownRun(f'{surface}_{label}_{k}', surface, label, t, v, rho))
    return runs


def test_analytic_solution_matches_numerical_integration() -> None:
    rng = np.random.default_rng(0)
    for a, b, u0 in ((0.08, 3.5e-4, 22.0), (-0.02, 3.5e-4, 20.0), (0.0, 3.5e-4, 15.0),
                     (-0.02, 3.5e-4, 3.0)):
        t_end = 60.0
        h = 1e-3
        u = u0
        ts = np.arange(0.0, t_end + h / 2, h)
        ref = np.empty_like(ts)
        for i in range(ts.size):
            ref[i] = u
            f = lambda x, a=a, b=b: -(a + b * x * x)  # noqa: E731
            k1 = f(u)
            k2 = f(u + 0.5 * h * k1)
            k3 = f(u + 0.5 * h * k2)
            k4 = f(u + h * k3)
            u += h * (k1 + 2 * k2 + 2 * k3 + k4) / 6.0
        pick = rng.integers(0, ts.size, 50)
        np.testing.assert_allclose(coast_speed(ts[pick], u0, a, b), ref[pick], rtol=1e-7,
                                   atol=1e-9)


def test_recovers_truth_with_paired_grade_and_wind() -> None:
    rng = np.random.default_rng(11)
    truth = {'asphalt': 0.0070, 'cobbles': 0.0110}
    runs = make_runs(rng, truth, 0.62, runs_per_direction=2)
    res = fit_coastdown(runs, MASS_KG, FACTOR, AREA_M2, G)
    # Stated tolerance 5 %; with 8 runs of 0.03 m/s noise the fit lands far inside it.
    assert res.drag_coefficient.value == pytest.approx(0.62, rel=0.05)
    assert res.drag_coefficient.value == pytest.approx(0.62, rel=0.01)
    for s, f in truth.items():
        assert res.surfaces[s].value == pytest.approx(f, rel=0.05)
        assert res.surfaces[s].value == pytest.approx(f, rel=0.01)
        assert res.paired[s]
    assert res.rolling_resistance_pooled.value == pytest.approx(np.mean(list(truth.values())),
                                                                rel=0.01)
    assert max(res.run_rmse_mps) == pytest.approx(0.03, rel=0.15)


def test_unpaired_grade_is_what_pairing_cancels() -> None:
    """One way, a 0.3 % grade adds ~0.003 to the fitted f_r; pairing directions cancels it."""
    rng = np.random.default_rng(5)
    t1, v1 = simulate(0.008, 0.65, 1.22, 0.003, 0.0, rng)
    t2, v2 = simulate(0.008, 0.65, 1.22, -0.003, 0.0, rng)
    one_way = [CoastdownRun('a', 's', 'up', t1, v1, 1.22)]
    res1 = fit_coastdown(one_way, MASS_KG, FACTOR, AREA_M2, G)
    assert not res1.paired['s']
    assert res1.surfaces['s'].value == pytest.approx(0.008 + 0.003, rel=0.03)
    both = one_way + [CoastdownRun('b', 's', 'down', t2, v2, 1.22)]
    res2 = fit_coastdown(both, MASS_KG, FACTOR, AREA_M2, G)
    assert res2.surfaces['s'].value == pytest.approx(0.008, rel=0.02)
    assert res2.offsets['s']['up']['force_n'] == pytest.approx(0.003 * MASS_KG * G, rel=0.1)


def test_confidence_intervals_cover_truth_at_nominal_rate() -> None:
    """Over 40 noise seeds the 95 % CIs cover the truth ~95 % and match the seed spread."""
    truth = {'a': 0.0075, 'b': 0.0095}
    cd_true = 0.65
    clean = make_runs(np.random.default_rng(99), truth, cd_true, rate_hz=2.0, noise_mps=0.0,
                      quantum_mps=0.0, v0=20.0, v_end=5.0)
    hits = {'cd': 0, 'a': 0, 'b': 0}
    cd_vals, cd_se = [], []
    seeds = 40
    for seed in range(seeds):
        rng = np.random.default_rng(1000 + seed)
        runs = [CoastdownRun(r.name, r.surface, r.direction, r.t_s,
                             r.speed_mps + 0.05 * rng.standard_normal(r.t_s.size),
                             r.rho_kg_m3) for r in clean]
        res = fit_coastdown(runs, MASS_KG, FACTOR, AREA_M2, G)
        lo, hi = res.drag_coefficient.ci95
        hits['cd'] += lo <= cd_true <= hi
        for s, f in truth.items():
            lo, hi = res.surfaces[s].ci95
            hits[s] += lo <= f <= hi
        cd_vals.append(res.drag_coefficient.value)
        cd_se.append(res.drag_coefficient.std_err)
    # Binomial(40, 0.95): mean 38, sd 1.4; 34 is ~3 sd below.
    for name, n in hits.items():
        assert n >= 34, f'{name}: CI covered the truth in only {n}/{seeds} seeds'
    ratio = float(np.mean(cd_se)) / float(np.std(cd_vals, ddof=1))
    assert 0.7 < ratio < 1.4, f'std_err / empirical spread = {ratio:.2f}'


def _run(name: str, t: np.ndarray, v: np.ndarray) -> CoastdownRun:
    return CoastdownRun(name, 's', 'x', t, v, 1.2)


@pytest.mark.parametrize('case, match', [
    ('few', 'too few points'),
    ('flat', 'no speed range'),
    ('accel', 'accelerates'),
    ('nan', 'NaN'),
    ('time', 'not strictly increasing'),
    ('kmh', r'speed up to \d+\.\d m/s, above the 40 m/s a bus reaches \(logged in km/h\?'),
    ('absurd', r'above the 40 m/s a bus reaches; speed_mps must be in m/s'),
    # times in ms (found by hypothesis as times x 1e6: a singular fit that named no run)
    ('ms', r"r1: mean deceleration 0\.000\d+ m/s\^2 is not a coastdown's \(0\.01-3 m/s\^2\): "
           r't_s must be in seconds'),
    ('ks', r"r1: mean deceleration \d+ m/s\^2 is not a coastdown's"),
])
def test_bad_runs_are_refused_with_the_reason(case: str, match: str) -> None:
    rng = np.random.default_rng(3)
    t, v = simulate(0.008, 0.65, 1.2, 0.0, 0.0, rng)
    if case == 'few':
        t, v = t[:12], v[:12]
    elif case == 'flat':
        t, v = t[-300:], v[-300:]
        v = v - v.min() + 5.0
        keep = v < v.min() + 2.0
        t, v = t[keep], v[keep]
    elif case == 'accel':
        v = v.copy()
        v[200:260] += np.linspace(0.0, 1.5, 60)
        v[260:] += 1.5
    elif case == 'nan':
        v = v.copy()
        v[40] = np.nan
    elif case == 'time':
        t = t.copy()
        t[50] = t[49]
    elif case == 'kmh':  # the speed column in km/h: a coastdown from ~80 "m/s"
        v = v * 3.6
    elif case == 'absurd':  # no unit brings it below 40 m/s
        v = v * 100.0
    elif case == 'ms':
        t = t * 1000.0
    elif case == 'ks':  # times in kiloseconds: a "braking" of hundreds of m/s^2
        t = t / 1000.0
    with pytest.raises(CoastdownError, match=match):
        fit_coastdown([_run('r1', t, v)], MASS_KG, FACTOR, AREA_M2, G)


# ---- the tool ---------------------------------------------------------------------------

def _write_runs(folder: Path, runs: list[CoastdownRun], weather: bool = True) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    rows = ['file,surface,direction']
    for run in runs:
        name = f'{run.name}.csv'
        if weather:
            lines = ['t_s,speed_mps,temperature_c,pressure_pa,relative_humidity']
            lines += [f'{a:.2f},{b:.3f},12.0,101000.0,0.7'
                      for a, b in zip(run.t_s, run.speed_mps, strict=True)]
        else:
            lines = ['t_s,speed_mps'] + [f'{a:.2f},{b:.3f}'
                                         for a, b in zip(run.t_s, run.speed_mps, strict=True)]
        (folder / name).write_text('\n'.join(lines) + '\n')
        rows.append(f'{name},{run.surface},{run.direction}')
    path = folder / 'RUNS.csv'
    path.write_text('\n'.join(rows) + '\n')
    return path


def test_tool_writes_report_fragment_and_plot(tmp_path: Path) -> None:
    from busenergy_ros.core.atmosphere import air_density_scalar
    rho = air_density_scalar(12.0, 101000.0, 0.7)
    rng = np.random.default_rng(21)
    runs = []
    for surface, f_r in (('good', 0.007), ('bad', 0.010)):
        for label, sign in (('n', 1.0), ('s', -1.0)):
            t, v = simulate(f_r, 0.66, rho, sign * 0.002, sign * 1.5, rng)
            runs.append(CoastdownRun(f'{surface}_{label}', surface, label, t, v, rho))
    runs_csv = _write_runs(tmp_path / 'in', runs)
    out = tmp_path / 'out'
    rc = tool.main([str(runs_csv), '--params', str(CONFIG), '--out', str(out),
                    '--manufacturer-fr', '0.0085', '--merge-into', str(CONFIG)])
    assert rc == 0
    report = json.loads((out / 'coastdown.json').read_text())
    assert report['drag_coefficient']['value'] == pytest.approx(0.66, rel=0.02)
    lo, hi = report['drag_coefficient']['ci95']
    assert lo < report['drag_coefficient']['value'] < hi
    assert report['surfaces']['bad']['rolling_resistance_coefficient']['value'] == \
        pytest.approx(0.010, rel=0.02)
    assert report['surfaces']['good']['runs'] == 2
    assert report['surfaces']['good']['ratio_to_manufacturer']['value'] == \
        pytest.approx(0.007 / 0.0085, rel=0.02)
    assert {r['file'] for r in report['runs']} == {f'{r.name}.csv' for r in runs}
    assert all(r['weather_source'] == 'measured' for r in report['runs'])
    assert (out / 'coastdown.png').stat().st_size > 10000
    # The fragment is a ROS 2 parameters YAML with doubles written as floats.
    frag = yaml.safe_load((out / 'coastdown_params.yaml').read_text())
    vehicle = frag['estimator']['ros__parameters']['vehicle']
    assert set(vehicle) == {'drag_coefficient', 'rolling_resistance_coefficient'}
    assert all(isinstance(x, float) for x in vehicle.values())
    assert '#   good, ' in (out / 'coastdown_params.yaml').read_text()
    # The merged file loads and keeps pointing at the base's loss map and route.
    merged = load_params_file(out / 'params.yaml')
    assert merged['vehicle.drag_coefficient'] == vehicle['drag_coefficient']
    assert merged['vehicle.mass_kg'] == 15000.0
    assert merged.resolve('powertrain.loss_map_file').resolve() == \
        (CONFIG.parent / 'loss_map.csv').resolve()


def test_tool_bad_input_exits_2_and_writes_nothing(tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    rng = np.random.default_rng(8)
    t, v = simulate(0.008, 0.65, 1.2, 0.0, 0.0, rng)
    v = v.copy()
    v[100:150] += np.linspace(0.0, 2.0, 50)
    v[150:] += 2.0
    runs_csv = _write_runs(tmp_path / 'in', [_run('acc', t, v)], weather=False)
    out = tmp_path / 'out'
    rc = tool.main([str(runs_csv), '--params', str(CONFIG), '--out', str(out)])
    err = capsys.readouterr().err.strip()
    assert rc == 2
    assert err.startswith('fit_coastdown: acc.csv: the run accelerates')
    assert len(err.splitlines()) == 1
    assert not out.exists()
    # NaN in a CSV is named with its line and column.
    path = tmp_path / 'in' / 'acc.csv'
    lines = path.read_text().splitlines()
    lines[7] = lines[7].split(',')[0] + ',nan'
    path.write_text('\n'.join(lines) + '\n')
    assert tool.main([str(runs_csv), '--params', str(CONFIG), '--out', str(out)]) == 2
    err = capsys.readouterr().err
    assert 'line 8: column speed_mps' in err and 'NaN' in err
    assert not out.exists()
    # Bad RUNS.csv header.
    (tmp_path / 'bad.csv').write_text('file,surface\nx.csv,a\n')
    assert tool.main([str(tmp_path / 'bad.csv'), '--params', str(CONFIG), '--out',
                      str(out)]) == 2
    assert 'header must be file,surface,direction' in capsys.readouterr().err


def test_tool_names_the_runs_file_for_a_fault_of_the_whole_set(
        tmp_path: Path, capsys: pytest.CaptureFixture[str],
        monkeypatch: pytest.MonkeyPatch) -> None:
    """A fault of one run names the run (above); one of the whole set (a singular fit, too
    few points in all) names the runs file, so the line always says which input is wrong."""
    from busenergy_ros.core import coastdown
    rng = np.random.default_rng(9)
    t, v = simulate(0.008, 0.65, 1.2, 0.0, 0.0, rng)
    runs_csv = _write_runs(tmp_path / 'in', [_run('one', t, v)], weather=False)

    def singular(*args: object, **kwargs: object) -> None:
        raise coastdown.CoastdownError('the runs cannot separate rolling resistance, drag and '
                                       'the direction offsets (singular fit)')
    monkeypatch.setattr(coastdown, 'fit_coastdown', singular)
    out = tmp_path / 'out'
    assert tool.main([str(runs_csv), '--params', str(CONFIG), '--out', str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err == (f'fit_coastdown: {runs_csv}: the runs cannot separate rolling resistance, '
                   'drag and the direction offsets (singular fit)')
    assert not out.exists()
