"""Model-core benchmark: vectorised throughput, streaming cost and a naive loop, side by side.

Run: ``python bench/bench_model.py``. Prints a table, then (CONTRACT section 6) one JSON object
per figure as the last lines. Uses the bundled parameters, loss map and route.
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from busenergy_ros.core.estimator import StreamingEstimator  # noqa: E402
from busenergy_ros.core.model import VehicleModel  # noqa: E402
from busenergy_ros.core.params import load_params_file  # noqa: E402
from busenergy_ros.core.route import Route  # noqa: E402

N_VECTOR = 2_000_000
N_STREAM = 100_000
N_NAIVE = 100_000
REPEATS = 5


def best_of(fn, repeats: int = REPEATS) -> float:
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
        for ti, vi in zip(t, speed):
            on_velocity(ti, vi)

    stream_us = best_of(stream, 3) / N_STREAM * 1e6

    v_n, a_n, g_n = v[:N_NAIVE], a[:N_NAIVE], g[:N_NAIVE]

    def naive() -> None:
        # The yardstick: a plain per-sample Python loop over numpy arrays.
        out = np.empty(N_NAIVE)
        for i in range(N_NAIVE):
            out[i] = model.power_scalar(v_n[i], a_n[i], g_n[i], 1.22)

    naive_throughput = N_NAIVE / best_of(naive, 3)
    cores = f'{len(__import__("os").sched_getaffinity(0))} cores available, numpy single thread'
    print(f'# model core benchmark ({cores}; loss map {model.loss_map.loss_w.shape}, '
          f'route {route.length_m / 1e3:.1f} km)')
    print(f'vectorised   {vector_throughput / 1e6:8.1f} M samples/s  (target >= 10)')
    print(f'streaming    {stream_us:8.2f} us/sample      (target <= 10; filter + model + '
          'energy accounting)')
    print(f'naive loop   {naive_throughput / 1e6:8.3f} M samples/s  (x'
          f'{vector_throughput / naive_throughput:.0f} slower than vectorised)')
    for name, value, unit in (('model_vectorized_throughput', vector_throughput, 'samples/s'),
                              ('model_streaming_cost', stream_us, 'us/sample'),
                              ('model_naive_loop_throughput', naive_throughput, 'samples/s')):
        print(json.dumps({'name': name, 'value': float(f'{value:.4g}'), 'unit': unit}))


if __name__ == '__main__':
    main()
