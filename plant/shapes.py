"""Assumed-mode shape functions of a beam clamped at its base-side end.

Why polynomials: in the closed chain every beam's tip carries a rigid body and the rest of
the loop, so it carries a bending moment. Clamped-free cantilever modes have zero tip
curvature and converge slowly there. The span used here, {(3 xi^2 - xi^3)/2, xi^2, xi^4, ...,
xi^(n+1)} with xi = s / l, holds every static deflection under tip force and tip moment
(cubics) from n = 2 on, and adds the distributed-inertia corrections with each further mode;
n = 1 keeps the tip-force shape. The basis is then diagonalized on the beam's own
clamped-free Rayleigh-Ritz problem, so that each coordinate is a beam mode with its own
frequency and damping, and normalized to unit tip deflection (q in metres).

Gauss-Legendre quadrature with max(n, 2) + 2 points integrates the beam's kinetic energy
exactly (polynomials of degree max(n + 1, 3)).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import eigh


@dataclass(frozen=True)
class BeamModes:
    """Shape functions phi_k(s) of one beam as polynomial coefficients in xi = s / length.

    ``coefficients[k, p]`` multiplies xi**p. ``stiffness`` = EI int phi'' phi''^T ds and
    ``mass`` = mu int phi phi^T ds are diagonal; ``frequencies`` are the beam's own
    clamped-free circular frequencies (rad/s) in this basis; ``damping`` is the modal
    damping matrix diag(2 zeta omega_k m_k).
    """

    length: float
    mass_per_length: float
    bending_stiffness: float
    coefficients: np.ndarray
    stiffness: np.ndarray
    mass: np.ndarray
    frequencies: np.ndarray
    damping: np.ndarray

    @property
    def count(self) -> int:
        return self.coefficients.shape[0]

    def evaluate(self, s: np.ndarray, derivative: int = 0) -> np.ndarray:
        """phi_k^(derivative)(s) for every mode: array of shape (len(s), count)."""
        s = np.atleast_1d(np.asarray(s, dtype=float))
        xi = s / self.length
        c = self.coefficients
        out = np.zeros((s.size, self.count))
        for p in range(derivative, c.shape[1]):
            factor = 1.0
            for i in range(derivative):
                factor *= p - i
            out += np.outer(xi ** (p - derivative), c[:, p] * factor)
        return out / self.length**derivative

    def quadrature(self) -> tuple[np.ndarray, np.ndarray]:
        """Gauss points s_g along the beam and the beam mass each represents."""
        points, weights = np.polynomial.legendre.leggauss(quadrature_points(self.count))
        s = 0.5 * (points + 1.0) * self.length
        return s, 0.5 * weights * self.length * self.mass_per_length


def quadrature_points(count: int) -> int:
    """Gauss points that integrate phi_j phi_k (degree 2 max(n + 1, 3)) exactly."""
    return max(count, 2) + 2


def _raw_basis(count: int) -> np.ndarray:
    degree = max(count + 1, 3)
    raw = np.zeros((count, degree + 1))
    for k in range(count):
        if k == 0:
            raw[k, 2], raw[k, 3] = 1.5, -0.5  # static deflection under a tip force
        elif k == 1:
            raw[k, 2] = 1.0  # with the first: every cubic (tip force and tip moment)
        else:
            raw[k, k + 2] = 1.0
    return raw


def beam_modes(length: float, mass: float, bending_stiffness: float, count: int,
               damping_ratio: float) -> BeamModes:
    """The assumed modes of a homogeneous beam (mass ``mass``, length ``length``)."""
    mu = mass / length
    raw = BeamModes(length, mu, bending_stiffness, _raw_basis(count), np.zeros((count, count)),
                    np.zeros((count, count)), np.zeros(count), np.zeros((count, count)))
    if count == 0:
        return raw
    points, weights = np.polynomial.legendre.leggauss(quadrature_points(count) + 1)
    s = 0.5 * (points + 1.0) * length
    w = 0.5 * weights * length
    phi = raw.evaluate(s)
    curvature = raw.evaluate(s, 2)
    m_raw = mu * (phi.T * w) @ phi
    k_raw = bending_stiffness * (curvature.T * w) @ curvature
    omega2, vectors = eigh(k_raw, m_raw)
    tip = raw.evaluate(np.array([length]))[0] @ vectors
    vectors = vectors / tip  # unit tip deflection: q_k is the mode's tip deflection in metres
    coefficients = vectors.T @ raw.coefficients
    modes = BeamModes(length, mu, bending_stiffness, coefficients, np.zeros((count, count)),
                      np.zeros((count, count)), np.sqrt(omega2), np.zeros((count, count)))
    phi = modes.evaluate(s)
    curvature = modes.evaluate(s, 2)
    m_modal = mu * (phi.T * w) @ phi
    k_modal = bending_stiffness * (curvature.T * w) @ curvature
    m_diag = np.diag(np.diag(m_modal))
    k_diag = np.diag(np.diag(k_modal))
    damping = np.diag(2.0 * damping_ratio * modes.frequencies * np.diag(m_modal))
    return BeamModes(length, mu, bending_stiffness, coefficients, k_diag, m_diag,
                     modes.frequencies, damping)
