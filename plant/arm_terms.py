"""One arm as a tree in its own coordinates x = (theta, q): mass matrix and forces.

The arm runs from its shoulder outwards through its two flexible bodies to its wrist; each
body is a rigid base-side part, an Euler-Bernoulli beam whose mass sits at Gauss points that
integrate the kinetic energy exactly (no rotary inertia), and a rigid far-side part that turns
with the beam's tip slope. An optional rigid end body rides on the wrist: arm 1 carries the
payload that way (the closed chain is arm 1 with the payload, and arm 2, see
:mod:`plant.kernel`). Table 2's rotor inertias act on the relative joint rates.

For every mass element the pass below computes its position Jacobian J_p = dp/dx and its
velocity-product acceleration a_p = p''|_{x''=0}; then

    M_tree = sum m J_p^T J_p + J J_a^T J_a + diag(rotors),
    f_tree = Q - sum m J_p^T a_p,     Q = (tau + end stops, -K q - D q').
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from .kinematics import ArmGeometry, arm_geometry
from .model import J_BASE, J_FAR, L_BASE, M_BASE, M_FAR, X_BASE, X_FAR, Model


class ArmInertia(NamedTuple):
    """The mass data of one arm from its base outwards, per body (index 0, 1)."""

    base_length: np.ndarray  # (2,) base-side part, m (the beam starts there)
    base_mass: np.ndarray  # (2,) kg
    base_centroid: np.ndarray  # (2,) from the body's base-side joint, m
    base_inertia: np.ndarray  # (2,) about its mass centre, kg m^2
    beam_points: np.ndarray  # (2, G) Gauss points along the beam from its base, m
    beam_masses: np.ndarray  # (2, G) beam mass each point carries, kg
    beam_shapes: np.ndarray  # (2, G, n) mode shapes at the points, m per unit q
    far_mass: np.ndarray  # (2,) kg
    far_centroid: np.ndarray  # (2,) from the beam's tip along the turned tip, m
    far_inertia: np.ndarray  # (2,) about its mass centre, kg m^2
    end_mass: float  # the body on the wrist (arm 1: the payload; arm 2: none), kg
    end_centroid: np.ndarray  # (2,) its mass centre in the wrist frame, m
    end_inertia: float  # about its mass centre, kg m^2
    rotor: np.ndarray  # (3,) rotor inertias on the joints, arm order, kg m^2
    stiffness: np.ndarray  # (2, n, n) modal stiffness per body
    damping: np.ndarray  # (2, n, n) modal damping per body


class JointStops(NamedTuple):
    """Spring-damper end stops on the joint angles of one arm (arm order)."""

    lower: np.ndarray  # (3,) rad; -inf: none
    upper: np.ndarray  # (3,) rad; +inf: none
    stiffness: float  # N m / rad
    damping: float  # N m s / rad


class Arm(NamedTuple):
    """Everything the kernel needs of one arm."""

    geometry: ArmGeometry
    inertia: ArmInertia
    stops: JointStops


def arm_model(model: Model, arm: int, end_mass: float = 0.0, end_centroid=(0.0, 0.0),
              end_inertia: float = 0.0, stops: JointStops | None = None) -> Arm:
    """Arm ``arm`` (0 or 1) of ``model`` with an optional end body on its wrist."""
    bodies = [2 * arm, 2 * arm + 1]
    g = model.geometry[bodies]
    n = model.n

    def column(c):
        return np.ascontiguousarray(g[:, c], dtype=np.float64)

    inertia = ArmInertia(
        base_length=column(L_BASE), base_mass=column(M_BASE), base_centroid=column(X_BASE),
        base_inertia=column(J_BASE),
        beam_points=np.ascontiguousarray(model.gauss_s[bodies]),
        beam_masses=np.ascontiguousarray(model.gauss_m[bodies]),
        beam_shapes=np.ascontiguousarray(model.gauss_phi[bodies]).reshape(2, model.gauss_s.shape[1], n),
        far_mass=column(M_FAR), far_centroid=column(X_FAR), far_inertia=column(J_FAR),
        end_mass=float(end_mass), end_centroid=np.array(end_centroid, dtype=np.float64),
        end_inertia=float(end_inertia),
        rotor=np.ascontiguousarray(model.rotor[arm], dtype=np.float64),
        stiffness=np.ascontiguousarray(model.stiffness[bodies]).reshape(2, n, n),
        damping=np.ascontiguousarray(model.damping[bodies]).reshape(2, n, n),
    )
    if stops is None:
        stops = JointStops(np.full(3, -np.inf), np.full(3, np.inf), 0.0, 0.0)
    return Arm(arm_geometry(model, arm), inertia, stops)


@njit(cache=True)
def _add_point(mass, force, m, inertia, jp, ja, ax, ay):
    """A mass element: m at a point with position Jacobian ``jp`` (2 x nx) and velocity-product
    acceleration (ax, ay), centroidal inertia ``inertia`` turning with angle Jacobian ``ja``."""
    nx = mass.shape[0]
    for r in range(nx):
        force[r] += m * (jp[0, r] * ax + jp[1, r] * ay)
        for c in range(r, nx):
            mass[r, c] += m * (jp[0, r] * jp[0, c] + jp[1, r] * jp[1, c]) + inertia * ja[r] * ja[c]


@njit(cache=True)
def _point_jacobian(jp, jo, ja, rx, ry):
    """jp = jo + d(R u)/dx for a point at R u = (rx, ry) from a frame with origin Jacobian
    ``jo`` (2 x nx) and angle Jacobian ``ja``."""
    for c in range(jp.shape[1]):
        jp[0, c] = jo[0, c] - ry * ja[c]
        jp[1, c] = jo[1, c] + rx * ja[c]


@njit(cache=True)
def stop_torque(stops, k, angle, rate):
    """The end stop's torque on joint k (arm order) at ``angle`` (rad, on (-pi, pi]) and ``rate``,
    and its potential energy: a spring-damper while the angle is beyond a limit, pushing only."""
    if angle > stops.upper[k]:
        depth = angle - stops.upper[k]
        return -max(0.0, stops.stiffness * depth + stops.damping * rate), 0.5 * stops.stiffness * depth * depth
    if angle < stops.lower[k]:
        depth = stops.lower[k] - angle
        return max(0.0, stops.stiffness * depth - stops.damping * rate), 0.5 * stops.stiffness * depth * depth
    return 0.0, 0.0


@njit(cache=True)
def tree_terms(arm, theta, theta_rate, q, q_rate, tau, mass, force, frame_bias, scratch):
    """M_tree (nx x nx) into ``mass``, f_tree (nx) into ``force`` and the payload frame's
    velocity-product acceleration (x, y, phi at x'' = 0) into ``frame_bias``.

    ``theta``, ``theta_rate``, ``tau``: arm order (3); ``theta`` on (-pi, pi] for the end stops.
    ``q``, ``q_rate``: the arm's 2n modal coordinates and rates. ``scratch``: (8, nx).
    """
    geometry = arm.geometry
    inertia = arm.inertia
    n = geometry.tip_phi.shape[1]
    nx = 3 + 2 * n
    mass[:, :] = 0.0
    force[:] = 0.0
    jo = scratch[0:2]  # the current joint frame: origin Jacobian
    ja = scratch[2]  # its angle Jacobian
    jt = scratch[3:5]  # a beam's tip: origin Jacobian
    jat = scratch[5]  # its angle Jacobian (with the tip slope)
    jp = scratch[6:8]  # a mass element's position Jacobian
    jo[:, :] = 0.0
    ja[:] = 0.0
    ja[0] = 1.0
    ox = geometry.base[0]
    oy = geometry.base[1]
    aox = 0.0  # the frame origin's velocity-product acceleration
    aoy = 0.0
    angle = theta[0]
    w = theta_rate[0]  # the frame's angular velocity
    for k in range(2):
        qc = 3 + k * n  # this body's modes in x
        ca = math.cos(angle)
        sa = math.sin(angle)
        # base-side rigid part
        rx = ca * inertia.base_centroid[k]
        ry = sa * inertia.base_centroid[k]
        _point_jacobian(jp, jo, ja, rx, ry)
        _add_point(mass, force, inertia.base_mass[k], inertia.base_inertia[k], jp, ja,
                   aox - w * w * rx, aoy - w * w * ry)
        # beam mass at the Gauss points: deflection u_y = phi . q normal to the body
        for gi in range(inertia.beam_points.shape[1]):
            ux = inertia.base_length[k] + inertia.beam_points[k, gi]
            uy = 0.0
            uy_rate = 0.0
            for j in range(n):
                uy += inertia.beam_shapes[k, gi, j] * q[k * n + j]
                uy_rate += inertia.beam_shapes[k, gi, j] * q_rate[k * n + j]
            rx = ca * ux - sa * uy
            ry = sa * ux + ca * uy
            _point_jacobian(jp, jo, ja, rx, ry)
            for j in range(n):
                jp[0, qc + j] += -sa * inertia.beam_shapes[k, gi, j]
                jp[1, qc + j] += ca * inertia.beam_shapes[k, gi, j]
            # centripetal -w^2 R u and Coriolis 2 w x R (0, u_y')
            _add_point(mass, force, inertia.beam_masses[k, gi], 0.0, jp, ja,
                       aox - w * w * rx - 2.0 * w * ca * uy_rate, aoy - w * w * ry - 2.0 * w * sa * uy_rate)
        # the beam's tip, where the far-side part starts, turned by the tip slope
        ux = geometry.reach[k]
        uy = 0.0
        uy_rate = 0.0
        slope = 0.0
        slope_rate = 0.0
        for j in range(n):
            uy += geometry.tip_phi[k, j] * q[k * n + j]
            uy_rate += geometry.tip_phi[k, j] * q_rate[k * n + j]
            slope += geometry.tip_slope[k, j] * q[k * n + j]
            slope_rate += geometry.tip_slope[k, j] * q_rate[k * n + j]
        rx = ca * ux - sa * uy
        ry = sa * ux + ca * uy
        tx = ox + rx
        ty = oy + ry
        _point_jacobian(jt, jo, ja, rx, ry)
        jat[:] = ja
        for j in range(n):
            jt[0, qc + j] += -sa * geometry.tip_phi[k, j]
            jt[1, qc + j] += ca * geometry.tip_phi[k, j]
            jat[qc + j] += geometry.tip_slope[k, j]
        atx = aox - w * w * rx - 2.0 * w * ca * uy_rate
        aty = aoy - w * w * ry - 2.0 * w * sa * uy_rate
        tip_angle = angle + slope
        wt = w + slope_rate
        ct = math.cos(tip_angle)
        st = math.sin(tip_angle)
        # far-side rigid part
        rx = ct * inertia.far_centroid[k]
        ry = st * inertia.far_centroid[k]
        _point_jacobian(jp, jt, jat, rx, ry)
        _add_point(mass, force, inertia.far_mass[k], inertia.far_inertia[k], jp, jat,
                   atx - wt * wt * rx, aty - wt * wt * ry)
        # the next joint: the next frame
        rx = ct * geometry.far_length[k]
        ry = st * geometry.far_length[k]
        ox = tx + rx
        oy = ty + ry
        _point_jacobian(jo, jt, jat, rx, ry)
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
        rx = ca * inertia.end_centroid[0] - sa * inertia.end_centroid[1]
        ry = sa * inertia.end_centroid[0] + ca * inertia.end_centroid[1]
        _point_jacobian(jp, jo, ja, rx, ry)
        _add_point(mass, force, inertia.end_mass, inertia.end_inertia, jp, ja,
                   aox - w * w * rx, aoy - w * w * ry)
    half = geometry.half_length
    frame_bias[0] = aox - w * w * ca * half
    frame_bias[1] = aoy - w * w * sa * half
    frame_bias[2] = 0.0  # angles are linear in x
    for r in range(nx):
        for c in range(r):
            mass[r, c] = mass[c, r]
    # f = Q - (velocity products): joint torques with the end stops, elastic and damping forces
    for k in range(3):
        mass[k, k] += inertia.rotor[k]
        torque, _ = stop_torque(arm.stops, k, theta[k], theta_rate[k])
        force[k] = tau[k] + torque - force[k]
    for k in range(2):
        for r in range(n):
            acc = 0.0
            for c in range(n):
                acc += inertia.stiffness[k, r, c] * q[k * n + c] + inertia.damping[k, r, c] * q_rate[k * n + c]
            force[3 + k * n + r] = -acc - force[3 + k * n + r]
