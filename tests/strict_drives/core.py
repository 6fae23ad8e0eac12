"""A strict CANopen device (CiA 301), own code on raw frames: NMT slave, SDO server, SYNC
consumer, PDO engine, heartbeat producer and consumer, EMCY producer.

The node does no I/O itself: its owner (:class:`..device_set.StrictDriveSet`) hands it the
frames of its bus (``on_nmt``, ``on_sdo``, ``on_heartbeat``, ``on_frame``, ``on_sync``) and
the wall clock (``tick``), under one lock, and sends what the node passes to ``send``.

What "strict" means here (CiA 301 as read for this test double):

- NMT: initialising -> boot-up (0x700 + id, one byte 0x00) -> pre-operational. Start (0x01),
  stop (0x02), enter pre-operational (0x80), reset node (0x81: every object back to its EDS
  default, then as reset communication), reset communication (0x82: objects 0x1000..0x1FFF
  back to their defaults, boot-up again). An NMT frame must have exactly two bytes.
- Services by NMT state: SDO and EMCY in pre-operational and operational; PDOs only in
  operational; heartbeat production and consumption in pre-operational, operational and
  stopped.
- SDO server (0x600 + id -> 0x580 + id): expedited and segmented upload and download;
  block transfer is not supported (abort 0x05040001). Requests of other than 8 bytes are
  ignored. Abort codes: 0x06020000 object does not exist, 0x06090011 sub-index does not
  exist, 0x06010001 write-only, 0x06010002 read-only / const, 0x06070010 length does not
  match, 0x06090030 invalid value, 0x06090031 / 0x06090032 above the EDS HighLimit / below
  its LowLimit, 0x05030000 toggle bit, 0x05040001 unknown or unexpected command specifier,
  0x06040041 object cannot be mapped, 0x06040042 mapping exceeds the PDO (more than 64 bits
  or more than 8 entries), 0x06040043 parameter incompatibility (a second 0x1016 entry for
  one node), 0x08000022 not in the present device state.
- PDOs: COB-ID bit 31 = 1 invalid; bit 29 (29-bit CAN-ID) not supported; bits 0..29 may
  not change while the PDO is valid (0x06090030); a valid PDO's CAN-ID must not be one of
  CiA 301's restricted CAN-IDs nor another valid PDO's of the same direction of this node
  (0x06090030). A mapping (0x16xx / 0x1Axx) can only be changed while the PDO is invalid
  and, for sub-indices 1..8, while its sub-index 0 is 0 (otherwise 0x08000022). Each entry
  is checked when written (the object exists, is mappable, is writable for an RPDO /
  readable for a TPDO, its length is the object's; dummy entries only in RPDOs and only for
  the data types the EDS's [DummyUsage] allows), sub-index 0 when written (every entry up
  to it valid, at most 8 entries, at most 64 bits). Transmission types: RPDO 0..240
  synchronous (the received data are latched and written at the next SYNC), 254/255 written
  on arrival; TPDO 1..240 sent at every n-th SYNC after the PDO became active (entering
  operational or being made valid there), 0 sent at a SYNC when its data changed since it
  was last sent, 254/255 sent on a change of its data (at most once per inhibit time,
  0x18xx sub 3, in 100 us; the inhibit time can only be changed while the TPDO is invalid);
  241..253 (RTR-only among them) are refused (0x06090030). An RPDO shorter than its mapping
  is not processed (EMCY 0x8210), a longer one is processed on its first bytes (EMCY
  0x8220); each of these EMCYs once until a frame of the right length arrives.
- Heartbeat: the producer (0x1017, ms) sends the NMT state; a consumer entry of 0x1016
  (bits 16..23 node id, 0..15 time in ms, 0 = unused) starts monitoring at the first
  heartbeat of its node after the entry was written and, when no heartbeat follows within
  its time, raises one heartbeat event (EMCY 0x8130, error register bit 4), then waits for
  the next heartbeat. It runs in every NMT state but initialising. The error behaviour
  0x1029 sub 1 then applies: 0 (default) pre-operational if operational, 1 no change, 2
  stopped. The cause is gone when the node's heartbeat is received again or the entry is
  disarmed.
- EMCY (0x1014, default 0x80 + id): error code, error register, 5 zero bytes; 0x0000 when an
  error is cleared; 0x1003 keeps the last four codes (writing 0 to sub 0 clears it, any
  other value 0x06090030). SYNC (0x1005): consumer only; bit 30 (producer) and bit 29 are
  refused (0x06090030). A SYNC frame of more than one byte is ignored (EMCY 0x8240).
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field

from . import od

INITIALISING, STOPPED, OPERATIONAL, PRE_OPERATIONAL = 0x00, 0x04, 0x05, 0x7F
NMT_NAMES = {INITIALISING: "initialising", STOPPED: "stopped", OPERATIONAL: "operational",
             PRE_OPERATIONAL: "pre-operational"}

ABORT_TOGGLE = 0x05030000
ABORT_COMMAND = 0x05040001
ABORT_WRITE_ONLY = 0x06010001
ABORT_READ_ONLY = 0x06010002
ABORT_NO_OBJECT = 0x06020000
ABORT_CANNOT_MAP = 0x06040041
ABORT_MAP_LENGTH = 0x06040042
ABORT_INCOMPATIBLE = 0x06040043
ABORT_LENGTH = 0x06070010
ABORT_NO_SUB = 0x06090011
ABORT_VALUE = 0x06090030
ABORT_VALUE_HIGH = 0x06090031
ABORT_VALUE_LOW = 0x06090032
ABORT_DEVICE_STATE = 0x08000022

EMCY_RESET = 0x0000
EMCY_HEARTBEAT = 0x8130
EMCY_PDO_SHORT = 0x8210
EMCY_PDO_LONG = 0x8220
EMCY_SYNC_LENGTH = 0x8240

MAX_MAPPED_BITS = 64
MAX_MAPPED_ENTRIES = 8


def restricted_can_id(can_id: int) -> bool:
    """CiA 301's restricted CAN-IDs, which no PDO may use."""
    return (can_id <= 0x07F or 0x101 <= can_id <= 0x180 or 0x581 <= can_id <= 0x5FF
            or 0x601 <= can_id <= 0x67F
            or 0x6E0 <= can_id <= 0x6FF or can_id >= 0x701)


class SdoAbort(Exception):
    def __init__(self, code: int, text: str = ""):
        super().__init__(f"SDO abort 0x{code:08X}{': ' + text if text else ''}")
        self.code = code


@dataclass
class Pdo:
    """One PDO: its configuration as read from the dictionary, and its run-time state."""

    kind: str  # "R" or "T"
    number: int  # 1-based
    comm: int
    mapping: int
    cob_id: int = 0x80000000
    transmission: int = 255
    inhibit: int = 0  # 100 us
    entries: list[tuple[int, int, int]] = field(default_factory=list)  # (index, sub, bits)
    # run time
    sync_counter: int = 0
    last_sent: bytes | None = None
    last_time: float = -math.inf
    event_pending: bool = False
    latched: bytes | None = None
    length_error: int = 0  # the EMCY code last sent for its length, 0 when none

    @property
    def valid(self) -> bool:
        return not self.cob_id & 0x80000000

    @property
    def can_id(self) -> int:
        return self.cob_id & 0x7FF

    @property
    def synchronous(self) -> bool:
        return self.transmission <= 240

    @property
    def length(self) -> int:
        return sum(bits for _, _, bits in self.entries) // 8


@dataclass
class Consumer:
    """One heartbeat consumer entry (0x1016 sub n) and its monitoring state."""

    node: int = 0
    time_ms: int = 0
    deadline: float | None = None  # None: waiting for the first heartbeat
    timed_out: bool = False

    @property
    def armed(self) -> bool:
        return self.time_ms > 0 and 1 <= self.node <= 127


@dataclass
class Emcy:
    time: float
    code: int
    register: int
    sent: bool


class Node:
    """A CANopen device with the dictionary of its EDS file."""

    kind = "node"

    def __init__(self, node_id: int, eds_path, send, clock):
        if not 1 <= node_id <= 127:
            raise ValueError(f"node id {node_id}: must be 1..127")
        self.id = node_id
        self.od = od.load_eds(eds_path, node_id)
        for index in (0x1000, 0x1001, 0x1017, 0x1018):
            if index not in self.od:
                raise od.EdsError(f"{eds_path}: mandatory object 0x{index:04X} missing")
        self._send_frame = send  # send(can_id, data)
        self._clock = clock
        self.nmt = INITIALISING
        self.rpdos = self._pdos("R")
        self.tpdos = self._pdos("T")
        self._sdo: dict | None = None
        self._hb_next: float | None = None
        self.consumers: dict[int, Consumer] = {}
        self.errors: dict[int, int] = {}  # active error code -> error register bits
        self.causes: set = set()  # present fault causes: ("heartbeat", node id), ...
        self.emcy_log: list[Emcy] = []
        self.sync_length_error = False
        self.booted = 0  # boot-up messages sent

    # -- set-up ---------------------------------------------------------------------------------
    def _pdos(self, kind: str) -> list[Pdo]:
        comm, mapping = (0x1400, 0x1600) if kind == "R" else (0x1800, 0x1A00)
        pdos = []
        for n in range(512):
            if comm + n not in self.od:
                break
            if mapping + n not in self.od:
                raise od.EdsError(f"{self.od.source}: 0x{comm + n:04X} without 0x{mapping + n:04X}")
            pdos.append(Pdo(kind, n + 1, comm + n, mapping + n))
        return pdos

    @property
    def sync_id(self) -> int:
        return self.od.get(0x1005) & 0x7FF if 0x1005 in self.od else 0x080

    def power_on(self) -> None:
        self.reset_application()

    def reset_application(self) -> None:
        """NMT reset node: the whole dictionary to its defaults, the application reset."""
        self.nmt = INITIALISING
        self.od.reset(0x2000, 0xFFFF)
        self.errors.clear()
        self.causes.clear()
        self.application_reset()
        self.reset_communication()

    def application_reset(self) -> None:
        """The device profile's part of a reset node (subclasses)."""

    def reset_communication(self) -> None:
        self.nmt = INITIALISING
        self.od.reset(0x1000, 0x1FFF)
        self._sdo = None
        for pdo in self.rpdos + self.tpdos:
            self._refresh_pdo(pdo)
            self._restart_pdo(pdo)
        self.consumers = {}
        if 0x1016 in self.od:
            for sub in self.od.objects[0x1016].subs:
                if sub:
                    self._set_consumer(sub, self.od.get(0x1016, sub))
        for key in [c for c in self.causes if c[0] == "heartbeat"]:
            self.causes.discard(key)
        if not self.error_latched(EMCY_HEARTBEAT):
            self.errors.pop(EMCY_HEARTBEAT, None)  # its consumers are reset: the cause is gone
        self._update_error_register()
        self.send(0x700 + self.id, b"\x00")
        self.booted += 1
        self.nmt = PRE_OPERATIONAL
        self._schedule_heartbeat(self._clock())

    # -- sending ----------------------------------------------------------------------------------
    def send(self, can_id: int, data: bytes) -> None:
        self._send_frame(can_id, bytes(data))

    def emcy(self, code: int, register: int | None = None) -> None:
        register = self.od.get(0x1001) if register is None else register
        cob = self.od.get(0x1014) if 0x1014 in self.od else 0x80 + self.id
        sendable = self.nmt in (PRE_OPERATIONAL, OPERATIONAL) and not cob & 0x80000000
        self.emcy_log.append(Emcy(self._clock(), code, register, sendable))
        if code != EMCY_RESET and 0x1003 in self.od:
            history = self.od.objects[0x1003].subs
            count = len(history) - 1
            for sub in range(count, 1, -1):
                history[sub].value = history[sub - 1].value
            history[1].value = code
            history[0].value = min(history[0].value + 1, count)
        if sendable:
            self.send(cob & 0x7FF, struct.pack("<HB5x", code, register))

    def raise_error(self, code: int, bits: int) -> None:
        """An error appears: it is kept in the error register until cleared; EMCY."""
        self.errors[code] = bits
        self._update_error_register()
        self.emcy(code)

    def clear_error(self, code: int) -> None:
        if code in self.errors:
            del self.errors[code]
            self._update_error_register()
            self.emcy(EMCY_RESET)

    def _update_error_register(self) -> None:
        register = 0
        for bits in self.errors.values():
            register |= bits | 0x01
        self.od.set(0x1001, 0, register)

    def error_latched(self, code: int) -> bool:
        """Whether an error stays after its cause is gone (a CiA 402 fault does)."""
        return False

    # -- NMT --------------------------------------------------------------------------------------
    def on_nmt(self, command: int) -> None:
        if self.nmt == INITIALISING:
            return
        if command == 0x01:
            self.enter(OPERATIONAL)
        elif command == 0x02:
            self.enter(STOPPED)
        elif command == 0x80:
            self.enter(PRE_OPERATIONAL)
        elif command == 0x81:
            self.before_reset(application=True)
            self.reset_application()
        elif command == 0x82:
            self.before_reset(application=False)
            self.reset_communication()

    def before_reset(self, application: bool) -> None:
        """Profile hook: an NMT reset is about to happen."""

    def enter(self, state: int) -> None:
        if state == self.nmt:
            return
        previous = self.nmt
        if state == STOPPED:
            self.before_stopped()
        self.nmt = state
        self._sdo = None if state == STOPPED else self._sdo
        if state == OPERATIONAL:
            for pdo in self.rpdos + self.tpdos:
                self._restart_pdo(pdo)
            self.check_events(self._clock())
        elif previous == OPERATIONAL:
            for pdo in self.rpdos:
                pdo.latched = None

    def before_stopped(self) -> None:
        """Profile hook: NMT stopped is about to be entered."""

    # -- SDO server -----------------------------------------------------------------------------
    def on_sdo(self, data: bytes) -> None:
        if self.nmt not in (PRE_OPERATIONAL, OPERATIONAL) or len(data) != 8:
            return
        ccs = data[0] >> 5
        index, sub = struct.unpack_from("<HB", data, 1)
        try:
            if ccs == 4:  # abort by the client
                self._sdo = None
                return
            if ccs == 1:
                self._initiate_download(data, index, sub)
            elif ccs == 0:
                self._download_segment(data)
            elif ccs == 2:
                self._initiate_upload(index, sub)
            elif ccs == 3:
                self._upload_segment(data)
            else:
                raise SdoAbort(ABORT_COMMAND, "block transfer not supported")
        except SdoAbort as abort:
            if self._sdo is not None and ccs in (0, 3):
                index, sub = self._sdo["index"], self._sdo["sub"]
            self._sdo = None
            self.send(0x580 + self.id, struct.pack("<BHBI", 0x80, index, sub, abort.code))
        self.check_events(self._clock())  # a write may have changed a TPDO's data

    def _respond(self, data: bytes) -> None:
        self.send(0x580 + self.id, data.ljust(8, b"\x00"))

    def _initiate_download(self, data: bytes, index: int, sub: int) -> None:
        self._sdo = None
        var = self.lookup(index, sub)
        if not var.writable:
            raise SdoAbort(ABORT_READ_ONLY)
        expedited, sized = data[0] & 0x02, data[0] & 0x01
        if expedited:
            payload = data[4:8 - ((data[0] >> 2) & 0x03)] if sized else data[4:8]
            if not sized and var.size is not None:
                payload = payload[:var.size]
            self.write(var, payload)
            self._respond(struct.pack("<BHB", 0x60, index, sub))
            return
        size = struct.unpack_from("<I", data, 4)[0] if sized else None
        if size is not None and var.size is not None and size != var.size:
            raise SdoAbort(ABORT_LENGTH)
        self._sdo = {"mode": "download", "index": index, "sub": sub, "var": var, "toggle": 0, "data": b"",
                     "size": size}
        self._respond(struct.pack("<BHB", 0x60, index, sub))

    def _download_segment(self, data: bytes) -> None:
        state = self._sdo
        if state is None or state["mode"] != "download":
            raise SdoAbort(ABORT_COMMAND)
        toggle = (data[0] >> 4) & 1
        if toggle != state["toggle"]:
            raise SdoAbort(ABORT_TOGGLE)
        state["data"] += data[1:8 - ((data[0] >> 1) & 0x07)]
        if state["size"] is not None and len(state["data"]) > state["size"]:
            raise SdoAbort(ABORT_LENGTH)
        if data[0] & 0x01:  # last segment
            if state["size"] is not None and len(state["data"]) != state["size"]:
                raise SdoAbort(ABORT_LENGTH)
            self.write(state["var"], state["data"])
            self._sdo = None
        else:
            state["toggle"] ^= 1
        self._respond(bytes([0x20 | toggle << 4]))

    def _initiate_upload(self, index: int, sub: int) -> None:
        self._sdo = None
        var = self.lookup(index, sub)
        if not var.readable:
            raise SdoAbort(ABORT_WRITE_ONLY)
        raw = var.encode()
        if 0 < len(raw) <= 4:
            self._respond(struct.pack("<BHB", 0x43 | (4 - len(raw)) << 2, index, sub) + raw)
            return
        self._sdo = {"mode": "upload", "index": index, "sub": sub, "raw": raw, "position": 0, "toggle": 0}
        self._respond(struct.pack("<BHBI", 0x41, index, sub, len(raw)))

    def _upload_segment(self, data: bytes) -> None:
        state = self._sdo
        if state is None or state["mode"] != "upload":
            raise SdoAbort(ABORT_COMMAND)
        toggle = (data[0] >> 4) & 1
        if toggle != state["toggle"]:
            raise SdoAbort(ABORT_TOGGLE)
        chunk = state["raw"][state["position"]:state["position"] + 7]
        state["position"] += len(chunk)
        last = state["position"] >= len(state["raw"])
        self._respond(bytes([toggle << 4 | (7 - len(chunk)) << 1 | int(last)]) + chunk)
        if last:
            self._sdo = None
        else:
            state["toggle"] ^= 1

    # -- dictionary access --------------------------------------------------------------------------
    def lookup(self, index: int, sub: int) -> od.Variable:
        obj = self.od.objects.get(index)
        if obj is None:
            raise SdoAbort(ABORT_NO_OBJECT)
        var = obj.subs.get(sub)
        if var is None:
            raise SdoAbort(ABORT_NO_SUB)
        return var

    def write(self, var: od.Variable, data: bytes) -> None:
        """A write from the bus (SDO or RPDO): length, range, the object's own rules, then stored."""
        if var.size is not None and len(data) != var.size:
            raise SdoAbort(ABORT_LENGTH)
        value = var.decode(data)
        if var.data_type == od.BOOLEAN and value not in (0, 1):
            raise SdoAbort(ABORT_VALUE)
        if var.high is not None and value > var.high:
            raise SdoAbort(ABORT_VALUE_HIGH)
        if var.low is not None and value < var.low:
            raise SdoAbort(ABORT_VALUE_LOW)
        self.validate(var, value)
        old = var.value
        var.value = value
        self.written(var, old)

    def validate(self, var: od.Variable, value) -> None:
        """The communication profile's rules for a write (subclasses add the device profile's)."""
        index, sub = var.index, var.sub
        if index == 0x1003 and sub == 0 and value != 0:
            raise SdoAbort(ABORT_VALUE, "only 0 may be written to 0x1003 sub 0")
        elif index == 0x1005:
            if value & 0x40000000:
                raise SdoAbort(ABORT_VALUE, "this node cannot produce SYNC")
            if value & 0x3FFFF800:
                raise SdoAbort(ABORT_VALUE, "29-bit SYNC COB-ID not supported")
        elif index == 0x1014:
            if value & 0x3FFFF800:
                raise SdoAbort(ABORT_VALUE, "29-bit EMCY COB-ID not supported")
            if not var.value & 0x80000000 and not value & 0x80000000 and (value ^ var.value) & 0x3FFFFFFF:
                raise SdoAbort(ABORT_VALUE, "EMCY COB-ID changed while valid")
        elif index == 0x1016 and sub:
            if value >> 24:
                raise SdoAbort(ABORT_VALUE, "bits 24..31 of a consumer heartbeat entry are reserved")
            node, time_ms = (value >> 16) & 0xFF, value & 0xFFFF
            if time_ms and 1 <= node <= 127:
                for other, entry in self.consumers.items():
                    if other != sub and entry.armed and entry.node == node:
                        raise SdoAbort(ABORT_INCOMPATIBLE, f"node {node} already monitored by sub {other}")
        elif 0x1400 <= index <= 0x15FF or 0x1800 <= index <= 0x19FF:
            self._validate_comm(var, value)
        elif 0x1600 <= index <= 0x17FF or 0x1A00 <= index <= 0x1BFF:
            self._validate_mapping(var, value)

    def written(self, var: od.Variable, old) -> None:
        """Side effects of a stored write (subclasses add the device profile's)."""
        index, sub = var.index, var.sub
        if index == 0x1003 and sub == 0:
            for other in self.od.objects[0x1003].subs.values():
                other.value = 0
        elif index == 0x1016 and sub:
            self._set_consumer(sub, var.value)
        elif index == 0x1017:
            self._schedule_heartbeat(self._clock())
        elif 0x1400 <= index <= 0x1BFF:
            pdo = self._pdo_of(index)
            if pdo is not None:
                was_valid = pdo.valid
                self._refresh_pdo(pdo)
                if pdo.valid and not was_valid:
                    self._restart_pdo(pdo)
                    if self.nmt == OPERATIONAL:
                        self.check_events(self._clock())
                elif not pdo.valid:
                    pdo.latched = None

    # -- PDO configuration --------------------------------------------------------------------------
    def _pdo_of(self, index: int) -> Pdo | None:
        for pdo in self.rpdos + self.tpdos:
            if index in (pdo.comm, pdo.mapping):
                return pdo
        return None

    def _refresh_pdo(self, pdo: Pdo) -> None:
        comm = self.od.objects[pdo.comm].subs
        pdo.cob_id = comm[1].value if 1 in comm else 0x80000000
        pdo.transmission = comm[2].value if 2 in comm else 255
        pdo.inhibit = comm[3].value if (pdo.kind == "T" and 3 in comm) else 0
        mapping = self.od.objects[pdo.mapping].subs
        pdo.entries = []
        for sub in range(1, mapping[0].value + 1):
            value = mapping[sub].value
            pdo.entries.append((value >> 16, (value >> 8) & 0xFF, value & 0xFF))

    def _restart_pdo(self, pdo: Pdo) -> None:
        pdo.sync_counter = 0
        pdo.last_sent = None
        pdo.last_time = -math.inf
        pdo.event_pending = pdo.kind == "T" and not pdo.synchronous
        pdo.latched = None
        pdo.length_error = 0

    def _validate_comm(self, var: od.Variable, value: int) -> None:
        pdo = self._pdo_of(var.index)
        if var.sub == 1:
            if value & 0x3FFFF800:
                raise SdoAbort(ABORT_VALUE, "29-bit CAN-IDs not supported (bits 11..29 must be 0)")
            if pdo.valid and not value & 0x80000000 and (value ^ pdo.cob_id) & 0x3FFFFFFF:
                raise SdoAbort(ABORT_VALUE, "the CAN-ID of a valid PDO cannot change")
            if not value & 0x80000000:
                can_id = value & 0x7FF
                if restricted_can_id(can_id):
                    raise SdoAbort(ABORT_VALUE, f"CAN-ID 0x{can_id:03X} not allowed for a PDO")
                for other in (self.rpdos if pdo.kind == "R" else self.tpdos):
                    if other is not pdo and other.valid and other.can_id == can_id:
                        raise SdoAbort(ABORT_VALUE, f"CAN-ID 0x{can_id:03X} used by PDO {other.number}")
        elif var.sub == 2:
            if not (value <= 240 or value in (254, 255)):
                raise SdoAbort(ABORT_VALUE, f"transmission type {value} not supported")
        elif var.sub == 3 and pdo.kind == "T" and pdo.valid:
            raise SdoAbort(ABORT_DEVICE_STATE, "inhibit time of a valid TPDO")

    def _validate_mapping(self, var: od.Variable, value: int) -> None:
        pdo = self._pdo_of(var.index)
        if pdo.valid:
            raise SdoAbort(ABORT_DEVICE_STATE, "mapping of a valid PDO")
        mapping = self.od.objects[pdo.mapping].subs
        if var.sub == 0:
            if value > MAX_MAPPED_ENTRIES or value > len(mapping) - 1:
                raise SdoAbort(ABORT_MAP_LENGTH, f"{value} entries")
            bits = 0
            for sub in range(1, value + 1):
                entry = mapping[sub].value
                if entry == 0:
                    raise SdoAbort(ABORT_CANNOT_MAP, f"entry {sub} is empty")
                bits += self.check_mappable(pdo.kind, entry)
            if bits > MAX_MAPPED_BITS:
                raise SdoAbort(ABORT_MAP_LENGTH, f"{bits} bits")
        else:
            if mapping[0].value != 0:
                raise SdoAbort(ABORT_DEVICE_STATE, "sub-index 0 of the mapping is not 0")
            if value != 0:
                self.check_mappable(pdo.kind, value)

    def check_mappable(self, kind: str, entry: int) -> int:
        """The entry's length in bits, or SdoAbort 0x06040041."""
        index, sub, bits = entry >> 16, (entry >> 8) & 0xFF, entry & 0xFF
        if kind == "R" and 0x0001 <= index <= 0x0007 and sub == 0 and index in self.od.dummies:
            if bits != 8 * od.type_size(index):
                raise SdoAbort(ABORT_CANNOT_MAP, "dummy entry of the wrong length")
            return bits
        obj = self.od.objects.get(index)
        var = obj.subs.get(sub) if obj else None
        if var is None or not var.pdo_mapping or var.bits == 0:
            raise SdoAbort(ABORT_CANNOT_MAP, f"0x{index:04X} sub {sub} cannot be mapped")
        if (kind == "R" and not var.writable) or (kind == "T" and not var.readable):
            raise SdoAbort(ABORT_CANNOT_MAP, f"0x{index:04X} sub {sub} cannot be mapped in this direction")
        if bits != var.bits:
            raise SdoAbort(ABORT_CANNOT_MAP, f"0x{index:04X} sub {sub} has {var.bits} bits, not {bits}")
        return bits

    # -- PDO run time -----------------------------------------------------------------------------
    def on_frame(self, can_id: int, data: bytes) -> bool:
        """An RPDO (when operational); True when the frame was one of this node's."""
        if self.nmt != OPERATIONAL:
            return False
        for pdo in self.rpdos:
            if pdo.valid and pdo.can_id == can_id:
                self._receive_rpdo(pdo, data)
                return True
        return False

    def _receive_rpdo(self, pdo: Pdo, data: bytes) -> None:
        need = pdo.length
        if len(data) < need:
            if pdo.length_error != EMCY_PDO_SHORT:
                pdo.length_error = EMCY_PDO_SHORT
                self.emcy(EMCY_PDO_SHORT, self.od.get(0x1001) | 0x11)
            return
        if len(data) > need:
            if pdo.length_error != EMCY_PDO_LONG:
                pdo.length_error = EMCY_PDO_LONG
                self.emcy(EMCY_PDO_LONG, self.od.get(0x1001) | 0x11)
        else:
            pdo.length_error = 0
        data = data[:need]
        if pdo.synchronous:
            pdo.latched = data
        else:
            self._apply_rpdo(pdo, data)
            self.check_events(self._clock())

    def _apply_rpdo(self, pdo: Pdo, data: bytes) -> None:
        offset = 0
        for index, sub, bits in pdo.entries:
            size = bits // 8
            chunk = data[offset:offset + size]
            offset += size
            if 0x0001 <= index <= 0x0007:
                continue  # dummy
            try:
                self.write(self.od.var(index, sub), chunk)
            except SdoAbort:
                pass  # a value the object refuses is not taken (an RPDO cannot answer)

    def on_sync(self, length: int) -> list:
        """This node's part of a SYNC (operational): the TPDOs due, with the values of their
        non-plant objects as they are now; then the synchronous RPDOs' latched data written."""
        if length > 1:
            if not self.sync_length_error:
                self.sync_length_error = True
                self.emcy(EMCY_SYNC_LENGTH, self.od.get(0x1001) | 0x11)
            return []
        if self.nmt != OPERATIONAL:
            return []
        due = []
        for pdo in self.tpdos:
            if not pdo.valid or not pdo.synchronous:
                continue
            if pdo.transmission:
                pdo.sync_counter += 1
                if pdo.sync_counter < pdo.transmission:
                    continue
                pdo.sync_counter = 0
            snapshot = {(i, s): self.od.get(i, s) for i, s, _ in pdo.entries
                        if (i, s) not in self.plant_objects}
            due.append((pdo, snapshot))
        for pdo in self.rpdos:
            if pdo.valid and pdo.latched is not None:
                data, pdo.latched = pdo.latched, None
                self._apply_rpdo(pdo, data)
        return due

    plant_objects: frozenset = frozenset()

    def send_sync_tpdos(self, due: list, now: float) -> None:
        """The TPDOs of a SYNC, sent once the plant's sample of that SYNC is in the dictionary."""
        if self.nmt != OPERATIONAL:
            return
        for pdo, snapshot in due:
            if not pdo.valid:
                continue
            data = self._pack(pdo, snapshot)
            if pdo.transmission == 0 and data == pdo.last_sent:
                continue
            pdo.last_sent, pdo.last_time = data, now
            self.send(pdo.can_id, data)

    def _pack(self, pdo: Pdo, snapshot: dict | None = None) -> bytes:
        out = b""
        for index, sub, _ in pdo.entries:
            var = self.od.var(index, sub)
            value = snapshot.get((index, sub), var.value) if snapshot else var.value
            out += var.encode(value)
        return out

    def event_allowed(self, pdo: Pdo) -> bool:
        return True

    def check_events(self, now: float) -> None:
        """Event-driven TPDOs whose data changed (or that are due once), inhibit time permitting."""
        if self.nmt != OPERATIONAL:
            return
        for pdo in self.tpdos:
            if not pdo.valid or pdo.synchronous or not self.event_allowed(pdo):
                pdo.event_pending = False
                continue
            data = self._pack(pdo)
            if data == pdo.last_sent and not pdo.event_pending:
                continue
            if now - pdo.last_time < pdo.inhibit * 1e-4:
                pdo.event_pending = True
                continue
            pdo.event_pending = False
            pdo.last_sent, pdo.last_time = data, now
            self.send(pdo.can_id, data)

    # -- heartbeat --------------------------------------------------------------------------------
    def _schedule_heartbeat(self, now: float) -> None:
        period = self.od.get(0x1017)
        self._hb_next = now + period / 1000.0 if period else None

    def _set_consumer(self, sub: int, value: int) -> None:
        old = self.consumers.get(sub)
        self.consumers[sub] = Consumer(node=(value >> 16) & 0xFF, time_ms=value & 0xFFFF)
        if old is not None and old.timed_out:
            self._heartbeat_cause_check(old.node)

    def on_heartbeat(self, node: int, state: int, now: float) -> None:
        if node == self.id or self.nmt == INITIALISING:
            return
        for entry in self.consumers.values():
            if entry.armed and entry.node == node:
                entry.deadline = now + entry.time_ms / 1000.0
                if entry.timed_out:
                    entry.timed_out = False
                    self._heartbeat_cause_check(node)

    def _heartbeat_cause_check(self, node: int) -> None:
        """The heartbeat cause of ``node`` is gone unless another entry still reports it."""
        if any(e.timed_out and e.node == node for e in self.consumers.values()):
            return
        self.causes.discard(("heartbeat", node))
        if not any(c[0] == "heartbeat" for c in self.causes) and not self.error_latched(EMCY_HEARTBEAT):
            self.clear_error(EMCY_HEARTBEAT)

    def tick(self, now: float) -> None:
        if self.nmt == INITIALISING:
            return
        if self._hb_next is not None and now >= self._hb_next:
            self.send(0x700 + self.id, bytes([self.nmt]))
            period = self.od.get(0x1017) / 1000.0
            self._hb_next += period
            if self._hb_next <= now:
                self._hb_next = now + period
        lost = False
        for entry in list(self.consumers.values()):
            if entry.armed and entry.deadline is not None and now > entry.deadline:
                entry.deadline = None
                entry.timed_out = True
                self.heartbeat_lost(entry.node)
                lost = True
        if self.nmt == OPERATIONAL and (lost or any(p.event_pending for p in self.tpdos)):
            self.check_events(now)

    def next_timer(self) -> float | None:
        times = [self._hb_next] if self._hb_next is not None else []
        times += [e.deadline for e in self.consumers.values() if e.armed and e.deadline is not None]
        if self.nmt == OPERATIONAL:
            times += [p.last_time + p.inhibit * 1e-4 for p in self.tpdos if p.event_pending]
        return min(times) if times else None

    def heartbeat_lost(self, node: int) -> None:
        """A heartbeat event: the profile's reaction, EMCY 0x8130, then 0x1029's NMT reaction."""
        self.causes.add(("heartbeat", node))
        self.communication_error(EMCY_HEARTBEAT)
        self.raise_error(EMCY_HEARTBEAT, 0x10)
        behaviour = self.od.get(0x1029, 1) if 0x1029 in self.od else 0
        if behaviour == 0 and self.nmt == OPERATIONAL:
            self.enter(PRE_OPERATIONAL)
        elif behaviour == 2:
            self.enter(STOPPED)

    def communication_error(self, code: int) -> None:
        """Profile hook: the device profile's reaction to a communication error."""

    # -- for tests ------------------------------------------------------------------------------
    @property
    def nmt_name(self) -> str:
        return NMT_NAMES[self.nmt]


__all__ = ["Node", "Pdo", "SdoAbort", "restricted_can_id", "NMT_NAMES", "INITIALISING", "STOPPED",
           "OPERATIONAL",
           "PRE_OPERATIONAL"]
