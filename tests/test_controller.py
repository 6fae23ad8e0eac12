"""The controller: trajectory, regressor, gains, load sharing, configuration errors."""

from __future__ import annotations

import numpy as np
import pytest
from coflex.controller import (
    CircleTrajectory,
    ConfigurationError,
    Controller,
    ControllerConfig,
    Measurements,
    payload_model,
)
from coflex.controller.config import IMPLEMENTATIONS, adaptation_gain, feedback_gain, true_payload_parameters
from coflex.plant import Plant, default_parameters

from tests.helpers import both_implementations, circle_pose, closed_loop_outputs, spatial_cross, spatial_mass_matrix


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
    ({"implementation": "compiled", "trajectory": lambda t: None},
     "the compiled implementation follows the CircleTrajectory only"),
    ({"estimator": "luenberger"}, "estimator = 'luenberger': expected one of ('observer', 'derivative')"),
    ({"observer_bandwidth_hz": 200.0}, ("observer_bandwidth_hz = 200.0: the observer cannot run at a sample "
                                        "period of 0.002 s with a bandwidth above 125 Hz")),
    ({"observer_bandwidth_hz": 30.0, "sample_period": 0.01}, "above 25 Hz"),
    ({"observer_bandwidth_hz": -1.0}, "observer_bandwidth_hz = -1.0: must be a finite number > 0"),
    ({"adaptation_bounds": ((0.0, 10.0), (-1, 1), (-1, 1), (0, 10))},
     "adaptation_bounds for m = (0.0, 10.0) exclude the payload's true m = 15.7"),
    ({"adaptation_bounds": ((0.0, 100.0), (1, -1), (-1, 1), (0, 10))}, "adaptation_bounds for c_x = (1.0, -1.0)"),
    ({"adaptation_bounds": ((0.0, 100.0),)}, "four (low, high) pairs"),
    ({"adaptation_bounds": ((1.0, 100.0), (-1, 1), (-1, 1), (0, 10)), "a_hat_initial": (0.0, 0.0, 0.0, 0.0)},
     "a_hat_initial for m = 0.0 lies outside adaptation_bounds (1.0, 100.0)"),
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
    from coflex.controller import ControllerError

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


COMPILED_CASES = {
    "adaptive, C1 = 0.3": {"mode": "adaptive", "load_share": 0.3},
    "pd, mu = 0.5": {"mode": "pd", "mu": 0.5},
    # a model of other than two modes per beam is unstable with the observer (coflex stability)
    "fixed, 3 modes in the model, derivative estimator": {"mode": "fixed", "modes_per_beam": 3,
                                                           "estimator": "derivative"},
    "fixed, rigid model, derivative estimator": {"mode": "fixed", "modes_per_beam": 0, "estimator": "derivative"},
    "adaptive, derivative estimator": {"mode": "adaptive", "estimator": "derivative", "load_share": 0.4},
    "adaptive, ideal payload sensor": {"mode": "adaptive", "ideal_payload_sensor": True, "load_share": 0.7},
    "adaptive, bounded and frozen when saturated": {
        "mode": "adaptive", "torque_limit": 1.0, "freeze_adaptation_when_saturated": True,
        "adaptation_bounds": ((0.0, 18.0), (-0.5, 0.5), (-0.5, 0.5), (0.0, 3.0))},
}
OUTPUT_FIELDS = ("tau", "tau_hat", "desired_pose", "estimated_pose", "estimated_rate", "mu_pose", "s_mu", "a_hat")


def assert_same_outputs(reference: list, compiled: list) -> None:
    """Each output of the compiled law within 1e-12 of its largest value over the run (a
    component that stays 0 must stay exactly 0); the same saturation and times."""
    assert [r.saturated for r in reference] == [c.saturated for c in compiled]
    assert [r.time for r in reference] == [c.time for c in compiled]
    for name in OUTPUT_FIELDS:
        expected = np.array([getattr(r, name) for r in reference])
        actual = np.array([getattr(c, name) for c in compiled])
        scale = np.abs(expected).max(axis=0)
        worst = np.abs(actual - expected).max(axis=0)
        assert np.all(worst <= 1e-12 * scale), (name, worst, scale)


@pytest.mark.parametrize("case", COMPILED_CASES)
def test_compiled_law_agrees_with_the_python_reference_along_a_closed_loop_run(case):
    """A second implementation: the numba law, fed each sample the measurements that the
    Python controller closing the loop receives, returns the same outputs to rounding over
    2 s (the accelerating half circle), from beams deformed at the start (so the first
    sample's filtered elastic rate is tested too); a state round trip (get_state /
    set_state) half way."""
    plant = Plant(default_parameters(modes_per_beam=2))
    plant.reset(elastic=1e-3 * np.array([1.0, -0.5, 0.8, 0.3, -1.0, 0.4, 0.6, -0.2]))
    assert np.abs(plant.outputs().strain).min() > 1e-6
    config = ControllerConfig(**COMPILED_CASES[case])
    outputs, (python, compiled) = both_implementations(plant, config, ideal_sensor=True)
    assert_same_outputs(*outputs)
    # at rest with deformed beams: the first sample's rate is 0 by definition (no sample before
    # it), the next ones are not (the observer predicts from the samples before: from the third)
    assert np.all(outputs[0][0].estimated_rate == 0.0)
    assert np.abs(outputs[0][2].estimated_rate).max() > 1e-4
    if config.mode == "adaptive":
        assert np.ptp(np.array([o.a_hat for o in outputs[0]]), axis=0).max() > 1e-3  # the adaptation moved
    else:
        assert np.all(np.array([o.a_hat for o in outputs[1]]) == outputs[1][0].a_hat)
    np.testing.assert_allclose(compiled.get_state(), python.get_state(), rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("trajectory_period", [4.0, 2.5])
def test_compiled_law_follows_every_phase_of_the_trajectory(trajectory_period):
    """Samples in every phase of the motion (the acceleration, the circles, the deceleration,
    the hold after 5 T) on the same measurements: both implementations alike."""
    plant = Plant(default_parameters(modes_per_beam=2))
    plant.reset(elastic=1e-3 * np.array([1.0, -0.5, 0.8, 0.3, -1.0, 0.4, 0.6, -0.2]),
                payload_rate=(0.05, -0.02, 0.1))
    out = plant.outputs()
    config = ControllerConfig(mode="adaptive", trajectory=CircleTrajectory(period=trajectory_period))
    python, compiled = Controller(config), Controller(config.replace(implementation="compiled"))
    outputs = ([], [])
    for t in np.arange(-0.5, 6.0, 0.25) * trajectory_period:
        state = python.get_state()
        state[4] = round(t / config.sample_period)  # the sample count: the controller's clock
        for controller, results in zip((python, compiled), outputs):
            controller.set_state(state)
            for k in range(3):
                measurements = Measurements(out.theta + 1e-3 * k, out.omega, out.strain * (1 + k))
                results.append(controller.step(measurements))
    assert_same_outputs(*outputs)
    times = [o.time for o in outputs[0]]
    assert min(times) < 0 < trajectory_period < max(times) and max(times) > 5 * trajectory_period


@pytest.mark.parametrize("implementation", IMPLEMENTATIONS)
def test_ideal_payload_sensor_refuses_missing_or_non_finite_values_without_touching_the_state(implementation):
    from coflex.controller import ControllerError

    plant = Plant(default_parameters(modes_per_beam=2))
    out = plant.outputs()
    controller = Controller(ControllerConfig(ideal_payload_sensor=True, implementation=implementation))
    controller.step(Measurements(out.theta, out.omega, out.strain, out.payload_pose, out.payload_rate))
    saved = controller.get_state()
    with pytest.raises(ConfigurationError, match="carry no payload_pose / payload_rate"):
        controller.step(Measurements(out.theta, out.omega, out.strain))
    rate = out.payload_rate.copy()
    rate[2] = np.inf
    with pytest.raises(ControllerError, match="non-finite payload_rate"):
        controller.step(Measurements(out.theta, out.omega, out.strain, out.payload_pose, rate))
    np.testing.assert_array_equal(controller.get_state(), saved)


BOUNDS = ((0.0, 18.0), (-0.5, 0.5), (-0.5, 0.5), (0.0, 3.0))


@pytest.mark.parametrize("implementation", IMPLEMENTATIONS)
def test_projection_keeps_a_hat_in_its_bounds(implementation):
    """a_hat never leaves the bounds, and one is reached where the paper's law alone crosses it."""
    config = ControllerConfig(adaptation_bounds=BOUNDS, implementation=implementation)
    a_hat = np.array([o.a_hat for o in closed_loop_outputs(config)])
    low, high = np.array(BOUNDS).T
    assert np.all(a_hat >= low) and np.all(a_hat <= high)
    assert np.sum(a_hat[:, 0] == high[0]) > 10
    free = np.array([o.a_hat for o in closed_loop_outputs(config.replace(adaptation_bounds=None))])
    assert free[:, 0].max() > high[0]


@pytest.mark.parametrize("implementation", IMPLEMENTATIONS)
def test_no_adaptation_step_follows_a_saturated_sample(implementation):
    config = ControllerConfig(torque_limit=1.0, freeze_adaptation_when_saturated=True, implementation=implementation)
    outputs = closed_loop_outputs(config)
    saturated = [k for k, o in enumerate(outputs[:-1]) if o.saturated]
    moving = [k for k, o in enumerate(outputs[:-1]) if not o.saturated and np.any(outputs[k + 1].a_hat != o.a_hat)]
    assert len(saturated) > 10 and len(moving) > 10
    for k in saturated:
        np.testing.assert_array_equal(outputs[k + 1].a_hat, outputs[k].a_hat)
