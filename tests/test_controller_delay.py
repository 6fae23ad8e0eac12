"""The controller's compensation of the actuators' transport delay (ControllerConfig.actuation_delay)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from coflex.controller import ConfigurationError, Controller, ControllerConfig, Measurements
from coflex.controller import prediction
from coflex.controller.config import IMPLEMENTATIONS, MAX_PREDICTED_PERIODS
from coflex.fmus import controller_fmu
from coflex.fmus.build import build_fmus
from coflex.fmus.master import CoSimulation
from coflex.plant import ActuatorModel, Plant, default_parameters

from coflex.closed_loop import run_closed_loop, scenario_config
from tests.helpers import DEFORMED, both_implementations, closed_loop_outputs
from tests.test_controller import assert_same_outputs



@pytest.mark.parametrize("delay, message", [
    (-0.002, "actuation_delay = -0.002: must be a finite number of seconds >= 0"),
    (math.nan, "actuation_delay = nan: must be a finite number of seconds >= 0"),
    (math.inf, "actuation_delay = inf: must be a finite number of seconds >= 0"),
    ("0.004", "actuation_delay = '0.004': must be a finite number of seconds >= 0"),
    (True, "actuation_delay = True: must be a finite number of seconds >= 0"),
    (0.0201, (f"actuation_delay = 0.0201 s: the controller predicts at most {MAX_PREDICTED_PERIODS} sample "
              "periods ahead (0.02 s at a sample period of 0.002 s)")),
])
def test_a_bad_actuation_delay_is_refused_naming_the_value_and_what_is_allowed(delay, message):
    with pytest.raises(ConfigurationError) as info:
        ControllerConfig(actuation_delay=delay)
    assert message in str(info.value)
    assert isinstance(info.value, ValueError)


def test_the_longest_delay_follows_the_sample_period():
    ControllerConfig(actuation_delay=MAX_PREDICTED_PERIODS * 0.002)  # the longest allowed
    expected = "at most 10 sample periods ahead .0.01 s at a sample period of 0.001"
    with pytest.raises(ConfigurationError, match=expected):
        ControllerConfig(actuation_delay=0.011, sample_period=0.001, observer_bandwidth_hz=20.0)
    with pytest.raises(ConfigurationError, match="prediction_filter_hz = 0.0: must be a finite number > 0"):
        ControllerConfig(actuation_delay=0.004, prediction_filter_hz=0.0)


@pytest.mark.parametrize("periods", [1.0, 2.0, 2.6, 7.3, MAX_PREDICTED_PERIODS])
def test_the_prediction_is_exact_for_joints_that_are_inertias_under_a_steady_load(periods):
    """Joints with the controller's I^-1 and a constant outside acceleration g: omega' =
    I^-1 tau(t - D) + g, written here with the torques' absolute schedule (a torque given at
    t_j acts over [t_j + D, t_(j+1) + D), as the plant's actuator model applies it). Once the
    filtered g has settled, the predicted rates are the true omega(t_k + D)."""
    h = 0.002
    delay = periods * h
    rng = np.random.default_rng(7)
    root = rng.normal(size=(6, 6))
    inverse_inertia = root @ root.T + 6.0 * np.eye(6)  # symmetric positive definite, 1/(kg m^2)
    load = rng.normal(size=6)
    given = rng.normal(size=(400, 6))  # the torque given at each sample

    def rate(t):
        starts = np.arange(400) * h + delay  # torque j acts over [t_j + D, t_(j+1) + D)
        acting = np.maximum(0.0, np.minimum(starts + h, t) - np.maximum(starts, 0.0))
        return 0.3 + load * t + inverse_inertia @ (acting @ given)

    transit = prediction.torque_weights(delay, h, 0.0, delay)
    last = prediction.torque_weights(delay, h, -h, 0.0)
    weight = prediction.filter_weight(h, 20.0)
    previous, free = rate(0.0).copy(), np.zeros(6)
    torques = np.zeros((prediction.HISTORY, 6))
    predicted = np.empty(6)
    for k in range(300):
        omega = rate(k * h)
        prediction.predict_joint_rates(delay, h, weight, inverse_inertia, transit, last, omega, previous,
                                       free, torques, predicted, np.empty(12))
        if k >= 250:
            truth = rate(k * h + delay)
            np.testing.assert_allclose(predicted, truth, rtol=0, atol=1e-9 * np.abs(truth).max())
        prediction.remember(omega, given[k], previous, torques)
    np.testing.assert_allclose(transit.sum(), delay, rtol=1e-12)  # the windows hold every torque once
    np.testing.assert_allclose(last.sum(), h, rtol=1e-12)


def test_a_vanishing_delay_tends_to_the_papers_law():
    """The predicted law is continuous in the delay: 1 ns of delay gives the undelayed torques to
    well within the torques' resolution (1e-3 N m), 0 s exactly the paper's law."""
    paper = closed_loop_outputs(ControllerConfig(), ActuatorModel(), 300)
    tiny = closed_loop_outputs(ControllerConfig(actuation_delay=1e-9), ActuatorModel(delay=1e-9), 300)
    worst = max(np.abs(a.tau - b.tau).max() for a, b in zip(paper, tiny))
    assert 0.0 < worst < 1e-5


@pytest.mark.parametrize("implementation", IMPLEMENTATIONS)
def test_state_round_trip_with_a_delay_repeats_the_output(implementation):
    plant = Plant(default_parameters(modes_per_beam=2), ActuatorModel(delay=0.004))
    controller = Controller(ControllerConfig(actuation_delay=0.004, implementation=implementation))
    for _ in range(50):
        out = plant.outputs()
        plant.step(0.002, controller.step(Measurements(out.theta, out.omega, out.strain)).tau)
    saved = controller.get_state()
    out = plant.outputs()
    first = controller.step(Measurements(out.theta, out.omega, out.strain))
    controller.set_state(saved)
    again = controller.step(Measurements(out.theta, out.omega, out.strain))
    np.testing.assert_array_equal(first.tau, again.tau)
    memory = controller.law.offsets["torques"]
    assert np.abs(saved[memory]).max() > 0.0  # the torques in transit are part of the state


@pytest.mark.parametrize("delay, load_share", [(0.004, 0.5), (0.003, 0.3)])
def test_compiled_law_with_a_delay_agrees_with_the_python_reference(delay, load_share):
    """As tests/test_controller.py's check of the undelayed law: the numba law, fed each sample
    the measurements the Python controller closing the loop receives, gives the same outputs
    to rounding over 2 s, with a state round trip half way."""
    plant = Plant(default_parameters(modes_per_beam=2), ActuatorModel(delay=delay))
    plant.reset(elastic=DEFORMED)
    config = ControllerConfig(actuation_delay=delay, load_share=load_share)
    outputs, (python, compiled) = both_implementations(plant, config)
    assert_same_outputs(*outputs)
    state, reference = compiled.get_state(), python.get_state()
    assert np.abs(state - reference).max() <= 1e-12 * np.abs(reference).max()


def test_controller_fmu_takes_the_delay_parameters_with_the_configurations_defaults():
    defaults = ControllerConfig()
    for name in ("actuation_delay", "prediction_filter_hz"):
        assert controller_fmu.default(name) == getattr(defaults, name)
    slave = controller_fmu.Controller(instance_name="controller")
    slave.actuation_delay, slave.prediction_filter_hz = 0.004, 15.0
    config = slave.config()
    assert (config.actuation_delay, config.prediction_filter_hz) == (0.004, 15.0)
    slave.actuation_delay = 0.1
    assert not slave.do_step(0.0, 0.002)  # refused, the log names the value


@pytest.fixture(scope="module")
def fmus(tmp_path_factory):
    return build_fmus(tmp_path_factory.mktemp("fmus"))


@pytest.mark.slow  # compiling the FMUs' bundled kernels takes about 3 minutes on a shared machine
def test_the_fmus_with_both_options_equal_the_direct_loop_and_restore_their_state(fmus, tmp_path):
    """Controller.fmu's actuation_delay and adapt_friction against Plant.fmu's actuator model (2
    periods, friction): the co-simulation follows the direct loop with the same settings, and a
    checkpoint restored repeats it (the controller's state holds the torques in transit)."""
    plant = {"actuator_model": True, "actuation_delay": 0.004, "coulomb_friction": 0.2,
             "viscous_friction": 0.01}
    controller = {"mode": "adaptive", "actuation_delay": 0.004, "adapt_friction": True}
    simulation = CoSimulation(fmus, parameters={"Plant": plant, "Controller": controller}, cache=tmp_path)
    simulation.run(0.2)
    checkpoint = simulation.checkpoint()
    first = simulation.run(1.0).table.copy()
    simulation.restore(checkpoint)
    again = simulation.run(1.0).table
    simulation.terminate()
    for name in first.dtype.names:
        np.testing.assert_array_equal(first[name], again[name])
    config = scenario_config("adaptive", implementation="compiled", actuation_delay=0.004,
                             adapt_friction=True)
    direct = run_closed_loop(config, stop_time=1.0, actuators=ActuatorModel(delay=0.004, coulomb_friction=0.2,
                                                                            viscous_friction=0.01))
    pose = np.column_stack([first[f"Plant.payload_{k}"] for k in ("x", "y", "phi")])
    np.testing.assert_allclose(pose, direct.payload_pose, rtol=0, atol=1e-9)
    paper = run_closed_loop(scenario_config("adaptive", implementation="compiled"), stop_time=1.0,
                            actuators=ActuatorModel(delay=0.004, coulomb_friction=0.2, viscous_friction=0.01))
    assert np.abs(paper.payload_pose - direct.payload_pose).max() > 1e-5  # the options acted


