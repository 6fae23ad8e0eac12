"""Adapted joint friction: the Coulomb and viscous coefficients of each joint as 12 more
parameters of the paper's adaptation (``ControllerConfig.adapt_friction``).

The testbed's geared joints resist their rate omega with tau_f = -(F_c tanh(omega / v_s) +
F_v omega) (testbed.md; :class:`plant.ActuatorModel`). That torque is linear in
theta_f = (F_c of joints 1..6, F_v of joints 1..6):

    tau_f = -Y_f(omega) theta_f,   Y_f(omega) = [diag(tanh(omega / v_s)), diag(omega)]   (6 x 12),

so the controller adds the feedforward Y_f theta_f_hat to the joint torques of eq. (8) and
adapts theta_f_hat by the law of eq. (23)'s form, driven by s_theta = G s_mu, the joint-space
image of s_mu (G = d theta / d rho of the rigid arms: J_itheta^-1 s_mu for each arm):

    theta_f_hat' = -Gamma_f Y_f^T s_theta,   projected onto theta_f_hat >= 0.

Y_f is evaluated at the joint rates chosen by ``friction_regressor``:

- "desired" (the default): J_itheta^-1 rho_d', the joint image of the desired payload rate.
  The feedforward then has no measured signal in it: no measurement noise in the torques or
  in the adaptation's product (with measured rates it is correlated with s_theta's, the
  mechanism that makes m_hat creep at rest), no velocity feedback (a viscous estimate above
  the joint's true friction fed back on the measured rate is negative damping), and nothing
  adapts while the desired motion stands still (with the reference rates the Coulomb column
  sign(omega_r) s_theta ~ -Lambda |e| drives F_c_hat up as long as any error is left).
- "reference": J_itheta^-1 rho_r', the reference rate of eq. (13) (Slotine and Li's choice).
- "measured": the joint rates (predicted to the instant the torques act when an actuation
  delay is set). With these and v_s equal to the plant's, the feedforward cancels the
  friction error exactly and the paper's Lyapunov argument carries over unchanged
  (docs/controller.md); the other two leave the difference Y_f(omega) - Y_f(omega_d) times
  the true theta_f as a bounded disturbance.

Gamma_f follows testbed.md's rule for Gamma (:func:`friction_adaptation_gain`).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ..plant import testbed
from ..plant.jit import compiled_only
from ..plant.kinematics import forward, inverse
from .config import FRICTION_REGRESSORS

PARAMETERS = 12  # theta_f: Coulomb of joints 1..6, then viscous of joints 1..6
DESIRED, REFERENCE, MEASURED = range(3)  # positions in FRICTION_REGRESSORS
assert FRICTION_REGRESSORS == ("desired", "reference", "measured")


def friction_adaptation_gain(arms, trajectory, omega_c: float, feedback: np.ndarray, shares, velocity: float,
                             rate: float = 4.0, points: int = 200) -> np.ndarray:
    """Diagonal Gamma_f (12) by testbed.md's rule for Gamma: Gamma_f,jj = rate Omega_c T / G_f,jj,
    G_f = int_0^T Y_f^T(omega_d) K_theta^-1 Y_f(omega_d) dt along the desired trajectory, with
    omega_d = J_itheta^-1 rho_d' (the rigid arms on the desired pose) and K_theta the joint-space
    image of K_d: tau_i = -C_i J_itheta^T K_d s_mu = -C_i J_itheta^T K_d J_itheta s_theta,i, so
    K_theta,i^-1 = J_itheta^-1 K_d^-1 J_itheta^-T / C_i. A parameter error then decays at about
    ``rate`` Omega_c over a period of the circle (testbed.md's averaging argument). A column
    that the trajectory never excites (G_f,jj = 0) gets Gamma_f,jj = 0."""
    feedback_inverse = np.linalg.inv(np.asarray(feedback, dtype=float))
    nodes, weights = np.polynomial.legendre.leggauss(points)
    period = trajectory.period
    times = 0.5 * period * (nodes + 1.0)
    weights = 0.5 * period * weights
    branches = (math.copysign(1.0, testbed.INITIAL_JOINT_ANGLES_DEG[2]),
                math.copysign(1.0, testbed.INITIAL_JOINT_ANGLES_DEG[5]))
    n = arms[0].tip_phi.shape[1]
    g = np.zeros(PARAMETERS)
    theta, pose, jacobian = np.empty(3), np.empty(3), np.empty((3, 3))
    for t, w in zip(times, weights):
        d = trajectory(t)
        for arm in range(2):
            pose_d = np.asarray(d.pose, dtype=float)
            reached, _ = inverse(arms[arm], pose_d, np.zeros(2 * n), branches[arm], theta)
            if not reached:
                raise ValueError(f"the desired pose {d.pose} at t = {t:.3f} s is out of arm {arm + 1}'s "
                                 "reach")
            forward(arms[arm], theta, np.zeros(2 * n), False, float(pose_d[2]), pose, jacobian,
                    np.empty((3, 2 * n)))
            jacobian_inverse = np.linalg.inv(jacobian)
            compliance = jacobian_inverse @ feedback_inverse @ jacobian_inverse.T / shares[arm]
            joint_rates = jacobian_inverse @ d.rate
            for k in range(3):
                joint = k if arm == 0 else 5 - k
                g[joint] += w * math.tanh(joint_rates[k] / velocity) ** 2 * compliance[k, k]
                g[6 + joint] += w * joint_rates[k] ** 2 * compliance[k, k]
    excited = g > 1e-12 * g.max() if g.max() > 0.0 else np.zeros(PARAMETERS, dtype=bool)
    gain = np.zeros(PARAMETERS)
    gain[excited] = rate * omega_c * period / g[excited]
    return gain


@compiled_only
def solve3(a, b, x):
    """x = a^-1 b for a 3 x 3 ``a`` (Cramer's rule)."""
    c00 = a[1, 1] * a[2, 2] - a[1, 2] * a[2, 1]
    c01 = a[1, 2] * a[2, 0] - a[1, 0] * a[2, 2]
    c02 = a[1, 0] * a[2, 1] - a[1, 1] * a[2, 0]
    det = a[0, 0] * c00 + a[0, 1] * c01 + a[0, 2] * c02
    x0 = (b[0] * c00 + b[1] * (a[0, 2] * a[2, 1] - a[0, 1] * a[2, 2])
          + b[2] * (a[0, 1] * a[1, 2] - a[0, 2] * a[1, 1]))
    x1 = (b[0] * c01 + b[1] * (a[0, 0] * a[2, 2] - a[0, 2] * a[2, 0])
          + b[2] * (a[0, 2] * a[1, 0] - a[0, 0] * a[1, 2]))
    x2 = (b[0] * c02 + b[1] * (a[0, 1] * a[2, 0] - a[0, 0] * a[2, 1])
          + b[2] * (a[0, 0] * a[1, 1] - a[0, 1] * a[1, 0]))
    x[0] = x0 / det
    x[1] = x1 / det
    x[2] = x2 / det


@compiled_only
def joint_image(jacobians, vector, out):
    """The joint rates 1..6 of both rigid arms that move the payload at ``vector``:
    J_itheta^-1 ``vector`` for each arm (``jacobians`` (2, 3, 3), arm order)."""
    solve3(jacobians[0], vector, out[0:3])
    solve3(jacobians[1], vector, out[3:6])  # in arm order: joints 6, 5, 4
    out[3], out[5] = out[5], out[3]


@njit(cache=True)
def regressor(rates, velocity, y):
    """Y_f's two nonzero entries per joint: y[j] = tanh(omega_j / v_s), y[6 + j] = omega_j."""
    for j in range(6):
        y[j] = math.tanh(rates[j] / velocity)
        y[6 + j] = rates[j]


@njit(cache=True)
def feedforward(theta_f, y, tau):
    """tau += Y_f theta_f_hat (joints 1..6)."""
    for j in range(6):
        tau[j] += y[j] * theta_f[j] + y[6 + j] * theta_f[6 + j]


@njit(cache=True)
def adapt(theta_f, gain, y, s_theta, period):
    """theta_f_hat' = -Gamma_f Y_f^T s_theta over one period (the form of eq. 23), projected onto
    theta_f_hat >= 0 (with a diagonal Gamma_f the projection in Gamma_f^-1's metric)."""
    for i in range(PARAMETERS):
        theta_f[i] = max(theta_f[i] - period * gain[i] * y[i] * s_theta[i % 6], 0.0)
