"""The HIL adapter over CANopen: Controller.fmu against CiA 402 drives and a CiA 401 strain
amplifier, with the DBC adapter's settings, record, summary and stop reasons
(:mod:`hil.adapter`).

Start: configure every node by SDO from what its EDS offers, and enable the drives
(:class:`~hil.cia402.master.Cia402Master`; a drive found in fault is reset only with
``reset_faults``), load the controller, start the master's heartbeat. Each cycle: SYNC on
every bus, the cycle's TPDOs, one controller step, the RPDOs (enable operation and the target
torques, limited). A cycle without its complete TPDO set (or with a late frame of an earlier
cycle mixed in) sends zero torque and steps the controller on the values held. The drives
watch the master in turn: its heartbeat, and each RPDO's deadline (``rpdo_timeout_cycles``
periods) where the drive has one (else the loop itself sends the heartbeat; ``hil.json``'s
``watchdogs`` and ``heartbeat_only`` say which).

Stops, each ending in quick stop with zero torque, switch on disabled, the drives' watchdogs
disarmed and NMT pre-operational: a node that does not offer what the loop needs
(configuration), a node that does not answer or a drive that is in fault or does not enable
(drives_not_ready),
TPDOs missing or late for ``max_missed`` cycles in a row, a drive's position frozen while its
velocity says it moves (sensor_timeout), an EMCY or a drive leaving operation enabled
(drive_fault), a node's heartbeat older than the description's timeout (in lockstep at least
the sensor deadline) (sensor_timeout), an input at its converter's rail (out_of_range), a
bus-off error frame (bus_error), a non-finite torque or an exception (controller_error), a
signal.
"""

from __future__ import annotations

import logging
import math
import signal
import struct
import time
from pathlib import Path

import can
import numpy as np

from ..adapter import (
    CAN_ERR_BUSOFF,
    TABLE_COLUMNS,
    AdapterSettings,
    HilRun,
    HilSummary,
    StopReason,
    _Stop,
    cycle_count,
    record_table,
    stop_of,
)
from ..controller_link import INPUT_NAMES, OUTPUT_NAMES, ControllerLink
from ..realtime import LatencyTuning
from . import profile as p
from .description import BusDescription
from .master import Cia402Master, ConfigurationError, LinkError

log = logging.getLogger(__name__)
_SENSORS = slice(5, 5 + len(INPUT_NAMES))
_OUTPUTS = slice(_SENSORS.stop, _SENSORS.stop + len(OUTPUT_NAMES))
# a drive whose TPDO 1 repeats bit for bit while its velocity adds up to this many encoder
# counts is frozen: real motion of that much moves the position (velocity rounding included)
FROZEN_COUNTS = 10


class Cia402Adapter:
    """Runs ``controller_fmu`` against the nodes of ``description`` on ``buses`` (bus name ->
    python-can bus, opened by the caller)."""

    def __init__(self, buses: dict[str, can.BusABC], description: BusDescription | None, controller_fmu: Path | str,
                 controller_parameters: dict | None = None, settings: AdapterSettings | None = None,
                 cache: Path | None = None, rpdo_timeout_cycles: int = 3, reset_faults: bool = False):
        self.description = description or BusDescription.load()
        self.rpdo_timeout_cycles = rpdo_timeout_cycles
        self.reset_faults = reset_faults
        self.master = Cia402Master(buses, self.description)
        self.controller_fmu = Path(controller_fmu)
        self.controller_parameters = dict(controller_parameters or {})
        self.settings = settings or AdapterSettings()
        self.cache = cache
        self._interrupted: int | None = None

    def run(self, stop_time: float | None = None, cycles: int | None = None) -> HilRun:
        """Run ``cycles`` control cycles (or up to ``stop_time`` seconds); always ends with the
        drives quick-stopped and disabled, and returns what was recorded even on a fault."""
        s = self.settings
        cycles = cycle_count(stop_time, cycles, s.period)
        summary = HilSummary(protocol=f"cia402 ({self.description.path.name})", period=s.period, clock=s.clock,
                             controller_parameters=self.controller_parameters)
        self._summary = summary
        self._rows = np.full((cycles, len(TABLE_COLUMNS)), np.nan)
        self._cycle = -1
        controller = None
        previous = {sig: signal.signal(sig, self._on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
        reason, detail = StopReason.completed, ""
        tuning = LatencyTuning(s.latency)  # PM QoS, and the scheduler settings asked for, while it runs
        try:
            tuning.__enter__()
            summary.latency_tuning = dict(tuning.applied)
            self.master.connect()
            try:
                self.master.wait_ready(s.ready_timeout)
                self.master.configure(s.period, self.rpdo_timeout_cycles)
                summary.watchdogs = {str(n): w for n, w in sorted(self.master.watchdogs.items())}
                summary.heartbeat_only = self.master.heartbeat_only
                try:
                    self.master.enable(self.reset_faults)
                finally:
                    summary.faults_at_start = list(self.master.faults_at_start)
            except ConfigurationError as error:
                raise _Stop(StopReason.configuration, str(error)) from error
            except LinkError as error:
                raise _Stop(StopReason.drives_not_ready, str(error)) from error
            controller = ControllerLink(self.controller_fmu, s.period, self.controller_parameters, cache=self.cache)
            summary.controller_guid = controller.guid
            self.master.start_heartbeat()
            self._loop(controller, cycles)
        except (Exception, KeyboardInterrupt) as error:  # noqa: BLE001 - any doubt ends in zero torque
            reason, detail = stop_of(error)
        finally:
            start = time.perf_counter()
            problems = self.master.shutdown(s.sensor_deadline)
            summary.shutdown_cycles = math.ceil((time.perf_counter() - start) / s.period)
            summary.drives_disabled = not problems
            for problem in problems:
                summary.faults.append({"cycle": self._cycle, "reason": "shutdown", "detail": problem})
            self.master.disconnect()
            tuning.__exit__(None, None, None)
            for sig, handler in previous.items():
                signal.signal(sig, handler)
            if controller is not None:
                controller.close()
        summary.stop_reason, summary.detail = reason.name, detail
        if reason is not StopReason.completed:
            summary.faults.append({"cycle": self._cycle, "reason": reason.name, "detail": detail})
            log.warning("HIL run stopped at cycle %d: %s (%s)", self._cycle, reason.name, detail)
        rows = self._rows[:max(self._cycle + 1, 0)]
        table = record_table(rows)
        summary.judge(table)
        latency = rows[:, 3][np.isfinite(rows[:, 3])] if len(rows) else np.zeros(0)
        if latency.size:
            summary.latency_median_us = float(np.median(latency) * 1e6)
            summary.latency_p99_us = float(np.percentile(latency, 99) * 1e6)
            summary.latency_max_us = float(latency.max() * 1e6)
        return HilRun(table, summary)

    def _on_signal(self, signum, frame) -> None:
        self._interrupted = signum

    def _loop(self, controller: ControllerLink, cycles: int) -> None:
        s = self.settings
        master = self.master
        drives = self.description.drives
        units = [d.newton_metres_per_unit for d in drives]
        limit = s.torque_limit
        enable = [p.Command.ENABLE_OPERATION] * 6
        timeout = self.description.heartbeat.timeout_ms / 1000.0
        if s.clock == "lockstep":  # the machine's scheduling, not the bus, paces the heartbeat threads
            timeout = max(timeout, s.sensor_deadline)
        held = None
        missed_in_row = 0
        self._frozen = _FrozenPositions(self.description, s.period, s.max_missed)
        start = time.perf_counter()
        for k in range(cycles):
            if self._interrupted is not None:
                raise _Stop(StopReason.signal, f"signal {signal.Signals(self._interrupted).name}")
            if s.clock == "realtime":
                pause = start + k * s.period - time.perf_counter()
                if pause > 0:
                    time.sleep(pause)
            self._cycle = k
            self._summary.cycles = k + 1
            row = self._rows[k]
            row[0], row[1] = k, k * s.period
            t_sync = time.perf_counter()
            sample = master.sample(s.sensor_deadline)
            row[4] = time.perf_counter() - t_sync
            self._check_node_health(sample, timeout)
            if sample is not None:
                held = np.concatenate((sample.theta, sample.omega, sample.strain))
                missed_in_row = 0
            else:
                missed_in_row += 1
                self._summary.deadline_misses += 1
                missing = sorted(f"0x{cob:03X}@{bus}" for bus, cob in master.missing)
                for name in missing:
                    self._summary.missed_frames[name] = self._summary.missed_frames.get(name, 0) + 1
                if missed_in_row >= s.max_missed:
                    raise _Stop(StopReason.sensor_timeout, f"TPDOs {missing} missing or late for {missed_in_row} "
                                f"cycles in a row (deadline {1e3 * s.sensor_deadline:.3g} ms after SYNC)")
            tau = [0.0] * 6
            if held is not None:
                row[_SENSORS] = held
                outputs = controller.step(held)
                row[_OUTPUTS] = outputs
                commanded = outputs[:6].tolist()
                if not all(map(math.isfinite, commanded)):
                    raise _Stop(StopReason.controller_error, f"controller torques not finite: {commanded}")
                limited = [min(max(x, -limit), limit) for x in commanded]
                self._summary.clamped_torques += sum(a != b for a, b in zip(limited, commanded))
                if sample is not None:
                    tau = limited
            master.command([round(t / u) for t, u in zip(tau, units)], enable)
            t_torques = time.perf_counter()
            row[2], row[3] = float(sample is not None), t_torques - t_sync
            row[_OUTPUTS.start:_OUTPUTS.start + 6] = tau
            if sample is not None:
                self._summary.controlled_cycles += 1
            if s.clock == "realtime" and t_torques - t_sync > s.period:
                self._summary.overruns += 1

    def _check_node_health(self, sample, heartbeat_timeout: float) -> None:
        """EMCY, a bus-off error frame, a drive out of operation enabled, an input at its rail,
        a frozen position, a stale heartbeat: stop."""
        master = self.master
        if len(master.error_frames) > self._summary.error_frames:
            self._summary.error_frames = len(master.error_frames)
            off = [bus for bus, bits in master.error_frames if bits & CAN_ERR_BUSOFF]
            if off:
                raise _Stop(StopReason.bus_error, f"the controller on bus {off[0]} reported bus-off")
        if master.emergencies:
            node, data = master.emergencies[0]
            code, register = struct.unpack_from("<HB", data)
            raise _Stop(StopReason.drive_fault, f"EMCY from node {node}: error code 0x{code:04X} "
                        f"({p.error_name(code)}), error register 0x{register:02X}")
        if sample is not None:
            for drive, state in zip(self.description.drives, sample.states):
                if state is not p.State.OPERATION_ENABLED:
                    raise _Stop(StopReason.drive_fault, f"node {drive.node_id} (joint {drive.joint}) left operation "
                                f"enabled: {state.value if state else 'no CiA 402 state'}")
            if sample.rails:
                raise _Stop(StopReason.out_of_range, f"{', '.join(sample.rails)} at the limit of their "
                            "converter's range")
            frozen = self._frozen.check(sample)
            if frozen:
                raise _Stop(StopReason.sensor_timeout, frozen)
        for node, age in master.heartbeat_ages().items():
            if age is None or age > heartbeat_timeout:
                what = "no heartbeat yet" if age is None else f"last heartbeat {age:.3f} s ago"
                raise _Stop(StopReason.sensor_timeout, f"node {node}: {what} (timeout {heartbeat_timeout:g} s)")


class _FrozenPositions:
    """A drive's TPDO 1 (position and velocity) repeated bit for bit for ``cycles`` cycles or
    more while its velocity adds up to FROZEN_COUNTS encoder counts: a sender that stopped
    sampling. (PDOs carry no counter; noise makes real frames differ; a drive frozen at rest
    is not told from one at rest.)"""

    def __init__(self, description: BusDescription, period: float, cycles: int):
        self.counts_per_cycle = period / np.array([d.radians_per_count for d in description.drives])  # per rad/s
        self.cycles = cycles
        self.last: np.ndarray | None = None
        self.runs = np.zeros(len(self.counts_per_cycle), dtype=int)
        self.moved = np.zeros(len(self.counts_per_cycle))

    def check(self, sample) -> str | None:
        now = np.stack((sample.position_counts, sample.omega))
        if self.last is not None:
            same = np.all(now == self.last, axis=0) & (sample.omega != 0)
            counts = np.abs(sample.omega) * self.counts_per_cycle
            self.runs = np.where(same, self.runs + 1, 0)
            self.moved = np.where(same, self.moved + counts, 0.0)
            for j in np.flatnonzero((self.runs >= self.cycles) & (self.moved >= FROZEN_COUNTS)):
                return (f"joint {j + 1}: position {int(sample.position_counts[j])} counts and velocity "
                        f"{sample.omega[j]:.4g} rad/s repeated for {self.runs[j] + 1} cycles, {self.moved[j]:.0f} "
                        "counts of motion that did not move it (a frozen TPDO)")
        self.last = now
        return None
