"""Full stretch: the plant follows either arm through its fully stretched elbow and back.

The mechanism is not singular where one arm is stretched; only the plant's coordinates can
be. Truths: the closed chain in joint coordinates with Lagrange multipliers, rigid
(tests/reference/rigid_chain.py) and flexible (tests/reference/flexible_chain.py, the same
assumed-mode span, its own coordinates), both written without reading the plant and regular
there; the physics invariants (energy, work); and the one configuration where the chain does
lose mobility (all six joints on one line), which must stop the plant with an error naming
both arms and their angles. The torques are the flexible reference's documented profiles,
which carry an elbow from its initial side through full stretch and back within 1.8 s.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import pytest
from coflex.plant import (
    Chart,
    ConfigurationError,
    MechanismSingularityError,
    Plant,
    StepError,
    default_parameters,
)

from tests.reference.flexible_chain import FlexibleClosedChain, stretch_torque_profile
from tests.reference.rigid_chain import RigidClosedChain

TIGHT = {"rtol": 1e-10, "atol_position": 1e-12, "atol_velocity": 1e-10}
ELBOW = {1: 2, 2: 5}  # each arm's elbow joint
PROFILE = {1: stretch_torque_profile(0), 2: stretch_torque_profile(1)}  # by the arm carried through
MARKS = 19  # comparisons along the profile, 0.1 s apart
DT = 1e-4  # the plant holds each torque over a step: the midpoint value, short steps


def wrapped(angle):
    return np.angle(np.exp(1j * np.asarray(angle)))


class Passage(NamedTuple):
    """One run of a stretch profile, plant and reference side by side at the marks."""

    outputs: list  # the plant's PlantOutputs
    theta_reference: np.ndarray
    pose_reference: np.ndarray
    energy_reference: np.ndarray
    strain_reference: np.ndarray | None  # the flexible reference's gauges
    elbow: np.ndarray  # the stretched arm's elbow angle after every plant step
    energy_change: np.ndarray
    work: np.ndarray  # of the held torques
    charts: set  # the pivots the plant went through
    damped: bool


def drive(plant: Plant, profile, arm: int, marks: np.ndarray):
    """Step ``plant`` along ``profile``; outputs at the marks, the elbow after every step, the
    energy change and the work of the held torques (exact for a held torque) at the marks."""
    start = plant.outputs()
    outputs, energy_change, work, elbow, charts = [start], [0.0], [0.0], [start.theta[ELBOW[arm] - 1]], set()
    theta, e0, w = start.theta, plant.energy(), 0.0
    for t in marks[1:]:
        while plant.time < t - 1e-12:
            tau = profile(plant.time + 0.5 * DT)
            plant.step(DT, tau)
            out = plant.outputs()
            w += tau @ wrapped(out.theta - theta)
            theta = out.theta
            elbow.append(theta[ELBOW[arm] - 1])
            charts.add(plant.chart.pivot)
        outputs.append(plant.outputs())
        energy_change.append(plant.energy() - e0)
        work.append(w)
    return outputs, np.array(elbow), np.array(energy_change), np.array(work), charts


@pytest.fixture(scope="module")
def rigid_reference():
    return RigidClosedChain()


CASES = {  # model, arm carried through full stretch, damping ratio
    "rigid, arm 1": ("rigid", 1, 0.0), "rigid, arm 2": ("rigid", 2, 0.0),
    "flexible, arm 1": ("flexible", 1, 0.0), "flexible, arm 2": ("flexible", 2, 0.0),
    "flexible, arm 2, 1 % damping": ("flexible", 2, 0.01),
}


@pytest.fixture(scope="module", params=list(CASES))
def passage(request, rigid_reference):
    """The plant (0 or 2 modes per beam) and the matching reference along a stretch profile."""
    model, arm, damping = CASES[request.param]
    modes = 0 if model == "rigid" else 2
    plant = Plant(default_parameters(modes_per_beam=modes, damping_ratio=damping, **TIGHT))
    start = plant.outputs()
    profile = PROFILE[arm]
    marks = np.linspace(0.0, profile.duration, MARKS)
    if model == "rigid":
        theta, theta_dot = rigid_reference.simulate(start.theta, start.omega, profile, marks[-1], marks)
        pose = np.array([rigid_reference.payload_pose(a) for a in theta])
        energy = np.array([rigid_reference.kinetic_energy(a, b) for a, b in zip(theta, theta_dot)])
        strain = None
    else:
        reference = FlexibleClosedChain(modes_per_beam=2, payload_mass_scale=1.0, damping_ratio=damping)
        rest = np.zeros(8)
        theta, q, theta_dot, q_dot = reference.simulate(start.theta, rest, start.omega, rest, profile, marks[-1],
                                                        marks)
        pose = reference.payload_trajectory(theta, q)
        energy = np.array([reference.energy(*state) for state in zip(theta, q, theta_dot, q_dot)])
        strain = np.array([reference.strains(x) for x in q])
    outputs, elbow, energy_change, work, charts = drive(plant, profile, arm, marks)
    return Passage(outputs, theta, pose, energy, strain, elbow, energy_change, work, charts, damping > 0)


def test_the_profile_carries_the_elbow_through_full_stretch_and_back(passage):
    elbow = passage.elbow
    start_side = np.sign(elbow[0])
    crossings = np.count_nonzero(np.diff(np.sign(elbow)) != 0)
    assert crossings == 2, "the elbow passes full stretch and comes back"
    assert np.max(-start_side * elbow) > np.radians(10), "well past full stretch"
    assert np.sign(elbow[-1]) == start_side
    assert len(passage.charts) >= 2, "the plant left the payload chart on the way"


def test_the_passage_matches_the_joint_coordinate_reference(passage):
    """To 1e-6 rad and 1e-6 m at every mark, both arms' angles and the payload pose; the
    flexible case's strain gauges to 1e-6 of their peak."""
    for out, theta, pose in zip(passage.outputs, passage.theta_reference, passage.pose_reference):
        np.testing.assert_allclose(wrapped(out.theta - theta), 0.0, atol=1e-6)
        np.testing.assert_allclose(out.payload_pose[:2], pose[:2], atol=1e-6)
        assert abs(wrapped(out.payload_pose[2] - pose[2])) < 1e-6
    if passage.strain_reference is not None:
        strain = np.array([out.strain for out in passage.outputs])
        assert np.max(np.abs(passage.strain_reference)) > 1e-5  # the beams do bend
        np.testing.assert_allclose(strain, passage.strain_reference, rtol=0,
                                   atol=1e-6 * np.max(np.abs(passage.strain_reference)))


def test_energy_through_the_passage_is_the_work_done_and_the_reference_energy(passage):
    p = passage
    assert np.max(np.abs(p.work)) > 0.5  # J: the torques do real work
    np.testing.assert_allclose([out.energy for out in p.outputs], p.energy_reference, rtol=0,
                               atol=1e-6 * np.max(p.energy_reference))
    if not p.damped:
        np.testing.assert_allclose(p.energy_change, p.work, atol=1e-6 * np.max(np.abs(p.work)))
    else:  # the beams' damping takes some of the work
        assert np.all(p.energy_change[1:] < p.work[1:])


def test_the_loop_stays_closed_through_the_passage(passage):
    assert max(np.max(np.abs(out.closure_error)) for out in passage.outputs) < 1e-12


def test_the_chart_follows_arm_2_through_its_stretch():
    """The plant starts in the payload chart, leaves it before arm 2's stretch degenerates it,
    comes back once both elbows are bent again, and the run repeats bit for bit from a state
    saved just before the change."""
    plant = Plant(default_parameters(modes_per_beam=2))
    assert plant.chart.pivot == 0 and plant.coordinate_names()[:3] == ["payload_x", "payload_y", "payload_phi"]
    np.testing.assert_array_equal(plant.get_state().z[0:3], plant.parameters.initial_payload_pose)
    states, outputs = [], []
    for k in range(900):
        states.append(plant.get_state())
        plant.step(0.002, PROFILE[2]((k + 0.5) * 0.002))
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
        plant.step(0.002, PROFILE[2]((k + 0.5) * 0.002))
        np.testing.assert_array_equal(plant.outputs().theta, outputs[k].theta)
        np.testing.assert_array_equal(plant.outputs().strain, outputs[k].strain)
    assert plant.get_state().chart == states[change + 20].chart


def test_energy_is_conserved_through_a_free_passage_of_the_stretch():
    """No torque, no damping, three modes ringing: the payload's initial rate carries arm 2
    through full stretch (a chart change on the way); the energy drifts by less than 1e-6."""
    params = default_parameters(modes_per_beam=3, damping_ratio=0.0, rtol=1e-9, atol_position=1e-11,
                                atol_velocity=1e-9)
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
        tau = PROFILE[2]((k + 0.5) * 0.002)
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
