"""The direct plant-controller loop with every signal rounded as a CAN bus carrying it would
round it, as the reference for the HIL runs: for the DBC protocol clamped to the signal's
range in the DBC and rounded to its resolution, written here from the DBC's numbers alone
(not with the project's encoder); for CiA 402 rounded to the counts of the bus description's
scalings."""

from __future__ import annotations

import numpy as np
from coflex.controller import Controller, Measurements
from coflex.plant import ActuatorModel, Plant, SensorModel, Sensors, default_parameters


def rounding(protocol):
    """name -> function rounding a value as the DBC's signal of that name carries it."""
    functions = {}
    for message in protocol.database.messages:
        for signal in message.signals:
            scale, low, high = signal.scale, signal.minimum, signal.maximum
            functions[signal.name] = (lambda x, s=scale, lo=low, hi=high: round(min(max(float(x), lo), hi) / s) * s)
    return functions


def rounded_loop(protocol, config, cycles: int, torque_limit: float = 20.0,
                 sensors: SensorModel | None = None, actuators: ActuatorModel | None = None) -> np.ndarray:
    """The payload pose at each of ``cycles`` samples (as the emulator records it at SYNC);
    ``sensors`` (default exact) measure the plant's signals before the bus carries them,
    ``actuators`` (default ideal) apply the torques."""
    r = rounding(protocol)
    plant = Plant(default_parameters(modes_per_beam=2), actuators)
    controller = Controller(config)
    measure = Sensors(SensorModel.exact() if sensors is None else sensors)
    poses = []
    for k in range(cycles):
        out = plant.outputs()
        poses.append(out.payload_pose)
        measured = measure.measure(k, out.theta, out.omega, out.strain)
        theta = np.array([r[f"theta_{n + 1}"](v) for n, v in enumerate(measured[0])])
        omega = np.array([r[f"omega_{n + 1}"](v) for n, v in enumerate(measured[1])])
        strain = np.array([r[f"strain_{k + 1}"](v) for k, v in enumerate(measured[2])])
        command = controller.step(Measurements(theta, omega, strain, np.zeros(3), np.zeros(3)))
        tau = np.clip(command.tau, -torque_limit, torque_limit)
        plant.step(config.sample_period, [r[f"tau_{n + 1}"](v) for n, v in enumerate(tau)])
    return np.array(poses)


def cia402_rounding(description) -> SensorModel:
    """The sensor model of a CiA 402 bus description's scalings alone (no noise): encoder
    counts, the velocity unit, the amplifier's strain per count, the drives' torque unit."""
    drive, amplifier = description.drives[0], description.amplifier
    return SensorModel(encoder_counts_per_rev=drive.encoder_counts_per_rev, rate_resolution=drive.velocity_unit_rad_s,
                       rate_noise_rms=0.0, strain_noise_rms=0.0, strain_resolution=amplifier.strain_per_count,
                       torque_resolution=drive.newton_metres_per_unit)


def cia402_loop(scenario: str, cycles: int, period: float, description=None,
                actuators: ActuatorModel | None = None) -> np.ndarray:
    """The payload pose at each of ``cycles`` samples of ``scenario`` at ``period`` s, the
    direct loop with the rounding of ``description`` (default: the testbed's) and ``actuators``
    (default ideal)."""
    from coflex.hil.cia402.description import BusDescription

    from coflex.closed_loop import run_closed_loop, scenario_config

    rounding = cia402_rounding(description or BusDescription.load())
    config = scenario_config(scenario, implementation="compiled", sample_period=period)
    return run_closed_loop(config, stop_time=(cycles - 1) * period, sensors=rounding,
                           actuators=actuators).payload_pose
