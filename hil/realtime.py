"""Operating-system settings for a low-latency control loop, as cyclictest and rt-tests use them.

- PM QoS: holding ``/dev/cpu_dma_latency`` open at 0 us keeps the CPUs out of idle states
  that take time to leave (on a virtual machine: out of HLT, whose exit costs a cold cache).
  It is the largest single effect measured here (``benchmarks/bench_hil.py``).
- ``SCHED_FIFO`` at a priority, CPU affinity and locked memory, each only when asked for.

Every setting is best effort: one that the system refuses is logged and recorded in
:attr:`LatencyTuning.applied`, never an error, since the loop is correct without it.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import os
import struct
from dataclasses import dataclass
from typing import Self

log = logging.getLogger(__name__)

CPU_DMA_LATENCY = "/dev/cpu_dma_latency"
_MCL_CURRENT, _MCL_FUTURE = 1, 2  # sys/mman.h


@dataclass(frozen=True)
class LatencySettings:
    """``pm_qos``: hold the CPUs' wake-up latency at 0 us while the loop runs.
    ``priority``: SCHED_FIFO priority (1-99) of the loop's thread (on Linux, the calling
    thread only), None to keep the default scheduler. ``cpus``: the CPUs the loop's thread
    runs on, None for all. ``lock_memory``: mlockall (the whole process)."""

    pm_qos: bool = True
    priority: int | None = None
    cpus: tuple[int, ...] | None = None
    lock_memory: bool = False

    def __post_init__(self):
        if self.priority is not None and not (isinstance(self.priority, int) and 1 <= self.priority <= 99):
            raise ValueError(f"priority = {self.priority!r}: SCHED_FIFO priorities are integers 1-99")
        if self.cpus is not None:
            available = sorted(os.sched_getaffinity(0))
            bad = [c for c in self.cpus if c not in available]
            if not self.cpus or bad:
                raise ValueError(f"cpus = {self.cpus!r}: this process may run on CPUs {available}")


class LatencyTuning:
    """Applies :class:`LatencySettings` for the duration of a ``with`` block and restores
    the scheduler, affinity and PM QoS request afterwards."""

    def __init__(self, settings: LatencySettings | None = None):
        self.settings = settings or LatencySettings()
        self.applied: dict[str, str] = {}
        self._qos_fd: int | None = None
        self._scheduler: tuple[int, os.sched_param] | None = None
        self._affinity: set[int] | None = None
        self._libc: ctypes.CDLL | None = None

    def __enter__(self) -> Self:
        s = self.settings
        if s.pm_qos:
            try:
                self._qos_fd = os.open(CPU_DMA_LATENCY, os.O_WRONLY)
                os.write(self._qos_fd, struct.pack("i", 0))
                self.applied["pm_qos"] = "cpu_dma_latency 0 us"
            except OSError as error:
                self._refused("pm_qos", error)
        if s.cpus is not None:
            try:
                affinity = os.sched_getaffinity(0)
                os.sched_setaffinity(0, s.cpus)
                self._affinity = affinity
                self.applied["cpus"] = ",".join(map(str, s.cpus))
            except OSError as error:
                self._refused("cpus", error)
        if s.priority is not None:
            try:
                self._scheduler = (os.sched_getscheduler(0), os.sched_getparam(0))
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(s.priority))
                self.applied["priority"] = f"SCHED_FIFO {s.priority}"
            except OSError as error:
                self._scheduler = None
                self._refused("priority", error)
        if s.lock_memory:
            try:
                libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
                if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) != 0:
                    raise OSError(ctypes.get_errno(), os.strerror(ctypes.get_errno()))
                self._libc = libc
                self.applied["lock_memory"] = "mlockall"
            except OSError as error:
                self._refused("lock_memory", error)
        return self

    def __exit__(self, *exc) -> None:
        """Each setting restored on its own: one that fails is logged, the others still are."""
        if self._libc is not None:
            self._restore("lock_memory", self._libc.munlockall)
            self._libc = None
        if self._scheduler is not None:
            policy, param = self._scheduler
            self._restore("priority", lambda: os.sched_setscheduler(0, policy, param))
            self._scheduler = None
        if self._affinity is not None:
            affinity = self._affinity
            self._restore("cpus", lambda: os.sched_setaffinity(0, affinity))
            self._affinity = None
        if self._qos_fd is not None:
            fd = self._qos_fd
            self._restore("pm_qos", lambda: os.close(fd))  # closing the file withdraws the request
            self._qos_fd = None

    @staticmethod
    def _restore(name: str, action) -> None:
        try:
            action()
        except OSError as error:
            log.error("latency setting %s not restored: %s", name, error)

    def _refused(self, name: str, error: OSError) -> None:
        self.applied[name] = f"refused: {error}"
        log.warning("latency setting %s not applied: %s", name, error)
