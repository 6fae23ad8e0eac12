"""The payload pose and rate from encoders, joint rates and strain gauges.

The arms are soft: in closed loop the payload sits tens of millimetres from where the rigid
kinematics of the encoder angles put it, so (testbed.md "Sensing") each beam's modal
coordinates are estimated from its two gauges on the controller's own modal model, and the
sensed pose follows from both arms' flexible forward kinematics (averaged).

The rate, two ways (``ControllerConfig.estimator``):

- ``"observer"`` (the default): a steady-state Kalman filter of the sensed pose on a
  constant-acceleration model of each component (x, y, phi), designed for a bandwidth; the
  rate comes from positions alone (encoders and gauges). The estimate used at sample k is
  the filter's prediction from the samples before k (the model extrapolates over the one
  period): the current gauges do not feed straight through to the torques, so the beams'
  modes above the controller's model (about 200 Hz and up, which the gauges see and the
  two-mode model misreads) are not fed back at once.
- ``"derivative"`` (the project's first estimator): the joint rates through the rigid
  Jacobians plus a filtered derivative of the elastic estimates through the elastic ones.

Why the observer (``coflex stability`` shows it): the joint rates are instantaneous, the
gauges' derivative is not. Where a light part of an arm (a wrist's rotor and stator on the
beam's tip slope) swings against the heavy payload, the payload barely moves and the two
terms of the derivative estimator should cancel, but the elastic one lags (at the Nyquist
frequency the sampled gauges do not see the swing at all). The estimate then feeds the light
motion back with the whole rate gain, which grows with m_hat (the M_hat Lambda rho' part of
the feedforward): above m_hat of about 50 kg the sampled loop has an eigenvalue below -1.
A rate from positions alone has no such mismatch, and the filter keeps the gauges' noise
from pumping the adaptation (the regressor's and s_mu's noise are correlated).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import scipy.linalg
from numba import njit

from ..plant.jit import compiled_only
from ..plant.kinematics import ArmGeometry, arm_geometry, forward, take, unpack_geometry
from ..plant.model import Model
from .config import ESTIMATORS

OBSERVER, DERIVATIVE = range(2)  # positions in ESTIMATORS

# the estimator's state: started (0 / 1), the observer's (p, v, a) rows by (x, y, phi)
# columns, then the derivative filter's previous q (4 n) and its rate (4 n)
E_STARTED, E_OBSERVER, E_PREVIOUS = 0, 1, 10


def state_size(modes: int) -> int:
    return E_PREVIOUS + 8 * modes


class EstimatorParameters(NamedTuple):
    """Everything the estimator needs, built once (:func:`estimator_parameters`)."""

    arms: tuple[ArmGeometry, ArmGeometry]
    gauge_inverse: np.ndarray  # (4 n, 8): q = gauge_inverse @ strain
    kind: int  # OBSERVER or DERIVATIVE
    transition: np.ndarray  # (3, 3) the observer's constant-acceleration model over one period
    gain: np.ndarray  # (3,) its steady-state Kalman gain on (p, v, a)
    filter_weight: float  # the derivative filter's weight of the last rate
    period: float  # s


def gauge_inverse(model: Model) -> np.ndarray:
    """q of the four beams (B1, B2, B5, B4; n each) from the 8 gauges: strain = (h/2) C q for
    each beam's two gauges. With more modes than gauges the deflection of least elastic energy
    that meets the gauges (K^-1 weighted minimum norm); with fewer, the least-squares fit."""
    n = model.n
    inverse = np.zeros((4 * n, 8))
    half_thickness = 0.5 * model.parameters.beam_thickness
    for b in range(4 if n else 0):
        gauge = half_thickness * model.gauge_curvature[b]
        if n > gauge.shape[0]:
            compliance = np.linalg.inv(model.stiffness[b])
            block = compliance @ gauge.T @ np.linalg.inv(gauge @ compliance @ gauge.T)
        else:
            block = np.linalg.pinv(gauge)
        inverse[b * n:(b + 1) * n, 2 * b:2 * b + 2] = block
    return inverse


def observer_gain(period: float, bandwidth_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """The transition matrix and steady-state Kalman gain of one pose component's filter.

    Model: p''' white (intensity S), measurement p_k with noise variance R; the continuous
    filter's natural frequency is (S / (R period))^(1/6), set here to 2 pi ``bandwidth_hz``.
    """
    h = period
    transition = np.array([[1.0, h, 0.5 * h * h], [0.0, 1.0, h], [0.0, 0.0, 1.0]])
    intensity = (2.0 * math.pi * bandwidth_hz) ** 6 * h  # S / R
    process = intensity * np.array([[h**5 / 20, h**4 / 8, h**3 / 6], [h**4 / 8, h**3 / 3, h**2 / 2],
                                    [h**3 / 6, h**2 / 2, h]])
    measurement = np.array([[1.0, 0.0, 0.0]])
    covariance = scipy.linalg.solve_discrete_are(transition.T, measurement.T, process, np.eye(1))
    gain = covariance @ measurement.T / (measurement @ covariance @ measurement.T + 1.0)
    return transition, np.ascontiguousarray(gain[:, 0])


def estimator_parameters(model: Model, kind: str, sample_period: float, bandwidth_hz: float,
                         rate_filter_hz: float) -> EstimatorParameters:
    transition, gain = observer_gain(sample_period, bandwidth_hz)
    time_constant = 1.0 / (2.0 * math.pi * rate_filter_hz)
    return EstimatorParameters(
        arms=(arm_geometry(model, 0), arm_geometry(model, 1)),
        gauge_inverse=gauge_inverse(model),
        kind=ESTIMATORS.index(kind),
        transition=transition,
        gain=gain,
        filter_weight=time_constant / (time_constant + sample_period),
        period=float(sample_period),
    )


@compiled_only
def unpack_estimator(data, o, n, borrow):
    """The :class:`EstimatorParameters` (n modes per beam) that ``plant.kinematics.flatten``
    wrote at offset ``o`` (views into ``data``; ``borrow``: views that count no references, as
    ``plant.kinematics.take``'s), and the offset after them."""
    arm1, o = unpack_geometry(data, o, n, borrow)
    arm2, o = unpack_geometry(data, o, n, borrow)
    gauge, o = take(data, o, 4 * n * 8, borrow)
    kind = int(data[o])
    transition, o = take(data, o + 1, 9, borrow)
    gain, o = take(data, o, 3, borrow)
    return EstimatorParameters((arm1, arm2), gauge.reshape(4 * n, 8), kind, transition.reshape(3, 3), gain,
                               data[o], data[o + 1]), o + 2


@njit(cache=True)
def work_size(modes):
    """The length of :func:`estimate`'s work buffer: one arm's pose and Jacobians."""
    return 3 + 9 + 6 * modes


@njit(cache=True)
def estimate(e, state, theta, omega, strain, phi_reference, pose, rate, elastic, work):
    """One sample: the payload pose and rate into ``pose`` and ``rate``, the beams' modal
    coordinates (B1, B2, B5, B4) into ``elastic``; advances ``state``.

    ``theta``, ``omega`` per arm in arm order (2 x 3), ``strain`` the 8 gauges; ``work``
    (:func:`work_size`): temporaries.
    """
    n = e.arms[0].tip_phi.shape[1]
    modes = 4 * n
    for i in range(modes):
        acc = 0.0
        for k in range(8):
            acc += e.gauge_inverse[i, k] * strain[k]
        elastic[i] = acc
    started = state[E_STARTED] != 0.0
    elastic_rate = state[E_PREVIOUS + modes:E_PREVIOUS + 2 * modes]  # the derivative filter's q'
    if e.kind == DERIVATIVE:  # backward-Euler discretization of s / (tau s + 1)
        f = e.filter_weight
        for i in range(modes):
            q_rate = 0.0
            if started:
                q_rate = f * elastic_rate[i] + (1.0 - f) * (elastic[i] - state[E_PREVIOUS + i]) / e.period
            state[E_PREVIOUS + i] = elastic[i]
            elastic_rate[i] = q_rate
    # the sensed pose from both arms' flexible kinematics, averaged; for the derivative
    # estimator also rho' = J_theta theta' + J_e q' of each arm (eq. 5), averaged
    arm_pose = work[0:3]
    jacobian_theta = work[3:12].reshape(3, 3)
    jacobian_elastic = work[12:12 + 6 * n].reshape(3, 2 * n)
    for r in range(3):
        pose[r] = 0.0
        rate[r] = 0.0
    for arm in range(2):
        q = elastic[arm * 2 * n:(arm + 1) * 2 * n]
        forward(e.arms[arm], theta[arm], q, True, phi_reference, arm_pose, jacobian_theta, jacobian_elastic)
        for r in range(3):
            pose[r] += 0.5 * arm_pose[r]
            if e.kind == DERIVATIVE:
                acc = 0.0
                for c in range(3):
                    acc += jacobian_theta[r, c] * omega[arm, c]
                for c in range(2 * n):
                    acc += jacobian_elastic[r, c] * elastic_rate[arm * 2 * n + c]
                rate[r] += 0.5 * acc
    if e.kind == OBSERVER:  # p, v, a of each component: the prediction is the estimate, then correct
        x = state[E_OBSERVER:E_OBSERVER + 9].reshape(3, 3)
        if not started:
            for r in range(3):
                x[0, r] = pose[r]
                x[1, r] = 0.0
                x[2, r] = 0.0
        else:
            t = e.transition
            for r in range(3):
                position = t[0, 0] * x[0, r] + t[0, 1] * x[1, r] + t[0, 2] * x[2, r]
                velocity = t[1, 0] * x[0, r] + t[1, 1] * x[1, r] + t[1, 2] * x[2, r]
                acceleration = t[2, 0] * x[0, r] + t[2, 1] * x[1, r] + t[2, 2] * x[2, r]
                innovation = pose[r] - position
                if r == 2:
                    innovation = math.atan2(math.sin(innovation), math.cos(innovation))
                pose[r] = position
                rate[r] = velocity
                x[0, r] = position + e.gain[0] * innovation
                x[1, r] = velocity + e.gain[1] * innovation
                x[2, r] = acceleration + e.gain[2] * innovation
    state[E_STARTED] = 1.0


@dataclass(frozen=True)
class PayloadEstimate:
    pose: np.ndarray
    rate: np.ndarray
    elastic: np.ndarray  # (4, n): modal coordinates per beam (B1, B2, B5, B4)


class PayloadEstimator:
    """The estimator on its own, on the testbed's signals (joints 1..6, gauges 1..8)."""

    def __init__(self, parameters: EstimatorParameters):
        self.parameters = parameters
        self.modes = parameters.arms[0].tip_phi.shape[1]
        self.state = np.zeros(state_size(self.modes))

    def reset(self) -> None:
        self.state[:] = 0.0

    def update(self, measurements, phi_reference: float = 0.0) -> PayloadEstimate:
        """Advance by one sample and estimate the payload pose and rate."""
        theta, omega = arm_order(measurements.theta), arm_order(measurements.omega)
        pose, rate, elastic = np.empty(3), np.empty(3), np.empty(4 * self.modes)
        estimate(self.parameters, self.state, theta, omega, np.asarray(measurements.strain, dtype=float),
                 float(phi_reference), pose, rate, elastic, np.empty(work_size(self.modes)))
        return PayloadEstimate(pose, rate, elastic.reshape(4, self.modes))


def arm_order(values) -> np.ndarray:
    """Joints 1..6 as the two arms' joints in arm order (2 x 3: joints 1, 2, 3 and 6, 5, 4)."""
    v = np.asarray(values, dtype=float)
    return np.array([[v[0], v[1], v[2]], [v[5], v[4], v[3]]])
