"""busenergy_ros.node."""
