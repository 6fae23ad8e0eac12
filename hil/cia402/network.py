"""canopen's network with periodic frames (heartbeats) that work on every kernel."""

from __future__ import annotations

import can
import canopen
from canopen.network import PeriodicMessageTask


class _PeriodicTask(PeriodicMessageTask):
    """python-can's periodic send (on SocketCAN the kernel's broadcast manager), or where the
    kernel has no CAN_BCM (``can-bcm`` not loaded) python-can's thread-based task."""

    def _start(self) -> None:
        try:
            self._task = self.bus.send_periodic(self.msg, self.period)
        except OSError:
            self._task = can.BusABC._send_periodic_internal(self.bus, self.msg, self.period)


class Network(canopen.Network):
    def send_periodic(self, can_id: int, data: bytes, period: float, remote: bool = False) -> PeriodicMessageTask:
        return _PeriodicTask(can_id, data, period, self.bus, remote)
