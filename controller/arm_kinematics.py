"""Forward kinematics of one arm in plain Python floats, for the controller's sample loop.

The same chain as :func:`plant.kernel.arm_forward`, written in the same order of operations
so that the poses and Jacobians agree with it to the last bit: from the shoulder,
each body's base-side part and beam reach out along the body's joint angle, the beam's tip
deflects by tip_phi . q and turns by tip_slope . q, the far-side part continues along the
turned tip, and the payload's midpoint lies half its length beyond the wrist.

Why a copy: the controller evaluates four of these per sample on 3-vectors, where calling
the compiled kernel (argument unboxing, three arrays boxed per call) costs more than the
arithmetic, and the controller must also run where a numba compile is not affordable
(an emulated guest).
"""

from __future__ import annotations

from dataclasses import dataclass
from math import atan2, cos, sin
from typing import NamedTuple

from plant.model import L_BASE, L_BEAM, L_FAR, Model

Vector3 = tuple[float, float, float]


@dataclass(frozen=True, slots=True)
class BodyGeometry:
    """One flexible body of an arm, from its base-side end."""

    reach: float  # base-side part plus beam (m)
    far_length: float  # far-side part (m)
    tip_phi: tuple[float, ...]  # tip deflection of each mode (m per unit q)
    tip_slope: tuple[float, ...]  # tip slope of each mode (rad per unit q)


@dataclass(frozen=True, slots=True)
class ArmGeometry:
    """What the forward kinematics of arm ``arm`` (0 or 1) needs from a modal model."""

    arm: int
    base: tuple[float, float]  # shoulder joint position (m)
    bodies: tuple[BodyGeometry, BodyGeometry]  # from the base outwards
    modes: int  # n, modes per beam
    half_length: float  # half the payload's length (m)
    wrist_offset: float  # payload axis from the wrist = phi + offset (rad)

    @classmethod
    def of(cls, model: Model, arm: int) -> ArmGeometry:
        g = model.geometry
        bodies = tuple(BodyGeometry(reach=float(g[b, L_BASE] + g[b, L_BEAM]), far_length=float(g[b, L_FAR]),
                                    tip_phi=tuple(model.tip_phi[b].tolist()),
                                    tip_slope=tuple(model.tip_slope[b].tolist()))
                       for b in (2 * arm, 2 * arm + 1))
        return cls(arm=arm, base=(float(model.base[arm, 0]), float(model.base[arm, 1])), bodies=bodies,
                   modes=model.n, half_length=float(model.payload[4]), wrist_offset=float(model.wrist_offset[arm]))


class ArmPose(NamedTuple):
    """Payload pose reached by one arm (world frame, (x, y, phi)) and its Jacobians, each flat
    in row-major order (``np.array(jacobian_theta).reshape(3, 3)`` is the matrix)."""

    pose: Vector3
    jacobian_theta: tuple[float, ...]  # d pose / d theta, 3 x 3
    jacobian_elastic: tuple[float, ...] = ()  # d pose / d q, 3 x 2n (empty: rigid)


def rigid_forward(geometry: ArmGeometry, theta: Vector3, phi_reference: float) -> ArmPose:
    """The arm as rigid bodies (q = 0); phi on the branch nearest ``phi_reference``."""
    x, y = geometry.base
    joints_x = [x]
    joints_y = [y]
    angle = 0.0
    for theta_k, body in zip(theta, geometry.bodies):
        angle += theta_k
        c = cos(angle)
        s = sin(angle)
        # the beam's tip at reach along the body, the far-side part straight on (no slope)
        x = x + body.reach * c + body.far_length * c
        y = y + body.reach * s + body.far_length * s
        joints_x.append(x)
        joints_y.append(y)
    pose = _payload_pose(geometry, x, y, angle + theta[2], phi_reference)
    return ArmPose(pose, _jacobian_theta(pose, joints_x, joints_y))


def flexible_forward(geometry: ArmGeometry, theta: Vector3, q, phi_reference: float) -> ArmPose:
    """The arm with its beams deflected by the modal coordinates ``q`` (the two bodies' n
    modes each, from the base outwards); phi on the branch nearest ``phi_reference``."""
    n = geometry.modes
    x, y = geometry.base
    joints_x = [x]
    joints_y = [y]
    tips = []  # per body: (x, y, cos, sin) of the beam's tip
    angle = 0.0
    for k, (theta_k, body) in enumerate(zip(theta, geometry.bodies)):
        angle += theta_k
        deflection = 0.0
        slope = 0.0
        for w, w_slope, q_j in zip(body.tip_phi, body.tip_slope, q[k * n:(k + 1) * n]):
            deflection += w * q_j
            slope += w_slope * q_j
        c = cos(angle)
        s = sin(angle)
        tip_x = x + body.reach * c - deflection * s
        tip_y = y + body.reach * s + deflection * c
        tips.append((tip_x, tip_y, c, s))
        angle += slope
        x = tip_x + body.far_length * cos(angle)
        y = tip_y + body.far_length * sin(angle)
        joints_x.append(x)
        joints_y.append(y)
    pose = _payload_pose(geometry, x, y, angle + theta[2], phi_reference)
    mx, my, _ = pose
    # d pose / d q_j: the mode moves its beam's tip by tip_phi_j (-s, c) and turns the rest
    # of the arm by tip_slope_j
    row_x = []
    row_y = []
    row_phi = []
    for (tip_x, tip_y, c, s), body in zip(tips, geometry.bodies):
        for w, w_slope in zip(body.tip_phi, body.tip_slope):
            row_x.append(-w * s - w_slope * (my - tip_y))
            row_y.append(w * c + w_slope * (mx - tip_x))
            row_phi.append(w_slope)
    return ArmPose(pose, _jacobian_theta(pose, joints_x, joints_y), (*row_x, *row_y, *row_phi))


def _payload_pose(geometry: ArmGeometry, wrist_x: float, wrist_y: float, angle: float,
                  phi_reference: float) -> Vector3:
    half = geometry.half_length
    phi = angle + geometry.wrist_offset - phi_reference
    phi = phi_reference + atan2(sin(phi), cos(phi))
    return (wrist_x + half * cos(angle), wrist_y + half * sin(angle), phi)


def _jacobian_theta(pose: Vector3, joints_x, joints_y) -> tuple[float, ...]:
    """Each joint turns the payload about itself: d pose / d theta_k = (-(y - y_k), x - x_k, 1)."""
    mx, my, _ = pose
    return (-(my - joints_y[0]), -(my - joints_y[1]), -(my - joints_y[2]),
            mx - joints_x[0], mx - joints_x[1], mx - joints_x[2],
            1.0, 1.0, 1.0)
