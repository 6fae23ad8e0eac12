"""The reference testbed's numbers, each in one place with its source.

Sources: the paper (Damaren, "An Adaptive Controller for Two Cooperating Flexible
Manipulators", Tables 1-2 and Sec. 5) and the project's system definition
``shared/testbed.md``, which fixes what the paper leaves open. Every value here is in SI
units (the paper prints c in g m and J in g m^2). Values marked *assumption* are the
project's documented choices, overridable through :class:`plant.PlantParameters`.
"""

from __future__ import annotations

import math

from .parameters import BeamPart, FlexibleBody, Payload, PlantParameters, RigidPart

# Table 1, as printed (l in m, m in kg, c in g m, J in g m^2): (rotor, beam, stator).
TABLE1_AS_PRINTED: dict[str, tuple[tuple[float, float, float, float], ...]] = {
    "B1": ((0.037, 2.66, 1.84, 0.23), (0.406, 0.20, 40.4, 10.9), (0.062, 1.92, 112.0, 8.43)),
    "B2": ((0.082, 1.80, 15.8, 2.19), (0.360, 0.18, 32.3, 7.76), (0.067, 0.93, 54.6, 4.15)),
    "B4": ((0.067, 0.93, 7.99, 1.02), (0.327, 0.19, 26.1, 9.69), (0.112, 2.10, 206.0, 24.3)),
    "B5": ((0.077, 2.23, 10.2, 3.26), (0.390, 0.16, 37.3, 5.69), (0.037, 2.53, 92.5, 131.0)),
}

# testbed.md "Correction": the B4 and B5 beam rows as printed are physically impossible
# (B5's beam has J < c^2/m). Swapping their masses and second moments makes both rows
# homogeneous beams of arm 1's stock; the printed lengths and first moments are kept.
TABLE1_CORRECTED: dict[str, tuple[tuple[float, float, float, float], ...]] = {
    **TABLE1_AS_PRINTED,
    "B4": ((0.067, 0.93, 7.99, 1.02), (0.327, 0.16, 26.1, 5.69), (0.112, 2.10, 206.0, 24.3)),
    "B5": ((0.077, 2.23, 10.2, 3.26), (0.390, 0.19, 37.3, 9.69), (0.037, 2.53, 92.5, 131.0)),
}

# Table 1: payload B3 about joint 3, along the axis from joint 3 to joint 4.
PAYLOAD_LENGTH = 0.598  # m
PAYLOAD_MASS = 15.7  # kg
PAYLOAD_FIRST_MOMENT = 4.670  # kg m (4670 g m)
PAYLOAD_SECOND_MOMENT = 1.950  # kg m^2 (1950 g m^2)

# Table 1: bending stiffness of every beam.
BEAM_EI = 39.3  # N m^2

# Table 2: lumped rotor inertias on the relative joint rates, by joint number (kg m^2).
ROTOR_INERTIA = {1: 0.128, 2: 0.150, 3: 0.0161, 4: 0.0161, 5: 0.307, 6: 0.128}

# testbed.md "Topology": shoulders of arm 1 (joint 1) and arm 2 (joint 6) in the world.
BASE_JOINT_1 = (0.0, 0.0)  # m
BASE_JOINT_6 = (-0.600, 0.0)  # m (base length 0.600 m, Table 1)

# testbed.md "Initial configuration": payload pose rho(0) = (x, y, phi), at rest, undeformed.
INITIAL_PAYLOAD_POSE = (-0.300, 0.900, 0.0)
# testbed.md "Signals": initial joint angles in degrees (elbows pointing outwards).
INITIAL_JOINT_ANGLES_DEG = {
    1: 62.516, 2: 54.860, 3: 62.623, 6: 116.984, 5: -53.979, 4: -63.005,
}

# testbed.md "Left open by the paper" (assumptions).
MODAL_DAMPING_RATIO = 0.01  # assumption: every elastic mode
BEAM_THICKNESS = 0.006  # m, assumption: strip of about 30 x 6 mm, bending direction
GAUGE_FRACTIONS = (0.10, 0.50)  # assumption: from each beam's base-side end
ENCODER_COUNTS_PER_REV = 2**20  # assumption: encoders on the joint side
# assumption, the testbed setting's sensor imperfections (the paper's simulations use exact signals)
JOINT_RATE_RESOLUTION = 1e-4  # rad/s, joint rates from the drives
STRAIN_NOISE_RMS = 1e-6  # white at the sample rate (quarter bridge, 16-bit converter), no offset
TORQUE_RESOLUTION = 1e-3  # N m, torques as the drives apply them
TORQUE_LIMIT = 20.0  # N m per joint, assumption
CONTROL_PERIOD = 0.002  # s (500 Hz), assumption, configurable
# assumption, the testbed setting's actuator imperfections (the paper's simulations assume ideal
# actuators): each torque acts one control period after its sample (a CiA 402 drive latches a
# synchronous RPDO at the next SYNC); Coulomb and viscous friction at every (geared) joint
ACTUATION_DELAY = CONTROL_PERIOD  # s
JOINT_COULOMB_FRICTION = 0.1  # N m
JOINT_VISCOUS_FRICTION = 0.01  # N m s/rad
FRICTION_VELOCITY = 1e-3  # rad/s, assumption: the smooth Coulomb law's tanh(omega / this)

# Sec. 5 of the paper and testbed.md "Desired trajectory" / "Controller".
CIRCLE_CENTRE = (-0.3, 0.75, 0.0)  # rho_c: m, m, rad
CIRCLE_RADIUS = 0.15  # m
TRAJECTORY_PERIOD = 4.0  # T, s; the motion lasts 5 T
MU = 0.8
OMEGA_C = 4.0  # rad/s
LOAD_SHARE_BALANCED = 0.5  # C1 = C2 = 0.5
LOAD_SHARE_SECOND = 0.25  # C1 of the second load-sharing scenario (assumption)
HOLD_TIME = 2.0  # s, assumption: every scenario holds the final pose this long after its 5 T of motion

# Joints in chain order per arm, from each arm's base outwards (motor convention).
ARM_JOINTS = ((1, 2, 3), (6, 5, 4))
# Flexible bodies per arm from base outwards; also the order of the strain gauge pairs.
ARM_BODIES = (("B1", "B2"), ("B5", "B4"))


def _rigid(row: tuple[float, float, float, float]) -> RigidPart:
    length, mass, c_gm, j_gm2 = row
    return RigidPart(length=length, mass=mass, first_moment=c_gm * 1e-3, second_moment=j_gm2 * 1e-3)


def _beam(row: tuple[float, float, float, float]) -> BeamPart:
    length, mass, c_gm, j_gm2 = row
    return BeamPart(length=length, mass=mass, first_moment=c_gm * 1e-3,
                    second_moment=j_gm2 * 1e-3, bending_stiffness=BEAM_EI)


def flexible_bodies(table=None) -> dict[str, FlexibleBody]:
    """The four flexible bodies from a Table-1-shaped mapping (default: corrected rows)."""
    table = TABLE1_CORRECTED if table is None else table
    return {
        name: FlexibleBody(name=name, rotor=_rigid(rows[0]), beam=_beam(rows[1]), stator=_rigid(rows[2]))
        for name, rows in table.items()
    }


def payload() -> Payload:
    return Payload(length=PAYLOAD_LENGTH, mass=PAYLOAD_MASS, first_moment=PAYLOAD_FIRST_MOMENT,
                   second_moment=PAYLOAD_SECOND_MOMENT)


def default_parameters(**changes) -> PlantParameters:
    """The testbed of testbed.md: corrected Table 1, Table 2, geometry, assumptions.

    Keyword arguments replace fields of the resulting :class:`PlantParameters`.
    """
    params = PlantParameters(
        bodies=flexible_bodies(),
        payload=payload(),
        rotor_inertia=(ROTOR_INERTIA[1], ROTOR_INERTIA[2], ROTOR_INERTIA[3], ROTOR_INERTIA[4], ROTOR_INERTIA[5],
                       ROTOR_INERTIA[6]),
        base_joint_1=BASE_JOINT_1,
        base_joint_6=BASE_JOINT_6,
        initial_payload_pose=INITIAL_PAYLOAD_POSE,
        elbow_signs=(
            math.copysign(1.0, INITIAL_JOINT_ANGLES_DEG[2]),
            math.copysign(1.0, INITIAL_JOINT_ANGLES_DEG[5]),
        ),
        damping_ratio=MODAL_DAMPING_RATIO,
        beam_thickness=BEAM_THICKNESS,
        gauge_fractions=GAUGE_FRACTIONS,
    )
    return params.replace(**changes) if changes else params
