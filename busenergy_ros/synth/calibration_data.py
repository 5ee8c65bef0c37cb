"""SYNTHETIC calibration data: coastdown runs, dynamometer points, the declared loss map.

All produced by the synthetic plant (:mod:`.plant`), seeded, nothing measured.

* Coastdown (paper section 4.2): driveline in neutral (no powertrain loss), test mass
  15 000 kg (ballasted to the declared mass), true rotating mass factor 1.025, true
  C_d = 0.65, three surfaces with true f_r 0.0072 / 0.0082 / 0.0105 (speed dependent as in
  the plant), two opposite directions per surface with a small grade (+-0.3 %) and wind
  (+-2 m/s) that cancel when paired, two runs per direction, from ~22 to ~4 m/s, 10 Hz,
  speed noise 0.03 m/s + 0.01 m/s quantization.
* Dynamometer (paper section 4.1): steady-state points at 20..380 rad/s x torques up to
  60 % of the torque limit (the dyno limits torque), both driving and regenerating; noise
  0.5 % of power + 150 W on ``p_dc`` and on ``p_wheel``.
* Declared loss map: the true loss function on a 22 x 41 grid (0..420 rad/s,
  -2500..2500 N m), times 1.03 (a +3 % systematic error of the "manufacturer" map).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import numpy.typing as npt

from busenergy_ros.synth import plant as P

FloatArray = npt.NDArray[np.float64]

COASTDOWN_SURFACES = {'asphalt_good': 0.0072, 'asphalt_worn': 0.0082, 'belgian_blocks': 0.0105}
COASTDOWN_MASS_KG = 15000.0
COASTDOWN_GRADE = 0.003      # rise over run in direction 'north'
COASTDOWN_WIND_MPS = 2.0     # headwind in direction 'north' (tailwind 'south')


def coastdown_run(f_r: float, grade: float, headwind_mps: float, rng: np.random.Generator,
                  v0_mps: float = 22.0, v_end_mps: float = 4.0
                  ) -> tuple[FloatArray, FloatArray, dict[str, float]]:
    """Simulate one coastdown run at 100 Hz; return 10 Hz ``(t_s, speed_mps, weather)``."""
    temp = 12.0 + rng.uniform(-2.0, 2.0)
    pres = 101200.0 + rng.uniform(-300.0, 300.0)
    rh = float(np.clip(0.75 + rng.uniform(-0.1, 0.1), 0.0, 1.0))
    rho = float(P.air_density_kg_m3(temp, pres, rh))
    m = COASTDOWN_MASS_KG
    m_eff = P.ROTATING_MASS_FACTOR * m
    cd_a = 0.5 * P.DRAG_COEFFICIENT * P.FRONTAL_AREA_M2
    cos_a = 1.0 / np.sqrt(1.0 + grade ** 2)
    sin_a = grade * cos_a
    dt = 0.01
    v = v0_mps + rng.uniform(-0.5, 0.5)
    speeds = [v]
    while v > v_end_mps:
        v_air = v + headwind_mps
        fr = f_r * (1.0 + P.ROLLING_SPEED_COEFF * (v / P.ROLLING_REF_SPEED_MPS) ** 2)
        force = fr * m * P.G_MPS2 * cos_a + cd_a * rho * v_air * abs(v_air) \
            + m * P.G_MPS2 * sin_a
        # Classical RK2 (midpoint) for accuracy.
        v_mid = v - 0.5 * dt * force / m_eff
        v_air = v_mid + headwind_mps
        fr = f_r * (1.0 + P.ROLLING_SPEED_COEFF * (v_mid / P.ROLLING_REF_SPEED_MPS) ** 2)
        force = fr * m * P.G_MPS2 * cos_a + cd_a * rho * v_air * abs(v_air) \
            + m * P.G_MPS2 * sin_a
        v -= dt * force / m_eff
        speeds.append(v)
    fine = np.asarray(speeds)
    v10 = fine[::10]
    t10 = np.arange(v10.size, dtype=np.float64) * 0.1
    meas = np.asarray(np.round((v10 + 0.03 * rng.standard_normal(v10.size)) / 0.01) * 0.01,
                      dtype=np.float64)
    return t10, meas, {'temperature_c': temp, 'pressure_pa': pres, 'relative_humidity': rh,
                       'air_density_kg_m3': rho}


def write_coastdown(out_dir: Path, seed: int = 4242) -> None:
    """Write ``RUNS.csv``, the 12 run CSVs and ``truth.json`` into ``out_dir``."""
    rng = np.random.default_rng(seed)
    out_dir.mkdir(parents=True, exist_ok=True)
    rows = ['file,surface,direction']
    runs_truth = []
    for surface, f_r in COASTDOWN_SURFACES.items():
        for direction, sign in (('north', 1.0), ('south', -1.0)):
            for k in (1, 2):
                t, v, w = coastdown_run(f_r, sign * COASTDOWN_GRADE,
                                        sign * COASTDOWN_WIND_MPS, rng)
                name = f'{surface}_{direction}_{k}.csv'
                n = t.size
                temp = np.round(w['temperature_c'] + 0.05 * rng.standard_normal(n), 2)
                pres = np.round(w['pressure_pa'] + 3.0 * rng.standard_normal(n), 1)
                rh = np.round(w['relative_humidity'] + 0.005 * rng.standard_normal(n), 4)
                lines = ['t_s,speed_mps,temperature_c,pressure_pa,relative_humidity']
                lines += [f'{a:.1f},{b:.2f},{c:.2f},{d:.1f},{e:.4f}'
                          for a, b, c, d, e in zip(t, v, temp, pres, rh)]
                (out_dir / name).write_text('\n'.join(lines) + '\n')
                rows.append(f'{name},{surface},{direction}')
                runs_truth.append({'file': name, 'surface': surface, 'direction': direction,
                                   'grade': sign * COASTDOWN_GRADE,
                                   'headwind_mps': sign * COASTDOWN_WIND_MPS,
                                   'duration_s': float(t[-1]), **w})
    (out_dir / 'RUNS.csv').write_text('\n'.join(rows) + '\n')
    truth = {
        'note': 'SYNTHETIC coastdown runs from the busenergy_ros plant, seed %d' % seed,
        'drag_coefficient': P.DRAG_COEFFICIENT,
        'frontal_area_m2': P.FRONTAL_AREA_M2,
        'mass_kg': COASTDOWN_MASS_KG,
        'rotating_mass_factor': P.ROTATING_MASS_FACTOR,
        'rolling_resistance_coefficient': {s: f for s, f in COASTDOWN_SURFACES.items()},
        'rolling_resistance_mean': float(np.mean(list(COASTDOWN_SURFACES.values()))),
        'rolling_resistance_speed_law': 'f_r(V) = f_r0 * (1 + 0.05 * (V / 30 m/s)^2)',
        'apparent_drag_coefficient_note': (
            'a fit of f_r0 + C_d with constant f_r absorbs the speed-dependent part of f_r into '
            'C_d: C_d_apparent = 0.65 + 0.05 f_r0 m g / (900 * 0.5 rho A)'),
        'driveline': 'neutral: no powertrain loss',
        'runs': runs_truth,
    }
    (out_dir / 'truth.json').write_text(json.dumps(truth, indent=2) + '\n')


def write_dyno(out_dir: Path, seed: int = 777) -> None:
    """Write ``dyno_points.csv`` and ``truth.json`` into ``out_dir``."""
    rng = np.random.default_rng(seed)
    out_dir.mkdir(parents=True, exist_ok=True)
    lines = ['motor_speed_rad_s,motor_torque_nm,p_dc_w,p_wheel_w']
    fractions = (0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6)
    n = 0
    for w in np.arange(20.0, 381.0, 20.0):
        t_lim = float(P.torque_limit_nm(w))
        for sign in (1.0, -1.0):
            for frac in fractions:
                torque = sign * frac * t_lim
                p_wheel = torque * w
                p_dc = p_wheel + float(P.true_loss_w(w, torque))
                sd_dc = 0.005 * abs(p_dc) + 150.0
                sd_wh = 0.005 * abs(p_wheel) + 150.0
                lines.append(f'{w:.1f},{torque:.1f},'
                             f'{p_dc + sd_dc * rng.standard_normal():.1f},'
                             f'{p_wheel + sd_wh * rng.standard_normal():.1f}')
                n += 1
    (out_dir / 'dyno_points.csv').write_text('\n'.join(lines) + '\n')
    eta_drv, eta_brk = P.peak_efficiencies()
    truth = {
        'note': 'SYNTHETIC dynamometer points from the busenergy_ros plant, seed %d' % seed,
        'loss_model': 'P_loss = c0_w + friction*w + iron*w^1.5 + copper*T^2 + cross*w*|T| '
                      '[W], w motor speed [rad/s], T motor torque [N m]',
        'drive': P.LOSS_DRIVE, 'regen': P.LOSS_REGEN,
        'peak_efficiency': {'drive': eta_drv, 'regen': eta_brk},
        'torque_limit': 'min(2500 N m, 250 kW / w)',
        'measured_torque_fraction_max': max(fractions),
        'noise': '0.5 % of |power| + 150 W (1 sigma) on p_dc_w and on p_wheel_w',
        'points': n,
        'declared_loss_map_error': P.LOSS_MAP_ERROR,
    }
    (out_dir / 'truth.json').write_text(json.dumps(truth, indent=2) + '\n')


def dyno_run(seed: int = 778, hold_s: float = 3.0, ramp_s: float = 1.0, rate_hz: float = 10.0
             ) -> dict[str, tuple[FloatArray, FloatArray]]:
    """A SYNTHETIC dyno run as time series: ramp to each setpoint, hold, next setpoint.

    The setpoints are those of :func:`write_dyno`. Per-sample sensor noise: speed 0.2 rad/s,
    torque 5 N m, powers 1 % + 300 W (1 sigma); the averaged holds are then about as precise
    as the CSV points. Returns ``{topic: (t_s, values)}`` for the dyno-bag topics of
    ``fit_loss_map``.
    """
    rng = np.random.default_rng(seed)
    setpoints = [(w, sign * frac * float(P.torque_limit_nm(w)))
                 for w in np.arange(20.0, 381.0, 20.0) for sign in (1.0, -1.0)
                 for frac in (0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6)]
    dt = 1.0 / rate_hz
    w_prev, t_prev = 0.0, 0.0
    ts: list[float] = []
    ws: list[float] = []
    tq: list[float] = []
    now = 0.0
    for w_set, t_set in setpoints:
        n_ramp, n_hold = int(round(ramp_s * rate_hz)), int(round(hold_s * rate_hz))
        for k in range(n_ramp):
            f = (k + 1) / n_ramp
            ts.append(now)
            ws.append(w_prev + (w_set - w_prev) * f)
            tq.append(t_prev + (t_set - t_prev) * f)
            now += dt
        for _ in range(n_hold):
            ts.append(now)
            ws.append(w_set)
            tq.append(t_set)
            now += dt
        w_prev, t_prev = w_set, t_set
    t_arr, w_arr, q_arr = np.array(ts), np.array(ws), np.array(tq)
    p_wheel = w_arr * q_arr
    p_dc = p_wheel + P.true_loss_w(w_arr, q_arr)

    def noisy(x: FloatArray, rel: float, floor: float) -> FloatArray:
        return x + (rel * np.abs(x) + floor) * rng.standard_normal(x.size)
    return {'/motor/speed': (t_arr, w_arr + 0.2 * rng.standard_normal(t_arr.size)),
            '/motor/torque': (t_arr, q_arr + 5.0 * rng.standard_normal(t_arr.size)),
            '/powertrain/dc_power': (t_arr + 0.002, noisy(p_dc, 0.01, 300.0)),
            '/dyno/wheel_power': (t_arr + 0.004, noisy(p_wheel, 0.01, 300.0))}


def write_loss_map(path: Path) -> None:
    """Write the declared loss map (true loss x 1.03) in CONTRACT section 3 format."""
    lines = ['motor_speed_rad_s,motor_torque_nm,loss_w']
    for w in np.linspace(0.0, 420.0, 22):
        for t in np.linspace(-2500.0, 2500.0, 41):
            loss = P.LOSS_MAP_ERROR * float(P.true_loss_w(w, t))
            lines.append(f'{w:.2f},{t:.1f},{loss:.1f}')
    path.write_text('\n'.join(lines) + '\n')
