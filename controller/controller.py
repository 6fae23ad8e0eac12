"""The passivity-based adaptive controller of the paper as a sampled component.

:class:`Controller` builds the law's parameters once from its :class:`ControllerConfig`,
runs the chosen implementation of :mod:`controller.law` and turns its flat outputs into a
:class:`ControllerOutput`; it checks the measurements and names a bad one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..plant.jit import vector_problem, writable_vector
from . import law as law_module
from .config import ControllerConfig, true_payload_parameters
from .errors import ConfigurationError, ControllerError
from .estimation import PayloadEstimator
from .law import (
    I_OMEGA,
    I_POSE,
    I_RATE,
    I_STRAIN,
    I_THETA,
    INPUTS,
    NOT_FINITE,
    O_A_HAT,
    O_DESIRED,
    O_FRICTION,
    O_RHO,
    O_RHO_MU,
    O_RHO_RATE,
    O_S_MU,
    O_SATURATED,
    O_TAU,
    O_TAU_HAT,
    OUTPUTS,
    S_SAMPLES,
)


@dataclass(frozen=True)
class Measurements:
    """What the controller receives each sample (testbed.md signal names and units).

    ``payload_pose`` / ``payload_rate`` are only read with the ideal payload sensor.
    """

    theta: np.ndarray
    omega: np.ndarray
    strain: np.ndarray
    payload_pose: np.ndarray | None = None
    payload_rate: np.ndarray | None = None


@dataclass(frozen=True)
class ControllerOutput:
    """Joint torques (N m, joints 1..6, saturated) and diagnostics of one sample."""

    time: float
    tau: np.ndarray
    tau_hat: np.ndarray  # task-space control input (eq. 22), conjugate to rho
    desired_pose: np.ndarray
    estimated_pose: np.ndarray
    estimated_rate: np.ndarray
    mu_pose: np.ndarray
    s_mu: np.ndarray
    a_hat: np.ndarray  # the estimate used for this sample's torques
    saturated: bool
    friction: np.ndarray  # theta_f_hat used (Coulomb of joints 1..6, then viscous; 0 without adapt_friction)


class Controller:
    """Sampled controller; call :meth:`step` once per ``config.sample_period``."""

    def __init__(self, config: ControllerConfig | None = None):
        self.config = ControllerConfig() if config is None else config
        self.parameters = law_module.law_parameters(self.config)
        self.law: law_module.Law = law_module.IMPLEMENTATIONS[self.config.implementation](
            self.parameters, self.config.trajectory)
        self._inputs = np.zeros(INPUTS)
        self._out = np.zeros(OUTPUTS)
        self._checked_layout: np.ndarray | None = None

    # -- the gains, for inspection -------------------------------------------------------
    @property
    def a_true(self) -> np.ndarray:
        return true_payload_parameters()

    @property
    def lambda_gain(self) -> np.ndarray:
        return self.parameters.lambda_gain * np.eye(3)

    @property
    def feedback(self) -> np.ndarray:
        return self.parameters.feedback.copy()

    @property
    def gamma(self) -> np.ndarray:
        return np.diag(self.parameters.gamma)

    def estimator(self) -> PayloadEstimator:
        """A separate estimator with this controller's parameters (its own state)."""
        return PayloadEstimator(self.parameters.estimator)

    # -- state --------------------------------------------------------------------------
    def reset(self) -> None:
        self.law.reset()

    @property
    def a_hat(self) -> np.ndarray:
        """The current estimate of a = (m, c_x, c_y, J_zz) (a view of the law's state)."""
        return self.law.a_hat

    @property
    def friction(self) -> np.ndarray:
        """The current theta_f_hat: Coulomb (N m) of joints 1..6, then viscous (N m s/rad) (a view)."""
        return self.law.friction

    @property
    def samples(self) -> int:
        return self.law.samples

    @property
    def time(self) -> float:
        return self.samples * self.config.sample_period

    def get_state(self) -> np.ndarray:
        """a_hat, the sample count, the estimator's state, theta_f_hat and the prediction's memory
        (the last joint rates and torques), as one flat array (``controller.law.state_offsets``)."""
        return self.law.get_state()

    def set_state(self, data) -> None:
        data = np.asarray(data, dtype=float)
        expected = self.law.state.shape
        if data.shape != expected or not np.isfinite(data).all() or data[S_SAMPLES] != round(data[S_SAMPLES]):
            raise ConfigurationError(f"controller state of shape {data.shape}: expected {expected}, finite, "
                                     "with a whole sample count at index 4")
        self.law.set_state(data)

    # -- one sample -----------------------------------------------------------------------
    def step(self, measurements: Measurements) -> ControllerOutput:
        """One sample. Non-finite measurements raise :class:`ControllerError` and leave the
        controller's state untouched (the caller decides: hold, or zero torque)."""
        ideal = self.config.ideal_payload_sensor
        inputs = self._inputs
        inputs[I_THETA:I_THETA + 6] = measurements.theta
        inputs[I_OMEGA:I_OMEGA + 6] = measurements.omega
        inputs[I_STRAIN:I_STRAIN + 8] = measurements.strain
        if ideal:
            if measurements.payload_pose is None or measurements.payload_rate is None:
                raise ConfigurationError("ideal_payload_sensor is on but the measurements carry no "
                                         "payload_pose / payload_rate")
            inputs[I_POSE:I_POSE + 3] = measurements.payload_pose
            inputs[I_RATE:I_RATE + 3] = measurements.payload_rate
        t = self.time
        v = self.step_flat(inputs).copy()
        return ControllerOutput(t, v[O_TAU:O_TAU + 6], v[O_TAU_HAT:O_TAU_HAT + 3], v[O_DESIRED:O_DESIRED + 3],
                                v[O_RHO:O_RHO + 3], v[O_RHO_RATE:O_RHO_RATE + 3], v[O_RHO_MU:O_RHO_MU + 3],
                                v[O_S_MU:O_S_MU + 3], v[O_A_HAT:O_A_HAT + 4], bool(v[O_SATURATED]),
                                v[O_FRICTION:O_FRICTION + 12])

    def step_flat(self, inputs: np.ndarray) -> np.ndarray:
        """One sample on the flat inputs of :mod:`controller.law` (theta, omega, strain, then
        the payload pose and rate, read only with ``ideal_payload_sensor``; float64), giving its
        flat outputs (``O_TAU`` ...): :meth:`step` without its data types, for the FMU's hot
        loop. The returned array is the controller's own, overwritten by the next sample."""
        ideal = self.config.ideal_payload_sensor
        if self.law.step(self.time, inputs, ideal, self._out) == NOT_FINITE:
            _raise_not_finite(inputs, ideal)
        return self._out

    def load_kernels(self, layout: np.ndarray, target: np.ndarray) -> None:
        """Load :meth:`step_into`'s compiled code now, where the law is compiled (the FMU's
        initialization): its first sample then takes as long as the others."""
        self.law.load_kernels(self._inputs, self._out, layout, target)

    def step_into(self, inputs: np.ndarray, layout: np.ndarray, target: np.ndarray) -> None:
        """:meth:`step_flat` with its outputs ``[layout]`` (int64) written into ``target``
        (float64) in the same compiled call where the law is compiled: the FMU's hot loop."""
        if layout is not self._checked_layout:  # checked once per layout: compiled code writes through it
            if not (layout.dtype == np.int64 and layout.ndim == 1 and np.all((layout >= 0) & (layout < OUTPUTS))):
                raise ConfigurationError(f"layout {layout!r}: expected int64 indices of the law's {OUTPUTS} outputs")
            self._checked_layout = layout
        if not writable_vector(target, layout.shape[0]):
            raise ConfigurationError(vector_problem(target, layout.shape[0], "target"))
        ideal = self.config.ideal_payload_sensor
        if self.law.step_into(self.time, inputs, ideal, self._out, layout, target) == NOT_FINITE:
            _raise_not_finite(inputs, ideal)


def _raise_not_finite(inputs: np.ndarray, ideal: bool) -> None:
    names: tuple[tuple[str, int, int], ...] = (("theta", I_THETA, 6), ("omega", I_OMEGA, 6), ("strain", I_STRAIN, 8))
    if ideal:
        names += (("payload_pose", I_POSE, 3), ("payload_rate", I_RATE, 3))
    for name, start, size in names:
        values = inputs[start:start + size].tolist()
        if not all(map(math.isfinite, values)):
            raise ControllerError(f"non-finite {name} measurement: {values}")
    raise ControllerError("non-finite measurement")  # unreachable: the law found one


__all__ = ["Controller", "ControllerOutput", "Measurements"]
