"""The master side's Python cost of one control cycle: the CiA 402 link against the DBC protocol,
per frame and per cycle, in one run (no bus: what the adapter's own code costs).

DBC (hil/coflex.dbc): the SYNC frame built, each sensor frame decoded by cantools and range
checked (``Protocol.decode`` and ``out_of_range``, as the adapter does), each torque frame
encoded with its counter and CRC. CiA 402 (the testbed's bus description): one SYNC per bus, the
14 TPDOs decoded as the master does (``struct`` from its COB-ID table, into SI units), the six
RPDOs packed; beside it, one TPDO decoded through the canopen library's PDO map, the way the
link does not. Medians of repeats of many cycles.

Run: python benchmarks/bench_cia402.py [--repeats 7] [--cycles 2000]
"""

from __future__ import annotations

import argparse
import statistics
import struct
import time

import can
import canopen
import numpy as np
from coflex.hil import Protocol
from coflex.hil.cia402 import profile as p
from coflex.hil.cia402.description import BusDescription
from coflex.hil.cia402.master import Cia402Master


def _median_us(run, repeats: int, count: int) -> float:
    walls = []
    for _ in range(repeats):
        start = time.perf_counter()
        run()
        walls.append(time.perf_counter() - start)
    return statistics.median(walls) / count * 1e6


def dbc_costs(repeats: int, cycles: int) -> dict[str, float]:
    protocol = Protocol.load("classic")
    values = {s.name: 0.0 for m in protocol.sensor_messages for s in m.signals}
    values.update({"enabled": 1, "fault": 0})
    sensors = [protocol.frame(m, {s.name: values.get(s.name, 0.0) for s in m.signals}, counter=0)
               for m in protocol.sensor_messages]
    torques = {n: 0.5 for m in protocol.torque_messages for n in (s.name for s in m.signals) if n.startswith("tau_")}

    def decode():
        for _ in range(cycles):
            for frame in sensors:
                message, decoded = protocol.decode(frame)
                protocol.out_of_range(message, decoded)

    def encode():
        for k in range(cycles):
            for message in protocol.torque_messages:
                protocol.frame(message, torques, counter=k)

    def cycle():
        for k in range(cycles):
            protocol.frame(protocol.sync, counter=k)
            for frame in sensors:
                message, decoded = protocol.decode(frame)
                protocol.out_of_range(message, decoded)
            for message in protocol.torque_messages:
                protocol.frame(message, torques, counter=k)

    return {"frames in": len(sensors), "frames out": 1 + len(protocol.torque_messages),
            "decode per frame": _median_us(decode, repeats, cycles * len(sensors)),
            "encode per frame": _median_us(encode, repeats, cycles * len(protocol.torque_messages)),
            "cycle": _median_us(cycle, repeats, cycles)}


class _NoBus(can.BusABC):
    """A bus that takes frames and drops them (the send itself is not what is measured)."""

    def __init__(self):
        super().__init__(channel="none")

    def send(self, msg, timeout=None):
        pass

    def _recv_internal(self, timeout):
        return None, False


def cia402_costs(repeats: int, cycles: int) -> dict[str, float]:
    description = BusDescription.load()
    buses = {name: _NoBus() for name in description.buses}
    master = Cia402Master(buses, description)
    frames = []
    for (bus, cob_id), (what, _) in master._expected.items():
        data = struct.pack("<ii", 123456, -789) if what == "position" else \
            struct.pack("<Hh", 0x0237, 15) if what == "status" else struct.pack("<hhhh", 10, -20, 30, -40)
        frames.append((bus, cob_id, data))

    def decode():  # each frame as canopen's notifier thread hands it over, then the cycle's set decoded
        for _ in range(cycles):
            for frame in frames:
                master._on_tpdo(*frame)
            master._close_cycle(1.0)

    units = [100, -200, 300, -400, 500, -600]
    words = [p.Command.ENABLE_OPERATION] * 6

    def encode():
        for _ in range(cycles):
            master.command(units, words)

    def cycle():
        for _ in range(cycles):
            master._open_cycle()
            for frame in frames:
                master._on_tpdo(*frame)
            master._close_cycle(1.0)
            master.command(units, words)

    # the library's own decoding of one TPDO (position and velocity actual)
    node = canopen.RemoteNode(1, str(description.drives[0].eds))
    buses["library"] = _NoBus()
    network = canopen.Network(buses["library"])
    network.add_node(node)
    pdo = node.tpdo[1]
    pdo.clear()
    pdo.add_variable(p.POSITION_ACTUAL)
    pdo.add_variable(p.VELOCITY_ACTUAL)
    data = struct.pack("<ii", 123456, -789)

    def library():
        for _ in range(cycles):
            pdo.on_message(0x181, data, 0.0)
            _ = pdo[0].raw * 1.0, pdo[1].raw * 1.0

    costs = {"frames in": len(frames), "frames out": len(description.buses) + 6,
             "decode per frame": _median_us(decode, repeats, cycles * len(frames)),
             "encode per frame": _median_us(encode, repeats, cycles * 6),
             "cycle": _median_us(cycle, repeats, cycles),
             "canopen library decode per TPDO": _median_us(library, repeats, cycles)}
    for bus in buses.values():
        bus.shutdown()
    return costs


def emulator_costs(repeats: int, cycles: int) -> dict[str, float]:
    """The emulator's side of a lockstep cycle, brought up by the master over virtual buses and
    then fed directly: a SYNC per bus (the plant's step, the sample, 14 TPDOs out), 6 RPDOs in."""
    from coflex.hil.cia402.emulator import Cia402Emulator
    from coflex.plant import ActuatorModel, Plant, default_parameters

    description = BusDescription.load()
    channels = {name: f"bench-emulator-{name}" for name in description.buses}
    pairs = [{n: can.Bus(interface="virtual", channel=c) for n, c in channels.items()} for _ in range(2)]
    # the drives latch each torque at the next SYNC: the one period of delay is all the plant has
    emulator = Cia402Emulator(pairs[0], description,
                              plant=Plant(default_parameters(modes_per_beam=2), ActuatorModel(delay=0.002)))
    master = Cia402Master(pairs[1], description)
    emulator.start()
    master.connect()
    master.configure(0.002)
    master.enable()
    master.disconnect()
    emulator.stop()
    for side in emulator.sides.values():
        side.network.bus = _NoBus()
    commands = [(drive, emulator._pdos(drive.node, p.RPDO_COMMUNICATION, p.RPDO_MAPPING)[0],
                 struct.pack("<Hh", p.Command.ENABLE_OPERATION, 10 * drive.spec.joint)) for drive in emulator.drives]
    sides = list(emulator.sides.values())

    def cycle():
        for _ in range(cycles):
            for side in sides:
                emulator._on_sync(side)
            for drive, pdo, data in commands:
                emulator._on_rpdo(drive, pdo, data)

    torques = np.zeros(6)
    start = emulator.plant.get_state()

    def plant():
        emulator.plant.set_state(start)
        for _ in range(cycles):
            emulator.twin.step(emulator.period, torques)

    plant_step = _median_us(plant, repeats, cycles)
    emulator.twin.step = lambda dt, tau: None  # the emulator's own code alone
    costs = {"cycle": _median_us(cycle, repeats, cycles), "plant step": plant_step}
    for bus in (*pairs[0].values(), *pairs[1].values(), *(side.network.bus for side in sides)):
        bus.shutdown()
    return costs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--cycles", type=int, default=2000)
    args = parser.parse_args()
    dbc = dbc_costs(args.repeats, args.cycles)
    cia402 = cia402_costs(args.repeats, args.cycles)
    print(f"master side, Python only (medians of {args.repeats} x {args.cycles} cycles)")
    print(f"{'':<36} {'DBC':>10} {'CiA 402':>10}")
    for key in ("frames in", "frames out"):
        print(f"  {key:<34} {dbc[key]:>10d} {cia402[key]:>10d}")
    for key in ("decode per frame", "encode per frame", "cycle"):
        print(f"  {key + ' (us)':<34} {dbc[key]:>10.1f} {cia402[key]:>10.1f}")
    print(f"  {'canopen library decode per TPDO (us)':<34} {'':>10} {cia402['canopen library decode per TPDO']:>10.1f}")
    emulator = emulator_costs(args.repeats, max(args.cycles // 4, 1))
    print(f"emulator side of a CiA 402 lockstep cycle, Python only (2 SYNCs in, 14 TPDOs out, 6 RPDOs in): "
          f"{emulator['cycle']:.0f} us, and the plant's step {emulator['plant step']:.0f} us")
    print(f"  CiA 402 / DBC per cycle: x{cia402['cycle'] / dbc['cycle']:.2f}; at 500 Hz the CiA 402 cycle's own "
          f"code takes {cia402['cycle'] / 2000:.1%} of the 2 ms period (before the controller's step)")


if __name__ == "__main__":
    main()
