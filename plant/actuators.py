"""The testbed's actuators as a model: transport delay, joint friction, torque-constant errors.

The paper's simulations assume ideal actuators: each torque acts at the instant of the sample
it was computed from, on frictionless joints, exactly as commanded. The testbed's joints are
geared drives (the paper: "the geared actuators exhibit a lumped rotor inertia") behind a
CANopen bus (a CiA 402 drive applies a synchronous torque at the next SYNC); testbed.md lists
their imperfections among its assumptions. :class:`ActuatorModel` holds them, each a
parameter; :class:`plant.Plant` applies it inside its step, so the direct loop, ``Plant.fmu``
and the drive emulators all see the same actuators for the same model.

- ``delay`` (s): the total transport delay from the sample a torque was computed from to the
  instant it acts, any non-negative number (not only whole periods). A command given to
  ``Plant.step`` at time t acts from t + delay; until the first command acts, the joints get
  zero torque.
- Joint friction, on each joint's relative rate omega (the motor side of a geared joint):
  ``tau_f = -(coulomb * tanh(omega / friction_velocity) + viscous * omega)``. The smooth law,
  rather than stick-slip with a switching state, keeps the equations of motion smooth, so the
  plant's error-controlled integrator integrates it to its tolerance like every other force
  (no events, no chattering, a bit-for-bit repeatable state). ``friction_velocity`` is the
  rate below which the joint is "stuck": there friction acts as a steep viscous damper
  (coulomb / friction_velocity N m s/rad), and a held torque below the Coulomb level lets the
  joint creep at omega = friction_velocity * artanh(tau / coulomb).
- ``torque_constant_error``: each drive applies (1 + error) times the commanded torque (a
  wrong torque constant or gear ratio in the drive's parametrization), one value or six.

Defaults are ideal actuators (the paper's setting); :meth:`ActuatorModel.testbed` gives
testbed.md's. The model has no random part: a run with it repeats exactly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import numpy as np

from . import testbed
from .errors import ParameterError

PerJoint = float | tuple[float, ...]


@dataclass(frozen=True)
class ActuatorModel:
    """Actuator imperfections; the defaults are ideal actuators (``testbed()``: testbed.md's).

    ``delay`` (s, >= 0): from a torque's sample to the instant it acts. ``coulomb_friction``
    (N m) and ``viscous_friction`` (N m s/rad): per joint (one value or six, joints 1..6),
    >= 0. ``friction_velocity`` (rad/s, > 0): the Coulomb law's smoothing rate.
    ``torque_constant_error``: applied / commanded - 1 per joint (one value or six, > -1).
    """

    delay: float = 0.0
    coulomb_friction: PerJoint = 0.0
    viscous_friction: PerJoint = 0.0
    friction_velocity: float = testbed.FRICTION_VELOCITY
    torque_constant_error: PerJoint = 0.0

    def __post_init__(self) -> None:
        problems = []
        if not _number(self.delay) or not (math.isfinite(self.delay) and self.delay >= 0.0):
            problems.append(f"delay = {self.delay!r} s: must be a finite number of seconds >= 0")
        for name in ("coulomb_friction", "viscous_friction"):
            values = _per_joint(getattr(self, name))
            if values is None or not (np.isfinite(values).all() and (values >= 0.0).all()):
                problems.append(f"{name} = {getattr(self, name)!r}: one finite value >= 0 or six (joints 1..6)")
        velocity = self.friction_velocity
        if not _number(velocity) or not (math.isfinite(velocity) and velocity > 0.0):
            problems.append(f"friction_velocity = {velocity!r} rad/s: must be a finite number > 0")
        gains = _per_joint(self.torque_constant_error)
        if gains is None or not (np.isfinite(gains).all() and (gains > -1.0).all()):
            problems.append(f"torque_constant_error = {self.torque_constant_error!r}: one finite value > -1 or six "
                            "(joints 1..6; 0: exact)")
        if problems:
            raise ParameterError("invalid actuator model: " + "; ".join(problems))

    @classmethod
    def ideal(cls) -> ActuatorModel:
        """Ideal actuators: the paper's simulation setting."""
        return cls()

    @classmethod
    def testbed(cls, **changes) -> ActuatorModel:
        """testbed.md's actuator imperfections (one period of delay, its joint friction), with ``changes``."""
        values = {"delay": testbed.ACTUATION_DELAY, "coulomb_friction": testbed.JOINT_COULOMB_FRICTION,
                  "viscous_friction": testbed.JOINT_VISCOUS_FRICTION}
        return cls(**{**values, **changes})

    @property
    def is_ideal(self) -> bool:
        return (self.delay == 0.0 and not self.coulomb.any() and not self.viscous.any()
                and not self.torque_constant_errors.any())

    @property
    def has_friction(self) -> bool:
        return bool(self.coulomb.any() or self.viscous.any())

    @property
    def coulomb(self) -> np.ndarray:
        """Coulomb friction of joints 1..6 (N m)."""
        return _six(self.coulomb_friction)

    @property
    def viscous(self) -> np.ndarray:
        """Viscous friction of joints 1..6 (N m s/rad)."""
        return _six(self.viscous_friction)

    @property
    def torque_constant_errors(self) -> np.ndarray:
        return _six(self.torque_constant_error)

    @property
    def torque_gains(self) -> np.ndarray:
        """Applied / commanded torque of joints 1..6."""
        return 1.0 + self.torque_constant_errors

    def friction_torque(self, omega) -> np.ndarray:
        """The friction torques (N m) at joint rates ``omega`` (rad/s, joints 1..6)."""
        omega = np.asarray(omega, dtype=float)
        return -(self.coulomb * np.tanh(omega / self.friction_velocity) + self.viscous * omega)

    def replace(self, **changes) -> ActuatorModel:
        return replace(self, **changes)

    def as_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self)}


def _number(value) -> bool:
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)


def _per_joint(value) -> np.ndarray | None:
    """One value or six as a float array, None if it is neither."""
    if _number(value):
        return np.array([float(value)])
    try:
        array = np.asarray(value, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        return None
    return array if array.shape in ((1,), (6,)) else None


def _six(value: PerJoint) -> np.ndarray:
    """The six values of a per-joint field that __post_init__ has validated."""
    values = _per_joint(value)
    assert values is not None, "validated by ActuatorModel.__post_init__"
    return np.broadcast_to(values, (6,)).copy()


__all__ = ["ActuatorModel"]
