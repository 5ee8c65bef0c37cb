"""The estimator node as a separate process: ``python -m busenergy_ros estimator --ros-args ...``.

The test drives ``/clock`` (``use_sim_time:=true``) and the inputs over DDS, receives the
outputs, compares ``predicted_power`` with an in-process :class:`LiveEstimator` fed the same
samples (1e-6 relative), then stops the node with SIGINT or SIGTERM and expects exit code 0.
Bad parameters: exit code 2 and one stderr line naming the parameter.
"""
from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import rclpy
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import TwistStamped
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import FluidPressure, RelativeHumidity, Temperature
from std_msgs.msg import Float64

from busenergy_ros.core.live import LiveEstimator
from busenergy_ros.core.settings import load_settings

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / 'config' / 'estimator.yaml'
T0_S = 5_000.0
RTOL = 1e-6
RELIABLE = QoSProfile(depth=500, reliability=ReliabilityPolicy.RELIABLE)
LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)


def node_env() -> dict[str, str]:
    env = dict(os.environ)
    env['PYTHONPATH'] = os.pathsep.join(p for p in (str(REPO), env.get('PYTHONPATH', '')) if p)
    env['PYTHONUNBUFFERED'] = '1'
    return env


def start_node(tmp_path: Path, *ros_args: str) -> subprocess.Popen[bytes]:
    cmd = [sys.executable, '-m', 'busenergy_ros', 'estimator', '--ros-args',
           '--params-file', str(CONFIG), *ros_args]
    log = open(tmp_path / 'node.log', 'wb')  # noqa: SIM115 - closed with the process
    proc = subprocess.Popen(cmd, cwd=REPO, env=node_env(), stdout=log,
                            stderr=subprocess.STDOUT)
    log.close()
    return proc


def stop(proc: subprocess.Popen[bytes], sig: int = signal.SIGINT, timeout_s: float = 15.0
         ) -> int:
    if proc.poll() is None:
        proc.send_signal(sig)
    try:
        return proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        raise


def stamp(t_s: float) -> Time:
    sec = math.floor(t_s)
    return Time(sec=int(sec), nanosec=int(round((t_s - sec) * 1e9)))


class Probe:
    """Test-side node on a private context: publishers, output subscriptions, spinning."""

    def __init__(self) -> None:
        self.context = Context()
        rclpy.init(args=[], context=self.context)
        self.node = Node('process_probe', context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.got: dict[str, list[Any]] = {}

    def sub(self, topic: str, msg_type: Any, qos: QoSProfile) -> list[Any]:
        box: list[Any] = self.got.setdefault(topic, [])
        self.node.create_subscription(msg_type, topic, box.append, qos)
        return box

    def pub(self, topic: str, msg_type: Any) -> Any:
        return self.node.create_publisher(msg_type, topic, RELIABLE)

    def spin_until(self, cond: Callable[[], bool], timeout_s: float, what: str,
                   proc: subprocess.Popen[bytes] | None = None) -> None:
        end = time.monotonic() + timeout_s
        while not cond():
            if proc is not None and proc.poll() is not None:
                raise AssertionError(f'node exited ({proc.returncode}) while waiting for {what}')
            if time.monotonic() > end:
                raise AssertionError(f'timed out waiting for {what}')
            self.executor.spin_once(timeout_sec=0.02)

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


@pytest.fixture
def probe() -> Iterator[Probe]:
    p = Probe()
    yield p
    p.close()


def _values(array: Any) -> dict[str, str]:
    return {kv.key: kv.value for status in array.status for kv in status.values}


@pytest.mark.parametrize('sig', [signal.SIGINT, signal.SIGTERM], ids=['SIGINT', 'SIGTERM'])
def test_process_outputs_match_core_and_exit_cleanly(tmp_path: Path, probe: Probe,
                                                     sig: int) -> None:
    proc = start_node(tmp_path, '-p', 'use_sim_time:=true')
    try:
        power = probe.sub('predicted_power', Float64, RELIABLE)
        diags = probe.sub('/diagnostics', DiagnosticArray, RELIABLE)
        etg = probe.sub('energy_to_go', Float64, LATCHED)
        clock = probe.pub('/clock', Clock)
        vel = probe.pub('velocity', TwistStamped)
        dc = probe.pub('powertrain/dc_power', Float64)
        weather = [probe.pub('weather/temperature', Temperature),
                   probe.pub('weather/pressure', FluidPressure),
                   probe.pub('weather/humidity', RelativeHumidity)]
        pubs = [clock, vel, dc, *weather]
        probe.spin_until(lambda: all(p.get_subscription_count() > 0 for p in pubs), 30.0,
                         'the node to subscribe to every input', proc)
        probe.spin_until(lambda: probe.node.count_publishers('/predicted_power') > 0, 15.0,
                         'predicted_power publisher', proc)

        # Weather first (re-sent: best-effort input may drop what arrives before the node's
        # reader has matched our writer); wait until the node's diagnostics say it was used.
        header = TwistStamped().header
        header.stamp = stamp(T0_S)
        t_clock = T0_S

        def weather_used() -> bool:
            nonlocal t_clock
            t_clock += 0.05
            clock.publish(Clock(clock=stamp(t_clock)))
            weather[0].publish(Temperature(header=header, temperature=-5.0))
            weather[1].publish(FluidPressure(header=header, fluid_pressure=101_000.0))
            weather[2].publish(RelativeHumidity(header=header, relative_humidity=0.3))
            probe.executor.spin_once(timeout_sec=0.03)
            return any(_values(d).get('weather_source') == 'measured' for d in diags)
        probe.spin_until(weather_used, 30.0, 'diagnostics with measured weather', proc)

        # One warm-up speed sample, re-sent until a prediction comes back (the reader has
        # matched); then a gap longer than max_gap_s, so the filter restarts.
        t_warm = math.ceil(t_clock) + 1.0

        def warm() -> bool:
            clock.publish(Clock(clock=stamp(t_warm)))
            msg = TwistStamped()
            msg.header.stamp = stamp(t_warm)
            msg.twist.linear.x = 1.0
            vel.publish(msg)
            probe.executor.spin_once(timeout_sec=0.05)
            return len(power) > 0
        probe.spin_until(warm, 20.0, 'the warm-up prediction', proc)
        power.clear()

        # a speed ramp at 10 Hz with the clock following the stamps; dc_power alongside
        t_start = t_warm + 3.0
        samples = [(t_start + 0.1 * k, min(14.0, 0.1 * k) * (1.0 + 0.03 * math.cos(k)))
                   for k in range(120)]
        for t_s, v in samples:
            clock.publish(Clock(clock=stamp(t_s)))
            msg = TwistStamped()
            msg.header.stamp = stamp(t_s)
            msg.twist.linear.x = v
            vel.publish(msg)
            dc.publish(Float64(data=20_000.0 + 5_000.0 * v))
            probe.executor.spin_once(timeout_sec=0.002)
        probe.spin_until(lambda: len(power) >= len(samples), 20.0, 'predicted_power', proc)
        probe.spin_until(lambda: len(etg) > 0, 10.0, 'energy_to_go', proc)

        ref = LiveEstimator(load_settings(CONFIG))
        ref.on_temperature(T0_S, -5.0)
        ref.on_pressure(T0_S, 101_000.0)
        ref.on_humidity(T0_S, 0.3)
        assert ref.on_velocity(t_warm, 1.0) is not None
        expected = []
        for t_s, v in samples:
            st = stamp(t_s)
            result = ref.on_velocity(st.sec + st.nanosec * 1e-9, v)
            assert result is not None
            expected.append(result.predicted_power_w)
        got = [m.data for m in power]
        assert len(got) == len(expected)  # one output per input, none lost
        for g, e in zip(got, expected, strict=True):
            assert g == pytest.approx(e, rel=RTOL, abs=1e-6)
        assert max(expected) > 50_000.0
        assert math.isfinite(etg[-1].data) and etg[-1].data > 0.0
    finally:
        code = stop(proc, sig)
    log = (tmp_path / 'node.log').read_text(errors='replace')
    assert code == 0, log
    assert 'Traceback' not in log


def test_process_bad_parameter_exits_2_naming_it(tmp_path: Path) -> None:
    proc = start_node(tmp_path, '-p', 'vehicle.mass_kg:=15000')
    code = proc.wait(timeout=30)
    lines = [ln for ln in (tmp_path / 'node.log').read_text().splitlines() if ln.strip()]
    assert code == 2
    assert len(lines) == 1
    assert lines[0].startswith('estimator: vehicle.mass_kg:')


def test_process_help_and_stray_argument() -> None:
    cmd = [sys.executable, '-m', 'busenergy_ros', 'estimator']
    out = subprocess.run([*cmd, '--help'], cwd=REPO, env=node_env(), capture_output=True,
                         text=True, timeout=30)
    assert out.returncode == 0 and '--params-file' in out.stdout
    out = subprocess.run([*cmd, 'oops'], cwd=REPO, env=node_env(), capture_output=True,
                         text=True, timeout=30)
    assert out.returncode == 2 and "'oops'" in out.stderr


def test_start_path_and_first_prediction_do_not_import_scipy() -> None:
    """scipy costs ~0.45 s of process start: the node's start and per-message path avoid it."""
    code = (
        'import sys\n'
        'import rclpy\n'
        'from rclpy.context import Context\n'
        'from geometry_msgs.msg import TwistStamped\n'
        'from busenergy_ros.node.estimator_node import EstimatorNode\n'
        'ctx = Context()\n'
        'rclpy.init(args=[], context=ctx)\n'
        f'node = EstimatorNode(context=ctx, cli_args=["--ros-args", "--params-file", '
        f'"{CONFIG}"], global_args=[])\n'
        'msg = TwistStamped()\n'
        'for k in range(30):\n'
        '    msg.header.stamp.sec = 100 + k\n'
        '    msg.twist.linear.x = 5.0\n'
        '    node._on_velocity(msg)\n'
        'node._on_energy_timer()\n'
        'node._on_diagnostics_timer()\n'
        'assert node.callback_errors == 0\n'
        'print(sorted(m for m in sys.modules if m.split(".")[0] == "scipy"))\n')
    out = subprocess.run([sys.executable, '-c', code], cwd=REPO, env=node_env(),
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().splitlines()[-1] == '[]'
