"""Fuzzing the estimator node: generated input sequences and run-time parameter changes.

Hypothesis drives a real :class:`EstimatorNode` in-process (its subscription callbacks are
called directly with generated messages, for speed; its publishers are replaced by recorders),
once per supported input configuration: ``velocity`` as ``TwistStamped`` and as ``Odometry``,
``dc_power`` as ``Float64`` and from ``BatteryState``. A generated sequence mixes velocity,
dc_power, battery, temperature, pressure and humidity messages with NaN, inf, huge, negative
and plausible values; stamps of 0 (= now), negative, ancient, slightly and far in the future,
going backwards, duplicated and out of order; arbitrary frame ids; timer ticks; and run-time
parameter changes through the node's parameter service path (``set_parameters_atomically``,
as rclpy's ``~/set_parameters`` service calls it) with good and bad values (out of range,
NaN, inf, wrong type, start-up-only, unknown).

Asserted for every sequence:

- nothing escapes and nothing is swallowed: no exception, ``callback_errors`` stays 0;
- everything published is finite (predicted power, energy to go, its band, SoC);
- every sample that is bad on its own (non-finite or out of the physical bounds) is rejected,
  counted, and the counts appear under the input's name in ``/diagnostics``
  (``rejected_<input>_since_start``, with ``last_reject_reason`` saying why);
- a refused parameter change names the parameter in its reason and the old value stays (on
  the node and in the core); an accepted one takes effect;
- afterwards, a clean stream (stamped from the node clock's now) is predicted again: the node
  keeps publishing finite ``predicted_power`` and ``energy_to_go``.

A last test runs one short DDS round on a fuzzed node (real publishers and subscriptions):
it still publishes ``predicted_power``, and a wrong-typed parameter set through rclpy's
``AsyncParameterClient`` is refused with a reason naming the parameter.

Bounded by the project's hypothesis profiles (``BUSENERGY_HYPOTHESIS_PROFILE``: ``ci``
derandomized by default, 100 sequences per configuration; ``dev`` random with 4x the
examples).
"""
from __future__ import annotations

import math
import os
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import rclpy
import yaml
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import TwistStamped
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st
from nav_msgs.msg import Odometry
from rclpy.context import Context
from rclpy.exceptions import ParameterNotDeclaredException
from rclpy.parameter import Parameter
from sensor_msgs.msg import BatteryState, FluidPressure, RelativeHumidity, Temperature
from std_msgs.msg import Float64

from busenergy_ros.core.params import PARAMS, PARAMS_BY_NAME, load_params_file
from busenergy_ros.node.estimator_node import EstimatorNode

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / 'config' / 'estimator.yaml'

settings.register_profile(
    'node_fuzz_ci', max_examples=100, deadline=None, derandomize=True, database=None,
    phases=[Phase.explicit, Phase.reuse, Phase.generate],
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                           HealthCheck.filter_too_much, HealthCheck.function_scoped_fixture])
settings.register_profile('node_fuzz_dev', parent=settings.get_profile('node_fuzz_ci'),
                          max_examples=400, derandomize=False, phases=list(Phase))
PROFILE = 'node_fuzz_' + os.environ.get('BUSENERGY_HYPOTHESIS_PROFILE', 'ci')

#: The supported input configurations: (velocity type, dc_power source).
CONFIGS = [('twist_stamped', 'float64'), ('odometry', 'float64'),
           ('twist_stamped', 'battery_state')]


class Recorder:
    """Stands in for a publisher: keeps what was published."""

    def __init__(self) -> None:
        self.msgs: list[Any] = []

    def publish(self, msg: Any) -> None:
        self.msgs.append(msg)

    def get_subscription_count(self) -> int:
        return 0


def params_file(folder: Path, velocity_type: str, power_source: str) -> Path:
    """The bundled parameters (absolute file paths) with the given input configuration."""
    values: dict[str, Any] = dict(load_params_file(CONFIG).values)
    for name in ('route_file', 'powertrain.loss_map_file'):
        values[name] = str(CONFIG.parent / values[name]) if values[name] else ''
    values.update({'inputs.velocity_type': velocity_type,
                   'inputs.dc_power_source': power_source})
    path = folder / f'{velocity_type}_{power_source}.yaml'
    path.write_text(yaml.safe_dump({'estimator': {'ros__parameters': values}}))
    return path


@pytest.fixture(scope='module')
def context() -> Iterator[Context]:
    ctx = Context()
    rclpy.init(args=[], context=ctx)
    yield ctx
    rclpy.try_shutdown(context=ctx)


def make_node(context: Context, folder: Path, velocity_type: str, power_source: str,
              record: bool = True) -> EstimatorNode:
    path = params_file(folder, velocity_type, power_source)
    node = EstimatorNode(context=context, cli_args=['--ros-args', '--params-file', str(path)],
                         global_args=[])
    if record:
        for name in ('_pub_power', '_pub_etg', '_pub_band', '_pub_soc', '_pub_soc_band',
                     '_pub_diag'):
            setattr(node, name, Recorder())
    return node


@pytest.fixture(scope='module', params=CONFIGS, ids=['twist', 'odometry', 'battery_power'])
def fuzz_config(request: pytest.FixtureRequest, context: Context,
                tmp_path_factory: pytest.TempPathFactory) -> Callable[[], EstimatorNode]:
    """Makes a fresh node of one input configuration (each example starts alike)."""
    folder = tmp_path_factory.mktemp('fuzz')
    return lambda: make_node(context, folder, *request.param)


# ---- generated inputs ----------------------------------------------------------------------

BAD_FLOATS = [math.nan, math.inf, -math.inf, 1e300, -1e300, 1e9, -1e9, -1.0, 0.0]
values = st.one_of(st.floats(allow_nan=True, allow_infinity=True),
                   st.sampled_from(BAD_FLOATS))
speeds = st.one_of(st.floats(0.0, 25.0), st.floats(0.0, 25.0), values)
powers = st.one_of(st.floats(-2e5, 3e5), st.floats(-2e5, 3e5), values)
#: How a message is stamped, relative to the stream's previous stamp and to the node's now.
stamp_modes = st.one_of(
    st.tuples(st.just('next'), st.floats(0.001, 0.5)),
    st.tuples(st.just('next'), st.floats(0.001, 0.5)),
    st.tuples(st.just('next'), st.floats(0.5, 30.0)),          # a gap
    st.tuples(st.just('back'), st.floats(0.001, 10.0)),        # out of order / backwards
    st.tuples(st.just('dup'), st.none()),                      # the previous stamp again
    st.tuples(st.just('zero'), st.none()),                     # unset: the node's now
    st.tuples(st.just('future'), st.sampled_from([1.0, 4.9, 5.1, 60.0, 1e6, 1e9])),
    st.tuples(st.just('abs'), st.tuples(st.integers(-2**31, 2**31 - 1),
                                        st.integers(0, 2**32 - 1))),  # negative, ancient, ...
)
frame_ids = st.one_of(st.just(''), st.just('base_link'), st.text(max_size=12))

#: Run-time parameter changes: (name, value) with good and bad values of every kind.
RUN_TIME = [s for s in PARAMS if not s.read_only]
READ_ONLY = [s.name for s in PARAMS if s.read_only]


def _good_value(spec: Any) -> st.SearchStrategy[Any]:
    if spec.ptype == 'double':
        assert spec.min is not None and spec.max is not None
        return st.floats(float(spec.min), float(spec.max))
    if spec.ptype == 'bool':
        return st.booleans()
    if spec.name == 'route_file':
        return st.sampled_from(['', str(ROOT / 'config' / 'reference_route.csv'),
                                '/nonexistent.csv', str(CONFIG)])  # CONFIG: not a route
    return st.text(max_size=10)


def _bad_value(spec: Any) -> st.SearchStrategy[Any]:
    wrong_type: list[Any] = ['abc', True, 7, [1.0, 2.0], 2.5]
    wrong_type = [v for v in wrong_type
                  if not (spec.ptype == 'double' and isinstance(v, float))
                  and not (spec.ptype == 'bool' and isinstance(v, bool))
                  and not (spec.ptype == 'string' and isinstance(v, str))]
    options = [st.sampled_from(wrong_type)]
    if spec.ptype == 'double':
        options.append(st.sampled_from([math.nan, math.inf, -math.inf,
                                        float(spec.min) - 1.0, float(spec.max) * 2.0 + 1.0]))
    return st.one_of(options)


param_changes = st.one_of(
    st.sampled_from(RUN_TIME).flatmap(lambda s: st.tuples(st.just(s.name), _good_value(s))),
    st.sampled_from(RUN_TIME).flatmap(lambda s: st.tuples(st.just(s.name), _bad_value(s))),
    st.tuples(st.sampled_from(READ_ONLY), st.sampled_from([1.0, 'x', True])),
    st.tuples(st.sampled_from(['no_such.parameter', 'estimator.gain']), st.just(1.0)),
)

events = st.one_of(
    st.tuples(st.just('velocity'), st.tuples(stamp_modes, speeds, frame_ids)),
    st.tuples(st.just('velocity'), st.tuples(stamp_modes, speeds, frame_ids)),
    st.tuples(st.just('power'), st.tuples(stamp_modes, powers, frame_ids)),
    st.tuples(st.just('power'), st.tuples(stamp_modes, powers, frame_ids)),
    st.tuples(st.just('temperature'), st.tuples(stamp_modes, values, frame_ids)),
    st.tuples(st.just('pressure'), st.tuples(stamp_modes, st.one_of(values,
                                                                   st.floats(8e4, 1.1e5)),
                                             frame_ids)),
    st.tuples(st.just('humidity'), st.tuples(stamp_modes, values, frame_ids)),
    st.tuples(st.just('battery_soc'), st.tuples(stamp_modes, values, frame_ids)),
    st.tuples(st.just('timer'), st.sampled_from(['energy', 'diagnostics'])),
    st.tuples(st.just('param'), param_changes),
)


# ---- driving the node ----------------------------------------------------------------------

def _time(t_s: float) -> Time:
    sec = math.floor(t_s)
    return Time(sec=int(sec), nanosec=min(int((t_s - sec) * 1e9), 999_999_999))


class Driver:
    """Builds messages from generated events and feeds them to the node's callbacks."""

    def __init__(self, node: EstimatorNode) -> None:
        self.node = node
        self.last: dict[str, float] = {}
        self.odometry = node._velocity_type == 'odometry'
        self.battery_power = node._power_from_battery
        self.ahead_s = 0.0

    def stamp(self, stream: str, mode: tuple[str, Any]) -> tuple[Time, float]:
        """The stamp message and the time [s] the node will read from it.

        Sets :attr:`ahead_s`: how far the stamp is ahead of the node clock [s] (every
        stamped stream: velocity, battery, weather; the node rejects each beyond
        ``estimator.max_future_s``).
        """
        now = self.node.now_s()
        stamp, t_s = self._stamp(stream, mode, now)
        self.ahead_s = t_s - now
        return stamp, t_s

    def _stamp(self, stream: str, mode: tuple[str, Any], now: float) -> tuple[Time, float]:
        last = self.last.get(stream, now)
        kind, arg = mode
        if kind == 'zero':
            return Time(), now
        if kind == 'abs':
            sec, nsec = arg
            return Time(sec=sec, nanosec=nsec), float(sec) + float(nsec) * 1e-9
        t_s = {'next': lambda: last + arg, 'back': lambda: last - arg, 'dup': lambda: last,
               'future': lambda: now + arg}[kind]()
        if not 0.0 <= t_s < 2.0**31:
            t_s = now
        self.last[stream] = t_s
        return _time(t_s), t_s

    def velocity(self, mode: tuple[str, Any], v: float, frame: str) -> None:
        stamp, _ = self.stamp('velocity', mode)
        if self.odometry:
            msg = Odometry()
            msg.header.stamp = stamp
            msg.header.frame_id = frame
            msg.child_frame_id = frame[::-1]
            msg.twist.twist.linear.x = v
            self.node._on_odometry(msg)
        else:
            tw = TwistStamped()
            tw.header.stamp = stamp
            tw.header.frame_id = frame
            tw.twist.linear.x = v
            self.node._on_velocity(tw)

    def power(self, mode: tuple[str, Any], p: float, frame: str) -> None:
        if self.battery_power:  # P = -V*I: a voltage of 650 V and the current that gives p
            stamp, _ = self.stamp('battery', mode)
            current = -p / 650.0 if math.isfinite(p) else p
            msg = BatteryState(voltage=650.0, current=current, percentage=0.7,
                               charge=math.nan, capacity=400.0, design_capacity=math.nan)
            msg.header.stamp = stamp
            msg.header.frame_id = frame
            self.node._on_battery(msg)
        else:
            self.ahead_s = 0.0  # no stamp: its time is the receive time
            self.node._on_power(Float64(data=p))

    def weather(self, kind: str, mode: tuple[str, Any], value: float, frame: str) -> None:
        stamp, _ = self.stamp(kind, mode)
        if kind == 'temperature':
            msg: Any = Temperature(temperature=value)
            callback = self.node._on_temperature
        elif kind == 'pressure':
            msg = FluidPressure(fluid_pressure=value)
            callback = self.node._on_pressure
        else:
            msg = RelativeHumidity(relative_humidity=value)
            callback = self.node._on_humidity
        msg.header.stamp = stamp
        msg.header.frame_id = frame
        callback(msg)

    def battery_soc(self, mode: tuple[str, Any], pct: float, frame: str) -> None:
        stamp, _ = self.stamp('battery', mode)
        msg = BatteryState(percentage=pct, voltage=650.0, current=math.nan, charge=math.nan,
                           capacity=400.0, design_capacity=math.nan)
        msg.header.stamp = stamp
        msg.header.frame_id = frame
        self.node._on_battery(msg)


def set_parameter(node: EstimatorNode, name: str, value: Any) -> Any:
    """What rclpy's ``~/set_parameters`` service does with one parameter."""
    try:
        return node.set_parameters_atomically([Parameter(name, value=value)])
    except ParameterNotDeclaredException as err:
        from rcl_interfaces.msg import SetParametersResult
        return SetParametersResult(successful=False, reason=str(err))


def core_value(node: EstimatorNode, name: str) -> Any:
    """The value the node is using for a parameter (its settings, as dotted names)."""
    return node.params.values[name]


def check_parameter_change(node: EstimatorNode, name: str, value: Any) -> None:
    declared = name in PARAMS_BY_NAME
    before = node.get_parameter(name).value if declared else None
    used_before = core_value(node, name) if declared else None
    result = set_parameter(node, name, value)
    if result.successful:
        spec = PARAMS_BY_NAME[name]
        assert not spec.read_only, f'{name}: start-up parameter changed at run time'
        if spec.ptype == 'double':
            assert math.isfinite(value) and spec.min <= value <= spec.max, (name, value)
        assert node.get_parameter(name).value == value
        if name != 'route_file':  # a route path is kept as given, resolved in the core
            assert core_value(node, name) == value
        return
    assert name in result.reason, f'refusal of {name}={value!r} does not name it: ' \
                                  f'{result.reason!r}'
    if declared:
        after = node.get_parameter(name).value
        assert after == before or (isinstance(before, float) and math.isnan(before)
                                   and math.isnan(after)), (name, before, after)
        assert core_value(node, name) == used_before


def bad_on_its_own(kind: str, value: float, node: EstimatorNode) -> bool:
    """A sample the node must reject whatever its stamp (not a finite physical value)."""
    est = node.settings.estimator
    if not math.isfinite(value):
        return True
    if kind == 'velocity':
        return value > est.max_speed_mps * 1.01 or value < -1.0
    if kind == 'power':
        return abs(value) > est.max_abs_power_w * 1.01
    return False


def diagnostics_values(node: EstimatorNode) -> dict[str, str]:
    node._on_diagnostics_timer()
    array = node._pub_diag.msgs[-1]  # type: ignore[attr-defined]
    for status in array.status:
        if status.name.endswith(': inputs'):
            return {kv.key: kv.value for kv in status.values}
    raise AssertionError('no inputs status in /diagnostics')


def totals(node: EstimatorNode) -> tuple[int, int, int, int]:
    """(velocity, dc_power, weather, battery) rejected since start (what /diagnostics says)."""
    return node.live._rejected_totals()


#: Words of the input in a rejection reason (velocity, dc_power, weather).
REASON_WORDS = (('velocity', 'speed'), ('dc_power',), ('temperature', 'pressure', 'humidity'))


def run_sequence(node: EstimatorNode, sequence: list[tuple[str, Any]]) -> None:
    driver = Driver(node)
    index = {'velocity': 0, 'power': 1, 'temperature': 2, 'pressure': 2, 'humidity': 2}
    for kind, data in sequence:
        before = totals(node)
        if kind == 'velocity':
            driver.velocity(*data)
        elif kind == 'power':
            driver.power(*data)
        elif kind in ('temperature', 'pressure', 'humidity'):
            driver.weather(kind, *data)
        elif kind == 'battery_soc':
            driver.battery_soc(*data)
        elif kind == 'timer':
            (node._on_energy_timer if data == 'energy' else node._on_diagnostics_timer)()
        else:
            check_parameter_change(node, *data)
        after = totals(node)
        assert all(a >= b for a, b in zip(after, before, strict=True)), \
            f'rejections un-counted by {kind} {data!r}: {before} -> {after}'
        if kind in index:
            k = index[kind]
            if bad_on_its_own(kind, data[1], node):
                assert after[k] > before[k], f'bad {kind} sample {data[1]!r} accepted'
            if driver.ahead_s > node.settings.estimator.max_future_s + 0.5:
                assert after[k] > before[k], \
                    f'{kind} stamped {driver.ahead_s:.3g} s ahead of the clock accepted'
            if after[k] > before[k]:  # /diagnostics says why, naming the input
                reason = node.live.estimator.counters.last_reject_reason
                assert any(word in reason for word in REASON_WORDS[k]), (kind, reason)
        assert node.callback_errors == 0, f'a callback failed on {kind} {data!r}'


def clean_stream(node: EstimatorNode, n: int) -> list[Any]:
    """``n`` plausible velocity and power samples stamped from now at 10 Hz; the predictions."""
    power = node._pub_power.msgs  # type: ignore[attr-defined]
    mark = len(power)
    t0 = node.now_s()
    for k in range(n):
        t_s = t0 + 0.1 * k
        v = min(10.0, 0.5 * k)
        if node._velocity_type == 'odometry':
            msg: Any = Odometry()
            msg.header.stamp = _time(t_s)
            msg.twist.twist.linear.x = v
            node._on_odometry(msg)
        else:
            msg = TwistStamped()
            msg.header.stamp = _time(t_s)
            msg.twist.linear.x = v
            node._on_velocity(msg)
        if node._power_from_battery:
            bat = BatteryState(voltage=650.0, current=-30.0 * v - 10.0, percentage=0.7,
                               charge=math.nan, capacity=400.0, design_capacity=math.nan)
            bat.header.stamp = _time(t_s)
            node._on_battery(bat)
        else:
            node._on_power(Float64(data=20_000.0 * v + 6_000.0))
    return power[mark:]


@settings(settings.get_profile(PROFILE))
@given(sequence=st.lists(events, min_size=1, max_size=80))
def test_fuzzed_inputs_and_parameters_never_break_the_node(
        fuzz_config: Callable[[], EstimatorNode], sequence: list[tuple[str, Any]]) -> None:
    node = fuzz_config()
    try:
        check_sequence(node, sequence)
    finally:
        node.destroy_node()


def check_sequence(node: EstimatorNode, sequence: list[tuple[str, Any]]) -> None:
    """Run a generated sequence and check everything the module docstring promises."""
    recorders = {name: getattr(node, name) for name in ('_pub_power', '_pub_etg', '_pub_soc')}
    marks = {name: len(rec.msgs) for name, rec in recorders.items()}
    band_mark = len(node._pub_band.msgs)  # type: ignore[attr-defined]

    run_sequence(node, sequence)

    # Rejections are counted and named in /diagnostics, input by input.
    diag = diagnostics_values(node)
    counted = totals(node)
    for k, name in enumerate(('velocity', 'dc_power', 'weather', 'battery')):
        assert diag[f'rejected_{name}_since_start'] == str(counted[k]), name

    # The node still predicts from a clean stream, and everything published is finite.
    predicted = clean_stream(node, 40)
    assert len(predicted) >= 10, f'only {len(predicted)} of 40 clean samples predicted'
    node._on_energy_timer()
    assert node.callback_errors == 0
    for name, rec in recorders.items():
        assert all(math.isfinite(m.data) for m in rec.msgs[marks[name]:]), name
    assert all(math.isfinite(x) for m in node._pub_band.msgs[band_mark:]  # type: ignore
               for x in m.data)
    if node.live.route is not None:
        assert len(node._pub_etg.msgs) > marks['_pub_etg']  # type: ignore[attr-defined]
    est = node.live.estimator
    assert math.isfinite(est.predicted.net_j) and math.isfinite(est.measured.net_j)
    assert math.isfinite(est.position_m)


def test_a_fuzzed_node_still_works_over_dds(context: Context, tmp_path: Path) -> None:
    """One short DDS round: after garbage, published velocity is predicted on the topic."""
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.parameter_client import AsyncParameterClient
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    node = make_node(context, tmp_path, 'twist_stamped', 'float64', record=False)
    probe = Node('fuzz_probe', context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    executor.add_node(probe)
    reliable = QoSProfile(depth=200, reliability=ReliabilityPolicy.RELIABLE)

    def spin_until(cond: Callable[[], bool], what: str, timeout_s: float = 10.0) -> None:
        end = time.monotonic() + timeout_s
        while not cond():
            assert time.monotonic() < end, f'timed out waiting for {what}'
            executor.spin_once(timeout_sec=0.02)
    try:
        # Garbage straight into the callbacks: every kind of bad stamp and value.
        driver = Driver(node)
        for mode in [('abs', (-5, 0)), ('future', 1e6), ('back', 9.0), ('zero', None),
                     ('dup', None), ('abs', (1, 5))]:
            for v in (math.nan, math.inf, -1e9, 1e300, 3.0):
                driver.velocity(mode, v, 'x')
                driver.power(mode, v, 'x')
                driver.weather('temperature', mode, v, 'x')
        assert node.callback_errors == 0
        power: list[Any] = []
        probe.create_subscription(Float64, 'predicted_power', power.append, reliable)
        diags: list[Any] = []
        probe.create_subscription(DiagnosticArray, '/diagnostics', diags.append, reliable)
        vel = probe.create_publisher(TwistStamped, 'velocity', reliable)
        spin_until(lambda: vel.get_subscription_count() > 0
                   and node._pub_power.get_subscription_count() > 0, 'discovery')
        t0 = node.now_s()
        for k in range(30):
            msg = TwistStamped()
            msg.header.stamp = _time(t0 + 0.1 * k)
            msg.twist.linear.x = min(10.0, 0.5 * k)
            vel.publish(msg)
        spin_until(lambda: len(power) >= 10, 'predicted_power after the garbage')
        assert all(math.isfinite(m.data) for m in power)
        spin_until(lambda: len(diags) > 0, '/diagnostics')
        inputs = next(s for s in diags[-1].status if s.name.endswith(': inputs'))
        values = {kv.key: kv.value for kv in inputs.values}
        assert int(values['rejected_velocity_since_start']) >= 24
        assert int(values['rejected_dc_power_since_start']) >= 20
        assert int(values['rejected_weather_since_start']) >= 24
        # A wrong-typed and an out-of-range value through rclpy's own parameter client.
        client = AsyncParameterClient(probe, node.get_fully_qualified_name())
        assert client.wait_for_services(timeout_sec=10.0)
        for value in (7, 'abc', -5.0, math.nan):
            future = client.set_parameters([Parameter('powertrain.aux_power_w', value=value)])
            spin_until(future.done, 'set_parameters')
            result = future.result().results[0]
            assert not result.successful
            assert 'powertrain.aux_power_w' in result.reason, result.reason
        future = client.set_parameters([Parameter('no_such.parameter', value=1.0)])
        spin_until(future.done, 'set_parameters')
        result = future.result().results[0]
        assert not result.successful and 'no_such.parameter' in result.reason, result.reason
        assert node.get_parameter('powertrain.aux_power_w').value == 0.0
        assert node.callback_errors == 0
    finally:
        executor.shutdown()
        probe.destroy_node()
        node.destroy_node()


# ---- what the fuzzing found (regressions, on the core directly) ----------------------------

def _live() -> Any:
    from busenergy_ros.core.live import LiveEstimator
    from busenergy_ros.core.settings import settings_from_values
    values = dict(load_params_file(CONFIG).values)
    values.update({'route_file': '', 'powertrain.loss_map_file': ''})
    return LiveEstimator(settings_from_values(values, CONFIG.parent, None))


def _drive_trip(live: Any, t0_s: float, n: int) -> float:
    t_s = t0_s
    for k in range(n):
        t_s = t0_s + 0.1 * k
        live.on_power(t_s, 40_000.0)
        live.on_velocity(t_s, 10.0)
    return t_s


def test_unusable_power_samples_stamped_back_never_reset_the_trip() -> None:
    # Found with dc_power from BatteryState (stamped): three NaN samples stamped 90 s back
    # were held as a "consistent new timeline" and reset position and energies.
    live = _live()
    _drive_trip(live, 100.0, 50)
    position_m, measured_j = live.estimator.position_m, live.estimator.measured.net_j
    for k in range(5):
        assert not live.on_power(10.0 + 0.1 * k, math.nan)
    assert live.resets == 0
    assert live.estimator.position_m == position_m
    assert live.estimator.measured.net_j == measured_j
    assert live._rejected_totals()[1] == 5
    assert live.estimator.counters.last_reject_reason == 'non-finite dc_power sample'


def test_an_outlier_taken_back_keeps_the_other_inputs_rejections() -> None:
    # Found over DDS: a velocity stamp that jumped ahead is taken back (restore) when the old
    # timeline goes on; the dc_power and weather rejections in between were un-counted.
    live = _live()
    t_s = _drive_trip(live, 100.0, 50)
    live.on_velocity(t_s + 30.0, 10.0)  # a jump forward: the state before it is kept
    assert not live.on_power(t_s + 0.05, math.nan)
    assert not live.on_temperature(t_s + 0.05, math.inf)
    live.on_velocity(t_s + 0.1, 10.0)  # the old timeline goes on: the jump was an outlier
    assert live._rejected_totals()[:3] == (1, 1, 1)


def test_power_outliers_dropped_from_the_timeline_say_why() -> None:
    live = _live()
    t_s = _drive_trip(live, 100.0, 20)
    assert not live.on_power(t_s - 50.0, 1_000.0)  # held: a new timeline?
    assert live.on_power(t_s + 0.1, 1_000.0)      # no: the old one goes on, that one dropped
    assert live._rejected_totals()[1] == 1
    assert 'dc_power' in live.estimator.counters.last_reject_reason


def test_stamped_power_far_ahead_of_the_clock_is_rejected() -> None:
    # Found with dc_power from BatteryState: one sample stamped 21 s ahead was accepted, so
    # the real samples after it looked like time going backwards (issue 9, defect 9).
    live = _live()
    t_s = _drive_trip(live, 100.0, 20)
    assert not live.on_power(t_s + 60.0, 1_000.0, now_s=t_s)
    assert live._rejected_totals()[1] == 1
    assert live.estimator.counters.last_reject_reason == 'dc_power stamp 60 s ahead of the clock'
    for k in range(1, 6):  # the real samples go on; no reset
        assert live.on_power(t_s + 0.1 * k, 1_000.0, now_s=t_s + 0.1 * k)
    assert live.resets == 0
