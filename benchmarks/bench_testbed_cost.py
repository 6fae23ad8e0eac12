"""Where the testbed setting's extra time goes (issue 26's goal: within 20 % of the paper's).

The 22 s adaptive scenario in the direct closed loop (coflex.closed_loop, the reference the
co-simulation reproduces: the same plant and the same compiled law as the FMUs', without FMI), in the paper setting, the
testbed setting, and the testbed setting with one of its parts changed: the gauges without
noise, the joints without Coulomb friction, the observer at half its bandwidth. For each: the
wall time (median, alternating repeats) against the paper's, the plant's integrator work per
2 ms step during the motion (0-20 s) and the hold (20-22 s), the share of steps the exponential
step takes whole, the torques' chatter (RMS change from one sample to the next, 2-18 s, all
joints) and the payload's tracking error (RMS over the motion).

What it showed (docs/benchmarks.md): the testbed's extra time is the torques' chatter, not the
sensed loop's beams. The gauges' 1 microstrain of noise reaches the torques through the
observer's rate estimate (0.2-0.3 N m from one sample to the next, 20 times the paper's);
each joint then reverses through its Coulomb friction's steep band around rest every few
samples, and there the plant's integrator needs the W-method's small steps (some 28 right-hand
sides per step at the hold against 3). Without the gauges' noise the testbed setting runs
within the goal.

    python benchmarks/bench_testbed_cost.py [--repeats 3]
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from coflex.closed_loop import SETTINGS, run_closed_loop, scenario_config

STEP = 0.002
STOP = 22.0  # s: the trajectory's 20 s and the hold
HOLD = 20.0  # s: the trajectory's 5 T end, the hold begins
CHATTER_WINDOW = (2.0, 18.0)  # s: the steady part of the motion

_TESTBED = SETTINGS["testbed"]
VARIANTS = {
    "paper": (SETTINGS["paper"]["controller"], SETTINGS["paper"]["sensors"], SETTINGS["paper"]["actuators"]),
    "testbed": (_TESTBED["controller"], _TESTBED["sensors"], _TESTBED["actuators"]),
    "testbed, gauges without noise": (_TESTBED["controller"], _TESTBED["sensors"].replace(strain_noise_rms=0.0),
                                      _TESTBED["actuators"]),
    "testbed, joints without Coulomb friction": (_TESTBED["controller"], _TESTBED["sensors"],
                                                 _TESTBED["actuators"].replace(coulomb_friction=0.0)),
    "testbed, observer at 10 Hz (20 Hz)": ({**_TESTBED["controller"], "observer_bandwidth_hz": 10.0},
                                           _TESTBED["sensors"], _TESTBED["actuators"]),
}


def run(variant: str, stop: float = STOP):
    """The adaptive scenario in ``variant`` for ``stop`` seconds: (wall time, result)."""
    controller, sensors, actuators = VARIANTS[variant]
    config = scenario_config("adaptive", **controller, implementation="compiled")  # Controller.fmu's law
    start = time.perf_counter()
    result = run_closed_loop(config, None, stop, sensors, actuators)
    wall = time.perf_counter() - start
    if result.error is not None:
        raise RuntimeError(f"{variant}: the run failed: {result.error}")
    return wall, result


def work_per_step(counters: dict[str, int], since: dict[str, int] | None, steps: int) -> tuple[float, float]:
    """Right-hand sides per step and the share of steps the exponential step took whole."""
    since = since or {name: 0 for name in counters}
    rhs = (counters["rhs_evaluations"] - since["rhs_evaluations"]) / steps
    exponential = (counters["exponential_steps"] - since["exponential_steps"]) / steps
    return rhs, exponential


def chatter(result) -> float:
    """RMS change of the commanded torques from one sample to the next in CHATTER_WINDOW, N m."""
    first, last = (round(t / STEP) for t in CHATTER_WINDOW)
    return float(np.sqrt(np.mean(np.diff(result.tau[first:last], axis=0) ** 2)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    for variant in VARIANTS:  # compile or load every kernel first
        run(variant, 0.1)
    walls: dict[str, list[float]] = {v: [] for v in VARIANTS}
    results = {}
    for _ in range(args.repeats):
        for variant in VARIANTS:
            wall, results[variant] = run(variant)
            walls[variant].append(wall)
    paper = statistics.median(walls["paper"])
    hold_steps = round((STOP - HOLD) / STEP)
    motion_steps = round(HOLD / STEP)
    print(f"the adaptive scenario, {STOP:g} s in the direct closed loop (no FMI), medians of {args.repeats}:")
    print(f"  {'':42} {'wall':>7} {'/paper':>7} {'rhs/step':>16} {'exponential':>16} {'chatter':>8} {'error':>7}")
    print(f"  {'':42} {'s':>7} {'':>7} {'motion':>8}{'hold':>8} {'motion':>8}{'hold':>8} {'N m':>8} {'mm':>7}")
    for variant in VARIANTS:
        wall = statistics.median(walls[variant])
        _, motion = run(variant, HOLD)  # the same run up to the hold (seeded noise): its counters there
        total = results[variant].plant_counters
        rhs_motion, exp_motion = work_per_step(motion.plant_counters, None, motion_steps)
        rhs_hold, exp_hold = work_per_step(total, motion.plant_counters, hold_steps)
        error = results[variant].metrics()["rms_position_error_mm"]
        print(f"  {variant:42} {wall:7.2f} {wall / paper:7.2f} {rhs_motion:8.2f}{rhs_hold:8.2f} "
              f"{exp_motion:8.2f}{exp_hold:8.2f} {chatter(results[variant]):8.3f} {error:7.2f}")
    print(f"  (wall range {min(min(w) for w in walls.values()):.2f}-{max(max(w) for w in walls.values()):.2f} s; "
          "the goal: the testbed within 1.20 of the paper)")


if __name__ == "__main__":
    main()
