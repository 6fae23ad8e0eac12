"""Prepare a vcan guest run on the host: build the FMUs into the shared folder, compile every
numba kernel the guest's processes call (as the host's own tests do), make the repository's
compiled kernels visible where the guest's numba looks for them, and compute the tests' reference
paths, which need no bus (tests/reference/hil_references.py).

The guest (user-mode Linux) runs its processes on this host's CPU, so numba there keys its cache
on the same CPU name and features and loads the kernels compiled here. The FMUs carry their own
kernels (fmus/build.py), unpacked into the writable share. The repository is read-only in the
guest, so numba skips its in-tree cache there and looks in its user-wide one under
``$XDG_CACHE_HOME/numba``: the repository's cache files are copied there.

Run: python -m tests.vcan_warmup SHARE (with the host's own environment).
"""

from __future__ import annotations

import os
import shutil
import sys
import threading
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def copy_repository_kernels(user_cache: Path) -> int:
    """The repository's in-tree numba cache files, copied to the layout of numba's user-wide
    cache under ``user_cache`` (one folder per source folder, named from its path); returns
    how many."""
    from numba.core.caching import _CacheLocator  # numba's own layout of the user-wide cache

    count = 0
    for cached in sorted(ROOT.glob("*/__pycache__/*.nb[ic]")):
        source_dir = cached.parent.parent
        target = user_cache / _CacheLocator.get_suitable_cache_subpath(str(source_dir / "any.py"))
        target.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(cached, target / cached.name)
        count += 1
    return count


def main(share: str) -> None:
    from coflex.controller import Controller, Measurements
    from coflex.fmus.build import build_fmus
    from coflex.hil import AdapterSettings, DriveEmulator, HilAdapter, Protocol, open_bus

    from coflex.closed_loop import scenario_config
    from tests.reference.hil_references import write_all

    share_path = Path(share)
    fmus = build_fmus(share_path / "fmus")
    unpacked = share_path / "cache" / "coflex" / "fmus"  # where the guest's XDG_CACHE_HOME has them
    protocol = Protocol.load("classic")
    for implementation in ("python", "compiled"):  # the rig's and `coflex hil`'s (compiled by default)
        buses = [open_bus("virtual", f"warmup-{implementation}") for _ in range(2)]
        emulator = DriveEmulator(buses[0], protocol)
        stop = threading.Event()
        thread = threading.Thread(target=emulator.serve, kwargs={"stop": stop}, daemon=True)
        thread.start()
        run = HilAdapter(buses[1], protocol, fmus["Controller"], {"mode": "adaptive", "implementation": implementation},
                         AdapterSettings(clock="lockstep"), cache=unpacked).run(cycles=3)
        stop.set()
        thread.join()
        for bus in buses:
            bus.shutdown()
        assert run.summary.stop_reason == "completed", run.summary.text()
    out = emulator.plant.outputs()
    Controller(scenario_config("adaptive")).step(Measurements(out.theta, out.omega, out.strain, out.payload_pose,
                                                              out.payload_rate))
    copy_repository_kernels(share_path / "cache" / "numba")
    if os.environ.get("COFLEX_REFERENCE_DIR"):
        write_all(Path(os.environ["COFLEX_REFERENCE_DIR"]))


if __name__ == "__main__":
    main(sys.argv[1])
