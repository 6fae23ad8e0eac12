"""Plant benchmark: this plant against the payload-pose formulation it replaced, side by side.

2 modes per beam, 2 ms steps, 20 s of the sinusoidal torque profile of issue 2:
tau_n = A_n sin(2 pi f_n t) (or cos), A = (0.5, -0.4, 0.2, -0.2, 0.4, -0.5) N m,
f = (0.5, ..., 1.5) Hz. Sin-phase torques have a non-zero mean impulse, so the payload drifts
upwards and arm 1 comes within a few degrees of full stretch at about t = 4 s (the old
formulation's coordinates are ill-conditioned there); the cos phase stays well inside the
workspace. Each formulation runs at its default tolerances on the same profile, alternating
repeat by repeat so that both see the same machine load; the figures are medians.

Measured per formulation: wall time of ``step`` alone and of ``step`` plus ``outputs`` (the
closed loop's and the FMU's pattern), real-time factor, right-hand sides and internal steps
per 2 ms step, and the accuracy that buys: the largest error of theta, omega, the payload
pose and the strains every 0.2 s against this plant at tolerances 1e-5 times tighter.

The old formulation is read from git (``--baseline``, default: the landed main before issue
14), exported to ~/.cache/coflex/bench_plant/<commit>/ and imported as ``plant_baseline``
(its numba kernel is compiled there once).

Run: python benchmarks/bench_plant.py [--repeats 3] [--modes-per-beam 2] [--baseline COMMIT]
"""

from __future__ import annotations

import argparse
import importlib
import io
import statistics
import subprocess
import sys
import tarfile
import time
from pathlib import Path

import numpy as np

AMPLITUDE = np.array([0.5, -0.4, 0.2, -0.2, 0.4, -0.5])
FREQUENCY = np.array([0.5, 0.7, 0.9, 1.1, 1.3, 1.5])
DT = 0.002
DURATION = 20.0
BASELINE = "d88fb3ceaa2c83318edc196d4c50e325f04a0695"  # payload-pose coordinates (main before issue 14)
ROOT = Path(__file__).resolve().parent.parent
SAMPLE_EVERY = 100  # steps: accuracy every 0.2 s
OUTPUTS = ("theta", "omega", "payload_pose", "strain")


def baseline_plant(commit: str):
    """The ``plant`` package at ``commit``, imported as ``plant_baseline``."""
    target = Path.home() / ".cache" / "coflex" / "bench_plant" / commit
    package = target / "plant_baseline"
    if not package.exists():
        archive = subprocess.run(["git", "-C", str(ROOT), "archive", commit, "plant"], capture_output=True,
                                 check=True).stdout
        target.mkdir(parents=True, exist_ok=True)
        with tarfile.open(fileobj=io.BytesIO(archive)) as tar:
            tar.extractall(target, filter="data")
        (target / "plant").rename(package)
    sys.path.insert(0, str(target))
    try:
        return importlib.import_module("plant_baseline")
    finally:
        sys.path.remove(str(target))


def torques(phase: str) -> np.ndarray:
    wave = np.sin if phase == "sin" else np.cos
    return AMPLITUDE * wave(2 * np.pi * FREQUENCY * (np.arange(round(DURATION / DT)) * DT)[:, None])


def run(package, modes: int, profile: np.ndarray, with_outputs: bool, **tolerances):
    """One 20 s run; returns (wall time, plant, failure or None)."""
    plant = package.Plant(package.default_parameters(modes_per_beam=modes, **tolerances))
    failure = None
    start = time.perf_counter()
    for tau in profile:
        try:
            plant.step(DT, tau)
        except package.StepError as error:
            failure = str(error)
            break
        if with_outputs:
            plant.outputs()
    wall = time.perf_counter() - start
    return wall, plant, failure


def sampled(package, modes: int, profile: np.ndarray, **tolerances) -> list:
    plant = package.Plant(package.default_parameters(modes_per_beam=modes, **tolerances))
    samples = []
    for k, tau in enumerate(profile):
        plant.step(DT, tau)
        if k % SAMPLE_EVERY == SAMPLE_EVERY - 1:
            samples.append(plant.outputs())
    return samples


def errors(samples, reference) -> dict[str, float]:
    out = {}
    for name in OUTPUTS:
        difference = np.array([getattr(s, name) - getattr(r, name) for s, r in zip(samples, reference)])
        if name in ("theta", "payload_pose"):  # angles on (-pi, pi]
            columns = slice(None) if name == "theta" else slice(2, 3)
            difference[:, columns] = np.angle(np.exp(1j * difference[:, columns]))
        out[name] = float(np.max(np.abs(difference)))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--modes-per-beam", type=int, default=2)
    parser.add_argument("--baseline", default=BASELINE, help="git commit of the formulation to compare with")
    args = parser.parse_args()
    modes = args.modes_per_beam

    start = time.perf_counter()
    from coflex import plant
    packages = {"old": baseline_plant(args.baseline), "new": plant}
    for package in packages.values():  # compile or load the cached kernels
        p = package.Plant(package.default_parameters(modes_per_beam=modes))
        p.step(DT, np.zeros(6))
        p.outputs()
    print(f"import + first steps (kernel compile or cache load): {time.perf_counter() - start:.1f} s")
    print(f"old = plant at {args.baseline[:10]} (payload-pose coordinates), new = this plant (coordinate charts)")

    for phase in ("sin", "cos"):
        profile = torques(phase)
        tight = {"rtol": 1e-11, "atol_position": 1e-13, "atol_velocity": 1e-11}
        reference = sampled(plant, modes, profile, **tight)
        print(f"\nprofile {phase}(2 pi f t), {modes} modes per beam, dt = {DT * 1e3:g} ms, {DURATION:g} s")
        walls = {(name, mode): [] for name in packages for mode in ("step", "step+outputs")}
        result = {}
        for _ in range(args.repeats):
            for mode in ("step", "step+outputs"):
                for name, package in packages.items():
                    wall, p, failure = run(package, modes, profile, mode == "step+outputs")
                    walls[name, mode].append(wall)
                    result[name] = (p, failure)
        accuracy = {name: errors(sampled(package, modes, profile), reference) for name, package in packages.items()}
        print(f"  {'':22s} {'old':>12s} {'new':>12s}   new/old")
        for mode in ("step", "step+outputs"):
            old, new = (statistics.median(walls[name, mode]) for name in packages)
            print(f"  wall, {mode:15s} {old:10.3f} s {new:10.3f} s   speed x{old / new:.2f}   "
                  f"(runs old {', '.join(f'{w:.3f}' for w in walls['old', mode])}; "
                  f"new {', '.join(f'{w:.3f}' for w in walls['new', mode])})")
            print(f"  real-time factor      {DURATION / old:10.1f}   {DURATION / new:10.1f}")
        steps = len(profile)
        for label, key in (("rhs / step", "rhs_evaluations"), ("internal steps / step", "steps"),
                           ("rejected steps", "rejected_steps")):
            old, new = (result[name][0].counters[key] / (steps if "/" in label else 1) for name in packages)
            print(f"  {label:22s}{old:10.2f}   {new:10.2f}")
        print(f"  chart changes         {'-':>10s}   {result['new'][0].counters['chart_changes']:10d}")
        for name in OUTPUTS:
            print(f"  max error {name:12s} {accuracy['old'][name]:10.2e}   {accuracy['new'][name]:10.2e}")
        for name in packages:
            if result[name][1]:
                print(f"  {name} stopped: {result[name][1]}")


if __name__ == "__main__":
    main()
