"""The testbed's CAN protocol, read from its DBC file with cantools.

The DBC is the single description of every frame: identifiers, layout, scaling, units and
ranges. This module adds what a DBC cannot say: which frames carry the controller's signals
(the testbed.md names ``tau_n``, ``theta_n``, ``omega_n``, ``strain_k``), the cycle counters,
the torque frames' CRC, clamping to the signal range before encoding, and range checks after
decoding.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import can
import cantools
from cantools.database.can import Message

from ..plant.signals import ANGLES, RATES, STRAINS, TORQUES
from .errors import HilError

PROTOCOLS = {
    "classic": Path(__file__).with_name("coflex.dbc"),
    "fd": Path(__file__).with_name("coflex_fd.dbc"),
}
SENSOR_SIGNALS = tuple(s.name for s in ANGLES + RATES + STRAINS)
TORQUE_SIGNALS = tuple(s.name for s in TORQUES)
CONTROLLER_NODE = "CTRL"

# values of the DBC's value tables, used by the adapter and the emulator
DRIVE_STATES = {"boot": 0, "ready": 1, "enabled": 2, "fault": 3}
DRIVE_COMMANDS = {"disable": 0, "enable": 1, "reset_fault": 2}
FAULT_CODES = {"none": 0, "watchdog": 1, "checksum": 2, "stale_command": 3, "emergency_stop": 4,
               "overcurrent": 5, "encoder": 6, "supply": 7}
CRC8_SAE_J1850 = {"poly": 0x1D, "init": 0xFF, "xorout": 0xFF}  # SAE J1850, not reflected


def _crc8_table(poly: int) -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ poly) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


_CRC8_TABLE = _crc8_table(CRC8_SAE_J1850["poly"])


def crc8_sae_j1850(data: bytes | bytearray) -> int:
    """CRC-8 SAE J1850, table-driven: a fifth of crccheck's time per torque frame, which
    counts in the control cycle (tests check it against crccheck)."""
    register = CRC8_SAE_J1850["init"]
    for byte in data:
        register = _CRC8_TABLE[register ^ byte]
    return register ^ CRC8_SAE_J1850["xorout"]


class ProtocolError(HilError, ValueError):
    """A DBC that lacks what the adapter needs, or a value that cannot be encoded."""


@dataclass(frozen=True)
class Clamped:
    """A value that was outside its signal's range and was sent as the nearest limit."""

    message: str
    signal: str
    value: float
    sent: float


class Protocol:
    """One variant of the protocol (classic CAN or CAN FD), seen by both ends of the bus."""

    def __init__(self, path: Path | str):
        self.path = Path(path)
        database = cantools.database.load_file(str(self.path))
        if not isinstance(database, cantools.database.can.Database):
            raise ProtocolError(f"{self.path}: not a CAN database (a DBC)")
        self.database = database
        self._by_id = {m.frame_id: m for m in self.database.messages}
        self.fd = any(m.is_fd for m in self.database.messages)
        names = {m.name: m for m in self.database.messages}
        required = ("SYNC", "EMERGENCY_STOP", "DRIVE_COMMAND", "HEARTBEAT_CTRL")
        missing = [n for n in required if n not in names]
        if missing:
            raise ProtocolError(f"{self.path}: messages {missing} missing; a coflex DBC needs {list(required)}")
        self.sync = names["SYNC"]
        self.emergency_stop = names["EMERGENCY_STOP"]
        self.drive_command = names["DRIVE_COMMAND"]
        self.heartbeat = names["HEARTBEAT_CTRL"]
        self.status_messages = tuple(m for m in self.database.messages if m.name.startswith("STATUS_"))
        self.fault_messages = tuple(m for m in self.database.messages if m.name.startswith("DRIVE_FAULT_"))
        self.per_cycle = tuple(m for m in self.database.messages if self.send_type(m) == "per_cycle")
        self.torque_messages = tuple(m for m in self.per_cycle if m.senders == [CONTROLLER_NODE]
                                     and m is not self.sync)
        self.sensor_messages = tuple(m for m in self.per_cycle if CONTROLLER_NODE not in m.senders)
        self.signal_message: dict[str, Message] = {}
        for message in self.torque_messages + self.sensor_messages:
            for signal in message.signals:
                if signal.name in TORQUE_SIGNALS + SENSOR_SIGNALS:
                    self.signal_message[signal.name] = message
        absent = [n for n in TORQUE_SIGNALS + SENSOR_SIGNALS if n not in self.signal_message]
        if absent:
            raise ProtocolError(f"{self.path}: signals {absent} are in no per-cycle frame")
        for message in self.torque_messages + self.sensor_messages + (self.sync,):
            if "cycle_counter" not in [s.name for s in message.signals]:
                raise ProtocolError(f"{self.path}: {message.name} has no cycle_counter signal")
        for message in self.torque_messages:
            checksum = message.get_signal_by_name("checksum") if "checksum" in \
                [s.name for s in message.signals] else None
            if checksum is None or checksum.length != 8 or checksum.start != 8 * (message.length - 1):
                raise ProtocolError(f"{self.path}: {message.name} needs an 8-bit checksum signal in its last byte")
        # the node whose frame says each drive unit's state, and the sensor frames it sends
        self.nodes = sorted({n for m in self.sensor_messages for n in m.senders})
        # what a receiver accepts of each ranged signal: one half raw step of tolerance, since
        # the limits themselves are exactly representable only to it
        self._accepted = {m.frame_id: tuple((g.name, g.minimum - 0.5 * abs(g.scale), g.maximum + 0.5 * abs(g.scale))
                                            for g in m.signals if g.minimum is not None and g.maximum is not None)
                          for m in self.database.messages}

    @classmethod
    def load(cls, variant: str | Path = "classic") -> Protocol:
        """``"classic"`` (CAN, 500 Hz), ``"fd"`` (CAN FD, 1 kHz) or the path of another DBC."""
        if isinstance(variant, str) and variant in PROTOCOLS:
            return cls(PROTOCOLS[variant])
        path = Path(variant)
        if not path.exists():
            raise ProtocolError(f"protocol {str(variant)!r}: expected one of {sorted(PROTOCOLS)} or a DBC file")
        return cls(path)

    # -- lookups -------------------------------------------------------------------------
    def message(self, name: str) -> Message:
        return self.database.get_message_by_name(name)

    def by_id(self, frame_id: int) -> Message | None:
        return self._by_id.get(frame_id)

    @staticmethod
    def send_type(message: Message) -> str:
        """``per_cycle`` (once per control cycle), ``periodic`` (its own cycle time) or ``event``."""
        attribute = message.dbc.attributes.get("CoflexSendType") if message.dbc else None
        return str(attribute.value) if attribute is not None else "event"

    @staticmethod
    def counter_modulus(message: Message) -> int:
        return 1 << message.get_signal_by_name("cycle_counter").length

    # -- encoding ------------------------------------------------------------------------
    def encode(self, message: Message, values: Mapping[str, float], counter: int | None = None,
               clamped: list[Clamped] | None = None) -> bytes:
        """The frame's data: every value clamped to its signal's range (cantools' encoder
        would raise instead), the counter wrapped to the counter's width, the CRC filled in."""
        data: dict[str, float] = {}
        for signal in message.signals:
            name = signal.name
            if name == "checksum":
                data[name] = 0
                continue
            if name == "cycle_counter":
                if counter is None:
                    raise ProtocolError(f"{message.name}: a cycle counter is needed")
                data[name] = counter % (1 << signal.length)
                continue
            try:
                value = float(values[name])
            except KeyError:
                raise ProtocolError(f"{message.name}: no value for signal {name!r}") from None
            if not math.isfinite(value):
                raise ProtocolError(f"{message.name}.{name} = {value!r}: only finite values can be sent")
            low = -math.inf if signal.minimum is None else signal.minimum  # None: no limit on that side
            high = math.inf if signal.maximum is None else signal.maximum
            if value < low or value > high:
                sent = min(max(value, low), high)
                if clamped is not None:
                    clamped.append(Clamped(message.name, name, value, sent))
                value = sent
            data[name] = value
        payload = bytearray(message.encode(data, strict=False))
        if message in self.torque_messages:
            payload[-1] = self.checksum(message.frame_id, payload)
        return bytes(payload)

    def frame(self, message: Message, values: Mapping[str, float] | None = None, counter: int | None = None,
              clamped: list[Clamped] | None = None) -> can.Message:
        """A python-can message ready to send (FD with bit-rate switch in the FD variant)."""
        return can.Message(arbitration_id=message.frame_id, is_extended_id=message.is_extended_frame,
                           data=self.encode(message, values or {}, counter, clamped), is_fd=message.is_fd,
                           bitrate_switch=message.is_fd, is_rx=False)

    @staticmethod
    def checksum(frame_id: int, data: bytes | bytearray) -> int:
        """CRC-8 SAE J1850 over the identifier (two bytes, little-endian) and every data byte
        but the last, which holds the result."""
        return crc8_sae_j1850(frame_id.to_bytes(2, "little") + bytes(data[:-1]))

    def checksum_ok(self, frame_id: int, data: bytes | bytearray) -> bool:
        return len(data) > 0 and data[-1] == self.checksum(frame_id, data)

    # -- decoding ------------------------------------------------------------------------
    def decode(self, frame: can.Message) -> tuple[Message, dict] | None:
        """The message and its physical values, or None for a frame this protocol does not know."""
        message = self._by_id.get(frame.arbitration_id)
        if message is None or frame.is_error_frame or frame.is_remote_frame:
            return None
        if len(frame.data) != message.length:
            raise ProtocolError(f"{message.name}: {len(frame.data)} data bytes, expected {message.length}")
        return message, message.decode_simple(bytes(frame.data), decode_choices=False)

    def out_of_range(self, message: Message, values: Mapping[str, float]) -> list[str]:
        """``signal = value (allowed [min, max])`` for each decoded value outside its range."""
        bad = []
        for name, low, high in self._accepted[message.frame_id]:
            value = values.get(name)
            if value is not None and not low <= value <= high:
                signal = message.get_signal_by_name(name)
                bad.append(f"{message.name}.{name} = {value:g} {signal.unit or ''}".rstrip()
                           + f" (allowed [{signal.minimum:g}, {signal.maximum:g}])")
        return bad
