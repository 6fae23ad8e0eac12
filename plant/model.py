"""The plant's parameters turned into the flat arrays of the compiled kernel.

Both arms are parametrized from their base outwards (the motor convention of testbed.md):
arm 1 = (B1, B2) from joint 1, arm 2 = (B5, B4) from joint 6. Arm 2's bodies have their
Table 1 data relative to the chain-inboard end, the payload side, so each of its rigid parts
is converted with :meth:`RigidPart.reversed` and its sub-body order is reversed: B5 runs
stator (at joint 6), beam, rotor (at joint 5); B4 runs stator (at joint 5), beam, rotor
(at joint 4).

The modal coordinates of the four beams are ordered q_B1, q_B2, q_B5, q_B4 (each arm from its
base outwards); :mod:`plant.chain` and :mod:`plant.arm_terms` turn these arrays into the
compiled kernel's named structures.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .parameters import BeamPart, PlantParameters, RigidPart
from .shapes import BeamModes, beam_modes, quadrature_points
from .testbed import ARM_BODIES

# columns of Model.geometry
L_BASE, L_BEAM, L_FAR, M_BASE, X_BASE, J_BASE, M_FAR, X_FAR, J_FAR = range(9)


@dataclass(frozen=True)
class BodyLayout:
    """One flexible body from its base-side end: base-side rigid part, beam, far-side part."""

    name: str
    base_side: RigidPart
    far_side: RigidPart
    modes: BeamModes


@dataclass(frozen=True)
class Model:
    """The arrays the kernel works on, with the layout that produced them."""

    parameters: PlantParameters
    bodies: tuple[BodyLayout, BodyLayout, BodyLayout, BodyLayout]
    n: int
    geometry: np.ndarray  # (4, 9)
    gauss_s: np.ndarray  # (4, G)
    gauss_m: np.ndarray  # (4, G)
    gauss_phi: np.ndarray  # (4, G, n)
    tip_phi: np.ndarray  # (4, n)
    tip_slope: np.ndarray  # (4, n)
    stiffness: np.ndarray  # (4, n, n)
    damping: np.ndarray  # (4, n, n)
    gauge_curvature: np.ndarray  # (4, 2, n): kappa at the two gauges = row . q
    rotor: np.ndarray  # (2, 3): rotor inertia per arm, joints in arm order
    base: np.ndarray  # (2, 2)
    elbow: np.ndarray  # (2,)
    payload: np.ndarray  # (5,): m, c_x, c_y, J about the mass centre, half length
    wrist_offset: np.ndarray  # (2,): payload axis from wrist i = phi + offset

    @property
    def dof(self) -> int:
        return 3 + 4 * self.n

    @property
    def strain_matrix(self) -> np.ndarray:
        """(4, 2, n): the gauges' surface strains (h/2) kappa of each beam = row . q_beam
        (the plant's strain outputs; readers of recorded strains invert it)."""
        return 0.5 * self.parameters.beam_thickness * self.gauge_curvature

    def elastic_slice(self, body: int) -> slice:
        """Positions of body ``body`` (0..3 = B1, B2, B5, B4) in the plant's z (in every chart)."""
        return slice(3 + body * self.n, 3 + (body + 1) * self.n)


def _layouts(params: PlantParameters) -> list[tuple[str, RigidPart, RigidPart, BeamPart]]:
    out = []
    for arm, names in enumerate(ARM_BODIES):
        for name in names:
            body = params.bodies[name]
            if arm == 0:
                out.append((name, body.rotor, body.stator, body.beam))
            else:
                out.append((name, body.stator.reversed(), body.rotor.reversed(), body.beam.reversed()))
    return out


def build_model(params: PlantParameters) -> Model:
    """Precompute everything configuration-independent: shapes, quadrature, mass data."""
    n = params.modes_per_beam
    g = quadrature_points(n)
    geometry = np.zeros((4, 9))
    gauss_s = np.zeros((4, g))
    gauss_m = np.zeros((4, g))
    gauss_phi = np.zeros((4, g, n))
    tip_phi = np.zeros((4, n))
    tip_slope = np.zeros((4, n))
    stiffness = np.zeros((4, n, n))
    damping = np.zeros((4, n, n))
    gauge_curvature = np.zeros((4, 2, n))
    layouts: list[BodyLayout] = []
    for b, (name, base_side, far_side, beam) in enumerate(_layouts(params)):
        modes = beam_modes(beam.length, beam.mass, beam.bending_stiffness, n, params.damping_ratio)
        layouts.append(BodyLayout(name, base_side, far_side, modes))
        geometry[b] = (base_side.length, beam.length, far_side.length,
                       base_side.mass, base_side.centroid, base_side.centroidal_inertia,
                       far_side.mass, far_side.centroid, far_side.centroidal_inertia)
        if n == 0:
            # a rigid beam: its mass at the same Gauss points, exact for the rigid motion
            points, weights = np.polynomial.legendre.leggauss(g)
            gauss_s[b] = 0.5 * (points + 1.0) * beam.length
            gauss_m[b] = 0.5 * weights * beam.mass
            continue
        s, m = modes.quadrature()
        gauss_s[b], gauss_m[b] = s, m
        gauss_phi[b] = modes.evaluate(s)
        tip_phi[b] = modes.evaluate(np.array([beam.length]))[0]
        tip_slope[b] = modes.evaluate(np.array([beam.length]), 1)[0]
        stiffness[b] = modes.stiffness
        damping[b] = modes.damping
        gauges = np.asarray(params.gauge_fractions) * beam.length
        gauge_curvature[b] = modes.evaluate(gauges, 2)
    p = params.payload
    mass, c_x, c_y, _ = p.body_frame_parameters()
    j_centroid = p.second_moment - (p.first_moment**2 + p.normal_first_moment**2) / p.mass
    inertia = params.rotor_inertia
    return Model(
        parameters=params,
        bodies=(layouts[0], layouts[1], layouts[2], layouts[3]),
        n=n,
        geometry=geometry,
        gauss_s=gauss_s,
        gauss_m=gauss_m,
        gauss_phi=gauss_phi,
        tip_phi=tip_phi,
        tip_slope=tip_slope,
        stiffness=stiffness,
        damping=damping,
        gauge_curvature=gauge_curvature,
        rotor=np.array([[inertia[0], inertia[1], inertia[2]], [inertia[5], inertia[4], inertia[3]]]),
        base=np.array([params.base_joint_1, params.base_joint_6], dtype=float),
        elbow=np.array(params.elbow_signs, dtype=float),
        payload=np.array([mass, c_x / mass, c_y / mass, j_centroid, 0.5 * p.length]),
        # phi is the angle of j4 -> j3; from wrist 3 the payload axis points to j4 (phi + pi)
        wrist_offset=np.array([math.pi, 0.0]),
    )
