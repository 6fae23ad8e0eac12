"""The FMU path against the physics, side by side in one run.

1. The plant alone: ``Plant.step`` plus ``Plant.signals`` (what its FMU computes per step),
   20 s of 2 ms steps of bench_plant.py's cos torque profile.
2. Plant.fmu stepped from fmpy's ``FMU2Slave`` as a master steps it: set the six torques,
   doStep, read every Real output (goal: at least 25x real time).
3. The 22 s adaptive scenario through Plant.fmu and Controller.fmu with the fmpy master
   (Gauss-Seidel, 2 ms; goal: at least 20x real time on a quiet machine), in the paper's
   setting (exact signals) and the testbed's (sensor model on), with where the paper
   setting's time goes: the plant alone on the run's recorded torques, the controller alone
   (its default, compiled law) on the run's recorded inputs, and the rest (master, FMI calls,
   the FMUs' runtime and facades).

Repeats alternate between the measurements, so that all see the same machine load; the
figures are medians (ranges beside them).

Run: python benchmarks/bench_fmus.py [--repeats 5]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
from bench_plant import AMPLITUDE, DT, DURATION, FREQUENCY

SCENARIO = 22.0  # s: the trajectory's 20 s and the hold
STEP = 0.002


def plant_alone(torques: np.ndarray) -> float:
    """Wall time of stepping the plant on ``torques`` (one row per 2 ms step), outputs each step."""
    from coflex.plant import Plant

    plant = Plant()
    signals = np.empty(28)
    start = time.perf_counter()
    for tau in torques:
        plant.step(STEP, tau)
        plant.signals(signals)
    return time.perf_counter() - start


def plant_fmu(unzipdir: Path, torques: np.ndarray) -> float:
    """Wall time of Plant.fmu from fmpy's FMU2Slave on ``torques``: set, doStep, get every output."""
    from fmpy import read_model_description
    from fmpy.fmi2 import FMU2Slave

    description = read_model_description(str(unzipdir))
    variables = {v.name: v for v in description.modelVariables}
    slave = FMU2Slave(guid=description.guid, unzipDirectory=str(unzipdir),
                      modelIdentifier=description.coSimulation.modelIdentifier, instanceName="plant")
    slave.instantiate()
    slave.setupExperiment(startTime=0.0)
    slave.enterInitializationMode()
    slave.exitInitializationMode()
    refs = [variables[f"tau_{n}"].valueReference for n in range(1, 7)]
    outputs = [v.valueReference for v in description.modelVariables if v.causality == "output" and v.type == "Real"]
    start = time.perf_counter()
    for k, tau in enumerate(torques):
        slave.setReal(refs, tau.tolist())
        slave.doStep(currentCommunicationPoint=k * STEP, communicationStepSize=STEP)
        slave.getReal(outputs)
    wall = time.perf_counter() - start
    slave.terminate()
    slave.freeInstance()
    return wall


def cosimulation(fmus, cache: Path, testbed: bool) -> tuple[float, np.ndarray]:
    """Wall time of the adaptive scenario through both FMUs (initialization included), and its table."""
    from coflex.fmus.master import CoSimulation

    parameters = {"Controller": {"mode": "adaptive"}, **({"Plant": {"sensor_model": True}} if testbed else {})}
    simulation = CoSimulation(fmus, parameters=parameters, cache=cache)
    start = time.perf_counter()
    table = simulation.run(SCENARIO).table
    wall = time.perf_counter() - start
    simulation.terminate()
    return wall, table


def controller_alone(inputs: np.ndarray) -> float:
    """Wall time of the Controller.fmu's law (its defaults) on the recorded inputs, one sample each."""
    from coflex.controller import Controller, ControllerConfig

    controller = Controller(ControllerConfig(mode="adaptive", implementation="compiled"))
    start = time.perf_counter()
    for row in inputs:
        controller.step_flat(row)
    return time.perf_counter() - start


def _line(label: str, walls: list[float], simulated: float, steps: int) -> str:
    wall = statistics.median(walls)
    return (f"  {label:<44} {simulated / wall:6.1f}x real time  {wall / steps * 1e6:6.1f} us per step   "
            f"(range {simulated / max(walls):.1f}-{simulated / min(walls):.1f}x)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()

    from coflex.fmus.build import build_fmus
    from coflex.fmus.master import extracted

    start = time.perf_counter()
    fmus = build_fmus(Path(tempfile.mkdtemp()) / "fmus")
    cache = Path(tempfile.mkdtemp())
    unzipdir = extracted(fmus["Plant"], cache)
    profile = AMPLITUDE * np.cos(2 * np.pi * FREQUENCY * (np.arange(round(DURATION / DT)) * DT)[:, None])
    plant_fmu(unzipdir, profile[:10])  # unpack, load the bundled kernels (compiled once)
    cosimulation(fmus, cache, testbed=False)
    print(f"build, first load and compilation: {time.perf_counter() - start:.1f} s")

    walls: dict[str, list[float]] = {name: [] for name in ("plant", "plant_fmu", "paper", "testbed", "plant_recorded",
                                                          "controller")}
    for _ in range(args.repeats):
        walls["plant"].append(plant_alone(profile))
        walls["plant_fmu"].append(plant_fmu(unzipdir, profile))
        wall, table = cosimulation(fmus, cache, testbed=False)
        walls["paper"].append(wall)
        walls["testbed"].append(cosimulation(fmus, cache, testbed=True)[0])
        torques = np.column_stack([table[f"Controller.tau_{n}"] for n in range(1, 7)])[1:]
        names = ([f"Plant.{s}_{n}" for s in ("theta", "omega") for n in range(1, 7)]
                 + [f"Plant.strain_{k}" for k in range(1, 9)]
                 + [f"Plant.payload_{k}" for k in ("x", "y", "phi", "vx", "vy", "omega")])
        inputs = np.ascontiguousarray(np.column_stack([table[n] for n in names])[:-1])
        walls["plant_recorded"].append(plant_alone(torques))
        walls["controller"].append(controller_alone(inputs))

    steps = round(DURATION / DT)
    scenario_steps = round(SCENARIO / STEP)
    print(f"\nmedians of {args.repeats} repeats, 2 ms steps")
    print(f"Plant.fmu ({DURATION:g} s of the cos torque profile):")
    print(_line("the plant alone (step + signals)", walls["plant"], DURATION, steps))
    print(_line("Plant.fmu from fmpy (set, doStep, get all)", walls["plant_fmu"], DURATION, steps)
          + "   goal >= 25x")
    print(f"the {SCENARIO:g} s adaptive scenario, both FMUs, fmpy master (Gauss-Seidel):")
    print(_line("paper setting (exact signals)", walls["paper"], SCENARIO, scenario_steps) + "   goal >= 20x")
    print(_line("testbed setting (sensor model on)", walls["testbed"], SCENARIO, scenario_steps))
    paper = statistics.median(walls["paper"])
    parts = {"the plant alone on the run's torques": statistics.median(walls["plant_recorded"]),
             "the compiled law alone on the run's inputs": statistics.median(walls["controller"])}
    parts["master, FMI calls, runtime and facades"] = paper - sum(parts.values())
    print("  where the paper setting's time goes:")
    for label, wall in parts.items():
        print(f"    {label:<42} {wall / scenario_steps * 1e6:6.1f} us per step  {wall / paper:5.0%}")


if __name__ == "__main__":
    main()
