"""The study specification: reading, checking and expanding it into tasks.

:func:`load_spec` reads a TOML or YAML file and :meth:`StudySpec.from_dict` checks it, every
problem at once in one :class:`~coflex.sweep.parameters.SpecError`; :meth:`StudySpec.tasks`
expands its sweeps (:class:`Sweep`, a product of :class:`Axis` values crossed with seeded
random draws) into :class:`~coflex.sweep.tasks.Task` records. :class:`Figure` is one report
figure as a spec (or the command line) describes it. Reading a spec starts no Dask and loads
no FMU.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import math
import tomllib
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..closed_loop import SCENARIOS
from .parameters import METRIC_GROUPS, METRICS, OUTCOME_METRICS, PARAMETERS, SpecError, coerce, effective
from .tasks import FmuSource, Task

DISTRIBUTIONS = ("uniform", "log_uniform", "integers", "choice")
_GRID_FORMS = (("values",), ("start", "stop", "num"), ("start", "stop", "step"))


def _clean(value: float) -> float:
    """A grid value without the last-bit noise of start + k * step (0.30000000000000004)."""
    return float(f"{value:.12g}")


@dataclass(frozen=True)
class Axis:
    """The values one parameter takes in a sweep: a list or grid (``values``), or a random
    ``distribution`` with its ``arguments`` ([low, high] or the choices)."""

    parameter: str
    values: tuple = ()
    distribution: str | None = None
    arguments: tuple = ()

    @classmethod
    def parse(cls, name: str, entry) -> Axis:
        """A scalar (fixed), a list, or a table: ``{values}``, ``{start, stop, num}``,
        ``{start, stop, step}`` (stop included), or one of ``{uniform | log_uniform |
        integers = [low, high]}`` (integers: both included) or ``{choice = [...]}``."""
        if name not in PARAMETERS:
            raise SpecError(f"unknown parameter {name!r}: expected one of {sorted(PARAMETERS)}")
        if isinstance(entry, list):
            return cls._listed(name, entry)
        if not isinstance(entry, dict):
            return cls(name, (coerce(name, entry),))
        keys = set(entry)
        if len(keys) == 1 and next(iter(keys)) in DISTRIBUTIONS:
            return cls._random(name, *next(iter(entry.items())))
        if keys == {"values"}:
            return cls._listed(name, entry["values"])
        if keys in ({"start", "stop", "num"}, {"start", "stop", "step"}):
            return cls._grid(name, entry)
        forms = ", ".join("{" + ", ".join(f) + "}" for f in _GRID_FORMS) + ", " + \
            ", ".join(f"{{{d} = [...]}}" for d in DISTRIBUTIONS)
        raise SpecError(f"parameter {name}: keys {sorted(keys)} are no form of values; expected a value, "
                         f"a list, or one of {forms}")

    @classmethod
    def _listed(cls, name: str, values) -> Axis:
        if not isinstance(values, list) or not values:
            raise SpecError(f"parameter {name}: values = {values!r}: expected a non-empty list")
        coerced = tuple(coerce(name, v) for v in values)
        repeated = sorted({repr(v) for v in coerced if coerced.count(v) > 1})
        if repeated:
            raise SpecError(f"parameter {name}: values {', '.join(repeated)} given more than once")
        return cls(name, coerced)

    @classmethod
    def _grid(cls, name: str, entry: dict) -> Axis:
        kind = PARAMETERS[name].kind
        numbers = entry
        bad = [f"{k} = {v!r}" for k, v in numbers.items()
               if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v)]
        if bad:
            raise SpecError(f"parameter {name}: {', '.join(bad)}: expected finite numbers")
        if kind not in (int, float):
            raise SpecError(f"parameter {name} ({kind.__name__}): a start/stop grid needs a number parameter; "
                             f"give a list")
        start, stop = float(numbers["start"]), float(numbers["stop"])
        if "num" in numbers:
            num = numbers["num"]
            if not (isinstance(num, int) and num >= 1):
                raise SpecError(f"parameter {name}: num = {num!r}: expected an integer >= 1")
            points = [start] if num == 1 else [start + (stop - start) * k / (num - 1) for k in range(num)]
        else:
            step = float(numbers["step"])
            if not step > 0.0 or stop < start:
                raise SpecError(f"parameter {name}: start = {start:g}, stop = {stop:g}, step = {step:g}: "
                                 f"expected step > 0 and stop >= start")
            count = math.floor((stop - start) / step + 1e-9) + 1
            points = [start + k * step for k in range(count)]
        points = [_clean(v) for v in points]
        if kind is int and not all(v.is_integer() for v in points):
            raise SpecError(f"parameter {name}: grid {points} has non-integer values; {name} is an integer")
        return cls._listed(name, [kind(v) for v in points])

    @classmethod
    def _random(cls, name: str, distribution: str, arguments) -> Axis:
        kind = PARAMETERS[name].kind
        if distribution == "choice":
            return cls(name, (), "choice", cls._listed(name, arguments).values)
        if not (isinstance(arguments, list) and len(arguments) == 2 and all(
                isinstance(a, (int, float)) and not isinstance(a, bool) and math.isfinite(a) for a in arguments)):
            raise SpecError(f"parameter {name}: {distribution} = {arguments!r}: expected [low, high], finite numbers")
        low, high = arguments
        if not low < high:
            raise SpecError(f"parameter {name}: {distribution} = [{low!r}, {high!r}]: expected low < high")
        if distribution == "integers" and not (kind is int and isinstance(low, int) and isinstance(high, int)):
            raise SpecError(f"parameter {name}: integers = [{low!r}, {high!r}]: needs an integer parameter "
                             f"and integer bounds")
        if distribution != "integers" and kind is not float:
            raise SpecError(f"parameter {name} ({kind.__name__}): {distribution} draws real numbers; "
                             f"use integers or choice")
        if distribution == "log_uniform" and not low > 0.0:
            raise SpecError(f"parameter {name}: log_uniform = [{low!r}, {high!r}]: expected low > 0")
        for bound in (low, high):
            coerce(name, bound)
        return cls(name, (), distribution, (low, high))

    @property
    def random(self) -> bool:
        return self.distribution is not None

    def draw(self, rng) -> Any:
        """One value from the distribution, with numpy's Generator ``rng``."""
        if self.distribution == "choice":
            return self.arguments[int(rng.integers(len(self.arguments)))]
        low, high = self.arguments
        if self.distribution == "uniform":
            value = rng.uniform(low, high)
        elif self.distribution == "log_uniform":
            value = math.exp(rng.uniform(math.log(low), math.log(high)))
        else:
            value = int(rng.integers(low, high + 1))
        return coerce(self.parameter, value)


@dataclass(frozen=True)
class Sweep:
    """One design: the product of its list and grid axes, crossed with ``samples`` draws of
    its random axes (numpy Generator seeded with ``seed``, one draw per axis in axis order)."""

    name: str
    axes: tuple[Axis, ...]
    samples: int | None = None
    seed: int | None = None

    @classmethod
    def parse(cls, name: str, data: dict) -> Sweep:
        problems = _unknown_keys(data, ("name", "parameters", "samples", "seed"), f"sweep {name!r}")
        parameters = data.get("parameters")
        if not isinstance(parameters, dict) or not parameters:
            problems.append(f"sweep {name!r}: parameters: expected a table of parameter = values")
            parameters = {}
        axes = []
        for parameter, entry in parameters.items():
            if parameter in ("samples", "seed"):
                problems.append(f"sweep {name!r}: {parameter} is the sweep's, not a parameter (in TOML write it "
                                f"before the parameters table)")
                continue
            try:
                axes.append(Axis.parse(parameter, entry))
            except SpecError as error:
                problems += [f"sweep {name!r}: {p}" for p in error.problems]
        samples, seed = data.get("samples"), data.get("seed")
        random = any(a.random for a in axes)
        if random and not (isinstance(samples, int) and not isinstance(samples, bool) and samples >= 1):
            problems.append(f"sweep {name!r}: samples = {samples!r}: random parameters need samples, an integer >= 1")
        if random and not (isinstance(seed, int) and not isinstance(seed, bool) and seed >= 0):
            problems.append(f"sweep {name!r}: seed = {seed!r}: random parameters need seed, an integer >= 0")
        if not random and (samples is not None or seed is not None):
            problems.append(f"sweep {name!r}: samples / seed given but no parameter is random "
                            f"(uniform, log_uniform, integers or choice)")
        if problems:
            raise SpecError(problems)
        return cls(name, tuple(axes), samples, seed)

    def points(self) -> list[tuple[dict, int | None]]:
        """Every point as (parameter values, sample number or None)."""
        fixed = [a for a in self.axes if not a.random]
        grid = [dict(zip([a.parameter for a in fixed], combination))
                for combination in itertools.product(*(a.values for a in fixed))]
        random = [a for a in self.axes if a.random]
        if not random:
            return [(point, None) for point in grid]
        import numpy as np

        rng = np.random.default_rng(self.seed)
        draws = [{a.parameter: a.draw(rng) for a in random} for _ in range(self.samples or 0)]
        return [({**point, **draw}, k) for point in grid for k, draw in enumerate(draws)]


@dataclass(frozen=True)
class Figure:
    """One report figure: ``metrics`` (a panel each) against parameter ``x``, a line per value
    (combination) of the ``group`` columns, over the rows matching ``where`` (a value, or a
    list of values any of which matches); written to ``file`` in the study folder.
    ``logy``: true, or the metrics whose panels get a log scale. ``lines`` false draws points
    only (for random samples, where neighbours in x are unrelated); ``marks`` are values of x
    drawn as dotted vertical lines (the nominal payload, say)."""

    file: str
    x: str
    metrics: tuple[str, ...]
    group: tuple[str, ...] = ()
    where: dict = field(default_factory=dict)
    title: str | None = None
    logx: bool = False
    logy: bool | tuple[str, ...] = False
    lines: bool = True
    marks: tuple[float, ...] = ()

    @classmethod
    def parse(cls, data: dict, index: int) -> Figure:
        label = f"report[{index}]"
        problems = _unknown_keys(data, [f.name for f in dataclasses.fields(cls)], label)
        x = data.get("x")
        metrics = data.get("metrics")
        if isinstance(metrics, str):
            metrics = [metrics]
        columns = set(PARAMETERS) | {"sweep", "scenario"}
        if x not in PARAMETERS:
            problems.append(f"{label}: x = {x!r}: expected a parameter, one of {sorted(PARAMETERS)}")
        if not isinstance(metrics, list) or not metrics:
            problems.append(f"{label}: metrics = {metrics!r}: expected a non-empty list of metric names")
            metrics = []
        problems += [f"{label}: metric {m!r}: expected one of {list(METRICS)}" for m in metrics
                     if m not in METRICS and m not in OUTCOME_METRICS]
        group = data.get("group", [])
        group = [group] if isinstance(group, str) else group
        if not isinstance(group, list) or any(g not in columns for g in group):
            problems.append(f"{label}: group = {group!r}: expected parameters, sweep or scenario (one or a list)")
            group = []
        where = data.get("where", {})
        if not isinstance(where, dict) or any(k not in columns for k in where):
            problems.append(f"{label}: where = {where!r}: expected a table of parameter (or sweep) = value")
            where = {}
        file = data.get("file", f"sweep_{'_'.join(metrics)}_vs_{x}.png")
        if not isinstance(file, str) or not file.endswith(".png"):
            problems.append(f"{label}: file = {file!r}: expected a .png file name")
        flags = {k: data.get(k, default) for k, default in (("logx", False), ("logy", False), ("lines", True))}
        if isinstance(flags["logy"], list) and all(m in metrics for m in flags["logy"]):
            flags["logy"] = tuple(flags["logy"])
        problems += [f"{label}: {k} = {v!r}: expected true or false" + (" or a list of its metrics" if k == "logy" else "")
                     for k, v in flags.items() if not isinstance(v, (bool, tuple))]
        marks = data.get("marks", [])
        if not (isinstance(marks, list) and all(isinstance(m, (int, float)) and not isinstance(m, bool) for m in marks)):
            problems.append(f"{label}: marks = {marks!r}: expected a list of numbers (values of x)")
            marks = []
        title = data.get("title")
        if title is not None and not isinstance(title, str):
            problems.append(f"{label}: title = {title!r}: expected a string")
        if problems:
            raise SpecError(problems)
        return cls(str(file), str(x), tuple(metrics), tuple(group), dict(where), title, **flags,
                   marks=tuple(float(m) for m in marks))


def _unknown_keys(data, allowed: Iterable[str], where: str) -> list[str]:
    if not isinstance(data, dict):
        return [f"{where}: expected a table, got {data!r}"]
    allowed = list(allowed)
    return [f"{where}: unknown key {key!r}: expected any of {allowed}" for key in data if key not in allowed]


def _parse_settings(raw, problems: list[str]) -> dict:
    if not isinstance(raw, dict):
        problems.append(f"settings = {raw!r}: expected a table of parameter = value")
        return {}
    settings = {}
    for key, value in raw.items():
        try:
            settings[key] = coerce(key, value)
        except SpecError as error:
            problems += [f"settings: {p}" for p in error.problems]
    return settings


def _parse_sweeps(data: dict, settings: dict, problems: list[str]) -> list[Sweep]:
    """``parameters`` (with ``samples`` / ``seed``) as one sweep named "main", or ``[[sweeps]]``."""
    sweeps = []
    if "parameters" in data and "sweeps" in data:
        problems.append("both parameters and sweeps given: give parameters (one sweep) or [[sweeps]]")
    elif "sweeps" in data:
        if any(k in data for k in ("samples", "seed")):
            problems.append("samples / seed belong inside each [[sweeps]] entry")
        raw = data["sweeps"]
        if not isinstance(raw, list) or not raw:
            problems.append(f"sweeps = {raw!r}: expected a non-empty array of tables")
            raw = []
        for k, entry in enumerate(raw, start=1):
            entry = entry if isinstance(entry, dict) else {}
            try:
                sweeps.append(Sweep.parse(str(entry.get("name", f"sweep{k}")), entry))
            except SpecError as error:
                problems += error.problems
    elif "parameters" in data:
        try:
            sweeps.append(Sweep.parse("main", {k: data[k] for k in ("parameters", "samples", "seed") if k in data}))
        except SpecError as error:
            problems += error.problems
    else:
        problems.append("nothing to vary: give parameters (one sweep) or [[sweeps]]")
    names = [s.name for s in sweeps]
    problems += [f"sweep name {n!r} used more than once" for n in sorted(set(names)) if names.count(n) > 1]
    for sweep in sweeps:
        swept = {a.parameter for a in sweep.axes}
        both = sorted(swept & set(settings))
        if both:
            problems.append(f"sweep {sweep.name!r}: {both} also in settings: set each in one place")
        if {"payload_mass", "payload_mass_scale"} <= swept | set(settings):
            problems.append(f"sweep {sweep.name!r}: payload_mass and payload_mass_scale both set: set one")
    return sweeps


def _parse_metrics(metrics, problems: list[str]) -> list[str]:
    """The metric columns kept: group names expand to their columns, in the order given."""
    if not isinstance(metrics, list):
        problems.append(f"metrics = {metrics!r}: expected a list of metric names")
        return []
    kept: list[str] = []
    for m in metrics:
        if m in METRIC_GROUPS or m in METRICS:
            kept += [c for c in METRIC_GROUPS.get(m, (m,)) if c not in kept]
        else:
            problems.append(f"metric {m!r}: expected one of {list(METRIC_GROUPS)} or a column of them "
                            f"({', '.join(METRICS)})")
    return kept


def _parse_report(raw, kept: list[str], problems: list[str]) -> list[Figure]:
    if not isinstance(raw, list):
        problems.append(f"report = {raw!r}: expected an array of tables ([[report]])")
        return []
    figures = []
    for k, entry in enumerate(raw):
        try:
            figures.append(Figure.parse(entry, k))
        except SpecError as error:
            problems += error.problems
    problems += [f"report {f.file}: metric {m!r} is not kept: add it to metrics" for f in figures
                 for m in f.metrics if m not in kept and m not in OUTCOME_METRICS]
    return figures


SPEC_KEYS = ("name", "scenario", "metrics", "settings", "parameters", "samples", "seed", "sweeps",
             "save_tables", "report")


@dataclass(frozen=True)
class StudySpec:
    """A study: its ``name``, the base ``scenario`` (mode and C1 unless set), ``settings``
    fixed for every run, its ``sweeps``, the ``metrics`` kept, whether each run's full
    result table is saved (``save_tables``), and its report ``figures``."""

    name: str
    scenario: str
    settings: dict
    sweeps: tuple[Sweep, ...]
    metrics: tuple[str, ...] = METRICS
    save_tables: bool = False
    figures: tuple[Figure, ...] = ()
    source: str | None = None

    @classmethod
    def from_dict(cls, data: dict, source: str | None = None) -> StudySpec:
        """Validate ``data`` (the parsed file); every problem is reported at once."""
        problems = _unknown_keys(data, SPEC_KEYS, "study")
        if problems and not isinstance(data, dict):
            raise SpecError(problems, source)
        name = data.get("name")
        if not (isinstance(name, str) and name and all(c.isalnum() or c in "-_." for c in name)):
            problems.append(f"name = {name!r}: expected a non-empty name of letters, digits, '-', '_', '.'")
        scenario = data.get("scenario", "adaptive")
        if scenario not in SCENARIOS:
            problems.append(f"scenario = {scenario!r}: expected one of {sorted(SCENARIOS)}")
            scenario = "adaptive"
        settings = _parse_settings(data.get("settings", {}), problems)
        sweeps = _parse_sweeps(data, settings, problems)
        kept = _parse_metrics(data.get("metrics", list(METRIC_GROUPS)), problems)
        save_tables = data.get("save_tables", False)
        if not isinstance(save_tables, bool):
            problems.append(f"save_tables = {save_tables!r}: expected true or false")
        figures = _parse_report(data.get("report", []), kept, problems)
        if problems:
            raise SpecError(problems, source)
        spec = cls(str(name), scenario, settings, tuple(sweeps), tuple(kept), save_tables, tuple(figures), source)
        try:
            spec.tasks()
        except SpecError as error:
            raise SpecError(error.problems, source) from None
        return spec

    def tasks(self, fmus: FmuSource | None = None, tables: Path | str | None = None) -> list[Task]:
        """Every run of the study, in order; ``tables`` is where full result tables go."""
        tasks: list[Task] = []
        for sweep in self.sweeps:
            for values, sample in sweep.points():
                merged = {**self.settings, **values}
                full = effective(self.scenario, merged)
                identity = json.dumps({"sweep": sweep.name, "scenario": self.scenario, "sample": sample,
                                       "values": full}, sort_keys=True)
                task_id = hashlib.sha256(identity.encode()).hexdigest()[:16]
                tasks.append(Task(task_id, len(tasks), sweep.name, self.scenario, full, sample, self.metrics,
                                  fmus, str(tables) if tables is not None and self.save_tables else None))
        return tasks


def load_spec(path: Path | str) -> StudySpec:
    """Read a study specification from a .toml (tomllib) or .yaml / .yml file (PyYAML)."""
    path = Path(path)
    if not path.is_file():
        raise SpecError(f"no such file {str(path)!r}")
    suffix = path.suffix.lower()
    text = path.read_text()
    if suffix == ".toml":
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as error:
            raise SpecError(f"not valid TOML: {error}", str(path)) from error
    elif suffix in (".yaml", ".yml"):
        try:
            import yaml
        except ImportError as error:
            raise SpecError(f"reading YAML needs PyYAML ({error})", str(path)) from error
        try:
            data = yaml.safe_load(text)
        except yaml.YAMLError as error:
            raise SpecError(f"not valid YAML: {error}", str(path)) from error
    else:
        raise SpecError(f"file type {suffix!r}: expected .toml, .yaml or .yml", str(path))
    return StudySpec.from_dict(data if data is not None else {}, source=str(path))
