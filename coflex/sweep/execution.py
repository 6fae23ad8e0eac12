"""Running a study on a Dask cluster.

:func:`run_study` runs the tasks of a spec not yet in the study's journal on a cluster (a
scheduler's address, or a local cluster of :func:`default_workers` single-threaded worker
processes closed with the study), records each row as it arrives, shows the progress, and
writes the results table, also when interrupted; :class:`StudyRun` is what one invocation
did. This is the one module that talks to Dask, through its public API only (``Client``,
``LocalCluster``, ``Client.map``, ``as_completed``, ``Future.result`` and ``Future.release``).
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

from .parameters import NOMINAL_PAYLOAD_MASS
from .results import Journal, write_results
from .spec import StudySpec
from .tasks import STATUSES, FmuSource, Task, run_task


@dataclass
class StudyRun:
    """What one invocation did: tasks in the study, skipped as done, run now, the outcome
    counts over the whole table, the wall time, and where the table is."""

    total: int
    skipped: int
    executed: int
    counts: dict
    elapsed: float
    parquet: Path
    csv: Path
    stale_fmus: int = 0

    def text(self) -> str:
        counts = ", ".join(f"{self.counts.get(s, 0)} {s}" for s in STATUSES)
        lines = [(f"{self.total} tasks: {counts}; {self.executed} run now in {self.elapsed:.1f} s, "
                  f"{self.skipped} skipped as done"), f"results: {self.parquet} and {self.csv}"]
        if self.stale_fmus:
            lines.append(f"note: {self.stale_fmus} rows were computed with other FMUs than this coflex builds now")
        return "\n".join(lines)


def default_workers() -> int:
    """One worker process per core this process may use."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count() or 1


class _Cluster:
    """A Dask client on ``scheduler`` (an address), or on a local cluster of ``workers``
    single-threaded processes that is closed with the client."""

    def __init__(self, scheduler: str | None, workers: int | None):
        self.scheduler, self.workers = scheduler, workers
        self.cluster = None
        self.client = None

    def __enter__(self):
        from distributed import Client, LocalCluster

        if self.scheduler:
            self.client = Client(self.scheduler)
        else:
            count = self.workers or default_workers()
            if count < 1:
                raise ValueError(f"workers = {count}: expected at least 1")
            self.cluster = LocalCluster(n_workers=count, threads_per_worker=1, processes=True,
                                        dashboard_address=None)
            self.client = Client(self.cluster)
        return self.client

    def __exit__(self, *exc):
        self.client.close()
        if self.cluster is not None:
            self.cluster.close()


def _failure_row(task: Task, error: BaseException) -> dict:
    row = task.row()
    row.update(status="failed", simulated_time=0.0, error=f"{type(error).__name__}: {error}",
               fmus=task.fmus.label if task.fmus else None)
    return row


class _Progress:
    """completed / ran away / diverged / failed / remaining and the rate, on a tqdm bar."""

    def __init__(self, total: int, enabled: bool):
        from tqdm import tqdm

        self.counts = dict.fromkeys(STATUSES, 0)
        self.total = total
        self.start = time.perf_counter()
        self.bar = tqdm(total=total, unit="run", desc="sweep", disable=not enabled, dynamic_ncols=True)

    def update(self, status: str) -> None:
        self.counts[status] += 1
        done = sum(self.counts.values())
        minutes = (time.perf_counter() - self.start) / 60.0
        self.bar.set_postfix_str(f"{self.counts['completed']} ok, {self.counts['ran_away']} ran away, "
                                 f"{self.counts['diverged']} diverged, "
                                 f"{self.counts['failed']} failed, {self.total - done} left, "
                                 f"{done / minutes:.1f} runs/min", refresh=False)
        self.bar.update(1)

    def close(self) -> None:
        self.bar.close()


def run_study(spec: StudySpec, out: Path | str, scheduler: str | None = None, workers: int | None = None,
              retry_failed: bool = False, progress: bool = True, fmus: dict | None = None) -> StudyRun:
    """Run every task of ``spec`` not yet recorded under ``out`` and write the results table.

    ``scheduler``: a Dask scheduler address (tcp://HOST:PORT); default a local cluster of
    ``workers`` processes (default: one per core). ``fmus``: existing FMU files (default:
    built into ``out/fmus``). ``retry_failed`` reruns tasks recorded as failed.
    """
    from coflex.fmus.build import build_fmus

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    source = FmuSource.of(fmus if fmus is not None else build_fmus(out / "fmus"))
    tasks = spec.tasks(source, out / "tables")
    journal = Journal(out / "journal.jsonl")
    done = journal.rows()
    wanted = {t.id for t in tasks}
    pending = [t for t in tasks if t.id not in done or (retry_failed and done[t.id]["status"] == "failed")]
    _write_study(out, spec, source, len(tasks))
    started = time.perf_counter()
    try:
        if pending:
            _execute(spec.name, pending, scheduler, workers, journal, done, _Progress(len(pending), progress))
    finally:  # an interrupted study still leaves the table of what it finished
        parquet, csv = write_results(out, spec, tasks, {k: v for k, v in done.items() if k in wanted})
    rows = [done[t.id] for t in tasks if t.id in done]
    counts = {s: sum(r["status"] == s for r in rows) for s in STATUSES}
    stale = sum(1 for r in rows if r.get("fmus") not in (None, source.label))
    return StudyRun(len(tasks), len(tasks) - len(pending), len(pending), counts, time.perf_counter() - started,
                    parquet, csv, stale)


def _execute(name: str, pending: list[Task], scheduler: str | None, workers: int | None, journal: Journal,
             done: dict[str, dict], bar: _Progress) -> None:
    """Submit ``pending`` to the cluster and record each row as it arrives, in the journal
    first; a task the cluster could not run (its worker lost, say) is recorded as failed."""
    import uuid

    from distributed import as_completed

    try:
        with _Cluster(scheduler, workers) as client:
            token = uuid.uuid4().hex[:8]  # keys unique per submission: a long-lived scheduler forgets nothing
            futures = client.map(run_task, pending, key=[f"coflex-{name}-{t.id}-{token}" for t in pending], pure=False)
            by_key = {f.key: t for f, t in zip(futures, pending)}
            for future in as_completed(futures):
                task = by_key[future.key]
                try:
                    row = future.result()
                except Exception as error:  # noqa: BLE001 - KilledWorker, CancelledError, ...: recorded
                    row = _failure_row(task, error)
                future.release()
                journal.append(row)
                done[task.id] = row
                bar.update(row["status"])
    finally:
        bar.close()


def _write_study(out: Path, spec: StudySpec, source: FmuSource, count: int) -> None:
    import dask
    import distributed

    study = {"name": spec.name, "source": spec.source, "scenario": spec.scenario, "settings": spec.settings,
             "sweeps": [dataclasses.asdict(s) for s in spec.sweeps], "metrics": list(spec.metrics),
             "tasks": count, "fmus": source.keys, "nominal_payload_mass_kg": NOMINAL_PAYLOAD_MASS,
             "versions": {"dask": dask.__version__, "distributed": distributed.__version__}}
    (out / "study.json").write_text(json.dumps(study, indent=2, default=str))
