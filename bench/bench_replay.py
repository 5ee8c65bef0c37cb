"""Replay benchmark: whole-command real-time factor and model time per hour of trip.

- ``replay_realtime_factor``: bundled (SYNTHETIC) reference trip duration divided by the wall
  time of the whole ``python -m busenergy_ros replay`` command (process start, imports, bag
  reading, the vectorised estimator, report), best of ``--runs`` (5), run from the source tree
  (with ``PYTHONDONTWRITEBYTECODE=1``, as in this project's shells, every module is compiled at
  each start); ``replay_realtime_factor_bytecode``: the same from a byte-compiled copy of the
  package, as pip and colcon install it; target >= 4000; ``..._console_script``: the same
  package started as the console script ``replay`` they install.
- ``python_start_s``, ``python_numpy_import_s``: the floor in the same run, ``python -c pass``
  and ``python -c "import numpy"`` with the same interpreter (this venv's
  ``ros_wheels_bootstrapper.pth`` re-executes every interpreter once).
- ``--compare REV``: the whole command of the package at git revision ``REV`` too
  (byte-compiled), alternating with this code, for side-by-side figures in one run.
- ``replay_model_time_per_hour``: in-process time of the vectorised replay
  (``replay_vectorized``, no bag reading: filter, model, energies, comparison basis, the
  sequential adaptation and 1 Hz energy to go) per hour of 10 Hz trip, on the two bundled
  trips joined into one of 70 minutes; ``replay_streaming_time_per_hour`` is the node's code
  fed message by message (``run_replay``) on the same trip, for comparison.
"""
from __future__ import annotations

import contextlib
import json
import math
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from busenergy_ros import bagio  # noqa: E402
from busenergy_ros.core.settings import load_settings  # noqa: E402
from busenergy_ros.core.replay import replay_vectorized, run_replay  # noqa: E402


@contextlib.contextmanager
def tempfiles_dir() -> Any:
    """A temporary directory, removed afterwards."""
    path = tempfile.mkdtemp(prefix='bench_replay_')
    try:
        yield path
    finally:
        shutil.rmtree(path, ignore_errors=True)


def joined_trip() -> bagio.TripData:
    """The reference and second trips back to back (second shifted after the first)."""
    a = bagio.read_trip(ROOT / 'bags' / 'reference_trip')
    b = bagio.read_trip(ROOT / 'bags' / 'second_trip')
    shift = a.velocity_t_s[-1] + 0.1
    fields = {}
    for name in ('velocity', 'power', 'temperature', 'pressure', 'humidity'):
        t_name = f'{name}_t_s'
        v_name = {'velocity': 'velocity_mps', 'power': 'power_w', 'temperature': 'temperature_c',
                  'pressure': 'pressure_pa', 'humidity': 'humidity_rel'}[name]
        fields[t_name] = np.concatenate([getattr(a, t_name), getattr(b, t_name) + shift])
        fields[v_name] = np.concatenate([getattr(a, v_name), getattr(b, v_name)])
    return bagio.TripData(t0_ns=a.t0_ns, has_power=True, **fields)


#: What the console script ``replay`` that pip and colcon install runs (setup.py's entry point).
CONSOLE_SCRIPT = 'import sys; from busenergy_ros.tools.replay import main; sys.exit(main())'


def _whole_command(report: Path, env: dict[str, str], cwd: Path = ROOT,
                   console: bool = False) -> tuple[float, float]:
    """Wall and CPU time [s] of one ``python -m busenergy_ros replay`` process (``console``:
    of the installed console script ``replay`` instead)."""
    import resource
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    start = ['-c', CONSOLE_SCRIPT] if console else ['-m', 'busenergy_ros', 'replay']
    subprocess.run([sys.executable, *start,
                    str(ROOT / 'bags' / 'reference_trip'), '--params',
                    str(ROOT / 'config' / 'estimator.yaml'), '--report', str(report), '--quiet'],
                   check=True, cwd=cwd, env=env)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu


def _floor(code: str) -> tuple[float, float]:
    """Best wall and CPU time [s] of 3 ``python -c CODE`` processes."""
    import resource
    best = (math.inf, math.inf)
    for _ in range(3):
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        t0 = time.perf_counter()
        subprocess.run([sys.executable, '-c', code], check=True)
        wall = time.perf_counter() - t0
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
        best = (min(best[0], wall), min(best[1], cpu))
    return best


def _compiled_copy(tmp: Path, name: str, rev: str | None) -> Path:
    """A byte-compiled copy of the package (``rev``: from that git revision) in ``tmp/name``."""
    site = tmp / name
    if rev is None:
        shutil.copytree(ROOT / 'busenergy_ros', site / 'busenergy_ros')
    else:
        site.mkdir(parents=True)
        archive = subprocess.run(['git', '-C', str(ROOT), 'archive', rev, 'busenergy_ros'],
                                 check=True, capture_output=True).stdout
        subprocess.run(['tar', '-x', '-C', str(site)], input=archive, check=True)
    subprocess.run([sys.executable, '-m', 'compileall', '-q', str(site)], check=True)
    return site


def main(argv: list[str] | None = None) -> None:
    import argparse
    import os
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--compare', metavar='REV', help='also time the package at git REV')
    parser.add_argument('--runs', type=int, default=5,
                        help='whole-command runs of each variant (best taken; default 5)')
    args = parser.parse_args(argv)
    params_path = ROOT / 'config' / 'estimator.yaml'
    duration = bagio.read_trip(ROOT / 'bags' / 'reference_trip').duration_s
    load0 = os.getloadavg()
    start, numpy_import = _floor('pass'), _floor('import numpy')
    walls, cpus, walls_pyc, cpus_pyc = [], [], [], []
    walls_rev, cpus_rev, walls_console = [], [], []
    with tempfiles_dir() as tmp:
        # As run from the source tree here (PYTHONDONTWRITEBYTECODE=1: every module of the
        # package is compiled at each start) ...
        env = dict(os.environ)
        for _ in range(args.runs):
            wall, cpu = _whole_command(Path(tmp) / 'r.json', env)
            walls.append(wall)
            cpus.append(cpu)
        # ... and as installed (pip and colcon byte-compile the package): a byte-compiled copy
        # of the package in a temporary folder, so the tree is not touched.
        site = _compiled_copy(Path(tmp), 'site', None)
        env_pyc = dict(env, PYTHONPATH=str(site))
        site_rev = _compiled_copy(Path(tmp), 'rev', args.compare) if args.compare else None
        for _ in range(args.runs):
            wall, cpu = _whole_command(Path(tmp) / 'r.json', env_pyc, cwd=site)
            walls_pyc.append(wall)
            cpus_pyc.append(cpu)
            walls_console.append(_whole_command(Path(tmp) / 'r.json', env_pyc, cwd=site,
                                                console=True)[0])
            if site_rev is not None:  # alternating, so both see the same machine
                wall, cpu = _whole_command(Path(tmp) / 'r_rev.json',
                                           dict(env, PYTHONPATH=str(site_rev)), cwd=site_rev)
                walls_rev.append(wall)
                cpus_rev.append(cpu)
    factor = duration / min(walls)
    factor_pyc = duration / min(walls_pyc)
    trip = joined_trip()
    params = load_settings(params_path)
    hours = trip.duration_s / 3600.0

    def best(fn: object) -> float:
        times = []
        for _ in range(3):
            t0 = time.perf_counter()
            fn(trip, params)  # type: ignore[operator]
            times.append(time.perf_counter() - t0)
        return min(times)

    vec_per_hour = best(replay_vectorized) / hours
    stream_per_hour = best(run_replay) / hours
    load1 = os.getloadavg()
    print(f'# replay of the bundled SYNTHETIC reference trip ({duration:.0f} s): whole command '
          f'{min(walls):.2f} s (CPU {min(cpus):.2f} s) -> real-time factor {factor:.0f} from the '
          f'source tree; byte-compiled as installed {min(walls_pyc):.2f} s (CPU '
          f'{min(cpus_pyc):.2f} s) -> {factor_pyc:.0f} (target >= 4000), as the installed '
          f'console script {min(walls_console):.2f} s -> {duration / min(walls_console):.0f}; '
          'load average '
          f'{load0[0]:.1f} before, {load1[0]:.1f} after, {os.cpu_count()} cores')
    print(f'# floor in this run: python -c pass {start[0]:.3f} s wall ({start[1]:.3f} s CPU), '
          f'python -c "import numpy" {numpy_import[0]:.3f} s ({numpy_import[1]:.3f} s CPU)')
    if walls_rev:
        print(f'# revision {args.compare} (byte-compiled, alternating with this code): whole '
              f'command {min(walls_rev):.2f} s (CPU {min(cpus_rev):.2f} s) -> real-time factor '
              f'{duration / min(walls_rev):.0f}')
    print(f'# on a {trip.duration_s / 60:.0f} min joined trip: vectorised replay '
          f'{vec_per_hour:.3f} s, streaming (message by message) {stream_per_hour:.3f} s per '
          'hour of 10 Hz trip')
    print(json.dumps({'name': 'replay_realtime_factor', 'value': round(factor, 1),
                      'unit': 'trip s / wall s'}))
    print(json.dumps({'name': 'replay_realtime_factor_bytecode', 'value': round(factor_pyc, 1),
                      'unit': 'trip s / wall s'}))
    print(json.dumps({'name': 'replay_command_cpu_bytecode', 'value': round(min(cpus_pyc), 3),
                      'unit': 'CPU s'}))
    print(json.dumps({'name': 'replay_realtime_factor_console_script',
                      'value': round(duration / min(walls_console), 1),
                      'unit': 'trip s / wall s'}))
    print(json.dumps({'name': 'python_start_s', 'value': round(start[0], 3), 'unit': 's'}))
    print(json.dumps({'name': 'python_numpy_import_s', 'value': round(numpy_import[0], 3),
                      'unit': 's'}))
    if walls_rev:
        print(json.dumps({'name': 'replay_realtime_factor_bytecode_compare',
                          'value': round(duration / min(walls_rev), 1),
                          'unit': f'trip s / wall s ({args.compare})'}))
        print(json.dumps({'name': 'replay_command_cpu_bytecode_compare',
                          'value': round(min(cpus_rev), 3), 'unit': f'CPU s ({args.compare})'}))
    print(json.dumps({'name': 'replay_model_time_per_hour', 'value': round(vec_per_hour, 4),
                      'unit': 's per trip hour'}))
    print(json.dumps({'name': 'replay_streaming_time_per_hour',
                      'value': round(stream_per_hour, 4), 'unit': 's per trip hour'}))
    # Bag decoding (bagio: numpy bulk decoding of the MCAP chunks; rosbags message by message
    # as the yardstick), both on the bundled reference trip, best of 3.
    bag = ROOT / 'bags' / 'reference_trip'
    messages = bagio.read_trip(bag).velocity_t_s.size
    decode = []
    for _ in range(3):
        t0 = time.perf_counter()
        bagio.read_trip(bag)
        decode.append(time.perf_counter() - t0)
    import yaml
    meta = yaml.safe_load((bag / 'metadata.yaml').read_text(encoding='utf-8'))
    total = int(meta['rosbag2_bagfile_information']['message_count'])
    print(f'# bag decoding: {total} messages ({messages} velocity) in {min(decode) * 1e3:.0f} ms')
    print(json.dumps({'name': 'bag_decode_throughput', 'value': round(total / min(decode)),
                      'unit': 'messages/s'}))


if __name__ == '__main__':
    main()
