"""Named constants used across the package, each with its source (SI units, suffixes as names).

Physical bounds of the input files (:data:`CSV_BOUNDS`) are deliberately wide: they refuse
what no bus or dynamometer can produce (a 10^12 m route, a 10^300 W loss) long before it can
exhaust memory or overflow a report, and never a plausible measurement.
"""
from __future__ import annotations

#: Joules per kilowatt-hour (exact: 1 kWh = 1000 W x 3600 s).
J_PER_KWH = 3.6e6

#: Largest distance between a speed sample and the measured dc_power sample paired with it
#: [s]: 1.5 periods of a 10 Hz signal (the CONTRACT's rate), so a sample always finds its
#: neighbour and never one two periods away.
POWER_PAIRING_S = 0.15

#: The speed-noise rule (``core.estimator``'s noise estimate, ``core.plausibility``'s
#: two-sources check): third differences of the raw speed count while moving above
#: NOISE_MIN_SPEED_MPS [m/s] and on a regular grid (longest / shortest interval at most
#: NOISE_MAX_DT_RATIO); white noise gives them THIRD_DIFF_VARIANCE times its variance
#: (1 + 9 + 9 + 1).
NOISE_MIN_SPEED_MPS = 0.5
NOISE_MAX_DT_RATIO = 1.25
THIRD_DIFF_VARIANCE = 20.0

#: ISA sea-level air density [kg/m^3] (ICAO Doc 7488, 15 degC, 101 325 Pa, dry air: 1.225),
#: the density used before any weather has been received.
ISA_AIR_DENSITY_KG_M3 = 1.225

#: Plausible ambient conditions (a sample outside is rejected): temperature [degC] (records:
#: -89 / +57 degC), static pressure [Pa] (a bus at 5 000 m: about 54 kPa; deepest lows about
#: 87 kPa at sea level; highest about 108 kPa), relative humidity [0..1].
TEMPERATURE_RANGE_C = (-60.0, 70.0)
PRESSURE_RANGE_PA = (50_000.0, 115_000.0)
HUMIDITY_RANGE = (0.0, 1.0)

#: Steepest grade (rise over run) a route may have after its smoothing: 0.5 (50 %, 26.6 deg),
#: a third above the steepest public street (Ffordd Pen Llech, Harlech: 37.45 %, Guinness
#: World Records 2019) and more than twice any bus route's. Steeper is an elevation in the
#: wrong unit or column, or a height-map step that ``route.grade_smoothing_m`` does not spread.
MAX_ROUTE_GRADE = 0.5

#: Physical bounds of every numeric column of the CSV inputs: ``column: (lowest, highest)``.
#: Route: 1000 km, the Dead Sea shore to above the highest road (5 800 m), 100 m/s, one day.
#: Loss map and dyno points: motor speeds to 5000 rad/s (48 000 rpm), torques to 100 kN m,
#: powers and losses to 10 MW (about 30 times the largest bus motor). Coastdown runs: speeds to
#: 100 m/s (a little below zero for sensor noise at standstill), times as Unix seconds.
CSV_BOUNDS: dict[str, tuple[float, float]] = {
    's_m': (0.0, 1.0e6),
    'elevation_m': (-500.0, 9000.0),
    'speed_limit_mps': (0.0, 100.0),
    'stop_dwell_s': (0.0, 86_400.0),
    'motor_speed_rad_s': (0.0, 5000.0),
    'motor_torque_nm': (-1.0e5, 1.0e5),
    'loss_w': (0.0, 1.0e7),
    'p_dc_w': (-1.0e7, 1.0e7),
    'p_wheel_w': (-1.0e7, 1.0e7),
    't_s': (-1.0e10, 1.0e10),
    'speed_mps': (-1.0, 100.0),
    'temperature_c': TEMPERATURE_RANGE_C,
    'pressure_pa': PRESSURE_RANGE_PA,
    'relative_humidity': HUMIDITY_RANGE,
}
#: A sample stands still when its raw speed is zero, or when the speed filtered about it stays
#: below the model's standstill speed and the raw speed below this: a speed sensor with noise
#: at standstill (GNSS speed, or a noisy wheel-speed chain) reads around zero, not zero
#: (SYNTHETIC SUMO trips with sigma 0.05 m/s). Used by diagnose's stops and the live aux
#: tracker's standstill samples.
NOISY_STILL_MAX_MPS = 0.25
