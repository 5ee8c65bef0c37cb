"""busenergy_ros: physics-based powertrain energy prediction for battery-electric city buses."""

__version__ = '0.1.0'
