"""SYNTHETIC trips: a driver model on the plant, simulated at 100 Hz, sampled at 10 Hz.

The driver follows the speed limits (a little below them, with slow random variation),
accelerates at ~1.0 m/s^2 (jerk-limited; the torque/power limit takes over at speed),
brakes at ~1.1 m/s^2, stops at every bus stop (dwell random around the timetable's planned
dwell; passengers board and alight), stops at red lights (behind a random queue, creeping
up while red), and crawls through random congestion zones. The plant (``plant.py``) turns
the commanded acceleration into wheel, motor, friction-brake and DC power, within the
torque limit. Sensors add noise, quantization, lag and timestamp jitter.

Everything here is synthetic; nothing is measured on a real bus.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
from scipy.signal import lfilter

from busenergy_ros.bagio import TripData
from busenergy_ros.synth import plant as P
from busenergy_ros.synth.route_gen import RouteTruth, TrafficLight

FloatArray = npt.NDArray[np.float64]

DT_S = 0.01               # simulation step (100 Hz)
WEATHER_PERIOD_S = 1.0    # weather sensors (1 Hz)
ACCEL_MPS2 = 1.0          # comfortable acceleration
DECEL_MPS2 = 1.1          # comfortable deceleration (service braking)
BRAKE_START_MPS2 = 1.0    # required deceleration at which the driver starts braking
JERK_MPS3 = 1.2
BRAKE_JERK_MPS3 = 2.5
ENVELOPE_DECEL_MPS2 = 0.7  # anticipation of lower limits ahead
T0_NS_REFERENCE = 1_728_977_400_000_000_000  # 2024-10-15T07:30:00Z


@dataclass
class GroundTruth:
    """What really happened in a synthetic trip.

    ``fine`` holds the 100 Hz simulation arrays; the other arrays are at the velocity sample
    times (``t_s``, same as ``TripData.velocity_t_s``). Powers in W, positive = traction.

    Attributes:
        t_s: Velocity sample times [s].
        s_m: Distance along the route [m].
        speed_mps: True speed [m/s].
        accel_mps2: True acceleration [m/s^2].
        mass_kg: True vehicle mass [kg].
        passengers: Passengers on board [-].
        grade: True road grade (rise over run) [-].
        elevation_m: True road elevation [m].
        declared_elevation_m: Elevation the route CSV declares [m].
        rolling_resistance: True f_r incl. speed dependence and scale [-].
        air_density_kg_m3: True air density [kg/m^3].
        wheel_power_w: Motor-side power at the wheels (T w) [W].
        friction_brake_power_w: Power dissipated in the friction brakes (<= 0) [W].
        loss_w: True powertrain loss [W].
        dc_power_w: True DC power before the sensor (incl. aux) [W].
        motor_speed_rad_s: Motor speed [rad/s].
        motor_torque_nm: Motor torque [N m].
        stops: ``(t_arrive_s, t_depart_s, s_m, kind)`` of every standstill event.
        fine: 100 Hz arrays, keys as above plus ``'t_s'``.
        plant: The plant configuration used.
        seed: The trip seed.
    """

    t_s: FloatArray
    s_m: FloatArray
    speed_mps: FloatArray
    accel_mps2: FloatArray
    mass_kg: FloatArray
    passengers: FloatArray
    grade: FloatArray
    elevation_m: FloatArray
    declared_elevation_m: FloatArray
    rolling_resistance: FloatArray
    air_density_kg_m3: FloatArray
    wheel_power_w: FloatArray
    friction_brake_power_w: FloatArray
    loss_w: FloatArray
    dc_power_w: FloatArray
    motor_speed_rad_s: FloatArray
    motor_torque_nm: FloatArray
    stops: list[tuple[float, float, float, str]] = field(default_factory=list)
    fine: dict[str, FloatArray] = field(default_factory=dict)
    plant: P.PlantConfig = field(default_factory=P.PlantConfig)
    seed: int = 0

    COLUMNS = ('t_s', 's_m', 'speed_mps', 'accel_mps2', 'mass_kg', 'passengers', 'grade',
               'elevation_m', 'declared_elevation_m', 'rolling_resistance',
               'air_density_kg_m3', 'wheel_power_w', 'friction_brake_power_w', 'loss_w',
               'dc_power_w', 'motor_speed_rad_s', 'motor_torque_nm')


@dataclass
class _Event:
    s_m: float
    kind: str            # 'bus' (dwell, passengers), 'queue' (wait), 'end'
    wait_s: float = 0.0
    delta_passengers: int = 0
    delta_mass_kg: float = 0.0


def _weather(duration_s: float, plant: P.PlantConfig, rng: np.random.Generator
             ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """True weather at 1 Hz: slow drift around the plant's means."""
    t = np.arange(0.0, duration_s + 2.0)
    hours = t / 3600.0
    ph = rng.uniform(0, 2 * np.pi, 3)
    temp = plant.temperature_c + 0.6 * hours + 0.3 * np.sin(2 * np.pi * t / 1500 + ph[0])
    pres = plant.pressure_pa - 30.0 * hours + 8.0 * np.sin(2 * np.pi * t / 2100 + ph[1])
    rh = np.clip(plant.relative_humidity - 0.02 * hours
                 + 0.01 * np.sin(2 * np.pi * t / 1800 + ph[2]), 0.0, 1.0)
    return t, temp, pres, rh


def _limit_envelope(route: RouteTruth) -> list[float]:
    """Speed allowed at each metre when anticipating lower limits ahead [m/s]."""
    lim = route.speed_limit_mps
    env = lim.copy()
    for i in range(env.size - 2, -1, -1):
        env[i] = min(lim[i], math.sqrt(env[i + 1] ** 2 + 2.0 * ENVELOPE_DECEL_MPS2))
    return [float(x) for x in env]


@dataclass(frozen=True)
class TrafficConfig:
    """Traffic and passenger demand of one trip (the multi-trip route set, ``route_set.py``).

    Without a ``TrafficConfig`` (``traffic=None``) :func:`simulate` runs the bundled trips'
    original rules, bit for bit. With one, the cruise factor, the congestion, the light phases
    and the passenger demand follow these fields, and the dwell at a bus stop follows the
    passengers who board and alight: ``dwell = dwell_base_s + dwell_per_passenger_s * (boarding
    + alighting)`` (times a little noise), at least ``dwell_min_s``.

    Attributes:
        cruise_factor: Range of the driver's factor on the speed limit per limit segment [-].
        random_zones_per_km: Random short congestion zones (150..300 m, crawl) per km [1/km].
        heavy_zones: Fixed heavy-congestion stretches ``(s_start_m, s_end_m)`` (crawl at
            ``crawl_mps`` with queue stops every 30..70 m).
        crawl_mps: Crawl speed in congestion [m/s].
        queue_wait_s: Range of the standstill in a congestion queue [s].
        light_phase_s: Shift of every light's phase (time of day of the departure) [s].
        initial_passengers: Range of passengers on board at the start terminal [-].
        boarding_mean: Mean boarding passengers per stop at the start of the route [-]
            (falls linearly to a quarter at the end).
        alight_share: ``(a, b)``: share of the passengers alighting at a stop at route
            fraction ``f`` is ``a + b f`` [-].
        dwell_base_s: Door time of a stop [s].
        dwell_per_passenger_s: Dwell per boarding or alighting passenger [s].
        dwell_min_s: Shortest dwell at a bus stop [s].
    """

    cruise_factor: tuple[float, float] = (0.90, 0.99)
    random_zones_per_km: float = 0.25
    heavy_zones: tuple[tuple[float, float], ...] = ()
    crawl_mps: float = 4.0
    queue_wait_s: tuple[float, float] = (3.0, 10.0)
    light_phase_s: float = 0.0
    initial_passengers: tuple[int, int] = (10, 26)
    boarding_mean: float = 5.0
    alight_share: tuple[float, float] = (0.08, 0.35)
    dwell_base_s: float = 8.0
    dwell_per_passenger_s: float = 2.0
    dwell_min_s: float = 10.0


def _traffic_events(route: RouteTruth, env: list[float], traffic: TrafficConfig,
                    rng: np.random.Generator, factor: FloatArray) -> list[_Event]:
    """Congestion of a :class:`TrafficConfig` trip: crawl zones and their queue stops."""
    events: list[_Event] = []
    zones = [(float(a), float(b)) for a, b in traffic.heavy_zones]
    n_random = int(rng.poisson(traffic.random_zones_per_km * route.length_m / 1000.0))
    for _ in range(n_random):
        z0 = rng.uniform(0.1, 0.9) * route.length_m
        zones.append((z0, z0 + rng.uniform(150.0, 300.0)))
    for z0, z1 in zones:
        i0, i1 = int(z0), min(int(z1), factor.size)
        factor[i0:i1] = np.minimum(factor[i0:i1],
                                   traffic.crawl_mps / np.maximum(env[i0], traffic.crawl_mps))
        pos = z0 + rng.uniform(20.0, 60.0)
        while pos < z1:
            events.append(_Event(float(pos), 'queue', float(rng.uniform(*traffic.queue_wait_s))))
            pos += rng.uniform(30.0, 70.0)
    return events


def simulate(route: RouteTruth, plant: P.PlantConfig, seed: int,
             traffic: TrafficConfig | None = None
             ) -> tuple[dict[str, FloatArray], list[tuple[float, float, float, str]],
                        tuple[FloatArray, FloatArray, FloatArray, FloatArray]]:
    """Run the 100 Hz driver + plant simulation from the start to the end terminal.

    Args:
        route: The route's truth.
        plant: The plant configuration.
        seed: Trip seed.
        traffic: Traffic and demand of the trip; None: the bundled trips' original rules.

    Returns:
        ``(fine, stops, weather)``: 100 Hz arrays, standstill events, true 1 Hz weather
        ``(t_s, temperature_c, pressure_pa, relative_humidity)``.
    """
    rng = np.random.default_rng(seed)
    n_grid = route.s_m.size
    elev = route.true_elevation_m(plant.hidden_grades, plant.use_route_hidden_grades)
    grade_l = np.append(np.diff(elev), 0.0).tolist()
    elev_l = elev.tolist()
    fr_l = (route.rolling_resistance * plant.rolling_resistance_scale).tolist()
    env = _limit_envelope(route)
    # Driver's cruise factor per metre (per limit segment) and congestion zones.
    factor = np.ones(n_grid)
    cf = (0.90, 0.99) if traffic is None else traffic.cruise_factor
    for k, (s0, _) in enumerate(route.limit_changes):
        s1 = route.limit_changes[k + 1][0] if k + 1 < len(route.limit_changes) else n_grid
        factor[int(s0):int(s1)] = rng.uniform(*cf)
    events: list[_Event] = []
    if traffic is not None:
        events = _traffic_events(route, env, traffic, rng, factor)
    n_zones = max(1, int(route.length_m / 4000)) if traffic is None else 0
    for _ in range(n_zones):
        z0 = rng.uniform(0.15, 0.85) * route.length_m
        zlen = rng.uniform(150.0, 300.0)
        factor[int(z0):int(z0 + zlen)] = np.minimum(factor[int(z0):int(z0 + zlen)],
                                                    4.0 / np.maximum(env[int(z0)], 4.0))
        pos = z0 + rng.uniform(20.0, 60.0)
        while pos < z0 + zlen:
            events.append(_Event(float(pos), 'queue', float(rng.uniform(3.0, 10.0))))
            pos += rng.uniform(30.0, 70.0)
    cruise_l = (np.asarray(env) * factor).tolist()
    # Passengers and dwell at bus stops.
    if traffic is None:
        n_pass = int(rng.integers(10, 26)) if plant.passenger_profile else 0
    else:
        lo_p, hi_p = traffic.initial_passengers
        n_pass = int(rng.integers(lo_p, hi_p + 1)) if plant.passenger_profile else 0
    n0 = n_pass
    loads = plant.segment_loads_kg
    for k_stop, (s_stop, planned) in enumerate(route.stops):
        if traffic is None:
            dwell = float(np.clip(planned * (1.0 + 0.25 * rng.standard_normal()), 12.0, 55.0))
        delta = 0
        frac = s_stop / route.length_m
        if traffic is not None:
            a0, a1 = traffic.alight_share
            alight = int(rng.binomial(n_pass, min(a0 + a1 * frac, 1.0)))
            board = int(rng.poisson(traffic.boarding_mean * (1.0 - 0.75 * frac)))
            moved = alight + board
            dwell = float(max(traffic.dwell_min_s, (traffic.dwell_base_s
                                                    + traffic.dwell_per_passenger_s * moved)
                              * (1.0 + 0.1 * rng.standard_normal())))
            if plant.passenger_profile:
                new = int(np.clip(n_pass - alight + board, 0, 90))
                delta, n_pass = new - n_pass, new
        elif plant.passenger_profile:
            alight = int(rng.binomial(n_pass, 0.08 + 0.35 * frac))
            board = int(rng.poisson(5.0 * (1.0 - 0.75 * frac)))
            new = int(np.clip(n_pass - alight + board, 5, 45))
            delta, n_pass = new - n_pass, new
        d_mass = 0.0
        if k_stop + 1 < len(loads):
            d_mass = loads[k_stop + 1] - loads[k_stop]
        events.append(_Event(s_stop, 'bus', dwell, delta, d_mass))
    events.append(_Event(route.length_m, 'end', 5.0))
    events.sort(key=lambda e: e.s_m)
    lights = route.lights
    if traffic is not None and traffic.light_phase_s:
        lights = [TrafficLight(li.s_m, li.cycle_s, li.red_s, li.offset_s + traffic.light_phase_s)
                  for li in lights]
    duration_guess = route.length_m / 3.0 + 600.0
    w_t, w_temp, w_pres, w_rh = _weather(duration_guess + 1800.0, plant, rng)
    rho_l = P.air_density_kg_m3(w_temp, w_pres, w_rh).tolist()
    ou = 0.0  # slow speed variation (traffic), Ornstein-Uhlenbeck
    ou_noise = rng.standard_normal(int((duration_guess + 1800.0) / DT_S) + 10).tolist()

    cd_a = 0.5 * plant.drag_coefficient * plant.frontal_area_m2
    rot = plant.rotating_mass_factor
    gr, rw = P.GEAR_RATIO, P.WHEEL_RADIUS_M
    base_load = (0.0 if plant.passenger_profile
                 else plant.declared_mass_kg - plant.curb_mass_kg - P.DRIVER_MASS_KG)
    mass = plant.curb_mass_kg + P.DRIVER_MASS_KG + base_load + plant.extra_mass_kg
    mass += loads[0] if loads else 0.0
    mass_rate = 0.0
    mass += P.PASSENGER_MASS_KG * n0
    passengers = float(n0)

    out: dict[str, list[float]] = {k: [] for k in (
        't_s', 's_m', 'speed_mps', 'accel_mps2', 'mass_kg', 'passengers', 'grade',
        'elevation_m', 'rolling_resistance', 'air_density_kg_m3', 'wheel_power_w',
        'friction_brake_power_w', 'loss_w', 'dc_power_w', 'motor_speed_rad_s',
        'motor_torque_nm')}
    stops_log: list[tuple[float, float, float, str]] = []
    t, s, v, a_cmd = 0.0, 0.0, 0.0, 0.0
    ev_i = 0
    light_i = 0
    light_stop: float | None = None   # stop-line target for the current red light
    queue_len = 0.0
    braking = False
    # Standing state: (until_s, kind, event) while at standstill.
    standing_until: float | None = 10.0   # boarding at the start terminal
    standing_kind = 'terminal'
    stand_start = 0.0
    pass_rate = 0.0
    step = 0
    finished = False
    while not finished:
        i = min(int(s), n_grid - 1)
        rho = rho_l[min(int(t), len(rho_l) - 1)]
        # ---------------- driver ----------------
        if standing_until is not None:
            a_des = 0.0
            if light_stop is not None and standing_kind == 'light':
                li = lights[light_i]
                if not li.is_red(t) and standing_until < 0:
                    standing_until = t + 1.0 + 0.8 * queue_len / 7.0
                elif standing_until < 0 and li.is_red(t) and queue_len > 3.0 \
                        and t - stand_start > 6.0:
                    # Creep up in the queue while red.
                    queue_len = max(0.0, queue_len - 7.0)
                    standing_until = t   # leave standstill, drive to the new queue slot
            if standing_until is not None and standing_until >= 0 and t >= standing_until:
                stops_log.append((stand_start, t, s, standing_kind))
                if standing_kind == 'end':
                    finished = True
                if standing_kind in ('bus', 'queue', 'end'):
                    ev_i += 1
                if standing_kind == 'light' and not lights[light_i].is_red(t):
                    light_stop = None
                    light_i += 1
                standing_until = None
                braking = False
            else:
                passengers += pass_rate * DT_S
                mass += pass_rate * DT_S * P.PASSENGER_MASS_KG + mass_rate * DT_S
        if standing_until is None:
            ou += -ou * DT_S / 20.0 + 0.05 * math.sqrt(DT_S) * ou_noise[step]
            v_cruise = cruise_l[i] * (1.0 + max(-0.1, min(0.05, ou)))
            # Traffic light ahead.
            while light_i < len(lights) and lights[light_i].s_m < s - 0.5 and light_stop is None:
                light_i += 1
            target = events[ev_i].s_m if ev_i < len(events) else route.length_m
            kind = events[ev_i].kind if ev_i < len(events) else 'end'
            if light_i < len(lights):
                li = lights[light_i]
                gap_l = li.s_m - s
                if light_stop is None and li.is_red(t) and 0.0 < gap_l < 150.0 \
                        and v * v / (2.0 * max(gap_l, 0.1)) < 1.6 and li.s_m < target:
                    room = max(0.0, gap_l - v * v / 2.0 - 5.0)
                    queue_len = min(float(7.0 * rng.poisson(1.2)), 7.0 * (room // 7.0))
                    light_stop = li.s_m
                if light_stop is not None:
                    if not li.is_red(t) and (not braking or v > 3.0):
                        light_stop = None
                        light_i += 1
                        braking = False
                    elif light_stop - queue_len < target:
                        target = max(light_stop - queue_len, s + 0.2)
                        kind = 'light'
            gap = target - s
            a_req = v * v / (2.0 * max(gap, 0.05))
            if braking or (a_req >= BRAKE_START_MPS2 and gap > 0.0):
                braking = True
                a_des = -min(a_req, 3.0)
                jerk = BRAKE_JERK_MPS3
            else:
                a_max = ACCEL_MPS2 * (1.0 - 0.25 * min(v / 20.0, 1.0))
                a_des = max(-DECEL_MPS2, min(a_max, 0.8 * (v_cruise - v)))
                if gap < 30.0 and v < 2.0:
                    a_des = min(a_des, 0.4)  # creep into the stop
                jerk = JERK_MPS3
            da = a_des - a_cmd
            lim = jerk * DT_S
            a_cmd += max(-lim, min(lim, da))
            if braking and (gap <= 0.3 or (v < 0.08 and gap < 3.0)):
                # Arrived: standstill.
                v, a_cmd = 0.0, 0.0
                stand_start = t
                standing_kind = kind
                pass_rate = 0.0
                mass_rate = 0.0
                if kind == 'light':
                    standing_until = -1.0   # wait for green
                elif ev_i < len(events):
                    ev = events[ev_i]
                    standing_until = t + ev.wait_s
                    if ev.delta_passengers:
                        pass_rate = ev.delta_passengers / ev.wait_s
                    if ev.delta_mass_kg:
                        mass_rate = ev.delta_mass_kg / ev.wait_s
                else:
                    standing_until = t + 5.0
                    standing_kind = 'end'
        # ---------------- plant ----------------
        grade = grade_l[i]
        cos_a = 1.0 / math.sqrt(1.0 + grade * grade)
        sin_a = grade * cos_a
        m_eff = rot * mass
        w_m = v * gr / rw
        fr_eff = fr_l[i] * (1.0 + P.ROLLING_SPEED_COEFF * (v / P.ROLLING_REF_SPEED_MPS) ** 2)
        if v > 0.0 or (standing_until is None and a_cmd > 0.0):
            v_air = v + plant.headwind_mps
            f_res = (fr_eff * mass * P.G_MPS2 * cos_a + cd_a * rho * v_air * abs(v_air)
                     + mass * P.G_MPS2 * sin_a)
            f_req = m_eff * a_cmd + f_res
            t_req = f_req * rw / gr
            t_lim = plant.torque_limit_nm(w_m)
            if t_req >= 0.0:
                torque = min(t_req, t_lim)
            else:
                torque = max(t_req, -t_lim * P.regen_fade(v, plant))
                loss = plant.loss_w(w_m, torque)
                aux_now = plant.aux_at(t)
                if P.dc_power_w(torque * w_m, loss, plant, aux_now) < -plant.max_regen_power_w:
                    raw = (-plant.max_regen_power_w - aux_now) / plant.regen_efficiency_scale
                    torque = plant.regen_torque_at_dc_nm(w_m, raw)
                    torque = min(0.0, max(torque, t_req))
            f_motor = torque * gr / rw
            f_fric = min(0.0, f_req - f_motor) if t_req < 0.0 else 0.0
            acc = (f_motor + f_fric - f_res) / m_eff
            if acc < a_cmd - 1e-9 and t_req >= 0.0:
                a_cmd = acc   # torque-limited: no wind-up
            v_new = v + acc * DT_S
            if v_new < 0.0:
                v_new = 0.0
                acc = -v / DT_S
                f_fric = min(0.0, acc * m_eff + f_res - f_motor)
            p_fric = f_fric * v
        else:
            torque, acc, v_new, p_fric = 0.0, 0.0, 0.0, 0.0
        loss = plant.loss_w(w_m, torque)
        p_wheel = torque * w_m
        p_dc = P.dc_power_w(p_wheel, loss, plant, plant.aux_at(t))
        out['t_s'].append(t)
        out['s_m'].append(s)
        out['speed_mps'].append(v)
        out['accel_mps2'].append(acc)
        out['mass_kg'].append(mass)
        out['passengers'].append(passengers)
        out['grade'].append(grade)
        out['elevation_m'].append(elev_l[i] + grade * (s - i))
        out['rolling_resistance'].append(fr_eff)
        out['air_density_kg_m3'].append(rho)
        out['wheel_power_w'].append(p_wheel)
        out['friction_brake_power_w'].append(p_fric)
        out['loss_w'].append(loss)
        out['dc_power_w'].append(p_dc)
        out['motor_speed_rad_s'].append(w_m)
        out['motor_torque_nm'].append(torque)
        s = min(s + 0.5 * (v + v_new) * DT_S, route.length_m)
        v = v_new
        step += 1
        t = step * DT_S
        if t > duration_guess + 1700.0:
            raise RuntimeError('synthetic trip did not reach the end of the route')
    fine = {k: np.asarray(val, dtype=np.float64) for k, val in out.items()}
    return fine, stops_log, (w_t, w_temp, w_pres, w_rh)


def _sample_times(duration_s: float, period_s: float, jitter_s: float,
                  rng: np.random.Generator) -> FloatArray:
    n = int(duration_s / period_s) + 1
    t: FloatArray = np.arange(n, dtype=np.float64) * period_s
    t[1:] += rng.uniform(-jitter_s, jitter_s, n - 1)
    return t[t <= duration_s]


def generate_trip(route: RouteTruth, plant: P.PlantConfig | None = None, seed: int = 0,
                  t0_ns: int = T0_NS_REFERENCE, traffic: TrafficConfig | None = None
                  ) -> tuple[TripData, GroundTruth]:
    """Simulate a SYNTHETIC trip and its sensor recordings.

    Args:
        route: The route's truth (:func:`~busenergy_ros.synth.route_gen.make_route`).
        plant: Plant configuration; default :class:`PlantConfig` (reference truth).
        seed: Trip seed (traffic, passengers, dwell, noise); same seed -> same arrays.
        t0_ns: Time origin of the recording [ns since the epoch].
        traffic: Traffic and passenger demand (None: the bundled trips' original rules).

    Returns:
        ``(trip, truth)``: the sensor signals as a bag would hold them, and the truth.
    """
    plant = P.PlantConfig() if plant is None else plant
    fine, stops, (w_t, w_temp, w_pres, w_rh) = simulate(route, plant, seed, traffic)
    rng = np.random.default_rng([seed, 1])
    t_fine = fine['t_s']
    duration = float(t_fine[-1])
    # Speed sensor.
    tv = _sample_times(duration, plant.sample_period_s, plant.stamp_jitter_s, rng)
    v_true = np.interp(tv, t_fine, fine['speed_mps'])
    v_meas = v_true + plant.speed_noise_mps * rng.standard_normal(tv.size)
    if plant.speed_quantum_mps > 0:
        v_meas = np.round(v_meas / plant.speed_quantum_mps) * plant.speed_quantum_mps
    v_meas = np.where(v_true > 0.0, np.maximum(v_meas, 0.0), 0.0)
    # Power sensor: first-order lag, extra delay, noise.
    p = fine['dc_power_w']
    if plant.power_sensor_tau_s > 0:
        alpha = DT_S / (plant.power_sensor_tau_s + DT_S)
        p = lfilter([alpha], [1.0, alpha - 1.0], p, zi=[p[0] * (1 - alpha)])[0]
    tp = _sample_times(duration, plant.sample_period_s, plant.stamp_jitter_s, rng)
    p_meas = np.interp(tp - plant.power_lag_s, t_fine, p, left=p[0])
    p_meas = p_meas + plant.power_noise_w * rng.standard_normal(tp.size)
    # Weather sensors at 1 Hz.
    tw = _sample_times(duration, WEATHER_PERIOD_S, plant.stamp_jitter_s, rng)
    temp = np.round(np.interp(tw, w_t, w_temp) + 0.05 * rng.standard_normal(tw.size), 2)
    pres = np.round(np.interp(tw, w_t, w_pres) + 3.0 * rng.standard_normal(tw.size), 1)
    rh = np.asarray(np.round(np.clip(np.interp(tw, w_t, w_rh)
                                     + 0.005 * rng.standard_normal(tw.size), 0.0, 1.0), 4),
                    dtype=np.float64)
    trip = TripData(velocity_t_s=tv, velocity_mps=v_meas, power_t_s=tp, power_w=p_meas,
                    temperature_t_s=tw, temperature_c=temp, pressure_t_s=tw.copy(),
                    pressure_pa=pres, humidity_t_s=tw.copy(), humidity_rel=rh, t0_ns=t0_ns,
                    has_power=True, path='',
                    topics={'/velocity': 'geometry_msgs/msg/TwistStamped',
                            '/powertrain/dc_power': 'std_msgs/msg/Float64',
                            '/weather/temperature': 'sensor_msgs/msg/Temperature',
                            '/weather/pressure': 'sensor_msgs/msg/FluidPressure',
                            '/weather/humidity': 'sensor_msgs/msg/RelativeHumidity'})
    sampled = {k: np.interp(tv, t_fine, fine[k]) for k in fine if k != 't_s'}
    declared = np.interp(sampled['s_m'], route.s_m, route.declared_elevation_m)
    truth = GroundTruth(t_s=tv, declared_elevation_m=declared, stops=stops, fine=fine,
                        plant=plant, seed=seed, **sampled)
    return trip, truth


def truth_table(truth: GroundTruth) -> tuple[str, FloatArray]:
    """Header line and 2-D array of the per-sample truth (columns ``GroundTruth.COLUMNS``)."""
    cols = [np.asarray(getattr(truth, c), dtype=np.float64) for c in GroundTruth.COLUMNS]
    return ','.join(GroundTruth.COLUMNS), np.column_stack(cols)
