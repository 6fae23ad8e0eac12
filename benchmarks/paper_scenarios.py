"""The paper's four scenarios in the direct closed loop (plant with 2 modes per beam, 22 s, 2 ms)
in both settings: the paper's (the true payload pose fed back, exact signals) and the
testbed's (estimated from encoders and gauges, testbed.md's sensor imperfections); prints
docs/controller.md's table (markdown, with wall times; ``python docs/figures.py`` puts it there).

Run: python benchmarks/paper_scenarios.py
"""

from __future__ import annotations

import time

from coflex.closed_loop import SCENARIOS, SETTINGS, run_scenario


def table(walls: bool = True) -> str:
    """The scenarios' table in markdown (``walls``: with each run's wall time)."""
    header = ("| scenario | setting | completed | RMS pos. err. (mm) | max pos. err. (mm) | RMS orient. err. (mrad) "
              "| residual strain RMS, last 2 s (B1 B2 B5 B4) | peak strain, last 2 s | peak torque (N m) "
              "| final a_hat (m, c_x, c_y, J_zz) |" + (" wall (s) |" if walls else ""))
    lines = [header, "|---" * (11 if walls else 10) + "|"]
    for name in SCENARIOS:
        for setting in SETTINGS:
            start = time.perf_counter()
            result = run_scenario(name, setting)
            wall = time.perf_counter() - start
            m = result.metrics()
            done = "yes" if result.error is None else f"no, stopped at {m['simulated_time']:.2f} s"
            rms = " ".join(f"{v:.1e}" for v in m["residual_strain_rms"].values())
            peak = " ".join(f"{v:.1e}" for v in m["residual_strain_peak"].values())
            a_hat = ", ".join(f"{v:.3g}" for v in m["final_a_hat"])
            lines.append(f"| {name} | {setting} | {done} | {m['rms_position_error_mm']:.2f} "
                         f"| {m['max_position_error_mm']:.2f} | {m['rms_orientation_error_mrad']:.2f} | {rms} | {peak} "
                         f"| {m['peak_torque_nm']:.2f} | {a_hat} |" + (f" {wall:.1f} |" if walls else ""))
            if result.error:
                lines.append(f"<!-- {name}: {result.error} -->")
    return "\n".join(lines)


def main() -> None:
    print(table())


if __name__ == "__main__":
    main()
