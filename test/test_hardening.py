"""Issue 9: bad input gives one line and exit 2, and no output ever destroys data.

Each test names the defect it pins (the numbers are those of the issue). Small generated
trips keep the file fast; the bundled SYNTHETIC reference trip is used only where the issue's
case needs a real bag to protect.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from busenergy_ros import bagio, tempfiles
from busenergy_ros.core.params import ParamError, load_params_file, load_ros_yaml, rcl_scalar
from busenergy_ros.tools import fit_coastdown, fit_loss_map, replay
from busenergy_ros.tools.common import WRITTEN_BY_KEY, Outputs, ToolError

ROOT = Path(__file__).resolve().parents[1]
PARAMS = ROOT / 'config' / 'estimator.yaml'
REFERENCE = ROOT / 'bags' / 'reference_trip'
T0 = 1_728_977_400_000_000_000


def small_trip(n: int = 400, power: bool = True, n_power: int | None = None) -> bagio.TripData:
    """A 10 Hz trip: accelerate, cruise, brake (speed [m/s], power [W] from a crude model)."""
    t = np.arange(n) * 0.1
    v = np.clip(np.minimum(t * 1.0, (t[-1] - t) * 1.2), 0.0, 12.0)
    p = 15000.0 * v + 3000.0 * np.gradient(v, t) * v
    trip = bagio.TripData(velocity_t_s=t, velocity_mps=v)
    if power:
        k = n if n_power is None else n_power
        trip.power_t_s, trip.power_w = t[:k].copy(), p[:k].copy()
    return trip


def write_bag(path: Path, trip: bagio.TripData) -> Path:
    bagio.write_trip_bag(path, trip, t0_ns=T0)
    return path


def files_under(folder: Path) -> set[str]:
    return {str(p.relative_to(folder)) for p in folder.rglob('*')}


def one_line(capsys: pytest.CaptureFixture[str]) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


def params_file(folder: Path, extra: str = '') -> Path:
    """A complete parameters file with constant efficiencies and no route."""
    path = folder / 'p.yaml'
    path.write_text('estimator:\n  ros__parameters:\n'
                    '    vehicle: {mass_kg: 15000.0, frontal_area_m2: 8.0, '
                    'drag_coefficient: 0.7, rolling_resistance_coefficient: 0.008, '
                    'wheel_radius_m: 0.5, gear_ratio: 10.0}\n' + extra, encoding='utf-8')
    return path


# ---- defect 1: files that are not UTF-8 -----------------------------------------------------

@pytest.mark.parametrize('content', [b'estimator:\n  ros__parameters: {a: \xe9}\n',
                                     b'\x00\x01\x02\xff\xfe' * 50])
def test_non_utf8_params_file_is_one_line(tmp_path: Path, content: bytes,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / 'bad.yaml'
    bad.write_bytes(content)
    bag = write_bag(tmp_path / 'bag', small_trip())
    code = replay.main([str(bag), '--params', str(bad), '--report', str(tmp_path / 'r.json')])
    assert code == 2
    assert str(bad) in one_line(capsys)
    assert not (tmp_path / 'r.json').exists()


@pytest.mark.parametrize('which', ['route', 'loss_map'])
@pytest.mark.parametrize('content', [b's_m,elevation_m\n0,\xe9\n', b'\x00\xff\x00' * 40])
def test_non_utf8_route_and_loss_map(tmp_path: Path, which: str, content: bytes,
                                     capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / 'bad.csv'
    bad.write_bytes(content)
    key = 'route_file' if which == 'route' else 'powertrain.loss_map_file'
    params = params_file(tmp_path, f'    {key}: bad.csv\n')
    bag = write_bag(tmp_path / 'bag', small_trip())
    code = replay.main([str(bag), '--params', str(params), '--report', str(tmp_path / 'r.json')])
    assert code == 2
    assert 'bad.csv' in one_line(capsys)


def test_non_utf8_runs_and_dyno_csv(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / 'RUNS.csv'
    bad.write_bytes(b'file,surface,direction\n\xff\xfe,a,b\n')
    assert fit_coastdown.main([str(bad), '--params', str(PARAMS), '--out',
                               str(tmp_path / 'o')]) == 2
    assert 'RUNS.csv' in one_line(capsys)
    dyno = tmp_path / 'dyno.csv'
    dyno.write_bytes(b'\x89PNG\r\n\x1a\n\x00\x00')
    assert fit_loss_map.main([str(dyno), '--params', str(PARAMS), '--out',
                              str(tmp_path / 'o')]) == 2
    assert 'dyno.csv' in one_line(capsys)
    assert not (tmp_path / 'o').exists()


# ---- defect 2: one usable dc_power sample ---------------------------------------------------

def test_one_power_sample_is_not_an_index_error(tmp_path: Path) -> None:
    bag = write_bag(tmp_path / 'bag', small_trip(n_power=1))
    assert replay.main([str(bag), '--params', str(params_file(tmp_path)), '--report',
                        str(tmp_path / 'r.json'), '--quiet']) == 0
    report = json.loads((tmp_path / 'r.json').read_text())
    assert report['samples'] == 400


# ---- defects 3 and 4: physical bounds of every CSV column -----------------------------------

@pytest.mark.parametrize('row', ['1e12,0,10,0', '1e9,0,10,0', '100,1e6,10,0', '100,0,1e4,0',
                                 '100,0,10,1e9', '100,0,10,-1'])
def test_route_values_outside_physical_bounds(tmp_path: Path, row: str,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / 'route.csv').write_text(
        f's_m,elevation_m,speed_limit_mps,stop_dwell_s\n0,0,10,0\n{row}\n')
    params = params_file(tmp_path, '    route_file: route.csv\n')
    bag = write_bag(tmp_path / 'bag', small_trip())
    started = time.monotonic()
    code = replay.main([str(bag), '--params', str(params), '--report', str(tmp_path / 'r.json')])
    assert code == 2
    assert time.monotonic() - started < 5.0  # refused, not allocated
    line = one_line(capsys)
    assert 'route.csv: line 3' in line and 'physical range' in line


def test_loss_map_with_an_absurd_loss_is_refused(tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    rows = ['motor_speed_rad_s,motor_torque_nm,loss_w']
    for w in (0.0, 100.0, 200.0):
        for t in (-500.0, 0.0, 500.0):
            rows.append(f'{w},{t},{1e300 if (w, t) == (100.0, 500.0) else 1000.0}')
    (tmp_path / 'map.csv').write_text('\n'.join(rows) + '\n')
    params = params_file(tmp_path, '    powertrain: {loss_map_file: map.csv}\n')
    bag = write_bag(tmp_path / 'bag', small_trip())
    assert replay.main([str(bag), '--params', str(params), '--report',
                        str(tmp_path / 'r.json')]) == 2
    line = one_line(capsys)
    assert 'map.csv: line' in line and 'loss_w' in line
    assert not (tmp_path / 'r.json').exists()


def test_coastdown_csv_with_absurd_weather_is_one_line(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Defect 6: no numpy RuntimeWarnings before the line."""
    t = np.arange(0, 60, 0.5)
    rows = ['t_s,speed_mps,temperature_c,pressure_pa,relative_humidity']
    rows += [f'{x},{max(20 - 0.3 * x, 0.5)},1e30,101325,0.5' for x in t]
    (tmp_path / 'run.csv').write_text('\n'.join(rows) + '\n')
    (tmp_path / 'RUNS.csv').write_text('file,surface,direction\nrun.csv,a,n\nrun.csv,a,s\n')
    code = fit_coastdown.main([str(tmp_path / 'RUNS.csv'), '--params', str(PARAMS), '--out',
                               str(tmp_path / 'o')])
    assert code == 2
    assert 'temperature_c' in one_line(capsys)


# ---- defect 5 and data loss: outputs appear together, never over foreign data ---------------

def test_report_onto_a_directory_writes_no_other_output(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bag = write_bag(tmp_path / 'bag', small_trip())
    (tmp_path / 'taken').mkdir()
    before = files_under(tmp_path)
    code = replay.main([str(bag), '--params', str(params_file(tmp_path)), '--report',
                        str(tmp_path / 'taken'), '--plot', str(tmp_path / 'r.png'),
                        '--output-bag', str(tmp_path / 'pred')])
    assert code == 2
    line = one_line(capsys)
    assert str(tmp_path / 'taken') in line and '.tmp' not in line
    assert files_under(tmp_path) == before | {'p.yaml'}


@pytest.mark.parametrize('target', ['input', 'file', 'foreign_dir'])
def test_output_bag_never_replaces_foreign_data(tmp_path: Path, target: str,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    bag = write_bag(tmp_path / 'bag', small_trip())
    other = tmp_path / 'other'
    if target == 'file':
        other.write_text('precious')
    elif target == 'foreign_dir':
        write_bag(other, small_trip(100))
    dest = bag if target == 'input' else other
    before = {p: p.read_bytes() for p in tmp_path.rglob('*') if p.is_file()}
    code = replay.main([str(bag), '--params', str(params_file(tmp_path)), '--report',
                        str(tmp_path / 'r.json'), '--output-bag', str(dest)])
    assert code == 2
    assert str(dest) in one_line(capsys)
    after = {p: p.read_bytes() for p in tmp_path.rglob('*') if p.is_file()}
    assert after == {**before, tmp_path / 'p.yaml': (tmp_path / 'p.yaml').read_bytes()}


def test_output_bag_replaces_its_own_earlier_output(tmp_path: Path) -> None:
    bag = write_bag(tmp_path / 'bag', small_trip())
    args = [str(bag), '--params', str(params_file(tmp_path)), '--report',
            str(tmp_path / 'r.json'), '--plot', str(tmp_path / 'r.png'), '--output-bag',
            str(tmp_path / 'pred'), '--quiet']
    assert replay.main(args) == 0
    assert bagio._custom_data(tmp_path / 'pred')[WRITTEN_BY_KEY] == 'replay'
    assert replay.main(args) == 0  # a re-run replaces what the tool wrote itself
    assert not [p for p in tmp_path.iterdir() if p.name.startswith('.')]


def test_report_and_plot_on_one_path_is_refused(tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    bag = write_bag(tmp_path / 'bag', small_trip())
    code = replay.main([str(bag), '--params', str(params_file(tmp_path)), '--report',
                        str(tmp_path / 'x'), '--plot', str(tmp_path / 'x')])
    assert code == 2
    assert 'two outputs' in one_line(capsys)
    assert not (tmp_path / 'x').exists()


def test_report_onto_an_input_or_foreign_file_is_refused(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bag = write_bag(tmp_path / 'bag', small_trip())
    params = params_file(tmp_path)
    notes = tmp_path / 'notes.txt'
    notes.write_text('not a report')
    for target in (params, bag / 'metadata.yaml', notes):
        content = target.read_bytes()
        assert replay.main([str(bag), '--params', str(params), '--report', str(target)]) == 2
        assert str(target) in one_line(capsys)
        assert target.read_bytes() == content


def test_outputs_rules_directly(tmp_path: Path) -> None:
    """The helper the tools share: nothing appears on error, everything on success."""
    (tmp_path / 'in.csv').write_text('a\n')
    with pytest.raises(ToolError, match='input'), Outputs('t', [tmp_path / 'in.csv']) as out:
        out.file(tmp_path / 'in.csv', 'csv')
    with pytest.raises(RuntimeError), Outputs('t') as out:
        out.file(tmp_path / 'deep' / 'a.json', 'json')
        out.write_json(tmp_path / 'deep' / 'a.json', {'x': 1})
        raise RuntimeError('the run failed')
    assert files_under(tmp_path) == {'in.csv'}  # no folder made either
    with Outputs('t') as out:
        out.file(tmp_path / 'deep' / 'a.json', 'json')
        out.file(tmp_path / 'deep' / 'b.png', 'png').write_bytes(b'\x89PNG\r\n\x1a\n')
        out.write_json(tmp_path / 'deep' / 'a.json', {'x': 1})
        assert not (tmp_path / 'deep').exists()
    assert files_under(tmp_path) == {'in.csv', 'deep', 'deep/a.json', 'deep/b.png'}
    with pytest.raises(ToolError, match='not a finite number'), Outputs('t') as out:
        out.file(tmp_path / 'deep' / 'a.json', 'json')
        out.write_json(tmp_path / 'deep' / 'a.json', {'energy': {'x': float('inf')}})
    assert json.loads((tmp_path / 'deep' / 'a.json').read_text()) == {'x': 1}


def test_stale_temporaries_of_dead_processes_are_removed(tmp_path: Path) -> None:
    dead = subprocess.Popen([sys.executable, '-c', 'pass'])
    dead.wait()
    stale = tmp_path / f'.r.json.{tempfiles.TAG}-{dead.pid}-abcd1234.tmp.json'
    stale.write_text('{')
    stale_dir = tmp_path / f'.pred.{tempfiles.TAG}-{dead.pid}-abcd1234.tmp'
    (stale_dir / 'bag').mkdir(parents=True)
    alive = tmp_path / f'.r.json.{tempfiles.TAG}-{os.getpid()}-abcd1234.tmp.json'
    alive.write_text('{')
    bag = write_bag(tmp_path / 'bag', small_trip())
    assert replay.main([str(bag), '--params', str(params_file(tmp_path)), '--report',
                        str(tmp_path / 'r.json'), '--output-bag', str(tmp_path / 'pred'),
                        '--quiet']) == 0
    assert not stale.exists() and not stale_dir.exists()
    assert alive.exists()  # a running process's temporary is left alone


# ---- defects 7 and 8: the parameters file means the same to rcl and to the tools -----------

@pytest.mark.parametrize('text,value', [('1.0e6', 1.0e6), ('1e6', 1.0e6), ('1.0E+6', 1.0e6),
                                        ('12000', 12000), ('12000.0', 12000.0), ('0x10', 16),
                                        ('010', 8), ('yes', True), ('Off', False),
                                        ('.inf', float('inf')), ('1e999', '1e999'),
                                        ('abc', 'abc'), ('~', '~')])
def test_yaml_scalars_are_typed_as_rcl_types_them(text: str, value: object) -> None:
    assert rcl_scalar(text) == value and type(rcl_scalar(text)) is type(value)
    assert load_ros_yaml(f'a: {text}\n"b": "{text}"\n') == {'a': value, 'b': text}


def test_exponent_float_without_sign_is_a_double_for_the_tools(tmp_path: Path) -> None:
    params = params_file(tmp_path, '    estimator: {max_abs_power_w: 1.0e6}\n')
    assert load_params_file(params)['estimator.max_abs_power_w'] == 1.0e6
    bag = write_bag(tmp_path / 'bag', small_trip())
    assert replay.main([str(bag), '--params', str(params), '--report', str(tmp_path / 'r.json'),
                        '--quiet']) == 0


def test_empty_value_is_named(tmp_path: Path) -> None:
    params = params_file(tmp_path, '    estimator: {max_abs_power_w: }\n')
    with pytest.raises(ParamError, match='estimator.max_abs_power_w'):
        load_params_file(params)


@pytest.mark.parametrize('content', [None, b'estimator: [unclosed\n', b'\xff\xfe\x00'])
def test_estimator_refuses_a_bad_params_file_in_one_line(tmp_path: Path,
                                                          content: bytes | None) -> None:
    path = tmp_path / 'p.yaml'
    if content is not None:
        path.write_bytes(content)
    env = {**os.environ, 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST'}
    proc = subprocess.run([sys.executable, '-m', 'busenergy_ros', 'estimator', '--ros-args',
                           '--params-file', str(path)], capture_output=True, text=True,
                          timeout=60, env=env, cwd=ROOT)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and str(path) in lines[0], proc.stderr


# ---- one rule for replay and diagnose, and for velocity stamp 0 -----------------------------

def test_replay_refuses_a_bag_without_usable_speed(tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    for name, speed, why in (('nan', np.nan, 'non-finite speed'),
                             ('absurd', 1e9, 'absurd speed 1e+09 m/s')):
        trip = small_trip(100)
        trip.velocity_mps = np.full(100, speed)
        bag = write_bag(tmp_path / name, trip)
        assert replay.main([str(bag), '--params', str(params_file(tmp_path)), '--report',
                            str(tmp_path / 'r.json')]) == 2
        line = one_line(capsys)
        # The reason of the last rejected sample (the vectorised path keeps none of its own).
        assert 'no usable /velocity samples' in line and line.endswith(f'; last: {why})'), line
        assert not (tmp_path / 'r.json').exists()


def test_velocity_stamp_zero_is_the_log_time(tmp_path: Path) -> None:
    """The node reads stamp 0 as "now"; bagio reads it as the message's log time."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    path = tmp_path / 'bag'
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        conn = writer.add_connection(bagio.VELOCITY_TOPIC, bagio.TWIST_STAMPED,
                                     typestore=bagio.typestore())
        for k in range(5):
            stamp = 0 if k == 2 else T0 + k * 100_000_000
            writer.write(conn, T0 + k * 100_000_000, bagio.encode_twist_stamped(stamp, 5.0))
    trip = bagio.read_trip(path)
    assert trip.velocity_t_s == pytest.approx([0.0, 0.1, 0.2, 0.3, 0.4])


# ---- a velocity stamp years before the others: memory by samples, not by duration ----------

#: Virtual memory of a capped tool process [bytes]: a tool needs a few hundred MB; the 1 Hz grid
#: over 1.7e9 s alone was 12.7 GiB.
TOOL_MEMORY_CAP = 3 << 30
CAPPED_TOOL = ('import resource, runpy, sys\n'
               f'resource.setrlimit(resource.RLIMIT_AS, ({TOOL_MEMORY_CAP}, {TOOL_MEMORY_CAP}))\n'
               "sys.argv = ['busenergy_ros', *sys.argv[1:]]\n"
               "runpy.run_module('busenergy_ros', run_name='__main__')\n")


def stamp_years_early_bag(path: Path, n: int = 300, early_s: float = 1.7e9) -> Path:
    """A 30 s, 10 Hz trip whose first ``/velocity`` header stamp is ``early_s`` before its log
    time, the others on time: test_properties' ``BagSpec(300, 0, [('stamp_shift',
    (0, -1.7e9))])``. The power regenerates while braking (as ``base_trip``'s)."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    from busenergy_ros import cdr
    t = np.arange(n) * 0.1
    v = np.clip(np.minimum(t * 1.0, (t[-1] - t) * 1.2), 0.0, 12.0)
    p = (1300.0 + 15300.0 * np.gradient(v, t)) * v
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        vel = writer.add_connection(bagio.VELOCITY_TOPIC, bagio.TWIST_STAMPED,
                                    typestore=bagio.typestore())
        pwr = writer.add_connection(bagio.POWER_TOPIC, bagio.FLOAT64,
                                    typestore=bagio.typestore())
        for k in range(n):
            log_ns = T0 + k * 100_000_000
            stamp_ns = log_ns - int(early_s * 1e9) if k == 0 else log_ns
            writer.write(vel, log_ns, bagio.encode_twist_stamped(stamp_ns, float(v[k])))
            writer.write(pwr, log_ns, cdr.encode_float64(float(p[k])))
    return path


@pytest.mark.parametrize('tool', ['replay', 'diagnose', 'learn_route'])
def test_a_stamp_years_early_costs_memory_by_samples_not_by_duration(tmp_path: Path,
                                                                     tool: str) -> None:
    """The dev profile of test_properties grew pytest to 24 GB in ``test_replay_property``: the
    first velocity stamp 1.7e9 s early makes a 300-sample trip span 54 years (the estimator
    takes it as a timeline start, as the node does), and replay's lag check built a 1 Hz grid
    over the span (12.7 GiB, then 16 lags of it); diagnose's 1 s residual bins and
    learn_route's 10 s evaluation points did the same. Each now costs memory by the samples:
    the tool runs in a process capped at TOOL_MEMORY_CAP."""
    bag = stamp_years_early_bag(tmp_path / 'trip_bag')
    params = params_file(tmp_path)
    out = tmp_path / 'out'
    argv = {'replay': [str(bag), '--params', str(params), '--report', str(out / 'r.json'),
                       '--quiet'],
            'diagnose': [str(bag), '--params', str(params), '--report', str(out / 'd.json'),
                         '--quiet'],
            'learn_route': [str(bag), '--params', str(params), '--route',
                            str(tmp_path / 'route.csv'), '--out', str(out), '--quiet']}[tool]
    (tmp_path / 'route.csv').write_text('s_m,elevation_m,speed_limit_mps,stop_dwell_s\n'
                                        '0,0,13.9,0\n226.8,0,13.9,0\n')
    proc = subprocess.run([sys.executable, '-c', CAPPED_TOOL, tool, *argv], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    if tool == 'replay':
        report = json.loads((out / 'r.json').read_text())
        assert report['samples'] == 300
        assert report['duration_s'] == pytest.approx(1.7e9 + 29.9)


# The kill test (SIGKILL at random moments, every tool) is test/test_kill.py.
