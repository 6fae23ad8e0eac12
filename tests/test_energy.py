"""Energy: conserved without damping and torque; with torques, their work is the change."""

from __future__ import annotations

import numpy as np
import pytest
from coflex.plant import Plant, default_parameters
from coflex.plant.modal import modal_analysis

# The Rosenbrock-W integrator is L-stable and so slightly dissipative; its energy error
# scales with the tolerance (about 1e-5 per 1e-8 of rtol when all modes ring).
TIGHT = {"rtol": 1e-9, "atol_position": 1e-11, "atol_velocity": 1e-9}


@pytest.mark.parametrize("modes", [0, 2, 3])
def test_energy_is_conserved_without_damping_and_torque(modes):
    params = default_parameters(modes_per_beam=modes, damping_ratio=0.0, **TIGHT)
    plant = Plant(params)
    # perturbed along the three lowest elastic modes (joints free; in the plant's own chart),
    # 2 mm at the largest tip
    plant.reset(payload_rate=(0.05, -0.03, 0.1))
    if modes:
        shape = modal_analysis(params, "free").mode_shapes[:, :3].sum(axis=1)
        state = plant.get_state()
        state.z += shape * 2e-3 / np.max(np.abs(shape[3:]))
        plant.set_state(state)
    e0 = plant.energy()
    energies = []
    for _ in range(250):  # 5 s at 20 ms
        plant.step(0.02, np.zeros(6))
        energies.append(plant.energy())
    drift = np.max(np.abs(np.array(energies) - e0)) / e0
    assert drift < 1e-6
    assert np.max(np.abs(plant.outputs().strain)) > 0 or modes == 0


@pytest.mark.parametrize("modes", [0, 2])
def test_work_of_held_torques_equals_energy_change(modes):
    plant = Plant(default_parameters(modes_per_beam=modes, damping_ratio=0.0, **TIGHT))
    amplitude = np.array([0.5, -0.4, 0.2, -0.2, 0.4, -0.5])
    frequency = np.array([0.5, 0.7, 0.9, 1.1, 1.3, 1.5])
    e0 = plant.energy()
    work = 0.0
    theta = plant.outputs().theta
    for k in range(1000):  # 2 s at 2 ms, zero-order hold: work = tau . (theta_end - theta_start)
        tau = amplitude * np.sin(2 * np.pi * frequency * 0.002 * k)
        plant.step(0.002, tau)
        theta_next = plant.outputs().theta
        work += tau @ (theta_next - theta)
        theta = theta_next
    change = plant.energy() - e0
    assert work > 1e-3
    assert change == pytest.approx(work, rel=1e-6)


def test_damping_dissipates():
    plant = Plant(default_parameters(modes_per_beam=2))
    plant.reset(elastic=np.full(8, 2e-3))
    e0 = plant.energy()
    energies = []
    for _ in range(100):
        plant.step(0.01, np.zeros(6))
        energies.append(plant.energy())
    assert np.all(np.diff(energies) <= 1e-12 * e0)
    assert energies[-1] < 0.9 * e0
