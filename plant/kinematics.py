"""Forward kinematics of each arm, rigid or flexible, with its Jacobians (plain numpy).

For the controller: the payload pose rho = F_i(theta_i, q_i) reached by arm i and the
Jacobians J_itheta = dF_i/dtheta_i, J_ie = dF_i/dq_i of the paper's eq. (5), from joint angles
in arm order (arm 1: joints 1, 2, 3; arm 2: joints 6, 5, 4) and the beams' modal coordinates
of a :class:`plant.model.Model` (which need not be the plant's own modal model).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .model import Model
from .testbed import ARM_JOINTS

@dataclass(frozen=True)
class ArmPose:
    """Payload pose reached by one arm and its Jacobians (world-frame rho = (x, y, phi))."""

    pose: np.ndarray
    jacobian_theta: np.ndarray  # 3 x 3
    jacobian_elastic: np.ndarray  # 3 x 2n


def arm_forward(model: Model, arm: int, theta_arm, q_arm=None, phi_reference: float = 0.0) -> ArmPose:
    """Payload pose from arm ``arm`` (0 or 1) and dF/dtheta, dF/dq at (theta, q).

    ``q_arm`` holds the modal coordinates of the arm's two bodies from its base outwards
    (None: rigid). phi is returned on the branch nearest ``phi_reference``. Scalar
    arithmetic throughout: the controller calls this four times per sample.
    """
    n = model.n
    theta = [float(x) for x in theta_arm]
    q = [0.0] * (2 * n) if q_arm is None else [float(x) for x in q_arm]
    x, y = float(model.base[arm][0]), float(model.base[arm][1])
    angle = 0.0
    joints = []
    tips = []  # (tip x, tip y, body angle, body index, column offset)
    for k in range(2):
        b = 2 * arm + k
        layout = model.bodies[b]
        angle += theta[k]
        joints.append((x, y))
        deflection = 0.0
        slope = 0.0
        for j in range(n):
            deflection += model.tip_phi[b, j] * q[k * n + j]
            slope += model.tip_slope[b, j] * q[k * n + j]
        c, s = math.cos(angle), math.sin(angle)
        reach = layout.base_side.length + layout.modes.length
        tx = x + reach * c - deflection * s
        ty = y + reach * s + deflection * c
        tips.append((tx, ty, c, s, b, k * n))
        angle += slope
        x = tx + layout.far_side.length * math.cos(angle)
        y = ty + layout.far_side.length * math.sin(angle)
    joints.append((x, y))
    angle += theta[2]
    half = model.payload[4]
    mx, my = x + half * math.cos(angle), y + half * math.sin(angle)
    phi = angle + model.wrist_offset[arm]
    phi = phi_reference + math.remainder(phi - phi_reference, 2.0 * math.pi)
    j_theta = np.empty((3, 3))
    for k, (jx, jy) in enumerate(joints):  # d(mid)/d(theta_k) = S (mid - joint_k)
        j_theta[0, k] = -(my - jy)
        j_theta[1, k] = mx - jx
        j_theta[2, k] = 1.0
    j_elastic = np.zeros((3, 2 * n))
    for tx, ty, c, s, b, offset in tips:
        for j in range(n):
            w, slope = model.tip_phi[b, j], model.tip_slope[b, j]
            j_elastic[0, offset + j] = -w * s - slope * (my - ty)
            j_elastic[1, offset + j] = w * c + slope * (mx - tx)
            j_elastic[2, offset + j] = slope
    return ArmPose(np.array([mx, my, phi]), j_theta, j_elastic)


def arm_joint_angles(theta) -> tuple[np.ndarray, np.ndarray]:
    """Split joint angles 1..6 into the two arms' angles in arm order."""
    theta = np.asarray(theta, dtype=float)
    return (np.array([theta[j - 1] for j in ARM_JOINTS[0]]),
            np.array([theta[j - 1] for j in ARM_JOINTS[1]]))


def joint_torques(tau_arm_1, tau_arm_2) -> np.ndarray:
    """Joint torques 1..6 from the two arms' torques in arm order."""
    tau = np.zeros(6)
    for arm_tau, joints in zip((tau_arm_1, tau_arm_2), ARM_JOINTS):
        for value, j in zip(arm_tau, joints):
            tau[j - 1] = value
    return tau
