"""busenergy_ros.node: the ROS 2 nodes.

Importing the package sets up the process (:func:`busenergy_ros.procenv.tune_process`, as for
the tools).
"""
from busenergy_ros.procenv import tune_process

tune_process()
