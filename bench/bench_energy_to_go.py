"""Benchmark: recompute of the energy-to-go table for a synthetic 30 km route with stops.

SYNTHETIC route (no real map data): 30 km, a stop every ~400 m (20-40 s dwell), speed limits
of 8.3 / 13.9 / 16.7 m/s changing every 1.5 km, a gently rolling elevation profile. Model: the
bundled parameters with the bundled loss map when present, else constant efficiencies.

Prints, as its last lines, one JSON object per figure (CONTRACT section 6).
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from busenergy_ros.core.energy_to_go import EnergyToGoPredictor, ProfileSettings  # noqa: E402
from busenergy_ros.core.model import VehicleModel  # noqa: E402
from busenergy_ros.core.params import ParamError, load_params_file, validate_params  # noqa: E402
from busenergy_ros.core.powertrain import LossMapError  # noqa: E402
from busenergy_ros.core.route import Route  # noqa: E402

CONFIG = Path(__file__).resolve().parent.parent / 'config' / 'estimator.yaml'


def synthetic_route(length_m: float = 30_000.0, seed: int = 7) -> Route:
    """A 30 km SYNTHETIC route with stops, limit changes and rolling elevation."""
    rng = np.random.default_rng(seed)
    s = np.arange(0.0, length_m + 1.0, 25.0)
    elevation = 20.0 * np.sin(s / 1800.0) + 6.0 * np.sin(s / 430.0 + 1.0)
    limits = np.array([8.33, 13.9, 16.7])[((s // 1500.0) % 3).astype(int)]
    dwell = np.zeros_like(s)
    stop_idx = np.arange(16, len(s) - 1, 16)  # every 400 m
    dwell[stop_idx] = rng.uniform(20.0, 40.0, len(stop_idx))
    return Route(s, elevation, limits, dwell, source='synthetic-30km')


def load_model() -> VehicleModel:
    try:
        return VehicleModel.from_params(load_params_file(CONFIG))
    except (ParamError, LossMapError, OSError):
        return VehicleModel.from_params(validate_params({
            'vehicle.mass_kg': 15000.0, 'vehicle.frontal_area_m2': 8.2,
            'vehicle.drag_coefficient': 0.7, 'vehicle.rolling_resistance_coefficient': 0.0085,
            'vehicle.wheel_radius_m': 0.48, 'vehicle.gear_ratio': 6.2}))


def main() -> int:
    route = synthetic_route()
    model = load_model()
    pred = EnergyToGoPredictor(route, model, ProfileSettings())
    heavy = model.with_changes(mass_kg=model.mass_kg + 1000.0)
    light = model.with_changes(mass_kg=model.mass_kg - 1000.0)
    times = []
    for _ in range(50):
        t0 = time.perf_counter()
        pred.recompute(model, 1.2, band_models=(light, heavy))
        times.append(time.perf_counter() - t0)
    lookups = 100_000
    positions = np.linspace(0.0, route.length_m, lookups).tolist()
    t0 = time.perf_counter()
    for x in positions:
        pred.energy_to_go_j(x)
    lookup_us = (time.perf_counter() - t0) / lookups * 1e6
    print(f'route {route.length_m / 1000:.0f} km (synthetic), {len(route.stops[0])} stops, '
          f'{len(pred.profile_arrays()["s_m"])} grid points, loss map: '
          f'{"yes" if model.loss_map is not None else "no"}; '
          f'energy to go from the start {pred.total_j / 3.6e6:.1f} kWh')
    print(json.dumps({'name': 'energy_to_go_recompute_30km',
                      'value': round(float(np.median(times)) * 1e3, 3), 'unit': 'ms'}))
    print(json.dumps({'name': 'energy_to_go_lookup', 'value': round(lookup_us, 3),
                      'unit': 'us'}))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
