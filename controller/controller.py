"""The passivity-based adaptive controller of the paper, Sec. 4-5, as a sampled component.

Per sample: desired trajectory; payload pose and rate (estimated, or the ideal sensor);
mu-tip pose and rate from the rigid kinematics (eqs. 6-7); s_mu (15); nu, nu_r and its
analytic derivative (13-14); the regressor feedforward and feedback (16, 22); the load-shared
joint torques (8), saturated; then the adaptation law (23), integrated over the sample period.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import payload_model
from .arm_kinematics import rigid_forward
from .config import ControllerConfig, adaptation_gain, feedback_gain, true_payload_parameters
from .errors import ConfigurationError, ControllerError
from .sensing import ARM_JOINT_INDEX, ARM_VALUES, BOTH_ARMS_VALUES, Measurements, PayloadEstimator
from .trajectory import CircleTrajectory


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


# the two arms' joints one after the other, each arm in arm order; and where joint 1..6 is there
_ARM_ORDER = [j for joints in ARM_JOINT_INDEX for j in joints]
_JOINT_FROM_ARM_ORDER = tuple(_ARM_ORDER.index(j) for j in range(6))


def _wrap(angle: float) -> float:
    """angle on (-pi, pi]: numpy's angle of exp(i angle), which is arctan2(sin, cos)."""
    return float(np.arctan2(math.sin(angle), math.cos(angle)))


def _check_payload_sensor(measurements: Measurements) -> None:
    if measurements.payload_pose is None or measurements.payload_rate is None:
        raise ConfigurationError("ideal_payload_sensor is on but the measurements carry no "
                                 "payload_pose / payload_rate")
    _finite("payload_pose", measurements.payload_pose)
    _finite("payload_rate", measurements.payload_rate)


def _check_measurements(measurements: Measurements, ideal_payload_sensor: bool) -> None:
    """Raise what the Python implementation raises for these measurements."""
    for name in ("theta", "omega", "strain"):
        _finite(name, getattr(measurements, name))
    if ideal_payload_sensor:
        _check_payload_sensor(measurements)


def _finite(name: str, values) -> list[float]:
    """The measurement as plain floats; non-finite values raise :class:`ControllerError`."""
    floats = values.tolist() if isinstance(values, np.ndarray) else list(values)
    if not all(map(math.isfinite, floats)):
        raise ControllerError(f"non-finite {name} measurement: {[float(v) for v in floats]}")
    return floats


class Controller:
    """Sampled controller; call :meth:`step` once per ``config.sample_period``."""

    def __init__(self, config: ControllerConfig | None = None):
        self.config = ControllerConfig() if config is None else config
        c = self.config
        self.a_true = true_payload_parameters()
        self.lambda_gain = c.omega_c * np.eye(3)  # Lambda = Omega_c 1 (Sec. 5)
        self.feedback = feedback_gain(c.omega_c, self.a_true)
        self.gamma = (np.diag(c.adaptation_gain) if c.adaptation_gain is not None
                      else np.diag(adaptation_gain(c.trajectory, c.omega_c, self.feedback)))
        self.estimator = PayloadEstimator(c.modes_per_beam, c.sample_period, c.rate_filter_hz)
        self._rigid = self.estimator.arms  # rigid kinematics: the same geometry, q = 0
        self._shares = np.array(c.load_shares)[:, None, None]  # C1, C2 on each arm's 3 x 3 Jacobian
        self._feedback_entries = tuple(self.feedback.ravel().tolist())
        self._law = None
        if c.implementation == "compiled":
            from .compiled import CompiledLaw  # numba, imported only when asked for

            self._law = CompiledLaw(self)
        self.reset()

    # -- state --------------------------------------------------------------------------
    def reset(self) -> None:
        c = self.config
        if c.mode == "pd":
            a0 = np.zeros(4)
        elif c.mode == "fixed":
            a0 = self.a_true.copy()
        else:
            a0 = np.zeros(4) if c.a_hat_initial is None else np.array(c.a_hat_initial, dtype=float)
        self.a_hat = a0
        self.samples = 0
        self.estimator.reset()
        self._load_law()

    @property
    def a_hat(self) -> np.ndarray:
        """The current estimate of a = (m, c_x, c_y, J_zz); with the compiled law, a view of its state."""
        return self._a_hat if self._law is None else self._law.a_hat

    @a_hat.setter
    def a_hat(self, value) -> None:
        if self._law is None:
            self._a_hat = value
        else:
            self._law.a_hat[:] = value

    def _load_law(self) -> None:
        """The compiled law takes over the filter's state (its own from then on: ``estimator``
        keeps the state it had here)."""
        if self._law is not None:
            self._law.load(self.a_hat, self.estimator.get_state())

    def get_state(self) -> np.ndarray:
        """a_hat, the sample count and the estimator's filter state, as one flat array."""
        filter_state = self.estimator.get_state() if self._law is None else self._law.filter_state()
        return np.concatenate((self.a_hat, [float(self.samples)], filter_state))

    def set_state(self, data) -> None:
        data = np.asarray(data, dtype=float)
        expected = 5 + 8 * self.estimator.model.n
        if data.shape != (expected,):
            raise ConfigurationError(f"controller state of shape {data.shape}: expected ({expected},)")
        self.a_hat = data[:4].copy()
        self.samples = int(data[4])
        self.estimator.set_state(data[5:])
        self._load_law()

    @property
    def time(self) -> float:
        return self.samples * self.config.sample_period

    # -- one sample -----------------------------------------------------------------------
    def step(self, measurements: Measurements) -> ControllerOutput:
        """One sample. Non-finite measurements raise :class:`ControllerError` and leave the
        controller's state untouched (the caller decides: hold, or zero torque).

        Element-wise arithmetic on the 3-vectors (x, y, phi) is done on plain floats, where
        numpy's per-call cost would exceed it; the matrix products stay numpy's (BLAS), on
        operands laid out as numpy would lay them out for the textbook expressions, so the
        results are those of those expressions to the last bit. The paper's C1 = 0.25
        scenario at 2 ms diverges, and with it any change of rounding would change its
        reported numbers. With ``implementation = "compiled"`` the same law runs as one numba
        call (:mod:`controller.compiled`).
        """
        if self._law is not None:
            return self._compiled_step(measurements)
        theta = _finite("theta", measurements.theta)
        omega = _finite("omega", measurements.omega)
        strain = _finite("strain", measurements.strain)
        c = self.config
        if c.ideal_payload_sensor:
            _check_payload_sensor(measurements)
        t = self.time
        desired_pose, desired_rate, desired_acceleration = self._desired(t)
        rho, rho_rate = self.estimator.advance(theta, omega, strain, desired_pose[2])
        if c.ideal_payload_sensor:
            rho = np.asarray(measurements.payload_pose, dtype=float).tolist()
            rho_rate = np.asarray(measurements.payload_rate, dtype=float).tolist()
        rigid = (rigid_forward(self._rigid[0], ARM_VALUES[0](theta), desired_pose[2]),
                 rigid_forward(self._rigid[1], ARM_VALUES[1](theta), desired_pose[2]))
        share_1, share_2 = c.load_shares
        mu = c.mu
        lambda_gain = c.omega_c  # Lambda = Omega_c 1: Lambda x is Omega_c x, exactly
        # eqs. (6)-(7) with J_itheta(theta_i, q_i) ~ J_itheta(theta_i, 0): the mu-tip pose and
        # rate; C_i J_itheta of both arms stacked
        shared_jacobians = self._shares * np.array(rigid[0].jacobian_theta + rigid[1].jacobian_theta).reshape(2, 3, 3)
        joint_rates = np.array(BOTH_ARMS_VALUES(omega)).reshape(2, 3, 1)
        rate_1, rate_2 = np.matmul(shared_jacobians, joint_rates).reshape(2, 3).tolist()
        # (x, y, phi) written out component by component
        pose_1, pose_2 = rigid[0].pose, rigid[1].pose
        not_mu = 1.0 - mu
        rho_mu = [mu * rho[0] + not_mu * (share_1 * pose_1[0] + share_2 * pose_2[0]),
                  mu * rho[1] + not_mu * (share_1 * pose_1[1] + share_2 * pose_2[1]),
                  mu * rho[2] + not_mu * (share_1 * pose_1[2] + share_2 * pose_2[2])]
        rho_mu_rate = [mu * rho_rate[0] + not_mu * (rate_1[0] + rate_2[0]),
                       mu * rho_rate[1] + not_mu * (rate_1[1] + rate_2[1]),
                       mu * rho_rate[2] + not_mu * (rate_1[2] + rate_2[2])]
        # rho_mu,d = rho_d (eq. 17 unused)
        error_mu = (rho_mu[0] - desired_pose[0], rho_mu[1] - desired_pose[1], _wrap(rho_mu[2] - desired_pose[2]))
        error_mu_rate = (rho_mu_rate[0] - desired_rate[0], rho_mu_rate[1] - desired_rate[1],
                         rho_mu_rate[2] - desired_rate[2])
        s_mu = (error_mu_rate[0] + lambda_gain * error_mu[0], error_mu_rate[1] + lambda_gain * error_mu[1],
                error_mu_rate[2] + lambda_gain * error_mu[2])  # (15)
        reference_rate = (desired_rate[0] - lambda_gain * error_mu[0], desired_rate[1] - lambda_gain * error_mu[1],
                          desired_rate[2] - lambda_gain * error_mu[2])
        reference_acceleration = (desired_acceleration[0] - lambda_gain * error_mu_rate[0],
                                  desired_acceleration[1] - lambda_gain * error_mu_rate[1],
                                  desired_acceleration[2] - lambda_gain * error_mu_rate[2])
        # (13)-(14): nu = P rho', nu_r = P rho_r', nu_r' = P' rho_r' + P rho_r''; and K_d s_mu:
        # the five products as one stack [P, P, P', P, K_d] times [rho', rho_r', rho_r', rho_r'', s_mu]
        p = payload_model.body_rate_map_entries(rho[2])
        p_dot = payload_model.body_rate_map_derivative_entries(rho[2], rho_rate[2])
        matrices = np.array(p + p + p_dot + p + self._feedback_entries).reshape(5, 3, 3)
        vectors = np.array([*rho_rate, *reference_rate, *reference_rate, *reference_acceleration, *s_mu]).reshape(5, 3, 1)
        nu, nu_r, p_dot_rate, p_acceleration, feedback = np.matmul(matrices, vectors).reshape(5, 3).tolist()
        nu_r_dot = (p_dot_rate[0] + p_acceleration[0], p_dot_rate[1] + p_acceleration[1],
                    p_dot_rate[2] + p_acceleration[2])
        p, s_mu_array = matrices[0], vectors[4, :, 0]
        big_w = payload_model.regressor(nu_r_dot, nu_r, nu)  # (16)
        a_used = self.a_hat.copy()
        feedforward = (p.T @ big_w @ a_used).tolist()
        tau_hat = (feedforward[0] - feedback[0], feedforward[1] - feedback[1], feedforward[2] - feedback[2])  # (22)
        # (8): C_i J_itheta^T tau_hat, both arms stacked; in joint order 1..6, saturated
        arm_torques = np.matmul(shared_jacobians.transpose(0, 2, 1), tau_hat).reshape(6).tolist()
        tau = [arm_torques[i] for i in _JOINT_FROM_ARM_ORDER]
        limit = c.torque_limit
        saturated = any(abs(x) > limit for x in tau)
        tau = [limit if x > limit else max(x, -limit) for x in tau]  # np.clip(tau, -limit, limit)
        if c.mode == "adaptive":  # (23)
            self.a_hat = self.a_hat - c.sample_period * (self.gamma @ big_w.T @ p @ s_mu_array)
        self.samples += 1
        # the output's vectors as views of one array
        values = np.array([*tau, *tau_hat, *desired_pose, *rho, *rho_rate, *rho_mu, *s_mu])
        return ControllerOutput(t, values[0:6], values[6:9], values[9:12], values[12:15], values[15:18],
                                values[18:21], values[21:24], a_used, saturated)

    def _compiled_step(self, measurements: Measurements) -> ControllerOutput:
        law = self._law
        inputs = law.inputs
        inputs[0:6] = measurements.theta
        inputs[6:12] = measurements.omega
        inputs[12:20] = measurements.strain
        ideal = self.config.ideal_payload_sensor
        if ideal:
            if measurements.payload_pose is None or measurements.payload_rate is None:
                _check_measurements(measurements, ideal)  # raises, in the Python implementation's order
            inputs[20:23] = measurements.payload_pose
            inputs[23:26] = measurements.payload_rate
        t = self.time
        if not law.step(t, ideal):
            _check_measurements(measurements, ideal)
        self.samples += 1
        v = law.out.copy()
        return ControllerOutput(t, v[0:6], v[6:9], v[9:12], v[12:15], v[15:18], v[18:21], v[21:24], v[24:28],
                                bool(v[28]))

    def _desired(self, t: float):
        """rho_d, its rate and acceleration at t as plain floats."""
        trajectory = self.config.trajectory
        if isinstance(trajectory, CircleTrajectory):
            return trajectory.components(t)
        desired = trajectory(t)  # any callable returning a DesiredState
        return tuple(np.asarray(v, dtype=float).tolist() for v in (desired.pose, desired.rate, desired.acceleration))


__all__ = ["Controller", "ControllerOutput", "Measurements"]
