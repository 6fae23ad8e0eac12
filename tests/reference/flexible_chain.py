"""Independent reference model: the testbed's closed chain with FLEXIBLE beams.

Written from ``/work/shared/testbed.md`` and the modelling brief alone (no production code
read), to check the production plant in tests, in particular through one arm's FULL STRETCH
(elbow angle theta_2 or theta_5 = 0), where payload-pose coordinates are singular and this
formulation is not. numpy / scipy only, deterministic, no project imports (the self-test
alone imports ``tests.reference.rigid_chain`` to compare the rigid limit).

Model
-----
* Two planar arms in the horizontal plane (no gravity). Arm 1: shoulder j1 at (0, 0),
  B1 (upper arm), B2 (forearm), wrist j3. Arm 2: shoulder j6 at (-0.6, 0), B5 (upper arm),
  B4 (forearm), wrist j4. Payload B3 (m 15.7 kg, c 4.670 kg m, J 1.950 kg m^2 about j3 along
  j3 -> j4) between j3 and j4, 0.598 m apart.
* Each flexible body (B1, B2, B5, B4) is described BASE-OUTWARD (from the end nearer its
  arm's shoulder): a rigid base-side part, a homogeneous Euler-Bernoulli beam, a rigid
  far-side part. Arm 1: base-side = Table 1 rotor, far-side = stator, Table 1 data as given
  (already about the base-side end). Arm 2: Table 1 is about the CHAIN-inboard (payload-side)
  end, so B5 = stator (at j6), beam, rotor (at j5) and B4 = stator (at j5), beam, rotor (at
  j4), each rigid part's c, J moved to its other end: c' = m l - c, J' = J - 2 c l + m l^2
  (``base_outward_parts``). Corrected Table 1 beam rows (B4 0.16 kg, B5 0.19 kg); a beam
  uses only its row's l and m.
* Body frame: origin at the base-side joint, x along the undeformed body axis at absolute
  angle alpha. Base-side part rigid on x in [0, l_base], mass centre on the axis. Beam points
  at (l_base + s, w(s)), s in [0, L], w(s) = sum_j phi_j(s) q_j, clamped (w(0) = w'(0) = 0),
  mass per length mu = m_beam / L, no axial foreshortening, no rotary inertia of the
  cross-sections. Elastic energy 1/2 EI int_0^L w''^2 ds, EI = 39.3 N m^2.
* Far-side part: rigid, frame at the beam tip (l_base + L, w(L)), axis turned by the tip slope
  w'(L); its mass centre at c/m on that axis, its outboard joint at l_far on that axis. The
  next joint angle is measured from that turned axis: alpha_next = alpha + w'(L) + theta_next.
* Payload axis b = alpha_B2 + w2'(L) + theta_3 (direction j3 -> j4) from arm 1, and
  p = alpha_B4 + w4'(L) + theta_4 (direction j4 -> j3) from arm 2. rho = (x, y, phi): midpoint
  of j3 and j4, phi = direction j4 -> j3 = b - pi.
* Lumped rotor inertias (Table 2) on the relative joint rates, 1/2 I_r,n theta_n_dot^2.
  tau_n is the generalized force conjugate to theta_n (testbed.md "Signals").

Modal basis (the convention of every public ``q``)
--------------------------------------------------
Per beam, n = ``modes_per_beam`` RAW polynomials in xi = s / L, s from the beam's base-side
end (j1 side for B1, j2 side for B2, j6 side for B5, j5 side for B4):

    phi_1 = (3 xi^2 - xi^3) / 2,   phi_2 = xi^2,   phi_k = xi^(k+1)  (k = 3 .. n),

w(s) = sum_k phi_k(s / L) q_k, so q is in metres (phi_k(1) = 1 for every k). Tip values:
w(L) = sum_k q_k, w'(L) = (1.5 q_1 + 2 q_2 + 4 q_3 + 5 q_4 + ... + (k+1) q_k) / L.
w is the deflection towards the body frame's +y (the counter-clockwise side of the
base-outward axis), so w'' > 0 has testbed.md's strain-gauge sign. Helpers:
``deflection_basis(body, derivative)``, ``q_from_tip(body, w_L, w'_L)``,
``q_from_shape(body, w)``, ``beam_deflection``, ``strains``. Public q arrays are flat,
length 4 n, ordered B1, B2, B5, B4 (n values each); (4, n) arrays are accepted too.
Internally the model integrates eta with q = T eta per beam (L2-orthonormal eigen-shapes of
the bare clamped-free Ritz problem): raw monomials are badly conditioned for n >= 3. The
conversion is exact and invisible at the API (``mass_matrix`` etc. are in the public basis).

Formulation (no singularity at one arm's full stretch)
------------------------------------------------------
Generalized coordinates x = (theta_1 .. theta_6 (testbed order), q_B1, q_B2, q_B5, q_B4).
Open tree: arm 1 carries the payload; arm 2 ends in a massless payload frame reached through
theta_4 (only the j4 rotor inertia sits on theta_4). Three loop closures
c(x) = rho_arm1(x) - rho_arm2(x) = 0 (phi difference wrapped):

    M(x) x'' + h(x, x') + K x + D x' = Q(tau) + A^T lambda,    A x'' = -(dA/dt) x'.

A holds arm 1's full 3x3 payload Jacobian in the theta_1..3 columns and arm 2's in the
theta_4..6 columns, so [M, -A^T; A, 0] stays regular when either arm alone is stretched (only
a simultaneous stretch of both would be singular).

Every position in the model is a sum of terms R(beta) u with beta LINEAR in x (sums of joint
angles and tip slopes) and u affine in q. So the Jacobians dr/dx and the velocity-product
accelerations (dJ/dt) x' = sum [-beta'^2 R u + 2 beta' E R u'] are evaluated ANALYTICALLY
(exact to rounding), and all body angles are linear in x (no bias terms). Kinetic energy:
point masses at the rigid parts' mass centres with their centroidal inertias on the (linear)
part angles, and each beam's mass at G = n + 3 Gauss-Legendre points with weights mu L w_g
(exact: the beam's kinetic-energy integrand is a polynomial of degree
2 max(3, n + 1) <= 2 G - 1 in s).
M = sum m J^T J + sum I g g^T + diag(I_r), h = sum m J^T (dJ/dt) x'. Beam mass and stiffness
matrices by Gauss-Legendre (exact). The self-test checks J, h, (dA/dt) x', A against finite
differences and Christoffel symbols of a numerically differentiated M, and the kinetic energy
and joint positions against a separately written chain walk with 40-point beam quadrature.

Damping (optional, ``damping_ratio`` zeta, default 0): each beam's own clamped-free problem
(mass mu int phi phi^T, stiffness EI int phi'' phi''^T) is diagonalised; mode k (frequency
omega_k, modal mass m_k) gets the force -2 zeta omega_k m_k eta_k' in its modal coordinate.

simulate(): scipy ``solve_ivp`` (DOP853, rtol 1e-11, atol 1e-13, max_step 0.01 s by default)
on the state (x, x') with Baumgarte stabilisation c'' + 2 alpha c' + alpha^2 c = 0 (alpha =
``baumgarte_alpha``). acceleration() is the exact constraint acceleration (no Baumgarte).
Accuracy (self-test): accelerations to ~1e-12 relative, n = 0 equal to rigid_chain.py to its
finite-difference accuracy (~4e-10), energy drift ~1e-11 over 1 s, constraint drift ~1e-14.
The explicit integrator is limited by the highest beam mode (about 1.9e3 rad/s for n = 2,
2.4e4 rad/s for n = 4): about 3 s of wall time per simulated second for n = 2, 30 s for n = 4.

``stretch_torque_profile(arm)``: open-loop torques carrying arm 2's (arm = 1) or arm 1's
(arm = 0) elbow through full stretch and back (crossings at about 0.72 s and 1.08 s).

Units SI, angles rad. Self-test: ``python -m tests.reference.flexible_chain``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.integrate import solve_ivp

__all__ = [
    "EI",
    "FLEX_BODIES",
    "GAUGE_POSITIONS",
    "GAUGE_THICKNESS",
    "PAYLOAD",
    "ROTOR_INERTIA",
    "STRETCH_COEFFICIENTS",
    "STRETCH_DURATION",
    "STRETCH_HARMONICS",
    "TABLE1",
    "FlexibleClosedChain",
    "SubBody",
    "base_outward_parts",
    "stretch_torque_profile",
]

ArrayLike = Sequence[float]

# --------------------------------------------------------------------------------------
# Data (testbed.md; SI units: m, kg, kg m, kg m^2)
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SubBody:
    """One Table 1 row: length l, mass m, first moment c and second moment J about the
    sub-body's end named where it is used, along / normal to the body axis."""

    l: float
    m: float
    c: float
    J: float


#: Table 1 as printed, with the CORRECTED beam rows of B4 and B5 (testbed.md), each body's
#: sub-bodies (rotor, beam, stator) in chain order, c and J about their CHAIN-inboard ends.
TABLE1 = {
    "B1": (SubBody(0.037, 2.66, 1.84e-3, 0.23e-3), SubBody(0.406, 0.20, 40.4e-3, 10.9e-3),
           SubBody(0.062, 1.92, 112.0e-3, 8.43e-3)),
    "B2": (SubBody(0.082, 1.80, 15.8e-3, 2.19e-3), SubBody(0.360, 0.18, 32.3e-3, 7.76e-3),
           SubBody(0.067, 0.93, 54.6e-3, 4.15e-3)),
    "B4": (SubBody(0.067, 0.93, 7.99e-3, 1.02e-3), SubBody(0.327, 0.16, 26.1e-3, 5.69e-3),
           SubBody(0.112, 2.10, 206.0e-3, 24.3e-3)),
    "B5": (SubBody(0.077, 2.23, 10.2e-3, 3.26e-3), SubBody(0.390, 0.19, 37.3e-3, 9.69e-3),
           SubBody(0.037, 2.53, 92.5e-3, 131.0e-3)),
}
#: Payload B3 about joint 3, along the axis j3 -> j4.
PAYLOAD = SubBody(0.598, 15.7, 4.670, 1.950)
#: Table 2 rotor inertias (kg m^2), index n-1 for joint n.
ROTOR_INERTIA = np.array([0.128, 0.150, 0.0161, 0.0161, 0.307, 0.128])
#: Shoulder positions (world): joint 1 and joint 6.
J1_POS = np.array([0.0, 0.0])
J6_POS = np.array([-0.600, 0.0])
#: Bending stiffness of every beam (N m^2).
EI = 39.3
#: Flexible bodies in the order of every public q array.
FLEX_BODIES = ("B1", "B2", "B5", "B4")
#: Strain gauges (testbed.md assumptions): fractions of the beam length from its base-side end.
GAUGE_POSITIONS = (0.10, 0.50)
#: Beam thickness in the bending direction (m); surface strain = (h / 2) kappa.
GAUGE_THICKNESS = 6e-3


def _flip(p: SubBody) -> SubBody:
    """The same rigid sub-body with c, J taken about its OTHER end."""
    return SubBody(p.l, p.m, p.m * p.l - p.c, p.J - 2.0 * p.c * p.l + p.m * p.l * p.l)


def _check_rigid(name: str, p: SubBody) -> None:
    if p.m <= 0.0 or p.l <= 0.0:
        raise ValueError(f"{name}: need m > 0 and l > 0, got m={p.m}, l={p.l}")
    if not (0.0 <= p.c / p.m <= p.l):
        raise ValueError(f"{name}: c/m = {p.c / p.m:.6g} m outside [0, l={p.l}]")
    if p.J < p.c * p.c / p.m * (1.0 - 1e-12):
        raise ValueError(f"{name}: J = {p.J:.6g} < c^2/m = {p.c ** 2 / p.m:.6g}")


def base_outward_parts(body: str) -> tuple[SubBody, SubBody, SubBody]:
    """(base-side part, beam, far-side part) of a flexible body, walking its arm from the
    shoulder outwards; rigid parts' c, J about their BASE-SIDE ends (the beam row keeps only
    l and m: homogeneous)."""
    rotor, beam, stator = TABLE1[body]
    if body in ("B1", "B2"):
        base, far = rotor, stator
    elif body in ("B4", "B5"):
        base, far = _flip(stator), _flip(rotor)
    else:
        raise ValueError(f"unknown flexible body {body!r}")
    _check_rigid(f"{body} base-side part", base)
    _check_rigid(f"{body} far-side part", far)
    return base, beam, far


def _wrap(a):
    """Wrap angle(s) to (-pi, pi]."""
    return np.pi - np.mod(np.pi - np.asarray(a, dtype=float), 2.0 * np.pi)


def _basis_coefficients(n: int) -> np.ndarray:
    """(n, max(4, n + 2)) polynomial coefficients in xi (ascending powers) of the raw basis."""
    P = np.zeros((n, max(4, n + 2)))
    for k in range(n):
        if k == 0:
            P[0, 2], P[0, 3] = 1.5, -0.5
        elif k == 1:
            P[1, 2] = 1.0
        else:
            P[k, k + 2] = 1.0
    return P


def _poly_eval(P: np.ndarray, xi, derivative: int = 0) -> np.ndarray:
    """Values of the d-th xi-derivative of the polynomials (rows of P) at xi: (..., n)."""
    xi = np.asarray(xi, dtype=float)
    deg = P.shape[1] - 1
    out = np.zeros(xi.shape + (P.shape[0],))
    for p in range(derivative, deg + 1):
        fac = 1.0
        for r in range(derivative):
            fac *= p - r
        out = out + fac * xi[..., None] ** (p - derivative) * P[:, p]
    return out


# 4th-order central-difference stencils (self-test only)
_D1_OFF = np.array([-2.0, -1.0, 1.0, 2.0])
_D1_W = np.array([1.0, -8.0, 8.0, -1.0]) / 12.0
_D2_OFF = np.array([-2.0, -1.0, 0.0, 1.0, 2.0])
_D2_W = np.array([-1.0, 16.0, -30.0, 16.0, -1.0]) / 12.0


class FlexibleClosedChain:
    """Flexible closed-chain reference model (see the module docstring).

    Parameters
    ----------
    modes_per_beam:
        n >= 0 assumed modes per beam (0: rigid homogeneous rods, = rigid_chain.py's model).
    payload_mass_scale:
        Multiplies the payload's m, c and J (its mass centre stays where it is).
    damping_ratio:
        Modal damping ratio zeta of each beam's own clamped-free modes (0: undamped).
    baumgarte_alpha:
        Baumgarte constant (1/s) used by :meth:`simulate` only.
    """

    def __init__(self, modes_per_beam: int = 2, payload_mass_scale: float = 1.0,
                 damping_ratio: float = 0.0, baumgarte_alpha: float = 10.0):
        n = int(modes_per_beam)
        if n != modes_per_beam or n < 0:
            raise ValueError(f"modes_per_beam must be an integer >= 0, got {modes_per_beam!r}")
        s = float(payload_mass_scale)
        if not np.isfinite(s) or s <= 0.0:
            raise ValueError(f"payload_mass_scale must be finite and > 0, got {payload_mass_scale!r}")
        z = float(damping_ratio)
        if not np.isfinite(z) or z < 0.0:
            raise ValueError(f"damping_ratio must be finite and >= 0, got {damping_ratio!r}")
        self.n = n
        self.payload_mass_scale = s
        self.damping_ratio = z
        self.baumgarte_alpha = float(baumgarte_alpha)
        self.N = 6 + 4 * n                        # generalized coordinates
        self.EI = EI
        self.rotor_inertia = ROTOR_INERTIA.copy()
        self.payload = SubBody(PAYLOAD.l, s * PAYLOAD.m, s * PAYLOAD.c, s * PAYLOAD.J)
        _check_rigid("payload", self.payload)
        self.Lp = self.payload.l

        self._P = _basis_coefficients(n)
        self.parts = {b: base_outward_parts(b) for b in FLEX_BODIES}
        self.beam_length = {b: self.parts[b][1].l for b in FLEX_BODIES}
        self.beam_mu = {b: self.parts[b][1].m / self.parts[b][1].l for b in FLEX_BODIES}
        self.body_length = {b: sum(p.l for p in self.parts[b]) for b in FLEX_BODIES}
        self._qslice = {b: slice(6 + k * n, 6 + (k + 1) * n)
                        for k, b in enumerate(FLEX_BODIES)}

        self._build_beam_matrices()
        self._build_kinematics()

    # ----------------------------------------------------------------------------------
    # Construction
    # ----------------------------------------------------------------------------------
    def _build_beam_matrices(self):
        """Beam matrices, and the INTERNAL basis psi = phi T (L2(0, 1)-orthonormal eigenshapes
        of the bare clamped-free Ritz problem, the same T for every beam): the model integrates
        eta with q = T eta per beam (raw monomials are badly conditioned for n >= 3)."""
        n = self.n
        xg, wg = np.polynomial.legendre.leggauss(n + 3)
        xi, wxi = 0.5 * (xg + 1.0), 0.5 * wg
        self._gauss = (xi, wxi)
        ph = _poly_eval(self._P, xi)                     # (G, n) raw phi(xi)
        ph2 = _poly_eval(self._P, xi, 2)                 # d2/dxi2
        Gm = np.einsum("g,gi,gj->ij", wxi, ph, ph)       # int phi phi^T dxi
        Sm = np.einsum("g,gi,gj->ij", wxi, ph2, ph2)     # int phi'' phi''^T dxi
        if n:
            Lc = np.linalg.cholesky(Gm)
            Li = np.linalg.inv(Lc)
            lam, Y = np.linalg.eigh(Li @ Sm @ Li.T)
            T = Li.T @ Y                                 # T^T Gm T = I, T^T Sm T = diag(lam)
            T = T * np.sign(_poly_eval(self._P, 1.0) @ T)  # psi_k(1) > 0
        else:
            lam, T = np.zeros(0), np.zeros((0, 0))
        self._T = T
        self._Tinv = np.linalg.inv(T) if n else T
        self._Pi = T.T @ self._P                         # internal polynomial coefficients
        self._lam = lam
        N = self.N
        self._K = np.zeros((N, N))                       # internal coordinates (theta, eta)
        self._D = np.zeros((N, N))
        self.beam_mass_matrix = {}                       # public raw basis
        self.beam_stiffness_matrix = {}
        self.beam_frequencies = {}                       # bare clamped-free beam (rad/s)
        for b in FLEX_BODIES:
            L, mu = self.beam_length[b], self.beam_mu[b]
            self.beam_mass_matrix[b] = mu * L * Gm
            self.beam_stiffness_matrix[b] = EI / L**3 * Sm
            om = np.sqrt(np.maximum(lam, 0.0) * EI / (mu * L**4))
            self.beam_frequencies[b] = om
            sl = self._qslice[b]
            self._K[sl, sl] = np.diag(EI / L**3 * lam)
            # modal damping: modal mass mu L, force -2 zeta omega_k (mu L) eta_k'
            self._D[sl, sl] = np.diag(2.0 * self.damping_ratio * om * mu * L)

    def _q_to_eta(self, q):
        """Public raw q (..., 4 n) -> internal eta (..., 4 n)."""
        if self.n == 0:
            return q
        qa = np.asarray(q, float)
        return (qa.reshape(qa.shape[:-1] + (4, self.n)) @ self._Tinv.T).reshape(qa.shape)

    def _eta_to_q(self, eta):
        if self.n == 0:
            return eta
        ea = np.asarray(eta, float)
        return (ea.reshape(ea.shape[:-1] + (4, self.n)) @ self._T.T).reshape(ea.shape)

    def _build_kinematics(self):
        """Term/point structure: every point = const + sum of terms R(g.x) (u0 + (0, Uy.x))."""
        N = self.N
        P = self._Pi
        terms_g, terms_u0, terms_U = [], [], []

        def term(g, u0, Uy=None):
            terms_g.append(np.array(g, float))
            terms_u0.append(np.array(u0, float))
            terms_U.append(np.zeros(N) if Uy is None else np.array(Uy, float))
            return len(terms_g) - 1

        points = []          # (name, const(2), [term indices], mass)
        angles = []          # (g, inertia)

        def e(i):
            v = np.zeros(N)
            v[i] = 1.0
            return v

        def walk(body, const, base_terms, g_a):
            """Adds the body's mass points; returns (terms of its outboard joint, g_far)."""
            base, beam, far = self.parts[body]
            sl = self._qslice[body]
            L, mu = beam.l, beam.m / beam.l
            # base-side rigid part
            points.append((f"{body}:base", const, base_terms + [term(g_a, (base.c / base.m, 0.0))],
                           base.m))
            angles.append((g_a, base.J - base.c ** 2 / base.m))
            # beam (Gauss points)
            xi, wxi = self._gauss
            ph = _poly_eval(P, xi)
            for k in range(len(xi)):
                Uy = np.zeros(N)
                Uy[sl] = ph[k]
                points.append((f"{body}:beam{k}", const,
                               base_terms + [term(g_a, (base.l + L * xi[k], 0.0), Uy)],
                               mu * L * wxi[k]))
            # tip and far-side part
            Uy = np.zeros(N)
            Uy[sl] = _poly_eval(P, 1.0)
            tip = term(g_a, (base.l + L, 0.0), Uy)
            g_f = g_a.copy()
            g_f[sl] += _poly_eval(P, 1.0, 1) / L
            points.append((f"{body}:far", const, base_terms + [tip, term(g_f, (far.c / far.m, 0.0))],
                           far.m))
            angles.append((g_f, far.J - far.c ** 2 / far.m))
            return base_terms + [tip, term(g_f, (far.l, 0.0))], g_f

        pay = self.payload
        # arm 1: j1 -> B1 -> j2 -> B2 -> j3 -> payload
        j2_t, g = walk("B1", J1_POS, [], e(0))
        points.append(("j2", J1_POS, j2_t, 0.0))
        j3_t, g = walk("B2", J1_POS, j2_t, g + e(1))
        points.append(("j3", J1_POS, j3_t, 0.0))
        g_b = g + e(2)
        points.append(("B3", J1_POS, j3_t + [term(g_b, (pay.c / pay.m, 0.0))], pay.m))
        angles.append((g_b, pay.J - pay.c ** 2 / pay.m))
        points.append(("j4_arm1", J1_POS, j3_t + [term(g_b, (pay.l, 0.0))], 0.0))
        points.append(("mid1", J1_POS, j3_t + [term(g_b, (0.5 * pay.l, 0.0))], 0.0))
        # arm 2: j6 -> B5 -> j5 -> B4 -> j4 -> massless payload frame
        j5_t, g = walk("B5", J6_POS, [], e(5))
        points.append(("j5", J6_POS, j5_t, 0.0))
        j4_t, g = walk("B4", J6_POS, j5_t, g + e(4))
        points.append(("j4", J6_POS, j4_t, 0.0))
        g_p = g + e(3)
        points.append(("j3_arm2", J6_POS, j4_t + [term(g_p, (pay.l, 0.0))], 0.0))
        points.append(("mid2", J6_POS, j4_t + [term(g_p, (0.5 * pay.l, 0.0))], 0.0))

        self._tg = np.array(terms_g)            # (T, N)
        self._tu0 = np.array(terms_u0)          # (T, 2)
        self._tU = np.array(terms_U)            # (T, N)  (y component only)
        T = len(terms_g)
        C = np.zeros((len(points), T))
        for i, (_, _, idx, _) in enumerate(points):
            C[i, idx] = 1.0
        self._C = C
        self._pconst = np.array([p[1] for p in points], float)
        self._pmass = np.array([p[3] for p in points], float)
        self.point_names = tuple(p[0] for p in points)
        self._pidx = {p[0]: i for i, p in enumerate(points)}
        self._mass_pts = np.nonzero(self._pmass > 0.0)[0]
        self.g_payload1 = g_b                    # angle j3 -> j4 = g_b . x
        self.g_payload2 = g_p                    # angle j4 -> j3 = g_p . x
        # constant part of M: centroidal inertias on linear angles, rotor inertias
        Mc = np.zeros((N, N))
        for g_a, I in angles:
            Mc += I * np.outer(g_a, g_a)
        Mc[np.arange(6), np.arange(6)] += self.rotor_inertia
        self._M_const = Mc
        self._angles = angles
        self.total_mass = float(self._pmass.sum())

    # ----------------------------------------------------------------------------------
    # Coordinates helpers
    # ----------------------------------------------------------------------------------
    def _x(self, theta, q):
        """x = (theta, q) with q flattened; theta (..., 6), q (..., 4 n) or (..., 4, n)."""
        th = np.asarray(theta, dtype=float)
        if th.shape[-1:] != (6,):
            raise ValueError(f"theta must have 6 entries (testbed order), got shape {th.shape}")
        nq = 4 * self.n
        if q is None:
            qa = np.zeros(th.shape[:-1] + (nq,))
        else:
            qa = np.asarray(q, dtype=float)
            if qa.size == 0:
                qa = np.zeros(th.shape[:-1] + (nq,))
            if qa.ndim >= 2 and qa.shape[-2:] == (4, self.n) and qa.shape[-1] != nq:
                qa = qa.reshape(qa.shape[:-2] + (nq,))
            if qa.shape[-1:] != (nq,):
                raise ValueError(f"q must have 4 n = {nq} entries (B1, B2, B5, B4), "
                                 f"got shape {qa.shape}")
            qa = self._q_to_eta(qa)
        shape = np.broadcast_shapes(th.shape[:-1], qa.shape[:-1])
        return np.concatenate([np.broadcast_to(th, shape + (6,)),
                               np.broadcast_to(qa, shape + (nq,))], axis=-1)

    # ----------------------------------------------------------------------------------
    # Kinematics
    # ----------------------------------------------------------------------------------
    def _positions(self, x):
        """All point positions (..., P, 2); x (..., N)."""
        beta = x @ self._tg.T                                     # (..., T)
        ux = self._tu0[:, 0]
        uy = self._tu0[:, 1] + x @ self._tU.T
        c, s = np.cos(beta), np.sin(beta)
        tv = np.stack([c * ux - s * uy, s * ux + c * uy], axis=-1)  # (..., T, 2)
        return self._pconst + np.einsum("pt,...tk->...pk", self._C, tv)

    def _kinematics(self, x, xd):
        """(positions (P, 2), Jacobians (P, 2, N), bias accelerations (dJ/dt) x' (P, 2))."""
        tg, tU = self._tg, self._tU
        beta = tg @ x
        bd = tg @ xd
        ux = self._tu0[:, 0]
        uy = self._tu0[:, 1] + tU @ x
        udy = tU @ xd
        c, s = np.cos(beta), np.sin(beta)
        rx, ry = c * ux - s * uy, s * ux + c * uy                  # R u
        T = len(beta)
        tJ = np.empty((T, 2, self.N))
        tJ[:, 0, :] = -ry[:, None] * tg - s[:, None] * tU
        tJ[:, 1, :] = rx[:, None] * tg + c[:, None] * tU
        ta = np.stack([-bd * bd * rx - 2.0 * bd * c * udy,
                       -bd * bd * ry - 2.0 * bd * s * udy], axis=-1)
        C = self._C
        pos = self._pconst + C @ np.stack([rx, ry], axis=-1)
        J = (C @ tJ.reshape(T, -1)).reshape(-1, 2, self.N)
        a0 = C @ ta
        return pos, J, a0

    def _rho1_raw(self, x):
        pos = self._positions(x)
        return np.concatenate([pos[..., self._pidx["mid1"], :],
                               (x @ self.g_payload1 - np.pi)[..., None]], axis=-1)

    def _rho2_raw(self, x):
        pos = self._positions(x)
        return np.concatenate([pos[..., self._pidx["mid2"], :],
                               (x @ self.g_payload2)[..., None]], axis=-1)

    def _constraint_raw(self, x):
        r = self._rho1_raw(x) - self._rho2_raw(x)
        r[..., 2] = _wrap(r[..., 2])
        return r

    # ----------------------------------------------------------------------------------
    # Dynamics core
    # ----------------------------------------------------------------------------------
    def _terms(self, x, xd):
        """M, h, A, (dA/dt) x', J_rho1, (dJ_rho1/dt) x' at the state (x, x')."""
        pos, J, a0 = self._kinematics(x, xd)
        mp = self._mass_pts
        w = self._pmass[mp]
        Jm = J[mp]
        M = self._M_const + np.einsum("p,pki,pkj->ij", w, Jm, Jm)
        h = np.einsum("p,pki,pk->i", w, Jm, a0[mp])
        i1, i2 = self._pidx["mid1"], self._pidx["mid2"]
        Jr1 = np.vstack([J[i1], self.g_payload1[None, :]])
        Jr2 = np.vstack([J[i2], self.g_payload2[None, :]])
        b1 = np.concatenate([a0[i1], [0.0]])
        b2 = np.concatenate([a0[i2], [0.0]])
        c = np.concatenate([pos[i1] - pos[i2],
                            [_wrap(self.g_payload1 @ x - np.pi - self.g_payload2 @ x)]])
        return M, h, Jr1 - Jr2, b1 - b2, c, Jr1, b1

    def _solve(self, x, xd, tau, alpha=None):
        M, h, A, bias, c, _, _ = self._terms(x, xd)
        N = self.N
        Q = np.zeros(N)
        Q[:6] = tau
        f = Q - h - self._K @ x - self._D @ xd
        rc = -bias
        if alpha is not None:
            rc = rc - 2.0 * alpha * (A @ xd) - alpha * alpha * c
        KKT = np.zeros((N + 3, N + 3))
        KKT[:N, :N] = M
        KKT[:N, N:] = -A.T
        KKT[N:, :N] = A
        sol = np.linalg.solve(KKT, np.concatenate([f, rc]))
        return sol[:N], sol[N:]

    # ----------------------------------------------------------------------------------
    # Public API
    # ----------------------------------------------------------------------------------
    def deflection_basis(self, body: str, derivative: int = 0) -> Callable[[ArrayLike], np.ndarray]:
        """phi(s) for the beam of ``body``: callable s -> (..., n) values of the d-th
        s-derivative of the n basis functions at s (m, from the beam's base-side end)."""
        L = self.beam_length[body]
        P = self._P

        def phi(s):
            return _poly_eval(P, np.asarray(s, float) / L, derivative) / L ** derivative

        return phi

    def q_from_tip(self, body: str, deflection: float, slope: float | None = None) -> np.ndarray:
        """Modal coordinates (n) of ``body``'s beam with the given tip deflection w(L) (m) and
        tip slope w'(L) (rad), using the cubic shapes only (phi_1, phi_2; the higher
        coordinates stay 0). slope None: the static tip-force shape phi_1 (slope 1.5 w(L)/L).
        n = 1 takes the deflection only (slope must then be None or 1.5 w(L) / L)."""
        n, L = self.n, self.beam_length[body]
        q = np.zeros(n)
        if n == 0:
            raise ValueError("modes_per_beam = 0: the beams are rigid")
        if n == 1:
            if slope is not None and abs(slope - 1.5 * deflection / L) > 1e-12:
                raise ValueError("n = 1: only the slope 1.5 w(L) / L is reachable")
            q[0] = deflection
            return q
        s = 1.5 * deflection / L if slope is None else float(slope)
        # q1 + q2 = d, (1.5 q1 + 2 q2) / L = s
        q[0], q[1] = np.linalg.solve([[1.0, 1.0], [1.5 / L, 2.0 / L]], [deflection, s])
        return q

    def q_from_shape(self, body: str, w: Callable[[np.ndarray], np.ndarray]) -> np.ndarray:
        """Mass-weighted least-squares projection of a deflection shape w(s) onto the basis."""
        L = self.beam_length[body]
        xg, wg = np.polynomial.legendre.leggauss(40)
        xi, wxi = 0.5 * (xg + 1.0), 0.5 * wg
        ph = _poly_eval(self._P, xi)
        G = np.einsum("g,gi,gj->ij", wxi, ph, ph)
        r = np.einsum("g,gi,g->i", wxi, ph, np.asarray(w(L * xi), float))
        return np.linalg.solve(G, r)

    def beam_deflection(self, q: ArrayLike, body: str, s: ArrayLike, derivative: int = 0):
        """w^(d)(s) of ``body``'s beam for the flat q (4 n)."""
        qb = np.asarray(q, float).reshape(-1)[self._qslice[body].start - 6:
                                               self._qslice[body].stop - 6]
        return self.deflection_basis(body, derivative)(s) @ qb

    def strains(self, q: ArrayLike) -> np.ndarray:
        """The 8 gauge strains of testbed.md ((h/2) kappa at 10 % and 50 % of each beam from
        its base-side end, kappa = w'' as in the model's elastic energy, h = 6 mm; order B1,
        B1, B2, B2, B5, B5, B4, B4)."""
        out = []
        for b in FLEX_BODIES:
            L = self.beam_length[b]
            for f in GAUGE_POSITIONS:
                out.append(0.5 * GAUGE_THICKNESS * self.beam_deflection(q, b, f * L, 2)
                           if self.n else 0.0)
        return np.array(out, float)

    def joint_angles_from_pose(self, rho: ArrayLike, q: ArrayLike | None = None,
                               elbow_signs: tuple[int, int] = (+1, -1)) -> np.ndarray:
        """theta_1..theta_6 (wrapped to (-pi, pi]) closing the loop at payload pose rho with
        the beam deflections q (flat 4 n, B1, B2, B5, B4; None = undeformed).

        Exact (closed form): with q fixed each flexible body is a rigid link from its base
        joint to its outboard joint (length |v|, offset angle atan2 v_y / v_x in its frame),
        so each arm is a two-link problem. elbow_signs = signs of the EFFECTIVE elbow angles
        (chord of the forearm relative to the chord of the upper arm) of arm 1 and arm 2;
        (+1, -1) = elbows outwards (theta_2 > 0, theta_5 < 0 away from full stretch)."""
        x, y, phi = (float(v) for v in rho)
        qf = np.zeros(4 * self.n) if q is None else np.asarray(q, float).reshape(-1)
        if qf.size != 4 * self.n:
            raise ValueError(f"q must have {4 * self.n} entries")
        ep = np.array([np.cos(phi), np.sin(phi)])
        mid = np.array([x, y])
        j3 = mid + 0.5 * self.Lp * ep
        j4 = mid - 0.5 * self.Lp * ep

        def link(body):
            base, beam, far = self.parts[body]
            qb = qf[self._qslice[body].start - 6:self._qslice[body].stop - 6]
            L = beam.l
            wL = _poly_eval(self._P, 1.0) @ qb if self.n else 0.0
            sL = (_poly_eval(self._P, 1.0, 1) @ qb) / L if self.n else 0.0
            v = np.array([base.l + L + far.l * np.cos(sL), wL + far.l * np.sin(sL)])
            return float(np.hypot(*v)), float(np.arctan2(v[1], v[0])), float(sL)

        def two_link(base, wrist, up, fore, sign, name):
            a, d_a, s_a = link(up)
            b, d_b, s_b = link(fore)
            dv = wrist - base
            d = float(np.hypot(*dv))
            cos_a = (a * a + d * d - b * b) / (2.0 * a * d) if d > 0 else 2.0
            if not -1.0 - 1e-14 <= cos_a <= 1.0 + 1e-14:
                raise ValueError(f"{name}: wrist at distance {d:.6g} m from its shoulder is out "
                                 f"of reach [{abs(a - b):.6g}, {a + b:.6g}] m")
            psi1 = np.arctan2(dv[1], dv[0]) - sign * np.arccos(np.clip(cos_a, -1.0, 1.0))
            elbow = base + a * np.array([np.cos(psi1), np.sin(psi1)])
            psi2 = np.arctan2(wrist[1] - elbow[1], wrist[0] - elbow[0])
            t_sh = psi1 - d_a
            t_el = psi2 - d_b - (t_sh + s_a)
            return t_sh, t_el, t_sh + s_a + t_el + s_b   # ..., far axis angle of the forearm

        t1, t2, f2 = two_link(J1_POS, j3, "B1", "B2", float(elbow_signs[0]), "arm 1")
        t6, t5, f4 = two_link(J6_POS, j4, "B5", "B4", float(elbow_signs[1]), "arm 2")
        t3 = (phi + np.pi) - f2
        t4 = phi - f4
        return _wrap(np.array([t1, t2, t3, t4, t5, t6]))

    def payload_pose(self, theta: ArrayLike, q: ArrayLike | None = None) -> np.ndarray:
        """rho = (x, y, phi) from arm 1's kinematics (phi wrapped); vectorised over leading axes."""
        r = self._rho1_raw(self._x(theta, q))
        r[..., 2] = _wrap(r[..., 2])
        return r

    def payload_trajectory(self, theta: np.ndarray, q: np.ndarray | None = None) -> np.ndarray:
        """payload_pose along a simulate() result: theta (k, 6), q (k, 4 n) -> (k, 3)."""
        return self.payload_pose(theta, q)

    def joint_positions(self, theta: ArrayLike, q: ArrayLike | None = None) -> dict:
        """World positions of j2, j3, j4 (arm 1's payload end), j5, j4 (arm 2), j3 (arm 2)."""
        pos = self._positions(self._x(theta, q))
        return {k: pos[..., self._pidx[k], :] for k in ("j2", "j3", "j4_arm1", "j5", "j4", "j3_arm2")}

    def constraint(self, theta: ArrayLike, q: ArrayLike | None = None) -> np.ndarray:
        """Loop-closure residuals rho_arm1 - rho_arm2 (phi difference wrapped); vectorised."""
        return self._constraint_raw(self._x(theta, q))

    def _S(self):
        """d x_internal / d x_public = blockdiag(1_6, T^-1 per beam)."""
        S = np.eye(self.N)
        for b in FLEX_BODIES:
            sl = self._qslice[b]
            S[sl, sl] = self._Tinv
        return S

    def mass_matrix(self, theta: ArrayLike, q: ArrayLike | None = None) -> np.ndarray:
        """M (N x N) of the open tree in the PUBLIC coordinates (theta, q raw basis)."""
        S = self._S()
        return S.T @ self._terms(self._x(theta, q), np.zeros(self.N))[0] @ S

    def stiffness_matrix(self) -> np.ndarray:
        """K (N x N) in the public coordinates (zero in the theta block)."""
        S = self._S()
        return S.T @ self._K @ S

    def damping_matrix(self) -> np.ndarray:
        """D (N x N) in the public coordinates (zero in the theta block)."""
        S = self._S()
        return S.T @ self._D @ S

    def constraint_jacobian(self, theta: ArrayLike, q: ArrayLike | None = None) -> np.ndarray:
        """A = dc/d(theta, q) (3 x N), public coordinates."""
        return self._terms(self._x(theta, q), np.zeros(self.N))[2] @ self._S()

    def acceleration(self, theta: ArrayLike, q: ArrayLike | None, theta_dot: ArrayLike,
                     q_dot: ArrayLike | None, tau: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """(theta_dd (6), q_dd (4 n)): exact constraint acceleration (no Baumgarte terms)."""
        x = self._x(theta, q)
        xd = self._x(theta_dot, q_dot)
        xdd, _ = self._solve(x, xd, np.asarray(tau, float).reshape(6))
        return xdd[:6], self._eta_to_q(xdd[6:])

    def multipliers(self, theta, q, theta_dot, q_dot, tau) -> np.ndarray:
        """lambda (3): generalized constraint forces are A^T lambda."""
        x = self._x(theta, q)
        xd = self._x(theta_dot, q_dot)
        return self._solve(x, xd, np.asarray(tau, float).reshape(6))[1]

    def payload_velocity(self, theta, q, theta_dot, q_dot) -> np.ndarray:
        """d rho / dt from arm 1's kinematics."""
        x = self._x(theta, q)
        xd = self._x(theta_dot, q_dot)
        return self._terms(x, xd)[5] @ xd

    def payload_acceleration(self, theta, q, theta_dot, q_dot, tau) -> np.ndarray:
        """d^2 rho / dt^2 = J_rho1 x'' + (dJ_rho1/dt) x'."""
        x = self._x(theta, q)
        xd = self._x(theta_dot, q_dot)
        xdd, _ = self._solve(x, xd, np.asarray(tau, float).reshape(6))
        _, _, _, _, _, Jr, b = self._terms(x, xd)
        return Jr @ xdd + b

    def kinetic_energy(self, theta, q, theta_dot, q_dot) -> float:
        x = self._x(theta, q)
        xd = self._x(theta_dot, q_dot)
        return float(0.5 * xd @ self._terms(x, np.zeros(self.N))[0] @ xd)

    def elastic_energy(self, q) -> float:
        """1/2 EI int w''^2 ds summed over the four beams (J)."""
        if self.n == 0 or q is None:
            return 0.0
        qf = np.asarray(q, float).reshape(-1)
        eta = self._q_to_eta(qf)
        return float(0.5 * eta @ self._K[6:, 6:] @ eta)

    def energy(self, theta, q, theta_dot, q_dot) -> float:
        """Kinetic (bodies, beams, rotor inertias) plus elastic energy (J)."""
        return self.kinetic_energy(theta, q, theta_dot, q_dot) + self.elastic_energy(q)

    def consistent_velocity(self, theta, q, rho_dot, q_dot=None) -> np.ndarray:
        """theta_dot (6) with A x' = 0 and payload rate rho_dot (from arm 1), given q_dot.
        Singular when an arm is exactly stretched (its wrist cannot move along the arm);
        use :meth:`project_velocity` there."""
        x = self._x(theta, q)
        xd_q = self._x(np.zeros(6), q_dot)
        _, _, A, _, _, Jr, _ = self._terms(x, np.zeros(self.N))
        G = np.vstack([A, Jr])
        rhs = np.concatenate([np.zeros(3), np.asarray(rho_dot, float)]) - G @ xd_q
        return np.linalg.solve(G[:, :6], rhs)

    def project_velocity(self, theta, q, theta_dot, q_dot=None) -> np.ndarray:
        """The theta_dot nearest (Euclidean) to the given one with A x' = 0 (q_dot kept)."""
        x = self._x(theta, q)
        xd = self._x(theta_dot, q_dot)
        A = self._terms(x, np.zeros(self.N))[2]
        At = A[:, :6]
        corr = At.T @ np.linalg.solve(At @ At.T, A @ xd)
        return np.asarray(theta_dot, float) - corr

    def initial_state(self, rho: ArrayLike = (-0.300, 0.900, 0.0)):
        """(theta0, q0, theta_dot0, q_dot0): at rest, beams undeformed, at payload pose rho."""
        return (self.joint_angles_from_pose(rho), np.zeros(4 * self.n), np.zeros(6),
                np.zeros(4 * self.n))

    def simulate(self, theta0: ArrayLike, q0: ArrayLike | None, theta_dot0: ArrayLike,
                 q_dot0: ArrayLike | None,
                 torque_fn: Callable[[float, np.ndarray, np.ndarray], ArrayLike] | None,
                 t_end: float, t_eval: ArrayLike, rtol: float = 1e-11, atol: float = 1e-13,
                 method: str = "DOP853", max_step: float = 0.01):
        """Integrate from t = 0 to t_end. torque_fn(t, theta, theta_dot) -> tau (6), None = 0.

        Integrator: solve_ivp (DOP853, rtol 1e-11, atol 1e-13, max_step 0.01 s by default)
        with Baumgarte stabilisation A x'' = -(dA/dt) x' - 2 alpha A x' - alpha^2 c(x); the
        state is (theta, eta, theta_dot, eta_dot) in the internal orthonormal beam basis.
        Returns theta (k, 6), q (k, 4 n), theta_dot (k, 6), q_dot (k, 4 n) at t_eval."""
        N, alpha = self.N, self.baumgarte_alpha
        zero = np.zeros(6)

        def rhs(t, y):
            x, xd = y[:N], y[N:]
            tau = zero if torque_fn is None else np.asarray(torque_fn(t, x[:6], xd[:6]), float)
            try:
                xdd, _ = self._solve(x, xd, tau, alpha=alpha)
            except np.linalg.LinAlgError:
                # only inside a wild trial stage of a step that will be rejected
                xdd = np.full(N, np.nan)
            return np.concatenate([xd, xdd])

        y0 = np.concatenate([self._x(theta0, q0), self._x(theta_dot0, q_dot0)])
        t_eval = np.asarray(t_eval, dtype=float)
        sol = solve_ivp(rhs, (0.0, float(t_end)), y0, method=method, t_eval=t_eval,
                        rtol=rtol, atol=atol, max_step=max_step)
        if not sol.success:
            raise RuntimeError(f"solve_ivp failed: {sol.message}")
        self.last_nfev = sol.nfev
        Y = sol.y.T
        return (Y[:, :6].copy(), self._eta_to_q(Y[:, 6:N]), Y[:, N:N + 6].copy(),
                self._eta_to_q(Y[:, N + 6:]))


# --------------------------------------------------------------------------------------
# Torque profiles that carry one arm's elbow through full stretch and back
# --------------------------------------------------------------------------------------
#: Duration (s) of the stretch profiles; the torque is zero outside [0, STRETCH_DURATION].
STRETCH_DURATION = 1.8
#: Harmonics k of sin(k pi t / T) used by the stretch profiles.
STRETCH_HARMONICS = (1, 3, 5, 7, 9, 11, 13, 15)
#: Coefficients (N m): STRETCH_COEFFICIENTS[arm][j] = the 8 amplitudes of tau_(j+1)
#: (testbed order tau_1 .. tau_6) on STRETCH_HARMONICS. arm 0 = arm 1 (theta_2), arm 1 = arm 2
#: (theta_5).
STRETCH_COEFFICIENTS = {
    0: np.array([
        (-0.4316, 3.2430, -0.3550, -0.7513, -0.0380, 0.0615, -0.0693, -0.0127),
        (0.6229, -3.1896, 0.3094, 0.4462, 0.2875, -0.0843, 0.0573, 0.0172),
        (0.1632, 0.4526, 0.1619, 0.1074, -0.2968, 0.0178, 0.0126, -0.0146),
        (0.4487, -1.2886, 0.1313, 0.4387, -0.1194, -0.0178, 0.0413, -0.0032),
        (0.2235, 0.1165, 0.4601, -0.1774, -0.1261, -0.0031, 0.0110, -0.0118),
        (-0.3176, 1.6781, -0.4752, -0.4589, 0.1983, 0.0159, -0.0517, 0.0049),
    ]),
    1: np.array([
        (0.3570, -1.9767, 0.5504, 0.4749, -0.1809, -0.0121, 0.0520, -0.0028),
        (-0.2826, -0.1757, -0.4747, 0.2171, 0.1180, 0.0054, -0.0091, 0.0118),
        (-0.5546, 1.5410, -0.2364, -0.4187, 0.1030, 0.0151, -0.0406, 0.0018),
        (-0.0809, -0.8567, -0.0369, -0.0580, 0.2824, -0.0100, -0.0092, 0.0155),
        (-1.0291, 4.4082, -0.7598, -0.4762, -0.2959, 0.0657, -0.0619, -0.0211),
        (0.6297, -4.1630, 0.6360, 0.8075, 0.0537, -0.0473, 0.0734, 0.0164),
    ]),
}


def stretch_torque_profile(arm: int) -> Callable:
    """Open-loop joint torques tau(t) (6, testbed order) that carry one arm's elbow through
    full stretch and back, from the initial configuration at rest (rho = (-0.3, 0.9, 0),
    beams undeformed).

    arm = 1: arm 2's elbow, theta_5: -0.942 -> about +0.20 rad -> back near -0.94;
    arm = 0: arm 1's elbow, theta_2: +0.957 -> about -0.20 rad -> back near +0.96.
    theta_5 (theta_2) crosses 0 at about t = 0.72 s and again at about 1.08 s (n = 0 and
    n = 2, undamped; see the self-test's printout). The torque is

        tau_j(t) = sum_k a[arm][j, k] sin(k pi t / T),  k = 1, 3, ..., 15,  T = 1.8 s,

    for 0 <= t <= T and zero otherwise (continuous, starts and ends at 0); peak |tau| about
    6.1 N m (arm 2 case, on tau_5) and 4.1 N m (arm 1 case, on tau_2).

    How the coefficients were found (documentation only, they ARE the definition): the rigid
    (n = 0) model's minimum-norm inverse-dynamics torques along the trajectory
    theta_e(t) = theta_e(0) + (theta_peak - theta_e(0)) sin^4(pi t / T) of the stretched arm's
    elbow (theta_peak = +0.2 rad for arm 2, -0.2 rad for arm 1), the OTHER arm's wrist joint
    held fixed in space (the payload turning about it, the other arm's shoulder and elbow
    angles constant), least-squares fitted by the 8 odd sine harmonics and rounded to 1e-4 N m.

    The returned callable is tau(t, theta=None, theta_dot=None) -> (6,) (t may be an array:
    (..., 6)); it has the attributes ``duration``, ``elbow`` (0-based joint index of the elbow
    carried through stretch) and ``nominal_crossings`` (s).
    """
    if arm not in (0, 1):
        raise ValueError(f"arm must be 0 (arm 1) or 1 (arm 2), got {arm!r}")
    coef = STRETCH_COEFFICIENTS[arm]              # (6, 8)
    k = np.array(STRETCH_HARMONICS, dtype=float)
    T = STRETCH_DURATION

    def tau(t, theta=None, theta_dot=None):
        t = np.asarray(t, dtype=float)
        inside = (t >= 0.0) & (t <= T)
        out = np.sin(np.pi * t[..., None] * k / T) @ coef.T
        return np.where(inside[..., None], out, 0.0)

    tau.duration = T
    tau.elbow = 4 if arm == 1 else 1
    tau.nominal_crossings = (0.72, 1.08)
    return tau


# --------------------------------------------------------------------------------------
# Self-test
# --------------------------------------------------------------------------------------
def _direct_chain(model: FlexibleClosedChain, theta, q, n_gauss: int = 40):
    """Second route for geometry and kinetic energy: an explicit chain walk in the PUBLIC raw
    basis (no term structure, no internal basis). Returns (named points, rigid parts
    [(m, I_cm, centroid, angle)], beam samples [(mass weight, point)])."""
    th = np.asarray(theta, float)
    qf = np.asarray(q, float).reshape(-1)
    xg, wg = np.polynomial.legendre.leggauss(n_gauss)
    xi, wxi = 0.5 * (xg + 1.0), 0.5 * wg

    def rot(a):
        return np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])

    pts, rigid, beam = {}, [], []

    def body(name, P, alpha):
        base, bm, far = base_outward_parts(name)
        k = FLEX_BODIES.index(name)
        qb = qf[k * model.n:(k + 1) * model.n]
        L = bm.l
        R = rot(alpha)
        rigid.append((base.m, base.J - base.c ** 2 / base.m, P + R @ [base.c / base.m, 0.0], alpha))
        for x_, w_ in zip(xi, wxi):
            w = model.beam_deflection(qf, name, x_ * L) if model.n else 0.0
            beam.append((bm.m * w_, P + R @ [base.l + x_ * L, w]))
        wL = model.beam_deflection(qf, name, L) if model.n else 0.0
        sL = model.beam_deflection(qf, name, L, 1) if model.n else 0.0
        tip = P + R @ [base.l + L, wL]
        af = alpha + sL
        ef = np.array([np.cos(af), np.sin(af)])
        rigid.append((far.m, far.J - far.c ** 2 / far.m, tip + far.c / far.m * ef, af))
        return tip + far.l * ef, af

    pay = model.payload
    j2, a = body("B1", J1_POS, th[0])
    j3, a = body("B2", j2, a + th[1])
    b = a + th[2]
    eb = np.array([np.cos(b), np.sin(b)])
    rigid.append((pay.m, pay.J - pay.c ** 2 / pay.m, j3 + pay.c / pay.m * eb, b))
    j5, a = body("B5", J6_POS, th[5])
    j4, a = body("B4", j5, a + th[4])
    p = a + th[3]
    pts.update(j2=j2, j3=j3, j4_arm1=j3 + pay.l * eb, j5=j5, j4=j4,
               j3_arm2=j4 + pay.l * np.array([np.cos(p), np.sin(p)]), b=b, p=p)
    return pts, rigid, beam


def _direct_kinetic_energy(model, theta, q, theta_dot, q_dot, eps=1e-6):
    """T by central differences of the direct chain walk along (theta_dot, q_dot)."""
    th, qf = np.asarray(theta, float), np.asarray(q, float).reshape(-1)
    thd, qd = np.asarray(theta_dot, float), np.asarray(q_dot, float).reshape(-1)
    _, rp, bp = _direct_chain(model, th + eps * thd, qf + eps * qd)
    _, rm, bm = _direct_chain(model, th - eps * thd, qf - eps * qd)
    T = 0.5 * float(np.sum(model.rotor_inertia * thd ** 2))
    for (m, I, cp, ap), (_, _, cm, am) in zip(rp, rm):
        v = (cp - cm) / (2 * eps)
        w = (ap - am) / (2 * eps)
        T += 0.5 * m * v @ v + 0.5 * I * w * w
    for (mw, pp), (_, pm) in zip(bp, bm):
        v = (pp - pm) / (2 * eps)
        T += 0.5 * mw * v @ v
    return T


def _internal_steps(model: FlexibleClosedChain, base: float = 1e-3) -> np.ndarray:
    """Finite-difference steps per internal coordinate (smaller for strongly rotating modes)."""
    hs = np.full(model.N, base)
    if model.n:
        gain = np.abs(_poly_eval(model._Pi, 1.0, 1)) + np.abs(_poly_eval(model._Pi, 1.0))
        for b in FLEX_BODIES:
            hs[model._qslice[b]] = base / (1.0 + gain / model.beam_length[b])
    return hs


def _main() -> None:
    import time

    from scipy.integrate import simpson

    from tests.reference.rigid_chain import RigidClosedChain

    np.set_printoptions(precision=6, suppress=False, linewidth=110)
    ok_all = True
    t_start = time.perf_counter()

    def check(name, value, tol):
        nonlocal ok_all
        ok = bool(abs(value) <= tol)
        ok_all &= ok
        print(f"  [{'ok' if ok else 'FAIL'}] {name}: {value:.3e} (tol {tol:.1e})")

    rigid = RigidClosedChain()
    rho0 = np.array([-0.3, 0.9, 0.0])

    print("Bodies, base-outward (l m, m kg, c kg m, J kg m^2 about each part's base-side end)")
    for b in FLEX_BODIES:
        base, bm, far = base_outward_parts(b)
        print(f"  {b}: base ({base.l}, {base.m}, {base.c:.6g}, {base.J:.6g})  beam ({bm.l}, {bm.m}, "
              f"mu {bm.m / bm.l:.4f} kg/m)  far ({far.l}, {far.m}, {far.c:.6g}, {far.J:.6g})")
    # welded (rigid-rod) bodies must equal rigid_chain.py's base-outward centroid / inertia
    m0 = FlexibleClosedChain(0)
    names = dict(zip(rigid.body_names, range(5)))
    dev = 0.0
    for b in FLEX_BODIES:
        base, bm, far = base_outward_parts(b)
        rod = SubBody(bm.l, bm.m, bm.m * bm.l / 2, bm.m * bm.l ** 2 / 3)
        m = c = J = s0 = 0.0
        for part in (base, rod, far):
            m += part.m
            c += part.c + part.m * s0
            J += part.J + 2 * part.c * s0 + part.m * s0 ** 2
            s0 += part.l
        i = names[b]
        dev = max(dev, abs(c / m - rigid.d_cm[i]), abs(J - c * c / m - rigid.I_cm[i]),
                  abs(m - rigid.mass[i]))
    check("welded bodies vs rigid_chain (mass, centroid, I_cm)", dev, 1e-12)
    dev = max(max(abs(bm.c / (bm.m * bm.l / 2) - 1), abs(bm.J / (bm.m * bm.l ** 2 / 3) - 1))
              for bm in (TABLE1[b][1] for b in FLEX_BODIES))
    check("Table 1 beam rows homogeneous (printed c, J vs m l/2, m l^2/3; rel, 3 digits)", dev, 1e-2)

    # ---------------------------------------------------------------- (1) rigid limit
    print("\n(1) n = 0 against rigid_chain.RigidClosedChain")
    th0 = m0.joint_angles_from_pose(rho0)
    expected = np.array([62.516, 54.860, 62.623, -63.005, -53.979, 116.984])
    print("  theta0 (deg):", np.degrees(th0))
    check("max |theta0 - testbed.md| (deg)", np.max(np.abs(np.degrees(th0) - expected)), 2e-3)
    rng = np.random.default_rng(2024)
    d_ang = d_acc = d_M = d_T = 0.0
    for _ in range(4):
        pose = np.array([-0.3, 0.75, 0.0]) + rng.uniform([-0.15, -0.15, -0.3], [0.15, 0.15, 0.3])
        th = m0.joint_angles_from_pose(pose)
        d_ang = max(d_ang, np.max(np.abs(_wrap(th - rigid.joint_angles(pose)))))
        thd = rigid.consistent_velocity(th, rng.normal(scale=[0.3, 0.3, 1.0]))
        tau = rng.normal(scale=3.0, size=6)
        a_r = rigid.acceleration(th, thd, tau)
        a_f, _ = m0.acceleration(th, None, thd, None, tau)
        d_acc = max(d_acc, np.max(np.abs(a_f - a_r)) / np.max(np.abs(a_r)))
        d_M = max(d_M, np.max(np.abs(m0.mass_matrix(th) - rigid.mass_matrix(th))))
        d_T = max(d_T, abs(m0.energy(th, None, thd, None) / rigid.kinetic_energy(th, thd) - 1))
    check("max |theta(n=0) - theta(rigid)| over 4 poses (rad)", d_ang, 1e-12)
    check("max |M(n=0) - M(rigid)| (kg m^2)", d_M, 1e-10)
    check("max |theta_dd(n=0) - theta_dd(rigid)| / |theta_dd| (rigid's FD ~1e-9)", d_acc, 1e-8)
    check("max |T(n=0) / T(rigid) - 1|", d_T, 1e-11)

    # ---------------------------------------------------------------- analytic terms vs FD
    print("\nAnalytic kinematics / velocity terms against finite differences and a second route")
    for n in (2, 4):
        mdl = FlexibleClosedChain(n)
        N = mdl.N
        hs = _internal_steps(mdl)
        rng = np.random.default_rng(10 + n)
        q = np.concatenate([mdl.q_from_tip(b, rng.uniform(-8e-3, 8e-3), rng.uniform(-0.03, 0.03))
                            for b in FLEX_BODIES])
        qd = np.concatenate([mdl.q_from_tip(b, rng.uniform(-0.05, 0.05), rng.uniform(-0.2, 0.2))
                             for b in FLEX_BODIES])
        q[2::n] += rng.uniform(-1e-3, 1e-3, 4) if n > 2 else 0.0    # some higher-mode content
        th = mdl.joint_angles_from_pose([-0.25, 0.80, 0.15], q)
        check(f"n={n}: constraint after joint_angles_from_pose (deflected)",
              np.max(np.abs(mdl.constraint(th, q))), 1e-14)
        check(f"n={n}: payload_pose - rho", np.max(np.abs(mdl.payload_pose(th, q)
                                                          - [-0.25, 0.80, 0.15])), 1e-14)
        thd = mdl.consistent_velocity(th, q, [0.2, -0.15, 0.6], qd)
        x, xd = mdl._x(th, q), mdl._x(thd, qd)
        pos, J, a0 = mdl._kinematics(x, xd)
        pts = x[None, None, :] + (_D1_OFF[:, None, None] * np.diag(hs)[None])
        Jfd = np.einsum("s,skpi->pik", _D1_W, mdl._positions(pts)) / hs
        check(f"n={n}: |J - J_fd|", np.max(np.abs(J - Jfd)), 1e-9)
        hd = 2e-3 / np.max(np.abs(xd) / hs * 1e-3)
        a0fd = np.einsum("s,spi->pi", _D2_W, mdl._positions(x[None] + hd * _D2_OFF[:, None] * xd)) / hd ** 2
        check(f"n={n}: |(dJ/dt) x' - d2r/ds2| / max", np.max(np.abs(a0 - a0fd)) / np.max(np.abs(a0)), 1e-7)
        M, h, A, bias, c, _, _ = mdl._terms(x, xd)
        Ms = np.array([[mdl._terms(x + o * hs[k] * np.eye(N)[k], np.zeros(N))[0] for k in range(N)]
                       for o in _D1_OFF])
        dM = np.einsum("s,skij->kij", _D1_W, Ms) / hs[:, None, None]
        h_ch = np.einsum("kij,j,k->i", dM, xd, xd) - 0.5 * np.einsum("ijk,j,k->i", dM, xd, xd)
        check(f"n={n}: |h - h(Christoffel of FD M)| / |h|", np.max(np.abs(h - h_ch)) / np.max(np.abs(h)),
              1e-7)
        cfd = np.einsum("s,ski->ik", _D1_W, mdl._constraint_raw(pts)) / hs
        check(f"n={n}: |A - A_fd|", np.max(np.abs(A - cfd)), 1e-9)
        check(f"n={n}: |A x'| at consistent_velocity", np.max(np.abs(A @ xd)), 1e-13)
        T_dir = _direct_kinetic_energy(mdl, th, q, thd, qd)
        T_mod = mdl.kinetic_energy(th, q, thd, qd)
        check(f"n={n}: |T - T(direct chain walk, 40-point beams)| / T", T_mod / T_dir - 1, 1e-8)
        P_dir = _direct_chain(mdl, th, q)[0]
        Pm = mdl.joint_positions(th, q)
        check(f"n={n}: joint positions vs direct chain walk",
              max(np.max(np.abs(Pm[k] - P_dir[k])) for k in Pm), 1e-14)
        tau = rng.normal(scale=3.0, size=6)
        tdd, qdd = mdl.acceleration(th, q, thd, qd, tau)
        xdd = mdl._x(tdd, qdd)
        check(f"n={n}: |A x'' + (dA/dt) x'| / (|A| |x''|)", np.max(np.abs(A @ xdd + bias))
              / np.max(np.abs(A) @ np.abs(xdd)), 1e-13)
        # Lagrange residual in the PUBLIC coordinates (M, K, A transformed)
        lam = mdl.multipliers(th, q, thd, qd, tau)
        S = mdl._S()
        Mp, Kp, Ap = mdl.mass_matrix(th, q), mdl.stiffness_matrix(), mdl.constraint_jacobian(th, q)
        hp = S.T @ h
        res = Mp @ np.concatenate([tdd, qdd]) + hp + Kp @ np.concatenate([np.zeros(6), q]) \
            - np.concatenate([tau, np.zeros(4 * n)]) - Ap.T @ lam
        scale = np.abs(Mp) @ np.abs(np.concatenate([tdd, qdd])) + np.abs(hp) + np.abs(Ap.T) @ np.abs(lam)
        check(f"n={n}: Lagrange residual in the public basis (relative to its terms)",
              np.max(np.abs(res) / scale), 1e-11)
        nrep = 200
        t0 = time.perf_counter()
        for _ in range(nrep):
            mdl._solve(x, xd, tau, alpha=10.0)
        print(f"  n={n}: right-hand side {1e3 * (time.perf_counter() - t0) / nrep:.3f} ms per call; "
              f"cond(M) {np.linalg.cond(M):.2e}")

    # ---------------------------------------------------------------- (4) beam terms
    print("\n(4) Beam terms")
    m4 = FlexibleClosedChain(4)
    for b in FLEX_BODIES:
        L, mu = m4.beam_length[b], m4.beam_mu[b]
        exact = 3.5160 * np.sqrt(EI / (mu * L ** 4))
        check(f"{b}: n=4 bare clamped-free omega_1 {m4.beam_frequencies[b][0]:.4f} rad/s vs "
              f"3.5160 sqrt(EI/(mu L^4)) = {exact:.4f} (rel)", m4.beam_frequencies[b][0] / exact - 1, 1e-3)
    m2 = FlexibleClosedChain(2)
    th0 = m2.joint_angles_from_pose(rho0)
    x0 = m2._x(th0, None)
    _, J0, _ = m2._kinematics(x0, np.zeros(m2.N))
    for b, joint, axis_g in (("B1", "j2", None), ("B2", "j3", None), ("B5", "j5", None), ("B4", "j4", None)):
        base, bm, far = base_outward_parts(b)
        L, lf = bm.l, far.l
        sl = m2._qslice[b]
        # body axis direction at q = 0: the chord from the body's base joint to joint
        P = m2.joint_positions(th0)
        start = {"B1": J1_POS, "B2": P["j2"], "B5": J6_POS, "B4": P["j5"]}[b]
        e = P[joint] - start
        e = e / np.linalg.norm(e)
        nrm = np.array([-e[1], e[0]])
        F = 1.0                                           # N, normal to the body axis
        Qe = J0[m2._pidx[joint]][:, sl].T @ (F * nrm)     # generalized force on eta
        eta = np.linalg.solve(m2._K[sl, sl], Qe)
        delta = nrm @ (J0[m2._pidx[joint]][:, sl] @ eta)  # linearised joint deflection
        exact = F * L ** 3 / (3 * EI) + F * lf * L ** 2 / (2 * EI) \
            + lf * (F * L ** 2 / (2 * EI) + F * lf * L / EI)
        qb = m2._eta_to_q(np.concatenate([eta if k == b else np.zeros(2) for k in FLEX_BODIES]))
        wL = m2.beam_deflection(qb, b, L)
        check(f"{b}: tip force at {joint}: deflection {delta * 1e3:.6f} mm vs beam theory (rel)",
              delta / exact - 1, 1e-12)
        check(f"{b}:   beam tip w(L) {wL * 1e3:.6f} mm vs F L^3/(3EI) + F l_f L^2/(2EI) (rel)",
              wL / (F * L ** 3 / (3 * EI) + F * lf * L ** 2 / (2 * EI)) - 1, 1e-12)

    # ---------------------------------------------------------------- (2)/(3) energy, drift
    print("\n(2)/(3) Energy conservation, work of constant torques, constraint drift")
    t_eval = np.linspace(0.0, 1.0, 201)
    speed = None
    for n, t_end in ((1, 1.0), (2, 1.0), (4, 0.25)):
        mdl = FlexibleClosedChain(n)
        q0 = np.concatenate([mdl.q_from_tip(b, 0.002 * (k + 1) * (-1) ** k) for k, b in enumerate(FLEX_BODIES)])
        qd0 = np.concatenate([mdl.q_from_tip(b, 0.03 * (-1) ** k) for k, b in enumerate(FLEX_BODIES)])
        th0 = mdl.joint_angles_from_pose(rho0, q0)
        thd0 = mdl.consistent_velocity(th0, q0, [0.15, -0.10, 0.5], qd0)
        te = t_eval[t_eval <= t_end + 1e-12]
        t0 = time.perf_counter()
        TH, Q, THD, QD = mdl.simulate(th0, q0, thd0, qd0, None, t_end, te)
        wall = time.perf_counter() - t0
        E = np.array([mdl.energy(*s) for s in zip(TH, Q, THD, QD)])
        print(f"  n={n}: zero torque, {t_end} s: E(0) = {E[0]:.9f} J (elastic {mdl.elastic_energy(q0):.3e} J), "
              f"wall {wall:.1f} s ({wall / t_end:.1f} s per simulated s, {mdl.last_nfev} rhs calls)")
        check(f"n={n}: max |E(t) - E(0)| / E(0)", np.max(np.abs(E - E[0])) / E[0], 1e-8)
        check(f"n={n}: max |constraint| (m, rad)", np.max(np.abs(mdl.constraint(TH, Q))), 1e-10)
        if n == 2:
            speed = wall / t_end
    mdl = FlexibleClosedChain(2)
    q0 = np.concatenate([mdl.q_from_tip(b, -0.003) for b in FLEX_BODIES])
    th0 = mdl.joint_angles_from_pose(rho0, q0)
    tau_c = np.array([1.5, -1.0, 0.4, -0.3, 0.8, -1.2])
    TH, Q, THD, QD = mdl.simulate(th0, q0, np.zeros(6), np.zeros(8), lambda t, a, b: tau_c, 1.0, t_eval)
    E = np.array([mdl.energy(*s) for s in zip(TH, Q, THD, QD)])
    W = tau_c @ (TH[-1] - TH[0])
    print(f"  n=2: constant tau {tau_c} N m, 1 s from rest (beams deflected 3 mm): "
          f"E(1) - E(0) = {E[-1] - E[0]:.9f} J, work tau.(theta(1) - theta(0)) = {W:.9f} J")
    check("n=2: |Delta E - W| / W", (E[-1] - E[0] - W) / W, 1e-8)
    check("n=2: max |constraint|", np.max(np.abs(mdl.constraint(TH, Q))), 1e-10)
    # damping: Delta E = - int q_dot^T D q_dot dt
    md = FlexibleClosedChain(2, damping_ratio=0.01)
    q0 = np.concatenate([md.q_from_tip(b, 0.004) for b in FLEX_BODIES])
    th0 = md.joint_angles_from_pose(rho0, q0)
    te = np.linspace(0.0, 0.5, 20001)
    TH, Q, THD, QD = md.simulate(th0, q0, np.zeros(6), np.zeros(8), None, 0.5, te)
    E = np.array([md.energy(*s) for s in zip(TH[::100], Q[::100], THD[::100], QD[::100])])
    Dp = md.damping_matrix()[6:, 6:]
    diss = simpson(np.einsum("ti,ij,tj->t", QD, Dp, QD), x=te)
    print(f"  n=2, zeta = 0.01: E(0) = {E[0]:.6e} J, E(0.5) = {E[-1]:.6e} J, dissipated {diss:.6e} J")
    check("damped: |E(0.5) - E(0) + dissipation| / dissipation", (E[-1] - E[0] + diss) / diss, 1e-6)
    check("damped: energy never increases (max step-to-step rise, J)", max(0.0, np.max(np.diff(E))), 1e-12)
    # integrator accuracy: default tolerances against much tighter ones
    mdl = FlexibleClosedChain(2)
    x0 = mdl.initial_state()
    prof = stretch_torque_profile(1)
    te = np.linspace(0.0, 0.4, 5)
    A1 = mdl.simulate(*x0, prof, 0.4, te)
    A2 = mdl.simulate(*x0, prof, 0.4, te, rtol=1e-13, atol=1e-15)
    check("n=2: 0.4 s of the stretch run, default vs rtol 1e-13: max |theta diff| (rad)",
          np.max(np.abs(A1[0] - A2[0])), 1e-9)

    # ---------------------------------------------------------------- (5) full stretch
    print("\n(5) Full stretch of one arm (stretch_torque_profile), from rest at rho0, undamped")
    for arm in (1, 0):
        prof = stretch_torque_profile(arm)
        j = prof.elbow
        te = np.linspace(0.0, 2.0, 4001)
        tau_t = prof(te)
        print(f"  arm {arm + 1} (stretch_torque_profile({arm})): elbow theta_{j + 1}, peak |tau| per joint "
              f"{np.abs(tau_t).max(0).round(2)} N m")
        for n in (0, 2):
            mdl = FlexibleClosedChain(n)
            x0 = mdl.initial_state()
            t0 = time.perf_counter()
            TH, Q, THD, QD = mdl.simulate(*x0, prof, 2.0, te)
            wall = time.perf_counter() - t0
            el = TH[:, j]
            sg = np.sign(el)
            idx = np.nonzero(sg[1:] != sg[:-1])[0]
            cross = [te[i] - el[i] * (te[i + 1] - te[i]) / (el[i + 1] - el[i]) for i in idx]
            E = np.array([mdl.energy(*s) for s in zip(TH, Q, THD, QD)])
            W = simpson(np.einsum("ti,ti->t", tau_t, THD), x=te)
            # the stretched arm's own 3x3 payload Jacobian (theta columns) passes through singular
            cols = [5, 4, 3] if arm == 1 else [0, 1, 2]
            dets = []
            for k in range(0, len(te), 10):
                x = mdl._x(TH[k], Q[k])
                _, _, Ak, _, _, Jr1, _ = mdl._terms(x, np.zeros(mdl.N))
                Jarm = (Jr1 - Ak) if arm == 1 else Jr1          # rho_arm2 = rho_arm1 - c
                dets.append(np.linalg.det(Jarm[:, cols]))
            dets = np.array(dets)
            print(f"    n={n}: theta_{j + 1} {el[0]:+.4f} -> extreme {el[np.argmax(np.abs(el - el[0]))]:+.4f} "
                  f"-> {el[-1]:+.4f} rad at 2 s; crossings of 0 at t = "
                  f"{', '.join(f'{c:.4f}' for c in cross)} s; arm Jacobian det {dets.max():+.3f} .. "
                  f"{dets.min():+.3f} (changes sign {np.sum(np.diff(np.sign(dets)) != 0)} times); "
                  f"max |q| {np.max(np.abs(Q)) if n else 0.0:.2e} m; wall {wall:.1f} s")
            check(f"n={n}: two crossings of theta_{j + 1} = 0 within 1.5 s", float(not (len(cross) == 2 and
                                                                                    cross[1] < 1.5)), 0)
            check(f"n={n}: max |constraint|", np.max(np.abs(mdl.constraint(TH, Q))), 1e-10)
            check(f"n={n}: |E(2) - E(0) - int tau.theta_dot dt| / int |tau.theta_dot| dt",
                  (E[-1] - E[0] - W) / simpson(np.abs(np.einsum("ti,ti->t", tau_t, THD)), x=te), 1e-8)

    print(f"\nSpeed: n = 2, default tolerances: {speed:.1f} s of wall time per simulated second")
    print(f"Self-test wall time {time.perf_counter() - t_start:.0f} s")
    print("\nALL CHECKS PASSED" if ok_all else "\nSOME CHECKS FAILED")
    if not ok_all:
        raise SystemExit(1)


if __name__ == "__main__":
    _main()
