"""The estimator node in-process: a real rclpy node on a private context, talking over DDS.

Checks values against the core (``LiveEstimator`` fed the same samples, 1e-6 relative), the
parameter rules (descriptors, refusal by name), QoS compatibility with reliable and best-effort
publishers, the transient-local ``energy_to_go`` for a late subscriber, namespacing/remapping,
time going backwards under ``use_sim_time`` and the diagnostics message.
"""
from __future__ import annotations

import math
import shutil
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import rclpy
import yaml
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import TwistStamped
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import BatteryState, FluidPressure, RelativeHumidity, Temperature
from std_msgs.msg import Float64, Float64MultiArray

from busenergy_ros.core.live import LiveEstimator
from busenergy_ros.core.params import PARAMS, ParamError, load_params_file
from busenergy_ros.core.settings import load_settings
from busenergy_ros.node import conversions as conv
from busenergy_ros.node.diagnostics import merge_records, status_to_msg
from busenergy_ros.node.estimator_node import EstimatorNode, find_params_file

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / 'config' / 'estimator.yaml'
T0_S = 1_000.0
RTOL = 1e-6

RELIABLE = QoSProfile(depth=200, reliability=ReliabilityPolicy.RELIABLE)
BEST_EFFORT = QoSProfile(depth=200, reliability=ReliabilityPolicy.BEST_EFFORT)
LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)


# ---- helpers -------------------------------------------------------------------------------
@pytest.fixture
def context() -> Any:
    ctx = Context()
    rclpy.init(args=[], context=ctx)
    yield ctx
    rclpy.try_shutdown(context=ctx)


def stamp(t_s: float) -> Time:
    sec = math.floor(t_s)
    return Time(sec=int(sec), nanosec=int(round((t_s - sec) * 1e9)))


def twist(t_s: float, v_mps: float) -> TwistStamped:
    msg = TwistStamped()
    msg.header.stamp = stamp(t_s)
    msg.twist.linear.x = float(v_mps)
    return msg


def speed_profile(n: int) -> list[tuple[float, float]]:
    """A bus pulling away and cruising: (t_s, v_mps) at 10 Hz."""
    return [(T0_S + 0.1 * k, min(12.0, 0.08 * k * (1.0 + 0.05 * math.sin(k)))) for k in range(n)]


class Harness:
    """A probe node (publishers, output subscribers) and an executor over both nodes."""

    def __init__(self, context: Context, node: EstimatorNode, ns: str = '') -> None:
        self.context = context
        self.node = node
        self.probe = Node('probe', context=context)
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(node)
        self.executor.add_node(self.probe)
        self.received: dict[str, list[Any]] = {}
        self.ns = ns

    def subscribe(self, topic: str, msg_type: Any, qos: QoSProfile | int = 50) -> list[Any]:
        box: list[Any] = self.received.setdefault(topic, [])
        self.probe.create_subscription(msg_type, topic, box.append, qos)
        return box

    def publisher(self, topic: str, msg_type: Any, qos: QoSProfile = RELIABLE) -> Any:
        pub = self.probe.create_publisher(msg_type, topic, qos)
        self.spin_until(lambda: pub.get_subscription_count() > 0, what=f'match on {topic}')
        return pub

    def spin_until(self, cond: Callable[[], bool], timeout_s: float = 10.0,
                   what: str = 'condition') -> None:
        end = time.monotonic() + timeout_s
        while not cond():
            if time.monotonic() > end:
                raise AssertionError(f'timed out waiting for {what}')
            self.executor.spin_once(timeout_sec=0.02)

    def spin_for(self, duration_s: float) -> None:
        end = time.monotonic() + duration_s
        while time.monotonic() < end:
            self.executor.spin_once(timeout_sec=0.02)

    def close(self) -> None:
        self.executor.shutdown()
        self.probe.destroy_node()
        self.node.destroy_node()


def make_node(context: Context, params_file: Path | None = CONFIG,
              extra: list[str] | None = None) -> EstimatorNode:
    cli = ['--ros-args']
    if params_file is not None:
        cli += ['--params-file', str(params_file)]
    cli += extra or []
    return EstimatorNode(context=context, cli_args=cli, global_args=[])


def write_params(path: Path, overrides: dict[str, Any], section: str = 'estimator') -> Path:
    """The bundled parameters with dotted overrides (``None`` deletes) as a flat YAML file.

    File parameters not overridden are made absolute (pointing into ``config/``).
    """
    given: dict[str, Any] = dict(load_params_file(CONFIG).values)
    for name in ('route_file', 'powertrain.loss_map_file'):
        given[name] = str(CONFIG.parent / given[name]) if given[name] else ''
    for key, value in overrides.items():
        if value is None:
            given.pop(key, None)
        else:
            given[key] = value
    path.write_text(yaml.safe_dump({section: {'ros__parameters': given}}))
    return path


# ---- values against the core ---------------------------------------------------------------
def test_predicted_power_matches_core_and_energy_to_go_is_latched(context: Context) -> None:
    node = make_node(context)
    h = Harness(context, node)
    try:
        power = h.subscribe('predicted_power', Float64, RELIABLE)
        vel = h.publisher('velocity', TwistStamped)
        temp = h.publisher('weather/temperature', Temperature)
        pres = h.publisher('weather/pressure', FluidPressure)
        hum = h.publisher('weather/humidity', RelativeHumidity)
        temp.publish(Temperature(header=twist(T0_S, 0).header, temperature=5.0))
        pres.publish(FluidPressure(header=twist(T0_S, 0).header, fluid_pressure=98_000.0))
        hum.publish(RelativeHumidity(header=twist(T0_S, 0).header, relative_humidity=0.8))
        h.spin_until(lambda: node.live.estimator.weather_source == 'measured',
                     what='weather to arrive')
        samples = speed_profile(80)
        for t_s, v in samples:
            vel.publish(twist(t_s, v))
            h.executor.spin_once(timeout_sec=0.0)
        h.spin_until(lambda: len(power) >= len(samples), what='predicted_power')

        ref = LiveEstimator(load_settings(CONFIG))
        ref.on_temperature(T0_S, 5.0)
        ref.on_pressure(T0_S, 98_000.0)
        ref.on_humidity(T0_S, 0.8)
        expected = []
        for t_s, v in samples:
            result = ref.on_velocity(conv.stamp_to_s(stamp(t_s)), v)
            assert result is not None
            expected.append(result.predicted_power_w)
        got = [m.data for m in power]
        assert len(got) == len(expected)
        for g, e in zip(got, expected, strict=True):
            assert g == pytest.approx(e, rel=RTOL, abs=1e-6)
        assert max(abs(e) for e in expected) > 10_000.0  # the profile exercises the model
        assert node.live.estimator.position_m == pytest.approx(ref.estimator.position_m,
                                                               rel=1e-12)

        # energy_to_go: reliable + transient-local; a subscriber that joins late gets it.
        etg_ref = node.live.energy_to_go_j()
        assert etg_ref is not None and math.isfinite(etg_ref)
        first = h.subscribe('energy_to_go', Float64, LATCHED)
        h.spin_until(lambda: len(first) > 0, what='energy_to_go')
        assert math.isfinite(first[-1].data)
    finally:
        h.close()


def test_late_joiner_gets_energy_to_go_while_clock_is_stopped(context: Context) -> None:
    """With use_sim_time and a stopped /clock no timer fires: only latching can deliver."""
    node = make_node(context, extra=['-p', 'use_sim_time:=true'])
    h = Harness(context, node)
    try:
        clock = h.publisher('/clock', Clock)
        for t_s in (T0_S, T0_S + 0.6, T0_S + 1.2):
            clock.publish(Clock(clock=stamp(t_s)))
            h.spin_for(0.2)
        h.spin_until(lambda: node.now_s() >= T0_S + 1.2, what='sim clock')
        h.spin_for(0.5)
        late = h.subscribe('energy_to_go', Float64, LATCHED)
        late_volatile: list[Any] = []
        h.probe.create_subscription(Float64, 'energy_to_go', late_volatile.append, RELIABLE)
        h.spin_until(lambda: len(late) > 0, timeout_s=8.0, what='latched energy_to_go')
        h.spin_for(0.5)
        assert late[0].data == pytest.approx(node.live.energy_to_go_j(), rel=1e-9)
        assert late[0].data > 1.0e6  # the whole route is still to go [J]
        assert late_volatile == []  # nothing was published meanwhile: the value was latched
    finally:
        h.close()


def test_soc_at_route_end_and_band_with_battery(context: Context) -> None:
    node = make_node(context)
    h = Harness(context, node)
    try:
        soc = h.subscribe('soc_at_route_end', Float64, LATCHED)
        band = h.subscribe('energy_to_go_band', Float64MultiArray, LATCHED)
        battery = h.publisher('battery', BatteryState)
        vel = h.publisher('velocity', TwistStamped)
        for t_s, v in speed_profile(20):
            vel.publish(twist(t_s, v))
        msg = BatteryState(percentage=0.8, voltage=650.0, charge=float('nan'),
                           capacity=400.0, design_capacity=float('nan'))
        msg.header.stamp = stamp(T0_S + 2.0)
        battery.publish(msg)
        h.spin_until(lambda: len(soc) > 0 and len(band) > 0, what='soc_at_route_end and band')
        assert 0.0 <= soc[-1].data <= 1.0
        assert soc[-1].data < 0.8  # driving the rest of the route costs charge
        lo, hi = band[-1].data
        etg = node.live.energy_to_go_j()
        assert lo <= etg <= hi
    finally:
        h.close()


# ---- QoS -----------------------------------------------------------------------------------
@pytest.mark.parametrize('qos', [RELIABLE, BEST_EFFORT], ids=['reliable', 'best_effort'])
def test_inputs_accept_reliable_and_best_effort_publishers(context: Context,
                                                           qos: QoSProfile) -> None:
    node = make_node(context)
    h = Harness(context, node)
    try:
        power = h.subscribe('predicted_power', Float64, RELIABLE)
        vel = h.publisher('velocity', TwistStamped, qos)
        for t_s, v in speed_profile(30):
            vel.publish(twist(t_s, v))
        h.spin_until(lambda: len(power) >= 30, what='predicted_power')
        assert node.live.estimator.counters.velocity_accepted == 30
    finally:
        h.close()


def test_output_qos_profiles(context: Context) -> None:
    node = make_node(context)
    h = Harness(context, node)
    try:
        h.spin_for(0.3)
        infos = {name: h.probe.get_publishers_info_by_topic(name)
                 for name in ('/predicted_power', '/energy_to_go', '/soc_at_route_end',
                              '/diagnostics', '/energy_to_go_band')}
        for name, info in infos.items():
            ours = [i for i in info if i.node_name == 'estimator']
            assert ours, name
            assert ours[0].qos_profile.reliability == ReliabilityPolicy.RELIABLE, name
        for name in ('/energy_to_go', '/soc_at_route_end', '/energy_to_go_band'):
            ours = [i for i in infos[name] if i.node_name == 'estimator'][0]
            assert ours.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL, name
        subs = h.probe.get_subscriptions_info_by_topic('/velocity')
        ours_sub = [i for i in subs if i.node_name == 'estimator'][0]
        assert ours_sub.qos_profile.reliability == ReliabilityPolicy.BEST_EFFORT
    finally:
        h.close()


# ---- namespace, remapping, time ------------------------------------------------------------
def test_namespace_and_remapping(context: Context, tmp_path: Path) -> None:
    params = write_params(tmp_path / 'ns.yaml', {}, section='/**')
    node = make_node(context, params, extra=['-r', '__ns:=/bus7', '-r', 'velocity:=/can/speed'])
    h = Harness(context, node)
    try:
        power = h.subscribe('/bus7/predicted_power', Float64, RELIABLE)
        vel = h.publisher('/can/speed', TwistStamped)
        for t_s, v in speed_profile(10):
            vel.publish(twist(t_s, v))
        h.spin_until(lambda: len(power) >= 10, what='/bus7/predicted_power')
        assert node.resolve_topic_name('energy_to_go') == '/bus7/energy_to_go'
        assert node.get_fully_qualified_name() == '/bus7/estimator'
    finally:
        h.close()


def test_time_going_backwards_resets_trip_state(context: Context) -> None:
    node = make_node(context, extra=['-p', 'use_sim_time:=true'])
    h = Harness(context, node)
    try:
        clock = h.publisher('/clock', Clock)
        vel = h.publisher('velocity', TwistStamped)
        clock.publish(Clock(clock=stamp(T0_S + 10.0)))
        h.spin_until(lambda: node.now_s() == pytest.approx(T0_S + 10.0), what='sim clock')
        resets_before = node.clock_resets
        for t_s, v in speed_profile(30):
            vel.publish(twist(t_s + 10.0, v))
        h.spin_until(lambda: node.live.estimator.counters.velocity_accepted >= 30,
                     what='samples')
        assert node.live.estimator.position_m > 0.0
        clock.publish(Clock(clock=stamp(T0_S)))  # looped bag: back to its start
        h.spin_until(lambda: node.clock_resets > resets_before, what='reset on backward jump')
        assert node.live.estimator.position_m == 0.0
        assert node.live.estimator.counters.velocity_accepted == 0
        # the next loop's samples are accepted again
        for t_s, v in speed_profile(5):
            vel.publish(twist(t_s, v))
        h.spin_until(lambda: node.live.estimator.counters.velocity_accepted >= 5,
                     what='samples after reset')
    finally:
        h.close()


def test_diagnostics_message(context: Context) -> None:
    node = make_node(context)
    h = Harness(context, node)
    try:
        diags = h.subscribe('/diagnostics', DiagnosticArray, RELIABLE)
        h.spin_until(lambda: len(diags) > 0, timeout_s=5.0, what='/diagnostics')
        first = {st.name: st for st in diags[-1].status}
        assert list(first) == ['/estimator: inputs', '/estimator: estimation',
                               '/estimator: adaptation', '/estimator: energy to go']
        inputs = first['/estimator: inputs']
        assert inputs.level == b'\x03'  # no velocity at all: STALE, not ERROR
        assert inputs.message.startswith('velocity never received; dc_power never received')
        assert {st.hardware_id for st in diags[-1].status} == {'/estimator'}
        vel = h.publisher('velocity', TwistStamped)
        t0 = node.now_s()
        for k in range(20):
            vel.publish(twist(t0 + 0.05 * k, 5.0))
        vel.publish(twist(t0 + 1.05, float('nan')))
        h.spin_until(lambda: node.live.estimator.counters.velocity_rejected == 1,
                     what='samples')
        count = len(diags)
        h.spin_until(lambda: len(diags) > count, timeout_s=5.0, what='/diagnostics')
        by_name = {st.name: st for st in diags[-1].status}
        status = by_name['/estimator: inputs']
        assert status.level == b'\x03'  # dc_power never received: STALE
        assert status.message == ('dc_power never received; no weather: standard atmosphere; '
                                  'rejected samples in window')
        assert by_name['/estimator: adaptation'].message == 'no dc_power: not adapting'
        assert by_name['/estimator: estimation'].level == b'\x00'
        values = {kv.key: kv.value for st in diags[-1].status for kv in st.values}
        assert values['weather_source'] == 'standard'
        assert values['rejected_velocity_since_start'] == '1'
        assert values['velocity_received'] == '21'
        assert float(values['route_position_m']) == pytest.approx(5.0 * 0.05 * 19, rel=1e-6)
        assert {'energy_used_kwh', 'energy_predicted_kwh', 'velocity_rate_hz',
                'velocity_staleness_s', 'mass_estimate_kg', 'air_density_kg_m3',
                'callback_errors', 'clock_resets'} <= set(values)
        assert values['callback_errors'] == '0'
    finally:
        h.close()


def test_no_route_publishes_no_energy_to_go(context: Context, tmp_path: Path) -> None:
    params = write_params(tmp_path / 'noroute.yaml', {'route_file': ''})
    node = make_node(context, params)
    h = Harness(context, node)
    try:
        etg = h.subscribe('energy_to_go', Float64, LATCHED)
        diags = h.subscribe('/diagnostics', DiagnosticArray, RELIABLE)
        h.spin_until(lambda: len(diags) > 0, timeout_s=5.0, what='/diagnostics')
        h.spin_for(0.6)
        assert etg == []
        etg_status = [st for st in diags[-1].status if st.name.endswith(': energy to go')][0]
        assert (etg_status.level, etg_status.message) == (b'\x01', 'no route: no energy_to_go')
        assert node.live.energy_to_go_j() is None
    finally:
        h.close()


# ---- parameters ----------------------------------------------------------------------------
def test_parameters_declared_with_descriptors(context: Context) -> None:
    node = make_node(context)
    try:
        for spec in PARAMS:
            desc = node.describe_parameter(spec.name)
            assert not desc.read_only, spec.name  # refused by the node's callback, with why
            assert desc.additional_constraints.startswith(
                'may change at run time' if not spec.read_only else 'fixed at start-up'), spec.name
            assert spec.description.split(' ')[0] in desc.description, spec.name
            if spec.ptype == 'double' and spec.min is not None:
                rng = desc.floating_point_range[0]
                assert (rng.from_value, rng.to_value) == (spec.min, spec.max), spec.name
            if spec.ptype == 'int' and spec.min is not None:
                rng = desc.integer_range[0]
                assert (rng.from_value, rng.to_value) == (spec.min, spec.max), spec.name
        assert '[kg]' in node.describe_parameter('vehicle.mass_kg').description
        assert node.get_parameter('vehicle.mass_kg').value == 15000.0
        result = node.set_parameters([Parameter('vehicle.mass_kg', value=16000.0)])[0]
        assert not result.successful  # fixed at start-up: refused, and the reason says why
        assert result.reason.startswith('vehicle.mass_kg cannot change at run time: the '
                                        'vehicle model')
        assert node.get_parameter('vehicle.mass_kg').value == 15000.0
    finally:
        node.destroy_node()


@pytest.mark.parametrize('overrides, name', [
    ({'vehicle.mass_kg': 15000}, 'vehicle.mass_kg'),           # int for a double (Jazzy too)
    ({'vehicle.mass': 15000.0}, 'vehicle.mass'),               # unknown: rclpy would ignore it
    ({'vehicle.drag_coefficient': 7.0}, 'vehicle.drag_coefficient'),   # out of range
    ({'vehicle.frontal_area_m2': None}, 'vehicle.frontal_area_m2'),    # required, missing
    ({'estimator.derivative_window_samples': 2.5}, 'estimator.derivative_window_samples'),
    ({'route_file': 3.0}, 'route_file'),
])
def test_bad_parameters_are_refused_by_name(context: Context, tmp_path: Path,
                                            overrides: dict[str, Any], name: str) -> None:
    params = write_params(tmp_path / 'bad.yaml', overrides)
    with pytest.raises(ParamError) as err:
        make_node(context, params)
    assert str(err.value).startswith(name + ':')


def test_unknown_command_line_override_is_refused(context: Context) -> None:
    with pytest.raises(ParamError, match=r'^vehicle\.masss: unknown parameter'):
        make_node(context, extra=['-p', 'vehicle.masss:=1.0'])


def test_missing_route_file_is_a_configuration_error(context: Context, tmp_path: Path) -> None:
    params = write_params(tmp_path / 'p.yaml', {'route_file': 'nowhere.csv'})
    with pytest.raises(ValueError, match='nowhere.csv'):
        make_node(context, params)


def test_relative_files_resolve_against_params_file_folder(context: Context,
                                                           tmp_path: Path,
                                                           monkeypatch: pytest.MonkeyPatch
                                                           ) -> None:
    folder = tmp_path / 'cfg'
    folder.mkdir()
    shutil.copy(REPO / 'config' / 'reference_route.csv', folder / 'my_route.csv')
    shutil.copy(REPO / 'config' / 'loss_map.csv', folder / 'my_map.csv')
    params = write_params(folder / 'p.yaml', {'route_file': 'my_route.csv',
                                              'powertrain.loss_map_file': 'my_map.csv'})
    monkeypatch.chdir(tmp_path)  # the CWD must not matter
    node = make_node(context, params)
    try:
        assert node.params.resolve('route_file') == folder / 'my_route.csv'
        assert node.params.resolve('powertrain.loss_map_file') == folder / 'my_map.csv'
        assert node.live.estimator.route is not None
    finally:
        node.destroy_node()
    # without a params file: relative to the CWD
    monkeypatch.chdir(folder)
    cli = ['-p', 'vehicle.mass_kg:=15000.0', '-p', 'vehicle.frontal_area_m2:=8.2',
           '-p', 'vehicle.drag_coefficient:=0.7',
           '-p', 'vehicle.rolling_resistance_coefficient:=0.0085',
           '-p', 'vehicle.wheel_radius_m:=0.48', '-p', 'vehicle.gear_ratio:=6.2',
           '-p', 'route_file:=my_route.csv']
    node = make_node(context, None, extra=cli)
    try:
        assert node.params.resolve('route_file') == folder / 'my_route.csv'
        assert node.live.estimator.route is not None
    finally:
        node.destroy_node()


def test_extra_params_file_does_not_move_relative_files(context: Context,
                                                        tmp_path: Path) -> None:
    """As launch_ros does: the bundled file, then a generated one with other parameters."""
    extra = tmp_path / 'launch_params.yaml'
    extra.write_text(yaml.safe_dump({'/**': {'ros__parameters': {'use_sim_time': False,
                                                                 'vehicle.mass_kg': 16000.0}}}))
    node = make_node(context, CONFIG, extra=['--params-file', str(extra)])
    try:
        assert node.params['vehicle.mass_kg'] == 16000.0
        assert node.params.resolve('route_file') == REPO / 'config' / 'reference_route.csv'
        assert (node.params.resolve('powertrain.loss_map_file')
                == REPO / 'config' / 'loss_map.csv')
    finally:
        node.destroy_node()


def test_find_params_file() -> None:
    assert find_params_file(['x', '--ros-args', '--params-file', 'a.yaml']) == Path('a.yaml')
    assert find_params_file(['--ros-args', '--params-file', 'a.yaml'],
                            ['--ros-args', '--params-file', 'b.yaml']) == Path('b.yaml')
    assert find_params_file(['--params-file', 'a.yaml']) is None  # outside --ros-args
    assert find_params_file(['--ros-args', '-p', 'x:=1', '--', '--params-file', 'a']) is None
    assert find_params_file(None, []) is None


# ---- pure helpers --------------------------------------------------------------------------
def test_conversions() -> None:
    assert conv.stamp_to_s(Time(sec=12, nanosec=500_000_000)) == 12.5
    assert conv.time_to_s(1_700_000_000_250_000_000) == pytest.approx(1.70000000025e9,
                                                                       abs=1e-6)
    msg = BatteryState(percentage=float('nan'), charge=200.0, capacity=float('nan'),
                       design_capacity=400.0, voltage=0.0)
    assert conv.battery_fields(msg) == (None, 200.0, 400.0, None)
    assert conv.relative_humidity(RelativeHumidity(relative_humidity=0.4)) == 0.4


class _Rec:
    def __init__(self, level: int, message: str, values: dict[str, str]) -> None:
        self.level, self.message, self.values = level, message, values


def test_diagnostics_merge_worst_level_and_joined_messages() -> None:
    level, message, values = merge_records([_Rec(0, 'fine', {'a_kwh': '1'}),
                                            _Rec(1, 'stale velocity', {'b_s': '2'}),
                                            _Rec(2, 'no route; stale velocity', {})])
    assert level == 2
    assert message == 'stale velocity; no route'
    assert values == {'a_kwh': '1', 'b_s': '2'}
    msg = status_to_msg(_Rec(0, 'all inputs fresh', {'x': '1'}), 'energy prediction')
    assert (msg.level, msg.message, msg.name) == (b'\x00', 'all inputs fresh',
                                                  'estimator: energy prediction')
    assert [(kv.key, kv.value) for kv in msg.values] == [('x', '1')]
    assert msg.hardware_id == 'busenergy_ros'


def test_status_crosses_error_warn_ok_without_callback_errors(context: Context) -> None:
    """STALE (nothing yet) -> ERROR (battery too low for the route) -> WARN (no weather) -> OK.

    rclpy pins the severity of a logging call site: one call site logging ERROR and then WARN
    raised ``ValueError`` in the diagnostics timer (counted in ``callback_errors``).
    """
    node = make_node(context)
    h = Harness(context, node)
    try:
        diags = h.subscribe('/diagnostics', DiagnosticArray, RELIABLE)
        vel = h.publisher('velocity', TwistStamped)
        power = h.publisher('powertrain/dc_power', Float64)
        battery = h.publisher('battery', BatteryState)
        temp = h.publisher('weather/temperature', Temperature)
        pres = h.publisher('weather/pressure', FluidPressure)
        hum = h.publisher('weather/humidity', RelativeHumidity)
        levels: list[bytes] = []

        def worst() -> bytes:
            return max(s.level for s in diags[-1].status) if diags else b'\xff'

        def feed_until(level: bytes, soc: float, weather: bool, what: str) -> None:
            end = time.monotonic() + 15.0
            while worst() != level:
                if time.monotonic() > end:
                    raise AssertionError(f'timed out waiting for {what}: last '
                                         f'{[(s.level, s.message) for s in diags[-1].status]}')
                now = node.now_s()
                header = twist(now, 0.0).header
                vel.publish(twist(now, 8.0))
                power.publish(Float64(data=60_000.0))
                battery.publish(BatteryState(header=header, percentage=soc, voltage=650.0,
                                             capacity=400.0, charge=float('nan'),
                                             design_capacity=float('nan')))
                if weather:
                    temp.publish(Temperature(header=header, temperature=15.0))
                    pres.publish(FluidPressure(header=header, fluid_pressure=101_000.0))
                    hum.publish(RelativeHumidity(header=header, relative_humidity=0.5))
                h.spin_for(0.05)
            levels.append(worst())

        h.spin_until(lambda: len(diags) > 0, timeout_s=5.0, what='/diagnostics')
        levels.append(worst())
        feed_until(b'\x02', soc=0.01, weather=False, what='ERROR (route cannot be completed)')
        feed_until(b'\x01', soc=0.9, weather=False, what='WARN (no weather)')
        feed_until(b'\x00', soc=0.9, weather=True, what='OK (every input)')
        assert levels == [b'\x03', b'\x02', b'\x01', b'\x00']
        assert node.callback_errors == 0
        values = {kv.key: kv.value for s in diags[-1].status for kv in s.values}
        assert values['callback_errors'] == '0'
    finally:
        h.close()


# ---- fleet identity and run-time control ---------------------------------------------------
def _steady(h: Harness, vel: Any, power_box: list[Any], v_mps: float, n: int) -> float:
    """Publish n samples of constant speed (10 Hz stamps, going on from the last ones); the
    last predicted power."""
    last = h.node.live.estimator.t_last_s
    # The first batch ends now: stamps never run ahead of the node clock by more than
    # estimator.max_future_s (the batches are published at once, not at 10 Hz).
    t0 = h.node.now_s() - 0.1 * n if last is None else last + 0.1
    start = len(power_box)
    for k in range(n):
        vel.publish(twist(t0 + 0.1 * k, v_mps))
        h.executor.spin_once(timeout_sec=0.0)
    h.spin_until(lambda: len(power_box) >= start + n, what='predicted_power')
    return float(power_box[-1].data)


def test_vehicle_id_reset_trip_and_run_time_parameters(context: Context, tmp_path: Path) -> None:
    from rclpy.parameter_client import AsyncParameterClient
    from std_srvs.srv import Trigger

    flat = tmp_path / 'flat_route.csv'  # flat: at steady speed only aux_power_w changes
    flat.write_text('s_m,elevation_m,speed_limit_mps,stop_dwell_s\n0,0,12,0\n5000,0,12,0\n')
    params = write_params(tmp_path / 'bus.yaml', {'vehicle_id': 'bus-17',
                                                  'route_file': str(flat)}, section='/**')
    node = make_node(context, params, extra=['-r', '__ns:=/bus_17'])
    h = Harness(context, node)
    try:
        diags = h.subscribe('/diagnostics', DiagnosticArray, RELIABLE)
        power = h.subscribe('/bus_17/predicted_power', Float64, RELIABLE)
        vel = h.publisher('/bus_17/velocity', TwistStamped)
        h.spin_until(lambda: len(diags) > 0, timeout_s=5.0, what='/diagnostics')
        assert {st.hardware_id for st in diags[-1].status} == {'bus-17'}
        assert all(st.name.startswith('/bus_17/estimator: ') for st in diags[-1].status)

        # aux_power_w at run time: at steady speed the prediction rises by exactly that much
        before = _steady(h, vel, power, 10.0, 30)
        client = AsyncParameterClient(h.probe, '/bus_17/estimator')
        assert client.wait_for_services(timeout_sec=10.0)

        def set_param(name: str, value: Any) -> Any:
            future = client.set_parameters([Parameter(name, value=value)])
            h.spin_until(future.done, what=f'set {name}')
            return future.result().results[0]

        assert set_param('powertrain.aux_power_w', 12_000.0).successful
        after = _steady(h, vel, power, 10.0, 30)
        assert after - before == pytest.approx(12_000.0, rel=1e-9)
        assert node.live.model.aux_power_w == 12_000.0

        # a start-up parameter is refused with the reason; the value stays
        refused = set_param('vehicle.mass_kg', 16_000.0)
        assert not refused.successful and 'cannot change at run time' in refused.reason
        assert node.get_parameter('vehicle.mass_kg').value == 15_000.0
        # out of range is refused by name
        assert not set_param('powertrain.aux_power_w', -5.0).successful
        assert node.live.model.aux_power_w == 12_000.0

        # route_file: an unreadable file is refused with the reason, the old route stays
        old_route = node.live.route
        bad = tmp_path / 'bad_route.csv'
        bad.write_text('s_m,elevation_m\n0,1\n')
        result = set_param('route_file', str(bad))
        assert not result.successful
        assert result.reason.startswith('route_file: ') and 'old route stays' in result.reason
        assert node.live.route is old_route
        short = tmp_path / 'short_route.csv'
        short.write_text('s_m,elevation_m,speed_limit_mps,stop_dwell_s\n0,0,12,0\n'
                         '500,0,12,0\n1000,0,12,0\n')
        assert set_param('route_file', 'short_route.csv').successful  # relative: params dir
        assert node.live.route is not None and node.live.route.length_m == 1000.0
        assert node.get_parameter('route_file').value == 'short_route.csv'

        # adaptation.enabled and a diagnostics setting
        assert set_param('adaptation.enabled', False).successful
        assert node.live.adaptation_enabled is False
        assert set_param('diagnostics.stale_timeout_s', 30.0).successful
        assert node.live.stale_timeout_s == 30.0

        # ~/reset_trip: a new trip (position and energies back to 0), success: true
        assert node.live.estimator.position_m > 0.0
        reset = h.probe.create_client(Trigger, '/bus_17/estimator/reset_trip')
        assert reset.wait_for_service(timeout_sec=10.0)
        future = reset.call_async(Trigger.Request())
        h.spin_until(future.done, what='reset_trip')
        assert future.result().success
        assert node.live.estimator.position_m == 0.0
        assert node.live.estimator.predicted.net_j == 0.0
        assert node.live.trips_started == 2 and node.live.resets == 0
    finally:
        h.close()


def test_shared_fleet_file_unknown_key_warns_own_section_refuses(context: Context,
                                                                 tmp_path: Path) -> None:
    shared = write_params(tmp_path / 'fleet.yaml', {'other_node.gain': 2.0}, section='/**')
    node = make_node(context, shared, extra=['-r', '__ns:=/bus_3'])
    try:
        assert node.get_fully_qualified_name() == '/bus_3/estimator'
        assert node.params['vehicle.mass_kg'] == 15000.0
    finally:
        node.destroy_node()
    own = write_params(tmp_path / 'own.yaml', {'other_node.gain': 2.0},
                       section='/bus_3/estimator')
    with pytest.raises(ParamError, match=r'^other_node\.gain: unknown parameter'):
        make_node(context, own, extra=['-r', '__ns:=/bus_3'])


def test_section_not_matching_the_namespaced_node_is_named(context: Context) -> None:
    with pytest.raises(ParamError) as err:
        make_node(context, CONFIG, extra=['-r', '__ns:=/bus_17'])
    text = str(err.value)
    assert text.startswith('vehicle.mass_kg: required parameter is missing')
    assert '"estimator:" in estimator.yaml do not apply' in text and '/bus_17/estimator' in text


def test_odometry_velocity_and_battery_state_power(context: Context, tmp_path: Path) -> None:
    from nav_msgs.msg import Odometry

    params = write_params(tmp_path / 'p.yaml', {'inputs.velocity_type': 'odometry',
                                                'inputs.dc_power_source': 'battery_state'})
    node = make_node(context, params)
    h = Harness(context, node)
    try:
        power = h.subscribe('predicted_power', Float64, RELIABLE)
        odom = h.publisher('velocity', Odometry)
        battery = h.publisher('battery', BatteryState)
        for t_s, v in speed_profile(20):
            msg = Odometry()
            msg.header.stamp = stamp(t_s)
            msg.twist.twist.linear.x = v
            odom.publish(msg)
            bat = BatteryState(voltage=650.0, current=-100.0, percentage=0.8,
                               charge=float('nan'), capacity=400.0,
                               design_capacity=float('nan'))
            bat.header.stamp = stamp(t_s)
            battery.publish(bat)
        h.spin_until(lambda: len(power) >= 20 and node.live.estimator.counters.power_accepted
                     >= 20, what='odometry and battery power')
        assert node.live.estimator.last_measured_power_w == pytest.approx(65_000.0)
        assert node.live.soc_now == pytest.approx(0.8)
        names = {name for name, _ in h.probe.get_topic_names_and_types()}
        assert '/powertrain/dc_power' not in names  # not subscribed in this mode
    finally:
        h.close()
