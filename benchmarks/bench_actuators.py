"""The testbed's actuators, one effect at a time and all together: how each scenario tracks.

The direct closed loop (plant, controller and sensor model, no FMI) in the testbed setting
(the sensed loop with testbed.md's sensor imperfections), 2 ms, the whole 22 s; each row adds
one actuator effect to ideal actuators (the last row: testbed.md's actuator model whole, the
testbed setting's default). Prints the RMS position error over the motion (mm), the final
m_hat (kg) and the status (``ran_away`` with its reason: see coflex.closed_loop.runaway).

    python benchmarks/bench_actuators.py [--scenarios fixed,adaptive,adaptive_c1_0.25] [--workers 2]
"""

from __future__ import annotations

import argparse
import time
from concurrent.futures import ProcessPoolExecutor

from coflex.plant import ActuatorModel, default_parameters

from coflex.closed_loop import run_scenario

IDEAL = ActuatorModel.ideal()
EFFECTS = {
    "nothing (ideal actuators)": (IDEAL, 1.0),
    "torque acts 1 period late": (IDEAL.replace(delay=0.002), 1.0),
    "torque acts 1.5 periods late": (IDEAL.replace(delay=0.003), 1.0),
    "torque acts 2 periods late": (IDEAL.replace(delay=0.004), 1.0),
    "Coulomb 0.05 + viscous 0.01 per joint": (IDEAL.replace(coulomb_friction=0.05, viscous_friction=0.01), 1.0),
    "Coulomb 0.2 + viscous 0.01": (IDEAL.replace(coulomb_friction=0.2, viscous_friction=0.01), 1.0),
    "Coulomb 0.5 + viscous 0.01": (IDEAL.replace(coulomb_friction=0.5, viscous_friction=0.01), 1.0),
    "torque constants +10 % (arm 1), -10 % (arm 2)": (IDEAL.replace(torque_constant_error=(0.1,) * 3 + (-0.1,) * 3),
                                                       1.0),
    "payload 30 % heavier than nominal": (IDEAL, 1.3),
    "testbed.md's actuators (1 period, Coulomb 0.1, viscous 0.01)": (ActuatorModel.testbed(), 1.0),
}
# the controller's options against the effects (empty: the paper's law); "compensated" knows
# the row's actuation delay and adapts the joints' friction
CONTROLLERS: dict[str, dict] = {"paper's law": {"actuation_delay": 0.0}, "compensated": {"adapt_friction": True}}


def _run(job):
    effect, scenario, controller = job
    actuators, payload_scale = EFFECTS[effect]
    start = time.perf_counter()
    plant = default_parameters(modes_per_beam=2).scaled(payload_mass=payload_scale)
    options = dict(CONTROLLERS[controller])
    if controller == "compensated":
        options["actuation_delay"] = actuators.delay
    result = run_scenario(scenario, "testbed", plant_parameters=plant, actuators=actuators, **options)
    m = result.metrics()
    return {"rms": m["rms_position_error_mm"], "m_hat": m["final_a_hat"][0], "status": m["status"],
            "why": (m["ran_away"] or {}).get("reason", ""), "wall": time.perf_counter() - start}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenarios", default="fixed,adaptive,adaptive_c1_0.25")
    parser.add_argument("--controllers", default=",".join(CONTROLLERS), help="of: " + ", ".join(CONTROLLERS))
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    scenarios = args.scenarios.split(",")
    controllers = args.controllers.split(",")
    jobs = [(e, s, c) for c in controllers for e in EFFECTS for s in scenarios]
    start = time.perf_counter()
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        results = dict(zip(jobs, pool.map(_run, jobs)))
    for controller in controllers:
        print(f"\n{controller}: RMS position error over the motion, mm (final m_hat, kg); testbed setting, 2 ms, 22 s")
        print(f"| added to the testbed setting | {' | '.join(scenarios)} |")
        print("|---|" + "---|" * len(scenarios))
        for effect in EFFECTS:
            cells = []
            for s in scenarios:
                r = results[effect, s, controller]
                cell = f"{r['rms']:.2f} ({r['m_hat']:.1f})"
                if r["status"] != "completed":
                    cell = f"**{cell} {r['status']}{': ' + r['why'] if r['why'] else ''}**"
                cells.append(cell)
            print(f"| {effect} | {' | '.join(cells)} |")
    walls = sorted(r["wall"] for r in results.values())
    print(f"\n{len(jobs)} runs in {time.perf_counter() - start:.0f} s on {args.workers} workers "
          f"(median {walls[len(walls) // 2]:.1f} s per 22 s run)")


if __name__ == "__main__":
    main()
