"""What a study can set and what it keeps: the parameters and the metric columns.

:data:`PARAMETERS` names every setting a study can fix or vary (:class:`Parameter`: its type,
the FMU or master setting it goes to, its default and domain); :func:`coerce` checks one value
and :func:`effective` fills in every parameter of a run. :data:`METRIC_GROUPS` and
:data:`METRICS` name the metric columns, :func:`flat_metrics` makes them from
:func:`coflex.closed_loop.metrics`. :class:`SpecError` is the package's error for a study that
cannot be run.

Both the specification (:mod:`.spec`) and the worker side (:mod:`.tasks`) use these, so they
live apart from either: the task module needs no spec parsing, and the spec module can build
tasks without an import cycle.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from coflex.controller import ESTIMATORS, MODES

from ..closed_loop import SCENARIOS, SETTINGS, scenario_stop_time
from ..run import RunSettings

ORDERINGS = ("gauss-seidel", "jacobi")  # fmus.master.ORDERINGS, without importing fmpy to read a spec
NOMINAL_PAYLOAD_MASS = 15.7  # kg, plant.testbed.PAYLOAD_MASS (checked by the tests)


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


_RUN = RunSettings()  # coflex run's settings: a study's task is one of its runs
_TESTBED_SENSORS = not SETTINGS["testbed"]["sensors"].is_exact  # coflex run's testbed setting
_TESTBED_ACTUATORS = not SETTINGS["testbed"]["actuators"].is_ideal
FMU_DEFAULT = "the FMU's default"  # a Parameter's default: its FMU parameter's (the one registry)


@dataclass(frozen=True)
class Parameter:
    """One setting a study can fix or vary: its type, where it goes, its default and domain.

    ``target`` is the FMU ("Plant", "Controller") whose parameter ``fmu_name`` it sets, or
    "master" for the co-simulation's own settings; ``payload_mass`` is converted to the
    plant's ``payload_mass_scale``. ``default`` None means "derived" (see :func:`effective`),
    FMU_DEFAULT the FMU parameter's own default (the facades' tables).
    """

    name: str
    kind: type
    target: str
    fmu_name: str | None
    default: Any
    unit: str
    check: Callable[[Any], str | None]
    doc: str

    def __post_init__(self):
        if self.default is FMU_DEFAULT:
            from coflex.fmus import controller_fmu, plant_fmu

            facade = {"Plant": plant_fmu, "Controller": controller_fmu}[self.target]
            object.__setattr__(self, "default", facade.default(self.fmu_name))


PARAMETERS: dict[str, Parameter] = {p.name: p for p in (
    Parameter("stop_time", float, "master", None, None, "s", _positive,
              "simulated time (default 5 T + 2 s hold, T = trajectory_period)"),
    Parameter("step", float, "master", None, None, "s", _positive,
              "communication step (default: the sample period); at most the sample period"),
    Parameter("ordering", str, "master", None, _RUN.ordering, "", _choice(ORDERINGS), "master's ordering"),
    Parameter("mode", str, "Controller", "mode", None, "", _choice(MODES),
              "pd, fixed (a_hat = the nominal payload's a) or adaptive (default: the scenario's)"),
    Parameter("load_share", float, "Controller", "load_share", None, "", _within(0.0, 1.0, False),
              "C1, arm 1's share (default: the scenario's)"),
    Parameter("mu", float, "Controller", "mu", FMU_DEFAULT, "", _within(0.0, 1.0, True), "mu-tip rate weight"),
    Parameter("omega_c", float, "Controller", "omega_c", FMU_DEFAULT, "rad/s", _positive, "Omega_c"),
    Parameter("trajectory_period", float, "Controller", "trajectory_period", FMU_DEFAULT, "s", _positive,
              "T of the circle; the motion lasts 5 T"),
    Parameter("sample_period", float, "Controller", "sample_period", FMU_DEFAULT, "s", _positive,
              "controller sample period"),
    Parameter("torque_limit", float, "Controller", "torque_limit", FMU_DEFAULT, "N m", _positive, "torque saturation"),
    Parameter("ideal_payload_sensor", bool, "Controller", "ideal_payload_sensor", FMU_DEFAULT, "", lambda v: None,
              "the controller uses the plant's true payload pose and rate"),
    Parameter("estimator", str, "Controller", "estimator", FMU_DEFAULT, "", _choice(ESTIMATORS),
              "the payload rate estimator: observer or derivative"),
    Parameter("observer_bandwidth_hz", float, "Controller", "observer_bandwidth_hz", FMU_DEFAULT, "Hz", _positive,
              "the observer's bandwidth"),
    Parameter("sensor_model", bool, "Plant", "sensor_model", _TESTBED_SENSORS, "", lambda v: None,
              "the testbed's sensor imperfections on (false: exact signals)"),
    Parameter("sensor_seed", int, "Plant", "sensor_seed", _RUN.seed, "", lambda v: None if v >= 0 else "must be >= 0",
              "seed of the sensor noise"),
    Parameter("actuator_model", bool, "Plant", "actuator_model", _TESTBED_ACTUATORS, "", lambda v: None,
              "the testbed's actuator imperfections on (false: ideal actuators)"),
    Parameter("actuation_delay", float, "Plant", "actuation_delay", FMU_DEFAULT, "s",
              lambda v: None if math.isfinite(v) and v >= 0.0 else "must be a finite number >= 0",
              "from a torque's sample to the instant it acts"),
    Parameter("coulomb_friction", float, "Plant", "coulomb_friction", FMU_DEFAULT, "N m",
              lambda v: None if math.isfinite(v) and v >= 0.0 else "must be a finite number >= 0",
              "Coulomb friction of every joint"),
    Parameter("viscous_friction", float, "Plant", "viscous_friction", FMU_DEFAULT, "N m s/rad",
              lambda v: None if math.isfinite(v) and v >= 0.0 else "must be a finite number >= 0",
              "viscous friction of every joint"),
    Parameter("controller_actuation_delay", float, "Controller", "actuation_delay",
              SETTINGS["testbed"]["controller"]["actuation_delay"], "s",
              lambda v: None if math.isfinite(v) and v >= 0.0 else "must be a finite number >= 0",
              "the actuation delay the controller predicts over (0: the paper's law)"),
    Parameter("adapt_friction", bool, "Controller", "adapt_friction", FMU_DEFAULT, "", lambda v: None,
              "adapt each joint's Coulomb and viscous friction"),
    Parameter("controller_modes_per_beam", int, "Controller", "modes_per_beam", FMU_DEFAULT, "", _modes,
              "modes per beam of the controller's own modal model"),
    Parameter("modes_per_beam", int, "Plant", "modes_per_beam", FMU_DEFAULT, "", _modes, "the plant's modes per beam"),
    Parameter("damping_ratio", float, "Plant", "damping_ratio", FMU_DEFAULT, "", _within(0.0, 1.0, True),
              "modal damping ratio"),
    Parameter("bending_stiffness_scale", float, "Plant", "bending_stiffness_scale", FMU_DEFAULT, "", _positive,
              "factor on every beam's EI (39.3 N m^2)"),
    Parameter("payload_mass", float, "derived", None, None, "kg", _positive,
              f"the payload's mass; sets payload_mass_scale = payload_mass / {NOMINAL_PAYLOAD_MASS} kg"),
    Parameter("payload_mass_scale", float, "Plant", "payload_mass_scale", None, "", _positive,
              "factor on the payload's m, c and J (its density)"),
    Parameter("rtol", float, "Plant", "rtol", FMU_DEFAULT, "", _positive, "the plant integrator's relative tolerance"),
    Parameter("initial_payload_x", float, "Plant", "initial_payload_x", FMU_DEFAULT, "m", _finite, "initial pose x"),
    Parameter("initial_payload_y", float, "Plant", "initial_payload_y", FMU_DEFAULT, "m", _finite, "initial pose y"),
    Parameter("initial_payload_phi", float, "Plant", "initial_payload_phi", FMU_DEFAULT, "rad", _finite,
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
        out["stop_time"] = scenario_stop_time(out["trajectory_period"])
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
