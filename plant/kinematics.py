"""Forward kinematics of each arm, rigid or flexible, with its Jacobians (plain numpy).

For the controller: the payload pose rho = F_i(theta_i, q_i) reached by arm i and the
Jacobians J_itheta = dF_i/dtheta_i, J_ie = dF_i/dq_i of the paper's eq. (5), from joint angles
in arm order (arm 1: joints 1, 2, 3; arm 2: joints 6, 5, 4) and the beams' modal coordinates
of a :class:`plant.model.Model` (which need not be the plant's own modal model).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import kernel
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
    (None: rigid). phi is returned on the branch nearest ``phi_reference``. Compiled
    (:func:`plant.kernel.arm_forward`): the controller calls this four times per sample.
    """
    n = model.n
    theta = np.ascontiguousarray(theta_arm, dtype=np.float64)
    q = np.zeros(2 * n) if q_arm is None else np.ascontiguousarray(q_arm, dtype=np.float64)
    pose, j_theta, j_elastic = kernel.arm_forward(arm, theta, q, n, model.geometry, model.tip_phi,
                                                  model.tip_slope, model.base, model.payload,
                                                  model.wrist_offset, float(phi_reference))
    return ArmPose(pose, j_theta, j_elastic)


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
