"""Worst-case load of the CiA 402 layout, per bus: the SYNC, every drive's RPDOs and TPDOs and
the amplifier's TPDOs once per control cycle, and the heartbeats at their periods; classic CAN
frames at worst-case stuffing (:func:`hil.budget.classic_frame_bits`)."""

from __future__ import annotations

from ..budget import Budget, BudgetRow, frame_time
from . import profile
from .description import Amplifier, BusDescription


def cia402_budget(description: BusDescription, rate: float, drive_tpdos=profile.DRIVE_TPDOS,
                  drive_rpdos=profile.DRIVE_RPDOS, amplifier_tpdos=profile.AMPLIFIER_TPDOS) -> dict[str, Budget]:
    """The load of each bus of ``description`` at a control rate of ``rate`` Hz (the PDO layouts
    are the link's unless given)."""
    if not rate > 0:
        raise ValueError(f"rate = {rate!r} Hz: must be > 0")
    budgets = {}
    for name, bus in description.buses.items():
        nodes = description.nodes_on(name)
        drives = [n for n in nodes if not isinstance(n, Amplifier)]
        amplifiers = [n for n in nodes if isinstance(n, Amplifier)]
        per_cycle = [("SYNC", 0, 1)]
        per_cycle += [(f"RPDO{n} (per drive)", profile.pdo_bytes(e), len(drives)) for n, e in drive_rpdos]
        per_cycle += [(f"TPDO{n} (per drive)", profile.pdo_bytes(e), len(drives)) for n, e in drive_tpdos]
        per_cycle += [(f"amplifier TPDO{n}", profile.pdo_bytes(e), len(amplifiers)) for n, e in amplifier_tpdos]
        beat = description.heartbeat
        periodic = [("heartbeat (nodes)", 1, len(nodes) * 1000.0 / beat.drive_ms),
                    ("heartbeat (master)", 1, 1000.0 / beat.master_ms)]
        rows, frames, cycle_time = [], 0, 0.0
        for label, size, count in per_cycle:
            if count:
                t = frame_time(size, bus.bitrate)
                rows.append(BudgetRow(label, size, count * rate, count * rate * t))
                frames += count
                cycle_time += count * t
        for label, size, per_second in periodic:
            rows.append(BudgetRow(label, size, per_second, per_second * frame_time(size, bus.bitrate)))
        load = sum(r.bus_time_per_second for r in rows)
        budgets[name] = Budget(rate, bus.bitrate, None, False, frames, cycle_time, load, tuple(rows))
    return budgets
