"""The master's side of the CiA 402 link: brings the drives and the amplifier up from what
each node's EDS offers and whatever PDO mapping they come with, then runs one exchange per
control cycle.

Planning, from the EDS alone (:func:`hil.cia402.eds.read_offer`): the loop's objects
(:data:`profile.DRIVE_INPUTS`, ``DRIVE_OUTPUTS``, ``AMPLIFIER_INPUTS``) packed, first fit and
64 bits a PDO, into the PDOs the node has (1 to 512 per direction, a fixed mapping used as it
is); only the optional objects the EDS has are configured (RPDO event timer, heartbeat
consumer 0x1016, producer 0x1017, rated torque 0x6076, ...). An object the loop needs that no
PDO can carry is a :class:`ConfigurationError` naming the node, the object and why, raised
by :meth:`Cia402Master.configure` before anything is written.

Configuration goes through the canopen library's SDO client: pre-operational, device types
and rated torques checked, modes of operation 10 (cyclic synchronous torque) checked in
0x6061, every planned PDO mapped by CiA 301's procedure (invalid, mapping, valid) and
synchronous, all others off, the RPDO deadlines and heartbeats set, then operational. The
cycle itself uses raw frames and ``struct`` (decoding a PDO through the library's map costs
4.4 us, against 1.7 us for the master's whole handling of one here:
benchmarks/bench_cia402.py): one SYNC per bus, the cycle's TPDOs collected by COB-ID until the
deadline (frames of an earlier cycle are drained first), the controller's step, the RPDOs.

Watchdogs: each drive's RPDO deadline (event timer) catches a loop that stalls while its
heartbeat goes on; a drive without one is protected against a stalled loop by its heartbeat
consumer alone, so then the loop itself sends the master's heartbeat (:meth:`Cia402Master.beat`,
also while it waits for TPDOs) and a stalled loop stops it. A clean shutdown disarms both
(0x1016 entries and event timers to 0) before the heartbeat stops, and leaves every drive in
switch on disabled.
"""

from __future__ import annotations

import logging
import math
import queue
import struct
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import can
import canopen
import numpy as np
from canopen.network import PeriodicMessageTask
from canopen.objectdictionary import ODVariable
from canopen.objectdictionary import datatypes as dt

from ...plant.testbed import CONTROL_PERIOD
from ..errors import HilError
from . import profile as p
from .description import Amplifier, BusDescription, Drive
from .eds import CLASSIC_PDO_BITS, NodeOffer, PdoOffer, read_offer
from .network import Network

log = logging.getLogger(__name__)


class LinkError(HilError):
    """A node does not answer or does not fit the description: ``node`` (its id, the first one's
    when several are named) and why (``named``: the detail names the nodes itself)."""

    def __init__(self, node: int | None, detail: str, named: bool = False):
        self.node = node
        super().__init__(f"node {node}: {detail}" if node is not None and not named else detail)


class ConfigurationError(LinkError):
    """A node (its EDS, or its answers) does not offer what the loop needs; the message names
    every such node, the object and why."""


@dataclass(frozen=True)
class Sample:
    """One cycle's measurements, in SI units, and each drive's state."""

    theta: np.ndarray
    omega: np.ndarray
    strain: np.ndarray
    torque: np.ndarray  # applied, N m (NaN for a drive whose PDOs cannot carry its torque actual)
    states: tuple[p.State | None, ...]
    position_counts: np.ndarray  # 0x6064 of each drive, as sent
    rails: tuple[str, ...] = ()  # the inputs at their type's limit ("joint 2 position", "gauge 3")


# the loop's objects: their CiA 402 / 401 data type and struct format
_TYPES = {p.POSITION_ACTUAL: (dt.INTEGER32, "i"), p.VELOCITY_ACTUAL: (dt.INTEGER32, "i"),
          p.STATUSWORD: (dt.UNSIGNED16, "H"), p.TORQUE_ACTUAL: (dt.INTEGER16, "h"),
          p.CONTROLWORD: (dt.UNSIGNED16, "H"), p.TARGET_TORQUE: (dt.INTEGER16, "h"),
          p.ANALOG_INPUT_16: (dt.INTEGER16, "h"), p.MODES_OF_OPERATION: (dt.INTEGER8, "b")}
_TYPE_NAMES = {dt.INTEGER8: "INTEGER8", dt.INTEGER16: "INTEGER16", dt.INTEGER32: "INTEGER32",
               dt.UNSIGNED8: "UNSIGNED8", dt.UNSIGNED16: "UNSIGNED16", dt.UNSIGNED32: "UNSIGNED32"}
_ARRAYS = {"position": 0, "velocity": 6, "status": 12, "torque": 18, "gauge": 24}  # where a TPDO value goes
# a cycle's values before its TPDOs (ints; None: a torque actual not carried): see Cia402Master._decode
_BLANK: list[Any] = [0] * 18 + [None] * 6 + [0] * 8
_COMMAND_VALUES = ("controlword", "target", "mode")  # what an RPDO entry carries (mode: always 10)
_USUAL_COMMAND = (0, 1)
_INVALID, _NO_RTR = 0x80000000, 0x40000000  # COB-ID bits 31 and 30
_FREE_COB_IDS = range(0x680, 0x6E0)  # CiA 301: not in the predefined set, not restricted
# an input at its type's limits is clipped (a converter's rail, symmetric or not)
_RAIL32, _RAIL16 = (2**31 - 1, 1 - 2**31, -(2**31)), (2**15 - 1, 1 - 2**15, -(2**15))


@dataclass
class PlannedPdo:
    """One PDO as the master configures it: what each mapped entry carries (``(what, slot)``,
    None for an entry of a fixed mapping the loop does not use) and its COB-ID."""

    node: int
    bus: str
    receive: bool
    offer: PdoOffer
    entries: tuple[tuple[int, int, int], ...]  # (index, subindex, bits)
    fields: tuple[tuple[str, int] | None, ...]
    cob_id: int = 0

    @property
    def number(self) -> int:
        return self.offer.number

    @property
    def name(self) -> str:
        return f"{'RPDO' if self.receive else 'TPDO'} {self.number}"

    @property
    def format(self) -> str:
        """The PDO's data as ``struct`` packs it (entries the loop does not use as pad bytes)."""
        return "<" + "".join(_TYPES[index][1] if f is not None and f[0] != "dummy" else f"{bits // 8}x"
                             for (index, _, bits), f in zip(self.entries, self.fields))


@dataclass
class NodePlan:
    """What the master configures on one node, and the problems that forbid it."""

    spec: Drive | Amplifier
    offer: NodeOffer
    rpdos: list[PlannedPdo] = field(default_factory=list)
    tpdos: list[PlannedPdo] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


def plan_node(spec: Drive | Amplifier, offer: NodeOffer) -> NodePlan:
    """The loop's objects of ``spec``'s role packed into the PDOs ``offer`` has."""
    plan = NodePlan(spec, offer)
    if isinstance(spec, Drive):
        slot = spec.joint - 1
        inputs = [(what, index, sub, needed, slot) for what, index, sub, needed in p.DRIVE_INPUTS]
        outputs = [(what, index, sub, needed, slot) for what, index, sub, needed in p.DRIVE_OUTPUTS]
    else:
        inputs = [(what, index, sub, needed, sub - 1) for what, index, sub, needed in p.AMPLIFIER_INPUTS]
        outputs = []
    plan.tpdos = _pack(plan, offer.tpdos, inputs, receive=False)
    plan.rpdos = _pack(plan, offer.rpdos, outputs, receive=True)
    if isinstance(spec, Drive) and not offer.has(p.MODES_OF_OPERATION):
        plan.problems.append("no modes of operation (0x6060) in its EDS: cyclic synchronous torque (10) cannot be "
                             "selected")
    return plan


def _object_name(index: int, sub: int) -> str:
    return f"0x{index:04X}" + (f" sub {sub}" if sub else "")


_NAMES = {"position": "position actual", "velocity": "velocity actual", "status": "statusword",
          "torque": "torque actual", "controlword": "controlword", "target": "target torque"}


def _named(what: str, slot: int) -> str:
    """What an object carries, as a message names it."""
    return f"gauge {slot + 1}" if what == "gauge" else _NAMES[what]


def _pack(plan: NodePlan, offers: tuple[PdoOffer, ...], objects: list, receive: bool) -> list[PlannedPdo]:
    """``objects`` ((what, index, sub, needed, slot)) into ``offers``: the fixed mappings that
    carry any of them first, as they are, then first fit into the writable ones in PDO order.
    What the loop needs and cannot place is a problem of ``plan``, what it can do without a note."""
    kind = "RPDO" if receive else "TPDO"
    wanted = [o for o in objects if _placeable(plan, o, receive, kind)]
    usable = [o for o in offers if o.configurable]
    planned, placed = _fixed(plan, [o for o in usable if not o.dynamic], wanted, receive)
    bins: list[tuple[PdoOffer, list]] = []  # the writable PDOs opened so far, in PDO order, and their entries
    fresh = iter([o for o in usable if o.dynamic and o.slots >= 1])
    left = []
    for what, index, sub, needed, slot in wanted:
        if (index, sub) in placed:
            continue
        bits = len(plan.offer.variable(index, sub))
        target = next((entries for o, entries in bins
                       if sum(e[2] for e in entries) + bits <= CLASSIC_PDO_BITS and len(entries) < o.slots), None)
        if target is None and (o := next(fresh, None)) is not None:
            target = []
            bins.append((o, target))
        if target is None:
            left.append((_named(what, slot), index, sub, needed))
        else:
            target.append((index, sub, bits, (what, slot)))
    planned += [PlannedPdo(plan.spec.node_id, plan.spec.bus, receive, o, tuple(e[:3] for e in entries),
                           tuple(e[3] for e in entries)) for o, entries in bins]
    if left:
        carried = ", ".join(_object_name(i, s) for q in planned for (i, s, _), f in zip(q.entries, q.fields)
                            if f is not None) or "nothing"
        room = (f"its {len(usable)} configurable {kind}{'s are' if len(usable) > 1 else ' is'} full "
                f"({CLASSIC_PDO_BITS} bits, {'/'.join(str(o.slots) for o in usable)} entries) with {carried}") \
            if usable else f"its EDS has no configurable {kind}" + (f" (of {len(offers)})" if offers else "")
        for what, index, sub, needed in left:
            text = f"no {kind} can carry {_object_name(index, sub)} ({what}): {room}"
            (plan.problems if needed else plan.notes).append(text)
    return sorted(planned, key=lambda q: q.number)


def _placeable(plan: NodePlan, item, receive: bool, kind: str) -> bool:
    """Whether the object can go into a PDO of that direction at all (else a problem or a note)."""
    what, index, sub, needed, slot = item
    why = plan.offer.unmappable(index, sub, receive)
    if why is None and plan.offer.variable(index, sub).data_type != _TYPES[index][0]:
        data_type = plan.offer.variable(index, sub).data_type
        why = (f"{_TYPE_NAMES.get(data_type, f'data type 0x{data_type:04X}')} in its EDS, not the profile's "
               f"{_TYPE_NAMES[_TYPES[index][0]]}")
    if why is not None:
        text = f"{_object_name(index, sub)} ({_named(what, slot)}) " + (f"cannot go into a {kind}: {why}" if needed
                                                                        else f"left out: {why}")
        (plan.problems if needed else plan.notes).append(text)
    return why is None


def _fixed(plan: NodePlan, offers: list[PdoOffer], wanted: list, receive: bool):
    """The fixed mappings that carry any of ``wanted``, used as they are (in an RPDO every entry
    must be one the loop has a value for: its objects, a dummy, the mode); and what they place."""
    planned: list[PlannedPdo] = []
    placed: set[tuple[int, int]] = set()
    for o in offers:
        known = {(index, sub): (what, slot) for what, index, sub, _, slot in wanted if (index, sub) not in placed}
        fields = _fixed_fields(plan, o, known, receive)
        if fields is None:
            continue
        carried = [(index, sub) for (index, sub, _), f in zip(o.fixed, fields)
                   if f is not None and f[0] not in ("dummy", "mode")]
        if carried:
            planned.append(PlannedPdo(plan.spec.node_id, plan.spec.bus, receive, o, o.fixed, tuple(fields)))
            placed.update(carried)
    return planned, placed


def _fixed_fields(plan: NodePlan, o: PdoOffer, known: dict[tuple[int, int], tuple[str, int]],
                  receive: bool) -> list[tuple[str, int] | None] | None:
    """What each entry of the fixed mapping ``o`` carries (``known``: the wanted objects not
    placed yet); None if the loop cannot use it as it is."""
    fields: list[tuple[str, int] | None] = []
    for index, sub, bits in o.fixed:
        if (index, sub) in known and bits == len(plan.offer.variable(index, sub)):
            fields.append(known[(index, sub)])
        elif receive and 1 <= index <= 7 and sub == 0 and bits % 8 == 0:
            fields.append(("dummy", 0))  # sent as zeros
        elif receive and index == p.MODES_OF_OPERATION and plan.offer.variable(index, sub) is not None:
            fields.append(("mode", 0))  # sent as cyclic synchronous torque
        elif receive or bits % 8:
            return None  # an object the loop has no value for, or not whole bytes
        else:
            fields.append(None)
    return fields


class _ErrorFrames(can.Listener):
    """Error frames on one bus (canopen's listener drops them), for the adapter's bus checks."""

    def __init__(self, bus: str, frames: list[tuple[str, int]]):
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
        self.emergencies: list[tuple[int, bytes]] = []  # (node id, EMCY data) of errors as they came
        self.emcy_log: list[tuple[int, bytes]] = []  # every EMCY, error resets (code 0x0000) too
        self.error_frames: list[tuple[str, int]] = []  # (bus, error class bits) as they came
        self.missing: set[tuple[str, int]] = set()  # the last cycle's (bus, COB-ID) not in, or in twice
        # what configure() set up: node id -> {"rpdo_deadline_ms": ms | None, "heartbeat_consumer_ms": ms | None}
        self.watchdogs: dict[int, dict] = {}
        self.faults_at_start: list[dict] = []  # drives found in fault by enable(): node, joint, error code, reset
        self._cycle_lock = threading.Lock()
        self._emcy_lock = threading.Lock()
        self._cycle_frames: dict[tuple[str, int], bytes] = {}
        self._mixed: set[tuple[str, int]] = set()
        self._complete = threading.Event()
        self._heartbeat_task: list[PeriodicMessageTask] | None = None
        self._beat_due: float | None = None  # the loop's next heartbeat (monotonic), when the loop sends it
        self._operational = False
        self._consumer_sub: dict[int, int] = {}  # drive -> the 0x1016 entry that watches the master
        self._deadlines_set: dict[int, list[int]] = {}  # drive -> the RPDO records whose event timer was set
        self.plans: dict[int, NodePlan] = {}
        for name in self.description.buses:
            network = Network(buses[name])
            for spec in self.description.nodes_on(name):
                node = canopen.RemoteNode(spec.node_id, str(spec.eds))
                node.sdo.RESPONSE_TIMEOUT = sdo_timeout
                network.add_node(node)
                self.nodes[spec.node_id] = node
                self.plans[spec.node_id] = plan_node(spec, read_offer(node.object_dictionary))
            self.networks[name] = network
        self._assign_cob_ids()
        # COB-ID -> what the TPDO carries: ("position" | "status" | "strain", its first slot), and how it unpacks
        self._expected: dict[tuple[str, int], tuple[str, int]] = {}
        self._layouts: dict[tuple[str, int], tuple[struct.Struct, tuple[int, ...]]] = {}
        # per drive, its RPDOs: (bus, COB-ID, how they pack, which of _COMMAND_VALUES each entry carries)
        self._commands: list[list[tuple[str, int, struct.Struct, tuple[int, ...]]]] = [[] for _ in range(6)]
        for plan in self.plans.values():
            for q in plan.tpdos:
                used = [f for f in q.fields if f is not None]
                label = "strain" if used[0][0] == "gauge" else "position" if any(f[0] == "position" for f in used) \
                    else "status"
                self._expected[(q.bus, q.cob_id)] = (label, used[0][1])
                self._layouts[(q.bus, q.cob_id)] = (struct.Struct(q.format),
                                                    tuple(_ARRAYS[f[0]] + f[1] for f in q.fields if f is not None))
            if isinstance(plan.spec, Drive):
                for q in plan.rpdos:
                    order = tuple(_COMMAND_VALUES.index(f[0]) for f in q.fields if f is not None and f[0] != "dummy")
                    self._commands[plan.spec.joint - 1].append((q.bus, q.cob_id, struct.Struct(q.format), order))

    def _assign_cob_ids(self) -> None:
        """CiA 301's predefined connection set for PDOs 1-4; a higher PDO keeps its EDS default
        CAN-ID where that is free on its bus, else takes a free one (0x680-0x6DF)."""
        for bus in self.description.buses:
            pdos = [q for plan in self.plans.values() if plan.spec.bus == bus for q in plan.rpdos + plan.tpdos]
            used: dict[int, PlannedPdo] = {}
            later = []
            for q in pdos:
                if q.number <= 4:
                    q.cob_id = (p.RPDO_BASES if q.receive else p.TPDO_BASES)[q.number - 1] + q.node
                    used[q.cob_id] = q
                else:
                    later.append(q)
            for q in later:
                default = q.offer.default_cob_id & 0x7FF
                if default and not q.offer.default_cob_id & _INVALID and default not in used \
                        and not _restricted(default):
                    q.cob_id = default
                else:
                    q.cob_id = next((c for c in _FREE_COB_IDS if c not in used), 0)
                    if not q.cob_id:
                        self.plans[q.node].problems.append(f"{q.name}: no free CAN-ID left on bus {bus}")
                used[q.cob_id] = q

    # -- configuration -----------------------------------------------------------------------------
    def connect(self) -> None:
        for name, network in self.networks.items():
            network.connect()
            for spec in self.description.nodes_on(name):
                network.subscribe(p.EMCY_BASE + spec.node_id, self._on_emcy)
            for bus, cob_id in self._expected:
                if bus == name:
                    network.subscribe(cob_id, self._tpdo_callback(name))
            if network.notifier is not None:  # connect() started it
                network.notifier.add_listener(_ErrorFrames(name, self.error_frames))

    def _tpdo_callback(self, bus: str) -> Callable[[int, bytearray, float], None]:
        """canopen's callback for the TPDOs on ``bus``."""
        return lambda can_id, data, timestamp: self._on_tpdo(bus, can_id, data)

    def _on_emcy(self, can_id: int, data: bytes | bytearray, timestamp: float) -> None:
        """An EMCY (canopen's notifier thread); error code 0x0000 (error reset, no error) is no fault."""
        record = (can_id & 0x7F, bytes(data).ljust(8, b"\x00"))
        with self._emcy_lock:
            self.emcy_log.append(record)
            if struct.unpack_from("<H", record[1])[0] != 0:
                self.emergencies.append(record)

    def _on_tpdo(self, bus: str, cob_id: int, data: bytes | bytearray) -> None:
        """A TPDO of the cycle (canopen's notifier thread): the loop wakes once, when the set is
        complete. A frame of another length than its mapping is not the cycle's."""
        key = (bus, cob_id)
        if len(data) != self._layouts[key][0].size:
            return
        with self._cycle_lock:
            if key in self._cycle_frames:
                self._mixed.add(key)  # a second one in a cycle: a late frame of an earlier cycle came in too
            self._cycle_frames[key] = bytes(data)
            if len(self._cycle_frames) == len(self._expected):
                self._complete.set()

    @property
    def heartbeat_from_loop(self) -> bool:
        """Whether the loop itself sends the master's heartbeat: when a drive has no RPDO
        deadline, so that a stalled loop stops the heartbeat its consumer watches."""
        return any(w["rpdo_deadline_ms"] is None for w in self.watchdogs.values())

    @property
    def heartbeat_only(self) -> list[int]:
        """The drives whose only protection against a stalled loop is the master's heartbeat."""
        return sorted(n for n, w in self.watchdogs.items()
                      if w["rpdo_deadline_ms"] is None and w["heartbeat_consumer_ms"] is not None)

    def start_heartbeat(self, periodic: bool | None = None) -> None:
        """The master's heartbeat (operational) on every bus, which the drives consume: sent by
        python-can's periodic task (SocketCAN's broadcast manager where there is one), or, where
        a drive has no RPDO deadline (``periodic`` None: :attr:`heartbeat_from_loop`), by the
        loop itself: :meth:`beat`, which :meth:`sample` calls."""
        self.stop_heartbeat()
        from_loop = self.heartbeat_from_loop if periodic is None else not periodic
        if not from_loop:
            period = self.description.heartbeat.master_ms / 1000.0
            self._heartbeat_task = [network.send_periodic(p.HEARTBEAT_BASE + self.master_id, b"\x05", period)
                                    for network in self.networks.values()]
            return
        self._beat_due = 0.0
        self.beat()

    def beat(self) -> None:
        """The master's heartbeat if it is due (the loop sends it: see :meth:`start_heartbeat`)."""
        if self._beat_due is None:
            return
        now = time.monotonic()
        if now < self._beat_due:
            return
        for network in self.networks.values():
            network.send_message(p.HEARTBEAT_BASE + self.master_id, b"\x05")
        period = self.description.heartbeat.master_ms / 1000.0
        self._beat_due = self._beat_due + period if self._beat_due + period > now else now + period

    def stop_heartbeat(self) -> None:
        for task in self._heartbeat_task or ():
            task.stop()
        self._heartbeat_task = None
        self._beat_due = None

    def heartbeat_ages(self) -> dict[int, float | None]:
        """Seconds since each node's last heartbeat (None: none yet), by node id, for the nodes
        that produce one (0x1017 in their EDS)."""
        now = time.time()
        return {i: (now - node.nmt.timestamp) if node.nmt.timestamp is not None else None
                for i, node in self.nodes.items() if self.plans[i].offer.has(p.PRODUCER_HEARTBEAT_TIME)}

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
            if self._poll_ready(waiting, deadline, report, timeout):
                self._drop_late_answers()
        finally:
            sdo_log.setLevel(level)

    def _drop_late_answers(self, quiet: float = 0.25, limit: float = 5.0) -> None:
        """A node that was slow to start may work off the polls it queued meanwhile: their late
        answers are dropped (until none came for ``quiet`` s), so that none is taken for the
        answer to a later request."""
        end = time.monotonic() + limit
        calm = time.monotonic() + quiet
        while time.monotonic() < min(calm, end):
            late = [node for node in self.nodes.values() if not node.sdo.responses.empty()]
            for node in late:
                node.sdo.responses = queue.Queue()  # as the canopen client itself does before a request
            if late:
                calm = time.monotonic() + quiet
            time.sleep(0.02)

    def _poll_ready(self, waiting: list[int], deadline: float, report: float, timeout: float) -> bool:
        """Until every node of ``waiting`` answered; whether any poll went unanswered."""
        unanswered = False
        while waiting:
            for node_id in list(waiting):
                node = self.nodes[node_id]
                saved, node.sdo.RESPONSE_TIMEOUT = node.sdo.RESPONSE_TIMEOUT, 0.2
                try:
                    _ = node.sdo[p.DEVICE_TYPE].raw
                    waiting.remove(node_id)
                except (canopen.SdoCommunicationError, canopen.SdoAbortedError):
                    unanswered = True
                finally:
                    node.sdo.RESPONSE_TIMEOUT = saved
            now = time.monotonic()
            if waiting and now > deadline:
                raise LinkError(waiting[0], f"nodes {waiting} do not answer SDO within {timeout:g} s")
            if waiting and now > report:
                log.info("waiting for nodes %s to answer SDO (%.0f s of %.0f s)", waiting,
                         timeout - (deadline - now), timeout)
                report += 5.0
        return unanswered

    def configure(self, period: float = CONTROL_PERIOD, rpdo_timeout_cycles: int = 3) -> None:
        """Every node pre-operational and configured by SDO, then operational. Each drive's
        RPDO deadline (event timer, 0x1400.. sub 5, where its EDS has one) is
        ``rpdo_timeout_cycles`` control periods of ``period`` s, in whole milliseconds.
        ConfigurationError, before anything is written, when a node's EDS cannot carry what the
        loop needs; after, when a node refuses a setting (SDO abort)."""
        if not (isinstance(rpdo_timeout_cycles, int) and rpdo_timeout_cycles >= 1):
            raise ValueError(f"rpdo_timeout_cycles = {rpdo_timeout_cycles!r}: a whole number of cycles >= 1")
        deadline_ms = math.ceil(rpdo_timeout_cycles * period * 1000 - 1e-9)
        if not 1 <= deadline_ms <= 65535:
            raise ValueError(f"RPDO deadline {rpdo_timeout_cycles} x {period!r} s = {deadline_ms} ms: the event "
                             "timer holds 1 to 65535 ms")
        problems = [(n, problem) for n, plan in sorted(self.plans.items()) for problem in plan.problems]
        if problems:
            raise ConfigurationError(problems[0][0], "; ".join(f"node {n}: {text}" for n, text in problems), named=True)
        for n, plan in sorted(self.plans.items()):
            for note in plan.notes:
                log.warning("node %d: %s", n, note)
        self._operational = False
        for network in self.networks.values():
            network.nmt.state = "PRE-OPERATIONAL"  # broadcast
        beat = self.description.heartbeat
        self.watchdogs = {}
        for drive in self.description.drives:
            self._configure_drive(drive, deadline_ms, beat)
        amplifier = self.description.amplifier
        self._check_device(amplifier.node_id, p.DEVICE_TYPE_IO)
        self._configure_pdos(self.plans[amplifier.node_id], 0)
        self._producer(amplifier.node_id, beat)
        for network in self.networks.values():
            network.nmt.state = "OPERATIONAL"
        self._operational = True
        self._await_nmt("OPERATIONAL", timeout=max(1.0, 20 * beat.drive_ms / 1000))
        if self.heartbeat_only:
            log.warning("nodes %s: no RPDO deadline (their EDS has no event timer, 0x1400.. sub 5): their only "
                        "protection against a stalled loop is their heartbeat consumer (0x1016, %d ms), so the loop "
                        "itself sends the master's heartbeat", self.heartbeat_only, beat.timeout_ms)
        unprotected = sorted(n for n, w in self.watchdogs.items()
                             if w["rpdo_deadline_ms"] is None and w["heartbeat_consumer_ms"] is None)
        if unprotected:
            log.error("nodes %s: neither an RPDO deadline nor a heartbeat consumer in their EDS: nothing on the "
                      "drive stops it if the master stalls or dies", unprotected)

    def _configure_drive(self, drive: Drive, deadline_ms: int, beat) -> None:
        n = drive.node_id
        offer = self.plans[n].offer
        self._check_device(n, p.DEVICE_TYPE_DRIVE)
        if offer.has(p.SUPPORTED_DRIVE_MODES):
            modes = self._sdo(n, lambda d: d.sdo[p.SUPPORTED_DRIVE_MODES].raw, "supported drive modes (0x6502)")
            if not modes & p.CST_SUPPORTED:
                raise ConfigurationError(n, f"supported drive modes (0x6502) 0x{modes:08X}: no cyclic synchronous "
                                            "torque (bit 9)")
        if offer.has(p.RATED_TORQUE):
            rated = self._sdo(n, lambda d: d.sdo[p.RATED_TORQUE].raw, "rated torque (0x6076)")
            if rated != drive.rated_torque_mNm:
                raise ConfigurationError(n, f"rated torque (0x6076) reads {rated} mN m, the bus description "
                                            f"says {drive.rated_torque_mNm}")
        else:
            log.warning("node %d: no rated torque (0x6076) in its EDS: the bus description's %d mN m is taken "
                        "unchecked", n, drive.rated_torque_mNm)
        self._sdo(n, lambda d: setattr(d.sdo[p.MODES_OF_OPERATION], "raw", p.CYCLIC_SYNCHRONOUS_TORQUE),
                  "modes of operation (0x6060) = 10")
        if offer.has(p.MODES_OF_OPERATION_DISPLAY):
            mode = self._sdo(n, lambda d: d.sdo[p.MODES_OF_OPERATION_DISPLAY].raw, "modes of operation display")
            if mode != p.CYCLIC_SYNCHRONOUS_TORQUE:
                raise ConfigurationError(n, f"modes of operation display (0x6061) reads {mode}, not 10 "
                                            "(cyclic synchronous torque)")
        timers = self._configure_pdos(self.plans[n], deadline_ms)
        self._deadlines_set[n] = timers
        self._producer(n, beat)
        consumer = self._consumer(n, beat)
        self.watchdogs[n] = {"rpdo_deadline_ms": deadline_ms if timers else None,
                             "heartbeat_consumer_ms": beat.timeout_ms if consumer else None}

    def _configure_pdos(self, plan: NodePlan, deadline_ms: int) -> list[int]:
        """The node's PDOs as planned (CiA 301: invalid, transmission type, event timer,
        mapping, valid), every other configurable one invalid; returns the RPDO records whose
        event timer is now the deadline."""
        n = plan.spec.node_id
        planned = {(q.receive, q.number): q for q in plan.rpdos + plan.tpdos}
        timers = []
        for receive, offers in ((True, plan.offer.rpdos), (False, plan.offer.tpdos)):
            for o in offers:
                q = planned.get((receive, o.number))
                name = f"{'RPDO' if receive else 'TPDO'} {o.number}"
                if not o.configurable:
                    if q is None and not o.default_cob_id & _INVALID:
                        log.warning("node %d: %s cannot be turned off (its COB-ID is read-only)", n, name)
                    continue
                comm = o.communication
                current = self._sdo(n, lambda d, c=comm: d.sdo[c][1].raw,
                                    f"{name} COB-ID (0x{comm:04X} sub 1)")
                if not current & _INVALID:
                    self._sdo(n, lambda d, c=comm, v=current | _INVALID: setattr(d.sdo[c][1], "raw", v),
                              f"{name} off")
                if q is None:
                    continue
                self._sdo(n, lambda d, c=comm: setattr(d.sdo[c][2], "raw", p.SYNCHRONOUS),
                          f"{name} transmission type 1")
                if receive and o.has_event_timer:
                    self._sdo(n, lambda d, c=comm: setattr(d.sdo[c][5], "raw", deadline_ms),
                              f"{name} event timer (0x{comm:04X} sub 5) = {deadline_ms} ms")
                    timers.append(comm)
                if o.dynamic:
                    self._map(n, name, o, q.entries)
                cob_id = q.cob_id | (current & _NO_RTR)
                self._sdo(n, lambda d, c=comm, v=cob_id: setattr(d.sdo[c][1], "raw", v),
                          f"{name} on, COB-ID 0x{q.cob_id:03X}")
        return timers

    def _map(self, n: int, name: str, o: PdoOffer, entries) -> None:
        mapping = o.mapping
        self._sdo(n, lambda d: setattr(d.sdo[mapping][0], "raw", 0), f"{name} mapping (0x{mapping:04X}) cleared")
        for sub, (index, subindex, bits) in enumerate(entries, start=1):
            entry = index << 16 | subindex << 8 | bits
            self._sdo(n, lambda d, s=sub, v=entry: setattr(d.sdo[mapping][s], "raw", v),
                      f"{name} mapping entry {sub}: {_object_name(index, subindex)}, {bits} bits")
        self._sdo(n, lambda d: setattr(d.sdo[mapping][0], "raw", len(entries)),
                  f"{name} mapping of {len(entries)} entries")

    def _producer(self, n: int, beat) -> None:
        if self.plans[n].offer.has(p.PRODUCER_HEARTBEAT_TIME):
            self._sdo(n, lambda d: setattr(d.sdo[p.PRODUCER_HEARTBEAT_TIME], "raw", beat.drive_ms),
                      f"producer heartbeat time (0x1017) = {beat.drive_ms} ms")
        else:
            log.warning("node %d: no producer heartbeat (0x1017) in its EDS: the master cannot watch it", n)

    def _consumer(self, n: int, beat) -> bool:
        """The drive's heartbeat consumer entry (0x1016) watching the master: the one that
        watches it already, else the first unused one. False if its EDS has none."""
        offer = self.plans[n].offer
        if not offer.has(p.CONSUMER_HEARTBEAT_TIME):
            log.warning("node %d: no heartbeat consumer (0x1016) in its EDS: it does not watch the master", n)
            return False
        consumer = offer.od[p.CONSUMER_HEARTBEAT_TIME]
        if isinstance(consumer, ODVariable):
            raise ConfigurationError(n, "heartbeat consumer (0x1016) in its EDS: a variable, not an array")
        subs = sorted(s for s in consumer.subindices if s)
        entries = {s: self._sdo(n, lambda d, s=s: d.sdo[p.CONSUMER_HEARTBEAT_TIME][s].raw,
                                f"consumer heartbeat time (0x1016 sub {s})") for s in subs}
        mine = [s for s, v in entries.items() if (v >> 16) & 0xFF == self.master_id]
        free = [s for s, v in entries.items() if not v & 0xFFFF or not 1 <= (v >> 16) & 0xFF <= 127]
        if not mine and not free:
            raise ConfigurationError(n, f"every heartbeat consumer entry (0x1016 sub {subs[0]}..{subs[-1]}) watches "
                                        "another node: none is left to watch the master")
        sub = (mine or free)[0]
        self._consumer_sub[n] = sub
        self._sdo(n, lambda d: setattr(d.sdo[p.CONSUMER_HEARTBEAT_TIME][sub], "raw",
                                       self.master_id << 16 | beat.timeout_ms),
                  f"consumer heartbeat time (0x1016 sub {sub}) = node {self.master_id}, {beat.timeout_ms} ms")
        return True

    def enable(self, reset_faults: bool = False) -> None:
        """Every drive to operation enabled by SDO (target torque 0, then shutdown, switch on,
        enable operation, each confirmed in the statusword), before the first SYNC: the loop's
        first cycle finds the drives ready and the plant where it started. A drive found in
        fault is reported with its error code (0x603F) and, only with ``reset_faults``, reset by
        the 0 -> 1 edge of controlword bit 7 and checked; else LinkError naming each."""
        faulted: dict[int, int | None] = {}
        joints = {drive.node_id: drive.joint for drive in self.description.drives}
        for drive in self.description.drives:
            state = self._settled_state(drive.node_id)
            if state in (p.State.FAULT, p.State.FAULT_REACTION_ACTIVE):
                faulted[drive.node_id] = self._error_code(drive.node_id)
        self.faults_at_start = [{"node": n, "joint": joints[n],
                                 "error_code": None if code is None else f"0x{code:04X}", "reset": False}
                                for n, code in faulted.items()]
        if faulted:
            text = "; ".join(f"node {n} (joint {joints[n]}) in fault, " + _code_text(code)
                             for n, code in faulted.items())
            if not reset_faults:
                raise LinkError(next(iter(faulted)), f"{text}: clear the cause, then reset with reset_faults=True "
                                                     "(coflex hil --reset-faults)", named=True)
            log.warning("resetting the faults found: %s", text)
            for entry in self.faults_at_start:
                self._reset_fault(entry["node"], faulted[entry["node"]])
                entry["reset"] = True
            reset = set(faulted)
            with self._emcy_lock:  # the EMCYs of the faults reset
                self.emergencies[:] = [e for e in self.emergencies if e[0] not in reset]
        for drive in self.description.drives:
            self._sdo(drive.node_id, lambda n: setattr(n.sdo[p.TARGET_TORQUE], "raw", 0), "target torque (0x6071) = 0",
                      abort=LinkError)
            for command, expected in zip(p.ENABLE_SEQUENCE, (p.State.READY_TO_SWITCH_ON, p.State.SWITCHED_ON,
                                                             p.State.OPERATION_ENABLED)):
                self._sdo(drive.node_id, lambda n, c=command: setattr(n.sdo[p.CONTROLWORD], "raw", int(c)),
                          f"controlword {command.name.lower()}", abort=LinkError)
                word = self._sdo(drive.node_id, lambda n: n.sdo[p.STATUSWORD].raw, "statusword", abort=LinkError)
                if p.state_of(word) is not expected:
                    state = p.state_of(word)
                    raise LinkError(drive.node_id, f"after {command.name.lower()} the statusword 0x{word:04X} reports "
                                                   f"{state.value if state else 'no CiA 402 state'}, not {expected.value}")

    def _settled_state(self, n: int, timeout: float = 2.0) -> p.State | None:
        """The drive's state once it is out of its own transitions (not ready to switch on,
        fault reaction active), or as it is after ``timeout`` s."""
        deadline = time.monotonic() + timeout
        while True:
            word = self._sdo(n, lambda d: d.sdo[p.STATUSWORD].raw, "statusword", abort=LinkError)
            state = p.state_of(word)
            if state not in (p.State.NOT_READY_TO_SWITCH_ON, p.State.FAULT_REACTION_ACTIVE) \
                    or time.monotonic() > deadline:
                return state
            time.sleep(0.01)

    def _error_code(self, n: int) -> int | None:
        if not self.plans[n].offer.has(p.ERROR_CODE):
            return None
        return self._sdo(n, lambda d: d.sdo[p.ERROR_CODE].raw, "error code (0x603F)", abort=LinkError)

    def _reset_fault(self, n: int, code: int | None, timeout: float = 1.0) -> None:
        """Controlword bit 7 from 0 to 1 (fault reset), then switch on disabled confirmed in the
        statusword within ``timeout`` s; LinkError if the fault stays (its cause is present)."""
        for word in (0x0000, int(p.Command.FAULT_RESET)):
            self._sdo(n, lambda d, w=word: setattr(d.sdo[p.CONTROLWORD], "raw", w), f"controlword 0x{word:04X}",
                      abort=LinkError)
        deadline = time.monotonic() + timeout
        while True:
            word = self._sdo(n, lambda d: d.sdo[p.STATUSWORD].raw, "statusword", abort=LinkError)
            state = p.state_of(word)
            if state is p.State.SWITCH_ON_DISABLED:
                break
            if time.monotonic() > deadline:
                now = self._error_code(n)
                raise LinkError(n, f"fault reset (controlword bit 7) did not clear the fault ({_code_text(code)}): "
                                   f"the statusword 0x{word:04X} reports {state.value if state else 'no state'}"
                                   + ("" if now is None else f", error code now 0x{now:04X}")
                                   + " (is its cause still present?)")
            time.sleep(0.01)
        self._sdo(n, lambda d: setattr(d.sdo[p.CONTROLWORD], "raw", 0), "controlword 0x0000", abort=LinkError)
        log.warning("node %d: fault reset (%s): switch on disabled", n, _code_text(code))

    def _await_nmt(self, state: str, timeout: float) -> None:
        """Until every node's heartbeat reports NMT ``state``; LinkError naming the nodes that do not."""
        deadline = time.monotonic() + timeout
        while True:
            behind = sorted(i for i, node in self.nodes.items()
                            if node.nmt.state != state and self.plans[i].offer.has(p.PRODUCER_HEARTBEAT_TIME))
            if not behind:
                return
            if time.monotonic() > deadline:
                raise LinkError(behind[0], f"nodes {behind} do not report {state} in their heartbeat within "
                                           f"{timeout:g} s")
            time.sleep(0.005)

    def _sdo(self, node_id: int, access, what: str = "", abort: type[LinkError] = ConfigurationError):
        """``access(node)``; a node that does not answer is a LinkError, one that refuses (SDO
        abort) an ``abort`` (a configuration failure unless said otherwise)."""
        try:
            return access(self.nodes[node_id])
        except canopen.SdoAbortedError as error:
            raise abort(node_id, f"{what}: refused, {error}" if what else f"SDO: {error}") from error
        except canopen.SdoCommunicationError as error:
            raise LinkError(node_id, f"{what}: SDO: {error}" if what else f"SDO: {error}") from error

    def _check_device(self, node_id: int, expected: int) -> None:
        device = self._sdo(node_id, lambda n: n.sdo[p.DEVICE_TYPE].raw, "device type (0x1000)")
        if device & 0xFFFF != expected & 0xFFFF:
            raise ConfigurationError(node_id, f"device type (0x1000) 0x{device:08X}: not a CiA {expected & 0xFFFF} "
                                              "device")

    # -- the cycle -----------------------------------------------------------------------------------
    def sample(self, timeout: float) -> Sample | None:
        """A SYNC on every bus and the cycle's TPDOs (None if they are not all in by ``timeout``
        seconds, or one came twice: a late frame of an earlier cycle mixed in; ``missing`` names
        them). Frames of an earlier cycle that came before this SYNC are dropped. Where the loop
        sends the master's heartbeat, it goes out here when due, also while waiting."""
        self.beat()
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
        complete = self._complete.wait(timeout) if self._beat_due is None else self._wait_beating(timeout)
        with self._cycle_lock:
            frames, mixed = self._cycle_frames, self._mixed
            self._cycle_frames = {}
        self.missing = (set(self._expected) - set(frames)) | mixed
        if not complete or mixed:
            return None
        return self._decode(frames)

    def _wait_beating(self, timeout: float) -> bool:
        """The wait for the cycle's frames, with the master's heartbeat sent when due."""
        end = time.monotonic() + timeout
        while True:
            now = time.monotonic()
            if now >= end:
                return self._complete.is_set()
            due = end if self._beat_due is None else self._beat_due  # None: no heartbeat to send
            if self._complete.wait(min(end, max(due, now)) - now):
                return True
            self.beat()

    def command(self, tau_units: Sequence[int], controlwords: Sequence[int]) -> None:
        """Each drive's controlword and target torque (per mille of its rated torque, held to
        INTEGER16), acted on at the next SYNC."""
        networks = self.networks
        for commands, word, units in zip(self._commands, controlwords, tau_units):
            values = (int(word), min(max(int(units), -32768), 32767), p.CYCLIC_SYNCHRONOUS_TORQUE)
            for bus, cob_id, layout, order in commands:
                data = layout.pack(values[0], values[1]) if order == _USUAL_COMMAND else \
                    layout.pack(*[values[i] for i in order])
                networks[bus].send_message(cob_id, data)

    def _decode(self, frames: dict[tuple[str, int], bytes]) -> Sample:
        drives = self.description.drives
        values = _BLANK[:]  # positions, velocities, statuswords, torques (None: not carried), gauges
        layouts = self._layouts
        for key, data in frames.items():
            layout, targets = layouts[key]
            for i, value in zip(targets, layout.unpack(data)):
                values[i] = value
        positions, velocities, words, torques, gauges = (values[0:6], values[6:12], values[12:18], values[18:24],
                                                         values[24:32])
        rails: tuple[str, ...] = ()
        if any(c in _RAIL32 for c in positions + velocities) or any(g in _RAIL16 for g in gauges):
            rails = tuple(f"joint {j + 1} {what}" for what, row in (("position", positions), ("velocity", velocities))
                          for j, c in enumerate(row) if c in _RAIL32) + \
                tuple(f"gauge {k + 1}" for k, g in enumerate(gauges) if g in _RAIL16)
        theta = np.array([c * d.radians_per_count for c, d in zip(positions, drives)])
        omega = np.array([c * d.velocity_unit_rad_s for c, d in zip(velocities, drives)])
        strain = np.array(gauges, dtype=float) * self.description.amplifier.strain_per_count
        applied = np.array([math.nan if t is None else t * d.newton_metres_per_unit for t, d in zip(torques, drives)])
        return Sample(theta, omega, strain, applied, tuple(p.state_of(w) for w in words),
                      np.array(positions, dtype=np.int64), rails)

    def shutdown(self, timeout: float) -> list[str]:
        """Every stop path's end: quick stop with zero torque (one cycle, so that the drives act
        on it), then disable voltage (switch on disabled; a drive in fault stays there, without
        torque, for the operator to reset) by SDO, then each drive's watchdogs disarmed (its
        heartbeat consumer entry and RPDO event timers to 0), then NMT pre-operational; the
        master's heartbeat stops after (:meth:`disconnect`), so that no drive faults for it.
        Each step is tried on every node even when one fails; the problems are returned."""
        problems = []
        if self._beat_due is not None:  # the loop sent the heartbeat: from now on the periodic task
            self.start_heartbeat(periodic=True)
        if self._operational:
            try:
                self.command([0] * 6, [p.Command.QUICK_STOP] * 6)
                self.sample(timeout)  # the SYNC the drives act on; the states are confirmed by SDO below
            except can.CanError as error:
                problems.append(f"quick stop: {error}")
        for drive in self.description.drives:
            try:
                self._sdo(drive.node_id, lambda n: setattr(n.sdo[p.CONTROLWORD], "raw", int(p.Command.DISABLE_VOLTAGE)),
                          "controlword disable voltage", abort=LinkError)
                state = p.state_of(self._sdo(drive.node_id, lambda n: n.sdo[p.STATUSWORD].raw, "statusword",
                                             abort=LinkError))
                if state not in (p.State.SWITCH_ON_DISABLED, p.State.FAULT):  # a fault stays for the operator
                    problems.append(f"node {drive.node_id}: {state.value if state else 'no state'} after disable voltage")
            except LinkError as error:
                problems.append(str(error))
        problems += self._disarm()
        for network in self.networks.values():
            try:
                network.nmt.state = "PRE-OPERATIONAL"
            except can.CanError as error:
                problems.append(f"NMT pre-operational: {error}")
        self._operational = False
        return problems

    def _disarm(self) -> list[str]:
        """The heartbeat consumer entries and RPDO event timers configure() set, back to 0."""
        problems = []
        for n, sub in sorted(self._consumer_sub.items()):
            try:
                self._sdo(n, lambda d, s=sub: setattr(d.sdo[p.CONSUMER_HEARTBEAT_TIME][s], "raw", 0),
                          f"consumer heartbeat time (0x1016 sub {sub}) = 0", abort=LinkError)
                del self._consumer_sub[n]
            except LinkError as error:
                problems.append(f"{error} (its heartbeat consumer stays armed: it faults when the heartbeat stops)")
        for n, records in sorted(self._deadlines_set.items()):
            for comm in list(records):
                try:
                    self._sdo(n, lambda d, c=comm: setattr(d.sdo[c][5], "raw", 0),
                              f"event timer (0x{comm:04X} sub 5) = 0", abort=LinkError)
                    records.remove(comm)
                except LinkError as error:
                    problems.append(str(error))
        return problems

    def drive_of(self, joint: int) -> Drive:
        return self.description.drives[joint - 1]


def _code_text(code: int | None) -> str:
    if code is None:
        return "error code unknown (no 0x603F in its EDS)"
    return f"error code 0x{code:04X} ({p.error_name(code)})"


def _restricted(can_id: int) -> bool:
    """CiA 301's restricted CAN-IDs, which no PDO may use."""
    return (can_id <= 0x07F or 0x101 <= can_id <= 0x180 or 0x581 <= can_id <= 0x5FF or 0x601 <= can_id <= 0x67F
            or 0x6E0 <= can_id <= 0x6FF or can_id >= 0x701)
