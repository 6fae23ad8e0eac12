"""``coflex sweep``: parameter studies of co-simulations on Dask (see :mod:`coflex.sweep`)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def _where(text: str) -> tuple[str, str]:
    name, sep, value = text.partition("=")
    if not sep or not name:
        raise argparse.ArgumentTypeError(f"{text!r}: expected COLUMN=VALUE, e.g. mode=adaptive")
    return name.strip(), value.strip()


def _parameters() -> str:
    from .sweep import METRIC_GROUPS, OUTCOME_METRICS, PARAMETERS

    lines = ["parameters (settings or sweeps):"]
    for p in PARAMETERS.values():
        default = "derived" if p.default is None else repr(p.default)
        unit = f" [{p.unit}]" if p.unit else ""
        lines.append(f"  {p.name:26s} {p.kind.__name__:5s} {default:14s} {p.doc}{unit}")
    lines.append("metrics (a group name keeps all its columns):")
    lines += [f"  {group:26s} {' '.join(columns)}" for group, columns in METRIC_GROUPS.items()]
    lines.append(f"  in every row: {', '.join(OUTCOME_METRICS)}, status, error")
    return "\n".join(lines)


def _sweep(args: argparse.Namespace) -> int:
    from .sweep import Figure, SpecError, load_spec, report, run_study

    if args.parameters:
        print(_parameters())
        return 0
    if args.spec is None:
        raise SpecError("give a study specification SPEC (see examples/), or --parameters")
    spec = load_spec(args.spec)
    out = Path(args.out) if args.out else Path("results") / "sweep" / spec.name
    if args.report or args.x:
        if args.x:
            entry = {"x": args.x, "metrics": args.metric or ["rms_position_error_mm"],
                     "where": dict(args.where or [])}
            if args.group:
                entry["group"] = args.group
            if args.figure:
                entry["file"] = args.figure
            try:
                figures = [Figure.parse(entry, 0)]
            except SpecError as error:
                raise SpecError(error.problems, "command line") from None
        else:
            figures = list(spec.figures)
            if not figures:
                raise SpecError("no [[report]] figures in the spec: give --x and --metric", spec.source)
        table = out / "results.parquet"
        if not table.exists():
            raise SpecError(f"no results table {table}: run the study first (coflex sweep {args.spec})")
        for path in report(table, figures, out):
            print(f"figure: {path}")
        return 0
    if args.workers is not None and args.workers < 1:
        raise SpecError(f"--workers {args.workers}: expected at least 1")
    if args.scheduler and args.workers is not None:
        raise SpecError("--workers applies to the local cluster only; with --scheduler the cluster decides")
    run = run_study(spec, out, scheduler=args.scheduler, workers=args.workers, retry_failed=args.retry_failed,
                    progress=not args.quiet)
    print(run.text())
    # diverged runs are results; a failed one (could not run) makes the exit status 1
    return 1 if run.counts.get("failed") else 0


def add_commands(sub) -> None:
    sweep = sub.add_parser("sweep", help="parameter study: many co-simulations on Dask (local cluster by default)",
                           description="Run the study SPEC (TOML or YAML) on Dask, skipping tasks already "
                                       "recorded under --out, or with --report draw its figures.")
    sweep.add_argument("spec", metavar="SPEC", nargs="?", help="study specification, .toml or .yaml (see examples/)")
    sweep.add_argument("--parameters", action="store_true", help="list the parameters and metrics a spec can name")
    sweep.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT",
                       help="a running Dask scheduler (default: a local cluster)")
    sweep.add_argument("--workers", type=int, default=None, metavar="N",
                       help="local cluster worker processes (default: one per core)")
    sweep.add_argument("--out", default=None, metavar="DIR",
                       help="study folder: results.parquet, results.csv, journal.jsonl (default: results/sweep/NAME)")
    sweep.add_argument("--retry-failed", action="store_true", help="rerun tasks recorded as failed")
    sweep.add_argument("--quiet", action="store_true", help="no progress bar")
    sweep.add_argument("--report", action="store_true",
                       help="draw the spec's [[report]] figures (or the one --x / --metric describe) from "
                            "the results table instead of running")
    sweep.add_argument("--x", default=None, metavar="PARAMETER", help="report: the parameter on the x axis")
    sweep.add_argument("--metric", action="append", metavar="NAME", help="report: a metric (repeatable: a panel each)")
    sweep.add_argument("--group", action="append", metavar="COLUMN",
                       help="report: a line per value of COLUMN, e.g. mode (repeatable: per combination)")
    sweep.add_argument("--where", action="append", type=_where, metavar="COLUMN=VALUE",
                       help="report: only rows with this value (repeatable), e.g. sweep=payload")
    sweep.add_argument("--figure", default=None, metavar="FILE.png", help="report: file name in the study folder")
    sweep.set_defaults(run=_sweep)


def main(argv: list[str] | None = None) -> int:
    """``python -m coflex.sweep_commands SPEC ...``: the subcommand alone (as ``coflex sweep``)."""
    parser = argparse.ArgumentParser(prog="coflex")
    sub = parser.add_subparsers(dest="command", required=True)
    add_commands(sub)
    args = parser.parse_args(["sweep", *(sys.argv[1:] if argv is None else argv)])
    try:
        return args.run(args)
    except ValueError as error:
        parser.exit(2, f"coflex sweep: error: {error}\n")


__all__ = ["add_commands"]

if __name__ == "__main__":
    sys.exit(main())
