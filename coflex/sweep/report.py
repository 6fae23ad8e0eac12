"""The report: a study's metrics plotted against its parameters.

:func:`report` draws each :class:`~coflex.sweep.spec.Figure` from a results table (Parquet or
CSV) into a PNG with matplotlib's Agg backend: a panel per metric, a line per group, over the
rows a figure selects by value.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

from .parameters import PARAMETERS
from .results import read_results
from .spec import Figure


def _matches(value, wanted) -> bool:
    if isinstance(value, float) and isinstance(wanted, (int, float)) and not isinstance(wanted, bool):
        return math.isclose(value, float(wanted), rel_tol=1e-9, abs_tol=1e-12)
    if isinstance(value, bool) and isinstance(wanted, str):
        return str(value).lower() == wanted.lower()
    if isinstance(value, (int, float)) and isinstance(wanted, str):
        try:
            return _matches(value, float(wanted))
        except ValueError:
            return False
    return value == wanted


def _selected(data: dict, where: dict) -> list[int]:
    """Rows whose every ``where`` column holds the value (or one of the list of values)."""
    def wanted(column, value) -> bool:
        return any(_matches(value, v) for v in (where[column] if isinstance(where[column], list) else [where[column]]))
    return [i for i in range(len(data["task"])) if all(wanted(k, data[k][i]) for k in where)]


def report(results: Path | str, figures: Sequence[Figure], out: Path | str | None = None) -> list[Path]:
    """Draw each figure from a results table (Parquet or CSV); returns the PNGs written.

    Completed runs are filled markers on lines; diverged runs (metrics of the partial run)
    are hollow markers off the lines; failed runs are left out and counted in the legend.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    results = Path(results)
    out = results.parent if out is None else Path(out)
    data = read_results(results)
    written = []
    for figure in figures:
        missing = [c for c in (figure.x, *figure.group, *figure.metrics, *figure.where) if c not in data]
        if missing:
            raise ValueError(f"{results}: no column {missing} for figure {figure.file}: the table has {sorted(data)}")
        groups: dict[tuple, list[int]] = {}
        for i in _selected(data, figure.where):
            groups.setdefault(tuple(data[g][i] for g in figure.group), []).append(i)
        fig, axes = plt.subplots(len(figure.metrics), 1, figsize=(7.5, 2.3 * len(figure.metrics) + 1.4),
                                 sharex=True, squeeze=False)
        handles: list = []
        failed = 0
        for ax, metric in zip(axes[:, 0], figure.metrics):
            handles = []
            for k, (group, members) in enumerate(groups.items()):
                members = sorted(members, key=lambda i: data[figure.x][i])
                ok = [i for i in members if data["status"][i] == "completed"]
                off = [i for i in members if data["status"][i] in ("diverged", "ran_away")]
                label = ", ".join(f"{g} {v}" for g, v in zip(figure.group, group)) or "completed"
                handles += ax.plot([data[figure.x][i] for i in ok], [data[metric][i] for i in ok],
                                   "o-" if figure.lines else "o", color=f"C{k}", ms=4, lw=1.2, label=label)
                ax.plot([data[figure.x][i] for i in off], [data[metric][i] for i in off], "o", mfc="none",
                        color=f"C{k}", ms=6)
            failed = sum(data["status"][i] == "failed" for members in groups.values() for i in members)
            for x in figure.marks:
                ax.axvline(x, color="0.4", ls=":", lw=1)
            ax.set_ylabel(metric, fontsize=9)
            if figure.logy is True or (isinstance(figure.logy, tuple) and metric in figure.logy):
                ax.set_yscale("log")
            ax.grid(True, lw=0.4, alpha=0.6)
        handles.append(axes[0, 0].plot([], [], "o", mfc="none", color="0.3", label="hollow: diverged "
                                       "(metrics of the partial run)")[0])
        if failed:
            handles.append(axes[0, 0].plot([], [], " ", label=f"{failed} failed (not shown)")[0])
        unit = PARAMETERS[figure.x].unit
        axes[-1, 0].set_xlabel(figure.x + (f" ({unit})" if unit else ""))
        if figure.logx:
            axes[-1, 0].set_xscale("log")
        where = ", ".join(f"{k} = {v}" for k, v in figure.where.items())
        default = f"{', '.join(figure.metrics)} vs {figure.x}" + (f" ({where})" if where else "")
        axes[0, 0].set_title(figure.title or default, fontsize=10)
        columns = min(len(handles), 2)
        rows = math.ceil(len(handles) / columns)
        fig.tight_layout(rect=(0, (0.1 + 0.2 * rows) / fig.get_figheight(), 1, 1))
        fig.legend(handles=handles, loc="lower center", ncol=columns, fontsize=8, frameon=False)
        path = out / figure.file
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=120)
        plt.close(fig)
        written.append(path)
    return written
