"""The testbed's digital twin on the bus: the two 3-axis drive units and the strain-gauge
amplifier, answering SYNC with encoder, rate and strain frames of the plant model, applying
the torque commands, with the drives' own watchdog and fault injection for tests.

Two clocks (:mod:`hil.clock`). ``lockstep``: the plant advances one control period per cycle, once every drive
unit's command for that cycle has arrived (or, with a command missing, with that unit's torque
off when the next SYNC comes): deterministic and independent of wall time. ``realtime``: the
plant follows the wall clock, each unit's torque held from its last valid command and applied
from the moment it arrives.

Like real drives, which latch their encoders on SYNC, the emulator answers a SYNC at once:
with either clock, the plant is advanced to the next cycle's sampling time as soon as this
cycle's commands are in, and the next cycle's frames are encoded then. In real time that
sampling time is when the next SYNC is expected: the schedule follows the controller's SYNCs
(the receive timestamps where the interface gives them), a period apart. A SYNC more than
``hil.clock.SYNC_TOLERANCE`` of a period early or late, and any event before it (a fault, a disable, an
emergency stop), takes the plant back to the moment the commands came in and on to its own
time, so that it acts then.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import can
import numpy as np

from ..plant import Plant, PlantState, SensorModel
from ..plant.testbed import CONTROL_PERIOD
from .clock import Clock, RealTime, clock_of, slip_note
from .faults import FAULT_KINDS, Fault, FaultInjector, bus_off_frame
from .protocol import CONTROLLER_NODE, DRIVE_COMMANDS, DRIVE_STATES, FAULT_CODES, Protocol
from .twin import Measurement, PlantTwin

log = logging.getLogger(__name__)

DBC_FAULT_KINDS = tuple(k for k in FAULT_KINDS if k != "invert")  # invert is the CiA 402 emulator's
DRAIN_FRAMES = 32  # frames taken from the bus before the wall watchdog decides


@dataclass
class DriveUnit:
    """One 3-axis drive unit: its state machine, its joints and the torque it applies."""

    node: str
    joints: list[int]
    state: int = DRIVE_STATES["ready"]
    fault_code: int = 0
    last_counter: int = 0
    torque: np.ndarray = field(default_factory=lambda: np.zeros(3))
    command: np.ndarray | None = None  # the pending cycle's valid command
    missed: int = 0
    last_valid: float = 0.0
    armed: bool = False  # the wall-clock watchdog runs from the first SYNC after enabling
    last_reject: str = "watchdog"

    @property
    def enabled(self) -> bool:
        return self.state == DRIVE_STATES["enabled"]


class DriveEmulator:
    """Serves the drive side of ``protocol`` on ``bus`` with ``plant`` (2 modes per beam by default)."""

    def __init__(self, bus: can.BusABC, protocol: Protocol, plant: Plant | None = None,
                 clock: str | Clock = "lockstep", period: float = CONTROL_PERIOD, faults: tuple[Fault, ...] | list[Fault] = (),
                 watchdog_cycles: int = 3, watchdog_timeout: float | None = None, status_period: float = 0.1,
                 timer: Callable[[], float] = time.perf_counter, sensors: SensorModel | None = None):
        if watchdog_cycles < 1:
            raise ValueError(f"watchdog_cycles = {watchdog_cycles}: must be >= 1")
        self.clock = clock_of(clock)
        self.twin = PlantTwin(plant, sensors, period)
        self.bus, self.protocol, self.period = bus, protocol, float(period)
        self.timer = timer  # the wall clock, s (a test may replace it)
        self._wall_offset = time.time() - time.perf_counter()  # receive timestamps to perf_counter
        self.faults = FaultInjector(faults, kinds=DBC_FAULT_KINDS, codes=FAULT_CODES, protocol=protocol.path.name,
                                    targets={m.name for m in protocol.database.messages} | set(protocol.nodes))
        for fault in self.faults.faults:
            if fault.kind == "out_of_range" and fault.target is not None:  # a targeted kind: always named
                _signal_with_headroom(protocol.message(fault.target))
        self.watchdog_cycles = watchdog_cycles
        # the wall-clock watchdog: by default watchdog_cycles periods in real time, off in
        # lockstep (where the plant waits anyway); set it to stop torque if the bus goes quiet
        self.watchdog_timeout = watchdog_timeout if watchdog_timeout is not None else \
            self.clock.watchdog_timeout(watchdog_cycles, self.period)
        self.status_period = status_period
        # lockstep: the status frames follow the served cycles (plant time), as the torques and
        # the sensors do, so a slow host gets the same traffic per cycle as a fast one; the
        # wall clock only while no SYNC comes (before the run, after it)
        self._status_cycles = max(1, round(status_period / self.period))
        self._last_sync: float | None = None
        self._stop: threading.Event | None = None  # serve()'s, while it runs
        self._thread: threading.Thread | None = None  # start()'s serving thread
        self._stopping_event = threading.Event()
        self.error: BaseException | None = None  # what ended start()'s serving thread, if it failed
        owner = {}
        for message in protocol.sensor_messages:
            for signal in message.signals:
                if signal.name.startswith("theta_"):
                    owner[int(signal.name[6:]) - 1] = message.senders[0]
        self.units = {node: DriveUnit(node, sorted(j for j, n in owner.items() if n == node))
                      for node in sorted(set(owner.values()))}
        self.amplifier_state = DRIVE_STATES["ready"]
        for target in self.faults.initially("not_ready"):
            if target in self.units:
                self.units[target].state = DRIVE_STATES["boot"]
            else:
                self.amplifier_state = DRIVE_STATES["boot"]
        self.cycle = -1  # SYNCs seen, minus one
        self.pending: int | None = None
        self.history: list[tuple] = []
        self.events: list[tuple[int, str]] = []
        self.rejected = {"checksum": 0, "stale": 0}
        self.off_schedule_syncs = 0  # real time: SYNCs too early or late for the frames sampled ahead
        self._next_status = 0.0
        self._prepared: tuple | None = None  # (cycle, unit states, plant time), frames, history row
        self._ahead: PlantState | None = None  # realtime: the plant's state before it was integrated ahead

    @property
    def plant(self) -> Plant:
        return self.twin.plant

    @plant.setter
    def plant(self, plant: Plant) -> None:
        self.twin.plant = plant

    @property
    def sensors(self):
        return self.twin.sensors

    @property
    def clock_slips(self) -> int:
        """Real time: times the plant fell SLIP_AFTER behind the wall clock (a host too slow)."""
        return self.clock.slips

    @property
    def served(self) -> int:
        """The cycles served: SYNCs answered whose commands have been applied."""
        return self.cycle + (1 if self.pending is None else 0)

    # -- lifetime (hil.link.Emulator) -------------------------------------------------------
    def start(self) -> None:
        """Serve the bus in a thread of its own (:meth:`serve`) until :meth:`stop`."""
        if self._thread is not None:
            raise RuntimeError("the emulator is already serving: stop() it first")
        self._stopping_event = threading.Event()
        self.error = None
        self._thread = threading.Thread(target=self._serve_in_thread, daemon=True, name="dbc-drive-emulator")
        self._thread.start()

    def _serve_in_thread(self) -> None:
        try:
            self.serve(stop=self._stopping_event)
        except BaseException as error:  # noqa: BLE001 - kept for stop(), which raises it in its caller
            self.error = error
            log.error("the drive emulator stopped serving: %r", error)

    @property
    def running(self) -> bool:
        """Whether :meth:`start`'s thread still serves the bus (False once it failed: see ``error``)."""
        return self._thread is not None and self._thread.is_alive()

    def stop(self, timeout: float = 10.0) -> None:
        """End what :meth:`start` began; returns once the serving thread has finished, raising
        what ended it if it failed."""
        thread = self._thread
        if thread is None:
            return
        self._stopping_event.set()
        thread.join(timeout=timeout)
        self._thread = None
        if self.error is not None:
            raise self.error

    # -- the serving loop ------------------------------------------------------------------
    def serve(self, stop: threading.Event | None = None, max_cycles: int | None = None,
              idle_timeout: float | None = None) -> None:
        """Answer the bus until ``stop`` is set, ``max_cycles`` SYNCs have been served (and
        their commands applied), or nothing arrived for ``idle_timeout`` seconds. A plant that
        is catching up on lost time checks ``stop`` between its steps, so a host too slow for
        real time still stops promptly."""
        self._stop = stop
        self._send_status_all()
        last_activity = self.timer()
        due = last_activity  # when the housekeeping must run next, at the latest
        answered = False
        while stop is None or not stop.is_set():
            # right after answering a SYNC, straight back to the bus: the adapter is taking the
            # frames and sending its torques now, and this thread's housekeeping would hold the
            # interpreter it shares with an adapter in this process; the housekeeping waits
            # for the next frame, and never beyond its due time
            now = self.timer()
            if answered and self.faults.next_due() is None and now < due:
                timeout = due - now
            else:
                timeout = self._housekeeping()
                due = self.timer() + min(timeout, self.period)
            answered = False
            try:
                frame = self.bus.recv(timeout=max(timeout, 0.0))
            except can.CanError as error:  # the interface went down: keep the watchdog running
                self.events.append((self.cycle, f"receive failed: {error}"))
                time.sleep(0.01)
                continue
            if frame is None:
                self._idle(self.timer())
                if idle_timeout is not None and self.timer() - last_activity > idle_timeout:
                    return
                continue
            if self.handle(frame):
                last_activity = self.timer()
                answered = self.pending is not None and frame.arbitration_id == self.protocol.sync.frame_id
            if max_cycles is not None and self.cycle + 1 >= max_cycles and self.pending is None:
                return

    def _housekeeping(self) -> float:
        """Delayed frames, status frames, the wall-clock watchdog; returns how long the bus may
        be waited on before the next of these is due (in real time a period at most, so that
        a quiet bus moves the plant on)."""
        now = self.timer()
        self.faults.release(now, self._send)
        if now >= self._next_status and not self._serving_lockstep(now):
            self._send_status_all()
        if self.watchdog_timeout is not None:
            self._wall_watchdog(now, self.watchdog_timeout)
        timeout = min(self._next_status - now, 0.05, self.clock.wait_bound(self.period))
        due = self.faults.next_due()
        return timeout if due is None else min(timeout, due - now)

    def _stopping(self) -> bool:
        return self._stop is not None and self._stop.is_set()

    def _serving_lockstep(self, now: float) -> bool:
        return not self.clock.paced and self._last_sync is not None and now - self._last_sync < self.status_period

    def _idle(self, now: float) -> None:
        """Real time, the bus quiet for a while (the controller stalled): the plant goes on, a
        period behind the wall clock. Only then: while frames wait, their own times drive it."""
        self._keep_up(now)
        self._advance_to(self._plant_time(now) - self.period)

    def _keep_up(self, wall: float) -> None:
        """Real time: a plant more than SLIP_AFTER behind ``wall`` (a period allowed) has its
        clock slip, since integrating the lost time would leave the bus unserved for longer
        still; the schedule restarts at the next SYNC."""
        behind = self.clock.keep_up(wall, self.plant.time, self.period)
        if behind:
            self.events.append((self.cycle, slip_note(behind)))

    def handle(self, frame: can.Message) -> bool:
        """Act on one received frame; False for frames not addressed to the drive side
        (the drives' own frames, where the bus echoes them, or unknown ones)."""
        decoded = self.protocol.decode(frame) if not frame.is_error_frame else None
        if decoded is None:
            return False
        message, values = decoded
        if self.faults.silent(self.cycle):
            return message.senders == [CONTROLLER_NODE]
        if message is self.protocol.sync:
            self._on_sync(frame)
        elif message in self.protocol.torque_messages:
            self._on_torque(message, frame, values)
        elif message is self.protocol.drive_command:
            self._back_to(self._plant_time(self._arrival(frame)))
            self._on_command(values)
        elif message is self.protocol.emergency_stop:
            self._back_to(self._plant_time(self._arrival(frame)))
            for unit in self.units.values():
                self._fault(unit, "emergency_stop")
        else:
            return False
        return True

    # -- cycle ---------------------------------------------------------------------------
    def _arrival(self, frame: can.Message) -> float:
        """When ``frame`` was on the bus: its receive timestamp where the interface gives a
        wall-clock one (SocketCAN's kernel stamp, the virtual bus's send time), so that this
        process's own wake-up delay does not count; else now."""
        now = self.timer()
        if self.timer is time.perf_counter and frame.timestamp:
            stamped = frame.timestamp - self._wall_offset
            if now - 0.1 < stamped <= now:
                return stamped
        return now

    def _on_sync(self, frame: can.Message) -> None:
        now = self._arrival(frame)
        if not self.clock.paced and self.pending is not None:
            for unit in self.units.values():  # this cycle's command never came: torque off
                if unit.command is None:
                    self._missed(unit)
            self._advance_lockstep()
        prepared, self._prepared = self._prepared, None
        if self.clock.paced:
            self.clock.begin(now, self.plant.time)
            self._keep_up(now)
            self._on_realtime_sync(self._plant_time(now), prepared is not None)
        for unit in self.units.values():
            if unit.enabled and not unit.armed:
                unit.armed, unit.last_valid = True, now
        self.cycle += 1
        for fault in self.faults.starting("drive_fault", self.cycle):
            if fault.target in self.units:
                self._fault(self.units[fault.target], fault.code)
        if self.faults.bus_off(self.cycle):
            self._send(bus_off_frame())
        if prepared is not None and prepared[0] == (self.cycle, self._unit_states(), self.plant.time):
            frames, row = prepared[1], prepared[2]
        else:
            sample = self.twin.measure()
            frames, row = self._sensor_frames(sample, self.cycle), self._history_row(sample, self.cycle)
        self._send_sensors(frames)
        time.sleep(0)  # yield: an adapter in this interpreter takes the frames now, not after the bookkeeping
        if not self.clock.paced:
            self._last_sync = now
            if self.cycle % self._status_cycles == 0:
                self._send_status_all()
        self.history.append(row)
        self.pending = self.cycle
        for unit in self.units.values():
            unit.command = None

    def _on_realtime_sync(self, sync_time: float, prepared: bool) -> None:
        """Take the sample of a SYNC at ``sync_time``: the one made ahead where the clock's
        schedule expected this SYNC (:meth:`hil.clock.RealTime.follow`), else one at its own time."""
        clock = self.clock
        assert isinstance(clock, RealTime)  # the paced clock
        if not clock.follow(sync_time, prepared, self.plant.time, self.period):
            self.off_schedule_syncs += prepared
            self._back_to(sync_time)
            self._advance_to(sync_time)
        self._ahead = None

    def _on_torque(self, message, frame: can.Message, values: dict) -> None:
        data = bytearray(frame.data)
        if self.faults.on("corrupt", message.name, self.cycle):
            data[0] ^= 0x01
        units = [self.units[n] for n in message.receivers if n in self.units]
        if not self.protocol.checksum_ok(message.frame_id, data):
            self.rejected["checksum"] += 1
            for unit in units:
                unit.last_reject = "checksum"
            return
        counter = values["cycle_counter"]
        if self.pending is None or counter != self.cycle % self.protocol.counter_modulus(message):
            self.rejected["stale"] += 1
            for unit in units:
                unit.last_reject = "stale_command"
            return
        now = self._arrival(frame)
        if self.clock.paced:  # the old torques up to their arrival, then the new
            self._keep_up(now)
            self._advance_to(self._plant_time(now))
        for unit in units:
            tau = np.array([values[f"tau_{j + 1}"] for j in unit.joints])
            unit.command = tau
            unit.last_counter = counter
            unit.last_valid = now
            unit.missed = 0
            if self.clock.paced:
                unit.torque = tau if unit.enabled else np.zeros(3)
        if all(u.command is not None for u in self.units.values()):
            if not self.clock.paced:
                self._advance_lockstep()
            else:  # this cycle's commands are in: on to the next sampling time
                self.pending = None
                clock = self.clock
                assert isinstance(clock, RealTime)  # the paced clock
                if clock.next_sample is not None:  # None after a clock slip: the next SYNC sets it
                    self._ahead = self.plant.get_state()
                    self._advance_to(clock.next_sample)
                    self._prepare()

    def _advance_lockstep(self) -> None:
        for unit in self.units.values():
            unit.torque = unit.command if (unit.enabled and unit.command is not None) else np.zeros(3)
        self._step(self.period)
        self.pending = None
        self._prepare()

    def _plant_time(self, wall: float) -> float:
        """Real time: wall time ``wall`` in plant time (the plant's own time before the first SYNC)."""
        return self.clock.plant_time(wall, self.plant.time)

    def _back_to(self, t: float) -> None:
        """Real time: a plant integrated ahead of ``t`` goes back to the moment the commands
        came in and on to ``t`` (the torques were the same all along), so that what happens
        at ``t`` acts from then."""
        if self._ahead is None or self.twin.failure is not None or self.plant.time <= t:
            return
        self.plant.set_state(self._ahead)
        self._ahead = None
        self._prepared = None
        self._advance_to(t)

    def _advance_to(self, t: float) -> None:
        for unit in self.units.values():
            if not unit.enabled:
                unit.torque = np.zeros(3)
        self._plant_failed_with(self.twin.advance_to(t, self._applied, self._stopping))

    def _step(self, dt: float) -> None:
        self._plant_failed_with(self.twin.step(dt, self._applied()))

    def _applied(self) -> np.ndarray:
        tau = np.zeros(6)
        for unit in self.units.values():
            tau[unit.joints] = unit.torque
        return tau

    def _plant_failed_with(self, error: str | None) -> None:
        """The plant failed (``error``): every drive faults, as an encoder fault."""
        if error is None:
            return
        self.events.append((self.cycle, f"plant: {error}"))
        for unit in self.units.values():
            self._fault(unit, "encoder")

    def _missed(self, unit: DriveUnit) -> None:
        if not unit.enabled:
            return
        unit.missed += 1
        if unit.missed >= self.watchdog_cycles:
            self._fault(unit, unit.last_reject if unit.last_reject in FAULT_CODES else "watchdog")

    def _wall_watchdog(self, now: float, timeout: float) -> None:
        def expired(unit: DriveUnit) -> bool:
            return unit.enabled and unit.armed and now - unit.last_valid > timeout

        if not any(map(expired, self.units.values())):
            return
        # frames this loop has not handled yet count from their arrival, as in a drive that
        # takes each frame as it comes: a watchdog runs out only if no valid command arrived
        # (among the next few: an emulator further behind than that has lost real time anyway)
        for _ in range(DRAIN_FRAMES):
            if self._stopping():
                return
            try:
                frame = self.bus.recv(0.0)
            except can.CanError:
                break
            if frame is None:
                break
            self.handle(frame)
        for unit in self.units.values():
            if expired(unit):
                self._back_to(self._plant_time(now))
                quiet = f"{unit.node}: no valid command for {1e3 * (now - unit.last_valid):.1f} ms"
                self.events.append((self.cycle, quiet))
                self._fault(unit, "watchdog")

    # -- state machine -------------------------------------------------------------------
    def _on_command(self, values: dict) -> None:
        target = values["target"]
        units = list(self.units.values()) if target == 0 else \
            [u for u in self.units.values() if u.node.endswith(f"ARM{target}")]
        for unit in units:
            before = unit.state
            if values["command"] == DRIVE_COMMANDS["enable"] and unit.state == DRIVE_STATES["ready"]:
                unit.state = DRIVE_STATES["enabled"]
                unit.armed, unit.missed = False, 0
            elif values["command"] == DRIVE_COMMANDS["disable"] and unit.state == DRIVE_STATES["enabled"]:
                unit.state = DRIVE_STATES["ready"]
                unit.torque = np.zeros(3)
            elif values["command"] == DRIVE_COMMANDS["reset_fault"] and unit.state == DRIVE_STATES["fault"]:
                unit.state, unit.fault_code = DRIVE_STATES["ready"], 0
            if unit.state != before:
                self.events.append((self.cycle, f"{unit.node}: state {before} -> {unit.state}"))
                self._send_status(unit)

    def _fault(self, unit: DriveUnit, code: str) -> None:
        if unit.state == DRIVE_STATES["fault"]:
            return
        unit.state, unit.fault_code = DRIVE_STATES["fault"], FAULT_CODES[code]
        unit.torque = np.zeros(3)
        self.events.append((self.cycle, f"{unit.node}: fault {code}"))
        fault_frame = self.protocol.message(f"DRIVE_FAULT_{unit.node.split('_', 1)[1]}")
        self._send(self.protocol.frame(fault_frame, {"fault_code": unit.fault_code, "axis": 0}))
        self._send_status(unit)

    # -- frames out ----------------------------------------------------------------------
    def _sensor_frames(self, sample: Measurement, cycle: int) -> list:
        """(message, values, frame) of every sensor frame of ``sample`` for ``cycle``."""
        values = {f"theta_{n + 1}": v for n, v in enumerate(sample.theta.tolist())}
        values.update({f"omega_{n + 1}": v for n, v in enumerate(sample.omega.tolist())})
        values.update({f"strain_{k + 1}": v for k, v in enumerate(sample.strain.tolist())})
        frames = []
        for message in self.protocol.sensor_messages:
            unit = self.units.get(message.senders[0])
            if unit is not None and unit.state == DRIVE_STATES["boot"] or \
                    unit is None and self.amplifier_state == DRIVE_STATES["boot"]:
                continue
            flags = {"enabled": int(unit.enabled) if unit else 0,
                     "fault": int(unit.state == DRIVE_STATES["fault"]) if unit else 0}
            frames.append((message, {**values, **flags}, self.protocol.frame(message, {**values, **flags},
                                                                               counter=cycle)))
        return frames

    def _prepare(self) -> None:
        """The next cycle's frames, right after the plant reached its sampling time, so that
        SYNC is answered at once."""
        sample = self.twin.measure()
        cycle = self.cycle + 1
        self._prepared = ((cycle, self._unit_states(), self.plant.time), self._sensor_frames(sample, cycle),
                          self._history_row(sample, cycle))

    def _unit_states(self) -> tuple:
        return tuple(u.state for u in self.units.values()) + (self.amplifier_state,)

    def _send_sensors(self, frames: list) -> None:
        if not self.faults:  # the common case, on the SYNC's critical path
            for _, _, frame in frames:
                self._send(frame)
            return
        faults, cycle = self.faults, self.cycle
        for message, values, frame in frames:
            name = message.name
            if faults.on("freeze", name, cycle):
                frame.data = faults.frozen(name, frame.data)
            if faults.on("out_of_range", name, cycle):
                frame.data = self._out_of_range(message, values)
            if faults.on("corrupt", name, cycle):
                data = bytearray(frame.data)
                data[1] ^= 0xFF
                frame.data = data
            if faults.on("drop", name, cycle):
                continue
            delay = faults.delay(name, cycle)
            if delay > 0:
                faults.hold(self.timer() + delay, frame)
                continue
            self._send(frame)

    def _out_of_range(self, message, values: dict) -> bytes:
        """The frame as a broken sender would send it: its first signal with room in its raw
        field set ten steps beyond the signal's range."""
        signal = _signal_with_headroom(message)
        data = {s.name: values.get(s.name, 0) for s in message.signals}
        data["cycle_counter"] = self.cycle % self.protocol.counter_modulus(message)
        data[signal.name] = signal.maximum + 10 * signal.scale
        return message.encode(data, strict=False)

    def _send_status_all(self) -> None:
        for unit in self.units.values():
            self._send_status(unit)
        if self.amplifier_state is not None:
            message = self.protocol.message("STATUS_STRAIN_AMP")
            self._send(self.protocol.frame(message, {"state": self.amplifier_state, "fault_code": 0,
                                                     "last_counter": 0}))
        self._next_status = self.timer() + self.status_period

    def _send_status(self, unit: DriveUnit) -> None:
        message = self.protocol.message(f"STATUS_{unit.node}")
        self._send(self.protocol.frame(message, {"state": unit.state, "fault_code": unit.fault_code,
                                                 "last_counter": unit.last_counter}))

    def _send(self, frame: can.Message) -> None:
        if self.faults.silent(self.cycle):
            return
        try:
            self.bus.send(frame)
        except can.CanError as error:  # a drive that cannot send just goes on; the adapter sees it missing
            self.events.append((self.cycle, f"send failed: {error}"))

    # -- what happened ---------------------------------------------------------------------
    def _history_row(self, sample: Measurement, cycle: int) -> tuple:
        """The trace's row of the SYNC of ``cycle``, of ``sample``: made with its frames."""
        enabled = [unit.enabled for unit in self.units.values()]
        return (cycle, sample.time, *sample.payload_pose, *self._applied(), *enabled)

    def trace(self) -> dict[str, np.ndarray]:
        """Per served cycle, at its SYNC: cycle, plant time, payload pose, the torque applied
        over the cycle before, and each unit's enabled flag."""
        rows = np.array(self.history, dtype=float).reshape(-1, 2 + 3 + 6 + len(self.units))
        return {"cycle": rows[:, 0].astype(int), "time": rows[:, 1], "payload_pose": rows[:, 2:5],
                "tau": rows[:, 5:11], "enabled": rows[:, 11:].astype(bool)}

    def snapshot(self) -> dict:
        """The final state: applied torques, unit states, events and rejected commands."""
        return {"cycle": self.cycle, "time": self.plant.time, "tau": self._applied(),
                "states": {u.node: u.state for u in self.units.values()},
                "fault_codes": {u.node: u.fault_code for u in self.units.values()},
                "events": list(self.events), "rejected": dict(self.rejected),
                "off_schedule_syncs": self.off_schedule_syncs, "clock_slips": self.clock_slips}


def _signal_with_headroom(message):
    """A signal whose raw field can hold a value beyond its range (out-of-range injection)."""
    for signal in message.signals:
        if signal.name == "cycle_counter" or signal.minimum is None:
            continue
        top = ((1 << (signal.length - 1)) - 1 if signal.is_signed else (1 << signal.length) - 1) * signal.scale
        if top + signal.offset >= signal.maximum + 10 * signal.scale:
            return signal
    raise ValueError(f"{message.name}: no signal can carry an out-of-range value (every raw code is in range)")
