"""Compiled kernel: closed-chain kinematics, equations of motion, and the integrator.

The equations of motion are those of the two arms as trees in their own coordinates
x_i = (theta_i, q_i), projected onto the minimal coordinates z = (rho, q) through the arms'
exact inverse kinematics (velocity transformation): with P_i(x_i) the payload pose reached
by arm i and G_i = dP_i/dx_i,

    theta_i' = G_itheta^-1 (rho' - G_iq q_i'),   x_i = T_i(z) z',
    M(z) = M_payload + sum_i T_i^T M_tree,i T_i,
    M(z) z'' = sum_i T_i^T (Q_i - c_i - M_tree,i x_i''|z''=0) + payload terms,

where c_i are the trees' velocity-product forces and Q_i the joint torques, elastic and
damping forces. Kinetic energy is summed over rigid parts (mass centre, centroidal inertia)
and over Gauss points carrying the beams' mass; there is no large-payload approximation.

The integrator is the Rosenbrock-W method ROS34PW2 (Rang and Angermann 2005, order 3 with
an embedded order-2 solution, L-stable, stiffly accurate), with step-size control. Being a
W-method it keeps its order with an approximate Jacobian; the one used here,
[[0, 1], [-M^-1 K, -M^-1 D]] with M frozen at the step start, holds all of the stiffness of
the elastic modes, and reduces each stage's linear system to one Cholesky factor of
g^2 M + g D + K of the size of z.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

OK, OUT_OF_REACH, NOT_POSITIVE_DEFINITE, STEP_UNDERFLOW, NOT_FINITE, TOO_MANY_STEPS = range(6)
STATUS_TEXT = {
    OUT_OF_REACH: "an arm cannot reach the payload (outside the workspace or at a singular, "
                  "fully stretched configuration)",
    NOT_POSITIVE_DEFINITE: "the mass matrix is not positive definite",
    STEP_UNDERFLOW: "the step size fell below the minimum without meeting the tolerance",
    NOT_FINITE: "the state became non-finite",
    TOO_MANY_STEPS: "too many internal steps in one call",
}

L_BASE, L_BEAM, L_FAR, M_BASE, X_BASE, J_BASE, M_FAR, X_FAR, J_FAR = range(9)

# ROS34PW2: stage coupling alpha, Gamma (diagonal gamma), weights b and embedded b_hat.
_GAMMA = 4.3586652150845900e-01
_ALPHA = np.array([
    [0.0, 0.0, 0.0, 0.0],
    [8.7173304301691801e-01, 0.0, 0.0, 0.0],
    [8.4457060015369423e-01, -1.1299064236484185e-01, 0.0, 0.0],
    [0.0, 0.0, 1.0, 0.0],
])
_GAMMA_MATRIX = np.array([
    [_GAMMA, 0.0, 0.0, 0.0],
    [-8.7173304301691801e-01, _GAMMA, 0.0, 0.0],
    [-9.0338057013044082e-01, 5.4180672388095326e-02, _GAMMA, 0.0],
    [2.4212380706095346e-01, -1.2232505839045147e+00, 5.4526025533510214e-01, _GAMMA],
])
_B = np.array([2.4212380706095346e-01, -1.2232505839045147e+00, 1.5452602553351020e+00,
               4.3586652150845900e-01])
_B_HAT = np.array([3.7810903145819369e-01, -9.6042292212423178e-02, 0.5, 2.1793326075422950e-01])
# Transformed to stage variables u_i = sum_j Gamma_ij k_j (Hairer and Wanner, Sec. IV.7):
# (1/(h gamma) - J) u_i = f(y0 + sum_j A_ij u_j) + sum_j C_ij / h u_j, y1 = y0 + sum_i m_i u_i.
_GAMMA_INV = np.linalg.inv(_GAMMA_MATRIX)
ROS_A = _ALPHA @ _GAMMA_INV
ROS_C = np.diag(np.diag(_GAMMA_INV)) - _GAMMA_INV
ROS_M = _B @ _GAMMA_INV
ROS_E = (_B - _B_HAT) @ _GAMMA_INV
ROS_GAMMA = _GAMMA
ROS_ORDER_EMBEDDED = 2


@njit(cache=True)
def _inverse3(a):
    """Inverse and determinant of a 3x3 matrix (adjugate formula)."""
    det = (a[0, 0] * (a[1, 1] * a[2, 2] - a[1, 2] * a[2, 1])
           - a[0, 1] * (a[1, 0] * a[2, 2] - a[1, 2] * a[2, 0])
           + a[0, 2] * (a[1, 0] * a[2, 1] - a[1, 1] * a[2, 0]))
    inv = np.empty((3, 3))
    inv[0, 0] = a[1, 1] * a[2, 2] - a[1, 2] * a[2, 1]
    inv[0, 1] = a[0, 2] * a[2, 1] - a[0, 1] * a[2, 2]
    inv[0, 2] = a[0, 1] * a[1, 2] - a[0, 2] * a[1, 1]
    inv[1, 0] = a[1, 2] * a[2, 0] - a[1, 0] * a[2, 2]
    inv[1, 1] = a[0, 0] * a[2, 2] - a[0, 2] * a[2, 0]
    inv[1, 2] = a[0, 2] * a[1, 0] - a[0, 0] * a[1, 2]
    inv[2, 0] = a[1, 0] * a[2, 1] - a[1, 1] * a[2, 0]
    inv[2, 1] = a[0, 1] * a[2, 0] - a[0, 0] * a[2, 1]
    inv[2, 2] = a[0, 0] * a[1, 1] - a[0, 1] * a[1, 0]
    return inv / det, det


@njit(cache=True)
def workspace(n, g):
    """Scratch arrays for one arm evaluation (allocated once per integration call)."""
    nx = 3 + 2 * n
    ne = 2 * (g + 2)
    return (np.zeros((ne, 2, nx)), np.zeros((ne, nx)), np.zeros(ne), np.zeros(ne),
            np.zeros((ne, 2)), np.zeros(ne), np.zeros((nx, nx)), np.zeros(nx), np.zeros(nx),
            np.zeros((nx, nx)), np.zeros((nx, nx)), np.zeros((3, nx)), np.zeros((2, nx)),
            np.zeros(nx), np.zeros((2, nx)), np.zeros(nx))


@njit(cache=True)
def arm_inverse_kinematics(i, z, n, geometry, tip_phi, tip_slope, base, elbow, payload, wrist_offset):
    """Joint angles (arm order) of arm i that put its wrist on the payload pose z[0:3]."""
    theta = np.zeros(3)
    qoff = 3 + 2 * i * n
    psi = z[2] + wrist_offset[i]
    d = payload[4]
    wx = z[0] - d * math.cos(psi)
    wy = z[1] - d * math.sin(psi)
    r = np.zeros(2)
    delta = np.zeros(2)
    beta = np.zeros(2)
    for k in range(2):
        b = 2 * i + k
        wt = 0.0
        bt = 0.0
        for j in range(n):
            wt += tip_phi[b, j] * z[qoff + k * n + j]
            bt += tip_slope[b, j] * z[qoff + k * n + j]
        ex = geometry[b, L_BASE] + geometry[b, L_BEAM] + geometry[b, L_FAR] * math.cos(bt)
        ey = wt + geometry[b, L_FAR] * math.sin(bt)
        r[k] = math.hypot(ex, ey)
        delta[k] = math.atan2(ey, ex)
        beta[k] = bt
    dx = wx - base[i, 0]
    dy = wy - base[i, 1]
    cos_elbow = (dx * dx + dy * dy - r[0] * r[0] - r[1] * r[1]) / (2.0 * r[0] * r[1])
    if not (-1.0 < cos_elbow < 1.0):
        return theta, False
    elbow_angle = elbow[i] * math.acos(cos_elbow)
    chord_a = math.atan2(dy, dx) - math.atan2(r[1] * math.sin(elbow_angle),
                                               r[0] + r[1] * math.cos(elbow_angle))
    angle_b = chord_a + elbow_angle - delta[1]
    theta[0] = chord_a - delta[0]
    theta[1] = angle_b - theta[0] - beta[0]
    theta[2] = psi - (angle_b + beta[1])
    return theta, True


@njit(cache=True)
def arm_forward(i, theta, q, n, geometry, tip_phi, tip_slope, base, payload, wrist_offset, phi_reference):
    """Payload pose reached by arm i from its joint angles (arm order) and modal coordinates,
    with d pose / d theta (3 x 3) and d pose / d q (3 x 2n); phi nearest ``phi_reference``."""
    jx = np.empty(3)
    jy = np.empty(3)
    tips = np.empty((2, 4))
    x = base[i, 0]
    y = base[i, 1]
    angle = 0.0
    for k in range(2):
        b = 2 * i + k
        angle += theta[k]
        jx[k] = x
        jy[k] = y
        deflection = 0.0
        slope = 0.0
        for j in range(n):
            deflection += tip_phi[b, j] * q[k * n + j]
            slope += tip_slope[b, j] * q[k * n + j]
        c = math.cos(angle)
        s = math.sin(angle)
        reach = geometry[b, L_BASE] + geometry[b, L_BEAM]
        tx = x + reach * c - deflection * s
        ty = y + reach * s + deflection * c
        tips[k, 0] = tx
        tips[k, 1] = ty
        tips[k, 2] = c
        tips[k, 3] = s
        angle += slope
        x = tx + geometry[b, L_FAR] * math.cos(angle)
        y = ty + geometry[b, L_FAR] * math.sin(angle)
    jx[2] = x
    jy[2] = y
    angle += theta[2]
    half = payload[4]
    mx = x + half * math.cos(angle)
    my = y + half * math.sin(angle)
    phi = angle + wrist_offset[i] - phi_reference
    phi = phi_reference + math.atan2(math.sin(phi), math.cos(phi))
    pose = np.array([mx, my, phi])
    j_theta = np.empty((3, 3))
    for k in range(3):
        j_theta[0, k] = -(my - jy[k])
        j_theta[1, k] = mx - jx[k]
        j_theta[2, k] = 1.0
    j_elastic = np.zeros((3, 2 * n))
    for k in range(2):
        b = 2 * i + k
        for j in range(n):
            w = tip_phi[b, j]
            slope = tip_slope[b, j]
            j_elastic[0, k * n + j] = -w * tips[k, 3] - slope * (my - tips[k, 1])
            j_elastic[1, k * n + j] = w * tips[k, 2] + slope * (mx - tips[k, 0])
            j_elastic[2, k * n + j] = slope
    return pose, j_theta, j_elastic


@njit(cache=True)
def _arm_terms(i, z, v, tau3, n, geometry, gauss_s, gauss_m, gauss_phi, tip_phi, tip_slope,
               stiffness, damping, rotor, base, elbow, payload, wrist_offset,
               mass, force, theta_out, omega_out, closure, work):
    """Add arm i's contribution to M(z) and the generalized force; fill its joint outputs."""
    nx = 3 + 2 * n
    g = gauss_s.shape[1]
    ne = 2 * (g + 2)
    qoff = 3 + 2 * i * n
    theta, reached = arm_inverse_kinematics(i, z, n, geometry, tip_phi, tip_slope, base, elbow,
                                            payload, wrist_offset)
    if not reached:
        return False
    q = z[qoff:qoff + 2 * n]
    qd = v[qoff:qoff + 2 * n]

    # pass 1: positions and Jacobians (w.r.t. x) of the frames and of every mass element
    jg, ja, em, ej, ag, aa, mt, ct, qt, tc, mtt, gmat, jo, jang, jt, jat = work
    ja[:, :] = 0.0
    ej[:] = 0.0
    jo[:, :] = 0.0
    jang[:] = 0.0
    ox = base[i, 0]
    oy = base[i, 1]
    ang = theta[0]
    jang[0] = 1.0
    e = 0
    for k in range(2):
        b = 2 * i + k
        qc = 3 + k * n
        ca = math.cos(ang)
        sa = math.sin(ang)
        # base-side rigid part
        rux = ca * geometry[b, X_BASE]
        ruy = sa * geometry[b, X_BASE]
        for c in range(nx):
            jg[e, 0, c] = jo[0, c] - ruy * jang[c]
            jg[e, 1, c] = jo[1, c] + rux * jang[c]
            ja[e, c] = jang[c]
        em[e] = geometry[b, M_BASE]
        ej[e] = geometry[b, J_BASE]
        e += 1
        # beam mass at the Gauss points (no rotary inertia: Euler-Bernoulli)
        for gi in range(g):
            ux = geometry[b, L_BASE] + gauss_s[b, gi]
            uy = 0.0
            for j in range(n):
                uy += gauss_phi[b, gi, j] * q[k * n + j]
            rux = ca * ux - sa * uy
            ruy = sa * ux + ca * uy
            for c in range(nx):
                jg[e, 0, c] = jo[0, c] - ruy * jang[c]
                jg[e, 1, c] = jo[1, c] + rux * jang[c]
            for j in range(n):
                jg[e, 0, qc + j] += -sa * gauss_phi[b, gi, j]
                jg[e, 1, qc + j] += ca * gauss_phi[b, gi, j]
            em[e] = gauss_m[b, gi]
            e += 1
        # beam tip: origin of the far-side part, rotated by the tip slope
        ux = geometry[b, L_BASE] + geometry[b, L_BEAM]
        uy = 0.0
        slope = 0.0
        for j in range(n):
            uy += tip_phi[b, j] * q[k * n + j]
            slope += tip_slope[b, j] * q[k * n + j]
        rux = ca * ux - sa * uy
        ruy = sa * ux + ca * uy
        tx = ox + rux
        ty = oy + ruy
        for c in range(nx):
            jt[0, c] = jo[0, c] - ruy * jang[c]
            jt[1, c] = jo[1, c] + rux * jang[c]
            jat[c] = jang[c]
        for j in range(n):
            jt[0, qc + j] += -sa * tip_phi[b, j]
            jt[1, qc + j] += ca * tip_phi[b, j]
            jat[qc + j] += tip_slope[b, j]
        at = ang + slope
        cat = math.cos(at)
        sat = math.sin(at)
        # far-side rigid part
        rux = cat * geometry[b, X_FAR]
        ruy = sat * geometry[b, X_FAR]
        for c in range(nx):
            jg[e, 0, c] = jt[0, c] - ruy * jat[c]
            jg[e, 1, c] = jt[1, c] + rux * jat[c]
            ja[e, c] = jat[c]
        em[e] = geometry[b, M_FAR]
        ej[e] = geometry[b, J_FAR]
        e += 1
        # outboard joint: the next frame
        rux = cat * geometry[b, L_FAR]
        ruy = sat * geometry[b, L_FAR]
        ox = tx + rux
        oy = ty + ruy
        for c in range(nx):
            jo[0, c] = jt[0, c] - ruy * jat[c]
            jo[1, c] = jt[1, c] + rux * jat[c]
            jang[c] = jat[c]
        jang[k + 1] += 1.0
        ang = at + theta[k + 1]
    # payload frame as reached by this arm
    d = payload[4]
    cw = math.cos(ang)
    sw = math.sin(ang)
    for c in range(nx):
        gmat[0, c] = jo[0, c] - sw * d * jang[c]
        gmat[1, c] = jo[1, c] + cw * d * jang[c]
        gmat[2, c] = jang[c]
    closure[0] = ox + cw * d - z[0]
    closure[1] = oy + sw * d - z[1]
    dphi = ang + wrist_offset[i] - z[2]
    closure[2] = math.atan2(math.sin(dphi), math.cos(dphi))

    # joint rates from the payload rate and the elastic rates
    g_theta = gmat[:, 0:3].copy()
    rhs = np.empty(3)
    for r in range(3):
        acc = v[r]
        for c in range(2 * n):
            acc -= gmat[r, 3 + c] * qd[c]
        rhs[r] = acc
    g_inv, det = _inverse3(g_theta)
    if not (abs(det) > 1e-12):
        return False
    thd = np.zeros(3)
    for r in range(3):
        for c in range(3):
            thd[r] += g_inv[r, c] * rhs[c]

    # pass 2: velocities and the velocity-product accelerations (x'' = 0) of every element
    aa[:] = 0.0
    aox = 0.0
    aoy = 0.0
    w = thd[0]
    al = 0.0
    ang = theta[0]
    e = 0
    for k in range(2):
        b = 2 * i + k
        ca = math.cos(ang)
        sa = math.sin(ang)
        rux = ca * geometry[b, X_BASE]
        ruy = sa * geometry[b, X_BASE]
        ag[e, 0] = aox - al * ruy - w * w * rux
        ag[e, 1] = aoy + al * rux - w * w * ruy
        aa[e] = al
        e += 1
        for gi in range(g):
            ux = geometry[b, L_BASE] + gauss_s[b, gi]
            uy = 0.0
            uyd = 0.0
            for j in range(n):
                uy += gauss_phi[b, gi, j] * q[k * n + j]
                uyd += gauss_phi[b, gi, j] * qd[k * n + j]
            rux = ca * ux - sa * uy
            ruy = sa * ux + ca * uy
            # 2 w S R (0, uyd) = 2 w (-ca uyd, -sa uyd)
            ag[e, 0] = aox - al * ruy - w * w * rux - 2.0 * w * ca * uyd
            ag[e, 1] = aoy + al * rux - w * w * ruy - 2.0 * w * sa * uyd
            e += 1
        ux = geometry[b, L_BASE] + geometry[b, L_BEAM]
        uy = 0.0
        uyd = 0.0
        slope = 0.0
        sloped = 0.0
        for j in range(n):
            uy += tip_phi[b, j] * q[k * n + j]
            uyd += tip_phi[b, j] * qd[k * n + j]
            slope += tip_slope[b, j] * q[k * n + j]
            sloped += tip_slope[b, j] * qd[k * n + j]
        rux = ca * ux - sa * uy
        ruy = sa * ux + ca * uy
        tax = aox - al * ruy - w * w * rux - 2.0 * w * ca * uyd
        tay = aoy + al * rux - w * w * ruy - 2.0 * w * sa * uyd
        at = ang + slope
        wt = w + sloped
        cat = math.cos(at)
        sat = math.sin(at)
        rux = cat * geometry[b, X_FAR]
        ruy = sat * geometry[b, X_FAR]
        ag[e, 0] = tax - al * ruy - wt * wt * rux
        ag[e, 1] = tay + al * rux - wt * wt * ruy
        aa[e] = al
        e += 1
        rux = cat * geometry[b, L_FAR]
        ruy = sat * geometry[b, L_FAR]
        aox = tax - al * ruy - wt * wt * rux
        aoy = tay + al * rux - wt * wt * ruy
        ang = at + theta[k + 1]
        w = wt + thd[k + 1]
    cw = math.cos(ang)
    sw = math.sin(ang)
    h = np.empty(3)
    h[0] = aox - al * sw * d - w * w * cw * d
    h[1] = aoy + al * cw * d - w * w * sw * d
    h[2] = al
    thdd0 = np.zeros(3)
    for r in range(3):
        for c in range(3):
            thdd0[r] -= g_inv[r, c] * h[c]

    # tree mass matrix and forces in x, then projection with T = dx/dz
    mt[:, :] = 0.0
    ct[:] = 0.0
    for e in range(ne):
        m_e = em[e]
        j_e = ej[e]
        for r in range(nx):
            ct[r] += m_e * (jg[e, 0, r] * ag[e, 0] + jg[e, 1, r] * ag[e, 1]) + j_e * ja[e, r] * aa[e]
            for c in range(r, nx):
                mt[r, c] += m_e * (jg[e, 0, r] * jg[e, 0, c] + jg[e, 1, r] * jg[e, 1, c]) \
                    + j_e * ja[e, r] * ja[e, c]
    for r in range(nx):
        for c in range(r):
            mt[r, c] = mt[c, r]
    for k in range(3):
        mt[k, k] += rotor[i, k]
    qt[:] = 0.0
    for k in range(3):
        qt[k] = tau3[k]
    for k in range(2):
        b = 2 * i + k
        for r in range(n):
            acc = 0.0
            for c in range(n):
                acc += stiffness[b, r, c] * q[k * n + c] + damping[b, r, c] * qd[k * n + c]
            qt[3 + k * n + r] = -acc
    for r in range(nx):
        acc = qt[r] - ct[r]
        for c in range(3):
            acc -= mt[r, c] * thdd0[c]
        qt[r] = acc
    # T maps the arm's share of z, (rho, q_i), to x_i: theta rows [G_theta^-1, -G_theta^-1 G_q],
    # q rows the identity; projected here as T^T M_tree T and T^T (forces)
    tc[:, :] = 0.0
    for r in range(3):
        for c in range(3):
            tc[r, c] = g_inv[r, c]
        for c in range(2 * n):
            acc = 0.0
            for s in range(3):
                acc -= g_inv[r, s] * gmat[s, 3 + c]
            tc[r, 3 + c] = acc
    for c in range(2 * n):
        tc[3 + c, 3 + c] = 1.0
    for r in range(nx):
        for c in range(nx):
            acc = 0.0
            for s in range(3):
                acc += mt[r, s] * tc[s, c]
            if c >= 3:
                acc += mt[r, c]
            mtt[r, c] = acc
    for r in range(nx):
        zr = r if r < 3 else qoff + r - 3
        acc = 0.0
        for s in range(nx):
            acc += tc[s, r] * qt[s]
        force[zr] += acc
        for c in range(r, nx):
            zc = c if c < 3 else qoff + c - 3
            acc = 0.0
            for s in range(3):
                acc += tc[s, r] * mtt[s, c]
            if r >= 3:
                acc += mtt[r, c]
            mass[zr, zc] += acc
            if c != r:
                mass[zc, zr] += acc
    for k in range(3):
        theta_out[k] = theta[k]
        omega_out[k] = thd[k]
    return True


@njit(cache=True)
def evaluate(z, v, tau, n, geometry, gauss_s, gauss_m, gauss_phi, tip_phi, tip_slope, stiffness,
             damping, rotor, base, elbow, payload, wrist_offset, mass, force, theta, omega, closure,
             work):
    """M(z) and the generalized force at (z, z', tau); joint angles and rates in testbed order.

    Returns False where an arm cannot reach the payload pose. ``closure`` receives the
    payload pose as reached by arm 1 minus that reached by arm 2 (x, y, phi).
    """
    mass[:, :] = 0.0
    force[:] = 0.0
    m = payload[0]
    cph = math.cos(z[2])
    sph = math.sin(z[2])
    rcx = cph * payload[1] - sph * payload[2]
    rcy = sph * payload[1] + cph * payload[2]
    mass[0, 0] += m
    mass[1, 1] += m
    mass[0, 2] += -m * rcy
    mass[2, 0] += -m * rcy
    mass[1, 2] += m * rcx
    mass[2, 1] += m * rcx
    mass[2, 2] += m * (rcx * rcx + rcy * rcy) + payload[3]
    w2 = v[2] * v[2]
    # centroid acceleration -w^2 R c gives -m Jg^T (-w^2 R c); its phi row vanishes
    force[0] += m * w2 * rcx
    force[1] += m * w2 * rcy
    tau_arm = np.empty(3)
    th = np.zeros(3)
    om = np.zeros(3)
    c1 = np.zeros(3)
    c2 = np.zeros(3)
    for i in range(2):
        if i == 0:
            tau_arm[0] = tau[0]
            tau_arm[1] = tau[1]
            tau_arm[2] = tau[2]
        else:
            tau_arm[0] = tau[5]
            tau_arm[1] = tau[4]
            tau_arm[2] = tau[3]
        ok = _arm_terms(i, z, v, tau_arm, n, geometry, gauss_s, gauss_m, gauss_phi, tip_phi,
                        tip_slope, stiffness, damping, rotor, base, elbow, payload, wrist_offset,
                        mass, force, th, om, c1 if i == 0 else c2, work)
        if not ok:
            return False
        if i == 0:
            theta[0:3] = th
            omega[0:3] = om
        else:
            theta[5] = th[0]
            theta[4] = th[1]
            theta[3] = th[2]
            omega[5] = om[0]
            omega[4] = om[1]
            omega[3] = om[2]
    for k in range(3):
        closure[k] = c1[k] - c2[k]
    return True


@njit(cache=True)
def _cholesky(a, out):
    """Lower Cholesky factor of a into out; False if a is not positive definite."""
    nn = a.shape[0]
    for j in range(nn):
        s = a[j, j]
        for k in range(j):
            s -= out[j, k] * out[j, k]
        if not (s > 0.0):
            return False
        ljj = math.sqrt(s)
        out[j, j] = ljj
        for r in range(j + 1, nn):
            t = a[r, j]
            for k in range(j):
                t -= out[r, k] * out[j, k]
            out[r, j] = t / ljj
        for r in range(j):
            out[r, j] = 0.0
    return True


@njit(cache=True)
def _cho_solve(lower, b):
    nn = b.shape[0]
    y = np.empty(nn)
    for r in range(nn):
        s = b[r]
        for k in range(r):
            s -= lower[r, k] * y[k]
        y[r] = s / lower[r, r]
    x = np.empty(nn)
    for r in range(nn - 1, -1, -1):
        s = y[r]
        for k in range(r + 1, nn):
            s -= lower[k, r] * x[k]
        x[r] = s / lower[r, r]
    return x


@njit(cache=True)
def acceleration(z, v, tau, n, geometry, gauss_s, gauss_m, gauss_phi, tip_phi, tip_slope,
                 stiffness, damping, rotor, base, elbow, payload, wrist_offset, mass, lower, work):
    """z'' at (z, z', tau), with M(z) left in ``mass``; returns (z'', status)."""
    ndof = z.shape[0]
    force = np.empty(ndof)
    theta = np.empty(6)
    omega = np.empty(6)
    closure = np.empty(3)
    if not evaluate(z, v, tau, n, geometry, gauss_s, gauss_m, gauss_phi, tip_phi, tip_slope,
                    stiffness, damping, rotor, base, elbow, payload, wrist_offset, mass, force,
                    theta, omega, closure, work):
        return force, OUT_OF_REACH
    if not _cholesky(mass, lower):
        return force, NOT_POSITIVE_DEFINITE
    return _cho_solve(lower, force), OK


@njit(cache=True)
def elastic_matrices(n, stiffness, damping):
    """The block-diagonal elastic stiffness and damping matrices in z."""
    ndof = 3 + 4 * n
    kf = np.zeros((ndof, ndof))
    df = np.zeros((ndof, ndof))
    for b in range(4):
        o = 3 + b * n
        for r in range(n):
            for c in range(n):
                kf[o + r, o + c] = stiffness[b, r, c]
                df[o + r, o + c] = damping[b, r, c]
    return kf, df


@njit(cache=True, nogil=True)  # a plant in a thread (the HIL drive emulator) leaves the interpreter free
def advance(z, v, duration, h_start, tau, rtol, atol_z, atol_v, max_steps, counters, kf, df,
            n, geometry, gauss_s, gauss_m, gauss_phi, tip_phi, tip_slope, stiffness, damping,
            rotor, base, elbow, payload, wrist_offset):
    """Integrate over ``duration`` with tau held; returns (z, z', status, next step size).

    ``kf``, ``df`` are the elastic stiffness and damping in z (:func:`elastic_matrices`).
    The workspace is allocated here: unboxing one passed from Python costs more than that.
    ``counters`` (int64[4]) accumulates right-hand-side
    evaluations, accepted steps, rejected steps and Jacobian (W) factorizations. On failure
    z, z' are the input values.
    """
    ndof = z.shape[0]
    work = workspace(n, gauss_s.shape[1])
    mass0 = np.empty((ndof, ndof))
    lower = np.empty((ndof, ndof))
    wmat = np.empty((ndof, ndof))
    wlow = np.empty((ndof, ndof))
    mass_stage = np.empty((ndof, ndof))
    uz = np.zeros((4, ndof))
    uv = np.zeros((4, ndof))
    zs = np.empty(ndof)
    vs = np.empty(ndof)
    fv = np.empty(ndof)
    rz = np.empty(ndof)
    rv = np.empty(ndof)
    rhs = np.empty(ndof)
    z0 = z.copy()
    v0 = v.copy()
    t = 0.0
    h = min(h_start, duration)
    h_min = 1e-12 + 1e-12 * duration
    a0, status = acceleration(z0, v0, tau, n, geometry, gauss_s, gauss_m, gauss_phi, tip_phi,
                              tip_slope, stiffness, damping, rotor, base, elbow, payload,
                              wrist_offset, mass0, lower, work)
    counters[0] += 1
    if status != OK:
        return z, v, status, h_start
    h_next = h_start
    steps = 0
    while t < duration:
        steps += 1
        if steps > max_steps:
            return z, v, TOO_MANY_STEPS, h_start
        last = False
        h_untruncated = h
        if t + h >= duration * (1.0 - 1e-13):
            h = duration - t
            last = True
        gi = 1.0 / (h * ROS_GAMMA)
        for r in range(ndof):
            for c in range(ndof):
                wmat[r, c] = gi * gi * mass0[r, c] + gi * df[r, c] + kf[r, c]
        counters[3] += 1
        if not _cholesky(wmat, wlow):
            return z, v, NOT_POSITIVE_DEFINITE, h_start
        failed = False
        for s in range(4):
            if s == 0:
                for r in range(ndof):
                    zs[r] = z0[r]
                    vs[r] = v0[r]
                    fv[r] = a0[r]
            else:
                for r in range(ndof):
                    accz = z0[r]
                    accv = v0[r]
                    for j in range(s):
                        accz += ROS_A[s, j] * uz[j, r]
                        accv += ROS_A[s, j] * uv[j, r]
                    zs[r] = accz
                    vs[r] = accv
                fv, st = acceleration(zs, vs, tau, n, geometry, gauss_s, gauss_m, gauss_phi,
                                      tip_phi, tip_slope, stiffness, damping, rotor, base, elbow,
                                      payload, wrist_offset, mass_stage, lower, work)
                counters[0] += 1
                if st != OK:
                    failed = True
                    status = st
                    break
            # r = f + sum_j C_sj / h u_j; then (g^2 M + g D + K) u_z = M r_v + (g M + D) r_z
            # and u_v = g u_z - r_z
            for r in range(ndof):
                accz = vs[r]
                accv = fv[r]
                for j in range(s):
                    accz += (ROS_C[s, j] / h) * uz[j, r]
                    accv += (ROS_C[s, j] / h) * uv[j, r]
                rz[r] = accz
                rv[r] = accv
            for r in range(ndof):
                acc = 0.0
                for c in range(ndof):
                    acc += mass0[r, c] * (rv[c] + gi * rz[c]) + df[r, c] * rz[c]
                rhs[r] = acc
            sol = _cho_solve(wlow, rhs)
            for r in range(ndof):
                uz[s, r] = sol[r]
                uv[s, r] = gi * sol[r] - rz[r]
        if not failed:
            z1 = z0.copy()
            v1 = v0.copy()
            err = 0.0
            for s in range(4):
                z1 += ROS_M[s] * uz[s]
                v1 += ROS_M[s] * uv[s]
            for r in range(ndof):
                ez = 0.0
                ev = 0.0
                for s in range(4):
                    ez += ROS_E[s] * uz[s, r]
                    ev += ROS_E[s] * uv[s, r]
                sz = atol_z + rtol * max(abs(z0[r]), abs(z1[r]))
                sv = atol_v + rtol * max(abs(v0[r]), abs(v1[r]))
                err += (ez / sz) ** 2 + (ev / sv) ** 2
            err = math.sqrt(err / (2 * ndof))
            if not math.isfinite(err):
                failed = True
                status = NOT_FINITE
        if failed:
            counters[2] += 1
            h *= 0.25
            if h < h_min:
                return z, v, status, h_start
            continue
        factor = 0.9 * err ** (-1.0 / (ROS_ORDER_EMBEDDED + 1)) if err > 0.0 else 4.0
        factor = min(4.0, max(0.2, factor))
        if err <= 1.0:
            a1, st = acceleration(z1, v1, tau, n, geometry, gauss_s, gauss_m, gauss_phi, tip_phi,
                                  tip_slope, stiffness, damping, rotor, base, elbow, payload,
                                  wrist_offset, mass_stage, lower, work)
            counters[0] += 1
            if st != OK:
                counters[2] += 1
                h *= 0.25
                if h < h_min:
                    return z, v, st, h_start
                continue
            counters[1] += 1
            t = duration if last else t + h
            z0 = z1
            v0 = v1
            a0 = a1
            mass0[:, :] = mass_stage
            h_new = h * factor
            if last:
                h_next = max(h_new, h_untruncated) if factor >= 1.0 else h_new
            h = h_new
        else:
            counters[2] += 1
            h *= factor
            if h < h_min:
                return z, v, STEP_UNDERFLOW, h_start
    return z0, v0, OK, h_next
