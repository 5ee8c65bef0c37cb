"""Two buses side by side: two namespaced estimator processes sharing ``config/fleet.yaml``.

Checks the fleet contract (CONTRACT section 1 "A fleet of nodes") over DDS, from outside the
processes: every status on ``/diagnostics`` is named after its node's fully qualified name and
carries the bus's ``vehicle_id`` as ``hardware_id``; a bus that receives nothing reports its
inputs STALE while the other one, fed, does not; ``~/reset_trip`` answers ``success: true`` and
starts a new trip; ``powertrain.aux_power_w`` set at run time raises the predicted power at
steady speed by exactly that amount (same speeds, same position on the route after a reset).
"""
from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import TwistStamped
from rclpy.parameter import Parameter
from rclpy.parameter_client import AsyncParameterClient
from std_msgs.msg import Float64
from std_srvs.srv import Trigger

from test_node_process import RELIABLE, Probe, node_env, stamp, stop

REPO = Path(__file__).resolve().parents[1]
FLEET = REPO / 'config' / 'fleet.yaml'
BUSES = ('bus_17', 'bus_18')
STALE = b'\x03'


def start_bus(tmp_path: Path, bus: str) -> subprocess.Popen[bytes]:
    log = open(tmp_path / f'{bus}.log', 'wb')  # noqa: SIM115 - closed with the process
    proc = subprocess.Popen(
        [sys.executable, '-m', 'busenergy_ros', 'estimator', '--ros-args', '--params-file',
         str(FLEET), '-r', f'__ns:=/{bus}'],
        cwd=REPO, env=node_env(), stdout=log, stderr=subprocess.STDOUT)
    log.close()
    return proc


def twist(t_s: float, v_mps: float) -> TwistStamped:
    msg = TwistStamped()
    msg.header.stamp = stamp(t_s)
    msg.twist.linear.x = v_mps
    return msg


def test_two_namespaced_buses(tmp_path: Path) -> None:
    procs = {bus: start_bus(tmp_path, bus) for bus in BUSES}
    probe = Probe()
    try:
        statuses: dict[str, Any] = {}

        def on_diag(msg: DiagnosticArray) -> None:
            for st in msg.status:
                statuses[st.name] = st

        probe.node.create_subscription(DiagnosticArray, '/diagnostics', on_diag, RELIABLE)
        power = {bus: probe.sub(f'/{bus}/predicted_power', Float64, RELIABLE) for bus in BUSES}
        vel = probe.pub('/bus_18/velocity', TwistStamped)
        dc = probe.pub('/bus_18/powertrain/dc_power', Float64)
        names = [f'/{bus}/estimator: {task}' for bus in BUSES
                 for task in ('inputs', 'estimation', 'adaptation', 'energy to go')]
        probe.spin_until(lambda: all(n in statuses for n in names), 30.0, 'both buses status')
        # identity: hardware_id = vehicle_id from the shared file's per-bus sections
        for bus in BUSES:
            ours = [st for name, st in statuses.items() if name.startswith(f'/{bus}/estimator: ')]
            assert {st.hardware_id for st in ours} == {bus}
        # nothing received: STALE, not ERROR
        assert statuses['/bus_17/estimator: inputs'].level == STALE
        assert statuses['/bus_17/estimator: inputs'].message.startswith(
            'velocity never received; dc_power never received')

        probe.spin_until(lambda: vel.get_subscription_count() > 0
                         and dc.get_subscription_count() > 0, 30.0, 'bus_18 inputs matched')
        t = [time.time()]  # the node clock is the system clock: fresh stamps

        def drive(n: int) -> float:
            """n samples at a steady 10 m/s (10 Hz) on bus_18; its last predicted power."""
            start = len(power['bus_18'])
            for _ in range(n):
                t[0] += 0.1
                vel.publish(twist(t[0], 10.0))
                dc.publish(Float64(data=80_000.0))
                probe.executor.spin_once(timeout_sec=0.001)
            probe.spin_until(lambda: len(power['bus_18']) >= start + n, 20.0,
                             'bus_18 predicted_power', procs['bus_18'])
            return float(power['bus_18'][-1].data)

        reset = probe.node.create_client(Trigger, '/bus_18/estimator/reset_trip')
        assert reset.wait_for_service(timeout_sec=20.0)

        def reset_trip() -> Any:
            future = reset.call_async(Trigger.Request())
            probe.spin_until(future.done, 20.0, 'reset_trip', procs['bus_18'])
            return future.result()

        drive(20)
        probe.spin_until(lambda: statuses['/bus_18/estimator: inputs'].level != STALE
                         and statuses['/bus_17/estimator: inputs'].level == STALE, 10.0,
                         'bus_18 fresh, bus_17 still STALE')
        answer = reset_trip()
        assert answer.success and 'new trip' in answer.message
        before = drive(30)  # from the route start after the reset

        params = AsyncParameterClient(probe.node, '/bus_18/estimator')
        assert params.wait_for_services(timeout_sec=20.0)
        future = params.get_parameters(['powertrain.aux_power_w'])
        probe.spin_until(future.done, 20.0, 'get aux_power_w')
        aux0 = future.result().values[0].double_value
        assert aux0 == 6000.0  # the bus's own section of the shared file
        future = params.set_parameters([Parameter('powertrain.aux_power_w', value=aux0 + 9000.0)])
        probe.spin_until(future.done, 20.0, 'set aux_power_w')
        assert future.result().results[0].successful
        future = params.set_parameters([Parameter('vehicle.mass_kg', value=17000.0)])
        probe.spin_until(future.done, 20.0, 'set vehicle.mass_kg')
        refused = future.result().results[0]
        assert not refused.successful and 'cannot change at run time' in refused.reason

        assert reset_trip().success
        after = drive(30)  # the same speeds from the same route position
        assert after - before == pytest_approx(9000.0)
        assert len(power['bus_17']) == 0  # the other bus saw none of it

        probe.spin_until(lambda: float(_value(statuses['/bus_18/estimator: estimation'],
                                              'trips_started')) >= 3, 10.0, 'trips_started')
    finally:
        probe.close()
        codes = {bus: stop(proc, signal.SIGINT) for bus, proc in procs.items()}
    assert codes == {bus: 0 for bus in BUSES}, {
        bus: (tmp_path / f'{bus}.log').read_text(errors='replace')[-2000:] for bus in BUSES}


def _value(status: Any, key: str) -> str:
    return next(kv.value for kv in status.values if kv.key == key)


def pytest_approx(value: float) -> Any:
    import pytest
    return pytest.approx(value, rel=1e-9, abs=1e-6)
