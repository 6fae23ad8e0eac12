"""Forward kinematics of one arm, rigid or flexible, with its Jacobians: one compiled
implementation for the plant's kernel and the controller.

The payload pose rho = F_i(theta_i, q_i) reached by arm i and the Jacobians
J_itheta = dF_i/dtheta_i and J_ie = dF_i/dq_i of the paper's eq. (5). Joint angles are in
arm order (arm 1: joints 1, 2, 3; arm 2: joints 6, 5, 4); q_i holds the modal coordinates of
the arm's two bodies from its base outwards, on a :class:`plant.model.Model` that need not be
the plant's own (the controller has its own modal model).

From the shoulder, each body's base-side part and beam reach out along the body's joint
angle, the beam's tip deflects by tip_phi . q and turns by tip_slope . q, the far-side part
continues along the turned tip, and the payload's midpoint lies half its length beyond the
wrist.

The closed chain's coordinate charts (:mod:`plant.chain`) are built from two more pieces here:
:func:`link`, each body's transform from its base-side joint to its far-side joint, and
:func:`solve_dyad`, the closed-form solution of three consecutive joints of a planar chain
whose end frame is known (two-link inverse kinematics on the chords of the deformed bodies);
:func:`inverse` is that solution for one arm reaching a payload pose.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numba import njit

from .jit import borrowed, compiled_only
from .model import L_BASE, L_BEAM, L_FAR, Model
from .testbed import ARM_JOINTS


class ArmGeometry(NamedTuple):
    """What the forward kinematics of one arm needs from a modal model (numba takes it as is)."""

    base: np.ndarray  # (2,) shoulder joint position, m
    reach: np.ndarray  # (2,) per body: base-side part plus beam, m
    far_length: np.ndarray  # (2,) per body: far-side part, m
    tip_phi: np.ndarray  # (2, n) tip deflection of each mode, m per unit q
    tip_slope: np.ndarray  # (2, n) tip slope of each mode, rad per unit q
    half_length: float  # half the payload's length, m
    wrist_offset: float  # payload axis from the wrist = phi + offset, rad


def flatten(item, values: list[float] | None = None) -> list[float]:
    """Every number of ``item`` in order (named tuples and tuples field by field, arrays
    flattened row-major, scalars as floats): the flat layout that compiled entry points take
    instead of nested named tuples, which numba types anew on every call from Python (some
    ten microseconds for fifty arrays; far more when two copies of the same classes are loaded,
    as an FMU's bundled copy beside this one). ``unpack_*`` functions read it back."""
    values = [] if values is None else values
    if isinstance(item, tuple):
        for field in item:
            flatten(field, values)
    else:
        values.extend(np.asarray(item, dtype=np.float64).ravel().tolist())
    return values


@compiled_only
def take(data, offset, size, borrow):
    """The ``size`` numbers at ``offset`` of a flat layout (a view; ``borrow``: one that counts no
    references, :func:`plant.jit.borrowed`, for use within the call ``data`` was given to) and
    the offset after them."""
    view = data[offset:offset + size]
    return (borrowed(view) if borrow else view), offset + size


@compiled_only
def take_matrix(data, offset, rows, columns, borrow):
    """:func:`take` of ``rows`` x ``columns`` numbers, as that matrix."""
    view, offset = take(data, offset, rows * columns, borrow)
    return view.reshape(rows, columns), offset


@compiled_only
def unpack_geometry(data, o, n, borrow):
    """The :class:`ArmGeometry` (n modes per beam) that :func:`flatten` wrote at offset ``o``,
    and the offset after it (``borrow``: as :func:`take`)."""
    base, o = take(data, o, 2, borrow)
    reach, o = take(data, o, 2, borrow)
    far_length, o = take(data, o, 2, borrow)
    tip_phi, o = take(data, o, 2 * n, borrow)
    tip_slope, o = take(data, o, 2 * n, borrow)
    return ArmGeometry(base, reach, far_length, tip_phi.reshape(2, n), tip_slope.reshape(2, n),
                       data[o], data[o + 1]), o + 2


def arm_geometry(model: Model, arm: int) -> ArmGeometry:
    """The geometry of arm ``arm`` (0 or 1) of ``model``."""
    bodies = [2 * arm, 2 * arm + 1]
    g = model.geometry
    return ArmGeometry(
        base=np.ascontiguousarray(model.base[arm], dtype=np.float64),
        reach=np.ascontiguousarray(g[bodies, L_BASE] + g[bodies, L_BEAM], dtype=np.float64),
        far_length=np.ascontiguousarray(g[bodies, L_FAR], dtype=np.float64),
        tip_phi=np.ascontiguousarray(model.tip_phi[bodies], dtype=np.float64).reshape(2, model.n),
        tip_slope=np.ascontiguousarray(model.tip_slope[bodies], dtype=np.float64).reshape(2, model.n),
        half_length=float(model.payload[4]),
        wrist_offset=float(model.wrist_offset[arm]),
    )


@njit(cache=True)
def forward(geometry, theta, q, flexible, phi_reference, pose, jacobian_theta, jacobian_elastic):
    """Fill ``pose`` (3), ``jacobian_theta`` (3 x 3) and, if ``flexible``, ``jacobian_elastic``
    (3 x 2n) for the arm at joint angles ``theta`` (3, arm order) and modal coordinates ``q``
    (2n; ignored when not ``flexible``: the rigid arm, q = 0). phi lies on the branch nearest
    ``phi_reference``."""
    n = geometry.tip_phi.shape[1]
    x = geometry.base[0]
    y = geometry.base[1]
    # each joint's position waits in jacobian_theta's first two rows until the payload's is known;
    # the beams' tip frames (x, y, cos, sin) in scalars: arrays here would be allocations
    jacobian_theta[0, 0] = y
    jacobian_theta[1, 0] = x
    tip_x0 = tip_y0 = c0 = s0 = tip_x1 = tip_y1 = c1 = s1 = 0.0
    angle = 0.0
    for k in range(2):
        angle += theta[k]
        c = math.cos(angle)
        s = math.sin(angle)
        deflection = 0.0
        slope = 0.0
        if flexible:
            for j in range(n):
                deflection += geometry.tip_phi[k, j] * q[k * n + j]
                slope += geometry.tip_slope[k, j] * q[k * n + j]
        tip_x = x + geometry.reach[k] * c - deflection * s
        tip_y = y + geometry.reach[k] * s + deflection * c
        if k == 0:
            tip_x0, tip_y0, c0, s0 = tip_x, tip_y, c, s
        else:
            tip_x1, tip_y1, c1, s1 = tip_x, tip_y, c, s
        angle += slope
        x = tip_x + geometry.far_length[k] * math.cos(angle)
        y = tip_y + geometry.far_length[k] * math.sin(angle)
        jacobian_theta[0, k + 1] = y
        jacobian_theta[1, k + 1] = x
    angle += theta[2]
    half = geometry.half_length
    mx = x + half * math.cos(angle)
    my = y + half * math.sin(angle)
    phi = angle + geometry.wrist_offset - phi_reference
    pose[0] = mx
    pose[1] = my
    pose[2] = phi_reference + math.atan2(math.sin(phi), math.cos(phi))
    for k in range(3):  # each joint turns the payload about itself
        jacobian_theta[0, k] = -(my - jacobian_theta[0, k])
        jacobian_theta[1, k] = mx - jacobian_theta[1, k]
        jacobian_theta[2, k] = 1.0
    if flexible:  # mode j moves its beam's tip by tip_phi_j (-s, c) and turns the rest by tip_slope_j
        for k in range(2):
            tip_x, tip_y, c, s = (tip_x0, tip_y0, c0, s0) if k == 0 else (tip_x1, tip_y1, c1, s1)
            for j in range(n):
                w = geometry.tip_phi[k, j]
                w_slope = geometry.tip_slope[k, j]
                jacobian_elastic[0, k * n + j] = -w * s - w_slope * (my - tip_y)
                jacobian_elastic[1, k * n + j] = w * c + w_slope * (mx - tip_x)
                jacobian_elastic[2, k * n + j] = w_slope


@njit(cache=True)
def link(geometry, k, q):
    """Body ``k`` (0 or 1) of the arm from its base-side joint to its far-side joint, in its own
    frame (x along the body's base-side part): the far-side joint at (x, y) and the far-side
    part turned by the beam's tip slope, as a planar transform (x, y, turn). ``q``: the arm's
    2n modal coordinates."""
    n = geometry.tip_phi.shape[1]
    deflection = 0.0
    slope = 0.0
    for j in range(n):
        deflection += geometry.tip_phi[k, j] * q[k * n + j]
        slope += geometry.tip_slope[k, j] * q[k * n + j]
    far = geometry.far_length[k]
    return (geometry.reach[k] + far * math.cos(slope), deflection + far * math.sin(slope), slope)


@njit(cache=True)
def compose(a, b):
    """The planar transform a then b: each is (x, y, angle), b expressed in a's frame."""
    c = math.cos(a[2])
    s = math.sin(a[2])
    return (a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], a[2] + b[2])


@compiled_only
def invert(a):
    """The inverse of the planar transform a = (x, y, angle)."""
    c = math.cos(a[2])
    s = math.sin(a[2])
    return (-c * a[0] - s * a[1], s * a[0] - c * a[1], -a[2])


@njit(cache=True)
def wrap(angle):
    """``angle`` on [-pi, pi)."""
    return angle - 2.0 * math.pi * math.floor((angle + math.pi) / (2.0 * math.pi))


@compiled_only
def solve_dyad(first, second, target, branch):
    """Three consecutive joint angles (a, b, c) with R(a) first R(b) second R(c) = target.

    ``first`` and ``second`` are the links between the joints, ``target`` the known transform
    from the frame before joint a to the frame after joint c (planar transforms (x, y, angle)).
    Joint b is the pivot of the triangle joint a - joint b - joint c: ``branch`` (+1 or -1)
    is the side it turns to. Returns (a, b, c, s, reached): s = sin of the turn at the pivot
    (0: the triangle is flat, the solution singular), ``reached`` False when the triangle
    cannot close (joint c out of reach).
    """
    r0 = math.hypot(first[0], first[1])
    r1 = math.hypot(second[0], second[1])
    distance_squared = target[0] * target[0] + target[1] * target[1]
    cos_turn = (distance_squared - r0 * r0 - r1 * r1) / (2.0 * r0 * r1)
    if not (abs(cos_turn) <= 1.0 + 1e-12):  # beyond rounding of a flat triangle
        return 0.0, 0.0, 0.0, 0.0, False
    cos_turn = min(1.0, max(-1.0, cos_turn))
    turn = branch * math.acos(cos_turn)
    sin_turn = math.sin(turn)
    direction_first = math.atan2(first[1], first[0])
    angle_b = turn - first[2] - math.atan2(second[1], second[0]) + direction_first
    chord = direction_first + math.atan2(r1 * sin_turn, r0 + r1 * cos_turn)
    angle_a = math.atan2(target[1], target[0]) - chord
    angle_c = target[2] - angle_a - first[2] - angle_b - second[2]
    return wrap(angle_a), wrap(angle_b), wrap(angle_c), sin_turn, True


@compiled_only
def wrist_target(geometry, pose):
    """The arm's wrist frame for the payload pose ``pose``, from its shoulder (x, y, angle)."""
    psi = pose[2] + geometry.wrist_offset
    half = geometry.half_length
    return (pose[0] - half * math.cos(psi) - geometry.base[0], pose[1] - half * math.sin(psi) - geometry.base[1],
            psi)


@njit(cache=True)
def inverse(geometry, pose, q, branch, theta):
    """Joint angles ``theta`` (3, arm order) that put the arm's wrist on the payload pose
    ``pose`` with modal coordinates ``q`` (2n), the elbow turning to ``branch`` (+1 / -1).
    Returns (reached, s), s the sine of the elbow's turn (0 = fully stretched or folded)."""
    a, b, c, s, reached = solve_dyad(link(geometry, 0, q), link(geometry, 1, q), wrist_target(geometry, pose),
                                     branch)
    theta[0] = a
    theta[1] = b
    theta[2] = c
    return reached, s


@dataclass(frozen=True)
class ArmPose:
    """Payload pose reached by one arm and its Jacobians (world-frame rho = (x, y, phi))."""

    pose: np.ndarray
    jacobian_theta: np.ndarray  # 3 x 3
    jacobian_elastic: np.ndarray  # 3 x 2n


def arm_forward(model: Model, arm: int, theta_arm, q_arm=None, phi_reference: float = 0.0) -> ArmPose:
    """:func:`forward` for arm ``arm`` (0 or 1) of ``model`` on arrays; ``q_arm`` None: rigid."""
    geometry = arm_geometry(model, arm)
    theta = np.ascontiguousarray(theta_arm, dtype=np.float64)
    flexible = q_arm is not None
    q = np.ascontiguousarray(q_arm if flexible else np.zeros(2 * model.n), dtype=np.float64)
    pose = np.empty(3)
    jacobian_theta = np.empty((3, 3))
    jacobian_elastic = np.zeros((3, 2 * model.n))
    forward(geometry, theta, q, flexible, float(phi_reference), pose, jacobian_theta, jacobian_elastic)
    return ArmPose(pose, jacobian_theta, jacobian_elastic)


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
