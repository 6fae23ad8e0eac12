"""The plant: the testbed's closed-chain flexible dynamics behind a small stepping interface.

``Plant.step(dt, tau)`` advances with the joint torques held (zero-order hold) by the
error-controlled Rosenbrock-W integrator of :mod:`plant.kernel`; ``outputs()`` returns the
signals of testbed.md's signal table; ``get_state()`` / ``set_state()`` restore everything,
including the integrator's step size, so a rolled-back run repeats bit for bit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from . import kernel
from .errors import ConfigurationError, ParameterError, StepError
from .model import Model, build_model
from .parameters import PlantParameters
from .testbed import default_parameters

# the first internal step; later ones come from the error control
INITIAL_STEP = 2.5e-4
MAX_INTERNAL_STEPS = 200_000


@dataclass(frozen=True)
class PlantOutputs:
    """The plant's signals at one instant (testbed.md "Signals"), in SI units.

    theta / omega are in joint order 1..6, strain in gauge order 1..8 (B1, B2, B5, B4).
    ``closure_error`` is arm 1's payload pose minus arm 2's (m, m, rad); ``energy`` is
    the mechanical (kinetic plus elastic) energy in J.
    """

    time: float
    theta: np.ndarray
    omega: np.ndarray
    strain: np.ndarray
    payload_pose: np.ndarray
    payload_rate: np.ndarray
    closure_error: np.ndarray
    energy: float


@dataclass
class PlantState:
    """Everything needed to continue a run exactly: time, z, z', step size, counters."""

    time: float
    z: np.ndarray
    z_rate: np.ndarray
    step_size: float
    counters: np.ndarray = field(default_factory=lambda: np.zeros(4, dtype=np.int64))

    def copy(self) -> PlantState:
        return PlantState(self.time, self.z.copy(), self.z_rate.copy(), self.step_size, self.counters.copy())

    def to_array(self) -> np.ndarray:
        """A flat float64 array (for FMU state serialization)."""
        return np.concatenate(([self.time, self.step_size], self.z, self.z_rate,
                               self.counters.astype(np.float64)))

    @classmethod
    def from_array(cls, data: np.ndarray, dof: int) -> PlantState:
        data = np.asarray(data, dtype=np.float64)
        if data.shape != (2 + 2 * dof + 4,):
            raise ParameterError(f"plant state of shape {data.shape}: expected ({2 + 2 * dof + 4},) "
                                 f"for {dof} degrees of freedom")
        return cls(float(data[0]), data[2:2 + dof].copy(), data[2 + dof:2 + 2 * dof].copy(),
                   float(data[1]), data[2 + 2 * dof:].astype(np.int64))


class Plant:
    """Two flexible three-joint arms holding one rigid payload (testbed.md).

    Generalized coordinates z = (x, y, phi, q_B1, q_B2, q_B5, q_B4): the payload pose and
    each beam's modal coordinates (tip deflections in m). The joint angles follow from
    them exactly, so the loop closes at every output.
    """

    def __init__(self, parameters: PlantParameters | None = None):
        self.parameters = default_parameters() if parameters is None else parameters
        self.model: Model = build_model(self.parameters)
        self._args = self.model.kernel_args()
        self._work = kernel.workspace(self.model.n, self.model.gauss_s.shape[1])
        self._stiffness, self._damping = kernel.elastic_matrices(self.model.n, self.model.stiffness,
                                                                  self.model.damping)
        self._zero_torque = np.zeros(6)
        self._scratch_mass = np.zeros((self.dof, self.dof))
        self._scratch_force = np.zeros(self.dof)
        self._state: PlantState
        self.reset()

    # -- state ------------------------------------------------------------------------------
    @property
    def dof(self) -> int:
        return self.model.dof

    @property
    def time(self) -> float:
        return self._state.time

    @property
    def counters(self) -> dict[str, int]:
        """Right-hand-side evaluations, accepted / rejected steps, W factorizations."""
        c = self._state.counters
        return {"rhs_evaluations": int(c[0]), "steps": int(c[1]), "rejected_steps": int(c[2]),
                "factorizations": int(c[3])}

    def reset(self, payload_pose=None, elastic=None, payload_rate=None, elastic_rate=None,
              time: float = 0.0) -> None:
        """A consistent state: the payload pose, elastic coordinates and their rates.

        Defaults: testbed.md's initial configuration at rest, beams undeformed.
        """
        n = self.model.n
        z = np.zeros(self.dof)
        v = np.zeros(self.dof)
        z[0:3] = self.parameters.initial_payload_pose if payload_pose is None else _vector(payload_pose, 3, "payload_pose")
        if elastic is not None:
            z[3:] = _vector(elastic, 4 * n, "elastic")
        if payload_rate is not None:
            v[0:3] = _vector(payload_rate, 3, "payload_rate")
        if elastic_rate is not None:
            v[3:] = _vector(elastic_rate, 4 * n, "elastic_rate")
        state = PlantState(float(time), z, v, INITIAL_STEP)
        self._evaluate(state.z, state.z_rate)  # raises ConfigurationError if out of reach
        self._state = state

    def get_state(self) -> PlantState:
        return self._state.copy()

    def set_state(self, state: PlantState) -> None:
        if state.z.shape != (self.dof,) or state.z_rate.shape != (self.dof,):
            raise ParameterError(f"state with z of shape {state.z.shape}: this plant has "
                                 f"{self.dof} degrees of freedom")
        self._state = state.copy()

    # -- stepping ---------------------------------------------------------------------------
    def step(self, dt: float, tau) -> None:
        """Advance by ``dt`` seconds with the joint torques ``tau`` (N m, joints 1..6) held."""
        if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0.0):
            raise ParameterError(f"dt = {dt!r}: must be a finite number of seconds > 0")
        tau = _vector(tau, 6, "tau")
        s = self._state
        p = self.parameters
        counters = s.counters.copy()
        z, v, status, h_next = kernel.advance(
            s.z, s.z_rate, float(dt), s.step_size, tau, p.rtol, p.atol_position, p.atol_velocity,
            MAX_INTERNAL_STEPS, counters, self._stiffness, self._damping, self.model.n,
            *self._args)
        if status != kernel.OK:
            theta = self.outputs().theta
            raise StepError(f"plant step of {dt} s failed: {kernel.STATUS_TEXT[status]}; elbow angles "
                            f"theta_2 = {math.degrees(theta[1]):.2f} deg, theta_5 = "
                            f"{math.degrees(theta[4]):.2f} deg (0 = fully stretched); the state is kept "
                            "from before the step", s.time)
        self._state = PlantState(s.time + dt, z, v, h_next, counters)

    # -- outputs ----------------------------------------------------------------------------
    def outputs(self) -> PlantOutputs:
        s = self._state
        # M(z) is needed here only for the energy: the kernel writes it into scratch arrays
        mass, _, theta, omega, closure = self._evaluate(s.z, s.z_rate, mass=self._scratch_mass,
                                                        force=self._scratch_force)
        n = self.model.n
        # (h/2) kappa at the two gauges of each beam: (4, 2, n) curvature rows times (4, n) q
        strain = (0.5 * self.parameters.beam_thickness
                  * np.matmul(self.model.gauge_curvature, s.z[3:].reshape(4, n, 1))).reshape(8)
        return PlantOutputs(
            time=s.time, theta=theta, omega=omega, strain=strain,
            payload_pose=s.z[0:3].copy(), payload_rate=s.z_rate[0:3].copy(),
            closure_error=closure, energy=self._energy(mass, s.z, s.z_rate))

    def mass_matrix(self, z=None) -> np.ndarray:
        """M(z), symmetric positive definite (default: the current configuration)."""
        z = self._state.z if z is None else _vector(z, self.dof, "z")
        return self._evaluate(z, np.zeros(self.dof))[0]

    def stiffness_matrix(self) -> np.ndarray:
        """The elastic stiffness in z (zero on the payload pose)."""
        return self._stiffness.copy()

    def damping_matrix(self) -> np.ndarray:
        return self._damping.copy()

    def joint_jacobian(self, z=None) -> np.ndarray:
        """d theta / d z (6 x dof) at z, joints in order 1..6."""
        z = self._state.z if z is None else _vector(z, self.dof, "z")
        return np.column_stack([self._evaluate(z, e)[3] for e in np.eye(self.dof)])

    def acceleration(self, tau, z=None, z_rate=None) -> np.ndarray:
        """z'' for the given torques at (z, z') (default: the current state)."""
        s = self._state
        z = s.z if z is None else _vector(z, self.dof, "z")
        v = s.z_rate if z_rate is None else _vector(z_rate, self.dof, "z_rate")
        mass, force, *_ = self._evaluate(z, v, _vector(tau, 6, "tau"))
        return np.linalg.solve(mass, force)

    def energy(self) -> float:
        s = self._state
        return self._energy(self.mass_matrix(), s.z, s.z_rate)

    # -- internals --------------------------------------------------------------------------
    def _energy(self, mass, z, v) -> float:
        return float(0.5 * v @ mass @ v + 0.5 * z @ self._stiffness @ z)

    def _evaluate(self, z, v, tau=None, mass=None, force=None):
        """The kernel's M(z) and generalized force at (z, z', tau) (into ``mass`` and ``force``
        if given), joint angles and rates and the closure error."""
        ndof = self.dof
        mass = np.zeros((ndof, ndof)) if mass is None else mass
        force = np.zeros(ndof) if force is None else force
        theta = np.zeros(6)
        omega = np.zeros(6)
        closure = np.zeros(3)
        tau = self._zero_torque if tau is None else tau
        ok = kernel.evaluate(np.ascontiguousarray(z, dtype=float), np.ascontiguousarray(v, dtype=float),
                             tau, self.model.n, *self._args, mass, force, theta, omega, closure,
                             self._work)
        if not ok:
            raise ConfigurationError(f"payload pose {np.asarray(z)[0:3].tolist()} with these elastic "
                                     "coordinates is outside the workspace: an arm cannot reach it "
                                     "(wrist distance from the shoulder beyond the arm's reach)")
        return mass, force, theta, omega, closure


def _vector(value, size: int, name: str) -> np.ndarray:
    array = np.asarray(value, dtype=np.float64).reshape(-1)
    if array.shape != (size,):
        raise ParameterError(f"{name} has {array.size} values: expected {size}")
    if not np.isfinite(array).all():
        raise ParameterError(f"{name} = {array.tolist()}: every value must be finite")
    return np.ascontiguousarray(array)


__all__ = ["Plant", "PlantOutputs", "PlantState"]
