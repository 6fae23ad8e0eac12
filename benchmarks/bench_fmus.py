"""The FMU path against the physics, side by side in one run, before and after issue 26.

1. The plant alone: ``Plant.step`` plus ``Plant.signals`` (what its FMU computes per step),
   20 s of 2 ms steps of bench_plant.py's cos torque profile.
2. Plant.fmu stepped from fmpy's ``FMU2Slave`` as a master steps it: set the six torques,
   doStep, read every Real output.
3. The 22 s adaptive scenario through Plant.fmu and Controller.fmu with the fmpy master
   (Gauss-Seidel, 2 ms) in both of ``coflex run``'s settings, with its parameters
   (:func:`coflex.run.component_parameters`): the paper's (exact signals, ideal actuators)
   and the testbed's (the sensed loop, the sensor imperfections, the actuators' delay and
   friction, the delay-predicting controller); goals 50x and 40x real time, the testbed
   within 20 % of the paper's time. The same again with each run in a process of its own,
   numba's reference counts atomic (numba's own) and single-thread (plant.jit: what ``coflex
   run`` and the FMUs' worker processes use), side by side. Where the paper setting's time goes:
   the plant alone on the run's recorded torques, the controller alone (its compiled law) on
   the run's recorded inputs, and the rest (master, FMI calls, the FMUs' runtime and facades).

4. Where the ``exudyn`` package is installed (``pip install exudyn``): an independent Exudyn
   model of the same chain (tests/reference/exudyn_chain.py: geometrically exact beam elements,
   revolute joints closing the loop, written from testbed.md alone) on the same 2 s of the cos
   profile beside Plant.fmu, both undamped (their damping laws differ): both real-time factors,
   their ratio (goal: Plant.fmu >= 10x Exudyn) and the largest distance between their payload
   positions. Exudyn at 0.4 ms steps (converged to 1e-8 m) and at 2 ms (one per period).
5. Standalone FMUs (``coflex build-fmus --standalone``) on both of their paths, in process and
   out of process (a worker per instance): their sizes, per-step cost of the 22 s adaptive
   co-simulation, the first and a later ``fmi2Instantiate`` (bench_standalone.py, which
   also runs alone; ``--skip-standalone`` leaves this out).

"before" is the same plant with ``exponential_step`` off (Plant.fmu's parameter): the
Rosenbrock-W method alone, the integrator before issue 26. Repeats alternate between all
measurements, so that all see the same machine load; the figures are medians (ranges beside).

Run: python benchmarks/bench_fmus.py [--repeats 5] [--skip-standalone]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from bench_plant import AMPLITUDE, DT, DURATION, FREQUENCY

SCENARIO = 22.0  # s: the trajectory's 20 s and the hold
STEP = 0.002


def plant_alone(torques: np.ndarray, exponential: bool = True, actuators=None) -> float:
    """Wall time of stepping the plant on ``torques`` (one row per 2 ms step), outputs each step."""
    from coflex.plant import Plant, default_parameters

    plant = Plant(default_parameters(exponential_step=exponential), actuators)
    signals = np.empty(28)
    start = time.perf_counter()
    for tau in torques:
        plant.step(STEP, tau)
        plant.signals(signals)
    return time.perf_counter() - start


def plant_fmu(unzipdir: Path, torques: np.ndarray, exponential: bool = True, damping_ratio: float | None = None) -> float:
    """Wall time of Plant.fmu from fmpy's FMU2Slave on ``torques``: set, doStep, get every output."""
    from fmpy import read_model_description
    from fmpy.fmi2 import FMU2Slave

    description = read_model_description(str(unzipdir))
    variables = {v.name: v for v in description.modelVariables}
    slave = FMU2Slave(guid=description.guid, unzipDirectory=str(unzipdir),
                      modelIdentifier=description.coSimulation.modelIdentifier, instanceName="plant")
    slave.instantiate()
    slave.setupExperiment(startTime=0.0)
    slave.setBoolean([variables["exponential_step"].valueReference], [exponential])
    if damping_ratio is not None:
        slave.setReal([variables["damping_ratio"].valueReference], [damping_ratio])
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


def cosimulation(fmus, cache: Path, setting: str, exponential: bool = True) -> tuple[float, np.ndarray]:
    """Wall time of the adaptive scenario through both FMUs in ``setting`` with ``coflex run``'s
    parameters (initialization included), and its table."""
    from coflex.fmus.master import CoSimulation

    from coflex.run import RunSettings, component_parameters

    parameters = component_parameters("adaptive", RunSettings(), setting)
    parameters["Plant"]["exponential_step"] = exponential
    simulation = CoSimulation(fmus, parameters=parameters, cache=cache)
    start = time.perf_counter()
    table = simulation.run(SCENARIO).table
    wall = time.perf_counter() - start
    simulation.terminate()
    return wall, table


def cosimulation_child(fmus, cache: Path, setting: str, refcounts: str) -> float:
    """:func:`cosimulation`'s wall time in a process of its own whose numba counts references
    as ``refcounts`` says (COFLEX_NUMBA_REFCOUNTS, plant.jit: fixed per process); the second
    of two runs there, as in this process (the first loads the FMUs' kernels)."""
    script = ("import json, sys\n"
              "from pathlib import Path\n"
              "from bench_fmus import cosimulation\n"
              "fmus = {k: Path(v) for k, v in json.loads(sys.argv[1]).items()}\n"
              "print([cosimulation(fmus, Path(sys.argv[2]), sys.argv[3])[0] for _ in range(2)][-1])\n")
    done = subprocess.run([sys.executable, "-c", script, json.dumps({k: str(v) for k, v in fmus.items()}), str(cache),
                           setting], cwd=Path(__file__).parent, capture_output=True, text=True, check=False,
                          env={**os.environ, "COFLEX_NUMBA_REFCOUNTS": refcounts})
    if done.returncode != 0:
        raise RuntimeError(f"the co-simulation with {refcounts} reference counts failed:\n{done.stderr[-3000:]}")
    return float(done.stdout.split()[-1])


EXUDYN_DURATION = 2.0  # s: the side-by-side run of issue 26


def exudyn_model():
    """tests/reference/exudyn_chain.py where the exudyn package is installed, else None."""
    try:
        import exudyn  # noqa: F401
    except ImportError:
        return None
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    from tests.reference import exudyn_chain

    return exudyn_chain


def payload_positions(torques: np.ndarray) -> np.ndarray:
    """The undamped plant's payload position (x, y) at every period of ``torques``, the start
    included: what the Exudyn model's positions are compared with."""
    from coflex.plant import Plant, default_parameters

    plant = Plant(default_parameters(damping_ratio=0.0))
    positions = [plant.outputs().payload_pose[:2].copy()]
    for tau in torques:
        plant.step(STEP, tau)
        positions.append(plant.outputs().payload_pose[:2].copy())
    return np.array(positions)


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
    parser.add_argument("--skip-standalone", action="store_true", help="leave out the standalone FMUs' two paths")
    args = parser.parse_args()

    from coflex.fmus.build import build_fmus
    from coflex.fmus.master import extracted

    start = time.perf_counter()
    fmus = build_fmus(Path(tempfile.mkdtemp()) / "fmus")
    cache = Path(tempfile.mkdtemp())
    unzipdir = extracted(fmus["Plant"], cache)
    profile = AMPLITUDE * np.cos(2 * np.pi * FREQUENCY * (np.arange(round(DURATION / DT)) * DT)[:, None])
    plant_fmu(unzipdir, profile[:10])  # unpack, load the bundled kernels (compiled once)
    for setting in ("paper", "testbed"):
        cosimulation(fmus, cache, setting)
    print(f"build, first load and compilation: {time.perf_counter() - start:.1f} s")

    exudyn = exudyn_model()
    exudyn_steps = round(EXUDYN_DURATION / STEP)
    references: dict[int, dict] = {}
    versions = {"after": True, "before": False}
    walls: dict[str, list[float]] = {}
    for _ in range(args.repeats):
        for version, exponential in versions.items():
            walls.setdefault(f"plant {version}", []).append(plant_alone(profile, exponential))
            walls.setdefault(f"plant_fmu {version}", []).append(plant_fmu(unzipdir, profile, exponential))
            for setting in ("paper", "testbed"):
                wall, table = cosimulation(fmus, cache, setting, exponential)
                walls.setdefault(f"{setting} {version}", []).append(wall)
                if setting == "paper" and exponential:
                    paper_table = table
        torques = np.column_stack([paper_table[f"Controller.tau_{n}"] for n in range(1, 7)])[1:]
        names = ([f"Plant.{s}_{n}" for s in ("theta", "omega") for n in range(1, 7)]
                 + [f"Plant.strain_{k}" for k in range(1, 9)]
                 + [f"Plant.payload_{k}" for k in ("x", "y", "phi", "vx", "vy", "omega")])
        inputs = np.ascontiguousarray(np.column_stack([paper_table[n] for n in names])[:-1])
        for setting in ("paper", "testbed"):
            for refcounts in ("atomic", "single-thread"):
                walls.setdefault(f"{setting} child {refcounts}", []).append(
                    cosimulation_child(fmus, cache, setting, refcounts))
        walls.setdefault("plant_recorded", []).append(plant_alone(torques))
        walls.setdefault("controller", []).append(controller_alone(inputs))
        if exudyn is not None:
            walls.setdefault("exudyn plant_fmu", []).append(plant_fmu(unzipdir, profile[:exudyn_steps],
                                                                      damping_ratio=0.0))
            for per_period in (5, 1):
                reference = exudyn.simulate(EXUDYN_DURATION, STEP, phase="cos", damping_ratio=0.0,
                                            steps_per_period=per_period)
                walls.setdefault(f"exudyn {per_period}", []).append(reference["wall_time_s"])
                references[per_period] = reference

    steps = round(DURATION / DT)
    scenario_steps = round(SCENARIO / STEP)
    median = {name: statistics.median(values) for name, values in walls.items()}
    print(f"\nmedians of {args.repeats} repeats, 2 ms steps; before = Rosenbrock-W alone (exponential_step off)")
    print(f"Plant.fmu ({DURATION:g} s of the cos torque profile):")
    for version in versions:
        print(_line(f"the plant alone (step + signals), {version}", walls[f"plant {version}"], DURATION, steps))
    for version in versions:
        print(_line(f"Plant.fmu from fmpy (set, doStep, get all), {version}", walls[f"plant_fmu {version}"],
                    DURATION, steps))
    print(f"  Plant.fmu after / before: x{median['plant_fmu before'] / median['plant_fmu after']:.2f}")
    print(f"the {SCENARIO:g} s adaptive scenario, both FMUs, fmpy master (Gauss-Seidel), coflex run's parameters:")
    for setting, goal in (("paper", 50), ("testbed", 40)):
        for version in versions:
            print(_line(f"{setting} setting, {version}", walls[f"{setting} {version}"], SCENARIO, scenario_steps)
                  + (f"   goal >= {goal}x" if version == "after" else ""))
        print(f"  {setting} after / before: x{median[f'{setting} before'] / median[f'{setting} after']:.2f}")
    for version in versions:
        ratio = median[f"testbed {version}"] / median[f"paper {version}"]
        print(f"  testbed / paper time, {version}: {ratio:.2f}" + ("   goal <= 1.20" if version == "after" else ""))
    print("  the same (after), each run in a process of its own, numba's reference counts atomic (numba's) and "
          "single-thread (coflex run's and the FMUs' workers', plant.jit):")
    for setting, goal in (("paper", 50), ("testbed", 40)):
        for refcounts in ("atomic", "single-thread"):
            print(_line(f"{setting} setting, {refcounts}", walls[f"{setting} child {refcounts}"], SCENARIO,
                        scenario_steps) + (f"   goal >= {goal}x" if refcounts == "single-thread" else ""))
        print(f"  {setting} single-thread / atomic: "
              f"x{median[f'{setting} child atomic'] / median[f'{setting} child single-thread']:.2f}")
    ratio = median["testbed child single-thread"] / median["paper child single-thread"]
    print(f"  testbed / paper time, single-thread: {ratio:.2f}   goal <= 1.20")
    if exudyn is None:
        print("Exudyn: not installed (pip install exudyn), the side-by-side with it left out")
    else:
        print(f"Plant.fmu beside an independent Exudyn model of the chain ({EXUDYN_DURATION:g} s of the cos profile):")
        print(_line("Plant.fmu from fmpy (set, doStep, get all)", walls["exudyn plant_fmu"], EXUDYN_DURATION,
                    exudyn_steps))
        ours = payload_positions(profile[:exudyn_steps])
        for per_period, reference in references.items():
            distance = np.max(np.hypot(*(ours - np.asarray(reference["payload_pose"])[:, :2]).T))
            name = f"exudyn {per_period}"
            print(_line(f"Exudyn, {STEP / per_period * 1e3:g} ms steps (time integration alone)", walls[name],
                        EXUDYN_DURATION, exudyn_steps))
            print(f"    Plant.fmu / Exudyn speed: x{median[name] / median['exudyn plant_fmu']:.1f}   goal >= 10"
                  f"   largest distance of the payload positions {distance:.1e} m")
    paper = median["paper after"]
    parts = {"the plant alone on the run's torques": median["plant_recorded"],
             "the compiled law alone on the run's inputs": median["controller"]}
    parts["master, FMI calls, runtime and facades"] = paper - sum(parts.values())
    print("  where the paper setting's time goes (after):")
    for label, wall in parts.items():
        print(f"    {label:<42} {wall / scenario_steps * 1e6:6.1f} us per step  {wall / paper:5.0%}")
    if not args.skip_standalone:
        from bench_standalone import compare_paths

        print("\nstandalone FMUs (coflex build-fmus --standalone), in process and out of process:")
        compare_paths(min(args.repeats, 3))


if __name__ == "__main__":
    main()
