"""Issue 9, by test: every command-line tool succeeds with a valid report or refuses in one line.

For each tool (``replay``, ``diagnose``, ``fit_coastdown``, ``fit_loss_map``, ``learn_route``,
``fleet``) hypothesis generates inputs by mutating small valid ones (a short generated trip,
the bundled parameters, route, loss map, coastdown runs and dynamometer points, all
SYNTHETIC), so that most examples get past the first check and reach deep code. The property:

- exit 0, and every output the tool promises is there and valid (JSON with finite numbers and
  the CONTRACT keys, CSV headers, a parameters file that loads), no hidden temporary left, no
  input changed; or
- exit 2 with exactly one stderr line (a Python warning counts as a line) that names the
  offending input, and not a single file added, removed or changed anywhere under the
  example's folder (hidden temporaries included).

Anything else (a traceback, exit 1, two lines) fails the test with the falsifying example.

The tools run in-process through their ``main(argv)`` (stderr and warnings captured), which is
what ``python -m busenergy_ros <tool>`` calls; one subprocess case per tool checks that the
in-process runs are faithful. Bounded: profile ``ci`` (the default: derandomized, so CI is
reproducible; ``BUSENERGY_HYPOTHESIS_PROFILE=dev`` explores with random seeds and 4x the
examples) keeps the file under ~3 minutes on the 2-core machine.
"""
from __future__ import annotations

import contextlib
import csv
import hashlib
import io
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import traceback
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, Phase, event, example, given, settings
from hypothesis.control import currently_in_test_context
from hypothesis import strategies as st
from rosbags.rosbag2 import StoragePlugin, Writer

from busenergy_ros import bagio, cdr
from busenergy_ros.core.params import load_params_file
from busenergy_ros.tools import (diagnose, fit_coastdown, fit_loss_map, fleet, learn_route,
                                 replay)

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / 'config'
T0 = 1_728_977_400_000_000_000  # 2024-10-15 07:30 UTC

# ci: no shrinking (a falsifying example is printed as found; shrinking these slow examples
# can take many minutes); dev: random seeds and shrinking.
settings.register_profile(
    'ci', max_examples=10, deadline=None, derandomize=True, database=None,
    phases=[Phase.explicit, Phase.reuse, Phase.generate],
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                           HealthCheck.filter_too_much])
settings.register_profile('dev', parent=settings.get_profile('ci'), derandomize=False,
                          phases=list(Phase))
PROFILE = os.environ.get('BUSENERGY_HYPOTHESIS_PROFILE', 'ci')
SCALE = 4 if PROFILE == 'dev' else 1


def examples(n: int) -> Any:
    """``settings`` of one test: the profile's, with ``n`` examples (x4 in ``dev``)."""
    return settings(settings.get_profile(PROFILE), max_examples=n * SCALE)


# ============================================================================================
# Running a tool and checking the property
# ============================================================================================

@dataclass
class Run:
    """What one tool run did."""

    code: int
    stderr: list[str]
    stdout: str
    crash: str = ''


def run_inprocess(main: Callable[[list[str]], int], argv: Sequence[str]) -> Run:
    """``main(argv)`` as ``python -m busenergy_ros`` runs it, stderr and warnings captured.

    An exception that escapes ``main`` is what the interpreter would print as a traceback and
    exit 1 on; a warning is what it would print on stderr (the default filters: deprecation
    warnings of libraries are not shown).
    """
    err, out = io.StringIO(), io.StringIO()
    crash = ''
    with warnings.catch_warnings(record=True) as caught, contextlib.redirect_stderr(err), \
            contextlib.redirect_stdout(out):
        warnings.simplefilter('always')
        try:
            code = main(list(argv))
        except SystemExit as exc:
            code = exc.code if isinstance(exc.code, int) else 1
        except Exception:  # noqa: BLE001 - a crash is a finding, reported with its traceback
            code, crash = 1, traceback.format_exc()
    lines = [x for x in err.getvalue().splitlines() if x.strip()]
    lines += [f'{w.category.__name__}: {w.message}' for w in caught
              if not issubclass(w.category, (DeprecationWarning, PendingDeprecationWarning))]
    return Run(int(code), lines, out.getvalue(), crash)


def run_subprocess(tool: str, argv: Sequence[str], timeout_s: float = 180.0) -> Run:
    """The tool as a user starts it: ``python -m busenergy_ros <tool> ...``."""
    proc = subprocess.run([sys.executable, '-m', 'busenergy_ros', tool, *argv], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout_s,
                          env={**os.environ, 'PYTHONWARNINGS': 'default'})
    lines = [x for x in proc.stderr.splitlines() if x.strip()]
    crash = proc.stderr if 'Traceback' in proc.stderr else ''
    return Run(proc.returncode, lines, proc.stdout, crash)


def snapshot(folder: Path) -> dict[str, str]:
    """Every path under ``folder`` (hidden ones too) -> content hash ('dir' for folders)."""
    out: dict[str, str] = {}
    for dirpath, dirnames, filenames in os.walk(folder):
        for name in dirnames:
            out[os.path.relpath(os.path.join(dirpath, name), folder)] = 'dir'
        for name in filenames:
            path = os.path.join(dirpath, name)
            with open(path, 'rb') as handle:
                out[os.path.relpath(path, folder)] = hashlib.sha1(handle.read()).hexdigest()
    return out


def hidden_temporaries(folder: Path) -> list[str]:
    """Hidden temporaries (``.*.tmp*``) anywhere under ``folder``."""
    return sorted(str(p.relative_to(folder)) for p in folder.rglob('.*')
                  if '.tmp' in p.name)


def finite_json(path: Path) -> Any:
    """Parse a JSON output; NaN, Infinity or a non-finite number fails the test."""
    def refuse(name: str) -> Any:
        raise AssertionError(f'{path}: non-finite JSON constant {name}')
    data = json.loads(path.read_text(encoding='utf-8'), parse_constant=refuse)

    def walk(node: Any, key: str) -> None:
        if isinstance(node, float):
            assert math.isfinite(node), f'{path}: {key} = {node}'
        elif isinstance(node, dict):
            for k, v in node.items():
                walk(v, f'{key}.{k}')
        elif isinstance(node, list):
            for i, v in enumerate(node):
                walk(v, f'{key}[{i}]')
    walk(data, '')
    return data


def number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def check_property(run: Run, root: Path, before: dict[str, str], names: Sequence[str],
                   validate: Callable[[], None]) -> None:
    """Exit 0 with valid outputs, or exit 2, one line naming an input, nothing written.

    Args:
        run: The run.
        root: The example's folder (inputs and outputs under it).
        before: :func:`snapshot` of ``root`` before the run.
        names: Names one of which the error line must contain (the inputs the example
            changed, or every input and option when it changed none).
        validate: Checks the outputs of a successful run.
    """
    if currently_in_test_context():  # the outcomes, for --hypothesis-show-statistics
        event(f'exit {run.code}' + (f': {run.stderr[0][-90:]}' if run.code == 2 and run.stderr
                                    else ''))
    assert not run.crash, run.crash
    after = snapshot(root)
    if run.code == 2:
        assert len(run.stderr) == 1, run.stderr
        line = run.stderr[0]
        assert 'Traceback' not in line
        assert any(n in line for n in names), (line, names)
        assert '.tmp' not in line, line
        assert after == before, sorted(set(after.items()) ^ set(before.items()))
        return
    assert run.code == 0, (run.code, run.stderr)
    assert not hidden_temporaries(root), hidden_temporaries(root)
    changed = [k for k, v in before.items() if after.get(k) != v and not k.startswith('out')]
    assert not changed, f'inputs changed: {changed}'
    validate()


# ============================================================================================
# Inputs: small valid ones, and the mutations
# ============================================================================================

#: Values that are never physical somewhere: NaN, infinities, huge, negative, subnormal.
SPECIAL = [math.nan, math.inf, -math.inf, 1e9, -1e9, 1e300, -5.0, -0.0, 5e-324, 1e-300]
#: Cell texts of a CSV that are not a usable number (or are extreme).
BAD_CELLS = ['nan', 'NaN', 'inf', '-inf', '', ' ', 'abc', '1e300', '-1e300', '1e9', '-1e9',
             '0x10', '1,5', '--1', '1e', '\u00e9']


def base_trip(n: int, seed: int) -> dict[str, np.ndarray]:
    """A 10 Hz trip: accelerate, cruise, brake; crude power with a little noise (SYNTHETIC).

    The power is a 15 t bus's road load and inertia (``F v``, no losses), so it regenerates
    while braking as a bus does: a power that stays positive through a 1.2 m/s^2 braking is
    what a logger of magnitudes writes, and ``diagnose`` rightly refuses it
    (``plausibility.EnergyCheck.regen_missing``; hypothesis found that with the crude
    ``15000 v + 3000 a v`` of before).
    """
    rng = np.random.default_rng(seed)
    t = np.arange(n) * 0.1
    v = np.clip(np.minimum(t * 1.0, (t[-1] - t) * 1.2), 0.0, 12.0)
    v = np.maximum(v + rng.normal(0.0, 0.02, n), 0.0)
    p = (1300.0 + 15300.0 * np.gradient(v, t)) * v + rng.normal(0.0, 300.0, n)
    return {'t': t, 'v': v, 'p': p}


@dataclass
class BagSpec:
    """A trip bag to write: what the valid trip is and what was done to it."""

    n: int = 300
    seed: int = 0
    mutations: list[tuple[str, Any]] = field(default_factory=list)
    storage: str = 'mcap'

    @property
    def changed(self) -> bool:
        return bool(self.mutations) or self.storage != 'mcap'


def _serialize(msgtype: str, **fields: Any) -> bytes:
    store = bagio.typestore()
    return bytes(store.serialize_cdr(store.types[msgtype](**fields), msgtype))


def _stamp(ns: int) -> Any:
    store = bagio.typestore()
    sec, nsec = divmod(int(ns), 1_000_000_000)
    return store.types['builtin_interfaces/msg/Time'](sec=sec, nanosec=nsec)


def _header(ns: int, frame: str = 'x') -> Any:
    return bagio.typestore().types['std_msgs/msg/Header'](stamp=_stamp(ns), frame_id=frame)


def write_bag(path: Path, spec: BagSpec) -> Path:
    """Write ``spec`` as a rosbag2 directory (or, for some mutations, something that is not)."""
    trip = base_trip(spec.n, spec.seed)
    t, v, p = trip['t'], trip['v'].copy(), trip['p'].copy()
    rng = np.random.default_rng(spec.seed + 1)
    log_ns = (T0 + np.round(t * 1e9)).astype(np.int64)
    stamp_ns = log_ns.copy()
    p_log = log_ns.copy()
    keep_v = np.ones(spec.n, bool)
    keep_p = np.ones(spec.n, bool)
    topics = {'velocity': bagio.TWIST_STAMPED, 'power': bagio.FLOAT64}
    weather: dict[str, float] = {}
    extra: list[str] = []
    battery: float | None = None
    corrupt: list[tuple[str, Any]] = []
    for kind, arg in spec.mutations:
        if kind == 'speed_values':
            idx, value = arg
            v[[i % spec.n for i in idx]] = value
        elif kind == 'power_values':
            idx, value = arg
            p[[i % spec.n for i in idx]] = value
        elif kind == 'all_speed':
            v[:] = arg
        elif kind == 'stamp_zero':
            stamp_ns[[i % spec.n for i in arg]] = 0
        elif kind == 'stamp_shift':  # one stamp far in the future or the past
            i, shift_s = arg
            stamp_ns[i % spec.n] += int(shift_s * 1e9)
        elif kind == 'stamp_backwards':
            i = arg % spec.n
            stamp_ns[i:] -= int(5e9)
        elif kind == 'duplicate':
            i = arg % spec.n
            stamp_ns[i] = stamp_ns[i - 1] if i else stamp_ns[i]
        elif kind == 'gap':
            i, length = arg
            keep_v[i % spec.n:(i % spec.n) + length] = False
        elif kind == 'power_gap':
            i, length = arg
            keep_p[i % spec.n:(i % spec.n) + length] = False
        elif kind == 'power_count':
            keep_p[arg:] = False
        elif kind == 'power_log_shift':
            p_log = p_log + int(arg * 1e9)
        elif kind == 'drop':
            topics.pop(arg, None)
        elif kind == 'type':
            topics[arg[0]] = arg[1]
        elif kind == 'weather':
            weather[arg[0]] = arg[1]
        elif kind == 'battery':
            battery = arg
        elif kind == 'extra_topic' and arg not in extra:
            extra.append(arg)
        else:
            corrupt.append((kind, arg))
    # builtin_interfaces/Time holds an int32 of seconds: shifted stamps stay representable
    stamp_ns = np.clip(stamp_ns, 0, (2**31 - 1) * 1_000_000_000)
    streams: list[tuple[str, str, list[tuple[int, bytes]]]] = []
    if 'velocity' in topics:
        mtype = topics['velocity']
        msgs = []
        for k in np.flatnonzero(keep_v).tolist():
            if mtype == bagio.TWIST_STAMPED:
                data = bagio.encode_twist_stamped(int(stamp_ns[k]), float(v[k]))
            elif mtype == 'geometry_msgs/msg/Twist':
                store = bagio.typestore()
                vec = store.types['geometry_msgs/msg/Vector3']
                data = _serialize(mtype, linear=vec(x=float(v[k]), y=0.0, z=0.0),
                                  angular=vec(x=0.0, y=0.0, z=0.0))
            else:
                data = _serialize(bagio.FLOAT64, data=float(v[k]))
            msgs.append((int(log_ns[k]), data))
        streams.append((bagio.VELOCITY_TOPIC, mtype, msgs))
    if 'power' in topics:
        mtype = topics['power']
        msgs = []
        for k in np.flatnonzero(keep_p).tolist():
            if mtype == bagio.FLOAT64:
                data = cdr.encode_float64(float(p[k]))
            elif mtype == 'std_msgs/msg/Float32':
                data = _serialize(mtype, data=float(np.float32(p[k])) if math.isfinite(p[k])
                                  else float(p[k]))
            else:
                data = _serialize(mtype, data=int(np.clip(np.nan_to_num(p[k]), -2**31, 2**31 - 1)))
            msgs.append((int(p_log[k]), data))
        streams.append((bagio.POWER_TOPIC, mtype, msgs))
    for topic, value in weather.items():
        mtype = bagio.INPUT_TOPICS[topic]
        msgs = [(int(log_ns[k]), bagio.encode_scalar_with_variance(int(log_ns[k]), value))
                for k in range(0, spec.n, 10)]
        streams.append((topic, mtype, msgs))
    if battery is not None:
        msgs = []
        for k in range(0, spec.n, 10):
            nan = math.nan
            msgs.append((int(log_ns[k]), _serialize(
                bagio.BATTERY_STATE, header=_header(int(log_ns[k]), 'battery'), voltage=650.0,
                temperature=nan, current=nan, charge=nan, capacity=nan, design_capacity=nan,
                percentage=battery, power_supply_status=0, power_supply_health=0,
                power_supply_technology=0, present=True, cell_voltage=np.zeros(0, np.float32),
                cell_temperature=np.zeros(0, np.float32), location='', serial_number='')))
        streams.append((bagio.BATTERY_TOPIC, bagio.BATTERY_STATE, msgs))
    for topic in extra:
        streams.append((topic, 'std_msgs/msg/String',
                        [(int(log_ns[k]), _serialize('std_msgs/msg/String', data='x' * k))
                         for k in range(0, spec.n, 25)]))
    plugin = StoragePlugin.MCAP if spec.storage == 'mcap' else StoragePlugin.SQLITE3
    events = sorted((t_ns, i, j) for i, (_, _, msgs) in enumerate(streams)
                    for j, (t_ns, _) in enumerate(msgs))
    with Writer(path, version=9, storage_plugin=plugin) as writer:
        conns = [writer.add_connection(topic, mtype, typestore=bagio.typestore())
                 for topic, mtype, _ in streams]
        for _, i, j in events:
            t_ns, data = streams[i][2][j]
            writer.write(conns[i], t_ns, data)
    for kind, arg in corrupt:
        if not path.is_dir():
            break
        data_files = sorted(f for f in path.iterdir() if f.name != 'metadata.yaml')
        if kind == 'truncate':
            for f in data_files:
                raw = f.read_bytes()
                f.write_bytes(raw[:int(len(raw) * arg)])
        elif kind == 'flip':
            for f in data_files:
                raw = bytearray(f.read_bytes())
                if not raw:  # truncated to nothing before: no byte to flip
                    continue
                for pos in rng.integers(0, len(raw), size=arg).tolist():
                    raw[pos] ^= 0xFF
                f.write_bytes(bytes(raw))
        elif kind == 'metadata':
            (path / 'metadata.yaml').write_bytes(arg)
        elif kind == 'no_data':
            for f in data_files:
                f.unlink()
        elif kind == 'not_a_bag':
            shutil.rmtree(path)
            if arg is not None:
                path.write_bytes(arg)
            else:
                path.mkdir()
    return path


def chance(p: float) -> Any:
    """True with probability ``p`` (in tenths; shrinks to False). ``st.floats(0, 1) < p`` is
    not that: hypothesis draws the bounds and other edge values far more often."""
    k = round(10 * p)
    return st.sampled_from([False] * (10 - k) + [True] * k)


INDICES = st.lists(st.integers(0, 10_000), min_size=1, max_size=8)
BAG_MUTATION = st.one_of(
    st.tuples(st.just('speed_values'), st.tuples(INDICES, st.sampled_from(SPECIAL))),
    st.tuples(st.just('power_values'), st.tuples(INDICES, st.sampled_from(SPECIAL))),
    st.tuples(st.just('all_speed'), st.sampled_from([math.nan, 1e9, -3.0, 0.0, 1e-12])),
    st.tuples(st.just('stamp_zero'), INDICES),
    st.tuples(st.just('stamp_shift'), st.tuples(st.integers(0, 10_000),
                                                st.sampled_from([3.0, 1e6, -1e6, -3.0, 4e8,
                                                                 -1.7e9]))),
    st.tuples(st.just('stamp_backwards'), st.integers(0, 10_000)),
    st.tuples(st.just('duplicate'), st.integers(0, 10_000)),
    st.tuples(st.just('gap'), st.tuples(st.integers(0, 10_000), st.integers(1, 250))),
    st.tuples(st.just('power_gap'), st.tuples(st.integers(0, 10_000), st.integers(1, 250))),
    st.tuples(st.just('power_count'), st.integers(0, 3)),
    st.tuples(st.just('power_log_shift'), st.sampled_from([0.05, -2.0, 30.0, 1e5])),
    st.tuples(st.just('drop'), st.sampled_from(['velocity', 'power'])),
    st.tuples(st.just('type'), st.sampled_from([
        ('velocity', 'geometry_msgs/msg/Twist'), ('velocity', bagio.FLOAT64),
        ('power', 'std_msgs/msg/Float32'), ('power', 'std_msgs/msg/Int32')])),
    st.tuples(st.just('weather'), st.tuples(
        st.sampled_from([bagio.TEMPERATURE_TOPIC, bagio.PRESSURE_TOPIC, bagio.HUMIDITY_TOPIC]),
        st.sampled_from([15.0, 101325.0, 0.5, *SPECIAL]))),
    st.tuples(st.just('battery'), st.sampled_from([0.8, 1.5, -0.2, math.nan, math.inf])),
    st.tuples(st.just('extra_topic'), st.sampled_from(['/other', '/velocity_raw'])),
    st.tuples(st.just('truncate'), st.floats(0.0, 0.98)),
    st.tuples(st.just('flip'), st.integers(1, 40)),
    st.tuples(st.just('metadata'), st.sampled_from([b'', b'\xff\xfe\x00garbage', b'a: [1\n',
                                                    b'rosbag2_bagfile_information: 3\n'])),
    st.tuples(st.just('no_data'), st.none()),
    st.tuples(st.just('not_a_bag'), st.sampled_from([None, b'', b'\x00' * 64])),
)


@st.composite
def bag_specs(draw: Any, mutate: float = 0.7, short: bool = True) -> BagSpec:
    """A trip bag: mostly the valid trip, often with one to three mutations."""
    n = draw(st.one_of(st.integers(150, 400), st.integers(2, 20)) if short
             else st.integers(150, 400))
    seed = draw(st.integers(0, 3))
    mutations = (draw(st.lists(BAG_MUTATION, min_size=1, max_size=3))
                 if draw(chance(mutate)) else [])
    storage = draw(st.sampled_from(['mcap'] * 5 + ['sqlite3']))
    return BagSpec(n, seed, mutations, storage)


# ---- parameters ----------------------------------------------------------------------------

def small_params() -> dict[str, Any]:
    """A complete, small parameters set (constant efficiencies, no route) as a nested dict."""
    return {'vehicle': {'mass_kg': 15000.0, 'frontal_area_m2': 8.0, 'drag_coefficient': 0.7,
                        'rolling_resistance_coefficient': 0.008, 'wheel_radius_m': 0.5,
                        'gear_ratio': 10.0},
            'powertrain': {'loss_map_file': '', 'drive_efficiency': 0.9,
                           'regen_efficiency': 0.85}}


PARAM_KEYS = ['vehicle.mass_kg', 'vehicle.frontal_area_m2', 'vehicle.drag_coefficient',
              'vehicle.wheel_radius_m', 'vehicle.gear_ratio', 'powertrain.drive_efficiency',
              'powertrain.max_regen_power_w', 'powertrain.aux_power_w', 'adaptation.enabled',
              'estimator.max_abs_power_w', 'estimator.filter_window_samples', 'route_file',
              'vehicle_id', 'route.grade_smoothing_m', 'environment.headwind_mps']
WRONG_VALUES = ['abc', '', None, True, 12000, -1.0, 0.0, 1e30, -1e30, [1.0, 2.0],
                {'x': 1.0}, '1.0e6', 'nan', '.nan', '.inf', 3, 1e-300]
PARAM_MUTATION = st.one_of(
    st.tuples(st.just('set'), st.tuples(st.sampled_from(PARAM_KEYS),
                                        st.sampled_from(WRONG_VALUES))),
    st.tuples(st.just('unknown'), st.sampled_from(['vehicle.mass', 'vehicel.mass_kg',
                                                   'foo', 'powertrain.drive_efficency'])),
    st.tuples(st.just('missing'), st.sampled_from(['vehicle.mass_kg', 'vehicle.gear_ratio',
                                                   'vehicle.frontal_area_m2'])),
    st.tuples(st.just('text'), st.sampled_from([
        b'', b'\xff\xfe\x00\x01', b'estimator:\n  ros__parameters: {vehicle: {mass_kg: \xe9}}\n',
        b'estimator: [unclosed\n', b'- 1\n- 2\n', b'other_node:\n  ros__parameters: {}\n',
        b'estimator:\n  ros__parameters: 3\n'])),
    st.tuples(st.just('exp_float'), st.sampled_from(['vehicle.mass_kg: 1.5e4',
                                                     'estimator.max_abs_power_w: 1.0e6'])),
    st.tuples(st.just('wildcard'), st.none()),
)


@dataclass
class ParamsSpec:
    """A parameters file: the small valid set and what was done to it."""

    mutations: list[tuple[str, Any]] = field(default_factory=list)
    files: dict[str, str] = field(default_factory=dict)   # dotted key -> file name beside it

    @property
    def changed(self) -> bool:
        return bool(self.mutations)


def _set_dotted(tree: dict[str, Any], key: str, value: Any) -> None:
    *parents, leaf = key.split('.')
    node = tree
    for part in parents:
        node = node.setdefault(part, {})
        if not isinstance(node, dict):
            return
    node[leaf] = value


def _del_dotted(tree: dict[str, Any], key: str) -> None:
    *parents, leaf = key.split('.')
    node = tree
    for part in parents:
        node = node.get(part, {})
    node.pop(leaf, None)


def write_params(path: Path, spec: ParamsSpec, base: dict[str, Any] | None = None) -> Path:
    """Write ``spec`` as a ROS 2 parameters YAML."""
    tree = json.loads(json.dumps(base if base is not None else small_params()))
    for key, name in spec.files.items():
        _set_dotted(tree, key, name)
    node = 'estimator'
    raw: bytes | None = None
    lines: list[str] = []
    for kind, arg in spec.mutations:
        if kind == 'set':
            _set_dotted(tree, arg[0], arg[1])
        elif kind == 'unknown':
            _set_dotted(tree, arg, 1.0)
        elif kind == 'missing':
            _del_dotted(tree, arg)
        elif kind == 'text':
            raw = arg
        elif kind == 'exp_float':
            lines.append(arg)
        elif kind == 'wildcard':
            node = '/**'
    if raw is not None:
        path.write_bytes(raw)
        return path
    sentinels = {}
    for k, line in enumerate(lines):  # a float as rcl reads it, written as PyYAML would not
        key, value = line.split(': ')
        sentinel = 987654.125 + k
        _set_dotted(tree, key, sentinel)
        sentinels[repr(sentinel)] = value
    text = yaml.safe_dump({node: {'ros__parameters': tree}}, sort_keys=False)
    for sentinel, value in sentinels.items():
        text = text.replace(sentinel, value)
    path.write_text(text, encoding='utf-8')
    return path


@st.composite
def params_specs(draw: Any, mutate: float = 0.4) -> ParamsSpec:
    mutations = (draw(st.lists(PARAM_MUTATION, min_size=1, max_size=2))
                 if draw(chance(mutate)) else [])
    return ParamsSpec(mutations)


# ---- CSV files -----------------------------------------------------------------------------

CSV_MUTATION = st.one_of(
    st.tuples(st.just('cell'), st.tuples(st.integers(0, 10_000), st.integers(0, 9),
                                         st.sampled_from(BAD_CELLS))),
    st.tuples(st.just('scale'), st.tuples(st.integers(0, 9),
                                          st.sampled_from([-1.0, 1e3, 1e6, 1e-6, 0.0]))),
    st.tuples(st.just('header'), st.sampled_from(['drop', 'rename', 'swap', 'duplicate',
                                                  'extra', 'empty', 'upper', 'spaces',
                                                  'bom'])),
    st.tuples(st.just('rows'), st.sampled_from(['none', 'one', 'two', 'blank', 'short',
                                                'long', 'reverse', 'shuffle', 'duplicate',
                                                'truncate'])),
    st.tuples(st.just('bytes'), st.sampled_from([b'', b'\xff\xfe\x00', b'\x89PNG\r\n\x1a\n',
                                                 b'a\x00b\n', b'\xe9'])),
)


def mutate_csv(rows: list[list[str]], mutations: Sequence[tuple[str, Any]],
               seed: int = 0) -> bytes:
    """The CSV ``rows`` (header first) after ``mutations``, as bytes."""
    header, data = list(rows[0]), [list(r) for r in rows[1:]]
    rng = np.random.default_rng(seed)
    tail = b''
    prefix = b''
    for kind, arg in mutations:
        full = [row for row in data if row]
        if kind == 'cell' and full:
            r, c, text = arg
            row = full[r % len(full)]
            row[c % len(row)] = text
        elif kind == 'scale' and full:
            c, factor = arg
            for row in full:
                k = c % len(row)
                with contextlib.suppress(ValueError):
                    row[k] = repr(float(row[k]) * factor) if row[k].strip() else row[k]
        elif kind == 'header' and header:
            if arg == 'drop':
                k = len(header) - 1
                header.pop(k)
                data = [r[:k] + r[k + 1:] for r in data]
            elif arg == 'rename':
                header[0] = header[0] + 'x'
            elif arg == 'swap' and len(header) > 1:
                header[0], header[1] = header[1], header[0]
            elif arg == 'duplicate':
                header.append(header[0])
                data = [r + r[:1] for r in data]
            elif arg == 'extra':
                header.append('comment')
                data = [r + ['x'] for r in data]
            elif arg == 'empty':
                header = []
            elif arg == 'upper':
                header = [h.upper() for h in header]
            elif arg == 'spaces':
                header = [f' {h} ' for h in header]
            elif arg == 'bom':
                prefix = b'\xef\xbb\xbf'
        elif kind == 'rows':
            if arg == 'none':
                data = []
            elif arg == 'one':
                data = data[:1]
            elif arg == 'two':
                data = data[:2]
            elif arg == 'blank' and data:
                data.insert(len(data) // 2, [])
            elif arg == 'short' and data:
                data[len(data) // 2] = data[len(data) // 2][:1]
            elif arg == 'long' and data:
                data[0] = data[0] + ['1', '2']
            elif arg == 'reverse':
                data = data[::-1]
            elif arg == 'shuffle':
                data = [data[i] for i in rng.permutation(len(data))]
            elif arg == 'duplicate' and data:
                data.insert(1, list(data[0]))
            elif arg == 'truncate':
                tail = b'TRUNCATE'
        elif kind == 'bytes':
            if arg == b'\xe9' and data:
                tail = b'\xe9'
            else:
                return arg
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator='\n')
    writer.writerow(header)
    writer.writerows(data)
    raw = prefix + buf.getvalue().encode('utf-8')
    if tail == b'TRUNCATE':
        raw = raw[:max(len(raw) - 7, 1)]
    elif tail:
        raw = raw[:len(raw) // 2] + tail + raw[len(raw) // 2:]
    return raw


def csv_mutations(p: float = 0.6) -> Any:
    """Zero (with probability 1 - p) to three CSV mutations."""
    return chance(p).flatmap(
        lambda u: st.lists(CSV_MUTATION, min_size=1, max_size=3) if u else st.just([]))


def read_rows(path: Path) -> list[list[str]]:
    with path.open(newline='', encoding='utf-8') as handle:
        return [r for r in csv.reader(handle)]


def route_rows(length_m: float, step_m: float = 25.0, stop: bool = True) -> list[list[str]]:
    """A gently graded route of ``length_m`` (with a stop in the middle if ``stop``)."""
    s = np.arange(0.0, length_m, step_m)
    # The end, written to 0.1 m like every row: not within 0.1 m of the last grid point
    # (hypothesis found a length of 180.03 m written as "180.0" twice: a route file that the
    # tools rightly refuse).
    s = np.append(s[s < length_m - 0.1], length_m)
    rows = [['s_m', 'elevation_m', 'speed_limit_mps', 'stop_dwell_s']]
    for k, x in enumerate(s):
        dwell = 20.0 if stop and k == len(s) // 2 else 0.0
        rows.append([f'{x:.1f}', f'{2.0 * math.sin(x / 100.0):.2f}', '13.9', f'{dwell:g}'])
    return rows


def trip_distance_m(spec: BagSpec) -> float:
    trip = base_trip(spec.n, spec.seed)
    return float(np.trapezoid(trip['v'], trip['t']))


# ---- one example's folder ------------------------------------------------------------------

@pytest.fixture(scope='module')
def base_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp('properties')


def fresh(base: Path) -> Path:
    """A new empty folder for one example."""
    return Path(tempfile.mkdtemp(dir=base, prefix='ex'))


def replay_report_ok(path: Path) -> dict[str, Any]:
    """A replay report: CONTRACT section 5 keys, finite numbers where numbers are due."""
    r = finite_json(path)
    for key in ('bag', 'duration_s', 'distance_m', 'samples', 'energy', 'power',
                'energy_to_go', 'rejected_samples'):
        assert key in r, key
    assert number(r['duration_s']) and r['duration_s'] >= 0
    assert number(r['distance_m']) and r['distance_m'] >= 0
    assert isinstance(r['samples'], int) and r['samples'] >= 2
    assert isinstance(r['rejected_samples'], int) and r['rejected_samples'] >= 0
    e = r['energy']
    for key in ('measured_discharged_kwh', 'measured_regenerated_kwh',
                'predicted_discharged_kwh', 'predicted_regenerated_kwh',
                'discharged_error_pct', 'regenerated_error_pct', 'net_error_pct'):
        assert key in e, key
        assert e[key] is None or number(e[key]), (key, e[key])
    for key in ('predicted_discharged_kwh', 'predicted_regenerated_kwh'):
        assert number(e[key]) and e[key] >= 0, (key, e[key])
    if r['power'] is not None:
        for key in ('rmse_kw', 'mae_kw', 'r2'):
            assert key in r['power'] and (r['power'][key] is None or number(r['power'][key]))
    if r['energy_to_go'] is not None:
        for key in ('mae_pct_of_trip', 'band_coverage'):
            assert key in r['energy_to_go'], key
    return r


# ============================================================================================
# replay
# ============================================================================================

@st.composite
def replay_cases(draw: Any) -> dict[str, Any]:
    return {'bag': draw(bag_specs(mutate=0.5)), 'params': draw(params_specs(0.15)),
            'route': draw(st.sampled_from([None, 'route', 'route', 'params_route'])),
            'route_mut': draw(csv_mutations(0.3)),
            'loss_map': draw(st.booleans()), 'loss_mut': draw(csv_mutations(0.25)),
            'output_bag': draw(st.booleans()), 'plot': draw(st.integers(0, 9)) == 0}


def _replay_example(base: Path, case: dict[str, Any]) -> tuple[Path, list[str], list[str],
                                                                Callable[[], None]]:
    root = fresh(base)
    ins = root / 'in'
    ins.mkdir()
    bag_spec: BagSpec = case['bag']
    bag = write_bag(ins / 'trip_bag', bag_spec)
    names: list[str] = ['trip_bag'] if bag_spec.changed else []
    pspec: ParamsSpec = case['params']
    route_text = mutate_csv(route_rows(max(trip_distance_m(bag_spec), 10.0)),
                            case['route_mut'])
    if case['route'] is not None:
        (ins / 'the_route.csv').write_bytes(route_text)
        if case['route_mut']:
            names.append('the_route.csv')
    if case['route'] == 'params_route':
        pspec.files['route_file'] = 'the_route.csv'
    if case['loss_map']:
        (ins / 'the_loss_map.csv').write_bytes(mutate_csv(read_rows(CONFIG / 'loss_map.csv'),
                                                          case['loss_mut']))
        pspec.files['powertrain.loss_map_file'] = 'the_loss_map.csv'
        if case['loss_mut']:
            names.append('the_loss_map.csv')
    params = write_params(ins / 'the_params.yaml', pspec)
    if pspec.changed:
        names.append('the_params.yaml')
    out = root / 'out'
    argv = [str(bag), '--params', str(params), '--report', str(out / 'r.json'), '--quiet']
    if case['route'] == 'route':
        argv += ['--route', str(ins / 'the_route.csv')]
    if case['output_bag']:
        argv += ['--output-bag', str(out / 'pred_bag')]
    if case['plot']:
        argv += ['--plot', str(out / 'r.png')]
    if not names:
        names = ['trip_bag', 'the_params.yaml', 'the_route.csv', 'the_loss_map.csv']

    def validate() -> None:
        report = replay_report_ok(out / 'r.json')
        assert report['samples'] <= bag_spec.n
        if case['output_bag']:
            topics = bagio.read_float64_topics(out / 'pred_bag', ('/predicted_power',))
            assert len(topics['/predicted_power'][0]) == report['samples']
        if case['plot']:
            assert (out / 'r.png').read_bytes().startswith(b'\x89PNG')
    return root, argv, names, validate


@examples(60)
@given(case=replay_cases())
# Found by the dev profile: one flipped byte made a chunk's length field enormous, and rosbags'
# MCAP reader raised OverflowError (a traceback, not "corrupt bag").
@example(case={'bag': BagSpec(n=150, seed=0, mutations=[('flip', 1)]),
               'params': ParamsSpec(mutations=[], files={}), 'route': None, 'route_mut': [],
               'loss_map': False, 'loss_mut': [], 'output_bag': False, 'plot': True})
# And one flipped byte that the replay's reader skips but rosbags, copying the inputs into
# --output-bag, cannot decode: named as the output bag's fault before, now as the input's.
@example(case={'bag': BagSpec(n=2, seed=1, mutations=[('flip', 1)]),
               'params': ParamsSpec(mutations=[], files={}), 'route': None, 'route_mut': [],
               'loss_map': False, 'loss_mut': [], 'output_bag': True, 'plot': True})
# And a 5-sample trip whose noise-bias correction (three times the sample's share less twice
# its probe's) summed below zero: the report said -1.3e-6 kWh discharged.
@example(case={'bag': BagSpec(n=5, seed=0, mutations=[('speed_values', ([7], -0.0))]),
               'params': ParamsSpec(mutations=[], files={}), 'route': None, 'route_mut': [],
               'loss_map': False, 'loss_mut': [], 'output_bag': False, 'plot': False})
def test_replay_property(base_dir: Path, case: dict[str, Any]) -> None:
    root, argv, names, validate = _replay_example(base_dir, case)
    before = snapshot(root)
    check_property(run_inprocess(replay.main, argv), root, before, names, validate)
    shutil.rmtree(root)


# ============================================================================================
# diagnose
# ============================================================================================

@st.composite
def diagnose_cases(draw: Any) -> dict[str, Any]:
    return {'bag': draw(bag_specs(mutate=0.4, short=False)), 'params': draw(params_specs(0.1)),
            'evaluate': draw(st.one_of(st.none(), bag_specs(mutate=0.3, short=False))),
            'learned': draw(st.booleans())}


@examples(15)
@given(case=diagnose_cases())
def test_diagnose_property(base_dir: Path, case: dict[str, Any]) -> None:
    root = fresh(base_dir)
    ins, out = root / 'in', root / 'out'
    ins.mkdir()
    bag = write_bag(ins / 'trip_bag', case['bag'])
    params = write_params(ins / 'the_params.yaml', case['params'])
    names = [n for n, changed in (('trip_bag', case['bag'].changed),
                                  ('the_params.yaml', case['params'].changed)) if changed]
    argv = [str(bag), '--params', str(params), '--report', str(out / 'd.json'), '--quiet']
    if case['evaluate'] is not None:
        write_bag(ins / 'eval_bag', case['evaluate'])
        argv += ['--evaluate', str(ins / 'eval_bag')]
        if case['evaluate'].changed:
            names.append('eval_bag')
    if case['learned']:
        argv += ['--learned', str(out / 'learned')]
    names = names or ['trip_bag', 'eval_bag', 'the_params.yaml']

    def validate() -> None:
        r = finite_json(out / 'd.json')
        for key in ('before', 'after', 'evaluated_on', 'effects'):
            assert key in r, key
        for block in ('before', 'after'):
            assert 'energy' in r[block] and 'power' in r[block]
        assert r['effects'] and all('name' in e and 'parameters' in e for e in r['effects'])
        assert r['evaluated_on'] == argv[argv.index('--evaluate') + 1] \
            if '--evaluate' in argv else r['evaluated_on'] == str(bag)
        if case['learned']:
            load_params_file(out / 'learned' / 'params.yaml')
    before = snapshot(root)
    check_property(run_inprocess(diagnose.main, argv), root, before, names, validate)
    shutil.rmtree(root)


# ============================================================================================
# fit_coastdown
# ============================================================================================

COAST = ROOT / 'bags' / 'coastdown'
COAST_RUNS = ['asphalt_good_north_1.csv', 'asphalt_good_south_1.csv',
              'asphalt_worn_north_1.csv', 'asphalt_worn_south_1.csv']


@st.composite
def coastdown_cases(draw: Any) -> dict[str, Any]:
    return {'runs_mut': draw(csv_mutations(0.15)), 'run_mut': draw(csv_mutations(0.3)),
            'which': draw(st.integers(0, 3)), 'params': draw(params_specs(0.05)),
            'weather': draw(st.sampled_from([None, None, None, None, ('temperature_c', '1e30'),
                                             ('pressure_pa', '-5'),
                                             ('relative_humidity', '7')])),
            'as_bag': draw(st.integers(0, 5)) == 0}


@examples(12)
@given(case=coastdown_cases())
# Found by the dev profile: one run's times x 1e6 gave a singular fit that named no run; the
# run's implausible mean deceleration is now refused by name.
@example(case={'runs_mut': [], 'run_mut': [('scale', (0, 1000000.0))], 'which': 0,
               'params': ParamsSpec(mutations=[], files={}), 'weather': None, 'as_bag': False})
def test_fit_coastdown_property(base_dir: Path, case: dict[str, Any]) -> None:
    root = fresh(base_dir)
    ins, out = root / 'in', root / 'out'
    ins.mkdir()
    names = []
    for k, name in enumerate(COAST_RUNS):
        rows = read_rows(COAST / name)
        rows = [rows[0]] + rows[1::4]  # every 0.4 s: small and still a coastdown
        mut = case['run_mut'] if k == case['which'] else []
        if k == case['which'] and case['weather'] is not None:
            col = rows[0].index(case['weather'][0])
            for row in rows[1:]:
                row[col] = case['weather'][1]
            mut = [*mut, ('rows', 'blank')]
        (ins / name).write_bytes(mutate_csv(rows, mut))
        if mut:
            names.append(name)
    runs_rows = [['file', 'surface', 'direction']] + [
        [n, n.rsplit('_', 2)[0], n.rsplit('_', 2)[1]] for n in COAST_RUNS]
    if case['as_bag']:  # one run as a trip bag directory instead of a CSV
        write_bag(ins / 'run_bag', BagSpec(n=200, seed=1))
        runs_rows[1][0] = 'run_bag'
        names.append('run_bag')
    (ins / 'the_RUNS.csv').write_bytes(mutate_csv(runs_rows, case['runs_mut']))
    if case['runs_mut']:
        names.append('the_RUNS.csv')
    params = write_params(ins / 'the_params.yaml', case['params'])
    if case['params'].changed:
        names.append('the_params.yaml')
    names = names or ['the_RUNS.csv', 'run_bag', *COAST_RUNS]
    argv = [str(ins / 'the_RUNS.csv'), '--params', str(params), '--out', str(out)]

    def validate() -> None:
        r = finite_json(out / 'coastdown.json')
        for key in ('drag_coefficient', 'rolling_resistance_coefficient'):
            assert number(r[key]['value']) and len(r[key]['ci95']) == 2
        assert r['surfaces'] and all('runs' in s for s in r['surfaces'].values())
        assert all({'file', 'surface', 'direction', 'rmse_speed_mps'} <= set(x)
                   for x in r['runs'])
        assert yaml.safe_load((out / 'coastdown_params.yaml').read_text())
        assert (out / 'coastdown.png').read_bytes().startswith(b'\x89PNG')
    before = snapshot(root)
    check_property(run_inprocess(fit_coastdown.main, argv), root, before, names, validate)
    shutil.rmtree(root)


# ============================================================================================
# fit_loss_map
# ============================================================================================

DYNO = ROOT / 'bags' / 'dyno' / 'dyno_points.csv'


@st.composite
def loss_map_cases(draw: Any) -> dict[str, Any]:
    return {'mut': draw(csv_mutations(0.5)), 'params': draw(params_specs(0.1)),
            'bag': draw(st.one_of(st.none(), bag_specs(mutate=0.4)))}


@examples(12)
@given(case=loss_map_cases())
def test_fit_loss_map_property(base_dir: Path, case: dict[str, Any]) -> None:
    root = fresh(base_dir)
    ins, out = root / 'in', root / 'out'
    ins.mkdir()
    (ins / 'the_points.csv').write_bytes(mutate_csv(read_rows(DYNO), case['mut']))
    params = write_params(ins / 'the_params.yaml', case['params'])
    names = [n for n, c in (('the_points.csv', bool(case['mut'])),
                            ('the_params.yaml', case['params'].changed)) if c]
    argv = [str(ins / 'the_points.csv'), '--params', str(params), '--out', str(out)]
    if case['bag'] is not None:
        write_bag(ins / 'trip_bag', case['bag'])
        argv += ['--bag', str(ins / 'trip_bag')]
        if case['bag'].changed:
            names.append('trip_bag')
    names = names or ['the_points.csv', 'the_params.yaml', 'trip_bag']

    def validate() -> None:
        r = finite_json(out / 'loss_map.json')
        assert isinstance(r['points'], int) and r['points'] > 0
        for block in ('rmse_loss_w', 'max_efficiency'):
            assert number(r[block]['drive']) and number(r[block]['regen'])
        share = r['extrapolated_share_of_trip_points']
        assert (share is None) == (case['bag'] is None) or number(share)
        header = (out / 'loss_map.csv').read_text().splitlines()[0]
        assert header == 'motor_speed_rad_s,motor_torque_nm,loss_w'
        assert (out / 'efficiency_map.png').read_bytes().startswith(b'\x89PNG')
    before = snapshot(root)
    check_property(run_inprocess(fit_loss_map.main, argv), root, before, names, validate)
    shutil.rmtree(root)


# ============================================================================================
# learn_route
# ============================================================================================

@st.composite
def learn_route_cases(draw: Any) -> dict[str, Any]:
    n = draw(st.integers(250, 400))
    bags = [BagSpec(n, seed) for seed in range(draw(st.integers(1, 3)))]
    if draw(st.integers(0, 2)) == 0:
        bags[0].mutations = draw(st.lists(BAG_MUTATION, min_size=1, max_size=2))
    return {'bags': bags, 'params': draw(params_specs(0.1)),
            'route_mut': draw(csv_mutations(0.3)),
            'via_params': draw(st.booleans()),
            'peak': draw(st.sampled_from([None, None, '', '07:00-09:00', '25:00-26:00',
                                          'garbage', '09:00-07:00']))}


@examples(20)
@given(case=learn_route_cases())
# Found by the dev profile: the route's elevations x 1000 (grades to ~20) were blamed on the
# bag ("measured dc_power energy is 0.0881 times the predicted"); the route loader now refuses
# a grade steeper than any road, naming the route file.
@example(case={'bags': [BagSpec(n=261, seed=0, mutations=[], storage='mcap')],
               'params': ParamsSpec(mutations=[], files={}),
               'route_mut': [('header', 'swap'), ('scale', (1, 1000.0)), ('header', 'swap')],
               'via_params': False, 'peak': None})
def test_learn_route_property(base_dir: Path, case: dict[str, Any]) -> None:
    root = fresh(base_dir)
    ins, out = root / 'in', root / 'out'
    ins.mkdir()
    bags = [write_bag(ins / f'trip_bag_{k}', spec) for k, spec in enumerate(case['bags'])]
    length = trip_distance_m(BagSpec(case['bags'][0].n, 0))
    (ins / 'the_route.csv').write_bytes(mutate_csv(route_rows(length, 10.0, stop=False),
                                                   case['route_mut']))
    pspec: ParamsSpec = case['params']
    if case['via_params']:
        pspec.files['route_file'] = 'the_route.csv'
    params = write_params(ins / 'the_params.yaml', pspec)
    names = [f'trip_bag_{k}' for k, s in enumerate(case['bags']) if s.changed]
    names += [n for n, c in (('the_route.csv', bool(case['route_mut'])),
                             ('the_params.yaml', pspec.changed)) if c]
    argv = [*map(str, bags), '--params', str(params), '--out', str(out), '--quiet']
    if not case['via_params']:
        argv += ['--route', str(ins / 'the_route.csv')]
    if case['peak'] is not None:
        argv += [f'--peak-hours={case["peak"]}']
        names.append('--peak-hours')
    names = names or ['trip_bag', 'the_route.csv', 'the_params.yaml', 'learn_route']

    def validate() -> None:
        r = finite_json(out / 'learn_route.json')
        assert r['trips']
        learned = load_params_file(out / 'params.yaml')
        assert learned.resolve('route_file') == out / 'route.csv'
        assert (out / 'route.csv').read_text().startswith(
            's_m,elevation_m,speed_limit_mps,stop_dwell_s')
    before = snapshot(root)
    run = run_inprocess(learn_route.main, argv)
    # A refused trip is reported on stderr (one line per trip) when others are learned; the
    # one-line rule is for exit 2.
    if run.code == 0:
        run.stderr = [x for x in run.stderr if not x.startswith('learn_route: refused ')]
    check_property(run, root, before, names, validate)
    shutil.rmtree(root)


# ============================================================================================
# fleet (on one in-process Dask cluster, through --scheduler)
# ============================================================================================

@pytest.fixture(scope='module')
def scheduler() -> Any:
    """A LocalCluster with one worker *process*, as ``fleet`` makes them.

    Not an in-process worker: a Dask worker whose internal state breaks and that cannot close
    within 30 s calls ``os._exit(1)`` once no scheduler is left in the process
    (``distributed.worker._force_close``) -- in the pytest process that is a silent exit 1
    with no report, a death seen (3 of 6 dev-profile rounds) when this module's cluster was
    torn down on a loaded machine just before ``test_node_fuzz``.
    """
    from distributed import LocalCluster
    with warnings.catch_warnings():
        warnings.simplefilter('ignore')
        cluster = LocalCluster(n_workers=1, threads_per_worker=1, processes=True,
                               protocol='tcp', host='127.0.0.1', dashboard_address=None)
    try:
        yield cluster.scheduler_address
    finally:
        cluster.close()


MANIFEST_MUTATION = st.one_of(
    CSV_MUTATION,
    st.tuples(st.just('row'), st.sampled_from(['missing_bag', 'bad_params', 'absolute',
                                               'vehicle_id', 'dir_as_params'])),
)


@st.composite
def fleet_cases(draw: Any) -> dict[str, Any]:
    return {'bags': [draw(bag_specs(mutate=0.3)), draw(bag_specs(mutate=0.3))],
            'params': draw(params_specs(0.15)),
            'manifest_mut': draw(chance(0.6).flatmap(
                lambda u: st.lists(MANIFEST_MUTATION, min_size=1, max_size=2) if u
                else st.just([]))),
            'out': draw(st.sampled_from(['fresh', 'fresh', 'fresh', 'file', 'foreign',
                                         'foreign_report'])),
            'diagnose': draw(st.integers(0, 5)) == 0}


@pytest.mark.filterwarnings('ignore:Do not use the `random` module')  # dask's threads do
@examples(12)
@given(case=fleet_cases())
def test_fleet_property(base_dir: Path, scheduler: str, case: dict[str, Any]) -> None:
    root = fresh(base_dir)
    ins, out = root / 'in', root / 'out'
    ins.mkdir()
    for k, spec in enumerate(case['bags']):
        write_bag(ins / f'trip_bag_{k}', spec)
    write_params(ins / 'the_params.yaml', case['params'])
    rows = [['bag', 'params'], ['trip_bag_0', 'the_params.yaml'],
            ['trip_bag_1', 'the_params.yaml']]
    csv_mut = []
    for kind, arg in case['manifest_mut']:
        if kind == 'row':
            if arg == 'missing_bag':
                rows.append(['no_such_bag', 'the_params.yaml'])
            elif arg == 'bad_params':
                (ins / 'bad.yaml').write_bytes(b'\xff\x00')
                rows.append(['trip_bag_0', 'bad.yaml'])
            elif arg == 'absolute':
                rows.append([str(ins / 'trip_bag_1'), str(ins / 'the_params.yaml')])
            elif arg == 'vehicle_id':
                rows = [r + ['vehicle_id' if i == 0 else f'bus {i % 2}']
                        for i, r in enumerate(rows)]
            elif arg == 'dir_as_params':
                rows.append(['trip_bag_0', 'trip_bag_1'])
        else:
            csv_mut.append((kind, arg))
    (ins / 'the_manifest.csv').write_bytes(mutate_csv(rows, csv_mut))
    if case['out'] == 'file':
        out.write_text('precious')
    elif case['out'] == 'foreign':
        out.mkdir()
        (out / 'trips.csv').write_text('my own table, not the tool\'s\n')
    elif case['out'] == 'foreign_report':  # a row's report path holds someone else's file
        (out / 'reports').mkdir(parents=True)
        (out / 'reports' / '1.json').write_text('my notes, not a report\n')
    names = ['the_manifest.csv'] + ([str(out)] if case['out'] in ('file', 'foreign')
                                    or not csv_mut else [])
    argv = [str(ins / 'the_manifest.csv'), '--out', str(out), '--scheduler', scheduler,
            '--quiet']
    if case['diagnose']:
        argv.append('--diagnose')

    def validate() -> None:
        import pyarrow.parquet as pq
        table = list(csv.DictReader(io.StringIO((out / 'trips.csv').read_text())))
        n_rows = len([r for r in csv.reader(io.StringIO(
            (ins / 'the_manifest.csv').read_text(encoding='utf-8'))) if any(
                c.strip() for c in r)]) - 1
        assert len(table) == n_rows
        assert [int(r['row']) for r in table] == list(range(1, n_rows + 1))
        assert pq.read_table(out / 'trips.parquet').num_rows == n_rows
        for name in fleet.MANIFEST_REQUIRED + ('status', 'vehicle_id', 'net_error_pct'):
            assert name in table[0]
        for r in table:
            if r['status'] == 'ok':
                replay_report_ok(out / 'reports' / f'{r["row"]}.json')
            else:
                assert r['status'].strip() and '\n' not in r['status']
        finite_json(out / 'fleet.json')
        assert (out / 'fleet.html').read_text().lstrip().lower().startswith('<!doctype html')
    before = snapshot(root)
    run = run_inprocess(fleet.main, argv)
    if case['out'] in ('file', 'foreign'):  # a file, a trips.csv fleet did not write
        assert run.code == 2, run
    if case['out'] == 'foreign_report' and run.code == 0:  # that row fails, the file stays
        assert (out / 'reports' / '1.json').read_text() == 'my notes, not a report\n'
    check_property(run, root, before, names, validate)
    shutil.rmtree(root)


# ============================================================================================
# The same property through a real process, once per tool (the in-process runs are faithful)
# ============================================================================================

SUBPROCESS_CASES = {
    'replay': lambda ins: ([str(write_bag(ins / 'trip_bag', BagSpec(
        50, 0, [('all_speed', math.nan)]))), '--params',
        str(write_params(ins / 'the_params.yaml', ParamsSpec())), '--report', '{out}/r.json'],
        'trip_bag'),
    'diagnose': lambda ins: ([str(write_bag(ins / 'trip_bag', BagSpec(
        300, 0, [('drop', 'power')]))), '--params',
        str(write_params(ins / 'the_params.yaml', ParamsSpec())), '--report', '{out}/d.json'],
        'trip_bag'),
    'fit_coastdown': lambda ins: ([str(_write(ins / 'the_RUNS.csv', b'file,surface\nx,y\n')),
                                   '--params', str(CONFIG / 'estimator.yaml'), '--out',
                                   '{out}'], 'the_RUNS.csv'),
    'fit_loss_map': lambda ins: ([str(_write(ins / 'the_points.csv', mutate_csv(
        read_rows(DYNO), [('cell', (3, 2, '1e300'))]))), '--params',
        str(CONFIG / 'estimator.yaml'), '--out', '{out}'], 'the_points.csv'),
    'learn_route': lambda ins: ([str(write_bag(ins / 'trip_bag', BagSpec(300, 0))), '--params',
                                 str(write_params(ins / 'the_params.yaml', ParamsSpec())),
                                 '--route', str(_write(ins / 'the_route.csv', b'\xff\xfe')),
                                 '--out', '{out}'], 'the_route.csv'),
    'fleet': lambda ins: ([str(_write(ins / 'the_manifest.csv', b'bag;params\n')), '--out',
                           '{out}'], 'the_manifest.csv'),
}


def _write(path: Path, data: bytes) -> Path:
    path.write_bytes(data)
    return path


@pytest.mark.parametrize('tool', sorted(SUBPROCESS_CASES))
def test_bad_input_through_a_process_is_one_line_and_nothing_written(
        tmp_path: Path, tool: str) -> None:
    ins, out = tmp_path / 'in', tmp_path / 'out'
    ins.mkdir()
    argv, name = SUBPROCESS_CASES[tool](ins)
    argv = [a.replace('{out}', str(out)) for a in argv]
    before = snapshot(tmp_path)
    run = run_subprocess(tool, argv)
    assert run.code == 2, run.stderr
    check_property(run, tmp_path, before, [name], lambda: None)


def test_a_valid_run_through_a_process_matches_the_in_process_one(tmp_path: Path) -> None:
    """replay as a process and in-process: the same report, no temporaries either way."""
    bag = write_bag(tmp_path / 'trip_bag', BagSpec(300, 2))
    params = write_params(tmp_path / 'the_params.yaml', ParamsSpec())
    args = [str(bag), '--params', str(params), '--quiet', '--report']
    proc = run_subprocess('replay', [*args, str(tmp_path / 'a.json')])
    assert proc.code == 0 and not proc.stderr, proc.stderr
    inproc = run_inprocess(replay.main, [*args, str(tmp_path / 'b.json')])
    assert inproc.code == 0 and not inproc.stderr and not inproc.crash, inproc
    a, b = (replay_report_ok(tmp_path / n) for n in ('a.json', 'b.json'))
    assert {k: v for k, v in a.items() if k != 'bag'} == \
        {k: v for k, v in b.items() if k != 'bag'}
    assert not hidden_temporaries(tmp_path)


@pytest.mark.parametrize('seed', [0, 1, 2, 3])
def test_streaming_and_vectorised_reports_agree_on_regular_stamps(tmp_path: Path,
                                                                  seed: int) -> None:
    """A generated bag's stamps are exact multiples of 0.1 s: model times fall half-way
    between power samples, where the two estimators' last bits used to pick different samples
    (power MAE 93.375 vs 93.374 kW on seed 2). Ties now go to the earlier sample in both."""
    from busenergy_ros.core.replay import run_replay, replay_vectorized, score
    from busenergy_ros.core.settings import load_settings
    bag = write_bag(tmp_path / 'trip_bag', BagSpec(300, seed))
    params = load_settings(write_params(tmp_path / 'the_params.yaml', ParamsSpec()))
    trip = bagio.read_trip(bag)
    stream = score(run_replay(trip, params), 'b')
    vec = score(replay_vectorized(trip, params), 'b')
    for block in ('power', 'energy'):
        for key, value in stream[block].items():
            if isinstance(value, float):
                assert vec[block][key] == pytest.approx(value, rel=1e-9, abs=1e-12), key


@pytest.mark.parametrize('error', [KeyError, AssertionError, IndexError, ValueError])
def test_a_program_bug_is_a_crash_not_a_corrupt_bag(tmp_path: Path, error: type[Exception],
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    """bagio used to map KeyError, AssertionError, IndexError, ValueError raised anywhere in
    its reading loop to "corrupt or truncated bag" (exit 2): a bug of its own looked like the
    user's bad bag. Only the storage's and the payload decoders' errors are bad input now."""
    bag = write_bag(tmp_path / 'trip_bag', BagSpec(50, 0, storage='sqlite3'))

    def bug(*_: Any) -> int:
        raise error('a bug in bagio')
    monkeypatch.setattr(bagio, '_stamp_or_log', bug)
    with pytest.raises(error, match='a bug in bagio'):
        bagio.read_trip(bag)
    run = run_inprocess(replay.main, [str(bag), '--params', str(write_params(
        tmp_path / 'the_params.yaml', ParamsSpec())), '--report', str(tmp_path / 'r.json')])
    assert run.code == 1 and 'a bug in bagio' in run.crash and not run.stderr
    assert not (tmp_path / 'r.json').exists()
    assert not hidden_temporaries(tmp_path)
