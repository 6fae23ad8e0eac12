"""Controller.fmu as the HIL adapter runs it: the very FMU of the co-simulation, loaded
through fmpy, one ``doStep`` per control cycle on the sensor values from the bus."""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path

import numpy as np
from fmpy import read_model_description

from ..fmus.master import Component, CoSimulationError, ValueReferences, extracted
from ..plant.signals import ANGLES, RATES, STRAINS, TORQUES
from ..plant.testbed import INITIAL_JOINT_ANGLES_DEG

INPUT_NAMES = tuple(s.name for s in ANGLES + RATES + STRAINS)
OUTPUT_NAMES = tuple(s.name for s in TORQUES) + tuple(
    [f"desired_{k}" for k in ("x", "y", "phi")] + [f"estimated_{k}" for k in ("x", "y", "phi")]
    + [f"a_hat_{i}" for i in range(1, 5)])


class ControllerLink:
    """One Controller.fmu instance, initialized at ``start_time`` with ``parameters``.

    ``step`` sets the 20 sensor inputs, takes one communication step of ``period`` and returns
    the outputs in :data:`OUTPUT_NAMES` order (torques first). FMI errors raise
    :class:`fmus.master.CoSimulationError` naming the call and the time.
    """

    def __init__(self, fmu_path: Path | str, period: float, parameters: Mapping[str, object] | None = None,
                 start_time: float = 0.0, cache: Path | None = None, warm_up: bool = True):
        fmu_path = Path(fmu_path)
        unzipdir = extracted(fmu_path, cache)
        description = read_model_description(str(unzipdir))
        self.component = c = Component("Controller", fmu_path, unzipdir, description)
        self._description = description  # Component.description is typed object
        names = {v.name for v in description.modelVariables}
        missing = [n for n in INPUT_NAMES + OUTPUT_NAMES if n not in names]
        if missing:
            raise ValueError(f"{fmu_path}: not a coflex Controller.fmu, variables {missing} missing")
        self.period = float(period)
        self.start_time = float(start_time)
        self.samples = 0
        values = {"sample_period": self.period, **(parameters or {})}
        c.instantiate()
        try:
            c.call("setupExperiment", None, self.start_time)
            for name, value in values.items():
                if name not in c.variables:
                    raise ValueError(f"Controller parameter {name!r} unknown")
                c.set(name, value)
            c.call("enterInitializationMode")
            c.call("exitInitializationMode")
        except Exception:
            self.close()
            raise
        c.bind()
        self._inputs = [c.variables[n].valueReference for n in INPUT_NAMES]
        self._outputs = [c.variables[n].valueReference for n in OUTPUT_NAMES]
        self._input_refs, self._output_refs = ValueReferences(self._inputs), ValueReferences(self._outputs)
        self._input_values = np.zeros(len(INPUT_NAMES))
        self._output_values = np.zeros(len(OUTPUT_NAMES))
        if warm_up:
            self._warm_up()

    def _warm_up(self) -> None:
        """One sample at the testbed's initial angles, then back to the initialized state
        (FMI get/set FMU state): the controller's first real cycle then costs what every
        other does, instead of building its model and compiling its kinematics."""
        c = self.component
        state = c.call("getFMUstate")
        theta = [math.radians(INITIAL_JOINT_ANGLES_DEG[n]) for n in range(1, 7)]
        c.call("setReal", self._inputs, theta + [0.0] * (len(INPUT_NAMES) - 6))
        c.call("doStep", self.start_time, self.period, False)
        c.call("setFMUstate", state)
        c.call("freeFMUstate", state)

    @property
    def time(self) -> float:
        """The next communication point: t0 + n h, never a running sum."""
        return self.start_time + self.samples * self.period

    @property
    def guid(self) -> str:
        return self._description.guid

    def step(self, sensors: np.ndarray) -> np.ndarray:
        """Outputs after one sample on ``sensors`` (theta 1-6, omega 1-6, strain 1-8)."""
        c = self.component
        self._input_values[:] = sensors
        c.time = self.time
        c.set_real(self._input_refs, self._input_values.ctypes.data)
        c.do_step(c.time, self.period, True)
        self.samples += 1
        c.get_real(self._output_refs, self._output_values.ctypes.data)
        return self._output_values.copy()

    def close(self) -> None:
        self.component.free()


__all__ = ["INPUT_NAMES", "OUTPUT_NAMES", "CoSimulationError", "ControllerLink"]
