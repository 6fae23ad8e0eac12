"""The closed chain's equations of motion in a coordinate chart (compiled).

The two arms are trees in their own coordinates x_i = (theta_i, q_i) (:mod:`plant.arm_terms`;
arm 1 carries the payload on its wrist), each with M_tree,i and f_tree,i. A chart
(:mod:`plant.chain`) maps its coordinates z to X = (x_1, x_2) by the exact velocity
transformation X' = T z': identity rows for the independent joint angles and the modal
coordinates, rows B = d theta_D / dz for the three dependent joint angles. With X''|_{z''=0}
the dependent accelerations at z'' = 0,

    M(z) = T^T M_X T,    f(z, z', tau) = T^T (f_X - M_X X''|_{z''=0}),    M(z) z'' = f,

M_X = diag(M_tree,1, M_tree,2). The loop closes exactly at every evaluation: the dependent
angles solve it in closed form.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

from .arm_terms import stop_torque, tree_terms
from .chain import (
    MECHANISM_SINGULAR_BELOW,
    arm_and_index,
    arm_angles,
    best_pivot,
    independent_joint,
    joint_rates,
    loop_angles,
    loop_links,
    turning_sines,
    velocity_map,
)
from .kinematics import forward, wrap
from .linalg import cholesky, cholesky_solve

OK, OUT_OF_CHART, NOT_POSITIVE_DEFINITE, STEP_UNDERFLOW, NOT_FINITE, TOO_MANY_STEPS, MECHANISM_SINGULAR = range(7)
STATUS_TEXT = {
    OUT_OF_CHART: "the loop cannot close in the current coordinate chart",
    NOT_POSITIVE_DEFINITE: "the mass matrix is not positive definite",
    STEP_UNDERFLOW: "the step size fell below the minimum without meeting the tolerance",
    NOT_FINITE: "the state became non-finite",
    TOO_MANY_STEPS: "too many internal steps in one call",
    MECHANISM_SINGULAR: "the chain loses mobility: its six joints lie on one line (both arms "
                        "stretched or folded along the line through the shoulders)",
}


class Workspace(NamedTuple):
    """Scratch arrays of one evaluation; after :func:`evaluate` they describe the configuration."""

    links: np.ndarray  # (6, 3) the loop's links (x, y, angle)
    phi: np.ndarray  # (6,) loop angles
    sines: np.ndarray  # (6,) sin of the loop's turn at each joint (loop order)
    theta: np.ndarray  # (2, 3) joint angles per arm, arm order, on (-pi, pi]
    theta_rate: np.ndarray  # (2, 3)
    pose: np.ndarray  # (2, 3) payload pose as each arm reaches it
    g_theta: np.ndarray  # (2, 3, 3) d pose_i / d theta_i
    g_elastic: np.ndarray  # (2, 3, 2n) d pose_i / d q_i
    frame_bias: np.ndarray  # (2, 3) the payload frame's acceleration at x'' = 0 through each arm
    tree_mass: np.ndarray  # (2, nx, nx)
    tree_force: np.ndarray  # (2, nx)
    dependent_inverse: np.ndarray  # (3, 3) A_D^-1
    b: np.ndarray  # (3, dof) d theta_D / dz
    z_columns: np.ndarray  # (2, nx) int: where each arm's x sits in z, -1 - k for dependent angle k
    row: np.ndarray  # (dof,) one row of M_X T
    scratch: np.ndarray  # (8, nx) for the tree terms
    mass: np.ndarray  # (dof, dof) M(z)
    force: np.ndarray  # (dof,) f(z, z', tau)
    lower: np.ndarray  # (dof, dof) Cholesky factor of M(z)


@njit(cache=True)
def workspace(n):
    nx = 3 + 2 * n
    ndof = 3 + 4 * n
    return Workspace(np.zeros((6, 3)), np.zeros(6), np.zeros(6), np.zeros((2, 3)), np.zeros((2, 3)),
                     np.zeros((2, 3)), np.zeros((2, 3, 3)), np.zeros((2, 3, 2 * n)), np.zeros((2, 3)),
                     np.zeros((2, nx, nx)), np.zeros((2, nx)), np.zeros((3, 3)), np.zeros((3, ndof)),
                     np.zeros((2, nx), dtype=np.int64), np.zeros(ndof), np.zeros((8, nx)), np.zeros((ndof, ndof)), np.zeros(ndof),
                     np.zeros((ndof, ndof)))


@njit(cache=True)
def z_columns(pivot, n, out):
    """Where each arm's x = (theta, q) sits in z in the chart with ``pivot`` (2 x nx): a column
    of z, or -1 - k for the chart's dependent angle k."""
    for arm in range(2):
        for r in range(3, 3 + 2 * n):
            out[arm, r] = 3 + 2 * n * arm + r - 3
    for k in range(3):
        arm, index = arm_and_index(independent_joint(pivot, k))
        out[arm, index] = k
        arm, index = arm_and_index((pivot + 5 + k) % 6)
        out[arm, index] = -1 - k


@njit(cache=True)
def evaluate(chain, pivot, branch, z, v, tau, ws):
    """M(z) into ``ws.mass`` and f(z, z', tau) into ``ws.force`` in the chart (pivot, branch);
    the configuration, joint rates and turning sines into ``ws``. Returns a status."""
    n = chain.n
    nx = 3 + 2 * n
    ndof = 3 + 4 * n
    loop_links(chain, z, ws.links)
    reached, _ = loop_angles(pivot, branch, z, ws.links, ws.phi)
    if not reached:
        return OUT_OF_CHART
    arm_angles(ws.phi, ws.theta)
    turning_sines(ws.links, ws.phi, chain.arms[0].geometry.base, ws.sines)
    if abs(ws.sines[best_pivot(ws.sines)]) < MECHANISM_SINGULAR_BELOW:
        return MECHANISM_SINGULAR
    for i in range(2):
        q = z[3 + 2 * n * i:3 + 2 * n * (i + 1)]
        forward(chain.arms[i].geometry, ws.theta[i], q, True, 0.0, ws.pose[i], ws.g_theta[i], ws.g_elastic[i])
    if not velocity_map(pivot, n, ws.g_theta, ws.g_elastic, ws.dependent_inverse, ws.b):
        return OUT_OF_CHART
    joint_rates(pivot, v, ws.b, ws.theta_rate)
    arm_tau = np.empty(3)
    for i in range(2):
        for k in range(3):
            arm_tau[k] = tau[k] if i == 0 else tau[5 - k]
        tree_terms(chain.arms[i], ws.theta[i], ws.theta_rate[i], z[3 + 2 * n * i:3 + 2 * n * (i + 1)],
                   v[3 + 2 * n * i:3 + 2 * n * (i + 1)], arm_tau, ws.tree_mass[i], ws.tree_force[i],
                   ws.frame_bias[i], ws.scratch)
    # the dependent accelerations at z'' = 0 move the trees' forces: f_X - M_X X''|_{z''=0}
    for k in range(3):
        acc = 0.0
        for r in range(3):
            acc -= ws.dependent_inverse[k, r] * (ws.frame_bias[0, r] - ws.frame_bias[1, r])
        arm, index = arm_and_index((pivot + 5 + k) % 6)
        for r in range(nx):
            ws.tree_force[arm, r] -= ws.tree_mass[arm, r, index] * acc
    # M = T^T M_X T and f = T^T f_X, one row of M_X T at a time
    z_columns(pivot, n, ws.z_columns)
    ws.mass[:, :] = 0.0
    ws.force[:] = 0.0
    row = ws.row
    for i in range(2):
        for r in range(nx):
            row[:] = 0.0
            for s in range(nx):
                m = ws.tree_mass[i, r, s]
                col = ws.z_columns[i, s]
                if col >= 0:
                    row[col] += m
                else:
                    for c in range(ndof):
                        row[c] += m * ws.b[-1 - col, c]
            col = ws.z_columns[i, r]
            if col >= 0:
                for c in range(ndof):
                    ws.mass[col, c] += row[c]
                ws.force[col] += ws.tree_force[i, r]
            else:
                for rr in range(ndof):
                    weight = ws.b[-1 - col, rr]
                    for c in range(ndof):
                        ws.mass[rr, c] += weight * row[c]
                    ws.force[rr] += weight * ws.tree_force[i, r]
    return OK


@njit(cache=True)
def acceleration(chain, pivot, branch, z, v, tau, ws, out):
    """z'' into ``out`` at (z, z', tau), with M(z) left in ``ws.mass``; returns a status."""
    status = evaluate(chain, pivot, branch, z, v, tau, ws)
    if status != OK:
        return status
    if not cholesky(ws.mass, ws.lower):
        return NOT_POSITIVE_DEFINITE
    cholesky_solve(ws.lower, ws.force, out)
    return OK


@njit(cache=True)
def elastic_matrices(chain):
    """The block-diagonal elastic stiffness and damping matrices in z (every chart's)."""
    n = chain.n
    ndof = 3 + 4 * n
    stiffness = np.zeros((ndof, ndof))
    damping = np.zeros((ndof, ndof))
    for i in range(2):
        inertia = chain.arms[i].inertia
        for k in range(2):
            o = 3 + (2 * i + k) * n
            for r in range(n):
                for c in range(n):
                    stiffness[o + r, o + c] = inertia.stiffness[k, r, c]
                    damping[o + r, o + c] = inertia.damping[k, r, c]
    return stiffness, damping


@njit(cache=True)
def snapshot(chain, pivot, branch, z, v, tau):
    """What the plant's methods read at one state, in one call: (status, M, f, theta, omega
    (joint order 1..6), payload pose and rate, closure error, energy, d theta / dz (6 x dof),
    turning sines (joint order))."""
    n = chain.n
    ndof = 3 + 4 * n
    ws = workspace(n)
    theta = np.zeros(6)
    omega = np.zeros(6)
    rate = np.zeros(3)
    closure = np.zeros(3)
    jacobian = np.zeros((6, ndof))
    status = evaluate(chain, pivot, branch, z, v, tau, ws)
    if status != OK:
        return status, ws.mass, ws.force, theta, omega, ws.pose[0].copy(), rate, closure, 0.0, jacobian, ws.sines
    for joint in range(6):
        arm, index = arm_and_index(joint)
        theta[joint] = ws.theta[arm, index]
        omega[joint] = ws.theta_rate[arm, index]
    for k in range(3):
        jacobian[independent_joint(pivot, k), k] = 1.0
        jacobian[(pivot + 5 + k) % 6, :] = ws.b[k]
    for r in range(3):
        acc = 0.0
        for c in range(3):
            acc += ws.g_theta[0, r, c] * ws.theta_rate[0, c]
        for c in range(2 * n):
            acc += ws.g_elastic[0, r, c] * v[3 + c]
        rate[r] = acc
        closure[r] = ws.pose[0, r] - ws.pose[1, r]
    closure[2] = wrap(closure[2])
    energy = 0.0
    for r in range(ndof):
        for c in range(ndof):
            energy += 0.5 * v[r] * ws.mass[r, c] * v[c]
    stiffness, _ = elastic_matrices(chain)
    for r in range(3, ndof):
        for c in range(3, ndof):
            energy += 0.5 * z[r] * stiffness[r, c] * z[c]
    for i in range(2):
        for k in range(3):
            _, potential = stop_torque(chain.arms[i].stops, k, ws.theta[i, k], ws.theta_rate[i, k])
            energy += potential
    return status, ws.mass, ws.force, theta, omega, ws.pose[0].copy(), rate, closure, energy, jacobian, ws.sines

