"""The emulators' two clocks as objects, shared by both protocols.

``Lockstep``: the plant advances one control period per served cycle, whatever the wall clock
does: deterministic, and a slow host gets the same traffic per cycle as a fast one. The wall
clock only bounds waits (a watchdog is off unless asked for; a heartbeat counts as lost after
at least the lockstep floor, since the machine's scheduling, not the bus, paces the threads
that send it).

``RealTime``: the plant follows the wall clock from the first SYNC on; the schedule of the
samples follows the controller's SYNCs, as drives follow a SYNC master; a plant that falls too
far behind (a host too slow for it) has its clock slip instead of integrating the lost time
while the bus goes unserved.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

SYNC_TOLERANCE = 0.1  # of a period: how far off its time a SYNC is answered from frames sampled ahead
SYNC_TRACKING = 0.1  # of each SYNC's offset: how fast the emulator's schedule follows the controller's
SLIP_AFTER = 0.1  # s: a real-time plant this far behind the wall clock has its clock slip
LOCKSTEP_HEARTBEAT_FLOOR = 1.0  # s: the least silence a lockstep emulator takes for a lost heartbeat


class Clock(ABC):
    """What both clocks answer; ``paced`` tells whether plant time is wall time."""

    name: str
    paced: bool
    slips: int = 0  # times the plant's clock slipped (only a real-time one does)

    @abstractmethod
    def watchdog_timeout(self, cycles: int, period: float) -> float | None:
        """The drives' wall-clock command watchdog by default (None: off)."""

    @abstractmethod
    def heartbeat_limit(self, consumer_time: float) -> float:
        """The silence after which a consumed heartbeat counts as lost."""

    @abstractmethod
    def wait_bound(self, period: float) -> float:
        """How long an emulator may block on the bus before its plant must move on."""

    def plant_time(self, wall: float, plant_time: float) -> float:
        """Wall time ``wall`` as plant time (the plant's own where the clock does not follow the wall)."""
        return plant_time

    def begin(self, wall: float, plant_time: float) -> None:
        """A SYNC came at ``wall`` with the plant at ``plant_time``."""

    def keep_up(self, wall: float, plant_time: float, period: float) -> float:
        """How far the plant had fallen behind ``wall`` when its clock slipped now (0: it did not)."""
        return 0.0

    def __str__(self) -> str:
        return self.name


@dataclass
class Lockstep(Clock):
    """One control period per served cycle (see the module's text)."""

    heartbeat_floor: float = LOCKSTEP_HEARTBEAT_FLOOR
    name = "lockstep"
    paced = False

    def watchdog_timeout(self, cycles: int, period: float) -> float | None:
        return None

    def heartbeat_limit(self, consumer_time: float) -> float:
        return max(consumer_time, self.heartbeat_floor)

    def wait_bound(self, period: float) -> float:
        return float("inf")


@dataclass
class RealTime(Clock):
    """Plant time is wall time minus ``start`` (set at the first SYNC); the next sample is
    expected at ``next_sample`` (plant time; None until a SYNC sets it)."""

    start: float | None = None
    next_sample: float | None = None
    slips: int = 0
    name = "realtime"
    paced = True

    def watchdog_timeout(self, cycles: int, period: float) -> float | None:
        return cycles * period

    def heartbeat_limit(self, consumer_time: float) -> float:
        return consumer_time

    def wait_bound(self, period: float) -> float:
        return period

    def plant_time(self, wall: float, plant_time: float) -> float:
        return plant_time if self.start is None else wall - self.start

    def begin(self, wall: float, plant_time: float) -> None:
        """The first SYNC sets the wall time of plant time 0."""
        if self.start is None:
            self.start = wall - plant_time

    def keep_up(self, wall: float, plant_time: float, period: float) -> float:
        """How far (s) the plant is behind ``wall`` beyond a period if that is more than
        SLIP_AFTER, after letting the clock slip by it; else 0. The schedule restarts at the
        next SYNC."""
        if self.start is None:
            return 0.0
        behind = wall - self.start - period - plant_time
        if behind <= SLIP_AFTER:
            return 0.0
        self.start += behind
        self.next_sample = None
        self.slips += 1
        return behind

    def follow(self, sync_time: float, prepared: bool, plant_time: float, period: float) -> bool:
        """A SYNC at plant time ``sync_time``: whether the sample ``prepared`` ahead at
        ``plant_time`` answers it (the plant reached the expected time and the SYNC came
        within SYNC_TOLERANCE of it), and when the next SYNC is expected. A SYNC off its time
        leaves the schedule where it was: a late SYNC is one the controller catches up on,
        not the start of a new schedule; one on time moves it by SYNC_TRACKING of its offset
        (a controller's clock off by up to SYNC_TOLERANCE x SYNC_TRACKING, 1 %, is followed)."""
        expected = sync_time if self.next_sample is None else self.next_sample
        offset = sync_time - expected
        reached = abs(plant_time - expected) <= 1e-9  # the look-ahead got there (a + (b - a) may not be b)
        if prepared and reached and abs(offset) <= SYNC_TOLERANCE * period:
            self.next_sample = expected + period + SYNC_TRACKING * offset
            return True
        self.next_sample = expected + period
        return False


def slip_note(behind: float) -> str:
    """The event a slip of ``behind`` seconds leaves in an emulator's record."""
    return f"plant {1e3 * behind:.0f} ms behind the wall clock: its clock slips (this host cannot run it in real time)"


CLOCKS = {"lockstep": Lockstep, "realtime": RealTime}


def clock_of(clock: str | Clock) -> Clock:
    """A fresh clock of the name ``clock`` (or ``clock`` itself when it is one)."""
    if isinstance(clock, Clock):
        return clock
    if clock not in CLOCKS:
        raise ValueError(f"clock = {clock!r}: expected one of {tuple(CLOCKS)}")
    return CLOCKS[clock]()
