"""The plant's exceptions: one root, each also a matching builtin."""

from __future__ import annotations


class PlantError(Exception):
    """Root of every error raised by :mod:`plant`."""


class ParameterError(PlantError, ValueError):
    """A plant parameter is outside what the model allows."""


class MassDataError(ParameterError):
    """Mass data that no physical body can have; ``problems`` lists each (body, field, value)."""

    def __init__(self, problems: list[str]):
        self.problems = list(problems)
        super().__init__("invalid mass data:\n  " + "\n  ".join(self.problems))


class ConfigurationError(PlantError, ValueError):
    """A configuration outside the workspace: an arm cannot reach its wrist, or is singular."""


class StepError(PlantError, RuntimeError):
    """An integration step did not converge; the plant keeps its state from before the step.

    ``theta``: the joint angles 1..6 (rad) of the kept state, where known.
    """

    def __init__(self, message: str, time: float, theta=None):
        self.time = time
        self.theta = theta
        super().__init__(f"t = {time:.6f} s: {message}")


class MechanismSingularityError(StepError):
    """The chain lost its mobility: its six joints came to lie on one line (both arms
    stretched or folded along the line through the shoulders). ``turning_sines``: sin of the
    loop's turn at joints 1..6 (all near 0)."""

    def __init__(self, message: str, time: float, theta, turning_sines):
        self.turning_sines = turning_sines
        super().__init__(message, time, theta)
