"""Prepare a vcan guest run on the host: build the FMUs into the shared folder and compile
every numba kernel the guest's tests call, into ``NUMBA_CACHE_DIR`` (for the generic CPU that
``NUMBA_CPU_NAME`` names), so that the emulated guest loads them instead of compiling; and
the tests' reference paths, which need no bus, into ``COFLEX_REFERENCE_DIR``
(tests/reference/hil_references.py).

Run: python -m tests.vcan_warmup FMU_DIR (with the environment the guest will get).
"""

from __future__ import annotations

import os
import sys
import threading
from pathlib import Path


def main(fmu_dir: str) -> None:
    from coflex.controller import Controller, Measurements
    from coflex.fmus.build import build_fmus
    from coflex.hil import AdapterSettings, DriveEmulator, HilAdapter, Protocol, open_bus

    from coflex.closed_loop import scenario_config
    from tests.reference.hil_references import write_all

    fmus = build_fmus(Path(fmu_dir))
    protocol = Protocol.load("classic")
    for implementation in ("python", "compiled"):  # the rig's and `coflex hil`'s (compiled by default)
        buses = [open_bus("virtual", f"warmup-{implementation}") for _ in range(2)]
        emulator = DriveEmulator(buses[0], protocol)
        stop = threading.Event()
        thread = threading.Thread(target=emulator.serve, kwargs={"stop": stop}, daemon=True)
        thread.start()
        run = HilAdapter(buses[1], protocol, fmus["Controller"], {"mode": "adaptive", "implementation": implementation},
                         AdapterSettings(clock="lockstep")).run(cycles=3)
        stop.set()
        thread.join()
        for bus in buses:
            bus.shutdown()
        assert run.summary.stop_reason == "completed", run.summary.text()
    out = emulator.plant.outputs()
    Controller(scenario_config("adaptive")).step(Measurements(out.theta, out.omega, out.strain, out.payload_pose,
                                                              out.payload_rate))
    if os.environ.get("COFLEX_REFERENCE_DIR"):
        write_all(Path(os.environ["COFLEX_REFERENCE_DIR"]))


if __name__ == "__main__":
    main(sys.argv[1])
