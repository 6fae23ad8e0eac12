"""Independent reference model: the testbed's closed chain with all beams rigid.

Written from ``/work/shared/testbed.md`` alone (no production code read), to check the
production plant in tests. numpy / scipy only, deterministic.

Model
-----
* Five rigid bodies: B1, B2 (arm 1), the payload B3, B5, B4 (arm 2). A flexible body
  (B1, B2, B4, B5) is its rotor, beam and stator welded end to end along the body axis; the
  beam is a homogeneous rigid rod with its Table 1 mass (c = m l / 2, J = m l^2 / 3). The
  CORRECTED Table 1 rows are used (B4 beam m 0.16 kg / J 5.69 g m^2, B5 beam m 0.19 kg /
  J 9.69 g m^2). All Table 1 moments are about the sub-body's CHAIN-inboard end (B1 at j1,
  B2 at j2, B4 at j4, B5 at j5); this module turns them into centroid distances measured
  from each body's base-side joint (B4 from j5, B5 from j6: d = L - c/m) and centroidal
  inertias J - c^2/m.
* Lumped rotor inertias (Table 2) with kinetic energy 1/2 I_r,n (dtheta_n)^2 on the relative
  joint rate.
* Coordinates: the six joint angles theta_1..theta_6 of testbed.md "Signals" (each arm from
  its own base outwards, counter-clockwise positive, shoulders from the world x axis, j3/j4
  relative to the payload axis as seen from that arm). The open tree used for Lagrange's
  equations is: arm 1 carries the payload (theta_1..theta_3); arm 2 (theta_6, theta_5) ends
  in a massless "payload frame" reached through theta_4 whose only inertia is the j4 rotor.
  Three loop-closure constraints c(theta) = rho_arm1(theta) - rho_arm2(theta) = 0 close the
  loop; tau_n is the generalized force on theta_n.
* Equations of motion (Lagrange multipliers)::

      M(theta) theta_dd + h(theta, theta_dot) = tau + A^T lambda
      A theta_dd = -(dA/dt) theta_dot                      (constraint acceleration)

  M = sum_b (m_b Jp_b^T Jp_b + I_b Jw_b^T Jw_b) + diag(I_r), with the centroid-point and
  body-angle Jacobians Jp_b, Jw_b from 4th-order central differences of the forward
  kinematics. h_i = sum_jk (dM_ij/dtheta_k - 1/2 dM_jk/dtheta_i) theta_dot_j theta_dot_k
  (Christoffel symbols) with dM/dtheta from 4th-order central differences of M.
  A = dc/dtheta by 4th-order central differences; (dA/dt) theta_dot is the second directional
  derivative of c along theta_dot (5-point stencil).
* simulate(): scipy ``solve_ivp`` (DOP853, rtol 1e-10, atol 1e-12) on the 12-state ODE with
  Baumgarte stabilisation of the constraint, c_dd + 2 alpha c_d + alpha^2 c = 0
  (alpha = ``baumgarte_alpha``, 10 1/s by default). acceleration() itself is the exact
  constraint acceleration (no Baumgarte terms).
* Accuracy: the finite differences leave a relative error of about 1e-9 in h and of
  about 1e-12 in M and A (checked in the self-test against a second route for h and
  against Lagrange's equations in the payload coordinates); tighter integrator tolerances
  than rtol 1e-10 do not pay off (the right-hand side is only that smooth).

Units SI, angles rad. No gravity (horizontal plane).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.integrate import solve_ivp

__all__ = ["ROTOR_INERTIA", "TABLE1_CORRECTED", "RigidClosedChain", "SubBody", "assemble_body"]

ArrayLike = Sequence[float]

# --------------------------------------------------------------------------------------
# Data (testbed.md "Mass data"; SI units: m, kg, kg m, kg m^2)
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SubBody:
    """One Table 1 row: length l, mass m, first moment c and second moment J about the
    sub-body's chain-inboard end, along / normal to the body axis."""

    l: float
    m: float
    c: float
    J: float


def _beam(l: float, m: float) -> SubBody:
    """Homogeneous rigid rod of length l and mass m (moments about one end)."""
    return SubBody(l, m, m * l / 2.0, m * l * l / 3.0)


#: Corrected Table 1, sub-bodies listed from each body's CHAIN-inboard end
#: (rotor, beam, stator). Beams rebuilt as homogeneous rods with the row's mass.
TABLE1_CORRECTED = {
    "B1": (SubBody(0.037, 2.66, 1.84e-3, 0.23e-3), _beam(0.406, 0.20),
           SubBody(0.062, 1.92, 112.0e-3, 8.43e-3)),
    "B2": (SubBody(0.082, 1.80, 15.8e-3, 2.19e-3), _beam(0.360, 0.18),
           SubBody(0.067, 0.93, 54.6e-3, 4.15e-3)),
    "B4": (SubBody(0.067, 0.93, 7.99e-3, 1.02e-3), _beam(0.327, 0.16),
           SubBody(0.112, 2.10, 206.0e-3, 24.3e-3)),
    "B5": (SubBody(0.077, 2.23, 10.2e-3, 3.26e-3), _beam(0.390, 0.19),
           SubBody(0.037, 2.53, 92.5e-3, 131.0e-3)),
}

#: Payload B3 about joint 3, along the axis j3 -> j4.
PAYLOAD = SubBody(0.598, 15.7, 4.670, 1.950)

#: Table 2 rotor inertias (kg m^2), index n-1 for joint n.
ROTOR_INERTIA = np.array([0.128, 0.150, 0.0161, 0.0161, 0.307, 0.128])

#: Shoulder positions (world): joint 1 and joint 6.
J1_POS = np.array([0.0, 0.0])
J6_POS = np.array([-0.600, 0.0])


def assemble_body(parts: Sequence[SubBody]) -> tuple[float, float, float, float]:
    """Weld sub-bodies laid end to end (first one at the inboard end).

    Returns (L, m, c, J): total length and the moments about the inboard end of the first
    part (parallel-axis shift J_i + 2 c_i s + m_i s^2 for a part starting at s).
    Rejects physically impossible rows (J < c^2/m or c/m outside [0, l]).
    """
    L = m = c = J = 0.0
    for k, p in enumerate(parts):
        if p.m <= 0.0 or p.l <= 0.0:
            raise ValueError(f"sub-body {k}: need m > 0 and l > 0, got m={p.m}, l={p.l}")
        if not (0.0 <= p.c / p.m <= p.l):
            raise ValueError(f"sub-body {k}: c/m = {p.c / p.m:.6g} m outside [0, l={p.l}]")
        if p.J < p.c * p.c / p.m * (1.0 - 1e-12):
            raise ValueError(f"sub-body {k}: J = {p.J:.6g} < c^2/m = {p.c**2 / p.m:.6g}")
        s = L
        m += p.m
        c += p.c + p.m * s
        J += p.J + 2.0 * p.c * s + p.m * s * s
        L += p.l
    return L, m, c, J


def _wrap(a):
    """Wrap angle(s) to (-pi, pi]."""
    return np.pi - np.mod(np.pi - np.asarray(a, dtype=float), 2.0 * np.pi)


def _e(a):
    """Unit vectors (cos a, sin a) stacked on a new last axis."""
    return np.stack([np.cos(a), np.sin(a)], axis=-1)


# 4th-order central-difference stencils
_D1_OFF = np.array([-2.0, -1.0, 1.0, 2.0])
_D1_W = np.array([1.0, -8.0, 8.0, -1.0]) / 12.0          # f' ~ sum w f(x + o h) / h
_D2_OFF = np.array([-2.0, -1.0, 0.0, 1.0, 2.0])
_D2_W = np.array([-1.0, 16.0, -30.0, 16.0, -1.0]) / 12.0  # f'' ~ sum w f(x + o h) / h^2


class RigidClosedChain:
    """Rigid closed-chain reference model (see the module docstring).

    Parameters
    ----------
    payload_mass_scale:
        Multiplies the payload's m, c and J (a uniformly denser/lighter payload; its mass
        centre stays where it is).
    baumgarte_alpha:
        Baumgarte constant (1/s) used by :meth:`simulate` only.
    """

    #: finite-difference steps (rad): Jacobians, derivative of M, second directional ones
    H_JAC = 1e-3
    H_DM = 1e-3
    H_DD = 2e-3

    def __init__(self, payload_mass_scale: float = 1.0, baumgarte_alpha: float = 10.0):
        s = float(payload_mass_scale)
        if not np.isfinite(s) or s <= 0.0:
            raise ValueError(f"payload_mass_scale must be finite and > 0, got {payload_mass_scale!r}")
        self.payload_mass_scale = s
        self.baumgarte_alpha = float(baumgarte_alpha)

        self.L1, m1, c1, J1 = assemble_body(TABLE1_CORRECTED["B1"])  # inboard j1
        self.L2, m2, c2, J2 = assemble_body(TABLE1_CORRECTED["B2"])  # inboard j2
        self.L4, m4, c4, J4 = assemble_body(TABLE1_CORRECTED["B4"])  # inboard j4 (payload side)
        self.L5, m5, c5, J5 = assemble_body(TABLE1_CORRECTED["B5"])  # inboard j5 (elbow)
        pay = SubBody(PAYLOAD.l, s * PAYLOAD.m, s * PAYLOAD.c, s * PAYLOAD.J)
        self.Lp, mp, cp, Jp = assemble_body([pay])                    # about j3, along j3->j4

        # Body order used internally: B1, B2, B3 (payload), B5, B4.
        self.body_names = ("B1", "B2", "B3", "B5", "B4")
        self.mass = np.array([m1, m2, mp, m5, m4])
        # Centroid distance from the BASE-SIDE joint along the base-outward axis
        # (B1 from j1, B2 from j2, B3 from j3 towards j4, B5 from j6, B4 from j5).
        self.d_cm = np.array([c1 / m1, c2 / m2, cp / mp,
                              self.L5 - c5 / m5, self.L4 - c4 / m4])
        # Centroidal moments of inertia.
        self.I_cm = np.array([J1 - c1**2 / m1, J2 - c2**2 / m2, Jp - cp**2 / mp,
                              J5 - c5**2 / m5, J4 - c4**2 / m4])
        self.rotor_inertia = ROTOR_INERTIA.copy()
        # weights of the 15 "body coordinates" (x, y of 5 centroids, then 5 angles)
        self._w = np.concatenate([np.repeat(self.mass, 2), self.I_cm])

    # ----------------------------------------------------------------------------------
    # Kinematics (vectorised over leading axes of theta)
    # ----------------------------------------------------------------------------------
    def _arm1(self, th):
        """Arm 1 joints and absolute axis angles: (j2, j3, j4, a1, a2, b)."""
        a1 = th[..., 0]
        a2 = a1 + th[..., 1]
        b = a2 + th[..., 2]                # direction j3 -> j4 of the payload
        j2 = J1_POS + self.L1 * _e(a1)
        j3 = j2 + self.L2 * _e(a2)
        j4 = j3 + self.Lp * _e(b)
        return j2, j3, j4, a1, a2, b

    def _arm2(self, th):
        """Arm 2 joints and absolute axis angles: (j5, j4, j3, g5, g4, p)."""
        g5 = th[..., 5]
        g4 = g5 + th[..., 4]
        p = g4 + th[..., 3]                # direction j4 -> j3 = payload phi
        j5 = J6_POS + self.L5 * _e(g5)
        j4 = j5 + self.L4 * _e(g4)
        j3 = j4 + self.Lp * _e(p)
        return j5, j4, j3, g5, g4, p

    def _body_coords(self, th):
        """15 body coordinates: centroid x, y of B1, B2, B3, B5, B4, then their angles."""
        j2, j3, _, a1, a2, b = self._arm1(th)
        j5, _, _, g5, g4, _ = self._arm2(th)
        d = self.d_cm
        pts = [J1_POS + d[0] * _e(a1), j2 + d[1] * _e(a2), j3 + d[2] * _e(b),
               J6_POS + d[3] * _e(g5), j5 + d[4] * _e(g4)]
        xy = np.concatenate(pts, axis=-1)
        ang = np.stack([a1, a2, b, g5, g4], axis=-1)
        return np.concatenate([xy, ang], axis=-1)

    def _rho1_raw(self, th):
        """Arm 1 payload pose with phi NOT wrapped (smooth for differentiation)."""
        _, j3, j4, _, _, b = self._arm1(th)
        return np.concatenate([0.5 * (j3 + j4), (b - np.pi)[..., None]], axis=-1)

    def _rho2_raw(self, th):
        _, j4, j3, _, _, p = self._arm2(th)
        return np.concatenate([0.5 * (j3 + j4), p[..., None]], axis=-1)

    def _constraint_raw(self, th):
        r = self._rho1_raw(th) - self._rho2_raw(th)
        r[..., 2] -= 2.0 * np.pi * np.round(r[..., 2] / (2.0 * np.pi))
        return r

    # ----------------------------------------------------------------------------------
    # Numerical differentiation helpers
    # ----------------------------------------------------------------------------------
    @staticmethod
    def _jacobian(f, th, h):
        """d f / d theta (4th-order central differences); th shape (..., 6).
        Returns (..., n_out, 6)."""
        th = np.asarray(th, dtype=float)
        eye = np.eye(6)
        # points: (..., 4 stencil, 6 coords, 6)
        pts = th[..., None, None, :] + h * _D1_OFF[:, None, None] * eye[None, :, :]
        vals = f(pts)                                   # (..., 4, 6, n_out)
        jac = np.einsum("s,...skn->...nk", _D1_W, vals) / h
        return jac

    @staticmethod
    def _second_directional(f, th, v, h):
        """d^2/ds^2 f(th + s v) at s = 0 (5-point stencil; scaled so the step is h rad)."""
        th = np.asarray(th, dtype=float)
        v = np.asarray(v, dtype=float)
        nv = float(np.linalg.norm(v))
        n_out = np.shape(f(th))[-1]
        if nv == 0.0:
            return np.zeros(n_out)
        u = v / nv
        pts = th[None, :] + h * _D2_OFF[:, None] * u[None, :]
        return (_D2_W @ f(pts)) / h**2 * nv**2

    # ----------------------------------------------------------------------------------
    # Public API
    # ----------------------------------------------------------------------------------
    def joint_angles(self, rho: ArrayLike) -> np.ndarray:
        """Inverse kinematics: theta_1..theta_6 (wrapped to (-pi, pi]) for payload pose rho,
        elbows outwards (arm 1's elbow right of its shoulder-wrist line, arm 2's left)."""
        x, y, phi = (float(v) for v in rho)
        ep = np.array([np.cos(phi), np.sin(phi)])
        mid = np.array([x, y])
        j3 = mid + 0.5 * self.Lp * ep
        j4 = mid - 0.5 * self.Lp * ep

        def two_link(base, wrist, l_up, l_fore, sign, name):
            dv = wrist - base
            d = float(np.hypot(*dv))
            cos_a = (l_up**2 + d**2 - l_fore**2) / (2.0 * l_up * d) if d > 0 else 2.0
            if not -1.0 <= cos_a <= 1.0:
                raise ValueError(f"{name}: wrist at distance {d:.6g} m from its shoulder is "
                                 f"out of reach [{abs(l_up - l_fore):.4g}, {l_up + l_fore:.4g}] m")
            up = np.arctan2(dv[1], dv[0]) + sign * np.arccos(cos_a)
            elbow = base + l_up * np.array([np.cos(up), np.sin(up)])
            fore = np.arctan2(wrist[1] - elbow[1], wrist[0] - elbow[0])
            return up, fore

        a1, a2 = two_link(J1_POS, j3, self.L1, self.L2, -1.0, "arm 1")   # elbow right
        g5, g4 = two_link(J6_POS, j4, self.L5, self.L4, +1.0, "arm 2")   # elbow left
        b = phi + np.pi                                                   # j3 -> j4
        th = np.array([a1, a2 - a1, b - a2, phi - g4, g4 - g5, g5])
        return _wrap(th)

    def payload_pose(self, theta: ArrayLike) -> np.ndarray:
        """rho = (x, y, phi) from arm 1's forward kinematics (phi wrapped to (-pi, pi])."""
        r = self._rho1_raw(np.asarray(theta, dtype=float))
        r[..., 2] = _wrap(r[..., 2])
        return r

    def constraint(self, theta: ArrayLike) -> np.ndarray:
        """Loop-closure residuals: arm 1's payload pose minus arm 2's (phi difference wrapped)."""
        return self._constraint_raw(np.asarray(theta, dtype=float))

    def mass_matrix(self, theta: ArrayLike) -> np.ndarray:
        """M(theta) (6x6) of the open tree; vectorised over leading axes of theta."""
        Jb = self._jacobian(self._body_coords, theta, self.H_JAC)     # (..., 15, 6)
        M = np.einsum("...ni,n,...nj->...ij", Jb, self._w, Jb)
        return M + np.diag(self.rotor_inertia)

    def velocity_terms(self, theta: ArrayLike, theta_dot: ArrayLike) -> np.ndarray:
        """h(theta, theta_dot) from Christoffel symbols of numerically differentiated M."""
        th = np.asarray(theta, dtype=float)
        qd = np.asarray(theta_dot, dtype=float)
        eye = np.eye(6)
        pts = th[None, None, :] + self.H_DM * _D1_OFF[:, None, None] * eye[None, :, :]
        Ms = self.mass_matrix(pts)                                    # (4, 6k, 6, 6)
        dM = np.einsum("s,skij->kij", _D1_W, Ms) / self.H_DM          # dM[k] = dM/dtheta_k
        t1 = np.einsum("kij,j,k->i", dM, qd, qd)
        t2 = np.einsum("ijk,j,k->i", dM, qd, qd)
        return t1 - 0.5 * t2

    def constraint_jacobian(self, theta: ArrayLike) -> np.ndarray:
        """A = dc/dtheta (3x6)."""
        return self._jacobian(self._constraint_raw, theta, self.H_JAC)

    def constraint_bias(self, theta: ArrayLike, theta_dot: ArrayLike) -> np.ndarray:
        """(dA/dt) theta_dot = theta_dot^T (d^2 c/dtheta^2) theta_dot."""
        return self._second_directional(self._constraint_raw, theta, theta_dot, self.H_DD)

    def kinetic_energy(self, theta: ArrayLike, theta_dot: ArrayLike) -> float:
        """T = 1/2 theta_dot^T M(theta) theta_dot (bodies plus rotor inertias)."""
        qd = np.asarray(theta_dot, dtype=float)
        return float(0.5 * qd @ self.mass_matrix(theta) @ qd)

    def _solve(self, theta, theta_dot, tau, extra_rhs=None):
        th = np.asarray(theta, dtype=float)
        qd = np.asarray(theta_dot, dtype=float)
        tau = np.asarray(tau, dtype=float).reshape(6)
        M = self.mass_matrix(th)
        h = self.velocity_terms(th, qd)
        A = self.constraint_jacobian(th)
        rhs_c = -self.constraint_bias(th, qd)
        if extra_rhs is not None:
            rhs_c = rhs_c + extra_rhs(A)
        K = np.zeros((9, 9))
        K[:6, :6] = M
        K[:6, 6:] = -A.T
        K[6:, :6] = A
        sol = np.linalg.solve(K, np.concatenate([tau - h, rhs_c]))
        return sol[:6], sol[6:]

    def acceleration(self, theta: ArrayLike, theta_dot: ArrayLike, tau: ArrayLike) -> np.ndarray:
        """theta_dd from M theta_dd + h = tau + A^T lambda, A theta_dd = -(dA/dt) theta_dot."""
        return self._solve(theta, theta_dot, tau)[0]

    def multipliers(self, theta: ArrayLike, theta_dot: ArrayLike, tau: ArrayLike) -> np.ndarray:
        """lambda (3): generalized constraint forces are A^T lambda."""
        return self._solve(theta, theta_dot, tau)[1]

    def payload_velocity(self, theta: ArrayLike, theta_dot: ArrayLike) -> np.ndarray:
        """d rho / dt from arm 1's kinematics."""
        return self._jacobian(self._rho1_raw, theta, self.H_JAC) @ np.asarray(theta_dot, float)

    def payload_acceleration(self, theta: ArrayLike, theta_dot: ArrayLike,
                             tau: ArrayLike) -> np.ndarray:
        """(x'', y'', phi'') = J_rho theta_dd + theta_dot^T (d^2 rho/dtheta^2) theta_dot."""
        qdd = self.acceleration(theta, theta_dot, tau)
        Jr = self._jacobian(self._rho1_raw, theta, self.H_JAC)
        return Jr @ qdd + self._second_directional(self._rho1_raw, theta, theta_dot, self.H_DD)

    def consistent_velocity(self, theta: ArrayLike, rho_dot: ArrayLike) -> np.ndarray:
        """Joint rates with A theta_dot = 0 that give the payload rate rho_dot."""
        th = np.asarray(theta, dtype=float)
        G = np.vstack([self.constraint_jacobian(th),
                       self._jacobian(self._rho1_raw, th, self.H_JAC)])
        return np.linalg.solve(G, np.concatenate([np.zeros(3), np.asarray(rho_dot, float)]))

    def simulate(self, theta0: ArrayLike, theta_dot0: ArrayLike,
                 tau_function: Callable[[float, np.ndarray, np.ndarray], ArrayLike] | None,
                 t_end: float, t_eval: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """Integrate the constrained ODE from t = 0 to t_end.

        tau_function(t, theta, theta_dot) -> tau (6); None means zero torque.
        Integrator: solve_ivp DOP853, rtol 1e-10, atol 1e-12, with Baumgarte stabilisation
        A theta_dd = -(dA/dt) theta_dot - 2 alpha A theta_dot - alpha^2 c(theta).
        Returns theta(t_eval) (n, 6) and theta_dot(t_eval) (n, 6).
        """
        alpha = self.baumgarte_alpha
        zero = np.zeros(6)

        def rhs(t, y):
            th, qd = y[:6], y[6:]
            tau = zero if tau_function is None else np.asarray(tau_function(t, th, qd), float)
            qdd, _ = self._solve(
                th, qd, tau,
                extra_rhs=lambda A: -2.0 * alpha * (A @ qd) - alpha**2 * self._constraint_raw(th))
            return np.concatenate([qd, qdd])

        y0 = np.concatenate([np.asarray(theta0, float), np.asarray(theta_dot0, float)])
        t_eval = np.asarray(t_eval, dtype=float)
        sol = solve_ivp(rhs, (0.0, float(t_end)), y0, method="DOP853", t_eval=t_eval,
                        rtol=1e-10, atol=1e-12)
        if not sol.success:
            raise RuntimeError(f"solve_ivp failed: {sol.message}")
        return sol.y[:6].T.copy(), sol.y[6:].T.copy()


# --------------------------------------------------------------------------------------
# Self-checks
# --------------------------------------------------------------------------------------
def _reduced_payload_acceleration(model: RigidClosedChain, rho, rho_dot, tau) -> np.ndarray:
    """Independent path: Lagrange's equations in the 3 payload coordinates rho.

    theta(rho) by inverse kinematics, G = dtheta/drho numerically, M_rho = G^T M G,
    Christoffel symbols from numerically differentiated M_rho, Q_rho = G^T tau.
    """
    h = 1e-3

    def G_of(r):
        eye = np.eye(3)
        G = np.zeros((6, 3))
        for k in range(3):
            for o, w in zip(_D1_OFF, _D1_W):
                G[:, k] += w * model.joint_angles(r + o * h * eye[k])
        return G / h

    def M_rho(r):
        G = G_of(r)
        return G.T @ model.mass_matrix(model.joint_angles(r)) @ G, G

    rho = np.asarray(rho, float)
    rd = np.asarray(rho_dot, float)
    Mr, G = M_rho(rho)
    dM = np.zeros((3, 3, 3))
    for k in range(3):
        for o, w in zip(_D1_OFF, _D1_W):
            dM[k] += w * M_rho(rho + o * h * np.eye(3)[k])[0]
    dM /= h
    hr = np.einsum("kij,j,k->i", dM, rd, rd) - 0.5 * np.einsum("ijk,j,k->i", dM, rd, rd)
    return np.linalg.solve(Mr, G.T @ np.asarray(tau, float) - hr)


def _main() -> None:
    import time

    from scipy.integrate import simpson

    np.set_printoptions(precision=6, suppress=False, linewidth=110)
    model = RigidClosedChain()
    ok_all = True

    def check(name, value, tol):
        nonlocal ok_all
        ok = bool(abs(value) <= tol)
        ok_all &= ok
        print(f"  [{'ok' if ok else 'FAIL'}] {name}: {value:.3e} (tol {tol:.1e})")

    print("Body data (base-outward): name, mass kg, centroid from base-side joint m, I_cm kg m^2")
    for n, m, d, i in zip(model.body_names, model.mass, model.d_cm, model.I_cm):
        print(f"  {n}: m={m:.4f}  d={d:.6f}  I_cm={i:.6e}")
    print(f"  lengths B1 {model.L1:.3f} B2 {model.L2:.3f} B5 {model.L5:.3f} B4 {model.L4:.3f} "
          f"payload {model.Lp:.3f}")
    # payload in its midpoint frame: c_x = m (d - l/2), J about midpoint
    off = model.d_cm[2] - model.Lp / 2
    Jmid = model.I_cm[2] + model.mass[2] * off**2
    print(f"  payload centroid {-off * 1e3:.3f} mm from midpoint towards j3; "
          f"J about midpoint {Jmid:.5f} kg m^2; c_x = {-model.mass[2] * off:.5f} kg m")
    check("payload J_zz about midpoint - 0.5609", Jmid - 0.5609, 5e-5)
    check("payload c_x - 0.0243", -model.mass[2] * off - 0.0243, 5e-5)

    print("\nInverse kinematics at rho0 = (-0.3, 0.9, 0)")
    rho0 = np.array([-0.3, 0.9, 0.0])
    th0 = model.joint_angles(rho0)
    expected = np.array([62.516, 54.860, 62.623, -63.005, -53.979, 116.984])
    print("  theta (deg):", np.degrees(th0))
    check("max |theta - expected| (deg)", np.max(np.abs(np.degrees(th0) - expected)), 2e-3)
    check("|payload_pose(theta0) - rho0|", np.max(np.abs(model.payload_pose(th0) - rho0)), 1e-13)
    check("|constraint(theta0)|", np.max(np.abs(model.constraint(th0))), 1e-13)
    print(f"  elbows: arm 1 {model._arm1(th0)[0]}, arm 2 {model._arm2(th0)[0]}")

    print("\nMass matrix, velocity terms, constraint derivatives at a generic state")
    rng = np.random.default_rng(12345)
    th = model.joint_angles([-0.25, 0.80, 0.15])
    qd = model.consistent_velocity(th, [0.20, -0.15, 0.6])
    tau = rng.uniform(-3.0, 3.0, 6)
    M = model.mass_matrix(th)
    check("M asymmetry", np.max(np.abs(M - M.T)), 1e-12)
    print(f"  M eigenvalues: {np.linalg.eigvalsh(M)}")
    # h via J^T * (centripetal acceleration of each body coordinate), a second route
    Jb = model._jacobian(model._body_coords, th, model.H_JAC)
    a0 = model._second_directional(model._body_coords, th, qd, model.H_DD)
    h_alt = Jb.T @ (model._w * a0)
    h = model.velocity_terms(th, qd)
    print(f"  h = {h}")
    check("|h(Christoffel) - h(J^T W Jdot qd)| / |h|", np.max(np.abs(h - h_alt)) / np.max(np.abs(h)), 1e-8)
    # kinetic energy from body velocities (directional derivative) vs 1/2 qd^T M qd
    eps = 1e-6
    vb = (model._body_coords(th + eps * qd) - model._body_coords(th - eps * qd)) / (2 * eps)
    T_alt = 0.5 * np.sum(model._w * vb**2) + 0.5 * np.sum(model.rotor_inertia * qd**2)
    check("|T(M) - T(body velocities)| / T", (model.kinetic_energy(th, qd) - T_alt) / T_alt, 1e-8)
    A = model.constraint_jacobian(th)
    check("|A qd| (consistent velocity)", np.max(np.abs(A @ qd)), 1e-12)
    qdd = model.acceleration(th, qd, tau)
    check("|A qdd + Adot qd|", np.max(np.abs(A @ qdd + model.constraint_bias(th, qd))), 1e-10)
    # second route for the whole constrained dynamics: Lagrange in rho coordinates
    rho = model.payload_pose(th)
    rdd = model.payload_acceleration(th, qd, tau)
    rdd_red = _reduced_payload_acceleration(model, rho, model.payload_velocity(th, qd), tau)
    print(f"  rho_dd = {rdd}\n  reduced-coordinate Lagrange rho_dd = {rdd_red}")
    check("|rho_dd - rho_dd(reduced)| / |rho_dd|", np.max(np.abs(rdd - rdd_red)) / np.max(np.abs(rdd)), 1e-7)

    n = 200
    t0 = time.perf_counter()
    for _ in range(n):
        model.acceleration(th, qd, tau)
    dt_acc = (time.perf_counter() - t0) / n
    print(f"  acceleration() runtime: {dt_acc * 1e3:.3f} ms per call (mean of {n})")

    print("\nEnergy conservation, zero torque, 2 s, from rho0 with a consistent velocity")
    qd0 = model.consistent_velocity(th0, [0.15, -0.10, 0.5])
    t_eval = np.linspace(0.0, 2.0, 2001)
    t0 = time.perf_counter()
    TH, QD = model.simulate(th0, qd0, None, 2.0, t_eval)
    wall = time.perf_counter() - t0
    T = np.array([model.kinetic_energy(a, b) for a, b in zip(TH, QD)])
    cres = np.max(np.abs(model.constraint(TH)))
    print(f"  T(0) = {T[0]:.9f} J, T(2 s) = {T[-1]:.9f} J, payload moved to "
          f"{model.payload_pose(TH[-1])}, wall {wall:.1f} s")
    check("max |T(t) - T(0)| / T(0)", np.max(np.abs(T - T[0])) / T[0], 1e-8)
    check("max |constraint| along the run", cres, 1e-9)

    print("\nWork-energy with torque tau(t) = a sin(w t + p), 2 s, from rest at rho0")
    amp = np.array([2.0, -1.5, 0.5, -0.5, 1.0, -2.0])
    w = np.array([3.0, 2.0, 5.0, 4.0, 2.5, 3.5])
    ph = np.array([0.3, 1.0, -0.5, 0.0, 2.0, -1.2])

    def tau_fn(t, theta, theta_dot):
        return amp * np.sin(w * t + ph)

    t0 = time.perf_counter()
    TH, QD = model.simulate(th0, np.zeros(6), tau_fn, 2.0, t_eval)
    wall = time.perf_counter() - t0
    T = np.array([model.kinetic_energy(a, b) for a, b in zip(TH, QD)])
    P = np.array([tau_fn(t, None, None) @ b for t, b in zip(t_eval, QD)])
    W = simpson(P, x=t_eval)
    print(f"  T(2 s) = {T[-1]:.9f} J, work = {W:.9f} J, payload at {model.payload_pose(TH[-1])}, "
          f"wall {wall:.1f} s")
    check("|T(2) - T(0) - W| / W", (T[-1] - T[0] - W) / W, 2e-8)
    check("max |constraint| along the run", np.max(np.abs(model.constraint(TH))), 1e-9)

    print("\nALL CHECKS PASSED" if ok_all else "\nSOME CHECKS FAILED")
    if not ok_all:
        raise SystemExit(1)


if __name__ == "__main__":
    _main()
