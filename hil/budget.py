"""Worst-case bus load of a protocol: frames per control cycle and their transmission time.

Classic CAN frames: the worst-case length with bit stuffing of Davis, Burns, Bril and
Lukkien, "Controller Area Network (CAN) schedulability analysis: refuted, revisited and
revised", Real-Time Systems 35 (2007), eq. (1): 8 s + g + 13 + floor((g + 8 s - 1) / 4)
bits for s data bytes, g = 34 (11-bit identifier) or 54 (29-bit), interframe space included.

CAN FD frames (ISO 11898-1:2015 layout, bit-rate switch on): the arbitration phase and the
end of frame at the nominal bit rate, the data phase (ESI, DLC, data, stuff count, CRC with
its fixed stuff bits) at the data bit rate, dynamic stuffing bounded by one bit per four.
"""

from __future__ import annotations

from dataclasses import dataclass

from .protocol import Protocol

FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)


def classic_frame_bits(data_bytes: int, extended: bool = False) -> int:
    """Worst-case length in bits of a classic CAN data frame, interframe space included."""
    if not 0 <= data_bytes <= 8:
        raise ValueError(f"data_bytes = {data_bytes}: a classic CAN frame holds 0 to 8 bytes")
    g = 54 if extended else 34
    return 8 * data_bytes + g + 13 + (g + 8 * data_bytes - 1) // 4


def fd_frame_bits(data_bytes: int, extended: bool = False) -> tuple[int, int]:
    """Worst-case (nominal-rate bits, data-rate bits) of a CAN FD frame with bit-rate switch."""
    if data_bytes not in FD_LENGTHS:
        raise ValueError(f"data_bytes = {data_bytes}: a CAN FD frame holds one of {FD_LENGTHS} bytes")
    # SOF, identifier, RRS/SRR, IDE, FDF, res, BRS
    arbitration = 1 + 11 + 1 + 1 + 1 + 1 + 1 + (19 if extended else 0)
    arbitration += (arbitration - 1) // 4
    crc = 17 if data_bytes <= 16 else 21
    dynamic = 1 + 4 + 8 * data_bytes  # ESI, DLC, data
    data_phase = dynamic + dynamic // 4 + 4 + crc + -(-(4 + crc) // 4)  # + stuff count, CRC, fixed stuff bits
    tail = 1 + 1 + 1 + 7 + 3  # CRC delimiter, ACK slot and delimiter, EOF, interframe space
    return arbitration + tail, data_phase


def frame_time(data_bytes: int, bitrate: float, fd: bool = False, data_bitrate: float | None = None,
               extended: bool = False) -> float:
    """Worst-case transmission time of one frame, in seconds."""
    if fd:
        nominal, data = fd_frame_bits(data_bytes, extended)
        return nominal / bitrate + data / (data_bitrate or bitrate)
    return classic_frame_bits(data_bytes, extended) / bitrate


@dataclass(frozen=True)
class BudgetRow:
    message: str
    data_bytes: int
    per_second: float
    bus_time_per_second: float


@dataclass(frozen=True)
class Budget:
    """The protocol's worst-case load at one control rate and bus configuration."""

    rate: float
    bitrate: float
    data_bitrate: float | None
    fd: bool
    frames_per_cycle: int
    cycle_bus_time: float
    load: float
    rows: tuple[BudgetRow, ...]

    def table(self) -> str:
        lines = [f"{'message':<20} {'bytes':>5} {'frames/s':>9} {'load %':>7}"]
        for r in self.rows:
            lines.append(f"{r.message:<20} {r.data_bytes:>5} {r.per_second:>9.1f} {100 * r.bus_time_per_second:>7.2f}")
        bus = f"CAN FD {self.bitrate / 1e6:g}/{(self.data_bitrate or self.bitrate) / 1e6:g} Mbit/s" if self.fd \
            else f"CAN {self.bitrate / 1e6:g} Mbit/s"
        lines.append(f"{self.frames_per_cycle} frames per cycle at {self.rate:g} Hz on {bus}: "
                     f"{1e6 * self.cycle_bus_time:.0f} us of {1e6 / self.rate:.0f} us per cycle; "
                     f"worst-case load {100 * self.load:.1f} % (with the periodic frames)")
        return "\n".join(lines)


def can_budget(protocol: Protocol, rate: float, bitrate: float = 1e6, fd: bool | None = None,
               data_bitrate: float | None = None) -> Budget:
    """Worst-case load of ``protocol`` at a control rate of ``rate`` Hz: every per-cycle frame
    once per cycle, every periodic frame at its DBC cycle time; event frames are not counted."""
    if not rate > 0:
        raise ValueError(f"rate = {rate!r} Hz: must be > 0")
    if not bitrate > 0:
        raise ValueError(f"bitrate = {bitrate!r} bit/s: must be > 0")
    fd = protocol.fd if fd is None else fd
    if protocol.fd and not fd:
        raise ValueError(f"{protocol.path.name} has CAN FD frames: its load needs fd = True")
    if fd and data_bitrate is None:
        data_bitrate = 5e6
    rows = []
    frames = 0
    cycle_time = 0.0
    for message in protocol.database.messages:
        kind = protocol.send_type(message)
        if kind == "per_cycle":
            per_second = rate
            frames += 1
        elif kind == "periodic" and message.cycle_time:
            per_second = 1000.0 / message.cycle_time
        else:
            continue
        length = message.length if not fd else min(n for n in FD_LENGTHS if n >= message.length)
        t = frame_time(length, bitrate, fd and message.is_fd, data_bitrate, message.is_extended_frame)
        if kind == "per_cycle":
            cycle_time += t
        rows.append(BudgetRow(message.name, length, per_second, per_second * t))
    load = sum(r.bus_time_per_second for r in rows)
    return Budget(rate, bitrate, data_bitrate if fd else None, fd, frames, cycle_time, load, tuple(rows))
