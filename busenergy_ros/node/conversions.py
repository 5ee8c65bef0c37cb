"""Message <-> float conversions for the estimator node (no state, no rclpy node needed).

Every function takes a ROS 2 message and returns plain floats in SI units (CONTRACT section 1)
so that the callbacks can hand them straight to :class:`busenergy_ros.core.live.LiveEstimator`.
A field that is unknown or missing is returned as ``None`` (``BatteryState`` uses NaN for
"unknown"); these functions never raise on odd values: the core decides what is plausible.
"""
from __future__ import annotations

import math
from typing import Any

NS_PER_S = 1_000_000_000


def stamp_to_s(stamp: Any) -> float:
    """``builtin_interfaces/Time`` -> float seconds (``sec + nanosec * 1e-9``)."""
    return float(stamp.sec) + float(stamp.nanosec) * 1e-9


def stamp_is_zero(stamp: Any) -> bool:
    """True for an unset header stamp (``sec == nanosec == 0``)."""
    return bool(stamp.sec == 0 and stamp.nanosec == 0)


def time_to_s(nanoseconds: int) -> float:
    """Integer nanoseconds (``rclpy.time.Time.nanoseconds``) -> float seconds."""
    sec, nsec = divmod(int(nanoseconds), NS_PER_S)
    return float(sec) + float(nsec) * 1e-9


def twist_speed_mps(msg: Any) -> float:
    """``geometry_msgs/TwistStamped`` -> longitudinal speed ``twist.linear.x`` [m/s]."""
    return float(msg.twist.linear.x)


def odometry_speed_mps(msg: Any) -> float:
    """``nav_msgs/Odometry`` -> longitudinal speed ``twist.twist.linear.x`` [m/s].

    The twist of an Odometry message is in ``child_frame_id`` (the vehicle body frame, REP 105),
    so ``linear.x`` is the speed along the bus, as robot_localization publishes it.
    """
    return float(msg.twist.twist.linear.x)


def battery_dc_power_w(msg: Any) -> float | None:
    """``sensor_msgs/BatteryState`` -> DC power drawn from the battery [W], None if unknown.

    ``-voltage x current``: the message's current is negative while discharging, and the
    contract's power is positive when drawn from the battery. NaN voltage or current (unknown)
    gives None; a voltage <= 0 (the message default) counts as unknown too.
    """
    voltage = _known_positive(msg.voltage)
    current = _known(msg.current)
    if voltage is None or current is None:
        return None
    return -voltage * current


def float64_value(msg: Any) -> float:
    """``std_msgs/Float64`` -> its ``data``."""
    return float(msg.data)


def temperature_c(msg: Any) -> float:
    """``sensor_msgs/Temperature`` -> ``temperature`` [degC]."""
    return float(msg.temperature)


def pressure_pa(msg: Any) -> float:
    """``sensor_msgs/FluidPressure`` -> ``fluid_pressure`` [Pa]."""
    return float(msg.fluid_pressure)


def relative_humidity(msg: Any) -> float:
    """``sensor_msgs/RelativeHumidity`` -> ``relative_humidity`` [0..1]."""
    return float(msg.relative_humidity)


def _known(value: float) -> float | None:
    value = float(value)
    return value if math.isfinite(value) else None


def _known_positive(value: float) -> float | None:
    known = _known(value)
    return known if known is not None and known > 0.0 else None


def battery_fields(msg: Any) -> tuple[float | None, float | None, float | None, float | None]:
    """``sensor_msgs/BatteryState`` -> ``(percentage [0..1], charge [Ah], capacity [Ah],
    voltage [V])``, each None when NaN/inf (unknown, as REP 147 / the message says).

    ``capacity`` falls back to ``design_capacity`` when only the latter is known; a capacity or
    voltage <= 0 (the message default 0.0, never a real traction battery) counts as unknown.
    """
    capacity = _known_positive(msg.capacity)
    if capacity is None:
        capacity = _known_positive(msg.design_capacity)
    return (_known(msg.percentage), _known(msg.charge), capacity, _known_positive(msg.voltage))
