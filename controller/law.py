"""The control law of the paper's Sec. 4-5, built once into a frozen parameter set and run
by either of two implementations behind one small protocol.

Per sample: desired trajectory; payload pose and rate (the estimator of
:mod:`controller.estimation`, or the ideal sensor); mu-tip pose and rate from the rigid
kinematics (eqs. 6-7); s_mu (15); nu, nu_r and its analytic derivative (13-14); the regressor
feedforward and feedback (16, 22); the load-shared joint torques (8), plus the adapted joint
friction's feedforward (:mod:`controller.friction`, with ``adapt_friction``), saturated; then
the adaptation law (23) over the sample period (and its friction counterpart), optionally
frozen while torques saturate and projected onto bounds. With an ``actuation_delay`` D the
pose, the rates and the desired trajectory are those predicted for t + D, the instant the
torques act (:mod:`controller.prediction`); D = 0 is the paper's law unchanged.

:class:`PythonLaw` writes the law equation by equation with numpy (the reference, and the one
that follows any trajectory callable); :class:`CompiledLaw` is the same law as one numba call
(:func:`law_step`, a tenth of the time, for the HIL loop). Both call the same compiled pieces:
the trajectory, P and dP/dt, W, the estimator and the plant's forward kinematics. Their matrix
products round differently (numpy's BLAS against plain loops), so they agree to rounding.

Both keep their state in one flat array (``a_hat``, the sample count, the estimator's state,
the friction estimates, the joint rates of the last two samples and the torques of the last
:data:`prediction.HISTORY`), the layout of :meth:`get_state`, so that either can take the
other's state.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from ..plant import testbed
from ..plant.jit import borrowed, compiled_only, load
from ..plant.kinematics import flatten, forward, take, take_matrix
from ..plant.model import build_model
from . import estimation, friction, payload_model, prediction
from .config import (
    FRICTION_REGRESSORS,
    ControllerConfig,
    adaptation_gain,
    feedback_gain,
    true_payload_parameters,
)
from .estimation import E_PREVIOUS, E_STARTED, EstimatorParameters, arm_order, estimate, unpack_estimator
from .payload_model import body_rate_map_into, regressor_into
from .prediction import HISTORY, predict_joint_rates, remember
from .trajectory import CircleTrajectory, circle

# the state: a_hat (4), the sample count, then the estimator's state (its size depends on the
# modes per beam), then (offsets from its end, see state_offsets) theta_f_hat (12), the joint
# rates of sample k-1 (6), the joints' filtered free acceleration g_f (6) and the torques given at
# samples k-1 ... k-HISTORY (6 each)
S_A_HAT, S_SAMPLES, S_ESTIMATOR = 0, 4, 5
X_FRICTION = 0
X_RATES = X_FRICTION + friction.PARAMETERS
X_FREE = X_RATES + 6
X_TORQUES = X_FREE + 6
EXTRA_STATE = X_TORQUES + 6 * HISTORY

# inputs: theta 1-6, omega 1-6, strain 1-8, then (ideal payload sensor) payload pose and rate
I_THETA, I_OMEGA, I_STRAIN, I_POSE, I_RATE = 0, 6, 12, 20, 23
INPUTS = 26

# outputs: tau (6), tau_hat, desired pose, rho, rho', rho_mu, s_mu (3 each), a_hat used (4), saturated,
# theta_f_hat used (12). With an actuation delay, tau_hat, rho_mu and s_mu are those predicted for the
# instant the torques act; the desired pose, rho and rho' are those at the sample.
O_TAU, O_TAU_HAT, O_DESIRED, O_RHO, O_RHO_RATE, O_RHO_MU, O_S_MU, O_A_HAT, O_SATURATED, O_FRICTION = (
    0, 6, 9, 12, 15, 18, 21, 24, 28, 29)
OUTPUTS = 41

OK, NOT_FINITE = 0, 1


class LawParameters(NamedTuple):
    """Every number the law uses, computed once from a :class:`ControllerConfig`."""

    estimator: EstimatorParameters
    mu: float
    shares: np.ndarray  # (2,) C1, C2
    lambda_gain: float  # Lambda = Omega_c 1 (Sec. 5)
    feedback: np.ndarray  # (3, 3) K_d
    gamma: np.ndarray  # (4,) the diagonal of Gamma
    adaptive: bool
    freeze_when_saturated: bool
    bounded: bool
    lower: np.ndarray  # (4,) bounds of a_hat's projection (used when bounded)
    upper: np.ndarray
    torque_limit: float
    period: float
    centre: np.ndarray  # (3,) the circle's rho_c
    radius: float
    trajectory_period: float
    a_initial: np.ndarray  # (4,) a_hat at reset
    delay: float  # D, s (0: no prediction)
    inverse_inertia: np.ndarray  # (6, 6) the joints' I^-1 of the prediction (zero without a delay)
    transit: np.ndarray  # (HISTORY,) prediction.torque_weights over [0, D) and [-h, 0)
    last: np.ndarray
    filter_weight: float  # the prediction's low pass of the free acceleration: weight of its last value
    adapt_friction: bool
    friction_gain: np.ndarray  # (12,) the diagonal of Gamma_f
    friction_velocity: float  # v_s of the Coulomb law's tanh(omega / v_s), rad/s
    friction_regressor: int  # friction.DESIRED, REFERENCE or MEASURED
    friction_initial: np.ndarray  # (12,) theta_f_hat at reset


def law_parameters(config: ControllerConfig) -> LawParameters:
    """The law's parameter set for ``config``: gains, the controller's own modal model, the
    estimator, the trajectory's numbers."""
    c = config
    a_true = true_payload_parameters()
    feedback = feedback_gain(c.omega_c, a_true)
    gamma = (np.array(c.adaptation_gain, dtype=float) if c.adaptation_gain is not None
             else adaptation_gain(c.trajectory, c.omega_c, feedback))
    if c.mode == "pd":
        a0 = np.zeros(4)
    elif c.mode == "fixed":
        a0 = a_true
    else:
        a0 = np.zeros(4) if c.a_hat_initial is None else np.array(c.a_hat_initial, dtype=float)
    model = build_model(testbed.default_parameters(modes_per_beam=c.modes_per_beam))
    bounds = np.array(c.adaptation_bounds if c.adaptation_bounds is not None else [(-np.inf, np.inf)] * 4,
                      dtype=float)
    trajectory = c.trajectory if isinstance(c.trajectory, CircleTrajectory) else CircleTrajectory()
    estimator = estimation.estimator_parameters(model, c.estimator, c.sample_period, c.observer_bandwidth_hz,
                                                c.rate_filter_hz)
    delay, period = float(c.actuation_delay), float(c.sample_period)
    inverse_inertia = prediction.inverse_joint_inertia(c.modes_per_beam) if delay > 0.0 else np.zeros((6, 6))
    if c.friction_adaptation_gain is not None:
        friction_gain = np.array(c.friction_adaptation_gain, dtype=float)
    elif c.adapt_friction:
        friction_gain = friction.friction_adaptation_gain(estimator.arms, c.trajectory, c.omega_c, feedback,
                                                          c.load_shares, c.friction_velocity,
                                                          c.friction_adaptation_rate)
    else:
        friction_gain = np.zeros(friction.PARAMETERS)
    friction_initial = (np.zeros(friction.PARAMETERS) if c.friction_initial is None or not c.adapt_friction
                        else np.array(c.friction_initial, dtype=float))
    return LawParameters(
        estimator=estimator,
        mu=float(c.mu),
        shares=np.array(c.load_shares, dtype=float),
        lambda_gain=float(c.omega_c),
        feedback=np.ascontiguousarray(feedback),
        gamma=np.ascontiguousarray(gamma),
        adaptive=c.mode == "adaptive",
        freeze_when_saturated=bool(c.freeze_adaptation_when_saturated),
        bounded=c.adaptation_bounds is not None,
        lower=np.ascontiguousarray(bounds[:, 0]),
        upper=np.ascontiguousarray(bounds[:, 1]),
        torque_limit=float(c.torque_limit),
        period=float(c.sample_period),
        centre=np.array(trajectory.centre, dtype=float),
        radius=float(trajectory.radius),
        trajectory_period=float(trajectory.period),
        a_initial=np.ascontiguousarray(a0, dtype=float),
        delay=delay,
        inverse_inertia=np.ascontiguousarray(inverse_inertia),
        transit=prediction.torque_weights(delay, period, 0.0, delay),
        last=prediction.torque_weights(delay, period, -period, 0.0),
        filter_weight=prediction.filter_weight(period, c.prediction_filter_hz),
        adapt_friction=bool(c.adapt_friction),
        friction_gain=np.ascontiguousarray(friction_gain),
        friction_velocity=float(c.friction_velocity),
        friction_regressor=FRICTION_REGRESSORS.index(c.friction_regressor),
        friction_initial=np.ascontiguousarray(friction_initial),
    )


def pack(parameters: LawParameters) -> np.ndarray:
    """The parameters as one flat float64 array for :func:`law_step_packed` (numba unboxes it in
    well under a microsecond): the modes per beam, then every field in declaration order."""
    modes = parameters.estimator.arms[0].tip_phi.shape[1]
    return np.array(flatten(parameters, [float(modes)]), dtype=np.float64)


@compiled_only
def unpack(data, borrow):
    """The :class:`LawParameters` that :func:`pack` flattened into ``data``: views into it
    (``borrow``: views that count no references, ``plant.jit.borrowed``, for the call ``data``
    was given to; compiled code only, so none of them reaches Python)."""
    estimator, o = unpack_estimator(data, 1, int(data[0]), borrow)
    mu = data[o]
    shares, o = take(data, o + 1, 2, borrow)
    lambda_gain = data[o]
    feedback, o = take(data, o + 1, 9, borrow)
    gamma, o = take(data, o, 4, borrow)
    adaptive, freeze, bounded = data[o] != 0.0, data[o + 1] != 0.0, data[o + 2] != 0.0
    lower, o = take(data, o + 3, 4, borrow)
    upper, o = take(data, o, 4, borrow)
    torque_limit, period = data[o], data[o + 1]
    centre, o = take(data, o + 2, 3, borrow)
    radius, trajectory_period = data[o], data[o + 1]
    a_initial, o = take(data, o + 2, 4, borrow)
    delay = data[o]
    inverse_inertia, o = take(data, o + 1, 36, borrow)
    transit, o = take(data, o, HISTORY, borrow)
    last, o = take(data, o, HISTORY, borrow)
    filter_weight = data[o]
    adapt_friction = data[o + 1] != 0.0
    friction_gain, o = take(data, o + 2, friction.PARAMETERS, borrow)
    friction_velocity, friction_regressor = data[o], int(data[o + 1])
    friction_initial, o = take(data, o + 2, friction.PARAMETERS, borrow)
    return LawParameters(estimator, mu, shares, lambda_gain, feedback.reshape(3, 3), gamma, adaptive, freeze,
                         bounded, lower, upper, torque_limit, period, centre, radius, trajectory_period,
                         a_initial, delay, inverse_inertia.reshape(6, 6), transit, last, filter_weight,
                         adapt_friction, friction_gain, friction_velocity, friction_regressor,
                         friction_initial)


@njit(cache=True)
def extra_offset(modes):
    """Where the state's friction estimates start (after the estimator's state, n modes per beam)."""
    return S_ESTIMATOR + E_PREVIOUS + 8 * modes


def state_offsets(parameters: LawParameters) -> dict[str, slice]:
    """The state's parts by name: a_hat, the estimator's, theta_f_hat, and the prediction's memory:
    the joint rates of sample k-1, the filtered free acceleration g_f and the torques given at
    samples k-1 ... k-HISTORY (joints 1..6 each)."""
    x = int(extra_offset(parameters.estimator.arms[0].tip_phi.shape[1]))
    return {"a_hat": slice(S_A_HAT, S_A_HAT + 4), "estimator": slice(S_ESTIMATOR, x),
            "friction": slice(x + X_FRICTION, x + X_RATES), "rates": slice(x + X_RATES, x + X_FREE),
            "free": slice(x + X_FREE, x + X_TORQUES), "torques": slice(x + X_TORQUES, x + EXTRA_STATE)}


def state_size(parameters: LawParameters) -> int:
    return int(extra_offset(parameters.estimator.arms[0].tip_phi.shape[1])) + EXTRA_STATE


@njit(cache=True)
def adapt(p, a_hat, gradient, saturated):
    """Eq. (23) over one period, a_hat' = -Gamma W^T P s_mu with the gradient W^T P s_mu;
    skipped while saturated if so set; clipped to the bounds (with a diagonal Gamma the
    projection in Gamma^-1's metric, which keeps the Lyapunov function from growing)."""
    if not p.adaptive or (saturated and p.freeze_when_saturated):
        return
    for i in range(4):
        value = a_hat[i] - p.period * p.gamma[i] * gradient[i]
        if p.bounded:
            value = min(max(value, p.lower[i]), p.upper[i])
        a_hat[i] = value


@compiled_only
def predict(delay, desired_now, desired_pose, desired_rate, pose, rate, predicted_pose, predicted_rate):
    """rho(t + D) = rho + D rho' + [rho_d(t + D) - rho_d(t) - D rho_d'(t)] and rho'(t + D) =
    rho' + rho_d'(t + D) - rho_d'(t): the estimate carried over the delay by the desired
    trajectory's change (``desired_now``: the (pose, rate) rows at t; ``desired_*`` at t + D)."""
    for r in range(3):
        change = desired_pose[r] - desired_now[0, r] - delay * desired_now[1, r]
        predicted_pose[r] = pose[r] + delay * rate[r] + change
        predicted_rate[r] = rate[r] + desired_rate[r] - desired_now[1, r]


# the sample's temporaries, carved from one buffer (law_step_packed's; numba allocates every
# array it makes, and a sample used to make some sixty): 25 vectors of 3, 4 matrices of 2 x 3,
# 7 vectors of 6, 3 matrices of 3 x 3, 2 of 2 x 3 x 3, W (3 x 4), W^T P s_mu and Y_f
WORK_FIXED = 25 * 3 + 4 * 6 + 7 * 6 + 3 * 9 + 2 * 18 + 12 + 4 + friction.PARAMETERS


@njit(cache=True)
def work_size(modes):
    """The length of :func:`law_step`'s work buffer for ``modes`` per beam."""
    return WORK_FIXED + 4 * modes + 6 * modes + estimation.work_size(modes)


@compiled_only
def law_step(t, p, state, inputs, ideal_payload_sensor, out, work):
    """One sample at time ``t``: fills ``out``, advances ``state``. Returns NOT_FINITE, with the
    state untouched, if a measurement is not finite. ``work`` (:func:`work_size`):
    the sample's temporaries; nothing is read from it before it is written."""
    for i in range(I_POSE + (6 if ideal_payload_sensor else 0)):
        if not math.isfinite(inputs[i]):
            return NOT_FINITE
    lam = p.lambda_gain
    delayed = p.delay > 0.0
    n = p.estimator.arms[0].tip_phi.shape[1]
    x = extra_offset(n)
    theta_f = state[x + X_FRICTION:x + X_RATES]
    previous = state[x + X_RATES:x + X_FREE]
    free = state[x + X_FREE:x + X_TORQUES]
    torques = state[x + X_TORQUES:x + EXTRA_STATE].reshape(HISTORY, 6)
    started = state[S_ESTIMATOR + E_STARTED] != 0.0
    desired_pose, o = take(work, 0, 3, True)
    desired_rate, o = take(work, o, 3, True)
    desired_acceleration, o = take(work, o, 3, True)
    unused_acceleration, o = take(work, o, 3, True)
    rho, o = take(work, o, 3, True)
    rho_rate, o = take(work, o, 3, True)
    pose_ahead, o = take(work, o, 3, True)
    rate_ahead, o = take(work, o, 3, True)
    rho_mu, o = take(work, o, 3, True)
    rho_mu_rate, o = take(work, o, 3, True)
    blend, o = take(work, o, 3, True)
    blend_rate, o = take(work, o, 3, True)
    blend_rate_now, o = take(work, o, 3, True)
    pose, o = take(work, o, 3, True)
    error, o = take(work, o, 3, True)
    error_rate, o = take(work, o, 3, True)
    s_mu, o = take(work, o, 3, True)
    reference_rate, o = take(work, o, 3, True)
    reference_acceleration, o = take(work, o, 3, True)
    nu, o = take(work, o, 3, True)
    nu_r, o = take(work, o, 3, True)
    nu_r_dot, o = take(work, o, 3, True)
    wrench, o = take(work, o, 3, True)  # W a_hat, in the body frame
    body_s, o = take(work, o, 3, True)  # P s_mu
    tau_hat, o = take(work, o, 3, True)
    desired_now, o = take_matrix(work, o, 2, 3, True)  # rho_d and rho_d' at the sample itself
    theta, o = take_matrix(work, o, 2, 3, True)
    omega, o = take_matrix(work, o, 2, 3, True)
    omega_ahead, o = take_matrix(work, o, 2, 3, True)
    joint_rates, o = take(work, o, 6, True)  # joints 1..6
    predicted, o = take(work, o, 6, True)
    tau, o = take(work, o, 6, True)
    s_theta, o = take(work, o, 6, True)
    regressor_rates, o = take(work, o, 6, True)
    prediction_work, o = take(work, o, 12, True)
    jacobian, o = take_matrix(work, o, 3, 3, True)
    rate_map, o = take_matrix(work, o, 3, 3, True)
    rate_map_dot, o = take_matrix(work, o, 3, 3, True)
    shared_flat, o = take(work, o, 18, True)
    jacobians_flat, o = take(work, o, 18, True)
    w, o = take_matrix(work, o, 3, 4, True)
    gradient, o = take(work, o, 4, True)  # W^T P s_mu
    y, o = take(work, o, friction.PARAMETERS, True)
    elastic, o = take(work, o, 4 * n, True)
    unused, o = take_matrix(work, o, 3, 2 * n, True)
    estimator_work, o = take(work, o, estimation.work_size(n), True)
    if o != work.shape[0]:
        raise ValueError("law_step: the work buffer does not match work_size(modes)")
    shared = shared_flat.reshape(2, 3, 3)
    jacobians = jacobians_flat.reshape(2, 3, 3)
    circle(t + p.delay, p.centre, p.radius, p.trajectory_period, desired_pose, desired_rate,
           desired_acceleration)
    if delayed:
        circle(t, p.centre, p.radius, p.trajectory_period, desired_now[0], desired_now[1],
               unused_acceleration)
    else:
        for r in range(3):
            desired_now[0, r], desired_now[1, r] = desired_pose[r], desired_rate[r]
    for k in range(3):  # each arm's joints in arm order: joints 1, 2, 3 and 6, 5, 4
        theta[0, k], theta[1, k] = inputs[I_THETA + k], inputs[I_THETA + 5 - k]
        omega[0, k], omega[1, k] = inputs[I_OMEGA + k], inputs[I_OMEGA + 5 - k]
    estimate(p.estimator, state[S_ESTIMATOR:], theta, omega, inputs[I_STRAIN:I_STRAIN + 8], desired_now[0, 2],
             rho, rho_rate, elastic, estimator_work)
    if ideal_payload_sensor:
        for r in range(3):
            rho[r], rho_rate[r] = inputs[I_POSE + r], inputs[I_RATE + r]
    # the state at the instant the torques act (controller.prediction): the joint rates, then the pose
    for i in range(6):
        joint_rates[i] = inputs[I_OMEGA + i]
        predicted[i] = joint_rates[i]
    if delayed:
        if not started:  # no sample before: no acceleration measured yet
            for i in range(6):
                previous[i] = joint_rates[i]
        predict_joint_rates(p.delay, p.period, p.filter_weight, p.inverse_inertia, p.transit, p.last,
                            joint_rates, previous, free, torques, predicted, prediction_work)
    for k in range(3):
        omega_ahead[0, k], omega_ahead[1, k] = predicted[k], predicted[5 - k]
    if delayed:
        predict(p.delay, desired_now, desired_pose, desired_rate, rho, rho_rate, pose_ahead, rate_ahead)
    else:
        for r in range(3):
            pose_ahead[r], rate_ahead[r] = rho[r], rho_rate[r]
    # the mu-tip pose and rate, eqs. (6)-(7), with the rigid Jacobians scaled by C_i
    for r in range(3):
        blend[r] = blend_rate[r] = blend_rate_now[r] = 0.0
    for arm in range(2):
        forward(p.estimator.arms[arm], theta[arm], elastic, False, desired_now[0, 2], pose, jacobian, unused)
        for r in range(3):
            for c in range(3):
                jacobians[arm, r, c] = jacobian[r, c]
                shared[arm, r, c] = p.shares[arm] * jacobian[r, c]
                blend_rate[r] += shared[arm, r, c] * omega_ahead[arm, c]
                blend_rate_now[r] += shared[arm, r, c] * omega[arm, c]
            blend[r] += p.shares[arm] * pose[r]
    if delayed:  # the joint angles at t + D by the trapezoid of their rates now and predicted
        for r in range(3):
            blend[r] += 0.5 * p.delay * (blend_rate_now[r] + blend_rate[r])
    for r in range(3):
        rho_mu[r] = p.mu * pose_ahead[r] + (1.0 - p.mu) * blend[r]
        rho_mu_rate[r] = p.mu * rate_ahead[r] + (1.0 - p.mu) * blend_rate[r]
        error[r] = rho_mu[r] - desired_pose[r]
        error_rate[r] = rho_mu_rate[r] - desired_rate[r]
    error[2] = math.atan2(math.sin(error[2]), math.cos(error[2]))
    for r in range(3):
        s_mu[r] = error_rate[r] + lam * error[r]  # (15)
        reference_rate[r] = desired_rate[r] - lam * error[r]
        reference_acceleration[r] = desired_acceleration[r] - lam * error_rate[r]
    # (13)-(14): nu = P rho', nu_r = P rho_r', nu_r' = P' rho_r' + P rho_r''
    body_rate_map_into(pose_ahead[2], rate_ahead[2], rate_map, rate_map_dot)
    for r in range(3):
        nu[r] = nu_r[r] = nu_r_dot[r] = 0.0
        for c in range(3):
            nu[r] += rate_map[r, c] * rate_ahead[c]
            nu_r[r] += rate_map[r, c] * reference_rate[c]
            nu_r_dot[r] += rate_map_dot[r, c] * reference_rate[c] + rate_map[r, c] * reference_acceleration[c]
    regressor_into(nu_r_dot, nu_r, nu, w)  # (16)
    a_hat = state[S_A_HAT:S_A_HAT + 4]
    for i in range(4):
        out[O_A_HAT + i] = a_hat[i]
    for i in range(friction.PARAMETERS):
        out[O_FRICTION + i] = theta_f[i]
    for r in range(3):
        wrench[r] = body_s[r] = 0.0
        for i in range(4):
            wrench[r] += w[r, i] * a_hat[i]
        for c in range(3):
            body_s[r] += rate_map[r, c] * s_mu[c]
    for r in range(3):  # (22): tau_hat = P^T W a_hat - K_d s_mu
        tau_hat[r] = 0.0
        for c in range(3):
            tau_hat[r] += rate_map[c, r] * wrench[c] - p.feedback[r, c] * s_mu[c]
    for arm in range(2):  # (8): tau_i = C_i J_itheta^T tau_hat, in joint order 1..6
        for k in range(3):
            torque = 0.0
            for r in range(3):
                torque += shared[arm, r, k] * tau_hat[r]
            tau[k if arm == 0 else 5 - k] = torque
    for i in range(friction.PARAMETERS):
        y[i] = 0.0
    for i in range(6):
        s_theta[i] = 0.0
    if p.adapt_friction:  # tau += Y_f theta_f_hat at the chosen joint rates
        if p.friction_regressor == friction.DESIRED:
            friction.joint_image(jacobians, desired_rate, regressor_rates)
        elif p.friction_regressor == friction.REFERENCE:
            friction.joint_image(jacobians, reference_rate, regressor_rates)
        else:
            for i in range(6):
                regressor_rates[i] = predicted[i]
        friction.regressor(regressor_rates, p.friction_velocity, y)
        friction.feedforward(theta_f, y, tau)
        friction.joint_image(jacobians, s_mu, s_theta)  # s_theta = G s_mu
    saturated = False
    for i in range(6):
        if abs(tau[i]) > p.torque_limit:
            saturated = True
        out[O_TAU + i] = min(max(tau[i], -p.torque_limit), p.torque_limit)
    for i in range(4):
        gradient[i] = 0.0
        for r in range(3):
            gradient[i] += w[r, i] * body_s[r]
    adapt(p, a_hat, gradient, saturated)  # (23)
    if p.adapt_friction and not (saturated and p.freeze_when_saturated):
        friction.adapt(theta_f, p.friction_gain, y, s_theta, p.period)  # (23)'s form for theta_f
    if delayed:
        remember(joint_rates, out[O_TAU:O_TAU + 6], previous, torques)
    state[S_SAMPLES] += 1.0
    for r in range(3):
        out[O_TAU_HAT + r] = tau_hat[r]
        out[O_DESIRED + r] = desired_now[0, r]
        out[O_RHO + r] = rho[r]
        out[O_RHO_RATE + r] = rho_rate[r]
        out[O_RHO_MU + r] = rho_mu[r]
        out[O_S_MU + r] = s_mu[r]
    out[O_SATURATED] = 1.0 if saturated else 0.0
    return OK


@njit(cache=True)
def law_step_packed(t, data, state, inputs, ideal_payload_sensor, out):
    """:func:`law_step` on the parameters :func:`pack` flattened into ``data``."""
    work = np.empty(work_size(int(data[0])))
    # work passed as itself, not borrowed: compiled code frees an array after its last use, so
    # a borrowed view alone would leave law_step writing into freed memory (plant.jit.borrowed)
    return law_step(t, unpack(data, True), borrowed(state), borrowed(inputs), ideal_payload_sensor, borrowed(out),
                    work)


@njit(cache=True)
def law_step_packed_into(t, data, state, inputs, ideal_payload_sensor, out, layout, target):
    """:func:`law_step_packed`, then ``target[i] = out[layout[i]]``: the outputs in a caller's
    layout (the controller FMU's), in the same call."""
    status = law_step_packed(t, data, state, inputs, ideal_payload_sensor, out)
    if status == OK:
        for i in range(layout.shape[0]):
            target[i] = out[layout[i]]
    return status


class Law:
    """The protocol of both implementations: state in one flat array, one sample per call."""

    def __init__(self, parameters: LawParameters, trajectory=None):
        self.parameters = parameters
        self.trajectory = CircleTrajectory() if trajectory is None else trajectory
        self.state = np.zeros(state_size(parameters))
        self.offsets = state_offsets(parameters)
        self.reset()

    def reset(self) -> None:
        self.state[:] = 0.0
        self.state[S_A_HAT:S_A_HAT + 4] = self.parameters.a_initial
        self.state[self.offsets["friction"]] = self.parameters.friction_initial

    @property
    def a_hat(self) -> np.ndarray:
        """A view of the state's a_hat."""
        return self.state[S_A_HAT:S_A_HAT + 4]

    @property
    def friction(self) -> np.ndarray:
        """A view of the state's theta_f_hat (Coulomb of joints 1..6, then viscous)."""
        return self.state[self.offsets["friction"]]

    @property
    def samples(self) -> int:
        return int(self.state[S_SAMPLES])

    def get_state(self) -> np.ndarray:
        return self.state.copy()

    def set_state(self, state) -> None:
        self.state[:] = state

    def step(self, t: float, inputs: np.ndarray, ideal_payload_sensor: bool, out: np.ndarray) -> int:
        """The sample at ``t`` on ``inputs`` (layout I_*) into ``out`` (layout O_*): OK or NOT_FINITE."""
        raise NotImplementedError

    def load_kernels(self, inputs: np.ndarray, out: np.ndarray, layout: np.ndarray, target: np.ndarray) -> None:
        """Load :meth:`step_into`'s compiled code for these arrays now, where there is any."""

    def step_into(self, t: float, inputs: np.ndarray, ideal_payload_sensor: bool, out: np.ndarray,
                  layout: np.ndarray, target: np.ndarray) -> int:
        """:meth:`step`, then ``target[:] = out[layout]`` where it succeeds."""
        status = self.step(t, inputs, ideal_payload_sensor, out)
        if status == OK:
            out.take(layout, out=target)
        return status


class CompiledLaw(Law):
    """The law as one numba call per sample (:func:`law_step_packed`); follows the CircleTrajectory."""

    def __init__(self, parameters: LawParameters, trajectory=None):
        super().__init__(parameters, trajectory)
        self._packed = pack(parameters)

    def step(self, t, inputs, ideal_payload_sensor, out):
        return law_step_packed(float(t), self._packed, self.state, inputs, bool(ideal_payload_sensor), out)

    def step_into(self, t, inputs, ideal_payload_sensor, out, layout, target):
        return law_step_packed_into(float(t), self._packed, self.state, inputs, bool(ideal_payload_sensor), out,
                                    layout, target)

    def load_kernels(self, inputs: np.ndarray, out: np.ndarray, layout: np.ndarray, target: np.ndarray) -> None:
        """Load :meth:`step_into`'s compiled code for these arrays now (from numba's cache, else
        compiling it): the first sample then takes as long as the others."""
        load(law_step_packed_into, 0.0, self._packed, self.state, inputs, True, out, layout, target)


class PythonLaw(Law):
    """The law equation by equation with numpy; follows any trajectory callable."""

    def step(self, t, inputs, ideal_payload_sensor, out):
        p = self.parameters
        if not np.isfinite(inputs[:I_POSE + (6 if ideal_payload_sensor else 0)]).all():
            return NOT_FINITE
        delayed = p.delay > 0.0
        now = self.trajectory(t)
        desired = self.trajectory(t + p.delay) if delayed else now  # rho_d at the instant the torques act
        previous, free = self.state[self.offsets["rates"]], self.state[self.offsets["free"]]
        torques = self.state[self.offsets["torques"]].reshape(HISTORY, 6)
        started = self.state[S_ESTIMATOR + E_STARTED] != 0.0
        joint_rates = inputs[I_OMEGA:I_OMEGA + 6].copy()
        theta, omega = arm_order(inputs[I_THETA:I_THETA + 6]), arm_order(joint_rates)
        rho, rho_rate = np.empty(3), np.empty(3)
        estimate(p.estimator, self.state[S_ESTIMATOR:], theta, omega, inputs[I_STRAIN:I_STRAIN + 8],
                 float(now.pose[2]), rho, rho_rate, np.empty(p.estimator.gauge_inverse.shape[0]),
                 np.empty(estimation.work_size(p.estimator.arms[0].tip_phi.shape[1])))
        if ideal_payload_sensor:
            rho, rho_rate = inputs[I_POSE:I_POSE + 3].copy(), inputs[I_RATE:I_RATE + 3].copy()
        # eqs. (6)-(7) with J_itheta(theta_i, q_i) ~ J_itheta(theta_i, 0)
        rigid = [self._rigid(arm, theta[arm], now.pose[2]) for arm in range(2)]
        shared = [share * jacobian for share, (_, jacobian) in zip(p.shares, rigid)]  # C_i J_itheta
        blend = sum(share * pose for share, (pose, _) in zip(p.shares, rigid))
        predicted, pose_ahead, rate_ahead = joint_rates, rho, rho_rate
        if delayed:  # the state at t + D (controller.prediction)
            if not started:
                previous[:] = joint_rates
            predicted = np.empty(6)
            predict_joint_rates(p.delay, p.period, p.filter_weight, p.inverse_inertia, p.transit, p.last,
                                joint_rates, previous, free, torques, predicted, np.empty(12))
            omega_ahead = arm_order(predicted)
            blend_rate = shared[0] @ omega_ahead[0] + shared[1] @ omega_ahead[1]
            blend = blend + 0.5 * p.delay * (shared[0] @ omega[0] + shared[1] @ omega[1] + blend_rate)
            pose_ahead = rho + p.delay * rho_rate + (desired.pose - now.pose - p.delay * now.rate)
            rate_ahead = rho_rate + (desired.rate - now.rate)
        else:
            blend_rate = shared[0] @ omega[0] + shared[1] @ omega[1]
        rho_mu = p.mu * pose_ahead + (1.0 - p.mu) * blend
        rho_mu_rate = p.mu * rate_ahead + (1.0 - p.mu) * blend_rate
        error = rho_mu - desired.pose  # rho_mu,d = rho_d (eq. 17 unused)
        error[2] = math.atan2(math.sin(error[2]), math.cos(error[2]))
        error_rate = rho_mu_rate - desired.rate
        s_mu = error_rate + p.lambda_gain * error  # (15)
        reference_rate = desired.rate - p.lambda_gain * error
        reference_acceleration = desired.acceleration - p.lambda_gain * error_rate
        rate_map, rate_map_dot = payload_model.body_rate_maps(pose_ahead[2], rate_ahead[2])
        nu = rate_map @ rate_ahead  # (13)
        nu_r = rate_map @ reference_rate
        nu_r_dot = rate_map_dot @ reference_rate + rate_map @ reference_acceleration  # (14)
        w = payload_model.regressor(nu_r_dot, nu_r, nu)  # (16)
        a_used = self.a_hat.copy()
        friction_used = self.friction.copy()
        tau_hat = rate_map.T @ w @ a_used - p.feedback @ s_mu  # (22)
        tau = np.concatenate((shared[0].T @ tau_hat, (shared[1].T @ tau_hat)[::-1]))  # (8), joints 1..6
        if p.adapt_friction:  # tau += Y_f theta_f_hat, Y_f = [diag(tanh(omega / v_s)), diag(omega)]
            jacobians = [jacobian for _, jacobian in rigid]
            regressor_rates = {friction.DESIRED: lambda: self._joint_image(jacobians, desired.rate),
                               friction.REFERENCE: lambda: self._joint_image(jacobians, reference_rate),
                               friction.MEASURED: lambda: predicted}[p.friction_regressor]()
            y = np.concatenate((np.tanh(regressor_rates / p.friction_velocity), regressor_rates))
            tau = tau + y[:6] * friction_used[:6] + y[6:] * friction_used[6:]
            s_theta = self._joint_image(jacobians, s_mu)  # G s_mu, the joint-space image of s_mu
        saturated = bool(np.any(np.abs(tau) > p.torque_limit))
        adapt(p, self.a_hat, w.T @ rate_map @ s_mu, saturated)  # (23)
        if p.adapt_friction and not (saturated and p.freeze_when_saturated):
            # (23)'s form for theta_f: theta_f_hat' = -Gamma_f Y_f^T s_theta, projected onto >= 0
            step = p.period * p.friction_gain * y * np.tile(s_theta, 2)
            self.friction[:] = np.maximum(friction_used - step, 0.0)
        applied = np.clip(tau, -p.torque_limit, p.torque_limit)
        if delayed:
            remember(joint_rates, applied, previous, torques)
        self.state[S_SAMPLES] += 1.0
        out[O_TAU:O_TAU + 6] = applied
        for offset, value in ((O_TAU_HAT, tau_hat), (O_DESIRED, now.pose), (O_RHO, rho),
                              (O_RHO_RATE, rho_rate), (O_RHO_MU, rho_mu), (O_S_MU, s_mu)):
            out[offset:offset + 3] = value
        out[O_A_HAT:O_A_HAT + 4] = a_used
        out[O_SATURATED] = float(saturated)
        out[O_FRICTION:O_FRICTION + friction.PARAMETERS] = friction_used
        return OK

    @staticmethod
    def _joint_image(jacobians, vector) -> np.ndarray:
        """J_itheta^-1 ``vector`` of both arms, as joints 1..6."""
        first, second = (np.linalg.solve(jacobian, vector) for jacobian in jacobians)
        return np.concatenate((first, second[::-1]))

    def _rigid(self, arm: int, theta, phi_reference: float):
        """The rigid arm's payload pose and J_itheta."""
        pose, jacobian = np.empty(3), np.empty((3, 3))
        n = self.parameters.estimator.arms[arm].tip_phi.shape[1]
        forward(self.parameters.estimator.arms[arm], theta, np.zeros(2 * n), False, float(phi_reference),
                pose, jacobian, np.empty((3, 2 * n)))
        return pose, jacobian


IMPLEMENTATIONS = {"python": PythonLaw, "compiled": CompiledLaw}
