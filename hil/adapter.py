"""The HIL adapter: Controller.fmu against the testbed's drives over CAN.

One cycle per control period: send SYNC, collect that cycle's sensor frames until a deadline,
step the controller FMU, send the torques. Any doubt ends the run in zero torque and disabled
drives: sensor frames missing or late for ``max_missed`` cycles in a row, a frozen counter,
a value out of range, a bus error, a drive fault, an exception, SIGINT or SIGTERM. A cycle
without a complete, fresh set of sensor frames sends zero torque. Every frame is logged with
python-can's writers (ASC, BLF, ...) after the cycle's torques have gone out.
"""

from __future__ import annotations

import enum
import json
import logging
import math
import signal
import threading
import time
import traceback
from dataclasses import asdict, dataclass, field
from pathlib import Path

import can
import numpy as np

from ..controller.config import DEFAULT_ADAPTATION_BOUNDS
from ..controller.verdict import runaway
from ..fmus.master import write_table_csv
from ..plant.signals import TORQUES
from ..plant.testbed import CONTROL_PERIOD, TORQUE_LIMIT
from . import clock
from .controller_link import INPUT_NAMES, OUTPUT_NAMES, ControllerLink
from .protocol import DRIVE_COMMANDS, DRIVE_STATES, FAULT_CODES, TORQUE_SIGNALS, Protocol, ProtocolError
from .realtime import LatencySettings, LatencyTuning

log = logging.getLogger(__name__)

CLOCKS = tuple(clock.CLOCKS)  # the emulators' clocks: realtime paces the cycles, lockstep does not
CAN_ERR_BUSOFF = 0x040  # linux/can/error.h
_FAULT_NAMES = {v: k for k, v in FAULT_CODES.items()}
CONTROLLER_STATES = {"init": 0, "ready": 1, "running": 2, "stopping": 3}  # HEARTBEAT_CTRL.state


class StopReason(enum.IntEnum):
    """Why a run ended; the values are the DBC's EMERGENCY_STOP reasons (``configuration``, 10,
    comes after the DBC's table: only the CiA 402 link stops for it, before any drive is enabled)."""

    completed = 1
    sensor_timeout = 2
    frozen_counter = 3
    out_of_range = 4
    bus_error = 5
    drive_fault = 6
    controller_error = 7
    signal = 8
    drives_not_ready = 9
    configuration = 10  # a node does not offer what the loop needs (its EDS, or what it refuses)


class _Stop(Exception):
    def __init__(self, reason: StopReason, detail: str):
        super().__init__(detail)
        self.reason, self.detail = reason, detail


@dataclass(frozen=True)
class AdapterSettings:
    """How the adapter runs the loop.

    ``clock``: ``realtime`` paces cycles at ``period``; ``lockstep`` starts each cycle when the
    last one is done (for a lockstep emulator, whose plant waits for the torques).
    ``deadline``: seconds after SYNC to wait for the sensor frames (default 60 % of the period
    in real time, 2 s in lockstep). ``max_missed``: cycles in a row without a complete fresh
    sensor set before the run stops. ``latency``: the operating-system settings held while
    the loop runs (:class:`hil.realtime.LatencySettings`: PM QoS by default).
    """

    period: float = CONTROL_PERIOD
    clock: str = "realtime"
    deadline: float | None = None
    max_missed: int = 3
    torque_limit: float = TORQUE_LIMIT
    ready_timeout: float = 30.0  # a drive emulator started just before may take its time (numba's compile)
    stop_timeout: float = 0.5
    latency: LatencySettings = LatencySettings()

    def __post_init__(self):
        if not (isinstance(self.period, (int, float)) and math.isfinite(self.period) and self.period > 0):
            raise ValueError(f"period = {self.period!r} s: must be a finite number > 0")
        if self.clock not in CLOCKS:
            raise ValueError(f"clock = {self.clock!r}: expected one of {CLOCKS}")
        if self.deadline is not None and not self.deadline > 0:
            raise ValueError(f"deadline = {self.deadline!r} s: must be > 0")
        if self.clock == "realtime" and self.deadline is not None and self.deadline >= self.period:
            raise ValueError(f"deadline = {self.deadline} s: must be shorter than the period {self.period} s")
        if not (isinstance(self.max_missed, int) and self.max_missed >= 1):
            raise ValueError(f"max_missed = {self.max_missed!r}: must be an integer >= 1")
        if not (isinstance(self.ready_timeout, (int, float)) and self.ready_timeout > 0):
            raise ValueError(f"ready_timeout = {self.ready_timeout!r} s: must be > 0")
        if not 0 < self.torque_limit <= TORQUE_LIMIT:
            raise ValueError(f"torque_limit = {self.torque_limit!r} N m: allowed (0, {TORQUE_LIMIT}]")

    @property
    def sensor_deadline(self) -> float:
        if self.deadline is not None:
            return self.deadline
        return 0.6 * self.period if self.clock == "realtime" else 2.0


@dataclass
class HilSummary:
    """What a run did, for people and scripts (``hil.json``)."""

    stop_reason: str = "completed"
    detail: str = ""
    cycles: int = 0
    controlled_cycles: int = 0
    deadline_misses: int = 0
    missed_frames: dict = field(default_factory=dict)
    stale_frames: dict = field(default_factory=dict)
    clamped_torques: int = 0
    error_frames: int = 0
    overruns: int = 0
    latency_median_us: float | None = None
    latency_p99_us: float | None = None
    latency_max_us: float | None = None
    latency_histogram: dict = field(default_factory=dict)
    faults: list = field(default_factory=list)
    drives_disabled: bool = False
    shutdown_cycles: int = 0
    protocol: str = ""
    period: float = CONTROL_PERIOD
    clock: str = "realtime"
    controller_guid: str = ""
    controller_parameters: dict = field(default_factory=dict)
    latency_tuning: dict = field(default_factory=dict)
    # the run's verdict from its record (coflex.controller.verdict): completed / ran_away / stopped
    status: str = "completed"
    ran_away: dict | None = None
    # CiA 402: each drive's watchdogs as configured (node id -> {"rpdo_deadline_ms": ms or None,
    # "heartbeat_consumer_ms": ms or None}); the drives without an RPDO deadline (their EDS has no
    # event timer), whose only protection against a stalled loop is the master's heartbeat (sent by
    # the loop itself then); the drives found in fault at the start (node, joint, error code, reset)
    watchdogs: dict = field(default_factory=dict)
    heartbeat_only: list = field(default_factory=list)
    faults_at_start: list = field(default_factory=list)

    def judge(self, table: np.ndarray) -> None:
        """The status from the record: a run that went the whole way but whose estimated payload
        strayed, whose torques stayed saturated or whose adaptation reached its bound ran away."""
        if self.stop_reason != StopReason.completed.name:
            self.status = "stopped"
            return
        if not len(table):
            return
        column = lambda names: np.column_stack([table[n] for n in names])  # noqa: E731
        parameters = self.controller_parameters
        limit = parameters.get("torque_limit")
        self.ran_away = runaway(table["time"], column(("estimated_x", "estimated_y", "estimated_phi")),
                                column(("desired_x", "desired_y", "desired_phi")),
                                column(tuple(f"{s.name}_sent" for s in TORQUES)),
                                column(tuple(f"a_hat_{i}" for i in range(1, 5))),
                                None if limit is None else float(limit),
                                DEFAULT_ADAPTATION_BOUNDS if parameters.get("mode", "adaptive") == "adaptive" else None)
        if self.ran_away is not None:
            self.status = "ran_away"

    def text(self) -> str:
        lat = (f"latency SYNC -> torques: median {self.latency_median_us:.0f} us, p99 {self.latency_p99_us:.0f} us, "
               f"max {self.latency_max_us:.0f} us") if self.latency_median_us is not None else "no cycle completed"
        return (f"HIL run: {self.cycles} cycles ({self.controlled_cycles} with fresh sensors), stop: "
                f"{self.stop_reason}{(' (' + self.detail + ')') if self.detail else ''}\n"
                f"deadline misses {self.deadline_misses}, overruns {self.overruns}, clamped torques "
                f"{self.clamped_torques}, error frames {self.error_frames}; {lat}\n"
                f"drives disabled at the end: {'yes' if self.drives_disabled else 'NOT CONFIRMED'}"
                + (f"\nRAN AWAY at {self.ran_away['time']:.3f} s: {self.ran_away['reason']}" if self.ran_away else ""))


@dataclass
class HilRun:
    """The per-cycle record (one row per cycle, kept when a run fails) and the summary."""

    table: np.ndarray
    summary: HilSummary

    def write(self, out: Path | str) -> tuple[Path, Path]:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        csv = write_table_csv(out / "hil.csv", self.table)
        path = out / "hil.json"
        path.write_text(json.dumps(asdict(self.summary), indent=2))
        return csv, path


TABLE_COLUMNS = (("cycle", "time", "fresh", "latency", "sensor_wait") + INPUT_NAMES
                 + tuple(f"{n}_sent" if n.startswith("tau_") else n for n in OUTPUT_NAMES))
_SENSORS = slice(5, 5 + len(INPUT_NAMES))
_OUTPUTS = slice(_SENSORS.stop, _SENSORS.stop + len(OUTPUT_NAMES))


def cycle_count(stop_time: float | None, cycles: int | None, period: float) -> int:
    """The cycles a run takes: ``cycles``, or those up to ``stop_time`` seconds (exactly one given)."""
    if (stop_time is None) == (cycles is None):
        raise ValueError("give exactly one of stop_time (s) or cycles")
    if cycles is None:
        if not (math.isfinite(stop_time) and stop_time > 0):
            raise ValueError(f"stop_time = {stop_time!r} s: must be a finite number > 0")
        cycles = round(stop_time / period) + 1
    if cycles < 1:
        raise ValueError(f"cycles = {cycles}: must be >= 1")
    return cycles


def stop_of(error: BaseException) -> tuple[StopReason, str]:
    """Why an exception out of a run's start or loop ends it (an unexpected one is logged with
    its traceback): any doubt ends in zero torque, whatever the protocol."""
    if isinstance(error, _Stop):
        return error.reason, error.detail
    if isinstance(error, (can.CanError, OSError)):
        return StopReason.bus_error, f"{type(error).__name__}: {error}"
    if isinstance(error, KeyboardInterrupt):
        return StopReason.signal, "KeyboardInterrupt"
    log.error("HIL run stopped by an exception:\n%s", traceback.format_exc())
    return StopReason.controller_error, f"{type(error).__name__}: {error}"


def record_table(rows: np.ndarray) -> np.ndarray:
    """The per-cycle record as a table with the columns TABLE_COLUMNS names."""
    table = np.zeros(len(rows), dtype=[(n, np.float64) for n in TABLE_COLUMNS])
    for i, name in enumerate(TABLE_COLUMNS):
        table[name] = rows[:, i]
    return table


class HilAdapter:
    """Runs ``controller_fmu`` against the drives on ``bus`` (opened by the caller: see
    :func:`hil.bus.open_bus`)."""

    def __init__(self, bus: can.BusABC, protocol: Protocol, controller_fmu: Path | str,
                 controller_parameters: dict | None = None, settings: AdapterSettings | None = None,
                 traffic_log: Path | str | None = None, cache: Path | None = None):
        self.bus, self.protocol = bus, protocol
        self.controller_fmu = Path(controller_fmu)
        self.controller_parameters = dict(controller_parameters or {})
        self.settings = settings or AdapterSettings()
        self.traffic_log = Path(traffic_log) if traffic_log is not None else None
        self.cache = cache
        drive_nodes = {m.senders[0] for m in protocol.sensor_messages
                       if any(s.name.startswith("theta_") for s in m.signals)}
        reporting = {m.senders[0] for m in protocol.status_messages}
        missing = sorted(n for n in protocol.nodes if n not in reporting)
        if missing:
            raise ProtocolError(f"{protocol.path.name}: no STATUS_ frame for nodes {missing}")
        self.drive_nodes = sorted(drive_nodes)
        self._counter_modulus = {m.frame_id: protocol.counter_modulus(m) for m in protocol.sensor_messages}
        self._status_ids = frozenset(m.frame_id for m in protocol.status_messages)
        self._fault_ids = frozenset(m.frame_id for m in protocol.fault_messages)
        self._heartbeat_period = (protocol.heartbeat.cycle_time or 100) / 1000.0
        self._heartbeat_cycles = max(1, round(self._heartbeat_period / self.settings.period))  # in lockstep
        self._interrupted: int | None = None

    # -- public ------------------------------------------------------------------------
    def run(self, stop_time: float | None = None, cycles: int | None = None) -> HilRun:
        """Run ``cycles`` control cycles (or up to ``stop_time`` seconds); always ends with
        zero torque and disabled drives, and returns what was recorded even on a fault."""
        cycles = cycle_count(stop_time, cycles, self.settings.period)
        s = self.settings
        summary = HilSummary(protocol=self.protocol.path.name, period=s.period, clock=s.clock,
                             controller_parameters=self.controller_parameters)
        self._rows = np.full((cycles, len(TABLE_COLUMNS)), np.nan)
        self._latency = np.full(cycles, np.nan)
        self._summary = summary
        if self.traffic_log is not None:
            self.traffic_log.parent.mkdir(parents=True, exist_ok=True)
        self._writer = can.Logger(str(self.traffic_log)) if self.traffic_log else None
        self._pending_log: list[can.Message] = []
        self._states: dict[str, int] = {}
        self._last_counter: dict[str, int] = {}
        self._frozen_count: dict[str, int] = {}
        self._next_heartbeat = 0.0
        self._cycle = -1
        self._running = False
        controller = None
        previous = self._install_signal_handlers()
        reason, detail = StopReason.completed, ""
        tuning = LatencyTuning(s.latency)
        try:
            tuning.__enter__()
            summary.latency_tuning = dict(tuning.applied)
            controller = self._start()
            self._running = True
            self._loop(controller, cycles)
        except (Exception, KeyboardInterrupt) as error:  # noqa: BLE001 - any doubt ends in zero torque
            reason, detail = stop_of(error)
        finally:
            self._running = False
            self._shutdown(reason)
            tuning.__exit__(None, None, None)
            self._restore_signal_handlers(previous)
            if controller is not None:
                controller.close()
            self._flush_log()
            if self._writer is not None:
                self._writer.stop()
        summary.stop_reason, summary.detail = reason.name, detail
        if reason is not StopReason.completed:
            summary.faults.append({"cycle": self._cycle, "reason": reason.name, "detail": detail})
            log.warning("HIL run stopped at cycle %d: %s (%s)", self._cycle, reason.name, detail)
        self._finish_summary()
        rows = self._rows[:max(self._cycle + 1, 0)]
        table = record_table(rows)
        summary.judge(table)
        return HilRun(table, summary)

    # -- start and stop ----------------------------------------------------------------
    def _start(self) -> ControllerLink:
        """Disable, wait until every node reports ready, load the controller, enable, wait
        until every drive reports enabled."""
        s = self.settings
        self._send(self.protocol.frame(self.protocol.drive_command,
                                       {"command": DRIVE_COMMANDS["disable"], "target": 0}))
        ready = (DRIVE_STATES["ready"],)
        if not self._wait_states(lambda st: all(st.get(n) in ready for n in self.protocol.nodes), s.ready_timeout):
            raise _Stop(StopReason.drives_not_ready, "not every node reported ready within "
                        f"{s.ready_timeout} s: states {self._state_names()}")
        controller = ControllerLink(self.controller_fmu, s.period, self.controller_parameters, cache=self.cache)
        self._summary.controller_guid = controller.guid
        self._send(self.protocol.frame(self.protocol.drive_command,
                                       {"command": DRIVE_COMMANDS["enable"], "target": 0}))
        enabled = DRIVE_STATES["enabled"]
        if not self._wait_states(lambda st: all(st.get(n) == enabled for n in self.drive_nodes), s.ready_timeout):
            controller.close()
            raise _Stop(StopReason.drives_not_ready, f"drives did not enable within {s.ready_timeout} s: "
                        f"states {self._state_names()}")
        return controller

    def _shutdown(self, reason: StopReason) -> None:
        """Zero torque, an emergency stop on a fault, disable; then wait for the drives to
        confirm. If the bus itself failed the drives' own watchdog turns torque off."""
        counter = max(self._cycle, 0)
        try:
            for message in self.protocol.torque_messages:
                self._send(self.protocol.frame(message, {n: 0.0 for n in self.protocol.signal_message
                                                         if n.startswith("tau_")}, counter=counter))
            if reason is not StopReason.completed:
                self._send(self.protocol.frame(self.protocol.emergency_stop, {"reason": int(reason)}))
            self._send(self.protocol.frame(self.protocol.drive_command,
                                           {"command": DRIVE_COMMANDS["disable"], "target": 0}))
            start = time.perf_counter()
            disabled = self._wait_states(lambda st: all(st.get(n, DRIVE_STATES["boot"]) != DRIVE_STATES["enabled"]
                                                        for n in self.drive_nodes), self.settings.stop_timeout,
                                         during_shutdown=True)
            self._summary.drives_disabled = disabled
            self._summary.shutdown_cycles = math.ceil((time.perf_counter() - start) / self.settings.period)
        except (can.CanError, OSError) as error:
            self._summary.drives_disabled = False
            self._summary.faults.append({"cycle": self._cycle, "reason": "bus_error",
                                         "detail": f"shutdown frames not sent: {error}; the drives' watchdog "
                                                   "turns torque off"})
            log.error("shutdown frames could not be sent (%s); relying on the drives' watchdog", error)

    def _wait_states(self, done, timeout: float, during_shutdown: bool = False) -> bool:
        """Wait until ``done(states)``; every 5 s of waiting is logged (INFO) with the states."""
        start = time.perf_counter()
        deadline = start + timeout
        report = start + 5.0
        while not done(self._states):
            now = time.perf_counter()
            remaining = deadline - now
            if remaining <= 0:
                return False
            if now >= report:
                log.info("waiting %.0f s of %.0f s for the drives: states %s", now - start, timeout,
                         self._state_names())
                report += 5.0
            if self._interrupted is not None and not during_shutdown:
                raise _Stop(StopReason.signal, f"signal {signal.Signals(self._interrupted).name}")
            self._heartbeat("stopping" if during_shutdown else "ready")
            frame = self._recv(min(remaining, 0.05))
            if frame is not None:
                try:
                    self._on_frame(frame, None)
                except _Stop:
                    if not during_shutdown:
                        raise
        return True

    def _state_names(self) -> dict:
        names = {v: k for k, v in DRIVE_STATES.items()}
        return {n: names.get(self._states.get(n), "silent") for n in self.protocol.nodes}

    # -- the loop ------------------------------------------------------------------------
    def _loop(self, controller: ControllerLink, cycles: int) -> None:
        """The control cycles. Between SYNC and the torques little else happens: the cycle's
        record is a few stores on the way (kept when a stop is raised), its counts come after
        the torques have gone out."""
        s = self.settings
        p = self.protocol
        sensor_ids = {m.frame_id: m for m in p.sensor_messages}
        limit = s.torque_limit
        held = None
        missed_in_row = 0
        start = time.perf_counter()
        zero = [0.0] * 6
        for k in range(cycles):
            if self._interrupted is not None:
                raise _Stop(StopReason.signal, f"signal {signal.Signals(self._interrupted).name}")
            if s.clock == "realtime":
                self._idle_until(start + k * s.period)
            self._heartbeat("running", k)
            self._cycle = k
            self._summary.cycles = k + 1
            row = self._rows[k]
            row[0], row[1] = k, k * s.period
            t_sync = time.perf_counter()
            self._send(p.frame(p.sync, counter=k))
            fresh = self._collect(k, sensor_ids, t_sync + s.sensor_deadline)
            t_sensors = time.perf_counter()
            row[4] = t_sensors - t_sync
            complete = len(fresh) == len(sensor_ids)
            if complete:
                values = {}
                for decoded in fresh.values():
                    values.update(decoded)
                held = [values[n] for n in INPUT_NAMES]
                missed_in_row = 0
            else:
                missed_in_row += 1
                self._missed(fresh, sensor_ids, missed_in_row)
            tau = zero
            outputs = None
            if held is not None:
                row[_SENSORS] = held
                outputs = controller.step(held)  # a missed cycle steps on held values; its output is not sent
                row[_OUTPUTS] = outputs
                commanded = outputs[:6].tolist()
                if not all(map(math.isfinite, commanded)):
                    raise _Stop(StopReason.controller_error, f"controller torques not finite: {commanded}")
                limited = [limit if x > limit else max(x, -limit) for x in commanded]
                if complete:
                    tau = limited
            self._send_torques(tau, k)
            t_torques = time.perf_counter()
            row[2], row[3] = float(complete), t_torques - t_sync
            self._latency[k] = t_torques - t_sync
            if outputs is not None:
                self._summary.clamped_torques += sum(a != b for a, b in zip(limited, commanded))
            row[_OUTPUTS.start:_OUTPUTS.start + 6] = tau
            if complete:
                self._summary.controlled_cycles += 1
            if s.clock == "realtime" and t_torques - t_sync > s.period:
                self._summary.overruns += 1
            self._flush_log()

    def _missed(self, fresh: dict, sensor_ids: dict, missed_in_row: int) -> None:
        """Count a cycle without a complete fresh sensor set; stop after ``max_missed`` in a row."""
        s = self.settings
        self._summary.deadline_misses += 1
        for message in sensor_ids.values():
            if message.frame_id not in fresh:
                self._summary.missed_frames[message.name] = self._summary.missed_frames.get(message.name, 0) + 1
        if missed_in_row >= s.max_missed:
            names = sorted(m.name for i, m in sensor_ids.items() if i not in fresh)
            frozen = [n for n in names if self._frozen_count.get(n, 0) >= s.max_missed]
            if frozen:
                raise _Stop(StopReason.frozen_counter, f"cycle counter frozen in {frozen} for "
                            f"{s.max_missed} cycles")
            raise _Stop(StopReason.sensor_timeout, f"{names} missing or late for {missed_in_row} "
                        f"cycles in a row (deadline {1e3 * s.sensor_deadline:.3g} ms after SYNC)")

    def _collect(self, k: int, sensor_ids: dict, deadline: float) -> dict:
        """This cycle's fresh sensor values, by frame id, received before ``deadline``."""
        fresh: dict[int, dict] = {}
        while len(fresh) < len(sensor_ids):
            remaining = deadline - time.perf_counter()
            if remaining <= 0:
                break
            frame = self._recv(remaining)
            if frame is None:
                break
            decoded = self._on_frame(frame, k)
            if decoded is not None:
                fresh[frame.arbitration_id] = decoded
        return fresh

    def _idle_until(self, t: float) -> None:
        """Until the next cycle: handle what arrives (status, faults), then spin the last 0.2 ms."""
        while True:
            remaining = t - time.perf_counter()
            if remaining <= 2e-4:
                break
            frame = self._recv(remaining - 2e-4)
            if frame is not None:
                self._on_frame(frame, None)
        while time.perf_counter() < t:
            pass

    def _send_torques(self, tau: list[float], k: int) -> None:
        values = dict(zip(TORQUE_SIGNALS, tau))
        for message in self.protocol.torque_messages:
            self._send(self.protocol.frame(message, values, counter=k))

    # -- frames --------------------------------------------------------------------------
    def _on_frame(self, frame: can.Message, k: int | None) -> dict | None:
        """Check one received frame; returns its values if it is a fresh sensor frame of cycle ``k``."""
        if frame.is_error_frame:
            self._summary.error_frames += 1
            if frame.arbitration_id & CAN_ERR_BUSOFF:
                raise _Stop(StopReason.bus_error, "controller reported bus-off")
            return None
        try:
            decoded = self.protocol.decode(frame)
        except ProtocolError as error:
            raise _Stop(StopReason.out_of_range, str(error)) from None
        if decoded is None:
            return None
        message, values = decoded
        frame_id = message.frame_id
        modulus = self._counter_modulus.get(frame_id)
        if modulus is not None:
            return self._on_sensor_frame(message, values, modulus, k)
        if frame_id in self._status_ids:
            node = message.senders[0]
            self._states[node] = values["state"]
            if self._running and node in self.drive_nodes and values["state"] != DRIVE_STATES["enabled"]:
                code = _FAULT_NAMES.get(values["fault_code"], values["fault_code"])
                raise _Stop(StopReason.drive_fault, f"{node} left the enabled state (state {values['state']}, "
                            f"fault {code})")
            if self._running and values["state"] == DRIVE_STATES["fault"]:
                raise _Stop(StopReason.drive_fault, f"{node} reports a fault")
            return None
        if frame_id in self._fault_ids:
            code = _FAULT_NAMES.get(values["fault_code"], values["fault_code"])
            self._summary.faults.append({"cycle": self._cycle, "reason": "drive_fault",
                                         "detail": f"{message.senders[0]}: {code}"})
            raise _Stop(StopReason.drive_fault, f"{message.senders[0]}: {code} (axis {values['axis']})")
        return None

    def _on_sensor_frame(self, message, values: dict, modulus: int, k: int | None) -> dict | None:
        """The values of a sensor frame of cycle ``k`` that is in range and fresh, else None."""
        if k is None:
            return None
        bad = self.protocol.out_of_range(message, values)
        if bad:
            raise _Stop(StopReason.out_of_range, "; ".join(bad))
        if values.get("fault") or ("enabled" in values and not values["enabled"]):
            raise _Stop(StopReason.drive_fault, f"{message.senders[0]} flags: enabled {values['enabled']}, "
                        f"fault {values['fault']}")
        counter = values["cycle_counter"]
        if counter != k % modulus:
            name = message.name
            self._summary.stale_frames[name] = self._summary.stale_frames.get(name, 0) + 1
            if counter == self._last_counter.get(name):
                self._frozen_count[name] = self._frozen_count.get(name, 0) + 1
            self._last_counter[name] = counter
            return None
        self._last_counter[message.name] = counter
        self._frozen_count[message.name] = 0
        return values

    def _recv(self, timeout: float) -> can.Message | None:
        frame = self.bus.recv(timeout=max(timeout, 0.0))
        if frame is not None and self._writer is not None:
            self._pending_log.append(frame)
        return frame

    def _send(self, frame: can.Message) -> None:
        self.bus.send(frame)
        if self._writer is not None:
            frame.timestamp = time.time()
            self._pending_log.append(frame)

    def _flush_log(self) -> None:
        if self._writer is not None:
            for frame in self._pending_log:
                self._writer.on_message_received(frame)
        self._pending_log.clear()

    def _heartbeat(self, state: str, cycle: int | None = None) -> None:
        """HEARTBEAT_CTRL at its DBC cycle time, so that the nodes can see the controller alive;
        in lockstep the running loop's time is its cycles', not the wall clock's."""
        if cycle is not None and self.settings.clock == "lockstep":
            if cycle % self._heartbeat_cycles == 0:
                self._send(self.protocol.frame(self.protocol.heartbeat, {"state": CONTROLLER_STATES[state]}))
            return
        now = time.perf_counter()
        if now >= self._next_heartbeat:
            self._next_heartbeat = now + self._heartbeat_period
            self._send(self.protocol.frame(self.protocol.heartbeat, {"state": CONTROLLER_STATES[state]}))

    # -- signals and summary -----------------------------------------------------------
    def _install_signal_handlers(self):
        self._interrupted = None
        if threading.current_thread() is not threading.main_thread():
            return None
        def handler(signum, frame):
            self._interrupted = signum
        return {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}

    @staticmethod
    def _restore_signal_handlers(previous) -> None:
        for sig, old in (previous or {}).items():
            signal.signal(sig, old)

    def _finish_summary(self) -> None:
        latency = self._latency[np.isfinite(self._latency)]
        if latency.size:
            self._summary.latency_median_us = float(1e6 * np.median(latency))
            self._summary.latency_p99_us = float(1e6 * np.percentile(latency, 99))
            self._summary.latency_max_us = float(1e6 * latency.max())
            edges = np.concatenate((np.arange(0, 1001, 50), [np.inf])) * 1e-6
            counts, _ = np.histogram(latency, bins=edges)
            self._summary.latency_histogram = {
                f"{int(1e6 * lo)}-{'inf' if np.isinf(hi) else int(1e6 * hi)} us": int(c)
                for lo, hi, c in zip(edges[:-1], edges[1:], counts) if c}
