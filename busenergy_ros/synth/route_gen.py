"""SYNTHETIC bus routes: the plant's truth and the declared route CSV derived from it.

A route is generated from a fixed seed (it is part of the "world", not of a trip). It holds,
on a 1 m grid: the declared (height-map) elevation, the speed limits, the road surface's
rolling-resistance coefficient; and the stops with their planned (timetable) dwell, the
traffic lights with their cycles, and the *undeclared* grade stretches
(``hidden_grades``) that the height map misses.

Two routes exist:

``city``
    11.2 km from the start terminal to the end terminal, 24 intermediate stops, 14 traffic
    lights, 30/50/70 km/h segments, gentle undulations (a few metres), a cobbled stretch,
    and ONE undeclared descent from a flyover: -4 % over 350 m at s = 6380..6730 m (14 m
    drop; the true road after it is 14 m lower than the declared elevation says).
``short``
    3 km, 6 stops, 4 lights, with an undeclared -4 % descent at s = 1840..2120 m
    (11.2 m drop); for tests.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

LIMITS_MPS = (8.33, 13.89, 19.44)   # 30, 50, 70 km/h as written in the CSV
ROUTE_CSV_HEADER = 's_m,elevation_m,speed_limit_mps,stop_dwell_s'
ROW_SPACING_M = 25.0

FR_GOOD = 0.0078
FR_NEW = 0.0072
FR_WORN = 0.0085
FR_COBBLES = 0.0095


@dataclass
class TrafficLight:
    """A fixed-time traffic light.

    Attributes:
        s_m: Stop line position along the route [m].
        cycle_s: Cycle length [s].
        red_s: Red duration per cycle [s].
        offset_s: Phase offset [s]; red while ``(t + offset) mod cycle < red``.
    """

    s_m: float
    cycle_s: float
    red_s: float
    offset_s: float

    def is_red(self, t_s: float) -> bool:
        """Whether the light is red at trip time ``t_s``."""
        return math.fmod(t_s + self.offset_s, self.cycle_s) < self.red_s

    def next_green_s(self, t_s: float) -> float:
        """The trip time at which the current red phase ends (``t_s`` if green)."""
        phase = math.fmod(t_s + self.offset_s, self.cycle_s)
        return t_s + (self.red_s - phase if phase < self.red_s else 0.0)


@dataclass
class RouteTruth:
    """The plant's knowledge of a route (1 m grid) plus its stops and lights.

    Attributes:
        name: Route name.
        length_m: Route length [m].
        s_m: Grid positions 0, 1, ..., length [m].
        declared_elevation_m: Height-map elevation (what the route CSV says) [m].
        speed_limit_mps: Speed limit holding from each grid point [m/s].
        rolling_resistance: True f_r of the road surface (at low speed) [-].
        surface: Surface name per grid point.
        stops: ``(s_m, planned_dwell_s)`` of the intermediate stops.
        lights: Traffic lights.
        hidden_grades: Undeclared grade stretches ``(s_start_m, s_end_m, grade)``.
        limit_changes: ``(s_m, limit_mps)`` where a new speed limit starts (first at 0).
    """

    name: str
    length_m: float
    s_m: FloatArray
    declared_elevation_m: FloatArray
    speed_limit_mps: FloatArray
    rolling_resistance: FloatArray
    surface: list[str]
    stops: list[tuple[float, float]]
    lights: list[TrafficLight]
    hidden_grades: tuple[tuple[float, float, float], ...]
    limit_changes: list[tuple[float, float]] = field(default_factory=list)

    def hidden_elevation_m(self, extra: tuple[tuple[float, float, float], ...] = (),
                           use_route: bool = True) -> FloatArray:
        """Elevation offset of the undeclared stretches, relative to the declared one [m]."""
        stretches = (tuple(self.hidden_grades) if use_route else ()) + tuple(extra)
        offset = np.zeros_like(self.s_m)
        for s0, s1, grade in stretches:
            offset += grade * np.clip(self.s_m - s0, 0.0, s1 - s0)
        return offset

    def true_elevation_m(self, extra: tuple[tuple[float, float, float], ...] = (),
                         use_route: bool = True) -> FloatArray:
        """True road elevation = declared + undeclared stretches [m]."""
        return self.declared_elevation_m + self.hidden_elevation_m(extra, use_route)

    def csv_rows(self) -> list[tuple[float, float, float, float]]:
        """Rows of the declared route CSV: every 25 m plus stop and limit-change rows."""
        points = set(np.arange(0.0, self.length_m, ROW_SPACING_M).tolist())
        points.update(s for s, _ in self.stops)
        points.update(s for s, _ in self.limit_changes)
        points.add(self.length_m)
        dwell = {s: d for s, d in self.stops}
        rows = []
        for s in sorted(points):
            i = min(int(round(s)), self.s_m.size - 1)
            rows.append((s, float(self.declared_elevation_m[i]),
                         float(self.speed_limit_mps[i]), dwell.get(s, 0.0)))
        return rows

    def write_csv(self, path: str | Path) -> None:
        """Write the declared route (CONTRACT section 3 format); no hidden grade in it."""
        lines = [ROUTE_CSV_HEADER]
        for s, z, v, d in self.csv_rows():
            lines.append(f'{s:.1f},{z:.2f},{v:.2f},{d:.0f}')
        Path(path).write_text('\n'.join(lines) + '\n')


def _undulation(s: FloatArray, rng: np.random.Generator, scale: float) -> FloatArray:
    """A smooth height-map profile of a few metres [m]."""
    z = np.full_like(s, 4.0)
    for amp, wavelength in ((2.0, 2300.0), (1.2, 900.0), (0.5, 430.0)):
        z += scale * amp * np.sin(2.0 * np.pi * s / wavelength + rng.uniform(0, 2 * np.pi))
    return np.round(z, 2)


def _build(name: str, length_m: float, n_stops: int, n_lights: int,
           limit_plan: list[tuple[float, float]],
           surfaces: list[tuple[float, float, str, float]],
           hidden: tuple[tuple[float, float, float], ...], seed: int,
           elevation_scale: float = 1.0) -> RouteTruth:
    rng = np.random.default_rng(seed)
    s = np.arange(0.0, length_m + 1.0)
    limit = np.empty_like(s)
    for k, (s0, v) in enumerate(limit_plan):
        s1 = limit_plan[k + 1][0] if k + 1 < len(limit_plan) else length_m + 1.0
        limit[(s >= s0) & (s < s1)] = v
    fr = np.full_like(s, FR_GOOD)
    surface = ['asphalt_good'] * s.size
    for s0, s1, label, value in surfaces:
        mask = (s >= s0) & (s < s1)
        fr[mask] = value
        for i in np.flatnonzero(mask):
            surface[i] = label
    # Stops: roughly even spacing with jitter, away from the terminals.
    spacing = length_m / (n_stops + 1)
    stops = []
    for k in range(1, n_stops + 1):
        pos = float(round(k * spacing + rng.uniform(-0.25, 0.25) * spacing))
        stops.append((pos, float(rng.choice([15.0, 20.0, 20.0, 25.0, 30.0, 40.0]))))
    # Lights: random, at least 60 m from any stop and from each other.
    lights: list[TrafficLight] = []
    while len(lights) < n_lights:
        pos = float(round(rng.uniform(250.0, length_m - 250.0)))
        near = [p for p, _ in stops] + [li.s_m for li in lights]
        if min(abs(pos - p) for p in near) < 60.0:
            continue
        cycle = float(rng.choice([60.0, 70.0, 80.0, 90.0]))
        lights.append(TrafficLight(pos, cycle, round(cycle * rng.uniform(0.35, 0.55), 1),
                                   round(rng.uniform(0.0, cycle), 1)))
    lights.sort(key=lambda li: li.s_m)
    return RouteTruth(name=name, length_m=length_m, s_m=s,
                      declared_elevation_m=_undulation(s, rng, elevation_scale),
                      speed_limit_mps=limit,
                      rolling_resistance=fr, surface=surface, stops=stops, lights=lights,
                      hidden_grades=hidden, limit_changes=list(limit_plan))


#: The reference city route's undeclared descent (flyover): -4 % over 350 m.
CITY_HIDDEN_RAMP = (6380.0, 6730.0, -0.04)
SHORT_HIDDEN_RAMP = (1840.0, 2120.0, -0.04)


def make_route(kind: str = 'city') -> RouteTruth:
    """Build a route's truth from its fixed seed.

    Args:
        kind: ``'city'`` (11.2 km, reference trips), ``'short'`` (3 km, tests), or one of
            the multi-trip route set (:mod:`.route_set`, every elevation declared, no hidden
            grade): ``'flat'`` (8.4 km, 20 stops, 10 lights), ``'hilly'`` (7.6 km, 18 stops,
            8 lights, hills of +-15 m with grades up to ~7 %), ``'congested'`` (6.8 km, 17
            stops, 14 lights; its heavy congestion is a trip property, see ``route_set``).

    Raises:
        ValueError: Unknown kind.
    """
    v30, v50, v70 = LIMITS_MPS
    if kind == 'city':
        plan = [(0.0, v30), (350.0, v50), (1800.0, v70), (2700.0, v50), (3000.0, v30),
                (3600.0, v50), (5200.0, v70), (7400.0, v50), (9400.0, v30), (9900.0, v50),
                (10800.0, v30)]
        surfaces = [(1200.0, 2700.0, 'asphalt_new', FR_NEW),
                    (3050.0, 3550.0, 'cobbles', FR_COBBLES),
                    (7400.0, 8600.0, 'asphalt_worn', FR_WORN)]
        return _build('city', 11200.0, 24, 14, plan, surfaces, (CITY_HIDDEN_RAMP,), 20241015)
    if kind == 'short':
        plan = [(0.0, v30), (250.0, v50), (1400.0, v70), (2300.0, v50), (2800.0, v30)]
        surfaces = [(700.0, 1000.0, 'cobbles', FR_COBBLES)]
        return _build('short', 3000.0, 6, 4, plan, surfaces, (SHORT_HIDDEN_RAMP,), 20241016)
    if kind == 'flat':
        plan = [(0.0, v30), (300.0, v50), (2000.0, v70), (3600.0, v50), (6200.0, v30),
                (6800.0, v50), (8000.0, v30)]
        return _build('flat', 8400.0, 20, 10, plan, [(4000.0, 4600.0, 'asphalt_worn', FR_WORN)],
                      (), 20261101, elevation_scale=0.3)
    if kind == 'hilly':
        plan = [(0.0, v30), (300.0, v50), (3000.0, v30), (3500.0, v50), (7200.0, v30)]
        return _build('hilly', 7600.0, 18, 8, plan, [(2900.0, 3400.0, 'cobbles', FR_COBBLES)],
                      (), 20261102, elevation_scale=4.0)
    if kind == 'congested':
        plan = [(0.0, v30), (250.0, v50), (2600.0, v30), (3200.0, v50), (6400.0, v30)]
        return _build('congested', 6800.0, 17, 14, plan, [], (), 20261103, elevation_scale=1.0)
    raise ValueError(f'unknown route kind {kind!r} (expected city, short, flat, hilly or '
                     'congested)')
