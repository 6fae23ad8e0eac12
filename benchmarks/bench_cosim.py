"""Co-simulation benchmark: the full 20 s adaptive scenario through Plant.fmu and
Controller.fmu with the fmpy master (2 ms steps, Gauss-Seidel).

Prints wall time (median of repeats), real-time factor, and the share of the plant, the
controller and the master/FMI layer: the plant and the controller are re-run alone on the
recorded inputs, the rest is FMI calls, pythonfmu's C-Python bridge and the master.

Run: python benchmarks/bench_cosim.py [--repeats 3]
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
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
    walls = []
    for _ in range(args.repeats):
        simulation = CoSimulation(fmus, parameters={"Controller": {"mode": "adaptive"}}, cache=cache)
        start = time.perf_counter()
        table = simulation.run(STOP).table
        walls.append(time.perf_counter() - start)
        simulation.terminate()
    wall = statistics.median(walls)

    # the plant alone on the recorded torques, the controller alone on the recorded sensors
    torques = np.column_stack([table[f"Controller.tau_{n}"] for n in range(1, 7)])[1:]
    plant = Plant()
    start = time.perf_counter()
    for tau in torques:
        plant.step(STEP, tau)
    plant_wall = time.perf_counter() - start
    names = ([f"Plant.theta_{n}" for n in range(1, 7)] + [f"Plant.omega_{n}" for n in range(1, 7)]
             + [f"Plant.strain_{k}" for k in range(1, 9)])
    sensors = np.column_stack([table[n] for n in names])[:-1]
    controller = Controller(ControllerConfig(mode="adaptive"))
    start = time.perf_counter()
    for row in sensors:
        controller.step(Measurements(row[0:6], row[6:12], row[12:20]))
    controller_wall = time.perf_counter() - start
    rest = wall - plant_wall - controller_wall
    print(f"\nadaptive scenario, {STOP:g} s, {STEP * 1e3:g} ms steps, Gauss-Seidel, fmpy master")
    print(f"  wall time (median of {args.repeats})  {wall:7.2f} s   runs: " + ", ".join(f"{w:.2f}" for w in walls))
    print(f"  real-time factor          {STOP / wall:7.1f}")
    print(f"  per communication step    {wall / (STOP / STEP) * 1e6:7.0f} us")
    print(f"  plant (alone)             {plant_wall:7.2f} s  {plant_wall / wall:5.0%}")
    print(f"  controller (alone)        {controller_wall:7.2f} s  {controller_wall / wall:5.0%}")
    print(f"  master + FMI + bridge     {rest:7.2f} s  {rest / wall:5.0%}")


if __name__ == "__main__":
    main()
