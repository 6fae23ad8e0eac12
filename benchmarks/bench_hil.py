"""HIL cycle latency: SYNC sent to torques sent, adapter plus Controller.fmu, against the
drive emulator on python-can's virtual bus (one process, the emulator in a thread).

Prints median, 99th percentile and maximum over the cycles, split into the wait for the
sensor frames (SYNC to the last of them: the emulator's answer) and the adapter's own work
(decode, Controller.fmu step, encode and send the torques). Two runs: real time (cycles
paced at the period, the emulator's plant following the wall clock) and lockstep (cycles
back to back). Python's thread switch interval is set to 50 us: both ends share one
interpreter here, which a real testbed does not.

Run: python benchmarks/bench_hil.py [--cycles 10000] [--rate 500] [--protocol classic|fd]
"""

from __future__ import annotations

import argparse
import gc
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np


def measure(fmu: Path, protocol_name: str, clock: str, cycles: int, rate: float, mode: str) -> dict:
    from hil import AdapterSettings, DriveEmulator, HilAdapter, Protocol, open_bus

    protocol = Protocol.load(protocol_name)
    channel = f"bench-{clock}"
    buses = [open_bus("virtual", channel, fd=protocol.fd) for _ in range(2)]
    emulator = DriveEmulator(buses[0], protocol, clock=clock, period=1.0 / rate,
                             watchdog_timeout=0.1 if clock == "realtime" else None)
    stop = threading.Event()
    thread = threading.Thread(target=emulator.serve, kwargs={"stop": stop}, daemon=True)
    thread.start()
    settings = AdapterSettings(period=1.0 / rate, clock=clock, max_missed=cycles)
    adapter = HilAdapter(buses[1], protocol, fmu, {"mode": mode, "sample_period": 1.0 / rate}, settings)
    start = time.perf_counter()
    run = adapter.run(cycles=cycles)
    wall = time.perf_counter() - start
    stop.set()
    thread.join()
    for bus in buses:
        bus.shutdown()
    table = run.table
    latency = table["latency"][np.isfinite(table["latency"])] * 1e6
    wait = table["sensor_wait"][np.isfinite(table["sensor_wait"])] * 1e6
    own = latency - wait[: len(latency)]
    return {"clock": clock, "summary": run.summary, "wall": wall, "latency": latency, "wait": wait, "own": own}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cycles", type=int, default=10_000)
    parser.add_argument("--rate", type=float, default=500.0)
    parser.add_argument("--protocol", default="classic")
    parser.add_argument("--mode", default="fixed",
                        help="controller mode (default fixed: at 500 Hz the adaptive run leaves the path after "
                             "a few seconds, see README)")
    args = parser.parse_args()
    gc.disable()  # pythonfmu 0.7 and the cyclic collector (README); also keeps GC pauses out
    sys.setswitchinterval(5e-5)
    from fmus.build import build_fmus

    fmu = build_fmus(Path(tempfile.mkdtemp()) / "fmus")["Controller"]
    print(f"{args.cycles} cycles at {args.rate:g} Hz, protocol {args.protocol}, controller {args.mode}, "
          "python-can virtual bus")
    print(f"{'clock':<9} {'stop':<15} {'misses':>6} | {'latency median / p99 / max (us)':>32} | "
          f"{'sensor wait median / p99':>25} | {'adapter own median / p99':>25}")
    for clock in ("realtime", "lockstep"):
        r = measure(fmu, args.protocol, clock, args.cycles, args.rate, args.mode)
        lat, wait, own = r["latency"], r["wait"], r["own"]
        print(f"{clock:<9} {r['summary'].stop_reason:<15} {r['summary'].deadline_misses:>6} | "
              f"{np.median(lat):>9.0f} / {np.percentile(lat, 99):>6.0f} / {lat.max():>7.0f}       | "
              f"{np.median(wait):>12.0f} / {np.percentile(wait, 99):>6.0f}   | "
              f"{np.median(own):>12.0f} / {np.percentile(own, 99):>6.0f}")
    sys.stdout.flush()
    os._exit(0)  # pythonfmu: no interpreter finalization (README)


if __name__ == "__main__":
    main()
