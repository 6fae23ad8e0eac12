"""Hardware in the loop over CAN: the protocols (a DBC read with cantools; CANopen CiA 402 in
:mod:`hil.cia402`), the one loop that runs Controller.fmu against the testbed's drives over
either (:mod:`hil.loop`, through a :class:`hil.link.DriveLink`), the safety envelope
(:mod:`hil.supervisor`), and drive emulators for tests."""

from .adapter import AdapterSettings, DbcLink, HilAdapter, HilRun, HilSummary, StopReason
from .budget import can_budget
from .bus import open_bus
from .emulator import DriveEmulator, Fault
from .errors import HilError, Stop
from .link import DriveLink, Emulator, serve_until
from .loop import HilLoop
from .protocol import Protocol, ProtocolError

__all__ = ["AdapterSettings", "DbcLink", "DriveEmulator", "DriveLink", "Emulator", "Fault", "HilAdapter", "HilError",
           "HilLoop", "HilRun", "HilSummary", "Protocol", "ProtocolError", "Stop", "StopReason", "can_budget",
           "open_bus", "serve_until"]
