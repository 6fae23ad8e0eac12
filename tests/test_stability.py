"""The linear stability analysis of the sampled loop against the loop itself.

A small perturbation along one eigenvector of the one-period map, run through the real plant
and controller (nonlinear, error-controlled integration), grows or decays at that mode's
rate: the projection onto the left eigenvector scales by |lambda| per period. With an
actuation delay, the composed map is the real plant's step through ActuatorModel(delay), and
the delay margins part loops that decay from loops that grow or run away, at rest and along
the motion, as the direct loop shows.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg
from coflex.controller import Controller, ControllerConfig, Measurements, true_payload_parameters
from coflex.plant import ActuatorModel, Plant, SensorModel, default_parameters

from coflex import stability
from coflex.cli import main
from coflex.closed_loop import run_closed_loop, run_scenario, scenario_config


def _at_rest(config: ControllerConfig):
    """Plant and controller at rest in the hold after the motion (an equilibrium); the plant's
    actuators as late as the controller predicts."""
    plant = Plant(default_parameters(modes_per_beam=2), ActuatorModel(delay=config.actuation_delay))
    controller = Controller(config)
    state = controller.get_state()
    state[4] = round(21.0 / config.sample_period)
    controller.set_state(state)
    out = plant.outputs()
    controller.step(Measurements(out.theta, out.omega, out.strain))
    return plant, controller


def _held(mass: float, **changes) -> ControllerConfig:
    a = true_payload_parameters()
    return ControllerConfig(mode="adaptive", adaptation_gain=(0.0, 0.0, 0.0, 0.0), a_hat_initial=(mass, *a[1:]),
                            **changes)


CASES = {
    # the derivative estimator above its limit: the wrists' light parts swing at the Nyquist rate
    "derivative, m_hat 70 kg: grows": (_held(70.0, estimator="derivative"), lambda m: m.frequency_hz > 249.0),
    # the observer: arm 2's first flexible mode of the chain decays
    "observer, m_hat 15.7 kg: decays": (_held(15.7), lambda m: 6.0 < m.frequency_hz < 10.0),
    # the same, one period late and predicted over (the prediction's memory is part of the loop)
    "observer, 2 ms late, predicted: decays": (_held(15.7, actuation_delay=0.002),
                                              lambda m: 6.0 < m.frequency_hz < 10.0),
}


@pytest.mark.parametrize("case", CASES)
def test_a_mode_grows_or_decays_in_the_loop_as_its_eigenvalue_says(case):
    config, chosen = CASES[case]
    plant, controller = _at_rest(config)
    loop = stability.linearize(plant, controller)
    values, left, right = scipy.linalg.eig(loop.matrix, left=True, right=True)
    modes, _ = stability.modes_of(loop)
    mode = next(m for m in modes if chosen(m))
    k = int(np.argmin(np.abs(values - complex(*mode.eigenvalue))))
    equilibrium = stability.loop_state(plant, controller, loop)
    direction = np.real(right[:, k]) / np.abs(right[:, k]).max()
    stability.set_loop_state(plant, controller, loop, equilibrium + 1e-7 * direction)
    projections = []
    samples = 25 if mode.growth_rate > 0 else 500  # growth: out of the linear range after about 30
    for _ in range(samples):
        projections.append(abs(left[:, k].conj() @ (stability.loop_state(plant, controller, loop) - equilibrium)))
        out = plant.outputs()
        command = controller.step(Measurements(out.theta, out.omega, out.strain))
        plant.step(config.sample_period, command.tau)
    # a real eigenvalue: every sample; a complex one: over whole cycles of its envelope
    measured = math.log(projections[-1] / projections[0]) / ((samples - 1) * config.sample_period)
    assert abs(mode.growth_rate) > 1.0
    assert measured == pytest.approx(mode.growth_rate, rel=0.1), (mode, measured)


# -- the actuation delay: the augmented map against the plant's own delay -------------------------

def _running(config: ControllerConfig, actuators: ActuatorModel, seconds: float):
    """Plant (through ``actuators``) and controller after ``seconds`` of the run."""
    plant = Plant(default_parameters(modes_per_beam=2), actuators)
    controller = Controller(config)
    for _ in range(round(seconds / config.sample_period)):
        out = plant.outputs()
        command = controller.step(Measurements(out.theta, out.omega, out.strain))
        plant.step(config.sample_period, command.tau)
    return plant, controller


@pytest.mark.parametrize("delay", [0.0013, 0.002, 0.0033])
def test_the_delayed_map_is_the_real_plant_s_step_with_that_delay(delay):
    """Central differences of one sample of the real loop, the plant stepping through
    ActuatorModel(delay) with its torques in transit perturbed (PlantState.pending and
    applied), against the map composed from the continuous linearization and the delay. The
    plant integrates to tight tolerances here, so that what is left is the map's own error."""
    config = ControllerConfig(mode="adaptive", implementation="compiled")
    actuators = ActuatorModel(delay=delay)
    running, controller = _running(config, actuators, 0.6)
    tight = default_parameters(modes_per_beam=2).replace(rtol=1e-10, atol_position=1e-13, atol_velocity=1e-11)
    plant = Plant(tight, actuators)
    plant.set_state(running.get_state())
    loop = stability.linearize(plant, controller)
    assert loop.transit == math.ceil(round(delay / config.sample_period, 6))  # commands given, not yet done
    x0 = stability.loop_state(plant, controller, loop)
    saved = plant.get_state(), controller.get_state()

    def one_sample(x):
        stability.set_loop_state(plant, controller, loop, x)
        out = plant.outputs()
        plant.step(config.sample_period, controller.step(Measurements(out.theta, out.omega, out.strain)).tau)
        after = stability.loop_state(plant, controller, loop)
        plant.set_state(saved[0])
        controller.set_state(saved[1])
        return after

    assert np.array_equal(one_sample(x0), one_sample(x0))  # the state round-trips exactly
    jacobian = np.zeros_like(loop.matrix)
    for i in range(len(x0)):
        step = 1e-6 * abs(x0[i]) + 1e-7
        e = np.zeros(len(x0))
        e[i] = step
        jacobian[:, i] = (one_sample(x0 + e) - one_sample(x0 - e)) / (2 * step)
    assert np.abs(loop.matrix - jacobian).max() < 1e-4 * np.abs(jacobian).max()
    # the torques in transit drive the plant as its delay says: how the period is split matters
    n2 = 2 * plant.dof
    transit = slice(len(x0) - 6 * loop.transit, len(x0))
    scale = np.abs(jacobian[:n2, transit]).max()
    assert np.abs(loop.matrix[:n2, transit] - jacobian[:n2, transit]).max() < 1e-3 * scale


def _rest_run(config: ControllerConfig, delay: float, seconds: float) -> np.ndarray:
    """The real loop at rest in the hold with the plant's delay, started from a small swing
    of every beam: the gauges' signals, one row per sample."""
    plant = Plant(default_parameters(modes_per_beam=2), ActuatorModel(delay=delay))
    plant.reset(elastic_rate=np.full(8, 1e-5))
    controller = Controller(config)
    state = controller.get_state()
    state[4] = round(21.0 / config.sample_period)
    controller.set_state(state)
    strain = []
    for _ in range(round(seconds / config.sample_period)):
        out = plant.outputs()
        strain.append(out.strain)
        plant.step(config.sample_period, controller.step(Measurements(out.theta, out.omega, out.strain)).tau)
    return np.array(strain)


def test_the_delay_margin_at_rest_parts_the_decaying_loops_at_rest_from_the_growing():
    config = ControllerConfig(mode="adaptive", implementation="compiled")
    margin = stability.delay_margin_at_rest(config)
    assert margin.margin is not None and margin.unstable - margin.margin <= 1e-6
    quarter = round(0.25 / config.sample_period)
    rms = lambda s: float(np.sqrt(np.mean(s ** 2)))  # noqa: E731
    below, above = _rest_run(config, 0.8 * margin.margin, 2.5), _rest_run(config, 1.25 * margin.margin, 2.5)
    # the beams' swing over the last quarter second against the second (the start's fast modes gone)
    assert rms(below[-quarter:]) < 0.7 * rms(below[quarter:2 * quarter])
    assert rms(above[-quarter:]) > 20.0 * rms(above[quarter:2 * quarter])


# -- the verdict along the motion against the direct loop -----------------------------------------

def _status(delay: float, stop_time: float | None = None) -> str:
    """The direct loop's verdict: the adaptive scenario in the testbed setting with this delay
    (the testbed's sensors, no friction)."""
    result = run_scenario("adaptive", "testbed", actuators=ActuatorModel(delay=delay), actuation_delay=0.0,
                          stop_time=stop_time,
                          implementation="compiled")
    return result.metrics()["status"]


@pytest.mark.slow
def test_the_delay_margin_along_the_motion_agrees_with_the_direct_loop_on_both_sides():
    config = scenario_config("adaptive")
    period = config.sample_period
    # from one period (the testbed's delay, which tracks) by whole periods, then to a quarter
    # millisecond; every 20th sample linearized (exponents within 0.01 1/s of every sample's)
    margin = stability.delay_margin_along_motion(config, sensors=SensorModel.testbed(), start=period, step=period,
                                                 tolerance=0.125 * period, stride=20)
    assert margin.margin is not None and margin.unstable is not None
    assert margin.unstable <= 1.25 * margin.margin  # the bracket is narrower than the check below
    assert _status(0.8 * margin.margin) == "completed"
    assert _status(1.25 * margin.margin) == "ran_away"


def test_the_default_adaptive_scenario_is_stable_along_the_motion(capsys):
    code = main(["stability"])
    printed = capsys.readouterr().out
    assert "frozen-time eigenvalues (diagnostic, not a proof for a time-varying loop)" in printed
    assert printed.strip().splitlines()[-1].startswith("stable along the motion: largest finite-time exponent -")
    assert code == 0
    # the same loop run directly (exact signals, ideal actuators) tracks
    assert run_closed_loop(scenario_config("adaptive", implementation="compiled")).metrics()["status"] == "completed"


def test_a_delay_that_runs_away_is_not_stable_along_the_motion(capsys):
    # the testbed's sensors without its friction, as the direct loop of _status runs
    code = main(["stability", "--setting", "testbed", "--no-friction", "--delay", "0.004", "--stop-time", "12",
                 "--times", "12"])
    assert capsys.readouterr().out.strip().splitlines()[-1].startswith("NOT stable along the motion")
    assert code == 3
    assert _status(0.004, stop_time=12.0) == "ran_away"
