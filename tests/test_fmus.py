"""The FMUs built by pythonfmu, loaded through fmpy, and the master algorithm."""

from __future__ import annotations

import sys
import zipfile
from xml.etree import ElementTree

import numpy as np
import pytest
from coflex.controller.config import IMPLEMENTATIONS
from coflex.fmus.build import build_fmus, vendored_name
from coflex.fmus.master import ORDERINGS, CoSimulation, CoSimulationError, SystemDescription, extracted
from coflex.plant import ActuatorModel, Plant
from fmpy import instantiate_fmu, read_model_description, simulate_fmu
from fmpy.validation import validate_fmu

from coflex.closed_loop import run_closed_loop, run_scenario, scenario_config

AMPLITUDE = np.array([0.5, -0.4, 0.2, -0.2, 0.4, -0.5])
FREQUENCY = np.array([0.5, 0.7, 0.9, 1.1, 1.3, 1.5])


@pytest.fixture(scope="session")
def fmus(tmp_path_factory):
    return build_fmus(tmp_path_factory.mktemp("fmus"))


@pytest.fixture(scope="session")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("fmu_cache")


@pytest.mark.parametrize("name", ["Plant", "Controller"])
def test_fmus_pass_fmpy_validation_with_complete_model_structure(fmus, name):
    assert validate_fmu(str(fmus[name])) == []
    with zipfile.ZipFile(fmus[name]) as archive:
        root = ElementTree.fromstring(archive.read("modelDescription.xml"))
    variables = list(root.find("ModelVariables"))
    outputs = [i for i, v in enumerate(variables, start=1) if v.get("causality") == "output"]
    structure = root.find("ModelStructure")
    declared = structure.find("Outputs")
    assert [int(u.get("index")) for u in declared] == outputs
    assert all(u.get("dependencies") == "" for u in declared)  # no direct feedthrough
    assert len(structure.find("InitialUnknowns")) == len(outputs)
    assert root.find("CoSimulation").get("canGetAndSetFMUstate") == "true"
    units = {v.get("name"): v.find("Real").get("unit") for v in variables if v.find("Real") is not None}
    assert units.get("tau_1") == "N.m" and units.get("theta_1", "rad") == "rad"


def _start_value(variable):
    """A parameter's start value as fmpy reads it from modelDescription.xml, in Python's type."""
    return {"Real": float, "Integer": int, "Boolean": lambda s: s == "true", "String": str}[variable.type](variable.start)


def test_the_fmus_parameters_start_at_the_models_defaults(fmus):
    """One registry: every parameter that stands for a field of the models' dataclasses (the
    plant's testbed data, the testbed's sensors and actuators, the controller's configuration)
    starts at that field's default, with the FMI type of its Python type, as fmpy reads the
    built FMUs; a default changed in plant/ or controller/ changes the FMUs with it."""
    from coflex.controller import ControllerConfig
    from coflex.plant import SensorModel, default_parameters

    plant, sensors, actuators, config = (default_parameters(), SensorModel.testbed(), ActuatorModel.testbed(),
                                         ControllerConfig())
    expected = {
        "Plant": {
            **{name: getattr(plant, name) for name in ("modes_per_beam", "damping_ratio", "rtol", "exponential_step")},
            **dict(zip(("initial_payload_x", "initial_payload_y", "initial_payload_phi"), plant.initial_payload_pose)),
            **{name: getattr(sensors, name) for name in ("encoder_counts_per_rev", "rate_resolution",
                                                         "strain_resolution", "torque_resolution")},
            "sensor_seed": sensors.seed, "actuation_delay": actuators.delay,
            "coulomb_friction": float(actuators.coulomb[0]), "viscous_friction": float(actuators.viscous[0]),
            "friction_velocity": actuators.friction_velocity,
        },
        "Controller": {
            **{name: getattr(config, name) for name in (
                "mode", "mu", "load_share", "omega_c", "sample_period", "torque_limit", "ideal_payload_sensor",
                "modes_per_beam", "estimator", "observer_bandwidth_hz", "freeze_adaptation_when_saturated",
                "actuation_delay", "prediction_filter_hz", "adapt_friction", "friction_regressor",
                "friction_velocity", "friction_adaptation_rate")},
            "trajectory_period": config.trajectory.period,
        },
    }
    types = ((bool, "Boolean"), (int, "Integer"), (float, "Real"), (str, "String"))
    for name, defaults in expected.items():
        variables = {v.name: v for v in read_model_description(str(fmus[name])).modelVariables}
        for parameter, value in defaults.items():
            variable = variables[parameter]
            kind = next(fmi for python, fmi in types if isinstance(value, python))
            assert (variable.causality, variable.type) == ("parameter", kind), (name, parameter)
            assert _start_value(variable) == value, (name, parameter, variable.start, value)


def test_bundled_sources_live_under_names_of_their_own(fmus):
    """Both FMUs carry one bundle of the same sources under a name of its own (and of their
    content: any other sources give another name), never a bare ``plant`` or ``controller``
    another FMU could shadow, with the same compiled kernels."""
    bundles = {}
    for name, path in fmus.items():
        with zipfile.ZipFile(path) as archive:
            names = archive.namelist()
            assert {n.split("/")[1] for n in names if n.startswith("resources/coflex_")} >= {vendored_name()}
            assert not any(n.startswith(("resources/plant/", "resources/controller/")) for n in names)
            bundles[name] = {n: archive.read(n) for n in names if n.startswith(f"resources/{vendored_name()}/")}
    assert bundles["Plant"] == bundles["Controller"]
    kernels = {n.rsplit("/", 1)[1].split("-")[0] for n in bundles["Plant"] if n.endswith(".nbi")}
    assert {"integrator.step", "kernel.snapshot", "law.law_step_packed", "estimation.estimate"} <= kernels


def test_plant_fmu_alone_matches_the_plant_class(fmus, cache):
    t = np.arange(0.0, 0.5 + 1e-12, 0.002)
    signals = np.zeros(len(t), dtype=[("time", float)] + [(f"tau_{i}", float) for i in range(1, 7)])
    signals["time"] = t
    for i in range(6):
        signals[f"tau_{i + 1}"] = AMPLITUDE[i] * np.sin(2 * np.pi * FREQUENCY[i] * t)
    unzipdir = extracted(fmus["Plant"], cache)
    instance = instantiate_fmu(str(unzipdir), read_model_description(str(unzipdir)), "CoSimulation")
    result = simulate_fmu(str(unzipdir), stop_time=0.5, step_size=0.002, output_interval=0.002,
                          input=signals, output=["theta_1", "theta_5", "strain_3", "payload_x", "payload_phi"],
                          fmu_instance=instance)
    instance.freeInstance()
    plant = Plant()
    expected = [plant.outputs()]
    for k in range(250):
        plant.step(0.002, AMPLITUDE * np.sin(2 * np.pi * FREQUENCY * 0.002 * k))
        expected.append(plant.outputs())
    np.testing.assert_allclose(result["theta_1"], [o.theta[0] for o in expected], atol=1e-9)
    np.testing.assert_allclose(result["theta_5"], [o.theta[4] for o in expected], atol=1e-9)
    np.testing.assert_allclose(result["strain_3"], [o.strain[2] for o in expected], atol=1e-12)
    np.testing.assert_allclose(result["payload_x"], [o.payload_pose[0] for o in expected], atol=1e-9)
    # the bundled copy, not this process' plant package, ran inside the FMU
    vendored = [m for m in sys.modules if m.startswith(vendored_name()) and m.endswith(".kernel")]
    assert vendored and sys.modules[vendored[0]] is not sys.modules["coflex.plant.kernel"]


def test_co_simulation_equals_the_direct_loop(fmus, cache):
    simulation = CoSimulation(fmus, parameters={"Controller": {"mode": "adaptive"}}, cache=cache)
    result = simulation.run(1.0)
    simulation.terminate()
    # the same law as Controller.fmu's default (the compiled one): the same numbers, bit for bit
    direct = run_closed_loop(scenario_config("adaptive", implementation="compiled"), stop_time=1.0)
    pose = np.column_stack([result.table[f"Plant.payload_{k}"] for k in ("x", "y", "phi")])
    np.testing.assert_array_equal(pose, direct.payload_pose)
    # the torque recorded at t_(k+1) is the one held over [t_k, t_(k+1)]
    np.testing.assert_array_equal(result.table["Controller.tau_2"][1:], direct.tau[:-1, 1])
    np.testing.assert_array_equal(result.table["Controller.a_hat_1"][1:], direct.a_hat[:-1, 0])


def test_plant_fmus_actuator_model_equals_the_direct_loops(fmus, cache):
    """A delay of 1.5 periods, friction and torque-constant errors, set as Plant.fmu's parameters."""
    errors = (0.1, 0.05, 0.0, 0.0, -0.05, -0.1)
    plant = {"actuator_model": True, "actuation_delay": 0.003, "coulomb_friction": 0.2, "viscous_friction": 0.02,
             **{f"torque_constant_error_{j}": e for j, e in enumerate(errors, start=1)}}
    simulation = CoSimulation(fmus, parameters={"Plant": plant, "Controller": {"mode": "adaptive"}}, cache=cache)
    result = simulation.run(1.0)
    simulation.terminate()
    actuators = ActuatorModel(delay=0.003, coulomb_friction=0.2, viscous_friction=0.02, torque_constant_error=errors)
    direct = run_closed_loop(scenario_config("adaptive", implementation="compiled"), stop_time=1.0,
                             actuators=actuators)
    pose = np.column_stack([result.table[f"Plant.payload_{k}"] for k in ("x", "y", "phi")])
    np.testing.assert_allclose(pose, direct.payload_pose, rtol=0, atol=1e-9)
    ideal = run_closed_loop(scenario_config("adaptive", implementation="compiled"), stop_time=1.0)
    assert np.abs(ideal.payload_pose - direct.payload_pose).max() > 1e-4  # the actuators did act


def test_coflex_run_takes_the_testbed_settings_sensor_model_from_a_file(fmus, tmp_path):
    """A dry run's measurement (per-gauge offsets and noise) as coflex run's sensor model: the
    co-simulation through Plant.fmu equals the direct loop with the same model."""
    from coflex.plant import SensorModel
    from coflex.run import RunSettings, run_scenarios

    model = SensorModel.load(SensorModel.testbed(strain_offset=tuple(2e-6 * np.arange(-4, 4)),
                                                 strain_noise_rms=tuple(np.linspace(5e-7, 2e-6, 8)),
                                                 rate_noise_rms=1e-4).write(tmp_path / "measured.toml"))
    settings = RunSettings(scenarios=("fixed",), settings=("testbed",), stop_time=0.4, sensors=model, seed=2)
    entry = run_scenarios(fmus, tmp_path / "out", settings, quiet=True)["testbed"]["fixed"]
    config = scenario_config("fixed", ideal_payload_sensor=False, implementation="compiled",
                             actuation_delay=ActuatorModel.testbed().delay)  # the testbed setting's controller
    direct = run_closed_loop(config, stop_time=0.4, sensors=model.replace(seed=2),
                             actuators=ActuatorModel.testbed()).metrics()
    default = run_closed_loop(config, stop_time=0.4, sensors=SensorModel.testbed(seed=2),
                              actuators=ActuatorModel.testbed()).metrics()
    for name in ("rms_position_error_mm", "max_position_error_mm", "rms_orientation_error_mrad"):
        assert entry[name] == pytest.approx(direct[name], rel=1e-9), name
    assert entry["rms_orientation_error_mrad"] != pytest.approx(default["rms_orientation_error_mrad"], rel=1e-6)


def test_compiled_controller_fmu_follows_the_python_reference(fmus, cache):
    """implementation = compiled (the HIL default): the same closed loop through fmpy, to rounding."""
    poses, torques = {}, {}
    for implementation in ("python", "compiled"):
        simulation = CoSimulation(fmus, parameters={"Controller": {"mode": "adaptive", "implementation": implementation}},
                                  cache=cache)
        result = simulation.run(1.0)
        simulation.terminate()
        poses[implementation] = np.column_stack([result.table[f"Plant.payload_{k}"] for k in ("x", "y", "phi")])
        torques[implementation] = np.column_stack([result.table[f"Controller.tau_{j}"] for j in range(1, 7)])
    np.testing.assert_allclose(poses["compiled"], poses["python"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(torques["compiled"], torques["python"], rtol=0, atol=1e-9 * np.abs(torques["python"]).max())
    assert np.abs(torques["python"]).max() > 0.1  # the arms are driven


@pytest.mark.parametrize("implementation", IMPLEMENTATIONS)
def test_checkpoint_restore_repeats_and_branches(fmus, cache, implementation):
    simulation = CoSimulation(fmus, parameters={"Controller": {"mode": "adaptive", "implementation": implementation}},
                              cache=cache)
    simulation.run(0.1)
    checkpoint = simulation.checkpoint()
    first = simulation.run(0.3).table.copy()
    simulation.restore(checkpoint)
    assert simulation.time == pytest.approx(0.1)
    again = simulation.run(0.3).table
    simulation.terminate()
    for name in first.dtype.names:
        np.testing.assert_array_equal(first[name], again[name])


def test_jacobi_ordering_lags_the_torques_by_one_step(fmus, cache):
    simulation = CoSimulation(fmus, parameters={"Controller": {"mode": "fixed"}}, ordering="jacobi", cache=cache)
    jacobi = simulation.run(0.2).table
    simulation.terminate()
    direct = run_closed_loop(scenario_config("fixed"), stop_time=0.2)
    error = np.abs(jacobi["Plant.payload_x"] - direct.payload_pose[:, 0])
    assert 0.0 < np.max(error) < 1e-4


def test_two_plant_instances_stay_independent(fmus, cache):
    description = SystemDescription("two plants", {"Plant": "Plant.fmu"}, ())
    runs = [CoSimulation({"Plant": fmus["Plant"]}, system=description, cache=cache,
                         parameters={"Plant": {"tau_1": torque}}) for torque in (0.5, -0.5)]
    for _ in range(50):  # interleaved steps in one process
        for run in runs:
            run.run(run.time + 0.002)
    tables = [run.result().table for run in runs]
    for run in runs:
        run.terminate()
    for torque, table in zip((0.5, -0.5), tables):
        plant = Plant()
        for _ in range(50):
            plant.step(0.002, [torque, 0, 0, 0, 0, 0])
        assert table["Plant.theta_1"][-1] == pytest.approx(plant.outputs().theta[0], abs=1e-12)


def test_failed_step_stops_with_an_error_naming_fmu_call_and_time_and_keeps_rows(fmus, cache):
    description = SystemDescription("plant", {"Plant": "Plant.fmu"}, ())
    simulation = CoSimulation({"Plant": fmus["Plant"]}, system=description, cache=cache,
                              # torques the plant cannot follow: its integrator's step size underflows
                              parameters={"Plant": {"tau_1": 1e5, "tau_2": -1e5}}, step=0.01)
    with pytest.raises(CoSimulationError) as info:
        simulation.run(2.0)
    simulation.terminate()
    error = info.value
    assert error.fmu == "Plant" and error.call == "doStep"
    assert 0.0 < error.time < 2.0
    assert "elbow angles" in str(error)  # the FMU's log message
    assert len(error.result.table) == round(error.time / 0.01) + 1


@pytest.mark.parametrize("ordering", ORDERINGS)
def test_the_master_s_c_loop_makes_the_python_loop_s_calls(fmus, cache, ordering):
    """fmus/native/master_loop.c against the master's Python loop: the same table to the bit
    (through a progress bar's chunks, and after a checkpoint's restore), and a failing run
    stops at the same call, time and rows."""
    runs = []
    for native in (True, False):
        simulation = CoSimulation(fmus, parameters={"Controller": {"mode": "adaptive"}}, ordering=ordering,
                                  cache=cache, native_loop=native)
        simulation.run(0.2, progress=native)
        assert simulation.native == native
        saved = simulation.checkpoint()
        simulation.run(0.5)
        simulation.restore(saved)
        runs.append(simulation.run(0.4).table)
        simulation.terminate()
    assert len(runs[0]) == 201
    for name in runs[0].dtype.names:
        np.testing.assert_array_equal(runs[0][name], runs[1][name], err_msg=name)
    failures = []
    for native in (True, False):
        simulation = CoSimulation({"Plant": fmus["Plant"]}, system=SystemDescription("plant", {"Plant": "Plant.fmu"}, ()),
                                  cache=cache, parameters={"Plant": {"tau_1": 1e5, "tau_2": -1e5}}, step=0.01,
                                  native_loop=native)
        with pytest.raises(CoSimulationError) as info:
            simulation.run(2.0, progress=True)
        simulation.terminate()
        failures.append(info.value)
    native_error, python_error = failures
    assert (native_error.fmu, native_error.call, native_error.time) == (python_error.fmu, python_error.call,
                                                                         python_error.time)
    assert str(native_error) == str(python_error)
    np.testing.assert_array_equal(native_error.result.table["Plant.theta_1"], python_error.result.table["Plant.theta_1"])


def test_bad_parameter_gives_an_fmi_error_with_a_log_message(fmus, cache):
    simulation = CoSimulation(fmus, parameters={"Controller": {"load_share": 1.5}}, cache=cache)
    with pytest.raises(CoSimulationError) as info:
        simulation.run(0.01)
    simulation.terminate()
    assert info.value.fmu == "Controller"
    assert "load_share (C1) = 1.5" in str(info.value)
    with pytest.raises(ValueError, match="unknown parameters"):
        CoSimulation(fmus, parameters={"Plant": {"no_such_parameter": 1.0}}, cache=cache)


def test_a_step_longer_than_the_sample_period_is_refused(fmus, cache):
    simulation = CoSimulation(fmus, step=0.004, cache=cache)
    with pytest.raises(CoSimulationError) as info:
        simulation.run(0.04)
    simulation.terminate()
    assert info.value.fmu == "Controller" and "exceeds the sample period" in str(info.value)


def test_ssp_archive_holds_the_system_and_the_fmus(fmus, tmp_path):
    path = SystemDescription.read().export_ssp(tmp_path / "coflex.ssp", fmus)
    with zipfile.ZipFile(path) as archive:
        names = set(archive.namelist())
        assert {"SystemStructure.ssd", "resources/Plant.fmu", "resources/Controller.fmu"} <= names
        root = ElementTree.fromstring(archive.read("SystemStructure.ssd"))
    assert len(root.find("{*}System/{*}Connections")) == 6 + 26


def test_coflex_run_writes_tables_metrics_and_figures(tmp_path):
    """Both settings: the paper's (true pose fed back, exact signals) under "scenarios" and
    the testbed's (sensed, the sensor model in Plant.fmu) under "testbed", each equal to the
    direct loop with the same sensor model and noise."""
    import json
    import subprocess

    out = tmp_path / "results"
    completed = subprocess.run([sys.executable, "-m", "coflex.cli", "run", "--scenario", "fixed", "--stop-time",
                                "0.4", "--quiet", "--out", str(out)], capture_output=True, text=True, timeout=600)
    assert completed.returncode == 0, completed.stderr[-2000:]
    assert "fixed" in completed.stdout and "testbed" in completed.stdout
    data = json.loads((out / "metrics.json").read_text())
    assert set(data) == {"scenarios", "testbed"}
    for key, setting in (("scenarios", "paper"), ("testbed", "testbed")):
        fixed = data[key]["fixed"]
        for name in ("rms_position_error_mm", "max_position_error_mm", "rms_orientation_error_mrad",
                     "peak_torque_nm", "residual_strain_rms", "final_a_hat"):
            assert name in fixed
        direct = run_scenario("fixed", setting, stop_time=0.4).metrics()
        for name in ("rms_position_error_mm", "max_position_error_mm", "rms_orientation_error_mrad"):
            assert fixed[name] == pytest.approx(direct[name], rel=1e-9), (setting, name)
        assert fixed["final_a_hat"] == pytest.approx(direct["final_a_hat"])
        for name in ("fixed.csv", "fixed.json"):
            assert (out / setting / name).stat().st_size > 0
        rows = np.loadtxt(out / setting / "fixed.csv", delimiter=",", skiprows=1)
        assert rows.shape[0] == 201
    assert data["testbed"]["fixed"]["max_position_error_mm"] != data["scenarios"]["fixed"]["max_position_error_mm"]
    for name in ("fig3_4_payload_paths.png", "fig5_tracking_errors.png"):
        assert (out / name).stat().st_size > 0


def test_reset_returns_the_fmu_to_its_initial_state(fmus, cache):
    unzipdir = extracted(fmus["Plant"], cache)
    description = read_model_description(str(unzipdir))
    refs = {v.name: v.valueReference for v in description.modelVariables}
    instance = instantiate_fmu(str(unzipdir), description, "CoSimulation")

    def run():
        instance.setupExperiment(startTime=0.0)
        instance.enterInitializationMode()
        instance.exitInitializationMode()
        start = instance.getReal([refs["theta_1"], refs["tau_1"]])
        instance.setReal([refs["tau_1"]], [1.0])
        for k in range(20):
            instance.doStep(k * 0.002, 0.002)
        return start, instance.getReal([refs["theta_1"], refs["payload_x"]])

    first_start, first_end = run()
    instance.reset()
    again_start, again_end = run()
    instance.freeInstance()
    assert again_start == first_start and again_start[1] == 0.0
    assert again_end == first_end
    assert first_end[0] != first_start[0]


def test_interleaved_value_reference_sets_read_and_write_the_right_variables(fmus, cache):
    """The runtime keeps the last value references of each call type and the slave knows them by
    identity (fmus/native/runtime.c, fmus/slave_rules.py): every input and output in order,
    alternating with subsets in other orders, reads and sets exactly the variables named, as the
    Plant class does with the same torques."""
    unzipdir = extracted(fmus["Plant"], cache)
    description = read_model_description(str(unzipdir))
    variables = {v.name: v for v in description.modelVariables}
    outputs = [v.valueReference for v in description.modelVariables if v.causality == "output" and v.type == "Real"]
    names = [v.name for v in description.modelVariables if v.causality == "output" and v.type == "Real"]
    torques = [variables[f"tau_{i}"].valueReference for i in range(1, 7)]
    instance = instantiate_fmu(str(unzipdir), description, "CoSimulation")
    instance.setupExperiment(startTime=0.0)
    instance.enterInitializationMode()
    instance.exitInitializationMode()
    plant = Plant()
    signals = np.empty(28)
    for k in range(12):
        tau = AMPLITUDE * np.sin(2 * np.pi * FREQUENCY * 0.002 * k)
        if k % 3 == 0:  # every input in order
            instance.setReal(torques, list(tau))
        elif k % 3 == 1:  # all of them, reversed
            instance.setReal(torques[::-1], list(tau[::-1]))
        else:  # every input in order, then two again in another order with other values
            instance.setReal(torques, list(tau + 1.0))
            instance.setReal([torques[4], torques[1]], [tau[4] + 1.0, tau[1] + 1.0])
            tau = tau + 1.0
        assert instance.getReal(torques[::-1]) == list(tau[::-1])  # inputs read back, not outputs
        instance.doStep(k * 0.002, 0.002)
        plant.step(0.002, tau)
        expected = dict(zip(names, plant.signals(signals)))
        every = instance.getReal(outputs)
        subset = instance.getReal(outputs[5::-2])
        again = instance.getReal(outputs)
        np.testing.assert_allclose(every, [expected[n] for n in names], rtol=0, atol=1e-12)
        assert subset == every[5::-2] and again == every
    instance.freeInstance()


def test_rebuilding_identical_sources_reuses_the_unpacked_fmu(fmus, tmp_path):
    import subprocess

    from coflex.fmus.master import content_key

    # built in another process: pythonfmu's builder imports the slave scripts, which must not
    # happen in a process that has these FMUs loaded
    subprocess.run([sys.executable, "-m", "coflex.cli", "build-fmus", "--out", str(tmp_path)], check=True,
                   capture_output=True, timeout=600)
    for name in fmus:
        assert content_key(tmp_path / f"{name}.fmu") == content_key(fmus[name])


def test_parameters_cannot_change_after_initialization(fmus, cache):
    simulation = CoSimulation(fmus, cache=cache)
    simulation.run(0.004)
    simulation.components["Controller"].set("load_share", 0.3)
    with pytest.raises(CoSimulationError) as info:  # refused, and the next step says so
        simulation.run(0.008)
    simulation.terminate()
    assert info.value.fmu == "Controller" and info.value.call == "doStep"
    assert "parameter load_share cannot change after initialization" in str(info.value)


def test_coflex_run_reports_a_scenario_that_cannot_start(tmp_path):
    import subprocess

    completed = subprocess.run([sys.executable, "-m", "coflex.cli", "run", "--scenario", "fixed", "--mu", "1.0",
                                "--stop-time", "0.1", "--quiet", "--out", str(tmp_path)],
                               capture_output=True, text=True, timeout=600)
    assert completed.returncode == 2
    assert "did not start" in completed.stdout and "mu = 1.0" in completed.stdout


_FAILING_AGAIN_AND_AGAIN = """
import gc, sys
from pathlib import Path
from coflex.fmus.master import CoSimulation, CoSimulationError
assert gc.isenabled()
fmus = {"Plant": Path(sys.argv[1]), "Controller": Path(sys.argv[2])}
for attempt in range(6):
    simulation = CoSimulation(fmus, parameters={"Controller": {"mu": 1.0}}, cache=Path(sys.argv[3]))
    try:
        simulation.run(0.004)
    except CoSimulationError as error:
        message = str(error)
    simulation.terminate()
    gc.collect()
print(message)
"""


def test_an_exception_in_an_fmu_is_an_error_and_the_process_lives_on(fmus, cache):
    """A Python exception in a slave method (the controller refusing mu = 1.0 as it leaves
    initialization) is fmi2Error with the exception in the log, the instance is freed, and six
    such runs with the collector on and forced between them end in a normal exit. (pythonfmu
    0.7's binary released the instance's objects on this path and again when it was freed: a
    crash at the next garbage collection.)"""
    import subprocess

    completed = subprocess.run([sys.executable, "-c", _FAILING_AGAIN_AND_AGAIN, str(fmus["Plant"]),
                                str(fmus["Controller"]), str(cache)], check=False, capture_output=True, text=True,
                               timeout=600)
    assert completed.returncode == 0, completed.stderr[-2000:]
    message = completed.stdout
    assert "fmi2ExitInitializationMode failed with status 3 (error)" in message, message
    assert "Python exception" in message and "mu = 1.0" in message, message


@pytest.mark.parametrize("implementation", IMPLEMENTATIONS)
def test_controller_fmu_refuses_a_non_finite_measurement(fmus, cache, implementation):
    simulation = CoSimulation(fmus, parameters={"Controller": {"implementation": implementation}}, cache=cache)
    simulation.run(0.004)
    simulation.components["Controller"].set("theta_2", float("nan"))
    with pytest.raises(CoSimulationError) as info:
        simulation.run(0.006)
    simulation.terminate()
    assert info.value.fmu == "Controller" and "non-finite theta" in str(info.value)
    assert len(info.value.result.table) == 3  # t = 0, 2 ms, 4 ms kept


_RELOAD_AGAIN_AND_AGAIN = """
import gc, sys
from pathlib import Path
import numpy as np
from coflex.fmus.master import CoSimulation
assert gc.isenabled()
fmus = {"Plant": Path(sys.argv[1]), "Controller": Path(sys.argv[2])}
ends = []
for attempt in range(50):
    simulation = CoSimulation(fmus, parameters={"Controller": {"mode": "adaptive"}}, cache=Path(sys.argv[3]))
    table = simulation.run(0.02).table
    simulation.terminate()  # frees both instances and unloads both libraries
    ends.append([table[name][-1] for name in ("Plant.payload_x", "Controller.tau_1", "Controller.a_hat_1")])
    gc.collect()
ends = np.array(ends)
print(len(ends), float(np.ptp(ends, axis=0).max()), float(np.abs(ends[0]).min()))
"""


def test_fifty_loads_runs_and_frees_in_one_process_with_the_collector_on(fmus, cache):
    """One process loads, runs, frees and unloads both FMUs 50 times with the cyclic collector
    on and forced after each run, gets the same result every time and exits normally
    (interpreter finalization included)."""
    import subprocess

    completed = subprocess.run([sys.executable, "-c", _RELOAD_AGAIN_AND_AGAIN, str(fmus["Plant"]),
                                str(fmus["Controller"]), str(cache)], check=False, capture_output=True, text=True,
                               timeout=900)
    assert completed.returncode == 0, completed.stderr[-2000:]
    runs, spread, smallest = completed.stdout.split()
    assert int(runs) == 50 and float(spread) == 0.0 and float(smallest) > 0.0, completed.stdout


_FIRST_RUN = r"""
import sys
from pathlib import Path
from coflex.fmus.master import CoSimulation
from coflex.run import RunSettings, component_parameters

fmus, cache = {"Plant": sys.argv[1], "Controller": sys.argv[2]}, Path(sys.argv[3])
for setting in ("paper", "testbed"):
    simulation = CoSimulation(fmus, parameters=component_parameters("adaptive", RunSettings(), setting), cache=cache)
    try:
        simulation.run(0.01)
    finally:
        simulation.terminate()
"""


def test_an_fmu_unpacked_into_a_new_folder_runs_both_settings_on_the_kernels_it_carries(fmus, tmp_path):
    """Each FMU carries numba's cache of its compiled kernels (fmus/build.py): unpacked into a
    new folder, a first run of each setting in a fresh process loads them and compiles nothing
    (numba would rewrite an index and add a data file for each kernel it compiled)."""
    import hashlib
    import subprocess

    def kernels() -> dict[str, str]:
        return {str(p.relative_to(tmp_path)): hashlib.sha256(p.read_bytes()).hexdigest()
                for p in tmp_path.rglob("__pycache__/*.nb[ic]")}

    for fmu in fmus.values():
        extracted(fmu, tmp_path)
    carried = kernels()
    assert sum(name.endswith(".nbi") for name in carried) > 100
    done = subprocess.run([sys.executable, "-c", _FIRST_RUN, str(fmus["Plant"]), str(fmus["Controller"]),
                           str(tmp_path)], capture_output=True, text=True, timeout=900, check=False)
    assert done.returncode == 0, done.stderr[-3000:]
    after = kernels()
    assert after == carried, sorted(set(after.items()) ^ set(carried.items()))[:5]
