"""replay on the bundled (SYNTHETIC) trips: report contract, error bands, outputs, bad input."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag2 import StoragePlugin, Writer

from busenergy_ros import bagio
from busenergy_ros.core.params import load_params_file
from busenergy_ros.core.settings import load_settings
from busenergy_ros.core.replay import run_replay
from busenergy_ros.tools import replay
from test_replay_vectorized import assert_same_report

ROOT = Path(__file__).resolve().parents[1]
PARAMS = ROOT / 'config' / 'estimator.yaml'
REFERENCE = ROOT / 'bags' / 'reference_trip'
TRUTH = json.loads((ROOT / 'bags' / 'reference_trip_truth.json').read_text())
T0 = 1_728_977_400_000_000_000


@pytest.fixture(scope='module')
def reference_report(tmp_path_factory: pytest.TempPathFactory) -> dict:
    out = tmp_path_factory.mktemp('ref')
    assert replay.main([str(REFERENCE), '--params', str(PARAMS), '--report',
                        str(out / 'r.json'), '--plot', str(out / 'r.png'), '--output-bag',
                        str(out / 'pred'), '--quiet']) == 0
    report = json.loads((out / 'r.json').read_text())
    report['_dir'] = str(out)
    return report


def test_report_has_the_contract_keys(reference_report: dict) -> None:
    for key in ('bag', 'duration_s', 'distance_m', 'samples', 'energy', 'power',
                'energy_to_go', 'rejected_samples'):
        assert key in reference_report
    for key in ('measured_discharged_kwh', 'measured_regenerated_kwh',
                'predicted_discharged_kwh', 'predicted_regenerated_kwh',
                'discharged_error_pct', 'regenerated_error_pct', 'net_error_pct'):
        assert isinstance(reference_report['energy'][key], float)
    for key in ('rmse_kw', 'mae_kw', 'r2'):
        assert isinstance(reference_report['power'][key], float)
    assert isinstance(reference_report['energy_to_go']['mae_pct_of_trip'], float)
    assert reference_report['rejected_samples'] == 0
    assert 'SYNTHETIC' in reference_report['data']
    ops = reference_report['operating_points']
    # The bundled map covers the whole torque-limit envelope: nothing is extrapolated; the
    # demanded torque exceeds the declared limit only in a handful of hard accelerations.
    assert ops['moving_samples'] > 10000
    assert ops['loss_map_extrapolated_share'] == 0.0
    assert 0.0 <= ops['torque_limit_exceeded_share'] < 0.005


def test_operating_points_flag_extrapolation_with_a_small_map(tmp_path: Path) -> None:
    from busenergy_ros.core.powertrain import LossMap
    from busenergy_ros.core.replay import operating_point_block
    params = load_params_file(PARAMS)
    full = LossMap.from_csv(params.resolve('powertrain.loss_map_file'))
    keep = np.abs(full.torques_nm) <= 1000.0  # a dyno that measured up to 1000 N m only
    small = tmp_path / 'small.csv'
    LossMap(full.speeds_rad_s, full.torques_nm[keep], full.loss_w[:, keep]).to_csv(small)
    narrow = load_settings(PARAMS, overrides={'powertrain.loss_map_file': str(small)})
    trip = bagio.read_trip(REFERENCE)
    share = operating_point_block(run_replay(trip, narrow))['loss_map_extrapolated_share']
    assert 0.05 < share < 0.6


def test_bundled_trip_error_bands(reference_report: dict) -> None:
    e, p = reference_report['energy'], reference_report['power']
    # The measured energies are the bag's own (synthetic) power signal integrated.
    assert e['measured_discharged_kwh'] == pytest.approx(TRUTH['measured_discharged_kwh'],
                                                         rel=2e-3)
    assert e['measured_regenerated_kwh'] == pytest.approx(TRUTH['measured_regenerated_kwh'],
                                                          rel=2e-3)
    assert reference_report['distance_m'] == pytest.approx(TRUTH['distance_m'], rel=5e-3)
    # Hand-set parameters, undeclared descent and passengers: the model over-predicts the
    # discharged energy by a few per cent and misses regenerated energy (measured here:
    # +2.6 %, -4.3 %, net +7.9 %, RMSE 11.6 kW, R^2 0.975; the README table).
    assert 1.6 < e['discharged_error_pct'] < 3.6
    assert -5.3 < e['regenerated_error_pct'] < -3.3
    assert 6.4 < e['net_error_pct'] < 9.4
    assert p['rmse_kw'] < 13.0
    assert p['r2'] > 0.95


def test_undeclared_downhill_shows_as_a_localized_regen_error() -> None:
    params = load_settings(PARAMS)
    result = run_replay(bagio.read_trip(REFERENCE), params)
    ok = np.isfinite(result.measured_w)
    dt = np.diff(result.t_s, prepend=result.t_s[0])
    resid_j = np.where(ok, (result.measured_w - result.predicted_w) * dt, 0.0)
    hidden = TRUTH['hidden_grades'][0]
    s0, s1 = hidden['s_start_m'], hidden['s_end_m']
    inside = (result.position_m >= s0 - 50) & (result.position_m <= s1 + 50)
    # Over the 450 m around the descent the bus regenerates more than predicted: the
    # residual energy there is strongly negative ...
    inside_kwh = resid_j[inside].sum() / 3.6e6
    assert inside_kwh < -0.25
    # ... and per metre it is far larger than anywhere else on the route (1 km bins).
    per_m_inside = abs(inside_kwh) / (s1 - s0 + 100)
    for start in np.arange(0.0, 11000.0, 1000.0):
        sel = (result.position_m >= start) & (result.position_m < start + 1000) & ~inside
        if sel.sum() > 100:
            assert abs(resid_j[sel].sum() / 3.6e6) / 1000.0 < per_m_inside / 3


def test_outputs_plot_and_bag_readable_by_independent_mcap_reader(
        reference_report: dict) -> None:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    out = Path(reference_report['_dir'])
    assert (out / 'r.png').read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
    counts: dict[str, int] = {}
    values: list[float] = []
    mcap_file = next((out / 'pred').glob('*.mcap'))
    with mcap_file.open('rb') as handle:
        reader = make_reader(handle, decoder_factories=[DecoderFactory()])
        for _schema, channel, _message, msg in reader.iter_decoded_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            if channel.topic == '/predicted_power':
                values.append(msg.data)
    assert counts['/predicted_power'] == reference_report['samples']
    assert counts['/energy_to_go'] == reference_report['energy_to_go']['samples']
    assert np.all(np.isfinite(values))
    e_pred = reference_report['energy']['predicted_discharged_kwh']
    assert np.sum(np.maximum(values, 0.0)) * 0.1 / 3.6e6 == pytest.approx(e_pred, rel=0.01)


def test_replay_is_deterministic(tmp_path: Path, reference_report: dict) -> None:
    assert replay.main([str(REFERENCE), '--params', str(PARAMS), '--report',
                        str(tmp_path / 'again.json'), '--quiet']) == 0
    again = json.loads((tmp_path / 'again.json').read_text())
    # Without --output-bag the vectorised path runs (the fixture's --output-bag records the
    # node's 1 Hz outputs on the streaming path): the same figures to 1e-9.
    for block in ('energy', 'power'):
        assert_same_report(again[block], reference_report[block])


def _small_trip(n: int = 300, with_power: bool = True) -> bagio.TripData:
    t = np.arange(n) * 0.1
    v = np.clip(np.sin(t / 5.0) * 8.0, 0.0, None)
    kw = {'power_t_s': t, 'power_w': 20e3 * v} if with_power else {}
    return bagio.TripData(velocity_t_s=t, velocity_mps=v, t0_ns=T0, **kw)


def _run(tmp_path: Path, bag: Path, *extra: str) -> tuple[int, Path]:
    report = tmp_path / 'out' / 'report.json'
    code = replay.main([str(bag), '--params', str(PARAMS), '--report', str(report), '--quiet',
                        *extra])
    return code, report


def _assert_one_line_error(capsys: pytest.CaptureFixture[str], code: int, report: Path,
                           pattern: str) -> None:
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert len(err.splitlines()) == 1 and err.startswith('replay: '), err
    assert pattern in err, err
    assert 'Traceback' not in err
    assert not report.exists()
    assert not list(report.parent.glob('*')) if report.parent.exists() else True


def test_missing_bag(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, report = _run(tmp_path, tmp_path / 'nope')
    _assert_one_line_error(capsys, code, report, 'nope')


def test_empty_bag(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bag = tmp_path / 'empty'
    with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        writer.add_connection('/velocity', bagio.TWIST_STAMPED, typestore=bagio.typestore())
    code, report = _run(tmp_path, bag)
    _assert_one_line_error(capsys, code, report, 'no messages')


def test_bag_without_velocity(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bag = tmp_path / 'novel'
    bagio.write_float64_topics(bag, T0, {'/powertrain/dc_power': (np.arange(5.0),
                                                                 np.ones(5))})
    code, report = _run(tmp_path, bag)
    _assert_one_line_error(capsys, code, report, '/velocity')


def test_unexpected_message_type(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bag = tmp_path / 'wrongtype'
    bagio.write_float64_topics(bag, T0, {'/velocity': (np.arange(5.0), np.ones(5))})
    code, report = _run(tmp_path, bag)
    _assert_one_line_error(capsys, code, report, 'TwistStamped')


def test_truncated_mcap(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bag = tmp_path / 'trunc'
    bagio.write_trip_bag(bag, _small_trip())
    mcap_file = next(bag.glob('*.mcap'))
    data = mcap_file.read_bytes()
    mcap_file.write_bytes(data[: len(data) // 2])
    code, report = _run(tmp_path, bag)
    _assert_one_line_error(capsys, code, report, 'trunc')


def test_bad_params_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / 'bad.yaml'
    bad.write_text(PARAMS.read_text().replace('mass_kg: 15000.0', 'mass_kg: 15000'))
    bag = tmp_path / 'ok'
    bagio.write_trip_bag(bag, _small_trip())
    report = tmp_path / 'out' / 'report.json'
    code = replay.main([str(bag), '--params', str(bad), '--report', str(report)])
    _assert_one_line_error(capsys, code, report, 'vehicle.mass_kg')


def test_bag_without_power_skips_comparisons(tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    bag = tmp_path / 'nopower'
    bagio.write_trip_bag(bag, _small_trip(with_power=False))
    code, report = _run(tmp_path, bag)
    assert code == 0
    assert 'power comparisons skipped' in capsys.readouterr().err
    data = json.loads(report.read_text())
    assert data['power'] is None and data['energy_to_go'] is None
    assert data['energy']['measured_discharged_kwh'] is None
    assert data['energy']['predicted_discharged_kwh'] > 0
    assert any('dc_power' in note for note in data['notes'])


def test_sqlite3_bag_and_help(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    mcap_bag = tmp_path / 'm'
    bagio.write_trip_bag(mcap_bag, _small_trip())
    sqlite_bag = tmp_path / 's'
    store = bagio.typestore()
    with Writer(sqlite_bag, version=9, storage_plugin=StoragePlugin.SQLITE3) as writer:
        from rosbags.rosbag2 import Reader
        with Reader(mcap_bag) as reader:
            conns = {c.id: writer.add_connection(c.topic, c.msgtype, typestore=store)
                     for c in reader.connections}
            for conn, stamp, raw in reader.messages():
                writer.write(conns[conn.id], stamp, raw)
    code_m, rep_m = _run(tmp_path / 'a', mcap_bag)
    code_s, rep_s = _run(tmp_path / 'b', sqlite_bag)
    assert code_m == code_s == 0
    assert json.loads(rep_m.read_text())['energy'] == json.loads(rep_s.read_text())['energy']
    assert replay.main(['--help']) == 0
    assert 'usage' in capsys.readouterr().out


def test_progress_bar_only_on_a_terminal(capsys: pytest.CaptureFixture[str]) -> None:
    replay.ProgressBar('x', enabled=False)(0.5)
    assert capsys.readouterr().err == ''
    bar = replay.ProgressBar('x', enabled=True)
    bar(0.5)
    bar(1.0)
    err = capsys.readouterr().err
    assert ' 50%' in err and '100%' in err


def test_output_never_half_written(tmp_path: Path) -> None:
    # A plot path in a folder that cannot be created: nothing else may be left behind.
    blocker = tmp_path / 'file'
    blocker.write_text('x')
    bag = tmp_path / 'ok'
    bagio.write_trip_bag(bag, _small_trip())
    report = tmp_path / 'r' / 'report.json'
    code = replay.main([str(bag), '--params', str(PARAMS), '--report', str(report), '--plot',
                        str(blocker / 'sub' / 'p.png'), '--quiet'])
    assert code == 2
    assert not report.exists()
    shutil.rmtree(tmp_path / 'r', ignore_errors=True)


def test_looped_trip_reports_the_last_pass_consistently() -> None:
    params = load_settings(PARAMS)
    one = _small_trip(n=600)
    # A bag recorded from a player that looped: the speed stamps start again at 0, the log
    # times (and so the Float64 sample times) go on, 60 s later.
    again = one.velocity_t_s + 60.0
    looped = bagio.TripData(
        velocity_t_s=np.concatenate([one.velocity_t_s, one.velocity_t_s]),
        velocity_mps=np.concatenate([one.velocity_mps, one.velocity_mps]),
        power_t_s=np.concatenate([one.power_t_s, again]),
        power_w=np.concatenate([one.power_w, one.power_w]), t0_ns=T0,
        velocity_log_t_s=np.concatenate([one.velocity_t_s, again]))
    single = run_replay(one, params)
    result = run_replay(looped, params)
    assert result.live.resets == 1
    assert any('backwards' in note for note in result.notes)
    # Series and totals cover the last pass only: like a single pass.
    assert len(result.t_s) == len(single.t_s)
    np.testing.assert_allclose(result.predicted_w, single.predicted_w, rtol=1e-12)
    assert result.cum_pred_discharged_j[-1] == pytest.approx(
        result.live.estimator.predicted.discharged_j)
    assert len(result.power_t_s) < len(looped.power_t_s) / 2 + 2
    # The power sample logged together with the first speed sample of the second pass is
    # still counted in the first: one 0.1 s interval of 600 differs.
    assert result.live.estimator.measured.net_j == pytest.approx(
        single.live.estimator.measured.net_j, rel=0.01)


def test_output_bag_holds_inputs_outputs_and_the_node_qos(reference_report: dict) -> None:
    """One bag: the inputs (as recorded), predictions, band, diagnostics; the node's offered
    QoS in metadata.yaml and in the MCAP channels (read with the independent mcap reader)."""
    import yaml
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    out = Path(reference_report['_dir']) / 'pred'
    source: dict[str, int] = {}
    with next(REFERENCE.glob('*.mcap')).open('rb') as handle:
        for _s, channel, _m in make_reader(handle).iter_messages():
            source[channel.topic] = source.get(channel.topic, 0) + 1
    counts: dict[str, int] = {}
    qos: dict[str, str] = {}
    last: dict[str, object] = {}
    log_times: list[int] = []
    with next(out.glob('*.mcap')).open('rb') as handle:
        reader = make_reader(handle, decoder_factories=[DecoderFactory()])
        for _schema, channel, message, msg in reader.iter_decoded_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            qos[channel.topic] = channel.metadata.get('offered_qos_profiles', '')
            last[channel.topic] = msg
            log_times.append(message.log_time)
    assert log_times == sorted(log_times)  # one merged stream in log-time order
    for topic in ('/velocity', '/powertrain/dc_power', '/weather/temperature',
                  '/weather/pressure', '/weather/humidity'):
        assert counts[topic] == source[topic], topic  # every input message copied
    ticks = counts['/energy_to_go']
    assert counts['/energy_to_go_band'] == ticks and counts['/diagnostics'] == ticks
    band = last['/energy_to_go_band'].data  # type: ignore[attr-defined]
    assert len(band) == 2 and band[0] <= band[1]
    statuses = last['/diagnostics'].status  # type: ignore[attr-defined]
    assert [st.name for st in statuses] == ['/estimator: inputs', '/estimator: estimation',
                                            '/estimator: adaptation', '/estimator: energy to go']
    assert {st.hardware_id for st in statuses} == {'/estimator'}
    # offered QoS: transient local (latched) for the energy-to-go topics, as the node offers
    for topic in ('/energy_to_go', '/energy_to_go_band', '/soc_at_route_end',
                  '/predicted_power', '/diagnostics'):
        if topic in qos:
            profile = yaml.safe_load(qos[topic])[0]
            assert profile['reliability'] in (1, 'reliable'), topic
            latched = topic not in ('/predicted_power', '/diagnostics')
            assert profile['durability'] in ((1, 'transient_local') if latched
                                             else (2, 'volatile')), topic
            assert profile['depth'] == (1 if latched else 10), topic
    meta = yaml.safe_load((out / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    topics = {t['topic_metadata']['name']: t['topic_metadata']
              for t in meta['topics_with_message_count']}
    etg_qos = topics['/energy_to_go']['offered_qos_profiles']
    assert etg_qos[0]['durability'] == 'transient_local' and etg_qos[0]['depth'] == 1
    assert meta['custom_data']['busenergy_ros.synthetic'] == 'true'  # SYNTHETIC kept


def test_output_bag_has_soc_topics_with_a_battery(tmp_path: Path) -> None:
    """With a battery state of charge and a usable energy: /soc_at_route_end (and its band)."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    from busenergy_ros.core.params import params_to_yaml
    values = dict(load_params_file(PARAMS).values)
    for name in ('route_file', 'powertrain.loss_map_file'):
        values[name] = str(load_params_file(PARAMS).resolve(name))
    values['battery.usable_energy_kwh'] = 250.0
    values['vehicle_id'] = 'bus_7'
    params = tmp_path / 'p.yaml'
    params.write_text(params_to_yaml(values))
    trip = _small_trip(600)
    t = trip.velocity_t_s[::10]
    trip = bagio.TripData(velocity_t_s=trip.velocity_t_s, velocity_mps=trip.velocity_mps,
                          power_t_s=trip.power_t_s, power_w=trip.power_w, t0_ns=T0,
                          battery_t_s=t, battery_soc=np.linspace(0.8, 0.79, len(t)))
    bag = tmp_path / 'trip'
    bagio.write_trip_bag(bag, trip)
    out = tmp_path / 'out_bag'
    assert replay.main([str(bag), '--params', str(params), '--report',
                        str(tmp_path / 'r.json'), '--output-bag', str(out), '--quiet']) == 0
    last: dict[str, object] = {}
    counts: dict[str, int] = {}
    with next(out.glob('*.mcap')).open('rb') as handle:
        reader = make_reader(handle, decoder_factories=[DecoderFactory()])
        for _schema, channel, _message, msg in reader.iter_decoded_messages():
            last[channel.topic] = msg
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
    assert counts['/battery'] == len(t)
    soc = last['/soc_at_route_end'].data  # type: ignore[attr-defined]
    lo, hi = last['/soc_at_route_end_band'].data  # type: ignore[attr-defined]
    assert 0.0 < soc < 0.79 and lo <= soc <= hi
    statuses = last['/diagnostics'].status  # type: ignore[attr-defined]
    assert {st.hardware_id for st in statuses} == {'bus_7'}


#: Modules the replay command has no use for on a plain MCAP bag (each costs start-up time:
#: scipy ~0.45 s, rclpy and rosbags more; numpy.ma comes with np.median/np.unique).
NOT_ON_THE_REPLAY_PATH = ('scipy', 'rclpy', 'rosbags', 'sqlite3', 'numpy.ma', 'numpy.random',
                          'statistics', 'secrets', 'matplotlib', 'pyarrow', 'dask', 'mcap')


def test_replay_process_imports_only_what_it_needs_and_freezes_its_start_up(
        tmp_path: Path) -> None:
    """``python -m busenergy_ros replay`` of the reference trip, looked at from inside."""
    code = ('import gc, json, runpy, sys\n'
            f'sys.argv = ["busenergy_ros", "replay", {str(REFERENCE)!r}, "--params", '
            f'{str(PARAMS)!r}, "--report", {str(tmp_path / "r.json")!r}, "--quiet"]\n'
            'try:\n'
            '    runpy.run_module("busenergy_ros", run_name="__main__", alter_sys=True)\n'
            'except SystemExit as exc:\n'
            '    assert not exc.code, exc.code\n'
            'print(json.dumps({"modules": sorted(sys.modules), "frozen": gc.get_freeze_count(),\n'
            '                  "gc_on": gc.isenabled()}))\n')
    res = subprocess.run([sys.executable, '-c', code], cwd=ROOT, capture_output=True,
                         text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    seen = json.loads(res.stdout.strip().splitlines()[-1])
    loaded = set(seen['modules'])
    assert 'busenergy_ros.core.replay' in loaded and 'numpy' in loaded  # it did run
    unwanted = sorted(m for m in loaded
                      if any(m == n or m.startswith(n + '.') for n in NOT_ON_THE_REPLAY_PATH))
    assert not unwanted, unwanted
    assert seen['frozen'] > 10_000 and seen['gc_on'] is True  # the modules' objects frozen
    assert json.loads((tmp_path / 'r.json').read_text())['samples'] > 0
