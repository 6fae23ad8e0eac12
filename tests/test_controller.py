"""The controller: trajectory, regressor, gains, load sharing, configuration errors."""

from __future__ import annotations

import numpy as np
import pytest

from controller import (
    CircleTrajectory,
    ConfigurationError,
    Controller,
    ControllerConfig,
    Measurements,
    payload_model,
)
from controller.config import IMPLEMENTATIONS, adaptation_gain, feedback_gain, true_payload_parameters
from plant import Plant, default_parameters
from tests.conftest import circle_pose, spatial_cross, spatial_mass_matrix


def _spatial(a, nu_dot, nu_r, nu):
    """M nu_dot + nu_r^(x) M nu with the paper's 6-D definitions, planar components kept."""
    big_m = spatial_mass_matrix(a)

    def six(n):
        return np.array([n[0], n[1], 0.0, 0.0, 0.0, n[2]])

    full = big_m @ six(nu_dot) + spatial_cross(six(nu_r)) @ big_m @ six(nu)
    return full[[0, 1, 5]]


def test_trajectory_is_continuous_and_ends_at_rest_where_it_started():
    trajectory = CircleTrajectory()
    period = trajectory.period
    for t in (period, 4 * period, 5 * period):
        before, after = trajectory.angle(t - 1e-9), trajectory.angle(t + 1e-9)
        np.testing.assert_allclose(before, after, atol=1e-6)
    start, end = trajectory(0.0), trajectory(5 * period)
    np.testing.assert_allclose(end.pose, start.pose, atol=1e-12)
    for state in (start, end):
        np.testing.assert_allclose(state.rate, 0.0, atol=1e-12)
        np.testing.assert_allclose(state.acceleration, 0.0, atol=1e-12)
    for t in np.linspace(0, 5 * period, 41):
        np.testing.assert_allclose(trajectory(t).pose, circle_pose(t), atol=1e-12)
    # rates are the derivatives of the pose
    for t in (1.3, 7.7, 17.2):
        h = 1e-6
        numeric = (trajectory(t + h).pose - trajectory(t - h).pose) / (2 * h)
        np.testing.assert_allclose(trajectory(t).rate, numeric, atol=1e-7)
        numeric = (trajectory(t + h).rate - trajectory(t - h).rate) / (2 * h)
        np.testing.assert_allclose(trajectory(t).acceleration, numeric, atol=1e-6)


def test_regressor_reproduces_the_rigid_body_equation():
    rng = np.random.default_rng(3)
    for _ in range(50):
        a = rng.normal(size=4)
        nu_dot, nu_r, nu = rng.normal(size=(3, 3))
        np.testing.assert_allclose(payload_model.regressor(nu_dot, nu_r, nu) @ a,
                                   _spatial(a, nu_dot, nu_r, nu), atol=1e-12)
        np.testing.assert_allclose(nu @ payload_model.cross(nu), 0.0, atol=1e-12)


def test_adaptation_gain_follows_the_documented_rule():
    trajectory = CircleTrajectory()
    feedback = feedback_gain(4.0)
    gamma = adaptation_gain(trajectory, 4.0, feedback)
    # the rule recomputed here with the trapezoidal rule and finite-difference rates
    times = np.linspace(0.0, trajectory.period, 4001)
    g = np.zeros(4)
    for k, t in enumerate(times):
        pose, h = circle_pose(t), 1e-5
        rate = (circle_pose(t + h) - circle_pose(t - h)) / (2 * h)
        acc = (circle_pose(t + h) - 2 * pose + circle_pose(t - h)) / h**2
        w = payload_model.regressor(acc, rate, rate)  # phi = 0: P = 1
        weight = (0.5 if k in (0, len(times) - 1) else 1.0) * (times[1] - times[0])
        k_inv = np.linalg.inv(feedback)
        g[:3] += weight * np.diag(w.T @ k_inv @ w)[:3]
        g[3] += weight * (np.hypot(acc[0], acc[1]) / 0.299) ** 2 * k_inv[2, 2]
    np.testing.assert_allclose(gamma, 4 * 4.0 * 4.0 / g, rtol=2e-3)
    assert np.all(np.isfinite(gamma)) and np.all(gamma > 0)


def test_feedback_gain_is_omega_c_times_payload_mass_matrix():
    np.testing.assert_allclose(feedback_gain(4.0), 4.0 * payload_model.mass_matrix(true_payload_parameters()))


@pytest.mark.parametrize("implementation", IMPLEMENTATIONS)
@pytest.mark.parametrize("load_share", [0.1, 0.25, 0.5, 0.8])
def test_joint_torques_realize_the_task_space_force(load_share, implementation):
    plant = Plant(default_parameters(modes_per_beam=0))
    plant.reset(payload_pose=(-0.25, 0.8, 0.05))
    out = plant.outputs()
    controller = Controller(ControllerConfig(mode="fixed", load_share=load_share, implementation=implementation))
    command = controller.step(Measurements(out.theta, out.omega, out.strain))
    assert not command.saturated
    # virtual power: the generalized force on rho of the joint torques is (d theta / d rho)^T tau
    jacobian = plant.joint_jacobian()[:, 0:3]
    np.testing.assert_allclose(jacobian.T @ command.tau, command.tau_hat, rtol=1e-9, atol=1e-12)
    # and each arm delivers its share: C1 tau_hat through joints 1-3, C2 tau_hat through 6-4
    arm_1, arm_2 = [0, 1, 2], [5, 4, 3]
    np.testing.assert_allclose(jacobian[arm_1].T @ command.tau[arm_1], load_share * command.tau_hat,
                               rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(jacobian[arm_2].T @ command.tau[arm_2], (1 - load_share) * command.tau_hat,
                               rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("changes, message", [
    ({"load_share": 1.0}, "load_share (C1) = 1.0"),
    ({"load_share": 0.0}, "load_share (C1) = 0.0"),
    ({"mu": 1.0}, "mu = 1.0"),
    ({"omega_c": -4.0}, "omega_c = -4.0"),
    ({"sample_period": 0.0}, "sample_period = 0.0"),
    ({"mode": "lqr"}, "mode = 'lqr'"),
    ({"adaptation_gain": (1.0, -1.0, 1.0, 1.0)}, "adaptation_gain"),
    ({"implementation": "cython"}, "implementation = 'cython': expected one of ('python', 'compiled')"),
    ({"implementation": "compiled", "trajectory": lambda t: None}, "the compiled implementation follows the "
                                                                    "CircleTrajectory only"),
])
def test_bad_configuration_is_rejected(changes, message):
    with pytest.raises(ConfigurationError) as info:
        ControllerConfig(**changes)
    assert message in str(info.value)
    assert isinstance(info.value, ValueError)


@pytest.mark.parametrize("implementation", IMPLEMENTATIONS)
def test_state_round_trip_repeats_the_output(implementation):
    plant = Plant(default_parameters(modes_per_beam=2))
    controller = Controller(ControllerConfig(implementation=implementation))
    for _ in range(20):
        out = plant.outputs()
        plant.step(0.002, controller.step(Measurements(out.theta, out.omega, out.strain)).tau)
    saved = controller.get_state()
    out = plant.outputs()
    first = controller.step(Measurements(out.theta, out.omega, out.strain))
    controller.set_state(saved)
    again = controller.step(Measurements(out.theta, out.omega, out.strain))
    np.testing.assert_array_equal(first.tau, again.tau)
    np.testing.assert_array_equal(first.a_hat, again.a_hat)
    assert np.any(first.a_hat != 0.0)  # the adaptation has moved


@pytest.mark.parametrize("implementation", IMPLEMENTATIONS)
def test_non_finite_measurements_are_refused_without_touching_the_state(implementation):
    from controller import ControllerError

    plant = Plant(default_parameters(modes_per_beam=2))
    out = plant.outputs()
    controller = Controller(ControllerConfig(implementation=implementation))
    controller.step(Measurements(out.theta, out.omega, out.strain))
    saved = controller.get_state()
    strain = out.strain.copy()
    strain[3] = np.nan
    with pytest.raises(ControllerError, match="non-finite strain"):
        controller.step(Measurements(out.theta, out.omega, strain))
    np.testing.assert_array_equal(controller.get_state(), saved)


def test_compiled_law_agrees_with_the_python_reference_along_a_closed_loop_run():
    """A second implementation: the numba law, fed each sample the measurements that the
    Python controller closing the loop receives, and given that controller's state every
    100 samples, returns the same outputs to rounding (1e-12 of each signal's largest value), across
    the acceleration, the circles and a state round trip (get_state / set_state)."""
    plant = Plant(default_parameters(modes_per_beam=2))
    config = ControllerConfig(mode="adaptive", load_share=0.3)
    reference = Controller(config)
    compiled = Controller(config.replace(implementation="compiled"))
    fields = ("tau", "tau_hat", "desired_pose", "estimated_pose", "estimated_rate", "mu_pose", "s_mu", "a_hat")
    rows = {f: ([], []) for f in fields}
    for k in range(2500):  # 5 s: the accelerating half circle and the first full circle
        if k % 100 == 0:
            compiled.set_state(reference.get_state())
        out = plant.outputs()
        measurements = Measurements(out.theta, out.omega, out.strain)
        first, second = reference.step(measurements), compiled.step(measurements)
        assert first.saturated == second.saturated and first.time == second.time
        for f in fields:
            rows[f][0].append(getattr(first, f))
            rows[f][1].append(getattr(second, f))
        plant.step(0.002, first.tau)
    for f in fields:
        expected, actual = np.array(rows[f][0]), np.array(rows[f][1])
        scale = np.abs(expected).max(axis=0)  # per component; a component that stays 0 must stay exactly 0
        worst = np.abs(actual - expected).max(axis=0)
        assert np.all(worst <= 1e-12 * scale), (f, worst, scale)
    assert np.ptp(np.array(rows["a_hat"][0]), axis=0).max() > 1e-3  # the adaptation moved
    np.testing.assert_allclose(compiled.get_state(), reference.get_state(), rtol=1e-9, atol=1e-12)
