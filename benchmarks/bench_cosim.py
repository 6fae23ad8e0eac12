"""Co-simulation benchmark: the full 20 s adaptive scenario through Plant.fmu and
Controller.fmu with the fmpy master (2 ms steps, Gauss-Seidel).

Prints the wall time of ``CoSimulation.run`` (initialization included; median and range of
repeats), the real-time factor, and where the time goes: the plant (its step and the output
evaluation the FMU does after each step) and the controller re-run alone on the recorded
inputs (medians of as many repeats); the rest is the FMI calls, pythonfmu's C-Python bridge,
the FMU facades and the master.

Run: python benchmarks/bench_cosim.py [--repeats 5]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

STOP = 20.0
STEP = 0.002


def _median_wall(setup, repeats: int) -> float:
    """Median wall time of ``setup()()`` (the set-up itself not timed)."""
    walls = []
    for _ in range(repeats):
        run = setup()
        start = time.perf_counter()
        run()
        walls.append(time.perf_counter() - start)
    return statistics.median(walls)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()

    from controller import Controller, ControllerConfig, Measurements
    from fmus.build import build_fmus
    from fmus.master import CoSimulation
    from plant import Plant

    fmus = build_fmus(Path(tempfile.mkdtemp()) / "fmus")
    cache = Path(tempfile.mkdtemp())
    start = time.perf_counter()
    warm = CoSimulation(fmus, cache=cache)
    warm.run(0.01)
    warm.terminate()
    print(f"first load (extraction, numba compile of the bundled kernel): {time.perf_counter() - start:.1f} s")
    walls, initializations = [], []
    for _ in range(args.repeats):
        simulation = CoSimulation(fmus, parameters={"Controller": {"mode": "adaptive"}}, cache=cache)
        start = time.perf_counter()
        simulation.initialize()
        initializations.append(time.perf_counter() - start)
        table = simulation.run(STOP).table
        walls.append(time.perf_counter() - start)
        simulation.terminate()
    wall = statistics.median(walls)

    # the plant alone on the recorded torques, the controller alone on the recorded sensors
    torques = np.column_stack([table[f"Controller.tau_{n}"] for n in range(1, 7)])[1:]
    names = ([f"Plant.theta_{n}" for n in range(1, 7)] + [f"Plant.omega_{n}" for n in range(1, 7)]
             + [f"Plant.strain_{k}" for k in range(1, 9)])
    sensors = np.column_stack([table[n] for n in names])[:-1]
    measurements = [Measurements(row[0:6], row[6:12], row[12:20]) for row in sensors]

    def plant_steps(outputs: bool):
        plant = Plant()

        def run() -> None:
            for tau in torques:
                plant.step(STEP, tau)
                if outputs:
                    plant.outputs()
        return run

    def controller_samples():
        controller = Controller(ControllerConfig(mode="adaptive"))

        def run() -> None:
            for sample in measurements:
                controller.step(sample)
        return run

    plant_step_wall = _median_wall(lambda: plant_steps(False), args.repeats)
    plant_wall = _median_wall(lambda: plant_steps(True), args.repeats)
    controller_wall = _median_wall(controller_samples, args.repeats)
    rest = wall - plant_wall - controller_wall
    steps = STOP / STEP
    print(f"\nadaptive scenario, {STOP:g} s, {STEP * 1e3:g} ms steps, Gauss-Seidel, fmpy master")
    print(f"  wall time (median of {args.repeats})  {wall:7.2f} s   range {min(walls):.2f}-{max(walls):.2f}, runs: "
          + ", ".join(f"{w:.2f}" for w in walls))
    print(f"  real-time factor          {STOP / wall:7.1f}   range {STOP / max(walls):.1f}-{STOP / min(walls):.1f}")
    print(f"  per communication step    {wall / steps * 1e6:7.0f} us")
    print(f"  initialization (median)   {statistics.median(initializations):7.2f} s  (included in the wall time)")
    print(f"  plant (alone)             {plant_wall:7.2f} s  {plant_wall / wall:5.0%}   "
          f"step {plant_step_wall / steps * 1e6:.0f} us + outputs {(plant_wall - plant_step_wall) / steps * 1e6:.0f} us")
    print(f"  controller (alone)        {controller_wall:7.2f} s  {controller_wall / wall:5.0%}   "
          f"{controller_wall / steps * 1e6:.0f} us per sample")
    print(f"  master + FMI + bridge     {rest:7.2f} s  {rest / wall:5.0%}   {rest / steps * 1e6:.0f} us per step")


if __name__ == "__main__":
    main()
