"""One run of a study and the worker side of it.

:class:`FmuSource` is the client's FMU files with their content keys, :class:`Task` one run
(every parameter's value, the metrics to keep, where its full result table goes).
:func:`run_task` runs a task in the calling process and returns its row, never raising;
:func:`prepared_fmus` gives each process its FMUs once (the client's files, or a build of its
own of the same content) and warms them up.

Dask sends :func:`run_task` and the tasks to the worker processes by reference (module and
name), so each worker imports them from here and the client and every worker must run the
same coflex. Importing the package loads neither Dask, pyarrow nor matplotlib: the modules
import them inside the functions that use them.
"""

from __future__ import annotations

import os
import socket
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from ..run import RunSettings, component_parameters, table_metrics
from .parameters import PARAMETERS, flat_metrics

STATUSES = ("completed", "ran_away", "diverged", "failed")


@dataclass(frozen=True)
class FmuSource:
    """The client's FMU files and their content keys (:func:`fmus.master.content_key`)."""

    paths: dict
    keys: dict

    @classmethod
    def of(cls, fmus: dict) -> FmuSource:
        from coflex.fmus.master import content_key

        return cls({n: str(Path(p).resolve()) for n, p in fmus.items()},
                   {n: content_key(p) for n, p in fmus.items()})

    @property
    def label(self) -> str:
        return " ".join(f"{n}_{k}" for n, k in sorted(self.keys.items()))


@dataclass(frozen=True)
class Task:
    """One run: its id (a hash of sweep, scenario, sample number and every parameter value),
    its place in the study, every parameter's value, the metrics to keep, the FMUs, and the
    folder for its full result table (None: not saved)."""

    id: str
    index: int
    sweep: str
    scenario: str
    values: dict
    sample: int | None
    metrics: tuple[str, ...]
    fmus: FmuSource | None
    tables: str | None = None

    def run_settings(self) -> RunSettings:
        """The ``coflex run`` settings of this run (its parameters beyond them: see :meth:`fmu_parameters`)."""
        v = self.values
        return RunSettings(scenarios=(self.scenario,), stop_time=v["stop_time"], step=v["step"],
                           modes_per_beam=v["modes_per_beam"], mu=v["mu"], omega_c=v["omega_c"],
                           trajectory_period=v["trajectory_period"], load_share=v["load_share"],
                           ordering=v["ordering"])

    def fmu_parameters(self) -> dict[str, dict]:
        """``coflex run``'s FMU parameters for the scenario, then every FMU parameter of the task."""
        parameters = component_parameters(self.scenario, self.run_settings())
        for p in PARAMETERS.values():
            if p.target in ("Plant", "Controller"):
                parameters[p.target][p.fmu_name] = self.values[p.name]
        return parameters

    def row(self) -> dict:
        """The row's identity and parameters, before any outcome."""
        return {"task": self.id, "index": self.index, "sweep": self.sweep, "scenario": self.scenario,
                "sample": self.sample, **self.values}


_RUN_LOCK = threading.Lock()
_PREPARED: dict[str, dict[str, Path]] = {}


def prepared_fmus(source: FmuSource) -> dict[str, Path]:
    """The FMUs for this process, prepared once: the client's files where this machine can
    read them with the same content, else a build of this machine's coflex into the cache,
    refused unless its content equals the client's; each unpacked into the shared cache."""
    from coflex.fmus.master import content_key, extracted

    label = source.label
    if label in _PREPARED:
        return _PREPARED[label]
    paths = {n: Path(p) for n, p in source.paths.items()}
    if not all(p.is_file() and content_key(p) == source.keys[n] for n, p in paths.items()):
        cache = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
        paths = _built_here(cache / "coflex" / "sweep_fmus")
        found = {n: content_key(p) for n, p in paths.items()}
        if found != source.keys:
            raise RuntimeError(f"this worker's coflex builds FMUs {found}, the client's are {source.keys}: "
                               "install the same coflex version on the client and every worker")
    for path in paths.values():
        extracted(path)
    _warm_up(paths)
    _PREPARED[label] = paths
    return paths


def _warm_up(fmus: dict[str, Path]) -> None:
    """One communication step of the default system, so that this process' first task does
    not carry the FMUs' imports and numba's compilation (or loading from its cache)."""
    from coflex.fmus.master import CoSimulation

    simulation = CoSimulation(fmus)
    try:
        simulation.run(simulation.step)
    finally:
        simulation.terminate()


def _built_here(root: Path) -> dict[str, Path]:
    """Build this machine's FMUs (a fraction of a second) into ``root``, in a folder named
    after their content keys."""
    import shutil
    import tempfile

    from coflex.fmus.build import build_fmus
    from coflex.fmus.master import content_key

    root.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(dir=root))
    built = build_fmus(staging)
    target = root / "__".join(f"{n}_{content_key(p)}" for n, p in sorted(built.items()))
    try:
        staging.rename(target)
    except OSError:  # another process of this machine built the same ones first
        shutil.rmtree(staging, ignore_errors=True)
    return {n: target / p.name for n, p in built.items()}


def run_task(task: Task) -> dict:
    """Run one task in this process and return its row; every failure is recorded, never raised.

    One co-simulation at a time per process (the FMUs share one interpreter): a worker with
    several threads runs its tasks one after the other.
    """
    with _RUN_LOCK:
        started = time.perf_counter()
        row = task.row()
        row.update(status="failed", simulated_time=0.0, error=None, setup_time_s=0.0, cosim_time_s=None,
                   worker=f"{socket.gethostname()}:{os.getpid()}", fmus=task.fmus.label if task.fmus else None)
        try:
            _run(task, row)
        except Exception as error:  # noqa: BLE001 - recorded in the row: a task never stops the study
            row.update(status="failed", error=f"{type(error).__name__}: {error}")
        row["wall_time_s"] = time.perf_counter() - started
        return row


def _run(task: Task, row: dict) -> None:
    from coflex.fmus.master import CoSimulation, CoSimulationError

    if task.fmus is None:
        raise ValueError("task without FMUs: expand the study with StudySpec.tasks(fmus=FmuSource.of(...))")
    t0 = time.perf_counter()
    fmus = prepared_fmus(task.fmus)
    row["setup_time_s"] = time.perf_counter() - t0
    settings = task.run_settings()
    simulation = CoSimulation(fmus, parameters=task.fmu_parameters(), step=settings.step,
                              ordering=settings.ordering)
    failure = None
    t0 = time.perf_counter()
    try:
        result = simulation.run(settings.stop_time)
    except CoSimulationError as error:
        result, failure = error.result, error
    finally:
        simulation.terminate()
    row["cosim_time_s"] = time.perf_counter() - t0
    rows = 0 if result is None else len(result.table)
    if rows:
        row["simulated_time"] = float(result.table["time"][-1])
    if failure is None:
        row["status"] = "completed"
    else:
        row["error"] = str(failure)
        row["status"] = "diverged" if failure.call == "doStep" and rows >= 2 else "failed"
    if row["status"] != "failed":
        verdict = table_metrics(result.table, settings, completed=failure is None)
        metrics = flat_metrics(verdict)
        row.update({name: metrics[name] for name in task.metrics})
        if verdict["ran_away"] is not None:
            row["status"] = "ran_away" if row["status"] == "completed" else row["status"]
            row["error"] = row["error"] or f"ran away at {verdict['ran_away']['time']:.3f} s: {verdict['ran_away']['reason']}"
    if task.tables is not None and result is not None:
        result.metadata.update({"task": task.id, "status": row["status"], "error": row["error"]})
        result.write(Path(task.tables) / task.id)
