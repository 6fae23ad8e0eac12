"""The CiA 402 link over SocketCAN (python-can's ``socketcan`` interface): both scenarios in
lockstep through Controller.fmu (the whole 22 s with ``COFLEX_CIA402_WHOLE=1``), each equal to
the direct loop with the bus description's rounding: the fixed-gain one over ``vcan1`` and
``vcan2`` (the shipped layout, one bus per arm), the adaptive one with both arms on ``vcan1``.
The drives are configured from their factory mapping by SDO and shut down by quick stop each
time; and three of the stop paths through the adapter, each ending in quick stop and zero
torque with its reason in hil.json.

Where the kernel has no vcan, ``tests/conftest.py`` runs this module in the qemu guest, where
a cycle costs 30-160 ms (against 1.3 ms on the host), so each scenario runs at a reduced rate
(tests/reference/hil_references.py: ``CIA402_GUEST_RUNS``), which one bus carries too, and
the direct loops come from the host (``COFLEX_REFERENCE_DIR``). There the whole 22 s take
360 s (fixed) and 257 s (adaptive) beside the other vcan tests, which took CI's run from 15
to 20 minutes: by default the runs stop after their first ``SHORT_TIME`` seconds, and
``COFLEX_CIA402_WHOLE=1`` runs the whole 22 s (what docs/cia402.md reports). The same
scenarios at 500 Hz run whole over the in-process virtual buses in tests/test_cia402_link.py."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest
from coflex.hil import open_bus
from coflex.hil.cia402.description import BusDescription
from coflex.hil.clock import Lockstep

from tests.helpers import one_cpu
from tests.reference.hil_references import CIA402_GUEST_RUNS, reference
from tests.test_cia402_link import (
    link_of,
    lockstep_equals_the_direct_loop,
    one_bus_description,
    stop_path_ends_as_the_table_says,
)

pytestmark = pytest.mark.vcan

SHORT_TIME = 2.0  # s of each scenario run by default (the payload has moved by then)
WHOLE = os.environ.get("COFLEX_CIA402_WHOLE", "") not in ("", "0")

#: interfaces of their own, apart from the DBC tests' vcan0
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


def _socketcan_buses(channels: dict):
    """What opens two sides' SocketCAN buses for a description, on ``channels`` (bus name -> interface)."""
    return lambda description: tuple({name: open_bus("socketcan", channels[name]) for name in description.buses}
                                     for _ in range(2))


def _scenario_over_socketcan(description: BusDescription, channels: dict, controller_fmu, scenario: str) -> None:
    period, samples = CIA402_GUEST_RUNS[scenario]
    steps = samples - 1 if WHOLE else round(SHORT_TIME / period)
    # the guest's references (tests/reference/hil_references.py) are the direct loop without a
    # delay: the drives apply each RPDO on arrival here
    with one_cpu(), link_of(description, _socketcan_buses(channels), period, rpdo_timing="arrival") as (master,
                                                                                                      emulator):
        lockstep_equals_the_direct_loop(master, emulator, controller_fmu, scenario, steps, period,
                                        direct=reference(f"cia402_{scenario}_guest")[:steps + 1])


def test_the_fixed_scenario_over_two_vcan_buses_equals_the_direct_loop(channels, controller_fmu):
    _scenario_over_socketcan(BusDescription.load(), channels, controller_fmu, "fixed")


def test_the_adaptive_scenario_with_both_arms_on_one_vcan_bus_equals_the_direct_loop(channels, controller_fmu,
                                                                                          tmp_path):
    _scenario_over_socketcan(one_bus_description(tmp_path), channels, controller_fmu, "adaptive")


#: the stop paths whose frames SocketCAN itself carries differently (EMCY, TPDOs that stop
#: coming, an error frame through the kernel); every row of the table runs on virtual buses
GUEST_STOPS = ("drive_fault:joint5@40", "drop:joint2@50", "error_frame@55")


@pytest.mark.parametrize("fault", GUEST_STOPS)
def test_a_stop_path_over_socketcan_ends_in_quick_stop_zero_torque_and_disabled_drives(channels, controller_fmu,
                                                                                     fault, tmp_path):
    """As on the virtual buses, through Cia402Adapter over both vcan buses; the deadlines and
    the heartbeats' lockstep floor at 5 s, as only a lost frame waits for them in lockstep and
    the guest under load may take a second for a cycle."""
    with one_cpu():
        stop_path_ends_as_the_table_says(controller_fmu, fault, tmp_path, deadline=5.0, ready_timeout=60.0,
                                         buses=_socketcan_buses(channels), clock=Lockstep(heartbeat_floor=5.0))
