"""Plant.fmu benchmark: this plant's FMU against the payload-pose formulation's, stepped from fmpy.

Both Plant.fmu are built (this tree's with its own fmus/build.py; the old one from the
commit ``--baseline``, exported from git to ~/.cache/coflex/bench_plant_fmu/<commit>/ and
built there with that commit's own build, in a subprocess), loaded into one process (their
bundled packages have different names) and stepped alike from fmpy's FMU2Slave: each 2 ms
step sets the six torques (the cos profile of bench_plant.py), calls doStep and reads every
output, as a master does. Repeats alternate between the two FMUs; the figures are medians of
steps per second over 20 s of simulated time.

Run: python benchmarks/bench_plant_fmu.py [--repeats 3] [--baseline COMMIT]
"""

from __future__ import annotations

import argparse
import io
import os
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

import numpy as np
from bench_plant import AMPLITUDE, BASELINE, DT, DURATION, FREQUENCY, ROOT


def baseline_fmu(commit: str) -> Path:
    """Plant.fmu as the commit ``commit`` builds it."""
    target = Path.home() / ".cache" / "coflex" / "bench_plant_fmu" / commit
    fmu = target / "fmus" / "Plant.fmu"
    if not fmu.exists():
        source = target / "source"
        source.mkdir(parents=True, exist_ok=True)
        archive = subprocess.run(["git", "-C", str(ROOT), "archive", commit], capture_output=True,
                                 check=True).stdout
        with tarfile.open(fileobj=io.BytesIO(archive)) as tar:
            tar.extractall(source, filter="data")
        subprocess.run([sys.executable, "-c", f"from fmus.build import build_fmu; build_fmu('Plant', {str(fmu.parent)!r})"],
                       cwd=source, env={**os.environ, "PYTHONPATH": str(source)}, check=True)
    return fmu


def stepper(path: Path):
    """An instantiated, initialized FMU2Slave with its torque and output references."""
    from fmpy import read_model_description
    from fmpy.fmi2 import FMU2Slave

    from fmus.master import extracted

    unzipdir = extracted(path)
    description = read_model_description(str(unzipdir))
    variables = {v.name: v for v in description.modelVariables}
    slave = FMU2Slave(guid=description.guid, unzipDirectory=str(unzipdir),
                      modelIdentifier=description.coSimulation.modelIdentifier, instanceName="plant")
    slave.instantiate()
    slave.setupExperiment(startTime=0.0)
    slave.enterInitializationMode()
    slave.exitInitializationMode()
    torques = [variables[f"tau_{n}"].valueReference for n in range(1, 7)]
    outputs = [v.valueReference for v in description.modelVariables if v.causality == "output" and v.type == "Real"]
    return slave, torques, outputs


def run(path: Path, profile: np.ndarray) -> float:
    """Wall time of 20 s of 2 ms steps (set torques, doStep, read every output)."""
    slave, torques, outputs = stepper(path)
    start = time.perf_counter()
    for k, tau in enumerate(profile):
        slave.setReal(torques, tau.tolist())
        slave.doStep(currentCommunicationPoint=k * DT, communicationStepSize=DT)
        slave.getReal(outputs)
    wall = time.perf_counter() - start
    slave.terminate()
    slave.freeInstance()
    return wall


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--baseline", default=BASELINE, help="git commit of the formulation to compare with")
    args = parser.parse_args()

    from fmus.build import build_fmu

    start = time.perf_counter()
    fmus = {"old": baseline_fmu(args.baseline), "new": build_fmu("Plant", Path(tempfile.mkdtemp()))}
    profile = AMPLITUDE * np.cos(2 * np.pi * FREQUENCY * (np.arange(round(DURATION / DT)) * DT)[:, None])
    for path in fmus.values():  # unpack, compile or load the bundled kernel
        run(path, profile[:10])
    print(f"build + first load: {time.perf_counter() - start:.1f} s")
    walls = {name: [] for name in fmus}
    for _ in range(args.repeats):
        for name, path in fmus.items():
            walls[name].append(run(path, profile))
    steps = len(profile)
    rates = {name: steps / statistics.median(w) for name, w in walls.items()}
    print(f"Plant.fmu from fmpy, {DURATION:g} s of 2 ms steps (cos profile), old = {args.baseline[:10]}")
    for name in fmus:
        print(f"  {name}: {rates[name]:8.0f} steps/s   ({statistics.median(walls[name]) / steps * 1e6:.1f} us per step; "
              f"runs {', '.join(f'{w:.3f}' for w in walls[name])} s)")
    print(f"  new / old: x{rates['new'] / rates['old']:.2f}")
    sys.stdout.flush()


if __name__ == "__main__":
    main()
