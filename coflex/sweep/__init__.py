"""Parameter studies: many co-simulations through Plant.fmu and Controller.fmu, run on Dask.

A study specification (TOML or YAML) names a base scenario, settings fixed for every run,
one or more sweeps (each a grid of value lists, optionally crossed with random samples drawn
with a seed) and the metrics to keep. :func:`load_spec` reads and validates it
(:class:`StudySpec`), :meth:`StudySpec.tasks` expands it into :class:`Task` records, and
:func:`run_study` runs the tasks not yet done on a Dask cluster (a local one with a worker
process per core by default) and writes one table, ``results.parquet`` plus
``results.csv``, with a row per task. :func:`report` plots metrics against parameters.

Each task is exactly one ``coflex run`` co-simulation (the same FMU parameters, master,
step and metrics, :mod:`coflex.run`), with the sweep's parameters set on top. A worker
process prepares the FMUs once (the client's files when it can read them, else a build of
its own checked to have the same content) and unpacks them into the shared cache of
:func:`fmus.master.extracted`, so the plant's kernel is compiled once per machine. Tasks
carry parameters and return metrics; full result tables, when asked for, are written by the
worker to a folder all workers share, never sent through the scheduler.

Outcomes: ``completed`` (the whole way, and tracked); ``ran_away`` (the whole way, but the
payload strayed, the torques stayed saturated or the adaptation reached its bound:
:func:`coflex.closed_loop.runaway`, why and when in ``error``);
``diverged`` (the co-simulation advanced and then an FMU step failed, say the plant under
torques it cannot follow: the metrics are those of the partial run, as ``coflex run`` reports
them); ``failed`` (the run could not start or the task broke:
no metrics, the message in ``error``). Neither stops the study. Every finished task is
appended to ``journal.jsonl`` at once, so a study interrupted at any point resumes where it
stopped: rerunning skips every task already recorded (failed ones too, unless asked to retry).

The package's modules: :mod:`.parameters` (what a study can set and keep, and
:class:`SpecError`), :mod:`.spec` (the specification), :mod:`.tasks` (one run and the worker
side), :mod:`.results` (the journal and the results table), :mod:`.execution` (the Dask
cluster and :func:`run_study`) and :mod:`.report` (the figures). Every public name is
importable from ``coflex.sweep`` itself.
"""

from .execution import StudyRun, default_workers, run_study
from .parameters import (
    BEAMS,
    ESTIMATES,
    METRIC_GROUPS,
    METRICS,
    NOMINAL_PAYLOAD_MASS,
    ORDERINGS,
    OUTCOME_METRICS,
    PARAMETERS,
    SCALAR_METRICS,
    Parameter,
    SpecError,
    coerce,
    effective,
    flat_metrics,
)
from .report import report
from .results import OUTCOME_COLUMNS, Journal, columns, read_results, write_results
from .spec import DISTRIBUTIONS, SPEC_KEYS, Axis, Figure, StudySpec, Sweep, load_spec
from .tasks import STATUSES, FmuSource, Task, prepared_fmus, run_task

__all__ = [
    "BEAMS",
    "DISTRIBUTIONS",
    "ESTIMATES",
    "METRICS",
    "METRIC_GROUPS",
    "NOMINAL_PAYLOAD_MASS",
    "ORDERINGS",
    "OUTCOME_COLUMNS",
    "OUTCOME_METRICS",
    "PARAMETERS",
    "SCALAR_METRICS",
    "SPEC_KEYS",
    "STATUSES",
    "Axis",
    "Figure",
    "FmuSource",
    "Journal",
    "Parameter",
    "SpecError",
    "StudyRun",
    "StudySpec",
    "Sweep",
    "Task",
    "coerce",
    "columns",
    "default_workers",
    "effective",
    "flat_metrics",
    "load_spec",
    "prepared_fmus",
    "read_results",
    "report",
    "run_study",
    "run_task",
    "write_results",
]
