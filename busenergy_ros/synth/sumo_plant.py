"""SYNTHETIC trips from an independent plant: a bus driven and powered by Eclipse SUMO.

The project's own generator (``driver.py``, ``plant.py``) has a jerk-limited driver and a
loss-map powertrain. The issues' held-out trips come from another plant, SUMO's EV model, so
this module builds such trips without any of the generator's code, for
``bench/bench_sumo_plant.py`` and ``test/test_sumo_plant.py``:

- **Trip**: a 12 m bus along a 3 km signalised corridor (``netgenerate`` grid of 13 x 3
  junctions 250 m apart, traffic lights at every junction, background traffic from SUMO's
  ``randomTrips.py``), six bus stops with 15-30 s dwell; SUMO's step 0.1 s (10 Hz); four driver
  variants (:data:`DRIVERS`): IDM (smooth, continuous acceleration), Krauss without dawdling
  (constant-acceleration phases with instant steps between them), Krauss dawdling once a second
  (sigma 0.5, 1 s action step) and Krauss dawdling at every 0.1 s step (SUMO's default sigma
  with a 0.1 s step: a white acceleration of ~0.6 m/s^2 at cruise, which no 10 Hz speed signal
  resolves; the limit case).
- **Plant power** (emission output, one value per step), with the declared vehicle
  (:data:`VEHICLE`): mass, frontal area, C_d, f_r, rotating mass, auxiliary power, and one of
  two SUMO powertrain models:

  - SUMO's ``Energy`` model: constant drive and regeneration efficiencies, no torque limit
    (SUMO has none; the declared limits are set out of reach, :func:`declared_overrides`);
  - ``MMPEVEM`` (``loss_map=``): the motor + inverter loss from a power-loss map over motor
    speed and torque -- the project's dynamometer map, written in SUMO's format
    (:func:`mmpevem_loss_map`) -- with the declared gear ratio and wheel radius, the motor
    torque capped at the declared limit in both directions (the rest of a braking goes to the
    friction brakes), a lossless gear (the map holds the whole driveline) and a battery
    resistance of 0.1 mOhm (SUMO's smallest; at 650 V it adds < 10 W at 200 kW).

  Both use SUMO's fixed air density (:data:`SUMO_RHO`, given to the estimator as
  :data:`WEATHER`).
- **Sensors** (:func:`sensor_trip`): the speed with white noise and a 0.01 m/s quantum, the
  measured power with 1.5 kW white noise, both at SUMO's steps.

Needs the ``eclipse-sumo`` wheel (``requirements-test.txt``); :func:`sumo_home` names it
when it is missing. Everything here is simulated; nothing is measured on a bus.
"""
from __future__ import annotations

import math
import os
import subprocess
import sys
import zlib
from collections.abc import Mapping
from pathlib import Path
from typing import Any, NamedTuple
from xml.etree import ElementTree

import numpy as np
import numpy.typing as npt

from busenergy_ros.bagio import TripData
from busenergy_ros.core.powertrain import LossMap

FloatArray = npt.NDArray[np.float64]

#: The declared vehicle, given to SUMO's Energy model and to the estimator alike.
VEHICLE = {'mass_kg': 15000.0, 'frontal_area_m2': 8.2, 'drag_coefficient': 0.7,
           'rotating_mass_kg': 300.0, 'rolling_resistance': 0.0085, 'aux_power_w': 3000.0,
           'drive_efficiency': 0.90, 'regen_efficiency': 0.85, 'wheel_radius_m': 0.48,
           'gear_ratio': 6.2, 'max_motor_torque_nm': 2500.0}
#: MMPEVEM's battery: nominal voltage [V] and internal resistance [Ohm] (SUMO's smallest).
BATTERY_VOLTAGE_V = 650.0
BATTERY_RESISTANCE_OHM = 1.0e-4
#: SUMO's fixed air density [kg/m^3] and the weather that gives it to the estimator.
SUMO_RHO = 1.2041
WEATHER = (20.0, 101325.0, 0.0)
STEP_S = 0.1
#: (label, car-following model, sigma, action step [s])
DRIVERS = (('IDM', 'IDM', 0.0, 0.1),
           ('Krauss sigma 0 (no dawdling)', 'Krauss', 0.0, 0.1),
           ('Krauss sigma 0.5, 1 s action step', 'Krauss', 0.5, 1.0),
           ('Krauss sigma 0.5 at every 0.1 s step', 'Krauss', 0.5, 0.1))
SPEED_QUANTUM_MPS = 0.01
POWER_NOISE_W = 1500.0
#: The grid's columns of junctions, west to east, 250 m apart (netgenerate's names A..M).
COLUMNS = 'ABCDEFGHIJKLM'
JUNCTION_SPACING_M = 250.0
#: The bus's route: the middle row of the grid, west to east (12 x 250 m).
EDGES = ' '.join(f'{a}1{b}1' for a, b in zip(COLUMNS[:-1], COLUMNS[1:], strict=True))
#: Log time of the first message of a seed's bags: 2025-12-25 00:00 UTC plus ``seed`` hours.
T0_NS = 1_766_620_800_000_000_000
HOUR_NS = 3_600_000_000_000
#: (stop, edge, start [m] on the edge, dwell [s])
STOPS = (('s1', 'B1C1', 150, 20), ('s2', 'D1E1', 120, 15), ('s3', 'E1F1', 180, 25),
         ('s4', 'G1H1', 100, 20), ('s5', 'I1J1', 150, 30), ('s6', 'K1L1', 160, 15))


class SumoMissing(RuntimeError):
    """Eclipse SUMO's wheel is not installed."""


def sumo_home() -> Path:
    """SUMO_HOME of the installed ``eclipse-sumo`` wheel (its ``bin/`` and ``tools/``)."""
    try:
        import sumo  # type: ignore[import-not-found, import-untyped, unused-ignore]
    except ImportError as exc:
        raise SumoMissing('the SUMO plant needs Eclipse SUMO: pip install -r '
                          'requirements-test.txt (the eclipse-sumo wheel)') from exc
    return Path(sumo.SUMO_HOME)


def _run(cmd: list[str], home: Path, work: Path) -> None:
    """Run a SUMO program in ``work`` (randomTrips.py writes a side file into its cwd)."""
    env = {**os.environ, 'SUMO_HOME': str(home)}
    done = subprocess.run(cmd, env=env, cwd=work, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise RuntimeError(f'{Path(cmd[0]).name} failed ({done.returncode}): '
                           f'{done.stderr.strip()[-500:]}')


#: The hill of :func:`build_network` ``(hill=True)``: elevation [m] of each column of junctions
#: (A..M, 250 m apart), so the bus's route climbs at 2.5 % from 750 to 1500 m, runs level to
#: 1750 m and descends at 2.5 % to 2500 m.
HILL_ELEVATION_M = dict(zip(COLUMNS, (0.0, 0.0, 0.0, 0.0, 6.25, 12.5, 18.75, 18.75, 12.5,
                                     6.25, 0.0, 0.0, 0.0), strict=True))
#: The hill's graded stretches along the route: (start [m], end [m], grade).
HILL_STRETCHES = ((750.0, 1500.0, 0.025), (1750.0, 2500.0, -0.025))


def build_network(work: Path, home: Path, hill: bool = False) -> None:
    """The corridor: a 13 x 3 grid, 250 m x 150 m blocks, traffic lights everywhere.

    ``hill``: the junctions raised to :data:`HILL_ELEVATION_M` (the grid through netconvert's
    plain files with a ``z`` on every node); SUMO then gives each lane its slope.
    """
    _run([str(home / 'bin' / 'netgenerate'), '--grid', '--grid.x-number', str(len(COLUMNS)),
          '--grid.y-number', '3', '--grid.x-length', '250', '--grid.y-length', '150',
          '--default.speed', '13.89', '--tls.guess', 'true', '--tls.guess.threshold', '0',
          '--no-turnarounds', 'true', '-o', str(work / 'grid.net.xml')], home, work)
    if hill:
        _run([str(home / 'bin' / 'netconvert'), '-s', str(work / 'grid.net.xml'),
              '--plain-output-prefix', str(work / 'plain')], home, work)
        nodes = ElementTree.parse(work / 'plain.nod.xml')
        for node in nodes.getroot().iter('node'):
            node.set('z', f'{HILL_ELEVATION_M[node.attrib["id"][0]]:g}')
        nodes.write(work / 'hill.nod.xml')
        _run([str(home / 'bin' / 'netconvert'), '--node-files', str(work / 'hill.nod.xml'),
              '--edge-files', str(work / 'plain.edg.xml'),
              '--connection-files', str(work / 'plain.con.xml'),
              '--tllogic-files', str(work / 'plain.tll.xml'),
              '-o', str(work / 'grid.net.xml')], home, work)
    stops = ''.join(f'<busStop id="{s}" lane="{e}_0" startPos="{p}" endPos="{p + 30}"/>'
                    for s, e, p, _ in STOPS)
    (work / 'stops.add.xml').write_text(f'<additional>{stops}</additional>\n')


def mmpevem_loss_map(loss_map: LossMap) -> str:
    """A loss map in SUMO's ``powerLossMap`` format: ``2,1|rpm axis;torque axis|values``,
    the speed index varying fastest (checked against MMPEVEM's own power, -0.002 % on the
    regenerated energy of a trip: ``test/test_sumo_plant.py``)."""
    rpm = loss_map.speeds_rad_s * (60.0 / (2.0 * np.pi))
    values = loss_map.loss_w.T.ravel()  # loss_w is (speeds, torques): torque-major order
    return ('2,1|' + ','.join(f'{x:.9g}' for x in rpm) + ';'
            + ','.join(f'{x:.9g}' for x in loss_map.torques_nm) + '|'
            + ','.join(f'{x:.9g}' for x in values))


def _vtype(follow: str, sigma: float, vehicle: Mapping[str, float],
           loss_map: LossMap | None) -> str:
    v = vehicle
    params: dict[str, float | str] = {
        'vehicleMass': v['mass_kg'], 'frontSurfaceArea': v['frontal_area_m2'],
        'airDragCoefficient': v['drag_coefficient'], 'radialDragCoefficient': 0.0,
        'rollDragCoefficient': v['rolling_resistance'], 'constantPowerIntake': v['aux_power_w']}
    if loss_map is None:
        model = 'Energy/unknown'
        params.update({'rotatingMass': v['rotating_mass_kg'],
                       'propulsionEfficiency': v['drive_efficiency'],
                       'recuperationEfficiency': v['regen_efficiency']})
    else:
        model = 'MMPEVEM'
        r = v['wheel_radius_m']
        params.update({
            'has.battery.device': 'true', 'device.battery.capacity': 500000.0,
            'device.battery.maxPower': 5.0e6, 'wheelRadius': r,
            # MMPEVEM's mass factor is 1 + Theta / (m r^2): the same rotating mass.
            'internalMomentOfInertia': v['rotating_mass_kg'] * r * r,
            'gearRatio': v['gear_ratio'], 'gearEfficiency': 1.0,
            'maximumTorque': v['max_motor_torque_nm'], 'maximumPower': 5.0e6,
            'maximumRecuperationTorque': v['max_motor_torque_nm'],
            'maximumRecuperationPower': 5.0e6,
            'internalBatteryResistance': BATTERY_RESISTANCE_OHM,
            'nominalBatteryVoltage': BATTERY_VOLTAGE_V,
            'powerLossMap': mmpevem_loss_map(loss_map)})
    body = ''.join(f'<param key="{k}" value="{x}"/>' for k, x in params.items())
    return (f'<vType id="bus" vClass="bus" carFollowModel="{follow}" accel="1.0" decel="1.6" '
            f'sigma="{sigma}" length="12" maxSpeed="13.89" emissionClass="{model}" '
            f'mass="{v["mass_kg"]}">{body}</vType>')


def _series(path: Path, attrs: tuple[str, ...]) -> dict[float, tuple[float, ...]]:
    """``bus0``'s attributes per time step from an FCD or emission output file."""
    out: dict[float, tuple[float, ...]] = {}
    t = None
    for _, elem in ElementTree.iterparse(path, events=('start',)):
        if elem.tag == 'timestep':
            t = round(float(elem.attrib['time']), 3)
        elif elem.tag == 'vehicle' and elem.attrib.get('id') == 'bus0' and t is not None:
            out[t] = tuple(float(elem.attrib[a]) for a in attrs)
    return out


class SumoTrip(NamedTuple):
    """One SUMO trip at SUMO's steps."""

    t_s: FloatArray  # from the departure
    speed_mps: FloatArray
    accel_mps2: FloatArray  # the step's (constant) acceleration
    power_w: FloatArray  # SUMO's power at the battery (``electricity`` in Wh per s x 3600)
    grade: FloatArray  # the lane's slope as rise over run


class PlantEvent(NamedTuple):
    """A change of the plant during a trip (passengers boarding, the HVAC switching).

    Attributes:
        stop: Applied as the bus leaves its ``stop``-th bus stop (1-based; the doors close,
            the boarding passengers are in), or None.
        time_s: Applied at this time after the bus departs [s] (when ``stop`` is None).
        changes: The new values of :data:`VEHICLE` keys: ``mass_kg`` (the vehicle's mass,
            passengers included) and/or ``aux_power_w`` (the constant load).
    """

    stop: int | None
    time_s: float | None
    changes: Mapping[str, float]


class PlantStates(NamedTuple):
    """The plant's mass and auxiliary load at each step of a trip (as :class:`SumoTrip`)."""

    t_s: FloatArray
    mass_kg: FloatArray
    aux_power_w: FloatArray


#: Plant keys that a :class:`PlantEvent` may change during a trip.
EVENT_KEYS = frozenset({'mass_kg', 'aux_power_w'})


def simulate_trip(work: Path, home: Path, seed: int, follow: str, sigma: float,
                  action_s: float, vehicle: Mapping[str, float] = VEHICLE,
                  loss_map: LossMap | None = None) -> SumoTrip:
    """One trip: times from the departure [s], speed [m/s], step acceleration [m/s^2],
    SUMO's power [W] (``electricity`` is given in Wh per s) and the lane's grade.
    (:func:`simulate_trip_with_events` with none: SUMO run from its command line.)

    Args:
        work: Folder with the network (:func:`build_network`); SUMO's files go there.
        home: SUMO_HOME (:func:`sumo_home`).
        seed: Seed of the background traffic and of SUMO's own randomness.
        follow: Car-following model (``IDM``, ``Krauss``).
        sigma: Krauss's dawdling (0: none).
        action_s: The driver's action step [s] (0.1: every simulation step).
        vehicle: The plant's vehicle (:data:`VEHICLE` keys); default the declared one.
        loss_map: The plant's loss map (MMPEVEM); None: constant efficiencies (Energy).
    """
    return simulate_trip_with_events(work, home, seed, follow, sigma, action_s, vehicle,
                                     loss_map)[0]


def simulate_trip_with_events(work: Path, home: Path, seed: int, follow: str, sigma: float,
                              action_s: float, vehicle: Mapping[str, float] = VEHICLE,
                              loss_map: LossMap | None = None,
                              events: tuple[PlantEvent, ...] = ()
                              ) -> tuple[SumoTrip, PlantStates]:
    """:func:`simulate_trip` with the plant changing during the trip (:class:`PlantEvent`).

    With events SUMO runs under TraCI, stepped from here: a new mass goes to the bus with
    ``vehicle.setMass`` and a new auxiliary load by switching the bus to a vehicle type that
    differs only in ``constantPowerIntake`` (SUMO reads it from the type), then the mass again.
    Without events SUMO runs from its command line (the same trip to the last bit).
    """
    unknown = {k for e in events for k in e.changes} - EVENT_KEYS
    if unknown:
        raise ValueError(f'plant events may change {sorted(EVENT_KEYS)}, not {sorted(unknown)}')
    tag = f'{seed}_{follow}_{sigma}_{action_s}_{"map" if loss_map is not None else "eff"}'
    if events:
        tag += f'_ev{zlib.crc32(repr(events).encode()):08x}'
    stops = ''.join(f'<stop busStop="{s}" duration="{d}"/>' for s, _, _, d in STOPS)
    auxes = sorted({e.changes['aux_power_w'] for e in events if 'aux_power_w' in e.changes})
    vtype = _vtype(follow, sigma, vehicle, loss_map) + ''.join(
        _vtype(follow, sigma, {**vehicle, 'aux_power_w': x}, loss_map).replace(
            '<vType id="bus"', f'<vType id="bus_aux{k}"', 1) for k, x in enumerate(auxes))
    (work / f'bus_{tag}.rou.xml').write_text(
        f'<routes>{vtype}<vehicle id="bus0" type="bus" depart="60" departSpeed="0" '
        f'departPos="1"><route edges="{EDGES}"/>{stops}</vehicle></routes>\n')
    trips = work / f'bg_{seed}.trips.xml'
    if not trips.exists():
        _run([sys.executable, str(home / 'tools' / 'randomTrips.py'), '-n',
              str(work / 'grid.net.xml'), '-o', str(trips), '-e', '1500', '-p', '2.0',
              '--seed', str(seed), '--fringe-factor', '5'], home, work)
    fcd, emis = work / f'fcd_{tag}.xml', work / f'emis_{tag}.xml'
    cmd = [str(home / 'bin' / 'sumo'), '-n', str(work / 'grid.net.xml'), '-r',
           f'{trips},{work / f"bus_{tag}.rou.xml"}', '-a', str(work / 'stops.add.xml'),
           '--step-length', str(STEP_S), '--default.action-step-length', str(action_s),
           '--seed', str(seed), '--precision', '6', '--fcd-output', str(fcd),
           '--fcd-output.acceleration', '--device.fcd.explicit', 'bus0',
           '--emission-output', str(emis), '--device.emissions.explicit', 'bus0',
           '--end', str(END_S), '--no-step-log', '--duration-log.disable', '-W']
    states: dict[float, tuple[float, float]] = {}
    if events:
        states = _run_with_events(cmd, home, work, tag, events, vehicle, auxes)
    else:
        _run(cmd, home, work)
    motion = _series(fcd, ('speed', 'acceleration', 'slope'))
    energy = _series(emis, ('electricity',))
    times = sorted(motion)
    if not times or times[-1] - times[0] < 300.0:
        raise RuntimeError(f'SUMO trip {tag}: bus0 drove only {len(times)} steps')
    t = np.array(times)
    v = np.array([motion[x][0] for x in times])
    a = np.array([motion[x][1] for x in times])
    grade = np.tan(np.radians([motion[x][2] for x in times]))  # FCD's slope is in degrees
    p = np.array([energy[x][0] for x in times]) * 3600.0
    if not np.all(np.isfinite(p)):
        raise RuntimeError(f'SUMO trip {tag}: the powertrain model left {np.sum(~np.isfinite(p))} '
                           'steps without a power (MMPEVEM: torque or power beyond its limits)')
    held = [states.get(x, (vehicle['mass_kg'], vehicle['aux_power_w'])) for x in times]
    plant = PlantStates(t - t[0], np.array([m for m, _ in held]), np.array([x for _, x in held]))
    return SumoTrip(t - t[0], v, a, p, grade), plant


#: The simulation's end [s] (the bus departs at 60 s and needs 15-25 min).
END_S = 2400.0


def _run_with_events(cmd: list[str], home: Path, work: Path, tag: str,
                     events: tuple[PlantEvent, ...], vehicle: Mapping[str, float],
                     auxes: list[float]) -> dict[float, tuple[float, float]]:
    """Run SUMO under TraCI and apply ``events`` to ``bus0``; return the plant's mass and
    aux per step time while the bus is in the network (the state that step's power used)."""
    tools = str(home / 'tools')  # SUMO's own Python tools (traci)
    if tools not in sys.path:  # once, not once per trip
        sys.path.append(tools)
    os.environ.setdefault('SUMO_HOME', str(home))
    import traci  # type: ignore[import-not-found, import-untyped, unused-ignore]
    cwd = os.getcwd()
    os.chdir(work)  # as _run: SUMO's side files go to the work folder
    try:
        traci.start(cmd, label=tag, stdout=subprocess.DEVNULL)
        conn = traci.getConnection(tag)
    finally:
        os.chdir(cwd)
    mass, aux = float(vehicle['mass_kg']), float(vehicle['aux_power_w'])
    pending = sorted(events, key=lambda e: (e.stop is None, e.stop or 0, e.time_s or 0.0))
    states: dict[float, tuple[float, float]] = {}
    departed: float | None = None
    stops_left = 0
    was_stopped = False
    try:
        while conn.simulation.getTime() < END_S - 0.5 * STEP_S:
            conn.simulationStep()
            now = round(conn.simulation.getTime(), 3)
            if departed is None:
                if 'bus0' not in conn.simulation.getDepartedIDList():
                    continue
                departed = now
            if 'bus0' in conn.simulation.getArrivedIDList():
                break
            stopped = bool(conn.vehicle.isStopped('bus0'))
            if was_stopped and not stopped:
                stops_left += 1
            was_stopped = stopped
            states[now] = (mass, aux)  # what this step's power was computed with
            due = [e for e in pending
                   if (e.stop is not None and e.stop <= stops_left)
                   or (e.stop is None and e.time_s is not None and now - departed >= e.time_s)]
            for e in due:
                pending.remove(e)
                if 'aux_power_w' in e.changes:
                    aux = float(e.changes['aux_power_w'])
                    conn.vehicle.setType('bus0', f'bus_aux{auxes.index(aux)}')
                mass = float(e.changes.get('mass_kg', mass))
                conn.vehicle.setMass('bus0', mass)
    finally:
        conn.close()
    if pending:
        raise RuntimeError(f'SUMO trip {tag}: {len(pending)} plant event(s) never came due '
                           f'(the bus left {stops_left} stops)')
    return states


def declared_overrides(vehicle: Mapping[str, float] = VEHICLE,
                       loss_map_file: str | Path | None = None) -> dict[str, Any]:
    """Parameter overrides (dotted names) that declare ``vehicle`` to the estimator.

    Regeneration down to standstill, the power and regeneration limits out of reach, a flat
    road; with ``loss_map_file`` (the plant's map, MMPEVEM) the map, gear ratio, wheel radius
    and torque limit, else the constant efficiencies with the torque limit out of reach too
    (SUMO's Energy model has none).
    """
    v = vehicle
    out: dict[str, Any] = {
        'vehicle.mass_kg': v['mass_kg'], 'vehicle.frontal_area_m2': v['frontal_area_m2'],
        'vehicle.drag_coefficient': v['drag_coefficient'],
        'vehicle.rolling_resistance_coefficient': v['rolling_resistance'],
        'vehicle.rotating_mass_factor': 1.0 + v['rotating_mass_kg'] / v['mass_kg'],
        'vehicle.wheel_radius_m': v['wheel_radius_m'], 'vehicle.gear_ratio': v['gear_ratio'],
        'powertrain.aux_power_w': v['aux_power_w'], 'powertrain.regen_min_speed_mps': 0.0,
        'powertrain.max_regen_power_w': 2.0e6, 'powertrain.max_motor_power_w': 5.0e6,
        'route_file': ''}
    if loss_map_file is None:
        out.update({'powertrain.loss_map_file': '',
                    'powertrain.drive_efficiency': v['drive_efficiency'],
                    'powertrain.regen_efficiency': v['regen_efficiency'],
                    'powertrain.max_motor_torque_nm': 1.0e5})
    else:
        out.update({'powertrain.loss_map_file': str(loss_map_file),
                    'powertrain.max_motor_torque_nm': v['max_motor_torque_nm']})
    return out


def floor_power_w(model: Any, v: FloatArray, a: FloatArray,
                  grade: FloatArray | None = None) -> FloatArray:
    """The declared model on SUMO's noise-free speed and step acceleration [W].

    SUMO integrates each step with a constant acceleration, so the speed that goes with a
    step's acceleration is the step's mean speed (both of SUMO's models use it); pairing it
    with the step's end speed would add ``m * dt/2 * sum(a^2 dt)`` of phantom energy (+2 to
    +3 % net on these trips). The lane's grade (``grade``; None: flat), SUMO's air density.
    """
    mid = np.concatenate((v[:1], 0.5 * (v[1:] + v[:-1])))
    out: FloatArray = model.power_w(mid, a, np.zeros_like(v) if grade is None else grade,
                                    np.full(len(v), SUMO_RHO))
    return out


def write_route(path: Path, hill: bool) -> None:
    """The bus route as a CONTRACT route CSV: a row per junction (250 m apart, the hill's
    elevation with ``hill``, else none: flat) and per stop (at the middle of its 30 m platform,
    with its dwell), the 13.89 m/s limit."""
    from busenergy_ros.core.route import Route
    junction_s = np.arange(len(COLUMNS)) * JUNCTION_SPACING_M
    dwell = {COLUMNS.index(edge[0]) * JUNCTION_SPACING_M + start + 15.0: float(seconds)
             for _, edge, start, seconds in STOPS}
    s = np.union1d(junction_s, list(dwell))
    elevation = (np.interp(s, junction_s, [HILL_ELEVATION_M[c] for c in COLUMNS]) if hill
                 else np.full(len(s), math.nan))
    Route(s, elevation, np.full(len(s), 13.89), np.array([dwell.get(x, 0.0) for x in s]),
          source=str(path)).to_csv(path)


def sensor_trip(t: FloatArray, v: FloatArray, p: FloatArray, sigma_v: float,
                seed: int) -> TripData:
    """The logged trip: noisy, quantised speed and noisy power at SUMO's steps; weather at
    1 Hz (constant, SUMO's air density); starting ``seed`` hours after :data:`T0_NS`."""
    rng = np.random.default_rng([seed, int(round(1000 * sigma_v))])
    speed = v.copy()
    if sigma_v > 0.0:
        speed = np.round((v + rng.normal(0.0, sigma_v, len(v))) / SPEED_QUANTUM_MPS) \
            * SPEED_QUANTUM_MPS
    power = p + rng.normal(0.0, POWER_NOISE_W, len(p))
    tw = np.arange(0.0, t[-1] + 1.0, 1.0)
    temp, pres, hum = WEATHER
    return TripData(t0_ns=T0_NS + seed * HOUR_NS,
                    velocity_t_s=t, velocity_mps=speed, power_t_s=t, power_w=power,
                    temperature_t_s=tw, temperature_c=np.full(len(tw), temp),
                    pressure_t_s=tw, pressure_pa=np.full(len(tw), pres),
                    humidity_t_s=tw, humidity_rel=np.full(len(tw), hum))
