"""Shared fixtures (the testbed parameters and a plant), numba's stale caches dropped, its
kernels compiled once before xdist's workers start (tests/warm.py), and the vcan-guest plugin
(tests/guest_plugin.py) registered. Helpers for test modules: tests/helpers.py."""

from __future__ import annotations

import os

import pytest
from coflex.plant import Plant, default_parameters

from tests import guest_plugin


def pytest_configure(config):
    if not hasattr(config, "workerinput"):  # once per run: xdist's controller, before its workers
        if not os.environ.get(guest_plugin.GUEST_ENV):  # the guest sees the host's tree read-only
            _drop_stale_numba_caches()
        if (config.getoption("numprocesses", None) or 0) > 1 and not config.option.collectonly:
            _warm_kernels(config)
    config.pluginmanager.register(guest_plugin, "coflex-vcan-guest")


def _drop_stale_numba_caches() -> None:
    """numba's cache (``cache=True``) is keyed by each compiled function's own file: one that
    calls a compiled function of another module keeps the old callee after that module is
    edited. Every cached kernel of the project's packages is dropped once any of their
    sources is newer than the oldest cache entry (a fresh clone has none)."""
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    packages = [root / name for name in ("plant", "controller", "coflex", "hil", "fmus")]
    caches = [f for package in packages for f in (package / "__pycache__").glob("*.nb[ic]")]
    stamps = []
    for f in caches:
        try:
            stamps.append(f.stat().st_mtime)
        except FileNotFoundError:  # another test run (a second pytest beside this one) dropped it
            pass
    if stamps and max(source.stat().st_mtime for package in packages for source in package.glob("*.py")) > \
            min(stamps):
        for f in caches:
            f.unlink(missing_ok=True)


def _warm_kernels(config) -> None:
    """numba's kernels compiled once, in processes side by side (tests/warm.py), before the
    workers start; a failure here is left for the tests themselves to report."""
    import subprocess
    import sys
    import tempfile
    import time
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    started = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="coflex-warm-") as folder:
        from tests.warm import JOBS

        jobs = [subprocess.Popen([sys.executable, "-m", "tests.warm", *job, folder], cwd=root,
                                 stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True) for job in JOBS]
        errors = {" ".join(job.args[3:-1]): job.communicate()[1] for job in jobs}
        failed = [f"{name} ({(errors[name].strip().splitlines() or ['no message'])[-1]})"
                  for name, job in zip(errors, jobs) if job.returncode != 0]
    config._coflex_warm = f"numba's kernels warmed in {time.monotonic() - started:.0f} s" + (
        f"; failed: {', '.join(failed)}: the tests compile their own" if failed else "")


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    if getattr(config, "_coflex_warm", None):
        terminalreporter.write_line(config._coflex_warm)


@pytest.fixture(scope="session")
def params2():
    return default_parameters(modes_per_beam=2)


@pytest.fixture
def plant2(params2):
    return Plant(params2)
