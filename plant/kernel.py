"""The closed chain's equations of motion in a coordinate chart (compiled).

The two arms are trees in their own coordinates x_i = (theta_i, q_i) (:mod:`plant.arm_terms`;
arm 1 carries the payload on its wrist), each with M_tree,i and f_tree,i. A chart
(:mod:`plant.chain`) maps its coordinates z to X = (x_1, x_2) by the exact velocity
transformation X' = T z': identity rows for the modal coordinates and any independent joint
angles, rows B = d theta_D / dz for the dependent joint angles (three, or all six in the
payload chart). With X''|_{z''=0}
the dependent accelerations at z'' = 0,

    M(z) = T^T M_X T,   f(z, z', tau) = T^T (f_X - M_X X''|_{z''=0}) + J^T tau,   M(z) z'' = f,

M_X = diag(M_tree,1, M_tree,2), J = d theta / dz (6 x dof) the joint Jacobian: the joint
torques do the virtual work tau . J dz. f is affine in tau, so one evaluation at a state
serves any torque; the integrator uses that to start each step from the evaluation that
ended the previous one (:data:`MEMO` below). The loop closes exactly at every evaluation:
the dependent angles solve it in closed form.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

from .arm_terms import FrameScratch, stop_torque, tree_terms
from .chain import (
    MECHANISM_SINGULAR_BELOW,
    PAYLOAD,
    arm_and_index,
    arm_angles,
    best_pivot,
    chart_branches,
    chart_coordinates,
    dependent_accelerations,
    dependent_count,
    dependent_joint,
    independent_joint,
    joint_rates,
    loop_angles,
    loop_links,
    turning_sines,
    unpack,
    velocity_map,
)
from .jit import compiled_only
from .kinematics import forward, take, wrap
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
    theta: np.ndarray  # (2, 3) joint angles per arm, arm order, within pi of the references
    theta_rate: np.ndarray  # (2, 3)
    pose: np.ndarray  # (2, 3) payload pose as each arm reaches it
    g_theta: np.ndarray  # (2, 3, 3) d pose_i / d theta_i
    g_elastic: np.ndarray  # (2, 3, 2n) d pose_i / d q_i
    frame_bias: np.ndarray  # (2, 3) the payload frame's acceleration at x'' = 0 through each arm
    tree_mass: np.ndarray  # (2, nx, nx)
    tree_force: np.ndarray  # (2, nx)
    dependent_inverse: np.ndarray  # (2, 3, 3) A_D^-1 (joint chart) or each G_itheta^-1 (payload chart)
    b: np.ndarray  # (6, dof) d theta_D / dz (the first dependent_count rows)
    dependent_bias: np.ndarray  # (6,) the dependent angles' accelerations at z'' = 0
    arm_jacobian: np.ndarray  # (3, dof) one arm's rows of the joint Jacobian, arm order
    weighted: np.ndarray  # (3, dof) M_tt times those
    columns: np.ndarray  # (dof,) int: the columns of z where they are not 0
    frames: FrameScratch  # for the tree terms
    mass: np.ndarray  # (dof, dof) M(z)
    force: np.ndarray  # (dof,) f(z, z', 0): without the joint torques
    jacobian: np.ndarray  # (6, dof) d theta / dz, joints 1..6
    applied: np.ndarray  # (dof,) f(z, z', tau)
    lower: np.ndarray  # (dof, dof) Cholesky factor of M(z)


@njit(cache=True)
def workspace_size(n):
    """The float64 entries of a workspace's buffer (every field but ``columns``)."""
    nx = 3 + 2 * n
    ndof = 3 + 4 * n
    return 96 + 12 * n + 2 * nx * nx + 8 * nx + 2 * ndof * ndof + 20 * ndof


@compiled_only
def workspace(n):
    """A workspace of its own (plain views of one buffer): for a call that returns some of its
    arrays to Python."""
    return _carved(np.zeros(workspace_size(n)), np.zeros(3 + 4 * n, dtype=np.int64), n, False)


@compiled_only
def borrowed_workspace(buffer, columns, n):
    """A workspace whose arrays are borrowed views (:func:`plant.jit.borrowed`) of ``buffer``
    (zeros, :func:`workspace_size` long) and ``columns`` (ndof int64), which the caller holds
    while the workspace is used: a kernel hands the workspace's arrays from function to function
    without counting a reference to each of them on every call."""
    return _carved(buffer, columns, n, True)


@compiled_only
def _carved(buffer, columns, n, borrow):
    """The workspace's fields, in order, as views of ``buffer`` and ``columns`` (``borrow``: as
    :func:`plant.kinematics.take`)."""
    nx = 3 + 2 * n
    ndof = 3 + 4 * n
    links, o = take(buffer, 0, 18, borrow)
    phi, o = take(buffer, o, 6, borrow)
    sines, o = take(buffer, o, 6, borrow)
    theta, o = take(buffer, o, 6, borrow)
    theta_rate, o = take(buffer, o, 6, borrow)
    pose, o = take(buffer, o, 6, borrow)
    g_theta, o = take(buffer, o, 18, borrow)
    g_elastic, o = take(buffer, o, 12 * n, borrow)
    frame_bias, o = take(buffer, o, 6, borrow)
    tree_mass, o = take(buffer, o, 2 * nx * nx, borrow)
    tree_force, o = take(buffer, o, 2 * nx, borrow)
    dependent_inverse, o = take(buffer, o, 18, borrow)
    b, o = take(buffer, o, 6 * ndof, borrow)
    dependent_bias, o = take(buffer, o, 6, borrow)
    arm_jacobian, o = take(buffer, o, 3 * ndof, borrow)
    weighted, o = take(buffer, o, 3 * ndof, borrow)
    joint, o = take(buffer, o, 2 * nx, borrow)
    joint_angle, o = take(buffer, o, nx, borrow)
    tip, o = take(buffer, o, 2 * nx, borrow)
    tip_angle, o = take(buffer, o, nx, borrow)
    mass, o = take(buffer, o, ndof * ndof, borrow)
    force, o = take(buffer, o, ndof, borrow)
    jacobian, o = take(buffer, o, 6 * ndof, borrow)
    applied, o = take(buffer, o, ndof, borrow)
    lower, o = take(buffer, o, ndof * ndof, borrow)
    index, _ = take(columns, 0, ndof, borrow)
    if o != buffer.shape[0] or columns.shape[0] != ndof:
        raise ValueError("workspace: the buffers do not match workspace_size(n) and ndof")
    return Workspace(links.reshape(6, 3), phi, sines, theta.reshape(2, 3), theta_rate.reshape(2, 3), pose.reshape(2, 3),
                     g_theta.reshape(2, 3, 3), g_elastic.reshape(2, 3, 2 * n), frame_bias.reshape(2, 3),
                     tree_mass.reshape(2, nx, nx), tree_force.reshape(2, nx), dependent_inverse.reshape(2, 3, 3),
                     b.reshape(6, ndof), dependent_bias, arm_jacobian.reshape(3, ndof), weighted.reshape(3, ndof),
                     index, FrameScratch(joint.reshape(2, nx), joint_angle, tip.reshape(2, nx), tip_angle),
                     mass.reshape(ndof, ndof), force, jacobian.reshape(6, ndof), applied, lower.reshape(ndof, ndof))


@compiled_only
def project_arm(ws, i, n):
    """Add arm i's tree (ws.tree_mass[i], ws.tree_force[i]) to M(z) and f through T."""
    ndof = ws.mass.shape[0]
    mt = ws.tree_mass[i]
    ft = ws.tree_force[i]
    rows = ws.arm_jacobian  # (3, dof): d theta_i / dz, arm order
    columns = ws.columns  # the columns of z where they are not 0
    count = 0
    for c in range(ndof):
        moving = False
        for k in range(3):
            rows[k, c] = ws.jacobian[5 - k if i == 1 else k, c]
            moving = moving or rows[k, c] != 0.0
        if moving:
            columns[count] = c
            count += 1
    weighted = ws.weighted  # (3, dof): M_tt J_i
    for a in range(count):
        c = columns[a]
        for k in range(3):
            weighted[k, c] = mt[k, 0] * rows[0, c] + mt[k, 1] * rows[1, c] + mt[k, 2] * rows[2, c]
    q0 = 3 + 2 * n * i  # arm i's modes in z; in x they follow its three angles
    for a in range(count):
        c1 = columns[a]
        ws.force[c1] += rows[0, c1] * ft[0] + rows[1, c1] * ft[1] + rows[2, c1] * ft[2]
        for b in range(count):
            c2 = columns[b]
            ws.mass[c1, c2] += rows[0, c1] * weighted[0, c2] + rows[1, c1] * weighted[1, c2] \
                + rows[2, c1] * weighted[2, c2]
        for j in range(2 * n):
            value = rows[0, c1] * mt[0, 3 + j] + rows[1, c1] * mt[1, 3 + j] + rows[2, c1] * mt[2, 3 + j]
            ws.mass[c1, q0 + j] += value
            ws.mass[q0 + j, c1] += value
    for j in range(2 * n):
        ws.force[q0 + j] += ft[3 + j]
        for jj in range(2 * n):
            ws.mass[q0 + j, q0 + jj] += mt[3 + j, 3 + jj]


@compiled_only
def evaluate(chain, pivot, branch, second_branch, z, v, ws):
    """M(z), f(z, z', 0) and J = d theta / dz into ``ws`` in the chart (pivot, branch,
    second_branch), with the configuration and joint rates. Returns a status."""
    n = chain.n
    nx = 3 + 2 * n
    loop_links(chain, z, ws.links)
    if not loop_angles(chain, pivot, branch, second_branch, z, ws.links, ws.phi):
        return OUT_OF_CHART
    arm_angles(chain, ws.phi, ws.theta)
    # each arm by a literal index: chain.arms[i] would copy the whole tuple of both arms' arrays
    q1 = z[3:3 + 2 * n]
    q2 = z[3 + 2 * n:3 + 4 * n]
    forward(chain.arms[0].geometry, ws.theta[0], q1, True, 0.0, ws.pose[0], ws.g_theta[0], ws.g_elastic[0])
    forward(chain.arms[1].geometry, ws.theta[1], q2, True, 0.0, ws.pose[1], ws.g_theta[1], ws.g_elastic[1])
    if not velocity_map(pivot, n, ws.g_theta, ws.g_elastic, ws.dependent_inverse, ws.b):
        return OUT_OF_CHART
    joint_rates(pivot, v, ws.b, ws.theta_rate)
    tree_terms(chain.arms[0], ws.theta[0], ws.theta_rate[0], q1, v[3:3 + 2 * n], ws.tree_mass[0], ws.tree_force[0],
               ws.frame_bias[0], ws.frames)
    tree_terms(chain.arms[1], ws.theta[1], ws.theta_rate[1], q2, v[3 + 2 * n:3 + 4 * n], ws.tree_mass[1],
               ws.tree_force[1], ws.frame_bias[1], ws.frames)
    # the dependent accelerations at z'' = 0 move the trees' forces: f_X - M_X X''|_{z''=0}
    dependent_accelerations(pivot, ws.frame_bias, ws.dependent_inverse, ws.dependent_bias)
    for k in range(dependent_count(pivot)):
        arm, index = arm_and_index(dependent_joint(pivot, k))
        for r in range(nx):
            ws.tree_force[arm, r] -= ws.tree_mass[arm, r, index] * ws.dependent_bias[k]
    # J: unit rows for the independent joints, B's for the dependent ones
    ws.jacobian[:, :] = 0.0
    if pivot != PAYLOAD:
        for k in range(3):
            ws.jacobian[independent_joint(pivot, k), k] = 1.0
    for k in range(dependent_count(pivot)):
        ws.jacobian[dependent_joint(pivot, k), :] = ws.b[k]
    # M = T^T M_X T and f = T^T f_X: T's rows for arm i's angles are its rows of J (J_i), those
    # for its modes select them (E_i), so per arm J_i^T M_tt J_i + J_i^T M_tq E_i + E_i^T M_qt J_i
    # + E_i^T M_qq E_i, over the columns of z that move arm i's angles
    ws.mass[:, :] = 0.0
    ws.force[:] = 0.0
    for i in range(2):
        project_arm(ws, i, n)
    return OK


@compiled_only
def inspect(chain, ws):
    """After :func:`evaluate`: the loop's turning sines into ``ws.sines`` (what the charts are
    chosen by); MECHANISM_SINGULAR where the six joints lie on one line, else OK."""
    turning_sines(ws.links, ws.phi, chain.arms[0].geometry.base, ws.sines)
    if abs(ws.sines[best_pivot(ws.sines)]) < MECHANISM_SINGULAR_BELOW:
        return MECHANISM_SINGULAR
    return OK


@compiled_only
def solve_acceleration(mass, force, jacobian, tau, lower, applied, out):
    """z'' = M^-1 (f + J^T tau) into ``out`` from an evaluation's M, f(z, z', 0) and J."""
    for c in range(force.shape[0]):
        acc = force[c]
        for j in range(6):
            acc += jacobian[j, c] * tau[j]
        applied[c] = acc
    if not cholesky(mass, lower):
        return NOT_POSITIVE_DEFINITE
    cholesky_solve(lower, applied, out)
    return OK


@compiled_only
def acceleration(chain, pivot, branch, second_branch, z, v, tau, ws, out):
    """z'' into ``out`` at (z, z', tau), with the evaluation left in ``ws``; returns a status."""
    status = evaluate(chain, pivot, branch, second_branch, z, v, ws)
    if status != OK:
        return status
    return solve_acceleration(ws.mass, ws.force, ws.jacobian, tau, ws.lower, ws.applied, out)


@compiled_only
def fill_elastic_matrices(chain, stiffness, damping):
    """The block-diagonal elastic stiffness and damping matrices in z (every chart's) into
    ``stiffness`` and ``damping`` (dof x dof each)."""
    stiffness[:, :] = 0.0
    damping[:, :] = 0.0
    # by literal indices (chain.arms[i] copies both arms' arrays), handing on the arrays alone
    _fill_arm_elastic(chain.arms[0].inertia.stiffness, chain.arms[0].inertia.damping, 0, stiffness, damping)
    _fill_arm_elastic(chain.arms[1].inertia.stiffness, chain.arms[1].inertia.damping, 1, stiffness, damping)


@compiled_only
def _fill_arm_elastic(arm_stiffness, arm_damping, i, stiffness, damping):
    n = arm_stiffness.shape[1]
    for k in range(2):
        o = 3 + (2 * i + k) * n
        for r in range(n):
            for c in range(n):
                stiffness[o + r, o + c] = arm_stiffness[k, r, c]
                damping[o + r, o + c] = arm_damping[k, r, c]


@njit(cache=True)
def packed_elastic_matrices(model):
    """(stiffness, damping): :func:`fill_elastic_matrices` of the chain model packed by
    :func:`plant.chain.pack`."""
    chain = unpack(model)
    ndof = 3 + 4 * chain.n
    stiffness = np.zeros((ndof, ndof))
    damping = np.zeros((ndof, ndof))
    fill_elastic_matrices(chain, stiffness, damping)
    return stiffness, damping


# The plant's outputs from an evaluation, in one array: theta 1..6, omega 1..6, payload pose,
# payload rate, closure error (arm 1's pose minus arm 2's), mechanical energy.
THETA, OMEGA, POSE, RATE, CLOSURE, ENERGY, OUTPUTS = 0, 6, 12, 15, 18, 21, 22
# The signal vector (signal_vector): plant.signals.PLANT_OUTPUTS' 26 (theta, omega, strain 1..8,
# payload pose and rate), then the closure error's norm in the plane and the energy.
S_THETA, S_STRAIN, S_POSE, S_CLOSURE, S_ENERGY, SIGNALS = 0, 12, 20, 26, 27, 28


@njit(cache=True)
def signal_vector(values, q, strain_matrix, out):
    """The outputs ``values`` (the layout above) and the gauges at modal coordinates ``q`` as
    one signal vector ``out``: strain 2b + g of beam b = (h/2) kappa_g q_b, ``strain_matrix``
    being (h/2) times the (4, 2, n) gauge curvatures."""
    n = strain_matrix.shape[2]
    for i in range(12):
        out[S_THETA + i] = values[THETA + i]
    for b in range(4):
        for g in range(2):
            acc = 0.0
            for j in range(n):
                acc += strain_matrix[b, g, j] * q[b * n + j]
            out[S_STRAIN + 2 * b + g] = acc
    for i in range(6):
        out[S_POSE + i] = values[POSE + i]
    out[S_CLOSURE] = np.hypot(values[CLOSURE], values[CLOSURE + 1])
    out[S_ENERGY] = values[ENERGY]


@compiled_only
def payload_rate(ws, v, out):
    """rho' = G_1 x_1' at the state ``ws`` was evaluated at."""
    n = ws.g_elastic.shape[2] // 2
    for r in range(3):
        acc = 0.0
        for c in range(3):
            acc += ws.g_theta[0, r, c] * ws.theta_rate[0, c]
        for c in range(2 * n):
            acc += ws.g_elastic[0, r, c] * v[3 + c]
        out[r] = acc


@compiled_only
def change_chart(pivot, ws, z, v):
    """Re-express (z, z'), evaluated in ``ws``, in the chart with ``pivot`` (in place); returns
    its (branch, second_branch)."""
    rate = np.empty(3)
    payload_rate(ws, v, rate)
    chart_coordinates(pivot, ws.theta, ws.theta_rate, ws.pose[0], rate, z, v)
    return chart_branches(pivot, ws.sines)


@compiled_only
def fill_outputs(chain, ws, z, v, out):
    """The outputs (layout above) at the state ``ws`` was evaluated at."""
    n = chain.n
    ndof = 3 + 4 * n
    for joint in range(6):
        arm, index = arm_and_index(joint)
        out[THETA + joint] = ws.theta[arm, index]
        out[OMEGA + joint] = ws.theta_rate[arm, index]
    payload_rate(ws, v, out[RATE:RATE + 3])
    for r in range(3):
        out[POSE + r] = ws.pose[0, r]
        out[CLOSURE + r] = ws.pose[0, r] - ws.pose[1, r]
    out[CLOSURE + 2] = wrap(out[CLOSURE + 2])
    energy = 0.0
    for r in range(ndof):
        for c in range(ndof):
            energy += 0.5 * v[r] * ws.mass[r, c] * v[c]
    # arm by arm by literal indices (no copy of the arms), each term added in the same order as ever
    energy = _add_elastic_energy(chain.arms[0].inertia.stiffness, 0, z, energy)
    energy = _add_elastic_energy(chain.arms[1].inertia.stiffness, 1, z, energy)
    energy = _add_stop_energy(chain.arms[0].stops, ws.theta[0], ws.theta_rate[0], energy)
    energy = _add_stop_energy(chain.arms[1].stops, ws.theta[1], ws.theta_rate[1], energy)
    out[ENERGY] = energy


@compiled_only
def _add_elastic_energy(stiffness, i, z, energy):
    """``energy`` plus arm i's beams' elastic energy (the stiffness is block diagonal, beam by beam)."""
    n = stiffness.shape[1]
    for k in range(2):
        o = 3 + (2 * i + k) * n
        for r in range(n):
            for c in range(n):
                energy += 0.5 * z[o + r] * stiffness[k, r, c] * z[o + c]
    return energy


@compiled_only
def _add_stop_energy(stops, theta, theta_rate, energy):
    """``energy`` plus an arm's end stops' potential energy at its angles and rates (arm order)."""
    for k in range(3):
        _, potential = stop_torque(stops, k, theta[k], theta_rate[k])
        energy += potential
    return energy


# The memo of an evaluation, in one array: a valid flag, M (dof x dof), f(z, z', 0) (dof),
# J (6 x dof) and the outputs. advance() fills it from its last evaluation and, when told it
# is valid, starts from it: it holds exactly what evaluating at that state again would give.
@njit(cache=True)
def memo_size(ndof):
    return 1 + ndof * ndof + ndof + 6 * ndof + OUTPUTS


@compiled_only
def memo_parts(memo, ndof):
    """Views of the memo: (M, f, J, outputs)."""
    o = 1
    mass = memo[o:o + ndof * ndof].reshape(ndof, ndof)
    o += ndof * ndof
    force = memo[o:o + ndof]
    o += ndof
    jacobian = memo[o:o + 6 * ndof].reshape(6, ndof)
    o += 6 * ndof
    return mass, force, jacobian, memo[o:o + OUTPUTS]


@compiled_only
def remember(chain, ws, z, v, memo):
    """Store the evaluation in ``ws`` (at z, z') in the memo and mark it valid."""
    mass, force, jacobian, outputs = memo_parts(memo, z.shape[0])
    mass[:, :] = ws.mass
    force[:] = ws.force
    jacobian[:, :] = ws.jacobian
    fill_outputs(chain, ws, z, v, outputs)
    memo[0] = 1.0


@njit(cache=True)
def snapshot(model, pivot, branch, second_branch, z, v, tau):
    """What the plant's methods read at one state, in one call: (status, M, f(z, z', tau),
    outputs (layout above), d theta / dz (6 x dof), turning sines (joint order)).
    ``model``: the chain model packed by :func:`plant.chain.pack`."""
    chain = unpack(model)
    ws = workspace(chain.n)
    outputs = np.zeros(OUTPUTS)
    status = evaluate(chain, pivot, branch, second_branch, z, v, ws)
    if status == OK:
        status = inspect(chain, ws)
    if status == OK:
        fill_outputs(chain, ws, z, v, outputs)
        for c in range(z.shape[0]):
            acc = ws.force[c]
            for j in range(6):
                acc += ws.jacobian[j, c] * tau[j]
            ws.applied[c] = acc
    return status, ws.mass, ws.applied, outputs, ws.jacobian, ws.sines
