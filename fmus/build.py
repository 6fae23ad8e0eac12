"""Build Plant.fmu and Controller.fmu with pythonfmu, self-contained and isolated.

Self-contained: each FMU carries the Python sources it needs in its resources, so it runs
wherever numpy, scipy and numba are installed, without coflex.

Isolated: all pythonfmu FMUs in a process share one interpreter and one ``sys.modules``; two
FMUs bundling modules of the same name would silently run whichever was imported first. So
the FMUs vendor ``plant``, ``controller`` and what the facades use of ``fmus`` inside a package
named after a hash of those sources and both facades (``coflex_bundle_<hash>``): the packages
import each other relatively, so they are copied as they are, and only the slave scripts'
imports of ``coflex.plant`` ... name the bundle; each slave script gets a unique name too
(``coflex_bundle_<hash>_plant``). Every FMU of one build carries the same bundle, so in one
process they share its modules (each imported once, from whichever FMU's folder comes first)
and its compiled kernels; any difference in the sources gives another name.

Native binaries: pythonfmu's own binary is replaced by coflex's (``fmus/native``, built by
:mod:`fmus.native` for the interpreter given): it loads in hosts without Python and runs
pythonfmu's slave class without the life-cycle faults of pythonfmu 0.7's binary.

Compiled kernels (every FMU): numba compiles the plant's and the controller's kernels at
the first step and caches them next to their sources (``__pycache__/*.nbi``, ``*.nbc``), keyed
by the source file's content (numba >= 0.58 hashes it; no path, no time stamp), the function's
bytecode, numba's version and the CPU (name and features). The build compiles them once per
content for all FMUs (a first step of each FMU's variants in a scratch copy of the bundle,
kept under ``~/.cache/coflex/kernels``) and ships them in every FMU, so an FMU unpacked
anywhere on a machine with the build machine's CPU runs its first step without compiling; on
another CPU numba compiles as before and adds its kernels.

Complete model structure: pythonfmu writes neither units, InitialUnknowns nor output
dependencies. The modelDescription.xml is completed here: units for every signal, outputs
with ``dependencies=""`` (no direct feedthrough: the plant integrates, the controller holds
its sample), and InitialUnknowns.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import zipfile
from pathlib import Path
from xml.etree import ElementTree

from pythonfmu.builder import FmuBuilder

from ..plant.signals import PLANT_OUTPUTS, TORQUES
from ..plant.signals import Signal as _Signal
from .native import (
    PLATFORM,
    RUNTIME_NAME,
    WORKER_NAME,
    NativeBuildError,
    StandaloneBundle,
    TargetPython,
    _elf_facts,
    _version_key,
    build_binaries,
    build_standalone,
)

ROOT = Path(__file__).resolve().parent.parent
FMUS = {"Plant": "plant_fmu.py", "Controller": "controller_fmu.py"}  # FMU name: its facade module
# the packages every FMU bundles (the same bundle in each, so that FMUs of these sources in one
# process share its modules and one compile of its kernels serves them all)
BUNDLED = ("plant", "controller", "fmus")
# of fmus/ itself the FMUs carry only what the facades import
_FACADE_SUPPORT = ("__init__.py", "slave_rules.py")
_EXTRA_UNITS = {"closure_error": "m", "energy": "J", "sample_period": "s", "trajectory_period": "s",
                "omega_c": "rad/s", "torque_limit": "N.m", "initial_payload_x": "m",
                "initial_payload_y": "m", "initial_payload_phi": "rad",
                **{f"desired_{k}": u for k, u in (("x", "m"), ("y", "m"), ("phi", "rad"))},
                **{f"estimated_{k}": u for k, u in (("x", "m"), ("y", "m"), ("phi", "rad"))},
                "a_hat_1": "kg", "a_hat_2": "kg.m", "a_hat_3": "kg.m", "a_hat_4": "kg.m2",
                "observer_bandwidth_hz": "Hz", "rate_resolution": "rad/s",
                **{f"rate_noise_rms_{j}": "rad/s" for j in range(1, 7)},
                "torque_resolution": "N.m", "sensor_sample_period": "s", "actuation_delay": "s",
                "coulomb_friction": "N.m", "viscous_friction": "N.m.s/rad", "friction_velocity": "rad/s",
                **{f"{name}_{end}": unit for name, unit in (("m", "kg"), ("c_x", "kg.m"), ("c_y", "kg.m"),
                                                            ("j_zz", "kg.m2")) for end in ("min", "max")}}


def _units() -> dict[str, str]:
    signals: tuple[_Signal, ...] = TORQUES + PLANT_OUTPUTS
    return {**{s.name: s.unit for s in signals}, **_EXTRA_UNITS}


def _sources(packages) -> list[Path]:
    files = []
    for package in packages:
        found = sorted((ROOT / package).glob("*.py"))
        files += [f for f in found if f.name in _FACADE_SUPPORT] if package == "fmus" else found
    return files


def vendored_name() -> str:
    """The unique package name the FMUs' bundled sources (and facades) live under."""
    digest = hashlib.sha256()
    for path in [*(Path(__file__).parent / FMUS[fmu] for fmu in sorted(FMUS)), *_sources(BUNDLED)]:
        digest.update(path.name.encode())
        digest.update(path.read_bytes())
    return f"coflex_bundle_{digest.hexdigest()[:10]}"


def _slave_module(fmu: str) -> str:
    """The module name of the FMU's slave script (the facade, its imports rewritten)."""
    return f"{vendored_name()}_{fmu.lower()}"


def _slave_script(fmu: str) -> str:
    return _rewrite_imports((Path(__file__).parent / FMUS[fmu]).read_text(), vendored_name(), BUNDLED)


def _rewrite_imports(text: str, package: str, bundled) -> str:
    """The facade's imports of ``coflex.<bundled>`` as imports of the FMU's own package (the
    packages themselves import each other relatively, so they are copied as they are)."""
    names = "|".join(bundled)
    return re.sub(rf"^(\s*)(from|import) coflex\.({names})\b", rf"\1\2 {package}.\3", text, flags=re.MULTILINE)


def _stage(fmu: str, stage: Path) -> tuple[Path, Path]:
    package = vendored_name()
    root = stage / package
    root.mkdir(parents=True)
    (root / "__init__.py").write_text('"""Sources of coflex bundled into its FMUs."""\n')
    for name in BUNDLED:
        (root / name).mkdir()
        for source in _sources([name]):
            (root / name / source.name).write_text(_rewrite_imports(source.read_text(), package, BUNDLED))
    script = stage / f"{_slave_module(fmu)}.py"
    script.write_text(_slave_script(fmu))
    return script, root


def _child(element: ElementTree.Element, tag: str) -> ElementTree.Element:
    """The child ``tag`` that pythonfmu's model description always has."""
    found = element.find(tag)
    if found is None:
        raise NativeBuildError(f"pythonfmu wrote a modelDescription.xml without {tag}")
    return found


def _complete_model_description(xml: bytes) -> bytes:
    root = ElementTree.fromstring(xml)
    variables = _child(root, "ModelVariables")
    units = _units()
    used = set()
    outputs, parameters = [], []
    for index, variable in enumerate(variables, start=1):
        name = variable.get("name")
        real = variable.find("Real")
        if real is not None and name in units and units[name] != "1":
            real.set("unit", units[name])
            used.add(units[name])
        if variable.get("causality") == "output":
            outputs.append(index)
        if variable.get("causality") == "parameter":
            parameters.append(index)
    if used:
        definitions = ElementTree.Element("UnitDefinitions")
        for unit in sorted(used):
            ElementTree.SubElement(definitions, "Unit", name=unit)
        root.insert(list(root).index(_child(root, "CoSimulation")) + 1, definitions)
    structure = _child(root, "ModelStructure")
    for child in list(structure):
        structure.remove(child)
    node = ElementTree.SubElement(structure, "Outputs")
    for index in outputs:
        ElementTree.SubElement(node, "Unknown", index=str(index), dependencies="")
    node = ElementTree.SubElement(structure, "InitialUnknowns")
    for index in outputs:
        ElementTree.SubElement(node, "Unknown", index=str(index),
                               dependencies=" ".join(str(p) for p in parameters))
    ElementTree.indent(root)
    return ElementTree.tostring(root, encoding="UTF-8", xml_declaration=True)


def _manifest(bundle: StandaloneBundle, binaries: tuple[Path, Path, Path]) -> str:
    """resources/python/standalone.txt: the glibc the FMU needs (its bundle's and its own
    binaries' newest symbol version), why, and what the worker loads in which order."""
    glibc, why = bundle.glibc, bundle.glibc_why
    for path, (_, versions) in _elf_facts(list(binaries)).items():
        for version in versions:
            if _version_key(version.split("_", 1)[1]) > _version_key(glibc):
                glibc, why = version.split("_", 1)[1], f"{path.name} binds to {version}; {why.split('; ', 1)[-1]}"
    return "\n".join([f"glibc {glibc}", f"glibc-why {why}", *bundle.manifest]) + "\n"


def _finish(fmu_path: Path, binaries: tuple[Path, Path, Path], bundle: StandaloneBundle | None = None) -> None:
    """The model description completed, pythonfmu's binaries (every platform's) replaced by
    the loader and runtime built for the target interpreter; for a standalone FMU also the
    worker and the Python it runs (resources/python)."""
    temporary = fmu_path.with_suffix(".tmp")
    loader, runtime, worker = binaries
    if bundle is not None:  # its Python's entries as compressed once, then the FMU's own appended
        shutil.copyfile(_bundle_archive(bundle), temporary)
    with zipfile.ZipFile(fmu_path) as source, \
            zipfile.ZipFile(temporary, "a" if bundle else "w", zipfile.ZIP_DEFLATED) as target:
        identifier = _child(ElementTree.fromstring(source.read("modelDescription.xml")), "CoSimulation").get(
            "modelIdentifier")
        for item in source.infolist():
            if item.filename.startswith("binaries/"):
                continue
            data = source.read(item.filename)
            if item.filename == "modelDescription.xml":
                data = _complete_model_description(data)
            target.writestr(item, data)
        libraries = [(f"{identifier}.so", loader), (RUNTIME_NAME, runtime)]
        if bundle is not None:
            libraries.append((WORKER_NAME, worker))
        for name, path in libraries:
            _add(target, f"binaries/{PLATFORM}/{name}", path.read_bytes(), 0o755)
        if bundle is not None:
            _add(target, "resources/python/standalone.txt", _manifest(bundle, binaries).encode(), 0o644)
    temporary.replace(fmu_path)


def _bundle_archive(bundle: StandaloneBundle) -> Path:
    """A zip of the bundle's files as the entries ``resources/python/...``, kept beside the bundle
    in its cache: compressing its 360 MB is most of a standalone build's time, so both FMUs and
    every later build copy the compressed entries instead."""
    archive = bundle.home.parent / "resources-python.zip"
    with open(archive.with_suffix(".lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # one compression per bundle: a second build waits for it
        if not archive.is_file():
            staging = archive.with_name(f"{archive.name}.{os.getpid()}")
            with zipfile.ZipFile(staging, "w") as target:
                for path in sorted(bundle.home.rglob("*")):
                    if path.is_file():
                        _add(target, f"resources/python/{path.relative_to(bundle.home).as_posix()}",
                             path.read_bytes(), path.stat().st_mode & 0o777)
            staging.replace(archive)
    return archive


def _add(archive: zipfile.ZipFile, name: str, data: bytes, mode: int) -> None:
    entry = zipfile.ZipInfo(name, date_time=(1980, 1, 1, 0, 0, 0))
    entry.external_attr = mode << 16
    entry.compress_type = zipfile.ZIP_DEFLATED
    archive.writestr(entry, data)


# for each FMU, one slave of its class (found as the runtime finds it) per variant of its
# parameters, initialized and stepped a few times: what compiles the kernels a run uses
_FIRST_STEP = r"""
import importlib, json, sys
resources = sys.argv[1]
sys.path.insert(0, resources)
from pythonfmu import Fmi2Slave

def first_steps(module_name, variants):
    module = importlib.import_module(module_name)
    found = [v for v in vars(module).values() if isinstance(v, type) and issubclass(v, Fmi2Slave)
             and v.__module__ == module.__name__]
    for index, variant in enumerate(variants):
        slave = max(found, key=lambda c: len(c.__mro__))(instance_name="kernels", resources=resources, visible=False)
        names = {v.name for v in slave.vars.values()}
        for name, value in variant.items():
            if name not in names:
                sys.exit(f"no parameter {name!r} in {sorted(names)}")
            setattr(slave, name, value)
        slave.setup_experiment(0.0, None, None)
        slave.enter_initialization_mode()
        slave.exit_initialization_mode()
        try:
            for k in range(3):
                if not slave.do_step(0.002 * k, 0.002):
                    sys.exit(f"step {k} of {variant} failed: " + "; ".join(str(m) for m in slave._get_log_queue()))
        except ZeroDivisionError:
            if index == 0:  # zero inputs are no state of the testbed: a later variant's kernels,
                raise       # compiled by then, may divide by them
        slave.terminate()

for module_name, variants in json.loads(sys.argv[2]):
    first_steps(module_name, variants)
"""
# the parameters of each first step: the defaults, and what reaches kernels they do not (the
# testbed setting's estimators and friction, the plant's integrator without the exponential step)
_KERNEL_VARIANTS = {
    "Plant": ({}, {"exponential_step": False, "sensor_model": True, "actuator_model": True}),
    "Controller": ({}, {"ideal_payload_sensor": False, "actuation_delay": 0.002, "adapt_friction": True},
                   {"ideal_payload_sensor": False, "estimator": "derivative"}),
}


def _cpu() -> str:
    """What numba's kernel cache keys on of this machine's CPU: its model and features."""
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        return ""
    return "\n".join(sorted({line for line in lines if line.startswith(("model name", "flags", "Features"))}))


def _kernel_cache_root() -> Path:
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "coflex" / "kernels"


def compiled_kernels(fmu_path: Path, target: TargetPython) -> dict[str, bytes]:
    """numba's cache files of the bundle's kernels (names under ``resources/``), from the first
    steps of every FMU in ``target``'s environment, once per sources, interpreter, CPU and
    variants: every FMU carries the same bundle, so one compile serves them all."""
    digest = hashlib.sha256(repr((vendored_name(), target, _cpu(), _KERNEL_VARIANTS)).encode()).hexdigest()[:16]
    kept = _kernel_cache_root() / f"bundle_{digest}"
    kept.parent.mkdir(parents=True, exist_ok=True)
    with open(kept.with_name(f"{kept.name}.lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # one compile per content: a second build waits for it
        if not (kept / "complete").is_file():
            _compile_kernels(fmu_path, target, kept)
    return {path.relative_to(kept).as_posix(): path.read_bytes() for path in sorted(kept.rglob("*.nb[ic]"))}


def _compile_kernels(fmu_path: Path, target: TargetPython, kept: Path) -> None:
    """A few steps of each FMU's variants (``_KERNEL_VARIANTS``) in a scratch copy of the
    bundle (from the FMU at ``fmu_path``, with every FMU's slave script), in ``target``'s
    environment; numba's cache files they wrote kept in ``kept``."""
    with tempfile.TemporaryDirectory(prefix="coflex_kernels_") as scratch:
        with zipfile.ZipFile(fmu_path) as archive:
            archive.extractall(scratch, [n for n in archive.namelist() if n.startswith("resources/")
                                         and not n.startswith("resources/python/")])
        resources = Path(scratch) / "resources"
        for fmu in FMUS:
            (resources / f"{_slave_module(fmu)}.py").write_text(_slave_script(fmu))
        plan = [(_slave_module(fmu), _KERNEL_VARIANTS[fmu]) for fmu in FMUS]
        environment = {k: v for k, v in os.environ.items() if not k.startswith(("NUMBA_", "PYTHON"))}
        done = subprocess.run([target.executable, "-c", _FIRST_STEP, str(resources), json.dumps(plan)],
                              capture_output=True, text=True, env=environment, check=False)
        if done.returncode != 0:
            raise NativeBuildError(f"{fmu_path.name}: compiling the kernels of its bundle (a first step of each "
                                   f"FMU) failed:\n{done.stderr.strip()[-3000:]}")
        staging = kept.with_name(f"{kept.name}.{os.getpid()}")
        shutil.rmtree(staging, ignore_errors=True)
        for path in sorted(resources.rglob("__pycache__/*.nb[ic]")):
            copy = staging / path.relative_to(resources)
            copy.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(path, copy)
        (staging / "complete").parent.mkdir(parents=True, exist_ok=True)
        (staging / "complete").write_text("")
        shutil.rmtree(kept, ignore_errors=True)
        staging.replace(kept)


def _forget_staged_modules(stage: Path) -> None:
    """Drop the modules pythonfmu's builder imported from the staging folder.

    The builder imports the slave script to write the model description, and with it the
    bundled package, and leaves that in ``sys.modules``: an FMU of the same sources
    instantiated later in this process would run those modules (from a folder deleted by
    then, where numba cannot keep its compiled kernel, so it compiles again in every such
    process) instead of the FMU's own unpacked copy. Modules loaded from anywhere else
    (an FMU already running in this process) stay.
    """
    prefixes = tuple({os.path.join(str(stage), ""), os.path.join(str(stage.resolve()), "")})
    for name, module in list(sys.modules.items()):
        origin = getattr(module, "__file__", None)
        if isinstance(origin, str) and origin.startswith(prefixes):
            del sys.modules[name]


def build_fmu(fmu: str, out_dir: Path | str, python: str | os.PathLike | TargetPython | None = None,
              standalone: bool = False) -> Path:
    """Build one FMU ("Plant" or "Controller") into ``out_dir`` for the interpreter ``python``
    (a path, default: this one); returns its path. ``standalone``: the FMU carries that
    interpreter and the packages it imports, and runs on machines without them."""
    if fmu not in FMUS:
        raise ValueError(f"unknown FMU {fmu!r}: expected one of {sorted(FMUS)}")
    interpreter = python if isinstance(python, TargetPython) else TargetPython.of(python)
    binaries = build_binaries(interpreter)
    bundle = build_standalone(interpreter) if standalone else None
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="coflex_fmu_") as stage:
        script, package = _stage(fmu, Path(stage))
        try:
            built = FmuBuilder.build_FMU(script, dest=out_dir, project_files=[package],
                                         canGetAndSetFMUstate=True, canSerializeFMUstate=True)
        finally:
            _forget_staged_modules(Path(stage))
    target = out_dir / f"{fmu}.fmu"
    if Path(built) != target:
        shutil.move(built, target)
    _finish(target, binaries, bundle)
    kernels = compiled_kernels(target, interpreter)
    with zipfile.ZipFile(target, "a") as archive:
        for name, data in kernels.items():
            _add(archive, f"resources/{name}", data, 0o644)
    return target


def build_fmus(out_dir: Path | str = "build/fmus", python: str | os.PathLike | TargetPython | None = None,
               standalone: bool = False) -> dict[str, Path]:
    """Build Plant.fmu and Controller.fmu for the interpreter ``python`` (default: this one);
    ``standalone``: each carries its Python and packages (docs/fmus.md, "What a machine needs")."""
    target = python if isinstance(python, TargetPython) else TargetPython.of(python)
    return {name: build_fmu(name, out_dir, target, standalone) for name in FMUS}
