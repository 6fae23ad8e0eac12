"""The seams of the HIL: :class:`DriveLink`, what one protocol's master does for the loop
(:mod:`hil.loop`), and :class:`Emulator`, how either protocol's drive emulator is started and
stopped.

A link knows its bus and its protocol, nothing of the controller, the envelope or the record:
the loop calls :meth:`DriveLink.start` once (bring the nodes up, enable the drives unless it
is a dry run), then per cycle :meth:`~DriveLink.sample` (SYNC and that cycle's sensors, or
None when they are not all in by the deadline), :meth:`~DriveLink.health` and
:meth:`~DriveLink.command` (the torques, already limited), and at the end
:meth:`~DriveLink.shutdown` (zero torque, drives disabled) and :meth:`~DriveLink.close`. Any
doubt a link finds is raised as :class:`hil.errors.Stop` with its reason; the loop turns it
into zero torque. (python-can's ``BusABC`` is the model: the public loop once, each backend
only its own hooks.)
"""

from __future__ import annotations

import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from typing import Protocol, runtime_checkable

import numpy as np


def _no_signal() -> str | None:
    """The name of a signal that asks the run to end, if one came (the loop sets this to
    its own; a link that waits long, for nodes to come up, asks it)."""
    return None


class DriveLink(ABC):
    """One protocol's side of the loop. ``label`` names the protocol in ``hil.json``;
    ``interrupted()`` the signal that asks the run to end, if one came (see :func:`_no_signal`)."""

    label: str = ""
    interrupted: Callable[[], str | None] = staticmethod(_no_signal)

    @abstractmethod
    def start(self, summary, enable: bool = True) -> None:
        """Bring every node up and, with ``enable``, every drive to its enabled state at zero
        torque; raise :class:`hil.errors.Stop` (drives_not_ready, configuration) if a node
        does not answer or does not fit. ``summary`` (:class:`hil.loop.HilSummary`) takes what
        the link found (watchdogs, faults at the start, counters it keeps)."""

    @abstractmethod
    def sample(self, cycle: int, deadline: float) -> np.ndarray | None:
        """SYNC for ``cycle`` and its sensor values (theta 1-6, omega 1-6, strain 1-8, SI
        units), or None if they are not all in, fresh, within ``deadline`` seconds;
        :meth:`missing` then names what is missing."""

    @abstractmethod
    def missing(self) -> list[str]:
        """What the last :meth:`sample` lacked (frame names), for the summary's counts."""

    @abstractmethod
    def lost(self, missed_in_row: int, deadline: float) -> Exception:
        """The stop for ``missed_in_row`` cycles in a row without a complete fresh sample."""

    def health(self, cycle: int, fresh: bool) -> None:
        """Checks of what is not in the sample itself (EMCY, node states, heartbeats); raise
        :class:`hil.errors.Stop`. Nothing by default: a link that checks its frames as they
        come in needs nothing more."""

    @abstractmethod
    def command(self, cycle: int, tau: Sequence[float]) -> None:
        """Send ``tau`` (N m, six joints, within the torque limit) for ``cycle``."""

    def idle_until(self, t: float) -> None:
        """Wait for the next cycle at ``t`` (``time.perf_counter``); a link may handle what
        arrives meanwhile."""
        pause = t - time.perf_counter()
        if pause > 0:
            time.sleep(pause)

    def after_cycle(self) -> None:
        """Bookkeeping deferred until the cycle's torques are out (logs)."""

    @abstractmethod
    def shutdown(self, reason, cycle: int) -> tuple[bool, list[str]]:
        """Every stop's end: zero torque, drives disabled (and whatever the protocol does on a
        fault). Returns whether every drive confirmed it, and the problems seen."""

    def close(self) -> None:
        """Release what :meth:`start` took (listeners, logs); after :meth:`shutdown`."""


@runtime_checkable
class Emulator(Protocol):
    """Either drive emulator as a test or ``coflex emulate`` drives it: ``start`` serves the
    bus in the background, ``stop`` ends that (raising what ended it, if serving failed),
    ``running`` says whether it still serves and ``served`` counts the cycles served."""

    def start(self) -> None: ...

    def stop(self) -> None: ...

    @property
    def running(self) -> bool: ...

    @property
    def served(self) -> int: ...


def serve_until(emulator: Emulator, stop: threading.Event, max_cycles: int | None = None,
                idle_timeout: float | None = None, poll: float = 0.05) -> None:
    """Run ``emulator`` until ``stop`` is set, it has served ``max_cycles`` cycles, it stopped
    serving by itself (failed: :meth:`Emulator.stop` raises why), or, once it has served one,
    ``idle_timeout`` seconds pass without another; then stop it."""
    emulator.start()
    try:
        last, seen = time.monotonic(), emulator.served
        while not stop.is_set() and emulator.running and (max_cycles is None or emulator.served < max_cycles):
            stop.wait(poll)
            if emulator.served != seen:
                last, seen = time.monotonic(), emulator.served
            elif idle_timeout is not None and seen and time.monotonic() - last > idle_timeout:
                break
    finally:
        emulator.stop()


__all__ = ["DriveLink", "Emulator", "serve_until"]
