"""busenergy_ros.synth."""
