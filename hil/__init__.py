"""Hardware in the loop over CAN: the protocol (a DBC read with cantools), the adapter that
runs Controller.fmu against the testbed's drives, and a drive emulator for tests."""

from .adapter import AdapterSettings, HilAdapter, HilRun, HilSummary, StopReason
from .budget import can_budget
from .bus import open_bus
from .emulator import DriveEmulator, Fault
from .protocol import Protocol, ProtocolError

__all__ = ["AdapterSettings", "DriveEmulator", "Fault", "HilAdapter", "HilRun", "HilSummary", "Protocol",
           "ProtocolError", "StopReason", "can_budget", "open_bus"]
