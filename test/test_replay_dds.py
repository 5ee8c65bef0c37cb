"""Bag over DDS into the real node process, against the in-process replay (same estimator).

The first :data:`SPAN_S` seconds of the bundled SYNTHETIC reference trip are published in log
order at :data:`SPEED_UP` times real time, with ``/clock`` advanced to each message's log time,
to ``python -m busenergy_ros estimator ... -p use_sim_time:=true`` running as a separate
process. The test records ``predicted_power`` and ``energy_to_go`` and checks:

- no message lost: one ``predicted_power`` per published ``velocity`` message (the node's
  inputs made reliable with ``qos_overrides`` parameters, as a lossless bag replay should);
- the values equal the in-process ``replay`` of the same messages (``run_replay``): at
  least :data:`SAME_SHARE` of them to :data:`SAME_RTOL`, all to :data:`POWER_RTOL` relative
  + :data:`WEATHER_ATOL_W` (DDS does not order messages across topics, so a weather sample may
  land a message earlier or later than in the bag, and the air density differs for a sample
  or two; measured: median 2e-8, 99th percentile 5e-5, worst 1.5e-3 relative);
- no sample rejected by the node (``/diagnostics``);
- the node's measured energy so far and its last ``energy_to_go`` agree with the replay's
  within :data:`USED_TOL_PCT` % and :data:`ETG_TOL_PCT` % (of the energy to go at the start).
  These two depend on *when* the node receives ``dc_power``: a ``Float64`` has no stamp, so
  its time comes from the node clock at receipt (de-jittered by ``ArrivalClock``), and over
  DDS faster than real time with ``/clock`` as one more topic the node sometimes sees a
  receive-time gap longer than ``estimator.max_gap_s``, which it does not integrate across.
  Measured over repeated runs at 20x on the 2-core machine: energy used within 0.4-3.6 %
  of the replay in most runs, -11 % in two of ten; energy to go within 1.3 %. (On a bus, in
  real time, the receive time is the sample time plus the transport latency.)
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import rclpy
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import TwistStamped
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import FluidPressure, RelativeHumidity, Temperature
from std_msgs.msg import Float64

from busenergy_ros import bagio
from busenergy_ros.core.settings import load_settings
from busenergy_ros.core.replay import merged_order, run_replay

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / 'config' / 'estimator.yaml'
BAG = REPO / 'bags' / 'reference_trip'
SPAN_S = 300.0
SPEED_UP = 12.0
POWER_RTOL = 2e-3
SAME_RTOL = 1e-4
POWER_ATOL_W = 1.0
# A weather sample that DDS delivers one message earlier or later changes the air density of a
# sample by up to ~1e-3 (relative): that moves the aero power (a few kW at city speeds) by a few
# watts even where the net power is near zero (measured: 1.5 W at -70 W net under load 15).
WEATHER_ATOL_W = 10.0
ETG_TOL_PCT = 5.0
USED_TOL_PCT = 20.0
SAME_SHARE = 0.99
RELIABLE = QoSProfile(depth=2000, reliability=ReliabilityPolicy.RELIABLE)
LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)

pytestmark = pytest.mark.slow

# Lossless replay: the inputs' sensor-data QoS (best effort) made reliable through the standard
# ROS 2 QoS overrides. Best effort lost 5-12 of 4001 velocity messages at 20x on a loaded
# 2-core machine (and none when it was idle).
RELIABLE_INPUTS = [arg for topic in ('velocity', 'powertrain/dc_power', 'weather/temperature',
                                     'weather/pressure', 'weather/humidity')
                   for arg in ('-p', f'qos_overrides./{topic}.subscription.reliability:='
                                     'reliable')]
# ... and deeper velocity and predicted_power queues: reliable keep-last drops what a busy
# reader has not taken yet (2228 of 3001 predictions arrived once on a machine loaded 5x its
# cores, with depths 200 and 10).
RELIABLE_INPUTS += ['-p', 'qos_overrides./velocity.subscription.depth:=2000',
                    '-p', 'qos_overrides./predicted_power.publisher.depth:=2000']


def truncated_trip() -> bagio.TripData:
    trip = bagio.read_trip(BAG)
    fields = {}
    for t_name, v_name in (('velocity_t_s', 'velocity_mps'), ('power_t_s', 'power_w'),
                           ('temperature_t_s', 'temperature_c'),
                           ('pressure_t_s', 'pressure_pa'), ('humidity_t_s', 'humidity_rel')):
        t = getattr(trip, t_name)
        keep = t <= SPAN_S
        fields[t_name] = t[keep]
        fields[v_name] = getattr(trip, v_name)[keep]
    fields['velocity_log_t_s'] = trip.velocity_log_t_s[trip.velocity_t_s <= SPAN_S]
    return bagio.TripData(t0_ns=trip.t0_ns, has_power=True, **fields)


def stamp(t0_ns: int, t_s: float) -> Time:
    ns = t0_ns + int(round(t_s * 1e9))
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def test_bag_over_dds_matches_in_process_replay(tmp_path: Path) -> None:
    trip = truncated_trip()
    # The published power's slope order is chosen from the measured power
    # (estimator.power_order_selection), whose Float64 samples take their time from the node's
    # clock at receipt: over DDS a switch may come some pairs earlier or later than in the bag
    # (test/test_power_order.py covers the choice). Here the filter's own power is compared.
    expected = run_replay(trip, load_settings(CONFIG, overrides={
        'estimator.power_order_selection': False}))
    env = dict(os.environ)
    env['PYTHONPATH'] = os.pathsep.join(p for p in (str(REPO), env.get('PYTHONPATH', '')) if p)
    log_path = tmp_path / 'node.log'
    with log_path.open('wb') as log:
        node_proc = subprocess.Popen(
            [sys.executable, '-m', 'busenergy_ros', 'estimator', '--ros-args', '--params-file',
             str(CONFIG), '-p', 'use_sim_time:=true', '-p',
             'estimator.power_order_selection:=false', *RELIABLE_INPUTS], cwd=REPO, env=env,
            stdout=log,
            stderr=subprocess.STDOUT)
    context = Context()
    rclpy.init(context=context)
    node = rclpy.create_node('bag_player', context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    try:
        pubs = {
            'clock': node.create_publisher(Clock, '/clock', RELIABLE),
            'velocity': node.create_publisher(TwistStamped, 'velocity', RELIABLE),
            'power': node.create_publisher(Float64, 'powertrain/dc_power', RELIABLE),
            'temperature': node.create_publisher(Temperature, 'weather/temperature', RELIABLE),
            'pressure': node.create_publisher(FluidPressure, 'weather/pressure', RELIABLE),
            'humidity': node.create_publisher(RelativeHumidity, 'weather/humidity', RELIABLE),
        }
        predicted: list[float] = []
        etg: list[float] = []
        node.create_subscription(Float64, 'predicted_power',
                                 lambda m: predicted.append(m.data), RELIABLE)
        node.create_subscription(Float64, 'energy_to_go', lambda m: etg.append(m.data), LATCHED)
        diags: list[dict[str, str]] = []
        node.create_subscription(
            DiagnosticArray, '/diagnostics',
            lambda m: diags.append({kv.key: kv.value for st in m.status for kv in st.values}),
            RELIABLE)
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline:  # discovery: every input matched, outputs too
            executor.spin_once(timeout_sec=0.05)
            if (all(p.get_subscription_count() >= 1 for p in pubs.values())
                    and node.count_publishers('predicted_power') >= 1):
                break
            assert node_proc.poll() is None, log_path.read_text()
        else:
            pytest.fail('node never matched the test publishers:\n' + log_path.read_text())

        kinds, index, times = merged_order(trip)
        order_t = np.where(kinds == 4, trip.velocity_log_t_s[np.minimum(
            index, len(trip.velocity_log_t_s) - 1)], times)
        t0 = trip.t0_ns
        start = time.perf_counter()
        last_clock = -1.0
        for kind, i, t_sample, t_log in zip(kinds.tolist(), index.tolist(), times.tolist(),
                                            order_t.tolist(), strict=True):
            due = start + t_log / SPEED_UP
            while time.perf_counter() < due:
                executor.spin_once(timeout_sec=max(0.0, min(0.002, due - time.perf_counter())))
            if kind == 4 and t_log > last_clock:
                # One /clock tick per speed sample (10 Hz, like a bag player's clock): the node
                # takes one message per ready subscription per executor cycle, so /clock stays
                # in step with the inputs instead of queueing twice as many messages.
                pubs['clock'].publish(Clock(clock=stamp(t0, t_log)))
                last_clock = t_log
            if kind == 4:
                msg = TwistStamped()
                msg.header.stamp = stamp(t0, t_sample)
                msg.twist.linear.x = float(trip.velocity_mps[i])
                pubs['velocity'].publish(msg)
            elif kind == 3:
                pubs['power'].publish(Float64(data=float(trip.power_w[i])))
            elif kind == 0:
                m = Temperature(temperature=float(trip.temperature_c[i]))
                m.header.stamp = stamp(t0, t_sample)
                pubs['temperature'].publish(m)
            elif kind == 1:
                m = FluidPressure(fluid_pressure=float(trip.pressure_pa[i]))
                m.header.stamp = stamp(t0, t_sample)
                pubs['pressure'].publish(m)
            else:
                m = RelativeHumidity(relative_humidity=float(trip.humidity_rel[i]))
                m.header.stamp = stamp(t0, t_sample)
                pubs['humidity'].publish(m)
        wall = time.perf_counter() - start
        n_expected = len(expected.predicted_w)
        deadline = time.monotonic() + 20.0
        while len(predicted) < n_expected and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
        settle = time.monotonic() + 2.5  # one more energy_to_go tick at the final clock
        n_etg = len(etg)
        while time.monotonic() < settle and len(etg) <= n_etg:
            pubs['clock'].publish(Clock(clock=stamp(t0, last_clock + 1.1)))
            executor.spin_once(timeout_sec=0.1)
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.shutdown(context=context)
        node_proc.send_signal(signal.SIGINT)
        try:
            code = node_proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            node_proc.kill()
            code = -9
    assert SPAN_S / wall >= 10.0, f'published at only {SPAN_S / wall:.1f}x real time'
    assert code == 0, log_path.read_text()
    assert len(predicted) == n_expected, (len(predicted), n_expected)  # nothing lost
    got, want = np.asarray(predicted), expected.predicted_w
    same = np.abs(got - want) <= SAME_RTOL * np.abs(want) + POWER_ATOL_W
    assert same.mean() >= SAME_SHARE, same.mean()
    np.testing.assert_allclose(got, want, rtol=POWER_RTOL, atol=WEATHER_ATOL_W)
    assert diags and diags[-1]['rejected_since_start'] == '0', diags[-1] if diags else None
    used_kwh = float(diags[-1]['energy_used_kwh'])
    replay_kwh = expected.live.estimator.measured.net_j / 3.6e6
    assert abs(used_kwh / replay_kwh - 1) <= USED_TOL_PCT / 100, (used_kwh, replay_kwh)
    assert etg, 'no energy_to_go received'
    scale = abs(expected.etg_predicted_j[0])
    assert abs(etg[-1] - expected.etg_predicted_j[-1]) <= ETG_TOL_PCT / 100 * scale, (
        etg[-1], expected.etg_predicted_j[-1])
