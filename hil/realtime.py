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

log = logging.getLogger(__name__)

CPU_DMA_LATENCY = "/dev/cpu_dma_latency"
_MCL_CURRENT, _MCL_FUTURE = 1, 2  # sys/mman.h


@dataclass(frozen=True)
class LatencySettings:
    """``pm_qos``: hold the CPUs' wake-up latency at 0 us while the loop runs.
    ``priority``: SCHED_FIFO priority (1-99) of the loop's process, None to keep the default
    scheduler. ``cpus``: the CPUs to run on, None for all. ``lock_memory``: mlockall."""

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
        self._scheduler = None
        self._affinity = None
        self._libc = None

    def __enter__(self) -> LatencyTuning:
        s = self.settings
        if s.pm_qos:
            try:
                self._qos_fd = os.open(CPU_DMA_LATENCY, os.O_WRONLY)
                os.write(self._qos_fd, struct.pack("i", 0))
                self.applied["pm_qos"] = "cpu_dma_latency 0 us"
            except OSError as error:
                self._refused("pm_qos", error)
        if s.cpus is not None:
            self._affinity = os.sched_getaffinity(0)
            os.sched_setaffinity(0, s.cpus)
            self.applied["cpus"] = ",".join(map(str, s.cpus))
        if s.priority is not None:
            try:
                self._scheduler = (os.sched_getscheduler(0), os.sched_getparam(0))
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(s.priority))
                self.applied["priority"] = f"SCHED_FIFO {s.priority}"
            except OSError as error:
                self._scheduler = None
                self._refused("priority", error)
        if s.lock_memory:
            libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
            if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) == 0:
                self._libc = libc
                self.applied["lock_memory"] = "mlockall"
            else:
                self._refused("lock_memory", OSError(ctypes.get_errno(), os.strerror(ctypes.get_errno())))
        return self

    def __exit__(self, *exc) -> None:
        if self._libc is not None:
            self._libc.munlockall()
            self._libc = None
        if self._scheduler is not None:
            policy, param = self._scheduler
            os.sched_setscheduler(0, policy, param)
        if self._affinity is not None:
            os.sched_setaffinity(0, self._affinity)
        if self._qos_fd is not None:
            os.close(self._qos_fd)  # closing the file withdraws the request
            self._qos_fd = None

    def _refused(self, name: str, error: OSError) -> None:
        self.applied[name] = f"refused: {error}"
        log.warning("latency setting %s not applied: %s", name, error)
