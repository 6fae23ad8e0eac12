"""The rigid limit (0 modes per beam) against an independent rigid closed-chain model.

The reference (tests/reference/rigid_chain.py) was written from testbed.md alone: joint
coordinates, Lagrange's equations with numerically differentiated Jacobians and Christoffel
symbols, loop closure by multipliers. The plant uses minimal coordinates instead: the payload
pose or three joint angles of the loop (its chart), the other angles in closed form.
"""

from __future__ import annotations

import numpy as np
import pytest
from coflex.plant import Plant, default_parameters

from tests.reference.rigid_chain import RigidClosedChain


@pytest.fixture(scope="module")
def reference():
    return RigidClosedChain()


@pytest.fixture
def rigid_plant():
    return Plant(default_parameters(modes_per_beam=0, rtol=1e-10, atol_position=1e-12,
                                    atol_velocity=1e-10))


@pytest.mark.parametrize("seed", range(4))
def test_accelerations_match(reference, rigid_plant, seed):
    rng = np.random.default_rng(seed)
    pose = np.array([-0.3, 0.75, 0.0]) + rng.uniform([-0.15, -0.15, -0.3], [0.15, 0.15, 0.3])
    rate = rng.normal(scale=[0.3, 0.3, 1.0])
    tau = rng.normal(scale=3.0, size=6)
    rigid_plant.reset(payload_pose=pose, payload_rate=rate)
    out = rigid_plant.outputs()
    np.testing.assert_allclose(out.theta, reference.joint_angles(pose), atol=1e-12)
    np.testing.assert_allclose(reference.payload_velocity(out.theta, out.omega), rate, atol=1e-9)
    joint_acceleration = reference.acceleration(out.theta, out.omega, tau)
    payload_acceleration = reference.payload_acceleration(out.theta, out.omega, tau)
    kinetic = reference.kinetic_energy(out.theta, out.omega)
    # in every chart z'' holds the payload's (chart 0) or the independent joints' accelerations
    for pivot in (0, 1, 2, 3, 4, 5, 6):
        rigid_plant.set_chart(pivot)
        if pivot == 0:
            expected = payload_acceleration
        else:
            expected = joint_acceleration[[j - 1 for j in rigid_plant.chart.independent_joints]]
        actual = rigid_plant.acceleration(tau)[0:3]
        np.testing.assert_allclose(actual, expected, rtol=1e-6, atol=1e-6 * np.max(np.abs(expected)))
        assert rigid_plant.energy() == pytest.approx(kinetic, rel=1e-8)


def test_trajectories_match(reference, rigid_plant):
    amplitude = np.array([0.5, -0.4, 0.2, -0.2, 0.4, -0.5])
    frequency = np.array([0.5, 0.7, 0.9, 1.1, 1.3, 1.5])
    rigid_plant.reset(payload_rate=(0.02, -0.05, 0.1))
    out = rigid_plant.outputs()

    def torque(t, theta=None, theta_dot=None):
        return amplitude * np.cos(2 * np.pi * frequency * t)

    times = np.linspace(0.0, 1.0, 11)
    theta_ref, _ = reference.simulate(out.theta, out.omega, torque, 1.0, times)
    # the plant holds torques over each step: use short steps, compare at 0.1 s marks
    dt = 1e-4
    for k, t in enumerate(times[1:], start=1):
        while rigid_plant.time < t - 1e-12:
            rigid_plant.step(dt, torque(rigid_plant.time + 0.5 * dt))
        np.testing.assert_allclose(rigid_plant.outputs().theta, theta_ref[k], atol=2e-7)
