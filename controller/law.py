"""The control law of the paper's Sec. 4-5, built once into a frozen parameter set and run
by either of two implementations behind one small protocol.

Per sample: desired trajectory; payload pose and rate (the estimator of
:mod:`controller.estimation`, or the ideal sensor); mu-tip pose and rate from the rigid
kinematics (eqs. 6-7); s_mu (15); nu, nu_r and its analytic derivative (13-14); the regressor
feedforward and feedback (16, 22); the load-shared joint torques (8), saturated; then the
adaptation law (23) over the sample period, optionally frozen while torques saturate and
projected onto bounds.

:class:`PythonLaw` writes the law equation by equation with numpy (the reference, and the one
that follows any trajectory callable); :class:`CompiledLaw` is the same law as one numba call
(:func:`law_step`, a tenth of the time, for the HIL loop). Both call the same compiled pieces:
the trajectory, P and dP/dt, W, the estimator and the plant's forward kinematics. Their matrix
products round differently (numpy's BLAS against plain loops), so they agree to rounding.

Both keep their state in one flat array (``a_hat``, the sample count, the estimator's state),
the layout of :meth:`get_state`, so that either can take the other's state.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from ..plant import testbed
from ..plant.kinematics import flatten, forward, take
from ..plant.model import build_model
from . import estimation, payload_model
from .config import ControllerConfig, adaptation_gain, feedback_gain, true_payload_parameters
from .estimation import EstimatorParameters, arm_order, estimate, unpack_estimator
from .payload_model import body_rate_map_into, regressor_into
from .trajectory import CircleTrajectory, circle

# the state: a_hat (4), the sample count, then the estimator's state
S_A_HAT, S_SAMPLES, S_ESTIMATOR = 0, 4, 5

# inputs: theta 1-6, omega 1-6, strain 1-8, then (ideal payload sensor) payload pose and rate
I_THETA, I_OMEGA, I_STRAIN, I_POSE, I_RATE = 0, 6, 12, 20, 23
INPUTS = 26

# outputs: tau (6), tau_hat, desired pose, rho, rho', rho_mu, s_mu (3 each), a_hat used (4), saturated
O_TAU, O_TAU_HAT, O_DESIRED, O_RHO, O_RHO_RATE, O_RHO_MU, O_S_MU, O_A_HAT, O_SATURATED = (
    0, 6, 9, 12, 15, 18, 21, 24, 28)
OUTPUTS = 29

OK, NOT_FINITE = 0, 1


class LawParameters(NamedTuple):
    """Every number the law uses, computed once from a :class:`ControllerConfig`."""

    estimator: EstimatorParameters
    mu: float
    shares: np.ndarray  # (2,) C1, C2
    lambda_gain: float  # Lambda = Omega_c 1 (Sec. 5)
    feedback: np.ndarray  # (3, 3) K_d
    gamma: np.ndarray  # (4,) the diagonal of Gamma
    adaptive: bool
    freeze_when_saturated: bool
    bounded: bool
    lower: np.ndarray  # (4,) bounds of a_hat's projection (used when bounded)
    upper: np.ndarray
    torque_limit: float
    period: float
    centre: np.ndarray  # (3,) the circle's rho_c
    radius: float
    trajectory_period: float
    a_initial: np.ndarray  # (4,) a_hat at reset


def law_parameters(config: ControllerConfig) -> LawParameters:
    """The law's parameter set for ``config``: gains, the controller's own modal model, the
    estimator, the trajectory's numbers."""
    c = config
    a_true = true_payload_parameters()
    feedback = feedback_gain(c.omega_c, a_true)
    gamma = (np.array(c.adaptation_gain, dtype=float) if c.adaptation_gain is not None
             else adaptation_gain(c.trajectory, c.omega_c, feedback))
    if c.mode == "pd":
        a0 = np.zeros(4)
    elif c.mode == "fixed":
        a0 = a_true
    else:
        a0 = np.zeros(4) if c.a_hat_initial is None else np.array(c.a_hat_initial, dtype=float)
    model = build_model(testbed.default_parameters(modes_per_beam=c.modes_per_beam))
    bounds = np.array(c.adaptation_bounds if c.adaptation_bounds is not None else [(-np.inf, np.inf)] * 4,
                      dtype=float)
    trajectory = c.trajectory if isinstance(c.trajectory, CircleTrajectory) else CircleTrajectory()
    return LawParameters(
        estimator=estimation.estimator_parameters(model, c.estimator, c.sample_period, c.observer_bandwidth_hz,
                                                  c.rate_filter_hz),
        mu=float(c.mu),
        shares=np.array(c.load_shares, dtype=float),
        lambda_gain=float(c.omega_c),
        feedback=np.ascontiguousarray(feedback),
        gamma=np.ascontiguousarray(gamma),
        adaptive=c.mode == "adaptive",
        freeze_when_saturated=bool(c.freeze_adaptation_when_saturated),
        bounded=c.adaptation_bounds is not None,
        lower=np.ascontiguousarray(bounds[:, 0]),
        upper=np.ascontiguousarray(bounds[:, 1]),
        torque_limit=float(c.torque_limit),
        period=float(c.sample_period),
        centre=np.array(trajectory.centre, dtype=float),
        radius=float(trajectory.radius),
        trajectory_period=float(trajectory.period),
        a_initial=np.ascontiguousarray(a0, dtype=float),
    )


def pack(parameters: LawParameters) -> np.ndarray:
    """The parameters as one flat float64 array for :func:`law_step_packed` (numba unboxes it in
    well under a microsecond): the modes per beam, then every field in declaration order."""
    modes = parameters.estimator.arms[0].tip_phi.shape[1]
    return np.array(flatten(parameters, [float(modes)]), dtype=np.float64)


@njit(cache=True)
def unpack(data):
    """The :class:`LawParameters` that :func:`pack` flattened into ``data`` (views into it)."""
    estimator, o = unpack_estimator(data, 1, int(data[0]))
    mu = data[o]
    shares, o = take(data, o + 1, 2, False)
    lambda_gain = data[o]
    feedback, o = take(data, o + 1, 9, False)
    gamma, o = take(data, o, 4, False)
    adaptive, freeze, bounded = data[o] != 0.0, data[o + 1] != 0.0, data[o + 2] != 0.0
    lower, o = take(data, o + 3, 4, False)
    upper, o = take(data, o, 4, False)
    torque_limit, period = data[o], data[o + 1]
    centre, o = take(data, o + 2, 3, False)
    radius, trajectory_period = data[o], data[o + 1]
    a_initial, o = take(data, o + 2, 4, False)
    return LawParameters(estimator, mu, shares, lambda_gain, feedback.reshape(3, 3), gamma, adaptive, freeze,
                         bounded, lower, upper, torque_limit, period, centre, radius, trajectory_period, a_initial)


def state_size(parameters: LawParameters) -> int:
    return S_ESTIMATOR + estimation.state_size(parameters.estimator.arms[0].tip_phi.shape[1])


@njit(cache=True)
def adapt(p, a_hat, gradient, saturated):
    """Eq. (23) over one period, a_hat' = -Gamma W^T P s_mu with the gradient W^T P s_mu;
    skipped while saturated if so set; clipped to the bounds (with a diagonal Gamma the
    projection in Gamma^-1's metric, which keeps the Lyapunov function from growing)."""
    if not p.adaptive or (saturated and p.freeze_when_saturated):
        return
    for i in range(4):
        value = a_hat[i] - p.period * p.gamma[i] * gradient[i]
        if p.bounded:
            value = min(max(value, p.lower[i]), p.upper[i])
        a_hat[i] = value


@njit(cache=True)
def law_step(t, p, state, inputs, ideal_payload_sensor, out):
    """One sample at time ``t``: fills ``out``, advances ``state``. Returns NOT_FINITE, with the
    state untouched, if a measurement is not finite."""
    for i in range(I_POSE + (6 if ideal_payload_sensor else 0)):
        if not math.isfinite(inputs[i]):
            return NOT_FINITE
    lam = p.lambda_gain
    desired_pose = np.empty(3)
    desired_rate = np.empty(3)
    desired_acceleration = np.empty(3)
    circle(t, p.centre, p.radius, p.trajectory_period, desired_pose, desired_rate, desired_acceleration)
    theta = np.empty((2, 3))
    omega = np.empty((2, 3))
    for k in range(3):  # each arm's joints in arm order: joints 1, 2, 3 and 6, 5, 4
        theta[0, k], theta[1, k] = inputs[I_THETA + k], inputs[I_THETA + 5 - k]
        omega[0, k], omega[1, k] = inputs[I_OMEGA + k], inputs[I_OMEGA + 5 - k]
    rho = np.empty(3)
    rho_rate = np.empty(3)
    elastic = np.empty(p.estimator.gauge_inverse.shape[0])
    estimate(p.estimator, state[S_ESTIMATOR:], theta, omega, inputs[I_STRAIN:I_STRAIN + 8], desired_pose[2],
             rho, rho_rate, elastic)
    if ideal_payload_sensor:
        for r in range(3):
            rho[r], rho_rate[r] = inputs[I_POSE + r], inputs[I_RATE + r]
    # the mu-tip pose and rate, eqs. (6)-(7), with the rigid Jacobians scaled by C_i
    shared = np.empty((2, 3, 3))
    rho_mu = np.empty(3)
    rho_mu_rate = np.empty(3)
    blend = np.zeros(3)
    blend_rate = np.zeros(3)
    pose = np.empty(3)
    jacobian = np.empty((3, 3))
    unused = np.empty((3, elastic.shape[0] // 2))
    for arm in range(2):
        forward(p.estimator.arms[arm], theta[arm], elastic, False, desired_pose[2], pose, jacobian, unused)
        for r in range(3):
            for c in range(3):
                shared[arm, r, c] = p.shares[arm] * jacobian[r, c]
                blend_rate[r] += shared[arm, r, c] * omega[arm, c]
            blend[r] += p.shares[arm] * pose[r]
    error = np.empty(3)
    error_rate = np.empty(3)
    for r in range(3):
        rho_mu[r] = p.mu * rho[r] + (1.0 - p.mu) * blend[r]
        rho_mu_rate[r] = p.mu * rho_rate[r] + (1.0 - p.mu) * blend_rate[r]
        error[r] = rho_mu[r] - desired_pose[r]
        error_rate[r] = rho_mu_rate[r] - desired_rate[r]
    error[2] = math.atan2(math.sin(error[2]), math.cos(error[2]))
    s_mu = np.empty(3)
    reference_rate = np.empty(3)
    reference_acceleration = np.empty(3)
    for r in range(3):
        s_mu[r] = error_rate[r] + lam * error[r]  # (15)
        reference_rate[r] = desired_rate[r] - lam * error[r]
        reference_acceleration[r] = desired_acceleration[r] - lam * error_rate[r]
    # (13)-(14): nu = P rho', nu_r = P rho_r', nu_r' = P' rho_r' + P rho_r''
    rate_map = np.empty((3, 3))
    rate_map_dot = np.empty((3, 3))
    body_rate_map_into(rho[2], rho_rate[2], rate_map, rate_map_dot)
    nu = rate_map @ rho_rate
    nu_r = rate_map @ reference_rate
    nu_r_dot = rate_map_dot @ reference_rate + rate_map @ reference_acceleration
    w = np.empty((3, 4))
    regressor_into(nu_r_dot, nu_r, nu, w)  # (16)
    a_hat = state[S_A_HAT:S_A_HAT + 4]
    for i in range(4):
        out[O_A_HAT + i] = a_hat[i]
    tau_hat = rate_map.T @ (w @ a_hat) - p.feedback @ s_mu  # (22)
    saturated = False
    for arm in range(2):  # (8): tau_i = C_i J_itheta^T tau_hat, in joint order 1..6, saturated
        for k in range(3):
            torque = 0.0
            for r in range(3):
                torque += shared[arm, r, k] * tau_hat[r]
            if abs(torque) > p.torque_limit:
                saturated = True
            out[O_TAU + (k if arm == 0 else 5 - k)] = min(max(torque, -p.torque_limit), p.torque_limit)
    adapt(p, a_hat, w.T @ (rate_map @ s_mu), saturated)  # (23)
    state[S_SAMPLES] += 1.0
    for r in range(3):
        out[O_TAU_HAT + r] = tau_hat[r]
        out[O_DESIRED + r] = desired_pose[r]
        out[O_RHO + r] = rho[r]
        out[O_RHO_RATE + r] = rho_rate[r]
        out[O_RHO_MU + r] = rho_mu[r]
        out[O_S_MU + r] = s_mu[r]
    out[O_SATURATED] = 1.0 if saturated else 0.0
    return OK


@njit(cache=True)
def law_step_packed(t, data, state, inputs, ideal_payload_sensor, out):
    """:func:`law_step` on the parameters :func:`pack` flattened into ``data``."""
    return law_step(t, unpack(data), state, inputs, ideal_payload_sensor, out)


class Law:
    """The protocol of both implementations: state in one flat array, one sample per call."""

    def __init__(self, parameters: LawParameters, trajectory=None):
        self.parameters = parameters
        self.trajectory = CircleTrajectory() if trajectory is None else trajectory
        self.state = np.zeros(state_size(parameters))
        self.reset()

    def reset(self) -> None:
        self.state[:] = 0.0
        self.state[S_A_HAT:S_A_HAT + 4] = self.parameters.a_initial

    @property
    def a_hat(self) -> np.ndarray:
        """A view of the state's a_hat."""
        return self.state[S_A_HAT:S_A_HAT + 4]

    @property
    def samples(self) -> int:
        return int(self.state[S_SAMPLES])

    def get_state(self) -> np.ndarray:
        return self.state.copy()

    def set_state(self, state) -> None:
        self.state[:] = state

    def step(self, t: float, inputs: np.ndarray, ideal_payload_sensor: bool, out: np.ndarray) -> int:
        """The sample at ``t`` on ``inputs`` (layout I_*) into ``out`` (layout O_*): OK or NOT_FINITE."""
        raise NotImplementedError


class CompiledLaw(Law):
    """The law as one numba call per sample (:func:`law_step_packed`); follows the CircleTrajectory."""

    def __init__(self, parameters: LawParameters, trajectory=None):
        super().__init__(parameters, trajectory)
        self._packed = pack(parameters)

    def step(self, t, inputs, ideal_payload_sensor, out):
        return law_step_packed(float(t), self._packed, self.state, inputs, bool(ideal_payload_sensor), out)


class PythonLaw(Law):
    """The law equation by equation with numpy; follows any trajectory callable."""

    def step(self, t, inputs, ideal_payload_sensor, out):
        p = self.parameters
        if not np.isfinite(inputs[:I_POSE + (6 if ideal_payload_sensor else 0)]).all():
            return NOT_FINITE
        desired = self.trajectory(t)
        theta, omega = arm_order(inputs[I_THETA:I_THETA + 6]), arm_order(inputs[I_OMEGA:I_OMEGA + 6])
        rho, rho_rate = np.empty(3), np.empty(3)
        estimate(p.estimator, self.state[S_ESTIMATOR:], theta, omega, inputs[I_STRAIN:I_STRAIN + 8],
                 float(desired.pose[2]), rho, rho_rate, np.empty(p.estimator.gauge_inverse.shape[0]))
        if ideal_payload_sensor:
            rho, rho_rate = inputs[I_POSE:I_POSE + 3].copy(), inputs[I_RATE:I_RATE + 3].copy()
        # eqs. (6)-(7) with J_itheta(theta_i, q_i) ~ J_itheta(theta_i, 0)
        rigid = [self._rigid(arm, theta[arm], desired.pose[2]) for arm in range(2)]
        shared = [share * jacobian for share, (_, jacobian) in zip(p.shares, rigid)]  # C_i J_itheta
        rho_mu = p.mu * rho + (1.0 - p.mu) * sum(share * pose for share, (pose, _) in zip(p.shares, rigid))
        rho_mu_rate = p.mu * rho_rate + (1.0 - p.mu) * (shared[0] @ omega[0] + shared[1] @ omega[1])
        error = rho_mu - desired.pose  # rho_mu,d = rho_d (eq. 17 unused)
        error[2] = math.atan2(math.sin(error[2]), math.cos(error[2]))
        error_rate = rho_mu_rate - desired.rate
        s_mu = error_rate + p.lambda_gain * error  # (15)
        reference_rate = desired.rate - p.lambda_gain * error
        reference_acceleration = desired.acceleration - p.lambda_gain * error_rate
        rate_map, rate_map_dot = payload_model.body_rate_maps(rho[2], rho_rate[2])
        nu = rate_map @ rho_rate  # (13)
        nu_r = rate_map @ reference_rate
        nu_r_dot = rate_map_dot @ reference_rate + rate_map @ reference_acceleration  # (14)
        w = payload_model.regressor(nu_r_dot, nu_r, nu)  # (16)
        a_used = self.a_hat.copy()
        tau_hat = rate_map.T @ w @ a_used - p.feedback @ s_mu  # (22)
        tau = np.concatenate((shared[0].T @ tau_hat, (shared[1].T @ tau_hat)[::-1]))  # (8), joints 1..6
        saturated = bool(np.any(np.abs(tau) > p.torque_limit))
        adapt(p, self.a_hat, w.T @ rate_map @ s_mu, saturated)  # (23)
        self.state[S_SAMPLES] += 1.0
        out[O_TAU:O_TAU + 6] = np.clip(tau, -p.torque_limit, p.torque_limit)
        for offset, value in ((O_TAU_HAT, tau_hat), (O_DESIRED, desired.pose), (O_RHO, rho),
                              (O_RHO_RATE, rho_rate), (O_RHO_MU, rho_mu), (O_S_MU, s_mu)):
            out[offset:offset + 3] = value
        out[O_A_HAT:O_A_HAT + 4] = a_used
        out[O_SATURATED] = float(saturated)
        return OK

    def _rigid(self, arm: int, theta, phi_reference: float):
        """The rigid arm's payload pose and J_itheta."""
        pose, jacobian = np.empty(3), np.empty((3, 3))
        n = self.parameters.estimator.arms[arm].tip_phi.shape[1]
        forward(self.parameters.estimator.arms[arm], theta, np.zeros(2 * n), False, float(phi_reference),
                pose, jacobian, np.empty((3, 2 * n)))
        return pose, jacobian


IMPLEMENTATIONS = {"python": PythonLaw, "compiled": CompiledLaw}
