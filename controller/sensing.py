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
from operator import itemgetter

import numpy as np

from plant import testbed
from plant.model import Model, build_model
from plant.testbed import ARM_JOINTS

from .arm_kinematics import ArmGeometry, Vector3, flexible_forward
from .errors import ConfigurationError

# each arm's joints in arm order (arm 1: joints 1, 2, 3; arm 2: joints 6, 5, 4) as indices;
# ARM_VALUES[arm](values of joints 1..6) picks that arm's in arm order, BOTH_ARMS_VALUES both
# arms' one after the other
ARM_JOINT_INDEX = tuple(tuple(j - 1 for j in joints) for joints in ARM_JOINTS)
ARM_VALUES = tuple(itemgetter(*joints) for joints in ARM_JOINT_INDEX)
BOTH_ARMS_VALUES = itemgetter(*(j for joints in ARM_JOINT_INDEX for j in joints))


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
    """Estimates rho and its rate; keeps the derivative filter's state.

    :meth:`update` takes and returns arrays; :meth:`advance` is the same on plain float
    sequences (the controller's sample loop, where numpy's per-call cost on 3-vectors would
    exceed the arithmetic).
    """

    def __init__(self, modes_per_beam: int, sample_period: float, rate_filter_hz: float,
                 model: Model | None = None):
        self.model = model if model is not None else build_model(
            testbed.default_parameters(modes_per_beam=modes_per_beam))
        n = self.model.n
        half_thickness = 0.5 * self.model.parameters.beam_thickness
        # strain = (h/2) C q for the two gauges of each beam. With more modes than gauges the
        # deflection is the one of least elastic energy that meets the gauges (K^-1 weighted
        # minimum norm); with fewer, the least-squares fit.
        inverse = np.zeros((4, n, 2))
        for b in range(4 if n else 0):
            gauge = half_thickness * self.model.gauge_curvature[b]
            if n > gauge.shape[0]:
                compliance = np.linalg.inv(self.model.stiffness[b])
                inverse[b] = compliance @ gauge.T @ np.linalg.inv(gauge @ compliance @ gauge.T)
            else:
                inverse[b] = np.linalg.pinv(gauge)
        self._inverse = inverse
        # q of beam b, mode i = w_1 strain[2 b] + w_2 strain[2 b + 1]: (w_1, w_2, 2 b, 2 b + 1) per
        # mode, beam by beam, as plain floats (the compiled law takes them as they are)
        self.gauge_terms = tuple((w_1, w_2, 2 * b, 2 * b + 1) for b, beam in enumerate(inverse.tolist())
                                  for w_1, w_2 in beam)
        self.arms = (ArmGeometry.of(self.model, 0), ArmGeometry.of(self.model, 1))
        time_constant = 1.0 / (2.0 * math.pi * rate_filter_hz)
        self.filter_weight = time_constant / (time_constant + sample_period)  # of the last rate
        self._period = sample_period
        self.reset()

    def reset(self) -> None:
        n = self.model.n
        self._previous: list[float] | None = None  # q of the last sample, beam by beam
        self._rate = [0.0] * (4 * n)

    def get_state(self) -> np.ndarray:
        n = self.model.n
        previous = [math.nan] * (4 * n) if self._previous is None else self._previous
        return np.array(previous + self._rate, dtype=float)

    def set_state(self, data: np.ndarray) -> None:
        n = self.model.n
        data = np.asarray(data, dtype=float)
        if data.shape != (8 * n,):
            raise ConfigurationError(f"estimator state of shape {data.shape}: expected ({8 * n},)")
        previous = data[:4 * n]
        self._previous = None if n and np.isnan(previous).any() else previous.tolist()
        self._rate = data[4 * n:].tolist()

    def elastic(self, strain) -> np.ndarray:
        """The modal coordinates (4, n) of the four beams (B1, B2, B5, B4) from the 8 gauges."""
        n = self.model.n
        return np.array(self._elastic(np.asarray(strain, dtype=float).ravel().tolist())).reshape(4, n)

    def _elastic(self, strain) -> list[float]:
        return [w_1 * strain[first] + w_2 * strain[second] for w_1, w_2, first, second in self.gauge_terms]

    def update(self, measurements: Measurements, phi_reference: float) -> PayloadEstimate:
        """Advance the filter by one sample and estimate the payload pose and rate."""
        n = self.model.n
        pose, rate = self.advance(np.asarray(measurements.theta, dtype=float).tolist(),
                                  np.asarray(measurements.omega, dtype=float).tolist(),
                                  np.asarray(measurements.strain, dtype=float).ravel().tolist(),
                                  phi_reference)
        return PayloadEstimate(np.array(pose), np.array(rate), np.array(self._previous).reshape(4, n),
                               np.array(self._rate).reshape(4, n))

    def advance(self, theta, omega, strain, phi_reference: float) -> tuple[Vector3, Vector3]:
        """:meth:`update` on float sequences (joints 1..6, gauges 1..8): rho and its rate."""
        q = self._elastic(strain)
        if self._previous is None:
            rate = [0.0] * len(q)
        else:  # backward-Euler discretization of s / (tau s + 1)
            f, not_f, period = self.filter_weight, 1.0 - self.filter_weight, self._period
            rate = [f * r + not_f * (q_i - p_i) / period for r, q_i, p_i in zip(self._rate, q, self._previous)]
        self._previous = q
        self._rate = rate
        return self._pose(theta, omega, q, rate, phi_reference)

    def flexible_pose(self, theta, omega, q, q_rate, phi_reference: float):
        """rho and its rate from both arms' flexible kinematics, averaged."""
        pose, rate = self._pose(np.asarray(theta, dtype=float).tolist(), np.asarray(omega, dtype=float).tolist(),
                                np.asarray(q, dtype=float).ravel().tolist(),
                                np.asarray(q_rate, dtype=float).ravel().tolist(), phi_reference)
        return np.array(pose), np.array(rate)

    def _pose(self, theta, omega, q, q_rate, phi_reference: float) -> tuple[Vector3, Vector3]:
        two_n = 2 * self.model.n
        first = flexible_forward(self.arms[0], ARM_VALUES[0](theta), q[:two_n], phi_reference)
        second = flexible_forward(self.arms[1], ARM_VALUES[1](theta), q[two_n:], phi_reference)
        # rho' = J_theta theta' + J_e q' (eq. 5) of each arm, both arms stacked in each product
        # (numpy multiplies each item of a stack as it would multiply it alone)
        joint_rates = np.array(BOTH_ARMS_VALUES(omega)).reshape(2, 3, 1)
        elastic_rates = np.array(q_rate).reshape(2, two_n, 1)
        rates = (np.matmul(np.array(first.jacobian_theta + second.jacobian_theta).reshape(2, 3, 3), joint_rates)
                 + np.matmul(np.array(first.jacobian_elastic + second.jacobian_elastic).reshape(2, 3, two_n),
                             elastic_rates))
        rate_1, rate_2 = rates.reshape(2, 3).tolist()
        return _average(first.pose, second.pose), _average(rate_1, rate_2)


def _average(first, second) -> Vector3:
    return (0.5 * (first[0] + second[0]), 0.5 * (first[1] + second[1]), 0.5 * (first[2] + second[2]))
