"""The PD scenario runs its 22 s: its large errors carry arm 2's elbow through full stretch.

Before the plant's coordinate charts, the payload-pose coordinates were singular there and the
run stopped at about 10.3 s with a StepError. Checked in the direct loop and through the two
FMUs, with the true payload pose fed back (the paper's setting) and with the pose estimated
from the sensors (the testbed's).
"""

from __future__ import annotations

import numpy as np
import pytest
from coflex.fmus.build import build_fmus
from coflex.fmus.master import CoSimulation
from coflex.plant import Plant, default_parameters

from coflex.closed_loop import run_closed_loop, run_scenario, scenario_config
from coflex.run import RunSettings, component_parameters

RUNS = {
    "ideal payload sensor": lambda: run_closed_loop(scenario_config("pd", ideal_payload_sensor=True)),
    "sensed": lambda: run_closed_loop(scenario_config("pd")),
    "testbed setting": lambda: run_scenario("pd", "testbed"),
}


@pytest.mark.parametrize("name", list(RUNS))
def test_pd_completes_in_the_direct_loop(name):
    result = RUNS[name]()
    assert result.error is None
    assert result.time[-1] == pytest.approx(22.0)
    metrics = result.metrics()
    assert metrics["completed"] and metrics["simulated_time"] == pytest.approx(22.0)
    # PD's errors are large (the paper's claim), and it is their size that stretches arm 2
    assert 40.0 < metrics["rms_position_error_mm"] < 70.0
    assert metrics["max_position_error_mm"] > 90.0


def test_pd_carries_arm_2_through_full_stretch_and_back():
    """The same loop as the direct run, recording the plant's joint angles and charts."""
    from coflex.controller import Controller, Measurements

    plant = Plant(default_parameters(modes_per_beam=2))
    controller = Controller(scenario_config("pd", ideal_payload_sensor=True))
    theta_5, charts = [], set()
    for _ in range(11000):
        out = plant.outputs()
        command = controller.step(Measurements(out.theta, out.omega, out.strain, out.payload_pose,
                                               out.payload_rate))
        plant.step(0.002, command.tau)
        theta_5.append(plant.outputs().theta[4])
        charts.add(plant.chart.pivot)
    theta_5 = np.degrees(theta_5)
    assert theta_5.min() < -100.0 and theta_5.max() > 100.0  # from one side of stretch far to the other
    assert np.count_nonzero(np.diff(np.sign(theta_5))) >= 1
    assert 0 in charts and len(charts) >= 2 and plant.chart.pivot == 0  # left the payload chart, came back
    assert np.max(np.abs(plant.outputs().closure_error)) < 1e-12


@pytest.fixture(scope="module")
def fmus(tmp_path_factory):
    return build_fmus(tmp_path_factory.mktemp("fmus"))


@pytest.mark.parametrize("setting", ["paper", "testbed"])
def test_pd_completes_through_the_fmus(fmus, setting):
    simulation = CoSimulation(fmus, parameters=component_parameters("pd", RunSettings(), setting))
    result = simulation.run(22.0)  # a failed plant step would raise CoSimulationError
    simulation.terminate()
    table = result.table
    assert table["time"][-1] == pytest.approx(22.0)
    theta_5 = table["Plant.theta_5"]
    if setting == "paper":  # with the testbed's actuators (friction, delay) arm 2 stays short of it
        assert np.count_nonzero(np.diff(np.sign(theta_5))) >= 1  # through full stretch
    assert np.max(np.abs(table["Plant.closure_error"])) < 1e-12
    # the co-simulation is the direct loop (its torques recorded one row later)
    direct = run_scenario("pd", setting)
    pose = np.column_stack([table[f"Plant.payload_{k}"] for k in ("x", "y", "phi")])
    np.testing.assert_allclose(pose, direct.payload_pose, rtol=0, atol=1e-9)
