"""The CiA 402 link over SocketCAN (python-can's ``socketcan`` interface): the whole 22 s
scenarios in lockstep through Controller.fmu, the drives configured from their factory
mapping, equal to the direct loop with the bus description's rounding, and the shutdown.

Where the kernel has no vcan, ``tests/conftest.py`` runs this module in the qemu guest, which
is 20-40 times slower than the host: so the scenarios run at 100 Hz (2200 cycles each; the
loop tracks as at 500 Hz: 3.58 against 3.50 mm RMS adaptive, 14.83 against 14.80 mm fixed),
the fixed one in the shipped layout (one bus per arm, vcan0 and vcan1) and the adaptive one
with both arms on one bus (at 100 Hz one bus carries the whole layout at 23 % of 1 Mbit/s).
The 500 Hz runs are over the in-process virtual buses in tests/test_cia402_link.py."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest
from coflex.hil import open_bus
from coflex.hil.cia402.description import DEFAULT, BusDescription
from coflex.hil.cia402.emulator import Cia402Emulator
from coflex.hil.cia402.master import Cia402Master
from coflex.plant import Plant, default_parameters

from tests.test_cia402_link import lockstep_equals_the_direct_loop

pytestmark = pytest.mark.vcan

FIRST = os.environ.get("COFLEX_VCAN_CHANNEL", "vcan0")
SECOND = "vcan1"
PERIOD = 0.01  # 100 Hz: see the module's text
STEPS = 2200  # the trajectory's 20 s and 2 s of holding


@pytest.fixture(scope="module")
def second_vcan():
    """vcan0 (the guest has it) and a second vcan interface for arm 2."""
    if subprocess.run(["ip", "link", "show", SECOND], capture_output=True, check=False).returncode != 0:
        subprocess.run(["ip", "link", "add", "dev", SECOND, "type", "vcan"], check=True)
        subprocess.run(["ip", "link", "set", "up", SECOND], check=True)
    return SECOND


@pytest.fixture(scope="module")
def controller_fmu(tmp_path_factory):
    prebuilt = os.environ.get("COFLEX_FMU_DIR")
    if prebuilt:
        return Path(prebuilt) / "Controller.fmu"
    from coflex.fmus.build import build_fmus

    return build_fmus(tmp_path_factory.mktemp("fmus"))["Controller"]


def _run(description: BusDescription, channels: dict[str, str], controller_fmu: Path, scenario: str) -> None:
    emulator_buses = {name: open_bus("socketcan", channel) for name, channel in channels.items()}
    master_buses = {name: open_bus("socketcan", channel) for name, channel in channels.items()}
    emulator = Cia402Emulator(emulator_buses, description, plant=Plant(default_parameters(modes_per_beam=2)),
                              period=PERIOD)
    master = Cia402Master(master_buses, description)
    emulator.start()
    master.connect()
    try:
        lockstep_equals_the_direct_loop(master, emulator, controller_fmu, scenario, STEPS, PERIOD)
    finally:
        master.disconnect()
        emulator.stop()
        for bus in (*emulator_buses.values(), *master_buses.values()):
            bus.shutdown()


def test_the_fixed_scenario_over_one_vcan_bus_per_arm_equals_the_direct_loop(second_vcan, controller_fmu):
    _run(BusDescription.load(), {"arm1": FIRST, "arm2": second_vcan}, controller_fmu, "fixed")


def test_the_adaptive_scenario_with_both_arms_on_one_vcan_bus_equals_the_direct_loop(controller_fmu, tmp_path):
    text = DEFAULT.read_text().replace('bus = "arm2"', 'bus = "arm1"')
    text = text.replace('[buses.arm2]\nchannel = "can1"\nbitrate = 1000000\n', "")
    (tmp_path / "one_bus.toml").write_text(text)
    for name in ("drive.eds", "amplifier.eds"):
        (tmp_path / name).write_text((DEFAULT.parent / name).read_text())
    description = BusDescription.load(tmp_path / "one_bus.toml")
    assert list(description.buses) == ["arm1"] and len(description.nodes_on("arm1")) == 7
    _run(description, {"arm1": FIRST}, controller_fmu, "adaptive")
