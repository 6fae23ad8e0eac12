"""The one HIL loop (hil.loop) over both protocols' links, in lockstep over python-can's
virtual buses: the safety envelope provoked through the loop ends the run with ``envelope``,
the limit, the value and the cycle at which the run's own record first leaves the limit
(computed here from the record), with braking torques from the next cycle; the braking stop
against torque-off on the emulated plant; the dry run's measured offsets and noise against
the seeded ones given to the emulator; the loop on a thread that is not the main one."""

from __future__ import annotations

import json
import math
import threading
import uuid

import numpy as np
import pytest
from coflex.fmus.build import build_fmus
from coflex.hil import AdapterSettings, DriveEmulator, HilAdapter, HilError, Protocol, open_bus
from coflex.hil.cia402.adapter import Cia402Adapter
from coflex.hil.cia402.description import BusDescription
from coflex.hil.cia402.emulator import Cia402Emulator
from coflex.hil.cia402.master import ConfigurationError, LinkError
from coflex.hil.dry_run import DryRunChecks, analyse
from coflex.hil.faults import Fault
from coflex.hil.loop import TABLE_COLUMNS, StopReason
from coflex.hil.protocol import ProtocolError
from coflex.hil.supervisor import BrakingStop, Breach, Envelope, Supervisor
from coflex.plant import ActuatorModel, Plant, SensorModel, default_parameters

from tests.test_cia402_link import _virtual_buses

PERIOD = 0.002


@pytest.fixture(scope="module")
def controller_fmu(tmp_path_factory):
    return build_fmus(tmp_path_factory.mktemp("fmus_loop"))["Controller"]


def cia402_run(controller_fmu, settings, cycles, faults=(), plant=None, sensors=None, dry_run=False,
               supervisor=None, parameters=None):
    """The CiA 402 adapter against the emulator over fresh virtual buses: (run, adapter, emulator)."""
    description = BusDescription.load()
    emulator_buses, adapter_buses = _virtual_buses(description)
    emulator = Cia402Emulator(emulator_buses, description, plant=plant, sensor_model=sensors, faults=tuple(faults))
    emulator.start()
    try:
        adapter = Cia402Adapter(adapter_buses, description, None if dry_run else controller_fmu,
                                parameters or {"mode": "fixed"}, settings, supervisor=supervisor, dry_run=dry_run)
        run = adapter.run(cycles=cycles)
    finally:
        emulator.stop()
        for bus in (*emulator_buses.values(), *adapter_buses.values()):
            bus.shutdown()
    return run, adapter, emulator


def dbc_run(controller_fmu, settings, cycles, plant=None, sensors=None, dry_run=False, supervisor=None):
    """The DBC adapter against its emulator (served in a thread, start/stop) on a fresh virtual
    channel: (run, adapter, emulator)."""
    protocol = Protocol.load("classic")
    channel = f"loop-{uuid.uuid4().hex[:8]}"
    buses = [open_bus("virtual", channel) for _ in range(2)]
    emulator = DriveEmulator(buses[0], protocol, plant, clock="lockstep", sensors=sensors)
    emulator.start()
    try:
        adapter = HilAdapter(buses[1], protocol, None if dry_run else controller_fmu, {"mode": "fixed"}, settings,
                             supervisor=supervisor, dry_run=dry_run)
        run = adapter.run(cycles=cycles)
    finally:
        emulator.stop()
        for bus in buses:
            bus.shutdown()
    return run, adapter, emulator


def lockstep(**changes) -> AdapterSettings:
    return AdapterSettings(clock="lockstep", deadline=5.0, **changes)


def series(table, prefix: str, count: int) -> np.ndarray:
    return np.column_stack([table[f"{prefix}_{i}"] for i in range(1, count + 1)])


def first(condition) -> int:
    hits = np.flatnonzero(condition)
    assert hits.size, "the record never left the limit"
    return int(hits[0])


BREACHES = {
    # name: (envelope changes, emulator faults, cycles, the limit, the record's own first cycle beyond it)
    "tracking error below the scenario's": (
        {"tracking_error_limit": 0.004}, (), 1500, "tracking_error",
        lambda t: np.hypot(t["estimated_x"] - t["desired_x"], t["estimated_y"] - t["desired_y"]) > 0.004),
    "a joint-rate limit": (
        {"joint_rate_limit": 0.3}, (), 1500, "joint_rate", lambda t: np.abs(series(t, "omega", 6)).max(axis=1) > 0.3),
    "joint 2's drive applying its torque inverted": (
        {}, (Fault("invert", "joint2"),), 1500, "joint_rate",
        lambda t: np.abs(series(t, "omega", 6)).max(axis=1) > Envelope().joint_rate_limit),
}


@pytest.mark.parametrize("case", BREACHES)
def test_a_breach_ends_the_run_with_envelope_at_the_records_first_cycle_beyond_the_limit(controller_fmu, case,
                                                                                          tmp_path):
    changes, faults, cycles, limit, beyond = BREACHES[case]
    run, _, emulator = cia402_run(controller_fmu, lockstep(envelope=Envelope(**changes)), cycles, faults=faults)
    summary, table = run.summary, run.table
    assert summary.stop_reason == "envelope", summary.text()
    breach = summary.breach
    controlled = table[: summary.braking["start_cycle"]]
    expected = first(beyond(controlled))
    assert breach["limit"] == limit and breach["cycle"] == expected, (breach, expected)
    assert f"cycle {expected}" in summary.detail and limit in summary.detail
    assert breach["cycle"] < cycles - 1  # it did not simply run out
    # the safe stop from the next cycle: damping torques from the drives' own rates
    braking = table[expected + 1:]
    assert summary.braking["start_cycle"] == expected + 1 and len(braking) == summary.braking["cycles"] >= 1
    np.testing.assert_allclose(np.column_stack([braking[f"tau_{n}_sent"] for n in range(1, 7)]),
                               np.clip(-BrakingStop().damping * series(braking, "omega", 6), -20, 20), atol=1e-12)
    assert summary.drives_disabled and all(d.torque_units == 0 and not d.applying for d in emulator.drives)
    _, path = run.write(tmp_path)
    written = json.loads(path.read_text())
    assert written["stop_reason"] == "envelope" and written["breach"]["value"] == pytest.approx(breach["value"])
    if faults:  # a drive whose torque sign is inverted cannot brake: the stop turns to torque-off
        assert "torque off" in summary.braking["ended"], summary.braking
    else:
        assert summary.braking["ended"].startswith("at rest"), summary.braking


class BreachAt(Supervisor):
    """A supervisor that names a breach at one cycle, to start the safe stop from known motion."""

    def __init__(self, cycle: int):
        super().__init__(Envelope())
        self.cycle = cycle

    def check(self, cycle, time, *signals, **named):
        if cycle == self.cycle:
            return Breach("test", "the test's own", 1.0, "none", cycle, time)
        return None


def at_rest_and_travel(poses: np.ndarray, omegas: np.ndarray, stop: BrakingStop) -> tuple[float, float]:
    """The time until every joint rate stays below the stop's rest rate for its rest cycles,
    and the payload's travel until then."""
    quiet = 0
    for k, omega in enumerate(omegas):
        quiet = quiet + 1 if stop.at_rest(omega) else 0
        if quiet >= stop.rest_cycles:
            rest = k - stop.rest_cycles + 1
            return rest * PERIOD, float(np.hypot(*np.diff(poses[:rest + 1, :2], axis=0).T).sum())
    return math.inf, float(np.hypot(*np.diff(poses[:, :2], axis=0).T).sum())


@pytest.mark.slow
def test_the_braking_stop_brings_the_emulated_payload_to_rest_sooner_and_shorter_than_torque_off(controller_fmu):
    """The fixed scenario on the DBC emulator with testbed.md's actuators; at cycle 1000 (the
    payload at about 0.12 m/s) a breach: the braking stop, measured on the emulator's plant,
    against torque-off, the same plant coasting from the same instant."""
    stop = BrakingStop()
    breach_at = 1000

    def plant():
        return Plant(default_parameters(), ActuatorModel.testbed())

    braked, _, emulator = dbc_run(controller_fmu, lockstep(), breach_at + 1, plant=plant(),
                                  supervisor=BreachAt(breach_at))
    assert braked.summary.stop_reason == "envelope" and braked.summary.braking["ended"].startswith("at rest")
    trace = emulator.trace()
    poses, omegas = trace["payload_pose"][breach_at + 1:], braked.table[breach_at + 1:]
    omegas = series(omegas, "omega", 6)
    brake_time, brake_travel = at_rest_and_travel(poses, omegas, stop)
    assert np.abs(np.column_stack([braked.table[f"tau_{n}_sent"] for n in range(1, 7)])).max() <= stop.torque_limit

    off, _, emulator = dbc_run(controller_fmu, lockstep(stop="torque_off"), breach_at + 1, plant=plant(),
                               supervisor=BreachAt(breach_at))
    assert off.summary.stop_reason == "envelope" and off.summary.braking["cycles"] == 0
    coasting = emulator.plant  # from where the drives left it, zero torque
    poses, omegas = [coasting.outputs().payload_pose], [coasting.outputs().omega]
    for _ in range(round(6.0 / PERIOD)):
        coasting.step(PERIOD, np.zeros(6))
        out = coasting.outputs()
        poses.append(out.payload_pose)
        omegas.append(out.omega)
    off_time, off_travel = at_rest_and_travel(np.array(poses), np.array(omegas), stop)
    print(f"emulator, from cycle {breach_at}: braking stop at rest after {brake_time:.3f} s and "
          f"{1e3 * brake_travel:.1f} mm; torque-off {off_time:.3f} s and {1e3 * off_travel:.1f} mm")
    assert brake_time < 0.5 * off_time and brake_travel < 0.5 * off_travel


SEEDED = SensorModel.testbed(
    seed=7, strain_offset=tuple(np.linspace(-3e-5, 4e-5, 8)), strain_noise_rms=tuple(np.linspace(1e-6, 3e-6, 8)),
    rate_noise_rms=tuple(np.linspace(1e-3, 3e-3, 6)))


@pytest.mark.parametrize("protocol", ["dbc", "cia402"])
def test_the_dry_run_measures_the_offsets_and_noise_the_emulator_was_given(controller_fmu, protocol, tmp_path):
    """Zero torque, drives disabled, 2 s: each gauge's offset and each channel's noise RMS equal
    the seeded ones to three standard errors (offset: sigma / sqrt(N); RMS: sigma / sqrt(2 N)),
    and across the channels the errors are of the size the standard errors say; the sensor
    model written reads back and the emulators take it."""
    cycles = 1001
    runner = dbc_run if protocol == "dbc" else cia402_run
    run, adapter, emulator = runner(controller_fmu, lockstep(), cycles, sensors=SEEDED, dry_run=True)
    summary, report = run.summary, adapter.loop.report
    assert summary.stop_reason == "completed" and summary.status == "completed", summary.text()
    assert report.passed and report.samples == cycles, report.problems
    assert summary.dry_run["passed"] and summary.controller_guid == ""
    assert np.all(np.column_stack([run.table[f"tau_{n}_sent"] for n in range(1, 7)]) == 0.0)
    if protocol == "cia402":
        assert all(d.state.value == "switch on disabled" for d in emulator.drives)
    n = report.samples
    sigma_s, sigma_r = np.array(SEEDED.strain_noise_rms), np.array(SEEDED.rate_noise_rms)
    errors = np.concatenate(((np.array(report.strain_offset) - SEEDED.strain_offset) / (sigma_s / np.sqrt(n)),
                             (np.array(report.strain_noise_rms) - sigma_s) / (sigma_s / np.sqrt(2 * n)),
                             (np.array(report.rate_noise_rms) - sigma_r) / (sigma_r / np.sqrt(2 * n))))
    assert np.all(np.abs(errors) < 3.0), errors
    assert np.sqrt(np.mean(errors ** 2)) < 1.5, errors
    path = report.sensor_model().write(tmp_path / "sensors.toml")
    model = SensorModel.load(path)
    assert model.strain_offset == pytest.approx(report.strain_offset, abs=0, rel=1e-15)
    assert model.rate_noise_rms == pytest.approx(report.rate_noise_rms, abs=0, rel=1e-15)
    description = BusDescription.load()
    buses, _ = _virtual_buses(description)
    try:
        Cia402Emulator(buses, description, sensor_model=model)
    finally:
        for bus in buses.values():
            bus.shutdown()


def test_the_dry_runs_checks_name_an_inverted_encoder_a_moving_joint_and_an_unbalanced_gauge():
    from coflex.hil.dry_run import INITIAL_ANGLES

    table = np.zeros(200, dtype=[(n, float) for n in TABLE_COLUMNS])
    table["fresh"] = 1.0
    for j in range(6):
        table[f"theta_{j + 1}"] = INITIAL_ANGLES[j]
    assert analyse(table).passed
    table["theta_2"] = -INITIAL_ANGLES[1]
    table["omega_5"] = 0.05
    table["strain_3"] = 1e-4
    problems = analyse(table).problems
    assert len(problems) == 3, problems
    assert "theta_2 = -54.860 deg" in problems[0] and "sign is inverted" in problems[0]
    assert "omega_5 averages 0.05 rad/s" in problems[1] and "strain_3 reads 0.0001" in problems[2]
    assert "at least 100" in analyse(table[:10]).problems[0]
    with pytest.raises(ValueError, match="angle_tolerance_deg = -1: must be a finite number > 0"):
        DryRunChecks(angle_tolerance_deg=-1)


def test_the_loop_runs_on_a_thread_that_is_not_the_main_one(controller_fmu):
    """Signal handlers belong to the main thread: a loop elsewhere leaves them alone and runs."""
    runs = []
    thread = threading.Thread(target=lambda: runs.append(cia402_run(controller_fmu, lockstep(), 20)[0]))
    thread.start()
    thread.join(timeout=300)
    assert runs and runs[0].summary.stop_reason == "completed", runs and runs[0].summary.text()


def test_the_hils_errors_share_one_root():
    for error in (ProtocolError, LinkError, ConfigurationError):
        assert issubclass(error, HilError) and issubclass(error, RuntimeError)
    assert issubclass(ProtocolError, ValueError)
    assert StopReason.envelope.name == "envelope" and StopReason(10).name == "configuration"
    for dbc in ("classic", "fd"):  # the DBC's reason table has every stop reason under its number
        choices = Protocol.load(dbc).emergency_stop.get_signal_by_name("reason").choices
        assert {int(k): str(v) for k, v in choices.items() if k} == {r.value: r.name for r in StopReason}
