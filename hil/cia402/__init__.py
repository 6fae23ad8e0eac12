"""HIL with off-the-shelf drives: CANopen, CiA 402 drives in cyclic synchronous torque mode and
the strain amplifier as a CiA 401 node, built on the canopen library. The layout comes from a
bus description file (:mod:`hil.cia402.description`; the testbed's: ``testbed.toml``)."""

from .budget import cia402_budget
from .description import BusDescription, BusDescriptionError
from .emulator import Cia402Emulator
from .master import Cia402Master, LinkError, Sample

__all__ = ["BusDescription", "BusDescriptionError", "Cia402Emulator", "Cia402Master", "LinkError", "Sample",
           "cia402_budget"]
