"""Property-based robustness: arbitrary messages into the node's callbacks.

Hypothesis builds sequences of velocity, dc_power, weather and battery messages with arbitrary
(NaN, inf, negative, huge) values and stamps going backwards or jumping, interleaved with the
timer callbacks and clock jumps. The node must never raise, never count a callback error (the
core handles everything), and everything it publishes must be finite.
"""
from __future__ import annotations

import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import rclpy
from builtin_interfaces.msg import Time
from geometry_msgs.msg import TwistStamped
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from rclpy.clock import ClockChange, TimeJump
from rclpy.context import Context
from rclpy.duration import Duration
from sensor_msgs.msg import BatteryState, FluidPressure, RelativeHumidity, Temperature
from std_msgs.msg import Float64

from busenergy_ros.node.estimator_node import EstimatorNode

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / 'config' / 'estimator.yaml'


class Spy:
    """Stands in for a publisher: keeps what was published."""

    def __init__(self) -> None:
        self.msgs: list[Any] = []

    def publish(self, msg: Any) -> None:
        self.msgs.append(msg)


@pytest.fixture(scope='module')
def node() -> Iterator[EstimatorNode]:
    ctx = Context()
    rclpy.init(args=[], context=ctx)
    n = EstimatorNode(context=ctx, cli_args=['--ros-args', '--params-file', str(CONFIG)],
                      global_args=[])
    n._pub_power = Spy()  # type: ignore[assignment]
    n._pub_etg = Spy()  # type: ignore[assignment]
    n._pub_band = Spy()  # type: ignore[assignment]
    n._pub_soc = Spy()  # type: ignore[assignment]
    n._pub_diag = Spy()  # type: ignore[assignment]
    yield n
    n.destroy_node()
    rclpy.try_shutdown(context=ctx)


f64 = st.one_of(st.floats(allow_nan=True, allow_infinity=True),
                st.floats(min_value=-5.0, max_value=45.0),  # plausible speeds dominate a bit
                st.sampled_from([0.0, -0.1, -1.0, 1e9, -1e9]))
f32 = st.floats(allow_nan=True, allow_infinity=True, width=32)
stamps = st.tuples(st.integers(0, 2**31 - 1), st.integers(0, 2**32 - 1))
near_stamps = st.tuples(st.integers(1_000, 1_010), st.integers(0, 999_999_999))


def _time(sec_nsec: tuple[int, int]) -> Time:
    return Time(sec=sec_nsec[0], nanosec=sec_nsec[1])


events = st.one_of(
    st.tuples(st.just('velocity'), st.one_of(stamps, near_stamps), f64),
    st.tuples(st.just('power'), st.none(), f64),
    st.tuples(st.just('temperature'), near_stamps, f64),
    st.tuples(st.just('pressure'), near_stamps, st.one_of(f64, st.floats(5e4, 1.2e5))),
    st.tuples(st.just('humidity'), near_stamps, f64),
    st.tuples(st.just('battery'), near_stamps, st.tuples(f32, f32, f32, f32)),
    st.tuples(st.just('energy_timer'), st.none(), st.none()),
    st.tuples(st.just('diagnostics_timer'), st.none(), st.none()),
    st.tuples(st.just('clock_jump'), st.none(), st.integers(-10**12, 10**12)),
)


def _drive(node: EstimatorNode, kind: str, stamp: Any, value: Any) -> None:
    if kind == 'velocity':
        msg = TwistStamped()
        msg.header.stamp = _time(stamp)
        msg.twist.linear.x = value
        node._on_velocity(msg)
    elif kind == 'power':
        node._on_power(Float64(data=value))
    elif kind == 'temperature':
        m = Temperature(temperature=value)
        m.header.stamp = _time(stamp)
        node._on_temperature(m)
    elif kind == 'pressure':
        m = FluidPressure(fluid_pressure=value)
        m.header.stamp = _time(stamp)
        node._on_pressure(m)
    elif kind == 'humidity':
        m = RelativeHumidity(relative_humidity=value)
        m.header.stamp = _time(stamp)
        node._on_humidity(m)
    elif kind == 'battery':
        pct, charge, cap, volt = value
        m = BatteryState(percentage=pct, charge=charge, capacity=cap, voltage=volt)
        m.header.stamp = _time(stamp)
        node._on_battery(m)
    elif kind == 'energy_timer':
        node._on_energy_timer()
    elif kind == 'diagnostics_timer':
        node._on_diagnostics_timer()
    elif kind == 'clock_jump':
        node._on_clock_jump(TimeJump(ClockChange.ROS_TIME_NO_CHANGE,
                                     Duration(nanoseconds=value)))


@settings(max_examples=150, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(st.lists(events, min_size=1, max_size=60))
def test_arbitrary_messages_never_break_the_node(node: EstimatorNode,
                                                 sequence: list[tuple[str, Any, Any]]) -> None:
    spies = [node._pub_power, node._pub_etg, node._pub_soc]
    marks = [len(s.msgs) for s in spies]  # type: ignore[attr-defined]
    band_mark = len(node._pub_band.msgs)  # type: ignore[attr-defined]
    for kind, stamp, value in sequence:
        _drive(node, kind, stamp, value)
    node._on_energy_timer()
    node._on_diagnostics_timer()
    assert node.callback_errors == 0
    for spy, mark in zip(spies, marks, strict=True):
        assert all(math.isfinite(m.data) for m in spy.msgs[mark:])  # type: ignore[attr-defined]
    assert all(all(math.isfinite(x) for x in m.data)
               for m in node._pub_band.msgs[band_mark:])  # type: ignore[attr-defined]
    diag = node._pub_diag.msgs[-1]  # type: ignore[attr-defined]
    assert all(st.level in (b'\x00', b'\x01', b'\x02', b'\x03') for st in diag.status)
    etg = node.live.energy_to_go_j()
    assert etg is not None and math.isfinite(etg)
    assert math.isfinite(node.live.estimator.position_m)
    assert math.isfinite(node.live.estimator.predicted.net_j)
    assert math.isfinite(node.live.estimator.measured.net_j)


def test_each_bad_sample_kind_is_counted(node: EstimatorNode) -> None:
    node.live.reset('test start')
    before = node.live.estimator.counters.velocity_rejected
    for v in (math.nan, math.inf, -3.0, 500.0):
        msg = TwistStamped()
        msg.header.stamp = Time(sec=2_000, nanosec=0)
        msg.twist.linear.x = v
        node._on_velocity(msg)
    assert node.live.estimator.counters.velocity_rejected == before + 4
    before_p = node.live.estimator.counters.power_rejected
    node._on_power(Float64(data=math.nan))
    node._on_power(Float64(data=5.0e7))  # spike above estimator.max_abs_power_w
    assert node.live.estimator.counters.power_rejected == before_p + 2
    assert node.callback_errors == 0
