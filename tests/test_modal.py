"""Modal analysis against analytic and finite-element truth, convergence and invariance."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from coflex.plant import Plant, default_parameters
from coflex.plant.modal import modal_analysis
from coflex.plant.model import build_model
from scipy.linalg import eigh
from scipy.optimize import brentq

from tests.helpers import circle_pose, rotation
from tests.reference.fe_chain import converged_frequencies


def _clamped_beam_with_tip_body(ei, mu, length, m_tip, c_tip, j_tip, count=3):
    """Roots of the Euler-Bernoulli frequency equation, clamped root, rigid tip body with
    mass m, first moment c and second moment J about the beam tip (Hz)."""
    def determinant(beta):
        w2 = beta**4 * ei / mu
        x = beta * length
        ch, sh, c, s = np.cosh(x), np.sinh(x), np.cos(x), np.sin(x)
        w = np.array([ch - c, sh - s])
        slope = beta * np.array([sh + s, ch - c])
        curvature = beta**2 * np.array([ch + c, sh + s])
        shear = beta**3 * np.array([sh - s, ch + c])
        moment_bc = ei * curvature - w2 * (c_tip * w + j_tip * slope)
        shear_bc = ei * shear + w2 * (m_tip * w + c_tip * slope)
        return (moment_bc[0] * shear_bc[1] - moment_bc[1] * shear_bc[0]) / ch**2

    grid = np.linspace(0.05, 80.0, 40000) / length
    values = [determinant(b) for b in grid]
    roots = [brentq(determinant, grid[i], grid[i + 1]) for i in range(len(grid) - 1)
             if np.sign(values[i]) != np.sign(values[i + 1])]
    return np.array([b**2 * np.sqrt(ei / mu) for b in roots[:count]]) / (2 * np.pi)


@pytest.mark.parametrize("body", range(4))
def test_clamped_beam_with_tip_body_matches_analytic(body):
    model = build_model(default_parameters(modes_per_beam=5))
    layout = model.bodies[body]
    modes = layout.modes
    far = layout.far_side
    s, m = modes.quadrature()
    phi = modes.evaluate(s)
    tip = modes.evaluate(np.array([modes.length]))[0]
    slope = modes.evaluate(np.array([modes.length]), 1)[0]
    mass = (phi.T * m) @ phi + far.mass * np.outer(tip, tip) + far.second_moment * np.outer(slope, slope) \
        + far.first_moment * (np.outer(tip, slope) + np.outer(slope, tip))
    numeric = np.sqrt(eigh(modes.stiffness, mass, eigvals_only=True)[:3]) / (2 * np.pi)
    analytic = _clamped_beam_with_tip_body(modes.bending_stiffness, modes.mass_per_length, modes.length,
                                           far.mass, far.first_moment, far.second_moment)
    np.testing.assert_allclose(numeric, analytic, rtol=5e-3)


@pytest.mark.parametrize("joints", ["locked", "free"])
def test_lowest_six_frequencies_match_finite_elements(joints):
    reference = converged_frequencies(joints, count=6)
    ours = modal_analysis(default_parameters(modes_per_beam=3), joints).frequencies_hz[:6]
    np.testing.assert_allclose(ours, reference, rtol=0.01)


@pytest.mark.parametrize("joints", ["locked", "free"])
def test_frequencies_converge_from_above_as_modes_increase(joints):
    results = [modal_analysis(default_parameters(modes_per_beam=n), joints).frequencies_hz[:5]
               for n in (2, 3, 4, 5)]
    for coarse, fine in zip(results, results[1:]):  # nested Ritz spaces: monotone from above
        assert np.all(fine <= coarse * (1 + 1e-9))
    changes = [np.max(np.abs(f - c) / f) for c, f in zip(results, results[1:])]
    assert changes[-1] < 1e-3 and changes[-1] <= changes[0]


@pytest.mark.parametrize("angle", [0.7, -2.1, np.pi])
def test_frequencies_do_not_change_when_the_system_is_rotated(angle):
    params = default_parameters(modes_per_beam=3)
    r = rotation(angle)
    pose = np.array(params.initial_payload_pose)
    rotated = params.replace(base_joint_1=tuple(r @ params.base_joint_1), base_joint_6=tuple(r @ params.base_joint_6),
                             initial_payload_pose=(*(r @ pose[:2]), pose[2] + angle))
    for joints in ("locked", "free"):
        np.testing.assert_allclose(modal_analysis(rotated, joints).frequencies_hz,
                                   modal_analysis(params, joints).frequencies_hz, rtol=1e-9)


def test_mass_matrix_is_symmetric_positive_definite_on_the_reference_trajectory():
    plant = Plant(default_parameters(modes_per_beam=3))
    rng = np.random.default_rng(0)
    for t in np.linspace(0.0, 20.0, 81):
        plant.reset(payload_pose=circle_pose(t), elastic=rng.normal(scale=5e-3, size=12))
        mass = plant.mass_matrix()
        assert np.max(np.abs(mass - mass.T)) <= 1e-14 * np.max(np.abs(mass))
        assert np.linalg.eigvalsh(mass)[0] > 0.0


def test_cli_json_lists_ascending_nonzero_frequencies():
    result = subprocess.run([sys.executable, "-m", "coflex.cli", "modes", "--joints", "locked",
                             "--modes-per-beam", "2", "--json"], capture_output=True, text=True, check=True)
    data = json.loads(result.stdout)
    frequencies = np.array(data["frequencies_hz"])
    assert np.all(frequencies > 0) and np.all(np.diff(frequencies) > 0)
    np.testing.assert_allclose(frequencies, modal_analysis(default_parameters(modes_per_beam=2),
                                                           "locked").frequencies_hz, rtol=1e-12)
    bad = subprocess.run([sys.executable, "-m", "coflex.cli", "modes", "--modes-per-beam", "-1"],
                         capture_output=True, text=True)
    assert bad.returncode == 2 and "modes_per_beam = -1" in bad.stderr
