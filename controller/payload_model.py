"""The planar rigid payload of eq. (12): mass matrix, cross operator, regressor W, P(rho).

Planar reduction of the paper's six-dimensional forms: nu = (v_x, v_y, omega) in the payload
frame, a = (m, c_x, c_y, J_zz) (testbed.md), and

    M(a) = [[m, 0, -c_y], [0, m, c_x], [-c_y, c_x, J]],
    nu_r^(x) (p, h) = (omega_r * (-p_y, p_x), v_r,x p_y - v_r,y p_x),

so that nu^T nu^(x) = 0 and W(dnu, nu_r, nu) a = M dnu + nu_r^(x) M nu (eq. 16).
The ``*_into`` functions are the compiled implementation both control laws use; the others
return new arrays.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


def mass_matrix(a) -> np.ndarray:
    m, c_x, c_y, j = a
    return np.array([[m, 0.0, -c_y], [0.0, m, c_x], [-c_y, c_x, j]])


def cross(nu) -> np.ndarray:
    """The planar cross operator nu^(x) (3 x 3) acting on a momentum (p_x, p_y, h)."""
    v_x, v_y, omega = nu
    return np.array([[0.0, -omega, 0.0], [omega, 0.0, 0.0], [-v_y, v_x, 0.0]])


@njit(cache=True)
def regressor_into(nu_dot, nu_r, nu, w):
    """W(dnu, nu_r, nu) (3 x 4), linear in a = (m, c_x, c_y, J), into ``w``: eq. (16)."""
    a_x, a_y, alpha = nu_dot[0], nu_dot[1], nu_dot[2]
    vr_x, vr_y, omega_r = nu_r[0], nu_r[1], nu_r[2]
    v_x, v_y, omega = nu[0], nu[1], nu[2]
    w[0, 0], w[0, 1], w[0, 2], w[0, 3] = a_x - omega_r * v_y, -omega_r * omega, -alpha, 0.0
    w[1, 0], w[1, 1], w[1, 2], w[1, 3] = a_y + omega_r * v_x, alpha, -omega_r * omega, 0.0
    w[2, 0], w[2, 1], w[2, 2], w[2, 3] = vr_x * v_y - vr_y * v_x, a_y + vr_x * omega, -a_x + vr_y * omega, alpha


@njit(cache=True)
def body_rate_map_into(phi, phi_rate, p, p_dot):
    """P(rho) = diag(C(phi)^T, 1), world-frame pose rates to the body-frame velocity nu, and
    its time derivative dP/dt at (phi, dphi/dt), into ``p`` and ``p_dot``."""
    c = math.cos(phi)
    s = math.sin(phi)
    p[0, 0], p[0, 1], p[0, 2] = c, s, 0.0
    p[1, 0], p[1, 1], p[1, 2] = -s, c, 0.0
    p[2, 0], p[2, 1], p[2, 2] = 0.0, 0.0, 1.0
    p_dot[0, 0], p_dot[0, 1], p_dot[0, 2] = -phi_rate * s, phi_rate * c, 0.0
    p_dot[1, 0], p_dot[1, 1], p_dot[1, 2] = -phi_rate * c, -phi_rate * s, 0.0
    p_dot[2, 0], p_dot[2, 1], p_dot[2, 2] = 0.0, 0.0, 0.0


def regressor(nu_dot, nu_r, nu) -> np.ndarray:
    """W(dnu, nu_r, nu), 3 x 4: eq. (16)."""
    w = np.empty((3, 4))
    regressor_into(*(np.asarray(v, dtype=float) for v in (nu_dot, nu_r, nu)), w)
    return w


def body_rate_map(phi: float) -> np.ndarray:
    """P(rho) = diag(C(phi)^T, 1)."""
    return body_rate_maps(phi, 0.0)[0]


def body_rate_map_derivative(phi: float, phi_rate: float) -> np.ndarray:
    """dP/dt at (phi, dphi/dt)."""
    return body_rate_maps(phi, phi_rate)[1]


def body_rate_maps(phi: float, phi_rate: float) -> tuple[np.ndarray, np.ndarray]:
    """P(rho) and dP/dt."""
    p, p_dot = np.empty((3, 3)), np.empty((3, 3))
    body_rate_map_into(float(phi), float(phi_rate), p, p_dot)
    return p, p_dot
