"""The testbed's six drives and its strain amplifier as CANopen nodes, for tests and for
``coflex emulate --protocol cia402``: canopen's LocalNode (object dictionary from the EDS,
SDO server, NMT slave, heartbeat producer) with what the library leaves to the device, done
here: the CiA 402 state machine, TPDOs sent on SYNC from the mapping the master configured,
RPDOs decoded from it, torque applied only in operation enabled and cyclic synchronous torque
mode, the heartbeat consumer (a producer silent for longer than 0x1016 allows: torque off,
fault, EMCY 0x8130, in wall-clock time), and fault injection (drop, drive_fault, silent).

Clock: lockstep. The plant advances one control period when every bus has seen the next SYNC
(on one bus, frames keep their order, so each bus's RPDOs of the cycle before have arrived by
then), with the torques held since; the TPDOs of the new sample then go out on every bus.
"""

from __future__ import annotations

import struct
import threading
import time
from dataclasses import dataclass, field

import can
import canopen
import numpy as np

from plant import Plant, SensorModel, Sensors, default_parameters

from ..emulator import Fault
from . import profile as p
from .description import Amplifier, BusDescription, Drive
from .network import Network

FAULT_KINDS = ("drop", "drive_fault", "silent")  # of hil.emulator.Fault
TARGETS = tuple(f"joint{n}" for n in range(1, 7)) + ("amplifier",)  # what drop and drive_fault name

_FORMATS = {(8, True): "b", (16, True): "h", (32, True): "i", (8, False): "B", (16, False): "H", (32, False): "I"}
_SIGNED = {canopen.objectdictionary.INTEGER8, canopen.objectdictionary.INTEGER16, canopen.objectdictionary.INTEGER32}


@dataclass
class _Pdo:
    cob_id: int
    entries: tuple[tuple[int, int, int], ...]  # (index, subindex, bits)
    layout: struct.Struct


@dataclass
class DriveNode:
    """One emulated CiA 402 drive: its LocalNode, state and the torque it applies."""

    spec: Drive
    node: canopen.LocalNode
    state: p.State = p.State.SWITCH_ON_DISABLED
    torque_units: int = 0  # target torque received, per mille of rated
    fault_code: int = 0

    @property
    def applying(self) -> bool:
        return self.state is p.State.OPERATION_ENABLED and self.mode == p.CYCLIC_SYNCHRONOUS_TORQUE

    @property
    def mode(self) -> int:
        return struct.unpack("<b", self.node.get_data(p.MODES_OF_OPERATION, 0))[0]


@dataclass
class _BusSide:
    name: str
    network: canopen.Network
    syncs: int = 0
    nodes: list = field(default_factory=list)


class Cia402Emulator:
    """The drives and the amplifier of ``description`` on ``buses`` (bus name -> python-can
    bus), around one plant (default: the testbed's) seen through ``sensor_model`` (default:
    exact) and rounded by the description's scalings."""

    def __init__(self, buses: dict[str, can.BusABC], description: BusDescription | None = None,
                 plant: Plant | None = None, sensor_model: SensorModel | None = None, period: float = 0.002,
                 faults: tuple[Fault, ...] = (), heartbeat_floor: float = 1.0):
        self.description = description or BusDescription.load()
        self.faults = tuple(faults)
        # lockstep: the machine's scheduling, not the bus, decides when a Python thread sends,
        # so a heartbeat counts as lost after at least this long (a real drive's time is 0x1016's)
        self.heartbeat_floor = float(heartbeat_floor)
        for fault in self.faults:
            if fault.kind not in FAULT_KINDS:
                raise ValueError(f"fault {fault.kind!r}: the CiA 402 emulator injects {FAULT_KINDS}")
            if fault.kind != "silent" and fault.target not in TARGETS:
                raise ValueError(f"fault target {fault.target!r}: one of {TARGETS}")
            if fault.kind == "drive_fault" and fault.code not in p.EMCY_CODES:
                raise ValueError(f"fault code {fault.code!r}: one of {sorted(p.EMCY_CODES)}")
        missing = set(self.description.buses) - set(buses)
        if missing:
            raise ValueError(f"no CAN bus given for {sorted(missing)}: the description's buses are "
                             f"{sorted(self.description.buses)}")
        self.plant = plant if plant is not None else Plant(default_parameters(modes_per_beam=2))
        self.sensors = Sensors(sensor_model or SensorModel.exact())
        self.period = float(period)
        # load the compiled kernels now, not in the first cycle: one step, then back exactly
        state = self.plant.get_state()
        self.plant.step(self.period, np.zeros(6))
        self.plant.set_state(state)
        self.cycle = 0
        self._lock = threading.RLock()
        self._heartbeats: dict[int, float] = {}  # producer id -> when last heard (monotonic)
        self._watching: threading.Event | None = None
        self._signals = np.empty(28)
        self._pdo_cache: dict[tuple[int, int], list[_Pdo]] = {}
        self.drives: list[DriveNode] = []
        self.sides: dict[str, _BusSide] = {}
        for name in self.description.buses:
            network = Network(buses[name])
            side = _BusSide(name, network)
            for spec in self.description.nodes_on(name):
                node = canopen.LocalNode(spec.node_id, str(spec.eds))
                node.add_write_callback(lambda index, subindex, od, data, n=node: self._on_pdo_write(n, index))
                network.add_node(node)
                side.nodes.append(spec)
                if isinstance(spec, Drive):
                    drive = DriveNode(spec, node)
                    node.add_write_callback(lambda index, subindex, od, data, d=drive: self._on_write(d, index, data))
                    self.drives.append(drive)
                    self._publish_status(drive)
            network.subscribe(p.SYNC_COB_ID, lambda can_id, data, timestamp, s=side: self._on_sync(s))
            for producer in range(1, 128):  # whichever node the drives are told to consume
                if producer not in {n.node_id for n in side.nodes}:
                    network.subscribe(p.HEARTBEAT_BASE + producer,
                                      lambda can_id, data, timestamp: self._on_master_heartbeat(can_id))
            self.sides[name] = side
        self.drives.sort(key=lambda d: d.spec.joint)
        self._rpdo_subscriptions: dict[int, tuple] = {}
        self._sample()

    # -- lifetime -----------------------------------------------------------------------------
    def start(self) -> None:
        """Listen on every bus (canopen's notifier thread per bus), and watch the master's heartbeat."""
        for side in self.sides.values():
            side.network.connect()
        self._watching = threading.Event()
        self._watchdog = threading.Thread(target=self._watch_heartbeat, daemon=True, name="cia402-heartbeat-consumer")
        self._watchdog.start()

    def _on_master_heartbeat(self, can_id: int) -> None:
        self._heartbeats[can_id & 0x7F] = time.monotonic()

    def _watch_heartbeat(self) -> None:
        """Each drive's heartbeat consumer (0x1016 sub 1: producer id and time): once a
        producer it consumes has been heard, silence for longer than the time (at least
        ``heartbeat_floor``) while the drive is powered is a fault (torque off, fault state,
        EMCY 0x8130), in wall-clock time, whatever the SYNCs do. A drive the master has
        already disabled stays as it is when the master's process ends."""
        powered = (p.State.OPERATION_ENABLED, p.State.QUICK_STOP_ACTIVE)
        while not self._watching.wait(0.005):
            now = time.monotonic()
            with self._lock:
                for drive in self.drives:
                    word = struct.unpack("<I", drive.node.get_data(p.CONSUMER_HEARTBEAT_TIME, 1))[0]
                    producer, limit = (word >> 16) & 0x7F, (word & 0xFFFF) / 1000.0
                    heard = self._heartbeats.get(producer)
                    if limit and heard is not None and now - heard > max(limit, self.heartbeat_floor) \
                            and drive.state in powered:
                        self._fault(drive, "watchdog")

    def stop(self) -> None:
        if getattr(self, "_watching", None) is not None:
            self._watching.set()
            self._watchdog.join(timeout=2.0)
        for side in self.sides.values():
            for spec in side.nodes:
                side.network[spec.node_id].nmt.stop_heartbeat()
        for side in self.sides.values():
            if side.network.notifier is not None:
                side.network.notifier.stop(1.0)
                side.network.notifier = None

    # -- the drive side of the profile -----------------------------------------------------------
    def _on_write(self, drive: DriveNode, index: int, data: bytes) -> None:
        """Writes to the object dictionary (SDO, or an RPDO decoded here): the state machine on
        the controlword, the mode display following the mode."""
        if index == p.CONTROLWORD:
            drive.state = p.next_state(drive.state, struct.unpack("<H", data)[0])
            if drive.state is p.State.QUICK_STOP_ACTIVE:  # the emulated quick stop is immediate
                drive.torque_units = 0
                drive.state = p.after_quick_stop(drive.state)
            self._publish_status(drive)
        elif index == p.MODES_OF_OPERATION:
            drive.node.data_store.setdefault(p.MODES_OF_OPERATION_DISPLAY, {})[0] = bytes(data)
        elif index == p.TARGET_TORQUE:
            drive.torque_units = struct.unpack("<h", data)[0]

    @staticmethod
    def _publish_status(drive: DriveNode) -> None:
        drive.node.data_store.setdefault(p.STATUSWORD, {})[0] = struct.pack("<H", p.statusword(drive.state))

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
            fmt = "<" + "".join(_FORMATS[(bits, Cia402Emulator._signed(node, i, s))] for i, s, bits in entries)
            pdos.append(_Pdo(cob_id & 0x7FF, tuple(entries), struct.Struct(fmt)))
        return pdos

    @staticmethod
    def _signed(node: canopen.LocalNode, index: int, subindex: int) -> bool:
        od = node.object_dictionary[index]
        variable = od if isinstance(od, canopen.objectdictionary.ODVariable) else od[subindex]
        return variable.data_type in _SIGNED

    def _subscribe_rpdos(self, side: _BusSide) -> None:
        """RPDOs as each drive on ``side`` maps them now (re-read when the mapping changed)."""
        for drive in (d for d in self.drives if d.spec.bus == side.name):
            for pdo in self._pdos(drive.node, p.RPDO_COMMUNICATION, p.RPDO_MAPPING):
                key = (side.name, pdo.cob_id)
                if self._rpdo_subscriptions.get(key) != pdo.entries:
                    if key in self._rpdo_subscriptions:
                        side.network.unsubscribe(pdo.cob_id)
                    side.network.subscribe(pdo.cob_id, lambda can_id, data, timestamp, d=drive, q=pdo:
                                           self._on_rpdo(d, q, data))
                    self._rpdo_subscriptions[key] = pdo.entries

    def _on_rpdo(self, drive: DriveNode, pdo: _Pdo, data: bytes) -> None:
        if drive.node.nmt.state != "OPERATIONAL" or len(data) != pdo.layout.size:
            return
        for (index, subindex, bits), value in zip(pdo.entries, pdo.layout.unpack(data)):
            raw = _FORMATS[(bits, value < 0 or self._signed(drive.node, index, subindex))]
            drive.node.set_data(index, subindex, struct.pack("<" + raw, value))

    # -- the lockstep clock -----------------------------------------------------------------------
    def _on_sync(self, side: _BusSide) -> None:
        with self._lock:
            side.syncs += 1
            self._subscribe_rpdos(side)
            if all(s.syncs > self.cycle for s in self.sides.values()):
                if self.cycle > 0:  # the first SYNC samples the initial state
                    self._advance()
                for fault in self.faults:
                    if fault.kind == "drive_fault" and fault.start == self.cycle:
                        self._fault(self.drives[int(fault.target[-1]) - 1], fault.code)
                self.cycle += 1
                if any(f.kind == "silent" and f.active(self.cycle - 1) for f in self.faults):
                    for s in self.sides.values():
                        for spec in s.nodes:
                            s.network[spec.node_id].nmt.stop_heartbeat()
                    return
                for s in self.sides.values():
                    self._transmit(s)

    def _fault(self, drive: DriveNode, code: str) -> None:
        """A drive fault: torque off, state fault, an EMCY with the error code (and 0x603F)."""
        error = p.EMCY_CODES[code]
        drive.state = p.State.FAULT
        drive.torque_units = 0
        drive.fault_code = error
        drive.node.data_store.setdefault(p.ERROR_CODE, {})[0] = struct.pack("<H", error)
        self._publish_status(drive)
        drive.node.emcy.send(error, 0x01)

    def _advance(self) -> None:
        tau = np.array([d.torque_units * d.spec.newton_metres_per_unit if d.applying else 0.0 for d in self.drives])
        self.plant.step(self.period, tau)
        self._sample()

    def _sample(self) -> None:
        values = self.plant.signals(self._signals)
        sample = round(self.plant.time / self.period)
        theta, omega, strain = self.sensors.measure(sample, values[0:6], values[6:12], values[12:20])
        for drive in self.drives:
            j = drive.spec.joint - 1
            store = drive.node.data_store
            store.setdefault(p.POSITION_ACTUAL, {})[0] = struct.pack("<i", round(theta[j] / drive.spec.radians_per_count))
            store.setdefault(p.VELOCITY_ACTUAL, {})[0] = struct.pack("<i", round(omega[j] / drive.spec.velocity_unit_rad_s))
            applied = drive.torque_units if drive.applying else 0
            store.setdefault(p.TORQUE_ACTUAL, {})[0] = struct.pack("<h", applied)
        amplifier = self.description.amplifier
        counts = np.clip(np.round(strain / amplifier.strain_per_count), -32768, 32767).astype(int)
        node = self._amplifier_node()
        for k in range(8):
            node.data_store.setdefault(p.ANALOG_INPUT_16, {})[k + 1] = struct.pack("<h", int(counts[k]))

    def _amplifier_node(self) -> canopen.LocalNode:
        amplifier = self.description.amplifier
        return self.sides[amplifier.bus].network[amplifier.node_id]

    def _transmit(self, side: _BusSide) -> None:
        """Every synchronous TPDO of the operational nodes on ``side``, from their mapping."""
        cycle = self.cycle - 1
        dropped = {f.target for f in self.faults if f.kind == "drop" and f.active(cycle)}
        for spec in side.nodes:
            node = side.network[spec.node_id]
            name = "amplifier" if isinstance(spec, Amplifier) else f"joint{spec.joint}"
            if node.nmt.state != "OPERATIONAL" or name in dropped:
                continue
            for pdo in self._pdos(node, p.TPDO_COMMUNICATION, p.TPDO_MAPPING):
                values = [struct.unpack("<" + _FORMATS[(bits, self._signed(node, i, s))], node.get_data(i, s))[0]
                          for i, s, bits in pdo.entries]
                side.network.send_message(pdo.cob_id, pdo.layout.pack(*values))

    def node_of(self, spec: Drive | Amplifier) -> canopen.LocalNode:
        return self.sides[spec.bus].network[spec.node_id]
