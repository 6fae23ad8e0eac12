"""The pytest plugin that runs SocketCAN tests in a qemu guest on hosts without CAN.

Tests marked ``vcan`` need a vcan interface. Where the host has one (or can create one) they
run here as they are. Otherwise each is replaced by an item of the same id that reports the
result of that very test run inside a qemu guest with Debian's kernel (tests/vcan_guest.py):
one guest boot per session runs all the selected ones, beside the host's own tests.
Registered by tests/conftest.py.
"""

from __future__ import annotations

import os
import sys

import pytest

_GUEST_ENV = "COFLEX_IN_GUEST"


@pytest.hookimpl(tryfirst=True)
def pytest_unconfigure(config):
    """A vcan guest still running (the session ended early: -x, ^C) is powered off."""
    thread = getattr(config, "_coflex_guest_thread", None)
    if thread is not None and thread.is_alive():
        config._coflex_guest_cancel.set()
        thread.join(timeout=30)


def pytest_collection_modifyitems(session, config, items):
    wanted = [item for item in items if item.get_closest_marker("vcan")]
    if not wanted or os.environ.get(_GUEST_ENV) or os.environ.get("COFLEX_TEST_CAN_INTERFACE") == "virtual":
        return
    from tests.vcan_guest import ensure_native_vcan, native_vcan_available

    if native_vcan_available():
        ensure_native_vcan("vcan0")
        return
    config._coflex_guest_ids = [item.nodeid for item in wanted]
    for index, item in enumerate(items):
        if item.get_closest_marker("vcan"):
            items[index] = GuestItem.from_parent(item.parent, name=item.name, original=item)
    # the guest runs beside the host's own tests; the modules with wall-clock tests come
    # first, before it boots (pytest_runtest_setup), and the guest's items last, so that they
    # wait for it only when nothing else is left
    realtime = {item.module for item in items if item.get_closest_marker("realtime")}
    items.sort(key=lambda item: 2 if isinstance(item, GuestItem) else 0 if item.module in realtime else 1)


@pytest.hookimpl(tryfirst=True)
def pytest_runtestloop(session):
    """Prepare the guest (build, compile, reference paths: on the host, at low priority) from
    the start; it boots once the first test that is not a wall-clock one begins."""
    config = session.config
    if getattr(config, "_coflex_guest_ids", None) and not config.option.collectonly:
        import threading

        config._coflex_guest_cancel = threading.Event()
        config._coflex_guest_boot = threading.Event()
        config._coflex_guest_thread = threading.Thread(target=_run_guest, args=(config,), daemon=True,
                                                       name="vcan-guest")
        config._coflex_guest_thread.start()


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    """The guest's own report (its wall time, its slowest tests), once it has run."""
    report = getattr(config, "_coflex_guest_report", None)
    if report:
        terminalreporter.write_sep("-", "vcan guest")
        terminalreporter.write_line(report)


def pytest_runtest_setup(item):
    boot = getattr(item.config, "_coflex_guest_boot", None)
    if boot is not None and not item.get_closest_marker("realtime"):
        boot.set()


class GuestFailure(Exception):
    """A test that failed (or never ran) inside the guest; its text is the guest's report."""


class GuestItem(pytest.Item):
    """Stands for one vcan test: passes or fails as that test did inside the guest."""

    def __init__(self, *, original, **kwargs):
        super().__init__(**kwargs)
        self.original_id = original.nodeid
        self.own_markers = list(original.own_markers)

    def runtest(self):
        status, text = _guest_outcomes(self.config).get(self.original_id, ("missing", None))
        if status == "passed":
            return
        if text is None:
            text = f"{self.original_id} did not run in the guest; console tail:\n{self.config._coflex_guest_tail}"
        raise GuestFailure(f"[in the vcan guest] {status}:\n{text}")

    def repr_failure(self, excinfo, style=None):
        if isinstance(excinfo.value, GuestFailure):
            return str(excinfo.value)
        return super().repr_failure(excinfo, style)

    def reportinfo(self):
        return self.path, None, f"{self.name} (in the vcan guest)"


def _guest_outcomes(config) -> dict:
    """The outcome of every vcan test run in the guest, by test id (waits for the guest)."""
    config._coflex_guest_thread.join()
    return config._coflex_guest_outcomes


def _run_guest(config) -> None:
    """Run every selected vcan test in one guest boot; keeps the outcomes and the console's tail."""
    config._coflex_guest_outcomes, config._coflex_guest_tail = {}, ""
    try:
        _run_guest_tests(config)
    except Exception as error:  # noqa: BLE001 - reported by every guest item
        import traceback

        config._coflex_guest_tail = "".join(traceback.format_exception(error))[-6000:]


def _run_guest_tests(config) -> None:
    import subprocess
    import tempfile
    from pathlib import Path
    from xml.etree import ElementTree

    from tests.vcan_guest import GuestError, run_in_guest

    root = Path(__file__).resolve().parent.parent
    share = Path(tempfile.mkdtemp(prefix="coflex-vcan-"))
    env = {
        _GUEST_ENV: "1",
        "COFLEX_FMU_DIR": str(share / "fmus"),
        "XDG_CACHE_HOME": str(share / "cache"),
        # numba caches built here for a generic x86-64, so that the guest's emulated CPU can
        # load them instead of compiling the kernels again (minutes under emulation)
        "NUMBA_CACHE_DIR": str(share / "numba"),
        "NUMBA_CPU_NAME": "generic",
        "PYTHONDONTWRITEBYTECODE": "1",
        "COFLEX_REFERENCE_DIR": str(share / "references"),
    }
    warmup = subprocess.run([sys.executable, "-m", "tests.vcan_warmup", str(share / "fmus")], cwd=root,
                            env={**os.environ, **env}, capture_output=True, text=True, check=False,
                            preexec_fn=lambda: os.nice(19))  # beside the host's tests: what they leave
    if warmup.returncode != 0:
        raise RuntimeError(f"tests.vcan_warmup failed (exit status {warmup.returncode}):\n{warmup.stderr[-4000:]}")
    while not (config._coflex_guest_boot.wait(0.5) or config._coflex_guest_cancel.is_set()):
        pass
    junit = share / "junit.xml"
    command = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-o", "addopts=-ra",
               "--durations=8", f"--junitxml={junit}", *config._coflex_guest_ids]
    outcomes: dict = {}
    config._coflex_guest_tail = ""
    try:
        run = run_in_guest(command, cwd=root, env={**{k: v for k, v in os.environ.items()
                                                      if k in ("PATH", "VIRTUAL_ENV", "LANG")}, **env},
                           share=share, timeout=float(os.environ.get("COFLEX_GUEST_TIMEOUT", "2400")),
                           cancel=config._coflex_guest_cancel)
        config._coflex_guest_tail = run.output[-6000:]
        durations = run.output[run.output.find("slowest"):] if "slowest" in run.output else ""
        config._coflex_guest_report = (f"vcan guest: exit status {run.returncode}, {run.wall_seconds:.0f} s "
                                       f"(boot {run.boot_seconds or float('nan'):.0f} s)\n{durations[:3000]}")
    except GuestError as error:
        config._coflex_guest_tail = str(error)[-6000:]
    if junit.exists():
        for case in ElementTree.parse(junit).getroot().iter("testcase"):
            nodeid = case.get("classname").replace(".", "/") + ".py::" + case.get("name")
            problem = next((c for c in case if c.tag in ("failure", "error", "skipped")), None)
            if problem is None:
                outcomes[nodeid] = ("passed", "")
            else:
                outcomes[nodeid] = ({"failure": "failed", "error": "error", "skipped": "skipped"}[problem.tag],
                                    (problem.get("message") or "") + "\n" + (problem.text or ""))
    config._coflex_guest_outcomes = outcomes
