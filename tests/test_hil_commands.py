"""``coflex emulate`` and ``coflex hil`` as a user runs them: two processes on one bus
(python-can's ``udp_multicast`` interface on this host's loopback, so no CAN kernel support is
needed), lockstep and real time, a SIGTERM to the adapter, and ``coflex can-budget``; and a
dry run as the command runs it, in this process on python-can's virtual bus."""

from __future__ import annotations

import json
import random
import signal
import subprocess
import sys
import time

import can
import numpy as np
import pytest

COFLEX = [sys.executable, "-m", "coflex.cli"]


def group() -> str:
    """A multicast group of its own for each test, so that runs never hear each other."""
    return f"239.74.{random.randint(0, 255)}.{random.randint(1, 254)}"


def start_emulator(channel: str, *extra: str) -> subprocess.Popen:
    """The emulator in its own process; each test ends it with SIGTERM (the idle timeout only
    reaps one a failed test left behind, so a slow start of the adapter never meets it)."""
    return subprocess.Popen([*COFLEX, "emulate", "--interface", "udp_multicast", "--channel", channel,
                             "--idle-timeout", "600", *extra], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)


# the adapter waits this long for the emulator's nodes (its start takes seconds, more on a busy machine)
READY = ("--ready-timeout", "300")


def finish(process: subprocess.Popen, timeout: float = 60) -> tuple[int, str, str]:
    try:
        out, err = process.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        process.kill()
        out, err = process.communicate()
    return process.returncode, out, err


@pytest.fixture(scope="module")
def controller_fmu(tmp_path_factory):
    out = tmp_path_factory.mktemp("fmus")
    subprocess.run([*COFLEX, "build-fmus", "--out", str(out)], check=True, capture_output=True)
    return out / "Controller.fmu"


def test_lockstep_run_through_the_commands_writes_its_results(controller_fmu, tmp_path):
    channel = group()
    emulator = start_emulator(channel, "--clock", "lockstep", "--trace", str(tmp_path / "trace.csv"))
    hil = subprocess.run([*COFLEX, "hil", "--interface", "udp_multicast", "--channel", channel, "--clock",
                          "lockstep", "--stop-time", "0.2", "--controller-fmu", str(controller_fmu),
                          "--out", str(tmp_path / "hil"), *READY], capture_output=True, text=True, timeout=600)
    emulator.send_signal(signal.SIGTERM)
    code, out, err = finish(emulator)
    assert hil.returncode == 0, hil.stdout + hil.stderr
    assert "stop: completed" in hil.stdout
    summary = json.loads((tmp_path / "hil" / "hil.json").read_text())
    assert summary["stop_reason"] == "completed" and summary["cycles"] == 101 and summary["drives_disabled"]
    table = np.genfromtxt(tmp_path / "hil" / "hil.csv", delimiter=",", names=True)
    assert len(table) == 101 and np.all(table["fresh"] == 1)
    frames = list(can.ASCReader(str(tmp_path / "hil" / "traffic.asc")))
    assert sum(f.arbitration_id == 0x080 and not f.is_rx for f in frames) == 101  # the multicast echo is Rx
    assert code == 0, err
    trace = np.genfromtxt(tmp_path / "trace.csv", delimiter=",", names=True)
    assert len(trace) == 101
    np.testing.assert_allclose(trace["time"], np.arange(101) * 0.002, atol=1e-9)
    snapshot = json.loads(out[out.index("{"):])
    assert snapshot["tau"] == [0.0] * 6 and all(s != 2 for s in snapshot["states"].values())


def test_sigterm_to_the_adapter_ends_in_zero_torque_and_disabled_drives(controller_fmu, tmp_path):
    channel = group()
    emulator = start_emulator(channel, "--clock", "lockstep")
    hil = subprocess.Popen([*COFLEX, "hil", "--interface", "udp_multicast", "--channel", channel, "--clock",
                            "lockstep", "--stop-time", "600", "--controller-fmu", str(controller_fmu),
                            "--out", str(tmp_path / "hil"), *READY], stdout=subprocess.PIPE,
                           stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 600
    traffic = tmp_path / "hil" / "traffic.asc"
    while time.monotonic() < deadline and (not traffic.exists() or traffic.stat().st_size < 20_000):
        time.sleep(0.1)  # running: the traffic log grows cycle by cycle
    hil.send_signal(signal.SIGTERM)
    code, out, err = finish(hil)
    assert code == 1, out + err
    summary = json.loads((tmp_path / "hil" / "hil.json").read_text())
    assert summary["stop_reason"] == "signal" and "SIGTERM" in summary["detail"]
    assert summary["drives_disabled"] and 0 < summary["cycles"] < 300_000
    table = np.genfromtxt(tmp_path / "hil" / "hil.csv", delimiter=",", names=True)
    assert len(table) == summary["cycles"]  # the partial run is kept
    emulator.send_signal(signal.SIGTERM)
    code, out, err = finish(emulator)
    assert code == 0, err
    snapshot = json.loads(out[out.index("{"):])
    assert snapshot["tau"] == [0.0] * 6
    assert all(state == 3 for state in snapshot["states"].values()), snapshot  # emergency stop latched


@pytest.mark.realtime
def test_realtime_clocks_follow_the_wall_clock(controller_fmu, tmp_path):
    """Real time between two processes: the emulated plant's time at each SYNC follows the
    wall clock (one period apart on average), and the paced run completes. A slow rate, so
    that a loaded 2-core machine holds it; what 500 Hz costs is benchmarks/bench_hil.py's."""
    channel = group()
    rate = 100.0
    # a drive watchdog of 20 periods: a busy test machine stalls a process now and then
    emulator = start_emulator(channel, "--clock", "realtime", "--rate", str(rate), "--watchdog-cycles", "20",
                              "--trace", str(tmp_path / "trace.csv"))
    start = time.monotonic()
    hil = subprocess.run([*COFLEX, "hil", "--interface", "udp_multicast", "--channel", channel, "--rate", str(rate),
                          "--stop-time", "1.0", "--max-missed", "10", "--scenario", "pd",
                          "--controller-fmu", str(controller_fmu), "--out", str(tmp_path / "hil"), *READY],
                         capture_output=True, text=True, timeout=600)
    elapsed = time.monotonic() - start
    emulator.send_signal(signal.SIGTERM)
    finish(emulator)
    assert hil.returncode == 0, hil.stdout + hil.stderr
    summary = json.loads((tmp_path / "hil" / "hil.json").read_text())
    # every cycle ran; a cycle whose sensors come late is held over (10 in a row end the run), and
    # how many come late is the machine's load (20 of 101 once, the tests' beside a second
    # emulated machine's compile): only a plant that cannot keep pace at all misses most
    assert summary["cycles"] == 101 and summary["deadline_misses"] < summary["cycles"] // 2
    trace = np.genfromtxt(tmp_path / "trace.csv", delimiter=",", names=True)
    assert trace["time"][-1] == pytest.approx(1.0, abs=0.05) and elapsed > 1.0
    # each sample's plant time against its SYNC's wall time, as the adapter logged it when it sent
    # it (up to a constant: the first send is the slow one). A plant clock 1 % off the wall clock
    # drifts by 8 ms between the run's first and last fifths; a loaded machine only delays single
    # samples (by up to 55 ms once in CI, with the guest booting beside; the 90th percentile at
    # 5 ms with a second test run beside), which the fifths' medians and the median deviation
    # do not see
    sent = [m.timestamp for m in can.ASCReader(str(tmp_path / "hil" / "traffic.asc"))
            if m.arbitration_id == 0x80 and not m.is_rx]
    assert len(sent) == summary["cycles"] == len(trace)
    offset = trace["time"] - (np.array(sent) - sent[0])
    fifth = len(offset) // 5
    drift = np.median(offset[-fifth:]) - np.median(offset[:fifth])
    deviation = np.median(np.abs(offset - np.median(offset)))
    assert abs(drift) <= 4e-3 and deviation <= 0.1 / rate + 2e-3, (drift, deviation)


def test_can_budget_command_prints_the_load_and_fails_when_over_the_bus():
    ok = subprocess.run([*COFLEX, "can-budget", "--rate", "500", "--bitrate", "1000000", "--json"],
                        capture_output=True, text=True)
    assert ok.returncode == 0
    budget = json.loads(ok.stdout)
    assert budget["frames_per_cycle"] == 9 and budget["load"] < 0.6
    over = subprocess.run([*COFLEX, "can-budget", "--rate", "1000", "--bitrate", "1000000"],
                          capture_output=True, text=True)
    assert over.returncode == 1 and "114.8 %" in over.stdout
    fd = subprocess.run([*COFLEX, "can-budget", "--rate", "1000", "--fd"], capture_output=True, text=True)
    assert fd.returncode == 0 and "CAN FD" in fd.stdout
    bad = subprocess.run([*COFLEX, "can-budget", "--rate", "-5"], capture_output=True, text=True)
    assert bad.returncode == 2 and "rate = -5" in bad.stderr



def test_cia402_lockstep_run_through_the_commands(controller_fmu, tmp_path):
    """`coflex emulate` and `coflex hil` with --protocol cia402 and a bus description (--bus)
    that puts every node on one bus, mapped to a multicast group by --channel NAME=CHANNEL.
    (One bus: python-can's udp_multicast sockets hear every group joined on the host, so two
    groups would not be two buses; the two-bus layout runs on vcan0 + vcan1 in
    tests/test_cia402_vcan.py.)"""
    from coflex.hil.cia402.description import DEFAULT

    for name in ("drive.eds", "amplifier.eds"):
        (tmp_path / name).write_text((DEFAULT.parent / name).read_text())
    text = DEFAULT.read_text().replace('bus = "arm2"', 'bus = "arm1"')
    text = text.replace('[buses.arm2]\nchannel = "can1"\nbitrate = 1000000\n', "")
    (tmp_path / "one.toml").write_text(text)
    arguments = ["--interface", "udp_multicast", "--protocol", "cia402", "--bus", str(tmp_path / "one.toml"),
                 "--channel", f"arm1={group()}"]
    emulator = subprocess.Popen([*COFLEX, "emulate", *arguments, "--sensors", "exact", "--idle-timeout", "600"],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    hil = subprocess.run([*COFLEX, "hil", *arguments, "--clock", "lockstep", "--stop-time", "0.2",
                          "--controller-fmu", str(controller_fmu), "--out", str(tmp_path / "hil"), *READY],
                         check=False, capture_output=True, text=True, timeout=600)
    emulator.send_signal(signal.SIGTERM)
    code, out, err = finish(emulator)
    assert hil.returncode == 0, hil.stdout + hil.stderr
    summary = json.loads((tmp_path / "hil" / "hil.json").read_text())
    assert summary["stop_reason"] == "completed" and summary["cycles"] == 101 and summary["drives_disabled"]
    assert summary["protocol"] == "cia402 (one.toml)"
    table = np.genfromtxt(tmp_path / "hil" / "hil.csv", delimiter=",", names=True)
    assert len(table) == 101 and np.all(table["fresh"] == 1)
    assert code == 0, err
    snapshot = json.loads(out[out.index("{"):])
    # one SYNC per cycle and one for the shutdown; the plant advanced on each but the first
    assert snapshot["cycles"] == 102 and snapshot["plant_time"] == pytest.approx(101 * 0.002)
    assert set(snapshot["states"].values()) == {"switch on disabled"}



def test_a_dry_run_through_the_command_writes_a_sensor_model_the_emulator_takes(tmp_path):
    """`coflex hil --dry-run` as the command line runs it (in this process, on python-can's
    virtual bus: udp_multicast sockets hear every group on the host, so a concurrent run's
    SYNCs would count here) against the DBC emulator given seeded gauge offsets from a file
    as `coflex emulate --sensors FILE` reads it: no controller, the drives never enabled, the
    offsets back within four standard errors in the sensor model written, which the emulator
    command takes in turn."""
    from coflex.hil import DriveEmulator, Protocol, open_bus
    from coflex.hil.protocol import DRIVE_STATES
    from coflex.plant import SensorModel

    from coflex import hil_commands
    from coflex.cli import build_parser

    given = SensorModel.testbed(strain_offset=tuple(np.linspace(-4e-5, 3e-5, 8)), strain_noise_rms=2e-6)
    given.write(tmp_path / "given.toml")
    channel = f"dry-run-{random.randint(0, 1 << 30)}"
    parser = build_parser()
    emulate = parser.parse_args(["emulate", "--interface", "virtual", "--channel", channel, "--sensors",
                                 str(tmp_path / "given.toml"), "--sensor-seed", "3"])
    bus = open_bus("virtual", channel)
    emulator = DriveEmulator(bus, Protocol.load("classic"), clock="lockstep", sensors=hil_commands._sensor_model(emulate))
    emulator.start()
    try:
        code = hil_commands._hil(parser.parse_args(
            ["hil", "--interface", "virtual", "--channel", channel, "--clock", "lockstep", "--dry-run",
             "--dry-run-time", "0.5", "--sensors-out", str(tmp_path / "measured.toml"), "--out", str(tmp_path / "hil"),
             "--no-pm-qos", "--quiet"]))
    finally:
        emulator.stop()
        bus.shutdown()
    assert code == 0
    summary = json.loads((tmp_path / "hil" / "hil.json").read_text())
    assert summary["stop_reason"] == "completed" and summary["dry_run"]["passed"], summary
    assert summary["cycles"] == 251 and summary["controller_guid"] == ""
    measured = SensorModel.load(tmp_path / "measured.toml")
    np.testing.assert_allclose(measured.strain_offset, given.strain_offset, rtol=0, atol=4 * 2e-6 / np.sqrt(251))
    assert all(unit.state == DRIVE_STATES["ready"] for unit in emulator.units.values())  # never enabled
    again = parser.parse_args(["emulate", "--interface", "virtual", "--channel", channel, "--sensors",
                               str(tmp_path / "measured.toml")])
    assert hil_commands._sensor_model(again).strain_offset == measured.strain_offset
    with pytest.raises(ValueError, match="--sensors 'nonsense': expected testbed, exact or a sensor-model file"):
        hil_commands._sensor_model(parser.parse_args(["emulate", "--interface", "virtual", "--sensors", "nonsense"]))
