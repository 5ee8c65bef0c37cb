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

Usage: ``python bench/bench_node.py [--quick]`` (``--quick``: 2 simulated hours, for a smoke run).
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
        power.data = 20_000.0 + 8_000.0 * msg.twist.linear.x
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
        power.data = 15_000.0 + 9_000.0 * msg.twist.linear.x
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


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    hours = 2.0 if '--quick' in args else 24.0
    median_us, p99_us = bench_callback_cost()
    max_rate = bench_max_input_rate()
    growth_mb, _, _ = bench_memory_24h(hours)
    name = 'node_memory_growth_24h' if hours == 24.0 else f'node_memory_growth_{hours:g}h'
    figures = [
        {'name': 'node_callback_cost_median', 'value': round(median_us, 2), 'unit': 'us'},
        {'name': 'node_callback_cost_p99', 'value': round(p99_us, 2), 'unit': 'us'},
        {'name': 'node_max_input_rate', 'value': round(max_rate), 'unit': 'messages/s'},
        {'name': name, 'value': round(growth_mb, 2), 'unit': 'MB'},
    ]
    for fig in figures:
        print(json.dumps(fig))
    return 0


if __name__ == '__main__':
    sys.exit(main())
