"""An independent, strict CANopen device set for testing coflex's CiA 402 master.

Written from CiA 301 / 402 / 401 alone, on raw python-can frames (neither the canopen
library nor anything of coflex.hil): six CiA 402 servo drives (joints 1..6 = nodes 1..6)
and a CiA 401 analog-input module (strain amplifier, node 7) in lockstep with a
``coflex.plant.Plant``. See :mod:`.device_set` for the conversions and the timing,
:mod:`.core`, :mod:`.cia402` and :mod:`.cia401` for what "strict" means.

Files: ``strict_testbed.toml`` (drives 1-3 with 8 PDOs each on bus ``arm1``, drives 4-6 with
2 PDOs each and the amplifier on ``arm2``), ``strict_one_bus.toml`` (all seven nodes on
``arm1``), the EDS files ``drive_8pdo.eds``, ``drive_2pdo.eds``, ``amplifier.eds``
(written by ``python -m tests.strict_drives.eds_gen``).
"""

from pathlib import Path

from .cia401 import Cia401AnalogInputs
from .cia402 import Cia402Drive
from .core import Node, SdoAbort
from .device_set import Layout, LayoutError, NodeSpec, StrictDriveSet, load_layout

HERE = Path(__file__).resolve().parent
TWO_BUSES = HERE / "strict_testbed.toml"
ONE_BUS = HERE / "strict_one_bus.toml"

__all__ = ["Cia401AnalogInputs", "Cia402Drive", "Layout", "LayoutError", "Node", "NodeSpec", "ONE_BUS",
           "SdoAbort",
           "StrictDriveSet", "TWO_BUSES", "load_layout"]
