"""The HIL's exceptions: one root, :class:`HilError` (a RuntimeError), under which every error
the HIL raises on purpose sits, so that a caller can catch the HIL's own failures apart from
Python's (python-can's ``CanError`` is the model). :class:`Stop` is the loop's: why a run ends,
raised wherever the doubt is found and turned into zero torque and a stop reason by the loop."""

from __future__ import annotations


class HilError(RuntimeError):
    """The root of the HIL's errors."""


class Stop(HilError):
    """A run must end: ``reason`` (a :class:`hil.loop.StopReason`) and ``detail`` (what was seen)."""

    def __init__(self, reason, detail: str):
        super().__init__(detail)
        self.reason, self.detail = reason, detail


__all__ = ["HilError", "Stop"]
