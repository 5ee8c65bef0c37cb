"""Launch the busenergy_ros estimator node with a parameters file (real ROS 2 Jazzy installs).

    ros2 launch busenergy_ros estimator.launch.py
    ros2 launch busenergy_ros estimator.launch.py params_file:=/path/to/bus.yaml \
        namespace:=bus7 use_sim_time:=true

``params_file`` defaults to the bundled ``share/busenergy_ros/config/estimator.yaml``. With a
namespace, the parameters file needs a section that matches the namespaced node: write
``/**:`` (or ``/bus7/estimator:``) instead of ``estimator:`` at the top of the file.
"""
from __future__ import annotations

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node
from launch_ros.parameter_descriptions import ParameterValue


def generate_launch_description() -> LaunchDescription:
    """The estimator node with ``params_file``, ``namespace`` and ``use_sim_time`` arguments."""
    default_params = os.path.join(get_package_share_directory('busenergy_ros'), 'config',
                                  'estimator.yaml')
    params_file = LaunchConfiguration('params_file')
    namespace = LaunchConfiguration('namespace')
    use_sim_time = LaunchConfiguration('use_sim_time')
    return LaunchDescription([
        DeclareLaunchArgument('params_file', default_value=default_params,
                              description='ROS 2 parameters YAML of the estimator node'),
        DeclareLaunchArgument('namespace', default_value='',
                              description='Namespace of the node and its relative topics'),
        DeclareLaunchArgument('use_sim_time', default_value='false',
                              description='Use /clock (replayed bags)'),
        Node(package='busenergy_ros', executable='estimator', name='estimator',
             namespace=namespace, output='screen', emulate_tty=True,
             parameters=[params_file,
                         {'use_sim_time': ParameterValue(use_sim_time, value_type=bool)}]),
    ])
