"""Launch two buses side by side: one estimator each, told apart by namespace and vehicle_id.

    ros2 launch busenergy_ros fleet.launch.py
    ros2 launch busenergy_ros fleet.launch.py params_file:=/path/to/fleet.yaml \
        buses:=bus_17,bus_18,bus_19 use_sim_time:=true

Every bus ``B`` runs ``/B/estimator`` with its topics under ``/B/...`` (``/B/velocity``,
``/B/predicted_power``, ...), its status on the shared ``/diagnostics`` named
``/B/estimator: <task>`` and ``hardware_id`` = its ``vehicle_id``, and its services under
``/B/estimator/...`` (``reset_trip``, parameters). ``params_file`` defaults to the bundled
``config/fleet.yaml``: shared values under ``/**:``, per-bus ones under ``/B/estimator:``. A bus
without a section of its own gets ``vehicle_id`` = ``B`` from this file.
"""
from __future__ import annotations

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchContext, LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node


def _buses(context: LaunchContext) -> list[Node]:
    params_file = LaunchConfiguration('params_file').perform(context)
    use_sim_time = LaunchConfiguration('use_sim_time').perform(context).lower() == 'true'
    names = [b.strip() for b in LaunchConfiguration('buses').perform(context).split(',')]
    nodes = []
    for bus in filter(None, names):
        nodes.append(Node(
            package='busenergy_ros', executable='estimator', name='estimator', namespace=bus,
            output='screen', emulate_tty=True,
            # The file's own /B/estimator section (if any) wins over this default identity.
            parameters=[{'vehicle_id': bus}, params_file, {'use_sim_time': use_sim_time}]))
    return nodes


def generate_launch_description() -> LaunchDescription:
    """Arguments ``params_file``, ``buses`` (comma-separated namespaces), ``use_sim_time``."""
    default_params = os.path.join(get_package_share_directory('busenergy_ros'), 'config',
                                  'fleet.yaml')
    return LaunchDescription([
        DeclareLaunchArgument('params_file', default_value=default_params,
                              description='Fleet parameters YAML (/**: shared, /B/estimator: '
                                          'per bus)'),
        DeclareLaunchArgument('buses', default_value='bus_17,bus_18',
                              description='Comma-separated bus namespaces, one node each'),
        DeclareLaunchArgument('use_sim_time', default_value='false',
                              description='Use /clock (replayed bags)'),
        OpaqueFunction(function=_buses),
    ])
