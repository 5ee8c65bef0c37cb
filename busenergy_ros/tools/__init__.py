"""busenergy_ros.tools."""
