"""The drive model both emulators share: the testbed's mechanics as its drives see them. The
plant (2 modes per beam by default), the sensor model between it and the frames, the joints'
torques as the drives apply them, and what happens when the plant cannot go on."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..plant import Plant, PlantError, SensorModel, Sensors, default_parameters
from ..plant.kernel import S_POSE, S_STRAIN, SIGNALS
from ..plant.testbed import CONTROL_PERIOD


@dataclass(frozen=True)
class Measurement:
    """What the sensors report at plant time ``time`` (sample ``index``), and the payload's pose there."""

    index: int
    time: float
    theta: np.ndarray
    omega: np.ndarray
    strain: np.ndarray
    payload_pose: np.ndarray


class PlantTwin:
    """The plant behind the drives, advanced with the torques the drives apply.

    ``failure`` is the plant's error once it has failed (a stretched elbow, a solver that
    gives up): it then stays where it was, and the emulator faults its drives."""

    def __init__(self, plant: Plant | None = None, sensor_model: SensorModel | None = None,
                 period: float = CONTROL_PERIOD):
        if not period > 0:
            raise ValueError(f"period = {period!r} s: must be > 0")
        self.plant = plant if plant is not None else Plant(default_parameters())
        self.sensors = Sensors(SensorModel.exact() if sensor_model is None else sensor_model)
        self.period = float(period)
        self.failure: str | None = None
        self._signals = np.empty(SIGNALS)
        # load the compiled kernels now, not in the first cycle
        self.plant.load_kernels()
        self.plant.outputs()
        self.plant.signals(self._signals)

    @property
    def time(self) -> float:
        return self.plant.time

    def step(self, dt: float, tau) -> str | None:
        """Advance ``dt`` with joint torques ``tau`` (N m, as commanded; the drives' resolution
        applies); the plant's error if it failed now."""
        if self.failure is not None:
            return None
        try:
            self.plant.step(dt, self.sensors.actuate(tau))
        except PlantError as error:
            self.failure = str(error)
            return self.failure
        return None

    def advance_to(self, t: float, tau: Callable[[], np.ndarray], stopping: Callable[[], bool] = lambda: False):
        """Advance to plant time ``t`` in steps of at most a period, with the torques ``tau()``
        gives before each; the plant's error if it failed on the way."""
        while t - self.plant.time > 1e-9 and self.failure is None and not stopping():
            error = self.step(min(self.period, t - self.plant.time), tau())
            if error is not None:
                return error
        return None

    def measure(self) -> Measurement:
        """The sensors' reading of the plant as it is now (their noise drawn for its sample)."""
        values = self.plant.signals(self._signals)
        index = round(self.plant.time / self.period)
        theta, omega, strain = self.sensors.measure(index, values[0:6], values[6:12], values[S_STRAIN:S_STRAIN + 8])
        return Measurement(index, self.plant.time, theta, omega, strain, values[S_POSE:S_POSE + 3].copy())
