"""canopen's network with periodic frames (heartbeats) that work on every kernel and cost one
thread per process, not one per frame."""

from __future__ import annotations

import heapq
import itertools
import threading
import time

import can
import canopen
from canopen.network import PeriodicMessageTask


class _Schedule:
    """Sends every periodic frame of the process that the kernel cannot send itself, from one
    thread, each on its own bus in its own period. A frame more than a period late (a stalled
    process) is sent once and its schedule restarts, rather than in a burst."""

    def __init__(self) -> None:
        self._tasks: list[tuple[float, int, _ScheduledTask]] = []  # (due, order, task): a heap
        self._order = itertools.count()
        self._changed = threading.Condition()
        self._thread: threading.Thread | None = None

    def add(self, task: _ScheduledTask) -> None:
        with self._changed:
            heapq.heappush(self._tasks, (time.monotonic(), next(self._order), task))
            if self._thread is None or not self._thread.is_alive():
                self._thread = threading.Thread(target=self._run, daemon=True, name="canopen-periodic-frames")
                self._thread.start()
            self._changed.notify()

    def _run(self) -> None:
        while True:
            with self._changed:
                while self._tasks and self._tasks[0][2].stopped:
                    heapq.heappop(self._tasks)
                if not self._tasks:
                    self._changed.wait()
                    continue
                due, _, task = self._tasks[0]
                now = time.monotonic()
                if due > now:
                    self._changed.wait(due - now)
                    continue
                heapq.heapreplace(self._tasks, (max(due + task.period, now), next(self._order), task))
            task.send()


_SCHEDULE = _Schedule()


class _ScheduledTask:
    """One periodic frame sent by the process's schedule; canopen's task interface (stop)."""

    def __init__(self, bus: can.BusABC, msg: can.Message, period: float):
        self.bus, self.msg, self.period = bus, msg, float(period)
        self.stopped = False
        _SCHEDULE.add(self)

    def send(self) -> None:
        if self.stopped:
            return
        try:
            self.bus.send(self.msg)
        except can.CanError:
            pass  # a bus that cannot send now: the next period tries again, the consumer judges

    def modify_data(self, msg: can.Message) -> None:
        self.msg = msg

    def stop(self) -> None:
        self.stopped = True


class _PeriodicTask(PeriodicMessageTask):
    """On SocketCAN the kernel's broadcast manager; where there is none (``can-bcm`` not
    loaded, another interface) the process's schedule."""

    def _start(self) -> None:
        if type(self.bus).__name__ == "SocketcanBus":
            try:
                self._task = self.bus.send_periodic(self.msg, self.period)
                return
            except OSError:
                pass
        self._task = _ScheduledTask(self.bus, self.msg, self.period)


class Network(canopen.Network):
    def send_periodic(self, can_id: int, data: bytes, period: float, remote: bool = False) -> PeriodicMessageTask:
        return _PeriodicTask(can_id, data, period, self.bus, remote)
