"""Compile numba's kernels once, before pytest-xdist's workers start (tests/conftest.py), so
that two workers (and the vcan guest's preparation) never compile the same kernels side by
side: ``repository`` runs a few steps of each setting's direct loop (the plant's and the
controller's kernels of this checkout, cached next to their sources), ``fmu NAME`` builds one
FMU (the kernels of the bundle both FMUs carry are compiled once per content and kept:
fmus/build.py, so the second FMU's build waits for the first's). Cold, on this 2-core machine:
about 125 s for the repository and 141 s for the FMUs' bundle, side by side (the warm-up's wall
time 145 s; 167 s when each FMU compiled its own, docs/benchmarks.md); a few seconds once cached.

Run: python -m tests.warm repository | python -m tests.warm fmu NAME FOLDER
"""

from __future__ import annotations

import sys
from pathlib import Path


def repository() -> None:
    from coflex.closed_loop import run_scenario

    for setting in ("paper", "testbed"):
        for implementation in ("compiled", "python"):
            result = run_scenario("adaptive", setting, stop_time=0.02, implementation=implementation)
            assert result.error is None, result.error


def fmu(name: str, folder: str) -> None:
    from coflex.fmus.build import build_fmu

    build_fmu(name, Path(folder))


JOBS = (("repository",), ("fmu", "Plant"), ("fmu", "Controller"))

if __name__ == "__main__":
    if sys.argv[1] == "repository":
        repository()
    else:
        fmu(sys.argv[2], sys.argv[3])
