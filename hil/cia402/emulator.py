"""The testbed's six drives and its strain amplifier as CANopen nodes, for tests and for
``coflex emulate --protocol cia402``: canopen's LocalNode (object dictionary from the EDS,
SDO server, NMT slave, heartbeat producer) with what the library leaves to the device, done
here: the CiA 402 state machine, TPDOs sent on SYNC from the mapping the master configured,
RPDOs decoded from it, torque applied only in operation enabled and cyclic synchronous torque
mode, and each drive's two watchdogs: the heartbeat consumer (0x1016: a producer silent for
longer than its time while the drive is powered: torque off, fault, EMCY 0x8130) and the RPDO
deadline (CiA 301's event timer of a receive PDO, 0x1400 sub 5: no command for that long while
the drive is in operation enabled: torque off, fault, EMCY 0x8250), which catches a loop that
stalls while its heartbeat thread goes on beating.

The parts it shares with the DBC emulator (:mod:`hil.emulator`): the drive model
(:class:`hil.twin.PlantTwin`), the clock (:mod:`hil.clock`) and the fault injector
(:mod:`hil.faults`: drop, delay, freeze, out_of_range, drive_fault, not_ready, silent,
error_frame, each on ``joint1`` .. ``joint6`` or ``amplifier``; invert, a drive that applies
its torque with the wrong sign while reporting the torque it was told).

RPDO timing (``rpdo_timing``): ``sync`` (the default), CiA 301's for a synchronous RPDO, latches each
drive's target torque at the next SYNC, so the torque computed from the sample of SYNC k acts
from SYNC k+1: one period of transport delay, as on every real CiA 402 drive; ``arrival``
applies it as it arrives (an idealized drive, for comparison). The plant's actuator model
(:class:`plant.ActuatorModel`) gives the total delay from sample to torque: with ``sync`` the
latching is one period of it (the plant is given the rest), never added on top: a plant whose
actuator model has less than a period of delay is refused with ``sync`` (the default plant is
the testbed's with ideal actuators behind the latching).

Lockstep: the plant advances one control period when every bus has seen the next SYNC (on one
bus, frames keep their order, so each bus's RPDOs of the cycle before have arrived by then),
with the torques held since; the TPDOs of the new sample then go out on every bus. Time is the
cycles' (a period each): the RPDO deadline counts them, and a TPDO delayed by a time goes out
in the cycle that time reaches, before that cycle's own. Real time: at a cycle's first SYNC the plant is
integrated up to the SYNC's wall time with the torques held, sampled, and each bus's TPDOs go
out at its own SYNC; an RPDO's torque acts from its arrival; both watchdogs run in wall time.
"""

from __future__ import annotations

import itertools
import math
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import can
import canopen
import numpy as np

from ...plant import Plant, SensorModel, default_parameters
from ...plant.testbed import CONTROL_PERIOD
from ..clock import Clock, clock_of, slip_note
from ..faults import Fault, FaultInjector, bus_off_frame
from ..twin import PlantTwin
from . import profile as p
from .description import Amplifier, BusDescription, Drive
from .network import Network

FAULT_KINDS = ("drop", "delay", "freeze", "out_of_range", "drive_fault", "not_ready", "silent", "error_frame",
               "invert")
TARGETS = tuple(f"joint{n}" for n in range(1, 7)) + ("amplifier",)  # what a fault names
POWERED = (p.State.OPERATION_ENABLED, p.State.QUICK_STOP_ACTIVE)

_INT16, _INT32 = struct.Struct("<h"), struct.Struct("<i")
_MEASURED = (p.POSITION_ACTUAL, p.VELOCITY_ACTUAL, p.ANALOG_INPUT_16)  # what out_of_range puts at its rail


@dataclass
class _Pdo:
    cob_id: int
    entries: tuple[tuple[int, int, int], ...]  # (index, subindex, bits)
    size: int  # bytes
    event_timer_ms: int = 0  # an RPDO's deadline (0: none)
    rails: tuple[bytes | None, ...] = ()  # a measured entry at the top of its type (out-of-range injection)
    slices: tuple[tuple[int, int, int, int], ...] = ()  # (index, subindex, first byte, end byte) in the data


@dataclass
class DriveNode:
    """One emulated CiA 402 drive: its LocalNode, state, the torque it applies and its RPDO watchdog."""

    spec: Drive
    node: canopen.LocalNode
    state: p.State = p.State.SWITCH_ON_DISABLED
    torque_units: int = 0  # target torque received, per mille of rated
    latched_units: int = 0  # the target torque latched at the last SYNC (rpdo_timing "sync")
    fault_code: int = 0
    commanded: bool = False  # an RPDO came in the current cycle
    quiet_cycles: int = 0  # lockstep: cycles in operation enabled without an RPDO
    last_command: float | None = None  # realtime: when the last RPDO came (monotonic)
    mode: int = 0  # modes of operation (0x6060), kept as it is written
    controlword: int | None = None  # the last one received, and the state it left the drive in:
    settled: p.State | None = None  # the same word again in that state changes nothing

    def __post_init__(self):
        self.mode = struct.unpack("<b", self.node.get_data(p.MODES_OF_OPERATION, 0))[0]

    @property
    def applying(self) -> bool:
        return self.state is p.State.OPERATION_ENABLED and self.mode == p.CYCLIC_SYNCHRONOUS_TORQUE

    @property
    def name(self) -> str:
        return f"joint{self.spec.joint}"


@dataclass
class _BusSide:
    name: str
    network: canopen.Network
    syncs: int = 0
    nodes: list = field(default_factory=list)
    subscribed: int = -1  # the PDO configuration its RPDO subscriptions follow (see _pdo_generation)


RPDO_TIMINGS = ("sync", "arrival")


def latched_plant(plant: Plant | None, period: float) -> Plant:
    """The plant behind drives that latch their torque at the next SYNC: ``plant``'s actuator
    model with one period less delay (that period is the latching's). Default: the testbed's
    plant with ideal actuators behind the latching."""
    if plant is None:
        return Plant(default_parameters())
    actuators = plant.actuators
    if actuators.delay < period - 1e-12:
        raise ValueError(f"actuation delay {actuators.delay:g} s: the drives latch each torque at the next SYNC, "
                         f"so it acts at least one period ({period:g} s) after its sample; give an actuator model "
                         "with delay >= the period, or rpdo_timing='arrival' (an idealized drive)")
    if len(plant.get_state().pending):
        raise ValueError("a plant with torques in transit cannot be handed to a latching drive: give a fresh one")
    reduced = Plant(plant.parameters, actuators.replace(delay=max(0.0, actuators.delay - period)))
    reduced.set_state(plant.get_state())
    return reduced


class Cia402Emulator:
    """The drives and the amplifier of ``description`` on ``buses`` (bus name -> python-can
    bus), around one plant (default: the testbed's) seen through ``sensor_model`` (default:
    exact) and rounded by the description's scalings, on ``clock`` (lockstep or realtime),
    applying synchronous RPDOs as ``rpdo_timing`` says (see the module's description)."""

    def __init__(self, buses: dict[str, can.BusABC], description: BusDescription | None = None,
                 plant: Plant | None = None, sensor_model: SensorModel | None = None, period: float = CONTROL_PERIOD,
                 faults: tuple[Fault, ...] = (), clock: str | Clock = "lockstep", rpdo_timing: str = "sync"):
        if rpdo_timing not in RPDO_TIMINGS:
            raise ValueError(f"rpdo_timing = {rpdo_timing!r}: expected one of {RPDO_TIMINGS}")
        self.rpdo_timing = rpdo_timing
        self._latching = rpdo_timing == "sync"
        if self._latching:
            plant = latched_plant(plant, period)
        self.description = description or BusDescription.load()
        self.faults = FaultInjector(faults, kinds=FAULT_KINDS, targets=TARGETS, codes=p.EMCY_CODES, protocol="CiA 402")
        for fault in self.faults.faults:
            if fault.kind == "invert" and fault.target not in TARGETS[:6]:
                raise ValueError(f"fault {fault.kind}:{fault.target}: it names a drive, joint1 .. joint6")
            if fault.kind == "drive_fault" and fault.target == "amplifier":
                raise ValueError("fault drive_fault:amplifier: a drive fault names a drive, joint1 .. joint6")
        missing = set(self.description.buses) - set(buses)
        if missing:
            raise ValueError(f"no CAN bus given for {sorted(missing)}: the description's buses are "
                             f"{sorted(self.description.buses)}")
        self.clock = clock_of(clock)
        self.twin = PlantTwin(plant, sensor_model, period)
        self.period = self.twin.period
        self.cycle = 0  # the cycles served (the SYNCs every bus has seen)
        self.events: list[tuple[int, str]] = []
        self._lock = threading.RLock()
        self._heartbeats: dict[int, float] = {}  # producer id -> when last heard (monotonic)
        self._watching: threading.Event | None = None
        self._pdo_cache: dict[tuple[int, int], list[_Pdo]] = {}
        self._pdo_generation = 0  # counts the master's writes to PDO parameters
        self._nodes: dict[tuple[str, int], canopen.LocalNode] = {}
        self.drives: list[DriveNode] = []
        self.sides: dict[str, _BusSide] = {}
        self._absent = absent = self.faults.initially("not_ready")
        for name in self.description.buses:
            network = Network(buses[name])
            side = _BusSide(name, network)
            for spec in self.description.nodes_on(name):
                node = canopen.LocalNode(spec.node_id, str(spec.eds))
                node.add_write_callback(lambda index, subindex, od, data, n=node: self._on_pdo_write(n, index))
                if self._name_of(spec) not in absent:  # a node that never boots answers nothing
                    network.add_node(node)
                self._nodes[(name, spec.node_id)] = node
                side.nodes.append(spec)
                if isinstance(spec, Drive):
                    drive = DriveNode(spec, node)
                    node.add_write_callback(lambda index, subindex, od, data, d=drive: self._on_write(d, index, data))
                    self.drives.append(drive)
                    self._publish_status(drive)
            network.subscribe(p.SYNC_COB_ID, self._sync_callback(side))
            for producer in range(1, 128):  # whichever node the drives are told to consume
                if producer not in {n.node_id for n in side.nodes}:
                    network.subscribe(p.HEARTBEAT_BASE + producer,
                                      lambda can_id, data, timestamp: self._on_master_heartbeat(can_id))
            self.sides[name] = side
        self.drives.sort(key=lambda d: d.spec.joint)
        self._drives_on = {name: [d for d in self.drives if d.spec.bus == name] for name in self.sides}
        self._joints = np.array([d.spec.joint - 1 for d in self.drives])
        self._radians_per_count = np.array([d.spec.radians_per_count for d in self.drives])
        self._velocity_units = np.array([d.spec.velocity_unit_rad_s for d in self.drives])
        self._rpdo_subscriptions: dict[tuple[str, int], tuple] = {}
        self._late: list[tuple[int, str, int, bytes]] = []  # lockstep: (cycle due, bus, COB-ID, data)
        self._sample()

    @property
    def plant(self) -> Plant:
        return self.twin.plant

    @property
    def served(self) -> int:
        """The cycles served (the SYNCs every bus has seen)."""
        return self.cycle

    @property
    def running(self) -> bool:
        """Whether :meth:`start` has it serving (its drives' watchdog thread alive)."""
        return self._watching is not None and not self._watching.is_set() and self._watchdog.is_alive()

    # -- lifetime (hil.link.Emulator) ---------------------------------------------------------------
    def start(self) -> None:
        """Listen on every bus (canopen's notifier thread per bus), and run the drives' watchdogs."""
        for side in self.sides.values():
            side.network.connect()
        self._watching = threading.Event()
        self._watchdog = threading.Thread(target=self._watch, args=(self._watching,), daemon=True,
                                          name="cia402-drive-watchdogs")
        self._watchdog.start()

    def stop(self) -> None:
        if self._watching is not None:
            self._watching.set()
            self._watchdog.join(timeout=2.0)
        for side in self.sides.values():
            for spec in side.nodes:
                self.node_of(spec).nmt.stop_heartbeat()
        for side in self.sides.values():
            if side.network.notifier is not None:
                side.network.notifier.stop(1.0)
                side.network.notifier = None

    def node_of(self, spec: Drive | Amplifier) -> canopen.LocalNode:
        return self._nodes[(spec.bus, spec.node_id)]

    # -- the drives' watchdogs ----------------------------------------------------------------------
    def _on_master_heartbeat(self, can_id: int) -> None:
        self._heartbeats[can_id & 0x7F] = time.monotonic()

    def _watch(self, watching: threading.Event) -> None:
        """Both watchdogs in wall time: the heartbeat consumer (0x1016 sub 1: producer id and
        time; once a producer has been heard, silence beyond the time (in lockstep at least
        the clock's floor) while the drive is powered is a fault; a drive the master already
        disabled stays as it is when the master's process ends), and in real time the RPDO
        deadline. Checked four times per shortest limit, whatever the SYNCs do."""
        interval = 0.05
        while not watching.wait(interval):
            now = time.monotonic()
            shortest = 1.0
            with self._lock:
                for drive in self.drives:
                    word = struct.unpack("<I", drive.node.get_data(p.CONSUMER_HEARTBEAT_TIME, 1))[0]
                    producer, limit = (word >> 16) & 0x7F, (word & 0xFFFF) / 1000.0
                    if limit:
                        limit = self.clock.heartbeat_limit(limit)
                        shortest = min(shortest, limit)
                        heard = self._heartbeats.get(producer)
                        if heard is not None and now - heard > limit and drive.state in POWERED:
                            self._at_wall(now)
                            self.events.append((self.cycle, f"{drive.name}: heartbeat of node {producer} lost"))
                            self._fault(drive, "watchdog")
                    deadline = self._rpdo_deadline(drive)
                    if deadline and self.clock.paced:
                        shortest = min(shortest, deadline)
                        if drive.state is p.State.OPERATION_ENABLED and drive.last_command is not None \
                                and now - drive.last_command > deadline:
                            self._at_wall(now)
                            quiet = f"{drive.name}: no RPDO for {1e3 * (now - drive.last_command):.1f} ms"
                            self.events.append((self.cycle, quiet))
                            self._fault(drive, "stale_command")
            interval = max(shortest / 4.0, 0.001)

    def _rpdo_deadline(self, drive: DriveNode) -> float:
        """The drive's RPDO deadline, s: the shortest event timer of its enabled RPDOs (0: none)."""
        timers = [q.event_timer_ms for q in self._pdos(drive.node, p.RPDO_COMMUNICATION, p.RPDO_MAPPING)
                  if q.event_timer_ms]
        return min(timers) / 1000.0 if timers else 0.0

    def _count_commands(self) -> None:
        """Lockstep: a drive in operation enabled that got no RPDO in a served cycle counts it;
        as many quiet cycles as its deadline holds periods are a fault (torque off, EMCY 0x8250)."""
        for drive in self.drives:
            deadline = self._rpdo_deadline(drive)
            if drive.commanded or drive.state is not p.State.OPERATION_ENABLED:
                drive.quiet_cycles = 0
            else:
                drive.quiet_cycles += 1
                if deadline and drive.quiet_cycles * self.period >= deadline - 1e-9:
                    self.events.append((self.cycle, f"{drive.name}: no RPDO for {drive.quiet_cycles} cycles"))
                    self._fault(drive, "stale_command")
            drive.commanded = False

    # -- the drive side of the profile -----------------------------------------------------------
    def _on_write(self, drive: DriveNode, index: int, data: bytes) -> None:
        """Writes to the object dictionary (SDO, or an RPDO decoded here): the state machine on
        the controlword (a word repeated in the state it left changes nothing: each transition,
        with the quick stop completing at once, lands where the same word leaves it), the mode
        display following the mode."""
        if index == p.CONTROLWORD:
            word = struct.unpack("<H", data)[0]
            if word == drive.controlword and drive.state is drive.settled:
                return
            before = drive.state
            drive.state = p.next_state(drive.state, word)
            if drive.state is p.State.QUICK_STOP_ACTIVE:  # the emulated quick stop is immediate
                drive.torque_units = drive.latched_units = 0
                drive.state = p.after_quick_stop(drive.state)
            if drive.state is p.State.OPERATION_ENABLED and before is not p.State.OPERATION_ENABLED:
                drive.quiet_cycles, drive.last_command = 0, None
            drive.controlword, drive.settled = word, drive.state
            self._publish_status(drive)
        elif index == p.MODES_OF_OPERATION:
            drive.mode = struct.unpack("<b", data)[0]
            drive.node.data_store.setdefault(p.MODES_OF_OPERATION_DISPLAY, {})[0] = bytes(data)
        elif index == p.TARGET_TORQUE:
            drive.torque_units = struct.unpack("<h", data)[0]

    @staticmethod
    def _publish_status(drive: DriveNode) -> None:
        drive.node.data_store.setdefault(p.STATUSWORD, {})[0] = struct.pack("<H", p.statusword(drive.state))

    def _fault(self, drive: DriveNode, code: str) -> None:
        """A drive fault: torque off, state fault, an EMCY with the error code (and 0x603F)."""
        if drive.state is p.State.FAULT:
            return
        error = p.EMCY_CODES[code]
        drive.state = p.State.FAULT
        drive.torque_units = drive.latched_units = 0
        drive.fault_code = error
        drive.node.data_store.setdefault(p.ERROR_CODE, {})[0] = struct.pack("<H", error)
        self._publish_status(drive)
        self.events.append((self.cycle, f"{drive.name}: fault 0x{error:04X} ({code})"))
        if not self.faults.silent(self.cycle) and drive.name not in self._absent:
            drive.node.emcy.send(error, 0x01)

    # -- PDOs as configured in each node's object dictionary ------------------------------------
    def _pdos(self, node: canopen.LocalNode, communication: int, mapping: int) -> list[_Pdo]:
        """The node's enabled PDOs of one direction as its object dictionary maps them, read
        again only after the master wrote a PDO parameter (not every cycle)."""
        key = (id(node), communication)
        if key not in self._pdo_cache:
            self._pdo_cache[key] = self._read_pdos(node, communication, mapping)
        return self._pdo_cache[key]

    def _on_pdo_write(self, node: canopen.LocalNode, index: int) -> None:
        if p.RPDO_COMMUNICATION <= index < p.TPDO_MAPPING + 0x200:
            for communication in (p.RPDO_COMMUNICATION, p.TPDO_COMMUNICATION):
                self._pdo_cache.pop((id(node), communication), None)
            self._pdo_generation += 1

    @staticmethod
    def _read_pdos(node: canopen.LocalNode, communication: int, mapping: int) -> list[_Pdo]:
        pdos = []
        for n in range(4):
            cob_id = struct.unpack("<I", node.get_data(communication + n, 1))[0]
            if cob_id & 0x80000000:
                continue
            count = node.get_data(mapping + n, 0)[0]
            entries = []
            for k in range(1, count + 1):
                word = struct.unpack("<I", node.get_data(mapping + n, k))[0]
                entries.append((word >> 16, (word >> 8) & 0xFF, word & 0xFF))
            timer = struct.unpack("<H", node.get_data(communication + n, 5))[0]
            rails = tuple(struct.pack("<i" if bits == 32 else "<h", (1 << (bits - 1)) - 1) if i in _MEASURED else None
                          for i, s, bits in entries)
            ends = list(itertools.accumulate(bits // 8 for _, _, bits in entries))
            slices = tuple((i, s, end - bits // 8, end) for (i, s, bits), end in zip(entries, ends))
            pdos.append(_Pdo(cob_id & 0x7FF, tuple(entries), ends[-1] if ends else 0, timer, rails, slices))
        return pdos

    def _subscribe_rpdos(self, side: _BusSide) -> None:
        """RPDOs as each drive on ``side`` maps them now (re-read when the mapping changed)."""
        if side.subscribed == self._pdo_generation:
            return
        side.subscribed = self._pdo_generation
        for drive in (d for d in self.drives if d.spec.bus == side.name):
            for pdo in self._pdos(drive.node, p.RPDO_COMMUNICATION, p.RPDO_MAPPING):
                key = (side.name, pdo.cob_id)
                if self._rpdo_subscriptions.get(key) != pdo.entries:
                    if key in self._rpdo_subscriptions:
                        side.network.unsubscribe(pdo.cob_id)
                    side.network.subscribe(pdo.cob_id, self._rpdo_callback(drive, pdo))
                    self._rpdo_subscriptions[key] = pdo.entries

    def _rpdo_callback(self, drive: DriveNode, pdo: _Pdo) -> Callable[[int, bytearray, float], None]:
        """canopen's callback for the RPDO ``pdo`` of ``drive``."""
        return lambda can_id, data, timestamp: self._on_rpdo(drive, pdo, data)

    def _on_rpdo(self, drive: DriveNode, pdo: _Pdo, data: bytes | bytearray) -> None:
        """An RPDO's objects written as its mapping places them (into the node's store, through
        the drive's own write handling; not through the library's per-write lookups)."""
        if drive.node.nmt.state != "OPERATIONAL" or len(data) != pdo.size:
            return
        store = drive.node.data_store
        with self._lock:
            now = time.monotonic()
            self._at_wall(now)  # real time: the torque held so far acts up to now
            drive.commanded, drive.last_command = True, now
            for index, subindex, first, end in pdo.slices:
                chunk = bytes(data[first:end])
                self._on_write(drive, index, chunk)
                store.setdefault(index, {})[subindex] = chunk

    # -- the clock -----------------------------------------------------------------------------------
    def _sync_callback(self, side: _BusSide) -> Callable[[int, bytearray, float], None]:
        """canopen's callback for the SYNCs on ``side``."""
        return lambda can_id, data, timestamp: self._on_sync(side)

    def _on_sync(self, side: _BusSide) -> None:
        with self._lock:
            now = time.monotonic()
            side.syncs += 1
            self._subscribe_rpdos(side)
            if self.clock.paced:
                self.clock.begin(now, self.twin.time)
                behind = self.clock.keep_up(now, self.twin.time, self.period)
                if behind:
                    self.events.append((self.cycle, slip_note(behind)))
                self._at_wall(now)
                if side.syncs > self.cycle:  # the cycle's first SYNC: sample now, send on this bus
                    self._sample()
                    self._begin_cycle()
                self._latch(self._drives_on[side.name])
                if side.syncs == self.cycle:
                    self._transmit(side)
            elif all(s.syncs > self.cycle for s in self.sides.values()):
                if self.cycle > 0:  # the first SYNC samples the initial state
                    self._count_commands()
                    self._plant_failed_with(self.twin.step(self.period, self._torques()))
                    self._sample()
                self._latch(self.drives)  # every RPDO of the cycle before has arrived on its bus
                self._begin_cycle()
                for s in self.sides.values():
                    self._transmit(s)

    def _begin_cycle(self) -> None:
        """The cycle's faults that start now; then the cycle is served."""
        for fault in self.faults.starting("drive_fault", self.cycle):
            assert fault.target is not None  # a drive fault names its drive (Fault checks it)
            self._fault(self.drives[int(fault.target[-1]) - 1], fault.code)
        self.cycle += 1
        if self.faults.silent(self.cycle - 1):
            for s in self.sides.values():
                for spec in s.nodes:
                    self.node_of(spec).nmt.stop_heartbeat()

    def _at_wall(self, now: float) -> None:
        """Real time: the plant integrated up to wall time ``now`` with the torques held."""
        if self.clock.paced:
            t = self.clock.plant_time(now, self.twin.time)
            self._plant_failed_with(self.twin.advance_to(t, self._torques))

    def _latch(self, drives) -> None:
        """A SYNC: ``drives`` latch the target torque received since the last one."""
        for drive in drives:
            drive.latched_units = drive.torque_units

    def _torques(self) -> np.ndarray:
        """The torques the drives apply now: the latched (or, arriving, the last received)
        target torques of the drives in operation enabled."""
        tau = np.array([(d.latched_units if self._latching else d.torque_units) * d.spec.newton_metres_per_unit
                        if d.applying else 0.0 for d in self.drives])
        for target in self.faults.targets("invert", self.cycle) if self.faults else ():
            tau[int(target[-1]) - 1] *= -1.0  # a motor wired or parametrized with the wrong sign
        return tau

    def _plant_failed_with(self, error: str | None) -> None:
        if error is not None:
            self.events.append((self.cycle, f"plant: {error}"))
            for drive in self.drives:
                self._fault(drive, "encoder")

    def _sample(self) -> None:
        """The plant's sensors as the nodes hold them: each drive's position, velocity and torque
        actual, the amplifier's eight inputs, each rounded to its scaling's counts."""
        sample = self.twin.measure()
        positions = _saturated(sample.theta[self._joints] / self._radians_per_count, 32)
        velocities = _saturated(sample.omega[self._joints] / self._velocity_units, 32)
        for drive, position, velocity in zip(self.drives, positions, velocities):
            store = drive.node.data_store
            store.setdefault(p.POSITION_ACTUAL, {})[0] = _INT32.pack(position)
            store.setdefault(p.VELOCITY_ACTUAL, {})[0] = _INT32.pack(velocity)
            applied = drive.latched_units if self._latching else drive.torque_units
            store.setdefault(p.TORQUE_ACTUAL, {})[0] = _INT16.pack(applied if drive.applying else 0)
        amplifier = self.description.amplifier
        inputs = self.node_of(amplifier).data_store.setdefault(p.ANALOG_INPUT_16, {})
        for k, count in enumerate(_saturated(sample.strain[:8] / amplifier.strain_per_count, 16)):
            inputs[k + 1] = _INT16.pack(count)

    def _transmit(self, side: _BusSide) -> None:
        """Every synchronous TPDO of the operational nodes on ``side``, from their mapping, as
        the cycle's faults let them go."""
        cycle = self.cycle - 1
        faults = self.faults
        if faults.silent(cycle):
            return
        bus = side.network.bus  # the network's from the start
        if faults.bus_off(cycle) and bus is not None:
            bus.send(bus_off_frame())
        for late in [late for late in self._late if late[0] <= cycle and late[1] == side.name]:
            self._late.remove(late)
            self._send_late(side, late[2], late[3])
        for spec in side.nodes:
            node = self.node_of(spec)
            name = self._name_of(spec)
            if node.nmt.state != "OPERATIONAL" or (faults and faults.on("drop", name, cycle)):
                continue
            for pdo in self._pdos(node, p.TPDO_COMMUNICATION, p.TPDO_MAPPING):
                data = b"".join([_stored(node, i, s)[:end - first] for i, s, first, end in pdo.slices])
                if faults:
                    faulted = self._faulted(name, pdo, data, cycle, side)
                    if faulted is None:
                        continue
                    data = faulted
                side.network.send_message(pdo.cob_id, data)

    def _faulted(self, name: str, pdo: _Pdo, data: bytes, cycle: int, side: _BusSide) -> bytes | None:
        """A TPDO's data as the active faults make it (None: held back for later)."""
        faults = self.faults
        if faults.on("freeze", name, cycle):
            data = faults.frozen(f"{name}:0x{pdo.cob_id:03X}", data)
        if faults.on("out_of_range", name, cycle):
            chunks, offset = [], 0
            for (_, _, bits), rail in zip(pdo.entries, pdo.rails):
                chunks.append(rail if rail is not None else data[offset:offset + bits // 8])
                offset += bits // 8
            data = b"".join(chunks)
        delay = faults.delay(name, cycle)
        if delay > 0 and self.clock.paced:
            timer = threading.Timer(delay, self._send_late, (side, pdo.cob_id, data))
            timer.daemon = True
            timer.start()
            return None
        if delay > 0:  # lockstep: the cycles the delay spans, sent then before that cycle's own
            self._late.append((cycle + max(1, math.ceil(delay / self.period - 1e-9)), side.name, pdo.cob_id, data))
            return None
        return data

    def _send_late(self, side: _BusSide, cob_id: int, data: bytes) -> None:
        try:
            side.network.send_message(cob_id, data)
        except can.CanError as error:
            self.events.append((self.cycle, f"late TPDO 0x{cob_id:03X}: {error}"))

    @staticmethod
    def _name_of(spec: Drive | Amplifier) -> str:
        return "amplifier" if isinstance(spec, Amplifier) else f"joint{spec.joint}"


def _stored(node: canopen.LocalNode, index: int, subindex: int) -> bytes:
    """The object's value as the node holds it, without the library's per-read callbacks."""
    entry = node.data_store.get(index)
    if entry is not None and subindex in entry:
        return entry[subindex]
    return node.get_data(index, subindex)


def _saturated(values: np.ndarray, bits: int) -> list[int]:
    """``values`` rounded (half to even) to signed integers of ``bits``, held at the type's
    limits as a converter at its rail is (a NaN reads as the top)."""
    top = (1 << (bits - 1)) - 1
    rounded = np.rint(np.where(np.isnan(values), top, values))
    return np.clip(rounded, -top - 1, top).astype(np.int64).tolist()
