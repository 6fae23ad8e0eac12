"""Helpers the test modules share: the paper's operators and testbed.md's trajectory, written
here independently of the code under test; a CPU for the qemu guest's lockstep runs; waiting
for a condition with a deadline."""

from __future__ import annotations

import contextlib
import os
import time
from collections.abc import Callable

import numpy as np


def rotation(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s], [s, c]])


def circle_pose(t: float) -> np.ndarray:
    """The desired payload pose of testbed.md's trajectory, written here independently."""
    period = 4.0
    if t <= period:
        psi = np.pi / 2 + np.pi * t / period - np.sin(np.pi * t / period)
    elif t <= 4 * period:
        psi = np.pi / 2 + np.pi + 2 * np.pi * (t - period) / period
    else:
        u = 5 * period - t
        psi = 9 * np.pi - (np.pi / 2 + np.pi * u / period - np.sin(np.pi * u / period))
    return np.array([-0.3 + 0.15 * np.cos(psi), 0.75 + 0.15 * np.sin(psi), 0.0])


def skew(v) -> np.ndarray:
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])


def spatial_mass_matrix(a) -> np.ndarray:
    """The paper's 6 x 6 M = [[m 1, -c^x], [c^x, J]] for planar a = (m, c_x, c_y, J_zz)."""
    m, c_x, c_y, j = a
    c = np.array([c_x, c_y, 0.0])
    return np.block([[m * np.eye(3), -skew(c)], [skew(c), np.diag([1.0, 1.0, j])]])


def spatial_cross(nu6) -> np.ndarray:
    """The paper's 6-D cross operator nu^(x) = [[w^x, 0], [v^x, w^x]]."""
    v, w = nu6[:3], nu6[3:]
    return np.block([[skew(w), np.zeros((3, 3))], [skew(v), skew(w)]])


@contextlib.contextmanager
def one_cpu():
    """The calling thread, and the threads it starts meanwhile, on one CPU (the last it may
    use), as before afterwards. Where threads answer each other over SocketCAN (a CiA 402
    lockstep cycle hands 22 frames between them), a wake-up across CPUs is the costliest
    part: in the qemu guest the tests once ran in, 530 us a round on two vCPUs against 84 us
    on one. The user-mode Linux guest has one CPU anyway."""
    before = os.sched_getaffinity(0)
    os.sched_setaffinity(0, {max(before)})
    try:
        yield
    finally:
        os.sched_setaffinity(0, before)


def both_implementations(plant, config, samples: int = 1000, swap_at: int = 500, ideal_sensor: bool = False):
    """The Python and the compiled law fed the same measurements of ``plant`` (driven by the
    Python law's torques) for ``samples`` samples, the compiled one taking the Python one's
    state at ``swap_at``: ((python outputs, compiled outputs), (python law, compiled law))."""
    from coflex.controller import Controller, Measurements

    python, compiled = Controller(config), Controller(config.replace(implementation="compiled"))
    outputs = ([], [])
    for k in range(samples):
        if k == swap_at:
            compiled.set_state(python.get_state())
        out = plant.outputs()
        pose = (out.payload_pose, out.payload_rate) if ideal_sensor else ()
        measurements = Measurements(out.theta, out.omega, out.strain, *pose)
        outputs[0].append(python.step(measurements))
        outputs[1].append(compiled.step(measurements))
        plant.step(config.sample_period, outputs[0][-1].tau)
    return outputs, (python, compiled)


DEFORMED = 1e-3 * np.array([1.0, -0.5, 0.8, 0.3, -1.0, 0.4, 0.6, -0.2])  # the beams bent, at rest (m)


def closed_loop_outputs(config, actuators=None, samples: int = 1000, deformed: bool = True) -> list:
    """The controller's outputs over ``samples`` samples of a direct loop on the 2-mode plant
    (with ``actuators``), from rest with the beams bent (``deformed``) or straight."""
    from coflex.controller import Controller, Measurements
    from coflex.plant import Plant, default_parameters

    plant = Plant(default_parameters(modes_per_beam=2), actuators)
    if deformed:
        plant.reset(elastic=DEFORMED)
    controller = Controller(config)
    outputs = []
    for _ in range(samples):
        out = plant.outputs()
        outputs.append(controller.step(Measurements(out.theta, out.omega, out.strain)))
        plant.step(config.sample_period, outputs[-1].tau)
    return outputs



def wait_until(condition: Callable[[], bool], seconds: float, poll: float = 0.05) -> bool:
    """Poll ``condition`` until it holds (True) or ``seconds`` of wall time have passed (False,
    after one last look): a deadline, never a count of sleeps, so a slow machine only waits longer."""
    deadline = time.monotonic() + seconds
    while not condition():
        if time.monotonic() > deadline:
            return condition()
        time.sleep(poll)
    return True
