"""Benchmarks of the estimator node (CONTRACT section 6).

Figures (last lines: one JSON object each):

* ``node_callback_cost_median`` / ``node_callback_cost_p99`` [us per velocity message]: the
  velocity callback body (message -> floats, ``LiveEstimator.on_velocity``, ``predicted_power``
  publish to a matched reliable subscriber over DDS) on an in-process node, 20 000 messages at
  100 Hz stamps with dc_power alongside. The executor's take/deserialize is not included; the
  next figure covers the whole path.
* ``node_max_input_rate`` [messages/s]: highest velocity rate, published from this process to
  the node running as a separate process (``python -m busenergy_ros estimator``), at which the
  node processed every message (its ``/diagnostics`` ``velocity_received`` equals the number
  sent) within 3 s of the end of a 2 s burst; rates x1.5 from 250/s until it falls behind.
* ``node_memory_growth_24h`` [MB]: resident-set growth of an in-process node between simulated
  hour 1 and hour 24 of 100 Hz velocity + 100 Hz dc_power, 1 Hz weather, the energy_to_go and
  diagnostics timers once per simulated second (sim time driven through the node's time
  source), the route looped every trip (resets included). Takes a few minutes.

* ``node_round_trip_median`` / ``echo_round_trip_median`` [us] and their ratio: velocity ->
  ``predicted_power`` round trip seen from this process, to the estimator and to a bare rclpy
  echo node (same QoS, same executor), both separate processes running side by side,
  alternating one message each (target: ratio <= 1.2).
* ``node_start_to_input_matched``, ``node_start_to_first_predicted_power`` and
  ``node_first_velocity_to_first_predicted_power`` [ms]: an estimator process spawned while
  velocity is published at 100 Hz (target: the last <= 400 ms; scipy is not on the path).
* ``two_nodes_1khz_messages_lost`` [messages]: two estimator processes, 1 kHz velocity each for
  10 s, reliable keep-all QoS overrides on their velocity subscriptions: velocity messages a
  node did not process or rejected (target: 0); ``two_nodes_1khz_drain_after_end`` [s]: how
  long after the end of publishing the nodes had processed the last message (a node that
  cannot keep up with 1 kHz falls behind but, with reliable keep-all QoS, loses nothing).

Usage: ``python bench/bench_node.py [--quick] [--dds-only]`` (``--quick``: 2 simulated hours of
the memory figure; ``--dds-only``: only the process-to-process figures).
"""
from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
CONFIG = REPO / 'config' / 'estimator.yaml'
FLEET = REPO / 'config' / 'fleet.yaml'

os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
os.environ.setdefault('ROS_DOMAIN_ID', str(100 + os.getpid() % 100))

import rclpy  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from geometry_msgs.msg import TwistStamped  # noqa: E402
from rclpy.context import Context  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402
from rosgraph_msgs.msg import Clock  # noqa: E402
from sensor_msgs.msg import FluidPressure, RelativeHumidity, Temperature  # noqa: E402
from std_msgs.msg import Float64  # noqa: E402

from busenergy_ros.node.estimator_node import EstimatorNode  # noqa: E402


def rss_mb() -> float:
    """Resident set size of this process [MB] (Linux /proc)."""
    for line in Path('/proc/self/status').read_text().splitlines():
        if line.startswith('VmRSS:'):
            return int(line.split()[1]) / 1024.0
    return math.nan


def drive_cycle_speed(t_s: float) -> float:
    """A stop-and-go city cycle [m/s] with a 60 s period (0 -> 12 m/s -> 0, 15 s standstill)."""
    phase = t_s % 60.0
    if phase < 15.0:
        return 0.8 * phase
    if phase < 35.0:
        return 12.0 + 0.3 * math.sin(phase)
    if phase < 45.0:
        return max(0.0, 12.0 - 1.2 * (phase - 35.0))
    return 0.0


def drive_cycle_accel(t_s: float) -> float:
    """The acceleration of :func:`drive_cycle_speed` [m/s^2]."""
    phase = t_s % 60.0
    if phase < 15.0:
        return 0.8
    if phase < 35.0:
        return 0.3 * math.cos(phase)
    if phase < 45.0:
        return -1.2
    return 0.0


def drive_cycle_power(model: Any, t_s: float) -> float:
    """A measured DC power for the cycle [W]: the node's declared model at the cycle's speed and
    acceleration (flat, standard air). It regenerates while braking, as a real logger's does,
    so the node's input checks stay quiet; a power that never regenerates is a logger fault
    the node warns about once per trip, and each loop of the cycle is a trip."""
    return float(model.power_scalar(drive_cycle_speed(t_s), drive_cycle_accel(t_s), 0.0, 1.2))


def set_stamp(stamp: Any, t_s: float) -> None:
    sec = math.floor(t_s)
    stamp.sec = int(sec)
    stamp.nanosec = min(999_999_999, int(round((t_s - sec) * 1e9)))


def make_node(ctx: Context, sim_time: bool) -> EstimatorNode:
    cli = ['--ros-args', '--params-file', str(CONFIG)]
    if sim_time:
        cli += ['-p', 'use_sim_time:=true']
    return EstimatorNode(context=ctx, cli_args=cli, global_args=[])


def bench_callback_cost(n: int = 20_000) -> tuple[float, float]:
    ctx = Context()
    rclpy.init(args=[], context=ctx)
    node = make_node(ctx, sim_time=False)
    probe = Node('bench_probe', context=ctx)
    probe.create_subscription(Float64, 'predicted_power', lambda m: None,
                              QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE))
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(node)
    executor.add_node(probe)
    end = time.monotonic() + 10.0
    while node._pub_power.get_subscription_count() == 0 and time.monotonic() < end:
        executor.spin_once(timeout_sec=0.05)
    msg = TwistStamped()
    power = Float64()
    costs: list[int] = []
    t0 = 10_000.0
    for k in range(n):
        t = t0 + 0.01 * k
        set_stamp(msg.header.stamp, t)
        msg.twist.linear.x = drive_cycle_speed(t)
        power.data = drive_cycle_power(node.live.model, t)
        a = time.perf_counter_ns()
        node._on_velocity(msg)
        costs.append(time.perf_counter_ns() - a)
        node._on_power(power)
        if k % 500 == 0:
            executor.spin_once(timeout_sec=0.0)
    assert node.live.estimator.counters.velocity_accepted == n
    executor.shutdown()
    probe.destroy_node()
    node.destroy_node()
    rclpy.try_shutdown(context=ctx)
    costs.sort()
    return costs[len(costs) // 2] / 1e3, costs[int(0.99 * len(costs))] / 1e3


def bench_max_input_rate() -> float:
    env = dict(os.environ)
    env['PYTHONPATH'] = os.pathsep.join(p for p in (str(REPO), env.get('PYTHONPATH', '')) if p)
    proc = subprocess.Popen([sys.executable, '-m', 'busenergy_ros', 'estimator', '--ros-args',
                             '--params-file', str(CONFIG), '--log-level', 'error'],
                            cwd=REPO, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    ctx = Context()
    rclpy.init(args=[], context=ctx)
    probe = Node('rate_probe', context=ctx)
    latest: dict[str, int] = {'received': -1}

    def on_diag(msg: DiagnosticArray) -> None:
        for kv in (kv for st in msg.status for kv in st.values):
            if kv.key == 'velocity_received':
                latest['received'] = int(kv.value)

    probe.create_subscription(DiagnosticArray, '/diagnostics', on_diag,
                              QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE))
    pub = probe.create_publisher(TwistStamped, 'velocity',
                                 QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE))
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(probe)
    best = 0.0
    try:
        end = time.monotonic() + 30.0
        while (pub.get_subscription_count() == 0 or latest['received'] < 0) \
                and time.monotonic() < end:
            executor.spin_once(timeout_sec=0.05)
        sent = 0
        t_stamp = 1_000.0
        msg = TwistStamped()
        rate = 250.0
        while rate <= 64_000.0:
            burst = int(rate * 2.0)
            start = time.perf_counter()
            for k in range(burst):
                due = start + k / rate
                while time.perf_counter() < due:
                    pass
                t_stamp += 0.01
                set_stamp(msg.header.stamp, t_stamp)
                msg.twist.linear.x = drive_cycle_speed(t_stamp)
                pub.publish(msg)
            achieved = burst / (time.perf_counter() - start)
            sent += burst
            deadline = time.monotonic() + 3.0
            while latest['received'] < sent and time.monotonic() < deadline:
                executor.spin_once(timeout_sec=0.05)
            ok = latest['received'] >= sent
            print(f'rate {rate:.0f}/s (achieved {achieved:.0f}/s): received '
                  f'{latest["received"]} of {sent} -> {"kept up" if ok else "fell behind"}',
                  file=sys.stderr)
            if not ok or achieved < 0.9 * rate:
                break
            best = achieved
            rate *= 1.5
            # let the diagnostics counter catch up exactly with the total before the next burst
            latest['received'] = min(latest['received'], sent)
    finally:
        executor.shutdown()
        probe.destroy_node()
        rclpy.try_shutdown(context=ctx)
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=15)
    return best


def bench_memory_24h(hours: float) -> tuple[float, float, float]:
    ctx = Context()
    rclpy.init(args=[], context=ctx)
    node = make_node(ctx, sim_time=True)
    msg = TwistStamped()
    power = Float64()
    clock = Clock()
    temp = Temperature(temperature=12.0)
    pres = FluidPressure(fluid_pressure=100_500.0)
    hum = RelativeHumidity(relative_humidity=0.6)
    route_len = node.live.route.length_m if node.live.route is not None else math.inf
    t0 = 100_000.0
    n = int(hours * 3600 * 100)
    rss_hour1 = math.nan
    wall = time.perf_counter()
    time_source = node._time_source
    for k in range(n):
        t = t0 + 0.01 * k
        set_stamp(clock.clock, t)
        time_source.clock_callback(clock)
        set_stamp(msg.header.stamp, t)
        msg.twist.linear.x = drive_cycle_speed(t)
        node._on_velocity(msg)
        power.data = drive_cycle_power(node.live.model, t)
        node._on_power(power)
        if k % 100 == 0:
            for m, cb in ((temp, node._on_temperature), (pres, node._on_pressure),
                          (hum, node._on_humidity)):
                m.header.stamp = msg.header.stamp
                cb(m)
            node._on_energy_timer()
            node._on_diagnostics_timer()
            if node.live.estimator.position_m > route_len:
                node.live.reset('bench: next trip')  # the bus starts the route again
        if k == 360_000:
            rss_hour1 = rss_mb()
    rss_end = rss_mb()
    elapsed = time.perf_counter() - wall
    assert node.callback_errors == 0
    node.destroy_node()
    rclpy.try_shutdown(context=ctx)
    print(f'memory: {hours:g} simulated h ({n} velocity messages) in {elapsed:.0f} s wall; '
          f'RSS after 1 h {rss_hour1:.1f} MB, at the end {rss_end:.1f} MB', file=sys.stderr)
    return rss_end - rss_hour1, rss_end, elapsed


# ---- DDS figures against other processes (round trip, start-up, two nodes at 1 kHz) --------
ECHO_NODE = '''
import sys
import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from geometry_msgs.msg import TwistStamped
from std_msgs.msg import Float64
from busenergy_ros.node.estimator_node import INPUT_QOS, PREDICTED_QOS

rclpy.init(args=sys.argv)
node = Node('echo', namespace=sys.argv[1])
pub = node.create_publisher(Float64, 'predicted_power', PREDICTED_QOS)
out = Float64()

def on_velocity(msg):
    out.data = msg.twist.linear.x
    pub.publish(out)

node.create_subscription(TwistStamped, 'velocity', on_velocity, INPUT_QOS)
executor = SingleThreadedExecutor()
executor.add_node(node)
try:
    executor.spin()
except (KeyboardInterrupt, ExternalShutdownException):
    pass
finally:
    node.destroy_node()
    rclpy.try_shutdown()
'''


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env['PYTHONPATH'] = os.pathsep.join(p for p in (str(REPO), env.get('PYTHONPATH', '')) if p)
    return env


def start_estimator(ns: str, *extra: str) -> subprocess.Popen[bytes]:
    """An estimator process in namespace ``ns`` (parameters: config/fleet.yaml, /** section)."""
    return subprocess.Popen(
        [sys.executable, '-m', 'busenergy_ros', 'estimator', '--ros-args', '--params-file',
         str(FLEET), '-r', f'__ns:={ns}', '--log-level', 'error', *extra],
        cwd=REPO, env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def _stop(*procs: subprocess.Popen[bytes]) -> None:
    for proc in procs:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
    for proc in procs:
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


class Probe:
    """This process's side: a node on a private context and an executor to spin it."""

    def __init__(self, name: str) -> None:
        self.ctx = Context()
        rclpy.init(args=[], context=self.ctx)
        self.node = Node(name, context=self.ctx)
        self.executor = SingleThreadedExecutor(context=self.ctx)
        self.executor.add_node(self.node)

    def wait(self, cond: Any, timeout_s: float, what: str) -> None:
        end = time.monotonic() + timeout_s
        while not cond():
            if time.monotonic() > end:
                raise RuntimeError(f'timed out waiting for {what}')
            self.executor.spin_once(timeout_sec=0.01)

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.ctx)


def bench_round_trip(n: int = 1000) -> tuple[float, float]:
    """Median velocity -> predicted_power round trip [us]: estimator vs bare echo node.

    Both run as separate processes at the same time with the same QoS (sensor-data input,
    reliable output); the probe sends one message, waits for the answer, and alternates between
    the two, so both see the same load on the shared machine.
    """
    from busenergy_ros.node.estimator_node import INPUT_QOS, PREDICTED_QOS
    est = start_estimator('/rt_est')
    echo = subprocess.Popen([sys.executable, '-c', ECHO_NODE, '/rt_echo'], cwd=REPO, env=_env(),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    probe = Probe('rt_probe')
    try:
        got = {'/rt_est': 0, '/rt_echo': 0}
        pubs = {}
        for ns in got:
            probe.node.create_subscription(Float64, f'{ns}/predicted_power',
                                           lambda m, ns=ns: got.__setitem__(ns, got[ns] + 1),
                                           PREDICTED_QOS)
            pubs[ns] = probe.node.create_publisher(TwistStamped, f'{ns}/velocity', INPUT_QOS)
        msg = TwistStamped()
        rtt: dict[str, list[float]] = {ns: [] for ns in got}
        t_stamp = time.time()
        # warm-up until both answer (discovery in both directions)
        probe.wait(lambda: all(p.get_subscription_count() > 0 for p in pubs.values()), 60.0,
                   'inputs matched')
        for ns, pub in pubs.items():
            def answered(ns: str = ns, pub: Any = pub) -> bool:
                nonlocal t_stamp
                t_stamp += 0.01
                set_stamp(msg.header.stamp, t_stamp)
                msg.twist.linear.x = 10.0
                before = got[ns]
                pub.publish(msg)
                end = time.monotonic() + 0.2
                while got[ns] == before and time.monotonic() < end:
                    probe.executor.spin_once(timeout_sec=0.005)
                return got[ns] > before
            probe.wait(answered, 60.0, f'{ns} answering')
        for k in range(2 * n):
            ns = '/rt_est' if k % 2 == 0 else '/rt_echo'
            t_stamp += 0.01
            set_stamp(msg.header.stamp, t_stamp)
            msg.twist.linear.x = 10.0 + 0.01 * (k % 7)
            before = got[ns]
            a = time.perf_counter()
            pubs[ns].publish(msg)
            while got[ns] == before:
                probe.executor.spin_once(timeout_sec=0.1)
                if time.perf_counter() - a > 0.5:
                    break  # lost (best-effort input): not counted
            else:
                rtt[ns].append(time.perf_counter() - a)
        med = {ns: sorted(v)[len(v) // 2] * 1e6 for ns, v in rtt.items()}
        print(f'round trip: estimator median {med["/rt_est"]:.0f} us ({len(rtt["/rt_est"])} '
              f'answers), echo median {med["/rt_echo"]:.0f} us ({len(rtt["/rt_echo"])})',
              file=sys.stderr)
        return med['/rt_est'], med['/rt_echo']
    finally:
        probe.close()
        _stop(est, echo)


def bench_start_to_first_prediction() -> tuple[float, float, float]:
    """Process start -> first predicted_power, with velocity available from the start [ms].

    A probe publishes velocity at 100 Hz before the estimator process is spawned. Returns
    ``(spawn -> input matched, spawn -> first predicted_power, first velocity published after
    the match -> first predicted_power)``; the last is the figure of the 400 ms target (the
    node's start path ends when its subscription exists: everything after that is the first
    message's own path; scipy is not imported on it).
    """
    from busenergy_ros.node.estimator_node import INPUT_QOS, PREDICTED_QOS
    probe = Probe('start_probe')
    first: dict[str, float] = {}

    def on_power(_msg: Float64) -> None:
        first.setdefault('power', time.perf_counter())

    probe.node.create_subscription(Float64, '/st/predicted_power', on_power, PREDICTED_QOS)
    pub = probe.node.create_publisher(TwistStamped, '/st/velocity', INPUT_QOS)
    msg = TwistStamped()
    spawn = time.perf_counter()
    proc = start_estimator('/st')
    try:
        next_pub = spawn
        while 'power' not in first and time.perf_counter() - spawn < 60.0:
            now = time.perf_counter()
            if now >= next_pub:
                set_stamp(msg.header.stamp, time.time())
                msg.twist.linear.x = 10.0
                pub.publish(msg)
                if 'matched' in first:
                    first.setdefault('velocity', now)
                next_pub += 0.01
                if 'matched' not in first and pub.get_subscription_count() > 0:
                    first['matched'] = time.perf_counter()
            probe.executor.spin_once(timeout_sec=0.001)
        if 'power' not in first:
            raise RuntimeError('no predicted_power within 60 s')
        ready = (first['matched'] - spawn) * 1e3
        total = (first['power'] - spawn) * 1e3
        after = (first['power'] - first.get('velocity', first['matched'])) * 1e3
        print(f'start: input matched {ready:.0f} ms after spawn, first predicted_power '
              f'{total:.0f} ms after spawn, {after:.0f} ms after the first velocity published '
              f'to the matched node', file=sys.stderr)
        return ready, total, after
    finally:
        probe.close()
        _stop(proc)


def bench_two_nodes_1khz(seconds: float = 10.0) -> tuple[int, int, float]:
    """Two estimator processes, 1 kHz velocity each, reliable QoS overrides on the inputs.

    The overrides make each node's velocity subscription reliable with ``keep_all`` history
    (``-p qos_overrides./NS/velocity.subscription.reliability:=reliable``, ``...history:=
    keep_all``); this process publishes reliable, keep_all too, so DDS may slow the publisher
    down but never drops a sample. Returns ``(sent per node, lost, drain [s])``: lost =
    velocity messages a node did not process (``velocity_received`` of its ``/diagnostics``,
    read until neither node made progress for 15 s) plus those it rejected (no
    ``predicted_power`` for them), over both nodes; drain = how long after the end of
    publishing the last one was processed (about 0 when the nodes keep up in real time).
    """
    from rclpy.qos import HistoryPolicy
    buses = ('/k1', '/k2')
    procs = [start_estimator(
        ns, '-p', f'qos_overrides.{ns}/velocity.subscription.reliability:=reliable',
        '-p', f'qos_overrides.{ns}/velocity.subscription.history:=keep_all') for ns in buses]
    probe = Probe('khz_probe')
    keep_all = QoSProfile(depth=1, history=HistoryPolicy.KEEP_ALL,
                          reliability=ReliabilityPolicy.RELIABLE)
    received = dict.fromkeys(buses, -1)
    rejected = dict.fromkeys(buses, 0)

    def on_diag(msg: DiagnosticArray) -> None:
        for st in msg.status:
            ns = st.name.split('/estimator:')[0]
            if ns in received:
                for kv in st.values:
                    if kv.key == 'velocity_received':
                        received[ns] = max(received[ns], int(kv.value))
                    elif kv.key == 'rejected_velocity_since_start':
                        rejected[ns] = max(rejected[ns], int(kv.value))

    n = int(seconds * 1000)
    achieved = math.nan
    drain_s = math.nan
    try:
        probe.node.create_subscription(DiagnosticArray, '/diagnostics', on_diag,
                                       QoSProfile(depth=50,
                                                  reliability=ReliabilityPolicy.RELIABLE))
        pubs = {ns: probe.node.create_publisher(TwistStamped, f'{ns}/velocity', keep_all)
                for ns in buses}
        probe.wait(lambda: all(p.get_subscription_count() > 0 for p in pubs.values())
                   and all(r >= 0 for r in received.values()), 90.0, 'both nodes matched')
        msg = TwistStamped()
        t_stamp = time.time()
        start = time.perf_counter()
        for k in range(n):
            due = start + k / 1000.0
            while time.perf_counter() < due:
                pass
            t_stamp += 0.001
            set_stamp(msg.header.stamp, t_stamp)
            msg.twist.linear.x = drive_cycle_speed(k / 1000.0)
            for pub in pubs.values():
                pub.publish(msg)
            if k % 50 == 0:
                probe.executor.spin_once(timeout_sec=0.0)
        end_publish = time.perf_counter()
        achieved = n / (end_publish - start)
        # Drain: a node that fell behind (CPU) still gets every sample (reliable, keep all);
        # wait until both have all of them or neither made progress for 15 s.
        last_progress, last_total = time.monotonic(), -1
        while any(received[ns] < n for ns in buses):
            probe.executor.spin_once(timeout_sec=0.05)
            total = sum(received.values())
            if total != last_total:
                last_progress, last_total = time.monotonic(), total
            elif time.monotonic() - last_progress > 15.0:
                break
        drain_s = time.perf_counter() - end_publish
    except RuntimeError as err:
        print(f'two nodes at 1 kHz: {err}', file=sys.stderr)
    finally:
        lost = sum(max(0, n - received[ns]) + rejected[ns] for ns in buses)
        print(f'two nodes at 1 kHz ({achieved:.0f}/s achieved): node velocity_received '
              f'{received}, rejected {rejected}, sent {n} each; the last one processed '
              f'{drain_s:.1f} s after the end of publishing', file=sys.stderr)
        probe.close()
        _stop(*procs)
    return n, lost, drain_s

def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    hours = 2.0 if '--quick' in args else 24.0
    figures = []
    if '--dds-only' not in args:
        median_us, p99_us = bench_callback_cost()
        figures += [
            {'name': 'node_callback_cost_median', 'value': round(median_us, 2), 'unit': 'us'},
            {'name': 'node_callback_cost_p99', 'value': round(p99_us, 2), 'unit': 'us'}]
    node_rtt, echo_rtt = bench_round_trip()
    ready_ms, total_ms, first_ms = bench_start_to_first_prediction()
    sent, lost, drain_s = bench_two_nodes_1khz()
    figures += [
        {'name': 'node_round_trip_median', 'value': round(node_rtt, 1), 'unit': 'us'},
        {'name': 'echo_round_trip_median', 'value': round(echo_rtt, 1), 'unit': 'us'},
        {'name': 'node_round_trip_ratio_to_echo', 'value': round(node_rtt / echo_rtt, 3),
         'unit': 'x'},
        {'name': 'node_start_to_input_matched', 'value': round(ready_ms, 1), 'unit': 'ms'},
        {'name': 'node_start_to_first_predicted_power', 'value': round(total_ms, 1),
         'unit': 'ms'},
        {'name': 'node_first_velocity_to_first_predicted_power', 'value': round(first_ms, 1),
         'unit': 'ms'},
        {'name': 'two_nodes_1khz_messages_lost', 'value': float(lost), 'unit': 'messages'},
        {'name': 'two_nodes_1khz_messages_sent_per_node', 'value': float(sent),
         'unit': 'messages'},
        {'name': 'two_nodes_1khz_drain_after_end', 'value': round(drain_s, 2), 'unit': 's'}]
    if '--dds-only' not in args:
        max_rate = bench_max_input_rate()
        growth_mb, _, _ = bench_memory_24h(hours)
        name = 'node_memory_growth_24h' if hours == 24.0 else f'node_memory_growth_{hours:g}h'
        figures += [
            {'name': 'node_max_input_rate', 'value': round(max_rate), 'unit': 'messages/s'},
            {'name': name, 'value': round(growth_mb, 2), 'unit': 'MB'}]
    for fig in figures:
        print(json.dumps(fig))
    return 0


if __name__ == '__main__':
    sys.exit(main())
