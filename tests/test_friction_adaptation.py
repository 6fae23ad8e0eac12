"""The adapted joint friction (ControllerConfig.adapt_friction): regressor, gain rule,
projection, both implementations, Controller.fmu's parameters, and the goals in closed loop."""

from __future__ import annotations

import numpy as np
import pytest
from coflex.controller import ConfigurationError, Controller, ControllerConfig, payload_model
from coflex.controller import friction
from coflex.controller.config import FRICTION_REGRESSORS, true_payload_parameters
from coflex.fmus import controller_fmu
from coflex.plant import ActuatorModel, Plant, default_parameters, testbed

from coflex.closed_loop import run_scenario
from tests.helpers import DEFORMED, both_implementations, circle_pose, closed_loop_outputs
from tests.test_controller import assert_same_outputs



@pytest.mark.parametrize("changes, message", [
    ({"friction_regressor": "actual"},
     "friction_regressor = 'actual': expected one of ('desired', 'reference', 'measured')"),
    ({"friction_velocity": 0.0}, "friction_velocity = 0.0 rad/s: must be a finite number > 0"),
    ({"friction_adaptation_rate": -1.0}, "friction_adaptation_rate = -1.0: must be a finite number >= 0"),
    ({"friction_adaptation_gain": (1.0,) * 6},
     "friction_adaptation_gain = (1.0, 1.0, 1.0, 1.0, 1.0, 1.0): twelve"),
    ({"friction_initial": (-0.1,) + (0.0,) * 11}, "friction_initial = (-0.1, 0.0"),
    ({"adapt_friction": "yes"}, "adapt_friction = 'yes': expected True or False"),
])
def test_bad_friction_settings_are_refused_naming_them(changes, message):
    with pytest.raises(ConfigurationError) as info:
        ControllerConfig(**changes)
    assert message in str(info.value)


def test_the_feedforward_at_the_plants_coefficients_cancels_the_plants_friction():
    """Y_f(omega) theta_f is the torque the plant's actuator model takes away (its own law)."""
    rng = np.random.default_rng(3)
    coulomb, viscous = rng.uniform(0.05, 0.5, 6), rng.uniform(0.0, 0.05, 6)
    model = ActuatorModel(coulomb_friction=tuple(coulomb), viscous_friction=tuple(viscous))
    for omega in (rng.normal(scale=0.3, size=6), rng.normal(scale=2e-3, size=6)):
        y, tau = np.empty(12), np.zeros(6)
        friction.regressor(omega, model.friction_velocity, y)
        friction.feedforward(np.concatenate((coulomb, viscous)), y, tau)
        np.testing.assert_allclose(tau + model.friction_torque(omega), 0.0, atol=1e-14)


def test_friction_gain_follows_the_documented_rule():
    """Gamma_f,jj = 4 Omega_c T / G_f,jj, G_f = int_0^T Y_f^T K_theta^-1 Y_f dt, recomputed here
    with the rigid plant's own d theta / d rho (6 x 3, the chart of the payload pose) along
    tests.helpers' circle, finite-difference rates and the trapezoidal rule."""
    shares = (0.25, 0.75)
    config = ControllerConfig(adapt_friction=True, load_share=shares[0])
    gamma = Controller(config).parameters.friction_gain
    plant = Plant(default_parameters(modes_per_beam=0))
    assert plant.coordinate_names()[0].startswith("payload")
    compliance = np.linalg.inv(4.0 * payload_model.mass_matrix(true_payload_parameters()))  # K_d^-1
    period, velocity = 4.0, testbed.FRICTION_VELOCITY
    times = np.linspace(0.0, period, 801)
    g = np.zeros(12)
    for k, t in enumerate(times):
        step = 1e-5
        rate = (circle_pose(t + step) - circle_pose(t - step)) / (2 * step)
        plant.reset(payload_pose=circle_pose(t))
        joints = plant.joint_jacobian()  # d theta / d rho
        omega = joints @ rate
        image = joints @ compliance @ joints.T  # G K_d^-1 G^T, divided by C_i per arm below
        weight = (0.5 if k in (0, len(times) - 1) else 1.0) * (times[1] - times[0])
        for j in range(6):
            c_inverse = image[j, j] / shares[0 if j < 3 else 1]
            g[j] += weight * np.tanh(omega[j] / velocity) ** 2 * c_inverse
            g[6 + j] += weight * omega[j] ** 2 * c_inverse
    np.testing.assert_allclose(gamma, 4.0 * 4.0 * period / g, rtol=3e-3)
    slower = Controller(config.replace(friction_adaptation_rate=1.0)).parameters.friction_gain
    np.testing.assert_allclose(slower, gamma / 4.0, rtol=1e-12)


@pytest.mark.parametrize("regressor", FRICTION_REGRESSORS)
def test_the_projection_keeps_the_friction_estimates_non_negative(regressor):
    """On frictionless joints the unprojected law would take some coefficients below 0."""
    config = ControllerConfig(adapt_friction=True, friction_regressor=regressor, implementation="compiled")
    estimates = np.array([o.friction for o in closed_loop_outputs(config, ActuatorModel())])
    assert estimates.min() == 0.0
    assert np.sum(estimates[1:] == 0.0) > 100  # held at 0 at times
    assert estimates.max() > 1e-3  # and moving at others


def test_without_adapt_friction_nothing_is_fed_forward_or_adapted():
    config = ControllerConfig(friction_initial=(0.3,) * 12, friction_adaptation_gain=(100.0,) * 12)
    outputs = closed_loop_outputs(config, ActuatorModel(coulomb_friction=0.2), samples=200)
    np.testing.assert_array_equal(np.array([o.friction for o in outputs]), 0.0)
    paper = closed_loop_outputs(ControllerConfig(), ActuatorModel(coulomb_friction=0.2), samples=200)
    np.testing.assert_array_equal(np.array([o.tau for o in outputs]), np.array([o.tau for o in paper]))


@pytest.mark.parametrize("changes", [
    {"friction_regressor": "desired"},
    {"friction_regressor": "reference", "mode": "fixed", "load_share": 0.3},
    {"friction_regressor": "measured", "actuation_delay": 0.002},
    {"friction_regressor": "desired", "torque_limit": 1.0, "freeze_adaptation_when_saturated": True},
])
def test_compiled_law_with_adapted_friction_agrees_with_the_python_reference(changes):
    """The Python controller closes the loop over 2 s on joints with friction; the numba law,
    fed the same measurements, gives the same outputs and friction estimates to rounding, with a
    state round trip (get_state / set_state) half way."""
    delay = changes.get("actuation_delay", 0.0)
    joints = ActuatorModel(delay=delay, coulomb_friction=0.2, viscous_friction=0.01)
    plant = Plant(default_parameters(modes_per_beam=2), joints)
    plant.reset(elastic=DEFORMED)
    config = ControllerConfig(adapt_friction=True, **changes)
    outputs, (python, compiled) = both_implementations(plant, config)
    assert_same_outputs(*outputs)
    reference, estimates = (np.array([o.friction for o in run]) for run in outputs)
    assert np.abs(estimates - reference).max() <= 1e-12 * np.abs(reference).max()
    assert np.ptp(reference, axis=0).max() > 1e-2  # the estimates moved


def test_controller_fmu_takes_the_friction_parameters_with_the_configurations_defaults():
    defaults = ControllerConfig()
    names = ("adapt_friction", "friction_regressor", "friction_velocity", "friction_adaptation_rate")
    for name in names:
        assert controller_fmu.default(name) == getattr(defaults, name)
    slave = controller_fmu.Controller(instance_name="controller")
    for name, value in zip(names, (True, "reference", 2e-3, 2.0)):
        setattr(slave, name, value)
    config = slave.config()
    assert tuple(getattr(config, name) for name in names) == (True, "reference", 2e-3, 2.0)


# The goals themselves, over ten noise seeds: tests/test_ten_seeds.py. Here, with one seed,
# that they discriminate.
@pytest.fixture(scope="module")
def frictionless():
    return run_scenario("adaptive", "testbed", seed=0, actuators=ActuatorModel()).metrics()


@pytest.mark.slow
def test_without_friction_adaptation_the_quarter_goal_is_missed(frictionless):
    """The goal discriminates: the paper's law on joints with 0.2 N m of Coulomb friction."""
    joints = ActuatorModel(coulomb_friction=0.2, viscous_friction=0.01)
    plain = run_scenario("adaptive", "testbed", seed=0, actuators=joints).metrics()
    assert plain["rms_position_error_mm"] > 1.25 * frictionless["rms_position_error_mm"]
    m_free = frictionless["final_a_hat"][0]
    assert abs(plain["final_a_hat"][0] - m_free) > 0.25 * m_free
