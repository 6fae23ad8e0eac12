"""The plant: the testbed's closed-chain flexible dynamics behind a small stepping interface.

``Plant.step(dt, tau)`` advances with the joint torques held (zero-order hold) by the
error-controlled Rosenbrock-W integrator of :mod:`plant.integrator`, through the plant's
actuator model (:mod:`plant.actuators`: the torques act ``delay`` seconds after they are
given, scaled by the drives' torque-constant errors, against the joints' friction, which the
integrator integrates with the rest of the dynamics); ``outputs()`` returns the signals of
testbed.md's signal table; ``get_state()`` / ``set_state()`` restore everything, including
the coordinate chart, the integrator's step size and the torques still in transit, so a
rolled-back run repeats bit for bit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from . import chain, exponential, integrator, kernel
from .actuators import ActuatorModel
from .chain import Chart
from .errors import ConfigurationError, MechanismSingularityError, ParameterError, StepError
from .jit import load, vector_problem, writable_vector
from .model import Model, build_model
from .parameters import PlantParameters
from .testbed import ARM_BODIES, default_parameters

# the first internal step; later ones come from the error control
INITIAL_STEP = 2.5e-4
MAX_INTERNAL_STEPS = 200_000
COUNTERS = ("rhs_evaluations", "steps", "rejected_steps", "factorizations", "chart_changes", "exponential_steps",
            "linear_builds", "frictional_steps", "fast_steps")


@dataclass(frozen=True)
class PlantOutputs:
    """The plant's signals at one instant (testbed.md "Signals"), in SI units.

    theta / omega are in joint order 1..6, each angle within 180 deg of its value in the
    plant's initial configuration (``parameters.initial_payload_pose``), strain in gauge order
    1..8 (B1, B2, B5, B4), payload_phi on (-pi, pi]. ``closure_error`` is arm 1's payload pose minus
    arm 2's (m, m, rad); ``energy`` is the mechanical (kinetic plus elastic, plus end stops')
    energy in J.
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
    """Everything needed to continue a run exactly: time, the coordinates z, z' in ``chart``
    (:class:`plant.chain.Chart`), the step size, the counters, and the actuators' torques:
    ``applied`` (N m, joints 1..6, acting now) and ``pending`` (rows of the time a torque
    will act and its six values: given, not yet acting); ``linear``: the integrator's
    exponential step's linear part and the frictional step's reference mass matrix
    (:mod:`plant.exponential`; empty: none yet, built at the next step).

    A state built with ``chart=None`` is in the chart the plant is in when it is set
    (for perturbing z of a state taken with :meth:`Plant.get_state`).
    """

    time: float
    z: np.ndarray
    z_rate: np.ndarray
    step_size: float
    counters: np.ndarray = field(default_factory=lambda: np.zeros(len(COUNTERS), dtype=np.int64))
    chart: Chart | None = None
    applied: np.ndarray = field(default_factory=lambda: np.zeros(6))
    pending: np.ndarray = field(default_factory=lambda: np.zeros((0, 7)))
    linear: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def copy(self) -> PlantState:
        return PlantState(self.time, self.z.copy(), self.z_rate.copy(), self.step_size, self.counters.copy(),
                          self.chart, self.applied.copy(), self.pending.copy(), self.linear.copy())

    def to_array(self) -> np.ndarray:
        """A flat float64 array (for FMU state serialization); the chart must be known."""
        if self.chart is None:
            raise ParameterError("a plant state without its chart cannot be serialized: take it from "
                                 "Plant.get_state()")
        chart_ = self.chart
        pending = np.asarray(self.pending, dtype=np.float64).reshape(-1, 7)
        linear = np.asarray(self.linear, dtype=np.float64).ravel()
        return np.concatenate(([self.time, self.step_size, chart_.pivot, chart_.branch, chart_.second_branch],
                               self.z, self.z_rate, self.counters.astype(np.float64), self.applied,
                               [len(pending)], pending.ravel(), [len(linear)], linear))

    @classmethod
    def from_array(cls, data: np.ndarray, dof: int) -> PlantState:
        data = np.asarray(data, dtype=np.float64)
        fixed = 5 + 2 * dof + len(COUNTERS)
        count = int(data[fixed + 6]) if data.ndim == 1 and data.size > fixed + 6 else -1
        end = fixed + 7 + 7 * count
        size = int(data[end]) if count >= 0 and data.size > end else -1
        sizes = (0, exponential.linear_size(dof), exponential.legacy_linear_size(dof))
        if count < 0 or size not in sizes or data.shape != (end + 1 + size,):
            raise ParameterError(f"plant state of shape {data.shape}: expected ({fixed + 8} + 7 x the torques in "
                                 f"transit + the linear part's 0 or {exponential.linear_size(dof)},) for {dof} "
                                 "degrees of freedom")
        return cls(float(data[0]), data[5:5 + dof].copy(), data[5 + dof:5 + 2 * dof].copy(), float(data[1]),
                   data[5 + 2 * dof:fixed].astype(np.int64), Chart(int(data[2]), int(data[3]), int(data[4])),
                   data[fixed:fixed + 6].copy(), data[fixed + 7:end].reshape(count, 7).copy(),
                   exponential.current_linear(data[end + 1:].copy(), dof))


class Plant:
    """Two flexible three-joint arms holding one rigid payload (testbed.md).

    Generalized coordinates z = (three coordinates of the chart, q_B1, q_B2, q_B5, q_B4): each
    beam's modal coordinates (tip deflections in m) after three that depend on the coordinate
    chart (:mod:`plant.chain`, ``get_state().chart``, :meth:`coordinate_names`): the payload
    pose (x, y, phi) wherever both elbows are well bent, else three joint angles of the loop.
    The other joint angles follow in closed form, so the loop closes at every output. The
    plant changes charts between integration steps, before the current one degenerates.
    """

    def __init__(self, parameters: PlantParameters | None = None, actuators: ActuatorModel | None = None):
        self.parameters = default_parameters() if parameters is None else parameters
        self.actuators = ActuatorModel.ideal() if actuators is None else actuators
        if not isinstance(self.actuators, ActuatorModel):
            raise ParameterError(f"actuators = {self.actuators!r}: expected a plant.ActuatorModel")
        self.model: Model = build_model(self.parameters)
        p = self.parameters
        self._packed = chain.pack(chain.chain_model(self.model, p.joint_limits, p.joint_stop_stiffness,
                                                    p.joint_stop_damping, self._initial_angles(), self.actuators))
        # step_in_place's settings (plant.integrator): read from the parameters and actuators here, once
        self._settings = np.zeros(integrator.SETTINGS)
        self._settings[:6] = self.actuators.torque_gains
        self._settings[integrator.DELAY] = self.actuators.delay
        self._settings[integrator.RTOL] = p.rtol
        self._settings[integrator.ATOL_POSITION] = p.atol_position
        self._settings[integrator.ATOL_VELOCITY] = p.atol_velocity
        self._stiffness, self._damping = kernel.packed_elastic_matrices(self._packed)
        # (h/2) kappa at the two gauges of each beam, (4, 2, n): strain from the modal coordinates
        self._strain_matrix = np.ascontiguousarray(self.model.strain_matrix)
        self._zero_torque = np.zeros(6)
        self._zero_rate = np.zeros(self.dof)
        self._no_signals = np.zeros(0)
        # the state, stepped in place (plant.integrator.step_in_place): time, step size, chart, z,
        # z', the torques acting and in transit (rows of _pending), the counters, the linear part
        self._live = np.zeros(integrator.state_size(self.dof))
        z0 = integrator.STATE_HEADER
        self._z = self._live[z0:z0 + self.dof]
        self._v = self._live[z0 + self.dof:z0 + 2 * self.dof]
        self._applied = self._live[z0 + 2 * self.dof:]
        self._pending = np.zeros((2, 7))
        self._counters = np.zeros(len(COUNTERS), dtype=np.int64)
        self._linear = np.zeros(exponential.linear_size(self.dof) if self.parameters.exponential_step else 0)
        self._chart_key: tuple = ()
        self._chart: Chart
        # the integrator's last evaluation, valid for the live state while marked so (memo[0])
        self._memo = np.zeros(kernel.memo_size(self.dof))
        # the exponential step's phi-functions and the frictional step's modal basis, for the
        # linear part of the state they were built from (cleared wherever that part is replaced)
        self._phi_cache = np.zeros(integrator.cache_size(self.dof))
        self.reset()

    # -- state ------------------------------------------------------------------------------
    @property
    def dof(self) -> int:
        return self.model.dof

    @property
    def time(self) -> float:
        return float(self._live[integrator.TIME])

    @property
    def chart(self) -> Chart:
        """The coordinate chart z is expressed in."""
        live = self._live
        key = (live[integrator.PIVOT], live[integrator.BRANCH], live[integrator.SECOND_BRANCH])
        if key != self._chart_key:
            self._chart_key = key
            self._chart = _chart(*key)
        return self._chart

    @property
    def counters(self) -> dict[str, int]:
        """Right-hand-side evaluations, accepted / rejected steps, W factorizations, chart changes."""
        return {name: int(value) for name, value in zip(COUNTERS, self._counters)}

    def coordinate_names(self) -> list[str]:
        """What each entry of z means in the current chart: payload_x, payload_y, payload_phi
        (m, rad) or theta_j (rad), then q_<body>_<mode> (m)."""
        modes = [f"q_{body}_{k}" for arm in ARM_BODIES for body in arm for k in range(1, self.model.n + 1)]
        return list(self.chart.coordinates) + modes

    def reset(self, payload_pose=None, elastic=None, payload_rate=None, elastic_rate=None,
              time: float = 0.0) -> None:
        """A consistent state: the payload pose, elastic coordinates and their rates, each
        arm's elbow on the side ``parameters.elbow_signs`` says.

        Defaults: testbed.md's initial configuration at rest, beams undeformed.
        """
        n = self.model.n
        pose = (np.array(self.parameters.initial_payload_pose, dtype=float) if payload_pose is None
                else _vector(payload_pose, 3, "payload_pose"))
        q = np.zeros(4 * n) if elastic is None else _vector(elastic, 4 * n, "elastic")
        pose_rate = np.zeros(3) if payload_rate is None else _vector(payload_rate, 3, "payload_rate")
        q_rate = np.zeros(4 * n) if elastic_rate is None else _vector(elastic_rate, 4 * n, "elastic_rate")
        z = np.zeros(self.dof)
        v = np.zeros(self.dof)
        status, arm, pivot, branch, second_branch, theta, sines = chain.from_payload(
            self._packed, pose, pose_rate, q, q_rate, np.array(self.parameters.elbow_signs, dtype=float), z, v)
        where = f"payload pose {pose.tolist()} with these elastic coordinates"
        if status == 1:
            raise ConfigurationError(f"{where} is outside the workspace: arm {arm + 1} cannot reach it "
                                     "(wrist distance from the shoulder beyond the arm's reach)")
        if status == 2:
            raise ConfigurationError(f"{where}: arm {arm + 1} is fully stretched or folded there, so the "
                                     f"payload rate {pose_rate.tolist()} does not determine its joint rates")
        if status == 3:
            raise ConfigurationError(f"{where}: {_mechanism_text(_joint_order(theta), sines)}")
        chart_ = _chart(pivot, branch, second_branch)
        self._snapshot(z, v, chart_)  # raises ConfigurationError if it cannot close
        self._write(float(time), z, v, INITIAL_STEP, chart_)

    def set_chart(self, pivot: int) -> None:
        """Express the current state in another chart: 0 the payload pose, 1..6 the joint chart
        with that pivot joint; the physical state does not change. Refused where that chart is
        singular (an elbow, for the payload chart, or the pivot stretched or folded)."""
        if pivot not in range(7):
            raise ParameterError(f"pivot = {pivot!r}: expected 0 (the payload chart) or a joint number 1..6")
        _, _, values, _, sines = self._snapshot(self._z, self._v, self.chart)
        code = chain.PAYLOAD if pivot == 0 else pivot - 1
        if chain.chart_measure(code, sines) < chain.MECHANISM_SINGULAR_BELOW:
            raise ConfigurationError(f"the chart {pivot} is singular here: turning sines at joints 1..6 "
                                     f"{np.round(sines, 4).tolist()}")
        chart_ = _chart(code, *chain.chart_branches(code, sines))
        z = self._z.copy()
        v = self._v.copy()
        if pivot == 0:
            z[0:3] = values[kernel.POSE:kernel.POSE + 3]
            v[0:3] = values[kernel.RATE:kernel.RATE + 3]
        else:
            joints = [j - 1 for j in chart_.independent_joints]
            z[0:3] = values[kernel.THETA:kernel.THETA + 6][joints]
            v[0:3] = values[kernel.OMEGA:kernel.OMEGA + 6][joints]
        self._snapshot(z, v, chart_)
        live = self._live
        self._write(self.time, z, v, float(live[integrator.STEP_SIZE]), chart_, self._counters.copy(),
                    self._applied.copy(), self._pending[:int(live[integrator.PENDING])].copy())
        # the linear part was in the chart before: rebuilt

    def get_state(self) -> PlantState:
        live = self._live
        return PlantState(self.time, self._z.copy(), self._v.copy(), float(live[integrator.STEP_SIZE]),
                          self._counters.copy(), self.chart, self._applied.copy(),
                          self._pending[:int(live[integrator.PENDING])].copy(), self._linear.copy())

    def set_state(self, state: PlantState) -> None:
        if state.z.shape != (self.dof,) or state.z_rate.shape != (self.dof,):
            raise ParameterError(f"state with z of shape {state.z.shape}: this plant has "
                                 f"{self.dof} degrees of freedom")
        chart_ = self.chart if state.chart is None else state.chart
        if not (isinstance(chart_, Chart) and chart_.pivot in range(7) and chart_.branch in (-1, 1)
                and chart_.second_branch in ((-1, 1) if chart_.pivot == 0 else (0,))):
            raise ParameterError(f"state with chart {chart_!r}: expected Chart(0, +-1, +-1) (the payload "
                                 "pose) or Chart(pivot 1..6, +-1)")
        counters = np.zeros(len(COUNTERS), dtype=np.int64)
        counters[:min(len(COUNTERS), state.counters.size)] = state.counters[:len(COUNTERS)]
        applied = _vector(state.applied, 6, "applied")
        pending = np.array(state.pending, dtype=float).reshape(-1, 7)
        linear = exponential.current_linear(np.array(state.linear, dtype=float).reshape(-1), self.dof)
        if linear.size not in (0, exponential.linear_size(self.dof)):
            raise ParameterError(f"state with a linear part of {linear.size} values: expected 0 or "
                                 f"{exponential.linear_size(self.dof)}")
        if state.chart is None or chart_ != state.chart:
            linear = np.zeros(0)  # z perturbed in another chart's terms: the linear part is rebuilt
        self._write(float(state.time), np.asarray(state.z, dtype=float), np.asarray(state.z_rate, dtype=float),
                    float(state.step_size), chart_, counters, applied, pending, linear)

    def _write(self, time: float, z, v, step_size: float, chart_: Chart, counters=None, applied=None,
               pending=None, linear=None) -> None:
        """The live state from its parts (defaults: zero counters and torques, none in transit,
        no linear part: it is built at the next step); the memo and the phi-functions no longer
        hold for it."""
        live = self._live
        live[integrator.TIME] = time
        live[integrator.STEP_SIZE] = step_size
        live[integrator.PIVOT] = chart_.pivot - 1  # the kernel's pivot code (chain.PAYLOAD = -1)
        live[integrator.BRANCH] = chart_.branch
        live[integrator.SECOND_BRANCH] = chart_.second_branch
        self._z[:] = z
        self._v[:] = v
        self._applied[:] = 0.0 if applied is None else applied
        rows = 0 if pending is None else len(pending)
        if rows >= len(self._pending):
            self._pending = np.zeros((rows + 1, 7))
        if rows:
            self._pending[:rows] = pending
        live[integrator.PENDING] = rows
        self._counters[:] = 0 if counters is None else counters
        if self._linear.size:
            self._linear[:] = linear if linear is not None and linear.size else 0.0
        self._memo[0] = 0.0
        self._phi_cache[:] = 0.0

    # -- stepping ---------------------------------------------------------------------------
    def step(self, dt: float, tau, signals: np.ndarray | None = None) -> None:
        """Advance by ``dt`` seconds with the joint torques ``tau`` (N m, joints 1..6) given
        now and held, acting through the actuator model: from ``actuators.delay`` seconds on
        (until then the torques given before act), scaled by the torque-constant errors.

        ``signals``: a float64 vector of ``plant.kernel.SIGNALS`` that :meth:`signals` at the
        step's end is written into, in the same compiled call (a loop's step and read)."""
        if not (type(dt) is float and 0.0 < dt < math.inf):  # else check and convert
            if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0.0):
                raise ParameterError(f"dt = {dt!r}: must be a finite number of seconds > 0")
            dt = float(dt)
        if not (type(tau) is np.ndarray and tau.dtype == np.float64 and tau.shape == (6,)
                and tau.flags.c_contiguous):  # else convert and check (the kernel checks finiteness)
            tau = _vector(tau, 6, "tau")
        if signals is None:
            out = self._no_signals
        elif writable_vector(signals, kernel.SIGNALS):
            out = signals
        else:
            raise ParameterError(vector_problem(signals, kernel.SIGNALS, "signals"))
        status = integrator.step_in_place(self._packed, self._live, self._pending, tau, dt, self._settings,
                                          MAX_INTERNAL_STEPS, self._counters, self._memo, self._linear, self._phi_cache,
                                          self._strain_matrix, out)
        if status != kernel.OK:
            if status == integrator.PENDING_FULL:  # another torque in transit: room for it, then the step
                self._pending = np.concatenate((self._pending, np.zeros_like(self._pending)))
                return self.step(dt, tau, signals)
            if status == integrator.SIGNALS_LEFT:
                self.signals(out)
                return None
            self._phi_cache[:] = 0.0  # it may hold a linear part the state does not
            if status == integrator.NOT_FINITE_TORQUE:
                _vector(tau, 6, "tau")  # raises, naming the values
            raise self._step_error(status, dt)

    def load_kernels(self) -> None:
        """Load the step's compiled code now (from numba's cache, else compiling it), so that the
        first step takes as long as the others: for an FMU's initialization, or a loop with a
        deadline."""
        load(integrator.step_in_place, self._packed, self._live, self._pending, self._zero_torque, 0.002,
             self._settings, MAX_INTERNAL_STEPS, self._counters, self._memo, self._linear, self._phi_cache,
             self._strain_matrix, self._no_signals)

    # -- outputs ----------------------------------------------------------------------------
    def outputs(self) -> PlantOutputs:
        values = self._output_values()
        signals = self.signals()
        return PlantOutputs(time=self.time, theta=signals[kernel.S_THETA:kernel.S_THETA + 6],
                            omega=signals[kernel.S_THETA + 6:kernel.S_THETA + 12],
                            strain=signals[kernel.S_STRAIN:kernel.S_STRAIN + 8],
                            payload_pose=signals[kernel.S_POSE:kernel.S_POSE + 3],
                            payload_rate=signals[kernel.S_POSE + 3:kernel.S_POSE + 6],
                            closure_error=values[kernel.CLOSURE:kernel.CLOSURE + 3].copy(),
                            energy=float(values[kernel.ENERGY]))

    def signals(self, out: np.ndarray | None = None) -> np.ndarray:
        """The outputs as one vector (plant.kernel's signal layout: theta, omega, strain,
        payload pose and rate as in plant.signals.PLANT_OUTPUTS, then the closure error's
        norm in the plane and the energy), written into ``out`` when given: :meth:`outputs`
        in one compiled call, for loops that step the plant (its FMU)."""
        out = np.empty(kernel.SIGNALS) if out is None else out
        kernel.signal_vector(self._output_values(), self._z[3:], self._strain_matrix, out)
        return out

    def _output_values(self) -> np.ndarray:
        """The kernel's outputs at the current state: the step's last evaluation when valid."""
        if self._memo[0] == 1.0:
            return self._memo[-kernel.OUTPUTS:]
        return self._snapshot(self._z, self._v, self.chart)[2]

    def mass_matrix(self, z=None) -> np.ndarray:
        """M(z) in the current chart, symmetric positive definite (default: the current z)."""
        z = self._z if z is None else _vector(z, self.dof, "z")
        return self._snapshot(z, self._zero_rate, self.chart)[0].copy()

    def stiffness_matrix(self) -> np.ndarray:
        """The elastic stiffness in z (zero on the joint angles; the same in every chart)."""
        return self._stiffness.copy()

    def damping_matrix(self) -> np.ndarray:
        return self._damping.copy()

    def joint_jacobian(self, z=None) -> np.ndarray:
        """d theta / d z (6 x dof) at z in the current chart, joints in order 1..6."""
        z = self._z if z is None else _vector(z, self.dof, "z")
        return self._snapshot(z, self._zero_rate, self.chart)[3].copy()

    def acceleration(self, tau, z=None, z_rate=None) -> np.ndarray:
        """z'' for the given torques at (z, z') in the current chart (default: the current state)."""
        z = self._z if z is None else _vector(z, self.dof, "z")
        v = self._v if z_rate is None else _vector(z_rate, self.dof, "z_rate")
        mass, force, *_ = self._snapshot(z, v, self.chart, _vector(tau, 6, "tau"))
        return np.linalg.solve(mass, force)

    def energy(self) -> float:
        return self.outputs().energy

    # -- internals --------------------------------------------------------------------------
    def _initial_angles(self) -> np.ndarray | None:
        """Joint angles 1..6 at the initial payload pose (None if it is out of reach: reset
        will say so), the references the reported angles stay within pi of."""
        z = np.zeros(self.dof)
        status, _, _, _, _, theta, _ = chain.from_payload(
            chain.pack(chain.chain_model(self.model)), np.array(self.parameters.initial_payload_pose, dtype=float),
            np.zeros(3), np.zeros(4 * self.model.n), np.zeros(4 * self.model.n),
            np.array(self.parameters.elbow_signs, dtype=float), z, z.copy())
        return _joint_order(theta) if status == 0 else None

    def _snapshot(self, z, v, chart_: Chart, tau=None):
        """The kernel's (M, f(z, z', tau), outputs (plant.kernel's layout), d theta / dz,
        turning sines) at (z, z') in ``chart_``."""
        status, *values = kernel.snapshot(self._packed, chart_.pivot - 1, float(chart_.branch),
                                          float(chart_.second_branch),
                                          np.ascontiguousarray(z, dtype=float),
                                          np.ascontiguousarray(v, dtype=float),
                                          self._zero_torque if tau is None else tau)
        if status != kernel.OK:
            raise ConfigurationError(f"z = {np.asarray(z).tolist()} in the chart with pivot joint "
                                     f"{chart_.pivot}: {kernel.STATUS_TEXT[status]}")
        return values

    def _step_error(self, status: int, dt: float) -> StepError:
        _, _, values, _, sines = self._snapshot(self._z, self._v, self.chart)
        theta = values[kernel.THETA:kernel.THETA + 6]
        if status == kernel.MECHANISM_SINGULAR:
            return MechanismSingularityError(f"plant step of {dt} s stopped: {_mechanism_text(theta, sines)}; "
                                             "the state is kept from before the step", self.time, theta, sines)
        angles = ", ".join(f"{math.degrees(a):.2f}" for a in theta)
        return StepError(f"plant step of {dt} s failed: {kernel.STATUS_TEXT[status]}; elbow angles theta_2 = "
                         f"{math.degrees(theta[1]):.2f} deg, theta_5 = {math.degrees(theta[4]):.2f} deg (0 = fully "
                         f"stretched), joint angles theta_1..theta_6 = ({angles}) deg, coordinates "
                         f"{self.coordinate_names()[:3]}; the state is kept from before the step", self.time, theta)


def _chart(code: int, branch: float, second_branch: float) -> Chart:
    """The :class:`Chart` of the kernel's (pivot code, branch, second_branch)."""
    return Chart(0 if code == chain.PAYLOAD else int(code) + 1, int(branch), int(second_branch))


def _joint_order(theta_arms) -> np.ndarray:
    """Joint angles 1..6 from the two arms' angles (2 x 3, arm order)."""
    return np.array([theta_arms[0][0], theta_arms[0][1], theta_arms[0][2],
                     theta_arms[1][2], theta_arms[1][1], theta_arms[1][0]])


def _mechanism_text(theta, sines) -> str:
    """The mechanism singularity, naming both arms and their angles."""
    degrees = np.degrees(theta)
    return (f"{kernel.STATUS_TEXT[kernel.MECHANISM_SINGULAR]}: arm 1 (theta_1, theta_2, theta_3) = "
            f"({degrees[0]:.2f}, {degrees[1]:.2f}, {degrees[2]:.2f}) deg, arm 2 (theta_6, theta_5, theta_4) = "
            f"({degrees[5]:.2f}, {degrees[4]:.2f}, {degrees[3]:.2f}) deg (elbows theta_2, theta_5: 0 = "
            f"stretched, +-180 = folded); the loop runs within "
            f"{math.degrees(math.asin(min(1.0, float(np.max(np.abs(sines)))))):.3f} deg of straight or "
            "folded back at every joint")


def _vector(value, size: int, name: str) -> np.ndarray:
    array = np.asarray(value, dtype=np.float64).reshape(-1)
    if array.shape != (size,):
        raise ParameterError(f"{name} has {array.size} values: expected {size}")
    if not np.isfinite(array).all():
        raise ParameterError(f"{name} = {array.tolist()}: every value must be finite")
    return np.ascontiguousarray(array)


__all__ = ["Plant", "PlantOutputs", "PlantState"]
