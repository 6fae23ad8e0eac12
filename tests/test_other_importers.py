"""The same two FMUs in two other FMI importers: Ecos (ecospy) and libcosim (libcosimpy).

Both step their components in parallel (Jacobi: every FMU steps on the inputs of the last
communication point), so they are compared with the fmpy master's Jacobi ordering.
"""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from coflex.fmus.build import build_fmus
from coflex.fmus.master import CoSimulation, SystemDescription

STEPS = 150


@pytest.fixture(scope="module")
def fmus(tmp_path_factory):
    return build_fmus(tmp_path_factory.mktemp("fmus_other"))


@pytest.fixture(scope="module")
def jacobi(fmus, tmp_path_factory):
    simulation = CoSimulation(fmus, parameters={"Controller": {"mode": "adaptive"}}, ordering="jacobi",
                              cache=tmp_path_factory.mktemp("cache"))
    table = simulation.run(STEPS * 0.002).table
    simulation.terminate()
    return np.column_stack([table[f"Plant.payload_{k}"] for k in ("x", "y", "phi")])


def _run(engine: str, fmus, tmp_path) -> np.ndarray:
    out = tmp_path / f"{engine}.npy"
    if engine == "ecos-ssp":
        ssp = SystemDescription.read().export_ssp(tmp_path / "coflex.ssp", fmus)
        arguments = [engine, str(ssp), str(STEPS), str(out)]
    else:
        arguments = [engine, str(fmus["Plant"]), str(fmus["Controller"]), "adaptive", str(STEPS), str(out)]
    # the timeout only guards against a hang: each run compiles the kernels in its own unpack folder
    completed = subprocess.run([sys.executable, "-m", "tests.reference.other_importers", *arguments],
                               capture_output=True, text=True, timeout=3600)
    assert completed.returncode == 0, completed.stderr[-2000:]
    return np.load(out)


def test_ecos_matches_the_fmpy_master(fmus, jacobi, tmp_path):
    poses = _run("ecos", fmus, tmp_path)  # a row at t = 0 and after every step
    assert poses.shape == jacobi.shape
    np.testing.assert_allclose(poses, jacobi, atol=1e-12)
    assert np.ptp(poses[:, 0]) > 1e-5  # the payload moved


def test_libcosim_matches_the_fmpy_master(fmus, jacobi, tmp_path):
    poses = _run("libcosim", fmus, tmp_path)  # a row after every step
    np.testing.assert_allclose(poses, jacobi[1:], atol=1e-12)


def test_fmpy_ecos_and_libcosim_in_one_process_agree_and_exit_normally(fmus, jacobi, tmp_path):
    """The three importers load the same FMUs in one process, one after the other, each with
    its own instances of the FMUs' binaries: the same poses, and a normal exit (the process'
    end runs interpreter finalization and every engine's static destructors)."""
    poses = _run("together", fmus, tmp_path)
    for engine, found in zip(("fmpy", "ecos", "libcosim"), poses):
        np.testing.assert_allclose(found, jacobi, atol=1e-12, err_msg=engine)


def test_ecos_opens_the_exported_ssp_archive(fmus, jacobi, tmp_path):
    poses = _run("ecos-ssp", fmus, tmp_path)
    np.testing.assert_allclose(poses, jacobi, atol=1e-12)
