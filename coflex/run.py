"""The main job: the paper's scenarios co-simulated through Plant.fmu and Controller.fmu, in
the paper's setting (the true payload pose fed back, exact signals) and the testbed's
(pose and rate estimated from encoders and gauges, with the testbed's sensor imperfections).

Writes under ``--out`` (default ``results/``): one result table per setting and scenario
(``<setting>/<scenario>.csv`` plus JSON metadata), ``metrics.json`` (``"scenarios"``: the
paper's setting, ``"testbed"``: the testbed's, each by scenario), and PNG figures
corresponding to the paper's Figures 3-6 with both settings; prints a summary table.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from coflex.controller import CircleTrajectory
from coflex.controller.config import true_payload_parameters
from coflex.fmus.controller_fmu import default as controller_default
from coflex.fmus.plant_fmu import default as plant_default
from coflex.fmus.plant_fmu import sensor_parameters
from coflex.plant import SensorModel

from .closed_loop import SCENARIOS, SETTINGS, metrics, scenario_stop_time

METRICS_KEYS = {"paper": "scenarios", "testbed": "testbed"}  # metrics.json's key of each setting

PLANT_POSE = ("Plant.payload_x", "Plant.payload_y", "Plant.payload_phi")
STRAINS = tuple(f"Plant.strain_{k}" for k in range(1, 9))
TORQUES = tuple(f"Controller.tau_{n}" for n in range(1, 7))
ESTIMATES = tuple(f"Controller.a_hat_{i}" for i in range(1, 5))


@dataclass(frozen=True)
class RunSettings:
    """What ``coflex run`` co-simulates; defaults are the paper's."""

    scenarios: tuple[str, ...] = tuple(SCENARIOS)
    stop_time: float = scenario_stop_time(controller_default("trajectory_period"))
    step: float = controller_default("sample_period")
    modes_per_beam: int = plant_default("modes_per_beam")
    mu: float = controller_default("mu")
    omega_c: float = controller_default("omega_c")
    trajectory_period: float = controller_default("trajectory_period")
    load_share: float | None = None  # None: each scenario's own C1
    ordering: str = "gauss-seidel"
    settings: tuple[str, ...] = tuple(SETTINGS)  # "paper", "testbed"
    seed: int = 0  # the testbed setting's sensor noise
    estimator: str = controller_default("estimator")
    observer_bandwidth_hz: float = controller_default("observer_bandwidth_hz")
    torque_limit: float = controller_default("torque_limit")  # N m
    # the testbed setting's actuators (the paper's setting keeps ideal ones)
    actuation_delay: float = plant_default("actuation_delay")  # s
    coulomb_friction: float = plant_default("coulomb_friction")  # N m, every joint
    viscous_friction: float = plant_default("viscous_friction")  # N m s/rad, every joint
    sensors: SensorModel | None = None  # the testbed setting's sensor model (None: testbed.md's)
    # the controller's compensation of its actuators (0 / False: the paper's law)
    controller_delay: float | None = None  # s, the delay it predicts over (None: the setting's)
    adapt_friction: bool = controller_default("adapt_friction")


def component_parameters(name: str, settings: RunSettings, setting: str = "testbed") -> dict[str, dict]:
    """Both FMUs' parameters for scenario ``name`` in ``setting`` (of :data:`SETTINGS`)."""
    scenario = SCENARIOS[name]
    share = scenario["load_share"] if settings.load_share is None else settings.load_share
    chosen = SETTINGS[setting]
    sensors = chosen["sensors"] if settings.sensors is None or setting != "testbed" else settings.sensors
    if settings.controller_delay is not None:
        delay = settings.controller_delay
    else:  # the setting's: none in the paper's, the actuators' own in the testbed's
        delay = settings.actuation_delay if chosen["controller"]["actuation_delay"] else 0.0
    return {
        "Plant": {"modes_per_beam": settings.modes_per_beam, **sensor_parameters(sensors.replace(seed=settings.seed)),
                  "sensor_sample_period": settings.step,
                  "actuator_model": not chosen["actuators"].is_ideal, "actuation_delay": settings.actuation_delay,
                  "coulomb_friction": settings.coulomb_friction, "viscous_friction": settings.viscous_friction},
        "Controller": {**chosen["controller"], "mode": scenario["mode"], "load_share": share, "mu": settings.mu,
                       "omega_c": settings.omega_c, "sample_period": settings.step,
                       "trajectory_period": settings.trajectory_period,
                       "estimator": settings.estimator, "observer_bandwidth_hz": settings.observer_bandwidth_hz,
                       "torque_limit": settings.torque_limit, "actuation_delay": delay,
                       "adapt_friction": settings.adapt_friction},
    }


def table_metrics(table: np.ndarray, settings: RunSettings, completed: bool) -> dict:
    """The controller issue's metrics from a co-simulation result table."""
    trajectory = CircleTrajectory(period=settings.trajectory_period)
    t = table["time"]
    desired = np.array([trajectory(x).pose for x in t])
    pose = np.column_stack([table[n] for n in PLANT_POSE])
    return metrics(t, pose, desired, np.column_stack([table[n] for n in STRAINS]),
                   np.column_stack([table[n] for n in TORQUES]),
                   np.column_stack([table[n] for n in ESTIMATES]), trajectory.duration, completed,
                   torque_limit=settings.torque_limit)


def run_scenarios(fmus: dict[str, Path], out: Path, settings: RunSettings, quiet: bool = False) -> dict:
    """Co-simulate every scenario in every setting; a failed run keeps its partial table and is
    reported. Returns {setting: {scenario: metrics}}."""
    from coflex.fmus.master import CoSimulation, CoSimulationError

    out.mkdir(parents=True, exist_ok=True)
    summary: dict[str, dict[str, dict]] = {}
    tables: dict[tuple[str, str], np.ndarray] = {}
    for setting in settings.settings:
        if setting not in SETTINGS:
            raise ValueError(f"setting {setting!r}: expected any of {sorted(SETTINGS)}")
        summary[setting] = {}
        (out / setting).mkdir(exist_ok=True)
        for name in settings.scenarios:
            simulation = CoSimulation(fmus, parameters=component_parameters(name, settings, setting),
                                      step=settings.step, ordering=settings.ordering)
            start = time.perf_counter()
            error = None
            try:
                result = simulation.run(settings.stop_time, progress=not quiet)
            except CoSimulationError as failure:
                result, error = failure.result, str(failure)
            finally:
                simulation.terminate()
            # the whole run, and its parts: the FMUs' cold start apart from the stepping, which
            # is what a real-time factor is of
            times = {"wall_time_s": time.perf_counter() - start,
                     "initialization_time_s": simulation.times["initialize"],
                     "cosim_time_s": simulation.times["advance"]}
            result.metadata.update({"scenario": name, "setting": setting, **times, "error": error})
            result.write(out / setting / name)
            if len(result.table):
                tables[setting, name] = result.table
                entry = table_metrics(result.table, settings, completed=error is None)
            else:  # failed before the first communication point (bad parameters)
                entry = {"completed": False, "simulated_time": 0.0}
            simulated = entry["simulated_time"]
            entry.update({**times, "real_time_factor": simulated / times["cosim_time_s"] if simulated else None,
                          "error": error})
            summary[setting][name] = entry
            if not quiet and error:
                print(f"{setting} {name}: {error}")
    (out / "metrics.json").write_text(json.dumps({METRICS_KEYS[k]: v for k, v in summary.items()}, indent=2))
    if tables:
        figures(tables, settings, out)
    return summary


def summary_table(summary: dict) -> str:
    """Both settings' metrics, one line per scenario."""
    lines = [(f"{'setting':8s} {'scenario':18s} {'RMS pos mm':>10s} {'max pos mm':>10s} {'RMS ori mrad':>12s} "
              f"{'peak tau':>8s} {'resid. strain':>13s} {'m_hat':>8s} {'x real time':>11s}  status")]
    for setting, scenarios in summary.items():
        for name, m in scenarios.items():
            if "rms_position_error_mm" not in m:
                lines.append(f"{setting:8s} {name:18s} did not start: {m['error']}")
                continue
            strain = max(m["residual_strain_rms"].values())
            status = ("ok" if m["completed"] else
                      f"ran away at {m['ran_away']['time']:.2f} s: {m['ran_away']['reason']}" if m.get("ran_away")
                      else f"stopped at {m['simulated_time']:.2f} s")
            lines.append(f"{setting:8s} {name:18s} {m['rms_position_error_mm']:10.2f} "
                         f"{m['max_position_error_mm']:10.2f} {m['rms_orientation_error_mrad']:12.2f} "
                         f"{m['peak_torque_nm']:8.2f} {strain:13.2e} {m['final_a_hat'][0]:8.2f} "
                         f"{m.get('real_time_factor') or float('nan'):11.1f}  {status}")
    return "\n".join(lines)


_STYLES = {"paper": "-", "testbed": "--"}


def figures(tables: dict[tuple[str, str], np.ndarray], settings: RunSettings, out: Path) -> list[Path]:
    """PNGs in the spirit of the paper's Figures 3-6, each setting in its own line style."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    trajectory = CircleTrajectory(period=settings.trajectory_period)
    circle = np.array([trajectory(t).pose for t in np.linspace(0, trajectory.duration, 800)])
    colors = {name: f"C{k}" for k, name in enumerate(SCENARIOS)}
    written = []
    paths = [n for n in ("pd", "fixed", "adaptive") if any(name == n for _, name in tables)]
    if paths:
        fig, axes = plt.subplots(1, len(paths), figsize=(5 * len(paths), 4.6), squeeze=False)
        for ax, name in zip(axes[0], paths):
            ax.plot(circle[:, 0], circle[:, 1], "k:", lw=1, label="desired")
            for (setting, scenario), table in tables.items():
                if scenario == name:
                    ax.plot(table["Plant.payload_x"], table["Plant.payload_y"], _STYLES[setting], lw=1.2,
                            label=f"payload centre, {setting}")
            ax.set_title({"pd": "Fig. 3: PD feedback", "fixed": "Fig. 4: fixed parameters",
                          "adaptive": "adaptive"}[name])
            ax.set_xlabel("x (m)")
            ax.set_ylabel("y (m)")
            ax.set_aspect("equal")
            ax.legend(loc="lower right", fontsize=8)
        fig.tight_layout()
        written.append(out / "fig3_4_payload_paths.png")
        fig.savefig(written[-1], dpi=120)
        plt.close(fig)
    fig, (ax_pos, ax_ori) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for (setting, name), table in tables.items():
        t = table["time"]
        desired = np.array([trajectory(x).pose for x in t])
        error = np.column_stack([table[n] for n in PLANT_POSE]) - desired
        style = {"color": colors[name], "ls": _STYLES[setting], "lw": 1, "label": f"{name}, {setting}"}
        ax_pos.plot(t, 1e3 * np.hypot(error[:, 0], error[:, 1]), **style)
        ax_ori.plot(t, 1e3 * np.angle(np.exp(1j * error[:, 2])), **style)
    ax_pos.set_ylabel("position error (mm)")
    ax_ori.set_ylabel("orientation error (mrad)")
    ax_ori.set_xlabel("t (s)")
    ax_pos.set_title("Fig. 5: tracking errors (solid: paper's setting, dashed: testbed's)")
    ax_pos.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    written.append(out / "fig5_tracking_errors.png")
    fig.savefig(written[-1], dpi=120)
    plt.close(fig)
    adaptive = [(setting, n) for setting, n in tables if SCENARIOS[n]["mode"] == "adaptive"]
    if adaptive:
        truth = true_payload_parameters()
        labels = ("m (kg)", "c_x (kg m)", "c_y (kg m)", "J_zz (kg m^2)")
        fig, axes = plt.subplots(4, 1, figsize=(8, 8), sharex=True)
        for i, ax in enumerate(axes):
            for setting, name in adaptive:
                table = tables[setting, name]
                ax.plot(table["time"], table[ESTIMATES[i]], color=colors[name], ls=_STYLES[setting], lw=1,
                        label=f"{name}, {setting}")
            ax.axhline(truth[i], color="k", ls=":", lw=1, label="payload's true value")
            ax.set_ylabel(labels[i])
        axes[0].set_title("Fig. 6: parameter estimates")
        axes[0].legend(fontsize=7, ncol=2)
        axes[-1].set_xlabel("t (s)")
        fig.tight_layout()
        written.append(out / "fig6_parameter_estimates.png")
        fig.savefig(written[-1], dpi=120)
        plt.close(fig)
    return written
