"""One arm as a tree in its own coordinates x = (theta, q): mass matrix and forces.

The arm runs from its shoulder outwards through its two flexible bodies to its wrist; each
body is a rigid base-side part, an Euler-Bernoulli beam (no rotary inertia) and a rigid
far-side part that turns with the beam's tip slope. An optional rigid end body rides on the
wrist: arm 1 carries the payload that way (the closed chain is arm 1 with the payload, and
arm 2, see :mod:`plant.kernel`). Table 2's rotor inertias act on the relative joint rates.

Each group of mass moving with one frame enters through its inertia invariants (Shabana's
floating frame of reference): in the body frame at a joint, the base-side part and the beam
have mass m, axial first moment s_x, second moment I_xx (with the rotary inertia), and the
modal integrals Phi = int phi dm, Psi = int x phi dm, M_q = int phi phi^T dm, taken with the
beam's Gauss points, which integrate them exactly; the lateral first moment is Phi . q and the
second moment I_xx + q^T M_q q. The far-side part (in its beam's tip frame) and the end body
(in the wrist frame) are rigid: m, first moment, second moment. With the frame's origin
Jacobian J_o (2 x nx), angle Jacobian j_a, angular velocity w, velocity-product acceleration
a_o, the rotated first moment c and s = (-c_y, c_x), the body's axis e and normal n (a beam
point's velocity-product acceleration is a_o - w^2 R u - 2 w (phi . q') e):

    M += m J_o^T J_o + J_o^T s j_a^T + j_a s^T J_o + I j_a j_a^T
         + J_o^T n Phi^T P + P^T Phi n^T J_o + j_a Psi^T P + P^T Psi j_a^T + P^T M_q P,
    c += J_o^T (m a_o - w^2 c - 2 w (Phi . q') e) + j_a (s . a_o + 2 w q'^T M_q q)
         + P^T (Phi (n . a_o) - w^2 M_q q),

P selecting the body's modal coordinates in x; then f_tree = Q - c with Q = (end stops,
-K q - D q') (the joint torques enter the closed chain through its joint Jacobian, see
:mod:`plant.kernel`).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from .jit import compiled_only
from .kinematics import ArmGeometry, arm_geometry, wrap
from .model import J_BASE, J_FAR, L_BASE, M_BASE, M_FAR, X_BASE, X_FAR, Model


class ArmInertia(NamedTuple):
    """The mass data of one arm from its base outwards, per body (index 0, 1). Scalars per body
    are tuples of floats: values to numba, where arrays are reference-counted on every use."""

    body_mass: tuple[float, float]  # base-side part and beam, kg
    axial_moment: tuple[float, float]  # their first moment along the body from its base-side joint, kg m
    axial_second_moment: tuple[float, float]  # int x^2 dm plus the rigid part's centroidal inertia, kg m^2
    modal_moment: np.ndarray  # (2, n) Phi = int phi dm, kg
    modal_axial_moment: np.ndarray  # (2, n) Psi = int x phi dm, kg m
    modal_mass: np.ndarray  # (2, n, n) M_q = int phi phi^T dm, kg
    far_mass: tuple[float, float]  # kg
    far_moment: tuple[float, float]  # along the turned tip from the beam's tip, kg m
    far_second_moment: tuple[float, float]  # about the beam's tip, kg m^2
    end_mass: float  # the body on the wrist (arm 1: the payload; arm 2: none), kg
    end_moment: tuple[float, float]  # its first moment in the wrist frame, kg m
    end_second_moment: float  # about the wrist joint, kg m^2
    rotor: tuple[float, float, float]  # rotor inertias on the joints, arm order, kg m^2
    stiffness: np.ndarray  # (2, n, n) modal stiffness per body
    damping: np.ndarray  # (2, n, n) modal damping per body


class JointStops(NamedTuple):
    """Spring-damper end stops on the joint angles of one arm (arm order)."""

    lower: tuple[float, float, float]  # rad; -inf: none
    upper: tuple[float, float, float]  # rad; +inf: none
    stiffness: float  # N m / rad
    damping: float  # N m s / rad


class JointFriction(NamedTuple):
    """Friction on the joint rates of one arm (arm order): -(coulomb tanh(rate / velocity) +
    viscous rate) (:class:`plant.actuators.ActuatorModel`)."""

    coulomb: tuple[float, float, float]  # N m
    viscous: tuple[float, float, float]  # N m s / rad
    velocity: float  # rad/s, > 0


NO_FRICTION = JointFriction((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 1.0)


class FrameScratch(NamedTuple):
    """The frames' Jacobians during :func:`tree_terms` (part of the workspace:
    :func:`plant.kernel.borrowed_workspace`)."""

    joint: np.ndarray  # (2, nx) origin of the current joint frame
    joint_angle: np.ndarray  # (nx,)
    tip: np.ndarray  # (2, nx) a beam's tip
    tip_angle: np.ndarray  # (nx,)


class Arm(NamedTuple):
    """Everything the kernel needs of one arm."""

    geometry: ArmGeometry
    inertia: ArmInertia
    stops: JointStops
    angle_reference: tuple[float, float, float]  # joint angles are reported within pi of these, rad
    friction: JointFriction


def arm_model(model: Model, arm: int, end_mass: float = 0.0, end_centroid=(0.0, 0.0),
              end_inertia: float = 0.0, stops: JointStops | None = None, angle_reference=(0.0, 0.0, 0.0),
              friction: JointFriction = NO_FRICTION) -> Arm:
    """Arm ``arm`` (0 or 1) of ``model`` with an optional end body on its wrist (mass centre
    ``end_centroid`` in the wrist frame, centroidal inertia ``end_inertia``)."""
    bodies = [2 * arm, 2 * arm + 1]
    g = model.geometry[bodies]
    n = model.n
    x = g[:, L_BASE:L_BASE + 1] + model.gauss_s[bodies]  # Gauss points from the base-side joint
    m = model.gauss_m[bodies]
    phi = model.gauss_phi[bodies].reshape(2, model.gauss_s.shape[1], n)
    far_moment = g[:, M_FAR] * g[:, X_FAR]
    end_centroid = np.array(end_centroid, dtype=np.float64)

    def pair(values) -> tuple[float, float]:
        return (float(values[0]), float(values[1]))

    def triple(values) -> tuple[float, float, float]:
        return (float(values[0]), float(values[1]), float(values[2]))

    def array(values):
        return np.ascontiguousarray(values, dtype=np.float64)

    inertia = ArmInertia(
        body_mass=pair(g[:, M_BASE] + m.sum(axis=1)),
        axial_moment=pair(g[:, M_BASE] * g[:, X_BASE] + (m * x).sum(axis=1)),
        axial_second_moment=pair(g[:, M_BASE] * g[:, X_BASE] ** 2 + g[:, J_BASE] + (m * x * x).sum(axis=1)),
        modal_moment=array(np.einsum("bg,bgj->bj", m, phi)),
        modal_axial_moment=array(np.einsum("bg,bgj->bj", m * x, phi)),
        modal_mass=array(np.einsum("bg,bgj,bgk->bjk", m, phi, phi)),
        far_mass=pair(g[:, M_FAR]),
        far_moment=pair(far_moment),
        far_second_moment=pair(far_moment * g[:, X_FAR] + g[:, J_FAR]),
        end_mass=float(end_mass),
        end_moment=pair(end_mass * end_centroid),
        end_second_moment=float(end_mass * end_centroid @ end_centroid + end_inertia),
        rotor=triple(model.rotor[arm]),
        stiffness=array(model.stiffness[bodies]).reshape(2, n, n),
        damping=array(model.damping[bodies]).reshape(2, n, n),
    )
    if stops is None:
        stops = JointStops((-np.inf,) * 3, (np.inf,) * 3, 0.0, 0.0)
    return Arm(arm_geometry(model, arm), inertia, stops, triple(angle_reference), friction)


@njit(cache=True)
def _add_rigid(mass, force, m, cx, cy, second, jo, ja, aox, aoy, w, joints, modes):
    """Mass m with first moment (cx, cy) (world axes, about the frame's origin) and second
    moment ``second`` moving with a frame (origin Jacobian ``jo``, angle Jacobian ``ja``,
    origin acceleration (aox, aoy) at x'' = 0, angular velocity w). Only the first ``joints``
    joint angles and the first ``modes`` modal coordinates move the frame: its Jacobians are
    0 in the other columns of x = (theta, q)."""
    sx = -cy
    sy = cx
    fx = m * aox - w * w * cx
    fy = m * aoy - w * w * cy
    fa = sx * aox + sy * aoy
    count = joints + modes
    for i in range(count):
        r = i if i < joints else 3 + i - joints
        force[r] += jo[0, r] * fx + jo[1, r] * fy + ja[r] * fa
        cr = jo[0, r] * sx + jo[1, r] * sy  # J_o^T s: translation and rotation coupled
        for j in range(i, count):
            c = j if j < joints else 3 + j - joints
            mass[r, c] += (m * (jo[0, r] * jo[0, c] + jo[1, r] * jo[1, c]) + cr * ja[c]
                           + ja[r] * (jo[0, c] * sx + jo[1, c] * sy) + second * ja[r] * ja[c])


@compiled_only
def _add_elastic(mass, force, inertia, k, qc, q, q_rate, jo, ja, ca, sa, aox, aoy, w):
    """The beam's modal terms on body k (modes at x[qc:qc + n]) in its frame at angle (ca, sa):
    axis e = (ca, sa), normal n = (-sa, ca)."""
    n = q.shape[0] // 2
    phi = inertia.modal_moment[k]
    psi = inertia.modal_axial_moment[k]
    mq = inertia.modal_mass[k]
    phi_rate = 0.0  # Phi . q'
    gyroscopic = 0.0  # q'^T M_q q
    for j in range(n):
        phi_rate += phi[j] * q_rate[k * n + j]
        for i in range(n):
            gyroscopic += q_rate[k * n + j] * mq[j, i] * q[k * n + i]
    normal_accel = -sa * aox + ca * aoy
    nxm = mass.shape[0]
    for r in range(nxm):
        force[r] += -2.0 * w * phi_rate * (jo[0, r] * ca + jo[1, r] * sa) + 2.0 * w * gyroscopic * ja[r]
    for j in range(n):
        acc = phi[j] * normal_accel
        for i in range(n):
            acc -= w * w * mq[j, i] * q[k * n + i]
        force[qc + j] += acc
        # J_o^T n Phi^T P + j_a Psi^T P and its transpose, into the upper triangle (mirrored later)
        c = qc + j
        for r in range(nxm):
            value = (-jo[0, r] * sa + jo[1, r] * ca) * phi[j] + ja[r] * psi[j]
            if r < c:
                mass[r, c] += value
            elif r > c:
                mass[c, r] += value
            else:
                mass[c, c] += 2.0 * value
        for i in range(j, n):
            mass[c, qc + i] += mq[j, i]


@compiled_only
def _translate(jo_out, jo, ja, rx, ry):
    """jo_out = the Jacobian of a point at (rx, ry) (world axes) from a frame (jo, ja)."""
    for c in range(jo.shape[1]):
        jo_out[0, c] = jo[0, c] - ry * ja[c]
        jo_out[1, c] = jo[1, c] + rx * ja[c]


@compiled_only
def stop_torque(stops, k, angle, rate):
    """The end stop's torque on joint k (arm order) at ``angle`` (rad, taken on (-pi, pi]) and
    ``rate``, and its potential energy: a spring-damper while the angle is beyond a limit,
    pushing only."""
    angle = wrap(angle)
    if angle > stops.upper[k]:
        depth = angle - stops.upper[k]
        return -max(0.0, stops.stiffness * depth + stops.damping * rate), 0.5 * stops.stiffness * depth * depth
    if angle < stops.lower[k]:
        depth = stops.lower[k] - angle
        return max(0.0, stops.stiffness * depth - stops.damping * rate), 0.5 * stops.stiffness * depth * depth
    return 0.0, 0.0


@njit(cache=True)
def friction_torque(friction, k, rate):
    """Joint k's friction torque (arm order) at relative rate ``rate`` and its slope d/d rate."""
    return smoothed_friction(friction.coulomb[k], friction.viscous[k], friction.velocity, rate)


SATURATED = 20.0  # tanh(x) rounds to +-1 from here on: the law's value without computing it, the same bits


@compiled_only
def smoothed_friction(coulomb, viscous, velocity, rate):
    """-(coulomb tanh(rate / velocity) + viscous rate) and its slope d/d rate (testbed.md's law)."""
    if coulomb == 0.0:
        return -viscous * rate, -viscous
    x = rate / velocity
    if x >= SATURATED:
        return -(coulomb + viscous * rate), -viscous
    if x <= -SATURATED:
        return coulomb - viscous * rate, -viscous
    t = math.tanh(x)
    return -(coulomb * t + viscous * rate), -(coulomb * (1.0 - t * t) / velocity + viscous)


@compiled_only
def tree_terms(arm, theta, theta_rate, q, q_rate, mass, force, frame_bias, frames):
    """M_tree (nx x nx) into ``mass``, f_tree without the joint torques (nx) into ``force`` and
    the payload frame's velocity-product acceleration (x, y, phi at x'' = 0) into ``frame_bias``.

    ``theta``, ``theta_rate``: arm order (3).
    ``q``, ``q_rate``: the arm's 2n modal coordinates and rates. ``frames``: :class:`FrameScratch`.
    """
    geometry = arm.geometry
    inertia = arm.inertia
    tip_phi = geometry.tip_phi
    tip_slope = geometry.tip_slope
    reach = geometry.reach
    far_length = geometry.far_length
    modal_moment = inertia.modal_moment
    modal_mass = inertia.modal_mass
    n = tip_phi.shape[1]
    nx = 3 + 2 * n
    mass[:, :] = 0.0
    force[:] = 0.0  # the velocity-product forces c first
    jo = frames.joint  # the current joint frame: origin Jacobian
    ja = frames.joint_angle  # its angle Jacobian
    jt = frames.tip  # a beam's tip: origin Jacobian
    jat = frames.tip_angle  # its angle Jacobian (with the tip slope)
    jo[:, :] = 0.0
    ja[:] = 0.0
    ja[0] = 1.0
    aox = 0.0  # the frame origin's velocity-product acceleration
    aoy = 0.0
    angle = theta[0]
    w = theta_rate[0]  # the frame's angular velocity
    for k in range(2):
        qc = 3 + k * n  # this body's modes in x
        ca = math.cos(angle)
        sa = math.sin(angle)
        # base-side part and beam in the body frame: first moment (s_x, Phi . q), rotated
        lateral = 0.0
        second = inertia.axial_second_moment[k]
        for j in range(n):
            lateral += modal_moment[k, j] * q[k * n + j]
            for i in range(n):
                second += q[k * n + j] * modal_mass[k, j, i] * q[k * n + i]
        sx = inertia.axial_moment[k]
        _add_rigid(mass, force, inertia.body_mass[k], ca * sx - sa * lateral, sa * sx + ca * lateral, second,
                   jo, ja, aox, aoy, w, k + 1, k * n)
        _add_elastic(mass, force, inertia, k, qc, q, q_rate, jo, ja, ca, sa, aox, aoy, w)
        # the beam's tip, where the far-side part starts, turned by the tip slope
        ux = reach[k]
        uy = 0.0
        uy_rate = 0.0
        slope = 0.0
        slope_rate = 0.0
        for j in range(n):
            uy += tip_phi[k, j] * q[k * n + j]
            uy_rate += tip_phi[k, j] * q_rate[k * n + j]
            slope += tip_slope[k, j] * q[k * n + j]
            slope_rate += tip_slope[k, j] * q_rate[k * n + j]
        rx = ca * ux - sa * uy
        ry = sa * ux + ca * uy
        _translate(jt, jo, ja, rx, ry)
        jat[:] = ja
        for j in range(n):
            jt[0, qc + j] += -sa * tip_phi[k, j]
            jt[1, qc + j] += ca * tip_phi[k, j]
            jat[qc + j] += tip_slope[k, j]
        atx = aox - w * w * rx - 2.0 * w * ca * uy_rate
        aty = aoy - w * w * ry - 2.0 * w * sa * uy_rate
        tip_angle = angle + slope
        wt = w + slope_rate
        ct = math.cos(tip_angle)
        st = math.sin(tip_angle)
        # far-side rigid part
        _add_rigid(mass, force, inertia.far_mass[k], ct * inertia.far_moment[k], st * inertia.far_moment[k],
                   inertia.far_second_moment[k], jt, jat, atx, aty, wt, k + 1, (k + 1) * n)
        # the next joint: the next frame
        rx = ct * far_length[k]
        ry = st * far_length[k]
        _translate(jo, jt, jat, rx, ry)
        ja[:] = jat
        ja[k + 1] += 1.0
        aox = atx - wt * wt * rx
        aoy = aty - wt * wt * ry
        angle = tip_angle + theta[k + 1]
        w = wt + theta_rate[k + 1]
    # the wrist frame: the end body (arm 1's payload) and the payload frame's midpoint
    ca = math.cos(angle)
    sa = math.sin(angle)
    if inertia.end_mass > 0.0:
        ex = inertia.end_moment[0]
        ey = inertia.end_moment[1]
        _add_rigid(mass, force, inertia.end_mass, ca * ex - sa * ey, sa * ex + ca * ey,
                   inertia.end_second_moment, jo, ja, aox, aoy, w, 3, 2 * n)
    half = geometry.half_length
    frame_bias[0] = aox - w * w * ca * half
    frame_bias[1] = aoy - w * w * sa * half
    frame_bias[2] = 0.0  # angles are linear in x
    for r in range(nx):
        for c in range(r):
            mass[r, c] = mass[c, r]
    # f = Q - c: the end stops, joint friction, elastic and damping forces
    for k in range(3):
        mass[k, k] += inertia.rotor[k]
        torque, _ = stop_torque(arm.stops, k, theta[k], theta_rate[k])
        friction, _ = friction_torque(arm.friction, k, theta_rate[k])
        force[k] = torque + friction - force[k]
    for k in range(2):
        for r in range(n):
            acc = 0.0
            for c in range(n):
                acc += inertia.stiffness[k, r, c] * q[k * n + c] + inertia.damping[k, r, c] * q_rate[k * n + c]
            force[3 + k * n + r] = -acc - force[3 + k * n + r]
