"""Modal analysis: the closed chain linearized at a consistent configuration at rest.

With no gravity, every configuration with undeformed beams is an equilibrium, and the
linearized motion is M(z0) dz'' + K dz = 0 with K acting on the elastic coordinates only.
Joints free: the rotor inertias are in M, and the three rigid mechanism motions appear as
zero frequencies, which are dropped. Joints locked: the motion is restricted to the null
space of d theta / d z (all six joint angles held), where the elastic frame remains.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import eigh, null_space

from .errors import ParameterError
from .parameters import PlantParameters
from .plant import Plant
from .testbed import default_parameters

JOINT_CONDITIONS = ("locked", "free")


@dataclass(frozen=True)
class ModalResult:
    """Non-zero natural frequencies (Hz, ascending) and mode shapes in z (columns).

    Each mode shape is mass-normalized; ``joint_motion`` holds the joint-angle part
    (rad per unit modal amplitude, joints 1..6) of each mode.
    """

    joints: str
    frequencies_hz: np.ndarray
    mode_shapes: np.ndarray
    joint_motion: np.ndarray
    rigid_modes: int


def modal_analysis(parameters: PlantParameters | None = None, joints: str = "free",
                   payload_pose=None) -> ModalResult:
    """Natural frequencies and mode shapes at ``payload_pose`` (default: the initial one)."""
    if joints not in JOINT_CONDITIONS:
        raise ParameterError(f"joints = {joints!r}: expected one of {JOINT_CONDITIONS}")
    plant = Plant(default_parameters() if parameters is None else parameters)
    if payload_pose is not None:
        plant.reset(payload_pose=payload_pose)
    mass = plant.mass_matrix()
    stiffness = plant.stiffness_matrix()
    jacobian = plant.joint_jacobian()
    if joints == "locked":
        basis = null_space(jacobian)
    else:
        basis = np.eye(plant.dof)
    if basis.shape[1] == 0:
        return ModalResult(joints, np.zeros(0), np.zeros((plant.dof, 0)), np.zeros((6, 0)), 0)
    m_reduced = basis.T @ mass @ basis
    k_reduced = basis.T @ stiffness @ basis
    omega2, vectors = eigh(k_reduced, 0.5 * (m_reduced + m_reduced.T))
    # the closed chain keeps three rigid degrees of freedom when its joints are free
    rigid = 3 if joints == "free" else 0
    elastic = np.arange(omega2.size) >= rigid
    shapes = basis @ vectors[:, elastic]
    return ModalResult(
        joints=joints,
        frequencies_hz=np.sqrt(omega2[elastic]) / (2.0 * np.pi),
        mode_shapes=shapes,
        joint_motion=jacobian @ shapes,
        rigid_modes=rigid,
    )
