"""The CiA 402 link, master and emulated nodes, over python-can's in-process virtual buses
(one per arm), in lockstep: the drives come up from their factory PDO mapping by SDO alone,
the state machine walks to operation enabled, and the closed loop through Controller.fmu
equals the direct loop with the bus description's rounding, written from its scalings, and
the standard's one period of actuation delay (synchronous RPDOs act at the next SYNC)."""

from __future__ import annotations

import contextlib
import math
import struct
import uuid

import can
import numpy as np
import pytest
from coflex.fmus.build import build_fmus
from coflex.hil.cia402 import eds
from coflex.hil.cia402 import profile as p
from coflex.hil.cia402.description import DEFAULT, BusDescription
from coflex.hil.cia402.emulator import Cia402Emulator
from coflex.hil.cia402.master import Cia402Master
from coflex.hil.controller_link import ControllerLink
from coflex.plant import ActuatorModel, Plant, default_parameters

from tests.reference.bus_rounding import cia402_loop
from tests.reference.hil_references import CIA402_GUEST_RUNS

PERIOD = 0.002
TIMEOUT = 5.0  # s per lockstep cycle: generous, nothing here waits for it unless a frame is lost


def _virtual_buses(description: BusDescription) -> tuple[dict, dict]:
    """Two sides' python-can virtual buses, one per bus of ``description``, on fresh channels."""
    channels = {name: f"cia402-{name}-{uuid.uuid4().hex[:8]}" for name in description.buses}
    return tuple({n: can.Bus(interface="virtual", channel=c) for n, c in channels.items()} for _ in range(2))


@contextlib.contextmanager
def link_of(description: BusDescription, buses=_virtual_buses, period: float = PERIOD, rpdo_timing: str = "sync"):
    """An emulator (of the testbed's plant, sampled every ``period`` s, its drives applying
    RPDOs as ``rpdo_timing`` says: with ``sync``, the standard's, one period from sample to
    torque, which is all the plant's actuator model has) and a master of ``description`` on
    the two sides' buses that ``buses(description)`` opens (default: fresh virtual ones); both
    stopped and the buses shut down afterwards."""
    emulator_buses, master_buses = buses(description)
    actuators = ActuatorModel(delay=period) if rpdo_timing == "sync" else ActuatorModel.ideal()
    emulator = Cia402Emulator(emulator_buses, description, plant=Plant(default_parameters(modes_per_beam=2), actuators),
                              period=period, rpdo_timing=rpdo_timing)
    master = Cia402Master(master_buses, description)
    emulator.start()
    master.connect()
    try:
        yield master, emulator
    finally:
        master.disconnect()
        emulator.stop()
        for bus in (*emulator_buses.values(), *master_buses.values()):
            bus.shutdown()


def _adapter_run(controller_fmu, faults, parameters, settings, cycles: int, description=None,
                 buses=_virtual_buses, clock="lockstep"):
    """Cia402Adapter against an emulator injecting ``faults`` over the two sides' buses that
    ``buses(description)`` opens (default: fresh virtual ones): (run, emulator)."""
    from coflex.hil.cia402.adapter import Cia402Adapter

    description = description or BusDescription.load()
    emulator_buses, adapter_buses = buses(description)
    emulator = Cia402Emulator(emulator_buses, description, faults=tuple(faults), clock=clock)
    emulator.start()
    try:
        run = Cia402Adapter(adapter_buses, description, controller_fmu, parameters, settings).run(cycles=cycles)
    finally:
        emulator.stop()
        for bus in (*emulator_buses.values(), *adapter_buses.values()):
            bus.shutdown()
    return run, emulator


@pytest.fixture
def link():
    with link_of(BusDescription.load()) as pair:
        yield pair


def _await(condition, timeout: float = 10.0) -> None:
    import time

    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, "condition not met in time"
        time.sleep(0.005)


def _mapping(node, mapping: int, n: int) -> list[int]:
    count = node.get_data(mapping + n - 1, 0)[0]
    return [struct.unpack("<I", node.get_data(mapping + n - 1, k))[0] >> 8 for k in range(1, count + 1)]


def test_configuration_maps_every_pdo_from_the_factory_mapping_by_sdo(link):
    master, emulator = link
    drive = emulator.node_of(master.drive_of(4))
    assert _mapping(drive, p.TPDO_MAPPING, 1) == [p.STATUSWORD << 8]  # the factory's
    master.configure()
    assert _mapping(drive, p.RPDO_MAPPING, 1) == [p.CONTROLWORD << 8, p.TARGET_TORQUE << 8]
    assert _mapping(drive, p.TPDO_MAPPING, 1) == [p.POSITION_ACTUAL << 8, p.VELOCITY_ACTUAL << 8]
    assert _mapping(drive, p.TPDO_MAPPING, 2) == [p.STATUSWORD << 8, p.TORQUE_ACTUAL << 8]
    assert drive.get_data(p.TPDO_COMMUNICATION, 2)[0] == p.SYNCHRONOUS
    assert struct.unpack("<I", drive.get_data(p.TPDO_COMMUNICATION + 2, 1))[0] & 0x80000000  # TPDO 3 off
    assert struct.unpack("<b", drive.get_data(p.MODES_OF_OPERATION_DISPLAY, 0))[0] == p.CYCLIC_SYNCHRONOUS_TORQUE
    assert struct.unpack("<H", drive.get_data(p.PRODUCER_HEARTBEAT_TIME, 0))[0] == 50
    assert struct.unpack("<I", drive.get_data(p.CONSUMER_HEARTBEAT_TIME, 1))[0] == 127 << 16 | 150
    assert all(emulator.node_of(d).nmt.state == "OPERATIONAL" for d in master.description.drives)


@pytest.fixture(scope="module")
def controller_fmu(tmp_path_factory):
    return build_fmus(tmp_path_factory.mktemp("fmus_cia402"))["Controller"]


@pytest.mark.parametrize("scenario, steps", [("fixed", 11000), ("adaptive", 11000)])  # the whole 22 s
def test_the_lockstep_loop_equals_the_direct_loop_with_the_buss_rounding(link, controller_fmu, scenario, steps):
    lockstep_equals_the_direct_loop(*link, controller_fmu, scenario, steps)


def one_bus_description(directory) -> BusDescription:
    """The testbed's description with every node on bus ``arm1`` (written into ``directory``)."""
    text = DEFAULT.read_text().replace('bus = "arm2"', 'bus = "arm1"')
    text = text.replace('[buses.arm2]\nchannel = "can1"\nbitrate = 1000000\n', "")
    (directory / "one_bus.toml").write_text(text)
    for name in ("drive.eds", "amplifier.eds"):
        (directory / name).write_text((DEFAULT.parent / name).read_text())
    description = BusDescription.load(directory / "one_bus.toml")
    assert list(description.buses) == ["arm1"] and len(description.nodes_on("arm1")) == 7
    return description


def test_both_arms_on_one_bus_equal_the_direct_loop_for_the_whole_adaptive_scenario(controller_fmu, tmp_path):
    """The layout with every node on one bus (a reduced rate's, or CAN FD's): the same nodes,
    one SYNC, one notifier thread; the whole 22 s adaptive scenario as over two buses."""
    description = one_bus_description(tmp_path)
    with link_of(description) as (master, emulator):
        lockstep_equals_the_direct_loop(master, emulator, controller_fmu, "adaptive", 11000)


@pytest.mark.parametrize("scenario", CIA402_GUEST_RUNS)
def test_the_guests_reduced_rate_keeps_the_500_hz_path(scenario):
    """The rate each scenario runs at over SocketCAN in the qemu guest (tests/test_cia402_vcan.py)
    moves the payload's path, with the bus's rounding, by under 1 mm and 5 mrad from the 500 Hz
    one (measured: 0.25 mm fixed, 0.42 mm adaptive), against tracking errors of 26 and 6.7 mm
    at their peaks: the same loop, sampled less often."""
    period, samples = CIA402_GUEST_RUNS[scenario]
    reduced = cia402_loop(scenario, samples, period)
    full = cia402_loop(scenario, round(22.0 / PERIOD) + 1, PERIOD)
    ticks = math.lcm(round(period / 1e-4), round(PERIOD / 1e-4))  # the common sampling instants, in 0.1 ms
    reduced, full = reduced[::ticks // round(period / 1e-4)], full[::ticks // round(PERIOD / 1e-4)]
    assert len(reduced) == len(full) > 100
    assert np.abs(reduced[:, :2] - full[:, :2]).max() < 1e-3
    assert np.abs(reduced[:, 2] - full[:, 2]).max() < 5e-3


def test_a_drive_of_another_vendor_works_from_the_bus_description_alone(controller_fmu, tmp_path):
    """Joint 3's drive has another EDS: another vendor id, manufacturer objects of its own and
    another factory mapping (target torque alone in RPDO 2, position and statusword in TPDO 3
    and 4). Only the bus description names it; configuration and the loop are unchanged."""
    other = eds.drive_objects(
        vendor="0x0000009A",
        factory_rpdos={2: (eds.mapping_entry(p.TARGET_TORQUE, 0, 16),)},
        factory_tpdos={3: (eds.mapping_entry(p.POSITION_ACTUAL, 0, 32),), 4: (eds.mapping_entry(p.STATUSWORD, 0, 16),)},
        vendor_objects=(eds.var(0x2100, "Current loop gain", eds.UNSIGNED32, "rw", "1200"),
                        eds.var(0x2101, "Motor pole pairs", eds.UNSIGNED8, "ro", "7")))
    eds.write(tmp_path / "other.eds", other, "Another vendor's servo drive")
    for name in ("drive.eds", "amplifier.eds"):
        (tmp_path / name).write_text((DEFAULT.parent / name).read_text())
    text = DEFAULT.read_text().replace('role = "joint 3"\n', 'role = "joint 3"\neds = "other.eds"\n')
    (tmp_path / "bus.toml").write_text(text)
    description = BusDescription.load(tmp_path / "bus.toml")
    assert description.drives[2].eds == tmp_path / "other.eds"
    with link_of(description) as (master, emulator):
        node = emulator.node_of(description.drives[2])
        assert node.object_dictionary[0x2100].default == 1200
        lockstep_equals_the_direct_loop(master, emulator, controller_fmu, "fixed", 200)
        assert struct.unpack("<I", node.get_data(p.TPDO_COMMUNICATION + 2, 1))[0] & 0x80000000  # factory TPDO 3 off
        assert struct.unpack("<I", node.get_data(p.RPDO_COMMUNICATION + 1, 1))[0] & 0x80000000  # factory RPDO 2 off


def lockstep_equals_the_direct_loop(master, emulator, controller_fmu, scenario: str, steps: int,
                                    period: float = PERIOD, direct: np.ndarray | None = None) -> None:
    """Configure, enable, run ``steps`` cycles of ``scenario`` through Controller.fmu and shut
    down; the payload's path equals ``direct``, the direct loop's with the description's
    rounding and, where the drives latch at the next SYNC, one period of actuation delay
    (computed here by default)."""
    assert emulator.period == period
    master.configure(period)
    master.enable()
    controller = ControllerLink(controller_fmu, period, {"mode": scenario})
    units = [d.newton_metres_per_unit for d in master.description.drives]
    poses = []
    try:
        for _ in range(steps + 1):
            sample = master.sample(TIMEOUT)
            assert sample is not None and all(s is p.State.OPERATION_ENABLED for s in sample.states)
            poses.append(emulator.plant.outputs().payload_pose)
            tau = controller.step(np.concatenate((sample.theta, sample.omega, sample.strain)))[:6]
            master.command([round(t / u) for t, u in zip(tau, units)], [p.Command.ENABLE_OPERATION] * 6)
    finally:
        controller.close()
    assert master.shutdown(TIMEOUT) == []
    for drive in emulator.drives:  # quick stop, zero torque, switch on disabled, pre-operational
        assert drive.state is p.State.SWITCH_ON_DISABLED and drive.torque_units == 0 and not drive.applying
    _await(lambda: all(emulator.node_of(d).nmt.state == "PRE-OPERATIONAL" for d in master.description.drives))
    if direct is None:  # the direct loop with the description's rounding alone (its scalings, no noise)
        delay = ActuatorModel(delay=period) if emulator.rpdo_timing == "sync" else None
        direct = cia402_loop(scenario, steps + 1, period, master.description, actuators=delay)
    np.testing.assert_allclose(np.array(poses), direct, rtol=0, atol=1e-9)
    assert np.ptp(direct[:, 0]) > 1e-4  # the payload moved


STOPS = {
    # fault: (stop reason, the last cycle the run may reach)
    "drop:joint2@50": ("sensor_timeout", 50 + 3),
    "drive_fault:joint5@40": ("drive_fault", 40 + 1),
    "drop:amplifier@30+1": ("completed", 80),  # one lost cycle: zero torque held, the run goes on
    "silent@60": ("sensor_timeout", 60 + 3),
    # lockstep: joint 3's TPDOs of cycles 40-42 come 50 cycles late: 3 cycles missing
    "delay:joint3=0.1@40+3": ("sensor_timeout", 40 + 2),
    "freeze:joint2@300": ("sensor_timeout", 300 + 4),  # caught once its velocity adds up to 10 counts
    "out_of_range:amplifier@45": ("out_of_range", 45),
    "out_of_range:joint6@45": ("out_of_range", 45),
    "error_frame@55": ("bus_error", 55 + 1),
}


@pytest.mark.parametrize("fault", STOPS)
def test_each_stop_path_ends_in_quick_stop_zero_torque_and_disabled_drives(controller_fmu, fault, tmp_path):
    stop_path_ends_as_the_table_says(controller_fmu, fault, tmp_path)


def stop_path_ends_as_the_table_says(controller_fmu, fault: str, tmp_path, deadline: float = 1.0,
                                     ready_timeout: float = 2.0, **link) -> None:
    """The adapter's run against ``fault`` stops for the reason of STOPS within its cycles, in
    quick stop with zero torque and disabled drives, the reason in hil.json (``link``: the
    buses and the emulator's clock, as :func:`_adapter_run` takes them)."""
    import json

    from coflex.hil.adapter import AdapterSettings
    from coflex.hil.emulator import Fault

    reason, last = STOPS[fault]
    settings = AdapterSettings(clock="lockstep", deadline=deadline, max_missed=3, ready_timeout=ready_timeout)
    run, emulator = _adapter_run(controller_fmu, [Fault.parse(fault)], {"mode": "adaptive"}, settings,
                                 cycles=81 if reason == "completed" else max(81, last + 5), **link)
    summary = run.summary
    assert summary.stop_reason == reason, summary.text()
    assert summary.cycles - 1 <= last, summary.text()
    if reason != "completed":
        assert summary.cycles - 1 >= int(fault.split("@")[1].split("+")[0])  # not before the fault
    assert summary.drives_disabled, summary.faults
    for drive in emulator.drives:
        assert drive.torque_units == 0 and not drive.applying
        assert drive.state in (p.State.SWITCH_ON_DISABLED, p.State.FAULT), drive.state
    _, path = run.write(tmp_path)
    assert json.loads(path.read_text())["stop_reason"] == reason


def test_the_drives_fault_when_the_masters_heartbeat_stops(link):
    """The drives consume the master's heartbeat (0x1016): when it stops for longer than the
    description's timeout, every drive turns its torque off, goes to fault and sends EMCY
    0x8130, in wall-clock time, which the master receives."""
    import time

    master, emulator = link
    master.configure()
    master.enable()
    master.start_heartbeat()
    for _ in range(20):
        assert master.sample(TIMEOUT) is not None
        master.command([100] * 6, [p.Command.ENABLE_OPERATION] * 6)
    assert all(d.applying for d in emulator.drives) and not master.emergencies
    master.stop_heartbeat()
    stopped = time.monotonic()
    _await(lambda: all(d.state is p.State.FAULT for d in emulator.drives))
    # the consumer time, at least the lockstep emulator's floor, after the last heartbeat (<= 50 ms before)
    limit = emulator.clock.heartbeat_limit(master.description.heartbeat.timeout_ms / 1000.0)
    assert time.monotonic() - stopped >= limit - master.description.heartbeat.master_ms / 1000.0
    assert all(d.torque_units == 0 and d.fault_code == p.EMCY_CODES["watchdog"] for d in emulator.drives)
    _await(lambda: len(master.emergencies) == 6)
    assert {struct.unpack_from("<H", data)[0] for _, data in master.emergencies} == {0x8130}
    sample = master.sample(TIMEOUT)
    assert sample is not None and set(sample.states) == {p.State.FAULT}


def test_a_node_that_never_boots_ends_the_start_before_any_drive_is_enabled(controller_fmu):
    from coflex.hil.adapter import AdapterSettings
    from coflex.hil.faults import Fault

    run, emulator = _adapter_run(controller_fmu, [Fault("not_ready", "joint4")], {"mode": "fixed"},
                                 AdapterSettings(clock="lockstep", ready_timeout=1.0), cycles=10)
    assert run.summary.stop_reason == "drives_not_ready" and "[4]" in run.summary.detail, run.summary.detail
    assert run.summary.controlled_cycles == 0
    assert all(d.state is p.State.SWITCH_ON_DISABLED and d.torque_units == 0 for d in emulator.drives)


@pytest.mark.parametrize("quiet", [2, 3])
def test_a_drive_without_commands_for_its_rpdo_deadline_faults_with_emcy_0x8250(link, quiet):
    """The RPDO deadline (event timer of RPDO 1, configured as 3 periods): in lockstep the
    emulated drive counts the served cycles without a command; 2 quiet cycles are within it,
    the 3rd is a fault: torque off, fault, EMCY 0x8250."""
    master, emulator = link
    master.configure(PERIOD, rpdo_timeout_cycles=3)
    assert all(struct.unpack("<H", emulator.node_of(d).get_data(p.RPDO_COMMUNICATION, 5))[0] == 6
               for d in master.description.drives)  # ms
    master.enable()
    for k in range(10 + quiet + 1):
        assert master.sample(TIMEOUT) is not None
        if not 10 <= k < 10 + quiet:
            master.command([50] * 6, [p.Command.ENABLE_OPERATION] * 6)
    sample = master.sample(TIMEOUT)
    if quiet < 3:
        assert set(sample.states) == {p.State.OPERATION_ENABLED} and not master.emergencies
        assert all(d.applying and d.torque_units == 50 for d in emulator.drives)
    else:
        assert set(sample.states) == {p.State.FAULT}
        assert all(not d.applying and d.fault_code == 0x8250 for d in emulator.drives)
        assert np.all(sample.torque == 0)  # torque actual
        _await(lambda: len(master.emergencies) == 6)
        assert {struct.unpack_from("<H", data)[0] for _, data in master.emergencies} == {0x8250}


@pytest.mark.realtime
def test_in_real_time_a_stalled_loop_whose_heartbeat_goes_on_faults_the_drives_by_their_rpdo_deadline():
    """Real time: the plant follows the wall clock, and a loop that stops sending (SYNC and
    RPDOs) while its heartbeat thread goes on is caught by each drive's RPDO deadline, not by
    the heartbeat consumer. The deadline here is 50 periods (100 ms), so that only the stall,
    not this machine's scheduling, can reach it."""
    import time

    description = BusDescription.load()
    emulator_buses, master_buses = _virtual_buses(description)
    emulator = Cia402Emulator(emulator_buses, description, clock="realtime")
    master = Cia402Master(master_buses, description)
    emulator.start()
    master.connect()
    try:
        master.configure(PERIOD, rpdo_timeout_cycles=50)
        master.enable()
        master.start_heartbeat()
        start = time.monotonic()
        first = (start, start)
        for k in range(100):
            time.sleep(max(0.0, start + k * PERIOD - time.monotonic()))
            before = time.monotonic()
            master.sample(TIMEOUT)
            first = first if k else (before, time.monotonic())
            master.command([0] * 6, [p.Command.ENABLE_OPERATION] * 6)
        stalled = time.monotonic()
        _await(lambda: all(d.last_command is not None and d.last_command >= before for d in emulator.drives))
        plant_time = emulator.plant.time  # the wall time from the first SYNC to the last RPDO's arrival
        assert before - first[1] <= plant_time <= time.monotonic() - first[0]
        _await(lambda: all(d.state is p.State.FAULT for d in emulator.drives), timeout=5.0)
        assert time.monotonic() - stalled >= 0.1 - PERIOD
        assert all(d.fault_code == 0x8250 for d in emulator.drives)
        _await(lambda: len(master.emergencies) >= 6)
        assert {struct.unpack_from("<H", data)[0] for _, data in master.emergencies} == {0x8250}
        assert max(master.heartbeat_ages().values()) < 0.5  # the nodes' heartbeats went on
        # the faults acted at their time: the plant was integrated up to then
        assert emulator.plant.time >= plant_time + 0.1 - PERIOD
    finally:
        master.disconnect()
        emulator.stop()
        for bus in (*emulator_buses.values(), *master_buses.values()):
            bus.shutdown()


def test_a_late_tpdo_is_never_taken_for_a_later_cycles_own(controller_fmu):
    """PDOs carry no cycle counter. Joint 3's TPDOs of cycle 40 come two cycles late (a 4 ms
    delay in lockstep time), just before cycle 42's own: cycle 40 misses them, and cycle 42,
    which gets both, is discarded as mixed rather than read from either."""
    from coflex.hil.adapter import AdapterSettings
    from coflex.hil.faults import Fault

    run, _ = _adapter_run(controller_fmu, [Fault.parse("delay:joint3=0.004@40+1")], {"mode": "fixed"},
                          AdapterSettings(clock="lockstep", deadline=0.5), cycles=60)
    assert run.summary.stop_reason == "completed", run.summary.text()
    assert np.flatnonzero(run.table["fresh"] == 0).tolist() == [40, 42]
    assert run.summary.missed_frames == {"0x183@arm1": 2, "0x283@arm1": 2}
