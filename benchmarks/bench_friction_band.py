"""Where the plant's exponential step refuses a testbed period: the frictional step that takes it
now (plant/frictional.py) against the Rosenbrock-W method that took it before, from the same
states, both against the plant at tolerances 1e-4 tighter.

The testbed setting cost about twice the paper's because the sensed loop's torque chatter keeps
its joints crossing the friction's steep band near rest (docs/benchmarks.md): there the
whole-period exponential step (ETD3RK) is refused, and ROS34PW2 took the period in several steps
of four full evaluations of the closed chain each. The frictional step keeps the exponential
step's three evaluations and solves the friction in the chain's modes on fixed substeps.

For a sample of the refused periods of the replayed 22 s adaptive scenario (at the start, during
the motion, in the final hold), each integrated from the plant's own state at the period's start:
the error of each method's result in the integrator's scaled norm (1 = the tolerance), its
evaluations of the chain and the frictional step's substeps; and over the whole replay, how the
periods were taken.

Run: python benchmarks/bench_friction_band.py [--per-window 40]
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))  # the benchmarks' own modules
from bench_plant import closed_loop_torques
from coflex.plant import ActuatorModel, Plant, default_parameters

DT = 0.002
WINDOWS = {"start (0-0.5 s)": (0, 250), "motion (0.5-20.4 s)": (250, 10200), "hold (20.4-22 s)": (10200, 11000)}
TIGHT = {"rtol": 1e-10, "atol_position": 1e-12, "atol_velocity": 1e-10}


def scaled(y, reference, n, parameters) -> float:
    """The integrator's norm of y - reference (plant/exponential.py's error_norm, at the reference)."""
    scale = np.r_[parameters.atol_position + parameters.rtol * np.abs(reference[:n]),
                  parameters.atol_velocity + parameters.rtol * np.abs(reference[n:])]
    return float(np.sqrt(np.mean(((y - reference) / scale) ** 2)))


def one_period(plant: Plant, state, tau) -> tuple[np.ndarray, dict[str, int]]:
    """One period from ``state`` (without its exponential linear part where ``plant`` has none)."""
    plant.set_state(state if plant.parameters.exponential_step else replace(state, linear=np.zeros(0)))
    before = plant.counters
    plant.step(DT, tau)
    after = plant.counters
    now = plant.get_state()
    return np.r_[now.z, now.z_rate], {key: after[key] - before[key] for key in after}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--per-window", type=int, default=40, help="refused periods sampled per window")
    args = parser.parse_args()
    torques = closed_loop_torques("testbed")
    actuators = ActuatorModel.testbed()
    plant = Plant(default_parameters(), actuators)
    w_method = Plant(default_parameters(exponential_step=False), actuators)
    tight = Plant(default_parameters(exponential_step=False, **TIGHT), actuators)
    parameters = plant.parameters
    n = plant.dof
    keys = ("exponential_steps", "frictional_steps")
    taken = {"exponential step": 0, "frictional step": 0, "W-method": 0}
    samples: dict[str, list] = {name: [] for name in WINDOWS}
    every = {name: max(1, (last - first) // (4 * args.per_window)) for name, (first, last) in WINDOWS.items()}
    for k, tau in enumerate(torques):
        state = plant.get_state()
        before = [plant.counters[key] for key in keys]
        plant.step(DT, tau)
        after = [plant.counters[key] for key in keys]
        if after[0] > before[0]:
            taken["exponential step"] += 1
            continue
        taken["frictional step" if after[1] > before[1] else "W-method"] += 1
        window = next(name for name, (first, last) in WINDOWS.items() if first <= k < last)
        if len(samples[window]) >= args.per_window or k % every[window]:
            continue
        reference, _ = one_period(tight, state, tau)
        ours, counts = one_period(Plant(default_parameters(), actuators), state, tau)
        theirs, theirs_counts = one_period(w_method, state, tau)
        samples[window].append((scaled(ours, reference, n, parameters), counts["rhs_evaluations"],
                                counts["fast_steps"], scaled(theirs, reference, n, parameters),
                                theirs_counts["rhs_evaluations"]))
    periods = len(torques)
    print(f"the testbed setting's 22 s adaptive scenario, its torques replayed: {periods} periods")
    for name, count in taken.items():
        print(f"  taken by the {name}: {count} ({count / periods:.1%})")
    print(f"\n{'refused periods':20s} {'sampled':>8s} {'W-method: error':>22s} {'rhs':>6s} "
          f"{'frictional: error':>22s} {'rhs':>5s} {'substeps':>9s}")
    for name in WINDOWS:
        values = np.array(samples[name])
        if not len(values):
            print(f"{name:20s} {0:8d}   (no refused period)")
            continue
        ours, rhs, fast, theirs, theirs_rhs = values.T
        print(f"{name:20s} {len(values):8d} {np.median(theirs):10.2g} / {np.max(theirs):9.2g} {np.mean(theirs_rhs):6.1f} "
              f"{np.median(ours):10.2g} / {np.max(ours):9.2g} {np.mean(rhs):5.2f} {np.mean(fast):9.1f}")
    print("\nerrors: median / largest over the sampled periods, in the integrator's scaled norm (1 = the "
          "tolerance), against the plant at tolerances 1e-4 tighter; rhs: evaluations of the chain per period")


if __name__ == "__main__":
    main()
