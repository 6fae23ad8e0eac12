"""Plant benchmark: this plant against an earlier one read from git, side by side.

2 modes per beam, 2 ms steps. Profiles: 20 s of the sinusoidal torque profile of issue 2,
tau_n = A_n sin(2 pi f_n t) (or cos), A = (0.5, -0.4, 0.2, -0.2, 0.4, -0.5) N m,
f = (0.5, ..., 1.5) Hz, ideal actuators (sin-phase torques drift the payload upwards until
arm 1 comes within a few degrees of full stretch at about t = 4 s; the cos phase stays well
inside the workspace); and the torques of the 22 s adaptive scenario in closed loop
(``paper``: the paper's setting; ``testbed``: the sensed loop, whose torques jump by tenths of
a newton metre every period with the sensor noise), recorded once from the direct loop and
replayed through each plant with that setting's actuators (the testbed's: one period of
delay, joint friction). Each plant runs at its default tolerances, alternating repeat by
repeat so that both see the same machine load; the figures are medians.

Measured per plant: wall time of ``step`` alone and of ``step`` plus ``outputs`` (the closed
loop's and the FMU's pattern), real-time factor, right-hand sides, internal steps, exponential
steps and rejected steps per 2 ms step, and the accuracy that buys: the largest error of
theta, omega, the payload pose and the strains every 0.2 s against this plant at tolerances
1e-5 times tighter (Rosenbrock-W alone).

The earlier plant is read from git (``--baseline``, default: the landed main before issue 26,
the Rosenbrock-W method alone), exported to ~/.cache/coflex/bench_plant/<commit>/ and
imported as ``plant_baseline`` (its numba kernel is compiled there once).

Run: python benchmarks/bench_plant.py [--repeats 3] [--modes-per-beam 2] [--baseline COMMIT]
     [--profiles sin,cos,paper,testbed]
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
BASELINE = "02444290f2d5c26336ad18563a54d8e89c67451f"  # the plant before issue 26 (Rosenbrock-W alone)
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


def closed_loop_torques(setting: str) -> np.ndarray:
    """The torques the direct loop gives its plant in the 22 s adaptive scenario in ``setting``."""
    from coflex.plant import Plant

    from coflex.closed_loop import run_scenario

    given = []
    original = Plant.step

    def step(self, dt, tau):
        given.append(np.array(tau, dtype=float))
        return original(self, dt, tau)

    Plant.step = step
    try:
        run_scenario("adaptive", setting, seed=0)
    finally:
        Plant.step = original
    return np.array(given)


def actuators(package, profile_name: str):
    """The setting's actuator model in ``package`` (ideal for the sinusoidal profiles)."""
    return package.ActuatorModel.testbed() if profile_name == "testbed" else package.ActuatorModel.ideal()


def run(package, modes: int, profile: np.ndarray, with_outputs: bool, profile_name: str = "cos", **tolerances):
    """One run of the profile; returns (wall time, plant, failure or None)."""
    plant = package.Plant(package.default_parameters(modes_per_beam=modes, **tolerances),
                          actuators(package, profile_name))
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


def sampled(package, modes: int, profile: np.ndarray, profile_name: str, **tolerances) -> list:
    plant = package.Plant(package.default_parameters(modes_per_beam=modes, **tolerances),
                          actuators(package, profile_name))
    samples = []
    for k, tau in enumerate(profile):
        plant.step(DT, tau)
        if k % SAMPLE_EVERY == SAMPLE_EVERY - 1:
            samples.append(plant.outputs())
    return samples


def friction_regimes(package, modes: int, profile: np.ndarray, profile_name: str) -> dict[str, tuple[int, float]]:
    """Per 2 ms step, by whether a joint's friction is in its steep band near rest at the
    step's start (the exponential step's own test, ``STUCK_FRACTION`` of the slope at rest):
    {regime: (steps, right-hand sides per step)}."""
    from coflex.plant.exponential import STUCK_FRACTION

    model = actuators(package, profile_name)
    plant = package.Plant(package.default_parameters(modes_per_beam=modes), model)
    found: dict[str, list[int]] = {"a joint in the band": [], "none in the band": []}
    rates = np.abs(plant.outputs().omega)
    before = plant.counters["rhs_evaluations"]
    for tau in profile:
        stuck = bool(np.any(1.0 - np.tanh(rates / model.friction_velocity) ** 2 > STUCK_FRACTION))
        plant.step(DT, tau)
        after = plant.counters["rhs_evaluations"]
        found["a joint in the band" if stuck else "none in the band"].append(after - before)
        before = after
        rates = np.abs(plant.outputs().omega)
    return {name: (len(counts), float(np.mean(counts)) if counts else 0.0) for name, counts in found.items()}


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
    parser.add_argument("--baseline", default=BASELINE, help="git commit of the plant to compare with")
    parser.add_argument("--profiles", default="sin,cos,paper,testbed",
                        help="comma-separated: sin, cos (20 s, ideal actuators), paper, testbed (22 s closed loop)")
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
    print(f"old = plant at {args.baseline[:10]}, new = this plant")

    for phase in args.profiles.split(","):
        profile = torques(phase) if phase in ("sin", "cos") else closed_loop_torques(phase)
        duration = len(profile) * DT
        tight = {"rtol": 1e-11, "atol_position": 1e-13, "atol_velocity": 1e-11, "exponential_step": False}
        reference = sampled(plant, modes, profile, phase, **tight)
        label = (f"{phase}(2 pi f t), ideal actuators" if phase in ("sin", "cos") else
                 f"the adaptive scenario's torques in the {phase} setting, its actuators")
        print(f"\nprofile {label}, {modes} modes per beam, dt = {DT * 1e3:g} ms, {duration:g} s")
        walls = {(name, mode): [] for name in packages for mode in ("step", "step+outputs")}
        result = {}
        for _ in range(args.repeats):
            for mode in ("step", "step+outputs"):
                for name, package in packages.items():
                    wall, p, failure = run(package, modes, profile, mode == "step+outputs", phase)
                    walls[name, mode].append(wall)
                    result[name] = (p, failure)
        accuracy = {name: errors(sampled(package, modes, profile, phase), reference)
                    for name, package in packages.items()}
        print(f"  {'':22s} {'old':>12s} {'new':>12s}   new/old")
        for mode in ("step", "step+outputs"):
            old, new = (statistics.median(walls[name, mode]) for name in packages)
            print(f"  wall, {mode:15s} {old:10.3f} s {new:10.3f} s   speed x{old / new:.2f}   "
                  f"(runs old {', '.join(f'{w:.3f}' for w in walls['old', mode])}; "
                  f"new {', '.join(f'{w:.3f}' for w in walls['new', mode])})")
            print(f"  real-time factor      {duration / old:10.1f}   {duration / new:10.1f}   "
                  f"us per step {old / len(profile) * 1e6:.1f} -> {new / len(profile) * 1e6:.1f}")
        steps = len(profile)
        for label, key in (("rhs / step", "rhs_evaluations"), ("internal steps / step", "steps"),
                           ("exponential / step", "exponential_steps"), ("frictional / step", "frictional_steps"),
                           ("fast substeps / step", "fast_steps"), ("rejected / step", "rejected_steps")):
            old, new = (result[name][0].counters.get(key, 0) / steps for name in packages)
            print(f"  {label:22s}{old:10.2f}   {new:10.2f}")
        print(f"  chart changes         {'-':>10s}   {result['new'][0].counters['chart_changes']:10d}")
        if actuators(plant, phase).has_friction:
            regimes = friction_regimes(plant, modes, profile, phase)
            total = sum(n * rhs for n, rhs in regimes.values())
            for regime, (n, rhs) in regimes.items():
                print(f"  new, steps starting with {regime}: {n / steps:.0%} of the steps, {rhs:.2f} rhs each, "
                      f"{n * rhs / total:.0%} of all right-hand sides")
        for name in OUTPUTS:
            print(f"  max error {name:12s} {accuracy['old'][name]:10.2e}   {accuracy['new'][name]:10.2e}")
        for name in packages:
            if result[name][1]:
                print(f"  {name} stopped: {result[name][1]}")


if __name__ == "__main__":
    main()
