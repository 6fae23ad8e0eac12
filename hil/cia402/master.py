"""The master's side of the CiA 402 link: brings the drives and the amplifier up from whatever
PDO mapping they come with, then runs one exchange per control cycle.

Configuration goes through the canopen library (NMT, SDO, its PDO maps' save): pre-operational,
device types and rated torques checked, modes of operation 10 (cyclic synchronous torque)
checked in 0x6061, every PDO the loop uses mapped and synchronous (RPDO 1: controlword and
target torque; TPDO 1: position and velocity actual, TPDO 2: statusword and torque actual;
the amplifier's TPDO 1 and 2: inputs 1-4 and 5-8), all other PDOs off, heartbeats set, then
operational. The cycle itself uses raw frames and ``struct`` (decoding a PDO through the
library's map costs 4.4 us, against 1.7 us for the master's whole handling of one here:
benchmarks/bench_cia402.py): one SYNC per bus, the cycle's TPDOs collected by COB-ID until the
deadline (frames of an earlier cycle are drained first), the controller's step, the RPDOs.
"""

from __future__ import annotations

import logging
import math
import struct
import threading
import time
from dataclasses import dataclass

import can
import canopen
import numpy as np

from ...plant.testbed import CONTROL_PERIOD

from . import profile as p
from .description import BusDescription, Drive
from .network import Network

log = logging.getLogger(__name__)


class LinkError(RuntimeError):
    """A node does not answer or does not fit the description: ``node`` (its id) and why."""

    def __init__(self, node: int | None, detail: str):
        self.node = node
        super().__init__(f"node {node}: {detail}" if node is not None else detail)


@dataclass(frozen=True)
class Sample:
    """One cycle's measurements, in SI units, and each drive's state."""

    theta: np.ndarray
    omega: np.ndarray
    strain: np.ndarray
    torque: np.ndarray  # applied, N m
    states: tuple[p.State | None, ...]
    position_counts: np.ndarray  # 0x6064 of each drive, as sent
    rails: tuple[str, ...] = ()  # the inputs at their type's limit ("joint 2 position", "gauge 3")


_POSITION = struct.Struct("<ii")  # TPDO 1 of a drive
_STATUS = struct.Struct("<Hh")  # TPDO 2 of a drive
_INPUTS = struct.Struct("<hhhh")  # TPDO 1 and 2 of the amplifier
_COMMAND = struct.Struct("<Hh")  # RPDO 1 of a drive
# an input at its type's limits is clipped (a converter's rail, symmetric or not)
_RAIL32, _RAIL16 = (2**31 - 1, 1 - 2**31, -(2**31)), (2**15 - 1, 1 - 2**15, -(2**15))


class _ErrorFrames(can.Listener):
    """Error frames on one bus (canopen's listener drops them), for the adapter's bus checks."""

    def __init__(self, bus: str, frames: list):
        self.bus, self.frames = bus, frames

    def on_message_received(self, msg: can.Message) -> None:
        if msg.is_error_frame:
            self.frames.append((self.bus, msg.arbitration_id))


class Cia402Master:
    """The link over ``buses`` (bus name -> python-can bus) to the nodes of ``description``."""

    def __init__(self, buses: dict[str, can.BusABC], description: BusDescription | None = None,
                 master_id: int = 127, sdo_timeout: float = 2.0):
        self.description = description or BusDescription.load()
        missing = set(self.description.buses) - set(buses)
        if missing:
            raise ValueError(f"no CAN bus given for {sorted(missing)}: the description's buses are "
                             f"{sorted(self.description.buses)}")
        self.master_id = master_id
        self.networks: dict[str, canopen.Network] = {}
        self.nodes: dict[int, canopen.RemoteNode] = {}
        self.emergencies: list[tuple[int, bytes]] = []  # (node id, EMCY data) as they came
        self.error_frames: list[tuple[str, int]] = []  # (bus, error class bits) as they came
        self.missing: set[tuple[str, int]] = set()  # the last cycle's (bus, COB-ID) not in, or in twice
        self._cycle_lock = threading.Lock()
        self._cycle_frames: dict[tuple[str, int], bytes] = {}
        self._mixed: set[tuple[str, int]] = set()
        self._complete = threading.Event()
        self._heartbeat_task = None
        for name in self.description.buses:
            network = Network(buses[name])
            for spec in self.description.nodes_on(name):
                node = canopen.RemoteNode(spec.node_id, str(spec.eds))
                node.sdo.RESPONSE_TIMEOUT = sdo_timeout
                network.add_node(node)
                self.nodes[spec.node_id] = node
            self.networks[name] = network
        amplifier = self.description.amplifier
        # COB-ID -> (what, position): drives by joint, the amplifier's halves
        self._expected: dict[tuple[str, int], tuple[str, int]] = {}
        for j, drive in enumerate(self.description.drives):
            self._expected[(drive.bus, p.TPDO_BASES[0] + drive.node_id)] = ("position", j)
            self._expected[(drive.bus, p.TPDO_BASES[1] + drive.node_id)] = ("status", j)
        for half in range(2):
            self._expected[(amplifier.bus, p.TPDO_BASES[half] + amplifier.node_id)] = ("strain", half)

    # -- configuration -----------------------------------------------------------------------------
    def connect(self) -> None:
        for name, network in self.networks.items():
            network.connect()
            for spec in self.description.nodes_on(name):
                network.subscribe(p.EMCY_BASE + spec.node_id,
                                  lambda can_id, data, timestamp: self.emergencies.append((can_id & 0x7F, bytes(data))))
            for bus, cob_id in self._expected:
                if bus == name:
                    network.subscribe(cob_id, lambda can_id, data, timestamp, b=name: self._on_tpdo(b, can_id, data))
            network.notifier.add_listener(_ErrorFrames(name, self.error_frames))

    def _on_tpdo(self, bus: str, cob_id: int, data: bytes) -> None:
        """A TPDO of the cycle (canopen's notifier thread): the loop wakes once, when the set is complete."""
        key = (bus, cob_id)
        with self._cycle_lock:
            if key in self._cycle_frames:
                self._mixed.add(key)  # a second one in a cycle: a late frame of an earlier cycle came in too
            self._cycle_frames[key] = bytes(data)
            if len(self._cycle_frames) == len(self._expected):
                self._complete.set()

    def start_heartbeat(self) -> None:
        """The master's heartbeat (operational) on every bus, sent by python-can's periodic task
        (SocketCAN's broadcast manager where there is one), which the drives consume."""
        period = self.description.heartbeat.master_ms / 1000.0
        self._heartbeat_task = [network.send_periodic(p.HEARTBEAT_BASE + self.master_id, [0x05], period)
                                for network in self.networks.values()]

    def stop_heartbeat(self) -> None:
        for task in self._heartbeat_task or ():
            task.stop()
        self._heartbeat_task = None

    def heartbeat_ages(self) -> dict[int, float | None]:
        """Seconds since each node's last heartbeat (None: none yet), by node id."""
        now = time.time()
        return {i: (now - node.nmt.timestamp) if node.nmt.timestamp is not None else None
                for i, node in self.nodes.items()}

    def disconnect(self) -> None:
        self.stop_heartbeat()
        for network in self.networks.values():
            if network.notifier is not None:
                network.notifier.stop(1.0)
                network.notifier = None

    def wait_ready(self, timeout: float) -> None:
        """Until every node answers an SDO read of its device type (a node just started may take
        its time: the emulator compiles its plant first); LinkError naming the silent ones."""
        deadline = time.monotonic() + timeout
        report = time.monotonic() + 5.0
        waiting = sorted(self.nodes)
        sdo_log = logging.getLogger("canopen.sdo.client")  # each unanswered poll is logged as an error there
        level = sdo_log.level
        sdo_log.setLevel(logging.CRITICAL)
        try:
            self._poll_ready(waiting, deadline, report, timeout)
        finally:
            sdo_log.setLevel(level)

    def _poll_ready(self, waiting: list[int], deadline: float, report: float, timeout: float) -> None:
        while waiting:
            for node_id in list(waiting):
                node = self.nodes[node_id]
                saved, node.sdo.RESPONSE_TIMEOUT = node.sdo.RESPONSE_TIMEOUT, 0.2
                try:
                    _ = node.sdo[p.DEVICE_TYPE].raw
                    waiting.remove(node_id)
                except (canopen.SdoCommunicationError, canopen.SdoAbortedError):
                    pass
                finally:
                    node.sdo.RESPONSE_TIMEOUT = saved
            now = time.monotonic()
            if waiting and now > deadline:
                raise LinkError(waiting[0], f"nodes {waiting} do not answer SDO within {timeout:g} s")
            if waiting and now > report:
                log.info("waiting for nodes %s to answer SDO (%.0f s of %.0f s)", waiting,
                         timeout - (deadline - now), timeout)
                report += 5.0

    def configure(self, period: float = CONTROL_PERIOD, rpdo_timeout_cycles: int = 3) -> None:
        """Every node pre-operational and configured by SDO, then operational. Each drive's
        RPDO deadline (event timer, 0x1400 sub 5) is ``rpdo_timeout_cycles`` control periods
        of ``period`` s, in whole milliseconds."""
        if not (isinstance(rpdo_timeout_cycles, int) and rpdo_timeout_cycles >= 1):
            raise ValueError(f"rpdo_timeout_cycles = {rpdo_timeout_cycles!r}: a whole number of cycles >= 1")
        deadline_ms = math.ceil(rpdo_timeout_cycles * period * 1000 - 1e-9)
        if not 1 <= deadline_ms <= 65535:
            raise ValueError(f"RPDO deadline {rpdo_timeout_cycles} x {period!r} s = {deadline_ms} ms: the event "
                             "timer holds 1 to 65535 ms")
        for network in self.networks.values():
            network.nmt.state = "PRE-OPERATIONAL"  # broadcast
        beat = self.description.heartbeat
        for drive in self.description.drives:
            node = self.nodes[drive.node_id]
            self._check_device(drive.node_id, p.DEVICE_TYPE_DRIVE)
            rated = self._sdo(drive.node_id, lambda n: n.sdo[p.RATED_TORQUE].raw)
            if rated != drive.rated_torque_mNm:
                raise LinkError(drive.node_id, f"rated torque (0x6076) reads {rated} mN m, the bus description "
                                               f"says {drive.rated_torque_mNm}")
            self._sdo(drive.node_id, lambda n: setattr(n.sdo[p.MODES_OF_OPERATION], "raw", p.CYCLIC_SYNCHRONOUS_TORQUE))
            mode = self._sdo(drive.node_id, lambda n: n.sdo[p.MODES_OF_OPERATION_DISPLAY].raw)
            if mode != p.CYCLIC_SYNCHRONOUS_TORQUE:
                raise LinkError(drive.node_id, f"modes of operation display (0x6061) reads {mode}, not 10 "
                                               "(cyclic synchronous torque)")
            self._map(node, node.rpdo, p.DRIVE_RPDOS, p.RPDO_BASES, event_timer=deadline_ms)
            self._map(node, node.tpdo, p.DRIVE_TPDOS, p.TPDO_BASES)
            self._heartbeats(drive.node_id, beat)
        amplifier = self.description.amplifier
        self._check_device(amplifier.node_id, p.DEVICE_TYPE_IO)
        node = self.nodes[amplifier.node_id]
        self._map(node, node.rpdo, (), p.RPDO_BASES)
        self._map(node, node.tpdo, p.AMPLIFIER_TPDOS, p.TPDO_BASES)
        self._heartbeats(amplifier.node_id, beat, consumer=False)
        for network in self.networks.values():
            network.nmt.state = "OPERATIONAL"
        self._await_nmt("OPERATIONAL", timeout=max(1.0, 20 * beat.drive_ms / 1000))

    def enable(self) -> None:
        """Every drive to operation enabled by SDO (shutdown, switch on, enable operation, each
        confirmed in the statusword), before the first SYNC: the loop's first cycle finds the
        drives ready and the plant where it started."""
        for drive in self.description.drives:
            for command, expected in zip(p.ENABLE_SEQUENCE, (p.State.READY_TO_SWITCH_ON, p.State.SWITCHED_ON,
                                                             p.State.OPERATION_ENABLED)):
                self._sdo(drive.node_id, lambda n, c=command: setattr(n.sdo[p.CONTROLWORD], "raw", int(c)))
                word = self._sdo(drive.node_id, lambda n: n.sdo[p.STATUSWORD].raw)
                if p.state_of(word) is not expected:
                    state = p.state_of(word)
                    raise LinkError(drive.node_id, f"after {command.name.lower()} the statusword 0x{word:04X} reports "
                                                   f"{state.value if state else 'no CiA 402 state'}, not {expected.value}")

    def _await_nmt(self, state: str, timeout: float) -> None:
        """Until every node's heartbeat reports NMT ``state``; LinkError naming the nodes that do not."""
        deadline = time.monotonic() + timeout
        while True:
            behind = sorted(i for i, node in self.nodes.items() if node.nmt.state != state)
            if not behind:
                return
            if time.monotonic() > deadline:
                raise LinkError(behind[0], f"nodes {behind} do not report {state} in their heartbeat within "
                                           f"{timeout:g} s")
            time.sleep(0.005)

    def _sdo(self, node_id: int, access):
        try:
            return access(self.nodes[node_id])
        except (canopen.SdoCommunicationError, canopen.SdoAbortedError) as error:
            raise LinkError(node_id, f"SDO: {error}") from error

    def _check_device(self, node_id: int, expected: int) -> None:
        device = self._sdo(node_id, lambda n: n.sdo[p.DEVICE_TYPE].raw)
        if device & 0xFFFF != expected & 0xFFFF:
            raise LinkError(node_id, f"device type (0x1000) 0x{device:08X}: not a CiA {expected & 0xFFFF} device")

    def _map(self, node: canopen.RemoteNode, maps, layout, bases, event_timer: int = 0) -> None:
        """The node's four PDOs of one direction as ``layout`` says, the others disabled; the
        used ones with ``event_timer`` ms (a TPDO's period, an RPDO's deadline; 0: none)."""
        wanted = dict(layout)

        def save():
            maps.read()
            for n in range(1, 5):
                pdo = maps[n]
                pdo.clear()
                pdo.cob_id = bases[n - 1] + node.id
                pdo.enabled = n in wanted
                if n in wanted:
                    for index, subindex, bits in wanted[n]:
                        pdo.add_variable(index, subindex, bits)
                    pdo.trans_type = p.SYNCHRONOUS
                    pdo.event_timer = event_timer
                pdo.save()

        self._sdo(node.id, lambda _: save())

    def _heartbeats(self, node_id: int, beat, consumer: bool = True) -> None:
        def write(n):
            n.sdo[p.PRODUCER_HEARTBEAT_TIME].raw = beat.drive_ms
            if consumer:
                n.sdo[p.CONSUMER_HEARTBEAT_TIME][1].raw = self.master_id << 16 | beat.timeout_ms

        self._sdo(node_id, write)

    # -- the cycle -----------------------------------------------------------------------------------
    def sample(self, timeout: float) -> Sample | None:
        """A SYNC on every bus and the cycle's TPDOs (None if they are not all in by ``timeout``
        seconds, or one came twice: a late frame of an earlier cycle mixed in; ``missing`` names
        them). Frames of an earlier cycle that came before this SYNC are dropped."""
        self._open_cycle()
        return self._close_cycle(timeout)

    def _open_cycle(self) -> None:
        """Frames that came so far are dropped; the SYNCs go out."""
        with self._cycle_lock:
            self._cycle_frames = {}
            self._mixed = set()
            self._complete.clear()
        for network in self.networks.values():
            network.send_message(p.SYNC_COB_ID, b"")

    def _close_cycle(self, timeout: float) -> Sample | None:
        """The cycle's frames once complete (None after ``timeout`` s, or if mixed)."""
        complete = self._complete.wait(timeout)
        with self._cycle_lock:
            frames, mixed = self._cycle_frames, self._mixed
            self._cycle_frames = {}
        self.missing = (set(self._expected) - set(frames)) | mixed
        if not complete or mixed:
            return None
        return self._decode(frames)

    def command(self, tau_units: list[int], controlwords: list[int]) -> None:
        """Each drive's controlword and target torque (per mille of its rated torque), acted on
        at the next SYNC."""
        for drive, word, units in zip(self.description.drives, controlwords, tau_units):
            self.networks[drive.bus].send_message(p.RPDO_BASES[0] + drive.node_id, _COMMAND.pack(int(word), int(units)))

    def _decode(self, frames: dict[tuple[str, int], bytes]) -> Sample:
        drives = self.description.drives
        positions, velocities, torques, words = [0] * 6, [0] * 6, [0] * 6, [0] * 6
        inputs = [(), ()]
        for key, data in frames.items():
            what, j = self._expected[key]
            if what == "position":
                positions[j], velocities[j] = _POSITION.unpack(data)
            elif what == "status":
                words[j], torques[j] = _STATUS.unpack(data)
            else:
                inputs[j] = _INPUTS.unpack(data)
        gauges = inputs[0] + inputs[1]
        rails = ()
        if any(c in _RAIL32 for c in positions + velocities) or any(g in _RAIL16 for g in gauges):
            rails = tuple(f"joint {j + 1} {what}" for what, row in (("position", positions), ("velocity", velocities))
                          for j, c in enumerate(row) if c in _RAIL32) + \
                tuple(f"gauge {k + 1}" for k, g in enumerate(gauges) if g in _RAIL16)
        theta = np.array([c * d.radians_per_count for c, d in zip(positions, drives)])
        omega = np.array([c * d.velocity_unit_rad_s for c, d in zip(velocities, drives)])
        strain = np.array(gauges, dtype=float) * self.description.amplifier.strain_per_count
        applied = np.array([t * d.newton_metres_per_unit for t, d in zip(torques, drives)])
        return Sample(theta, omega, strain, applied, tuple(p.state_of(w) for w in words),
                      np.array(positions, dtype=np.int64), rails)

    def shutdown(self, timeout: float) -> list[str]:
        """Every stop path's end: quick stop with zero torque (one cycle, so that the drives act
        on it), then disable voltage (switch on disabled; a drive in fault stays there, without
        torque, for the operator to reset) by SDO, then NMT pre-operational.
        Each step is tried on every node even when one fails; the problems are returned."""
        problems = []
        try:
            self.command([0] * 6, [p.Command.QUICK_STOP] * 6)
            self.sample(timeout)  # the SYNC the drives act on; the states are confirmed by SDO below
        except can.CanError as error:
            problems.append(f"quick stop: {error}")
        for drive in self.description.drives:
            try:
                self._sdo(drive.node_id, lambda n: setattr(n.sdo[p.CONTROLWORD], "raw", int(p.Command.DISABLE_VOLTAGE)))
                state = p.state_of(self._sdo(drive.node_id, lambda n: n.sdo[p.STATUSWORD].raw))
                if state not in (p.State.SWITCH_ON_DISABLED, p.State.FAULT):  # a fault stays for the operator
                    problems.append(f"node {drive.node_id}: {state.value if state else 'no state'} after disable voltage")
            except LinkError as error:
                problems.append(str(error))
        for network in self.networks.values():
            try:
                network.nmt.state = "PRE-OPERATIONAL"
            except can.CanError as error:
                problems.append(f"NMT pre-operational: {error}")
        return problems

    def drive_of(self, joint: int) -> Drive:
        return self.description.drives[joint - 1]
