"""A study's records on disk: the journal and the results table.

:class:`Journal` is ``journal.jsonl``, a line per finished task appended and synced at once,
so that an interrupted study resumes where it stopped. :func:`write_results` writes
``results.parquet`` and ``results.csv`` (a row per task recorded so far, in task order, the
columns of :func:`columns`) and :func:`read_results` reads either back. Both are written by
the client alone; a task's full result table is written by its worker (:mod:`.tasks`).
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path

from .parameters import PARAMETERS
from .spec import StudySpec
from .tasks import Task


class Journal:
    """Finished tasks, one JSON line each, appended and flushed as they finish; the last
    line of an interrupted write is ignored. Later lines for a task replace earlier ones."""

    def __init__(self, path: Path):
        self.path = path

    def rows(self) -> dict[str, dict]:
        found: dict[str, dict] = {}
        if not self.path.exists():
            return found
        for line in self.path.read_text().splitlines():
            try:
                row = json.loads(line)
            except json.JSONDecodeError:
                continue
            if isinstance(row, dict) and "task" in row:
                found[row["task"]] = row
        return found

    def append(self, row: dict) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with self.path.open("a+b") as handle:
            handle.seek(0, os.SEEK_END)
            cut = False
            if handle.tell():
                handle.seek(-1, os.SEEK_END)
                cut = handle.read(1) != b"\n"  # an interrupted write: start a new line
            handle.write((("\n" if cut else "") + json.dumps(row) + "\n").encode())
            handle.flush()
            os.fsync(handle.fileno())


OUTCOME_COLUMNS = ("status", "simulated_time", "wall_time_s", "cosim_time_s", "setup_time_s", "error", "worker",
                   "fmus")


def columns(spec: StudySpec) -> list[str]:
    """The results table's columns: identity, every parameter, outcome, metrics."""
    return (["task", "index", "sweep", "scenario", "sample"] + list(PARAMETERS) + ["status"]
            + list(spec.metrics) + [c for c in OUTCOME_COLUMNS if c != "status"])


def _arrow_type(name: str):
    import pyarrow as pa

    if name in PARAMETERS:
        return {float: pa.float64(), int: pa.int64(), str: pa.string(), bool: pa.bool_()}[PARAMETERS[name].kind]
    if name in ("index", "sample"):
        return pa.int64()
    if name in ("task", "sweep", "scenario", "status", "error", "worker", "fmus"):
        return pa.string()
    return pa.float64()


def write_results(out: Path, spec: StudySpec, tasks: Sequence[Task], done: dict[str, dict]) -> tuple[Path, Path]:
    """results.parquet and results.csv: a row per task of the study recorded so far, in task order."""
    import pyarrow as pa
    import pyarrow.csv as pacsv
    import pyarrow.parquet as pq

    names = columns(spec)
    rows = [{**done[t.id], "index": t.index} for t in tasks if t.id in done]
    schema = pa.schema([(n, _arrow_type(n)) for n in names])
    table = pa.Table.from_pylist([{n: row.get(n) for n in names} for row in rows], schema=schema)
    parquet, csv = out / "results.parquet", out / "results.csv"
    for path, write in ((parquet, lambda p: pq.write_table(table, p)), (csv, lambda p: pacsv.write_csv(table, p))):
        partial = path.with_name(path.name + ".partial")
        write(partial)
        partial.replace(path)
    return parquet, csv


def read_results(path: Path | str) -> dict[str, list]:
    """A results table (Parquet or CSV) as columns of Python values."""
    path = Path(path)
    if path.suffix == ".csv":
        import pyarrow.csv as pacsv

        return pacsv.read_csv(path).to_pydict()
    import pyarrow.parquet as pq

    return pq.read_table(path).to_pydict()
