"""Fleet benchmark: per-trip cost per worker, 1 -> 2 worker speed-up, worker memory over 1000 rows.

Manifests repeat the two bundled SYNTHETIC 36-minute trips (``bags/reference_trip``,
``bags/second_trip``) with ``config/estimator.yaml``; every row is a full ``fleet`` job (bag
decoding, replay, the report written atomically). Clusters are ``fleet``'s own LocalClusters of
single-threaded worker processes, started before the clock starts (start-up excluded) and warmed
with one row per worker.

- ``fleet_per_trip_cost``: wall time of ``--rows-speed`` rows on 1 worker / rows [s per trip]
  (target <= 0.25 s for a 36-minute trip);
- ``fleet_speedup_1_to_2_workers``: the same rows on 2 workers (target >= 1.7x on 2 cores);
- ``fleet_worker_rss_growth``: 2 workers, ``--rows-memory`` rows (default 1,000); each worker's
  resident memory sampled at every 10 % of the rows; the largest rise of any worker from the
  first sample (10 %) to the last [MB] (target: flat, i.e. a few MB at most);
- ``fleet_worker_rss_peak``: the largest worker RSS seen [MB].

The machine is shared while it runs: the script prints the load average before and after.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from busenergy_ros.tools import fleet  # noqa: E402

TRIPS = ('bags/reference_trip', 'bags/second_trip')


def _manifest(folder: Path, rows: int) -> Path:
    path = folder / f'manifest_{rows}.csv'
    lines = ['bag,params,vehicle_id']
    for k in range(rows):
        lines.append(f'{ROOT / TRIPS[k % 2]},{ROOT / "config" / "estimator.yaml"},bus_{k % 7}')
    path.write_text('\n'.join(lines) + '\n')
    return path


def _rss_mb() -> float:
    import psutil
    return float(psutil.Process().memory_info().rss) / 1e6


def _timed_run(folder: Path, rows: int, workers: int) -> tuple[float, Any]:
    manifest = _manifest(folder, rows)
    with fleet.dask_client(None, workers, 60.0) as client:
        fleet.run_fleet(_manifest(folder, workers), folder / f'warm_{workers}', html=False,
                        client=client)
        t0 = time.perf_counter()
        run = fleet.run_fleet(manifest, folder / f'out_{rows}_{workers}', html=False,
                              client=client)
        wall = time.perf_counter() - t0
    bad = [r['status'] for r in run.rows if r['status'] != 'ok']
    if bad:
        raise SystemExit(f'bench_fleet: {len(bad)} row(s) failed: {bad[0]}')
    return wall, run


def _memory_run(folder: Path, rows: int) -> dict[str, Any]:
    manifest = _manifest(folder, rows)
    samples: list[dict[str, float]] = []
    with fleet.dask_client(None, 2, 60.0) as client:
        next_mark = [0.1]
        t0 = time.perf_counter()

        def progress(fraction: float) -> None:
            if fraction + 1e-12 >= next_mark[0]:
                samples.append(client.run(_rss_mb))
                print(f'# {100 * fraction:.0f} % of {rows} rows after '
                      f'{time.perf_counter() - t0:.0f} s: worker RSS '
                      + ', '.join(f'{v:.1f}' for v in samples[-1].values()) + ' MB',
                      flush=True)
                next_mark[0] += 0.1
        t0 = time.perf_counter()
        run = fleet.run_fleet(manifest, folder / 'out_memory', html=False, client=client,
                              progress=progress)
        wall = time.perf_counter() - t0
    workers = sorted(samples[0])
    growth = max(samples[-1][w] - samples[0][w] for w in workers if w in samples[-1])
    peak = max(v for s in samples for v in s.values())
    return {'growth_mb': growth, 'peak_mb': peak, 'wall_s': wall, 'rows': len(run.rows),
            'ok': sum(r['status'] == 'ok' for r in run.rows),
            'series_mb': {w: [round(s[w], 1) for s in samples if w in s] for w in workers}}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--rows-speed', type=int, default=24, help='0: skip the speed figures')
    parser.add_argument('--rows-memory', type=int, default=1000, help='0: skip the memory run')
    args = parser.parse_args(argv)
    load0 = os.getloadavg()
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        speed = None
        if args.rows_speed > 0:
            wall1, run1 = _timed_run(folder, args.rows_speed, 1)
            wall2, _ = _timed_run(folder, args.rows_speed, 2)
            speed = (wall1 / args.rows_speed, wall1 / wall2)
            compute = sorted(r['compute_s'] for r in run1.results)
            cpu = sorted(r['compute_cpu_s'] for r in run1.results)
            cpu_median = cpu[len(cpu) // 2]
            duration = max(r['duration_s'] for r in run1.rows)
            print(f'# {args.rows_speed} rows of the bundled SYNTHETIC 36-min trips: 1 worker '
                  f'{wall1:.1f} s ({speed[0]:.3f} s/trip; job median '
                  f'{compute[len(compute) // 2]:.3f} s wall, {cpu_median:.3f} s CPU; '
                  f'{duration / speed[0]:.0f}x real time per worker), 2 workers {wall2:.1f} s '
                  f'-> speed-up {speed[1]:.2f}', flush=True)
        mem = _memory_run(folder, args.rows_memory) if args.rows_memory > 0 else None
        if mem is not None:
            print(f"# memory: {mem['rows']} rows ({mem['ok']} ok) on 2 workers in "
                  f"{mem['wall_s']:.0f} s; worker RSS at every 10 %: {mem['series_mb']} MB")
    load1 = os.getloadavg()
    print(f'# load average (1/5/15 min) before {load0[0]:.1f}/{load0[1]:.1f}/{load0[2]:.1f}, '
          f'after {load1[0]:.1f}/{load1[1]:.1f}/{load1[2]:.1f} on {os.cpu_count()} cores')
    if speed is not None:
        print(json.dumps({'name': 'fleet_per_trip_cost', 'value': round(speed[0], 4),
                          'unit': 's per 36-min trip per worker'}))
        print(json.dumps({'name': 'fleet_speedup_1_to_2_workers', 'value': round(speed[1], 3),
                          'unit': 'x'}))
        print(json.dumps({'name': 'fleet_per_trip_cpu', 'value': round(cpu_median, 4),
                          'unit': 'CPU s per 36-min trip (job median, 1 worker)'}))
    if mem is not None:
        print(json.dumps({'name': 'fleet_worker_rss_growth', 'value': round(mem['growth_mb'], 1),
                          'unit': f"MB over {mem['rows']} rows"}))
        print(json.dumps({'name': 'fleet_worker_rss_peak', 'value': round(mem['peak_mb'], 1),
                          'unit': 'MB'}))


if __name__ == '__main__':
    main()
