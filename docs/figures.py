"""Regenerate the documentation's figures and tables from the code as it is.

    python docs/figures.py [--only NAME ...]

Each figure is drawn by the project's own tools (``coflex stability``'s analysis,
``coflex run``'s figures), so the documentation cannot drift from what they compute.
"""

from __future__ import annotations

import argparse
from pathlib import Path

HERE = Path(__file__).resolve().parent


def stability_against_m_hat() -> Path:
    """The sampled loop at rest against the estimated mass it holds: both estimators, on the
    plant with the controller's two modes per beam and on one with three (modes at 200 Hz
    and up that the controller does not model)."""
    from coflex.controller import ControllerConfig
    from coflex.plant import default_parameters

    from coflex import stability

    masses = [5.0, 15.7, 30.0, 45.0, 50.0, 55.0, 60.0, 80.0, 100.0, 150.0, 200.0]
    reports = {}
    for estimator in ("derivative", "observer"):
        for modes in (2, 3):
            reports[f"{estimator}, plant {modes} modes/beam"] = stability.held_masses(
                ControllerConfig(estimator=estimator), masses, default_parameters(modes_per_beam=modes))
    path = HERE / "stability_m_hat.png"
    stability.plot(reports, path, x="m_hat", held_only=True)
    return path


def stability_against_payload_mass() -> Path:
    """The sampled loop at rest against the plant's payload mass (the payload study's axis),
    with m_hat held at the payload's true mass and at the projection's upper bound, on plants
    with two and three modes per beam: where the adaptive controller can run, and what the
    default bounds on m_hat guarantee."""
    from coflex.controller import ControllerConfig
    from coflex.controller.config import MAX_ADAPTED_MASS
    from coflex.plant import default_parameters

    from coflex import stability

    payloads = [5.0, 10.0, 15.7, 20.0, 30.0, 40.0, 50.0, 60.0]
    reports = {}
    for modes in (2, 3):
        nominal = default_parameters(modes_per_beam=modes)
        for label, held in (("m_hat = payload mass", None), (f"m_hat = {MAX_ADAPTED_MASS:g} kg (bound)", MAX_ADAPTED_MASS)):
            report = stability.held_masses(ControllerConfig(), [], nominal)
            for mass in payloads:
                plant = nominal.scaled(payload_mass=mass / nominal.payload.mass)
                report.points += stability.held_masses(ControllerConfig(), [mass if held is None else held],
                                                       plant).points
            reports[f"plant {modes} modes/beam, {label}"] = report
    path = HERE / "stability_payload_mass.png"
    stability.plot(reports, path, x={label: payloads for label in reports}, held_only=True,
                   x_label="payload mass (kg)")
    return path


def drift_at_rest() -> Path:
    """How fast the paper's law (unbounded) lets m_hat creep while the payload holds still
    under the testbed's gauge noise, against the observer's bandwidth: the adaptive scenario with an 18 s hold, m_hat's slope
    fitted over its last 16 s, and the tracking during the motion beside it (a table in
    controller.md, between its ``drift`` markers)."""
    import numpy as np

    from coflex.closed_loop import run_scenario

    rows = ["| observer bandwidth (Hz) | RMS pos. err. during the motion (mm) | m_hat at the stop (kg) "
            "| m_hat drift at rest (kg/s) | m_hat after the 18 s hold (kg) |", "|---|---|---|---|---|"]
    for bandwidth in (14.0, 20.0, 30.0):
        result = run_scenario("adaptive", "testbed", stop_time=38.0, observer_bandwidth_hz=bandwidth,
                              adaptation_bounds=None)  # the paper's law: the creep itself
        motion = result.config.trajectory.duration
        rest = result.time >= motion + 2.0
        slope = np.polyfit(result.time[rest], result.a_hat[rest, 0], 1)[0]
        at_stop = result.a_hat[np.searchsorted(result.time, motion), 0]
        rms = result.metrics()["rms_position_error_mm"]
        rows.append(f"| {bandwidth:g} | {rms:.2f} | {at_stop:.1f} | {slope:.2f} | {result.a_hat[-1, 0]:.1f} |")
    return _replace_between(HERE / "controller.md", "drift", "\n".join(rows))


def scenarios() -> Path:
    """The paper's four scenarios in the direct loop, both settings (controller.md's table)."""
    import sys

    sys.path.insert(0, str(HERE.parent / "benchmarks"))
    from paper_scenarios import table

    return _replace_between(HERE / "controller.md", "scenarios", table(walls=False))


def main_job() -> Path:
    """``coflex run`` with its defaults, through the FMUs: the README's summary table, the
    figures after the paper's Figures 3-6, and the animation of the adaptive scenario."""
    import shutil
    import tempfile

    from coflex.fmus.build import build_fmus

    from coflex.animate import animate_file
    from coflex.run import RunSettings, run_scenarios

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        summary = run_scenarios(build_fmus(out / "fmus"), out / "results", RunSettings(), quiet=True)
        for name in ("fig3_4_payload_paths.png", "fig5_tracking_errors.png", "fig6_parameter_estimates.png"):
            shutil.copy(out / "results" / name, HERE / name)
        animate_file(out / "results" / "paper" / "adaptive.csv", HERE / "adaptive.gif", fps=10)
    header = ("| setting | scenario | RMS position error (mm) | max (mm) | RMS orientation error (mrad) "
              "| peak torque (N m) | final m_hat (kg) | completed |")
    rows = [header, "|---|---|---|---|---|---|---|---|"]
    for setting, runs in summary.items():
        for name, m in runs.items():
            rows.append(f"| {setting} | {name} | {m['rms_position_error_mm']:.2f} | {m['max_position_error_mm']:.2f} "
                        f"| {m['rms_orientation_error_mrad']:.2f} | {m['peak_torque_nm']:.2f} "
                        f"| {m['final_a_hat'][0]:.1f} | {'yes' if m['completed'] else m['status'].replace('_', ' ')} |")
    return _replace_between(HERE.parent / "README.md", "main-job", "\n".join(rows))


def _replace_between(path: Path, name: str, text: str) -> Path:
    """Put ``text`` between the ``<!-- name: begin -->`` and ``<!-- name: end -->`` lines of ``path``."""
    begin, end = f"<!-- {name}: begin (python docs/figures.py) -->", f"<!-- {name}: end -->"
    page = path.read_text()
    head, rest = page.split(begin, 1)
    _, tail = rest.split(end, 1)
    path.write_text(f"{head}{begin}\n{text}\n{end}{tail}")
    return path


def stability_with_delay() -> dict:
    """The sampled loop's spectral radius at rest against the actuation delay, and the delay
    margins at rest and along the motion (docs/stability.md; about 25 minutes)."""
    from coflex import stability

    return stability.delay_figure(HERE / "stability_delay.png", along_motion=True)


FIGURES = {"stability_m_hat": stability_against_m_hat, "stability_payload_mass": stability_against_payload_mass,
           "stability_delay": stability_with_delay, "drift_at_rest": drift_at_rest, "scenarios": scenarios,
           "main_job": main_job}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", nargs="*", choices=sorted(FIGURES))
    args = parser.parse_args()
    for name in args.only or FIGURES:
        print(FIGURES[name]())


if __name__ == "__main__":
    main()
