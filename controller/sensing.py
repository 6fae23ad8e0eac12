"""Payload pose and rate from encoders, joint rates and strain gauges.

The arms are soft: in closed loop the payload sits tens of millimetres from where the rigid
kinematics of the encoder angles put it, so (testbed.md "Sensing") each beam's modal
coordinates are estimated from its two gauges on the controller's own modal model, and the
pose follows from the flexible forward kinematics of both arms (averaged). Elastic rates
come from a filtered derivative of the elastic estimates, discretized with the controller's
sample period.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from plant import testbed
from plant.kinematics import arm_forward, arm_joint_angles
from plant.model import Model, build_model

from .errors import ConfigurationError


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
class PayloadEstimate:
    pose: np.ndarray
    rate: np.ndarray
    elastic: np.ndarray  # (4, n): modal coordinates per beam (B1, B2, B5, B4)
    elastic_rate: np.ndarray


class PayloadEstimator:
    """Estimates rho and its rate; keeps the derivative filter's state."""

    def __init__(self, modes_per_beam: int, sample_period: float, rate_filter_hz: float,
                 model: Model | None = None):
        self.model = model if model is not None else build_model(
            testbed.default_parameters(modes_per_beam=modes_per_beam))
        n = self.model.n
        half_thickness = 0.5 * self.model.parameters.beam_thickness
        # strain = (h/2) C q for the two gauges of each beam. With more modes than gauges the
        # deflection is the one of least elastic energy that meets the gauges (K^-1 weighted
        # minimum norm); with fewer, the least-squares fit.
        self._inverse = np.zeros((4, n, 2))
        for b in range(4 if n else 0):
            gauge = half_thickness * self.model.gauge_curvature[b]
            if n > gauge.shape[0]:
                compliance = np.linalg.inv(self.model.stiffness[b])
                self._inverse[b] = compliance @ gauge.T @ np.linalg.inv(gauge @ compliance @ gauge.T)
            else:
                self._inverse[b] = np.linalg.pinv(gauge)
        time_constant = 1.0 / (2.0 * math.pi * rate_filter_hz)
        self._filter = time_constant / (time_constant + sample_period)
        self._period = sample_period
        self.reset()

    def reset(self) -> None:
        n = self.model.n
        self._previous: np.ndarray | None = None
        self._rate = np.zeros((4, n))

    def get_state(self) -> np.ndarray:
        previous = np.full((4, self.model.n), np.nan) if self._previous is None else self._previous
        return np.concatenate((previous.ravel(), self._rate.ravel()))

    def set_state(self, data: np.ndarray) -> None:
        n = self.model.n
        data = np.asarray(data, dtype=float)
        if data.shape != (8 * n,):
            raise ConfigurationError(f"estimator state of shape {data.shape}: expected ({8 * n},)")
        previous = data[:4 * n].reshape(4, n)
        self._previous = None if n and np.isnan(previous).any() else previous.copy()
        self._rate = data[4 * n:].reshape(4, n).copy()

    def elastic(self, strain: np.ndarray) -> np.ndarray:
        strain = np.asarray(strain, dtype=float).reshape(4, 2)
        return np.einsum("bij,bj->bi", self._inverse, strain)

    def update(self, measurements: Measurements, phi_reference: float) -> PayloadEstimate:
        """Advance the filter by one sample and estimate the payload pose and rate."""
        q = self.elastic(measurements.strain)
        if self._previous is None:
            rate = np.zeros_like(q)
        else:  # backward-Euler discretization of s / (tau s + 1)
            rate = self._filter * self._rate + (1.0 - self._filter) * (q - self._previous) / self._period
        self._previous = q
        self._rate = rate
        pose, pose_rate = self.flexible_pose(measurements.theta, measurements.omega, q, rate, phi_reference)
        return PayloadEstimate(pose, pose_rate, q, rate)

    def flexible_pose(self, theta, omega, q, q_rate, phi_reference: float):
        """rho and its rate from both arms' flexible kinematics, averaged."""
        thetas = arm_joint_angles(theta)
        omegas = arm_joint_angles(omega)
        poses = []
        rates = []
        for arm in range(2):
            q_arm = q[2 * arm:2 * arm + 2].ravel()
            qd_arm = q_rate[2 * arm:2 * arm + 2].ravel()
            result = arm_forward(self.model, arm, thetas[arm], q_arm, phi_reference)
            poses.append(result.pose)
            rates.append(result.jacobian_theta @ omegas[arm] + result.jacobian_elastic @ qd_arm)
        return 0.5 * (poses[0] + poses[1]), 0.5 * (rates[0] + rates[1])
