"""Fault injection for the drive emulators of both protocols: what a fault is, when it is
active, and the injector that answers the emulators' questions (is this frame dropped, frozen,
delayed, out of range; does a drive fault now; is the bus silent), so that neither emulator
tests fault kinds itself."""

from __future__ import annotations

import heapq
import itertools
import re
from collections.abc import Callable, Collection, Iterable
from dataclasses import dataclass

import can

FAULT_KINDS = ("drop", "delay", "corrupt", "freeze", "out_of_range", "drive_fault", "not_ready", "silent",
               "error_frame", "invert")  # invert: a drive applies its torque with the wrong sign (CiA 402)
UNTARGETED = ("silent", "error_frame")  # the whole bus, not one frame or node
CAN_ERR_BUSOFF = 0x040  # linux/can/error.h: error class "bus off"


@dataclass(frozen=True)
class Fault:
    """One injected fault, active from cycle ``start`` (the emulator's SYNC count, from 0) for
    ``cycles`` cycles (None: to the end).

    ``target`` names what it hits in the emulator's protocol: a frame or a node of the DBC
    (``ENCODER_ARM1``, ``DRIVE_ARM2``), a node of the CiA 402 layout (``joint1`` .. ``joint6``,
    ``amplifier``). ``delay`` is in seconds; ``code`` names the drive fault.
    """

    kind: str
    target: str | None = None
    start: int = 0
    cycles: int | None = None
    delay: float = 0.0
    code: str = "overcurrent"

    def __post_init__(self):
        if self.kind not in FAULT_KINDS:
            raise ValueError(f"fault kind {self.kind!r}: expected one of {FAULT_KINDS}")
        if self.kind not in UNTARGETED and not self.target:
            raise ValueError(f"fault {self.kind!r} needs a target frame or node")
        if self.kind == "delay" and not self.delay > 0:
            raise ValueError(f"fault delay = {self.delay!r} s: must be > 0 (kind:target=seconds@start)")
        if self.start < 0 or (self.cycles is not None and self.cycles < 1):
            raise ValueError(f"fault {self.kind!r} at cycle {self.start} for {self.cycles} cycles: start must be "
                             ">= 0 and cycles >= 1")

    def active(self, cycle: int) -> bool:
        return cycle >= self.start and (self.cycles is None or cycle < self.start + self.cycles)

    @classmethod
    def parse(cls, text: str) -> Fault:
        """``kind[:target][=seconds]@start[+cycles]``, e.g. ``drop:ENCODER_ARM1@100+5``,
        ``delay:STRAIN_ARM2=0.05@200``, ``drive_fault:joint4@300``, ``silent@400``."""
        match = re.fullmatch(r"(\w+)(?::(\w+))?(?:=([0-9.eE+-]+))?(?:@(\d+)(?:\+(\d+))?)?", text.strip())
        if not match:
            raise ValueError(f"fault {text!r}: expected kind[:target][=seconds]@start[+cycles]")
        kind, target, delay, start, cycles = match.groups()
        return cls(kind, target, int(start or 0), int(cycles) if cycles else None, float(delay or 0.0))


class FaultInjector:
    """The faults of one emulator, checked against what its protocol has: ``kinds`` it can
    inject, ``targets`` they may name, ``codes`` of drive faults. Holds what faults keep: the
    frozen frames' data and the delayed frames until they are due."""

    def __init__(self, faults: Iterable[Fault], *, kinds: Collection[str], targets: Collection[str],
                 codes: Collection[str], protocol: str):
        self.faults = tuple(faults)
        for fault in self.faults:
            if fault.kind not in kinds:
                raise ValueError(f"fault {fault.kind!r}: the {protocol} emulator injects {tuple(kinds)}")
            if fault.kind not in UNTARGETED and fault.target not in targets:
                raise ValueError(f"fault target {fault.target!r}: expected one of {sorted(targets)} ({protocol})")
            if fault.kind == "drive_fault" and fault.code not in codes:
                raise ValueError(f"fault code {fault.code!r}: expected one of {sorted(codes)} ({protocol})")
        self._frozen: dict[str, bytes] = {}
        self._delayed: list[tuple[float, int, can.Message]] = []  # (due, order, frame): a heap
        self._order = itertools.count()

    def __bool__(self) -> bool:
        return bool(self.faults)

    def on(self, kind: str, target: str | None, cycle: int) -> bool:
        """Whether a fault of ``kind`` on ``target`` is active in ``cycle``."""
        return any(f.kind == kind and f.target == target and f.active(cycle) for f in self.faults)

    def targets(self, kind: str, cycle: int) -> set[str]:
        """What the active faults of ``kind`` hit in ``cycle``."""
        return {f.target for f in self.faults if f.kind == kind and f.active(cycle) and f.target is not None}

    def silent(self, cycle: int) -> bool:
        return any(f.kind == "silent" and f.active(cycle) for f in self.faults)

    def bus_off(self, cycle: int) -> bool:
        """Whether an error frame (bus off) goes out in ``cycle``."""
        return any(f.kind == "error_frame" and f.active(cycle) for f in self.faults)

    def starting(self, kind: str, cycle: int) -> list[Fault]:
        """The faults of ``kind`` that begin at ``cycle`` (a drive fault happens once)."""
        return [f for f in self.faults if f.kind == kind and f.start == cycle]

    def initially(self, kind: str) -> set[str]:
        """Targets of the faults of ``kind`` in force from the start (``not_ready``)."""
        return {f.target for f in self.faults if f.kind == kind and f.target is not None}

    def delay(self, target: str, cycle: int) -> float:
        return next((f.delay for f in self.faults if f.kind == "delay" and f.target == target
                     and f.active(cycle)), 0.0)

    def frozen(self, target: str, data: bytes) -> bytes:
        """A frozen sender's data: what it sent when the freeze began."""
        return self._frozen.setdefault(target, bytes(data))

    # -- delayed frames -----------------------------------------------------------------------
    def hold(self, due: float, frame: can.Message) -> None:
        heapq.heappush(self._delayed, (due, next(self._order), frame))

    def next_due(self) -> float | None:
        return self._delayed[0][0] if self._delayed else None

    def release(self, now: float, send: Callable[[can.Message], None]) -> None:
        """Send every held frame due by ``now``, in order."""
        while self._delayed and self._delayed[0][0] <= now:
            send(heapq.heappop(self._delayed)[2])


def bus_off_frame() -> can.Message:
    """The error frame a controller reports going bus off with."""
    return can.Message(arbitration_id=CAN_ERR_BUSOFF, is_error_frame=True, is_extended_id=False, data=bytes(8))
