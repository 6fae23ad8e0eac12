"""Standalone FMUs on both paths: in process (the build environment) and out of process (a
worker per instance, COFLEX_FMU_PROCESS=out), the latter as built (set calls pipelined,
fmi2DoStep's reply carrying the outputs: one round trip per step and FMU; the worker moved
onto the waiting host thread's CPU), with COFLEX_FMU_PIPELINE=off (every fmi2 call waits for
its reply: how the worker path began, six round trips per step) and with COFLEX_FMU_FOLLOW=off
(the worker wherever the kernel puts it, as before). Printed: FMU sizes; the
round trip of the socket pair itself (a C echo over wire.h's frames, no FMU; its ends wherever
the kernel puts them, then both on one CPU) beside the same exchange through shared memory with
futex wake-ups (the transport the worker does not use); one fmi2GetReal of one variable; the
first and a later fmi2Instantiate; the 22 s adaptive co-simulation through both FMUs in coflex run's paper
setting (per-step cost, real-time factor, and the CPU time per step of the host and its
workers together, which a loaded machine's waiting for a core does not inflate). Medians of
the repeats; the paths' runs interleave in each repeat, so that a shared machine's load falls
on all of them alike (their ratios matter more than the figures).

    python benchmarks/bench_standalone.py [--repeats 3] [--stop-time 22] [--fmus DIR]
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
from coflex.fmus.native import compiler

from coflex.run import RunSettings, component_parameters

ROOT = Path(__file__).resolve().parent.parent
PATHS = {  # name: the host's environment
    "in process": {"COFLEX_FMU_PROCESS": "in"},
    "out, every call waits": {"COFLEX_FMU_PROCESS": "out", "COFLEX_FMU_PIPELINE": "off"},
    "out, pipelined": {"COFLEX_FMU_PROCESS": "out", "COFLEX_FMU_PIPELINE": "on"},
    "out, pipelined, not following": {"COFLEX_FMU_PROCESS": "out", "COFLEX_FMU_PIPELINE": "on",
                                      "COFLEX_FMU_FOLLOW": "off"},
}
# the co-simulation: the 22 s adaptive scenario in coflex run's paper setting (bench_fmus.py's;
# before the worker followed its host's CPU, this benchmark ran the controller's defaults, which
# estimate the payload's pose with the observer instead of reading it)
SCENARIO = component_parameters("adaptive", RunSettings(), "paper")

# one process, one end of a socket pair each: the parent sends a request frame of a step's
# size, the child answers with a reply frame, as loader.c and worker.c do
_ECHO = r"""
#define _GNU_SOURCE
#include <stdio.h>
#include <stdlib.h>
#include <sys/wait.h>
#include <time.h>
#include <unistd.h>
#include "wire.h"

static double now(void) { struct timespec t; clock_gettime(CLOCK_MONOTONIC, &t); return t.tv_sec + 1e-9 * t.tv_nsec; }

int main(int argc, char **argv)
{
    int trips = atoi(argv[1]), pair[2];
    if (socketpair(AF_UNIX, SOCK_STREAM, 0, pair) != 0) return 1;
    Buffer request = {0}, reply = {0}, body = {0};
    Inbox inbox = {0};
    pid_t child = fork();
    if (child == 0) {
        close(pair[0]);
        put_u32(&reply, FRAME_REPLY);
        put_i32(&reply, 0);
        for (int k = 0; k < 24; k++) put_f64(&reply, k); /* a step's outputs */
        while (receive_frame(pair[1], &inbox, &body) == 0) send_frame(pair[1], &reply);
        _exit(0);
    }
    close(pair[1]);
    put_u32(&request, OP_DO_STEP);
    for (int k = 0; k < 8; k++) put_f64(&request, k);
    double start = now();
    for (int k = 0; k < trips; k++) {
        if (send_frame(pair[0], &request) != 0 || receive_frame(pair[0], &inbox, &body) != 0) return 1;
    }
    printf("%.9f\n", (now() - start) / trips);
    close(pair[0]);
    waitpid(child, NULL, 0);
    return 0;
}
"""

# the same exchange without a socket: the request and the reply copied through shared memory, each
# side asleep on a futex until the other bumps its sequence number (what a shared-memory transport
# would cost per round trip; the worker keeps the socket, whose end of file tells each side that
# the other is gone)
_FUTEX_ECHO = r"""
#define _GNU_SOURCE
#include <linux/futex.h>
#include <stdatomic.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/mman.h>
#include <sys/syscall.h>
#include <sys/wait.h>
#include <time.h>
#include <unistd.h>

typedef struct { _Atomic unsigned request, reply; double in[8], out[24]; } Shared;

static double now(void) { struct timespec t; clock_gettime(CLOCK_MONOTONIC, &t); return t.tv_sec + 1e-9 * t.tv_nsec; }
static void wake(_Atomic unsigned *word) { syscall(SYS_futex, word, FUTEX_WAKE, 1, NULL, NULL, 0); }
static void wait_for(_Atomic unsigned *word, unsigned value)
{
    unsigned seen;
    while ((seen = atomic_load(word)) != value) syscall(SYS_futex, word, FUTEX_WAIT, seen, NULL, NULL, 0);
}

int main(int argc, char **argv)
{
    int trips = atoi(argv[1]);
    Shared *s = mmap(NULL, sizeof *s, PROT_READ | PROT_WRITE, MAP_SHARED | MAP_ANONYMOUS, -1, 0);
    if (s == MAP_FAILED) return 1;
    atomic_store(&s->request, 0);
    atomic_store(&s->reply, 0);
    pid_t child = fork();
    if (child == 0) {
        double in[8];
        for (unsigned k = 1; k <= (unsigned)trips; k++) {
            wait_for(&s->request, k);
            memcpy(in, s->in, sizeof in);
            for (int j = 0; j < 24; j++) s->out[j] = j + in[0];
            atomic_store(&s->reply, k);
            wake(&s->reply);
        }
        _exit(0);
    }
    double out[24], start = now();
    for (unsigned k = 1; k <= (unsigned)trips; k++) {
        for (int j = 0; j < 8; j++) s->in[j] = j;
        atomic_store(&s->request, k);
        wake(&s->request);
        wait_for(&s->reply, k);
        memcpy(out, s->out, sizeof out);
    }
    printf("%.9f\n", (now() - start) / trips);
    waitpid(child, NULL, 0);
    return 0;
}
"""

_RUN = r"""
import ctypes, json, os, sys, time
from pathlib import Path
from fmpy import read_model_description
from fmpy.fmi2 import FMU2Slave
from coflex.fmus.master import CoSimulation

fmus = {n: Path(p) for n, p in json.loads(sys.argv[1]).items()}
folder = sys.argv[2]
description = read_model_description(folder)
times = []
for attempt in range(2):  # the first instantiate in this process, then a later one
    start = time.perf_counter()
    slave = FMU2Slave(guid=description.guid, unzipDirectory=folder,
                      modelIdentifier=description.coSimulation.modelIdentifier, instanceName="bench")
    slave.instantiate()
    times.append(time.perf_counter() - start)
    if attempt == 1:  # one fmi2GetReal of one output, initialized but never stepped: never kept by the loader
        slave.setupExperiment(startTime=0.0)
        slave.enterInitializationMode()
        slave.exitInitializationMode()
        get = slave.dll.fmi2GetReal
        get.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_size_t, ctypes.c_void_p]
        ref = (ctypes.c_uint * 1)(next(v.valueReference for v in description.modelVariables
                                       if v.causality == "output"))
        value = (ctypes.c_double * 1)()
        calls = int(sys.argv[5])
        start = time.perf_counter()
        for _ in range(calls):
            get(slave.component, ref, 1, value)
        times.append((time.perf_counter() - start) / calls)
        slave.terminate()
    slave.freeInstance()

def cpu_seconds():  # of this process and its workers (the master's instances)
    tick = os.sysconf("SC_CLK_TCK")
    total = time.process_time()
    for task in Path(f"/proc/{os.getpid()}/task").iterdir():
        for child in (task / "children").read_text().split():
            fields = Path(f"/proc/{child}/stat").read_text().rsplit(")", 1)[1].split()
            total += (int(fields[11]) + int(fields[12])) / tick  # utime, stime
    return total

simulation = CoSimulation(fmus, parameters=json.loads(sys.argv[6]), cache=Path(sys.argv[3]))
simulation.run(0.0)  # instantiated and initialized
steps = round(float(sys.argv[4]) / simulation.step)
cpu, start = cpu_seconds(), time.perf_counter()
simulation.advance(steps)
elapsed, cpu = time.perf_counter() - start, cpu_seconds() - cpu
simulation.terminate()
print(json.dumps({"first": times[0], "later": times[1], "call": times[2], "run": elapsed, "cpu": cpu,
                  "steps": steps}))
"""


def echo_program(source: str) -> Path:
    """The C program ``source`` (:data:`_ECHO`, :data:`_FUTEX_ECHO`) compiled."""
    out = Path(tempfile.mkdtemp(prefix="bench_wire_"))
    (out / "echo.c").write_text(source)
    subprocess.run([compiler(), "-O2", "-std=gnu11", f"-I{ROOT / 'fmus' / 'native'}", str(out / "echo.c"), "-o",
                    str(out / "echo")], check=True, capture_output=True)
    return out / "echo"


def round_trip(program: Path, trips: int, cpu: int | None = None) -> float:
    """The mean round trip of ``trips`` exchanges of an :func:`echo_program` (s), both ends on
    CPU ``cpu`` if given, else wherever the kernel puts them."""
    pin = None if cpu is None else (lambda: os.sched_setaffinity(0, {cpu}))
    return float(subprocess.run([str(program), str(trips)], check=True, capture_output=True, text=True,
                                preexec_fn=pin).stdout)


def run(fmus: dict[str, Path], plant_folder: Path, cache: Path, stop_time: float, calls: int, environment: dict):
    done = subprocess.run([sys.executable, "-c", _RUN, json.dumps({k: str(v) for k, v in fmus.items()}),
                           str(plant_folder), str(cache), str(stop_time), str(calls), json.dumps(SCENARIO)],
                          check=False, cwd=ROOT,
                          env={**os.environ, **environment}, capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"the benchmark's run failed ({environment}):\n{done.stderr[-3000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def compare_paths(repeats: int = 3, stop_time: float = 22.0, calls: int = 5000, fmus: dict[str, Path] | None = None) -> None:
    """Print the standalone FMUs' sizes and both paths' figures (the module's docstring);
    ``fmus``: standalone Plant.fmu and Controller.fmu, built now if not given."""
    if fmus is None:
        fmus = build_fmus(Path(tempfile.mkdtemp(prefix="bench_standalone_")), standalone=True)
    cache = Path.home() / ".cache" / "coflex" / "fmus"
    folders = {name: extracted(path, cache) for name, path in fmus.items()}
    for name, path in fmus.items():
        print(f"{name}.fmu: {path.stat().st_size / 1e6:.1f} MB "
              f"({sum(p.stat().st_size for p in folders[name].rglob('*') if p.is_file()) / 1e6:.0f} MB unpacked)")
    programs = {"socket": echo_program(_ECHO), "futex": echo_program(_FUTEX_ECHO)}
    cpu = min(os.sched_getaffinity(0))
    trips: dict[str, list[float]] = {}
    for _ in range(max(repeats, 3)):  # alternating, so that all see the same load
        for name, program in programs.items():
            trips.setdefault(name, []).append(round_trip(program, 20000))
            trips.setdefault(f"{name}, one CPU", []).append(round_trip(program, 20000, cpu))
    us = {name: statistics.median(values) * 1e6 for name, values in trips.items()}
    print(f"the socket pair alone (wire.h frames of a step's size, one process each end): {us['socket']:.1f} us "
          f"per round trip, {us['socket, one CPU']:.1f} us with both ends on one CPU; the same exchange through "
          f"shared memory and futexes: {us['futex']:.1f} us, {us['futex, one CPU']:.1f} us on one CPU")
    for environment in PATHS.values():  # untimed: numba's kernels compiled and cached in the unpack folder
        run(fmus, folders["Plant"], cache, 0.02, 10, environment)
    found: dict[str, list[dict]] = {name: [] for name in PATHS}
    for _ in range(repeats):
        for name, environment in PATHS.items():
            found[name].append(run(fmus, folders["Plant"], cache, stop_time, calls, environment))
    print(f"\nmedians of {repeats} repeats, the {stop_time:g} s adaptive co-simulation through both FMUs "
          f"(fmpy master, Gauss-Seidel, 2 ms steps); load average {os.getloadavg()[0]:.1f} "
          f"on {os.cpu_count()} cores")
    print(f"{'':32}{'per step':>12}{'real time':>11}{'CPU per step':>14}{'fmi2GetReal':>13}"
          f"{'1st instantiate':>17}{'later':>9}")
    for name, runs in found.items():
        per_step = statistics.median(r["run"] / r["steps"] for r in runs)
        cpu = statistics.median(r["cpu"] / r["steps"] for r in runs)
        print(f"{name:32}{per_step * 1e6:9.1f} us{0.002 / per_step:9.1f}x{cpu * 1e6:11.1f} us"
              f"{statistics.median(r['call'] for r in runs) * 1e6:10.1f} us"
              f"{statistics.median(r['first'] for r in runs) * 1e3:14.0f} ms"
              f"{statistics.median(r['later'] for r in runs) * 1e3:6.0f} ms")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--stop-time", type=float, default=22.0)
    parser.add_argument("--calls", type=int, default=5000, help="fmi2GetReal calls timed per run")
    parser.add_argument("--fmus", type=Path, help="a folder with standalone Plant.fmu and Controller.fmu "
                                                  "(default: built now)")
    args = parser.parse_args()
    fmus = None if args.fmus is None else {name: args.fmus / f"{name}.fmu" for name in ("Plant", "Controller")}
    compare_paths(args.repeats, args.stop_time, args.calls, fmus)


if __name__ == "__main__":
    main()
