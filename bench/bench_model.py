"""Model-core benchmark: vectorised throughput, streaming cost and a naive loop, side by side.

Run: ``python bench/bench_model.py``. Prints a table, then (CONTRACT section 6) one JSON object
per figure as the last lines. Uses the bundled parameters, loss map and route.

- ``model_vectorized_throughput``: ``VehicleModel.power_w`` alone (2 M samples);
- ``predict_trip_throughput``: the whole-trip twin of the streaming estimator (acceptance,
  filter, noise estimate, position, grade, model, variance-corrected energy split) on a 3 h
  10 Hz trip; next to it ``plain_numpy_trip_throughput``, a plain numpy script of the same
  physics (the same kernels by ``np.convolve``, the model twice on every other sample, energy
  sums) measured in the same run: the target is ``predict_trip`` >= 10 M samples/s and at most
  3x the plain script's time;
- ``model_streaming_cost``: ``StreamingEstimator.on_velocity`` per sample.
"""
from __future__ import annotations

import json
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from busenergy_ros.core.estimator import (FilterSettings, StreamingEstimator,  # noqa: E402
                                          filter_kernels, predict_trip)
from busenergy_ros.core.model import VehicleModel  # noqa: E402
from busenergy_ros.core.params import load_params_file  # noqa: E402
from busenergy_ros.core.route import Route  # noqa: E402

N_VECTOR = 2_000_000
N_TRIP = 108_000  # 3 h at 10 Hz
N_STREAM = 100_000
N_NAIVE = 100_000
REPEATS = 5


def best_of(fn: Callable[[], object], repeats: int = REPEATS) -> float:
    """Best wall time of ``repeats`` calls [s] (the least disturbed by the machine)."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main() -> None:
    params = load_params_file(ROOT / 'config' / 'estimator.yaml')
    model = VehicleModel.from_params(params)
    assert model.loss_map is not None, 'benchmark needs the bundled loss map'
    route = Route.from_csv(params.resolve('route_file'))
    rng = np.random.default_rng(0)
    v = rng.uniform(0.0, 20.0, N_VECTOR)
    a = rng.normal(0.0, 0.8, N_VECTOR)
    g = route.grade_at(rng.uniform(0.0, route.length_m, N_VECTOR))
    rho = np.full(N_VECTOR, 1.22)
    model.power_w(v[:1000], a[:1000], g[:1000], rho[:1000])
    vec_s = best_of(lambda: model.power_w(v, a, g, rho))
    vector_throughput = N_VECTOR / vec_s

    t = (np.arange(N_STREAM) * 0.1 + rng.uniform(-0.002, 0.002, N_STREAM)).tolist()
    speed = np.clip(8 + 7 * np.sin(np.arange(N_STREAM) / 200.0)
                    + rng.normal(0, 0.03, N_STREAM), 0, None).tolist()

    def stream() -> None:
        est = StreamingEstimator.from_params(params, route=route)
        on_velocity = est.on_velocity
        for ti, vi in zip(t, speed, strict=True):
            on_velocity(ti, vi)

    stream_us = best_of(stream, 3) / N_STREAM * 1e6

    v_n, a_n, g_n = v[:N_NAIVE], a[:N_NAIVE], g[:N_NAIVE]

    def naive() -> None:
        # The yardstick: a plain per-sample Python loop over numpy arrays.
        out = np.empty(N_NAIVE)
        for i in range(N_NAIVE):
            out[i] = model.power_scalar(v_n[i], a_n[i], g_n[i], 1.22)

    naive_throughput = N_NAIVE / best_of(naive, 3)

    # Whole trip: predict_trip against a plain numpy script of the same physics.
    t_trip = np.arange(N_TRIP) * 0.1 + rng.uniform(-0.002, 0.002, N_TRIP)
    v_trip = np.clip(8 + 7 * np.sin(t_trip / 40.0) + 3 * np.sin(t_trip / 7.0), 0, None)
    v_trip = np.round((v_trip + rng.normal(0, 0.03, N_TRIP)) / 0.01) * 0.01
    v_trip = np.maximum(v_trip, 0.0)
    rho_trip = np.full(N_TRIP, 1.22)
    settings = FilterSettings.from_params(params)
    kern = filter_kernels(settings.filter_window_samples, settings.polynomial_order)[-1]
    h, g = np.asarray(kern.value)[::-1], np.asarray(kern.slope)[::-1]

    def plain() -> float:
        lag = (len(h) - 1) // 2
        vh = np.maximum(np.convolve(v_trip, h, 'valid'), 0.0)
        ah = np.convolve(v_trip, g, 'valid') / np.convolve(t_trip, g, 'valid')
        tm = np.convolve(t_trip, h, 'valid')
        dist = np.cumsum(np.concatenate(([0.0], 0.5 * (v_trip[1:] + v_trip[:-1])
                                         * np.diff(t_trip))))
        pos = dist[lag:len(dist) - lag] + (tm - t_trip[2 * lag:]) * vh
        grade = route.grade_at(pos)
        p = model.power_w(vh, ah, grade, 1.22)
        sig = 0.03 * kern.slope_norm / 0.1
        every = slice(0, None, 2)
        probe = model.power_w(vh[every], ah[every] + sig, grade[every], 1.22)
        pos_w, neg_w = np.maximum(p, 0.0), np.maximum(-p, 0.0)
        pos_w[every] = 3.0 * pos_w[every] - 2.0 * np.maximum(probe, 0.0)
        neg_w[every] = 3.0 * neg_w[every] - 2.0 * np.maximum(-probe, 0.0)
        held = np.diff(tm, prepend=tm[0])
        return float(np.sum(pos_w * held) - np.sum(neg_w * held))

    def whole() -> None:
        predict_trip(model, t_trip, v_trip, rho_trip, route, settings)

    whole()
    trip_s = best_of(whole)
    plain_s = best_of(plain)
    trip_throughput = N_TRIP / trip_s
    plain_throughput = N_TRIP / plain_s
    cores = f'{len(__import__("os").sched_getaffinity(0))} cores available, numpy single thread'
    print(f'# model core benchmark ({cores}; loss map {model.loss_map.loss_w.shape}, '
          f'route {route.length_m / 1e3:.1f} km)')
    print(f'vectorised   {vector_throughput / 1e6:8.1f} M samples/s  (target >= 10)')
    print(f'streaming    {stream_us:8.2f} us/sample      (target <= 5; filter + model + '
          'energy accounting)')
    print(f'naive loop   {naive_throughput / 1e6:8.3f} M samples/s  (x'
          f'{vector_throughput / naive_throughput:.0f} slower than vectorised)')
    print(f'predict_trip {trip_throughput / 1e6:8.1f} M samples/s  (3 h 10 Hz trip with the '
          f'loss map; target >= 10)')
    print(f'plain numpy  {plain_throughput / 1e6:8.1f} M samples/s  (same physics; '
          f'predict_trip takes x{trip_s / plain_s:.2f} its time, target <= 3)')
    for name, value, unit in (('model_vectorized_throughput', vector_throughput, 'samples/s'),
                              ('predict_trip_throughput', trip_throughput, 'samples/s'),
                              ('plain_numpy_trip_throughput', plain_throughput, 'samples/s'),
                              ('predict_trip_time_ratio_to_plain_numpy', trip_s / plain_s, '-'),
                              ('model_streaming_cost', stream_us, 'us/sample'),
                              ('model_naive_loop_throughput', naive_throughput, 'samples/s')):
        print(json.dumps({'name': name, 'value': float(f'{value:.4g}'), 'unit': unit}))


if __name__ == '__main__':
    main()
