"""The CiA 402 link over SocketCAN (python-can's ``socketcan`` interface), the whole 22 s of
both scenarios in lockstep through Controller.fmu, each equal to the direct loop with the bus
description's rounding: the fixed-gain one over ``vcan1`` + ``vcan2`` (the shipped layout, one
bus per arm), the adaptive one with both arms on ``vcan1``. The drives are configured from
their factory mapping by SDO and shut down by quick stop each time.

Where the kernel has no vcan, ``tests/conftest.py`` runs this module in the qemu guest, where
a cycle costs 20-60 ms (against 1.3 ms on the host), so each scenario runs at a reduced rate
(tests/reference/hil_references.py: ``CIA402_GUEST_RUNS``), which one bus carries too, and
the direct loops come from the host (``COFLEX_REFERENCE_DIR``). The same scenarios at 500 Hz
run over the in-process virtual buses in tests/test_cia402_link.py."""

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

from tests.helpers import one_cpu
from tests.reference.hil_references import CIA402_GUEST_RUNS, reference
from tests.test_cia402_link import lockstep_equals_the_direct_loop, one_bus_description

pytestmark = pytest.mark.vcan

#: interfaces of their own (not the DBC tests' vcan0), so that the guest can run both side by side
CHANNELS = {"arm1": "vcan1", "arm2": "vcan2"}


@pytest.fixture(scope="module")
def channels():
    """A vcan interface per arm, made where there is none."""
    for channel in CHANNELS.values():
        if subprocess.run(["ip", "link", "show", channel], capture_output=True, check=False).returncode != 0:
            subprocess.run(["ip", "link", "add", "dev", channel, "type", "vcan"], check=True)
            subprocess.run(["ip", "link", "set", "up", channel], check=True)
    return CHANNELS


@pytest.fixture(scope="module")
def controller_fmu(tmp_path_factory):
    prebuilt = os.environ.get("COFLEX_FMU_DIR")
    if prebuilt:
        return Path(prebuilt) / "Controller.fmu"
    from coflex.fmus.build import build_fmus

    return build_fmus(tmp_path_factory.mktemp("fmus"))["Controller"]


def _whole_scenario_over_socketcan(description: BusDescription, channels: dict, controller_fmu,
                                   scenario: str) -> None:
    period, samples = CIA402_GUEST_RUNS[scenario]
    with one_cpu():
        emulator_buses = {name: open_bus("socketcan", channels[name]) for name in description.buses}
        master_buses = {name: open_bus("socketcan", channels[name]) for name in description.buses}
        emulator = Cia402Emulator(emulator_buses, description, plant=Plant(default_parameters(modes_per_beam=2)),
                                  period=period)
        master = Cia402Master(master_buses, description)
        emulator.start()
        master.connect()
        try:
            lockstep_equals_the_direct_loop(master, emulator, controller_fmu, scenario, samples - 1, period,
                                            direct=reference(f"cia402_{scenario}_guest"))
        finally:
            master.disconnect()
            emulator.stop()
            for bus in (*emulator_buses.values(), *master_buses.values()):
                bus.shutdown()


def test_the_whole_fixed_scenario_over_two_vcan_buses_equals_the_direct_loop(channels, controller_fmu):
    _whole_scenario_over_socketcan(BusDescription.load(), channels, controller_fmu, "fixed")


def test_the_whole_adaptive_scenario_with_both_arms_on_one_vcan_bus_equals_the_direct_loop(channels, controller_fmu,
                                                                                          tmp_path):
    _whole_scenario_over_socketcan(one_bus_description(tmp_path), channels, controller_fmu, "adaptive")
