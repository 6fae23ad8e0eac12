"""numba's reference counts as plain increments (plant.jit, COFLEX_NUMBA_REFCOUNTS): the same
plant to the bit, the same allocations all freed, atomic operations gone from numba's runtime,
refused once that runtime has started, and where coflex run takes them (what an FMU's worker
process gets: tests/test_standalone.py)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

# 300 steps of a testbed plant (friction, delay: both integrators run), its final state and
# numba's allocation counts (NUMBA_NRT_STATS), and whether numba's runtime counts atomically
_STEPS = r"""
import json, sys
import numpy as np
from coflex.plant import ActuatorModel, Plant, default_parameters
from numba.core.runtime.nrt import rtsys

plant = Plant(default_parameters(), ActuatorModel.testbed())
signals = np.empty(28)
for k in range(300):
    plant.step(0.002, 0.3 * np.sin(0.05 * k + np.arange(6)))
    plant.signals(signals)
stats = rtsys.get_allocation_stats()
print(json.dumps({"state": plant.get_state().to_array().tobytes().hex(), "signals": signals.tobytes().hex(),
                  "allocated": stats.alloc, "freed": stats.free, "meminfos": [stats.mi_alloc, stats.mi_free],
                  "atomic": "atomicrmw" in rtsys.library.get_llvm_str(), "counters": plant.counters}))
"""


def _steps(refcounts: str) -> dict:
    completed = subprocess.run([sys.executable, "-c", _STEPS], cwd=ROOT, capture_output=True, text=True, timeout=600,
                               env={**os.environ, "NUMBA_NRT_STATS": "1", "COFLEX_NUMBA_REFCOUNTS": refcounts})
    assert completed.returncode == 0, completed.stderr[-3000:]
    return json.loads(completed.stdout.strip().splitlines()[-1])


def test_single_thread_counts_step_the_plant_to_the_bit_and_free_every_allocation():
    atomic, plain = _steps("atomic"), _steps("single-thread")
    assert atomic["atomic"] and not plain["atomic"]
    assert plain["counters"]["rhs_evaluations"] > 600  # both integrators ran: the counts were exercised
    assert plain["state"] == atomic["state"] and plain["signals"] == atomic["signals"]
    assert plain["allocated"] == atomic["allocated"] > 5_000  # about 30 a step: the states it returns among them
    assert plain["freed"] == atomic["freed"] and plain["meminfos"] == atomic["meminfos"]
    assert plain["allocated"] - plain["freed"] < 100  # what the plant still holds: nothing leaks per step


def test_a_bad_value_is_refused_by_name_and_a_started_runtime_keeps_its_counts():
    bad = subprocess.run([sys.executable, "-c", "import coflex.plant"], cwd=ROOT, capture_output=True, text=True,
                         timeout=300, env={**os.environ, "COFLEX_NUMBA_REFCOUNTS": "sometimes"})
    assert bad.returncode != 0
    assert "COFLEX_NUMBA_REFCOUNTS='sometimes': expected one of ('atomic', 'single-thread')" in bad.stderr
    late = subprocess.run([sys.executable, "-c", (
        "import numpy as np\n"
        "from coflex.plant import Plant\n"
        "from coflex.plant.jit import use_single_thread_refcounts\n"
        "from numba.core.runtime.nrt import rtsys\n"
        "Plant().step(0.002, np.zeros(6))\n"
        "print(use_single_thread_refcounts(), 'atomicrmw' in rtsys.library.get_llvm_str())\n")],
        cwd=ROOT, capture_output=True, text=True, timeout=300, env={**os.environ, "COFLEX_NUMBA_REFCOUNTS": "atomic"})
    assert late.returncode == 0, late.stderr[-3000:]
    assert late.stdout.split() == ["False", "True"]


# coflex run in a process of its own, or beside another thread (as under a test runner or in
# a notebook); then what numba's runtime counts with
_RUN = r"""
import sys, threading
from coflex.cli import main
from numba.core.runtime.nrt import rtsys

if sys.argv[2] == "beside a thread":
    threading.Thread(target=threading.Event().wait, daemon=True).start()
assert main(["run", "--scenario", "fixed", "--setting", "paper", "--stop-time", "0.02", "--out", sys.argv[1],
             "--quiet"]) == 0
print("atomic" if "atomicrmw" in rtsys.library.get_llvm_str() else "single-thread")
"""


def test_coflex_run_counts_in_one_thread_only_as_a_process_of_its_own(tmp_path):
    environment = {k: v for k, v in os.environ.items() if k != "COFLEX_NUMBA_REFCOUNTS"}
    found = {}
    for where in ("alone", "beside a thread"):
        completed = subprocess.run([sys.executable, "-c", _RUN, str(tmp_path / where.replace(" ", "_")), where],
                                   cwd=ROOT, capture_output=True, text=True, timeout=900, env=environment)
        assert completed.returncode == 0, completed.stderr[-3000:]
        found[where] = completed.stdout.split()[-1]
    assert found == {"alone": "single-thread", "beside a thread": "atomic"}
