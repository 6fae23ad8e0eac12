"""Every file and command the README names exists: a newcomer's first copy-paste works."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest

from coflex.cli import build_parser

ROOT = Path(__file__).resolve().parent.parent
README = (ROOT / "README.md").read_text()
FOLDERS = ("tests", "docs", "benchmarks", "scripts", "examples", "plant", "controller", "fmus", "hil", "coflex", ".ci")
PATHS = sorted({m.rstrip(".,:;)") for m in re.findall(r"\b(?:" + "|".join(re.escape(f) for f in FOLDERS)
                                                       + r")/[A-Za-z0-9_./-]+", README)})
COMMANDS = sorted(set(re.findall(r"^coflex ([a-z][a-z-]*)", README, flags=re.MULTILINE)))


def test_the_readme_names_files_and_commands():
    assert len(PATHS) > 10 and len(COMMANDS) > 5


@pytest.mark.parametrize("path", PATHS)
def test_every_path_the_readme_names_exists(path):
    assert (ROOT / path).exists(), f"README names {path}, which does not exist"


@pytest.mark.parametrize("command", COMMANDS)
def test_every_command_the_readme_shows_parses(command):
    """Each `coflex ...` line of the README's command block, options and all, is accepted by
    the command line's parser (nothing is run)."""
    lines = [line.split("#")[0].strip() for line in README.splitlines() if line.startswith(f"coflex {command}")]
    for line in lines:
        words = [w for w in shlex.split(line)[1:] if not (w.startswith("[") or w.endswith("]"))]
        words = [w.strip("[]") for w in words]
        arguments = build_parser().parse_args(words)
        assert arguments.command == command
