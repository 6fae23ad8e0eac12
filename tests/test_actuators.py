"""The actuator model (plant.actuators) inside the plant: delay, friction, torque constants.

Truths: a transport delay is a time shift of the torque signal (the delayed plant equals an
ideal plant driven by the shifted signal); friction is a generalized force on the joint rates
that dissipates exactly its power (energy balance with the beams' damping off) and gives the
trajectory of an independent rigid closed-chain model (tests/reference/rigid_chain.py, written
from testbed.md alone) with the same friction law as its joint torque; integrated inside the
plant, the result does not depend on how long the held-torque steps are.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from coflex.plant import ActuatorModel, ParameterError, Plant, PlantState, default_parameters

from tests.reference.rigid_chain import RigidClosedChain

PERIOD = 0.002
AMPLITUDE = np.array([0.5, -0.4, 0.2, -0.2, 0.4, -0.5])
FREQUENCY = np.array([0.5, 0.7, 0.9, 1.1, 1.3, 1.5])


def command(k: int) -> np.ndarray:
    return AMPLITUDE * np.sin(2 * np.pi * FREQUENCY * PERIOD * k) + 0.3


def plant_with(actuators: ActuatorModel | None = None, **changes) -> Plant:
    return Plant(default_parameters(modes_per_beam=2, **changes), actuators)


@pytest.mark.parametrize("periods", [1, 2])
def test_a_whole_period_delay_is_the_torque_signal_shifted(periods):
    delayed = plant_with(ActuatorModel(delay=periods * PERIOD))
    ideal = plant_with()
    for k in range(150):
        delayed.step(PERIOD, command(k))
        ideal.step(PERIOD, command(k - periods) if k >= periods else np.zeros(6))
        if k % 50 == 49:
            np.testing.assert_allclose(delayed.outputs().theta, ideal.outputs().theta, rtol=0, atol=1e-12)
    np.testing.assert_allclose(delayed.get_state().applied, command(149 - periods + 1), atol=0)


def test_a_fractional_delay_switches_the_torque_inside_the_period():
    """0.3 periods: over each period the previous command acts for 0.3 T, then the new one."""
    delayed = plant_with(ActuatorModel(delay=0.3 * PERIOD))
    ideal = plant_with()
    for k in range(120):
        delayed.step(PERIOD, command(k))
        ideal.step(0.3 * PERIOD, command(k - 1) if k else np.zeros(6))
        ideal.step(0.7 * PERIOD, command(k))
    np.testing.assert_allclose(delayed.outputs().theta, ideal.outputs().theta, rtol=0, atol=1e-10)
    np.testing.assert_allclose(delayed.outputs().strain, ideal.outputs().strain, rtol=0, atol=1e-12)


def test_a_delay_longer_than_a_step_spans_several_steps():
    """Steps of a fifth of the delay: each command waits five steps, then acts."""
    delayed = plant_with(ActuatorModel(delay=5e-3))
    ideal = plant_with()
    for k in range(200):
        delayed.step(1e-3, command(k))
        ideal.step(1e-3, command(k - 5) if k >= 5 else np.zeros(6))
    np.testing.assert_allclose(delayed.outputs().theta, ideal.outputs().theta, rtol=0, atol=1e-12)
    assert delayed.get_state().pending.shape == (4, 7)  # the fifth acts from the end of this step


def test_torques_in_transit_are_part_of_the_state():
    plant = plant_with(ActuatorModel(delay=1.5 * PERIOD, coulomb_friction=0.1, viscous_friction=0.01))
    for k in range(40):
        plant.step(PERIOD, command(k))
    saved = plant.get_state()
    assert saved.pending.shape == (1, 7)  # the last command; the one before acts since half a period
    first = [plant.step(PERIOD, command(k)) or plant.outputs().theta for k in range(40, 80)]
    restored = PlantState.from_array(saved.to_array(), plant.dof)
    np.testing.assert_array_equal(restored.pending, saved.pending)
    np.testing.assert_array_equal(restored.applied, saved.applied)
    plant.set_state(restored)
    again = [plant.step(PERIOD, command(k)) or plant.outputs().theta for k in range(40, 80)]
    np.testing.assert_array_equal(np.array(first), np.array(again))


def test_torque_constant_errors_scale_the_applied_torques():
    errors = (0.1, 0.1, 0.1, -0.1, -0.1, -0.1)
    scaled = plant_with(ActuatorModel(torque_constant_error=errors))
    ideal = plant_with()
    for k in range(100):
        scaled.step(PERIOD, command(k))
        ideal.step(PERIOD, command(k) * (1.0 + np.array(errors)))
    np.testing.assert_allclose(scaled.outputs().theta, ideal.outputs().theta, rtol=0, atol=1e-12)


def friction_law(omega, coulomb, viscous, velocity):
    """testbed.md's joint friction, smoothed Coulomb plus viscous, on each relative joint rate."""
    return -(coulomb * np.tanh(np.asarray(omega) / velocity) + viscous * np.asarray(omega))


def test_friction_dissipates_exactly_its_power():
    """Beams undamped, no torques: dE/dt = sum_j tau_f,j omega_j, integrated along the run."""
    actuators = ActuatorModel(coulomb_friction=(0.1, 0.2, 0.05, 0.05, 0.2, 0.1), viscous_friction=0.01,
                              friction_velocity=1e-2)
    plant = plant_with(actuators, damping_ratio=0.0, rtol=1e-9, atol_position=1e-12, atol_velocity=1e-10)
    plant.reset(payload_rate=(0.05, -0.04, 0.3), elastic_rate=np.full(8, 0.01))
    dt = 2.5e-4
    energy = [plant.outputs().energy]
    power = [float(friction_law(plant.outputs().omega, actuators.coulomb, actuators.viscous, 1e-2)
                   @ plant.outputs().omega)]
    for _ in range(2000):  # 0.5 s: the joints slow down through their friction
        plant.step(dt, np.zeros(6))
        out = plant.outputs()
        energy.append(out.energy)
        power.append(float(friction_law(out.omega, actuators.coulomb, actuators.viscous, 1e-2) @ out.omega))
    power = np.array(power)
    dissipated = dt / 3.0 * (power[0] + power[-1] + 4 * power[1:-1:2].sum() + 2 * power[2:-1:2].sum())  # Simpson
    assert energy[-1] < 0.5 * energy[0]  # friction took a good part of it
    assert energy[-1] - energy[0] == pytest.approx(dissipated, rel=2e-4)


@pytest.mark.slow
def test_friction_matches_an_independent_rigid_chain_with_the_same_law():
    velocity = 1e-2
    coulomb = np.array([0.3, 0.2, 0.1, 0.1, 0.2, 0.3])
    viscous = np.array([0.02, 0.01, 0.01, 0.01, 0.01, 0.02])
    plant = Plant(default_parameters(modes_per_beam=0, rtol=1e-10, atol_position=1e-12, atol_velocity=1e-10),
                  ActuatorModel(coulomb_friction=tuple(coulomb), viscous_friction=tuple(viscous),
                                friction_velocity=velocity))
    plant.reset(payload_rate=(0.05, -0.08, 0.2))
    held = np.array([0.4, -0.3, 0.15, -0.1, 0.25, -0.35])
    out = plant.outputs()
    times = np.linspace(0.0, 0.8, 9)
    reference = RigidClosedChain()
    theta_ref, rate_ref = reference.simulate(
        out.theta, out.omega, lambda t, theta, rate: held + friction_law(rate, coulomb, viscous, velocity),
        0.8, times)
    signs = set()
    for k, t in enumerate(times[1:], start=1):
        while plant.time < t - 1e-12:
            plant.step(0.002, held)
            signs.update(np.sign(plant.outputs().omega).tolist())
        np.testing.assert_allclose(plant.outputs().theta, theta_ref[k], atol=2e-7)
        np.testing.assert_allclose(plant.outputs().omega, rate_ref[k], atol=2e-6)
    assert signs == {-1.0, 1.0}


def test_friction_is_integrated_inside_the_step_not_sampled():
    """The same held torque in steps of 2 ms or of 0.25 ms gives the same motion, to the
    integrator's tolerance (friction sampled at each step's start differs by 2e-3 rad here)."""
    actuators = ActuatorModel.testbed(delay=0.0, coulomb_friction=0.5)
    tight = {"rtol": 1e-9, "atol_position": 1e-12, "atol_velocity": 1e-10}
    long_steps, short_steps = plant_with(actuators, **tight), plant_with(actuators, **tight)
    for plant in (long_steps, short_steps):
        plant.reset(payload_rate=(0.02, 0.01, -0.05))
    tau = np.array([0.6, -0.5, 0.2, -0.2, 0.5, -0.6])
    for _ in range(100):
        long_steps.step(0.002, tau)
        for _ in range(8):
            short_steps.step(0.00025, tau)
    np.testing.assert_allclose(long_steps.outputs().theta, short_steps.outputs().theta, atol=2e-8)
    np.testing.assert_allclose(long_steps.outputs().omega, short_steps.outputs().omega, atol=5e-6)


def test_the_testbed_defaults_are_testbed_mds():
    model = ActuatorModel.testbed()
    assert model.delay == pytest.approx(0.002)
    np.testing.assert_array_equal(model.coulomb, np.full(6, 0.1))
    np.testing.assert_array_equal(model.viscous, np.full(6, 0.01))
    np.testing.assert_array_equal(model.torque_gains, np.ones(6))
    assert ActuatorModel.ideal().is_ideal and not model.is_ideal


@pytest.mark.parametrize("changes, message", [
    ({"delay": -0.001}, "delay = -0.001"),
    ({"delay": math.nan}, "delay = nan"),
    ({"delay": "2 ms"}, "delay = '2 ms'"),
    ({"delay": True}, "delay = True"),
    ({"coulomb_friction": -0.1}, "coulomb_friction = -0.1"),
    ({"viscous_friction": (0.01,) * 5}, "viscous_friction = "),
    ({"friction_velocity": 0.0}, "friction_velocity = 0.0"),
    ({"torque_constant_error": -1.0}, "torque_constant_error = -1.0"),
])
def test_bad_actuator_models_name_the_value(changes, message):
    with pytest.raises(ParameterError, match=message.replace("(", r"\(")):
        ActuatorModel(**changes)
