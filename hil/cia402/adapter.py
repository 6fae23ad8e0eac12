"""The HIL link over CANopen (:class:`Cia402Link`) and :class:`Cia402Adapter`, the loop of
:mod:`hil.loop` over it: Controller.fmu against CiA 402 drives and a CiA 401 strain
amplifier, with the same settings, record, summary, stop reasons and supervisor as the DBC
protocol's.

Start: configure every node by SDO from what its EDS offers, and enable the drives
(:class:`~hil.cia402.master.Cia402Master`; a drive found in fault is reset only with
``reset_faults``), start the master's heartbeat (the loop has loaded the controller before). Each cycle: SYNC on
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
import struct
from pathlib import Path

import can
import numpy as np

from ..errors import Stop
from ..link import DriveLink
from ..loop import AdapterSettings, HilLoop, HilRun, HilSummary, StopReason
from . import profile as p
from .description import BusDescription
from .master import Cia402Master, ConfigurationError, LinkError, Sample

log = logging.getLogger(__name__)
CAN_ERR_BUSOFF = 0x040  # linux/can/error.h
# a drive whose TPDO 1 repeats bit for bit while its velocity adds up to this many encoder
# counts is frozen: real motion of that much moves the position (velocity rounding included)
FROZEN_COUNTS = 10


class Cia402Link(DriveLink):
    """The nodes of ``description`` on ``buses`` (bus name -> python-can bus, opened by the
    caller), for :class:`hil.loop.HilLoop`: ``rpdo_timeout_cycles``, each drive's RPDO deadline
    in periods; ``reset_faults``, whether a drive found in fault is reset at the start."""

    def __init__(self, buses: dict[str, can.BusABC], description: BusDescription | None = None,
                 settings: AdapterSettings | None = None, rpdo_timeout_cycles: int = 3, reset_faults: bool = False):
        self.description = description or BusDescription.load()
        self.settings = settings or AdapterSettings()
        self.rpdo_timeout_cycles = rpdo_timeout_cycles
        self.reset_faults = reset_faults
        self.master = Cia402Master(buses, self.description)
        self.label = f"cia402 ({self.description.path.name})"
        self._units = [d.newton_metres_per_unit for d in self.description.drives]
        self._connected = False
        self._enabled = True
        self._sample: Sample | None = None

    def start(self, summary: HilSummary, enable: bool = True) -> None:
        """Connect, wait for every node, configure from the EDS files, enable (unless a dry
        run), start the master's heartbeat."""
        s, master = self.settings, self.master
        self._summary = summary
        self._enabled = enable
        self._words = [p.Command.ENABLE_OPERATION if enable else p.Command.DISABLE_VOLTAGE] * 6
        timeout = self.description.heartbeat.timeout_ms / 1000.0
        if s.clock == "lockstep":  # the machine's scheduling, not the bus, paces the heartbeat threads
            timeout = max(timeout, s.sensor_deadline)
        self._heartbeat_timeout = timeout
        self._frozen = _FrozenPositions(self.description, s.period, s.max_missed)
        master.connect()
        self._connected = True
        try:
            master.wait_ready(s.ready_timeout)
            master.configure(s.period, self.rpdo_timeout_cycles)
            summary.watchdogs = {str(n): w for n, w in sorted(master.watchdogs.items())}
            summary.heartbeat_only = master.heartbeat_only
            if enable:
                try:
                    master.enable(self.reset_faults)
                finally:
                    summary.faults_at_start = list(master.faults_at_start)
        except ConfigurationError as error:
            raise Stop(StopReason.configuration, str(error)) from error
        except LinkError as error:
            raise Stop(StopReason.drives_not_ready, str(error)) from error
        master.start_heartbeat()

    def sample(self, cycle: int, deadline: float):
        sample = self._sample = self.master.sample(deadline)
        if sample is None:
            return None
        return np.concatenate((sample.theta, sample.omega, sample.strain))

    def missing(self) -> list[str]:
        return sorted(f"0x{cob:03X}@{bus}" for bus, cob in self.master.missing)

    def lost(self, missed_in_row: int, deadline: float) -> Exception:
        return Stop(StopReason.sensor_timeout, f"TPDOs {self.missing()} missing or late for {missed_in_row} "
                    f"cycles in a row (deadline {1e3 * deadline:.3g} ms after SYNC)")

    def command(self, cycle: int, tau) -> None:
        self.master.command([round(t / u) for t, u in zip(tau, self._units)], self._words)

    def health(self, cycle: int, fresh: bool) -> None:
        """EMCY, a bus-off error frame, a drive out of operation enabled (in a dry run: one
        that is not disabled), an input at its rail, a frozen position, a stale heartbeat: stop."""
        master = self.master
        summary = self._summary
        if len(master.error_frames) > summary.error_frames:
            summary.error_frames = len(master.error_frames)
            off = [bus for bus, bits in master.error_frames if bits & CAN_ERR_BUSOFF]
            if off:
                raise Stop(StopReason.bus_error, f"the controller on bus {off[0]} reported bus-off")
        if master.emergencies:
            node, data = master.emergencies[0]
            code, register = struct.unpack_from("<HB", data)
            raise Stop(StopReason.drive_fault, f"EMCY from node {node}: error code 0x{code:04X} "
                       f"({p.error_name(code)}), error register 0x{register:02X}")
        sample = self._sample
        if fresh and sample is not None:
            expected = p.State.OPERATION_ENABLED if self._enabled else p.State.SWITCH_ON_DISABLED
            for drive, state in zip(self.description.drives, sample.states):
                if state is not expected:
                    raise Stop(StopReason.drive_fault, f"node {drive.node_id} (joint {drive.joint}) "
                               + ("left operation enabled: " if self._enabled else "not disabled in a dry run: ")
                               + (state.value if state else "no CiA 402 state"))
            if sample.rails:
                raise Stop(StopReason.out_of_range, f"{', '.join(sample.rails)} at the limit of their "
                           "converter's range")
            frozen = self._frozen.check(sample)
            if frozen:
                raise Stop(StopReason.sensor_timeout, frozen)
        for node, age in master.heartbeat_ages().items():
            if age is None or age > self._heartbeat_timeout:
                what = "no heartbeat yet" if age is None else f"last heartbeat {age:.3f} s ago"
                raise Stop(StopReason.sensor_timeout, f"node {node}: {what} (timeout {self._heartbeat_timeout:g} s)")

    def shutdown(self, reason: StopReason, cycle: int) -> tuple[bool, list[str]]:
        """Quick stop with zero torque, switch on disabled, the watchdogs disarmed, NMT
        pre-operational (:meth:`Cia402Master.shutdown`)."""
        if not self._connected:
            return False, ["the master never connected"]
        problems = self.master.shutdown(self.settings.sensor_deadline)
        return not problems, problems

    def close(self) -> None:
        if self._connected:
            self.master.disconnect()
            self._connected = False


class Cia402Adapter:
    """Runs ``controller_fmu`` against the nodes of ``description`` on ``buses`` (bus name ->
    python-can bus, opened by the caller): :class:`hil.loop.HilLoop` over a :class:`Cia402Link`."""

    def __init__(self, buses: dict[str, can.BusABC], description: BusDescription | None, controller_fmu: Path | str | None,
                 controller_parameters: dict | None = None, settings: AdapterSettings | None = None,
                 cache: Path | None = None, rpdo_timeout_cycles: int = 3, reset_faults: bool = False,
                 supervisor=None, dry_run: bool = False):
        self.settings = settings or AdapterSettings()
        self.link = Cia402Link(buses, description, self.settings, rpdo_timeout_cycles, reset_faults)
        self.description = self.link.description
        self.master = self.link.master
        self.loop = HilLoop(self.link, controller_fmu, controller_parameters, self.settings, cache, supervisor,
                            dry_run)

    def run(self, stop_time: float | None = None, cycles: int | None = None) -> HilRun:
        """Run ``cycles`` control cycles (or up to ``stop_time`` seconds); always ends with the
        drives quick-stopped and disabled, and returns what was recorded even on a fault."""
        return self.loop.run(stop_time, cycles)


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
