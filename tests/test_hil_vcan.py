"""The HIL adapter with Controller.fmu against the drive emulator over SocketCAN ``vcan0``
(python-can's ``socketcan`` interface): the adaptive scenario in lockstep, the CAN FD
variant, and every safety case driven by the emulator's fault injection.

These tests need a vcan interface. Where the kernel has none, ``tests/conftest.py`` runs this
module inside a user-mode Linux guest with Debian's kernel (tests/vcan_guest.py) and reports
each test's result from there.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import threading
import time
from pathlib import Path

import can
import numpy as np
import pytest
from coflex.hil import AdapterSettings, DriveEmulator, Fault, HilAdapter, Protocol, open_bus
from coflex.hil.protocol import DRIVE_STATES
from coflex.plant import Plant, default_parameters

from coflex.closed_loop import scenario_config
from tests.reference.hil_references import FD_CYCLES, SCENARIO_CYCLES, reference

pytestmark = pytest.mark.vcan

CHANNEL = os.environ.get("COFLEX_VCAN_CHANNEL", "vcan0")
# "virtual" (python-can's in-process bus) only for debugging the tests themselves: the cases
# that take the interface down need SocketCAN
INTERFACE = os.environ.get("COFLEX_TEST_CAN_INTERFACE", "socketcan")
FD_CHANNEL = os.environ.get("COFLEX_VCANFD_CHANNEL", "vcanfd0")
FAULT_CYCLE = 20
MAX_MISSED = 3
DEADLINE = 0.5  # s: lockstep, so only the fault cases ever wait for it
WATCHDOG = 1.0  # s: the emulated drives' wall-clock watchdog in the fault cases


@pytest.fixture(scope="session")
def controller_fmu(tmp_path_factory):
    prebuilt = os.environ.get("COFLEX_FMU_DIR")
    if prebuilt:
        return Path(prebuilt) / "Controller.fmu"
    from coflex.fmus.build import build_fmus

    return build_fmus(tmp_path_factory.mktemp("fmus"))["Controller"]


@pytest.fixture(scope="session")
def fd_channel():
    """A second vcan interface with the CAN FD MTU (vcan0 stays classic)."""
    if INTERFACE == "virtual":
        return FD_CHANNEL
    if subprocess.run(["ip", "link", "show", FD_CHANNEL], capture_output=True).returncode != 0:
        subprocess.run(["ip", "link", "add", "dev", FD_CHANNEL, "type", "vcan"], check=True)
        subprocess.run(["ip", "link", "set", FD_CHANNEL, "mtu", "72"], check=True)
        subprocess.run(["ip", "link", "set", "up", FD_CHANNEL], check=True)
    return FD_CHANNEL


class Rig:
    """The emulator serving in a thread on its own socket; the adapter in the test's thread."""

    def __init__(self, channel: str, protocol: Protocol, faults=(), watchdog_timeout=None, period=0.002):
        self.protocol = protocol
        self.buses = [open_bus(INTERFACE, channel, fd=protocol.fd) for _ in range(2)]
        self.emulator = DriveEmulator(self.buses[0], protocol, Plant(default_parameters(modes_per_beam=2)),
                                      clock="lockstep", period=period, faults=faults,
                                      watchdog_timeout=watchdog_timeout)
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self.emulator.serve, kwargs={"stop": self.stop}, daemon=True)
        self.thread.start()

    def run(self, controller_fmu, cycles=None, stop_time=None, parameters=None, log=None, **settings):
        settings = {"clock": "lockstep", "deadline": DEADLINE, "max_missed": MAX_MISSED,
                    "period": self.emulator.period, **settings}
        adapter = HilAdapter(self.buses[1], self.protocol, controller_fmu, parameters or {"mode": "adaptive"},
                             AdapterSettings(**settings), traffic_log=log)
        return adapter.run(cycles=cycles, stop_time=stop_time)

    def close(self):
        time.sleep(0.3)  # let the emulator take the shutdown frames
        self.stop.set()
        self.thread.join(timeout=10)
        for bus in self.buses:
            bus.shutdown()


@pytest.fixture
def testbed():
    made = []

    def make(faults=(), channel=CHANNEL, protocol="classic", **kwargs):
        bed = Rig(channel, Protocol.load(protocol), faults, **kwargs)
        made.append(bed)
        return bed

    yield make
    for bed in made:
        bed.close()


def wait_until(condition, timeout, what):
    """Poll ``condition`` until it holds (a slow guest takes its time; a fixed sleep would race)."""
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, f"{what}: not within {timeout} s"
        time.sleep(0.05)


def drives_off(snapshot) -> bool:
    return bool(np.all(snapshot["tau"] == 0.0)) and all(
        state != DRIVE_STATES["enabled"] for state in snapshot["states"].values())


def assert_safe_end(run, bed, reason, within_cycles, start=FAULT_CYCLE):
    """Zero torque and no drive enabled, the reason recorded, within the allowed cycles."""
    summary = run.summary
    assert summary.stop_reason == reason, summary.text()
    snapshot = bed.emulator.snapshot()
    assert np.all(snapshot["tau"] == 0.0), snapshot
    assert all(state != DRIVE_STATES["enabled"] for state in snapshot["states"].values()), snapshot
    assert summary.cycles <= start + within_cycles, summary.text()
    assert summary.faults and summary.faults[-1]["reason"] == reason


# -- the scenario ------------------------------------------------------------------------

def test_the_whole_adaptive_scenario_through_coflex_emulate_and_coflex_hil(controller_fmu, tmp_path):
    """As a user starts them: ``coflex emulate`` (the testbed's sensors) and ``coflex hil`` in
    two processes on vcan0, lockstep at 500 Hz, classic CAN, the whole 22 s. The payload's path
    equals the direct loop with the same sensor noise and the DBC's rounding, written from the
    DBC alone, to 1e-9 m."""
    import sys

    coflex = [sys.executable, "-m", "coflex.cli"]
    trace = tmp_path / "trace.csv"
    emulator = subprocess.Popen([*coflex, "emulate", "--interface", INTERFACE, "--channel", CHANNEL, "--clock",
                                 "lockstep", "--trace", str(trace), "--idle-timeout", "120", "--quiet"],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        hil = subprocess.run([*coflex, "hil", "--interface", INTERFACE, "--channel", CHANNEL, "--clock", "lockstep",
                              "--controller-fmu", str(controller_fmu), "--out", str(tmp_path / "hil"), "--quiet",
                              "--ready-timeout", "600"],  # the emulator starts slowly in an emulated guest
                             capture_output=True, text=True, timeout=3000)
        emulator.send_signal(signal.SIGTERM)
        _, emulator_err = emulator.communicate(timeout=120)
    finally:
        emulator.kill()
    assert hil.returncode == 0, hil.stdout + hil.stderr
    cycles = SCENARIO_CYCLES
    summary = json.loads((tmp_path / "hil" / "hil.json").read_text())
    assert summary["stop_reason"] == "completed" and summary["drives_disabled"], summary
    assert summary["cycles"] == summary["controlled_cycles"] == cycles and summary["deadline_misses"] == 0
    table = np.loadtxt(trace, delimiter=",", skiprows=1)
    assert table.shape[0] >= cycles, emulator_err[-2000:]
    poses = table[:cycles, 2:5]
    np.testing.assert_allclose(table[:cycles, 1], np.arange(cycles) * 0.002, atol=1e-9)
    np.testing.assert_allclose(poses, reference("classic_500hz_testbed_sensors"), atol=1e-9)
    trajectory = scenario_config("adaptive").trajectory
    desired = np.array([trajectory(t).pose for t in table[:cycles, 1]])
    error = 1e3 * np.hypot(*(poses[:, :2] - desired[:, :2]).T)
    print(f"whole scenario over vcan0: tracking error rms {np.sqrt(np.mean(error[:10001] ** 2)):.2f} mm")
    assert np.sqrt(np.mean(error[:10001] ** 2)) < 5.0  # the sensed adaptive loop tracks to about 3.6 mm

    # the traffic log holds every frame both ways
    protocol = Protocol.load("classic")
    frames = list(can.ASCReader(str(tmp_path / "hil" / "traffic.asc")))
    syncs = [f for f in frames if f.arbitration_id == protocol.sync.frame_id]
    torques = [f for f in frames if f.arbitration_id == protocol.torque_messages[0].frame_id]
    assert len(syncs) == cycles and len(torques) >= cycles
    assert {f.arbitration_id for f in frames} >= {m.frame_id for m in protocol.sensor_messages}


def test_fd_variant_at_1_khz_over_vcan_tracks_like_the_cosimulation(testbed, controller_fmu, fd_channel):
    bed = testbed(channel=fd_channel, protocol="fd", period=0.001)
    cycles = FD_CYCLES
    run = bed.run(controller_fmu, cycles=cycles, parameters={"mode": "adaptive", "sample_period": 0.001},
                  period=0.001)
    assert run.summary.stop_reason == "completed", run.summary.text()
    assert run.summary.controlled_cycles == cycles
    poses = bed.emulator.trace()["payload_pose"]
    np.testing.assert_allclose(poses, reference("fd_1khz_rounded"), atol=1e-9)
    distance = np.hypot(*(poses[:, :2] - reference("fd_1khz_exact")[:, :2]).T)
    print(f"HIL (CAN FD, 1 kHz) vs co-simulation over {cycles - 1} ms: max {1e3 * distance.max():.4f} mm")
    assert distance.max() < 1e-4


# -- safety: each case ends in zero torque and disabled drives -----------------------------

SENSOR_FAULTS = [
    # (fault, expected reason, cycles allowed from the fault to the stop)
    (Fault("drop", "ENCODER_ARM2", FAULT_CYCLE), "sensor_timeout", MAX_MISSED),
    (Fault("delay", "STRAIN_ARM1", FAULT_CYCLE, delay=1.5 * DEADLINE), "sensor_timeout", MAX_MISSED),
    (Fault("freeze", "RATE_ARM1", FAULT_CYCLE), "frozen_counter", 1 + MAX_MISSED),  # cycle 20's frame is fresh
    (Fault("out_of_range", "STRAIN_ARM2", FAULT_CYCLE), "out_of_range", 1),
    (Fault("corrupt", "TORQUE_ARM1", FAULT_CYCLE), "drive_fault", 3 + 2),  # the drive's watchdog, then its fault
    (Fault("drive_fault", "DRIVE_ARM2", FAULT_CYCLE), "drive_fault", 1),
    (Fault("silent", None, FAULT_CYCLE), "sensor_timeout", MAX_MISSED),
]


@pytest.mark.parametrize("fault, reason, within", SENSOR_FAULTS, ids=[f.kind for f, _, _ in SENSOR_FAULTS])
def test_injected_fault_ends_in_zero_torque(testbed, controller_fmu, caplog, fault, reason, within):
    bed = testbed([fault], watchdog_timeout=WATCHDOG)
    with caplog.at_level(logging.WARNING, logger="coflex.hil.adapter"):
        run = bed.run(controller_fmu, cycles=200)
    if fault.kind == "silent":  # a node that hears nothing more: its own watchdog turns torque off
        wait_until(lambda: drives_off(bed.emulator.snapshot()), 30.0, "the drives' watchdog")
    assert_safe_end(run, bed, reason, within)
    assert reason in caplog.text
    # torque was only ever sent on complete fresh data: the missed cycles sent zero
    table = run.table
    stale = table["fresh"] == 0.0
    for n in range(1, 7):
        assert np.all(table[f"tau_{n}_sent"][stale] == 0.0)
    # partial results are kept, the cycle the run stopped in included
    assert len(table) == run.summary.cycles and np.all(table["fresh"][:FAULT_CYCLE] == 1.0)
    assert table["cycle"][-1] == run.summary.cycles - 1 and np.isfinite(table["time"][-1])


def test_bus_off_error_frame_stops_the_run(testbed, controller_fmu):
    bed = testbed([Fault("error_frame", None, FAULT_CYCLE, cycles=1)])
    run = bed.run(controller_fmu, cycles=200)
    assert_safe_end(run, bed, "bus_error", 1)
    assert run.summary.error_frames >= 1


def test_controller_exception_ends_in_zero_torque(testbed, controller_fmu, monkeypatch):
    from coflex.hil import controller_link

    original = controller_link.ControllerLink.step

    def failing(self, sensors):
        if self.samples == FAULT_CYCLE:
            raise RuntimeError("injected controller failure")
        return original(self, sensors)

    monkeypatch.setattr(controller_link.ControllerLink, "step", failing)
    bed = testbed()
    run = bed.run(controller_fmu, cycles=200)
    assert_safe_end(run, bed, "controller_error", 1)
    assert "injected controller failure" in run.summary.detail


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_signal_ends_in_zero_torque(testbed, controller_fmu, signum):
    bed = testbed()
    sent_at = []

    def send_signal():
        while bed.emulator.cycle < FAULT_CYCLE:
            time.sleep(0.001)
        sent_at.append(bed.emulator.cycle)
        os.kill(os.getpid(), signum)

    threading.Thread(target=send_signal, daemon=True).start()
    run = bed.run(controller_fmu, cycles=100_000)
    assert_safe_end(run, bed, "signal", 2, start=sent_at[0])
    assert signal.Signals(signum).name in run.summary.detail


def test_interface_down_stops_the_run_and_the_drive_watchdog_turns_torque_off(testbed, controller_fmu):
    bed = testbed(watchdog_timeout=0.5)
    down_at = []  # the emulator's cycle just before and just after the link went down

    def link_down():
        while bed.emulator.cycle < FAULT_CYCLE:
            time.sleep(0.001)
        down_at.append(bed.emulator.cycle)
        subprocess.run(["ip", "link", "set", "down", CHANNEL], check=True)
        down_at.append(bed.emulator.cycle)

    # the run can end before `ip` returns (a slow guest): the thread is joined before its
    # record is read, never raced
    thread = threading.Thread(target=link_down, daemon=True)
    thread.start()
    try:
        run = bed.run(controller_fmu, cycles=100_000)
        thread.join(timeout=60.0)
        assert len(down_at) == 2, "the link was not taken down within 60 s"
        assert run.summary.stop_reason == "bus_error", run.summary.text()
        assert down_at[0] <= run.summary.cycles <= down_at[1] + 2
        wait_until(lambda: all(s == DRIVE_STATES["fault"] for s in bed.emulator.snapshot()["states"].values()),
                   30.0, "the drives' own watchdog (0.5 s)")
        snapshot = bed.emulator.snapshot()
        assert np.all(snapshot["tau"] == 0.0)
        assert all(s == DRIVE_STATES["fault"] for s in snapshot["states"].values()), snapshot
        assert any("watchdog" in text for _, text in snapshot["events"])
    finally:
        subprocess.run(["ip", "link", "set", "up", CHANNEL], check=True)


def test_drives_are_enabled_only_when_every_node_reports_ready(testbed, controller_fmu):
    bed = testbed([Fault("not_ready", "DRIVE_ARM1")])
    run = bed.run(controller_fmu, cycles=50, ready_timeout=0.5)
    assert run.summary.stop_reason == "drives_not_ready"
    assert run.summary.cycles == 0
    events = bed.emulator.snapshot()["events"]
    assert not any("-> 2" in text for _, text in events), events  # nobody was enabled
    assert bed.emulator.cycle == -1  # no SYNC, no torque


def test_drive_watchdog_turns_torque_off_when_commands_stop():
    """The emulated drive on its own: SYNCs arrive, torque commands do not."""
    protocol = Protocol.load("classic")
    buses = [open_bus(INTERFACE, CHANNEL) for _ in range(2)]
    try:
        emulator = DriveEmulator(buses[0], protocol, watchdog_cycles=3)
        master = buses[1]
        master.send(protocol.frame(protocol.drive_command, {"command": 1, "target": 0}))
        emulator.handle(buses[0].recv(timeout=5))
        frames = []
        for k in range(5):
            master.send(protocol.frame(protocol.sync, counter=k))
            emulator.handle(buses[0].recv(timeout=5))
        while (frame := master.recv(timeout=0.5)) is not None:
            frames.append(frame)
        fault_ids = {m.frame_id for m in protocol.fault_messages}
        assert any(f.arbitration_id in fault_ids for f in frames)
        snapshot = emulator.snapshot()
        assert all(state == DRIVE_STATES["fault"] for state in snapshot["states"].values())
        assert np.all(snapshot["tau"] == 0.0)
        assert [text for _, text in snapshot["events"] if "fault" in text] == \
            ["DRIVE_ARM1: fault watchdog", "DRIVE_ARM2: fault watchdog"]
    finally:
        for bus in buses:
            bus.shutdown()
