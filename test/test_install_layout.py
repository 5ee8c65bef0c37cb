"""The installed package has the ``ros2 run`` layout and its node starts from there.

``colcon build`` (colcon from PyPI, the same build a ROS 2 Jazzy workspace runs) of a copy of
the repository into ``tmp_path``; then, with ``AMENT_PREFIX_PATH`` set as ``setup.bash`` would
set it, ``ament_index_python`` finds the package, its share folder holds ``package.xml``,
``config/`` and ``launch/``, every tool is an executable at ``lib/busenergy_ros/<tool>`` (where
``ros2 run busenergy_ros <tool>`` looks), and ``lib/busenergy_ros/estimator`` started with the
bundled parameters publishes ``/diagnostics`` and ``energy_to_go`` within seconds.
"""
from __future__ import annotations

import ast
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

REPO = Path(__file__).resolve().parents[1]
TOOLS = ('estimator', 'replay', 'diagnose', 'fit_coastdown', 'fit_loss_map', 'fleet',
         'learn_route')
IGNORE = shutil.ignore_patterns('.git', '.venv', 'venv', 'build', 'install', 'log', 'bags',
                                'out', '.pytest_cache', '__pycache__', '.hypothesis', '*.egg-info')


@pytest.fixture(scope='module')
def installed(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    pytest.importorskip('colcon_core', reason='colcon-common-extensions is not installed')
    root = tmp_path_factory.mktemp('ws')
    shutil.copytree(REPO, root / 'src' / 'busenergy_ros', ignore=IGNORE)
    cmd = [sys.executable, '-m', 'colcon', 'build', '--base-paths', 'src',
           '--build-base', 'build', '--install-base', 'install']
    env = dict(os.environ)
    env.pop('PYTHONPATH', None)
    out = subprocess.run(cmd, cwd=root, env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stdout + out.stderr
    prefix = root / 'install' / 'busenergy_ros'
    site = next(prefix.glob('lib/python3*/site-packages'))
    return {'root': root, 'prefix': prefix, 'site': site}


def _installed_env(installed: dict[str, Path]) -> dict[str, str]:
    """What ``source install/setup.bash`` sets for this package (AMENT_PREFIX_PATH, PYTHONPATH)."""
    env = dict(os.environ)
    env['AMENT_PREFIX_PATH'] = os.pathsep.join(
        p for p in (str(installed['prefix']), os.environ.get('AMENT_PREFIX_PATH', '')) if p)
    env['PYTHONPATH'] = str(installed['site'])  # not the repository: prove the install works
    env['PYTHONUNBUFFERED'] = '1'
    return env


@pytest.mark.slow
def test_ament_index_finds_package_and_tools(installed: dict[str, Path],
                                             monkeypatch: pytest.MonkeyPatch) -> None:
    from ament_index_python.packages import (get_package_prefix,
                                             get_package_share_directory)
    monkeypatch.setenv('AMENT_PREFIX_PATH', str(installed['prefix']))
    prefix = Path(get_package_prefix('busenergy_ros'))
    assert prefix == installed['prefix']
    share = Path(get_package_share_directory('busenergy_ros'))
    assert (share / 'package.xml').is_file()
    assert (share / 'config' / 'estimator.yaml').is_file()
    assert (share / 'config' / 'loss_map.csv').is_file()
    assert (share / 'config' / 'reference_route.csv').is_file()
    assert (share / 'launch' / 'estimator.launch.py').is_file()
    for tool in TOOLS:
        exe = prefix / 'lib' / 'busenergy_ros' / tool
        assert exe.is_file(), tool
        assert os.access(exe, os.X_OK), tool
    # the installed code is what runs (not the repository)
    code = 'import busenergy_ros; print(busenergy_ros.__file__)'
    out = subprocess.run([sys.executable, '-c', code], cwd=installed['root'],
                         env=_installed_env(installed), capture_output=True, text=True,
                         timeout=60)
    assert Path(out.stdout.strip()).is_relative_to(installed['prefix']), out.stdout + out.stderr


@pytest.mark.slow
def test_installed_estimator_starts_and_publishes(installed: dict[str, Path]) -> None:
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from std_msgs.msg import Float64

    share = installed['prefix'] / 'share' / 'busenergy_ros'
    exe = installed['prefix'] / 'lib' / 'busenergy_ros' / 'estimator'
    log_path = installed['root'] / 'estimator.log'
    with open(log_path, 'wb') as log:
        proc = subprocess.Popen([str(exe), '--ros-args', '--params-file',
                                 str(share / 'config' / 'estimator.yaml')],
                                cwd=installed['root'], env=_installed_env(installed),
                                stdout=log, stderr=subprocess.STDOUT)
    ctx = Context()
    rclpy.init(args=[], context=ctx)
    probe = Node('install_probe', context=ctx)
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(probe)
    diags: list[Any] = []
    etg: list[Any] = []
    probe.create_subscription(DiagnosticArray, '/diagnostics', diags.append,
                              QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE))
    probe.create_subscription(Float64, 'energy_to_go', etg.append,
                              QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                                         durability=DurabilityPolicy.TRANSIENT_LOCAL))
    try:
        started = time.monotonic()
        while not (diags and etg) and time.monotonic() - started < 20.0:
            assert proc.poll() is None, log_path.read_text(errors='replace')
            executor.spin_once(timeout_sec=0.05)
        assert diags and etg, log_path.read_text(errors='replace')
        assert diags[0].status[0].name == '/estimator: inputs'
        assert etg[0].data > 0.0
    finally:
        executor.shutdown()
        probe.destroy_node()
        rclpy.try_shutdown(context=ctx)
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
        code = proc.wait(timeout=15)
    assert code == 0, log_path.read_text(errors='replace')


def test_launch_file_is_valid_python_with_the_documented_arguments() -> None:
    source = (REPO / 'launch' / 'estimator.launch.py').read_text()
    tree = ast.parse(source)
    names = {n.name for n in tree.body if isinstance(n, ast.FunctionDef)}
    assert 'generate_launch_description' in names
    strings = {n.value for n in ast.walk(tree) if isinstance(n, ast.Constant)
               and isinstance(n.value, str)}
    assert {'params_file', 'namespace', 'use_sim_time', 'estimator', 'busenergy_ros',
            'estimator.yaml'} <= strings


def test_launch_file_builds_a_description_where_launch_ros_exists(
        installed: dict[str, Path], monkeypatch: pytest.MonkeyPatch) -> None:
    pytest.importorskip('launch_ros', reason='launch_ros is not installed (no PyPI wheel)')
    import importlib.util

    from launch_ros.actions import Node
    monkeypatch.setenv('AMENT_PREFIX_PATH', str(installed['prefix']))
    spec = importlib.util.spec_from_file_location('estimator_launch',
                                                  REPO / 'launch' / 'estimator.launch.py')
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    description = module.generate_launch_description()
    nodes = [e for e in description.entities if isinstance(e, Node)]
    assert len(nodes) == 1


def test_package_xml_declares_what_the_node_and_launch_files_use() -> None:
    """package.xml is valid format 3 (catkin_pkg) and names every ROS package imported."""
    from catkin_pkg.package import parse_package

    package = parse_package(str(REPO / 'package.xml'))
    package.validate()
    exec_deps = {d.name for d in package.exec_depends}
    assert {'rclpy', 'std_msgs', 'std_srvs', 'sensor_msgs', 'geometry_msgs', 'nav_msgs',
            'diagnostic_msgs', 'launch', 'launch_ros', 'ament_index_python'} <= exec_deps
    # not a rosdep key in the Jazzy rosdistro: installed with pip (documented in the README)
    assert 'python3-rosbags' not in exec_deps


def test_fleet_launch_file_is_valid_python_with_the_documented_arguments() -> None:
    source = (REPO / 'launch' / 'fleet.launch.py').read_text()
    tree = ast.parse(source)
    assert 'generate_launch_description' in {n.name for n in tree.body
                                             if isinstance(n, ast.FunctionDef)}
    strings = {n.value for n in ast.walk(tree) if isinstance(n, ast.Constant)
               and isinstance(n.value, str)}
    assert {'params_file', 'buses', 'use_sim_time', 'estimator', 'busenergy_ros',
            'fleet.yaml', 'bus_17,bus_18', 'vehicle_id'} <= strings
