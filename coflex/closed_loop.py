"""The plant and the controller in a direct closed loop (no FMI), the paper's scenarios,
and the metrics of the controller issue.

This is the reference the co-simulation through the FMUs must reproduce.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from coflex.controller import CircleTrajectory, Controller, ControllerConfig, Measurements
from coflex.controller.config import DEFAULT_ADAPTATION_BOUNDS
from coflex.controller.verdict import runaway
from coflex.plant import ActuatorModel, Plant, PlantError, SensorModel, Sensors, default_parameters
from coflex.plant.parameters import PlantParameters
from coflex.plant.testbed import ACTUATION_DELAY, HOLD_TIME, LOAD_SHARE_BALANCED, LOAD_SHARE_SECOND

# The two settings every scenario runs in: the paper's simulations (the true payload pose and
# rate fed back, exact signals, ideal actuators, the paper's law) and the testbed's (the pose
# and rate estimated from encoders and gauges, with testbed.md's sensor and actuator
# imperfections, and a controller that knows its actuators' one period of delay: without it a
# long hold, where m_hat creeps to its bound, runs away after about 40 s with the delay; with
# it the payload stays within 0.2 mm for 150 s; docs/controller.md).
SETTINGS: dict[str, dict] = {
    "paper": {"controller": {"ideal_payload_sensor": True, "actuation_delay": 0.0}, "sensors": SensorModel.exact(),
              "actuators": ActuatorModel.ideal()},
    "testbed": {"controller": {"ideal_payload_sensor": False, "actuation_delay": ACTUATION_DELAY},
                "sensors": SensorModel.testbed(), "actuators": ActuatorModel.testbed()},
}

SCENARIOS: dict[str, dict] = {
    "pd": {"mode": "pd", "load_share": LOAD_SHARE_BALANCED},
    "fixed": {"mode": "fixed", "load_share": LOAD_SHARE_BALANCED},
    "adaptive": {"mode": "adaptive", "load_share": LOAD_SHARE_BALANCED},
    f"adaptive_c1_{LOAD_SHARE_SECOND:g}": {"mode": "adaptive", "load_share": LOAD_SHARE_SECOND},
}


def scenario_stop_time(trajectory_period: float | None = None) -> float:
    """A scenario's length: its trajectory's 5 T of motion, then HOLD_TIME at rest."""
    trajectory = CircleTrajectory() if trajectory_period is None else CircleTrajectory(period=trajectory_period)
    return trajectory.duration + HOLD_TIME


@dataclass
class ClosedLoopResult:
    """Time series at every sample (arrays with one row per sample) and the run's status."""

    time: np.ndarray
    payload_pose: np.ndarray
    payload_rate: np.ndarray
    desired_pose: np.ndarray
    estimated_pose: np.ndarray
    strain: np.ndarray
    tau: np.ndarray
    a_hat: np.ndarray
    s_mu: np.ndarray
    friction: np.ndarray  # the adapted Coulomb (joints 1..6) and viscous friction (0 without adapt_friction)
    error: str | None = None
    config: ControllerConfig = field(default_factory=ControllerConfig)
    plant_counters: dict[str, int] = field(default_factory=dict)  # the plant's integrator work (Plant.counters)

    def metrics(self, motion_time: float | None = None) -> dict:
        return scenario_metrics(self, motion_time)


def run_closed_loop(config: ControllerConfig, plant_parameters: PlantParameters | None = None,
                    stop_time: float | None = None, sensors: SensorModel | None = None,
                    actuators: ActuatorModel | None = None) -> ClosedLoopResult:
    """Run plant and controller with a zero-order hold of one sample period.

    ``sensors`` (default: exact signals) turns the plant's signals into the testbed's
    measurements and rounds the torques as the drives apply them; ``actuators`` (default:
    ideal) delays them, scales them and adds the joints' friction. Default stop time: the
    trajectory's 5 T plus 2 s of holding. A plant failure ends the run early and is recorded
    in ``error``; the samples up to it are kept.
    """
    plant = Plant(default_parameters() if plant_parameters is None else plant_parameters, actuators)
    controller = Controller(config)
    measure = Sensors(SensorModel.exact() if sensors is None else sensors)
    period = config.sample_period
    stop = scenario_stop_time(config.trajectory.period) if stop_time is None else stop_time
    count = round(stop / period) + 1
    rows: dict[str, list] = {k: [] for k in ("time", "payload_pose", "payload_rate", "desired_pose",
                                             "estimated_pose", "strain", "tau", "a_hat", "s_mu", "friction")}
    error = None
    for k in range(count):
        out = plant.outputs()
        theta, omega, strain = measure.measure(k, out.theta, out.omega, out.strain)
        command = controller.step(Measurements(theta, omega, strain, out.payload_pose, out.payload_rate))
        for name, value in (("time", k * period), ("payload_pose", out.payload_pose),
                            ("payload_rate", out.payload_rate), ("desired_pose", command.desired_pose),
                            ("estimated_pose", command.estimated_pose), ("strain", out.strain),
                            ("tau", command.tau), ("a_hat", command.a_hat), ("s_mu", command.s_mu),
                            ("friction", command.friction)):
            rows[name].append(value)
        if k == count - 1:
            break
        try:
            plant.step(period, measure.actuate(command.tau))
        except PlantError as failure:
            error = str(failure)
            break
    arrays = {k: np.array(v) for k, v in rows.items()}
    return ClosedLoopResult(**arrays, error=error, config=config, plant_counters=plant.counters)


def scenario_config(name: str, **overrides) -> ControllerConfig:
    if name not in SCENARIOS:
        raise KeyError(f"unknown scenario {name!r}: expected one of {sorted(SCENARIOS)}")
    return ControllerConfig(**{**SCENARIOS[name], **overrides})


def run_scenario(name: str, setting: str = "testbed", seed: int = 0, plant_parameters=None,
                 stop_time: float | None = None, actuators: ActuatorModel | None = None,
                 **overrides) -> ClosedLoopResult:
    """One of the paper's scenarios in one of :data:`SETTINGS` (``seed`` selects the noise;
    ``actuators`` replaces the setting's actuator model, and in the testbed setting the
    controller then predicts over its delay unless ``actuation_delay`` is given)."""
    if setting not in SETTINGS:
        raise KeyError(f"unknown setting {setting!r}: expected one of {sorted(SETTINGS)}")
    chosen = SETTINGS[setting]
    controller = dict(chosen["controller"])
    if actuators is not None and controller["actuation_delay"]:
        controller["actuation_delay"] = actuators.delay
    config = scenario_config(name, **{**controller, **overrides})
    return run_closed_loop(config, plant_parameters, stop_time, chosen["sensors"].replace(seed=seed),
                           chosen["actuators"] if actuators is None else actuators)


def scenario_metrics(result: ClosedLoopResult, motion_time: float | None = None) -> dict:
    """The metrics of one direct closed-loop run (see :func:`metrics`)."""
    motion = result.config.trajectory.duration if motion_time is None else motion_time
    config = result.config
    bounds = config.adaptation_bounds if config.mode == "adaptive" else None
    return metrics(result.time, result.payload_pose, result.desired_pose, result.strain, result.tau,
                   result.a_hat, motion, completed=result.error is None, torque_limit=config.torque_limit,
                   adaptation_bounds=bounds)


def metrics(time, payload_pose, desired_pose, strain, tau, a_hat, motion_time: float,
            completed: bool = True, torque_limit: float | None = None,
            adaptation_bounds=DEFAULT_ADAPTATION_BOUNDS) -> dict:
    """RMS / max position error (mm) and RMS orientation error (mrad) over the motion, RMS and
    peak strain of each beam over the last 2 s, peak torque, final a_hat, and the status:
    ``completed`` (the whole way, and tracked), ``ran_away`` (the whole way, but see
    :func:`runaway`; why and when in ``ran_away``) or ``stopped`` (ended early)."""
    t = np.asarray(time)
    during = t <= motion_time + 1e-9
    error = np.asarray(payload_pose) - np.asarray(desired_pose)
    distance = np.hypot(error[:, 0], error[:, 1])[during]
    orientation = np.angle(np.exp(1j * error[:, 2]))[during]
    tail = t >= t[-1] - HOLD_TIME + 1e-9
    strain = np.asarray(strain)[tail]
    beams = ("B1", "B2", "B5", "B4")
    residual_rms = {b: float(np.sqrt(np.mean(strain[:, 2 * i:2 * i + 2] ** 2))) for i, b in enumerate(beams)}
    residual_peak = {b: float(np.max(np.abs(strain[:, 2 * i:2 * i + 2]))) for i, b in enumerate(beams)}
    ran_away = runaway(time, payload_pose, desired_pose, tau, a_hat, torque_limit, adaptation_bounds)
    return {
        "rms_position_error_mm": float(1e3 * np.sqrt(np.mean(distance**2))),
        "max_position_error_mm": float(1e3 * np.max(distance)),
        "rms_orientation_error_mrad": float(1e3 * np.sqrt(np.mean(orientation**2))),
        "residual_strain_rms": residual_rms,
        "residual_strain_peak": residual_peak,
        "peak_torque_nm": float(np.max(np.abs(tau))),
        "final_a_hat": [float(x) for x in np.asarray(a_hat)[-1]],
        "completed": bool(completed) and ran_away is None,
        "status": "stopped" if not completed else "ran_away" if ran_away else "completed",
        "ran_away": ran_away,
        "simulated_time": float(t[-1]),
    }
