"""Parameter objects of the plant: mass data, geometry, modelling choices, validation.

Every m, c, J of a sub-body is relative to its *chain-inboard* attachment point (the paper's
Table 1 convention, testbed.md "Topology"), c and J about that point along / normal to the
body axis. :meth:`RigidPart.reversed` converts to the other end, as the plant needs for arm 2,
which it parametrizes from its base outwards.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from .errors import MassDataError, ParameterError

# A homogeneous beam has c = m l / 2 and J = m l^2 / 3; Table 1 rounds to about 1 %.
HOMOGENEOUS_BEAM_TOLERANCE = 0.02


@dataclass(frozen=True)
class RigidPart:
    """A rigid sub-body: length l, mass m, first moment c and second moment J (SI units)."""

    length: float
    mass: float
    first_moment: float
    second_moment: float

    def reversed(self) -> RigidPart:
        """The same part described from its other end: c' = m l - c, J' = J - 2 c l + m l^2."""
        l, m, c, j = self.length, self.mass, self.first_moment, self.second_moment
        return RigidPart(l, m, m * l - c, j - 2.0 * c * l + m * l * l)

    @property
    def centroid(self) -> float:
        """Distance of the mass centre from the reference end, c / m."""
        return self.first_moment / self.mass

    @property
    def centroidal_inertia(self) -> float:
        """Second moment about the mass centre, J - c^2 / m."""
        return self.second_moment - self.first_moment**2 / self.mass


@dataclass(frozen=True)
class BeamPart(RigidPart):
    """A homogeneous Euler-Bernoulli beam bending in the plane: mass data plus EI."""

    bending_stiffness: float = 39.3

    def reversed(self) -> BeamPart:
        r = RigidPart.reversed(self)
        return dataclasses.replace(self, first_moment=r.first_moment, second_moment=r.second_moment)


@dataclass(frozen=True)
class FlexibleBody:
    """Rotor, beam and stator laid end to end, in chain-inboard to outboard order."""

    name: str
    rotor: RigidPart
    beam: BeamPart
    stator: RigidPart

    @property
    def length(self) -> float:
        return self.rotor.length + self.beam.length + self.stator.length


@dataclass(frozen=True)
class Payload:
    """The rigid payload B3, data about joint 3 along the axis from joint 3 to joint 4.

    ``normal_first_moment`` is the first moment normal to that axis (zero in Table 1).
    """

    length: float
    mass: float
    first_moment: float
    second_moment: float
    normal_first_moment: float = 0.0

    def body_frame_parameters(self) -> tuple[float, float, float, float]:
        """a = (m, c_x, c_y, J_zz) in the payload frame (origin at the midpoint of joints 3
        and 4, x axis from joint 4 to joint 3), as the controller's regressor uses them."""
        m, half = self.mass, 0.5 * self.length
        c_x = m * half - self.first_moment
        # the frame's y axis is the j3->j4 axis' normal rotated by pi: c_y flips sign
        c_y = -self.normal_first_moment
        j_centroid = self.second_moment - (self.first_moment**2 + self.normal_first_moment**2) / m
        j_zz = j_centroid + (c_x**2 + c_y**2) / m
        return (m, c_x, c_y, j_zz)


def _field_problems(where: str, part: RigidPart) -> list[str]:
    problems = []
    for name in ("length", "mass"):
        value = getattr(part, name)
        if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0.0):
            problems.append(f"{where}.{name} = {value!r}: must be a finite number > 0")
    if problems:
        return problems
    m, c, j, l = part.mass, part.first_moment, part.second_moment, part.length
    if not (0.0 <= c / m <= l):
        problems.append(f"{where}.first_moment = {c!r} kg m: c/m = {c / m:.6g} m must lie in "
                        f"[0, {l:g}] m (the mass centre inside the part)")
    if not j >= c * c / m:
        problems.append(f"{where}.second_moment = {j!r} kg m^2: must be >= c^2/m = "
                        f"{c * c / m:.6g} kg m^2 (non-negative centroidal inertia)")
    return problems


def _beam_problems(where: str, beam: BeamPart) -> list[str]:
    problems = _field_problems(where, beam)
    ei = beam.bending_stiffness
    if not (math.isfinite(ei) and ei > 0.0):
        problems.append(f"{where}.bending_stiffness = {ei!r} N m^2: must be a finite number > 0")
    if problems:
        return problems
    m, l = beam.mass, beam.length
    for name, value, homogeneous in (("first_moment", beam.first_moment, m * l / 2.0),
                                     ("second_moment", beam.second_moment, m * l * l / 3.0)):
        if abs(value - homogeneous) > HOMOGENEOUS_BEAM_TOLERANCE * homogeneous:
            problems.append(f"{where}.{name} = {value!r}: a homogeneous beam of m = {m:g} kg, "
                            f"l = {l:g} m needs {homogeneous:.6g} (within "
                            f"{HOMOGENEOUS_BEAM_TOLERANCE:.0%})")
    return problems


@dataclass(frozen=True)
class PlantParameters:
    """Everything the plant model needs, overridable in one place.

    ``bodies`` maps "B1", "B2", "B4", "B5" to their Table 1 data; ``rotor_inertia`` holds
    Table 2 for joints 1..6. ``modes_per_beam`` = 0 gives the rigid model. Integration
    tolerances ``rtol`` / ``atol_position`` / ``atol_velocity`` control the plant's
    error-controlled integrator (absolute tolerances in m or rad, m/s or rad/s);
    ``exponential_step`` lets it try each held-torque interval as one exponential step first
    (:mod:`plant.exponential`; off: the Rosenbrock-W method alone, as before).
    ``joint_limits`` (off by default): six (lower, upper) pairs of joint angles in rad (joints
    1..6, within [-pi, pi]) where stiff spring-damper end stops (``joint_stop_stiffness``
    N m/rad, ``joint_stop_damping`` N m s/rad) push back.
    """

    bodies: Mapping[str, FlexibleBody]
    payload: Payload
    rotor_inertia: tuple[float, float, float, float, float, float]
    base_joint_1: tuple[float, float]
    base_joint_6: tuple[float, float]
    initial_payload_pose: tuple[float, float, float]
    elbow_signs: tuple[float, float] = (1.0, -1.0)
    modes_per_beam: int = 2
    damping_ratio: float = 0.01
    beam_thickness: float = 0.006
    gauge_fractions: tuple[float, float] = (0.10, 0.50)
    rtol: float = 1e-6
    atol_position: float = 1e-8
    atol_velocity: float = 1e-6
    exponential_step: bool = True
    joint_limits: tuple[tuple[float, float], ...] | None = None
    joint_stop_stiffness: float = 1e4
    joint_stop_damping: float = 20.0
    max_modes_per_beam: int = field(default=8, repr=False)

    def __post_init__(self) -> None:
        self.validate()

    # -- construction helpers -------------------------------------------------------------
    def replace(self, **changes: Any) -> PlantParameters:
        return dataclasses.replace(self, **changes)

    def with_values(self, values: Mapping[str, float]) -> PlantParameters:
        """Override fields by dotted path, e.g. ``{"B4.beam.mass": 0.16, "payload.mass": 20}``.

        Paths: ``<body>.<rotor|beam|stator>.<field>``, ``payload.<field>``,
        ``rotor_inertia.<joint 1..6>``, or a top-level field name.
        """
        params = self
        for path, value in values.items():
            params = params._with_value(path, value)
        return params

    def _with_value(self, path: str, value: Any) -> PlantParameters:
        parts = path.split(".")
        if parts[0] in self.bodies and len(parts) == 3:
            body = self.bodies[parts[0]]
            if parts[1] not in ("rotor", "beam", "stator"):
                raise ParameterError(f"unknown sub-body {parts[1]!r} in {path!r}: "
                                     "expected rotor, beam or stator")
            sub = getattr(body, parts[1])
            _check_field(sub, parts[2], path)
            new_body = dataclasses.replace(body, **{parts[1]: dataclasses.replace(sub, **{parts[2]: value})})
            return self.replace(bodies={**self.bodies, parts[0]: new_body})
        if parts[0] == "payload" and len(parts) == 2:
            _check_field(self.payload, parts[1], path)
            return self.replace(payload=dataclasses.replace(self.payload, **{parts[1]: value}))
        if parts[0] == "rotor_inertia" and len(parts) == 2:
            joint = int(parts[1])
            if joint not in range(1, 7):
                raise ParameterError(f"joint {joint} in {path!r}: joints are 1..6")
            inertia = list(self.rotor_inertia)
            inertia[joint - 1] = value
            return self.replace(rotor_inertia=tuple(inertia))
        if len(parts) == 1:
            _check_field(self, parts[0], path)
            return self.replace(**{parts[0]: value})
        raise ParameterError(f"unknown parameter path {path!r}: expected <body>.<sub-body>.<field>, "
                             f"payload.<field>, rotor_inertia.<joint> or a field of PlantParameters; "
                             f"bodies are {sorted(self.bodies)}")

    def scaled(self, payload_mass: float = 1.0, beam_stiffness: float = 1.0) -> PlantParameters:
        """Scale the payload's density (m, c, J together) and every beam's EI."""
        p = self.payload
        payload = dataclasses.replace(p, mass=p.mass * payload_mass, first_moment=p.first_moment * payload_mass,
                                      second_moment=p.second_moment * payload_mass,
                                      normal_first_moment=p.normal_first_moment * payload_mass)
        bodies = {name: dataclasses.replace(b, beam=dataclasses.replace(
            b.beam, bending_stiffness=b.beam.bending_stiffness * beam_stiffness)) for name, b in self.bodies.items()}
        return self.replace(payload=payload, bodies=bodies)

    # -- validation -------------------------------------------------------------------------
    def mass_data_problems(self) -> list[str]:
        """Every problem with the mass data, each naming the body, the field and the value."""
        problems: list[str] = []
        missing = {"B1", "B2", "B4", "B5"} - set(self.bodies)
        if missing:
            problems.append(f"bodies: missing {sorted(missing)}; expected B1, B2, B4, B5")
        for name, body in sorted(self.bodies.items()):
            problems += _field_problems(f"{name}.rotor", body.rotor)
            problems += _beam_problems(f"{name}.beam", body.beam)
            problems += _field_problems(f"{name}.stator", body.stator)
        p = self.payload
        along_axis = RigidPart(p.length, p.mass, p.first_moment, p.second_moment)
        problems += _field_problems("payload", along_axis)
        if not problems and p.second_moment < (p.first_moment**2 + p.normal_first_moment**2) / p.mass:
            problems.append(f"payload.second_moment = {p.second_moment!r} kg m^2: must be >= "
                            f"(c^2 + c_n^2)/m with normal_first_moment = {p.normal_first_moment!r}")
        for joint, inertia in enumerate(self.rotor_inertia, start=1):
            if not (math.isfinite(inertia) and inertia >= 0.0):
                problems.append(f"rotor_inertia.{joint} = {inertia!r} kg m^2: must be finite and >= 0")
        return problems

    def setting_problems(self) -> list[str]:
        """Problems with the modelling and integration settings."""
        problems: list[str] = []
        n = self.modes_per_beam
        if not (isinstance(n, int) and 0 <= n <= self.max_modes_per_beam):
            problems.append(f"modes_per_beam = {n!r}: must be an integer in [0, {self.max_modes_per_beam}]")
        if not (0.0 <= self.damping_ratio < 1.0):
            problems.append(f"damping_ratio = {self.damping_ratio!r}: must lie in [0, 1)")
        if not self.beam_thickness > 0.0:
            problems.append(f"beam_thickness = {self.beam_thickness!r} m: must be > 0")
        if len(self.gauge_fractions) != 2 or not all(0.0 <= g <= 1.0 for g in self.gauge_fractions):
            problems.append(f"gauge_fractions = {self.gauge_fractions!r}: two fractions in [0, 1] expected")
        for name in ("rtol", "atol_position", "atol_velocity"):
            if not getattr(self, name) > 0.0:
                problems.append(f"{name} = {getattr(self, name)!r}: must be > 0")
        if tuple(abs(s) for s in self.elbow_signs) != (1.0, 1.0):
            problems.append(f"elbow_signs = {self.elbow_signs!r}: each must be +1 or -1")
        if self.joint_limits is not None:
            limits = self.joint_limits
            if len(limits) != 6 or not all(len(pair) == 2 for pair in limits):
                problems.append(f"joint_limits = {limits!r}: six (lower, upper) pairs expected, joints 1..6")
            else:
                for joint, (lower, upper) in enumerate(limits, start=1):
                    if not (-math.pi <= lower < upper <= math.pi):
                        problems.append(f"joint_limits of joint {joint} = ({lower!r}, {upper!r}) rad: "
                                        "need -pi <= lower < upper <= pi")
            if not (math.isfinite(self.joint_stop_stiffness) and self.joint_stop_stiffness > 0.0):
                problems.append(f"joint_stop_stiffness = {self.joint_stop_stiffness!r} N m/rad: must be > 0")
            if not (math.isfinite(self.joint_stop_damping) and self.joint_stop_damping >= 0.0):
                problems.append(f"joint_stop_damping = {self.joint_stop_damping!r} N m s/rad: must be >= 0")
        return problems

    def validate(self) -> None:
        """Raise :class:`MassDataError` or :class:`ParameterError` listing every problem."""
        mass = self.mass_data_problems()
        if mass:
            raise MassDataError(mass)
        settings = self.setting_problems()
        if settings:
            raise ParameterError("; ".join(settings))


def _check_field(obj: Any, name: str, path: str) -> None:
    names = [f.name for f in dataclasses.fields(obj)]
    if name not in names:
        raise ParameterError(f"unknown field {name!r} in {path!r}: expected one of {names}")
