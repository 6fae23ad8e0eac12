"""The integrator's frictional step: a control period where a joint's friction crosses its steep
band near rest, with that friction solved in modes of the chain and the chain evaluated only
at the exponential step's three nodes (compiled).

Where the sensed loop's torque chatter keeps joints sticking and slipping, the smoothed Coulomb
law turns from a 100 N m s/rad damper into a constant torque within a period, and the
exponential step (:mod:`plant.exponential`) refuses: its linear part cannot hold that. Over one
period the chain's configuration barely moves, so the step here splits the dynamics as

    q'' = -Lambda q - d q' + B(t) tau_f(C(t) q') + g,

in the modal coordinates of (M_r, K) (K Phi = M_r Phi Lambda, Phi^T M_r Phi = I, z = Phi q;
d the elastic damping's diagonal in them), M_r the mass matrix at the start of one of the last
frictional periods, with the joint rates w = C(t) q' = J(z(t)) z' and the friction's map
B(t) = Phi^T M_r M(z(t))^-1 J(z(t))^T
interpolated through the nodes where the chain is evaluated: within a period a joint's rate
moves by J's change times the other joints' rates, which the band's width of 1e-3 rad/s cannot
ignore (with J and M frozen at the start, a prototype refused half the periods of the motion).
g is the rest, from the chain's evaluations, interpolated as in ETD3RK (Cox and Matthews 2002):
nodes 0, h/2, h, each stage's solve of the fast system in place of the exponential step's
propagation. Like the exponential step's linear part, the basis need not be the chain's own at
the period's start (what M_r leaves out joins g), so it is kept for :data:`REFRESH_AFTER`
frictional steps (its eigenproblem and mode matrices took a fifth of each frictional step): M_r is in
the plant's state (:func:`plant.exponential.frictional_reference`), the basis in a cache built
from it (:func:`build_basis`); a step refused in an older basis is tried once more in a new one.

The fast system is solved on fixed substeps: each mode's 2 x 2 exponential and phi-functions
exactly (:func:`mode_matrices`), the friction linear in time over a substep and implicit at its
end (a six-joint Newton iteration), order 2 and A-stable for the stiff band. The last solve runs
on :data:`SUBSTEPS` and on half as many; their difference estimates its error (Richardson) and
their extrapolation is the result; where that estimate refuses, the substeps double up to
:data:`MAX_SUBSTEPS`. The step's estimate is that plus ETD3RK's own (its last term, in the modes'
linear part). On the testbed's 22 s replay it takes every period the exponential step refuses,
4 to 7 times more accurately than the W-method did (docs/benchmarks.md).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .arm_terms import smoothed_friction
from .chain import joint_friction_law
from .exponential import error_norm
from .jit import compiled_only
from .kernel import OK, acceleration
from .kinematics import take, take_matrix
from .linalg import cholesky, cholesky_solve, multiply

REFRESH_AFTER = 25  # accepted frictional steps with one modal basis (exponential periods between do not count)
SUBSTEPS = 16  # of the last solve over the period (and SUBSTEPS / 2 for its error estimate)
MAX_SUBSTEPS = 64  # where the fast solve's estimate refuses SUBSTEPS, it doubles them up to this
STAGE_SUBSTEPS = 2  # per period, of the stages' solves (their errors reach the result only through g)
NEWTON_ITERATIONS = 25
# mode matrices per level: E (2 x 2), then delta phi_1, delta^2 phi_2, delta^3 phi_3 times e_2 (q and q')
E00, E01, E10, E11, P1Q, P1V, P2Q, P2V, P3Q, P3V, MODE_ENTRIES = range(11)
# the levels the basis keeps (substeps of h / SUBSTEPS, 2 h / SUBSTEPS, h / STAGE_SUBSTEPS and h)
LEVEL_FINE, LEVEL_HALF, LEVEL_STAGE, LEVEL_PERIOD, BASIS_LEVELS = range(5)
TAYLOR_TOLERANCE = 1e-17


@compiled_only
def _apply(matrix, x, out):
    """out = matrix x (small dense, any shape: the modal maps and coordinate changes)."""
    for r in range(matrix.shape[0]):
        acc = 0.0
        for k in range(matrix.shape[1]):
            acc += matrix[r, k] * x[k]
        out[r] = acc


@compiled_only
def _forward_substitute(lower, b, out):
    """out = lower^-1 b (lower triangular)."""
    for r in range(b.shape[0]):
        s = b[r]
        for k in range(r):
            s -= lower[r, k] * out[k]
        out[r] = s / lower[r, r]


@compiled_only
def modal_basis(mass, lower, stiffness, damping, phi, lam, modal_damping, x, kt, column):
    """The modes of (M, K): Phi with Phi^T M Phi = I and Phi^T K Phi = diag(lam) (``lower`` = chol
    M), and d_i = phi_i^T D phi_i (``x``, ``kt``: n x n scratch, ``column``: n). Returns False where
    the eigenproblem fails."""
    n = mass.shape[0]
    for c in range(n):  # x = L^-1 K
        _forward_substitute(lower, stiffness[:, c], column)
        x[:, c] = column
    for c in range(n):  # kt = L^-1 x^T = L^-1 K L^-T
        _forward_substitute(lower, x[c], column)
        kt[:, c] = column
    for r in range(n):
        for c in range(r):
            mean = 0.5 * (kt[r, c] + kt[c, r])
            kt[r, c] = mean
            kt[c, r] = mean
    values, vectors = np.linalg.eigh(kt)
    for c in range(n):  # phi = L^-T u
        for r in range(n - 1, -1, -1):
            s = vectors[r, c]
            for k in range(r + 1, n):
                s -= lower[k, r] * phi[k, c]
            phi[r, c] = s / lower[r, r]
        lam[c] = max(values[c], 0.0)
        acc = 0.0
        for r in range(n):
            row = 0.0
            for k in range(n):
                row += damping[r, k] * phi[k, c]
            acc += phi[r, c] * row
        modal_damping[c] = acc
        if not math.isfinite(lam[c] + acc):
            return False
    return True


@compiled_only
def mode_matrices(stiffness, damping, delta, out):
    """For q'' + d q' + k q = u(s), u = u_0 + u_1 s + u_2 s^2 / 2: e^{delta S} and delta^j phi_j(delta S)
    e_2 (j = 1..3), S = [[0, 1], [-k, -d]], into ``out`` (:data:`MODE_ENTRIES`), so that over delta
    (q, q') -> E (q, q') + P1 u_0 + P2 u_1 + P3 u_2. phi_3's Taylor series in the balanced
    coordinates (sqrt(k) q, q'), where both off-diagonal entries are the mode's frequency; the
    others from phi_j = X phi_{j+1} + I / j!."""
    scale = math.sqrt(stiffness) if stiffness > 1.0 else 1.0
    x00 = 0.0
    x01 = delta * scale
    x10 = -delta * stiffness / scale
    x11 = -delta * damping
    norm = max(abs(x01), abs(x10) + abs(x11))
    degree = 0
    c = 1.0 / 6.0  # 1 / (degree + 3)!
    term = norm / 24.0  # the first neglected term's bound, norm^(degree + 1) / (degree + 4)!
    while term >= TAYLOR_TOLERANCE and degree < 60:
        degree += 1
        c /= degree + 3.0
        term *= norm / (degree + 4.0)
    a00, a01, a10, a11 = c, 0.0, 0.0, c
    for j in range(degree - 1, -1, -1):
        c *= j + 4.0  # 1 / (j + 3)!
        b00 = x00 * a00 + x01 * a10 + c
        b01 = x00 * a01 + x01 * a11
        b10 = x10 * a00 + x11 * a10
        b11 = x10 * a01 + x11 * a11 + c
        a00, a01, a10, a11 = b00, b01, b10, b11
    p3q, p3v = a01, a11  # phi_3 e_2
    p2q = x00 * a01 + x01 * a11
    p2v = x10 * a01 + x11 * a11 + 0.5
    p1q = x00 * p2q + x01 * p2v
    p1v = x10 * p2q + x11 * p2v + 1.0
    # phi_1 in full for e^X = X phi_1 + I: phi_1 = X phi_2 + I, phi_2 = X phi_3 + I / 2
    f200 = x00 * a00 + x01 * a10 + 0.5
    f210 = x10 * a00 + x11 * a10
    f100 = x00 * f200 + x01 * f210 + 1.0
    f110 = x10 * f200 + x11 * f210
    e00 = x00 * f100 + x01 * f110 + 1.0
    e10 = x10 * f100 + x11 * f110
    e01 = x00 * p1q + x01 * p1v
    e11 = x10 * p1q + x11 * p1v + 1.0
    # back from the balanced coordinates: q = (scaled q) / scale
    out[E00] = e00
    out[E01] = e01 / scale
    out[E10] = e10 * scale
    out[E11] = e11
    out[P1Q] = delta * p1q / scale
    out[P1V] = delta * p1v
    out[P2Q] = delta * delta * p2q / scale
    out[P2V] = delta * delta * p2v
    out[P3Q] = delta ** 3 * p3q / scale
    out[P3V] = delta ** 3 * p3v


@compiled_only
def _lagrange(times, count, t, weights):
    for i in range(count):
        w = 1.0
        for j in range(count):
            if j != i:
                w *= (t - times[j]) / (times[i] - times[j])
        weights[i] = w


@compiled_only
def _maps_at(times, count, node_c, node_b, t, weights, c_out, b_out):
    """C(t) and B(t) through the nodes (Lagrange: constant, linear or quadratic)."""
    _lagrange(times, count, t, weights)
    n = c_out.shape[1]
    for j in range(6):
        for k in range(n):
            acc_c = 0.0
            acc_b = 0.0
            for i in range(count):
                acc_c += weights[i] * node_c[i, j, k]
                acc_b += weights[i] * node_b[i, k, j]
            c_out[j, k] = acc_c
            b_out[k, j] = acc_b


@compiled_only
def friction_law(chain, law):
    """The six joints' friction parameters (joints 1..6) into ``law`` (3 x 6): rows Coulomb,
    viscous, smoothing rate; read once for the fast solve's many friction evaluations."""
    for joint in range(6):
        law[0, joint], law[1, joint], law[2, joint] = joint_friction_law(chain, joint)


@compiled_only
def joint_friction(law, w, torque, slope):
    """The six joints' friction torques and slopes at joint rates ``w`` (joints 1..6), the law's
    parameters in ``law`` (:func:`friction_law`)."""
    for joint in range(6):
        torque[joint], slope[joint] = smoothed_friction(law[0, joint], law[1, joint], law[2, joint], w[joint])


@compiled_only
def fast_rate(law, lam, modal_damping, c_map, b_map, q, qd, out, w, torque, slope):
    """The fast system's q'' at (q, q') with the maps C, B: -lam q - d q' + B tau_f(C q')."""
    n = q.shape[0]
    _apply(c_map, qd, w)
    joint_friction(law, w, torque, slope)
    for k in range(n):
        acc = -lam[k] * q[k] - modal_damping[k] * qd[k]
        for j in range(6):
            acc += b_map[k, j] * torque[j]
        out[k] = acc


@compiled_only
def _solve_small(a, b, x):
    """x = a^-1 b (Gaussian elimination with partial pivoting, ``a`` overwritten); False if singular."""
    n = b.shape[0]
    for r in range(n):
        x[r] = b[r]
    for k in range(n):
        p = k
        for r in range(k + 1, n):
            if abs(a[r, k]) > abs(a[p, k]):
                p = r
        if a[p, k] == 0.0:
            return False
        if p != k:
            for c in range(n):
                a[k, c], a[p, c] = a[p, c], a[k, c]
            x[k], x[p] = x[p], x[k]
        for r in range(k + 1, n):
            f = a[r, k] / a[k, k]
            if f != 0.0:
                for c in range(k, n):
                    a[r, c] -= f * a[k, c]
                x[r] -= f * x[k]
    for r in range(n - 1, -1, -1):
        s = x[r]
        for c in range(r + 1, n):
            s -= a[r, c] * x[c]
        x[r] = s / a[r, r]
    return True


@compiled_only
def _residual(w, known, s6, torque, out):
    """out = w - known - S6 tau (the substep's implicit equation); returns its squared norm."""
    size = 0.0
    for j in range(6):
        acc = w[j] - known[j]
        for i in range(6):
            acc -= s6[j, i] * torque[i]
        out[j] = acc
        size += acc * acc
    return size


@njit(cache=True)
def fast_work_size(n):
    """:func:`fast_solve`'s work buffer (float64 entries) for n coordinates."""
    return 123 + 16 * n


@njit(cache=True)
def work_size(n):
    """:func:`frictional_step`'s work buffer (float64 entries) for n coordinates."""
    return n * n + (64 + MODE_ENTRIES) * n + 3 + 36 + fast_work_size(n)


@njit(cache=True)
def basis_size(n):
    """The modal basis's cache (float64 entries; :func:`build_basis`): the period it is for (0:
    empty), Phi, Phi^T M_r, the modes' stiffnesses and dampings, their mode matrices at the
    :data:`BASIS_LEVELS` levels."""
    return 1 + 2 * n * n + 2 * n + BASIS_LEVELS * n * MODE_ENTRIES


@njit(cache=True)
def basis_parts(basis, n):
    """Views of the basis cache: (Phi, Phi^T M_r, lambda, d, mode matrices (levels x n x entries))."""
    o = 1
    phi = basis[o:o + n * n].reshape(n, n)
    o += n * n
    phi_t_mass = basis[o:o + n * n].reshape(n, n)
    o += n * n
    lam = basis[o:o + n]
    o += n
    modal_damping = basis[o:o + n]
    o += n
    modes = basis[o:o + BASIS_LEVELS * n * MODE_ENTRIES].reshape(BASIS_LEVELS, n, MODE_ENTRIES)
    return phi, phi_t_mass, lam, modal_damping, modes


@njit(cache=True)
def build_basis(reference, stiffness, damping, h, basis):
    """The modal basis of (M_r, K) for periods ``h`` into ``basis`` (:func:`basis_size`), M_r =
    ``reference`` (the mass matrix where it was taken), with the modes' matrices at each level.
    Returns False where M_r is not positive definite or the eigenproblem fails (``basis`` then
    marked empty)."""
    n = reference.shape[0]
    basis[0] = 0.0
    phi, phi_t_mass, lam, modal_damping, modes = basis_parts(basis, n)
    lower = np.empty((n, n))
    if not cholesky(reference, lower):
        return False
    if not modal_basis(reference, lower, stiffness, damping, phi, lam, modal_damping, np.empty((n, n)),
                       np.empty((n, n)), np.empty(n)):
        return False
    multiply(phi.T, reference, phi_t_mass)
    for k in range(n):
        mode_matrices(lam[k], modal_damping[k], h / SUBSTEPS, modes[LEVEL_FINE, k])
        mode_matrices(lam[k], modal_damping[k], 2.0 * h / SUBSTEPS, modes[LEVEL_HALF, k])
        mode_matrices(lam[k], modal_damping[k], h / STAGE_SUBSTEPS, modes[LEVEL_STAGE, k])
        mode_matrices(lam[k], modal_damping[k], h, modes[LEVEL_PERIOD, k])
    basis[0] = h
    return True


@compiled_only
def fast_solve(law, modes, substeps, duration, period, forcing, times, count, node_c, node_b, q, qd,
               newton_tolerance, counts, work):
    """The fast system from (q, q') over ``duration`` on ``substeps`` substeps (``modes``: their
    :func:`mode_matrices`, ndof x :data:`MODE_ENTRIES`), forced by the polynomial forcing[0] +
    forcing[1] s + forcing[2] s^2, s = t / ``period``; in place. Over each substep the friction
    forcing B tau_f is linear in time, its end value implicit (Newton on the six joint rates).
    Returns False where the iteration fails; counts[1] counts the substeps. ``work``:
    :func:`fast_work_size` entries."""
    n = q.shape[0]
    delta = duration / substeps
    weights, o = take(work, 0, 3, True)
    c_map, o = take_matrix(work, o, 6, n, True)
    b_map, o = take_matrix(work, o, n, 6, True)
    scaled_p2, o = take(work, o, n, True)
    base_q, o = take(work, o, n, True)
    base_v, o = take(work, o, n, True)
    f_now, o = take(work, o, n, True)
    known, o = take(work, o, 6, True)
    w, o = take(work, o, 6, True)
    torque, o = take(work, o, 6, True)
    slope, o = take(work, o, 6, True)
    residual, o = take(work, o, 6, True)
    trial, o = take(work, o, 6, True)
    step, o = take(work, o, 6, True)
    s6, o = take_matrix(work, o, 6, 6, True)
    jm, o = take_matrix(work, o, 6, 6, True)
    earlier, o = take(work, o, 6, True)
    for k in range(n):
        scaled_p2[k] = modes[k, P2V] / delta
    smoothing = 1.0
    for j in range(6):
        if law[0, j] != 0.0:
            smoothing = min(smoothing, law[2, j])
    _maps_at(times, count, node_c, node_b, 0.0, weights, c_map, b_map)
    _apply(c_map, qd, w)
    joint_friction(law, w, torque, slope)
    earlier[:] = torque
    _apply(b_map, torque, f_now)
    t = 0.0
    for _ in range(substeps):
        # the forcing's Taylor coefficients at the substep's start
        s = t / period
        for k in range(n):
            u0 = forcing[0, k] + s * (forcing[1, k] + s * forcing[2, k]) + f_now[k]
            u1 = (forcing[1, k] + 2.0 * s * forcing[2, k]) / period - f_now[k] / delta
            u2 = 2.0 * forcing[2, k] / (period * period)
            m = modes[k]
            base_q[k] = m[E00] * q[k] + m[E01] * qd[k] + m[P1Q] * u0 + m[P2Q] * u1 + m[P3Q] * u2
            base_v[k] = m[E10] * q[k] + m[E11] * qd[k] + m[P1V] * u0 + m[P2V] * u1 + m[P3V] * u2
        t_end = t + delta
        _maps_at(times, count, node_c, node_b, t_end, weights, c_map, b_map)
        _apply(c_map, base_v, known)
        for j in range(6):
            for i in range(6):
                acc = 0.0
                for k in range(n):
                    acc += c_map[j, k] * scaled_p2[k] * b_map[k, i]
                s6[j, i] = acc
        # w = known + S6 tau_f(w): Newton from the rates the friction extrapolated from the last two
        # substeps gives (``torque`` holds the last one's, ``earlier`` the one's before), backtracking
        for j in range(6):
            acc = known[j]
            for i in range(6):
                acc += s6[j, i] * (2.0 * torque[i] - earlier[i])
            w[j] = acc
        for j in range(6):
            earlier[j] = torque[j]
        joint_friction(law, w, torque, slope)
        size = _residual(w, known, s6, torque, residual)
        converged = False
        for _ in range(NEWTON_ITERATIONS):
            for j in range(6):
                for i in range(6):
                    jm[j, i] = (1.0 if i == j else 0.0) - s6[j, i] * slope[i]
                residual[j] = -residual[j]
            if not _solve_small(jm, residual, step):
                return False
            largest = 0.0
            for j in range(6):
                largest = max(largest, abs(step[j]))
            fraction = 1.0
            for _ in range(8):
                for j in range(6):
                    trial[j] = w[j] + fraction * step[j]
                joint_friction(law, trial, torque, slope)
                trial_size = _residual(trial, known, s6, torque, residual)
                if trial_size <= size or fraction < 0.01:
                    break
                fraction *= 0.5
            for j in range(6):
                w[j] = trial[j]
            size = trial_size
            # converged where the step was below the tolerance, or a full step's quadratic
            # remainder (about step^2 / the smoothing rate) is
            if largest <= newton_tolerance or (fraction == 1.0 and largest * largest <= newton_tolerance * smoothing):
                converged = True
                break
        if not converged:
            return False
        _apply(b_map, torque, f_now)
        for k in range(n):
            q[k] = base_q[k] + modes[k, P2Q] * f_now[k] / delta
            qd[k] = base_v[k] + modes[k, P2V] * f_now[k] / delta
        t = t_end
        counts[1] += 1
    return True


@compiled_only
def _node_maps(jacobian, lower, phi, phi_t_mass, c_out, b_out, solved):
    """C = J Phi and B = Phi^T M_r M^-1 J^T at a node (``jacobian``: J there, ``lower``: chol M
    there; ``solved``: 6 x n scratch, the rows of (M^-1 J^T)^T). Along rows: every inner loop
    runs over contiguous memory."""
    n = phi.shape[0]
    multiply(jacobian, phi, c_out)
    for j in range(6):
        cholesky_solve(lower, jacobian[j], solved[j])
    for k in range(n):
        mass_row = phi_t_mass[k]
        for j in range(6):
            other = solved[j]
            acc = 0.0
            for r in range(n):
                acc += mass_row[r] * other[r]
            b_out[k, j] = acc


@compiled_only
def frictional_step(chain, chart, z0, v0, a0, mass0, jacobian0, basis, tau, h, rtol, atol_position, atol_velocity,
                    ws, counts, work):
    """One period ``h`` from (z0, z0', z0'' = a0) by the module's method, in the modal basis
    ``basis`` of a reference mass matrix M_r (:func:`build_basis`, for periods h; any M_r near the
    chain's serves: what differs joins g); M_0 = ``mass0`` and J_0 = ``jacobian0`` at the start.
    Returns (accepted, z1, z1', z1'', error estimate), refused where ``basis`` is not for h;
    accepted, ``ws`` holds the evaluation at (z1, z1') in ``chart`` (the caller follows the chart). ``counts`` (int64, 2) counts the
    chain's evaluations and the fast system's substeps; ``work``: :func:`work_size` entries,
    borrowed (z1'' is a view of it, z1 and z1' are arrays of their own)."""
    n = z0.shape[0]
    z1 = np.empty(n)
    v1 = np.empty(n)
    lower0, o = take_matrix(work, 0, n, n, True)
    finer, o = take(work, o, n * MODE_ENTRIES, True)
    modes_finer = finer.reshape(n, MODE_ENTRIES)
    nodes_flat, o = take(work, o, 36 * n, True)
    node_c = nodes_flat[:18 * n].reshape(3, 6, n)
    node_b = nodes_flat[18 * n:].reshape(3, n, 6)
    g, o = take_matrix(work, o, 3, n, True)  # g at the nodes, in the modes
    forcing, o = take_matrix(work, o, 3, n, True)
    solved, o = take_matrix(work, o, 6, n, True)
    vectors, o = take_matrix(work, o, 16, n, True)
    q_start, qd_start, rate, accel, q, qd = vectors[0], vectors[1], vectors[2], vectors[3], vectors[4], vectors[5]
    zs, vs, a_s, a1, q_fine, qd_fine = vectors[6], vectors[7], vectors[8], vectors[9], vectors[10], vectors[11]
    eq, ev, ez, evz = vectors[12], vectors[13], vectors[14], vectors[15]
    times, o = take(work, o, 3, True)
    joint, o = take_matrix(work, o, 3, 6, True)
    w, torque, slope = joint[0], joint[1], joint[2]
    law, o = take_matrix(work, o, 3, 6, True)
    fast_work, o = take(work, o, fast_work_size(n), True)
    if o != work.shape[0]:
        raise ValueError("frictional_step: the work buffer does not match work_size(n)")
    if basis[0] != h or not cholesky(mass0, lower0):
        return False, z1, v1, a1, math.inf
    phi, phi_t_mass, lam, modal_damping, modes = basis_parts(basis, n)
    times[0] = 0.0
    times[1] = 0.5 * h
    times[2] = h
    _node_maps(jacobian0, lower0, phi, phi_t_mass, node_c[0], node_b[0], solved)
    _apply(phi_t_mass, z0, q_start)
    _apply(phi_t_mass, v0, qd_start)
    forcing[:, :] = 0.0
    newton_tolerance = 1e-3 * atol_velocity
    friction_law(chain, law)
    fast_rate(law, lam, modal_damping, node_c[0], node_b[0], q_start, qd_start, rate, w, torque, slope)
    _apply(phi_t_mass, a0, accel)
    for k in range(n):
        g[0, k] = accel[k] - rate[k]
    # the stages: U_2 over h/2 with g_0, U_3 over h with 2 g_2 - g_0 (the maps through the nodes so far)
    for stage in range(1, 3):
        for k in range(n):
            forcing[0, k] = g[0, k] if stage == 1 else 2.0 * g[1, k] - g[0, k]
        q[:] = q_start
        qd[:] = qd_start
        duration = times[stage]
        if not fast_solve(law, modes[LEVEL_STAGE], STAGE_SUBSTEPS * stage // 2, duration, h, forcing, times,
                          stage, node_c, node_b, q, qd, newton_tolerance, counts, fast_work):
            return False, z1, v1, a1, math.inf
        _apply(phi, q, zs)
        _apply(phi, qd, vs)
        status = acceleration(chain, chart[0], chart[1], chart[2], zs, vs, tau, ws, a_s)
        counts[0] += 1
        if status != OK:
            return False, z1, v1, a1, math.inf
        _node_maps(ws.jacobian, ws.lower, phi, phi_t_mass, node_c[stage], node_b[stage], solved)
        fast_rate(law, lam, modal_damping, node_c[stage], node_b[stage], q, qd, rate, w, torque, slope)
        _apply(phi_t_mass, a_s, accel)
        for k in range(n):
            g[stage, k] = accel[k] - rate[k]
    # the result: g through its three values, on SUBSTEPS and on half as many (Richardson)
    for k in range(n):
        forcing[0, k] = g[0, k]
        forcing[1, k] = 4.0 * g[1, k] - 3.0 * g[0, k] - g[2, k]
        forcing[2, k] = 2.0 * (g[0, k] - 2.0 * g[1, k] + g[2, k])
    for k in range(n):  # ETD3RK's last term, h (4 phi_3 - phi_2)(g_0 - 2 g_2 + g_3), in the modes' linear part
        m = modes[LEVEL_PERIOD, k]
        wk = g[0, k] - 2.0 * g[1, k] + g[2, k]
        eq[k] = (4.0 * m[P3Q] / (h * h) - m[P2Q] / h) * wk
        ev[k] = (4.0 * m[P3V] / (h * h) - m[P2V] / h) * wk
    q_fine[:] = q_start
    qd_fine[:] = qd_start
    if not fast_solve(law, modes[LEVEL_FINE], SUBSTEPS, h, h, forcing, times, 3, node_c, node_b, q_fine,
                      qd_fine, newton_tolerance, counts, fast_work):
        return False, z1, v1, a1, math.inf
    q[:] = q_start
    qd[:] = qd_start
    if not fast_solve(law, modes[LEVEL_HALF], SUBSTEPS // 2, h, h, forcing, times, 3, node_c, node_b, q, qd,
                      newton_tolerance, counts, fast_work):
        return False, z1, v1, a1, math.inf
    substeps = SUBSTEPS
    dq, dqd, result_q, result_qd = rate, accel, zs, vs  # free by now
    while True:
        for k in range(n):  # Richardson: the finer solution's error and its extrapolation
            dq[k] = (q_fine[k] - q[k]) / 3.0
            dqd[k] = (qd_fine[k] - qd[k]) / 3.0
            result_q[k] = q_fine[k] + dq[k]
            result_qd[k] = qd_fine[k] + dqd[k]
        _apply(phi, result_q, z1)
        _apply(phi, result_qd, v1)
        _apply(phi, dq, ez)
        _apply(phi, dqd, evz)
        err_inner = error_norm(ez, evz, z0, z1, v0, v1, rtol, atol_position, atol_velocity)
        _apply(phi, eq, ez)
        _apply(phi, ev, evz)
        err_outer = error_norm(ez, evz, z0, z1, v0, v1, rtol, atol_position, atol_velocity)
        err = err_inner + err_outer
        if err <= 1.0 or not err_outer <= 1.0 or substeps >= MAX_SUBSTEPS:
            break
        # the fast solve's own error too large: twice the substeps, the finer solution the coarser one
        substeps *= 2
        for k in range(n):
            mode_matrices(lam[k], modal_damping[k], h / substeps, modes_finer[k])
        q[:] = q_fine
        qd[:] = qd_fine
        q_fine[:] = q_start
        qd_fine[:] = qd_start
        if not fast_solve(law, modes_finer, substeps, h, h, forcing, times, 3, node_c, node_b, q_fine,
                          qd_fine, newton_tolerance, counts, fast_work):
            return False, z1, v1, a1, math.inf
    if not err <= 1.0:  # NaN too
        return False, z1, v1, a1, err
    status = acceleration(chain, chart[0], chart[1], chart[2], z1, v1, tau, ws, a1)
    counts[0] += 1
    return status == OK, z1, v1, a1, err
