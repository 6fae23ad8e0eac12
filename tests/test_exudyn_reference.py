"""The flexible plant against an independent Exudyn model of the chain, driven by joint torques.

The reference (tests/reference/exudyn_chain.py) was written from testbed.md alone, by a
helper that had not read the plant: geometrically exact ANCF cable elements for the beams
(4 per beam, converged to 1e-9 m), rigid rotor and stator bodies, revolute joints closing the
loop through the payload, Exudyn's generalized-alpha integrator at 0.4 ms. The plant uses
2 assumed modes per beam in minimal coordinates. Both run 2 s of bench_plant.py's cos torque
profile (A_n cos(2 pi f_n t), held over each 2 ms period) from testbed.md's initial
configuration, undamped: the two damping laws differ by construction (the plant's modal
ratio, the reference's stiffness-proportional one), which alone moves the payload by 3e-5 m.
"""

from __future__ import annotations

import numpy as np
import pytest
from coflex.plant import Plant, default_parameters

from tests.reference import exudyn_chain

DURATION = 2.0
PERIOD = 0.002


@pytest.fixture(scope="module")
def reference():
    return exudyn_chain.simulate(DURATION, PERIOD, damping_ratio=0.0)


def test_the_payload_follows_an_independent_exudyn_model_over_two_driven_seconds(reference):
    plant = Plant(default_parameters(damping_ratio=0.0))
    poses = [plant.outputs().payload_pose.copy()]
    for k in range(round(DURATION / PERIOD)):
        plant.step(PERIOD, exudyn_chain.torque_profile(k * PERIOD))  # the reference's own input
        poses.append(plant.outputs().payload_pose.copy())
    ours = np.array(poses)
    theirs = np.asarray(reference["payload_pose"])
    assert theirs.shape == ours.shape
    travel = np.max(np.hypot(*(ours[:, :2] - ours[0, :2]).T))
    assert travel > 0.01  # m (measured: 1.2 cm), against which the agreement below is 1e-4
    distance = np.hypot(*(ours[:, :2] - theirs[:, :2]).T)
    assert distance.max() < 5e-6  # m (measured: 1.8e-6)
    assert np.max(np.abs(ours[:, 2] - theirs[:, 2])) < 1e-5  # rad (measured: 3.0e-6 of a 0.05 rad turn)
