"""The distribution claims one import name, ``coflex``: the wheel holds nothing outside
``coflex/`` (the folders plant/, controller/, fmus/ and hil/ become coflex.plant ...), with
the data files the code reads, and the installed project imports from outside the checkout."""

from __future__ import annotations

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def test_the_wheel_adds_exactly_one_top_level_import_name(tmp_path):
    source = tmp_path / "src"  # a copy: the build writes build/ and egg-info next to its sources
    source.mkdir()
    for item in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / item, source / item)
    for folder in ("coflex", "plant", "controller", "fmus", "hil"):
        shutil.copytree(ROOT / folder, source / folder, ignore=shutil.ignore_patterns("__pycache__", "*.nb[ic]"))
    built = subprocess.run([sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "--wheel-dir",
                            str(tmp_path), str(source)], capture_output=True, text=True, check=False)
    assert built.returncode == 0, built.stderr[-3000:]
    (wheel,) = tmp_path.glob("coflex-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    tops = {name.split("/", 1)[0] for name in names if ".dist-info/" not in name}
    assert tops == {"coflex"}, sorted(tops)
    info = next(n for n in names if n.endswith(".dist-info/top_level.txt"))
    assert zipfile.ZipFile(wheel).read(info).decode().split() == ["coflex"]
    for needed in ("coflex/plant/kernel.py", "coflex/controller/law.py", "coflex/fmus/master.py",
                   "coflex/fmus/native/loader.c", "coflex/fmus/native/runtime.c", "coflex/fmus/SystemStructure.ssd",
                   "coflex/hil/coflex.dbc", "coflex/hil/cia402/testbed.toml", "coflex/hil/cia402/drive.eds",
                   "coflex/sweep/spec.py", "coflex/cli.py"):
        assert needed in names, needed
    # every Python file of the four folders is in the wheel, under coflex/
    for folder in ("plant", "controller", "fmus", "hil"):
        for source in (ROOT / folder).rglob("*.py"):
            assert f"coflex/{source.relative_to(ROOT).as_posix()}" in names, source


def test_the_installed_project_imports_from_outside_the_checkout(tmp_path):
    out = subprocess.run([sys.executable, "-c", "import coflex.plant, coflex.hil.cia402, coflex.fmus.master, "
                          "coflex.controller; print(coflex.plant.__name__, coflex.controller.Controller.__module__)"],
                         cwd=tmp_path, check=True, capture_output=True, text=True)
    assert out.stdout.split() == ["coflex.plant", "coflex.controller.controller"]
