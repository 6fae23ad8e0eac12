"""Shared fixtures: the testbed parameters and a plant per modes-per-beam setting."""

from __future__ import annotations

import os
import sys

import numpy as np
import pytest


def pytest_sessionfinish(session, exitstatus):
    session.config.coflex_exitstatus = int(exitstatus)


@pytest.fixture(scope="session")
def fmu_process():
    """For tests that load FMUs: pause the cyclic garbage collector for the rest of the
    session. pythonfmu 0.7's binary leaves objects behind that crash the collector when it
    later traverses them (seen as "Garbage-collecting" segfaults); reference counting still
    frees everything else, and the session ends without finalization (below)."""
    import gc

    gc.collect()
    gc.disable()
    yield


@pytest.hookimpl(tryfirst=True)
def pytest_unconfigure(config):
    """End the process without interpreter finalization once FMUs were loaded (first among
    the unconfigure hooks: pytest's own collects garbage there, see ``fmu_process``).

    pythonfmu's binaries hold Python objects in C++ statics; with several instances loaded
    (and their libraries kept mapped, see fmus.master.release) their destructors run after
    Python has finalized and crash the process at exit, after every test has reported.
    """
    if "fmus.master" in sys.modules:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(getattr(config, "coflex_exitstatus", 0))

from plant import Plant, default_parameters


@pytest.fixture(scope="session")
def params2():
    return default_parameters(modes_per_beam=2)


@pytest.fixture
def plant2(params2):
    return Plant(params2)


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
