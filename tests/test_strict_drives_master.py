"""coflex's CiA 402 master against the strict device set (tests/strict_drives), written from
CiA 301 / 402 / 401 alone by someone who never read hil/: drives with 8 and with 2 PDOs per
direction and no RPDO event timer, an amplifier without RPDOs, another rated torque and
velocity unit, synchronous RPDOs acting from the next SYNC, the heartbeat consumer armed in
every state. Over python-can's virtual buses, in lockstep (the set steps its plant when every
bus has seen the SYNC): configuration and enable from the EDS files alone; the scenarios
through Controller.fmu equal to the direct loop with one period of actuation delay and the
set's rounding; every stop path ends with the drives disabled and not faulted (a drive fault
stays a fault); two runs in a row; a drive left in fault refused, and reset on request.

Each scenario runs its whole 22 s (11 000 cycles; 35-50 s each on a loaded 2-core host, the direct
loop included); ``COFLEX_STRICT_SECONDS=2`` runs its first 2 s instead."""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import struct
import time
import uuid

import can
import numpy as np
import pytest
from coflex.closed_loop import run_closed_loop, scenario_config
from coflex.fmus.build import build_fmus
from coflex.hil.adapter import AdapterSettings, StopReason
from coflex.hil.cia402 import profile as p
from coflex.hil.cia402.adapter import Cia402Adapter
from coflex.hil.cia402.description import BusDescription
from coflex.hil.cia402.master import Cia402Master, ConfigurationError
from coflex.hil.supervisor import Envelope
from coflex.plant import ActuatorModel, Plant, SensorModel, default_parameters, testbed

from tests.strict_drives import ONE_BUS, TWO_BUSES, StrictDriveSet

PERIOD = 0.002
MASTER = 127  # the master's node id (its heartbeat is 0x77F)
SECONDS = float(os.environ.get("COFLEX_STRICT_SECONDS", "22"))  # of each scenario
# the strict set's scalings (its docstring): 2^18 counts per revolution, 1e-3 rad/s, per mille of 2 N m, 5e-8
STRICT_ROUNDING = SensorModel(encoder_counts_per_rev=262144, rate_resolution=1e-3, rate_noise_rms=0,
                              strain_noise_rms=0, strain_resolution=5e-8, torque_resolution=2000e-6)
# In lockstep the machine's scheduling, not the bus, paces the threads that send and watch the
# heartbeats (hil/clock.py's floor for coflex's own emulator is 1 s): the copies of the strict
# layouts the tests run on give the drives' heartbeat consumers 1 s instead of the files' 150 ms,
# beyond this loaded host's stalls; the stalled-loop test keeps the files' 150 ms.
HEARTBEAT_TIMEOUT_MS = 1000


def lockstep_layout(directory, layout=TWO_BUSES, node: int | None = None, edit=None):
    """A copy of ``layout`` and the strict EDS files in ``directory``, with the lockstep
    heartbeat timeout; ``edit`` (text -> text) changes the EDS file of node ``node``."""
    for source in TWO_BUSES.parent.glob("*.eds"):
        shutil.copy(source, directory / source.name)
    text = layout.read_text().replace("timeout_ms = 150", f"timeout_ms = {HEARTBEAT_TIMEOUT_MS}")
    assert f"timeout_ms = {HEARTBEAT_TIMEOUT_MS}" in text
    if edit is not None:
        entry = re.search(rf'id = {node}\nrole = "[^"]+"\nbus = "\w+"\neds = "([^"]+)"', text)
        name = entry.group(1)
        (directory / f"edited_{name}").write_text(edit((directory / name).read_text()))
        text = text.replace(entry.group(0), entry.group(0).replace(f'eds = "{name}"', f'eds = "edited_{name}"'))
    path = directory / layout.name
    path.write_text(text)
    return path


@pytest.fixture(scope="module")
def layouts(tmp_path_factory) -> dict:
    return {name: lockstep_layout(tmp_path_factory.mktemp(name.replace(" ", "_")), layout)
            for name, layout in (("two buses", TWO_BUSES), ("one bus", ONE_BUS))}


class Wire(can.BusABC):
    """The strict set's side of a virtual bus, with the faults of a cable: once it has received
    SYNC ``after``, the frames the set would send with a CAN-ID in ``cut_out`` are lost (from the
    TPDOs of SYNC ``after`` on), and those with one in ``cut_in`` never reach the set."""

    def __init__(self, channel: str):
        super().__init__(channel=channel)
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.syncs = 0
        self.after = 0
        self.cut_out: set[int] = set()
        self.cut_in: set[int] = set()

    def cut(self, after: int, out=(), into=()) -> None:
        self.after, self.cut_out, self.cut_in = after, set(out), set(into)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if msg.arbitration_id in self.cut_out and self.syncs > self.after:
            return
        self.bus.send(msg, timeout)

    def _recv_internal(self, timeout):
        msg = self.bus.recv(timeout)
        if msg is not None and msg.arbitration_id == p.SYNC_COB_ID:
            self.syncs += 1
        if msg is not None and msg.arbitration_id in self.cut_in and self.syncs > self.after:
            return None, False
        return msg, False

    def shutdown(self) -> None:
        self.bus.shutdown()
        super().shutdown()


class RecordingPlant:
    """The set's plant, with its payload pose recorded at every sample (0, T, 2T, ...); its
    ``fail_at``-th step (to SYNC ``fail_at``) fails (a plant failure: the drives' encoder fault)."""

    def __init__(self, fail_at: int | None = None):
        self.plant = Plant(default_parameters(modes_per_beam=2))
        self.poses = [self.plant.outputs().payload_pose]
        self.fail_at = fail_at

    def step(self, dt, tau):
        if self.fail_at is not None and len(self.poses) >= self.fail_at:
            raise RuntimeError("the plant failed (provoked)")
        self.plant.step(dt, tau)
        self.poses.append(self.plant.outputs().payload_pose)

    def outputs(self):
        return self.plant.outputs()


@contextlib.contextmanager
def strict_set(layout=TWO_BUSES, plant=None):
    """The strict set of ``layout`` on fresh virtual buses, started: (set, the master's buses,
    the set's wires by bus name); stopped and every bus shut down afterwards."""
    description = BusDescription.load(layout)
    channels = {name: f"strict-{name}-{uuid.uuid4().hex[:8]}" for name in description.buses}
    wires = {name: Wire(channel) for name, channel in channels.items()}
    master_buses = {name: can.Bus(interface="virtual", channel=channel) for name, channel in channels.items()}
    devices = StrictDriveSet.from_toml(layout, wires, plant=plant or RecordingPlant(), period=PERIOD)
    devices.start()
    try:
        yield devices, master_buses, wires
    finally:
        devices.stop()
        for bus in (*wires.values(), *master_buses.values()):
            bus.shutdown()
    assert devices.internal_errors == [], devices.internal_errors


def await_(condition, timeout: float = 10.0, what: str = "condition") -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, f"{what} not met within {timeout} s"
        time.sleep(0.005)


def heartbeats_outlived() -> None:
    """Long enough after the master's heartbeat stopped for every consumer still armed to have
    timed out (its time, and a margin for the set's reader threads)."""
    time.sleep(HEARTBEAT_TIMEOUT_MS / 1000 + 0.5)


def drive_ids(devices) -> list[int]:
    return sorted(devices.drives[j].id for j in devices.drives)


def emcy_marks(devices) -> dict[int, int]:
    return {node: len(devices.emcy_log(node)) for node in devices.nodes}


def assert_ready(devices, faulted=(), since: dict[int, int] | None = None) -> None:
    """Every drive in switch on disabled and not in fault (those of ``faulted`` in fault), its
    heartbeat consumer disarmed, every node pre-operational; no heartbeat EMCY from a drive not
    in fault since the ``since`` marks (:func:`emcy_marks`; default: ever)."""
    for node in drive_ids(devices):
        state = devices.cia402_state(node)
        if node in faulted:
            assert state == "fault", (node, state)
        else:
            assert state == "switch on disabled" and devices.error_code(node) == 0, (node, state)
            emcys = devices.emcy_log(node)[(since or {}).get(node, 0):]
            assert 0x8130 not in [e.code for e in emcys], emcys
        assert all(devices.value(node, 0x1016, sub) == 0 for sub in (1, 2)), node
        assert devices.nodes[node].applied_nm == 0.0
    assert {devices.nmt_state(n) for n in devices.nodes} == {"pre-operational"}


@pytest.fixture(scope="module", autouse=True)
def compiled_plant():
    """The plant's kernels compiled (or loaded from numba's cache) before any timing matters."""
    Plant(default_parameters(modes_per_beam=2)).step(PERIOD, np.zeros(6))


@pytest.fixture(scope="module")
def controller_fmu(tmp_path_factory):
    return build_fmus(tmp_path_factory.mktemp("fmus_strict"))["Controller"]


def adapter_run(devices, buses, layout, controller_fmu, cycles: int, scenario: str = "fixed",
                reset_faults: bool = False, deadline: float | None = None, envelope: Envelope | None = None):
    settings = AdapterSettings(clock="lockstep", deadline=deadline, ready_timeout=5.0,
                               **({} if envelope is None else {"envelope": envelope}))
    return Cia402Adapter(buses, BusDescription.load(layout), controller_fmu, {"mode": scenario}, settings,
                         reset_faults=reset_faults).run(cycles=cycles)


# -- configuration -----------------------------------------------------------------------------------
@pytest.mark.parametrize("layout", ["two buses", "one bus"])
def test_configuration_and_enable_from_the_strict_sets_eds_files_alone(layouts, layout):
    """PDOs planned from each EDS's sizes: the 2-PDO drives' two 64-bit TPDOs carry position
    and velocity, then statusword and torque actual; the amplifier's eight inputs go into two
    of its four TPDOs; every other PDO invalid; no event timer written (none exists), the
    heartbeat consumer and producer set; then every drive to operation enabled, a few cycles,
    and a shutdown that leaves them ready."""
    with strict_set(layouts[layout]) as (devices, buses, _):
        master = Cia402Master(buses, BusDescription.load(layouts[layout]))
        master.connect()
        try:
            master.wait_ready(5.0)
            master.configure(PERIOD)
            for node in range(1, 7):
                count = 8 if node <= 3 else 2
                assert devices.value(node, 0x1600, 0) == 2
                assert [devices.value(node, 0x1600, s) for s in (1, 2)] == [0x60400010, 0x60710010]
                assert [devices.value(node, 0x1A00, s) for s in (1, 2)] == [0x60640020, 0x606C0020]
                assert [devices.value(node, 0x1A01, s) for s in (1, 2)] == [0x60410010, 0x60770010]
                assert devices.value(node, 0x1400, 1) == 0x200 + node and devices.value(node, 0x1800, 1) == 0x180 + node
                assert devices.value(node, 0x1801, 1) == 0x280 + node
                assert {devices.value(node, c, 2) for c in (0x1400, 0x1800, 0x1801)} == {p.SYNCHRONOUS}
                for n in range(2 if count == 8 else 1, count):  # RPDOs 2.. and TPDOs 3.. off
                    assert devices.value(node, 0x1400 + n, 1) & 0x80000000, (node, n)
                for n in range(2, count):
                    assert devices.value(node, 0x1800 + n, 1) & 0x80000000, (node, n)
                assert devices.value(node, 0x1016, 1) == MASTER << 16 | HEARTBEAT_TIMEOUT_MS
                assert devices.value(node, 0x1017) == 100
                assert devices.value(node, 0x6061) == p.CYCLIC_SYNCHRONOUS_TORQUE
            assert [devices.value(7, 0x1A00, s) for s in range(1, 5)] == [0x64010110 + 0x100 * g for g in range(4)]
            assert [devices.value(7, 0x1A01, s) for s in range(1, 5)] == [0x64010510 + 0x100 * g for g in range(4)]
            assert devices.value(7, 0x1802, 1) & 0x80000000 and devices.value(7, 0x1803, 1) & 0x80000000
            assert devices.value(7, 0x1016, 1) == 0 and devices.value(7, 0x1017) == 100
            assert {devices.nmt_state(n) for n in range(1, 8)} == {"operational"}
            assert master.watchdogs == {n: {"rpdo_deadline_ms": None, "heartbeat_consumer_ms": HEARTBEAT_TIMEOUT_MS}
                                        for n in range(1, 7)}
            assert master.heartbeat_only == list(range(1, 7)) and master.heartbeat_from_loop
            master.enable()
            assert {devices.cia402_state(n) for n in range(1, 7)} == {"operation enabled"}
            master.start_heartbeat()
            for _ in range(20):
                sample = master.sample(5.0)
                assert sample is not None and set(sample.states) == {p.State.OPERATION_ENABLED}
                master.command([100] * 6, [p.Command.ENABLE_OPERATION] * 6)
            assert np.allclose(sample.torque, 100 * 2000e-6)  # torque actual in N m, per mille of 2 N m
            assert master.shutdown(2.0) == []
        finally:
            master.disconnect()
        heartbeats_outlived()
        assert_ready(devices)
        assert not any(devices.emcy_log(n) for n in range(1, 8))


def test_a_stalled_loop_faults_the_strict_drives_by_their_heartbeat_consumer():
    """Without an RPDO deadline the loop sends the master's heartbeat itself: when it stops
    cycling, each drive's consumer times out (EMCY 0x8130, fault); the shutdown after keeps
    the faults and disarms the consumers."""
    with strict_set() as (devices, buses, _):
        master = Cia402Master(buses, BusDescription.load(TWO_BUSES))
        master.connect()
        try:
            master.wait_ready(5.0)
            master.configure(PERIOD)
            master.enable()
            master.start_heartbeat()
            for _ in range(30):
                assert master.sample(5.0) is not None
                master.command([0] * 6, [p.Command.ENABLE_OPERATION] * 6)
            await_(lambda: all(devices.cia402_state(n) == "fault" for n in range(1, 7)), 5.0, "every drive in fault")
            assert {devices.error_code(n) for n in range(1, 7)} == {0x8130}
            await_(lambda: len(master.emergencies) >= 6, 5.0, "the EMCYs")
            assert {struct.unpack_from("<H", data)[0] for _, data in master.emergencies} == {0x8130}
            assert master.shutdown(2.0) == []
        finally:
            master.disconnect()
        assert_ready(devices, faulted=range(1, 7))


# -- the scenarios -------------------------------------------------------------------------------------
def direct_loop(scenario: str, samples: int) -> np.ndarray:
    """The payload pose at each of ``samples`` samples: the direct loop with the strict set's
    rounding and one period of actuation delay (a synchronous RPDO acts from the next SYNC)."""
    result = run_closed_loop(scenario_config(scenario, implementation="compiled"), stop_time=(samples - 1) * PERIOD,
                             sensors=STRICT_ROUNDING, actuators=ActuatorModel(delay=PERIOD))
    return result.payload_pose


@pytest.mark.parametrize("layout, scenario", [("two buses", "fixed"), ("two buses", "adaptive"),
                                              ("one bus", "adaptive")])
def test_the_scenarios_equal_the_direct_loop_with_one_period_of_delay(controller_fmu, layouts, layout, scenario,
                                                                      tmp_path, caplog):
    cycles = round(SECONDS / PERIOD) + 1
    plant = RecordingPlant()
    caplog.set_level("WARNING", logger="coflex.hil.cia402.master")
    with strict_set(layouts[layout], plant) as (devices, buses, _):
        run = adapter_run(devices, buses, layouts[layout], controller_fmu, cycles, scenario)
        summary = run.summary
        assert summary.stop_reason == "completed" and summary.drives_disabled, summary.text()
        assert summary.controlled_cycles == cycles and summary.deadline_misses == 0
        heartbeats_outlived()
        assert_ready(devices)
    poses = np.array(plant.poses[:cycles])
    direct = direct_loop(scenario, cycles)
    assert np.ptp(direct[:, 0]) > 1e-3  # the payload moved
    np.testing.assert_allclose(poses, direct, rtol=0, atol=1e-9)
    # without an event timer, the drives' only protection against a stalled loop is the heartbeat: said
    _, path = run.write(tmp_path)
    written = json.loads(path.read_text())
    assert written["heartbeat_only"] == list(range(1, 7))
    assert written["watchdogs"]["4"] == {"rpdo_deadline_ms": None, "heartbeat_consumer_ms": HEARTBEAT_TIMEOUT_MS}
    assert "only protection against a stalled loop" in caplog.text


# -- stop paths ------------------------------------------------------------------------------------------
def test_two_runs_in_a_row(controller_fmu, layouts):
    with strict_set(layouts["two buses"]) as (devices, buses, _):
        for _ in range(2):
            run = adapter_run(devices, buses, layouts["two buses"], controller_fmu, 150)
            assert run.summary.stop_reason == "completed" and run.summary.drives_disabled, run.summary.text()
            assert run.summary.faults_at_start == []
            heartbeats_outlived()
            assert_ready(devices)


def test_tpdos_that_stop_end_in_sensor_timeout_with_the_drives_disabled(controller_fmu, layouts):
    """Joint 5's TPDOs stop from SYNC 60 on (its drive still enabled and commanded): 3 cycles
    missing, sensor_timeout, and every drive quick-stopped to switch on disabled."""
    with strict_set(layouts["two buses"]) as (devices, buses, wires):
        wires["arm2"].cut(after=60, out=(0x185, 0x285))
        run = adapter_run(devices, buses, layouts["two buses"], controller_fmu, 200, deadline=0.5)
        summary = run.summary
        assert summary.stop_reason == "sensor_timeout" and "0x185@arm2" in summary.detail, summary.text()
        assert 60 + 2 <= summary.cycles - 1 <= 60 + 3 and summary.drives_disabled, summary.text()
        wires["arm2"].cut(after=0)
        heartbeats_outlived()
        assert_ready(devices)


def test_a_drive_fault_via_the_set_stays_a_fault_and_a_reset_does_not_hide_it(controller_fmu, layouts):
    """The plant fails at SYNC 80: every drive faults with its encoder (EMCY 0x7305), the run
    stops for it at that cycle, and the drives stay in fault (its cause stays); a run with
    reset_faults then finds that the reset does not clear them and refuses to start."""
    with strict_set(layouts["two buses"], RecordingPlant(fail_at=80)) as (devices, buses, _):
        run = adapter_run(devices, buses, layouts["two buses"], controller_fmu, 300)
        summary = run.summary
        assert summary.stop_reason == "drive_fault" and "0x7305" in summary.detail, summary.text()
        assert summary.cycles - 1 == 80 and summary.drives_disabled, summary.text()
        heartbeats_outlived()
        assert_ready(devices, faulted=range(1, 7))
        assert {devices.error_code(n) for n in range(1, 7)} == {0x7305}
        again = adapter_run(devices, buses, layouts["two buses"], controller_fmu, 10, reset_faults=True).summary
        assert again.stop_reason == "drives_not_ready" and "did not clear" in again.detail, again.text()
        assert "0x7305" in again.detail and again.controlled_cycles == 0
        heartbeats_outlived()
        assert_ready(devices, faulted=range(1, 7))


def test_a_drive_left_in_fault_is_refused_without_reset_faults_and_recovered_with_it(controller_fmu, layouts):
    """The master's heartbeat stops reaching bus arm2 at SYNC 40: its drives fault by their
    consumer (EMCY 0x8130, its time of wall clock later) and the run stops (drive_fault),
    drives 1-3 disabled. The next run
    refuses to start, naming the drives and the code, and enables none; one with
    reset_faults resets them (controlword bit 7) and runs."""
    with strict_set(layouts["two buses"]) as (devices, buses, wires):
        wires["arm2"].cut(after=40, into=(0x700 + MASTER,))
        run = adapter_run(devices, buses, layouts["two buses"], controller_fmu, 5000)
        summary = run.summary
        assert summary.stop_reason == "drive_fault" and "0x8130" in summary.detail, summary.text()
        assert summary.drives_disabled, summary.faults
        wires["arm2"].cut(after=0)
        heartbeats_outlived()
        assert_ready(devices, faulted=(4, 5, 6))
        before = {n: len(devices.nodes[n].transitions) for n in (1, 2, 3)}
        refused = adapter_run(devices, buses, layouts["two buses"], controller_fmu, 10).summary
        assert refused.stop_reason == "drives_not_ready" and refused.controlled_cycles == 0, refused.text()
        for node in (4, 5, 6):
            assert f"node {node} (joint {node}) in fault, error code 0x8130" in refused.detail, refused.detail
        assert "--reset-faults" in refused.detail
        assert [(f["node"], f["error_code"], f["reset"]) for f in refused.faults_at_start] == \
            [(n, "0x8130", False) for n in (4, 5, 6)]
        assert_ready(devices, faulted=(4, 5, 6))
        assert all(devices.nodes[n].transitions[before[n]:] == [] for n in (1, 2, 3))  # none was enabled
        marks = emcy_marks(devices)
        # the first run stopped where its drives' wall-clock heartbeat timeout found the payload,
        # anywhere along the circle: the recovered run may start up to its diameter from the
        # trajectory's start (0.15009 m once, against the testbed envelope's 0.15)
        anywhere = Envelope(tracking_error_limit=3.0 * testbed.CIRCLE_RADIUS)
        recovered = adapter_run(devices, buses, layouts["two buses"], controller_fmu, 150, reset_faults=True,
                                envelope=anywhere).summary
        assert recovered.stop_reason == "completed" and recovered.drives_disabled, recovered.text()
        assert [(f["node"], f["reset"]) for f in recovered.faults_at_start] == [(n, True) for n in (4, 5, 6)]
        assert all([e.code for e in devices.emcy_log(n)[marks[n]:]] == [0x0000] for n in (4, 5, 6))  # the resets
        heartbeats_outlived()
        assert_ready(devices, since=marks)


# -- configuration failures ------------------------------------------------------------------------------
def _without(text: str, *indices: int) -> str:
    """An EDS's text without the objects ``indices`` (their sections and sub-sections)."""
    for index in indices:
        text = re.sub(rf"\[{index:04X}(sub[0-9A-Fa-f]+)?\]\n(?:[^\[\n][^\n]*\n|\n)*", "", text)
    return text


def _one_tpdo(text: str) -> str:
    return _without(text, 0x1801, 0x1A01).replace("NrOfTXPDO=2", "NrOfTXPDO=1")


def _no_rpdo(text: str) -> str:
    return _without(text, 0x1400, 0x1401, 0x1600, 0x1601).replace("NrOfRXPDO=2", "NrOfRXPDO=0")


def _inputs_not_mappable(text: str) -> str:
    return re.sub(r"(\[6401sub[1-8]\]\n(?:[^\[\n][^\n]*\n)*?)PDOMapping=1", r"\1PDOMapping=0", text)


EDS_CHANGES = {
    # what a node's EDS lacks: (the file, the change, the node, what the detail must name)
    "one TPDO": ("drive_2pdo.eds", _one_tpdo, 4, "no TPDO can carry 0x6041 (statusword)"),
    "no RPDO": ("drive_2pdo.eds", _no_rpdo, 5, "no RPDO can carry 0x6040 (controlword)"),
    "inputs not mappable": ("amplifier.eds", _inputs_not_mappable, 7,
                            "0x6401 sub 1 (gauge 1) cannot go into a TPDO: not PDO-mappable"),
}


@pytest.mark.parametrize("change", EDS_CHANGES)
def test_a_node_whose_eds_cannot_carry_what_the_loop_needs_is_a_configuration_failure(controller_fmu, tmp_path,
                                                                                      change):
    name, edit, node, expected = EDS_CHANGES[change]
    layout = lockstep_layout(tmp_path, ONE_BUS, node, edit)
    assert f'eds = "edited_{name}"' in layout.read_text()
    with strict_set(layout) as (devices, buses, _):
        with pytest.raises(ConfigurationError) as error:
            Cia402Master(buses, BusDescription.load(layout)).configure(PERIOD)
        assert error.value.node == node and expected in str(error.value), str(error.value)
        run = adapter_run(devices, buses, layout, controller_fmu, 10)
        summary = run.summary
        assert summary.stop_reason == "configuration" == StopReason(10).name, summary.text()
        assert summary.detail.startswith(f"node {node}: ") and expected in summary.detail, summary.detail
        assert summary.controlled_cycles == 0
        _, path = run.write(tmp_path)
        assert json.loads(path.read_text())["stop_reason"] == "configuration"
        # nothing was written before the failure: the factory mapping is there, no drive was enabled
        assert devices.value(1, 0x1600, 0) == 1 and devices.value(1, 0x1016, 1) == 0
        assert {devices.cia402_state(n) for n in range(1, 7)} == {"switch on disabled"}


# -- EDS layouts other than the usual ------------------------------------------------------------------
def _access(text: str, sections: list[str], access: str) -> str:
    """The EDS's text with the AccessType of the given (sub-)sections changed."""
    for section in sections:
        text = re.sub(rf"(\[{section}\]\n(?:[^\[\n][^\n]*\n)*?)AccessType=\w+", rf"\g<1>AccessType={access}", text)
    return text


def _fixed_amplifier_tpdo2(text: str) -> str:
    """The amplifier's TPDO 2 with its factory mapping (inputs 1-4) read-only: a static mapping."""
    return _access(text, [f"1A01sub{s}" for s in range(9)], "const")


def _drive_tpdos_1_to_4_read_only(text: str) -> str:
    """TPDOs 1-4 of an 8-PDO drive with read-only COB-IDs: the master has to use TPDOs 5 and 6."""
    return _access(text, [f"180{n}sub1" for n in range(4)], "ro")


UNUSUAL = {
    # (the file, the change, the node): the master plans around it and the loop's values arrive
    "a static mapping": ("amplifier.eds", _fixed_amplifier_tpdo2, 7),
    "TPDOs above 4": ("drive_8pdo.eds", _drive_tpdos_1_to_4_read_only, 1),
}


@pytest.mark.parametrize("change", UNUSUAL)
def test_a_static_mapping_is_used_as_it_is_and_pdos_above_4_get_free_can_ids(tmp_path, change):
    name, edit, node = UNUSUAL[change]
    layout = lockstep_layout(tmp_path, ONE_BUS, node, edit)
    assert f'eds = "edited_{name}"' in layout.read_text()
    with strict_set(layout) as (devices, buses, _):
        master = Cia402Master(buses, BusDescription.load(layout))
        plan = master.plans[node]
        assert plan.problems == []
        if node == 7:  # inputs 1-4 stay in the static TPDO 2; 5-8 go into TPDO 1
            assert [(q.number, [e[1] for e in q.entries]) for q in plan.tpdos] == [(1, [5, 6, 7, 8]), (2, [1, 2, 3, 4])]
        else:
            assert [q.number for q in plan.tpdos] == [5, 6] and [q.cob_id for q in plan.tpdos] == [0x680, 0x681]
        master.connect()
        try:
            master.wait_ready(5.0)
            master.configure(PERIOD)
            master.enable()
            master.start_heartbeat()
            for _ in range(10):
                sample = master.sample(5.0)
                assert sample is not None and set(sample.states) == {p.State.OPERATION_ENABLED}
                master.command([200] * 6, [p.Command.ENABLE_OPERATION] * 6)
            sample = master.sample(5.0)  # the values the nodes hold now are this sample's
            assert sample is not None
            counts = [devices.value(j, 0x6064) for j in range(1, 7)]
            assert sample.position_counts.tolist() == counts
            assert sample.strain.tolist() == [devices.value(7, 0x6401, g) * 5e-8 for g in range(1, 9)]
            assert np.any(sample.strain != 0) and len(set(counts)) == 6
            assert master.shutdown(5.0) == []
        finally:
            master.disconnect()
        heartbeats_outlived()
        assert_ready(devices)


def test_on_four_64_bit_pdos_the_plan_is_the_bus_budgets_layout():
    """coflex's own drives and amplifier (four PDOs per direction): the planned PDOs are the
    layout hil/cia402/budget.py counts (profile.DRIVE_RPDOS, DRIVE_TPDOS, AMPLIFIER_TPDOS)."""
    description = BusDescription.load()
    buses = {name: can.Bus(interface="virtual", channel=f"plan-{uuid.uuid4().hex[:8]}") for name in description.buses}
    try:
        master = Cia402Master(buses, description)
        for drive in description.drives:
            plan = master.plans[drive.node_id]
            assert [(q.number, q.entries) for q in plan.rpdos] == list(p.DRIVE_RPDOS)
            assert [(q.number, q.entries) for q in plan.tpdos] == list(p.DRIVE_TPDOS)
        assert [(q.number, q.entries) for q in master.plans[description.amplifier.node_id].tpdos] == \
            list(p.AMPLIFIER_TPDOS)
        assert master.plans[description.amplifier.node_id].rpdos == []
    finally:
        for bus in buses.values():
            bus.shutdown()
