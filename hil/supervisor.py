"""The safety envelope of a HIL run and its safe stop, protocol-free: what the arms may do, and
how a run that leaves that envelope is brought to rest.

:class:`Envelope` holds the limits (a TOML file, ``Envelope.load``; the defaults are the
testbed's, each documented below); :class:`Supervisor` checks one cycle's signals against
them and names the first breach (:class:`Breach`: the limit, the value, the cycle);
:class:`BrakingStop` is the stop: joint damping torques from the drives' own joint rates,
within the torque limit, until the joints are at rest or a timeout passes, then the drives are
disabled. Braking by collocated rate feedback is passive whatever the beams do (each drive's
torque opposes its own joint's rate, so the chain's energy can only fall; with the drives'
one period of delay, for gains below the bound :class:`BrakingStop` states), so it is safe on
the flexible chain without a model; torque-off (zero torque at once) is what remains where the
rates are not known (sensors lost).
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from ..plant import testbed
from ..plant.testbed import INITIAL_JOINT_ANGLES_DEG, TORQUE_LIMIT


@dataclass(frozen=True)
class Envelope:
    """What the testbed may do during a run; each limit can be set in a TOML file.

    ``joint_range_deg``: each joint's angle within this of its initial angle (testbed.md's
    initial configuration; the paper's scenarios move a joint by up to 57 deg, PD by 69).
    ``joint_rate_limit`` (rad/s): every joint rate (the scenarios peak at 0.94 rad/s, PD at 1.6).
    ``tracking_error_limit`` (m): the estimated payload's distance from its desired position
    (the circle's radius: PD, the worst loop that tracks, stays within 0.10 m).
    ``strain_limit``: every gauge (the beams' aluminium yields near 4e-3; the scenarios peak
    under 6e-4). ``mass_estimate_range`` (kg): m_hat's plausible range (the payload with the
    arms' share of mass it takes up reaches 50 kg; four times the payload is no estimate).
    ``saturation_cycles``: cycles a joint's torque may stay at the limit in a row.
    """

    joint_range_deg: float = 90.0
    joint_rate_limit: float = 3.0
    tracking_error_limit: float = testbed.CIRCLE_RADIUS
    strain_limit: float = 2e-3
    mass_estimate_range: tuple[float, float] = (0.0, 4.0 * testbed.PAYLOAD_MASS)
    saturation_cycles: int = 250
    torque_limit: float = TORQUE_LIMIT

    def __post_init__(self) -> None:
        problems = []
        for name in ("joint_range_deg", "joint_rate_limit", "tracking_error_limit", "strain_limit", "torque_limit"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
                    and value > 0):
                problems.append(f"{name} = {value!r}: must be a finite number > 0")
        low_high = self.mass_estimate_range
        if not (isinstance(low_high, (tuple, list)) and len(low_high) == 2
                and all(isinstance(v, (int, float)) and math.isfinite(v) for v in low_high) and low_high[0] < low_high[1]):
            problems.append(f"mass_estimate_range = {low_high!r}: two finite numbers (low, high) in kg, low < high")
        cycles = self.saturation_cycles
        if not (isinstance(cycles, int) and not isinstance(cycles, bool) and cycles >= 1):
            problems.append(f"saturation_cycles = {cycles!r}: a whole number >= 1")
        if problems:
            raise ValueError("invalid envelope: " + "; ".join(problems))

    @classmethod
    def load(cls, path: str | Path) -> Envelope:
        """An envelope from a TOML file of :class:`Envelope`'s fields (the others default)."""
        path = Path(path)
        try:
            data = tomllib.loads(path.read_text())
        except (OSError, tomllib.TOMLDecodeError) as error:
            raise ValueError(f"{path}: {error}") from error
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"{path}: unknown envelope limit(s) {unknown}: expected any of {sorted(known)}")
        if "mass_estimate_range" in data:
            data["mass_estimate_range"] = tuple(data["mass_estimate_range"])
        try:
            return cls(**data)
        except ValueError as error:
            raise ValueError(f"{path}: {error}") from error


@dataclass(frozen=True)
class Breach:
    """The first limit a run left: which (``limit``), where (``channel``), the value and what is allowed."""

    limit: str
    channel: str
    value: float
    allowed: str
    cycle: int
    time: float

    def text(self) -> str:
        return (f"{self.limit}: {self.channel} = {self.value:.6g} beyond {self.allowed} (cycle {self.cycle}, "
                f"t = {self.time:.3f} s)")


_INITIAL = np.radians([INITIAL_JOINT_ANGLES_DEG[j] for j in range(1, 7)])


class Supervisor:
    """Checks each cycle's signals against an :class:`Envelope`; :meth:`check` returns the
    first breach (None while inside)."""

    def __init__(self, envelope: Envelope | None = None, initial_angles=_INITIAL):
        self.envelope = Envelope() if envelope is None else envelope
        self.initial_angles = np.asarray(initial_angles, dtype=float)
        self._saturated = np.zeros(6, dtype=int)
        self._range = math.radians(self.envelope.joint_range_deg)
        self._saturation = self.envelope.torque_limit * (1.0 - 1e-9)  # a torque at the limit, as clamped

    def check(self, cycle: int, time: float, theta, omega, strain, estimated_pose, desired_pose, tau,
              a_hat=None) -> Breach | None:
        """The first limit the cycle's signals leave, in the order of :class:`Envelope`'s
        fields (None while inside). It runs every cycle after the torques are out, so it
        does the few array operations the common case needs and names a breach only then."""
        e = self.envelope
        theta, omega, strain, tau = (np.asarray(v, dtype=float) for v in (theta, omega, strain, tau))

        def breach(limit, channel, value, allowed):
            return Breach(limit, channel, float(value), allowed, cycle, time)

        offset = np.abs((theta - self.initial_angles + math.pi) % (2.0 * math.pi) - math.pi)
        if offset.max() > self._range:
            j = int(np.argmax(offset))
            signed = math.degrees(math.remainder(theta[j] - self.initial_angles[j], 2.0 * math.pi))
            return breach("joint_range", f"theta_{j + 1} - its initial angle", signed, f"+-{e.joint_range_deg:g} deg")
        rates = np.abs(omega)
        if rates.max() > e.joint_rate_limit:
            j = int(np.argmax(rates))
            return breach("joint_rate", f"omega_{j + 1}", omega[j], f"+-{e.joint_rate_limit:g} rad/s")
        distance = math.hypot(float(estimated_pose[0]) - float(desired_pose[0]),
                              float(estimated_pose[1]) - float(desired_pose[1]))
        if distance > e.tracking_error_limit:
            return breach("tracking_error", "the payload's distance from its desired position", distance,
                          f"{e.tracking_error_limit:g} m")
        strains = np.abs(strain)
        if strains.max() > e.strain_limit:
            g = int(np.argmax(strains))
            return breach("strain", f"strain_{g + 1}", strain[g], f"+-{e.strain_limit:g}")
        if a_hat is not None:
            low, high = e.mass_estimate_range
            m_hat = float(a_hat[0])
            if not low <= m_hat <= high:
                return breach("mass_estimate", "m_hat", m_hat, f"[{low:g}, {high:g}] kg")
        at_limit = np.abs(tau) >= self._saturation
        if at_limit.any() or self._saturated.any():
            self._saturated = np.where(at_limit, self._saturated + 1, 0)
            if self._saturated.max() >= e.saturation_cycles:
                j = int(np.argmax(self._saturated))
                return breach("torque_saturation", f"tau_{j + 1} at its {e.torque_limit:g} N m limit, cycles",
                              self._saturated[j], f"{e.saturation_cycles - 1} cycles")
        return None


@dataclass(frozen=True)
class BrakingStop:
    """The safe stop's torques: tau = -damping x omega per joint, within ``torque_limit``, until
    every joint rate is below ``rest_rate`` for ``rest_cycles`` cycles in a row, or ``timeout``
    seconds have passed; then the drives are disabled.

    ``damping`` (N m s/rad): the drives' torques act a period after the rates they come from,
    and a delayed rate feedback stays passive only while its gain is small against the
    smallest inertia a joint sees over that period (the wrists' rotors, 0.0161 kg m^2, over
    2 ms: about 8 N m s/rad). From the fixed scenario's motion at 4 s (payload at about
    0.2 m/s), with testbed.md's actuators: 5 N m s/rad brings the joints to rest in 1.5 s
    over 110 mm of payload travel (3: 2.2 s and 168 mm; 2: 2.9 s and 230 mm); 10 makes the
    wrists oscillate at the torque limit; torque-off coasts on for more than 6 s and 1 m."""

    damping: float = 5.0
    torque_limit: float = TORQUE_LIMIT
    rest_rate: float = 0.01  # rad/s
    rest_cycles: int = 25
    timeout: float = 3.0  # s

    def torques(self, omega) -> np.ndarray:
        return np.clip(-self.damping * np.asarray(omega, dtype=float), -self.torque_limit, self.torque_limit)

    def at_rest(self, omega) -> bool:
        return bool(np.all(np.abs(np.asarray(omega, dtype=float)) < self.rest_rate))


STOP_STYLES = ("brake", "torque_off")


__all__ = ["STOP_STYLES", "BrakingStop", "Breach", "Envelope", "Supervisor"]
