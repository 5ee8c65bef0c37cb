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
- ``predict_trip_*_cpu_ms``: where that trip's time goes (:func:`trip_breakdown`, CPU ms,
  each part alone): the filter, its banded matrix product, the model on every sample, the
  probe on every second one, the grade lookup;
- ``model_streaming_cost``: ``StreamingEstimator.on_velocity`` per sample, and where that time
  goes (:func:`streaming_breakdown`, CPU time): the speed and acceleration filter alone (the
  two ring writes, the one ``(2, N) @ (N, 3)`` product of the window's dot products, the
  timing check and the division; next to it, alternating, the same filter as it was before,
  two deque appends and four 31-term ``sum(map(mul, ...))``), the model calls (power, and the
  probe on every second sample), the grade lookup, the energy accounting and queueing, the
  rest of ``on_velocity`` (acceptance, segment, position, noise estimate, the result object),
  and ``on_power`` with the settling of the compared intervals, per power sample at 10 Hz; a
  bare Python loop for scale;
- ``model_streaming_with_power_selection_{on,off}_cpu_cost``: ``on_velocity`` and ``on_power``
  per speed sample on a generated trip where the published power's order selection leaves
  order 5 (:func:`selection_cost`), with it on and off, alternating.

Options: ``--streaming-only`` (the streaming figures alone, ~1 min); ``--compare-estimator
PATH``: also ``on_velocity`` of another version of ``core/estimator.py`` (e.g. extracted
with ``git show REV:busenergy_ros/core/estimator.py > /tmp/old_estimator.py``), alternating
with the current one round by round in this process, after checking both give the same
results to 1e-9.
"""
from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import json
import math
import os
import sys
import time
from collections import deque
from collections.abc import Callable
from operator import mul
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

# The process as the tools, the node and fleet's workers run it (busenergy_ros.procenv): one
# BLAS/OpenMP thread (before numpy is imported) and glibc malloc keeping up to 16 MiB. Left
# alone, OpenBLAS starts a thread per core that spins around the filter's small matrix
# products, and every ~0.9 MB temporary of a 3 h trip is mapped and page-faulted in afresh
# unless something larger was freed before (the 2 M-sample arrays above it happened to raise
# glibc's threshold): on 24 Dec 2026, predict_trip alone in a fresh process took 26.4 CPU-ms
# a 3 h trip, 19.0 with one thread, 9.8 with both settings.
from busenergy_ros.procenv import set_thread_env, tune_malloc  # noqa: E402

set_thread_env()
MALLOC_TUNED = tune_malloc()

import numpy as np  # noqa: E402

from busenergy_ros.core.estimator import (MAX_PENDING_INTERVALS, EnergyTotals,  # noqa: E402
                                          FilterSettings, StreamingEstimator, filter_kernels,
                                          filter_vectorized, full_window_sums,
                                          predict_trip, ring_kernel_matrices)
from busenergy_ros.core.model import VehicleModel  # noqa: E402
from busenergy_ros.core.settings import Settings, load_settings  # noqa: E402

N_VECTOR = 2_000_000
N_TRIP = 108_000  # 3 h at 10 Hz
N_STREAM = 100_000
N_NAIVE = 100_000
REPEATS = 5


CPU: dict[str, float] = {}  # best CPU time of the last best_of call per label [s]


def best_of(fn: Callable[[], object], repeats: int = REPEATS, label: str = '') -> float:
    """Best wall time of ``repeats`` calls [s] (the least disturbed by the machine).

    The best CPU time (``time.process_time``) goes to ``CPU[label]``: on a shared machine it
    shows the cost of the code itself, which wall time mixes with the other sessions' load.
    """
    times, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    if label:
        CPU[label] = min(cpu)
    return min(times)


def cpu_per_sample_us(fn: Callable[[], object], n: int, repeats: int = 3) -> float:
    """Best CPU time of ``repeats`` calls of ``fn`` per sample [us]."""
    best = math.inf
    for _ in range(repeats):
        c0 = time.process_time()
        fn()
        best = min(best, time.process_time() - c0)
    return best / n * 1e6


def trip_breakdown(model: VehicleModel, route: Any, settings: FilterSettings,
                   t: np.ndarray, v: np.ndarray, rho: np.ndarray) -> dict[str, float]:
    """Where ``predict_trip``'s time goes: best CPU ms of each part, measured alone.

    ``filter``: ``filter_vectorized`` (window sums, growing windows, noise estimate, timing);
    ``window_sums``: its banded matrix product alone (part of ``filter``); ``model``:
    ``VehicleModel.power_w`` on every sample; ``probe``: ``power_w`` on every second sample
    (the variance correction's probe, gathered as predict_trip does); ``grade``:
    ``Route.grade_at`` at the estimated positions.
    """
    pred = predict_trip(model, t, v, rho, route, settings)
    v_in = np.maximum(v[pred.accepted], 0.0)
    t_in = pred.t_s
    every = np.arange(0, len(t_in), 2)
    rows = np.stack((v_in, t_in - t_in[0]))
    order = settings.polynomial_order
    parts = {
        'filter': lambda: filter_vectorized(t_in, v_in, pred.restarted, settings),
        'window_sums': lambda: full_window_sums(rows, settings.filter_window_samples, order),
        'model': lambda: model.power_w(pred.speed_mps, pred.accel_mps2, pred.grade,
                                       pred.rho_kg_m3),
        'probe': lambda: model.power_w(pred.speed_mps.take(every),
                                       pred.accel_mps2.take(every), pred.grade.take(every),
                                       pred.rho_kg_m3.take(every)),
        'grade': lambda: route.grade_at(pred.position_m),
    }
    out = {}
    for name, fn in parts.items():
        best = math.inf
        for _ in range(REPEATS):
            c0 = time.process_time()
            fn()
            best = min(best, time.process_time() - c0)
        out[name] = best * 1e3
    return out


def streaming_breakdown(params: Settings, t: list[float], speed: list[float]
                        ) -> dict[str, float]:
    """Where ``on_velocity``'s time goes: CPU us per sample of each part, measured alone.

    ``filter``: the speed and acceleration from a full window as ``on_velocity`` computes
    them (ring writes, one product with the estimator's own kernel matrices, timing check,
    division, clamp); ``filter_four_sums``: the same from two deques and four 31-term
    ``sum(map(mul, ...))`` (the filter before the ring), the two alternating three times;
    ``model``: ``power_probe_scalar`` on every second sample and
    ``power_scalar`` on the others, at the stream's own filtered speed, acceleration and grade;
    ``grade``: ``Route.grade_scalar``; ``accounting``: a replica of ``on_velocity``'s energy
    lines (the split, the correction on every second sample, the totals, the queue of compared
    intervals); ``rest``: ``on_velocity`` minus those four (acceptance, segment, position, noise
    estimate, sigma_a, the result object);
    ``power_and_settle``: ``on_power`` after every speed sample (with the settling of the
    compared interval it triggers) minus ``on_velocity`` alone; ``bare_loop``: one iteration
    of ``x += i * 0.5``, for the machine's scale.
    """
    n = len(t)
    est = StreamingEstimator.from_settings(params)
    results = [est.on_velocity(ti, vi) for ti, vi in zip(t, speed, strict=True)]
    v_hat = [r.speed_mps for r in results if r is not None]
    a_hat = [r.accel_mps2 for r in results if r is not None]
    pos = [r.position_m for r in results if r is not None]
    t_model = [r.t_model_s for r in results if r is not None]
    power = [r.predicted_power_w for r in results if r is not None]
    grade = [r.grade for r in results if r is not None]
    assert len(v_hat) == n, 'the breakdown stream must be all accepted'
    model, route = est.model, est.route
    assert route is not None
    window = est.settings.filter_window_samples
    kern = filter_kernels(window, est.settings.polynomial_order)[-1]
    h, g = kern.value, kern.slope
    t0 = t[0]

    def stream() -> None:
        e = StreamingEstimator.from_settings(params)
        on_velocity = e.on_velocity
        for ti, vi in zip(t, speed, strict=True):
            on_velocity(ti, vi)

    def stream_power() -> None:
        e = StreamingEstimator.from_settings(params)
        on_velocity, on_power = e.on_velocity, e.on_power
        for ti, vi in zip(t, speed, strict=True):
            on_velocity(ti, vi)
            on_power(ti + 0.05, 30e3)

    mats = ring_kernel_matrices(window, est.settings.polynomial_order)

    last = window - 1

    def filt() -> None:
        # The estimator's filter on full windows as on_velocity runs it: two ring writes, one
        # (2, N) @ (N, 3) product, the timing check, the acceleration, the speed clamp.
        ring = np.array([[ti - t0 for ti in t[:window]], speed[:window]])  # the first window
        for c, (ti, vi) in enumerate(zip(t[window:], speed[window:], strict=True), window):
            slot = c % window
            ring[0, slot] = ti - t0
            ring[1, slot] = vi
            (_x, step_s, span_s), (v_hat, slope_v, _) = ring.dot(mats[window + slot]).tolist()
            mean_step_s = span_s / last
            if step_s < 0.5 * mean_step_s:
                step_s = mean_step_s
            _a = slope_v / step_s
            if v_hat < 0.0:
                v_hat = 0.0

    def filt_four_sums() -> None:
        # The same filter before the ring (up to b187937): two deque appends and four
        # sum(map(mul, ...)), then the same timing check, acceleration and clamp.
        xs = deque([ti - t0 for ti in t[:window]], maxlen=window)
        vs = deque(speed[:window], maxlen=window)
        for ti, vi in zip(t[window:], speed[window:], strict=True):
            xs.append(ti - t0)
            vs.append(vi)
            v_hat = sum(map(mul, h, vs))
            _x = sum(map(mul, h, xs))
            step_s = sum(map(mul, g, xs))
            mean_step_s = (xs[-1] - xs[0]) / last
            if step_s < 0.5 * mean_step_s:
                step_s = mean_step_s
            _a = sum(map(mul, g, vs)) / step_s
            if v_hat < 0.0:
                v_hat = 0.0

    def model_calls() -> None:
        probe, plain = model.power_probe_scalar, model.power_scalar
        for i in range(0, n - 1, 2):
            probe(v_hat[i], a_hat[i], 0.03, grade[i], 1.22)
            plain(v_hat[i + 1], a_hat[i + 1], grade[i + 1], 1.22)

    def accounting() -> None:
        pred = EnergyTotals()
        pending: deque[tuple[float, float, float, float]] = deque()
        t_prev = t_model[0]
        for i in range(1, n):
            p, tm = power[i], t_model[i]
            held = tm - t_prev
            if held < 0.0:
                held = 0.0
            pos_w = p if p > 0.0 else 0.0
            neg_w = -p if p < 0.0 else 0.0
            if i & 1 == 0:
                probe = 0.9 * p
                pos_w = 3.0 * pos_w - 2.0 * (probe if probe > 0.0 else 0.0)
                neg_w = 3.0 * neg_w - 2.0 * (-probe if probe < 0.0 else 0.0)
            d0, r0 = pred.discharged_j, pred.regenerated_j
            d_new = d0 + pos_w * held
            r_new = r0 + neg_w * held
            pred.discharged_j = d_new
            pred.regenerated_j = r_new
            if held > 0.0:
                pending.append((t_prev, tm, d_new - d0, r_new - r0))
                if len(pending) > MAX_PENDING_INTERVALS:
                    pending.popleft()
            t_prev = tm

    def grades() -> None:
        grade_scalar = route.grade_scalar
        for s in pos:
            grade_scalar(s)

    def bare() -> None:
        x = 0.0
        for i in range(n):
            x += i * 0.5

    # The ring filter and the four-sum filter alternate, round by round, in this process.
    filter_new, filter_old = math.inf, math.inf
    for _ in range(3):
        filter_new = min(filter_new, cpu_per_sample_us(filt, n - window, 1))
        filter_old = min(filter_old, cpu_per_sample_us(filt_four_sums, n - window, 1))
    out = {'on_velocity': cpu_per_sample_us(stream, n),
           'filter': filter_new,
           'filter_four_sums': filter_old,
           'model': cpu_per_sample_us(model_calls, n),
           'grade': cpu_per_sample_us(grades, n),
           'accounting': cpu_per_sample_us(accounting, n),
           'bare_loop': cpu_per_sample_us(bare, n)}
    out['rest'] = (out['on_velocity'] - out['filter'] - out['model'] - out['grade']
                   - out['accounting'])
    out['power_and_settle'] = cpu_per_sample_us(stream_power, n) - out['on_velocity']
    return out


def load_estimator_class(path: Path) -> type[StreamingEstimator]:
    """``StreamingEstimator`` of another version of ``core/estimator.py`` (e.g. an older
    checkout's), loaded as a separate module on top of this checkout's other modules."""
    spec = importlib.util.spec_from_file_location('compared_estimator', path)
    if spec is None or spec.loader is None:
        raise SystemExit(f'--compare-estimator: cannot load {path}')
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # (dataclasses look their module up there)
    spec.loader.exec_module(module)
    cls: type[StreamingEstimator] = module.StreamingEstimator
    return cls


def compare_streaming(params: Settings, t: list[float], speed: list[float], path: Path,
                      rounds: int = 5) -> dict[str, float]:
    """``on_velocity`` of this estimator and of the one in ``path``, alternating in one process.

    Each round times one 100 000-sample stream of each (CPU time); the figures are the best
    round of each and the median of the per-round ratios. Both must give the same results (to
    1e-9 relative or 1e-6 in SI units, for a power near zero: the filter's order of summation
    may differ).
    """
    other = load_estimator_class(path)
    classes = {'current': StreamingEstimator, 'compared': other}

    def run(cls: type[StreamingEstimator]) -> list[Any]:
        e = cls.from_settings(params)
        on_velocity = e.on_velocity
        return [on_velocity(ti, vi) for ti, vi in zip(t, speed, strict=True)]

    a, b = run(StreamingEstimator), run(other)
    for ra, rb in zip(a, b, strict=True):
        for x, y in zip(dataclasses.astuple(ra), dataclasses.astuple(rb), strict=True):
            assert x == y or abs(x - y) <= max(1e-9 * max(abs(x), abs(y)), 1e-6), (ra, rb)
    best = dict.fromkeys(classes, math.inf)
    ratios = []
    for _ in range(rounds):
        cur = {}
        for name, cls in classes.items():
            c0 = time.process_time()
            run(cls)
            cur[name] = (time.process_time() - c0) / len(t) * 1e6
            best[name] = min(best[name], cur[name])
        ratios.append(cur['current'] / cur['compared'])
    ratios.sort()
    return {**best, 'ratio_median': ratios[len(ratios) // 2]}


def selection_cost(params: Settings) -> dict[str, float]:
    """CPU us per speed sample of ``on_velocity`` plus ``on_power``, merged by time, with the
    published power's order selection (``estimator.power_order_selection``) on and off,
    alternating (best of 3 rounds each), on a SYNTHETIC generated city trip at sigma 0.05 m/s,
    where the selection leaves order 5 (``order_on``: the order at the end)."""
    from busenergy_ros.synth.driver import generate_trip
    from busenergy_ros.synth.plant import PlantConfig
    from busenergy_ros.synth.route_gen import make_route
    trip, _ = generate_trip(make_route('city'), PlantConfig.baseline(speed_noise_mps=0.05),
                            seed=501)
    events = sorted([(t, 0, v) for t, v in zip(trip.velocity_t_s.tolist(),
                                               trip.velocity_mps.tolist(), strict=True)]
                    + [(t, 1, p) for t, p in zip(trip.power_t_s.tolist(),
                                                 trip.power_w.tolist(), strict=True)])
    n = len(trip.velocity_t_s)
    out: dict[str, float] = {'on': math.inf, 'off': math.inf}
    for _ in range(3):
        for key in ('off', 'on'):
            settings = dataclasses.replace(
                params, estimator=dataclasses.replace(params.estimator,
                                                      power_order_selection=key == 'on'))
            est = StreamingEstimator.from_settings(settings)
            on_velocity, on_power = est.on_velocity, est.on_power
            c0 = time.process_time()
            for t, kind, x in events:
                if kind:
                    on_power(t, x)
                else:
                    on_velocity(t, x)
            out[key] = min(out[key], (time.process_time() - c0) / n * 1e6)
            if key == 'on':
                out['order_on'] = float(est.power_order)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--compare-estimator', type=Path, metavar='ESTIMATOR_PY',
                        help='also time on_velocity of this estimator.py (e.g. an older '
                             'checkout\'s busenergy_ros/core/estimator.py), alternating with '
                             'the current one in this process')
    parser.add_argument('--streaming-only', action='store_true',
                        help='only the streaming figures (no vectorised or whole-trip ones)')
    args = parser.parse_args()
    params = load_settings(ROOT / 'config' / 'estimator.yaml')
    model = VehicleModel.from_settings(params)
    assert model.loss_map is not None, 'benchmark needs the bundled loss map'
    route = params.route.route
    assert route is not None, 'benchmark needs the bundled route'
    rng = np.random.default_rng(0)
    v = rng.uniform(0.0, 20.0, N_VECTOR)
    a = rng.normal(0.0, 0.8, N_VECTOR)
    g = route.grade_at(rng.uniform(0.0, route.length_m, N_VECTOR))
    rho = np.full(N_VECTOR, 1.22)
    if not args.streaming_only:
        model.power_w(v[:1000], a[:1000], g[:1000], rho[:1000])
        vec_s = best_of(lambda: model.power_w(v, a, g, rho), label='vector')
        vector_throughput = N_VECTOR / vec_s

    t = (np.arange(N_STREAM) * 0.1 + rng.uniform(-0.002, 0.002, N_STREAM)).tolist()
    speed = np.clip(8 + 7 * np.sin(np.arange(N_STREAM) / 200.0)
                    + rng.normal(0, 0.03, N_STREAM), 0, None).tolist()

    def stream() -> None:
        est = StreamingEstimator.from_settings(params)
        on_velocity = est.on_velocity
        for ti, vi in zip(t, speed, strict=True):
            on_velocity(ti, vi)

    load_stream = os.getloadavg()
    stream_us = best_of(stream, 3, 'stream') / N_STREAM * 1e6
    parts = streaming_breakdown(params, t, speed)
    compared = (compare_streaming(params, t, speed, args.compare_estimator)
                if args.compare_estimator else None)
    selection = selection_cost(params)
    load_stream_end = os.getloadavg()
    stream_lines = [
        f'# streaming figures: load average {load_stream[0]:.2f} before, '
        f'{load_stream_end[0]:.2f} after',
        f'streaming    {stream_us:8.2f} us/sample      (target <= 5; filter + model + '
        f'energy accounting; CPU {CPU["stream"] / N_STREAM * 1e6:.2f})',
        f'  where on_velocity\'s time goes (CPU us/sample, each part measured alone): '
        f'filter (ring writes + one (2, N) @ (N, 3) product + the acceleration) '
        f'{parts["filter"]:.2f} (the four sum(map(mul)) of before, alternating: '
        f'{parts["filter_four_sums"]:.2f}), model calls {parts["model"]:.2f}, grade '
        f'{parts["grade"]:.2f}, energy accounting {parts["accounting"]:.2f}, the rest '
        f'{parts["rest"]:.2f} (of {parts["on_velocity"]:.2f}); on_power + settle '
        f'{parts["power_and_settle"]:.2f} per power sample; a bare loop iteration '
        f'{parts["bare_loop"] * 1e3:.0f} ns',
        f'  on_velocity + on_power per speed sample (SYNTHETIC city trip, speed noise 0.05 m/s, '
        f'alternating): power order selection on {selection["on"]:.2f} (order '
        f'{selection["order_on"]:.0f} at the end), off {selection["off"]:.2f} CPU us']
    stream_figures = [
        ('model_streaming_cost', stream_us, 'us/sample'),
        ('model_streaming_cpu_cost', CPU['stream'] / N_STREAM * 1e6, 'CPU us/sample'),
        ('model_streaming_filter_cpu_cost', parts['filter'], 'CPU us/sample'),
        ('model_streaming_filter_four_sums_cpu_cost', parts['filter_four_sums'],
         'CPU us/sample'),
        ('model_streaming_model_call_cpu_cost', parts['model'], 'CPU us/sample'),
        ('model_streaming_grade_cpu_cost', parts['grade'], 'CPU us/sample'),
        ('model_streaming_accounting_cpu_cost', parts['accounting'], 'CPU us/sample'),
        ('model_streaming_rest_cpu_cost', parts['rest'], 'CPU us/sample'),
        ('model_streaming_power_and_settle_cpu_cost', parts['power_and_settle'],
         'CPU us/sample'),
        ('bare_python_loop_iteration_cpu_cost', parts['bare_loop'] * 1e3, 'CPU ns'),
        ('model_streaming_with_power_selection_on_cpu_cost', selection['on'],
         'CPU us/sample'),
        ('model_streaming_with_power_selection_off_cpu_cost', selection['off'],
         'CPU us/sample')]
    if compared is not None:
        stream_lines.append(
            f'  on_velocity alternating with {args.compare_estimator} (best of 5 rounds, CPU '
            f'us/sample): current {compared["current"]:.2f}, compared '
            f'{compared["compared"]:.2f}, median ratio {compared["ratio_median"]:.3f}')
        stream_figures += [
            ('model_streaming_compared_current_cpu_cost', compared['current'],
             'CPU us/sample'),
            ('model_streaming_compared_other_cpu_cost', compared['compared'],
             'CPU us/sample'),
            ('model_streaming_compared_ratio', compared['ratio_median'], '-')]
    if args.streaming_only:
        print('\n'.join(stream_lines))
        for name, value, unit in (*stream_figures,
                                  ('load_average_1min', load_stream_end[0], '-')):
            print(json.dumps({'name': name, 'value': float(f'{value:.4g}'), 'unit': unit}))
        return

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
    settings = FilterSettings.from_settings(params.estimator)
    kern = filter_kernels(settings.filter_window_samples, settings.polynomial_order)[-1]
    h, g = np.asarray(kern.value)[::-1], np.asarray(kern.slope)[::-1]

    lm = model.loss_map
    m_kg, g_acc = model.mass_kg, model.gravity_mps2
    ratio = model.gear_ratio / model.wheel_radius_m
    grid = route.grade_grid
    map_w, map_t, map_l = lm.speeds_rad_s, lm.torques_nm, lm.loss_w
    dw, dtq = map_w[1] - map_w[0], map_t[1] - map_t[0]

    def plain_power(v: np.ndarray, a: np.ndarray, grade: np.ndarray) -> np.ndarray:
        # The declared physics written out plainly: road load, motor operating point, torque
        # limit, bilinear loss map (regular grid), regeneration limits, aux, regen cap.
        cos_a = 1.0 / np.sqrt(1.0 + grade * grade)
        force = (model.rotating_mass_factor * m_kg * a
                 + model.rolling_resistance_coefficient * m_kg * g_acc * cos_a
                 + 0.5 * model.drag_coefficient * model.frontal_area_m2 * 1.22 * v * v
                 + m_kg * g_acc * grade * cos_a)
        omega = v * ratio
        torque = np.maximum(force / ratio, -np.minimum(model.max_motor_torque_nm,
                                                       model.max_motor_power_w
                                                       / np.maximum(omega, 1e-9)))
        w = np.clip(omega, map_w[0], map_w[-1])
        t = np.clip(torque, map_t[0], map_t[-1])
        i = np.minimum(((w - map_w[0]) / dw).astype(int), len(map_w) - 2)
        j = np.minimum(((t - map_t[0]) / dtq).astype(int), len(map_t) - 2)
        fx = (w - map_w[i]) / dw
        fy = (t - map_t[j]) / dtq
        loss = ((map_l[i, j] * (1 - fx) + map_l[i + 1, j] * fx) * (1 - fy)
                + (map_l[i, j + 1] * (1 - fx) + map_l[i + 1, j + 1] * fx) * fy)
        p_pt = torque * omega + loss
        # (braking as driving, eq. 7: a braking whose losses exceed the wheel power draws them)
        regen = np.where(v < model.regen_min_speed_mps, 0.0, p_pt)
        p = np.where(force > 0.0, p_pt, regen)
        p = np.where(v < 0.05, 0.0, p) + model.aux_power_w
        return np.maximum(p, -model.max_regen_power_w)

    def plain() -> float:
        # A plain numpy script of the same estimator (one segment, full windows only): the
        # filter by np.convolve, position, grade, the model and the variance-corrected energy.
        lag = (len(h) - 1) // 2
        vh = np.maximum(np.convolve(v_trip, h, 'valid'), 0.0)
        ah = np.convolve(v_trip, g, 'valid') / np.convolve(t_trip, g, 'valid')
        tm = np.convolve(t_trip, h, 'valid')
        dist = np.cumsum(np.concatenate(([0.0], 0.5 * (v_trip[1:] + v_trip[:-1])
                                         * np.diff(t_trip))))
        pos = dist[2 * lag:] + (tm - t_trip[2 * lag:]) * vh
        x = pos / 5.0  # the route's grade on its 5 m grid; flat beyond the route
        grade = np.where(x < len(grid) - 1, np.interp(x, np.arange(len(grid)), grid), 0.0)
        p = plain_power(vh, ah, grade)
        sig = 0.03 * kern.slope_norm / 0.1
        every = slice(0, None, 2)
        # The probe at a_hat + sigma_a and a_hat - sigma_a on alternate corrected samples.
        sign = np.where((np.arange(0, len(vh), 2) + 2 * lag) & 2, -sig, sig)
        probe = plain_power(vh[every], ah[every] + sign, grade[every])
        pos_w, neg_w = np.maximum(p, 0.0), np.maximum(-p, 0.0)
        pos_w[every] = 3.0 * pos_w[every] - 2.0 * np.maximum(probe, 0.0)
        neg_w[every] = 3.0 * neg_w[every] - 2.0 * np.maximum(-probe, 0.0)
        held = np.diff(tm, prepend=tm[0])
        return float(np.sum(pos_w * held) - np.sum(neg_w * held))

    def whole() -> None:
        predict_trip(model, t_trip, v_trip, rho_trip, route, settings)

    whole()
    load0 = os.getloadavg()
    trip_s = best_of(whole, label='trip')
    plain_s = best_of(plain, label='plain')
    # The yardstick computes the same physics: its net energy is predict_trip's.
    net_trip = predict_trip(model, t_trip, v_trip, rho_trip, route, settings).predicted.net_j
    net_plain = plain()
    assert abs(net_plain - net_trip) < 1e-3 * abs(net_trip), (net_plain, net_trip)
    trip_throughput = N_TRIP / trip_s
    plain_throughput = N_TRIP / plain_s
    parts = trip_breakdown(model, route, settings, t_trip, v_trip, rho_trip)
    load1 = os.getloadavg()
    cores = (f'{len(os.sched_getaffinity(0))} cores available, BLAS threads '
             f'{os.environ.get("OPENBLAS_NUM_THREADS")}, malloc keeps 16 MiB '
             f'{all(MALLOC_TUNED.values()) or "(set by the environment)"}')
    print(f'# model core benchmark ({cores}; loss map {model.loss_map.loss_w.shape}, '
          f'route {route.length_m / 1e3:.1f} km); load average {load0[0]:.1f} before the trip '
          f'figures, {load1[0]:.1f} after: wall figures are best of {REPEATS}, CPU figures '
          '(process time) are less disturbed by other processes')
    print(f'vectorised   {vector_throughput / 1e6:8.1f} M samples/s  (target >= 10)')
    print('\n'.join(stream_lines))
    print(f'naive loop   {naive_throughput / 1e6:8.3f} M samples/s  (x'
          f'{vector_throughput / naive_throughput:.0f} slower than vectorised)')
    print(f'predict_trip {trip_throughput / 1e6:8.1f} M samples/s  (3 h 10 Hz trip with the '
          f'loss map; target >= 10; CPU {N_TRIP / CPU["trip"] / 1e6:.1f})')
    print(f'plain numpy  {plain_throughput / 1e6:8.1f} M samples/s  (the same physics written '
          f'plainly; predict_trip takes x{trip_s / plain_s:.2f} its time, target <= 3; CPU '
          f'{N_TRIP / CPU["plain"] / 1e6:.1f}, x{CPU["trip"] / CPU["plain"]:.2f})')
    trip_ms = CPU['trip'] * 1e3
    rest_ms = trip_ms - sum(parts[k] for k in ('filter', 'model', 'probe', 'grade'))
    print(f'  where predict_trip\'s {trip_ms:.1f} CPU-ms go (each part alone): filter '
          f'{parts["filter"]:.1f} (its banded product {parts["window_sums"]:.1f}), model '
          f'{parts["model"]:.1f}, probe on every second sample {parts["probe"]:.1f}, grade '
          f'{parts["grade"]:.1f}, the rest {rest_ms:.1f}')
    trip_figures = [(f'predict_trip_{k}_cpu_ms', ms, 'CPU ms') for k, ms in parts.items()]
    for name, value, unit in (('model_vectorized_throughput', vector_throughput, 'samples/s'),
                              ('predict_trip_throughput', trip_throughput, 'samples/s'),
                              ('predict_trip_cpu_throughput', N_TRIP / CPU['trip'],
                               'samples/CPU s'),
                              ('plain_numpy_trip_throughput', plain_throughput, 'samples/s'),
                              ('predict_trip_time_ratio_to_plain_numpy', trip_s / plain_s, '-'),
                              *trip_figures,
                              *stream_figures,
                              ('model_naive_loop_throughput', naive_throughput, 'samples/s'),
                              ('load_average_1min', load1[0], '-')):
        print(json.dumps({'name': name, 'value': float(f'{value:.4g}'), 'unit': unit}))


if __name__ == '__main__':
    main()
