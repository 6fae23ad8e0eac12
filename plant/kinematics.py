"""Forward kinematics of each arm, rigid or flexible, with its Jacobians (plain numpy).

For the controller: the payload pose rho = F_i(theta_i, q_i) reached by arm i and the
Jacobians J_itheta = dF_i/dtheta_i, J_ie = dF_i/dq_i of the paper's eq. (5), from joint angles
in arm order (arm 1: joints 1, 2, 3; arm 2: joints 6, 5, 4) and the beams' modal coordinates
of a :class:`plant.model.Model` (which need not be the plant's own modal model).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .model import Model
from .testbed import ARM_JOINTS

_S = np.array([[0.0, -1.0], [1.0, 0.0]])


def _direction(angle: float) -> np.ndarray:
    return np.array([np.cos(angle), np.sin(angle)])


@dataclass(frozen=True)
class ArmPose:
    """Payload pose reached by one arm and its Jacobians (world-frame rho = (x, y, phi))."""

    pose: np.ndarray
    jacobian_theta: np.ndarray  # 3 x 3
    jacobian_elastic: np.ndarray  # 3 x 2n


def arm_forward(model: Model, arm: int, theta_arm, q_arm=None, phi_reference: float = 0.0) -> ArmPose:
    """Payload pose from arm ``arm`` (0 or 1) and dF/dtheta, dF/dq at (theta, q).

    ``q_arm`` holds the modal coordinates of the arm's two bodies from its base outwards
    (None: rigid). phi is returned on the branch nearest ``phi_reference``.
    """
    n = model.n
    theta_arm = np.asarray(theta_arm, dtype=float)
    q_arm = np.zeros(2 * n) if q_arm is None else np.asarray(q_arm, dtype=float)
    position = model.base[arm].astype(float).copy()
    angle = 0.0
    joint_points = []
    tips = []  # (tip position, body angle, tip_phi, tip_slope, column offset)
    for k in range(2):
        b = 2 * arm + k
        layout = model.bodies[b]
        angle += theta_arm[k]
        joint_points.append(position.copy())
        q = q_arm[k * n:(k + 1) * n]
        deflection = model.tip_phi[b] @ q if n else 0.0
        slope = model.tip_slope[b] @ q if n else 0.0
        tip = position + (layout.base_side.length + layout.modes.length) * _direction(angle) \
            + deflection * _direction(angle + np.pi / 2)
        tips.append((tip, angle, model.tip_phi[b], model.tip_slope[b], k * n))
        angle += slope
        position = tip + layout.far_side.length * _direction(angle)
    joint_points.append(position.copy())
    angle += theta_arm[2]
    half = model.payload[4]
    mid = position + half * _direction(angle)
    phi = angle + model.wrist_offset[arm]
    phi = phi_reference + np.angle(np.exp(1j * (phi - phi_reference)))
    j_theta = np.zeros((3, 3))
    for k, point in enumerate(joint_points):
        j_theta[0:2, k] = _S @ (mid - point)
        j_theta[2, k] = 1.0
    j_elastic = np.zeros((3, 2 * n))
    for tip, body_angle, tip_phi, tip_slope, offset in tips:
        normal = _direction(body_angle + np.pi / 2)
        for j in range(n):
            j_elastic[0:2, offset + j] = tip_phi[j] * normal + tip_slope[j] * (_S @ (mid - tip))
            j_elastic[2, offset + j] = tip_slope[j]
    return ArmPose(np.array([mid[0], mid[1], phi]), j_theta, j_elastic)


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
