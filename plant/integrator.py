"""The plant's integrator: each held-torque interval tried as one exponential step
(:mod:`plant.exponential`), else as one frictional step (:mod:`plant.frictional`), else by the
Rosenbrock-W method ROS34PW2 with step-size control (compiled).

The exponential step solves the stiff linear part (the beams' modes, the friction's slope near
rest) exactly and meets the tolerances over a whole 2 ms control period with three evaluations
of the equations of motion; where its error estimate refuses because a joint's friction crosses
its steep band near rest, the frictional step takes the period with the same three evaluations,
the friction solved in the chain's modes on substeps (after a frictional step, with a joint
still in its band, it is tried first). Where both refuse (tight tolerances, long intervals) the
interval is integrated as before:

ROS34PW2 (Rang and Angermann 2005) has order 3 with an embedded order-2 solution, is
L-stable and stiffly accurate. Being a W-method it keeps its order with an approximate
Jacobian; the one used here, [[0, 1], [-M^-1 K, -M^-1 D]] with M frozen at the step start,
holds all of the stiffness of the elastic modes, and reduces each stage's linear system to
one Cholesky factor of g^2 M + g D + K of the size of z. K and D act on the modal coordinates,
which every chart shares, so they are the same in every chart. The error estimate is filtered
through that factor, (I - h gamma J)^-1 err (Shampine 1984; Hairer and Wanner, Sec. IV.8, as in
RADAU5): the raw difference of the two solutions overstates the error of stiff components
that the method itself damps (a joint stuck in its friction band, damped at up to 100 N m s/rad);
filtered, the testbed's sensed loop takes 5 % fewer right-hand sides, at the same accuracy
against a tight reference (docs/benchmarks.md).

Between steps the chart follows the chain (:mod:`plant.chain`): after each accepted step the
chart :func:`plant.chain.next_chart` picks (away from a degenerating pivot or elbow, back home
to the payload pose once both elbows are bent again) takes over: the state is re-expressed
there, the acceleration and M are evaluated there, and the next step starts from them (a
one-step method needs nothing else). Where all six joints come to lie on one line the step
stops with MECHANISM_SINGULAR.

Each step ends with an evaluation at its end point (the next step's first stage). Since the
generalized force is affine in the held torques (:mod:`plant.kernel`), that evaluation is kept
in a memo across calls: the next call, with new torques, starts from it instead of evaluating
the same state again, and the plant's outputs are read from it. It is exactly what evaluating
there again would give, so a run restored from a saved state repeats bit for bit.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from . import exponential as ex
from . import frictional as fr
from .arm_terms import smoothed_friction
from .chain import arm_and_index, borrow_chain, joint_friction_law, next_chart
from .jit import borrowed, compiled_only
from .kernel import (
    MECHANISM_SINGULAR,
    NOT_FINITE,
    NOT_POSITIVE_DEFINITE,
    OK,
    OMEGA,
    STEP_UNDERFLOW,
    TOO_MANY_STEPS,
    acceleration,
    borrowed_workspace,
    change_chart,
    fill_elastic_matrices,
    inspect,
    memo_parts,
    remember,
    signal_vector,
    solve_acceleration,
    workspace_size,
)
from .kinematics import take, take_matrix
from .linalg import cholesky, cholesky_solve

# ROS34PW2: stage coupling alpha, Gamma (diagonal gamma), weights b and embedded b_hat.
GAMMA = 4.3586652150845900e-01
ALPHA = np.array([
    [0.0, 0.0, 0.0, 0.0],
    [8.7173304301691801e-01, 0.0, 0.0, 0.0],
    [8.4457060015369423e-01, -1.1299064236484185e-01, 0.0, 0.0],
    [0.0, 0.0, 1.0, 0.0],
])
GAMMA_MATRIX = np.array([
    [GAMMA, 0.0, 0.0, 0.0],
    [-8.7173304301691801e-01, GAMMA, 0.0, 0.0],
    [-9.0338057013044082e-01, 5.4180672388095326e-02, GAMMA, 0.0],
    [2.4212380706095346e-01, -1.2232505839045147e+00, 5.4526025533510214e-01, GAMMA],
])
B = np.array([2.4212380706095346e-01, -1.2232505839045147e+00, 1.5452602553351020e+00,
              4.3586652150845900e-01])
B_HAT = np.array([3.7810903145819369e-01, -9.6042292212423178e-02, 0.5, 2.1793326075422950e-01])
# Transformed to stage variables u_i = sum_j Gamma_ij k_j (Hairer and Wanner, Sec. IV.7):
# (1/(h gamma) - J) u_i = f(y0 + sum_j A_ij u_j) + sum_j C_ij / h u_j, y1 = y0 + sum_i m_i u_i.
_GAMMA_INV = np.linalg.inv(GAMMA_MATRIX)
ROS_A = ALPHA @ _GAMMA_INV
ROS_C = np.diag(np.diag(_GAMMA_INV)) - _GAMMA_INV
ROS_M = B @ _GAMMA_INV
ROS_E = (B - B_HAT) @ _GAMMA_INV
ORDER_EMBEDDED = 2

# the exponential step's vectors (z1'' and its stages'), each dof long
EXPONENTIAL_VECTORS = 12


@njit(cache=True)
def scratch_size(n):
    """The float64 entries of :func:`step`'s scratch buffer (zeros): the evaluations' workspace
    (:func:`plant.kernel.workspace_size`), then :func:`advance`'s own arrays (six dof x dof
    matrices, two 4 x dof, the joint Jacobian at the start, one of the six joint rates, 14 vectors
    and the exponential step's)."""
    ndof = 3 + 4 * n
    return workspace_size(n) + 6 * ndof * ndof + 14 * ndof + 6 + (14 + EXPONENTIAL_VECTORS) * ndof


@njit(cache=True)
def cache_size(ndof):
    """The float64 entries of the cache :func:`advance` rebuilds from the linear state: the
    exponential step's phi-functions (:func:`plant.exponential.cache_size`), then the frictional
    step's modal basis (:func:`plant.frictional.basis_size`)."""
    return ex.cache_size(ndof) + fr.basis_size(ndof)


# counters: right-hand sides, accepted steps, rejected steps, W factorizations, chart changes,
# exponential steps (of the accepted ones), rebuilds of the exponential step's linear part,
# frictional steps (of the accepted ones, plant.frictional), the frictional step's fast substeps
RHS, ACCEPTED, REJECTED, FACTORIZATIONS, CHART_CHANGES, EXPONENTIAL, LINEAR_BUILDS, FRICTIONAL, FAST = range(9)


@compiled_only
def follow_chart(chain, pivot, branch, second_branch, z, v, tau, ws, a, counters):
    """After an evaluation at (z, z') that left ``ws`` and z'' in ``a``: stop where the chain
    loses mobility, else continue in the chart :func:`plant.chain.next_chart` picks (z, z', a
    and ws re-expressed there if it changes). Returns (status, pivot, branch, second_branch)."""
    status = inspect(chain, ws)
    if status != OK:
        return status, pivot, branch, second_branch
    new = next_chart(pivot, ws.sines)
    if new == pivot:
        return OK, pivot, branch, second_branch
    branch, second_branch = change_chart(new, ws, z, v)
    counters[CHART_CHANGES] += 1
    counters[RHS] += 1
    return acceleration(chain, new, branch, second_branch, z, v, tau, ws, a), new, branch, second_branch


@compiled_only
def has_friction(chain):
    for arm in chain.arms:
        for k in range(3):
            if arm.friction.coulomb[k] != 0.0 or arm.friction.viscous[k] != 0.0:
                return True
    return False


@compiled_only
def friction_damping(chain, damping, jacobian, omega, out):
    """The W matrix's damping: the elastic ``damping`` plus the joint friction's slope at the
    joint rates ``omega`` (joints 1..6) through the joint Jacobian, J^T diag(-d tau_f / d omega) J."""
    out[:, :] = damping
    for joint in range(6):
        coulomb, viscous, velocity = joint_friction_law(chain, joint)
        _, slope = smoothed_friction(coulomb, viscous, velocity, omega[joint])
        if slope != 0.0:
            row = jacobian[joint]
            for r in range(out.shape[0]):
                if row[r] != 0.0:
                    for c in range(out.shape[0]):
                        out[r, c] -= slope * row[r] * row[c]


@compiled_only
def joint_rates_of(ws, out):
    """The joint rates 1..6 of the evaluation in ``ws``."""
    for joint in range(6):
        arm, index = arm_and_index(joint)
        out[joint] = ws.theta_rate[arm, index]


@compiled_only
def stuck_joints(chain, omega):
    """The joints (bit mask, joints 1..6) whose friction slope at the rates ``omega`` exceeds
    :data:`plant.exponential.STUCK_FRACTION` of its Coulomb part's slope at rest."""
    mask = 0
    for joint in range(6):
        coulomb, _, velocity = joint_friction_law(chain, joint)
        if coulomb != 0.0:
            t = math.tanh(omega[joint] / velocity)
            if 1.0 - t * t > ex.STUCK_FRACTION:
                mask += 1 << joint
    return float(mask)


@compiled_only
def solve_w(mass, damping, lower, g, scale, rz, rv, scratch, out_z, out_v):
    """(out_z, out_v) = scale (1/(h gamma) - J)^-1 (r_z, r_v) with the W factor ``lower`` of
    g^2 M + g D + K, g = 1/(h gamma): (g^2 M + g D + K) out_z = scale (M r_v + (g M + D) r_z)
    and out_v = g out_z - scale r_z. scale 1 is a stage's solve; scale g is (I - h gamma J)^-1,
    which filters the error estimate."""
    ndof = rz.shape[0]
    for r in range(ndof):
        acc = 0.0
        for c in range(ndof):
            acc += mass[r, c] * (rv[c] + g * rz[c]) + damping[r, c] * rz[c]
        scratch[r] = scale * acc
    cholesky_solve(lower, scratch, out_z)
    for r in range(ndof):
        out_v[r] = g * out_z[r] - scale * rz[r]


@compiled_only
def exponential_step(chain, chart, z0, v0, a0, mass0, damping0, omega0, stiffness, tau, h, rtol, atol_position,
                     atol_velocity, linear, cache, ws, counters, buffer):
    """One step of :mod:`plant.exponential`'s ETD3RK over the whole interval ``h`` from (z0, z0', z0'' = a0).

    Rebuilds the linear part from (M, D with the friction's slope) at the start where it is
    missing, old, or the friction's stuck joints changed, and its phi-functions where the cache
    does not hold them for h. Returns (accepted, z1, z1', z1'', chart at the end); accepted, ``ws``
    holds the evaluation at the end, in that chart. Refused, the linear part is marked for a
    rebuild and later calls back off (:data:`plant.exponential.BACKOFF_LIMIT`). ``buffer``
    (:data:`EXPONENTIAL_VECTORS` x dof): the stages' vectors; the z1'' returned is its first, a
    borrowed view, while z1 and z1' are new arrays (the caller may return them)."""
    ndof = z0.shape[0]
    z1 = np.empty(ndof)
    v1 = np.empty(ndof)
    a1, _ = take(buffer, 0, ndof, True)
    stuck = stuck_joints(chain, omega0)
    if linear[ex.VALID] != 1.0 or linear[ex.AGE] >= ex.REFRESH_AFTER or linear[ex.STUCK] != stuck:
        mass_l, damping_l = ex.linear_parts(linear, ndof)
        mass_l[:, :] = mass0
        damping_l[:, :] = damping0
        linear[ex.VALID] = 1.0
        linear[ex.AGE] = 0.0
        linear[ex.STUCK] = stuck
        cache[0] = 0.0
        counters[LINEAR_BUILDS] += 1
    accepted = False
    chart_end = chart
    if cache[0] == h or ex.build_cache(stiffness, linear, h, cache):
        accepted, chart_end = _exponential_stages(chain, chart, z0, v0, a0, stiffness, tau, h, rtol, atol_position,
                                                  atol_velocity, linear, cache, ws, counters, z1, v1, a1, buffer)
    if accepted:
        linear[ex.AGE] += 1.0
        linear[ex.BACKOFF] = 1.0
        counters[ACCEPTED] += 1
        counters[EXPONENTIAL] += 1
        if chart_end != chart:
            ex.forget_chart(linear)
    else:
        counters[REJECTED] += 1
        linear[ex.VALID] = 0.0
        backoff = max(1.0, linear[ex.BACKOFF])
        linear[ex.SKIP] = backoff - 1.0
        linear[ex.BACKOFF] = min(2.0 * backoff, float(ex.BACKOFF_LIMIT))
    return accepted, z1, v1, a1, chart_end


@compiled_only
def _exponential_stages(chain, chart, z0, v0, a0, stiffness, tau, h, rtol, atol_position, atol_velocity, linear,
                        cache, ws, counters, z1, v1, a1, buffer):
    """The stages of :func:`exponential_step` (plant.exponential's equations) into z1, v1, a1,
    their vectors in ``buffer`` after a1's."""
    ndof = z0.shape[0]
    _, damping_l = ex.linear_parts(linear, ndof)
    minv, e_half, e_full, p1_half, p1, p2, p_err = ex.cache_parts(cache, ndof)
    o = ndof
    r0, o = take(buffer, o, ndof, True)
    r2, o = take(buffer, o, ndof, True)
    r3, o = take(buffer, o, ndof, True)
    zs, o = take(buffer, o, ndof, True)
    vs, o = take(buffer, o, ndof, True)
    a_s, o = take(buffer, o, ndof, True)
    w3, o = take(buffer, o, ndof, True)
    w_mid, o = take(buffer, o, ndof, True)
    w_err, o = take(buffer, o, ndof, True)
    ez, o = take(buffer, o, ndof, True)
    ev, o = take(buffer, o, ndof, True)
    ex.remainder(minv, stiffness, damping_l, z0, v0, a0, r0)
    ex.propagate(e_half, (p1_half,), (r0,), z0, v0, 0.5 * h, zs, vs)
    status = acceleration(chain, chart[0], chart[1], chart[2], zs, vs, tau, ws, a_s)
    counters[RHS] += 1
    if status != OK:
        return False, chart
    ex.remainder(minv, stiffness, damping_l, zs, vs, a_s, r2)
    for r in range(ndof):
        w3[r] = 2.0 * r2[r] - r0[r]
    ex.propagate(e_full, (p1,), (w3,), z0, v0, h, zs, vs)
    status = acceleration(chain, chart[0], chart[1], chart[2], zs, vs, tau, ws, a_s)
    counters[RHS] += 1
    if status != OK:
        return False, chart
    ex.remainder(minv, stiffness, damping_l, zs, vs, a_s, r3)
    for r in range(ndof):
        w_mid[r] = 2.0 * (r2[r] - r0[r])
        w_err[r] = r0[r] - 2.0 * r2[r] + r3[r]
    ex.propagate(e_full, (p1, p2, p_err), (r0, w_mid, w_err), z0, v0, h, z1, v1)
    for r in range(2 * ndof):
        acc = 0.0
        for c in range(ndof):
            acc += h * p_err[r, c] * w_err[c]
        if r < ndof:
            ez[r] = acc
        else:
            ev[r - ndof] = acc
    err = ex.error_norm(ez, ev, z0, z1, v0, v1, rtol, atol_position, atol_velocity)
    if not err <= 1.0:  # NaN too
        return False, chart
    status = acceleration(chain, chart[0], chart[1], chart[2], z1, v1, tau, ws, a1)
    counters[RHS] += 1
    chart_end = chart
    if status == OK:
        status, p, b, b2 = follow_chart(chain, chart[0], chart[1], chart[2], z1, v1, tau, ws, a1, counters)
        chart_end = (p, b, b2)
    return status == OK, chart_end


@njit(cache=True, nogil=True)  # a plant in a thread (the HIL drive emulator) leaves the interpreter free
def advance(model, pivot, branch, second_branch, z, v, duration, h_start, tau, rtol, atol_position,
            atol_velocity, max_steps, counters, memo, linear, cache, scratch, columns):
    """Integrate over ``duration`` with tau held, from (z, z') in the chart (pivot, branch,
    second_branch); ``model``: the chain model packed by :func:`plant.chain.pack`.

    Returns (z, z', (pivot, branch, second_branch), status, next step size). ``counters``
    (int64, the layout above) accumulates right-hand-side evaluations, accepted, rejected and
    exponential steps, W factorizations, chart changes and rebuilds of the linear part.
    ``memo`` (:func:`plant.kernel.memo_size`): if marked valid, the evaluation at (z, z') to
    start from; on success it holds the evaluation at the result. On failure the
    inputs come back unchanged and the memo is marked invalid. ``linear``
    (:func:`plant.exponential.linear_size`, or empty: W-method only) and ``cache``
    (:func:`cache_size`): the exponential step's linear part, updated in place, and its
    phi-functions and the frictional step's modal basis; the whole interval is first tried as one exponential step,
    then, if that is refused, integrated by ROS34PW2. ``scratch`` (:func:`scratch_size`) and
    ``columns`` hold the workspace (:func:`plant.kernel.borrowed_workspace`) and the integrator's
    own arrays, borrowed (from the caller, which keeps them alive through the call; nothing
    read from them is left from an earlier call): of the arrays a step's vectors and matrices
    need, only the state it returns is allocated (the remainders' and a chart change's few
    temporaries aside).
    """
    chain = borrow_chain(model)
    ndof = z.shape[0]
    size = workspace_size(chain.n)
    ws = borrowed_workspace(scratch[:size], columns, chain.n)
    # the caller's arrays, handed on and sliced all through the call: borrowed, they count nothing
    tau = borrowed(tau)
    counters = borrowed(counters)
    memo = borrowed(memo)
    linear = borrowed(linear)
    cache = borrowed(cache)
    scratch = borrowed(scratch)
    # the integrator's own arrays, carved from the rest of the scratch buffer (scratch_size)
    kf, o = take_matrix(scratch, size, ndof, ndof, True)
    df, o = take_matrix(scratch, o, ndof, ndof, True)
    damping0, o = take_matrix(scratch, o, ndof, ndof, True)
    mass0, o = take_matrix(scratch, o, ndof, ndof, True)
    wmat, o = take_matrix(scratch, o, ndof, ndof, True)
    wlow, o = take_matrix(scratch, o, ndof, ndof, True)
    uz, o = take_matrix(scratch, o, 4, ndof, True)
    uv, o = take_matrix(scratch, o, 4, ndof, True)
    jacobian0, o = take_matrix(scratch, o, 6, ndof, True)
    omega0, o = take(scratch, o, 6, True)
    zs, o = take(scratch, o, ndof, True)
    vs, o = take(scratch, o, ndof, True)
    fv, o = take(scratch, o, ndof, True)
    rz, o = take(scratch, o, ndof, True)
    rv, o = take(scratch, o, ndof, True)
    rhs, o = take(scratch, o, ndof, True)
    ez_filtered, o = take(scratch, o, ndof, True)
    ev_filtered, o = take(scratch, o, ndof, True)
    # the state at the step's start and its candidate end, swapped on acceptance
    z0, o = take(scratch, o, ndof, True)
    v0, o = take(scratch, o, ndof, True)
    a0, o = take(scratch, o, ndof, True)
    z1, o = take(scratch, o, ndof, True)
    v1, o = take(scratch, o, ndof, True)
    a1, o = take(scratch, o, ndof, True)
    stages, o = take(scratch, o, EXPONENTIAL_VECTORS * ndof, True)
    if o != scratch.shape[0]:
        raise ValueError("advance: the scratch buffer does not match scratch_size(n)")
    if linear.shape[0] > 0 and (linear.shape[0] != ex.linear_size(ndof) or cache.shape[0] != cache_size(ndof)):
        raise ValueError("advance: the linear part or its cache does not match linear_size / cache_size(dof)")
    fill_elastic_matrices(chain, kf, df)
    # the friction's slope joins the elastic damping in W (a W-method keeps its order with
    # any Jacobian; with it, the stiff smoothed Coulomb law near rest costs no small steps)
    frictional = has_friction(chain)
    damping0[:, :] = df
    z0[:] = z
    v0[:] = v
    t = 0.0
    h = min(h_start, duration)
    h_min = 1e-12 + 1e-12 * duration
    chart = (pivot, branch, second_branch)
    chart_now = chart
    if memo[0] == 1.0:
        mass_m, force_m, jacobian_m, outputs_m = memo_parts(memo, ndof)
        mass0[:, :] = mass_m
        jacobian0[:, :] = jacobian_m
        omega0[:] = outputs_m[OMEGA:OMEGA + 6]
        if frictional:
            friction_damping(chain, df, jacobian_m, omega0, damping0)
        status = solve_acceleration(mass_m, force_m, jacobian_m, tau, ws.lower, ws.applied, a0)
    else:
        status = acceleration(chain, pivot, branch, second_branch, z0, v0, tau, ws, a0)
        counters[RHS] += 1
        if status == OK:
            status, p, b, b2 = follow_chart(chain, pivot, branch, second_branch, z0, v0, tau, ws, a0, counters)
            chart_now = (p, b, b2)
        mass0[:, :] = ws.mass
        jacobian0[:, :] = ws.jacobian
        if status == OK:
            joint_rates_of(ws, omega0)
            if frictional:
                friction_damping(chain, df, ws.jacobian, omega0, damping0)
    memo[0] = 0.0
    if status != OK:
        return z, v, chart, status, h_start
    if linear.shape[0] > 0 and chart_now != chart:
        ex.forget_chart(linear)  # the chart changed at the start: the linear part was in the one before
    chart_start = chart_now
    if linear.shape[0] > 0:
        # after a frictional step, with a joint still in its band, the exponential step would be
        # refused (and its linear part rebuilt for that): the frictional step is tried first
        stay = frictional and linear[ex.FRICTIONAL_LAST] == 1.0 and stuck_joints(chain, omega0) != 0.0
        linear[ex.FRICTIONAL_LAST] = 0.0
        if linear[ex.SKIP] > 0.0:
            linear[ex.SKIP] -= 1.0
        elif not stay:
            accepted, z_end, v_end, _, chart_end = exponential_step(
                chain, chart_now, z0, v0, a0, mass0, damping0, omega0, kf, tau, duration, rtol, atol_position,
                atol_velocity, linear, cache, ws, counters, stages)
            if accepted:
                remember(chain, ws, z_end, v_end, memo)
                return z_end, v_end, chart_end, OK, h_start
        if frictional and linear[ex.FRICTIONAL_SKIP] > 0.0:
            linear[ex.FRICTIONAL_SKIP] -= 1.0
        elif frictional:
            counts = np.zeros(2, dtype=np.int64)
            frictional_work = np.empty(fr.work_size(ndof))  # only where it is tried: the scratch stays small
            basis = cache[ex.cache_size(ndof):]
            # in the modal basis of a mass matrix taken at most REFRESH_AFTER frictional steps ago;
            # refused in an older one, once more in one taken here
            for attempt in range(2):
                if attempt == 1 or linear[ex.FRICTIONAL_VALID] != 1.0 or linear[ex.FRICTIONAL_AGE] >= fr.REFRESH_AFTER:
                    ex.frictional_reference(linear, ndof)[:, :] = mass0
                    linear[ex.FRICTIONAL_VALID] = 1.0
                    linear[ex.FRICTIONAL_AGE] = 0.0
                    basis[0] = 0.0
                if basis[0] != duration:  # where it fails, the basis stays empty and the step refuses
                    fr.build_basis(ex.frictional_reference(linear, ndof), kf, df, duration, basis)
                accepted, z_end, v_end, a_end, _ = fr.frictional_step(
                    chain, chart_now, z0, v0, a0, mass0, jacobian0, basis, tau, duration, rtol, atol_position,
                    atol_velocity, ws, counts, frictional_work)
                chart_end = chart_now
                if accepted:
                    st, p, b, b2 = follow_chart(chain, chart_now[0], chart_now[1], chart_now[2], z_end, v_end, tau,
                                                ws, a_end, counters)
                    chart_end = (p, b, b2)
                    accepted = st == OK
                if accepted or linear[ex.FRICTIONAL_AGE] == 0.0:
                    break
                counters[REJECTED] += 1
            counters[RHS] += counts[0]
            counters[FAST] += counts[1]
            if accepted:
                counters[ACCEPTED] += 1
                counters[FRICTIONAL] += 1
                linear[ex.FRICTIONAL_BACKOFF] = 1.0
                linear[ex.FRICTIONAL_LAST] = 1.0
                linear[ex.FRICTIONAL_AGE] += 1.0
                if chart_end != chart_start:
                    ex.forget_chart(linear)
                remember(chain, ws, z_end, v_end, memo)
                return z_end, v_end, chart_end, OK, h_start
            counters[REJECTED] += 1
            linear[ex.FRICTIONAL_VALID] = 0.0  # the next try takes its basis where it starts
            backoff = max(1.0, linear[ex.FRICTIONAL_BACKOFF])
            linear[ex.FRICTIONAL_SKIP] = backoff - 1.0
            linear[ex.FRICTIONAL_BACKOFF] = min(2.0 * backoff, float(ex.BACKOFF_LIMIT))
    h_next = h_start
    steps = 0
    while t < duration:
        steps += 1
        if steps > max_steps:
            return z, v, chart, TOO_MANY_STEPS, h_start
        last = False
        h_untruncated = h
        if t + h >= duration * (1.0 - 1e-13):
            h = duration - t
            last = True
        gi = 1.0 / (h * GAMMA)
        for r in range(ndof):
            for c in range(ndof):
                wmat[r, c] = gi * gi * mass0[r, c] + gi * damping0[r, c] + kf[r, c]
        counters[FACTORIZATIONS] += 1
        if not cholesky(wmat, wlow):
            return z, v, chart, NOT_POSITIVE_DEFINITE, h_start
        failed = False
        for s in range(4):
            if s == 0:
                zs[:] = z0
                vs[:] = v0
                fv[:] = a0
            else:
                for r in range(ndof):
                    accz = z0[r]
                    accv = v0[r]
                    for j in range(s):
                        accz += ROS_A[s, j] * uz[j, r]
                        accv += ROS_A[s, j] * uv[j, r]
                    zs[r] = accz
                    vs[r] = accv
                st = acceleration(chain, chart_now[0], chart_now[1], chart_now[2], zs, vs, tau, ws, fv)
                counters[RHS] += 1
                if st != OK:
                    failed = True
                    status = st
                    break
            # r = f + sum_j C_sj / h u_j; then u = (1/(h gamma) - J)^-1 r
            for r in range(ndof):
                accz = vs[r]
                accv = fv[r]
                for j in range(s):
                    accz += (ROS_C[s, j] / h) * uz[j, r]
                    accv += (ROS_C[s, j] / h) * uv[j, r]
                rz[r] = accz
                rv[r] = accv
            solve_w(mass0, damping0, wlow, gi, 1.0, rz, rv, rhs, uz[s], uv[s])
        err = 0.0
        z1[:] = z0
        v1[:] = v0
        if not failed:
            for s in range(4):
                for r in range(ndof):
                    z1[r] += ROS_M[s] * uz[s, r]
                    v1[r] += ROS_M[s] * uv[s, r]
            for r in range(ndof):
                ez = 0.0
                ev = 0.0
                for s in range(4):
                    ez += ROS_E[s] * uz[s, r]
                    ev += ROS_E[s] * uv[s, r]
                rz[r] = ez
                rv[r] = ev
            solve_w(mass0, damping0, wlow, gi, gi, rz, rv, rhs, ez_filtered, ev_filtered)  # (I - h gamma J)^-1 e
            for r in range(ndof):
                sz = atol_position + rtol * max(abs(z0[r]), abs(z1[r]))
                sv = atol_velocity + rtol * max(abs(v0[r]), abs(v1[r]))
                err += (ez_filtered[r] / sz) ** 2 + (ev_filtered[r] / sv) ** 2
            err = math.sqrt(err / (2 * ndof))
            if not math.isfinite(err):
                failed = True
                status = NOT_FINITE
        if failed:
            counters[REJECTED] += 1
            h *= 0.25
            if h < h_min:
                return z, v, chart, status, h_start
            continue
        factor = 0.9 * err ** (-1.0 / (ORDER_EMBEDDED + 1)) if err > 0.0 else 4.0
        factor = min(4.0, max(0.2, factor))
        if err <= 1.0:
            chart_next = chart_now
            st = acceleration(chain, chart_now[0], chart_now[1], chart_now[2], z1, v1, tau, ws, a1)
            counters[RHS] += 1
            if st == OK:
                st, p, b, b2 = follow_chart(chain, chart_now[0], chart_now[1], chart_now[2], z1, v1, tau, ws,
                                            a1, counters)
                chart_next = (p, b, b2)
            if st == MECHANISM_SINGULAR:
                return z, v, chart, st, h_start
            if st != OK:
                counters[REJECTED] += 1
                h *= 0.25
                if h < h_min:
                    return z, v, chart, st, h_start
                continue
            counters[ACCEPTED] += 1
            t = duration if last else t + h
            z0, z1 = z1, z0
            v0, v1 = v1, v0
            a0, a1 = a1, a0
            chart_now = chart_next
            mass0[:, :] = ws.mass
            if frictional:
                joint_rates_of(ws, omega0)
                friction_damping(chain, df, ws.jacobian, omega0, damping0)
            h_new = h * factor
            if last:
                h_next = max(h_new, h_untruncated) if factor >= 1.0 else h_new
            h = h_new
        else:
            counters[REJECTED] += 1
            h *= factor
            if h < h_min:
                return z, v, chart, STEP_UNDERFLOW, h_start
    remember(chain, ws, z0, v0, memo)  # ws holds the evaluation at (z0, v0): the last one
    if linear.shape[0] > 0 and chart_now != chart_start:
        ex.forget_chart(linear)
    return z0.copy(), v0.copy(), chart_now, OK, h_next  # arrays of their own: the scratch dies with the step


# a delayed torque due within this of a sub-interval's end acts from there (the delay is a sum of floats)
DUE_TOLERANCE = 1e-9  # s
NOT_FINITE_TORQUE = -1  # step's status for a torque that is not finite: nothing was integrated
PENDING_FULL = -2  # step_in_place's: its torques in transit need another row, nothing was done
SIGNALS_LEFT = -3  # step_in_place's: stepped, but the signals were not written (no evaluation at the end kept)


@njit(cache=True, nogil=True)
def step(model, pivot, branch, second_branch, z, v, start, dt, h_start, tau, gains, delay, applied, pending, rtol,
         atol_position, atol_velocity, max_steps, counters, memo, linear, cache):
    """The plant's step (:meth:`plant.Plant.step`) in one compiled call: ``tau`` (joints 1..6),
    scaled by the torque-constant ``gains``, given at ``start`` and acting from ``start + delay``;
    until then the torques given before act (``applied`` now, ``pending`` rows of the time each
    will act and its six values). The interval is integrated by :func:`advance` in pieces
    between the times a torque starts acting.

    Returns (status, z, z', (pivot, branch, second_branch), next step size, applied, pending)
    after the step; on failure the inputs as they came (``counters``, ``memo``, ``linear``
    then hold the failed attempt's: the caller passes copies and drops them). Status
    :data:`NOT_FINITE_TORQUE`: ``tau`` is not finite and nothing was integrated."""
    chart = (pivot, branch, second_branch)
    for k in range(6):
        if not math.isfinite(tau[k]):
            return NOT_FINITE_TORQUE, z, v, chart, h_start, applied, pending
    n = int(model[0])
    scratch = np.zeros(scratch_size(n))  # the evaluations' workspace and advance's arrays: advance borrows them
    columns = np.zeros(3 + 4 * n, dtype=np.int64)
    rows = pending.shape[0]
    queue = np.empty((rows + 1, 7))
    queue[:rows] = pending
    queue[rows, 0] = start + delay
    for k in range(6):
        queue[rows, 1 + k] = tau[k] * gains[k]
    acting = applied
    end = start + dt
    due = 0
    t = start
    z1 = z
    v1 = v
    chart_now = chart
    h = h_start
    while True:
        while due <= rows and queue[due, 0] <= t + DUE_TOLERANCE:
            acting = queue[due, 1:]
            due += 1
        change = queue[due, 0] if due <= rows else math.inf
        until = end if change >= end - DUE_TOLERANCE else change
        duration = dt if t == start and until == end else until - t
        z1, v1, chart_now, status, h = advance(model, chart_now[0], chart_now[1], chart_now[2], z1, v1, duration, h,
                                               acting, rtol, atol_position, atol_velocity, max_steps, counters, memo,
                                               linear, cache, scratch, columns)
        if status != OK:
            return status, z, v, chart, h_start, applied, pending
        t = until
        if until == end:
            break
    while due <= rows and queue[due, 0] <= end + DUE_TOLERANCE:
        acting = queue[due, 1:]
        due += 1
    return OK, z1, v1, chart_now, h, acting.copy(), queue[due:].copy()


# the plant's live state (plant.Plant), one float64 vector: the time, the next step size, the
# chart (pivot code, branch, second branch), the torques in transit (rows of ``pending``), then
# z, z' and the torques acting now
TIME, STEP_SIZE, PIVOT, BRANCH, SECOND_BRANCH, PENDING, STATE_HEADER = range(7)
# step_in_place's settings: the torque-constant gains (6), then these
DELAY, RTOL, ATOL_POSITION, ATOL_VELOCITY, SETTINGS = range(6, 11)


@njit(cache=True)
def state_size(ndof):
    return STATE_HEADER + 2 * ndof + 6


@njit(cache=True, nogil=True)
def step_in_place(model, state, pending, tau, dt, settings, max_steps, counters, memo, linear, cache, strain_matrix,
                  signals):
    """:func:`step` on the plant's live state (:data:`STATE_HEADER`'s layout; ``pending`` holds
    its torques in transit in its first ``state[PENDING]`` rows, and room for the one given
    now), updated in place: a call from Python hands over a few arrays instead of every part of
    the state, and gets back only the status. On failure the state, ``pending``, ``counters``
    and ``linear`` are as they came (the memo marked invalid where anything was integrated);
    :data:`PENDING_FULL`: nothing was done, ``pending`` needs another row. Where ``signals`` is not empty, the plant's signal
    vector at the end goes there (:func:`plant.kernel.signal_vector`, ``strain_matrix`` the
    gauges'), from the evaluation kept in the memo: :data:`SIGNALS_LEFT` where there is none."""
    rows = int(state[PENDING])
    if rows >= pending.shape[0]:
        return PENDING_FULL
    ndof = (state.shape[0] - STATE_HEADER - 6) // 2
    z = state[STATE_HEADER:STATE_HEADER + ndof]
    v = state[STATE_HEADER + ndof:STATE_HEADER + 2 * ndof]
    applied = state[STATE_HEADER + 2 * ndof:]
    counters_before = counters.copy()
    linear_before = linear.copy()
    status, z1, v1, chart, h, acting, queue = step(
        model, int(state[PIVOT]), state[BRANCH], state[SECOND_BRANCH], z, v, state[TIME], dt, state[STEP_SIZE], tau,
        settings[:6], settings[DELAY], applied, pending[:rows], settings[RTOL], settings[ATOL_POSITION],
        settings[ATOL_VELOCITY], max_steps, counters, memo, linear, cache)
    if status != OK:
        counters[:] = counters_before
        linear[:] = linear_before
        return status
    z[:] = z1
    v[:] = v1
    applied[:] = acting
    pending[:queue.shape[0]] = queue  # at most one row more than came: the one given now
    state[PENDING] = queue.shape[0]
    state[TIME] += dt
    state[STEP_SIZE] = h
    state[PIVOT] = chart[0]
    state[BRANCH] = chart[1]
    state[SECOND_BRANCH] = chart[2]
    if signals.shape[0] > 0:
        if memo[0] != 1.0:
            return SIGNALS_LEFT
        signal_vector(memo_parts(memo, ndof)[3], z[3:], strain_matrix, signals)
    return OK
