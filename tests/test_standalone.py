"""Standalone FMUs (``coflex build-fmus --standalone``) on a machine that has never seen coflex.

Each FMU carries its Python and packages, and outside the environment it was built from runs
its instances in worker processes. "A machine without coflex" is this one with every Python
hidden: a private mount namespace (``unshare -m``, root needed) with an empty tmpfs over the
checkout (and its virtual environment), pyenv, ``/usr/lib/python3*`` and coflex's caches (and
/dev/null over a system Python's interpreters and libpython, where that built them). In
it the native C host runs both FMUs coupled, and fmpy from a second environment (Debian's
Python, numpy < 2, no numba, scipy, pythonfmu or coflex) co-simulates them; both equal the
fmpy master's run in the build environment to 1e-12. Workers end with their host, even one
killed by SIGKILL, and a worker's death is an error that names it.
"""

from __future__ import annotations

import glob
import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from coflex.fmus.build import build_fmus
from coflex.fmus.master import CoSimulation, SystemDescription, extracted
from fmpy import read_model_description

from tests.helpers import wait_until
from tests.test_native_host import PARAMETERS, STEP, STEPS, _plan, host  # noqa: F401 (host: a fixture)

ROOT = Path(__file__).resolve().parent.parent
SCENARIO = {"Controller": {"mode": "adaptive"}}
SCENARIO_STEPS = 1000  # the 2 s adaptive scenario
HOST_PACKAGES = ("numpy<2", "fmpy")  # the second environment: no numba, scipy, pythonfmu, coflex
WORKER = "coflex_fmu_work"  # the worker's process name (comm: 15 characters)


SYSTEM_PREFIXES = ("/usr", "/usr/local")  # a Python installed there shares the prefix with everything else


def _hidden() -> list[str]:
    """Every folder a Python of this machine lives in, and coflex's caches. A build
    environment made from the system's Python (Debian's, as on a machine whose only Python is
    that) cannot have its prefix hidden: its interpreters and libpython are hidden instead."""
    pyenv = Path(os.environ.get("PYENV_ROOT", Path.home() / ".pyenv"))
    prefixes = {str(Path(sys.base_prefix).resolve()), str(Path(sys.prefix).resolve())}
    entries = [str(ROOT), str(Path.home() / ".cache" / "coflex"), *glob.glob("/usr/lib/python3*"),
               *glob.glob("/usr/local/lib/python3*"), *(p for p in prefixes if p not in SYSTEM_PREFIXES)]
    for prefix in prefixes & set(SYSTEM_PREFIXES):
        entries += [*glob.glob(f"{prefix}/bin/python3*"), *glob.glob(f"{prefix}/lib/libpython3*.so*"),
                    *glob.glob(f"{prefix}/lib/*/libpython3*.so*")]
    if pyenv.is_dir():
        entries.append(str(pyenv))
    entries = sorted({e for e in entries if Path(e).is_dir() or (Path(e).is_file() and not Path(e).is_symlink())})
    # an entry inside a hidden folder is hidden with it (and its mount point is gone)
    return [e for e in entries if not any(e != g and e.startswith(g.rstrip("/") + "/") for g in entries)]


def _run_hidden(command: list[str], hide: list[str], **kwargs) -> subprocess.CompletedProcess:
    """``command`` in a private mount namespace with an empty tmpfs over each folder of
    ``hide`` and /dev/null over each file; it first checks that none of them shows anything."""
    folders = [h for h in hide if Path(h).is_dir()]
    files = [h for h in hide if not Path(h).is_dir()]
    mounts = [f"mount -t tmpfs coflex-hidden '{folder}'" for folder in folders]
    mounts += [f"mount --bind /dev/null '{file}'" for file in files]
    checks = [f"[ -z \"$(ls -A '{folder}')\" ]" for folder in folders] + [f"[ ! -s '{file}' ]" for file in files]
    script = f"{' && '.join(mounts + checks)} && exec \"$@\""
    return subprocess.run(["unshare", "-m", "--propagation", "private", "sh", "-c", script, "hidden", *command],
                          capture_output=True, text=True, **kwargs)


@pytest.fixture(scope="module")
def standalone(tmp_path_factory) -> dict:
    """Both FMUs built standalone once, unpacked once outside every hidden folder (their
    numba kernels compile there once, by the first run, and serve every later one)."""
    if os.geteuid() != 0 or shutil.which("unshare") is None:
        pytest.fail("these tests need root and unshare (util-linux) for a private mount namespace")
    fmus = build_fmus(tmp_path_factory.mktemp("fmus_standalone"), standalone=True)
    cache = tmp_path_factory.mktemp("unpacked_standalone")
    return {"fmus": fmus, "cache": cache, **{name: extracted(path, cache) for name, path in fmus.items()}}


def _master(standalone, parameters, steps) -> dict[str, np.ndarray]:
    simulation = CoSimulation(standalone["fmus"], parameters=parameters, ordering="jacobi",
                              cache=standalone["cache"])
    table = simulation.run(steps * STEP).table
    simulation.terminate()
    return {name: table[name] for name in table.dtype.names}


@pytest.fixture(scope="module")
def jacobi(standalone) -> dict[str, np.ndarray]:
    """The fmpy master's Jacobi run in the build environment (the in-process path)."""
    return _master(standalone, PARAMETERS, STEPS)


def test_a_standalone_fmu_carries_its_python_and_no_tests_headers_or_installers(standalone):
    import zipfile

    names = zipfile.ZipFile(standalone["fmus"]["Controller"]).namelist()
    python = [n for n in names if n.startswith("resources/python/")]
    assert "binaries/linux64/coflex_fmu_worker" in names
    assert any(n.endswith("/libpython3.%d.so.1.0" % sys.version_info[1]) for n in python)
    for package in ("numpy", "numba", "llvmlite", "scipy/linalg", "pythonfmu"):
        assert any(f"/site-packages/{package}/__init__.py" in n for n in python), package
    unwanted = [n for n in python if "/tests/" in n or "/test/" in n or n.endswith((".h", ".pyi", ".pyx"))
                or "/ensurepip/" in n or "/idlelib/" in n or "/tkinter/" in n or "/site-packages/pip/" in n
                or "/site-packages/setuptools/" in n or "/scipy/stats/" in n]
    assert unwanted == []
    manifest = zipfile.ZipFile(standalone["fmus"]["Controller"]).read("resources/python/standalone.txt").decode()
    assert manifest.startswith("glibc 2.") and "manylinux_2_" in manifest


def test_the_native_host_runs_both_fmus_twice_with_every_python_hidden(host, standalone, jacobi, tmp_path):  # noqa: F811
    plan, columns = _plan(standalone, ["Controller", "Plant"])
    (tmp_path / "plan.txt").write_text(plan)
    completed = _run_hidden([str(host), str(tmp_path / "plan.txt"), str(tmp_path / "run")], _hidden(), env={},
                            timeout=1800)
    assert completed.returncode == 0, (completed.stdout + completed.stderr)[-3000:]
    for repeat in range(2):
        table = np.genfromtxt(tmp_path / f"run.{repeat}.csv", delimiter=",", names=True)
        for position, column in enumerate(columns, start=1):
            np.testing.assert_allclose(table[table.dtype.names[position]], jacobi[column], rtol=0, atol=1e-12,
                                       err_msg=f"repeat {repeat}: {column}")
    assert np.ptp(jacobi["Plant.payload_x"]) > 1e-5 and np.ptp(jacobi["Controller.tau_1"]) > 0.1


_FMPY_HOST = r"""
import json, sys
import numpy
from fmpy import read_model_description
from fmpy.fmi2 import FMU2Slave

plan = json.load(open(sys.argv[1]))
before = numpy.__version__
slaves, outputs = {}, {}
for name, folder in plan["fmus"].items():
    description = read_model_description(folder)
    slave = FMU2Slave(guid=description.guid, unzipDirectory=folder,
                      modelIdentifier=description.coSimulation.modelIdentifier, instanceName=name)
    slave.instantiate()
    slave.setupExperiment(startTime=0.0)
    slaves[name] = slave
for name, vr, kind, value in plan["parameters"]:
    getattr(slaves[name], "set" + kind)([vr], [value])
for slave in slaves.values():
    slave.enterInitializationMode()

def propagate():
    for name, slave in slaves.items():
        outputs[name] = slave.getReal(plan["outputs"][name])
    for source, position, target, vr in plan["connections"]:
        slaves[target].setReal([vr], [outputs[source][position]])

propagate()
for slave in slaves.values():
    slave.exitInitializationMode()
propagate()
rows = [[value for name in plan["fmus"] for value in outputs[name]]]
for n in range(plan["steps"]):
    for slave in slaves.values():
        slave.doStep(currentCommunicationPoint=n * plan["step"], communicationStepSize=plan["step"])
    propagate()
    rows.append([value for name in plan["fmus"] for value in outputs[name]])
for slave in slaves.values():
    slave.terminate()
    slave.freeInstance()
numpy.save(sys.argv[2], numpy.array(rows))
print(json.dumps({"before": before, "after": numpy.__version__, "numba": "numba" in sys.modules}))
"""


@pytest.fixture(scope="module")
def other_host() -> Path:
    """A second environment from Debian's Python with fmpy and numpy < 2 only, kept between
    sessions (outside coflex's cache, which the tests hide)."""
    python = shutil.which("python3", path="/usr/bin")
    if python is None:
        pytest.fail("no /usr/bin/python3 for the second environment (Debian: apt-get install python3-venv)")
    venv = Path.home() / ".cache" / "coflex-test-hosts" / "fmpy-numpy1"
    if not (venv / "ready").exists():
        shutil.rmtree(venv, ignore_errors=True)
        subprocess.run([python, "-m", "venv", str(venv)], check=True, capture_output=True)
        subprocess.run([str(venv / "bin" / "python"), "-m", "pip", "install", "--quiet", *HOST_PACKAGES], check=True,
                       capture_output=True, timeout=900)
        (venv / "ready").write_text("")
    return venv / "bin" / "python"


def test_fmpy_from_another_environment_runs_the_adaptive_scenario_with_the_build_environment_hidden(
        standalone, other_host, tmp_path):
    reference = _master(standalone, SCENARIO, SCENARIO_STEPS)
    names = ["Controller", "Plant"]
    variables = {n: {v.name: v for v in read_model_description(str(standalone[n])).modelVariables} for n in names}
    outputs = {n: [v.valueReference for v in variables[n].values() if v.causality == "output" and v.type == "Real"]
               for n in names}
    connections = [(c.start_element, outputs[c.start_element].index(
        variables[c.start_element][c.start_connector].valueReference), c.end_element,
        variables[c.end_element][c.end_connector].valueReference) for c in SystemDescription.read().connections]
    parameters = [(n, variables[n][k].valueReference, "String" if isinstance(v, str) else "Real", v)
                  for n, values in SCENARIO.items() for k, v in values.items()]
    plan = {"fmus": {n: str(standalone[n]) for n in names}, "parameters": parameters, "outputs": outputs,
            "connections": connections, "steps": SCENARIO_STEPS, "step": STEP}
    (tmp_path / "plan.json").write_text(json.dumps(plan))
    (tmp_path / "host.py").write_text(_FMPY_HOST)
    hide = [f for f in _hidden() if not f.startswith(("/usr/lib/python3", "/usr/bin/python3"))]  # the second environment's
    completed = _run_hidden([str(other_host), str(tmp_path / "host.py"), str(tmp_path / "plan.json"),
                             str(tmp_path / "rows.npy")], hide, timeout=1800)
    assert completed.returncode == 0, (completed.stdout + completed.stderr)[-3000:]
    versions = json.loads(completed.stdout.strip().splitlines()[-1])
    assert versions["before"].startswith("1.") and versions["after"] == versions["before"], versions
    assert not versions["numba"]  # nothing of the FMUs' Python entered the host
    rows = np.load(tmp_path / "rows.npy")
    columns = [f"{n}.{v.name}" for n in names for v in variables[n].values()
               if v.causality == "output" and v.type == "Real"]
    for position, column in enumerate(columns):
        np.testing.assert_allclose(rows[:, position], reference[column], rtol=0, atol=1e-12, err_msg=column)
    assert np.ptp(reference["Plant.payload_x"]) > 1e-4


def _workers_of(pid: int) -> list[int]:
    children = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        children += [int(c) for c in (task / "children").read_text().split()]
    return [c for c in children if Path(f"/proc/{c}/comm").read_text().strip() == WORKER]


def _start_long_run(host, standalone, tmp_path):  # noqa: F811
    plan, _ = _plan(standalone, ["Controller", "Plant"])
    (tmp_path / "plan.txt").write_text(plan.replace(f"run 0.0 {STEP!r} {STEPS} 2", f"run 0.0 {STEP!r} 10000000 1"))
    process = subprocess.Popen([str(host), str(tmp_path / "plan.txt"), str(tmp_path / "run")], env={},
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    workers: list[int] = []
    table = tmp_path / "run.0.csv"

    def started() -> bool:  # both workers run and rows come out, or the host has ended
        nonlocal workers
        if process.poll() is not None:
            return True
        workers = _workers_of(process.pid)
        return len(workers) == 2 and table.exists() and table.stat().st_size > 10000

    wait_until(started, 300.0)
    assert process.poll() is None and len(workers) == 2, process.communicate()[1][-3000:]
    return process, workers


def test_a_host_killed_by_sigkill_leaves_no_worker_behind(host, standalone, jacobi, tmp_path):  # noqa: F811
    process, workers = _start_long_run(host, standalone, tmp_path)
    process.send_signal(signal.SIGKILL)
    process.communicate()
    def alive() -> list[int]:
        return [w for w in workers if Path(f"/proc/{w}").exists()
                and "zombie" not in Path(f"/proc/{w}/status").read_text()]

    wait_until(lambda: not alive(), 60.0)  # each worker sees its socket's end of file and exits
    assert alive() == []


def test_an_instance_whose_worker_dies_is_an_error_that_names_it(host, standalone, jacobi, tmp_path):  # noqa: F811
    process, workers = _start_long_run(host, standalone, tmp_path)
    os.kill(workers[1], signal.SIGKILL)
    _, stderr = process.communicate(timeout=600)
    assert process.returncode == 1, stderr[-3000:]
    assert f"the FMU's worker process (pid {workers[1]}) died: killed by signal 9" in stderr, stderr[-3000:]
    assert "status Error (3)" in stderr, stderr[-3000:]


def test_the_bundle_probe_finds_the_extension_modules_of_a_python_that_builds_struct_in():
    """Debian's Python builds _struct into the interpreter, so that module does not name the
    folder of its extension modules; the probe still finds it, the folder its _ctypes was loaded
    from (a standalone build from Debian's Python failed there, found on aarch64)."""
    from coflex.fmus.native import TargetPython, probe_installation

    python = shutil.which("python3", path="/usr/bin")
    if python is None:
        pytest.fail("no /usr/bin/python3 (Debian: apt-get install python3-venv)")
    facts = json.loads(subprocess.run(
        [python, "-c", "import _ctypes, json, os, sys; print(json.dumps([sys.builtin_module_names, "
                       "os.path.dirname(_ctypes.__file__), '{}.{}'.format(*sys.version_info[:2])]))"],
        check=True, capture_output=True, text=True).stdout)
    builtin, ctypes_folder, version = facts
    assert "_struct" in builtin  # the case this is about
    found = probe_installation(TargetPython(python, version, "", "", (), "/usr"), [], ())
    assert Path(found["dynload"]).resolve() == Path(ctypes_folder).resolve()
    assert found["version"] == version


def test_an_older_glibc_than_the_fmu_needs_is_refused_at_instantiation_naming_both(host, standalone, tmp_path):  # noqa: F811
    copy = tmp_path / "Plant"
    shutil.copytree(standalone["Plant"], copy, symlinks=True)
    manifest = copy / "resources" / "python" / "standalone.txt"
    lines = manifest.read_text().splitlines()
    manifest.write_text("\n".join(["glibc 9.99" if line.startswith("glibc ") else line for line in lines]) + "\n")
    description = read_model_description(str(copy))
    (tmp_path / "plan.txt").write_text(f"fmu Plant {copy} Plant {description.guid}\nrun 0.0 0.002 1 1\n")
    completed = subprocess.run([str(host), str(tmp_path / "plan.txt"), str(tmp_path / "run")], check=False, env={},
                               capture_output=True, text=True, timeout=300)
    import platform

    assert completed.returncode == 1, completed.stderr
    assert (f"wrong glibc: this machine has glibc {platform.libc_ver()[1]}, the FMU needs glibc 9.99 or newer"
            in completed.stderr), completed.stderr


def test_the_build_environment_runs_in_process_and_forcing_the_worker_gives_the_same_run(standalone, jacobi):
    """The master in the build environment runs a standalone FMU in process (no worker);
    COFLEX_FMU_PROCESS=out makes the same master use workers, with an equal result."""
    script = (
        "import json, sys, numpy as np\n"
        "from pathlib import Path\n"
        "from coflex.fmus.master import CoSimulation\n"
        "from tests.test_standalone import _workers_of\n"
        "fmus = {n: Path(p) for n, p in json.loads(sys.argv[1]).items()}\n"
        "simulation = CoSimulation(fmus, parameters=json.loads(sys.argv[2]), ordering='jacobi', cache=Path(sys.argv[3]))\n"
        "table = simulation.run(float(sys.argv[4])).table\n"
        "workers = len(_workers_of(__import__('os').getpid()))  # the instances live until terminate\n"
        "simulation.terminate()\n"
        "np.save(sys.argv[5], table['Plant.payload_x'])\n"
        "print(workers)\n")
    found = {}
    for mode in ("auto", "out"):
        out = standalone["cache"].parent / f"payload_{mode}.npy"
        completed = subprocess.run([sys.executable, "-c", script, json.dumps({k: str(v) for k, v in standalone["fmus"].items()}),
                                    json.dumps(PARAMETERS), str(standalone["cache"]), str(STEPS * STEP), str(out)],
                                   cwd=ROOT, env={**os.environ, "COFLEX_FMU_PROCESS": mode}, capture_output=True,
                                   text=True, timeout=900)
        assert completed.returncode == 0, completed.stderr[-3000:]
        found[mode] = (int(completed.stdout.split()[-1]), np.load(out))
    assert found["auto"][0] == 0 and found["out"][0] == 2
    for mode in ("auto", "out"):
        np.testing.assert_allclose(found[mode][1], jacobi["Plant.payload_x"], rtol=0, atol=1e-12, err_msg=mode)


# A host of Plant.fmu alone through fmi2's C functions (ctypes): it records every value it
# reads, in a pattern that a loader answering fmi2GetReal from the last step's values must
# get right: the outputs and an input after each step, then a subset of them in another order,
# an input right after setting it, the values after fmi2SetFMUstate back to an earlier state,
# and the outputs after the host stopped reading the input.
_PLANT_HOST = r"""
import ctypes, json, sys
import numpy as np
from fmpy import read_model_description
from fmpy.fmi2 import FMU2Slave

folder, out = sys.argv[1], sys.argv[2]
description = read_model_description(folder)
variables = {v.name: v for v in description.modelVariables}
slave = FMU2Slave(guid=description.guid, unzipDirectory=folder,
                  modelIdentifier=description.coSimulation.modelIdentifier, instanceName="Plant")
slave.instantiate()
c, dll = ctypes.c_void_p(slave.component), slave.dll
for name in ("fmi2GetReal", "fmi2SetReal", "fmi2DoStep", "fmi2GetFMUstate", "fmi2SetFMUstate"):
    getattr(dll, name).restype = ctypes.c_int
dll.fmi2DoStep.argtypes = [ctypes.c_void_p, ctypes.c_double, ctypes.c_double, ctypes.c_int]

def refs(names):
    return (ctypes.c_uint * len(names))(*[variables[n].valueReference for n in names])

outputs = [v.name for v in description.modelVariables if v.causality == "output" and v.type == "Real"]
torques = [f"tau_{k}" for k in range(1, 7)]
read = []

def get(names):
    values = (ctypes.c_double * len(names))()
    assert dll.fmi2GetReal(c, refs(names), len(names), values) == 0
    read.extend(values)

def set_torques(t):
    values = (ctypes.c_double * 6)(*[0.4 * np.sin(5 * t + k) for k in range(6)])
    assert dll.fmi2SetReal(c, refs(torques), 6, values) == 0

slave.setupExperiment(startTime=0.0)
slave.enterInitializationMode()
slave.exitInitializationMode()
state = ctypes.c_void_p()
for n in range(120):
    t = n * 0.002
    set_torques(t)
    if n == 60:
        assert dll.fmi2GetFMUstate(c, ctypes.byref(state)) == 0
    assert dll.fmi2DoStep(c, t, 0.002, 0) == 0
    if n < 100:
        get(outputs + ["tau_1"])                   # the outputs and an input
        get(list(reversed(outputs[:7])))            # a subset, in another order
        one = (ctypes.c_double * 1)(7.25 + n)
        assert dll.fmi2SetReal(c, refs(["tau_1"]), 1, one) == 0
        get(["tau_1"] + outputs[:3])                # an input right after setting it
    else:
        get(outputs)                                # the input no longer read
    if n == 80:                                     # back to the state before step 60
        assert dll.fmi2SetFMUstate(c, state) == 0
        get(outputs + ["tau_1"])
slave.terminate()
slave.freeInstance()
np.save(out, np.array(read))
"""


def _plant_host(standalone, tmp_path, environment: dict) -> np.ndarray:
    out = tmp_path / f"read_{'_'.join(environment.values())}.npy"
    completed = subprocess.run([sys.executable, "-c", _PLANT_HOST, str(standalone["Plant"]), str(out)], check=False, cwd=ROOT,
                               env={**os.environ, **environment}, capture_output=True, text=True, timeout=900)
    assert completed.returncode == 0, completed.stderr[-3000:]
    return np.load(out)


def test_values_read_after_a_step_out_of_process_are_bitwise_those_of_the_in_process_path(standalone, tmp_path):
    """The worker's loader answers fmi2GetReal from the values fmi2DoStep's reply carried;
    whatever the host reads, in whichever order, after setting an input or an FMU state, it
    gets exactly what the in-process path gives (and what every call waiting for the worker
    gives)."""
    inside = _plant_host(standalone, tmp_path, {"COFLEX_FMU_PROCESS": "in"})
    pipelined = _plant_host(standalone, tmp_path, {"COFLEX_FMU_PROCESS": "out", "COFLEX_FMU_PIPELINE": "on"})
    waiting = _plant_host(standalone, tmp_path, {"COFLEX_FMU_PROCESS": "out", "COFLEX_FMU_PIPELINE": "off"})
    assert inside.shape == pipelined.shape == waiting.shape
    assert np.array_equal(pipelined, inside) and np.array_equal(waiting, inside)
    assert np.ptp(inside) > 1.0  # the plant moved, and 7.25 + n came back as set


# A host of Plant.fmu out of process that moves its own thread from CPU to CPU: after each
# call that waits for the worker, the CPUs the worker may run on (printed as JSON).
_MOVING_HOST = r"""
import json, os, sys
from fmpy import read_model_description
from fmpy.fmi2 import FMU2Slave
from tests.test_standalone import _workers_of

folder = sys.argv[1]
description = read_model_description(folder)
slave = FMU2Slave(guid=description.guid, unzipDirectory=folder,
                  modelIdentifier=description.coSimulation.modelIdentifier, instanceName="Plant")
cpus = sorted(os.sched_getaffinity(0))
slave.instantiate()
worker, = _workers_of(os.getpid())
seen = {"host": cpus, "instantiated": sorted(os.sched_getaffinity(worker))}
environment = dict(entry.split("=", 1) for entry in open(f"/proc/{worker}/environ").read().split("\0") if "=" in entry)
refcounts = environment.get("COFLEX_NUMBA_REFCOUNTS")
slave.setupExperiment(startTime=0.0)
slave.enterInitializationMode()
slave.exitInitializationMode()
for n, cpu in enumerate((cpus[-1], cpus[0], cpus[-1])):
    os.sched_setaffinity(0, {cpu})
    slave.doStep(currentCommunicationPoint=n * 0.002, communicationStepSize=0.002)
    seen[f"step {n} on {cpu}"] = sorted(os.sched_getaffinity(worker))
slave.terminate()
slave.freeInstance()
print(json.dumps({"refcounts": refcounts, "cpus": seen}))
"""


def _moving_host(standalone, follow: str, **environment) -> subprocess.CompletedProcess:
    """:data:`_MOVING_HOST` out of process; numba's reference counts left to the loader unless
    ``environment`` names them."""
    base = {k: v for k, v in os.environ.items() if k != "COFLEX_NUMBA_REFCOUNTS"}
    return subprocess.run([sys.executable, "-c", _MOVING_HOST, str(standalone["Plant"])], check=False, cwd=ROOT,
                          env={**base, "COFLEX_FMU_PROCESS": "out", "COFLEX_FMU_FOLLOW": follow, **environment},
                          capture_output=True, text=True, timeout=900)


def _seen(completed: subprocess.CompletedProcess) -> dict:
    assert completed.returncode == 0, completed.stderr[-3000:]
    return json.loads(completed.stdout.strip().splitlines()[-1])


def test_the_worker_follows_the_cpu_of_the_host_thread_that_waits_for_it(standalone):
    """Out of process, each call that waits moves the worker onto the CPU the waiting host
    thread runs on (the wake-ups between them then stay on one CPU); COFLEX_FMU_FOLLOW=off
    leaves the worker free on every CPU the host may use, and any other value is refused by name."""
    cpus = sorted(os.sched_getaffinity(0))
    if len(cpus) < 2:  # as the module's fixture does for root and unshare: a need, named
        pytest.fail(f"this test needs two CPUs to move its host between; it may run on {cpus}")
    seen = _seen(_moving_host(standalone, "on"))["cpus"]
    assert len(seen["instantiated"]) == 1 and seen["instantiated"][0] in seen["host"]
    for key, allowed in seen.items():
        if key.startswith("step"):
            assert allowed == [int(key.split()[-1])], (key, allowed)
    seen = _seen(_moving_host(standalone, "off"))["cpus"]
    assert all(allowed == seen["host"] for key, allowed in seen.items() if key != "host"), seen
    refused = _moving_host(standalone, "sometimes")
    assert refused.returncode != 0
    assert "COFLEX_FMU_FOLLOW=sometimes: expected on or off" in refused.stdout + refused.stderr


def test_the_worker_counts_numbas_references_in_one_thread_unless_the_host_says_otherwise(standalone):
    """The worker runs its compiled code in one thread, so the loader gives it numba's plain
    reference counts (plant.jit; the values stay the in-process path's to the bit:
    test_values_read_after_a_step_out_of_process_are_bitwise_those_of_the_in_process_path); a
    host that sets COFLEX_NUMBA_REFCOUNTS passes its own."""
    assert _seen(_moving_host(standalone, "on"))["refcounts"] == "single-thread"
    assert _seen(_moving_host(standalone, "on", COFLEX_NUMBA_REFCOUNTS="atomic"))["refcounts"] == "atomic"


_BAD_SET_HOST = r"""
import ctypes, json, sys
from fmpy import read_model_description
from fmpy.fmi2 import FMU2Slave, fmi2CallbackFunctions, fmi2CallbackLoggerTYPE, defaultCallbacks

folder = sys.argv[1]
description = read_model_description(folder)
tau_1 = next(v.valueReference for v in description.modelVariables if v.name == "tau_1")
log = []

def logger(environment, instance, status, category, message):
    log.append([status, message.decode()])

callbacks = fmi2CallbackFunctions()
callbacks.logger = fmi2CallbackLoggerTYPE(logger)
callbacks.allocateMemory = defaultCallbacks.allocateMemory
callbacks.freeMemory = defaultCallbacks.freeMemory
slave = FMU2Slave(guid=description.guid, unzipDirectory=folder,
                  modelIdentifier=description.coSimulation.modelIdentifier, instanceName="Plant")
slave.instantiate(callbacks=callbacks)
c, dll = ctypes.c_void_p(slave.component), slave.dll
for name in ("fmi2SetReal", "fmi2DoStep", "fmi2Reset", "fmi2SetupExperiment", "fmi2EnterInitializationMode",
             "fmi2ExitInitializationMode"):
    getattr(dll, name).restype = ctypes.c_int
dll.fmi2DoStep.argtypes = [ctypes.c_void_p, ctypes.c_double, ctypes.c_double, ctypes.c_int]
dll.fmi2SetupExperiment.argtypes = [ctypes.c_void_p, ctypes.c_int, ctypes.c_double, ctypes.c_double, ctypes.c_int,
                                    ctypes.c_double]

def start():
    return [dll.fmi2SetupExperiment(c, 0, 0.0, 0.0, 0, 0.0), dll.fmi2EnterInitializationMode(c),
            dll.fmi2ExitInitializationMode(c)]

statuses = {"tau_1": tau_1, "start": start(), "first step": dll.fmi2DoStep(c, 0.0, 0.002, 0)}
statuses["bad set"] = dll.fmi2SetReal(c, (ctypes.c_uint * 2)(tau_1, 999999), 2, (ctypes.c_double * 2)(0.1, 0.2))
statuses["good set"] = dll.fmi2SetReal(c, (ctypes.c_uint * 1)(tau_1), 1, (ctypes.c_double * 1)(0.1))
before = len(log)
statuses["step"] = dll.fmi2DoStep(c, 0.002, 0.002, 0)
statuses["step logged"] = log[before:]
statuses["reset"] = dll.fmi2Reset(c)
statuses["restart"] = start()
statuses["after"] = dll.fmi2DoStep(c, 0.0, 0.002, 0)
slave.terminate()
slave.freeInstance()
print(json.dumps(statuses))
"""


def _bad_set(standalone, mode: str) -> dict:
    completed = subprocess.run([sys.executable, "-c", _BAD_SET_HOST, str(standalone["Plant"])], check=False, cwd=ROOT,
                               env={**os.environ, "COFLEX_FMU_PROCESS": mode}, capture_output=True, text=True,
                               timeout=900)
    assert completed.returncode == 0, completed.stderr[-3000:]
    return json.loads(completed.stdout.strip().splitlines()[-1])


def test_a_failed_set_call_out_of_process_surfaces_at_the_next_call_as_an_error_naming_it(standalone):
    """In process a bad fmi2SetReal (an unknown value reference) returns fmi2Error itself. Out of
    process the set calls are not waited for: it returns fmi2OK, and the next call that waits
    (the step) is not run and returns fmi2Error, its messages the set call's own (the
    exception) and one naming that call; the error is told once: after fmi2Reset the
    instance runs again."""
    inside, outside = _bad_set(standalone, "in"), _bad_set(standalone, "out")
    assert inside["bad set"] == 3  # fmi2Error
    assert outside["start"] == [0, 0, 0] and outside["first step"] == 0
    assert outside["bad set"] == 0 and outside["good set"] == 0
    assert outside["step"] == 3
    messages = [message for status, message in outside["step logged"] if status == 3]
    assert messages[0].startswith("fmi2SetReal: KeyError: 999999"), messages
    assert messages[-1] == (f"fmi2DoStep: not run: the fmi2SetReal (value references {outside['tau_1']}, 999999) "
                            "before it, sent "
                            "without waiting for its status, returned fmi2Error (its message above); 1 later "
                            "pipelined call was not run either"), messages
    assert outside["reset"] == 0 and outside["restart"] == [0, 0, 0] and outside["after"] == 0


_FIRST_STEP_HOST = r"""
import sys
from fmpy import read_model_description
from fmpy.fmi2 import FMU2Slave

folder = sys.argv[1]
description = read_model_description(folder)
slave = FMU2Slave(guid=description.guid, unzipDirectory=folder,
                  modelIdentifier=description.coSimulation.modelIdentifier, instanceName="Plant")
slave.instantiate()
slave.setupExperiment(startTime=0.0)
slave.enterInitializationMode()
slave.exitInitializationMode()
slave.doStep(currentCommunicationPoint=0.0, communicationStepSize=0.002)
slave.terminate()
slave.freeInstance()
"""


def test_a_standalone_fmu_unpacked_into_a_new_folder_runs_on_the_kernels_it_carries(standalone, tmp_path):
    """The FMU carries numba's cache of its compiled kernels (keyed by the sources' content, not
    their path or time): unpacked by zipfile into a new folder (new paths, new file times), its
    worker's first step loads them and compiles nothing (numba would rewrite an index and add
    data files for each kernel it compiled)."""
    import hashlib
    import zipfile

    folder = tmp_path / "Plant"
    zipfile.ZipFile(standalone["fmus"]["Plant"]).extractall(folder)

    def kernels() -> dict[str, str]:
        return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
                for p in (folder / "resources").rglob("__pycache__/*.nb[ic]") if "python" not in p.parts}

    carried = kernels()
    assert any(name.endswith(".nbi") for name in carried) and any(name.endswith(".nbc") for name in carried)
    completed = subprocess.run([sys.executable, "-c", _FIRST_STEP_HOST, str(folder)], check=False, cwd=ROOT,
                               env={**os.environ, "COFLEX_FMU_PROCESS": "out"}, capture_output=True, text=True,
                               timeout=900)
    assert completed.returncode == 0, completed.stderr[-3000:]
    after = kernels()
    assert after == carried, sorted(set(after.items()) ^ set(carried.items()))[:5]
