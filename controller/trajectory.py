"""The desired payload trajectory of the paper's Sec. 5 (testbed.md "Desired trajectory").

The payload centre runs on a circle at constant orientation: one acceleration semicircle
psi(t) = pi/2 + pi t/T - sin(pi t/T), three full circles at 2 pi/T, one deceleration
semicircle psi(t) = 9 pi - psi_acc(5T - t); then it holds the start point at rest.
:func:`circle` is the one implementation (compiled, for both control laws);
:class:`CircleTrajectory` is its parameter set.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from ..plant import testbed

Vector3 = tuple[float, float, float]


@dataclass(frozen=True)
class DesiredState:
    """rho_d and its first two time derivatives (world frame, (x, y, phi))."""

    pose: np.ndarray
    rate: np.ndarray
    acceleration: np.ndarray


@njit(cache=True)
def circle_angle(t, period):
    """psi, dpsi/dt, d2psi/dt2 at time t on the circle of period T = ``period``."""
    w = math.pi / period
    if t <= period:
        u = max(t, 0.0)
        return math.pi / 2 + w * u - math.sin(w * u), w - w * math.cos(w * u), w * w * math.sin(w * u)
    if t <= 4.0 * period:
        return 1.5 * math.pi + 2.0 * w * (t - period), 2.0 * w, 0.0
    if t <= 5.0 * period:
        u = 5.0 * period - t
        return (9.0 * math.pi - (math.pi / 2 + w * u - math.sin(w * u)), w - w * math.cos(w * u),
                -(w * w * math.sin(w * u)))
    return 9.0 * math.pi - math.pi / 2, 0.0, 0.0


@njit(cache=True)
def circle(t, centre, radius, period, pose, rate, acceleration):
    """rho_d, its rate and its acceleration at t into ``pose``, ``rate``, ``acceleration``."""
    psi, dpsi, ddpsi = circle_angle(t, period)
    c = math.cos(psi)
    s = math.sin(psi)
    pose[0] = centre[0] + radius * c
    pose[1] = centre[1] + radius * s
    pose[2] = centre[2]
    rate[0] = -radius * s * dpsi
    rate[1] = radius * c * dpsi
    rate[2] = 0.0
    acceleration[0] = -radius * c * dpsi * dpsi - radius * s * ddpsi
    acceleration[1] = -radius * s * dpsi * dpsi + radius * c * ddpsi
    acceleration[2] = 0.0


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
        return circle_angle(float(t), float(self.period))

    def __call__(self, t: float) -> DesiredState:
        state = DesiredState(np.empty(3), np.empty(3), np.empty(3))
        circle(float(t), np.asarray(self.centre, dtype=float), float(self.radius), float(self.period),
               state.pose, state.rate, state.acceleration)
        return state
