"""The sensed closed loop under the testbed's sensor imperfections, one at a time, for both
rate estimators: does each scenario complete its 22 s, and how well does it track?

This is the measurement that opened the robust-sensing work: with the first estimator
(joint rates plus the gauges' filtered derivative) the adaptive loop at 2 ms diverged under
any of these perturbations; the observer keeps it within a few per cent of the ideal sensor.

    python benchmarks/bench_sensing.py [--scenarios adaptive,adaptive_c1_0.25] [--workers 2]
"""

from __future__ import annotations

import argparse
import math
import time
from concurrent.futures import ProcessPoolExecutor

from coflex.plant import SensorModel
from coflex.plant.testbed import PAYLOAD_MASS

from coflex.closed_loop import run_closed_loop, scenario_config

EXACT = SensorModel.exact()
PERTURBATIONS = {
    "none (exact signals)": EXACT,
    "encoders at 2^20 counts/rev": EXACT.replace(encoder_counts_per_rev=2**20),
    "joint rates at 1e-4 rad/s": EXACT.replace(rate_resolution=1e-4),
    "gauges rounded to 2e-7": EXACT.replace(strain_resolution=2e-7),
    "gauge noise 1e-7 RMS": EXACT.replace(strain_noise_rms=1e-7),
    "the testbed's (testbed.md)": SensorModel.testbed(),
}
ESTIMATORS = ("derivative", "observer")
# an estimate ten times the payload's mass is no estimate: the adaptation has run away (the
# plant follows the arms anywhere now, so such a run reaches 22 s; it used to fail)
RUNAWAY_MASS = 10 * PAYLOAD_MASS


def _run(job):
    scenario, estimator, perturbation = job
    start = time.perf_counter()
    # the paper's law unbounded: what each estimator does to it (the default bounds would cap a runaway)
    config = scenario_config(scenario, estimator=estimator, adaptation_bounds=None)
    result = run_closed_loop(config, sensors=PERTURBATIONS[perturbation])
    m = result.metrics()
    return {"completed": result.error is None, "time": m["simulated_time"], "rms": m["rms_position_error_mm"],
            "m_hat": m["final_a_hat"][0], "wall": time.perf_counter() - start}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenarios", default="adaptive,adaptive_c1_0.25")
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    scenarios = args.scenarios.split(",")
    ideal = {s: run_closed_loop(scenario_config(s, ideal_payload_sensor=True)).metrics()["rms_position_error_mm"]
             for s in scenarios}
    jobs = [(s, e, p) for s in scenarios for p in PERTURBATIONS for e in ESTIMATORS]
    start = time.perf_counter()
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        results = dict(zip(jobs, pool.map(_run, jobs)))
    print(f"22 s per run, 2 ms, plant with 2 modes per beam, the paper's law without bounds; {len(jobs)} runs in "
          f"{time.perf_counter() - start:.0f} s")
    for scenario in scenarios:
        print(f"\n{scenario} (ideal payload sensor: RMS {ideal[scenario]:.2f} mm)")
        print("| sensor imperfection | " + " | ".join(ESTIMATORS) + " |")
        print("|---|" + "---|" * len(ESTIMATORS))
        for perturbation in PERTURBATIONS:
            cells = []
            for estimator in ESTIMATORS:
                r = results[scenario, estimator, perturbation]
                if r["completed"] and r["m_hat"] > RUNAWAY_MASS:
                    cells.append(f"runs away: m_hat {r['m_hat']:.3g} kg, {r['rms']:.0f} mm RMS")
                elif r["completed"]:
                    ratio = r["rms"] / ideal[scenario]
                    cells.append(f"completes, {r['rms']:.2f} mm ({ratio:.2f} x ideal), m_hat {r['m_hat']:.1f} kg")
                else:
                    cells.append(f"plant fails at {r['time']:.2f} s"
                                 + ("" if math.isnan(r["rms"]) else f" ({r['rms']:.1f} mm before)"))
            print(f"| {perturbation} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
