"""The FMUs' native binaries, compiled for one Python interpreter with the system C compiler.

Each FMU's ``binaries/linux64/`` holds two libraries built from ``fmus/native/``: the loader
(``<modelIdentifier>.so``, what hosts load: no Python in it) and the runtime
(``coflex_fmi2_runtime.so``, the FMI functions over the pythonfmu slave class). Both record
the interpreter they were built for, so that a host without Python brings up that one, with
its environment's packages. A standalone FMU also carries the worker (``coflex_fmu_worker``)
and its own Python (:func:`build_standalone`: the interpreter, its standard library and the
packages the FMUs import, trimmed), which the worker runs out of the host's process. Builds
are cached by their inputs under ``~/.cache/coflex``.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
import sysconfig
from dataclasses import dataclass
from pathlib import Path

SOURCES = Path(__file__).with_name("native")
RUNTIME_NAME = "coflex_fmi2_runtime.so"
MASTER_LOOP_NAME = "coflex_master_loop.so"
# what the FMUs' own binaries are built from (master_loop.c is the master's, built by build_master_loop)
FMU_SOURCES = ("loader.c", "runtime.c", "worker.c", "wire.h")
WORKER_NAME = "coflex_fmu_worker"
PLATFORM = "linux64"
# what the slave classes import at instantiation, checked in the target environment at build time
REQUIRED_MODULES = ("pythonfmu", "numpy", "scipy", "numba")

_PROBE = r"""
import importlib.util, json, os, site, sys, sysconfig
var = sysconfig.get_config_var
names = [n for n in (var("INSTSONAME"), var("LDLIBRARY")) if n and ".so" in n]
dirs = [d for d in (var("LIBDIR"), os.path.join(var("LIBDIR") or "", var("MULTIARCH") or ""), var("LIBPL")) if d]
libpython = next((os.path.join(d, n) for n in names for d in dirs if os.path.isfile(os.path.join(d, n))), "")
print(json.dumps({
    "executable": sys.executable,
    "prefix": sys.prefix,
    "version": "{}.{}".format(*sys.version_info[:2]),
    "include": sysconfig.get_paths()["include"],
    "libpython": libpython,
    "site_dirs": site.getsitepackages(),
    "missing": [m for m in MODULES if importlib.util.find_spec(m) is None],
}))
""".replace("MODULES", repr(REQUIRED_MODULES))


class NativeBuildError(RuntimeError):
    """The FMUs' binaries cannot be built: what is missing and how to get it."""


@dataclass(frozen=True)
class TargetPython:
    """The interpreter an FMU's binaries are built for (``python`` of ``coflex build-fmus``)."""

    executable: str
    version: str
    include: str
    libpython: str  # the shared libpython a host without Python loads; "" if there is none
    site_dirs: tuple[str, ...]
    prefix: str = ""  # sys.prefix: in this environment a standalone FMU runs in process

    @classmethod
    def of(cls, python: str | os.PathLike | None = None) -> TargetPython:
        """The interpreter ``python`` (default: this one), checked to have what the FMUs need."""
        executable = sys.executable if python is None else str(python)
        if python is not None and shutil.which(executable) is None:
            raise NativeBuildError(f"--python {executable!r}: no such interpreter")
        try:
            probe = subprocess.run([executable, "-c", _PROBE], capture_output=True, text=True, timeout=60,
                                   check=True)
        except (OSError, subprocess.SubprocessError) as error:
            raise NativeBuildError(f"cannot query the interpreter {executable!r}: {error}") from error
        found = json.loads(probe.stdout)
        if found["missing"]:
            raise NativeBuildError(f"{executable} lacks {', '.join(found['missing'])}, which the FMUs import: "
                                   f"install them in its environment (e.g. `{executable} -m pip install coflex`)")
        if not (Path(found["include"]) / "Python.h").is_file():
            raise NativeBuildError(f"no Python.h in {found['include']}: install the development headers of "
                                   f"Python {found['version']} (Debian: apt-get install python{found['version']}-dev)")
        return cls(executable, found["version"], found["include"], found["libpython"], tuple(found["site_dirs"]),
                   found["prefix"])


def compiler() -> str:
    """The C compiler: ``$CC``, else cc, gcc or clang on the PATH."""
    for candidate in (os.environ.get("CC"), "cc", "gcc", "clang"):
        found = shutil.which(candidate) if candidate else None
        if found:
            return found
    raise NativeBuildError("no C compiler found ($CC, cc, gcc, clang): coflex compiles each FMU's binary for its "
                           "Python interpreter; install one (Debian: apt-get install gcc)")


def fmi_headers() -> Path:
    """The FMI 2.0 headers fmpy ships (the standard's own files)."""
    import fmpy

    return Path(fmpy.__file__).parent / "c-code"


def _c_string(text: str) -> str:
    return '"' + text.replace("\\", "\\\\").replace('"', '\\"') + '"'


def _commands(target: TargetPython, cc: str, out: Path) -> dict[str, list[str]]:
    common = [cc, "-shared", "-fPIC", "-O2", "-std=gnu11", "-Wall", "-fvisibility=hidden", f"-I{fmi_headers()}"]
    runtime = common + [f"-I{target.include}", f"-DCOFLEX_PYTHON_EXECUTABLE={_c_string(target.executable)}",
                        f"-DCOFLEX_SITE_DIRS={_c_string(os.pathsep.join(target.site_dirs))}",
                        f"-DCOFLEX_BUILD_PREFIX={_c_string(target.prefix)}",
                        "-Wl,-Bsymbolic", str(SOURCES / "runtime.c"), "-o", str(out / RUNTIME_NAME), "-lpthread"]
    # the loader must not need anything a bare host lacks: no undefined symbols (-z defs)
    loader = common + [f"-DCOFLEX_LIBPYTHON={_c_string(target.libpython)}", "-Wl,-z,defs",
                       str(SOURCES / "loader.c"), "-o", str(out / "loader.so"), "-ldl", "-lpthread"]
    worker = [cc, "-O2", "-std=gnu11", "-Wall", f"-I{fmi_headers()}", str(SOURCES / "worker.c"), "-o",
              str(out / WORKER_NAME), "-ldl"]
    return {"runtime.c": runtime, "loader.c": loader, "worker.c": worker}


def _cache_root() -> Path:
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "coflex" / "fmu-binaries"


def build_binaries(target: TargetPython | None = None) -> tuple[Path, Path, Path]:
    """The loader, the runtime and the worker built for ``target`` (default: this
    interpreter), cached."""
    if not sys.platform.startswith("linux") or sysconfig.get_config_var("SIZEOF_VOID_P") != 8:
        raise NativeBuildError(f"the FMUs' binaries are built for 64-bit Linux only, not {sys.platform}")
    target = target or TargetPython.of()
    cc = compiler()
    digest = hashlib.sha256(repr((target, cc)).encode())
    for name in FMU_SOURCES:
        digest.update((SOURCES / name).read_bytes())
    for header in sorted(fmi_headers().glob("fmi2*.h")):
        digest.update(header.read_bytes())
    out = _cache_root() / digest.hexdigest()[:16]
    loader, runtime, worker = out / "loader.so", out / RUNTIME_NAME, out / WORKER_NAME
    if loader.is_file() and runtime.is_file() and worker.is_file():
        return loader, runtime, worker
    staging = out.with_name(f"{out.name}.{os.getpid()}")
    staging.mkdir(parents=True, exist_ok=True)
    for name, command in _commands(target, cc, staging).items():
        done = subprocess.run(command, check=False, capture_output=True, text=True)
        if done.returncode != 0:
            raise NativeBuildError(f"compiling fmus/native/{name} failed ({' '.join(command)}):\n"
                                   f"{done.stderr.strip()}")
    # another process (a second pytest-xdist worker, say) may have put its own complete copy
    # there meanwhile: keep it, never remove a complete folder that someone may be reading
    complete = loader.is_file() and runtime.is_file() and worker.is_file()
    if out.exists() and not complete:  # a leftover of an interrupted build
        shutil.rmtree(out, ignore_errors=True)
    if not complete:
        try:
            staging.replace(out)
        except OSError:
            if not (loader.is_file() and runtime.is_file() and worker.is_file()):
                raise
    shutil.rmtree(staging, ignore_errors=True)
    return loader, runtime, worker


def build_master_loop() -> Path:
    """The co-simulation master's step loop (``fmus/native/master_loop.c``) as a shared
    library for this machine, cached by its source and the compiler."""
    cc = compiler()
    source = SOURCES / "master_loop.c"
    digest = hashlib.sha256(repr(cc).encode())
    digest.update(source.read_bytes())
    for header in sorted(fmi_headers().glob("fmi2*.h")):
        digest.update(header.read_bytes())
    out = _cache_root() / f"master-{digest.hexdigest()[:16]}" / MASTER_LOOP_NAME
    if out.is_file():
        return out
    out.parent.mkdir(parents=True, exist_ok=True)
    staging = out.with_name(f"{out.name}.{os.getpid()}")
    # -ffp-contract=off: t0 + n h exactly as Python computes it (no fused multiply-add)
    command = [cc, "-shared", "-fPIC", "-O2", "-std=gnu11", "-ffp-contract=off", "-Wall", "-fvisibility=hidden",
               f"-I{fmi_headers()}", str(source), "-o", str(staging)]
    done = subprocess.run(command, check=False, capture_output=True, text=True)
    if done.returncode != 0:
        raise NativeBuildError(f"compiling fmus/native/master_loop.c failed ({' '.join(command)}):\n"
                               f"{done.stderr.strip()}")
    staging.replace(out)  # atomic: a process reading another's copy sees a complete library
    return out


# -- standalone FMUs: the Python and the packages an FMU carries ------------------------------

# the distributions the FMUs' code imports, with what they import in turn
BUNDLED_DISTRIBUTIONS = ("numpy", "numba", "llvmlite", "scipy", "pythonfmu")
# the C library: what a standalone FMU may take from the machine (everything else it carries)
GLIBC_LIBRARIES = frozenset({"libc.so.6", "libm.so.6", "libdl.so.2", "libpthread.so.0", "librt.so.1",
                             "libutil.so.1", "libresolv.so.2", "libanl.so.1", "libmvec.so.1",
                             "ld-linux-x86-64.so.2", "ld-linux-aarch64.so.1", "linux-vdso.so.1"})
# of the standard library: what no FMU runs (tests, GUIs, installers, build files)
_STDLIB_EXCLUDED = frozenset({"test", "idlelib", "tkinter", "turtledemo", "ensurepip", "lib2to3", "pydoc_data",
                              "venv", "site-packages", "__pycache__", "sqlite3", "curses", "dbm", "turtle.py",
                              "__phello__"})
_DYNLOAD_EXCLUDED = ("_tkinter", "_test", "xx", "_ctypes_test", "readline", "_curses", "_dbm", "_gdbm", "nis",
                     "_sqlite3", "_xxtestfuzz", "_testbuffer", "_testcapi")
# of the packages: tests, headers and sources of compiled code, type stubs, build tools, GPUs
_PACKAGE_EXCLUDED_DIRS = frozenset({"tests", "test", "__pycache__", "include", "_pyinstaller", "cuda",
                                    "doc", "benchmarks"})
_PACKAGE_EXCLUDED_SUFFIXES = (".pyi", ".pxd", ".pyx", ".h", ".hpp", ".c", ".cpp", ".f", ".f90", ".a", ".pc",
                              ".cmake", ".pyc", ".typed")
_BUNDLE_FORMAT = "4"  # raised when what a bundle holds changes, so that cached bundles are rebuilt

_BUNDLE_PROBE = r"""
import importlib, importlib.metadata as metadata, json, os, sys, sysconfig
for name in NAMES:
    importlib.import_module(name)
found = {}
for name in DISTRIBUTIONS:
    dist = metadata.distribution(name)
    wheel = dist.read_text("WHEEL") or ""
    found[name] = {"version": dist.version, "root": str(dist.locate_file("")),
                   "files": [str(f) for f in dist.files or ()],
                   "tags": [line.split(":", 1)[1].strip() for line in wheel.splitlines() if line.startswith("Tag:")]}
print(json.dumps({
    "stdlib": sysconfig.get_paths()["stdlib"],
    # the extension modules' folder (no module names it for sure: Debian builds _struct in)
    "dynload": sysconfig.get_config_var("DESTSHARED") or next(p for p in sys.path if p.endswith("lib-dynload")),
    "libpython": LIBPYTHON,
    "version": "{}.{}".format(*sys.version_info[:2]),
    "distributions": found,
    "modules": sorted(sys.modules),
}))
"""


def _scipy_imports() -> list[str]:
    """The scipy modules the FMUs' sources import (``import scipy.linalg``, ``from scipy.x import``)."""
    import re

    root = Path(__file__).resolve().parent.parent
    names = {"scipy"}
    for folder in ("plant", "controller", "fmus"):
        for source in (root / folder).glob("*.py"):
            names.update(re.findall(r"^\s*(?:import|from)\s+(scipy(?:\.\w+)+)", source.read_text(), re.MULTILINE))
    return sorted(names)


def _elf_facts(paths: list[Path]) -> dict[Path, tuple[set[str], set[str]]]:
    """Per ELF file: the libraries it needs (DT_NEEDED) and the glibc symbol versions it
    binds to (GLIBC_2.x), read with binutils' readelf."""
    readelf = shutil.which("readelf")
    if readelf is None:
        raise NativeBuildError("no readelf found: a standalone FMU's build reads its libraries' needs with it "
                               "(Debian: apt-get install binutils)")
    import re

    facts: dict[Path, tuple[set[str], set[str]]] = {}
    for start in range(0, len(paths), 200):
        chunk = paths[start:start + 200]
        done = subprocess.run([readelf, "--wide", "-d", "-V", *map(str, chunk)], capture_output=True, text=True,
                              check=False)
        current = chunk[0] if len(chunk) == 1 else None
        for line in done.stdout.splitlines():
            if line.startswith("File: "):
                current = Path(line[6:].strip())
                continue
            if current is None:
                continue
            needed, versions = facts.setdefault(current, (set(), set()))
            match = re.search(r"\(NEEDED\)\s+Shared library: \[(.+?)\]", line)
            if match:
                needed.add(match.group(1))
            versions.update(re.findall(r"Name: (GLIBC_\d+\.\d+(?:\.\d+)?)", line))
    return facts


def _version_key(text: str) -> tuple[int, ...]:
    return tuple(int(part) for part in text.split("."))


def _is_elf(path: Path) -> bool:
    with open(path, "rb") as file:
        return file.read(4) == b"\x7fELF"


def _system_library(name: str, needed_by: Path) -> Path | None:
    """Where the dynamic linker finds the library ``name`` that ``needed_by`` needs (ldd)."""
    done = subprocess.run(["ldd", str(needed_by)], capture_output=True, text=True, check=False)
    for line in done.stdout.splitlines():
        parts = line.split()
        if len(parts) >= 3 and parts[0] == name and parts[1] == "=>" and parts[2].startswith("/"):
            return Path(parts[2])
    return None


def _copy_tree(source: Path, target: Path, skip) -> None:
    for path in sorted(source.rglob("*")):
        relative = path.relative_to(source)
        if skip(relative, path) or path.is_dir():
            continue
        destination = target / relative
        destination.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(path, destination)


@dataclass(frozen=True)
class StandaloneBundle:
    """The Python an FMU carries (its ``resources/python``): the folder, its manifest's
    lines (preloads in dependency order, libpython) and the glibc it needs, with why."""

    home: Path
    manifest: tuple[str, ...]
    glibc: str
    glibc_why: str
    size: int


def _bundle_root() -> Path:
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "coflex" / "standalone"


def probe_installation(target: TargetPython, modules: list[str], distributions: tuple[str, ...]) -> dict:
    """Where ``target``'s standard library, extension modules and libpython are, and the files
    of ``distributions``, after importing ``modules`` (all it then imported: "modules")."""
    probe = _BUNDLE_PROBE.replace("NAMES", repr(modules)).replace("DISTRIBUTIONS", repr(distributions))
    probe = probe.replace("LIBPYTHON", repr(target.libpython))
    try:
        done = subprocess.run([target.executable, "-c", probe], capture_output=True, text=True, timeout=300,
                              check=True)
    except subprocess.CalledProcessError as error:
        raise NativeBuildError(f"cannot list what {target.executable} runs the FMUs with: "
                               f"{error.stderr.strip()[-2000:]}") from error
    return json.loads(done.stdout)


def build_standalone(target: TargetPython | None = None) -> StandaloneBundle:
    """The interpreter, its standard library and the packages the FMUs import, trimmed to what
    runs, as one folder an FMU carries; built from ``target``'s installation and cached under
    ``~/.cache/coflex/standalone`` by its content (the interpreter and each distribution's
    version and files)."""
    target = target or TargetPython.of()
    if not target.libpython:
        raise NativeBuildError(f"{target.executable} has no shared libpython (it was built without "
                               "--enable-shared): a standalone FMU carries that library; use an interpreter built "
                               "with it (pyenv's, conda's, Debian's python3 with libpython3.X)")
    names = ["numpy", "numba", "llvmlite", "pythonfmu.fmi2slave", *_scipy_imports()]
    found = probe_installation(target, names, BUNDLED_DISTRIBUTIONS)
    # the scipy subpackages the FMUs' code imports, with what those import in turn
    scipy_parts = sorted({m.split(".")[1] for m in found["modules"] if m.startswith("scipy.") and m.count(".") >= 1})
    digest = hashlib.sha256(repr((_BUNDLE_FORMAT, target, scipy_parts, sorted(
        (n, d["version"], len(d["files"])) for n, d in found["distributions"].items()))).encode())
    digest.update(Path(target.libpython).read_bytes()[:1 << 20])
    home = _bundle_root() / digest.hexdigest()[:16] / "python"
    manifest_path = home.parent / "bundle.json"
    if manifest_path.is_file():
        recorded = json.loads(manifest_path.read_text())
        return StandaloneBundle(home, tuple(recorded["manifest"]), recorded["glibc"], recorded["glibc_why"],
                                recorded["size"])
    staging = home.parent.with_name(f"{home.parent.name}.{os.getpid()}")
    shutil.rmtree(staging, ignore_errors=True)
    _assemble(found, scipy_parts, target, staging / "python")
    bundle = _finish_bundle(found, staging / "python", target)
    (staging / "bundle.json").write_text(json.dumps({"manifest": list(bundle.manifest), "glibc": bundle.glibc,
                                                     "glibc_why": bundle.glibc_why, "size": bundle.size}))
    shutil.rmtree(home.parent, ignore_errors=True)
    staging.replace(home.parent)
    return StandaloneBundle(home, bundle.manifest, bundle.glibc, bundle.glibc_why, bundle.size)


def _assemble(found: dict, scipy_parts: list[str], target: TargetPython, home: Path) -> None:
    version = found["version"]
    lib = home / "lib"
    stdlib = lib / f"python{version}"
    lib.mkdir(parents=True)
    shutil.copy2(found["libpython"], lib / Path(found["libpython"]).name)
    source = Path(found["stdlib"])
    dynload = Path(found["dynload"])

    def skip_stdlib(relative: Path, path: Path) -> bool:
        top = relative.parts[0]
        if top in _STDLIB_EXCLUDED or top.startswith("config-") or "__pycache__" in relative.parts:
            return True
        return (path.is_relative_to(dynload) or bool({"test", "tests"} & set(relative.parts[:-1]))
                or relative.suffix in (".pyc", ".exe"))

    _copy_tree(source, stdlib, skip_stdlib)
    for module in sorted(dynload.glob("*.so")):
        if not module.name.startswith(_DYNLOAD_EXCLUDED):
            (stdlib / "lib-dynload").mkdir(parents=True, exist_ok=True)
            shutil.copy2(module, stdlib / "lib-dynload" / module.name)
    site = stdlib / "site-packages"
    for name, dist in found["distributions"].items():
        root = Path(dist["root"])
        for file in dist["files"]:
            relative = Path(file)
            parts = relative.parts
            if parts[0] == ".." or not (root / relative).is_file():  # scripts in bin/, files not installed
                continue
            if any(p in _PACKAGE_EXCLUDED_DIRS for p in parts[:-1]) or relative.name.endswith(_PACKAGE_EXCLUDED_SUFFIXES):
                continue
            if parts[0].endswith(".dist-info") and relative.name in ("RECORD", "INSTALLER", "REQUESTED"):
                continue
            if name == "pythonfmu" and len(parts) > 1 and parts[1] == "resources":  # its own binaries, templates
                continue
            if name == "scipy" and len(parts) > 2 and parts[0] == "scipy" and (root / "scipy" / parts[1]).is_dir() \
                    and parts[1] not in scipy_parts:
                continue
            destination = site / relative
            destination.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(root / relative, destination)
    # (no strip: it breaks the libraries auditwheel patched, numba's and scipy's among them)
    # bytecode that stays valid whatever the unpacked files' times (zip extraction sets them anew)
    subprocess.run([target.executable, "-m", "compileall", "-q", "-q", "--invalidation-mode", "unchecked-hash",
                    str(stdlib)], check=False, capture_output=True)


def _finish_bundle(found: dict, home: Path, target: TargetPython) -> StandaloneBundle:
    """The system libraries the bundle's ELF files need, copied in (all but the C library),
    their preload order, and the glibc the whole needs."""
    carried = home / "lib" / "coflex-libs"
    elves = [p for p in home.rglob("*") if p.is_file() and not p.is_symlink() and (p.suffix == ".so" or ".so." in p.name)
             and _is_elf(p)]
    provided = {p.name for p in elves}
    facts = _elf_facts(elves)
    added: dict[str, Path] = {}
    pending = [(n, path) for path, (needed, _) in facts.items() for n in sorted(needed)]
    while pending:
        name, needed_by = pending.pop()
        if name in GLIBC_LIBRARIES or name in provided or name in added:
            continue
        found_at = _system_library(name, needed_by)
        if found_at is None:
            raise NativeBuildError(f"{needed_by} needs {name}, which the dynamic linker does not find here")
        carried.mkdir(parents=True, exist_ok=True)
        copy = carried / name
        shutil.copy2(found_at.resolve(), copy)
        added[name] = copy
        facts.update(_elf_facts([copy]))
        pending += [(n, copy) for n in sorted(facts[copy][0])]
    # preload order: every carried library after the carried ones it needs
    order: list[str] = []

    def visit(name: str, seen: set[str]) -> None:
        if name in order or name in seen or name not in added:
            return
        seen.add(name)
        for dependency in sorted(facts[added[name]][0]):
            visit(dependency, seen)
        order.append(name)

    for name in sorted(added):
        visit(name, set())
    versions = {v: p for p, (_, vs) in facts.items() for v in vs}
    newest = max(versions, key=lambda v: _version_key(v.split("_", 1)[1]), default="GLIBC_2.17")
    glibc = newest.split("_", 1)[1]
    tags = {n: min((t for t in d["tags"] if "manylinux" in t), default="", key=lambda t: t)
            for n, d in found["distributions"].items()}
    wheels = ", ".join(f"{n} {found['distributions'][n]['version']} {t.split('-')[-1] or 'pure Python'}"
                       for n, t in sorted(tags.items()))
    why = (f"{versions[newest].relative_to(home)} binds to {newest}; the wheels: {wheels}")
    libpython = (home / "lib" / Path(found["libpython"]).name).relative_to(home)
    manifest = tuple([f"preload lib/coflex-libs/{name}" for name in order] + [f"libpython {libpython}"])
    size = sum(p.stat().st_size for p in home.rglob("*") if p.is_file())
    return StandaloneBundle(home, manifest, glibc, why, size)
