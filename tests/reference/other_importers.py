"""The coupled FMUs run by two other FMI importers, in-process: the Ecos co-simulation engine
(``ecospy``) and the Open Simulation Platform's libcosim (``libcosimpy``).

Run as ``python -m tests.reference.other_importers ENGINE PLANT_FMU CONTROLLER_FMU MODE STEPS
OUT.npy`` (ENGINE ecos, libcosim, or together: fmpy's master, Ecos and libcosim one after the
other in this one process, their payload poses stacked), or ``ecos-ssp SSP STEPS OUT.npy``.
"""

from __future__ import annotations

import sys

import numpy as np
from fmpy import read_model_description

STEP = 0.002
PLANT_OUTPUTS = ([f"theta_{n}" for n in range(1, 7)] + [f"omega_{n}" for n in range(1, 7)]
                 + [f"strain_{k}" for k in range(1, 9)]
                 + ["payload_x", "payload_y", "payload_phi", "payload_vx", "payload_vy", "payload_omega"])
TORQUES = [f"tau_{n}" for n in range(1, 7)]


def run_ecos(plant: str, controller: str, mode: str, steps: int) -> np.ndarray:
    from ecospy import EcosSimulation, EcosSimulationStructure

    with EcosSimulationStructure() as structure:
        structure.add_model("Controller", controller)
        structure.add_model("Plant", plant)
        for name in TORQUES:
            structure.make_real_connection(f"Controller::{name}", f"Plant::{name}")
        for name in PLANT_OUTPUTS:
            structure.make_real_connection(f"Plant::{name}", f"Controller::{name}")
        structure.add_parameter_set("scenario", {"Controller::mode": mode})
        with EcosSimulation(structure=structure, step_size=STEP) as simulation:
            simulation.init(parameter_set="scenario")
            return _ecos_poses(simulation, steps)


def _ecos_poses(simulation, steps: int) -> np.ndarray:
    """The payload pose at t = 0 and after every step."""
    rows = [[simulation.get_real(f"Plant::payload_{k}") for k in ("x", "y", "phi")]]
    for _ in range(steps):
        simulation.step(1)
        rows.append([simulation.get_real(f"Plant::payload_{k}") for k in ("x", "y", "phi")])
    simulation.terminate()
    return np.array(rows)


def run_ecos_ssp(ssp: str, steps: int) -> np.ndarray:
    """Ecos opening the .ssp archive the master exports (default parameters: adaptive)."""
    from ecospy import EcosSimulation

    with EcosSimulation(ssp_path=ssp, step_size=STEP) as simulation:
        simulation.init()
        return _ecos_poses(simulation, steps)


def run_libcosim(plant: str, controller: str, mode: str, steps: int) -> np.ndarray:
    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
    from libcosimpy.CosimObserver import CosimObserver
    from libcosimpy.CosimSlave import CosimLocalSlave

    log_output_level(CosimLogLevel.ERROR)
    refs = {}
    for name, path in (("Plant", plant), ("Controller", controller)):
        refs[name] = {v.name: v.valueReference for v in read_model_description(path).modelVariables}
    execution = CosimExecution.from_step_size(step_size=int(round(STEP * 1e9)))  # nanoseconds
    controller_index = execution.add_local_slave(CosimLocalSlave(fmu_path=controller, instance_name="Controller"))
    plant_index = execution.add_local_slave(CosimLocalSlave(fmu_path=plant, instance_name="Plant"))
    for name in TORQUES:
        execution.connect_real_variables(controller_index, refs["Controller"][name], plant_index, refs["Plant"][name])
    for name in PLANT_OUTPUTS:
        execution.connect_real_variables(plant_index, refs["Plant"][name], controller_index, refs["Controller"][name])
    execution.string_initial_value(controller_index, refs["Controller"]["mode"], mode)
    observer = CosimObserver.create_last_value()
    execution.add_observer(observer)
    pose_refs = [refs["Plant"][f"payload_{k}"] for k in ("x", "y", "phi")]
    rows = []
    execution.step(1)  # libcosim initializes on its first step
    rows.append(observer.last_real_values(plant_index, pose_refs))
    for _ in range(steps - 1):
        execution.step(1)
        rows.append(observer.last_real_values(plant_index, pose_refs))
    return np.array(rows)


def run_together(plant: str, controller: str, mode: str, steps: int) -> np.ndarray:
    """fmpy's master (Jacobi), Ecos and libcosim in this process: rows 0..steps of each."""
    from coflex.fmus.master import CoSimulation

    simulation = CoSimulation({"Plant": plant, "Controller": controller}, parameters={"Controller": {"mode": mode}},
                              ordering="jacobi")
    table = simulation.run(steps * STEP).table
    simulation.terminate()
    fmpy_poses = np.column_stack([table[f"Plant.payload_{k}"] for k in ("x", "y", "phi")])
    ecos_poses = run_ecos(plant, controller, mode, steps)
    libcosim_poses = np.vstack([fmpy_poses[:1], run_libcosim(plant, controller, mode, steps)])
    return np.stack([fmpy_poses, ecos_poses, libcosim_poses])


def main(argv: list[str]) -> None:
    if argv[0] == "ecos-ssp":
        _, ssp, steps, out = argv
        np.save(out, run_ecos_ssp(ssp, int(steps)))
    else:
        engine, plant, controller, mode, steps, out = argv
        runner = {"ecos": run_ecos, "libcosim": run_libcosim, "together": run_together}[engine]
        np.save(out, runner(plant, controller, mode, int(steps)))


if __name__ == "__main__":
    main(sys.argv[1:])
