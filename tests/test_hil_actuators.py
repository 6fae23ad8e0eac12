"""Both drive emulators with an actuator model (a delay of 1.5 periods, joint friction,
torque-constant errors) in lockstep over python-can's virtual buses: the payload's path equals
the direct loop with the same actuators and the bus's rounding (tests/reference/bus_rounding.py,
written from the DBC's numbers and the bus description's scalings) to 1e-9 m."""

from __future__ import annotations

import threading
import uuid

import numpy as np
import pytest
from coflex.controller import ControllerConfig
from coflex.fmus.build import build_fmus
from coflex.hil import AdapterSettings, DriveEmulator, HilAdapter, Protocol, open_bus
from coflex.plant import ActuatorModel, Plant, default_parameters

from tests.reference.bus_rounding import cia402_loop, rounded_loop

ACTUATORS = ActuatorModel(delay=0.003, coulomb_friction=0.2, viscous_friction=0.02,
                          torque_constant_error=(0.05, 0.0, -0.05, 0.05, 0.0, -0.05))
CYCLES = 400


@pytest.fixture(scope="module")
def controller_fmu(tmp_path_factory):
    return build_fmus(tmp_path_factory.mktemp("fmus"))["Controller"]


def test_the_dbc_emulators_actuators_are_the_direct_loops(controller_fmu):
    protocol = Protocol.load("classic")
    channel = f"actuators-{uuid.uuid4().hex[:8]}"
    buses = [open_bus("virtual", channel) for _ in range(2)]
    emulator = DriveEmulator(buses[0], protocol, Plant(default_parameters(), ACTUATORS), clock="lockstep")
    stop = threading.Event()
    thread = threading.Thread(target=emulator.serve, kwargs={"stop": stop}, daemon=True)
    thread.start()
    try:
        run = HilAdapter(buses[1], protocol, controller_fmu, {"mode": "adaptive"},
                         AdapterSettings(clock="lockstep", deadline=5.0)).run(cycles=CYCLES)
    finally:  # run() returns once the drives have confirmed the shutdown
        stop.set()
        thread.join(timeout=10)
        for bus in buses:
            bus.shutdown()
    assert run.summary.stop_reason == "completed", run.summary.detail
    poses = emulator.trace()["payload_pose"][:CYCLES]
    direct = rounded_loop(protocol, ControllerConfig(mode="adaptive", implementation="compiled"), CYCLES,
                          actuators=ACTUATORS)
    np.testing.assert_allclose(poses, direct, rtol=0, atol=1e-9)
    ideal = rounded_loop(protocol, ControllerConfig(mode="adaptive", implementation="compiled"), CYCLES)
    assert np.abs(ideal - direct).max() > 1e-4  # the actuators act


def test_latching_drives_refuse_a_delay_shorter_than_their_latching():
    from coflex.hil.cia402.emulator import latched_plant

    with pytest.raises(ValueError, match="actuation delay 0.001 s: the drives latch each torque at the next SYNC"):
        latched_plant(Plant(default_parameters(), ActuatorModel(delay=0.001)), 0.002)
    assert latched_plant(Plant(default_parameters(), ActuatorModel.testbed()), 0.002).actuators.delay == 0.0


@pytest.mark.parametrize("rpdo_timing", ["arrival", "sync"])
def test_the_cia402_emulators_actuators_are_the_direct_loops(controller_fmu, rpdo_timing):
    """With the standard's timing the drives' next-SYNC latching is one period of the actuator
    model's 1.5 (the plant gets the other half), not an addition to it."""
    from coflex.hil.cia402.description import BusDescription
    from coflex.hil.cia402.emulator import Cia402Emulator
    from coflex.hil.cia402.master import Cia402Master

    from tests.test_cia402_link import _virtual_buses, lockstep_equals_the_direct_loop

    description = BusDescription.load()
    emulator_buses, master_buses = _virtual_buses(description)
    emulator = Cia402Emulator(emulator_buses, description, plant=Plant(default_parameters(), ACTUATORS),
                              rpdo_timing=rpdo_timing)
    master = Cia402Master(master_buses, description)
    emulator.start()
    master.connect()
    try:
        direct = cia402_loop("adaptive", CYCLES + 1, 0.002, description, actuators=ACTUATORS)
        lockstep_equals_the_direct_loop(master, emulator, controller_fmu, "adaptive", CYCLES, direct=direct)
    finally:
        master.disconnect()
        emulator.stop()
        for bus in (*emulator_buses.values(), *master_buses.values()):
            bus.shutdown()
