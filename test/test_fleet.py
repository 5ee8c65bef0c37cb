"""``fleet`` on Dask: outputs, bad rows, resume, a killed worker, a real scheduler, fleet health.

Data: a generated SYNTHETIC fleet (``busenergy_ros.synth.fleet``: 3 buses x 10 trips of about
5 min on a 1.6 km route; one bus healthy, one with a slow rolling-resistance drift, one with a
6 kW auxiliary-load step from the sixth day). Clusters: LocalClusters of 2 single-threaded
worker processes, and once a real ``dask scheduler`` with two ``dask worker`` processes on
127.0.0.1 (random free ports, bounded waits, torn down in ``finally``).
"""
from __future__ import annotations

import csv
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from busenergy_ros.synth.fleet import AUX_STEP_W, FR_DRIFT_END_SCALE, generate_fleet
from busenergy_ros.tools import fleet
from busenergy_ros.tools.fleet import COLUMN_NAMES, RowTask, process_row, run_fleet

ROOT = Path(__file__).resolve().parents[1]
CONTRACT_COLUMNS = ('bag', 'vehicle_id', 'status', 'duration_s', 'distance_m',
                    'measured_discharged_kwh', 'measured_regenerated_kwh',
                    'predicted_discharged_kwh', 'predicted_regenerated_kwh',
                    'discharged_error_pct', 'regenerated_error_pct', 'net_error_pct', 'rmse_kw',
                    'energy_to_go_mae_pct', 'effects')

pytestmark = pytest.mark.slow


@pytest.fixture(scope='module')
def cluster() -> Any:
    """One LocalCluster of 2 worker processes for the in-process runs (as ``fleet`` makes)."""
    with fleet.dask_client(None, 2, 30.0) as client:
        yield client


def test_local_workers_get_one_blas_thread_malloc_settings_no_profiler(cluster: Any) -> None:
    """The LocalCluster's worker processes start with procenv's thread and malloc variables
    (glibc reads MALLOC_* only at process start: the environment is the only way in)."""
    from busenergy_ros.procenv import MALLOC_ENV, THREAD_ENV
    seen = cluster.run(lambda: {k: os.environ.get(k) for k in (*THREAD_ENV, *MALLOC_ENV)})
    assert len(seen) == 2
    for env in seen.values():
        assert env == {**dict.fromkeys(THREAD_ENV, '1'), **MALLOC_ENV}, env
    # ... and without Dask's statistical profiler (its call tree grew every worker job by job).
    profiling = cluster.run(lambda dask_worker: 'profile' in dask_worker.periodic_callbacks)
    assert list(profiling.values()) == [False, False]


@pytest.fixture(scope='module')
def synth_fleet(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp('fleet') / 'synthetic_fleet'
    generate_fleet(folder, trips=10)
    return folder


def _write_manifest(path: Path, header: str, rows: list[str]) -> Path:
    path.write_text('\n'.join([header] + rows) + '\n', encoding='utf-8')
    return path


@pytest.fixture(scope='module')
def small(synth_fleet: Path, cluster: Any) -> dict[str, Any]:
    """A manifest of four good trips (two buses) and five bad rows, beside the fleet's bags."""
    bad_bag = synth_fleet / 'corrupt_bag'
    bad_bag.mkdir(exist_ok=True)
    (bad_bag / 'metadata.yaml').write_text('rosbag2_bagfile_information: [not, a, bag\n')
    bad_params = synth_fleet / 'bad_params.yaml'
    text = (synth_fleet / 'params.yaml').read_text()
    bad_params.write_text(text.replace('mass_kg: 15000.0', 'mass_kg: 15000'))
    assert bad_params.read_text() != text
    rows = ['bus_healthy/day001,params.yaml,bus_healthy',
            'bus_aux_step/day001,params.yaml,bus_aux_step',
            'no/such/bag,params.yaml,bus_healthy',
            'bus_healthy/day002,params.yaml,bus_healthy',
            'corrupt_bag,params.yaml,bus_aux_step',
            'bus_healthy/day003,bad_params.yaml,bus_healthy',
            'bus_healthy/day004,params.yaml',
            ',params.yaml,bus_healthy',
            'bus_aux_step/day006,params.yaml,bus_aux_step']
    manifest = _write_manifest(synth_fleet / 'small.csv', 'bag,params,vehicle_id', rows)
    out = synth_fleet / 'out_small_local'
    run = run_fleet(manifest, out, client=cluster)
    return {'manifest': manifest, 'out': out, 'run': run, 'folder': synth_fleet}


def _read_csv(path: Path) -> list[dict[str, str]]:
    with path.open(newline='', encoding='utf-8') as handle:
        return list(csv.DictReader(handle))


def test_outputs_in_manifest_order_with_bad_rows_as_statuses(small: dict[str, Any],
                                                             monkeypatch: pytest.MonkeyPatch
                                                             ) -> None:
    out: Path = small['out']
    table = _read_csv(out / 'trips.csv')
    assert list(table[0]) == list(COLUMN_NAMES)
    assert set(CONTRACT_COLUMNS) <= set(table[0])
    assert [r['row'] for r in table] == [str(k) for k in range(1, 10)]
    assert [r['bag'] for r in table] == ['bus_healthy/day001', 'bus_aux_step/day001',
                                         'no/such/bag', 'bus_healthy/day002', 'corrupt_bag',
                                         'bus_healthy/day003', 'bus_healthy/day004', '',
                                         'bus_aux_step/day006']
    status = [r['status'] for r in table]
    assert [status[i] for i in (0, 1, 3, 8)] == ['ok'] * 4
    assert 'no/such/bag' in status[2] and 'does not exist' in status[2]
    assert 'corrupt_bag' in status[4]
    assert 'vehicle.mass_kg' in status[5]
    assert 'line 8' in status[6] and 'cell' in status[6]
    assert 'line 9' in status[7] and 'empty bag' in status[7]
    for s in status:
        assert '\n' not in s
    # Reports exist exactly for the good rows; each is what `replay` writes for that row.
    reports = sorted(p.name for p in (out / 'reports').iterdir())
    assert reports == ['1.json', '2.json', '4.json', '9.json']
    monkeypatch.chdir(small['folder'])
    from busenergy_ros.tools import replay
    assert replay.main(['bus_aux_step/day001', '--params', 'params.yaml', '--report',
                        str(out.parent / 'replay_2.json'), '--quiet']) == 0
    expected = json.loads((out.parent / 'replay_2.json').read_text())
    got = json.loads((out / 'reports' / '2.json').read_text())
    meta = got.pop('fleet')
    assert got == expected
    assert meta['vehicle_id'] == 'bus_aux_step' and meta['start_time'] == '2024-11-04T07:30:00Z'
    row2 = table[1]
    e = expected['energy']
    for key in ('measured_discharged_kwh', 'predicted_regenerated_kwh', 'net_error_pct'):
        assert float(row2[key]) == e[key]
    assert float(row2['rmse_kw']) == expected['power']['rmse_kw']
    assert float(row2['energy_to_go_mae_pct']) == expected['energy_to_go']['mae_pct_of_trip']
    assert float(row2['distance_m']) == pytest.approx(1600.0, rel=0.02)
    assert row2['synthetic'] == 'true' and row2['effects'] == ''
    # The Parquet table holds the same rows and values (typed, nulls for the bad rows).
    import pyarrow.parquet as pq
    pt = pq.read_table(out / 'trips.parquet').to_pylist()
    assert [r['bag'] for r in pt] == [r['bag'] for r in table]
    assert pt[1]['net_error_pct'] == e['net_error_pct']
    assert pt[2]['net_error_pct'] is None and pt[0]['samples'] == int(table[0]['samples'])
    # Row 7 has no vehicle_id cell: it falls back to the params file.
    assert table[6]['vehicle_id'] == 'params.yaml'


def test_fleet_json_and_a_self_contained_page(small: dict[str, Any]) -> None:
    out: Path = small['out']
    summary = json.loads((out / 'fleet.json').read_text())
    assert summary['rows'] == 9 and summary['ok'] == 4 and summary['failed'] == 5
    assert 'SYNTHETIC' in summary['data']
    healthy = summary['vehicles']['bus_healthy']
    assert healthy['rows'] == [1, 3, 4, 6, 8] and healthy['ok'] == 2
    table = {int(r['row']): r for r in _read_csv(out / 'trips.csv')}
    km = (float(table[1]['distance_m']) + float(table[4]['distance_m'])) / 1e3
    meas = float(table[1]['measured_net_kwh']) + float(table[4]['measured_net_kwh'])
    assert healthy['measured_kwh_per_km'] == pytest.approx(meas / km, rel=1e-12)
    assert [f['row'] for f in summary['failed_rows']] == [3, 5, 6, 7, 8]
    page = (out / 'fleet.html').read_text(encoding='utf-8')
    assert 'SYNTHETIC' in page
    assert page.count('src="data:image/png;base64,') >= 3  # one figure per vehicle at least
    for needle in ('http://', 'https://', '<script', '<link'):
        assert needle not in page
    for vid in ('bus_healthy', 'bus_aux_step', 'params.yaml'):
        assert f'id="v-{vid}"' in page


def test_a_miswired_bus_shows_its_failed_input_checks(synth_fleet: Path, cluster: Any) -> None:
    """A bus whose logger writes regeneration positive: its rows carry ``dc_power_sign``,
    fleet.json counts it for that vehicle, and the page lists the trips."""
    import dataclasses
    from busenergy_ros.bagio import read_trip, write_trip_bag
    trip = read_trip(synth_fleet / 'bus_healthy' / 'day002')
    write_trip_bag(synth_fleet / 'miswired_day002',
                   dataclasses.replace(trip, power_w=-trip.power_w), t0_ns=trip.t0_ns)
    manifest = _write_manifest(synth_fleet / 'miswired.csv', 'bag,params,vehicle_id',
                               ['bus_healthy/day001,params.yaml,bus_healthy',
                                'miswired_day002,params.yaml,bus_miswired'])
    out = synth_fleet / 'out_miswired'
    run_fleet(manifest, out, client=cluster)
    table = _read_csv(out / 'trips.csv')
    assert [r['status'] for r in table] == ['ok', 'ok']
    assert [r['input_warnings'] for r in table] == ['', 'dc_power_sign']
    vehicles = json.loads((out / 'fleet.json').read_text())['vehicles']
    assert vehicles['bus_healthy']['input_warnings'] == {}
    assert vehicles['bus_miswired']['input_warnings'] == {'dc_power_sign': 1}
    page = (out / 'fleet.html').read_text(encoding='utf-8')
    assert 'Input checks failed on 1 trip(s): dc_power_sign ×1' in page
    report = json.loads((out / 'reports' / '2.json').read_text())
    assert any('sign-inverted' in n for n in report['notes'])


def test_resume_skips_rows_whose_report_exists(small: dict[str, Any], tmp_path: Path,
                                               cluster: Any) -> None:
    out = tmp_path / 'out'
    shutil.copytree(small['out'], out)
    (out / 'reports' / '4.json').unlink()
    before = {p.name: p.stat().st_mtime_ns for p in (out / 'reports').iterdir()}
    (out / 'trips.csv').unlink()
    run = run_fleet(small['manifest'], out, resume=True, html=False, client=cluster)
    resumed = [r['row']['row'] for r in run.results if r['resumed']]
    assert resumed == [1, 2, 9]
    after = {p.name: p.stat().st_mtime_ns for p in (out / 'reports').iterdir()}
    assert {k: after[k] for k in before} == before  # skipped reports untouched
    assert '4.json' in after
    assert (out / 'trips.csv').read_text() == (small['out'] / 'trips.csv').read_text()


def kill_worker_once(marker: str, task: RowTask) -> dict[str, Any]:
    """The job, except that the first call of row 2 kills its worker process (SIGKILL)."""
    if task.n == 2:
        try:
            fd = os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            pass
        else:
            os.close(fd)
            os.kill(os.getpid(), signal.SIGKILL)
    return process_row(task)


def test_a_worker_that_dies_is_retried_and_its_row_kept(small: dict[str, Any],
                                                        tmp_path: Path, cluster: Any) -> None:
    import functools

    import cloudpickle
    cloudpickle.register_pickle_by_value(sys.modules[__name__])
    marker = tmp_path / 'killed'
    manifest = _write_manifest(tmp_path / 'm.csv', 'bag,params,vehicle_id',
                               [f'{small["folder"]}/bus_healthy/day001,'
                                f'{small["folder"]}/params.yaml,bus_healthy',
                                f'{small["folder"]}/bus_aux_step/day001,'
                                f'{small["folder"]}/params.yaml,bus_aux_step'])
    run = run_fleet(manifest, tmp_path / 'out', html=False, client=cluster,
                    job=functools.partial(kill_worker_once, str(marker)))
    assert marker.exists()  # a worker really died on row 2
    assert [r['status'] for r in run.rows] == ['ok', 'ok']
    reference = {int(r['row']): r for r in _read_csv(small['out'] / 'trips.csv')}
    got = _read_csv(tmp_path / 'out' / 'trips.csv')
    for key in ('net_error_pct', 'rmse_kw', 'measured_discharged_kwh'):
        assert [r[key] for r in got] == [reference[1][key], reference[2][key]]
    assert not [p for p in (tmp_path / 'out' / 'reports').iterdir() if p.name.endswith('.tmp')]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(('127.0.0.1', 0))
        return int(s.getsockname()[1])


def _wait_port(port: int, proc: subprocess.Popen[bytes], timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        assert proc.poll() is None, 'dask scheduler exited'
        with socket.socket() as s:
            if s.connect_ex(('127.0.0.1', port)) == 0:
                return
        time.sleep(0.1)
    raise AssertionError(f'dask scheduler not listening on {port} after {timeout_s} s')


def test_fleet_on_a_real_dask_scheduler_and_two_workers(small: dict[str, Any],
                                                        tmp_path: Path) -> None:
    dask = Path(sys.executable).with_name('dask')
    if not dask.exists():
        pytest.skip('the dask command is not installed next to this python')
    port = _free_port()
    address = f'tcp://127.0.0.1:{port}'
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    logs = tmp_path / 'logs'
    logs.mkdir()
    procs: list[subprocess.Popen[bytes]] = []

    from busenergy_ros.procenv import MALLOC_ENV
    # The worker environment the README gives for external workers.
    worker_env = dict(env, OPENBLAS_NUM_THREADS='1',
                      DASK_DISTRIBUTED__WORKER__PROFILE__ENABLED='False', **MALLOC_ENV)

    def start(name: str, args: list[str]) -> subprocess.Popen[bytes]:
        with open(logs / f'{name}.log', 'wb') as log:
            p = subprocess.Popen([str(dask)] + args, cwd=tmp_path,
                                 env=worker_env if name.startswith('worker') else env, stdout=log,
                                 stderr=subprocess.STDOUT)
        procs.append(p)
        return p
    try:
        scheduler = start('scheduler', ['scheduler', '--host', '127.0.0.1', '--port', str(port),
                                        '--no-dashboard', '--dashboard-address', '127.0.0.1:0'])
        _wait_port(port, scheduler, 60.0)
        for k in range(2):
            start(f'worker{k}', ['worker', address, '--nthreads', '1', '--nworkers', '1',
                                 '--host', '127.0.0.1', '--no-dashboard', '--name', f'w{k}',
                                 '--death-timeout', '60'])
        out = tmp_path / 'out'
        cmd = [sys.executable, '-m', 'busenergy_ros', 'fleet', str(small['manifest']), '--out',
               str(out), '--scheduler', address, '--timeout', '60']
        res = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True,
                             timeout=240)
        assert res.returncode == 0, res.stdout + res.stderr + ''.join(
            p.read_text(errors='replace')[-2000:] for p in logs.iterdir())
        assert '\r' not in res.stderr  # no progress bar without a terminal
        # The same table as the local run, byte for byte.
        assert (out / 'trips.csv').read_text() == (small['out'] / 'trips.csv').read_text()
        for name in ('1.json', '9.json'):
            assert (out / 'reports' / name).read_text() == \
                (small['out'] / 'reports' / name).read_text()
        # The workers ran the jobs with one BLAS thread and without importing rclpy.
        from distributed import Client
        with Client(address, timeout=30) as client:
            seen = client.run(lambda: (os.environ.get('OPENBLAS_NUM_THREADS'),
                                       'rclpy' in sys.modules,
                                       'busenergy_ros.core.replay' in sys.modules))
            profiling = client.run(lambda dask_worker: 'profile' in
                                   dask_worker.periodic_callbacks)
        assert len(seen) == 2
        assert all(v[0] == '1' and v[1] is False for v in seen.values()), seen
        assert any(v[2] for v in seen.values()), seen
        assert list(profiling.values()) == [False, False]  # the README's environment works
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in reversed(procs):
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=10)


def test_unreachable_scheduler_exits_2_and_writes_nothing(small: dict[str, Any],
                                                          tmp_path: Path,
                                                          capsys: pytest.CaptureFixture[str]
                                                          ) -> None:
    out = tmp_path / 'out'
    code = fleet.main([str(small['manifest']), '--out', str(out), '--scheduler',
                       f'tcp://127.0.0.1:{_free_port()}', '--timeout', '2'])
    err = capsys.readouterr().err
    assert code == 2
    assert err.count('\n') == 1 and err.startswith('fleet: ') and 'scheduler' in err
    assert not out.exists()


BAD_MANIFESTS = {
    'missing': None,
    'not_utf8': b'bag,params\n\xff\xfe,x\n',
    'no_params_column': b'bag,vehicle_id\na,b\n',
    'header_only': b'bag,params,vehicle_id\n',
    'empty': b'',
    'repeated_column': b'bag,params,bag\na,b,c\n',
}


@pytest.mark.parametrize('case', sorted(BAD_MANIFESTS))
def test_unusable_manifest_exits_2_with_one_line_and_writes_nothing(
        case: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    manifest = tmp_path / 'manifest.csv'
    content = BAD_MANIFESTS[case]
    if content is not None:
        manifest.write_bytes(content)
    out = tmp_path / 'out'
    assert fleet.main([str(manifest), '--out', str(out), '--workers', '1']) == 2
    err = capsys.readouterr().err
    assert err.count('\n') == 1 and err.startswith('fleet: ') and 'manifest.csv' in err, err
    assert not out.exists()


def test_unwritable_output_exits_2_and_writes_nothing(small: dict[str, Any], tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]
                                                      ) -> None:
    a_file = tmp_path / 'a_file'
    a_file.write_text('x')
    for out in (a_file, a_file / 'sub' / 'out'):
        assert fleet.main([str(small['manifest']), '--out', str(out), '--workers', '1']) == 2
        err = capsys.readouterr().err
        assert err.count('\n') == 1 and err.startswith('fleet: ') and 'a_file' in err, err
    assert a_file.read_text() == 'x'
    assert sorted(p.name for p in tmp_path.iterdir()) == ['a_file']


def test_the_tool_is_registered_for_python_m_and_ros2_run() -> None:
    from busenergy_ros.__main__ import TOOLS
    assert TOOLS['fleet'] == 'busenergy_ros.tools.fleet'
    setup_py = (ROOT / 'setup.py').read_text()
    assert "'fleet': 'busenergy_ros.tools.fleet:main'" in setup_py
    res = subprocess.run([sys.executable, '-m', 'busenergy_ros', 'fleet', '--help'], cwd=ROOT,
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 0 and '--scheduler' in res.stdout and '--resume' in res.stdout


def test_fleet_health_flags_the_drifting_buses_and_not_the_healthy_one(
        synth_fleet: Path, cluster: Any) -> None:
    out = synth_fleet / 'out_health'
    run = run_fleet(synth_fleet / 'MANIFEST.csv', out, diagnose=True, client=cluster)
    assert [r['status'] for r in run.rows] == ['ok'] * 30
    summary = json.loads((out / 'fleet.json').read_text())
    vehicles = summary['vehicles']
    assert summary['flagged_vehicles'] == ['bus_fr_drift', 'bus_aux_step']
    healthy = vehicles['bus_healthy']['health']
    assert healthy['status'] == 'ok' and healthy['flags'] == []
    fr = vehicles['bus_fr_drift']['health']
    aux = vehicles['bus_aux_step']['health']
    # f_r drift: its own parameter, and the road load (f_r and its look-alike headwind, which
    # diagnose names on some of these trips, added up as wheel force) are both flagged.
    assert {f['parameter'] for f in fr['flags']} >= {
        'rolling_resistance.rolling_resistance_coefficient',
        'road_load.extra_force_at_10_mps_n'}
    assert {f['parameter'] for f in fr['flags']} <= {
        'rolling_resistance.rolling_resistance_coefficient',
        'road_load.extra_force_at_10_mps_n', 'headwind.headwind_mps'}
    assert [f['parameter'] for f in aux['flags']] == ['aux_power.aux_power_w']
    # The sizes: the aux step as generated (6 kW) within 10 %; f_r in the last third of the
    # trips (plant scale 1.4-1.6 on the calibrated 0.0079) within 20 % of the truth.
    assert aux['flags'][0]['drift'] == pytest.approx(AUX_STEP_W, rel=0.10)
    truth_late = 0.0079 * (1.0 + (FR_DRIFT_END_SCALE - 1.0) * 8 / 9)
    flag = {f['parameter']: f for f in fr['flags']}
    f_r = flag['rolling_resistance.rolling_resistance_coefficient']
    assert f_r['late_median'] == pytest.approx(truth_late, rel=0.20)
    assert f_r['drift'] > 0 and 'rising' in f_r['meaning']
    road = flag['road_load.extra_force_at_10_mps_n']
    truth_force = (truth_late - 0.0079) * 15000.0 * 9.81
    assert road['late_median'] == pytest.approx(truth_force, rel=0.35)
    # Effects per row, diagnose reports per row, health on the page.
    table = _read_csv(out / 'trips.csv')
    assert all(r['effects'] for r in table)
    assert {r['effects'] for r in table if r['vehicle_id'] == 'bus_healthy'} == {'none'}
    assert sum(r['effects'] == 'aux_power' for r in table
               if r['vehicle_id'] == 'bus_aux_step') >= 4
    assert len(list((out / 'reports').glob('*.diagnose.json'))) == 30
    page = (out / 'fleet.html').read_text(encoding='utf-8')
    assert page.count('FLAG rolling_resistance.rolling_resistance_coefficient') == 1
    assert page.count('FLAG aux_power.aux_power_w') == 1
    assert page.count('src="data:image/png;base64,') >= 6  # energy + health figure per bus


def test_page_histogram_takes_errors_that_coincide_or_explode() -> None:
    """The page's error histogram: two trips whose errors differ in the last bits made numpy's
    automatic range fail ("Too many bins for data range", found by hypothesis on a fleet of two
    degenerate bags); errors of any size are drawn in the end bins, and the title says so."""
    from busenergy_ros.tools import fleet_page
    from busenergy_ros.tools.common import use_agg_backend
    groups, value_range, clipped = fleet_page.histogram_groups([[1.0, 1.0 + 1e-15], [], []])
    assert value_range == pytest.approx((0.5, 1.5)) and not clipped
    groups, value_range, clipped = fleet_page.histogram_groups([[2.0, 5e6], [-3.0], []])
    assert groups == [[2.0, fleet_page.HISTOGRAM_CLIP_PCT], [-3.0], []] and clipped
    assert value_range == (-3.0, fleet_page.HISTOGRAM_CLIP_PCT)

    def row(err: float) -> dict[str, float]:
        return {'measured_kwh_per_km': 1.5, 'predicted_kwh_per_km': 1.5, 'start_unix_s': 1.7e9,
                'measured_net_kwh': 3.0, 'predicted_net_kwh': 3.0,
                'measured_discharged_kwh': 4.0, 'predicted_discharged_kwh': 4.0,
                'net_error_pct': err, 'discharged_error_pct': err, 'regenerated_error_pct': err}
    plt = use_agg_backend()
    for rows in ([row(1.0), row(1.0 + 1e-15)], [row(1.0), row(5e6)], [row(float('nan'))]):
        uri = fleet_page._energy_figure(plt, rows, 'bus_1')
        assert uri.startswith('data:image/png;base64,') and len(uri) > 10000


def test_a_row_without_two_usable_speed_samples_is_refused_as_replay_refuses_it(
        synth_fleet: Path, tmp_path: Path) -> None:
    """A bag of two velocity messages, one NaN: ``replay`` exits 2 ("no usable /velocity
    samples"); fleet had written a report of one sample for it (found by hypothesis). Now the
    row's status carries replay's reason and no report is written."""
    import dataclasses

    import numpy as np

    from busenergy_ros import bagio
    from busenergy_ros.core.replay import UnusableTripError, replay_report
    from busenergy_ros.core.settings import load_settings
    trip = bagio.read_trip(synth_fleet / 'bus_healthy' / 'day001')
    two = dataclasses.replace(trip, velocity_t_s=trip.velocity_t_s[:2],
                              velocity_mps=np.array([np.nan, 3.0]))
    with pytest.raises(UnusableTripError, match='no usable /velocity samples'):
        replay_report(two, load_settings(synth_fleet / 'params.yaml'), bag='b')
    bag = tmp_path / 'two_samples'
    bagio.write_trip_bag(bag, two, t0_ns=trip.t0_ns)
    from busenergy_ros.tools import replay
    assert replay.main([str(bag), '--params', str(synth_fleet / 'params.yaml'), '--report',
                        str(tmp_path / 'r.json'), '--quiet']) == 2
    manifest = _write_manifest(tmp_path / 'm.csv', 'bag,params,vehicle_id',
                               [f'{bag},{synth_fleet / "params.yaml"},bus_1'])
    rows, folder = fleet.read_manifest(manifest)
    out = tmp_path / 'out'
    (out / 'reports').mkdir(parents=True)
    (task,) = fleet.make_tasks(rows, folder, out, False, False)
    status = process_row(task)['row']['status']
    assert status.startswith(f'{bag}: no usable /velocity samples (2 messages, 1 rejected; '
                             'last: non-finite speed)'), status
    assert list((out / 'reports').iterdir()) == []
