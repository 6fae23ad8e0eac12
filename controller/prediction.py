"""The state at the instant the torques act: prediction over the actuators' transport delay.

A torque computed from the sample at t acts from t + D (``ControllerConfig.actuation_delay``;
a CiA 402 drive applies a synchronous torque one SYNC later). The paper's law, eqs. (13)-(23),
is evaluated on the state predicted for t + D and on the desired trajectory at t + D:

- The payload's pose and rate (the estimator's, at t): the estimated rate carried forward
  with the desired trajectory's change over the delay, rho(t + D) = rho + D rho' +
  [rho_d(t + D) - rho_d(t) - D rho_d'(t)] and rho'(t + D) = rho' + rho_d'(t + D) - rho_d'(t)
  (the desired acceleration integrated exactly). The payload is heavy and its rate comes from
  the estimator's 20 Hz filter: over a few milliseconds this is what is predictable.
- The joint rates omega (the mu-tip rate's rigid part, eq. 7). They carry the arms' fast
  motion, which the delay turns from damped into growing (arm 2's 72 Hz chain mode, fed back
  through the joint rates, is what runs away at 2 periods of delay). A joint's acceleration
  is the motor torque through the joint's own inertia plus what the rest of the robot (beams,
  payload, friction) does to it. Over a few milliseconds the beams isolate each joint, so the first
  part follows from the torques still in transit (the controller gave them), and the second,
  g, is measured over the last period and held:

      omega(t + D) = omega + I^-1 int_t^(t+D) tau(s) ds + D g_f,
      g = (omega - omega_prev) / h - I^-1 tau over the last period,  g_f = g low-passed.

  I^-1 is the instantaneous joint-rate response to joint torques of the controller's own
  model, G M^-1 G^T (M the chain's mass matrix, G = d theta / d z): about the rotor inertias
  of Table 2 plus the rigid parts at each joint (:func:`inverse_joint_inertia`). g_f is a
  first-order low pass of g at ``prediction_filter_hz`` (20 Hz by default, the payload
  observer's bandwidth): g subtracts the torques' modelled effect from the measured
  acceleration, so with the measurements held the controller feeds its own torques back
  through D I^-1; unfiltered, that loop is unstable on its own at high m_hat and the closed
  loop then depends on the plant cancelling it exactly (docs/controller.md, "Actuation delay
  and joint friction": the measurements behind this choice).
- The joint angles (the mu-tip pose's rigid part, eq. 6): the trapezoid of the joint rates now
  and predicted.

The controller keeps in its state the torques it gave at the last :data:`HISTORY` samples,
the joint rates of the last sample and g_f; :func:`torque_weights` says how long each of those
torques acts within a window, as the plant's actuator model schedules them (a torque given at
sample j acts over [t_j + D, t_(j+1) + D)).
"""

from __future__ import annotations

import functools
import math

import numpy as np
from numba import njit

from ..plant import Plant, testbed
from .config import MAX_PREDICTED_PERIODS

# the torques remembered: those that act within [t - h, t + D) for the longest D
HISTORY = MAX_PREDICTED_PERIODS + 2


def torque_weights(delay: float, period: float, start: float, stop: float) -> np.ndarray:
    """Seconds of the window [t + start, t + stop) during which the torque given at sample
    k - 1 - j acts (j = 0 .. HISTORY - 1, t = t_k): it acts over [D - (j + 1) h, D - j h)."""
    j = np.arange(HISTORY)
    low = delay - (j + 1) * period
    high = delay - j * period
    return np.ascontiguousarray(np.maximum(0.0, np.minimum(high, stop) - np.maximum(low, start)))


@functools.lru_cache(maxsize=8)
def _inverse_joint_inertia(modes_per_beam: int) -> np.ndarray:
    plant = Plant(testbed.default_parameters(modes_per_beam=modes_per_beam))
    g = plant.joint_jacobian()
    return g @ np.linalg.solve(plant.mass_matrix(), g.T)


def inverse_joint_inertia(modes_per_beam: int) -> np.ndarray:
    """G M^-1 G^T (6 x 6, joints 1..6, 1/(kg m^2)): the joint accelerations per joint torque
    of the controller's own model (the testbed with ``modes_per_beam`` modes) in its initial
    configuration, at the instant a torque changes (before the beams deflect). Nearly
    diagonal: each joint's rotor inertia (Table 2) and the rigid parts next to it."""
    return _inverse_joint_inertia(int(modes_per_beam)).copy()


@njit(cache=True)
def predict_joint_rates(delay, period, filter_weight, inverse_inertia, transit, last, omega, previous, free,
                        torques, out, work):
    """omega(t + D) of joints 1..6 into ``out`` (see the module), and g_f updated in ``free``:
    ``omega`` now, ``previous`` those of the sample before, ``torques`` (HISTORY, 6) those given
    at samples k - 1, k - 2, ..., ``transit`` and ``last`` the :func:`torque_weights` of the
    windows [0, D) and [-h, 0), ``filter_weight`` the low pass's weight of the last g_f;
    ``work``: 12 temporaries."""
    h = period
    impulse = work[0:6]  # int_t^(t+D) tau, and the mean of tau over the last period
    mean_last = work[6:12]
    for i in range(6):
        impulse[i] = 0.0
        mean_last[i] = 0.0
    for j in range(torques.shape[0]):
        for i in range(6):
            impulse[i] += transit[j] * torques[j, i]
            mean_last[i] += last[j] * torques[j, i] / h
    for i in range(6):
        moved = 0.0
        motor = 0.0
        for c in range(6):
            moved += inverse_inertia[i, c] * impulse[c]
            motor += inverse_inertia[i, c] * mean_last[c]
        measured = (omega[i] - previous[i]) / h - motor  # g: what the rest of the robot gives the joint
        free[i] = filter_weight * free[i] + (1.0 - filter_weight) * measured
        out[i] = omega[i] + moved + delay * free[i]


@njit(cache=True)
def remember(omega, applied, previous, torques):
    """After a sample: its joint rates ``omega`` and the torques ``applied`` (joints 1..6)
    become ``previous`` and the newest of ``torques`` (HISTORY, 6)."""
    for i in range(6):
        previous[i] = omega[i]
    for j in range(torques.shape[0] - 1, 0, -1):
        for i in range(6):
            torques[j, i] = torques[j - 1, i]
    for i in range(6):
        torques[0, i] = applied[i]


def filter_weight(period: float, corner_hz: float) -> float:
    """The weight of the last value in the backward-Euler first-order low pass at ``corner_hz``."""
    time_constant = 1.0 / (2.0 * math.pi * corner_hz)
    return time_constant / (time_constant + period)
