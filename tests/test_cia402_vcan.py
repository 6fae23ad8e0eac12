"""The CiA 402 link over SocketCAN: both arms' buses on ``vcan0`` and ``vcan1`` (python-can's
``socketcan`` interface), the drives configured from their factory mapping, a lockstep run
through Controller.fmu equal to the direct loop with the bus description's rounding, and the
shutdown. Where the kernel has no vcan, ``tests/conftest.py`` runs this module in the qemu
guest, and there a short run: a CiA 402 lockstep cycle costs 170-400 ms in the guest under CI's
load (the whole 22 s scenario at 100 Hz took 379 s over two buses, 887 s over one), against
1.9 ms on the host. The whole 22 s scenarios, in both layouts, run over the in-process virtual
buses in tests/test_cia402_link.py."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest

from coflex.hil import open_bus
from coflex.hil.cia402.description import BusDescription
from coflex.hil.cia402.emulator import Cia402Emulator
from coflex.hil.cia402.master import Cia402Master
from coflex.plant import Plant, default_parameters
from tests.test_cia402_link import lockstep_equals_the_direct_loop

pytestmark = pytest.mark.vcan

CHANNELS = {"arm1": os.environ.get("COFLEX_VCAN_CHANNEL", "vcan0"), "arm2": "vcan1"}


@pytest.fixture(scope="module")
def channels():
    """vcan0 (the guest has it) and a second vcan interface for arm 2."""
    second = CHANNELS["arm2"]
    if subprocess.run(["ip", "link", "show", second], capture_output=True, check=False).returncode != 0:
        subprocess.run(["ip", "link", "add", "dev", second, "type", "vcan"], check=True)
        subprocess.run(["ip", "link", "set", "up", second], check=True)
    return CHANNELS


@pytest.fixture(scope="module")
def controller_fmu(tmp_path_factory):
    prebuilt = os.environ.get("COFLEX_FMU_DIR")
    if prebuilt:
        return Path(prebuilt) / "Controller.fmu"
    from fmus.build import build_fmus

    return build_fmus(tmp_path_factory.mktemp("fmus"))["Controller"]


def test_the_link_over_two_vcan_buses_equals_the_direct_loop(channels, controller_fmu):
    description = BusDescription.load()
    emulator_buses = {name: open_bus("socketcan", channel) for name, channel in channels.items()}
    master_buses = {name: open_bus("socketcan", channel) for name, channel in channels.items()}
    emulator = Cia402Emulator(emulator_buses, description, plant=Plant(default_parameters(modes_per_beam=2)))
    master = Cia402Master(master_buses, description)
    emulator.start()
    master.connect()
    try:
        lockstep_equals_the_direct_loop(master, emulator, controller_fmu, "fixed", 150)
    finally:
        master.disconnect()
        emulator.stop()
        for bus in (*emulator_buses.values(), *master_buses.values()):
            bus.shutdown()
