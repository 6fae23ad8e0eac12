"""HIL cycle latency: SYNC sent to torques sent, adapter plus Controller.fmu, against the
drive emulator.

Prints median, 99th percentile and maximum over the cycles, split into the wait for the
sensor frames (SYNC to the last of them decoded: the emulator's answer and the bus) and the
adapter's own work (the Controller.fmu step, encoding and sending the torques). The adapter
paces its cycles at the period. Runs (``--runs``, each
``BUS[@CHANNEL]:CLOCK:qos|noqos[:thread|process]``): the emulator on python-can's virtual bus,
on SocketCAN (``socketcan@vcan0``, where the kernel has vcan) or on udp_multicast; on the
real-time clock (the plant follows the wall clock) or lockstep (one period per cycle); with
the adapter's PM QoS request (its default) or without; in a thread of this interpreter (the
default on virtual and SocketCAN) or as ``coflex emulate`` in a process of its own (the
default on udp_multicast). Reference figures come first, each paced the same way:
Controller.fmu's doStep alone (this machine's own jitter on a fixed part of the work), the
cycle's frames alone between two threads on the virtual bus (the floor that thread wake-ups
and the bus set before either end does any work); then the wire time a real bus would add.

Run: python benchmarks/bench_hil.py [--cycles 10000] [--rate 500] [--protocol classic|fd]
[--implementation compiled|python]
"""

from __future__ import annotations

import argparse
import random
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from coflex.controller.config import IMPLEMENTATIONS


@dataclass(frozen=True)
class Run:
    """One ``--runs`` item: ``BUS[@CHANNEL]:CLOCK:qos|noqos[:thread|process]``."""

    bus: str
    channel: str | None
    clock: str
    pm_qos: bool
    emulator_process: bool

    @classmethod
    def parse(cls, spec: str) -> Run:
        parts = spec.split(":")
        if len(parts) not in (3, 4) or parts[1] not in ("realtime", "lockstep") or parts[2] not in ("qos", "noqos") \
                or (len(parts) == 4 and parts[3] not in ("thread", "process")):
            raise SystemExit(f"--runs item {spec!r}: expected BUS[@CHANNEL]:realtime|lockstep:qos|noqos"
                             "[:thread|process], e.g. virtual:realtime:qos or socketcan@vcan0:lockstep:qos")
        bus, _, channel = parts[0].partition("@")
        if bus == "socketcan" and not channel:
            raise SystemExit(f"--runs item {spec!r}: SocketCAN needs a channel, e.g. socketcan@vcan0")
        process = parts[3] == "process" if len(parts) == 4 else bus == "udp_multicast"
        if bus == "virtual" and process:
            raise SystemExit(f"--runs item {spec!r}: python-can's virtual bus does not leave its process")
        return cls(bus, channel or None, parts[1], parts[2] == "qos", process)

    @property
    def label(self) -> str:
        where = f"{self.bus}@{self.channel}" if self.bus == "socketcan" else self.bus
        return where + (" (proc)" if self.emulator_process and self.bus != "udp_multicast" else "")


def measure(fmu: Path, protocol_name: str, spec: Run, cycles: int, rate: float, parameters: dict) -> dict:
    """One run of ``cycles`` against the emulator, in a thread of this interpreter or as
    ``coflex emulate`` in its own process."""
    from coflex.hil import AdapterSettings, DriveEmulator, HilAdapter, Protocol, open_bus
    from coflex.hil.realtime import LatencySettings

    protocol = Protocol.load(protocol_name)
    # a drive watchdog of 0.1 s and no stop on misses: the benchmark counts the misses
    watchdog_cycles = max(3, round(0.1 * rate))
    process = thread = None
    channel = spec.channel or (f"bench-{spec.clock}-{spec.pm_qos}" if spec.bus == "virtual" else
                               f"239.74.{random.randint(0, 255)}.{random.randint(1, 254)}")
    if not spec.emulator_process:
        emulator_bus = open_bus(spec.bus, channel, fd=protocol.fd)
        emulator = DriveEmulator(emulator_bus, protocol, clock=spec.clock, period=1.0 / rate,
                                 watchdog_timeout=watchdog_cycles / rate if spec.clock == "realtime" else None)
        stop = threading.Event()
        thread = threading.Thread(target=emulator.serve, kwargs={"stop": stop}, daemon=True)
        thread.start()
    else:  # the adapter waits for its nodes to report ready: imports and the plant's kernels first
        process = subprocess.Popen([sys.executable, "-m", "coflex.cli", "emulate", "--interface", spec.bus,
                                    "--channel", channel, "--protocol", protocol_name, "--rate", str(rate),
                                    "--clock", spec.clock, "--watchdog-cycles", str(watchdog_cycles),
                                    "--idle-timeout", "5", "--quiet"])
    bus = open_bus(spec.bus, channel, fd=protocol.fd)
    settings = AdapterSettings(period=1.0 / rate, clock="realtime", max_missed=cycles, ready_timeout=300.0,
                               latency=LatencySettings(pm_qos=spec.pm_qos))
    adapter = HilAdapter(bus, protocol, fmu, {**parameters, "sample_period": 1.0 / rate}, settings)
    run = adapter.run(cycles=cycles)
    if thread is not None:
        stop.set()
        thread.join()
        emulator_bus.shutdown()
    if process is not None:
        try:
            process.wait(timeout=30)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()
    bus.shutdown()
    table = run.table
    latency = table["latency"][np.isfinite(table["latency"])] * 1e6
    wait = table["sensor_wait"][np.isfinite(table["sensor_wait"])] * 1e6
    own = latency - wait[: len(latency)]
    return {"summary": run.summary, "latency": latency, "wait": wait, "own": own}


def paced(rate: float, cycles: int, work) -> np.ndarray:
    """``work()`` once per period, paced as the adapter paces its cycles (sleep, then spin the
    last 0.2 ms), with PM QoS; us per call."""
    from coflex.hil.realtime import LatencyTuning

    times = np.empty(cycles)
    with LatencyTuning():
        start = time.perf_counter()
        for k in range(cycles):
            target = start + k / rate
            while time.perf_counter() < target - 2e-4:
                time.sleep(1e-4)
            while time.perf_counter() < target:
                pass
            t = time.perf_counter()
            work()
            times[k] = time.perf_counter() - t
    return times * 1e6


def reference(fmu: Path, rate: float, cycles: int, parameters: dict) -> np.ndarray:
    """Controller.fmu's doStep alone, paced like the loop: the machine's own jitter on a fixed
    piece of the cycle's work (us per step)."""
    from coflex.hil.controller_link import ControllerLink
    from coflex.plant.testbed import INITIAL_JOINT_ANGLES_DEG

    link = ControllerLink(fmu, 1.0 / rate, {**parameters, "sample_period": 1.0 / rate})
    sensors = np.zeros(20)
    sensors[:6] = np.radians([INITIAL_JOINT_ANGLES_DEG[n] for n in range(1, 7)])
    times = paced(rate, cycles, lambda: link.step(sensors))
    link.close()
    return times


def bus_floor(protocol_name: str, rate: float, cycles: int) -> np.ndarray:
    """The cycle's frames alone between two threads on python-can's virtual bus, paced like
    the loop: SYNC out, the protocol's sensor frames back from a thread that answers with
    frames made beforehand, the torque frames out; no decoding, no controller, no plant. What
    this machine's thread wake-ups and the bus cost before either end does any work (us)."""
    import can
    from coflex.hil import Protocol, open_bus

    protocol = Protocol.load(protocol_name)
    channel = f"bench-floor-{random.randint(0, 1 << 30)}"
    adapter_bus, drive_bus = open_bus("virtual", channel, fd=protocol.fd), open_bus("virtual", channel, fd=protocol.fd)

    def frames(messages):
        return [can.Message(arbitration_id=m.frame_id, data=bytes(m.length), is_fd=m.is_fd,
                            is_extended_id=m.is_extended_frame) for m in messages]

    sync, sensors, torques = frames([protocol.sync])[0], frames(protocol.sensor_messages), frames(protocol.torque_messages)
    done = threading.Event()

    def answer():
        while not done.is_set():
            frame = drive_bus.recv(0.1)
            if frame is not None and frame.arbitration_id == sync.arbitration_id:
                for sensor in sensors:
                    drive_bus.send(sensor)

    def cycle():
        adapter_bus.send(sync)
        for _ in sensors:
            adapter_bus.recv(1.0)
        for torque in torques:
            adapter_bus.send(torque)

    thread = threading.Thread(target=answer, daemon=True)
    thread.start()
    times = paced(rate, cycles, cycle)
    done.set()
    thread.join()
    adapter_bus.shutdown()
    drive_bus.shutdown()
    return times


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cycles", type=int, default=10_000)
    parser.add_argument("--rate", type=float, default=500.0)
    parser.add_argument("--protocol", default="classic")
    parser.add_argument("--mode", default="fixed",
                        help="controller mode (default fixed: at 500 Hz the adaptive run leaves the path after "
                             "a few seconds, see README)")
    parser.add_argument("--implementation", default="compiled", choices=IMPLEMENTATIONS,
                        help="the controller's implementation in the runs (default compiled, as coflex hil)")
    parser.add_argument("--runs", default="virtual:realtime:qos,virtual:lockstep:qos,virtual:realtime:noqos,"
                                          "udp_multicast:realtime:qos",
                        help="comma-separated BUS[@CHANNEL]:CLOCK:qos|noqos[:thread|process] (default: these "
                             "four; socketcan@vcan0:realtime:qos where the kernel has vcan)")
    args = parser.parse_args()
    runs = [Run.parse(item) for item in args.runs.split(",")]
    from coflex.fmus.build import build_fmus

    fmu = build_fmus(Path(tempfile.mkdtemp()) / "fmus")["Controller"]
    from coflex.hil import Protocol, can_budget

    protocol = Protocol.load(args.protocol)
    wire = can_budget(protocol, args.rate, 1e6, fd=protocol.fd).cycle_bus_time * 1e6
    parameters = {"mode": args.mode, "implementation": args.implementation}
    print(f"{args.cycles} cycles at {args.rate:g} Hz, protocol {args.protocol}, controller {args.mode} "
          f"({args.implementation}); the adapter paced at the period")
    for implementation in IMPLEMENTATIONS:
        step = reference(fmu, args.rate, min(args.cycles, 5000), {**parameters, "implementation": implementation})
        print(f"this machine: Controller.fmu doStep alone ({implementation}), paced the same way: median "
              f"{np.median(step):.0f} us, p99 {np.percentile(step, 99):.0f} us "
              f"(p99/median {np.percentile(step, 99) / np.median(step):.2f})")
    floor = bus_floor(args.protocol, args.rate, min(args.cycles, 5000))
    print(f"this machine: the cycle's frames alone between two threads on the virtual bus, paced the same way "
          f"(no decoding, controller or plant): median {np.median(floor):.0f} us, p99 "
          f"{np.percentile(floor, 99):.0f} us")
    print(f"on a real bus the cycle's frames alone take up to {wire:.0f} us of wire time "
          f"({protocol.path.name}, worst case, bit stuffing included); the virtual bus has none")
    print(f"{'bus':<16} {'emulator':<9} {'PM QoS':<7} {'stop':<10} {'misses':>6} | "
          f"{'latency median / p99 / max (us)':>32} | {'sensor wait median / p99':>25} | "
          f"{'adapter own median / p99':>25}")
    for spec in runs:
        r = measure(fmu, args.protocol, spec, args.cycles, args.rate, parameters)
        lat, wait, own = r["latency"], r["wait"], r["own"]
        qos = r["summary"].latency_tuning.get("pm_qos", "off")
        qos = "on" if qos.startswith("cpu_dma") else "off" if qos == "off" else "refused"
        print(f"{spec.label:<16} {spec.clock:<9} {qos:<7} {r['summary'].stop_reason:<10} "
              f"{r['summary'].deadline_misses:>6} | "
              f"{np.median(lat):>9.0f} / {np.percentile(lat, 99):>6.0f} / {lat.max():>7.0f}       | "
              f"{np.median(wait):>12.0f} / {np.percentile(wait, 99):>6.0f}   | "
              f"{np.median(own):>12.0f} / {np.percentile(own, 99):>6.0f}", flush=True)


if __name__ == "__main__":
    main()
