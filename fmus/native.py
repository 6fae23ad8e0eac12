"""The FMUs' native binaries, compiled for one Python interpreter with the system C compiler.

Each FMU's ``binaries/linux64/`` holds two libraries built from ``fmus/native/``: the loader
(``<modelIdentifier>.so``, what hosts load: no Python in it) and the runtime
(``coflex_fmi2_runtime.so``, the FMI functions over the pythonfmu slave class). Both record
the interpreter they were built for, so that a host without Python brings up that one, with
its environment's packages. Builds are cached by their inputs under ``~/.cache/coflex``.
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
        return cls(executable, found["version"], found["include"], found["libpython"], tuple(found["site_dirs"]))


def compiler() -> str:
    """The C compiler: ``$CC``, else cc, gcc or clang on the PATH."""
    for candidate in (os.environ.get("CC"), "cc", "gcc", "clang"):
        if candidate and shutil.which(candidate):
            return shutil.which(candidate)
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
                        "-Wl,-Bsymbolic", str(SOURCES / "runtime.c"), "-o", str(out / RUNTIME_NAME), "-lpthread"]
    # the loader must not need anything a bare host lacks: no undefined symbols (-z defs)
    loader = common + [f"-DCOFLEX_LIBPYTHON={_c_string(target.libpython)}", "-Wl,-z,defs",
                       str(SOURCES / "loader.c"), "-o", str(out / "loader.so"), "-ldl", "-lpthread"]
    return {"runtime.c": runtime, "loader.c": loader}


def _cache_root() -> Path:
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "coflex" / "fmu-binaries"


def build_binaries(target: TargetPython | None = None) -> tuple[Path, Path]:
    """The loader and the runtime built for ``target`` (default: this interpreter), cached."""
    if not sys.platform.startswith("linux") or sysconfig.get_config_var("SIZEOF_VOID_P") != 8:
        raise NativeBuildError(f"the FMUs' binaries are built for 64-bit Linux only, not {sys.platform}")
    target = target or TargetPython.of()
    cc = compiler()
    digest = hashlib.sha256(repr((target, cc)).encode())
    for source in sorted(SOURCES.glob("*.c")):
        digest.update(source.read_bytes())
    for header in sorted(fmi_headers().glob("fmi2*.h")):
        digest.update(header.read_bytes())
    out = _cache_root() / digest.hexdigest()[:16]
    loader, runtime = out / "loader.so", out / RUNTIME_NAME
    if loader.is_file() and runtime.is_file():
        return loader, runtime
    staging = out.with_name(f"{out.name}.{os.getpid()}")
    staging.mkdir(parents=True, exist_ok=True)
    for source, command in _commands(target, cc, staging).items():
        done = subprocess.run(command, check=False, capture_output=True, text=True)
        if done.returncode != 0:
            raise NativeBuildError(f"compiling fmus/native/{source} failed ({' '.join(command)}):\n"
                                   f"{done.stderr.strip()}")
    shutil.rmtree(out, ignore_errors=True)
    staging.replace(out)
    return loader, runtime
