"""busenergy_ros.core."""
