"""The DBC protocol's link (:class:`DbcLink`) and :class:`HilAdapter`, the loop of
:mod:`hil.loop` over it: Controller.fmu against the testbed's drives over CAN, as
``hil/coflex.dbc`` describes them.

Per cycle the link sends SYNC and collects that cycle's sensor frames until the deadline,
each checked as it comes in: in range, its counter the cycle's (a repeated one counts as
frozen), the drive flags enabled and not in fault; status and fault frames end the run when
a drive leaves the enabled state. The torques go out with the cycle counter and a CRC. The
stop: zero torque, an emergency stop on a fault (its reason the stop reason's number),
disable, then the drives' confirmation. Every frame is logged with python-can's writers (ASC,
BLF, ...) after the cycle's torques have gone out.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import can
from can.io.generic import MessageWriter

from .controller_link import INPUT_NAMES
from .errors import Stop
from .link import DriveLink
from .loop import (
    CLOCKS,
    TABLE_COLUMNS,
    AdapterSettings,
    HilLoop,
    HilRun,
    HilSummary,
    StopReason,
    cycle_count,
    record_table,
    stop_of,
)
from .protocol import DRIVE_COMMANDS, DRIVE_STATES, FAULT_CODES, TORQUE_SIGNALS, Protocol, ProtocolError

log = logging.getLogger(__name__)

CAN_ERR_BUSOFF = 0x040  # linux/can/error.h
_FAULT_NAMES = {v: k for k, v in FAULT_CODES.items()}
CONTROLLER_STATES = {"init": 0, "ready": 1, "running": 2, "stopping": 3}  # HEARTBEAT_CTRL.state
_Stop = Stop  # the name the adapters used before the one loop


class DbcLink(DriveLink):
    """The drives of ``protocol`` on ``bus`` (opened by the caller: see :func:`hil.bus.open_bus`),
    for :class:`hil.loop.HilLoop`; ``traffic_log``: every frame, written after each cycle."""

    def __init__(self, bus: can.BusABC, protocol: Protocol, settings: AdapterSettings | None = None,
                 traffic_log: Path | str | None = None):
        self.bus, self.protocol = bus, protocol
        self.settings = settings or AdapterSettings()
        self.label = protocol.path.name
        self.traffic_log = Path(traffic_log) if traffic_log is not None else None
        drive_nodes = {m.senders[0] for m in protocol.sensor_messages
                       if any(s.name.startswith("theta_") for s in m.signals)}
        reporting = {m.senders[0] for m in protocol.status_messages}
        missing = sorted(n for n in protocol.nodes if n not in reporting)
        if missing:
            raise ProtocolError(f"{protocol.path.name}: no STATUS_ frame for nodes {missing}")
        self.drive_nodes = sorted(drive_nodes)
        self._sensor_ids = {m.frame_id: m for m in protocol.sensor_messages}
        self._counter_modulus = {m.frame_id: protocol.counter_modulus(m) for m in protocol.sensor_messages}
        self._status_ids = frozenset(m.frame_id for m in protocol.status_messages)
        self._fault_ids = frozenset(m.frame_id for m in protocol.fault_messages)
        self._heartbeat_period = (protocol.heartbeat.cycle_time or 100) / 1000.0
        self._heartbeat_cycles = max(1, round(self._heartbeat_period / self.settings.period))  # in lockstep
        self._writer: MessageWriter | None = None
        self._pending_log: list[can.Message] = []
        self._fresh: dict[int, dict] = {}
        self._running = False
        self._enabled = True
        self._summary = HilSummary()  # the run's, from start(); a shutdown before it counts into this one
        self._states: dict[str, int] = {}
        self._next_heartbeat = 0.0
        self._cycle = -1

    # -- start and stop ----------------------------------------------------------------
    def start(self, summary: HilSummary, enable: bool = True) -> None:
        """Disable, wait until every node reports ready, then (``enable``) enable and wait
        until every drive reports enabled."""
        s = self.settings
        self._summary = summary
        self._enabled = enable
        if self.traffic_log is not None:
            self.traffic_log.parent.mkdir(parents=True, exist_ok=True)
            self._writer = can.Logger(str(self.traffic_log))
        self._pending_log = []
        self._states = {}
        self._last_counter: dict[str, int] = {}
        self._frozen_count: dict[str, int] = {}
        self._next_heartbeat = 0.0
        self._cycle = -1
        self._send(self.protocol.frame(self.protocol.drive_command,
                                       {"command": DRIVE_COMMANDS["disable"], "target": 0}))
        ready = (DRIVE_STATES["ready"],)
        if not self._wait_states(lambda st: all(st.get(n) in ready for n in self.protocol.nodes), s.ready_timeout):
            raise Stop(StopReason.drives_not_ready, "not every node reported ready within "
                       f"{s.ready_timeout} s: states {self._state_names()}")
        if enable:
            self._send(self.protocol.frame(self.protocol.drive_command,
                                           {"command": DRIVE_COMMANDS["enable"], "target": 0}))
            enabled = DRIVE_STATES["enabled"]
            if not self._wait_states(lambda st: all(st.get(n) == enabled for n in self.drive_nodes),
                                     s.ready_timeout):
                raise Stop(StopReason.drives_not_ready, f"drives did not enable within {s.ready_timeout} s: "
                           f"states {self._state_names()}")
        self._running = True

    def shutdown(self, reason: StopReason, cycle: int) -> tuple[bool, list[str]]:
        """Zero torque, an emergency stop on a fault, disable; then wait for the drives to
        confirm. If the bus itself failed the drives' own watchdog turns torque off."""
        self._running = False
        try:
            for message in self.protocol.torque_messages:
                self._send(self.protocol.frame(message, {n: 0.0 for n in self.protocol.signal_message
                                                         if n.startswith("tau_")}, counter=cycle))
            if reason is not StopReason.completed:
                self._send(self.protocol.frame(self.protocol.emergency_stop, {"reason": int(reason)}))
            self._send(self.protocol.frame(self.protocol.drive_command,
                                           {"command": DRIVE_COMMANDS["disable"], "target": 0}))
            disabled = self._wait_states(lambda st: all(st.get(n, DRIVE_STATES["boot"]) != DRIVE_STATES["enabled"]
                                                        for n in self.drive_nodes), self.settings.stop_timeout,
                                         during_shutdown=True)
            return disabled, []
        except (can.CanError, OSError) as error:
            log.error("shutdown frames could not be sent (%s); relying on the drives' watchdog", error)
            return False, [f"shutdown frames not sent: {error}; the drives' watchdog turns torque off"]

    def close(self) -> None:
        self._flush_log()
        if self._writer is not None:
            self._writer.stop()
            self._writer = None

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
            if not during_shutdown and (name := self.interrupted()) is not None:
                raise Stop(StopReason.signal, f"signal {name}")
            self._heartbeat("stopping" if during_shutdown else "ready")
            frame = self._recv(min(remaining, 0.05))
            if frame is not None:
                try:
                    self._on_frame(frame, None)
                except Stop:
                    if not during_shutdown:
                        raise
        return True

    def _state_names(self) -> dict:
        names: dict[int | None, str] = {v: k for k, v in DRIVE_STATES.items()}
        return {n: names.get(self._states.get(n), "silent") for n in self.protocol.nodes}

    # -- the cycle -----------------------------------------------------------------------
    def sample(self, cycle: int, deadline: float):
        """The controller's heartbeat when due, SYNC, then the cycle's fresh sensor frames
        until ``deadline`` s after it: the values in the loop's order, or None."""
        p = self.protocol
        self._cycle = cycle
        self._heartbeat("running", cycle)
        t_sync = time.perf_counter()
        self._send(p.frame(p.sync, counter=cycle))
        fresh = self._collect(cycle, t_sync + deadline)
        self._fresh = fresh
        if len(fresh) != len(self._sensor_ids):
            return None
        values = {}
        for decoded in fresh.values():
            values.update(decoded)
        return [values[n] for n in INPUT_NAMES]

    def missing(self) -> list[str]:
        return [m.name for i, m in self._sensor_ids.items() if i not in self._fresh]

    def lost(self, missed_in_row: int, deadline: float) -> Exception:
        s = self.settings
        names = sorted(self.missing())
        frozen = [n for n in names if self._frozen_count.get(n, 0) >= s.max_missed]
        if frozen:
            return Stop(StopReason.frozen_counter, f"cycle counter frozen in {frozen} for {s.max_missed} cycles")
        return Stop(StopReason.sensor_timeout, f"{names} missing or late for {missed_in_row} cycles in a row "
                    f"(deadline {1e3 * deadline:.3g} ms after SYNC)")

    def command(self, cycle: int, tau) -> None:
        values = dict(zip(TORQUE_SIGNALS, tau))
        for message in self.protocol.torque_messages:
            self._send(self.protocol.frame(message, values, counter=cycle))

    def after_cycle(self) -> None:
        self._flush_log()

    def _collect(self, k: int, deadline: float) -> dict:
        """This cycle's fresh sensor values, by frame id, received before ``deadline``."""
        fresh: dict[int, dict] = {}
        while len(fresh) < len(self._sensor_ids):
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

    def idle_until(self, t: float) -> None:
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

    # -- frames --------------------------------------------------------------------------
    def _on_frame(self, frame: can.Message, k: int | None) -> dict | None:
        """Check one received frame; returns its values if it is a fresh sensor frame of cycle ``k``."""
        if frame.is_error_frame:
            self._summary.error_frames += 1
            if frame.arbitration_id & CAN_ERR_BUSOFF:
                raise Stop(StopReason.bus_error, "controller reported bus-off")
            return None
        try:
            decoded = self.protocol.decode(frame)
        except ProtocolError as error:
            raise Stop(StopReason.out_of_range, str(error)) from None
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
            if self._running and self._enabled and node in self.drive_nodes \
                    and values["state"] != DRIVE_STATES["enabled"]:
                code = _FAULT_NAMES.get(values["fault_code"], values["fault_code"])
                raise Stop(StopReason.drive_fault, f"{node} left the enabled state (state {values['state']}, "
                           f"fault {code})")
            if self._running and values["state"] == DRIVE_STATES["fault"]:
                raise Stop(StopReason.drive_fault, f"{node} reports a fault")
            return None
        if frame_id in self._fault_ids:
            code = _FAULT_NAMES.get(values["fault_code"], values["fault_code"])
            self._summary.faults.append({"cycle": self._cycle, "reason": "drive_fault",
                                         "detail": f"{message.senders[0]}: {code}"})
            raise Stop(StopReason.drive_fault, f"{message.senders[0]}: {code} (axis {values['axis']})")
        return None

    def _on_sensor_frame(self, message, values: dict, modulus: int, k: int | None) -> dict | None:
        """The values of a sensor frame of cycle ``k`` that is in range and fresh, else None."""
        if k is None:
            return None
        bad = self.protocol.out_of_range(message, values)
        if bad:
            raise Stop(StopReason.out_of_range, "; ".join(bad))
        if values.get("fault") or ("enabled" in values and bool(values["enabled"]) != self._enabled):
            raise Stop(StopReason.drive_fault, f"{message.senders[0]} flags: enabled {values['enabled']}, "
                       f"fault {values['fault']}" + ("" if self._enabled else " (a dry run: expected disabled)"))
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


class HilAdapter:
    """Runs ``controller_fmu`` against the drives on ``bus`` (opened by the caller: see
    :func:`hil.bus.open_bus`): :class:`hil.loop.HilLoop` over a :class:`DbcLink`."""

    def __init__(self, bus: can.BusABC, protocol: Protocol, controller_fmu: Path | str | None,
                 controller_parameters: dict | None = None, settings: AdapterSettings | None = None,
                 traffic_log: Path | str | None = None, cache: Path | None = None, supervisor=None,
                 dry_run: bool = False):
        self.settings = settings or AdapterSettings()
        self.link = DbcLink(bus, protocol, self.settings, traffic_log)
        self.loop = HilLoop(self.link, controller_fmu, controller_parameters, self.settings, cache, supervisor,
                            dry_run)

    def run(self, stop_time: float | None = None, cycles: int | None = None) -> HilRun:
        """Run ``cycles`` control cycles (or up to ``stop_time`` seconds); always ends with
        zero torque and disabled drives, and returns what was recorded even on a fault."""
        return self.loop.run(stop_time, cycles)


__all__ = ["CLOCKS", "TABLE_COLUMNS", "AdapterSettings", "DbcLink", "HilAdapter", "HilRun", "HilSummary",
           "StopReason", "cycle_count", "record_table", "stop_of"]
