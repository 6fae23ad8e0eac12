"""The passivity-based adaptive controller of the paper, Sec. 4-5, as a sampled component.

Per sample: desired trajectory; payload pose and rate (estimated, or the ideal sensor);
mu-tip pose and rate from the rigid kinematics (eqs. 6-7); s_mu (15); nu, nu_r and its
analytic derivative (13-14); the regressor feedforward and feedback (16, 22); the load-shared
joint torques (8), saturated; then the adaptation law (23), integrated over the sample period.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from plant.kinematics import arm_forward, arm_joint_angles, joint_torques

from . import payload_model
from .config import ControllerConfig, adaptation_gain, feedback_gain, true_payload_parameters
from .errors import ConfigurationError, ControllerError
from .sensing import Measurements, PayloadEstimator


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


def _wrap(angle: float) -> float:
    return float(np.angle(np.exp(1j * angle)))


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
        self._rigid = self.estimator.model  # rigid kinematics: the same geometry, q = 0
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

    def get_state(self) -> np.ndarray:
        """a_hat, the sample count and the estimator's filter state, as one flat array."""
        return np.concatenate((self.a_hat, [float(self.samples)], self.estimator.get_state()))

    def set_state(self, data) -> None:
        data = np.asarray(data, dtype=float)
        expected = 5 + 8 * self.estimator.model.n
        if data.shape != (expected,):
            raise ConfigurationError(f"controller state of shape {data.shape}: expected ({expected},)")
        self.a_hat = data[:4].copy()
        self.samples = int(data[4])
        self.estimator.set_state(data[5:])

    @property
    def time(self) -> float:
        return self.samples * self.config.sample_period

    # -- one sample -----------------------------------------------------------------------
    def step(self, measurements: Measurements) -> ControllerOutput:
        """One sample. Non-finite measurements raise :class:`ControllerError` and leave the
        controller's state untouched (the caller decides: hold, or zero torque)."""
        for name in ("theta", "omega", "strain"):
            values = np.asarray(getattr(measurements, name), dtype=float)
            if not np.all(np.isfinite(values)):
                raise ControllerError(f"non-finite {name} measurement: {values.tolist()}")
        c = self.config
        t = self.time
        desired = c.trajectory(t)
        estimate = self.estimator.update(measurements, desired.pose[2])
        if c.ideal_payload_sensor:
            if measurements.payload_pose is None or measurements.payload_rate is None:
                raise ConfigurationError("ideal_payload_sensor is on but the measurements carry no "
                                         "payload_pose / payload_rate")
            rho = np.asarray(measurements.payload_pose, dtype=float)
            rho_rate = np.asarray(measurements.payload_rate, dtype=float)
        else:
            rho, rho_rate = estimate.pose, estimate.rate
        thetas = arm_joint_angles(measurements.theta)
        omegas = arm_joint_angles(measurements.omega)
        rigid = [arm_forward(self._rigid, arm, thetas[arm], None, desired.pose[2]) for arm in range(2)]
        shares = c.load_shares
        mu = c.mu
        # eqs. (6)-(7) with J_itheta(theta_i, q_i) ~ J_itheta(theta_i, 0): the mu-tip pose and rate
        rho_mu = mu * rho + (1.0 - mu) * sum(C * r.pose for C, r in zip(shares, rigid))
        rho_mu_rate = mu * rho_rate + (1.0 - mu) * sum(
            C * r.jacobian_theta @ w for C, r, w in zip(shares, rigid, omegas))
        error_mu = rho_mu - desired.pose  # rho_mu,d = rho_d (eq. 17 unused)
        error_mu[2] = _wrap(error_mu[2])
        error_mu_rate = rho_mu_rate - desired.rate
        s_mu = error_mu_rate + self.lambda_gain @ error_mu  # (15)
        p = payload_model.body_rate_map(rho[2])
        p_dot = payload_model.body_rate_map_derivative(rho[2], rho_rate[2])
        reference_rate = desired.rate - self.lambda_gain @ error_mu
        nu = p @ rho_rate
        nu_r = p @ reference_rate  # (13)-(14)
        nu_r_dot = p_dot @ reference_rate + p @ (desired.acceleration - self.lambda_gain @ error_mu_rate)
        big_w = payload_model.regressor(nu_r_dot, nu_r, nu)  # (16)
        a_used = self.a_hat.copy()
        tau_hat = p.T @ big_w @ a_used - self.feedback @ s_mu  # (22)
        arm_torques = [C * r.jacobian_theta.T @ tau_hat for C, r in zip(shares, rigid)]  # (8)
        tau = joint_torques(*arm_torques)
        limit = c.torque_limit
        saturated = bool(np.any(np.abs(tau) > limit))
        tau = np.clip(tau, -limit, limit)
        if c.mode == "adaptive":
            self.a_hat = self.a_hat - c.sample_period * (self.gamma @ big_w.T @ p @ s_mu)  # (23)
        self.samples += 1
        return ControllerOutput(t, tau, tau_hat, desired.pose, rho, rho_rate, rho_mu, s_mu, a_used, saturated)


__all__ = ["Controller", "ControllerOutput", "Measurements"]
