"""The stepping interface: rollback, failures that keep the state, bad input, the integrator."""

from __future__ import annotations

import re

import numpy as np
import pytest
from coflex.plant import (
    ActuatorModel,
    ParameterError,
    Plant,
    PlantState,
    StepError,
    default_parameters,
    integrator,
)

from tests.test_full_stretch import drive_into_the_mechanism_singularity

AMPLITUDE = np.array([0.5, -0.4, 0.2, -0.2, 0.4, -0.5])
FREQUENCY = np.array([0.5, 0.7, 0.9, 1.1, 1.3, 1.5])


def _run(plant, steps, start=0):
    for k in range(start, start + steps):
        plant.step(0.002, AMPLITUDE * np.sin(2 * np.pi * FREQUENCY * 0.002 * k))
    return plant.outputs()


def test_set_state_repeats_a_run_bit_for_bit(plant2):
    _run(plant2, 50)
    saved = plant2.get_state()
    first = _run(plant2, 100, start=50)
    plant2.set_state(saved)
    again = _run(plant2, 100, start=50)
    for name in ("theta", "omega", "strain", "payload_pose", "payload_rate"):
        np.testing.assert_array_equal(getattr(first, name), getattr(again, name))
    assert first.time == again.time


def test_state_round_trips_through_a_flat_array(plant2):
    _run(plant2, 20)
    state = plant2.get_state()
    restored = PlantState.from_array(state.to_array(), plant2.dof)
    np.testing.assert_array_equal(restored.z, state.z)
    np.testing.assert_array_equal(restored.z_rate, state.z_rate)
    np.testing.assert_array_equal(restored.counters, state.counters)
    assert restored.step_size == state.step_size and restored.time == state.time
    assert restored.chart == state.chart
    with pytest.raises(ParameterError, match="expected"):
        PlantState.from_array(np.zeros(5), plant2.dof)


def test_a_step_that_cannot_succeed_raises_and_keeps_the_state():
    # a joint-space PD pulls the chain onto the line through the shoulders, where it loses mobility
    plant, before, info = drive_into_the_mechanism_singularity(modes=0)
    assert isinstance(info.value, StepError)
    assert info.value.time == pytest.approx(before.time)
    after = plant.get_state()
    np.testing.assert_array_equal(after.z, before.z)
    np.testing.assert_array_equal(after.z_rate, before.z_rate)
    assert after.time == before.time and after.chart == before.chart
    for part in ("counters", "linear", "applied", "pending"):  # the failed attempt's work undone too
        np.testing.assert_array_equal(getattr(after, part), getattr(before, part), err_msg=part)
    assert np.all(np.isfinite(plant.outputs().theta))


@pytest.mark.parametrize("dt, tau, message", [
    (0.0, np.zeros(6), "dt = 0.0"),
    (-1e-3, np.zeros(6), "dt = -0.001"),
    (float("nan"), np.zeros(6), "dt = nan"),
    (1e-3, np.zeros(5), "tau has 5 values: expected 6"),
    (1e-3, [0, 0, np.inf, 0, 0, 0], "tau = "),
    (1e-3, np.array([0.0, 0.0, 0.0, np.nan, 0.0, 0.0]), "tau = [0.0, 0.0, 0.0, nan, 0.0, 0.0]: every value must be finite"),
])
def test_bad_step_input_names_the_value(plant2, dt, tau, message):
    with pytest.raises(ParameterError, match=re.escape(message)):
        plant2.step(dt, tau)
    assert plant2.time == 0.0


def test_a_torque_that_is_not_finite_leaves_a_delayed_plant_as_it_was():
    """The torques in transit too: a NaN given to a plant with a transport delay is refused
    before it joins them, and the next steps equal a plant that never saw it."""
    plants = [Plant(actuators=ActuatorModel(delay=0.003)) for _ in range(2)]
    for plant in plants:
        plant.step(0.002, np.full(6, 0.2))
    before = plants[0].get_state()
    with pytest.raises(ParameterError, match="every value must be finite"):
        plants[0].step(0.002, np.array([0.1, np.inf, 0.0, 0.0, 0.0, 0.0]))
    after = plants[0].get_state()
    np.testing.assert_array_equal(after.pending, before.pending)
    np.testing.assert_array_equal(after.applied, before.applied)
    for plant in plants:
        for _ in range(3):
            plant.step(0.002, np.full(6, -0.1))
    np.testing.assert_array_equal(plants[0].get_state().z, plants[1].get_state().z)


@pytest.mark.parametrize("actuators", [ActuatorModel.ideal(), ActuatorModel.testbed()], ids=["ideal", "testbed"])
def test_a_step_writes_the_signals_the_plant_reports_after_it(actuators):
    """``step(dt, tau, signals)`` (one compiled call, the FMU's) against ``step`` then
    ``signals()``: the same bits at every step, with the actuators' delay and friction too; a
    vector that does not fit is refused, naming its shape, before anything is stepped."""
    stepped, read = Plant(actuators=actuators), Plant(actuators=actuators)
    out = np.full(28, np.nan)
    for k in range(60):
        tau = AMPLITUDE * np.sin(2 * np.pi * FREQUENCY * 0.002 * k)
        stepped.step(0.002, tau, out)
        read.step(0.002, tau)
        np.testing.assert_array_equal(out.view(np.int64), read.signals().view(np.int64))
    for bad in (np.zeros(27), np.zeros(28, dtype=np.float32), np.zeros(56)[::2], [0.0] * 28):
        with pytest.raises(ParameterError, match="expected a writable float64 vector of 28"):
            stepped.step(0.002, np.zeros(6), bad)
    assert stepped.time == pytest.approx(0.12)


def test_a_long_delay_holds_every_torque_in_transit_and_applies_each_on_time():
    """A transport delay of five periods (the torques in transit outgrow the plant's first
    room for them): the delayed plant's run equals an undelayed plant given the same torques
    five periods later, period by period."""
    delayed, direct = Plant(actuators=ActuatorModel(delay=0.01)), Plant()
    torques = [AMPLITUDE * np.sin(2 * np.pi * FREQUENCY * 0.002 * k) for k in range(60)]
    for k, tau in enumerate(torques):
        delayed.step(0.002, tau)
        direct.step(0.002, torques[k - 5] if k >= 5 else np.zeros(6))
        np.testing.assert_allclose(delayed.get_state().z, direct.get_state().z, rtol=0, atol=1e-12)
    assert len(delayed.get_state().pending) == 4  # the last four given; the fifth acts from now on


def test_rosenbrock_coefficients_satisfy_the_order_conditions():
    """Hairer and Wanner's order conditions of Rosenbrock methods, from the tableau."""
    gamma = integrator.GAMMA
    beta = integrator.ALPHA + integrator.GAMMA_MATRIX - np.diag(np.full(4, gamma))
    alpha_sums = integrator.ALPHA.sum(axis=1)
    beta_sums = beta.sum(axis=1)
    for b, order in ((integrator.B, 3), (integrator.B_HAT, 2)):
        assert b.sum() == pytest.approx(1.0, abs=1e-14)
        assert b @ beta_sums == pytest.approx(0.5 - gamma, abs=1e-14)
        if order == 3:
            assert b @ alpha_sums**2 == pytest.approx(1.0 / 3.0, abs=1e-14)
            assert b @ beta @ beta_sums == pytest.approx(1.0 / 6.0 - gamma + gamma**2, abs=1e-14)


@pytest.mark.parametrize("exponential", [False, True])
def test_error_falls_with_the_tolerance(exponential):
    """The Rosenbrock-W method's error falls with its tolerance (its steps are tolerance-limited
    here). The exponential step takes each 2 ms interval whole (it cannot take longer: the
    torques change) and is then already below the looser tolerances: there its error must be
    no larger than the Rosenbrock-W method's at the same tolerance; both below 1e-9 at 1e-9."""
    def final_pose(rtol, exponential_step):
        plant = Plant(default_parameters(modes_per_beam=2, rtol=rtol, atol_position=rtol * 1e-2,
                                         atol_velocity=rtol, exponential_step=exponential_step))
        return _run(plant, 500).payload_pose

    reference = final_pose(1e-11, False)
    errors = {}
    for method in {False, exponential}:
        errors[method] = [np.max(np.abs(final_pose(rtol, method) - reference)) for rtol in (1e-5, 1e-7, 1e-9)]
    if not exponential:
        assert errors[False][0] > errors[False][1] > errors[False][2]
    else:
        assert errors[True][0] <= errors[False][0] and errors[True][1] <= errors[False][1]
    assert errors[exponential][2] < 1e-9
