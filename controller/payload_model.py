"""The planar rigid payload of eq. (12): mass matrix, cross operator, regressor W, P(rho).

Planar reduction of the paper's six-dimensional forms: nu = (v_x, v_y, omega) in the payload
frame, a = (m, c_x, c_y, J_zz) (testbed.md), and

    M(a) = [[m, 0, -c_y], [0, m, c_x], [-c_y, c_x, J]],
    nu_r^(x) (p, h) = (omega_r * (-p_y, p_x), v_r,x p_y - v_r,y p_x),

so that nu^T nu^(x) = 0 and W(dnu, nu_r, nu) a = M dnu + nu_r^(x) M nu (eq. 16).
"""

from __future__ import annotations

import math

import numpy as np


def mass_matrix(a) -> np.ndarray:
    m, c_x, c_y, j = a
    return np.array([[m, 0.0, -c_y], [0.0, m, c_x], [-c_y, c_x, j]])


def cross(nu) -> np.ndarray:
    """The planar cross operator nu^(x) (3 x 3) acting on a momentum (p_x, p_y, h)."""
    v_x, v_y, omega = nu
    return np.array([[0.0, -omega, 0.0], [omega, 0.0, 0.0], [-v_y, v_x, 0.0]])


def regressor(nu_dot, nu_r, nu) -> np.ndarray:
    """W(dnu, nu_r, nu), 3 x 4, linear in a = (m, c_x, c_y, J): eq. (16)."""
    return np.array(regressor_entries(nu_dot, nu_r, nu)).reshape(3, 4)


def regressor_entries(nu_dot, nu_r, nu) -> tuple[float, ...]:
    """W(dnu, nu_r, nu) as plain floats, row by row."""
    a_x, a_y, alpha = nu_dot
    vr_x, vr_y, omega_r = nu_r
    v_x, v_y, omega = nu
    return (a_x - omega_r * v_y, -omega_r * omega, -alpha, 0.0,
            a_y + omega_r * v_x, alpha, -omega_r * omega, 0.0,
            vr_x * v_y - vr_y * v_x, a_y + vr_x * omega, -a_x + vr_y * omega, alpha)


def body_rate_map(phi: float) -> np.ndarray:
    """P(rho) = diag(C(phi)^T, 1): world-frame pose rates to the body-frame velocity nu."""
    return np.array(body_rate_map_entries(phi)).reshape(3, 3)


def body_rate_map_entries(phi: float) -> tuple[float, ...]:
    """P(rho) as plain floats, row by row."""
    c, s = math.cos(phi), math.sin(phi)
    return (c, s, 0.0, -s, c, 0.0, 0.0, 0.0, 1.0)


def body_rate_map_derivative(phi: float, phi_rate: float) -> np.ndarray:
    """dP/dt at (phi, dphi/dt)."""
    return np.array(body_rate_map_derivative_entries(phi, phi_rate)).reshape(3, 3)


def body_rate_map_derivative_entries(phi: float, phi_rate: float) -> tuple[float, ...]:
    """dP/dt as plain floats, row by row (phi_rate times every entry, the zeros too: their
    sign follows phi_rate's, as in numpy's product of phi_rate and the matrix)."""
    c, s = math.cos(phi), math.sin(phi)
    zero = phi_rate * 0.0
    return (phi_rate * -s, phi_rate * c, zero, phi_rate * -c, phi_rate * -s, zero, zero, zero, zero)
