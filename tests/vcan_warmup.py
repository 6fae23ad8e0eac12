"""Prepare a vcan guest run on the host: build the FMUs into the shared folder, compile every
numba kernel the guest's processes call (for this host's CPU, as the host's own tests do), make
the repository's compiled kernels visible where the guest's numba looks for them, write the CPU
key the guest must claim to load them, and compute the tests' reference paths, which need no
bus (tests/reference/hil_references.py).

The guest runs under TCG with ``-cpu max``, which emulates every instruction numba's code for
this host uses (AVX2, FMA, BMI), so kernels compiled here run there unchanged; numba keys its
cache on the CPU's name and features, so the guest claims this host's (``NUMBA_CPU_NAME``,
``NUMBA_CPU_FEATURES``, from ``cpu.json``) and loads them instead of compiling for minutes.
On a host with instructions TCG lacks (AVX-512: tests/guest_plugin.py) the plugin runs this
with ``NUMBA_CPU_NAME=generic`` and a ``NUMBA_CACHE_DIR`` of the guest's own instead, so the
kernels compiled here are generic x86-64 ones where the guest looks for them.
The FMUs carry their own kernels (fmus/build.py), unpacked into the writable share. The
repository is read-only in the guest, so numba skips its in-tree cache there and looks in its
user-wide one under ``$XDG_CACHE_HOME/numba``: the repository's cache files are copied there.

Run: python -m tests.vcan_warmup SHARE (with the host's own environment).
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import threading
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def numba_cpu_key() -> dict[str, str]:
    """The CPU name and features numba compiles for here, as its cache keys on them."""
    from numba.core.registry import cpu_target

    _, name, features = cpu_target.target_context.codegen().magic_tuple()
    return {"NUMBA_CPU_NAME": name, "NUMBA_CPU_FEATURES": features}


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
    (share_path / "cpu.json").write_text(json.dumps(numba_cpu_key()))
    if os.environ.get("COFLEX_REFERENCE_DIR"):
        write_all(Path(os.environ["COFLEX_REFERENCE_DIR"]))


if __name__ == "__main__":
    main(sys.argv[1])
