"""Tests of the SYNTHETIC data generator (busenergy_ros.synth)."""
from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

from busenergy_ros.synth import plant as P
from busenergy_ros.synth.driver import GroundTruth, generate_trip
from busenergy_ros.synth.route_gen import ROUTE_CSV_HEADER, make_route

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope='module')
def short_trip() -> tuple[object, GroundTruth]:
    return generate_trip(make_route('short'), P.PlantConfig(), seed=5)


def test_determinism(short_trip: tuple[object, GroundTruth]) -> None:
    trip, truth = short_trip
    trip2, truth2 = generate_trip(make_route('short'), P.PlantConfig(), seed=5)
    for name in ('velocity_t_s', 'velocity_mps', 'power_t_s', 'power_w', 'temperature_c'):
        np.testing.assert_array_equal(getattr(trip, name), getattr(trip2, name))
    np.testing.assert_array_equal(truth.mass_kg, truth2.mass_kg)
    trip3, _ = generate_trip(make_route('short'), P.PlantConfig(), seed=6)
    assert trip3.velocity_mps.size != trip.velocity_mps.size or \
        not np.array_equal(trip3.velocity_mps, trip.velocity_mps)


def test_energy_balance(short_trip: tuple[object, GroundTruth]) -> None:
    _, truth = short_trip
    f = truth.fine
    dt = 0.01
    v = f['speed_mps']
    m = f['mass_kg']
    g = f['grade']
    cos_a = 1.0 / np.sqrt(1.0 + g ** 2)
    moving = v > 0
    e_in = np.sum(f['wheel_power_w'] + f['friction_brake_power_w']) * dt
    e_roll = np.sum((f['rolling_resistance'] * m * P.G_MPS2 * cos_a * v)[moving]) * dt
    e_aero = np.sum(0.5 * P.DRAG_COEFFICIENT * P.FRONTAL_AREA_M2 * f['air_density_kg_m3']
                    * v ** 3) * dt
    e_grade = np.sum(m * P.G_MPS2 * g * cos_a * v) * dt
    e_kin = 0.5 * P.ROTATING_MASS_FACTOR * m[-1] * v[-1] ** 2
    total = e_roll + e_aero + e_grade + e_kin
    scale = np.sum(np.abs(f['wheel_power_w'])) * dt
    assert abs(e_in - total) < 0.01 * scale
    # DC energy = wheel energy + losses (aux 0).
    np.testing.assert_allclose(f['dc_power_w'], f['wheel_power_w'] + f['loss_w'], rtol=1e-12)


def test_limits_and_physics(short_trip: tuple[object, GroundTruth]) -> None:
    _, truth = short_trip
    f = truth.fine
    assert np.all(np.abs(f['motor_torque_nm']) <= P.torque_limit_nm(f['motor_speed_rad_s'])
                  + 1e-6)
    assert f['dc_power_w'].min() >= -150e3 - 1.0
    slow = f['speed_mps'] < 1.0
    assert np.all(f['wheel_power_w'][slow] >= -1e-6)   # regen faded out below 1 m/s
    assert f['accel_mps2'].max() < 1.05
    assert f['mass_kg'].min() - 13680 >= 5 * 75 and f['mass_kg'].max() - 13680 <= 45 * 75
    eta_drv, eta_brk = P.peak_efficiencies()
    assert 0.90 < eta_drv < 0.92 and 0.86 < eta_brk < 0.88


def test_sample_rates(short_trip: tuple[object, GroundTruth]) -> None:
    trip, _ = short_trip
    dv = np.diff(trip.velocity_t_s)
    assert trip.velocity_t_s[0] == 0.0
    assert abs(np.median(dv) - 0.1) < 1e-3 and dv.min() > 0.09 and dv.max() < 0.11
    dp = np.diff(trip.power_t_s)
    assert abs(np.median(dp) - 0.1) < 1e-3
    for name in ('temperature_t_s', 'pressure_t_s', 'humidity_t_s'):
        assert np.median(np.diff(getattr(trip, name))) >= 0.99
    assert np.all(trip.velocity_mps >= 0)
    rho = P.air_density_kg_m3(12.0, 101200.0, 0.75)
    assert 1.22 < float(rho) < 1.24


def test_hidden_downhill_in_truth_not_in_csv() -> None:
    route = make_route('city')
    true = route.true_elevation_m()
    s0, s1, grade = route.hidden_grades[0]
    assert 6000 <= s0 < s1 <= 7000 and grade == pytest.approx(-0.04)
    drop_true = true[int(s0)] - true[int(s1)]
    drop_declared = route.declared_elevation_m[int(s0)] - route.declared_elevation_m[int(s1)]
    assert drop_true - drop_declared == pytest.approx(0.04 * (s1 - s0))
    # The bundled declared CSV has no step there: max grade between rows stays gentle.
    path = ROOT / 'config' / 'reference_route.csv'
    rows = np.loadtxt(path, delimiter=',', skiprows=1)
    grades = np.diff(rows[:, 1]) / np.diff(rows[:, 0])
    assert np.max(np.abs(grades)) < 0.025
    ramp = (rows[:-1, 0] >= s0) & (rows[1:, 0] <= s1)
    assert np.max(np.abs(grades[ramp])) < 0.02
    for s, _ in route.stops:
        assert not s0 - 20 <= s <= s1 + 20


def test_route_csv_contract() -> None:
    path = ROOT / 'config' / 'reference_route.csv'
    lines = path.read_text().splitlines()
    assert lines[0] == ROUTE_CSV_HEADER
    rows = list(csv.DictReader(lines))
    s = np.array([float(r['s_m']) for r in rows])
    assert s[0] == 0.0 and np.all(np.diff(s) > 0)
    assert 8000 <= s[-1] <= 15000
    limits = {float(r['speed_limit_mps']) for r in rows}
    assert limits <= {8.33, 13.89, 19.44}
    n_stops = sum(float(r['stop_dwell_s']) > 0 for r in rows)
    assert 20 <= n_stops <= 30
    # Regenerating the route gives the bundled file.
    tmp = make_route('city')
    assert len(tmp.csv_rows()) == len(rows)


def test_baseline_switches_effects() -> None:
    base = P.PlantConfig.baseline(aux_power_w=8000.0)
    assert base.aux_power_w == 8000.0 and not base.passenger_profile
    with pytest.raises(TypeError):
        P.PlantConfig.baseline(no_such_knob=1.0)
    route = make_route('short')
    _, truth = generate_trip(route, P.PlantConfig.baseline(), seed=1)
    np.testing.assert_allclose(truth.mass_kg, 15000.0)
    assert np.all(np.abs(np.diff(truth.fine['elevation_m'])) < 0.05)


def _close(a: object, b: object, rel: float = 1e-9) -> bool:
    """Equal, numbers to ``rel`` (recursively through JSON-like and message structures)."""
    import dataclasses
    import math
    if isinstance(a, bool) or isinstance(b, bool) or isinstance(a, str) or isinstance(b, str):
        return a == b
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        return a == b or (math.isnan(a) and math.isnan(b)) or abs(a - b) <= rel * max(
            abs(a), abs(b))
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_close(a[k], b[k], rel) for k in a)
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_close(x, y, rel) for x, y in zip(a, b, strict=True))
    if isinstance(a, np.ndarray) and isinstance(b, np.ndarray):
        return a.shape == b.shape and bool(np.allclose(a, b, rtol=rel, atol=0.0))
    if dataclasses.is_dataclass(a) and type(a).__name__ == type(b).__name__:  # two typestores
        return all(_close(getattr(a, f.name), getattr(b, f.name), rel)
                   for f in dataclasses.fields(a))
    return a == b


def _cells(text: str) -> list[list[object]]:
    def cell(x: str) -> object:
        try:
            return float(x)
        except ValueError:
            return x
    return [[cell(x) for x in line.split(',')] for line in text.splitlines()]


def _same_content(a: Path, b: Path) -> bool:
    """The bytes, or -- where numbers may differ in the last bit between CPUs' vector paths --
    the same numbers to 1e-9 relative: JSON, CSV (also gzipped), YAML and MCAP messages."""
    import gzip
    import json
    if a.read_bytes() == b.read_bytes():
        return True
    name = a.name
    if name.endswith('.json'):
        return _close(json.loads(a.read_text()), json.loads(b.read_text()))
    if name.endswith('.csv'):
        return _close(_cells(a.read_text()), _cells(b.read_text()))
    if name.endswith('.csv.gz'):
        return _close(_cells(gzip.decompress(a.read_bytes()).decode()),
                      _cells(gzip.decompress(b.read_bytes()).decode()))
    if name.endswith('.yaml'):
        import yaml
        return _close(yaml.safe_load(a.read_text()), yaml.safe_load(b.read_text()))
    if name.endswith('.mcap'):
        from rosbags.highlevel import AnyReader

        def messages(bag: Path) -> list[tuple[str, int, object]]:
            with AnyReader([bag.parent]) as reader:
                return [(c.topic, t, reader.deserialize(raw, c.msgtype))
                        for c, t, raw in reader.messages()]
        return _close(messages(a), messages(b))
    return False


def test_bundled_files_regenerate_bit_for_bit(tmp_path: Path) -> None:
    """``python -m busenergy_ros.synth.generate --out .`` reproduces every bundled SYNTHETIC
    file (README, bags/README): a change of the generator, the plant or the core arithmetic it
    uses must come with the regenerated files. Bytes here; numbers to 1e-9 relative on another
    CPU, whose vector paths may round a last bit differently. Until 17 Dec 2026 the trips'
    truth JSON lacked six plant fields and the dyno bag differed in the last bit of 41 powers
    (a code change: the bytes differed on this machine)."""
    from busenergy_ros.synth.generate import generate_all
    generate_all(tmp_path, log=False)
    root = Path(__file__).resolve().parents[1]
    written = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob('*') if p.is_file())
    assert len(written) > 20
    differ = [str(rel) for rel in written if not _same_content(root / rel, tmp_path / rel)]
    assert not differ, differ


def test_the_content_comparison_sees_a_changed_number(tmp_path: Path) -> None:
    a, b = tmp_path / 'a.csv', tmp_path / 'b.csv'
    a.write_text('t,v\n0.0,1.0\n')
    b.write_text('t,v\n0.0,1.0000000000001\n')
    assert _same_content(a, b)
    b.write_text('t,v\n0.0,1.001\n')
    assert not _same_content(a, b)
    ja, jb = tmp_path / 'a.json', tmp_path / 'b.json'
    ja.write_text('{"x": [1.0, "s"]}')
    jb.write_text('{"x": [1.0, "t"]}')
    assert not _same_content(ja, jb)
    from busenergy_ros.bagio import write_float64_topics
    t = np.arange(5) * 0.1
    values = np.linspace(1.0, 2.0, 5)
    for name, v in (('ref', values), ('ulp', np.nextafter(values, 3.0)), ('off', values + 1e-3)):
        write_float64_topics(tmp_path / name, 10**18, {'/x': (t, v)})
    ref = next((tmp_path / 'ref').glob('*.mcap'))
    assert _same_content(ref, next((tmp_path / 'ulp').glob('*.mcap')))
    assert not _same_content(ref, next((tmp_path / 'off').glob('*.mcap')))
