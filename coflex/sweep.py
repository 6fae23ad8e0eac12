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

Outcomes: ``completed`` (the whole way: a run whose payload strayed is told by its metrics);
``diverged`` (the co-simulation advanced and then an FMU step failed, say the plant under
torques it cannot follow: the metrics are those of the partial run, as ``coflex run`` reports
them); ``failed`` (the run could not start or the task broke:
no metrics, the message in ``error``). Neither stops the study. Every finished task is
appended to ``journal.jsonl`` at once, so a study interrupted at any point resumes where it
stopped: rerunning skips every task already recorded (failed ones too, unless asked to retry).
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import math
import os
import socket
import threading
import time
import tomllib
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from controller import ESTIMATORS, MODES

from .closed_loop import HOLD_TIME, SCENARIOS
from .run import RunSettings, component_parameters, table_metrics

ORDERINGS = ("gauss-seidel", "jacobi")  # fmus.master.ORDERINGS, without importing fmpy to read a spec
NOMINAL_PAYLOAD_MASS = 15.7  # kg, plant.testbed.PAYLOAD_MASS (checked by the tests)
STATUSES = ("completed", "diverged", "failed")


class SpecError(ValueError):
    """A study specification that cannot be run; the message lists every problem found."""

    def __init__(self, problems: Sequence[str] | str, source: str | None = None):
        self.problems = [problems] if isinstance(problems, str) else list(problems)
        where = f"{source}: " if source else ""
        super().__init__(where + "; ".join(self.problems))


# -- the parameters a study can vary ---------------------------------------------------------
def _positive(value) -> str | None:
    return None if math.isfinite(value) and value > 0.0 else "must be a finite number > 0"


def _finite(value) -> str | None:
    return None if math.isfinite(value) else "must be finite"


def _within(low: float, high: float, closed_low: bool) -> Callable[[float], str | None]:
    def check(value) -> str | None:
        above = value >= low if closed_low else value > low
        return None if above and value < high else f"must lie in {'[' if closed_low else '('}{low:g}, {high:g})"
    return check


def _choice(options: Sequence[str]) -> Callable[[str], str | None]:
    return lambda value: None if value in options else f"expected one of {tuple(options)}"


def _modes(value) -> str | None:
    return None if 0 <= value <= 8 else "must be an integer in [0, 8]"


@dataclass(frozen=True)
class Parameter:
    """One setting a study can fix or vary: its type, where it goes, its default and domain.

    ``target`` is the FMU ("Plant", "Controller") whose parameter ``fmu_name`` it sets, or
    "master" for the co-simulation's own settings; ``payload_mass`` is converted to the
    plant's ``payload_mass_scale``. ``default`` None means "derived" (see :func:`effective`).
    """

    name: str
    kind: type
    target: str
    fmu_name: str | None
    default: Any
    unit: str
    check: Callable[[Any], str | None]
    doc: str


PARAMETERS: dict[str, Parameter] = {p.name: p for p in (
    Parameter("stop_time", float, "master", None, None, "s", _positive,
              "simulated time (default 5 T + 2 s hold, T = trajectory_period)"),
    Parameter("step", float, "master", None, None, "s", _positive,
              "communication step (default: the sample period); at most the sample period"),
    Parameter("ordering", str, "master", None, "gauss-seidel", "", _choice(ORDERINGS), "master's ordering"),
    Parameter("mode", str, "Controller", "mode", None, "", _choice(MODES),
              "pd, fixed (a_hat = the nominal payload's a) or adaptive (default: the scenario's)"),
    Parameter("load_share", float, "Controller", "load_share", None, "", _within(0.0, 1.0, False),
              "C1, arm 1's share (default: the scenario's)"),
    Parameter("mu", float, "Controller", "mu", 0.8, "", _within(0.0, 1.0, True), "mu-tip rate weight"),
    Parameter("omega_c", float, "Controller", "omega_c", 4.0, "rad/s", _positive, "Omega_c"),
    Parameter("trajectory_period", float, "Controller", "trajectory_period", 4.0, "s", _positive,
              "T of the circle; the motion lasts 5 T"),
    Parameter("sample_period", float, "Controller", "sample_period", 0.002, "s", _positive,
              "controller sample period"),
    Parameter("torque_limit", float, "Controller", "torque_limit", 20.0, "N m", _positive, "torque saturation"),
    Parameter("ideal_payload_sensor", bool, "Controller", "ideal_payload_sensor", False, "", lambda v: None,
              "the controller uses the plant's true payload pose and rate"),
    Parameter("estimator", str, "Controller", "estimator", "observer", "", _choice(ESTIMATORS),
              "the payload rate estimator: observer or derivative"),
    Parameter("observer_bandwidth_hz", float, "Controller", "observer_bandwidth_hz", 20.0, "Hz", _positive,
              "the observer's bandwidth"),
    Parameter("sensor_model", bool, "Plant", "sensor_model", True, "", lambda v: None,
              "the testbed's sensor imperfections on (false: exact signals)"),
    Parameter("sensor_seed", int, "Plant", "sensor_seed", 0, "", lambda v: None if v >= 0 else "must be >= 0",
              "seed of the sensor noise"),
    Parameter("controller_modes_per_beam", int, "Controller", "modes_per_beam", 2, "", _modes,
              "modes per beam of the controller's own modal model"),
    Parameter("modes_per_beam", int, "Plant", "modes_per_beam", 2, "", _modes, "the plant's modes per beam"),
    Parameter("damping_ratio", float, "Plant", "damping_ratio", 0.01, "", _within(0.0, 1.0, True),
              "modal damping ratio"),
    Parameter("bending_stiffness_scale", float, "Plant", "bending_stiffness_scale", 1.0, "", _positive,
              "factor on every beam's EI (39.3 N m^2)"),
    Parameter("payload_mass", float, "derived", None, None, "kg", _positive,
              f"the payload's mass; sets payload_mass_scale = payload_mass / {NOMINAL_PAYLOAD_MASS} kg"),
    Parameter("payload_mass_scale", float, "Plant", "payload_mass_scale", None, "", _positive,
              "factor on the payload's m, c and J (its density)"),
    Parameter("rtol", float, "Plant", "rtol", 1e-6, "", _positive, "the plant integrator's relative tolerance"),
    Parameter("initial_payload_x", float, "Plant", "initial_payload_x", -0.3, "m", _finite, "initial pose x"),
    Parameter("initial_payload_y", float, "Plant", "initial_payload_y", 0.9, "m", _finite, "initial pose y"),
    Parameter("initial_payload_phi", float, "Plant", "initial_payload_phi", 0.0, "rad", _finite,
              "initial pose phi"),
)}


def coerce(name: str, value) -> Any:
    """``value`` as parameter ``name``'s type, checked against its domain; raises SpecError."""
    if name not in PARAMETERS:
        raise SpecError(f"unknown parameter {name!r}: expected one of {sorted(PARAMETERS)}")
    p = PARAMETERS[name]
    if hasattr(value, "item") and not isinstance(value, (str, bytes)):  # numpy scalars
        value = value.item()
    if p.kind is float and isinstance(value, (int, float)) and not isinstance(value, bool):
        value = float(value)
    elif p.kind is int and isinstance(value, float) and value.is_integer():
        value = int(value)
    if not isinstance(value, p.kind) or (p.kind is int and isinstance(value, bool)):
        raise SpecError(f"{name} = {value!r}: expected {p.kind.__name__}")
    problem = p.check(value)
    if problem:
        raise SpecError(f"{name} = {value!r}{' ' + p.unit if p.unit else ''}: {problem}")
    return value


def effective(scenario: str, values: dict) -> dict:
    """Every parameter's value for one run: ``values`` over the defaults, the scenario's mode
    and C1, the derived stop time, step and payload mass (kg) and scale (both recorded)."""
    if "payload_mass" in values and "payload_mass_scale" in values:
        raise SpecError("payload_mass and payload_mass_scale both given: set one of them")
    out = {name: p.default for name, p in PARAMETERS.items()}
    out.update(mode=SCENARIOS[scenario]["mode"], load_share=SCENARIOS[scenario]["load_share"])
    out.update({name: value for name, value in values.items()})
    if "payload_mass" in values:
        out["payload_mass_scale"] = out["payload_mass"] / NOMINAL_PAYLOAD_MASS
    else:
        out["payload_mass_scale"] = out["payload_mass_scale"] if "payload_mass_scale" in values else 1.0
        out["payload_mass"] = NOMINAL_PAYLOAD_MASS * out["payload_mass_scale"]
    if out["step"] is None:
        out["step"] = out["sample_period"]
    if out["stop_time"] is None:
        out["stop_time"] = 5 * out["trajectory_period"] + HOLD_TIME
    return out


# -- metrics ---------------------------------------------------------------------------------
BEAMS = ("B1", "B2", "B5", "B4")
ESTIMATES = ("m", "c_x", "c_y", "J_zz")
SCALAR_METRICS = ("rms_position_error_mm", "max_position_error_mm", "rms_orientation_error_mrad",
                  "peak_torque_nm")
METRIC_GROUPS: dict[str, tuple[str, ...]] = {
    **{name: (name,) for name in SCALAR_METRICS},
    "residual_strain_rms": tuple(f"residual_strain_rms_{b}" for b in BEAMS),
    "residual_strain_peak": tuple(f"residual_strain_peak_{b}" for b in BEAMS),
    "final_a_hat": tuple(f"final_a_hat_{e}" for e in ESTIMATES),
}
METRICS = tuple(itertools.chain.from_iterable(METRIC_GROUPS.values()))
OUTCOME_METRICS = ("simulated_time", "wall_time_s", "cosim_time_s")  # in every row, plottable too


def flat_metrics(metrics: dict) -> dict[str, float]:
    """:func:`coflex.closed_loop.metrics`'s dictionary as flat columns (B1 ... J_zz suffixes)."""
    out = {name: metrics[name] for name in SCALAR_METRICS}
    for group in ("residual_strain_rms", "residual_strain_peak"):
        out.update({f"{group}_{beam}": metrics[group][beam] for beam in BEAMS})
    out.update({f"final_a_hat_{e}": value for e, value in zip(ESTIMATES, metrics["final_a_hat"])})
    return out


# -- the specification -----------------------------------------------------------------------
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
        draws = [{a.parameter: a.draw(rng) for a in random} for _ in range(self.samples)]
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
        return cls(file, x, tuple(metrics), tuple(group), dict(where), title, **flags,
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
        spec = cls(name, scenario, settings, tuple(sweeps), tuple(kept), save_tables, tuple(figures), source)
        try:
            spec.tasks()
        except SpecError as error:
            raise SpecError(error.problems, source) from None
        return spec

    def tasks(self, fmus: FmuSource | None = None, tables: Path | str | None = None) -> list[Task]:
        """Every run of the study, in order; ``tables`` is where full result tables go."""
        tasks = []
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


# -- tasks and the worker side -----------------------------------------------------------------
@dataclass(frozen=True)
class FmuSource:
    """The client's FMU files and their content keys (:func:`fmus.master.content_key`)."""

    paths: dict
    keys: dict

    @classmethod
    def of(cls, fmus: dict) -> FmuSource:
        from fmus.master import content_key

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
    from fmus.master import content_key, extracted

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
    from fmus.master import CoSimulation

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

    from fmus.build import build_fmus
    from fmus.master import content_key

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
    from fmus.master import CoSimulation, CoSimulationError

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
        metrics = flat_metrics(table_metrics(result.table, settings, completed=failure is None))
        row.update({name: metrics[name] for name in task.metrics})
    if task.tables is not None and result is not None:
        result.metadata.update({"task": task.id, "status": row["status"], "error": row["error"]})
        result.write(Path(task.tables) / task.id)


# -- the journal and the results table ---------------------------------------------------------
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


# -- running a study ---------------------------------------------------------------------------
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
    """completed / diverged / failed / remaining and the rate, on a tqdm bar."""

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
        self.bar.set_postfix_str(f"{self.counts['completed']} ok, {self.counts['diverged']} diverged, "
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
    from fmus.build import build_fmus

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


# -- report ---------------------------------------------------------------------------------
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
        handles = []
        failed = 0
        for ax, metric in zip(axes[:, 0], figure.metrics):
            handles = []
            for k, (group, members) in enumerate(groups.items()):
                members = sorted(members, key=lambda i: data[figure.x][i])
                ok = [i for i in members if data["status"][i] == "completed"]
                off = [i for i in members if data["status"][i] == "diverged"]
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


__all__ = [
    "METRICS",
    "METRIC_GROUPS",
    "PARAMETERS",
    "Axis",
    "Figure",
    "FmuSource",
    "Parameter",
    "SpecError",
    "StudyRun",
    "StudySpec",
    "Sweep",
    "Task",
    "default_workers",
    "load_spec",
    "prepared_fmus",
    "read_results",
    "report",
    "run_study",
    "run_task",
    "write_results",
]
