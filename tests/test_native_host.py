"""Plant.fmu and Controller.fmu in a native FMI host: a C program (tests/native_host/fmi_host.c,
libc and libdl only) that loads the FMUs as native FMI tools do, with no Python in the process
and an empty environment. The FMUs bring up their own interpreter; the coupled run equals the
fmpy master's Jacobi run, twice in one process, and the process exits cleanly.
"""

from __future__ import annotations

import subprocess
from pathlib import Path

import numpy as np
import pytest
from coflex.fmus.build import build_fmus
from coflex.fmus.master import CoSimulation, SystemDescription, extracted
from coflex.fmus.native import compiler, fmi_headers
from fmpy import read_model_description

HOST = Path(__file__).with_name("native_host") / "fmi_host.c"
STEPS = 150
STEP = 0.002
PARAMETERS = {"Plant": {"sensor_model": True, "sensor_seed": 7, "payload_mass_scale": 1.1}}
# the traces of a heap error or a crash at exit, in the host's output
HEAP_ERRORS = ("free()", "double free", "corrupted", "Segmentation", "Aborted", "AddressSanitizer")


@pytest.fixture(scope="module")
def host(tmp_path_factory) -> Path:
    """fmi_host compiled with the system C compiler and fmpy's copy of the FMI 2.0 headers;
    without a compiler the FMUs cannot be built either, and this says so."""
    out = tmp_path_factory.mktemp("native_host") / "fmi_host"
    command = [compiler(), "-std=c11", "-O2", "-Wall", "-Wextra", "-Werror", f"-I{fmi_headers()}", "-o", str(out),
               str(HOST), "-ldl"]
    subprocess.run(command, check=True, capture_output=True, text=True)
    return out


@pytest.fixture(scope="module")
def unpacked(tmp_path_factory) -> dict[str, Path]:
    fmus = build_fmus(tmp_path_factory.mktemp("fmus_native"))
    cache = tmp_path_factory.mktemp("cache_native")
    return {"fmus": fmus, "cache": cache, **{name: extracted(path, cache) for name, path in fmus.items()}}


@pytest.fixture(scope="module")
def jacobi(unpacked) -> dict[str, np.ndarray]:
    simulation = CoSimulation(unpacked["fmus"], parameters=PARAMETERS, ordering="jacobi", cache=unpacked["cache"])
    table = simulation.run(STEPS * STEP).table
    simulation.terminate()
    return {name: table[name] for name in table.dtype.names}


def _plan(unpacked, names: list[str]) -> tuple[str, list[str]]:
    """The host's plan for the system the master runs (components in the master's order),
    and the recorded columns' names as the master's result table has them."""
    lines, columns, variables = [], [], {}
    for name in names:
        description = read_model_description(str(unpacked[name]))
        variables[name] = {v.name: v for v in description.modelVariables}
        lines.append(f"fmu {name} {unpacked[name]} {description.coSimulation.modelIdentifier} {description.guid}")
    for name, values in PARAMETERS.items():
        for key, value in values.items():
            variable = variables[name][key]
            text = int(value) if variable.type == "Boolean" else value
            lines.append(f"param {name} {variable.type.lower()} {variable.valueReference} {text}")
    for name in names:
        for variable in variables[name].values():
            if variable.causality == "output" and variable.type == "Real":
                lines.append(f"output {name} {variable.valueReference}")
                columns.append(f"{name}.{variable.name}")
    for c in SystemDescription.read().connections:
        lines.append(f"connect {c.start_element} {variables[c.start_element][c.start_connector].valueReference} "
                     f"{c.end_element} {variables[c.end_element][c.end_connector].valueReference}")
    lines.append(f"run 0.0 {STEP!r} {STEPS} 2")
    return "\n".join(lines) + "\n", columns


def test_the_coupled_fmus_run_in_a_native_host_twice_and_equal_the_fmpy_master(host, unpacked, jacobi, tmp_path):
    plan, columns = _plan(unpacked, ["Controller", "Plant"])
    (tmp_path / "plan.txt").write_text(plan)
    completed = subprocess.run([str(host), str(tmp_path / "plan.txt"), str(tmp_path / "run")], check=False, env={},
                               capture_output=True, text=True, timeout=900)
    output = completed.stdout + completed.stderr
    assert completed.returncode == 0, output[-3000:]
    assert not [e for e in HEAP_ERRORS if e in output], output[-3000:]
    for repeat in range(2):
        table = np.genfromtxt(tmp_path / f"run.{repeat}.csv", delimiter=",", names=True)
        np.testing.assert_allclose(table["time"], jacobi["time"], rtol=0, atol=1e-12)
        for position, column in enumerate(columns, start=1):
            np.testing.assert_allclose(table[table.dtype.names[position]], jacobi[column], rtol=0, atol=1e-12,
                                       err_msg=f"repeat {repeat}: {column}")
    # the run moved: the adaptive controller's torques and the sensed plant are not at rest
    assert np.ptp(jacobi["Plant.payload_x"]) > 1e-5 and np.ptp(jacobi["Controller.tau_1"]) > 0.1


def test_a_native_host_gets_a_clear_error_for_an_fmu_built_without_its_python(host, unpacked, tmp_path):
    """A host without Python needs the libpython the FMU recorded: a copy of the FMU whose
    recorded interpreter is gone fails at fmi2Instantiate with the reason in the log, and the
    host ends normally (no crash)."""
    import shutil

    copy = tmp_path / "Plant"
    shutil.copytree(unpacked["Plant"], copy)
    loader = next((copy / "binaries" / "linux64").glob("Plant.so"))
    data = loader.read_bytes()
    at = data.index(b"/libpython3")
    recorded = data[data.rindex(b"\0", 0, at) + 1:data.index(b"\0", at)]
    loader.write_bytes(data.replace(recorded, b"/nonexistent/" + b"x" * (len(recorded) - 13)))
    description = read_model_description(str(copy))
    (tmp_path / "plan.txt").write_text(f"fmu Plant {copy} Plant {description.guid}\nrun 0.0 0.002 1 1\n")
    completed = subprocess.run([str(host), str(tmp_path / "plan.txt"), str(tmp_path / "run")], check=False, env={},
                               capture_output=True, text=True, timeout=300)
    assert completed.returncode == 1, completed.stderr
    assert "cannot load the FMU's Python (/nonexistent/" in completed.stderr, completed.stderr


def test_building_for_an_interpreter_without_the_fmus_packages_says_what_is_missing(tmp_path):
    import sys

    from coflex.fmus.native import NativeBuildError, TargetPython

    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(tmp_path / "bare")], check=True)
    with pytest.raises(NativeBuildError, match=r"lacks pythonfmu, numpy, scipy, numba, which the FMUs import"):
        TargetPython.of(tmp_path / "bare" / "bin" / "python")
    with pytest.raises(NativeBuildError, match=r"--python '/nonexistent/python': no such interpreter"):
        TargetPython.of("/nonexistent/python")


def test_without_a_c_compiler_the_build_says_what_to_install(monkeypatch, tmp_path):
    from coflex.fmus.native import NativeBuildError

    monkeypatch.setenv("PATH", str(tmp_path))  # an empty folder: no cc, gcc or clang
    monkeypatch.delenv("CC", raising=False)
    with pytest.raises(NativeBuildError, match=r"no C compiler found .* install one \(Debian: apt-get install gcc\)"):
        compiler()


def test_a_python_error_at_instantiation_names_its_cause_first_and_is_never_cut(host, unpacked, tmp_path):
    """A slave that cannot import a module, unpacked under a path so long that its traceback
    runs to several kilobytes: the log's first line is the call and the exception ("No module
    named ..."), and the whole traceback follows to its last line (the runtime once cut every
    message at 1024 characters, in the middle of a file path)."""
    import shutil

    deep = tmp_path.joinpath(*[f"folder_{k:02d}_" + "x" * 40 for k in range(40)])
    copy = deep / "Plant"
    shutil.copytree(unpacked["Plant"], copy)
    module = (copy / "resources" / "slavemodule.txt").read_text().strip()
    script = copy / "resources" / f"{module}.py"
    script.write_text(script.read_text() + "\nimport coflex_no_such_module\n")
    description = read_model_description(str(copy))
    (tmp_path / "plan.txt").write_text(f"fmu Plant {copy} Plant {description.guid}\nrun 0.0 0.002 1 1\n")
    completed = subprocess.run([str(host), str(tmp_path / "plan.txt"), str(tmp_path / "run")], check=False, env={},
                               capture_output=True, text=True, timeout=300)
    assert completed.returncode == 1, completed.stderr
    logged = completed.stderr[completed.stderr.index("[Plant] Error"):]
    first, *rest = logged.splitlines()
    assert first == ("[Plant] Error logStatusError: fmi2Instantiate: ModuleNotFoundError: "
                     "No module named 'coflex_no_such_module'"), first
    assert len(logged) > 2000 and str(script) in logged  # the traceback, whole, with the long path
    assert rest[-3] == "ModuleNotFoundError: No module named 'coflex_no_such_module'", rest[-3:]  # its end
