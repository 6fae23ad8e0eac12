"""The direct plant-controller loop with every signal rounded as a CAN bus carrying it would
round it: clamped to the signal's range in the DBC and rounded to its resolution, written
here from the DBC's numbers alone (not with the project's encoder), as the reference for the
HIL runs over vcan."""

from __future__ import annotations

import numpy as np
from coflex.controller import Controller, Measurements
from coflex.plant import Plant, SensorModel, Sensors, default_parameters


def rounding(protocol):
    """name -> function rounding a value as the DBC's signal of that name carries it."""
    functions = {}
    for message in protocol.database.messages:
        for signal in message.signals:
            scale, low, high = signal.scale, signal.minimum, signal.maximum
            functions[signal.name] = (lambda x, s=scale, lo=low, hi=high: round(min(max(float(x), lo), hi) / s) * s)
    return functions


def rounded_loop(protocol, config, cycles: int, torque_limit: float = 20.0,
                 sensors: SensorModel | None = None) -> np.ndarray:
    """The payload pose at each of ``cycles`` samples (as the emulator records it at SYNC);
    ``sensors`` (default exact) measure the plant's signals before the bus carries them."""
    r = rounding(protocol)
    plant = Plant(default_parameters(modes_per_beam=2))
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
