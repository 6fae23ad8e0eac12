"""The control law of :meth:`controller.Controller.step` compiled with numba: one call per sample.

Why a second implementation: the Python one costs about 60 us per sample, most of a HIL
cycle's budget at 1 kHz; this one about a tenth. It is written from the same equations,
in the same order of operations where that is natural, but not bit-for-bit: numpy's matrix
products (BLAS, fused multiply-adds) round differently from these loops, so the two agree to
about 1e-15 relative per sample (tests compare them). The Python implementation stays the
default and the reference; the co-simulation's documented numbers come from it.

Everything the law needs is packed into three flat float arrays, so that a call unboxes few
arguments: :class:`CompiledLaw` lays them out from a :class:`~controller.Controller`.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

# parameters: scalars first, then the 3 x 3 K_d, the 4 x 4 Gamma (row-major), the two arms,
# then the gauge terms of each mode (w_1, w_2, gauge index 1, gauge index 2)
P_MU, P_SHARE_1, P_SHARE_2, P_LAMBDA, P_LIMIT, P_PERIOD, P_FILTER, P_ADAPTIVE, P_MODES = range(9)
P_CENTRE_X, P_CENTRE_Y, P_CENTRE_PHI, P_RADIUS, P_TRAJECTORY_PERIOD = range(9, 14)
P_FEEDBACK = 14
P_GAMMA = P_FEEDBACK + 9
P_ARMS = P_GAMMA + 16
# one arm: base x, y, half the payload length, wrist offset, then per body: reach, far length,
# tip_phi (n), tip_slope (n)
A_BASE_X, A_BASE_Y, A_HALF, A_WRIST, A_BODIES = range(5)

# state: a_hat (4), whether the filter has a previous sample, q of that sample (4 n), its rate (4 n)
S_A_HAT, S_HAS_PREVIOUS, S_PREVIOUS = 0, 4, 5

# inputs: theta 1-6, omega 1-6, strain 1-8, then (ideal payload sensor) payload pose and rate
I_THETA, I_OMEGA, I_STRAIN, I_POSE, I_RATE = 0, 6, 12, 20, 23
INPUTS = 26

# outputs: tau (6), tau_hat, desired pose, rho, rho', rho_mu, s_mu (3 each), a_hat used (4), saturated
O_TAU, O_TAU_HAT, O_DESIRED, O_RHO, O_RHO_RATE, O_RHO_MU, O_S_MU, O_A_HAT, O_SATURATED = (
    0, 6, 9, 12, 15, 18, 21, 24, 28)
OUTPUTS = 29

OK, NOT_FINITE = 0, 1


@njit(cache=True)
def arm_length(modes):
    """Entries of one arm in the parameters."""
    return A_BODIES + 2 * (2 + 2 * modes)


@njit(cache=True)
def _desired(t, params, pose, rate, acceleration):
    """CircleTrajectory.components: rho_d, its rate and acceleration at t."""
    period = params[P_TRAJECTORY_PERIOD]
    w = math.pi / period
    if t <= period:
        u = max(t, 0.0)
        psi, dpsi, ddpsi = math.pi / 2 + w * u - math.sin(w * u), w - w * math.cos(w * u), w * w * math.sin(w * u)
    elif t <= 4.0 * period:
        psi, dpsi, ddpsi = 1.5 * math.pi + 2.0 * w * (t - period), 2.0 * w, 0.0
    elif t <= 5.0 * period:
        u = 5.0 * period - t
        psi = 9.0 * math.pi - (math.pi / 2 + w * u - math.sin(w * u))
        dpsi, ddpsi = w - w * math.cos(w * u), -(w * w * math.sin(w * u))
    else:
        psi, dpsi, ddpsi = 9.0 * math.pi - math.pi / 2, 0.0, 0.0
    c, s = math.cos(psi), math.sin(psi)
    r = params[P_RADIUS]
    pose[0], pose[1], pose[2] = params[P_CENTRE_X] + r * c, params[P_CENTRE_Y] + r * s, params[P_CENTRE_PHI]
    rate[0], rate[1], rate[2] = -r * s * dpsi, r * c * dpsi, 0.0
    acceleration[0] = -r * c * dpsi * dpsi - r * s * ddpsi
    acceleration[1] = -r * s * dpsi * dpsi + r * c * ddpsi
    acceleration[2] = 0.0


@njit(cache=True)
def _forward(params, arm, theta, q, q_offset, flexible, phi_reference, pose, jacobian_theta, jacobian_elastic):
    """The arm's payload pose, d pose / d theta (3 x 3) and, if ``flexible``, d pose / d q
    (3 x 2n) with the beams deflected by q[q_offset:q_offset + 2n] (arm_kinematics)."""
    n = int(params[P_MODES])
    a = P_ARMS + arm * arm_length(n)
    x, y = params[a + A_BASE_X], params[a + A_BASE_Y]
    joints_x = np.empty(3)
    joints_y = np.empty(3)
    tips = np.empty((2, 4))
    joints_x[0], joints_y[0] = x, y
    angle = 0.0
    for k in range(2):
        b = a + A_BODIES + k * (2 + 2 * n)
        reach, far = params[b], params[b + 1]
        angle += theta[k]
        c, s = math.cos(angle), math.sin(angle)
        if flexible:
            deflection = 0.0
            slope = 0.0
            for j in range(n):
                deflection += params[b + 2 + j] * q[q_offset + k * n + j]
                slope += params[b + 2 + n + j] * q[q_offset + k * n + j]
            tip_x = x + reach * c - deflection * s
            tip_y = y + reach * s + deflection * c
            tips[k, 0], tips[k, 1], tips[k, 2], tips[k, 3] = tip_x, tip_y, c, s
            angle += slope
            x = tip_x + far * math.cos(angle)
            y = tip_y + far * math.sin(angle)
        else:
            x = x + reach * c + far * c
            y = y + reach * s + far * s
        joints_x[k + 1], joints_y[k + 1] = x, y
    angle += theta[2]
    half = params[a + A_HALF]
    phi = angle + params[a + A_WRIST] - phi_reference
    mx, my = x + half * math.cos(angle), y + half * math.sin(angle)
    pose[0], pose[1], pose[2] = mx, my, phi_reference + math.atan2(math.sin(phi), math.cos(phi))
    for k in range(3):
        jacobian_theta[0, k] = -(my - joints_y[k])
        jacobian_theta[1, k] = mx - joints_x[k]
        jacobian_theta[2, k] = 1.0
    if flexible:
        for k in range(2):
            b = a + A_BODIES + k * (2 + 2 * n)
            tip_x, tip_y, c, s = tips[k, 0], tips[k, 1], tips[k, 2], tips[k, 3]
            for j in range(n):
                w, w_slope = params[b + 2 + j], params[b + 2 + n + j]
                jacobian_elastic[0, k * n + j] = -w * s - w_slope * (my - tip_y)
                jacobian_elastic[1, k * n + j] = w * c + w_slope * (mx - tip_x)
                jacobian_elastic[2, k * n + j] = w_slope


@njit(cache=True)
def _product(a, x):
    """a x for a small matrix and vector (BLAS would cost more than the arithmetic)."""
    y = np.zeros(a.shape[0])
    for r in range(a.shape[0]):
        for k in range(a.shape[1]):
            y[r] += a[r, k] * x[k]
    return y


@njit(cache=True)
def step(t, params, state, inputs, ideal_payload_sensor, out):
    """One sample at time ``t``: fills ``out``, advances ``state`` (filter, a_hat). Returns
    NOT_FINITE, with the state untouched, if a measurement is not finite."""
    for i in range(I_POSE + (6 if ideal_payload_sensor else 0)):
        if not math.isfinite(inputs[i]):
            return NOT_FINITE
    n = int(params[P_MODES])
    mu, lambda_gain = params[P_MU], params[P_LAMBDA]
    shares = (params[P_SHARE_1], params[P_SHARE_2])
    desired_pose = np.empty(3)
    desired_rate = np.empty(3)
    desired_acceleration = np.empty(3)
    _desired(t, params, desired_pose, desired_rate, desired_acceleration)
    # the elastic estimate from the gauges and its filtered derivative (sensing.PayloadEstimator)
    modes = 4 * n
    g = P_ARMS + 2 * arm_length(n)
    q = np.empty(modes)
    q_rate = np.empty(modes)
    for i in range(modes):
        q[i] = (params[g + 4 * i] * inputs[I_STRAIN + int(params[g + 4 * i + 2])]
                + params[g + 4 * i + 1] * inputs[I_STRAIN + int(params[g + 4 * i + 3])])
    previous = state[S_PREVIOUS:S_PREVIOUS + modes]
    rates = state[S_PREVIOUS + modes:S_PREVIOUS + 2 * modes]
    f = params[P_FILTER]
    for i in range(modes):
        if state[S_HAS_PREVIOUS] != 0.0:  # backward-Euler discretization of s / (tau s + 1)
            q_rate[i] = f * rates[i] + (1.0 - f) * (q[i] - previous[i]) / params[P_PERIOD]
        else:
            q_rate[i] = 0.0
        previous[i] = q[i]
        rates[i] = q_rate[i]
    state[S_HAS_PREVIOUS] = 1.0
    # each arm's joints in arm order: arm 1 joints 1, 2, 3; arm 2 joints 6, 5, 4
    theta = np.empty((2, 3))
    omega = np.empty((2, 3))
    for k in range(3):
        theta[0, k], theta[1, k] = inputs[I_THETA + k], inputs[I_THETA + 5 - k]
        omega[0, k], omega[1, k] = inputs[I_OMEGA + k], inputs[I_OMEGA + 5 - k]
    # rho and rho' from both arms' flexible kinematics, averaged (eq. 5)
    rho = np.zeros(3)
    rho_rate = np.zeros(3)
    pose = np.empty(3)
    jacobian_theta = np.empty((3, 3))
    jacobian_elastic = np.empty((3, 2 * n))
    for arm in range(2):
        _forward(params, arm, theta[arm], q, arm * 2 * n, True, desired_pose[2], pose, jacobian_theta,
                 jacobian_elastic)
        for r in range(3):
            rate = 0.0
            for c in range(3):
                rate += jacobian_theta[r, c] * omega[arm, c]
            elastic = 0.0
            for c in range(2 * n):
                elastic += jacobian_elastic[r, c] * q_rate[arm * 2 * n + c]
            rho[r] += 0.5 * pose[r]
            rho_rate[r] += 0.5 * (rate + elastic)
    if ideal_payload_sensor:
        for r in range(3):
            rho[r], rho_rate[r] = inputs[I_POSE + r], inputs[I_RATE + r]
    # the mu-tip pose and rate, eqs. (6)-(7), with the rigid Jacobians scaled by C_i
    shared = np.empty((2, 3, 3))
    rho_mu = np.empty(3)
    rho_mu_rate = np.empty(3)
    blend = np.zeros(3)
    blend_rate = np.zeros(3)
    for arm in range(2):
        _forward(params, arm, theta[arm], q, 0, False, desired_pose[2], pose, jacobian_theta, jacobian_elastic)
        for r in range(3):
            rate = 0.0
            for c in range(3):
                shared[arm, r, c] = shares[arm] * jacobian_theta[r, c]
                rate += shared[arm, r, c] * omega[arm, c]
            blend[r] += shares[arm] * pose[r]
            blend_rate[r] += rate
    for r in range(3):
        rho_mu[r] = mu * rho[r] + (1.0 - mu) * blend[r]
        rho_mu_rate[r] = mu * rho_rate[r] + (1.0 - mu) * blend_rate[r]
    error = np.empty(3)
    error_rate = np.empty(3)
    s_mu = np.empty(3)
    reference_rate = np.empty(3)
    reference_acceleration = np.empty(3)
    for r in range(3):
        error[r] = rho_mu[r] - desired_pose[r]
        error_rate[r] = rho_mu_rate[r] - desired_rate[r]
    error[2] = math.atan2(math.sin(error[2]), math.cos(error[2]))
    for r in range(3):
        s_mu[r] = error_rate[r] + lambda_gain * error[r]  # (15)
        reference_rate[r] = desired_rate[r] - lambda_gain * error[r]
        reference_acceleration[r] = desired_acceleration[r] - lambda_gain * error_rate[r]
    # (13)-(14): nu = P rho', nu_r = P rho_r', nu_r' = P' rho_r' + P rho_r''
    c, s = math.cos(rho[2]), math.sin(rho[2])
    p = np.zeros((3, 3))
    p[0, 0], p[0, 1], p[1, 0], p[1, 1], p[2, 2] = c, s, -s, c, 1.0
    phi_rate = rho_rate[2]
    p_dot = np.zeros((3, 3))
    p_dot[0, 0], p_dot[0, 1], p_dot[1, 0], p_dot[1, 1] = phi_rate * -s, phi_rate * c, phi_rate * -c, phi_rate * -s
    nu = _product(p, rho_rate)
    nu_r = _product(p, reference_rate)
    nu_r_dot = _product(p_dot, reference_rate) + _product(p, reference_acceleration)
    feedback = np.empty(3)
    for r in range(3):
        acc = 0.0
        for k in range(3):
            acc += params[P_FEEDBACK + 3 * r + k] * s_mu[k]
        feedback[r] = acc
    # the regressor W(nu_r', nu_r, nu), eq. (16)
    a_x, a_y, alpha = nu_r_dot[0], nu_r_dot[1], nu_r_dot[2]
    vr_x, vr_y, omega_r = nu_r[0], nu_r[1], nu_r[2]
    v_x, v_y, omega_p = nu[0], nu[1], nu[2]
    w = np.zeros((3, 4))
    w[0, 0], w[0, 1], w[0, 2] = a_x - omega_r * v_y, -omega_r * omega_p, -alpha
    w[1, 0], w[1, 1], w[1, 2] = a_y + omega_r * v_x, alpha, -omega_r * omega_p
    w[2, 0], w[2, 1], w[2, 2], w[2, 3] = vr_x * v_y - vr_y * v_x, a_y + vr_x * omega_p, -a_x + vr_y * omega_p, alpha
    a_hat = state[S_A_HAT:S_A_HAT + 4]
    for i in range(4):
        out[O_A_HAT + i] = a_hat[i]
    w_a = _product(w, a_hat)
    tau_hat = np.empty(3)
    for r in range(3):
        feedforward = 0.0
        for k in range(3):
            feedforward += p[k, r] * w_a[k]  # P^T W a_hat
        tau_hat[r] = feedforward - feedback[r]  # (22)
    # (8): tau_i = C_i J_itheta^T tau_hat, in joint order 1..6, saturated
    limit = params[P_LIMIT]
    saturated = False
    for arm in range(2):
        for k in range(3):
            torque = 0.0
            for r in range(3):
                torque += shared[arm, r, k] * tau_hat[r]
            if abs(torque) > limit:
                saturated = True
            joint = k if arm == 0 else 5 - k
            out[O_TAU + joint] = min(max(torque, -limit), limit)
    if params[P_ADAPTIVE] != 0.0:  # (23)
        gradient = _product(w.T, _product(p, s_mu))
        for i in range(4):
            acc = 0.0
            for k in range(4):
                acc += params[P_GAMMA + 4 * i + k] * gradient[k]
            a_hat[i] = a_hat[i] - params[P_PERIOD] * acc
    for r in range(3):
        out[O_TAU_HAT + r] = tau_hat[r]
        out[O_DESIRED + r] = desired_pose[r]
        out[O_RHO + r] = rho[r]
        out[O_RHO_RATE + r] = rho_rate[r]
        out[O_RHO_MU + r] = rho_mu[r]
        out[O_S_MU + r] = s_mu[r]
    out[O_SATURATED] = 1.0 if saturated else 0.0
    return OK


class CompiledLaw:
    """The parameter, state and input arrays of :func:`step` for one controller."""

    def __init__(self, controller):
        config = controller.config  # its trajectory is a CircleTrajectory (ControllerConfig checks)
        estimator = controller.estimator
        n = estimator.model.n
        trajectory = config.trajectory
        head = [config.mu, *config.load_shares, config.omega_c, config.torque_limit, config.sample_period,
                estimator.filter_weight, float(config.mode == "adaptive"), float(n),
                *trajectory.centre, trajectory.radius, trajectory.period]
        arms = []
        for geometry in estimator.arms:
            arms += [*geometry.base, geometry.half_length, geometry.wrist_offset]
            for body in geometry.bodies:
                arms += [body.reach, body.far_length, *body.tip_phi, *body.tip_slope]
        gauges = [float(v) for term in estimator.gauge_terms for v in term]
        self.params = np.array(head + controller.feedback.ravel().tolist() + controller.gamma.ravel().tolist()
                               + arms + gauges)
        self.modes = n
        self.state = np.zeros(S_PREVIOUS + 8 * n)
        self.inputs = np.zeros(INPUTS)
        self.out = np.zeros(OUTPUTS)

    def step(self, t: float, ideal_payload_sensor: bool) -> bool:
        """One sample on :attr:`inputs` into :attr:`out`; False if a measurement is not finite."""
        return step(t, self.params, self.state, self.inputs, ideal_payload_sensor, self.out) == OK

    def load(self, a_hat, filter_state) -> None:
        """Set the state: a_hat, and the filter's as :meth:`PayloadEstimator.get_state` gives it
        (the previous q, NaN before the first sample, then its rate)."""
        m = 4 * self.modes
        previous = np.asarray(filter_state[:m], dtype=float)
        missing = bool(np.isnan(previous).any())
        self.state[S_A_HAT:S_A_HAT + 4] = a_hat
        self.state[S_HAS_PREVIOUS] = 0.0 if missing else 1.0
        self.state[S_PREVIOUS:S_PREVIOUS + m] = 0.0 if missing else previous
        self.state[S_PREVIOUS + m:] = filter_state[m:]

    @property
    def a_hat(self) -> np.ndarray:
        """A view of the state: the kernel updates it in place."""
        return self.state[S_A_HAT:S_A_HAT + 4]

    def filter_state(self) -> np.ndarray:
        """As :meth:`PayloadEstimator.get_state`: the previous q (NaN before the first sample), its rate."""
        m = 4 * self.modes
        previous = self.state[S_PREVIOUS:S_PREVIOUS + m] if self.state[S_HAS_PREVIOUS] else np.full(m, np.nan)
        return np.concatenate((previous, self.state[S_PREVIOUS + m:]))
