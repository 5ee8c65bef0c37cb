"""Issue 9, by test: a tool killed with SIGKILL at any moment leaves nothing half-written.

Each command-line tool runs as a process on small valid (SYNTHETIC) inputs and is killed with
SIGKILL at seeded random moments spread over its whole run (start-up, reading, computing,
writing, renaming), several times in a row into the same output folder. After every kill:

- every output that is visible (not hidden) is complete and valid: a report parses, a PNG has
  its end chunk, a CSV its header, a bag is readable, a parameters file loads;
- nothing else appeared: only the tool's outputs, and hidden temporaries that follow the
  :mod:`busenergy_ros.tempfiles` naming (``.<name>.busenergy-<pid>-<hex>.tmp*``) of the dead
  process, which the next run removes;
- the inputs are unchanged;
- the outputs of one run appear together: each output of the set a run commits together
  (every output; for ``fleet`` its table, summary and page, the per-trip reports being
  written one by one) is compared with what was there before the kill (by inode: a run
  writes every output into a fresh temporary). Either every one is unchanged or every one
  is new, or a commit journal of the dead process is present (killed between two renames);
  then :func:`busenergy_ros.tempfiles.remove_stale` on the journal's folder (what the next
  run does first) must leave every one new.

Then a run to the end must succeed, write every output, and leave no temporary at all under
the example's folder. ``fleet`` is killed with its whole process group (its Dask workers with
it, as a killed job would be), and the final run uses ``--resume``: its table must equal that
of a clean run.
"""
from __future__ import annotations

import csv
import hashlib
import io
import json
import math
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from busenergy_ros import bagio, tempfiles
from busenergy_ros.core.params import load_params_file, params_to_yaml

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / 'config'
T0 = 1_728_977_400_000_000_000

pytestmark = pytest.mark.slow


def small_trip(n: int, seed: int = 0) -> bagio.TripData:
    """A 10 Hz trip: accelerate, cruise, brake (speed [m/s], power [W] from a crude model)."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * 0.1
    v = np.clip(np.minimum(t * 1.0, (t[-1] - t) * 1.2), 0.0, 12.0)
    v = np.maximum(v + rng.normal(0.0, 0.02, n), 0.0)
    p = 15000.0 * v + 3000.0 * np.gradient(v, t) * v + rng.normal(0.0, 300.0, n)
    return bagio.TripData(velocity_t_s=t, velocity_mps=v, power_t_s=t.copy(), power_w=p)


def small_params(folder: Path, route: str = '') -> Path:
    """A complete parameters file (constant efficiencies; ``route`` as route_file)."""
    path = folder / 'params.yaml'
    values = dict(load_params_file(CONFIG / 'estimator.yaml').values)
    values.update({'powertrain.loss_map_file': '', 'route_file': route})
    path.write_text(params_to_yaml(values), encoding='utf-8')
    return path


def digest(folder: Path) -> dict[str, str]:
    """Relative path -> content hash of every file under ``folder`` (hidden ones too)."""
    out = {}
    for p in sorted(folder.rglob('*')):
        if p.is_file():
            out[str(p.relative_to(folder))] = hashlib.sha1(p.read_bytes()).hexdigest()
    return out


# ---- checking one output -------------------------------------------------------------------

def valid_json(path: Path) -> None:
    def refuse(name: str) -> None:
        raise AssertionError(f'{path}: {name} in JSON')
    data = json.loads(path.read_text(encoding='utf-8'), parse_constant=refuse)
    assert isinstance(data, dict) and data, path


def valid_png(path: Path) -> None:
    raw = path.read_bytes()
    assert raw.startswith(b'\x89PNG\r\n\x1a\n') and raw.endswith(b'IEND\xaeB`\x82'), path


def valid_csv(header: str) -> Callable[[Path], None]:
    def check(path: Path) -> None:
        rows = list(csv.reader(io.StringIO(path.read_text(encoding='utf-8'))))
        assert ','.join(rows[0]) .startswith(header), (path, rows[0])
        assert len(rows) > 1 and all(len(r) == len(rows[0]) for r in rows), path
    return check


def valid_params(path: Path) -> None:
    load_params_file(path)


def valid_bag(path: Path) -> None:
    topics = bagio.read_float64_topics(path, ('/predicted_power',))
    assert len(topics['/predicted_power'][0]) > 0


def valid_parquet(path: Path) -> None:
    import pyarrow.parquet as pq
    assert pq.read_table(path).num_rows > 0


@dataclass
class Case:
    """One tool: how to start it, and what it writes (path under ``out`` -> check)."""

    argv: list[str]
    outputs: dict[str, Callable[[Path], None]]
    kills: int = 3
    group: bool = False        # kill the process group (fleet's workers)
    resume: list[str] | None = None   # argv of the run after the kills (default: argv)
    table: str = ''            # a CSV output that must equal a clean run's
    together: tuple[str, ...] = ()   # outputs committed as one set (default: all)

    def committed_together(self) -> tuple[str, ...]:
        return self.together or tuple(self.outputs)


def case_replay(ins: Path, out: Path) -> Case:
    bag = ins / 'trip'
    bagio.write_trip_bag(bag, small_trip(2000), t0_ns=T0)
    return Case([sys.executable, '-m', 'busenergy_ros', 'replay', str(bag), '--params',
                 str(small_params(ins)), '--report', str(out / 'r.json'), '--plot',
                 str(out / 'r.png'), '--output-bag', str(out / 'pred'), '--quiet'],
                {'r.json': valid_json, 'r.png': valid_png, 'pred': valid_bag})


def case_diagnose(ins: Path, out: Path) -> Case:
    bag = ins / 'trip'
    bagio.write_trip_bag(bag, small_trip(800), t0_ns=T0)
    return Case([sys.executable, '-m', 'busenergy_ros', 'diagnose', str(bag), '--params',
                 str(small_params(ins)), '--report', str(out / 'd.json'), '--learned',
                 str(out / 'learned'), '--quiet'],
                {'d.json': valid_json, 'learned/params.yaml': valid_params})


def case_fit_coastdown(ins: Path, out: Path) -> Case:
    runs = ['asphalt_good_north_1.csv', 'asphalt_good_south_1.csv']
    for name in runs:
        lines = (ROOT / 'bags' / 'coastdown' / name).read_text().splitlines()
        (ins / name).write_text('\n'.join(lines[:1] + lines[1::4]) + '\n')
    (ins / 'RUNS.csv').write_text('file,surface,direction\n' + ''.join(
        f'{n},asphalt_good,{n.split("_")[2]}\n' for n in runs))
    return Case([sys.executable, '-m', 'busenergy_ros', 'fit_coastdown', str(ins / 'RUNS.csv'),
                 '--params', str(CONFIG / 'estimator.yaml'), '--out', str(out)],
                {'coastdown.json': valid_json, 'coastdown_params.yaml': lambda p: None,
                 'coastdown.png': valid_png})


def case_fit_loss_map(ins: Path, out: Path) -> Case:
    return Case([sys.executable, '-m', 'busenergy_ros', 'fit_loss_map',
                 str(ROOT / 'bags' / 'dyno' / 'dyno_points.csv'), '--params',
                 str(CONFIG / 'estimator.yaml'), '--out', str(out)],
                {'loss_map.csv': valid_csv('motor_speed_rad_s,motor_torque_nm,loss_w'),
                 'loss_map.json': valid_json, 'efficiency_map.png': valid_png})


def case_learn_route(ins: Path, out: Path) -> Case:
    bags = []
    for k in range(3):
        bags.append(ins / f'trip{k}')
        bagio.write_trip_bag(bags[-1], small_trip(600, seed=k), t0_ns=T0 + k * 3_600_000_000_000)
    trip = small_trip(600)
    length = float(np.trapezoid(trip.velocity_mps, trip.velocity_t_s))
    s = np.append(np.arange(0.0, length, 10.0), length)
    (ins / 'route.csv').write_text('s_m,elevation_m,speed_limit_mps,stop_dwell_s\n' + ''.join(
        f'{x:.1f},{math.sin(x / 80.0):.2f},13.9,0\n' for x in s))
    return Case([sys.executable, '-m', 'busenergy_ros', 'learn_route', *map(str, bags),
                 '--params', str(small_params(ins, 'route.csv')), '--out', str(out), '--quiet'],
                {'route.csv': valid_csv('s_m,elevation_m,speed_limit_mps,stop_dwell_s'),
                 'params.yaml': valid_params, 'learn_route.json': valid_json})


def case_fleet(ins: Path, out: Path) -> Case:
    params = small_params(ins)
    rows = []
    for k in range(6):
        bagio.write_trip_bag(ins / f'trip{k}', small_trip(1200, seed=k), t0_ns=T0 + k * 10**12)
        rows.append(f'trip{k},{params.name},bus_{k % 2}')
    rows.append(f'no_such_bag,{params.name},bus_0')
    (ins / 'manifest.csv').write_text('bag,params,vehicle_id\n' + '\n'.join(rows) + '\n')
    argv = [sys.executable, '-m', 'busenergy_ros', 'fleet', str(ins / 'manifest.csv'), '--out',
            str(out), '--workers', '1', '--quiet']
    outputs: dict[str, Callable[[Path], None]] = {
        'trips.csv': valid_csv('row,bag,vehicle_id,status'), 'trips.parquet': valid_parquet,
        'fleet.json': valid_json, 'fleet.html': lambda p: None}
    outputs.update({f'reports/{n}.json': valid_json for n in range(1, 7)})
    return Case(argv, outputs, group=True, resume=[*argv, '--resume'], table='trips.csv',
                together=('trips.csv', 'trips.parquet', 'fleet.json', 'fleet.html'))


CASES = {'replay': case_replay, 'diagnose': case_diagnose, 'fit_coastdown': case_fit_coastdown,
         'fit_loss_map': case_fit_loss_map, 'learn_route': case_learn_route,
         'fleet': case_fleet}


def run_to_end(argv: list[str], group: bool) -> float:
    started = time.monotonic()
    proc = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=300,
                          start_new_session=group, check=False)
    assert proc.returncode == 0, proc.stderr
    return time.monotonic() - started


def dead_temporary(name: str) -> bool:
    """True for a temporary of :mod:`busenergy_ros.tempfiles` whose process is gone."""
    owner = tempfiles.owner_pid(name)
    return owner is not None and not tempfiles.pid_alive(owner[1])


def check_after_kill(root: Path, out: Path, case: Case) -> None:
    """Visible outputs complete and valid; hidden ones only dead processes' temporaries."""
    for path in sorted(root.iterdir()):  # temporaries of a not yet existing ``out``
        assert path.name in ('in', 'out', 'reference') or dead_temporary(path.name), path
    if not out.exists():
        return
    for path in sorted(out.rglob('*')):
        parts = path.relative_to(out).parts
        rel = '/'.join(parts)
        hidden = [p for p in parts if p.startswith('.')]
        if hidden:
            assert dead_temporary(hidden[0]), f'hidden file not a dead temporary: {rel}'
        elif rel in case.outputs:
            case.outputs[rel](path)
        elif not (any(k.startswith(rel + '/') for k in case.outputs)      # a folder of them
                  or any(rel.startswith(k + '/') for k in case.outputs)):  # inside a bag
            raise AssertionError(f'stray output after SIGKILL: {rel}')


def identities(out: Path, names: tuple[str, ...]) -> dict[str, tuple[int, int] | None]:
    """Output -> (device, inode), None if missing."""
    def ident(path: Path) -> tuple[int, int] | None:
        try:
            st = path.lstat()
        except FileNotFoundError:
            return None
        return st.st_dev, st.st_ino
    return {name: ident(out / name) for name in names}


def dead_journals(root: Path) -> list[Path]:
    return [p for p in root.rglob('.*') if dead_temporary(p.name)
            and (tempfiles.owner_pid(p.name) or ('', 0))[0] == tempfiles.JOURNAL]


def check_set_together(root: Path, out: Path, case: Case,
                       before: dict[str, tuple[int, int] | None]) -> bool:
    """All of the set unchanged or all new (after rolling a dead journal forward).

    Returns:
        True if a journal of the killed run had to be rolled forward.
    """
    names = case.committed_together()
    journals = dead_journals(root)
    for journal in journals:
        tempfiles.remove_stale(journal.parent)
    after = identities(out, names)
    changed = {name: after[name] != before[name] for name in names}
    if journals:
        assert all(changed.values()), f'roll-forward left a torn set: {changed}'
    else:
        assert len(set(changed.values())) == 1, f'outputs of different runs: {changed}'
    return bool(journals)


@pytest.mark.parametrize('tool', sorted(CASES))
def test_sigkill_at_random_moments_leaves_nothing_half_written(tmp_path: Path,
                                                                tool: str) -> None:
    ins, out = tmp_path / 'in', tmp_path / 'out'
    ins.mkdir()
    case = CASES[tool](ins, out)
    inputs = digest(ins)
    rng = np.random.default_rng(sorted(CASES).index(tool) + 9)

    rolled_forward = 0

    def kill_after(delay_s: float) -> None:
        nonlocal rolled_forward
        before = identities(out, case.committed_together())
        proc = subprocess.Popen(case.argv, cwd=ROOT, stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL, start_new_session=case.group)
        time.sleep(delay_s)
        if case.group:
            os.killpg(proc.pid, signal.SIGKILL)
        else:
            proc.send_signal(signal.SIGKILL)
        proc.wait()
        if case.group:  # the workers die with the group; wait until they are gone
            deadline = time.monotonic() + 10.0
            while time.monotonic() < deadline:
                try:
                    os.killpg(proc.pid, 0)
                except ProcessLookupError:
                    break
                time.sleep(0.05)
        rolled_forward += check_set_together(tmp_path, out, case, before)
        check_after_kill(tmp_path, out, case)
        assert digest(ins) == inputs, 'an input changed'

    # Killed before the output folder exists (start-up, reading, ... ); then a complete run
    # (how long the tool takes here; its table is the reference); then killed at moments
    # spread over a whole run, now replacing the tool's own outputs.
    kill_after(float(rng.uniform(0.3, 2.0)))
    duration_s = run_to_end(case.argv, case.group)
    reference = (out / case.table).read_text() if case.table else ''
    for delay_s in rng.uniform(0.05, 1.1, size=case.kills - 1) * duration_s:
        kill_after(float(delay_s))
    before = identities(out, case.committed_together())
    run_to_end(case.resume or case.argv, case.group)
    after = identities(out, case.committed_together())
    assert all(after[n] != before[n] for n in after), 'a complete run left an old output'
    for rel, check in case.outputs.items():
        check(out / rel)
    left = [str(p.relative_to(tmp_path)) for p in tmp_path.rglob('*') if '.tmp' in p.name]
    assert not left, f'temporaries left after a complete run: {left}'
    assert digest(ins) == inputs
    if case.table:
        assert (out / case.table).read_text() == reference
    print(f'{tool}: {rolled_forward} of {case.kills} kills landed between two renames')
