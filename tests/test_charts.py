"""The plant's coordinate charts: their bookkeeping, the packed model, states without a chart."""

from __future__ import annotations

import numpy as np
import pytest
from coflex.plant import (
    Chart,
    ConfigurationError,
    ParameterError,
    Plant,
    PlantState,
    chain,
    default_parameters,
)


def _same(a, b, path="chain"):
    if isinstance(a, tuple):
        assert type(a) is type(b) and len(a) == len(b), path
        for k, (x, y) in enumerate(zip(a, b)):
            _same(x, y, f"{path}.{getattr(a, '_fields', range(len(a)))[k]}")
    elif isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray) and a.shape == b.shape, path
        np.testing.assert_array_equal(a, b, err_msg=path)
    else:
        assert a == b, path


@pytest.mark.parametrize("modes", [0, 2, 3])
def test_the_packed_model_unpacks_to_the_same_named_tuples(modes):
    limits = tuple((-3.0 + 0.1 * j, 3.0 - 0.1 * j) for j in range(6))
    plant = Plant(default_parameters(modes_per_beam=modes, joint_limits=limits))
    model = chain.chain_model(plant.model, limits, 1e4, 20.0, np.arange(6) * 0.1)
    _same(model, chain.unpack(chain.pack(model)))


def test_charts_name_their_coordinates():
    assert Chart(0, 1, -1).coordinates == ("payload_x", "payload_y", "payload_phi")
    assert Chart(0, 1, -1).dependent_joints == (1, 2, 3, 4, 5, 6)
    expected = {1: (3, 4, 5), 2: (4, 5, 6), 3: (1, 5, 6), 4: (1, 2, 6), 5: (1, 2, 3), 6: (2, 3, 4)}
    for pivot, independent in expected.items():
        chart = Chart(pivot, 1)
        assert chart.independent_joints == independent
        assert set(chart.dependent_joints) == set(range(1, 7)) - set(independent)
        assert pivot in chart.dependent_joints
        assert chart.coordinates == tuple(f"theta_{j}" for j in independent)


def test_the_plant_starts_in_the_payload_chart_with_the_testbed_elbows():
    plant = Plant()
    params = plant.parameters
    assert plant.chart == Chart(0, int(params.elbow_signs[0]), int(params.elbow_signs[1]))
    np.testing.assert_array_equal(plant.get_state().z[0:3], params.initial_payload_pose)
    assert plant.coordinate_names()[:4] == ["payload_x", "payload_y", "payload_phi", "q_B1_1"]


def test_a_state_without_its_chart_is_in_the_current_one():
    """As a linearization builds states: PlantState(time, z, z', step) from get_state()'s."""
    plant = Plant()
    plant.set_chart(5)
    state = plant.get_state()
    perturbed = state.z.copy()
    perturbed[0] += 1e-6
    plant.set_state(PlantState(state.time, perturbed, state.z_rate, state.step_size))
    assert plant.chart == state.chart
    assert plant.outputs().theta[0] == pytest.approx(state.z[0] + 1e-6, abs=1e-15)
    with pytest.raises(ParameterError, match="cannot be serialized"):
        PlantState(state.time, perturbed, state.z_rate, state.step_size).to_array()
    with pytest.raises(ParameterError, match="expected Chart"):
        plant.set_state(PlantState(state.time, perturbed, state.z_rate, state.step_size, chart=Chart(7, 1)))


def test_acceleration_and_outputs_agree_in_every_chart():
    """One physical state in all seven charts: the same joint rates and energy, and z'' that
    maps to the same joint accelerations (finite differences of the joint angles)."""
    plant = Plant(default_parameters(modes_per_beam=2))
    plant.reset(elastic=np.linspace(-2e-3, 2e-3, 8), payload_rate=(0.05, -0.02, 0.1))
    tau = np.array([0.5, -0.4, 0.2, -0.2, 0.4, -0.5])
    reference = None
    for pivot in range(7):
        plant.set_chart(pivot)
        state = plant.get_state()
        jacobian = plant.joint_jacobian()
        accel = plant.acceleration(tau)
        h = 1e-5  # theta'' = d/dt (J z') along the motion, by central differences in time
        rates = []
        for sign in (1, -1):
            plant.set_state(PlantState(state.time, state.z + sign * h * state.z_rate + 0.5 * h * h * accel,
                                       state.z_rate + sign * h * accel, state.step_size, chart=state.chart))
            rates.append(plant.outputs().omega)
        plant.set_state(state)
        joint_acceleration = (rates[0] - rates[1]) / (2 * h)
        out = plant.outputs()
        np.testing.assert_allclose(jacobian @ state.z_rate, out.omega, atol=1e-13)
        if reference is None:
            reference = (out, joint_acceleration)
        np.testing.assert_allclose(out.omega, reference[0].omega, atol=1e-12)
        assert out.energy == pytest.approx(reference[0].energy, rel=1e-12)
        np.testing.assert_allclose(joint_acceleration, reference[1], rtol=1e-5, atol=1e-5 * np.max(np.abs(reference[1])))


def test_a_chart_through_a_flat_pivot_is_refused():
    plant = Plant(default_parameters(modes_per_beam=0))
    model = plant.model
    reach = model.geometry[0, :3].sum() + model.geometry[1, :3].sum()  # arm 1 exactly stretched
    wrist_3 = reach * np.array([np.cos(1.2), np.sin(1.2)])
    phi = 0.3
    plant.reset(payload_pose=(wrist_3[0] - model.payload[4] * np.cos(phi),
                              wrist_3[1] - model.payload[4] * np.sin(phi), phi))
    with pytest.raises(ConfigurationError, match="singular here"):
        plant.set_chart(2)
    with pytest.raises(ConfigurationError, match="singular here"):
        plant.set_chart(0)
