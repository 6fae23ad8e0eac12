"""Throughput of ``coflex sweep`` on a local Dask cluster with 1 and 2 worker processes.

A study of ``--tasks`` identical adaptive runs (``--stop-time`` s each; distinct tasks as
samples of a one-value choice) runs ``--repeats`` times per worker count on a LocalCluster
that is started, warmed up (every worker prepares the FMUs and runs one task) and then
timed. Printed per repeat: runs per minute, the study's wall time, and the per-task
overhead beyond the co-simulation itself,

    overhead = wall x workers / tasks - mean co-simulation time (cosim_time_s of the rows),

which is everything a task costs besides ``CoSimulation.run``: building the master and
instantiating the FMUs, metrics, scheduling, pickling, the journal. Also printed: the
same tasks run one after the other in this process without Dask (the floor), the cluster's
start-up time, the load average (the machine is shared: compare repeats), and the
machine's own parallel capacity: two CPU-bound pure-Python processes against one, the
ceiling of any speed-up here.

    python benchmarks/bench_sweep.py [--tasks 12] [--stop-time 10] [--repeats 3] [--workers 1 2]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path


def study(tasks: int, stop_time: float, name: str):
    from coflex.sweep import StudySpec

    return StudySpec.from_dict({"name": name, "scenario": "adaptive", "settings": {"stop_time": stop_time},
                                "parameters": {"mode": {"choice": ["adaptive"]}}, "samples": tasks, "seed": 0})


def _spin(_=None) -> float:
    """A fixed amount of pure-Python work; its wall time."""
    started = time.perf_counter()
    total = 0
    for i in range(15_000_000):
        total += i
    return time.perf_counter() - started


def parallel_capacity(processes: int) -> float:
    """What the machine gives ``processes`` CPU-bound processes at once, in units of one alone:
    ``processes`` x (time alone) / (wall time of all at once). 2.0 on two free cores."""
    import multiprocessing

    alone = min(_spin() for _ in range(2))
    context = multiprocessing.get_context("spawn")
    with context.Pool(processes) as pool:
        pool.map(_spin, range(processes))  # start-up outside the timing
        started = time.perf_counter()
        pool.map(_spin, range(processes))
        together = time.perf_counter() - started
    return processes * alone / together


def in_process(fmus: dict, tasks: int, stop_time: float) -> dict:
    from coflex.sweep import FmuSource, prepared_fmus, run_task

    source = FmuSource.of(fmus)
    prepared_fmus(source)
    rows = [run_task(t) for t in study(tasks, stop_time, "floor").tasks(source)]
    return {"wall": statistics.mean(r["wall_time_s"] for r in rows),
            "cosim": statistics.mean(r["cosim_time_s"] for r in rows)}


def on_cluster(fmus: dict, workers: int, tasks: int, stop_time: float, root: Path, repeat: int) -> dict:
    from distributed import LocalCluster

    from coflex.sweep import read_results, run_study

    load = os.getloadavg()[0]
    started = time.perf_counter()
    cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None)
    startup = time.perf_counter() - started
    try:
        warm = run_study(study(workers, 0.1, "warm"), root / f"warm_{workers}_{repeat}",
                         scheduler=cluster.scheduler_address, fmus=fmus, progress=False)
        assert warm.counts["completed"] == workers, warm.counts
        out = root / f"timed_{workers}_{repeat}"
        started = time.perf_counter()
        run = run_study(study(tasks, stop_time, "timed"), out, scheduler=cluster.scheduler_address, fmus=fmus,
                        progress=False)
        wall = time.perf_counter() - started
    finally:
        cluster.close()
    rows = read_results(out / "results.parquet")
    assert run.counts["completed"] == tasks, run.counts
    cosim = statistics.mean(rows["cosim_time_s"])
    task_wall = statistics.mean(rows["wall_time_s"])
    return {"workers": workers, "wall": wall, "rate": 60.0 * tasks / wall, "startup": startup,
            "overhead": wall * workers / tasks - cosim, "outside": wall * workers / tasks - task_wall,
            "cosim": cosim, "load": load, "load_after": os.getloadavg()[0],
            "used": len(set(rows["worker"]))}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", type=int, default=12)
    parser.add_argument("--stop-time", type=float, default=10.0)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    args = parser.parse_args()

    from coflex.fmus.build import build_fmus

    root = Path(tempfile.mkdtemp(prefix="bench_sweep_"))
    fmus = build_fmus(root / "fmus")
    print(f"{os.cpu_count()} cores; {args.tasks} tasks of {args.stop_time:g} s simulated (adaptive, 2 ms)")
    results = {w: [] for w in args.workers}
    capacity = []
    for repeat in range(args.repeats):
        before = parallel_capacity(2)
        for workers in args.workers:
            r = on_cluster(fmus, workers, args.tasks, args.stop_time, root, repeat)
            results[workers].append(r)
            print(f"  repeat {repeat + 1}, {workers} worker(s): {r['rate']:6.1f} runs/min, study {r['wall']:5.1f} s, "
                  f"co-simulation {r['cosim']:.2f} s/task, overhead {1e3 * r['overhead']:5.0f} ms/task "
                  f"({1e3 * r['outside']:4.0f} ms outside the task function), cluster start {r['startup']:.1f} s, "
                  f"{r['used']} worker(s) used, load {r['load']:.2f} -> {r['load_after']:.2f}", flush=True)
        capacity.append((before, parallel_capacity(2)))
        print(f"  repeat {repeat + 1}: the machine's parallel capacity before / after: {before:.2f} / "
              f"{capacity[-1][1]:.2f}", flush=True)
    print("summary (min - max over repeats):")
    for workers, runs in results.items():
        rates = [r["rate"] for r in runs]
        overheads = [1e3 * r["overhead"] for r in runs]
        print(f"  {workers} worker(s): {min(rates):.1f} - {max(rates):.1f} runs/min, overhead "
              f"{min(overheads):.0f} - {max(overheads):.0f} ms/task")
    if 1 in results and 2 in results:
        speedups = [b["rate"] / a["rate"] for a, b in zip(results[1], results[2])]
        best = max(r["rate"] for r in results[2]) / max(r["rate"] for r in results[1])
        print(f"  speed-up 2 vs 1 worker (per repeat): {', '.join(f'{s:.2f}' for s in speedups)}; "
              f"of the best rates: {best:.2f}")
        print("  the machine's own parallel capacity (2 CPU-bound pure-Python processes vs 1, no Dask) "
              f"before / after each repeat: {', '.join(f'{a:.2f} / {b:.2f}' for a, b in capacity)}")

    # the floor: the same tasks in this process, one after the other
    floor = in_process(fmus, args.tasks, args.stop_time)
    print(f"  in this process without Dask: {floor['wall']:.2f} s/task ({60.0 / floor['wall']:.1f} runs/min), "
          f"of which co-simulation {floor['cosim']:.2f} s: {1e3 * (floor['wall'] - floor['cosim']):.0f} ms/task "
          "besides CoSimulation.run")
    sys.stdout.flush()


if __name__ == "__main__":
    main()
