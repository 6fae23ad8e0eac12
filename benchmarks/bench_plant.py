"""Plant benchmark: 2 modes per beam, 2 ms steps, the sinusoidal torque profile of issue 2.

tau_n = A_n sin(2 pi f_n t) (or cos, see below), A = (0.5, -0.4, 0.2, -0.2, 0.4, -0.5) N m,
f = (0.5, ..., 1.5) Hz. Prints wall time (median of repeats), real-time factor, right-hand-side
evaluations and internal steps per 2 ms step, and where the time goes.

The chain has no stiffness on its rigid motion: sin-phase torques have a non-zero mean
impulse, so the payload drifts upwards (the profile is mirror-symmetric between the arms)
and arm 1 comes within a few degrees of full stretch at about t = 4 s, where payload-pose
coordinates are ill-conditioned; with tight tolerances the plant stops there with a
StepError. The profile is therefore also run with cos phase (zero mean impulse), which stays
well inside the workspace for the whole 20 s.

Run: python benchmarks/bench_plant.py [--repeats 3] [--modes-per-beam 2]
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

AMPLITUDE = np.array([0.5, -0.4, 0.2, -0.2, 0.4, -0.5])
FREQUENCY = np.array([0.5, 0.7, 0.9, 1.1, 1.3, 1.5])
DT = 0.002
DURATION = 20.0


def run(modes: int, phase: str):
    from plant import Plant, StepError, default_parameters

    plant = Plant(default_parameters(modes_per_beam=modes))
    wave = np.sin if phase == "sin" else np.cos
    steps = round(DURATION / DT)
    failure = None
    start = time.perf_counter()
    for k in range(steps):
        try:
            plant.step(DT, AMPLITUDE * wave(2 * np.pi * FREQUENCY * k * DT))
        except StepError as error:
            failure = str(error)
            break
    wall = time.perf_counter() - start
    return plant, wall, failure


def kernel_only(modes: int, phase: str) -> float:
    """Wall time of the same cos/sin run calling the compiled kernel directly (no wrapper)."""
    from plant import Plant, default_parameters, kernel

    plant = Plant(default_parameters(modes_per_beam=modes))
    p = plant.parameters
    state = plant.get_state()
    z, v, h = state.z, state.z_rate, state.step_size
    counters = np.zeros(4, dtype=np.int64)
    wave = np.sin if phase == "sin" else np.cos
    taus = AMPLITUDE * wave(2 * np.pi * FREQUENCY * (np.arange(round(DURATION / DT)) * DT)[:, None])
    start = time.perf_counter()
    for tau in taus:
        z, v, status, h = kernel.advance(z, v, DT, h, tau, p.rtol, p.atol_position, p.atol_velocity,
                                         200_000, counters, plant._stiffness, plant._damping,
                                         modes, *plant._args)
        if status != kernel.OK:
            break
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--modes-per-beam", type=int, default=2)
    args = parser.parse_args()

    start = time.perf_counter()
    import plant  # noqa: F401  (compiles or loads the cached kernel)
    from plant import Plant, default_parameters
    Plant(default_parameters(modes_per_beam=args.modes_per_beam)).step(DT, np.zeros(6))
    print(f"import + first step (kernel compile or cache load): {time.perf_counter() - start:.2f} s")

    for phase in ("sin", "cos"):
        walls = []
        for _ in range(args.repeats):
            p, wall, failure = run(args.modes_per_beam, phase)
            walls.append(wall)
        median = statistics.median(walls)
        simulated = p.time
        counters = p.counters
        comm_steps = simulated / DT
        print(f"\nprofile {phase}(2 pi f t), {args.modes_per_beam} modes per beam, dt = {DT * 1e3:g} ms")
        print(f"  simulated          {simulated:8.3f} s" + (f"   (stopped: {failure})" if failure else ""))
        print(f"  wall time (median of {args.repeats}) {median:8.3f} s   runs: "
              + ", ".join(f"{w:.3f}" for w in walls))
        print(f"  real-time factor   {simulated / median:8.1f}")
        print(f"  rhs evaluations / step  {counters['rhs_evaluations'] / comm_steps:6.2f}")
        print(f"  internal steps / step   {counters['steps'] / comm_steps:6.2f}   "
              f"(rejected: {counters['rejected_steps']})")
        print(f"  wall per 2 ms step      {median / comm_steps * 1e6:6.1f} us")
    kernel_wall = statistics.median(kernel_only(args.modes_per_beam, "cos") for _ in range(args.repeats))
    print(f"\nwhere the time goes (cos run): compiled kernel {kernel_wall:.3f} s "
          f"({kernel_wall / median:.0%}: {counters['rhs_evaluations']} right-hand sides with their mass "
          f"matrices and Cholesky solves, {counters['factorizations']} W factorizations), "
          f"Python step()/input checks {median - kernel_wall:.3f} s ({1 - kernel_wall / median:.0%})")
    print(f"  per right-hand side, all kernel work included: {kernel_wall / counters['rhs_evaluations'] * 1e6:.1f} us")


if __name__ == "__main__":
    main()
