"""The desired payload trajectory of the paper's Sec. 5 (testbed.md "Desired trajectory").

The payload centre runs on a circle at constant orientation: one acceleration semicircle
psi(t) = pi/2 + pi t/T - sin(pi t/T), three full circles at 2 pi/T, one deceleration
semicircle psi(t) = 9 pi - psi_acc(5T - t); then it holds the start point at rest.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from plant import testbed

Vector3 = tuple[float, float, float]


@dataclass(frozen=True)
class DesiredState:
    """rho_d and its first two time derivatives (world frame, (x, y, phi))."""

    pose: np.ndarray
    rate: np.ndarray
    acceleration: np.ndarray


@dataclass(frozen=True)
class CircleTrajectory:
    """Circle of the payload centre; all defaults from the paper (Sec. 5)."""

    centre: tuple[float, float, float] = testbed.CIRCLE_CENTRE
    radius: float = testbed.CIRCLE_RADIUS
    period: float = testbed.TRAJECTORY_PERIOD

    @property
    def duration(self) -> float:
        """The motion lasts 5 T; afterwards the start point is held at rest."""
        return 5.0 * self.period

    def angle(self, t: float) -> tuple[float, float, float]:
        """psi, dpsi/dt, d2psi/dt2 at time t."""
        T = self.period
        w = math.pi / T

        def accelerating(u: float) -> tuple[float, float, float]:
            return (math.pi / 2 + w * u - math.sin(w * u), w - w * math.cos(w * u), w * w * math.sin(w * u))

        if t <= 0.0:
            return accelerating(0.0)
        if t <= T:
            return accelerating(t)
        if t <= 4.0 * T:
            return (1.5 * math.pi + 2.0 * w * (t - T), 2.0 * w, 0.0)
        if t <= 5.0 * T:
            psi, dpsi, ddpsi = accelerating(5.0 * T - t)
            return (9.0 * math.pi - psi, dpsi, -ddpsi)
        return (9.0 * math.pi - math.pi / 2, 0.0, 0.0)

    def __call__(self, t: float) -> DesiredState:
        return DesiredState(*(np.array(v) for v in self.components(t)))

    def components(self, t: float) -> tuple[Vector3, Vector3, Vector3]:
        """rho_d, its rate and its acceleration at t as plain tuples (the controller's sample
        loop uses these; :meth:`__call__` returns the same numbers as a DesiredState)."""
        psi, dpsi, ddpsi = self.angle(t)
        c, s = math.cos(psi), math.sin(psi)
        r = self.radius
        pose = (self.centre[0] + r * c, self.centre[1] + r * s, self.centre[2])
        rate = (-r * s * dpsi, r * c * dpsi, 0.0)
        acceleration = (-r * c * dpsi**2 - r * s * ddpsi, -r * s * dpsi**2 + r * c * ddpsi, 0.0)
        return pose, rate, acceleration
