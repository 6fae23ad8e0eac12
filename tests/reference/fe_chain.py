"""Independent planar finite-element reference model of the closed two-arm chain.

This module is a test reference: it is written from the system definition
(``/work/shared/testbed.md``) alone and shares no code with the production plant.
It computes the natural frequencies of the closed chain

    B0 -j1- B1 -j2- B2 -j3- B3 -j4- B4 -j5- B5 -j6- B0      (B0 = ground)

linearized at rest about an undeformed configuration.

Model
-----
* Geometry.  Joint 1 is at world (0, 0), joint 6 at (-0.600, 0).  The payload pose
  rho = (x, y, phi) fixes joints 3 and 4 (midpoint (x, y), joint 4 -> joint 3 along
  angle phi, 0.598 m apart).  The elbows j2 and j5 follow from planar two-link inverse
  kinematics with the body lengths as link lengths, elbows pointing outwards (arm 1's
  elbow on the clockwise side of its shoulder->wrist line, arm 2's on the
  counter-clockwise side; this rule is invariant under a rotation of the whole scene).
* Flexible bodies B1, B2, B4, B5.  Each is a straight line from its chain-inboard joint
  (B1: j1, B2: j2, B4: j4, B5: j5) to its outboard joint, made of a rigid rotor, a
  uniform Euler-Bernoulli beam (EI = 39.3 N m^2, mass per length m/l of its Table 1
  row) and a rigid stator, end to end.  Table 1's m, c, J are about each sub-body's
  inboard end, c along the body axis pointing outboard.  The rotor is rigidly clamped
  to the first beam node (it moves with that node's displacement and slope), the
  stator to the last one, and the joints sit on the far ends of the rigid parts.
* Beam elements.  2-node planar frame elements with DOFs (u_x, u_y, theta) per node in
  world axes: Hermite-cubic bending with consistent mass (no shear, no rotary inertia of
  the cross-section) and linear axial shape functions for the axial inertia.  The beams
  are axially inextensible: by default each element's elongation e . (u_b - u_a) is
  constrained to zero exactly; optionally a penalty axial stiffness EA is used instead
  (used only to cross-check the constraint).  Rigid axial motion of a beam carries its
  full mass.
* Payload B3.  Rigid body with one node at joint 3: m = 15.7 kg, first moment
  4.670 kg m and J = 1.950 kg m^2 about joint 3 along the axis joint 3 -> joint 4.
* Joints.  Revolute.  "locked": both sides share translation and rotation (a rigid
  connection; shoulders clamped to ground).  "free": both sides share the translation
  only, and the rotor inertia I_r of Table 2 acts on the relative rotation
  (kinetic energy 1/2 I_r (dtheta_side2 - dtheta_side1)^2; shoulders relative to ground).
  Joints 1 and 6 are pinned to ground.  No gravity, no damping, and no prestress (at rest
  the undeformed chain carries no load), hence no geometric stiffness.
* Solution.  All constraints are collected in a matrix C; with an orthonormal null-space
  basis N of C (column-pivoted QR of C^T, rank-checked) the reduced matrices
  K_r = N^T K N and M_r = N^T M N give the generalized symmetric eigenproblem, solved by
  ``scipy.linalg.eigh`` in shift-inverted form M_r x = mu (K_r + sigma M_r) x,
  lambda = 1/mu - sigma (sigma = 0 when locked), so that the lowest frequencies are
  accurate to round-off relative to themselves, independent of the mesh's highest
  frequency.  With free joints the chain keeps exactly 3 mechanism (zero-frequency)
  modes (5 moving bodies x 3 - 6 joints x 2), which are checked to be ~0 and dropped.

Units are SI throughout (m, kg, s, rad); frequencies are returned in Hz.
Run this file to print its self-checks.  One call at the default mesh takes about 10 ms
with single-threaded BLAS (``OPENBLAS_NUM_THREADS=1``); multi-threaded BLAS on a busy
machine can be much slower for these small dense matrices.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import scipy.linalg

__all__ = [
    "BENDING_STIFFNESS",
    "BODIES",
    "PAYLOAD",
    "ROTOR_INERTIA",
    "chain_joint_positions",
    "closed_chain_frequencies",
    "converged_frequencies",
]

# ----------------------------------------------------------------------------------------
# System data (testbed.md; Table 1 with the corrected B4/B5 beam rows, Table 2)
# ----------------------------------------------------------------------------------------

BENDING_STIFFNESS = 39.3  # EI, N m^2

BASE_J1 = (0.0, 0.0)
BASE_J6 = (-0.600, 0.0)
PAYLOAD_JOINT_DISTANCE = 0.598  # m, joint 3 to joint 4

#: Lumped rotor inertias of Table 2 (kg m^2), joints 1..6, on the relative joint rate.
ROTOR_INERTIA = (0.128, 0.150, 0.0161, 0.0161, 0.307, 0.128)


@dataclass(frozen=True)
class RigidPart:
    """Rigid sub-body: length l, mass m, first moment c and second moment J about its
    inboard end, c along the body axis pointing away from that end."""

    length: float
    mass: float
    first_moment: float
    second_moment: float

    def __post_init__(self) -> None:
        if self.mass <= 0.0 or self.length <= 0.0:
            raise ValueError(f"mass {self.mass} and length {self.length} must be positive")
        offset = self.first_moment / self.mass
        if not 0.0 <= offset <= self.length:
            raise ValueError(f"c/m = {offset} outside [0, l = {self.length}]")
        if self.second_moment < self.first_moment**2 / self.mass:
            raise ValueError(
                f"J = {self.second_moment} < c^2/m = {self.first_moment**2 / self.mass}:"
                " negative centroidal inertia"
            )

    @property
    def centre_offset(self) -> float:
        """Distance of the centre of mass from the inboard end along the axis."""
        return self.first_moment / self.mass

    @property
    def centroidal_inertia(self) -> float:
        """Moment of inertia about the centre of mass, J - c^2/m."""
        return self.second_moment - self.first_moment**2 / self.mass


@dataclass(frozen=True)
class FlexibleBody:
    """Rotor (rigid) + uniform Euler-Bernoulli beam + stator (rigid), inboard to outboard."""

    rotor: RigidPart
    beam_length: float
    beam_mass: float
    stator: RigidPart

    @property
    def length(self) -> float:
        """Body length = sum of the three sub-body lengths."""
        return self.rotor.length + self.beam_length + self.stator.length

    @property
    def mass_per_length(self) -> float:
        return self.beam_mass / self.beam_length

    @property
    def total_mass(self) -> float:
        return self.rotor.mass + self.beam_mass + self.stator.mass


def _g(value_g: float) -> float:
    """Table 1 gives c in g m and J in g m^2; convert to kg m and kg m^2."""
    return value_g * 1e-3


#: Table 1 (corrected B4/B5 beam rows); lengths m, masses kg.
BODIES = {
    "B1": FlexibleBody(
        rotor=RigidPart(0.037, 2.66, _g(1.84), _g(0.23)),
        beam_length=0.406,
        beam_mass=0.20,
        stator=RigidPart(0.062, 1.92, _g(112.0), _g(8.43)),
    ),
    "B2": FlexibleBody(
        rotor=RigidPart(0.082, 1.80, _g(15.8), _g(2.19)),
        beam_length=0.360,
        beam_mass=0.18,
        stator=RigidPart(0.067, 0.93, _g(54.6), _g(4.15)),
    ),
    "B4": FlexibleBody(
        rotor=RigidPart(0.067, 0.93, _g(7.99), _g(1.02)),
        beam_length=0.327,
        beam_mass=0.16,  # corrected (printed 0.19)
        stator=RigidPart(0.112, 2.10, _g(206.0), _g(24.3)),
    ),
    "B5": FlexibleBody(
        rotor=RigidPart(0.077, 2.23, _g(10.2), _g(3.26)),
        beam_length=0.390,
        beam_mass=0.19,  # corrected (printed 0.16)
        stator=RigidPart(0.037, 2.53, _g(92.5), _g(131.0)),
    ),
}

#: Payload B3 about joint 3, axis joint 3 -> joint 4.
PAYLOAD = RigidPart(PAYLOAD_JOINT_DISTANCE, 15.7, 4.670, 1.950)

_JOINT_MODES = ("locked", "free")
_MECHANISM_DOF_FREE = 3
_SHIFT = (2.0 * math.pi * 1.0) ** 2  # (rad/s)^2, spectral shift for the free chain
_ZERO_TOL = 1e-6  # |lambda_zero| / lambda_first_elastic accepted as "zero"


# ----------------------------------------------------------------------------------------
# Geometry
# ----------------------------------------------------------------------------------------


def _rot(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s], [s, c]])


def _perp(v: np.ndarray) -> np.ndarray:
    """v rotated by +90 degrees."""
    return np.array([-v[1], v[0]])


def _elbow(shoulder: np.ndarray, wrist: np.ndarray, l_shoulder: float, l_wrist: float,
           clockwise_side: bool) -> np.ndarray:
    """Planar two-link inverse kinematics: elbow position for links of lengths
    l_shoulder (shoulder-elbow) and l_wrist (elbow-wrist); the elbow lies on the clockwise
    (right-hand) side of the shoulder->wrist line if ``clockwise_side``."""
    d_vec = wrist - shoulder
    d = float(np.hypot(*d_vec))
    if not abs(l_shoulder - l_wrist) < d < l_shoulder + l_wrist:
        raise ValueError(f"wrist at distance {d:.4f} m from the shoulder is out of reach")
    u = d_vec / d
    a = (l_shoulder**2 - l_wrist**2 + d**2) / (2.0 * d)
    h = math.sqrt(max(l_shoulder**2 - a**2, 0.0))
    side = -1.0 if clockwise_side else 1.0
    return shoulder + a * u + side * h * _perp(u)


def chain_joint_positions(payload_pose=(-0.300, 0.900, 0.0), rotation: float = 0.0
                          ) -> dict[str, np.ndarray]:
    """World positions of joints j1..j6 at the undeformed configuration.

    ``rotation`` (rad) rotates the whole scene (bases and payload pose) about the origin.
    """
    x, y, phi = (float(v) for v in payload_pose)
    r = _rot(rotation)
    centre = r @ np.array([x, y])
    axis43 = np.array([math.cos(phi + rotation), math.sin(phi + rotation)])  # j4 -> j3
    j1 = r @ np.array(BASE_J1, dtype=float)
    j6 = r @ np.array(BASE_J6, dtype=float)
    j3 = centre + 0.5 * PAYLOAD_JOINT_DISTANCE * axis43
    j4 = centre - 0.5 * PAYLOAD_JOINT_DISTANCE * axis43
    j2 = _elbow(j1, j3, BODIES["B1"].length, BODIES["B2"].length, clockwise_side=True)
    j5 = _elbow(j6, j4, BODIES["B5"].length, BODIES["B4"].length, clockwise_side=False)
    return {"j1": j1, "j2": j2, "j3": j3, "j4": j4, "j5": j5, "j6": j6}


# ----------------------------------------------------------------------------------------
# Finite-element assembly
# ----------------------------------------------------------------------------------------


class _Assembly:
    """Dense assembly of a planar structure whose nodes carry (u_x, u_y, theta) in world
    axes, with linear constraint rows collected for a null-space reduction."""

    def __init__(self, node_xy: list[np.ndarray]):
        self.xy = [np.asarray(p, dtype=float) for p in node_xy]
        self.n = 3 * len(self.xy)
        self.K = np.zeros((self.n, self.n))
        self.M = np.zeros((self.n, self.n))
        self._rows: list[np.ndarray] = []

    def point_map(self, node: int, point: np.ndarray) -> np.ndarray:
        """3 x n map from the DOFs to (dx, dy, dtheta) of a point rigidly attached to
        ``node`` (small rotations: dp = du + theta * perp(point - node))."""
        t = np.zeros((3, self.n))
        r = np.asarray(point, dtype=float) - self.xy[node]
        t[0, 3 * node] = 1.0
        t[1, 3 * node + 1] = 1.0
        t[:2, 3 * node + 2] = _perp(r)
        t[2, 3 * node + 2] = 1.0
        return t

    def add_rigid_mass(self, node: int, centre: np.ndarray, mass: float,
                       centroidal_inertia: float) -> None:
        """Rigid body with its centre of mass at ``centre``, clamped to ``node``."""
        t = self.point_map(node, centre)
        self.M += t.T @ np.diag([mass, mass, centroidal_inertia]) @ t

    def add_beam_element(self, a: int, b: int, ei: float, mu: float,
                         ea: float | None = None) -> None:
        """Euler-Bernoulli frame element between nodes a and b (mass per length mu)."""
        d = self.xy[b] - self.xy[a]
        h = float(np.hypot(*d))
        e = d / h
        n = _perp(e)
        idx = np.r_[3 * a:3 * a + 3, 3 * b:3 * b + 3]
        # local (u1, w1, th1, u2, w2, th2) = T @ global (ux1, uy1, th1, ux2, uy2, th2)
        t = np.zeros((6, 6))
        for k in (0, 3):
            t[k, k:k + 2] = e
            t[k + 1, k:k + 2] = n
            t[k + 2, k + 2] = 1.0
        bend = [1, 2, 4, 5]
        axial = [0, 3]
        k_loc = np.zeros((6, 6))
        k_loc[np.ix_(bend, bend)] = ei / h**3 * np.array([
            [12.0, 6 * h, -12.0, 6 * h],
            [6 * h, 4 * h**2, -6 * h, 2 * h**2],
            [-12.0, -6 * h, 12.0, -6 * h],
            [6 * h, 2 * h**2, -6 * h, 4 * h**2],
        ])
        m_loc = np.zeros((6, 6))
        m_loc[np.ix_(bend, bend)] = mu * h / 420.0 * np.array([
            [156.0, 22 * h, 54.0, -13 * h],
            [22 * h, 4 * h**2, 13 * h, -3 * h**2],
            [54.0, 13 * h, 156.0, -22 * h],
            [-13 * h, -3 * h**2, -22 * h, 4 * h**2],
        ])
        m_loc[np.ix_(axial, axial)] = mu * h / 6.0 * np.array([[2.0, 1.0], [1.0, 2.0]])
        if ea is not None:
            k_loc[np.ix_(axial, axial)] = ea / h * np.array([[1.0, -1.0], [-1.0, 1.0]])
        self.K[np.ix_(idx, idx)] += t.T @ k_loc @ t
        self.M[np.ix_(idx, idx)] += t.T @ m_loc @ t
        if ea is None:  # inextensible: e . (u_b - u_a) = 0
            row = np.zeros(self.n)
            row[3 * a:3 * a + 2] = -e
            row[3 * b:3 * b + 2] = e
            self._rows.append(row)

    def constrain(self, rows: np.ndarray) -> None:
        """Add constraint rows (rows @ q = 0)."""
        self._rows.extend(np.atleast_2d(rows))

    def reduced(self) -> tuple[np.ndarray, np.ndarray]:
        """(N^T K N, N^T M N) with N an orthonormal basis of the constraints' null space.

        N comes from a column-pivoted QR factorization of C^T (C = all constraint rows);
        raises if the constraints are not independent (a singular configuration)."""
        if not self._rows:
            return self.K.copy(), self.M.copy()
        c = np.vstack(self._rows)
        rank = c.shape[0]
        q, r, _ = scipy.linalg.qr(c.T, pivoting=True)
        diag = np.abs(np.diag(r))
        if rank > self.n or diag[-1] <= 1e-10 * diag[0]:
            raise ValueError(
                f"{rank} constraints on {self.n} DOFs are dependent"
                f" (|R_rr|/|R_11| = {diag[-1] / diag[0]:.1e}): singular configuration?"
            )
        basis = q[:, rank:]
        k_r = basis.T @ self.K @ basis
        m_r = basis.T @ self.M @ basis
        return 0.5 * (k_r + k_r.T), 0.5 * (m_r + m_r.T)


def _build_chain(joints: str, payload_pose, elements_per_beam: int, rotation: float,
                 axial_stiffness: float | None) -> _Assembly:
    """Assemble mass, stiffness and constraints of the closed chain."""
    pos = chain_joint_positions(payload_pose, rotation)
    # (body, inboard joint, outboard joint) in chain order; arm 2 is inboard at the payload
    layout = (("B1", "j1", "j2"), ("B2", "j2", "j3"), ("B4", "j4", "j5"), ("B5", "j5", "j6"))
    ne = elements_per_beam

    nodes: list[np.ndarray] = []
    body_nodes: dict[str, list[int]] = {}
    for name, j_in, j_out in layout:
        body = BODIES[name]
        p_in, p_out = pos[j_in], pos[j_out]
        length = float(np.hypot(*(p_out - p_in)))
        if abs(length - body.length) > 1e-9:
            raise RuntimeError(f"{name}: joint distance {length} != body length {body.length}")
        e = (p_out - p_in) / length
        start = len(nodes)
        for k in range(ne + 1):
            nodes.append(p_in + e * (body.rotor.length + body.beam_length * k / ne))
        body_nodes[name] = list(range(start, start + ne + 1))
    payload_node = len(nodes)
    nodes.append(pos["j3"].copy())

    asm = _Assembly(nodes)
    maps: dict[tuple[str, str], np.ndarray] = {}
    for name, j_in, j_out in layout:
        body = BODIES[name]
        p_in, p_out = pos[j_in], pos[j_out]
        e = (p_out - p_in) / body.length
        ids = body_nodes[name]
        for a, b in zip(ids[:-1], ids[1:]):
            asm.add_beam_element(a, b, BENDING_STIFFNESS, body.mass_per_length,
                                 axial_stiffness)
        rotor, stator = body.rotor, body.stator
        asm.add_rigid_mass(ids[0], p_in + e * rotor.centre_offset, rotor.mass,
                           rotor.centroidal_inertia)
        stator_start = rotor.length + body.beam_length
        asm.add_rigid_mass(ids[-1], p_in + e * (stator_start + stator.centre_offset),
                           stator.mass, stator.centroidal_inertia)
        maps[(name, j_in)] = asm.point_map(ids[0], p_in)
        maps[(name, j_out)] = asm.point_map(ids[-1], p_out)

    e34 = (pos["j4"] - pos["j3"]) / PAYLOAD_JOINT_DISTANCE
    asm.add_rigid_mass(payload_node, pos["j3"] + e34 * PAYLOAD.centre_offset, PAYLOAD.mass,
                       PAYLOAD.centroidal_inertia)
    maps[("B3", "j3")] = asm.point_map(payload_node, pos["j3"])
    maps[("B3", "j4")] = asm.point_map(payload_node, pos["j4"])
    ground = np.zeros((3, asm.n))

    # joint: (side nearer ground-start of the chain, side farther along the chain)
    sides = {
        "j1": (ground, maps[("B1", "j1")]),
        "j2": (maps[("B1", "j2")], maps[("B2", "j2")]),
        "j3": (maps[("B2", "j3")], maps[("B3", "j3")]),
        "j4": (maps[("B3", "j4")], maps[("B4", "j4")]),
        "j5": (maps[("B4", "j5")], maps[("B5", "j5")]),
        "j6": (maps[("B5", "j6")], ground),
    }
    for k, (joint, (side_a, side_b)) in enumerate(sides.items()):
        rel = side_b - side_a
        asm.constrain(rel[:2])  # shared joint point (pinned to ground at j1, j6)
        if joints == "locked":
            asm.constrain(rel[2])
        else:  # hinge with rotor inertia on the relative rotation
            asm.M += ROTOR_INERTIA[k] * np.outer(rel[2], rel[2])
    return asm


# ----------------------------------------------------------------------------------------
# Public API
# ----------------------------------------------------------------------------------------


def _to_hz(eigenvalues: np.ndarray) -> np.ndarray:
    return np.sqrt(np.clip(eigenvalues, 0.0, None)) / (2.0 * math.pi)


def closed_chain_frequencies(joints: str, payload_pose=(-0.300, 0.900, 0.0),
                             elements_per_beam: int = 16, count: int = 6, *,
                             rotation: float = 0.0,
                             axial_stiffness: float | None = None) -> np.ndarray:
    """Lowest ``count`` NON-ZERO natural frequencies in Hz (ascending) of the chain
    linearized at rest at the configuration where the payload pose rho = (x, y, phi) is
    ``payload_pose``, beams undeformed.

    joints = "locked": all six joint rotations rigidly locked (relative rotation zero);
    "free": joints are hinges and the rotor inertia of Table 2 acts on each joint's
    RELATIVE rotation rate (shoulders j1, j6 relative to ground).  With joints free the
    chain has exactly 3 rigid-body (mechanism) zero frequencies; the 3 lowest eigenvalues
    are checked to be ~0 and dropped.

    Keyword-only extras: ``rotation`` (rad) rotates the whole scene about the origin (the
    result must not change); ``axial_stiffness`` replaces the exact inextensibility
    constraint by a penalty EA (N) for cross-checks.
    """
    if joints not in _JOINT_MODES:
        raise ValueError(f"joints must be one of {_JOINT_MODES}, got {joints!r}")
    if int(elements_per_beam) != elements_per_beam or elements_per_beam < 1:
        raise ValueError(
            f"elements_per_beam must be a positive integer, got {elements_per_beam}")
    if int(count) != count or count < 1:
        raise ValueError(f"count must be a positive integer, got {count}")
    asm = _build_chain(joints, payload_pose, int(elements_per_beam), rotation, axial_stiffness)
    k_r, m_r = asm.reduced()
    n_zero = _MECHANISM_DOF_FREE if joints == "free" else 0
    n = k_r.shape[0]
    if n < n_zero + count:
        raise ValueError(f"model has only {n - n_zero} elastic modes, asked {count}")
    # Shift-inverted form M x = mu (K + sigma M) x, mu = 1/(lambda + sigma): the wanted
    # lowest lambda are the largest mu, computed to round-off relative to themselves
    # rather than to the (mesh-dependent, huge) largest lambda of the model.
    sigma = _SHIFT if n_zero else 0.0
    mu = scipy.linalg.eigh(m_r, k_r + sigma * m_r, eigvals_only=True,
                           subset_by_index=[n - n_zero - count, n - 1])
    lam = 1.0 / mu[::-1] - sigma  # ascending
    tol = _ZERO_TOL * lam[n_zero]
    if np.any(np.abs(lam[:n_zero]) > tol):
        raise RuntimeError(f"expected {n_zero} zero eigenvalues, got {lam[:n_zero]}")
    if lam[n_zero] <= _ZERO_TOL * lam[-1]:
        raise RuntimeError(f"more than {n_zero} zero eigenvalues: {lam}")
    return _to_hz(lam[n_zero:])


def converged_frequencies(joints: str, payload_pose=(-0.300, 0.900, 0.0), count: int = 6,
                          *, rotation: float = 0.0, rtol: float = 1e-5,
                          meshes=(4, 8, 16, 32, 64)) -> np.ndarray:
    """Refine the mesh (elements per beam from ``meshes``) until the lowest ``count``
    frequencies change by less than ``rtol`` relative between successive meshes; return
    the finest result."""
    previous = None
    for ne in meshes:
        f = closed_chain_frequencies(joints, payload_pose, ne, count, rotation=rotation)
        if previous is not None and np.max(np.abs(f - previous) / f) < rtol:
            return f
        previous = f
    raise RuntimeError(f"not converged to rtol={rtol} with meshes {tuple(meshes)}")


# ----------------------------------------------------------------------------------------
# Self checks
# ----------------------------------------------------------------------------------------


def _cantilever_frequencies(length: float, mu: float, ei: float, elements: int,
                            angle: float = 0.0, count: int = 2) -> np.ndarray:
    """Clamped-free beam built from the same elements (axis at ``angle`` to world x)."""
    e = np.array([math.cos(angle), math.sin(angle)])
    asm = _Assembly([e * length * k / elements for k in range(elements + 1)])
    for k in range(elements):
        asm.add_beam_element(k, k + 1, ei, mu)
    asm.constrain(asm.point_map(0, asm.xy[0]))
    k_r, m_r = asm.reduced()
    mu = scipy.linalg.eigh(m_r, k_r, eigvals_only=True)[::-1]
    return _to_hz(1.0 / mu[:count])


def _joint_angles_deg(pos: dict[str, np.ndarray]) -> dict[str, float]:
    """Motor-convention joint angles of testbed.md (each arm from its base outwards)."""
    def ang(v: np.ndarray) -> float:
        return math.atan2(v[1], v[0])

    def wrap(a: float) -> float:
        return math.degrees((a + math.pi) % (2 * math.pi) - math.pi)

    a1, a2 = ang(pos["j2"] - pos["j1"]), ang(pos["j3"] - pos["j2"])
    a6, a5 = ang(pos["j5"] - pos["j6"]), ang(pos["j4"] - pos["j5"])
    return {
        "theta_1": wrap(a1),
        "theta_2": wrap(a2 - a1),
        "theta_3": wrap(ang(pos["j4"] - pos["j3"]) - a2),
        "theta_6": wrap(a6),
        "theta_5": wrap(a5 - a6),
        "theta_4": wrap(ang(pos["j3"] - pos["j4"]) - a5),
    }


def _main() -> None:
    np.set_printoptions(precision=6, suppress=True, linewidth=120)

    print("== geometry at rho = (-0.300, 0.900, 0) ==")
    pos = chain_joint_positions()
    for name, p in pos.items():
        print(f"  {name}: ({p[0]: .4f}, {p[1]: .4f})")
    expected = {"theta_1": 62.516, "theta_2": 54.860, "theta_3": 62.623,
                "theta_6": 116.984, "theta_5": -53.979, "theta_4": -63.005}
    for key, value in _joint_angles_deg(pos).items():
        print(f"  {key} = {value:9.3f} deg (testbed.md {expected[key]:9.3f})")
        assert abs(value - expected[key]) < 2e-3, key

    print("== mass check (rigid translation of the unconstrained model) ==")
    asm = _build_chain("free", (-0.3, 0.9, 0.0), 8, 0.0, None)
    shift = np.zeros(asm.n)
    shift[0::3] = 1.0
    total = sum(b.total_mass for b in BODIES.values()) + PAYLOAD.mass
    print(f"  x-translation mass {shift @ asm.M @ shift:.6f} kg, expected {total:.6f} kg")
    assert abs(shift @ asm.M @ shift - total) < 1e-10

    print("== (1) cantilever check (B1 beam stock, axis at 30 deg) ==")
    length, mu = BODIES["B1"].beam_length, BODIES["B1"].mass_per_length
    beta_l = (1.8751040687, 4.6940911330)
    exact = np.array([b**2 / (2 * math.pi) * math.sqrt(BENDING_STIFFNESS / (mu * length**4))
                      for b in beta_l])
    for ne in (2, 4, 8, 16):
        f = _cantilever_frequencies(length, mu, BENDING_STIFFNESS, ne, math.radians(30.0))
        err = ", ".join(f"{v:.1e}" for v in (f - exact) / exact)
        print(f"  {ne:3d} elements: {f} Hz, rel. error [{err}]")
    f = _cantilever_frequencies(length, mu, BENDING_STIFFNESS, 16, math.radians(30.0))
    print(f"  classical 1.8751^2 sqrt(EI/(mu L^4))/2pi = {exact[0]:.6f} Hz (2nd {exact[1]:.6f})")
    assert abs(f[0] - exact[0]) / exact[0] < 1e-6 and abs(f[1] - exact[1]) / exact[1] < 1e-5

    for joints in _JOINT_MODES:
        print(f"== (2) mesh convergence, joints {joints} ==")
        previous = None
        for ne in (2, 4, 8, 16, 32, 64, 128):
            f = closed_chain_frequencies(joints, elements_per_beam=ne)
            change = ("" if previous is None else
                      f"  max rel change {np.max(np.abs(f - previous) / f):.2e}")
            print(f"  {ne:3d} el/beam: {f}{change}")
            previous = f
        conv = converged_frequencies(joints)
        print(f"  converged: {conv}")

    print("== (3) rotation invariance ==")
    base = {j: closed_chain_frequencies(j) for j in _JOINT_MODES}
    for angle in (0.7, -2.1, math.pi):
        for j in _JOINT_MODES:
            f = closed_chain_frequencies(j, rotation=angle)
            dev = np.max(np.abs(f - base[j]) / base[j])
            print(f"  rotation {angle:+.4f} rad, {j:6s}: max rel deviation {dev:.2e}")
            assert dev < 1e-9

    print("== axial penalty cross-check (EA penalty vs exact inextensibility) ==")
    for j in _JOINT_MODES:
        for ea in (1e8, 1e9, 1e10):
            f_lo = closed_chain_frequencies(j, axial_stiffness=ea)
            f_hi = closed_chain_frequencies(j, axial_stiffness=10 * ea)
            change = np.max(np.abs(f_hi - f_lo) / f_hi)
            print(f"  {j:6s} EA {ea:.0e} -> {10 * ea:.0e}: max rel change {change:.2e}"
                  f" (< 1e-4 wanted); vs exact constraint"
                  f" {np.max(np.abs(f_hi - base[j]) / base[j]):.2e}")
            if ea >= 1e9:
                assert change < 1e-4

    print("== result: lowest six non-zero frequencies at rho = (-0.300, 0.900, 0), 16 el/beam ==")
    for j in _JOINT_MODES:
        t0 = time.perf_counter()
        f = closed_chain_frequencies(j)
        dt = time.perf_counter() - t0
        print(f"  {j:6s}: {np.array2string(f, precision=6)} Hz   ({dt * 1e3:.1f} ms per call)")


if __name__ == "__main__":
    _main()
