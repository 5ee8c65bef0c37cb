"""Fleet health from residuals: how each bus's learned parameters move across its trips.

``diagnose`` explains one trip's power residual by physical effects and learns their parameters
(CONTRACT section 5). Over many trips of one bus those parameters form a time series: the
rolling resistance creeping up (tyre pressure, a dragging brake, a worn bearing), the auxiliary
load stepping up (an HVAC fault), the drive efficiency falling (motor or inverter ageing). This
module turns those series into a verdict per bus and parameter.

Per trip, each tracked parameter (:data:`HEALTH_PARAMETERS`) takes the value ``diagnose``
learned when it found the parameter's effect on that trip, and the declared (parameters-file)
value when it did not (the residual then did not ask for a change). Per bus and parameter, in
the order of the trips' start times:

- **drift** = median of the last third of the trips - median of the first third (robust to a
  single odd trip; sees a slow ramp and a step alike);
- **spread** = the trip-to-trip scatter, 1.4826 * MAD(successive differences) / sqrt(2): the
  noise of one trip's value, which neither a slow trend nor a single step inflates;
- **flagged** when ``|drift| > max(SPREAD_FACTOR * spread, min_change)``, ``min_change`` being
  the smallest change that matters physically for that parameter (:class:`HealthParameter`),
  so that a bus whose values never move (spread 0) is not flagged for a rounding-size drift.

Rolling resistance and headwind are look-alikes on a slow city route: ``diagnose`` may name one
on some trips and the other on the next, splitting one physical drift between two series. The
derived parameter ``road_load.extra_force_at_10_mps_n`` adds them up physically — the extra
wheel force the learned f_r and headwind ask for at 10 m/s, ``delta_f_r m g + 1/2 rho_std C_d
A_f ((10 + w)|10 + w| - (10 + w0)|10 + w0|)`` — so such a drift stays one smooth series.

A bus needs at least :data:`MIN_TRIPS` diagnosed trips to be assessed. Everything here is pure
numpy (no ROS, no I/O).
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from busenergy_ros.core.constants import ISA_AIR_DENSITY_KG_M3
from busenergy_ros.core.settings import FIELD_OF, Settings

FloatArray = npt.NDArray[np.float64]

#: Fewest diagnosed trips of one bus for a verdict.
MIN_TRIPS = 6
#: A drift must exceed this many trip-to-trip spreads to be flagged.
SPREAD_FACTOR = 3.0
#: Most pairs used for the Theil-Sen trend (beyond it, an even subsample of the trips).
_MAX_TREND_POINTS = 400
_SECONDS_PER_DAY = 86400.0
#: Speed and air density at which the derived extra road-load force is evaluated.
ROAD_LOAD_SPEED_MPS = 10.0
RHO_STD_KG_M3 = ISA_AIR_DENSITY_KG_M3


@dataclass(frozen=True)
class HealthParameter:
    """One learned parameter that fleet health tracks.

    Attributes:
        effect: ``diagnose`` effect name (CONTRACT section 5) that learns it.
        key: The parameter key in that effect's ``parameters``.
        declared: Dotted parameters-file name of its declared value (None: declared 0).
        unit: Unit of the value.
        min_change: Smallest drift that matters, absolute [unit] ...
        min_change_rel: ... or relative to the declared value (the larger one applies).
        rising: What a rise usually means on a bus.
        falling: What a fall usually means on a bus.
    """

    effect: str
    key: str
    declared: str | None
    unit: str
    min_change: float
    min_change_rel: float
    rising: str
    falling: str

    @property
    def name(self) -> str:
        """``<effect>.<key>``, the parameter's name in reports."""
        return f'{self.effect}.{self.key}'

    def declared_value(self, settings: Settings) -> float:
        """The declared value in the typed settings (0 when not declared)."""
        if self.declared is None:
            return 0.0
        section, attr = FIELD_OF[self.declared]
        return float(getattr(getattr(settings, section), attr))

    def threshold(self, declared: float, spread: float) -> float:
        """Smallest |drift| that is flagged, given the declared value and the spread."""
        floor = max(self.min_change, self.min_change_rel * abs(declared))
        return max(SPREAD_FACTOR * spread, floor)


HEALTH_PARAMETERS: tuple[HealthParameter, ...] = (
    HealthParameter('rolling_resistance', 'rolling_resistance_coefficient',
                    'vehicle.rolling_resistance_coefficient', '-', 0.0, 0.05,
                    'rolling resistance rising: tyre pressure low, a dragging brake or bearing',
                    'rolling resistance falling: new tyres or a smoother road than declared'),
    HealthParameter('aux_power', 'aux_power_w', 'powertrain.aux_power_w', 'W', 500.0, 0.0,
                    'auxiliary load rising: HVAC or another auxiliary stuck on or faulty',
                    'auxiliary load falling: an auxiliary switched off or failed'),
    HealthParameter('efficiency', 'drive_efficiency_scale', 'powertrain.drive_efficiency_scale',
                    '-', 0.02, 0.0, 'drive efficiency rising (recalibrated powertrain?)',
                    'drive efficiency falling: motor, inverter or gearbox losses growing'),
    HealthParameter('efficiency', 'regen_efficiency_scale', 'powertrain.regen_efficiency_scale',
                    '-', 0.03, 0.0, 'regeneration efficiency rising',
                    'regeneration efficiency falling: powertrain or battery acceptance'),
    HealthParameter('regen_limit', 'max_regen_power_w', 'powertrain.max_regen_power_w', 'W',
                    5000.0, 0.05, 'regeneration cap rising',
                    'regeneration cap falling: battery derating (cold, ageing) or a BMS limit'),
    HealthParameter('regen_limit', 'regen_min_speed_mps', 'powertrain.regen_min_speed_mps',
                    'm/s', 0.5, 0.0, 'regeneration cut-off speed rising: blending changed',
                    'regeneration cut-off speed falling'),
    HealthParameter('mass', 'delta_mass_kg', None, 'kg', 500.0, 0.0,
                    'mass above the declared rising: heavier loads or added equipment',
                    'mass falling below the declared'),
    HealthParameter('headwind', 'headwind_mps', 'environment.headwind_mps', 'm/s', 1.0, 0.0,
                    'apparent headwind rising: aerodynamic drag grown (damage, roof load) or '
                    'weather', 'apparent headwind falling'),
    HealthParameter('time_shift', 'lag_s', 'estimator.power_lag_s', 's', 0.2, 0.0,
                    'power signal lag grown: sensor or CAN timing changed',
                    'power signal lag shrunk: sensor or CAN timing changed'),
    HealthParameter('road_load', 'extra_force_at_10_mps_n', None, 'N', 60.0, 0.0,
                    'road load (rolling resistance and drag together) rising: tyres, brakes, '
                    'bearings or bodywork', 'road load falling'),
)
ROAD_LOAD = HEALTH_PARAMETERS[-1]


def declared_values(settings: Settings) -> dict[str, float]:
    """Declared value of every tracked parameter (keys: :attr:`HealthParameter.name`).

    Also holds, under their dotted names, the vehicle values the derived road-load force needs
    (the record travels with a fleet row and into ``fleet.json``).
    """
    out = {hp.name: hp.declared_value(settings) for hp in HEALTH_PARAMETERS}
    v = settings.vehicle
    out.update({'vehicle.mass_kg': v.mass_kg, 'vehicle.drag_coefficient': v.drag_coefficient,
                'vehicle.frontal_area_m2': v.frontal_area_m2,
                'environment.gravity_mps2': settings.environment.gravity_mps2})
    return out


def extra_road_load_n(values: Mapping[str, float], declared: Mapping[str, float]) -> float:
    """Extra wheel force at 10 m/s of the learned f_r and headwind over the declared ones [N]."""
    fr = 'rolling_resistance.rolling_resistance_coefficient'
    wind = 'headwind.headwind_mps'
    mass = declared['vehicle.mass_kg']
    g = declared['environment.gravity_mps2']
    cda = declared['vehicle.drag_coefficient'] * declared['vehicle.frontal_area_m2']
    v = ROAD_LOAD_SPEED_MPS
    w, w0 = values.get(wind, 0.0), declared.get(wind, 0.0)
    drag = 0.5 * RHO_STD_KG_M3 * cda * ((v + w) * abs(v + w) - (v + w0) * abs(v + w0))
    return (values.get(fr, 0.0) - declared.get(fr, 0.0)) * mass * g + drag


def trip_values(effects: Sequence[Mapping[str, Any]],
                declared: Mapping[str, float]) -> dict[str, float]:
    """One trip's value of every tracked parameter.

    Args:
        effects: The ``effects`` list of a ``diagnose`` report.
        declared: :func:`declared_values` of the trip's parameters file.

    Returns:
        ``{name: value}``: the learned value where the effect was found, else the declared.
    """
    found: dict[str, float] = {}
    for effect in effects:
        for key, value in (effect.get('parameters') or {}).items():
            if isinstance(value, (int, float)) and math.isfinite(float(value)):
                found[f"{effect.get('name')}.{key}"] = float(value)
    out = {hp.name: found.get(hp.name, float(declared.get(hp.name, 0.0)))
           for hp in HEALTH_PARAMETERS if hp is not ROAD_LOAD}
    out[ROAD_LOAD.name] = extra_road_load_n(out, declared)
    return out


def trip_spread(values: FloatArray) -> float:
    """Trip-to-trip scatter of a series: 1.4826 MAD of successive differences / sqrt(2)."""
    if values.size < 3:
        return 0.0
    d = np.diff(values)
    return float(1.4826 * np.median(np.abs(d - np.median(d))) / math.sqrt(2.0))


def theil_sen_slope(x: FloatArray, y: FloatArray) -> float:
    """Median of the pairwise slopes (robust trend); 0 for fewer than two distinct x."""
    if x.size > _MAX_TREND_POINTS:
        pick = np.linspace(0, x.size - 1, _MAX_TREND_POINTS).round().astype(np.intp)
        x, y = x[pick], y[pick]
    i, j = np.triu_indices(x.size, k=1)
    dx = x[j] - x[i]
    ok = dx > 0
    if not ok.any():
        return 0.0
    return float(np.median((y[j] - y[i])[ok] / dx[ok]))


def assess_parameter(hp: HealthParameter, times_s: FloatArray, values: FloatArray,
                     declared: float) -> dict[str, Any]:
    """Trend, drift, spread and flag of one parameter of one bus (module docstring).

    Args:
        hp: The parameter.
        times_s: Trip start times [s since the epoch], any order.
        values: The trips' values (:func:`trip_values`), same order.
        declared: The declared value (for the relative floor of the threshold).

    Returns:
        JSON-ready dict: ``flagged``, ``drift``, ``spread``, ``threshold``, ``trend_per_day``,
        ``early_median``, ``late_median``, ``found_in_trips``, ``meaning`` (when flagged).
    """
    order = np.argsort(times_s, kind='stable')
    t, v = times_s[order], values[order]
    n = int(v.size)
    third = max(1, n // 3)
    early = float(np.median(v[:third]))
    late = float(np.median(v[-third:]))
    drift = late - early
    spread = trip_spread(v)
    threshold = hp.threshold(declared, spread)
    flagged = n >= MIN_TRIPS and abs(drift) > threshold
    out: dict[str, Any] = {
        'effect': hp.effect, 'key': hp.key, 'unit': hp.unit, 'declared': declared,
        'trips': n, 'found_in_trips': int(np.sum(v != declared)),
        'early_median': early, 'late_median': late, 'drift': drift, 'spread': spread,
        'threshold': threshold,
        'trend_per_day': theil_sen_slope(t / _SECONDS_PER_DAY, v),
        'flagged': bool(flagged),
    }
    if flagged:
        out['meaning'] = hp.rising if drift > 0 else hp.falling
    return out


def vehicle_health(times_s: Sequence[float], values: Sequence[Mapping[str, float]],
                   declared: Mapping[str, float]) -> dict[str, Any]:
    """Health verdict of one bus from its diagnosed trips.

    Args:
        times_s: Start time of each diagnosed trip [s since the epoch].
        values: :func:`trip_values` of each trip, same order.
        declared: :func:`declared_values` of the bus (its first trip's parameters file).

    Returns:
        ``{"status": "ok" | "flagged" | "not assessed", "trips": n, "flags": [...],
        "parameters": {name: assess_parameter(...)}}``; a flag names the parameter, its drift
        and what it usually means.
    """
    n = len(values)
    if n < MIN_TRIPS:
        return {'status': 'not assessed', 'trips': n,
                'reason': f'{n} diagnosed trip(s); at least {MIN_TRIPS} are needed',
                'flags': [], 'parameters': {}}
    t = np.asarray(times_s, dtype=np.float64)
    params: dict[str, Any] = {}
    flags: list[dict[str, Any]] = []
    for hp in HEALTH_PARAMETERS:
        v = np.asarray([row[hp.name] for row in values], dtype=np.float64)
        item = assess_parameter(hp, t, v, float(declared.get(hp.name, 0.0)))
        params[hp.name] = item
        if item['flagged']:
            flags.append({'parameter': hp.name, 'drift': item['drift'], 'unit': hp.unit,
                          'spread': item['spread'], 'early_median': item['early_median'],
                          'late_median': item['late_median'], 'meaning': item['meaning']})
    return {'status': 'flagged' if flags else 'ok', 'trips': n, 'flags': flags,
            'parameters': params}
