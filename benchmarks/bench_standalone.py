"""Standalone FMUs on both paths: in process (the build environment) and out of process (a
worker per instance, COFLEX_FMU_PROCESS=out): FMU sizes, the first and a later
fmi2Instantiate in one process, and the 22 s adaptive co-simulation through both FMUs
(per-step cost and real-time factor, medians of the repeats).

    python benchmarks/bench_standalone.py [--repeats 3] [--stop-time 22]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from coflex.fmus.build import build_fmus
from coflex.fmus.master import extracted

_RUN = r"""
import json, sys, time
from pathlib import Path
from fmpy import read_model_description
from fmpy.fmi2 import FMU2Slave
from coflex.fmus.master import CoSimulation

fmus = {n: Path(p) for n, p in json.loads(sys.argv[1]).items()}
folder = sys.argv[2]
description = read_model_description(folder)
times = []
for _ in range(2):  # the first instantiate in this process, then a later one
    start = time.perf_counter()
    slave = FMU2Slave(guid=description.guid, unzipDirectory=folder,
                      modelIdentifier=description.coSimulation.modelIdentifier, instanceName="bench")
    slave.instantiate()
    times.append(time.perf_counter() - start)
    slave.freeInstance()
simulation = CoSimulation(fmus, parameters={"Controller": {"mode": "adaptive"}}, cache=Path(sys.argv[3]))
start = time.perf_counter()
simulation.run(float(sys.argv[4]))
elapsed = time.perf_counter() - start
simulation.terminate()
print(json.dumps({"first": times[0], "later": times[1], "run": elapsed}))
"""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--stop-time", type=float, default=22.0)
    args = parser.parse_args()
    out = Path(tempfile.mkdtemp(prefix="bench_standalone_"))
    fmus = build_fmus(out, standalone=True)
    cache = Path.home() / ".cache" / "coflex" / "fmus"
    folders = {name: extracted(path, cache) for name, path in fmus.items()}
    for name, path in fmus.items():
        print(f"{name}.fmu: {path.stat().st_size / 1e6:.1f} MB "
              f"({sum(p.stat().st_size for p in folders[name].rglob('*') if p.is_file()) / 1e6:.0f} MB unpacked)")
    steps = round(args.stop_time / 0.002)
    root = Path(__file__).resolve().parent.parent
    for path_name, mode in (("in process", "in"), ("out of process", "out")):
        found = []
        for _ in range(args.repeats):
            done = subprocess.run([sys.executable, "-c", _RUN, json.dumps({k: str(v) for k, v in fmus.items()}),
                                   str(folders["Plant"]), str(cache), str(args.stop_time)], cwd=root,
                                  env={**os.environ, "COFLEX_FMU_PROCESS": mode}, capture_output=True, text=True,
                                  check=True)
            found.append(json.loads(done.stdout.strip().splitlines()[-1]))
        run = statistics.median(f["run"] for f in found)
        print(f"{path_name}: Plant fmi2Instantiate first {statistics.median(f['first'] for f in found) * 1e3:.0f} ms, "
              f"later {statistics.median(f['later'] for f in found) * 1e3:.0f} ms; the {args.stop_time:g} s adaptive "
              f"co-simulation {run:.2f} s: {run / steps * 1e6:.1f} us per step, {args.stop_time / run:.1f}x real time")


if __name__ == "__main__":
    main()
