"""Full stretch: the plant follows either arm through its fully stretched elbow and back.

The mechanism is not singular where one arm is stretched; only the plant's coordinates can
be. Truths: the rigid closed chain in joint coordinates with Lagrange multipliers
(tests/reference/rigid_chain.py, written without reading the plant), which has no
singularity there; the physics invariants (energy, work); and the one configuration where
the chain does lose mobility (all six joints on one line), which must stop the plant with
an error naming both arms and their angles.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import pytest

from plant import Chart, ConfigurationError, MechanismSingularityError, Plant, StepError, default_parameters
from tests.reference.rigid_chain import RigidClosedChain

TIGHT = {"rtol": 1e-10, "atol_position": 1e-12, "atol_velocity": 1e-10, "atol_joint_rate": 1e-10}
ELBOW = {1: 2, 2: 5}  # each arm's elbow joint
STRETCH_TORQUE = 12.0  # N m on the elbow: opens it through full stretch, then closes it again
HALF_PERIOD = 0.75  # s, each of the two phases


def stretch_torque(arm: int, t: float) -> np.ndarray:
    """Torques (joints 1..6) that carry ``arm``'s elbow from its initial side through full
    stretch and back within 1.5 s from testbed.md's initial configuration at rest: one sine
    period opening the elbow, one closing it."""
    tau = np.zeros(6)
    opening = 1.0 if arm == 2 else -1.0  # arm 2's theta_5 starts negative, arm 1's theta_2 positive
    if t < HALF_PERIOD:
        phase = np.sin(2 * np.pi * t / HALF_PERIOD)
    elif t < 2 * HALF_PERIOD:
        phase = -np.sin(2 * np.pi * (t - HALF_PERIOD) / HALF_PERIOD)
    else:
        phase = 0.0
    tau[ELBOW[arm] - 1] = opening * STRETCH_TORQUE * phase
    return tau


def wrapped(angle):
    return np.angle(np.exp(1j * np.asarray(angle)))


class Passage(NamedTuple):
    """One run of the stretch profile, plant and reference side by side every 0.1 s."""

    outputs: list  # the plant's PlantOutputs
    theta_reference: np.ndarray
    theta_rate_reference: np.ndarray
    elbow: np.ndarray  # the stretched arm's elbow angle after every plant step
    energy_change: np.ndarray
    work: np.ndarray  # of the held torques


@pytest.fixture(scope="module")
def reference():
    return RigidClosedChain()


@pytest.fixture(scope="module", params=[1, 2], ids=["arm 1", "arm 2"])
def rigid_passage(request, reference):
    """The rigid plant and the reference along the stretch profile, sampled every 0.1 s."""
    arm = request.param
    plant = Plant(default_parameters(modes_per_beam=0, damping_ratio=0.0, **TIGHT))
    start = plant.outputs()
    times = np.linspace(0.0, 2 * HALF_PERIOD, 16)
    theta_ref, theta_dot_ref = reference.simulate(start.theta, start.omega,
                                                  lambda t, theta, theta_dot: stretch_torque(arm, t),
                                                  times[-1], times)
    dt = 1e-4  # the plant holds each torque over a step: the midpoint value, short steps
    outputs, energy_change, work = [start], [0.0], [0.0]
    theta, e0, w = start.theta, plant.energy(), 0.0
    elbow = [start.theta[ELBOW[arm] - 1]]
    for t in times[1:]:
        while plant.time < t - 1e-12:
            tau = stretch_torque(arm, plant.time + 0.5 * dt)
            plant.step(dt, tau)
            out = plant.outputs()
            w += tau @ wrapped(out.theta - theta)  # exact for a held torque
            theta = out.theta
            elbow.append(theta[ELBOW[arm] - 1])
        outputs.append(plant.outputs())
        energy_change.append(plant.energy() - e0)
        work.append(w)
    return Passage(outputs, theta_ref, theta_dot_ref, np.array(elbow), np.array(energy_change), np.array(work))


def test_the_profile_carries_the_elbow_through_full_stretch_and_back(rigid_passage):
    elbow = rigid_passage.elbow
    start_side = np.sign(elbow[0])
    crossings = np.count_nonzero(np.diff(np.sign(elbow)) != 0)
    assert crossings >= 2, "the elbow must pass full stretch and come back"
    assert np.max(-start_side * elbow) > np.radians(15), "well past full stretch"
    assert np.sign(elbow[-1]) == start_side


def test_rigid_passage_matches_the_joint_coordinate_reference(rigid_passage, reference):
    """To 1e-6 rad and 1e-6 m at every 0.1 s mark, both arms' angles and the payload pose."""
    p = rigid_passage
    for out, expected, expected_rate in zip(p.outputs, p.theta_reference, p.theta_rate_reference):
        np.testing.assert_allclose(wrapped(out.theta - expected), 0.0, atol=1e-6)
        pose = reference.payload_pose(expected)
        np.testing.assert_allclose(out.payload_pose[:2], pose[:2], atol=1e-6)
        assert abs(wrapped(out.payload_pose[2] - pose[2])) < 1e-6
        np.testing.assert_allclose(out.omega, expected_rate, atol=1e-5)


def test_energy_through_the_passage_is_the_work_done_and_the_reference_energy(rigid_passage, reference):
    p = rigid_passage
    assert np.max(np.abs(p.work)) > 0.5  # J: the torques do real work
    np.testing.assert_allclose(p.energy_change, p.work, atol=1e-6 * np.max(np.abs(p.work)))
    expected = [reference.kinetic_energy(theta, theta_rate)
                for theta, theta_rate in zip(p.theta_reference, p.theta_rate_reference)]
    np.testing.assert_allclose([out.energy for out in p.outputs], expected, rtol=0, atol=1e-6 * max(expected))


def test_the_loop_stays_closed_through_the_passage(rigid_passage):
    assert max(np.max(np.abs(out.closure_error)) for out in rigid_passage.outputs) < 1e-12


def test_the_chart_follows_arm_2_through_its_stretch():
    """The plant starts in the payload chart, leaves it before arm 2's stretch degenerates it,
    comes back once both elbows are bent again, and the run repeats bit for bit from a state
    saved just before the change."""
    plant = Plant(default_parameters(modes_per_beam=2))
    assert plant.chart.pivot == 0 and plant.coordinate_names()[:3] == ["payload_x", "payload_y", "payload_phi"]
    np.testing.assert_array_equal(plant.get_state().z[0:3], plant.parameters.initial_payload_pose)
    states, outputs = [], []
    for k in range(750):
        states.append(plant.get_state())
        plant.step(0.002, stretch_torque(2, (k + 0.5) * 0.002))
        outputs.append(plant.outputs())
    states.append(plant.get_state())
    charts = [s.chart for s in states]
    changes = [k for k in range(1, len(charts)) if charts[k] != charts[k - 1]]
    assert len(changes) >= 2 and charts[changes[0]].pivot != 0 and charts[-1].pivot == 0
    # where it left the payload chart, arm 2's elbow (joint 5) was near full stretch; theta_5 crosses 0
    assert abs(outputs[changes[0] - 1].theta[4]) < np.radians(20)
    assert np.count_nonzero(np.diff(np.sign([o.theta[4] for o in outputs]))) >= 2
    change = changes[0]
    plant.set_state(states[change - 5])
    for k in range(change - 5, change + 20):
        plant.step(0.002, stretch_torque(2, (k + 0.5) * 0.002))
        np.testing.assert_array_equal(plant.outputs().theta, outputs[k].theta)
        np.testing.assert_array_equal(plant.outputs().strain, outputs[k].strain)
    assert plant.get_state().chart == states[change + 20].chart


def test_energy_is_conserved_through_a_free_passage_of_the_stretch():
    """No torque, no damping, three modes ringing: the payload's initial rate carries arm 2
    through full stretch (a chart change on the way); the energy drifts by less than 1e-6."""
    params = default_parameters(modes_per_beam=3, damping_ratio=0.0, rtol=1e-9, atol_position=1e-11,
                                atol_velocity=1e-9, atol_joint_rate=1e-9)
    plant = Plant(params)
    plant.reset(elastic=np.full(12, 1e-3), payload_rate=(0.25, 0.15, -0.3))
    e0 = plant.energy()
    drift, elbow = 0.0, []
    for _ in range(100):  # 2 s at 20 ms
        plant.step(0.02, np.zeros(6))
        drift = max(drift, abs(plant.energy() - e0) / e0)
        elbow.append(plant.outputs().theta[4])
    assert np.count_nonzero(np.diff(np.sign(elbow))) >= 1, "arm 2 passed full stretch"
    assert plant.counters["chart_changes"] >= 1
    assert drift < 1e-6


def test_set_chart_changes_coordinates_not_the_state():
    plant = Plant(default_parameters(modes_per_beam=2))
    plant.reset(elastic=np.linspace(-2e-3, 2e-3, 8), payload_rate=(0.05, -0.02, 0.1))
    before = plant.outputs()
    for pivot in (1, 2, 3, 4, 6, 5, 0):
        plant.set_chart(pivot)
        out = plant.outputs()
        assert plant.chart.pivot == pivot
        assert tuple(plant.coordinate_names()[:3]) == Chart(pivot, 1).coordinates
        np.testing.assert_allclose(out.theta, before.theta, atol=1e-13)
        np.testing.assert_allclose(out.omega, before.omega, atol=1e-12)
        assert out.energy == pytest.approx(before.energy, rel=1e-12)


# -- where the chain does lose mobility ---------------------------------------------------------

def collinear_parameters(modes: int):
    """The testbed with joint 6 moved along the base line so that both arms, stretched along
    the x axis, hold the payload on that line: all six joints on one line."""
    model = Plant(default_parameters(modes_per_beam=0)).model
    lengths = model.geometry[:, 0] + model.geometry[:, 1] + model.geometry[:, 2]  # B1, B2, B5, B4
    base_6 = lengths[0] + lengths[1] - 2 * model.payload[4] - lengths[2] - lengths[3]
    pose = (lengths[0] + lengths[1] - model.payload[4], 0.0, 0.0)
    return default_parameters(modes_per_beam=modes, base_joint_6=(base_6, 0.0)), pose


def drive_into_the_mechanism_singularity(modes: int):
    """A joint-space PD pulls the chain from near the collinear configuration into it.
    Returns the plant, its state before the failing step and pytest's ExceptionInfo."""
    params, pose = collinear_parameters(modes)
    plant = Plant(params)
    plant.reset(payload_pose=(pose[0] - 0.03, 0.02, 0.0))
    target = np.array([0.0, 0.0, np.pi, 0.0, 0.0, 0.0])  # arm 1 out along x, back along the payload
    with pytest.raises(StepError) as info:
        for _ in range(5000):
            out = plant.outputs()
            before = plant.get_state()
            plant.step(0.002, -20.0 * wrapped(out.theta - target) - 2.0 * out.omega)
    return plant, before, info


@pytest.mark.parametrize("modes", [0, 2])
def test_the_chain_losing_mobility_stops_the_step_naming_both_arms(modes):
    plant, before, info = drive_into_the_mechanism_singularity(modes)
    error = info.value
    assert isinstance(error, MechanismSingularityError)
    text = str(error)
    assert "loses mobility" in text and "arm 1 (theta_1, theta_2, theta_3)" in text
    assert "arm 2 (theta_6, theta_5, theta_4)" in text and "the state is kept" in text
    np.testing.assert_allclose(wrapped(error.theta - [0, 0, np.pi, 0, 0, 0]), 0.0, atol=np.radians(0.5))
    assert np.max(np.abs(error.turning_sines)) < 2e-3
    np.testing.assert_array_equal(plant.get_state().z, before.z)
    assert plant.time == before.time


def test_a_collinear_configuration_is_refused_at_reset():
    params, pose = collinear_parameters(0)
    plant = Plant(params)
    with pytest.raises(ConfigurationError, match="loses mobility: its six joints lie on one line"):
        plant.reset(payload_pose=pose)
    plant.reset(payload_pose=(pose[0] - 0.03, 0.0, 0.0))  # near it, with bent elbows: mobile


def test_one_arm_fully_stretched_is_a_regular_configuration():
    """Exactly stretched at reset (arm 1's wrist at its full reach): the plant starts there
    in a joint chart (the payload chart is singular there), and moves on."""
    plant = Plant(default_parameters(modes_per_beam=2))
    model = plant.model
    reach = model.geometry[0, :3].sum() + model.geometry[1, :3].sum()
    wrist_3 = reach * np.array([np.cos(1.2), np.sin(1.2)])
    phi = 0.3  # joint 3 lies half the payload's length from its midpoint along phi
    pose = (wrist_3[0] - model.payload[4] * np.cos(phi), wrist_3[1] - model.payload[4] * np.sin(phi), phi)
    plant.reset(payload_pose=pose)
    assert abs(plant.outputs().theta[1]) < 1e-6
    assert plant.chart.pivot not in (0, 2)
    for k in range(100):
        plant.step(0.002, [0.0, -1.0, 0.0, 0.0, 0.0, 0.0])
    assert plant.outputs().theta[1] < -1e-3  # through to the other side


# -- optional end stops ---------------------------------------------------------------------------

def test_end_stops_are_off_by_default_and_hold_a_joint_when_set():
    limits = [(-np.pi, np.pi)] * 6
    limits[4] = (-np.pi, np.radians(-30.0))  # arm 2's elbow may not open beyond -30 deg
    free = Plant(default_parameters(modes_per_beam=0))
    stopped = Plant(default_parameters(modes_per_beam=0, joint_limits=tuple(limits), joint_stop_damping=0.0))
    free_elbow, stopped_elbow = [], []
    for k in range(500):
        tau = stretch_torque(2, (k + 0.5) * 0.002)
        free.step(0.002, tau)
        stopped.step(0.002, tau)
        free_elbow.append(free.outputs().theta[4])
        stopped_elbow.append(stopped.outputs().theta[4])
    assert max(free_elbow) > 0.0  # without stops it passes full stretch
    assert max(stopped_elbow) < np.radians(-30.0) + 0.05  # a stiff stop: a few degrees of overtravel
    assert max(stopped_elbow) > np.radians(-30.0)  # it did hit the stop


def test_end_stops_store_energy_without_damping():
    limits = [(-np.pi, np.pi)] * 6
    limits[4] = (-np.pi, np.radians(-45.0))
    plant = Plant(default_parameters(modes_per_beam=0, damping_ratio=0.0, joint_limits=tuple(limits),
                                     joint_stop_stiffness=200.0, joint_stop_damping=0.0, **TIGHT))
    plant.reset(payload_rate=(0.1, 0.08, 0.0))
    e0 = plant.energy()
    elbow = []
    for _ in range(200):
        plant.step(0.005, np.zeros(6))
        elbow.append(plant.outputs().theta[4])
        assert plant.energy() == pytest.approx(e0, rel=1e-6)
    assert max(elbow) > np.radians(-45.0)  # in the stop, and back out: the energy comes back
