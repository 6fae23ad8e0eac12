"""The integrator's exponential step: the stiff linear part of the dynamics solved exactly over
a whole held-torque interval (compiled).

With y = (z, z') the equations of motion M(z) z'' = f(z, z', tau) are split as

    y' = A y + g(y),   A = [[0, I], [-M_0^-1 K, -M_0^-1 D_0]],   g(y) = (0, z'' + M_0^-1 (K z + D_0 z')),

where M_0 is the mass matrix of a reference state, K the elastic stiffness and D_0 the elastic
damping plus the joint friction's slope there: the same stiff linear part the Rosenbrock-W
method puts in its W matrix. The beams' fast modes live in A and are propagated by e^{hA}
exactly; g is what is left, the smooth rigid-body motion and the slow coupling, and only it is
approximated. That is why one step of h = 2 ms (the control period) meets the integrator's
tolerances where ROS34PW2 needs several: the sensed loop's torques jump by tenths of a newton
metre every period, each jump rings the beams, and the W-method has to resolve every ring.

The method is Cox and Matthews' ETD3RK (J. Comput. Phys. 176, 2002, eq. 26-28), an explicit
exponential Runge-Kutta method of order 3, nodes 0, 1/2, 1, with phi_k the exponential's
divided differences (phi_0 = e^x, phi_k(x) = (phi_{k-1}(x) - 1/(k-1)!) / x):

    U_2 = e^{hA/2} y_0 + (h/2) phi_1(hA/2) g_0
    U_3 = e^{hA} y_0 + h phi_1(hA) (2 g_2 - g_0)
    y_1 = e^{hA} y_0 + h [phi_1 g_0 + 2 phi_2 (g_2 - g_0) + (4 phi_3 - phi_2)(g_0 - 2 g_2 + g_3)],

g_i = g(U_i). Without the last term y_1 is the exponential midpoint rule (order 2, g
interpolated linearly through nodes 0 and 1/2), so the last term is the embedded error
estimate, measured in the integrator's norm. Any A gives a convergent method (the order
conditions of exponential Runge-Kutta methods hold for any splitting); A only has to hold the
stiffness, so it is kept for many steps (:data:`REFRESH_AFTER`) and rebuilt when it may have
gone stale: a joint's friction entering or leaving its steep band near rest, a chart change, a
failed step. Its phi-functions (dense 2 dof x 2 dof matrices) come from scaling and squaring of
their Taylor series (Skaflestad and Wright, Appl. Numer. Math. 59, 2009, eq. 2.4 for the
doubling). A step whose estimate exceeds the tolerance is not taken: the interval is then
integrated by the error-controlled ROS34PW2 (:mod:`plant.integrator`), as is every interval
after repeated failures (tight tolerances), with exponential attempts backing off.

The linear part's reference (M_0, D_0 and the policy's counters, and the frictional step's
reference mass matrix) is part of the plant's state (:data:`LINEAR_HEADER`, :func:`linear_size`),
so a restored state repeats bit for bit; the phi-functions (and the frictional step's modal basis)
are recomputed from it when needed (:func:`cache_size`, :func:`plant.integrator.cache_size`).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .jit import compiled_only
from .linalg import cholesky, cholesky_solve, multiply

# the linear part's serialized state: a valid flag, exponential steps since it was built, calls
# to leave to the W-method, the next back-off, the friction's stuck joints (a bit mask), the
# frictional step's (plant.frictional) calls to leave, its next back-off, whether it took the
# last interval, and its modal basis's valid flag and age (frictional steps since it was taken);
# then M_0 and D_0 and the frictional step's reference mass matrix (dof x dof each)
(VALID, AGE, SKIP, BACKOFF, STUCK, FRICTIONAL_SKIP, FRICTIONAL_BACKOFF, FRICTIONAL_LAST, FRICTIONAL_VALID,
 FRICTIONAL_AGE, LINEAR_HEADER) = range(11)
REFRESH_AFTER = 25  # exponential steps with one A (50 ms at the control period)
BACKOFF_LIMIT = 64  # calls
# a joint counts as stuck where its friction's slope exceeds this fraction of the slope at rest
STUCK_FRACTION = 0.01
# phi_3's series to degree 17 at a norm of at most 1 after scaling: its first neglected term is below
# 1/21! = 2e-20 (at 1/4 and degree 10 it was 2e-18, with two doublings more)
TAYLOR_DEGREE = 17
SCALED_NORM = 1.0


@njit(cache=True)
def linear_size(ndof):
    return LINEAR_HEADER + 3 * ndof * ndof


def legacy_linear_size(ndof: int) -> int:
    """The linear part's size in states saved before it held the frictional step's reference
    (2026-12-25): the header up to FRICTIONAL_LAST, M_0 and D_0."""
    return FRICTIONAL_VALID + 2 * ndof * ndof


def current_linear(linear: np.ndarray, ndof: int) -> np.ndarray:
    """``linear`` in the current layout: one of :func:`legacy_linear_size` gets the frictional
    step's fields with its basis marked for a rebuild (the next frictional step takes one), the
    rest as saved; any other size comes back as it is."""
    if linear.size != legacy_linear_size(ndof):
        return linear
    current = np.zeros(linear_size(ndof))
    current[:FRICTIONAL_VALID] = linear[:FRICTIONAL_VALID]
    current[LINEAR_HEADER:LINEAR_HEADER + 2 * ndof * ndof] = linear[FRICTIONAL_VALID:]
    return current


@njit(cache=True)
def cache_size(ndof):
    """The phi-functions' cache: its step (0: empty), M_0^-1, e^{hA/2}, e^{hA} (2 dof square),
    then the right halves (2 dof x dof) of phi_1(hA/2), phi_1(hA), phi_2(hA), 4 phi_3(hA) - phi_2(hA)."""
    n2 = 2 * ndof
    return 1 + ndof * ndof + 2 * n2 * n2 + 4 * n2 * ndof


@njit(cache=True)
def linear_parts(linear, ndof):
    """Views of the linear state: (M_0, D_0)."""
    o = LINEAR_HEADER
    mass = linear[o:o + ndof * ndof].reshape(ndof, ndof)
    damping = linear[o + ndof * ndof:o + 2 * ndof * ndof].reshape(ndof, ndof)
    return mass, damping


@njit(cache=True)
def frictional_reference(linear, ndof):
    """A view of the frictional step's reference mass matrix in the linear state (its modal
    basis is built from it: :func:`plant.frictional.build_basis`)."""
    o = LINEAR_HEADER + 2 * ndof * ndof
    return linear[o:o + ndof * ndof].reshape(ndof, ndof)


@njit(cache=True)
def forget_chart(linear):
    """After a chart change: the linear part's and the frictional basis's matrices were in the
    chart before, both are rebuilt."""
    linear[VALID] = 0.0
    linear[FRICTIONAL_VALID] = 0.0


@njit(cache=True)
def cache_parts(cache, ndof):
    """Views of the cache: (M_0^-1, e^{hA/2}, e^{hA}, phi_1(hA/2), phi_1, phi_2, 4 phi_3 - phi_2)."""
    n2 = 2 * ndof
    o = 1
    minv = cache[o:o + ndof * ndof].reshape(ndof, ndof)
    o += ndof * ndof
    half = cache[o:o + n2 * n2].reshape(n2, n2)
    o += n2 * n2
    full = cache[o:o + n2 * n2].reshape(n2, n2)
    o += n2 * n2
    blocks = []
    for _ in range(4):
        blocks.append(cache[o:o + n2 * ndof].reshape(n2, ndof))
        o += n2 * ndof
    return minv, half, full, blocks[0], blocks[1], blocks[2], blocks[3]


@compiled_only
def _inverse_spd(a):
    """a^-1 for a symmetric positive definite ``a`` (Cholesky, a column at a time); None-free:
    NaN where it is not."""
    n = a.shape[0]
    lower = np.empty((n, n))
    inverse = np.empty((n, n))
    if not cholesky(a, lower):
        inverse[:, :] = np.nan
        return inverse
    unit = np.zeros(n)
    column = np.empty(n)
    for c in range(n):
        unit[c] = 1.0
        cholesky_solve(lower, unit, column)
        unit[c] = 0.0
        inverse[:, c] = column
    return inverse


@compiled_only
def _product(a, b):
    """a b, a new matrix."""
    out = np.empty((a.shape[0], b.shape[1]))
    multiply(a, b, out)
    return out


@njit(cache=True)
def phi_functions(x, first=0):
    """(phi_0, phi_1, phi_2, phi_3) of x and of x / 2 (square matrices), of phi_1..phi_3 only
    the columns from ``first`` on (the others 0: the step uses the right halves alone).

    phi_3's Taylor series at y = x / 2^m (norm at most SCALED_NORM, m >= 1) by Paterson and
    Stockmeyer's scheme (Higham, Functions of Matrices, 2008, Sec. 4.4.3: powers up to y^3, then
    Horner in y^3, 7 products for degree 17 against Horner's 17), phi_2, phi_1, phi_0 from
    phi_k = y phi_{k+1} + I / k!, then m doublings phi_k(2y) = 2^-k (phi_0(y) phi_k(y) +
    sum_{j=1..k} phi_j(y) / (k - j)!), which act column by column on phi_1..phi_3. In place in
    a few matrices: a rebuild of the linear part allocates nothing per product."""
    n = x.shape[0]
    norm = 0.0
    for c in range(n):
        s = 0.0
        for r in range(n):
            s += abs(x[r, c])
        norm = max(norm, s)
    m = 1
    while norm / 2.0 ** m > SCALED_NORM:
        m += 1
    y = x / 2.0 ** m
    y2 = np.empty((n, n))
    y3 = np.empty((n, n))
    p0 = np.empty((n, n))
    p1 = np.empty((n, n))
    p2 = np.empty((n, n))
    p3 = np.empty((n, n))
    q0 = np.empty((n, n))
    q1 = np.empty((n, n))
    q2 = np.empty((n, n))
    q3 = np.empty((n, n))
    product = np.empty((n, n))
    multiply(y, y, y2)
    multiply(y2, y, y3)
    chunks = (TAYLOR_DEGREE + 3) // 3  # phi_3 = sum_i (y^3)^i (c_3i I + c_3i+1 y + c_3i+2 y^2), c_j = 1/(j+3)!
    for i in range(chunks - 1, -1, -1):
        if i == chunks - 1:
            p3[:, :] = 0.0
        else:
            multiply(p3, y3, product)
            p3[:, :] = product
        for power in range(3):
            j = 3 * i + power
            if j <= TAYLOR_DEGREE:
                coefficient = 1.0 / math.gamma(j + 4.0)
                if power == 0:
                    _add_to_diagonal(p3, coefficient)
                else:
                    term = y if power == 1 else y2
                    for r in range(n):
                        for c in range(n):
                            p3[r, c] += coefficient * term[r, c]
    multiply(y, p3, p2)
    _add_to_diagonal(p2, 0.5)
    multiply(y, p2, p1)
    _add_to_diagonal(p1, 1.0)
    multiply(y, p1, p0)
    _add_to_diagonal(p0, 1.0)
    for p in (p1, p2, p3, q1, q2, q3):
        p[:, :first] = 0.0
    half = (p0, p1, p2, p3)
    for level in range(m):
        if level == m - 1:
            half = (p0.copy(), p1.copy(), p2.copy(), p3.copy())
        multiply(p0, p3, product)
        for r in range(n):
            for c in range(first, n):
                q3[r, c] = (product[r, c] + p1[r, c] / 2.0 + p2[r, c] + p3[r, c]) / 8.0
        multiply(p0, p2, product)
        for r in range(n):
            for c in range(first, n):
                q2[r, c] = (product[r, c] + p1[r, c] + p2[r, c]) / 4.0
        multiply(p0, p1, product)
        for r in range(n):
            for c in range(first, n):
                q1[r, c] = (product[r, c] + p1[r, c]) / 2.0
        multiply(p0, p0, q0)
        p0, q0 = q0, p0
        p1, q1 = q1, p1
        p2, q2 = q2, p2
        p3, q3 = q3, p3
    return (p0, p1, p2, p3), half


@compiled_only
def _add_to_diagonal(a, value):
    for r in range(a.shape[0]):
        a[r, r] += value


@njit(cache=True)
def build_cache(stiffness, linear, h, cache):
    """The phi-functions of h A for the linear state ``linear`` (M_0, D_0) into ``cache``.

    A is balanced first (positions scaled by s = the square root of M_0^-1 K's largest row
    sum, so both off-diagonal blocks are of the size of the fastest mode's frequency), which
    keeps the scaling and squaring short; the functions are scaled back after. Returns False
    where M_0 is not positive definite."""
    ndof = stiffness.shape[0]
    n2 = 2 * ndof
    mass, damping = linear_parts(linear, ndof)
    minv_new = _inverse_spd(mass)
    if not np.isfinite(minv_new[0, 0]):
        cache[0] = 0.0
        return False
    mk = _product(minv_new, stiffness)
    md = _product(minv_new, damping)
    largest = 0.0
    for r in range(ndof):
        s = 0.0
        for c in range(ndof):
            s += abs(mk[r, c])
        largest = max(largest, s)
    scale = math.sqrt(largest) if largest > 1.0 else 1.0
    x = np.zeros((n2, n2))
    for r in range(ndof):
        x[r, ndof + r] = h * scale
        for c in range(ndof):
            x[ndof + r, c] = -h * mk[r, c] / scale
            x[ndof + r, ndof + c] = -h * md[r, c]
    full, half = phi_functions(x, ndof)  # the cache keeps phi_1..phi_3's right halves only
    minv, e_half, e_full, p1_half, p1, p2, p_err = cache_parts(cache, ndof)
    minv[:, :] = minv_new
    # back from the balanced coordinates: entry (i, j) times t_j / t_i, t = (s, ..., s, 1, ..., 1)
    for r in range(n2):
        for c in range(n2):
            factor = 1.0
            if r < ndof and c >= ndof:
                factor = 1.0 / scale
            elif r >= ndof and c < ndof:
                factor = scale
            e_half[r, c] = half[0][r, c] * factor
            e_full[r, c] = full[0][r, c] * factor
            if c >= ndof:
                k = c - ndof
                p1_half[r, k] = half[1][r, c] * factor
                p1[r, k] = full[1][r, c] * factor
                p2[r, k] = full[2][r, c] * factor
                p_err[r, k] = (4.0 * full[3][r, c] - full[2][r, c]) * factor
    cache[0] = h
    return True


@njit(cache=True)
def remainder(minv, stiffness, damping, z, v, a, out):
    """g's velocity half: z'' + M_0^-1 (K z + D_0 z')."""
    n = z.shape[0]
    force = np.empty(n)
    for r in range(n):
        acc = 0.0
        for c in range(n):
            acc += stiffness[r, c] * z[c] + damping[r, c] * v[c]
        force[r] = acc
    for r in range(n):
        acc = a[r]
        for c in range(n):
            acc += minv[r, c] * force[c]
        out[r] = acc


@compiled_only
def propagate(e, blocks, weights, z, v, h, z_out, v_out):
    """(z_out, v_out) = e (z, v) + h sum_k blocks[k] weights[k] (blocks: right halves, 2 dof x dof)."""
    n = z.shape[0]
    for r in range(2 * n):
        acc = 0.0
        for c in range(n):
            acc += e[r, c] * z[c] + e[r, n + c] * v[c]
        for k in range(len(blocks)):
            block = blocks[k]
            w = weights[k]
            for c in range(n):
                acc += h * block[r, c] * w[c]
        if r < n:
            z_out[r] = acc
        else:
            v_out[r - n] = acc


@compiled_only
def error_norm(ez, ev, z0, z1, v0, v1, rtol, atol_position, atol_velocity):
    """The integrator's error norm: the RMS of the estimate's entries over their scales."""
    ndof = z0.shape[0]
    err = 0.0
    for r in range(ndof):
        sz = atol_position + rtol * max(abs(z0[r]), abs(z1[r]))
        sv = atol_velocity + rtol * max(abs(v0[r]), abs(v1[r]))
        err += (ez[r] / sz) ** 2 + (ev[r] / sv) ** 2
    return math.sqrt(err / (2 * ndof))
