"""A dry run for commissioning (``coflex hil --dry-run``): the drives stay disabled at zero
torque while the loop samples every node for a few seconds (:class:`hil.loop.HilLoop` with
``dry_run=True``); this module judges what was recorded and turns it into a sensor model.

At rest in the initial configuration (testbed.md: the beams undeformed, the joints at their
initial angles) each encoder must read its initial angle, with that angle's sign, each joint
rate must be about zero and each gauge near zero. What a gauge reads on average is then its
zero offset, and each channel's spread about its mean its noise: :meth:`DryRunReport.sensor_model`
writes both into a :class:`plant.SensorModel`, which ``coflex run --sensors FILE`` and both
emulators take, so that the co-simulation sees the testbed's own imperfections.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

from ..plant import SensorModel
from ..plant.testbed import INITIAL_JOINT_ANGLES_DEG

INITIAL_ANGLES = np.radians([INITIAL_JOINT_ANGLES_DEG[j] for j in range(1, 7)])


@dataclass(frozen=True)
class DryRunChecks:
    """What a dry run accepts as the testbed at rest in its initial configuration.

    ``angle_tolerance_deg``: each encoder's mean within this of its initial angle (a joint
    set up by hand against its marks). ``rate_limit`` (rad/s): each joint rate's mean (at rest
    it is noise alone). ``strain_limit``: each gauge's mean, its zero offset (the beams are
    undeformed: a gauge beyond a tenth of the strain the scenarios reach is miswired or
    unbalanced). ``min_samples``: fresh samples needed for offsets and noise worth writing.
    """

    angle_tolerance_deg: float = 2.0
    rate_limit: float = 0.01
    strain_limit: float = 6e-5
    min_samples: int = 100

    def __post_init__(self) -> None:
        problems = [f"{name} = {getattr(self, name)!r}: must be a finite number > 0"
                    for name in ("angle_tolerance_deg", "rate_limit", "strain_limit")
                    if not (isinstance(getattr(self, name), (int, float)) and math.isfinite(getattr(self, name))
                            and getattr(self, name) > 0)]
        if not (isinstance(self.min_samples, int) and self.min_samples >= 2):
            problems.append(f"min_samples = {self.min_samples!r}: a whole number >= 2")
        if problems:
            raise ValueError("invalid dry-run checks: " + "; ".join(problems))


@dataclass
class DryRunReport:
    """What a dry run measured: per channel the mean and the noise RMS (the sample standard
    deviation about the mean) over ``samples`` fresh samples, and the problems found."""

    samples: int
    theta_mean_deg: list
    omega_mean: list
    strain_offset: list
    rate_noise_rms: list
    strain_noise_rms: list
    theta_noise_rms_deg: list
    problems: list = field(default_factory=list)

    @property
    def passed(self) -> bool:
        return not self.problems

    def as_dict(self) -> dict:
        return {**asdict(self), "passed": self.passed}

    def sensor_model(self, base: SensorModel | None = None) -> SensorModel:
        """``base`` (default: testbed.md's) with the measured gauge offsets and the measured
        noise of every joint rate and gauge."""
        base = SensorModel.testbed() if base is None else base
        return base.replace(strain_offset=tuple(self.strain_offset), rate_noise_rms=tuple(self.rate_noise_rms),
                            strain_noise_rms=tuple(self.strain_noise_rms))


def analyse(table: np.ndarray, checks: DryRunChecks | None = None) -> DryRunReport:
    """The report of a dry run's record ``table`` (:data:`hil.loop.TABLE_COLUMNS`; its fresh rows)."""
    checks = DryRunChecks() if checks is None else checks
    fresh = table[table["fresh"] == 1.0] if len(table) else table
    n = len(fresh)
    column = lambda prefix, count: np.column_stack([fresh[f"{prefix}_{i}"] for i in range(1, count + 1)]) \
        if n else np.zeros((0, count))
    theta, omega, strain = column("theta", 6), column("omega", 6), column("strain", 8)
    problems = []
    if n < checks.min_samples:
        problems.append(f"{n} fresh samples: at least {checks.min_samples} are needed for offsets and noise")
    spread = (lambda x: x.std(axis=0, ddof=1)) if n >= 2 else (lambda x: np.full(x.shape[1], np.nan))
    theta_mean = theta.mean(axis=0) if n else np.full(6, np.nan)
    omega_mean = omega.mean(axis=0) if n else np.full(6, np.nan)
    strain_mean = strain.mean(axis=0) if n else np.full(8, np.nan)
    if n:
        tolerance = math.radians(checks.angle_tolerance_deg)
        for j in range(6):
            expected, seen = INITIAL_ANGLES[j], theta_mean[j]
            if abs(seen - expected) > tolerance:
                inverted = abs(seen + expected) <= tolerance
                problems.append(f"theta_{j + 1} = {math.degrees(seen):.3f} deg, expected {math.degrees(expected):.3f} "
                                f"+- {checks.angle_tolerance_deg:g} deg at the initial pose"
                                + (" (its sign is inverted)" if inverted else ""))
            if abs(omega_mean[j]) > checks.rate_limit:
                problems.append(f"omega_{j + 1} averages {omega_mean[j]:.4g} rad/s at rest: allowed "
                                f"+-{checks.rate_limit:g} rad/s")
        for g in range(8):
            if abs(strain_mean[g]) > checks.strain_limit:
                problems.append(f"strain_{g + 1} reads {strain_mean[g]:.4g} at rest with the beams undeformed: "
                                f"allowed +-{checks.strain_limit:g}")
    return DryRunReport(n, np.degrees(theta_mean).tolist(), omega_mean.tolist(), strain_mean.tolist(),
                        spread(omega).tolist(), spread(strain).tolist(), np.degrees(spread(theta)).tolist(), problems)


__all__ = ["DryRunChecks", "DryRunReport", "analyse"]
