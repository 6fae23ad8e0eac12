"""The testbed setting's goals over ten noise seeds (issue 24's acceptance), each against the
same seed's run without the effect: testbed.md's sensor imperfections alone (every scenario
within 25 % of the noiseless sensed loop's RMS error), two periods of actuation delay that the
controller predicts over (within 25 % of the undelayed run), and joint friction that the
controller adapts to (0.2 N m: error and m_hat within 25 % of the frictionless run's; 0.5 N m:
within 50 %).

Every run is a direct closed loop with the compiled law (tests/test_controller.py and
tests/test_friction_adaptation.py hold it equal to the Python reference to rounding, delay
prediction and friction adaptation included), on two processes: 73 runs of 22 s.
"""

from __future__ import annotations

from concurrent.futures import ProcessPoolExecutor

import pytest
from coflex.plant import ActuatorModel

from coflex.closed_loop import run_closed_loop, run_scenario, scenario_config

pytestmark = pytest.mark.slow

SEEDS = range(10)
TRACKING = ("fixed", "adaptive", "adaptive_c1_0.25")  # the scenarios that complete in every setting
DELAYED = ("adaptive", "adaptive_c1_0.25")
DELAY = 0.004  # s: two sample periods, the goal's
FRICTION_GOALS = {0.2: 0.25, 0.5: 0.5}  # Coulomb friction (N m) per joint: the goal's relative tolerance
VISCOUS = 0.01  # N m s/rad, with either


def _jobs() -> list[tuple]:
    """Every run the goals need, each named by its key: ``("noiseless", scenario)``, ``("sensors", scenario,
    seed)`` (the sensors alone: ideal actuators, the paper's law), ``("delay", scenario, seed)``
    and ``("friction", coulomb, seed)``."""
    jobs = [("noiseless", name) for name in TRACKING]
    jobs += [("sensors", name, seed) for seed in SEEDS for name in TRACKING]
    jobs += [("delay", name, seed) for seed in SEEDS for name in DELAYED]
    jobs += [("friction", coulomb, seed) for seed in SEEDS for coulomb in FRICTION_GOALS]
    return jobs


def _run(job: tuple) -> tuple:
    """One run's error (None: it ran to its end), status, RMS position error (mm) and final m_hat."""
    kind = job[0]
    if kind == "noiseless":  # exact signals, the sensed pose: what the sensor imperfections add to
        result = run_closed_loop(scenario_config(job[1], implementation="compiled"))
    elif kind == "sensors":
        result = run_scenario(job[1], "testbed", seed=job[2], actuators=ActuatorModel.ideal(),
                              actuation_delay=0.0, implementation="compiled")
    elif kind == "delay":
        result = run_scenario(job[1], "testbed", seed=job[2], actuators=ActuatorModel(delay=DELAY),
                              actuation_delay=DELAY, implementation="compiled")
    else:
        joints = ActuatorModel(coulomb_friction=job[1], viscous_friction=VISCOUS)
        result = run_scenario("adaptive", "testbed", seed=job[2], actuators=joints, adapt_friction=True,
                              implementation="compiled")
    metrics = result.metrics()
    return result.error, metrics["status"], metrics["rms_position_error_mm"], float(metrics["final_a_hat"][0])


@pytest.fixture(scope="module")
def runs() -> dict[tuple, tuple]:
    jobs = _jobs()
    with ProcessPoolExecutor(max_workers=2) as pool:
        return dict(zip(jobs, pool.map(_run, jobs)))


def test_every_scenario_tracks_with_the_testbeds_sensors_for_ten_seeds(runs):
    """With testbed.md's sensor imperfections (encoder counts, rate resolution, 1 microstrain
    of gauge noise, torque resolution), each seed: every run completes within 25 % of the
    RMS error without them."""
    for name in TRACKING:
        noiseless = runs["noiseless", name]
        assert noiseless[0] is None, noiseless
        for seed in SEEDS:
            error, status, rms, _ = runs["sensors", name, seed]
            assert error is None and status == "completed", (name, seed, error, status)
            assert rms == pytest.approx(noiseless[2], rel=0.25), (name, seed, rms, noiseless[2])


def test_two_periods_of_delay_compensated_track_within_a_quarter_of_the_undelayed_run_for_ten_seeds(runs):
    """Item 3's goal: the plant's torques acting 2 sample periods (4 ms) after their sample, the
    controller told so, against the same seed without delay."""
    for name in DELAYED:
        for seed in SEEDS:
            undelayed, compensated = runs["sensors", name, seed], runs["delay", name, seed]
            assert undelayed[1] == compensated[1] == "completed", (name, seed, compensated)
            assert compensated[2] <= 1.25 * undelayed[2], (name, seed, compensated[2], undelayed[2])


@pytest.mark.parametrize("coulomb", sorted(FRICTION_GOALS))
def test_adapted_friction_tracks_and_estimates_m_as_on_frictionless_joints_for_ten_seeds(runs, coulomb):
    """Item 4's goal: Coulomb friction ``coulomb`` plus 0.01 N m s/rad viscous on every joint,
    adapted (adapt_friction), against the same seed on frictionless joints: the RMS error and
    m_hat within the goal's tolerance."""
    tolerance = FRICTION_GOALS[coulomb]
    for seed in SEEDS:
        free, adapted = runs["sensors", "adaptive", seed], runs["friction", coulomb, seed]
        assert free[1] == adapted[1] == "completed", (seed, adapted)
        assert adapted[2] <= (1 + tolerance) * free[2], (seed, adapted[2], free[2])
        assert abs(adapted[3] - free[3]) <= tolerance * free[3], (seed, adapted[3], free[3])
