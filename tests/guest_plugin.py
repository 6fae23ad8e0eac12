"""The pytest plugin that runs SocketCAN tests in a user-mode Linux guest on hosts without CAN.

Tests marked ``vcan`` need a vcan interface. Where the host has one (or can create one) they
run here as they are. Otherwise each is replaced by an item of the same id that reports the
result of that very test run inside a guest with Debian's user-mode Linux kernel
(tests/vcan_guest.py): one guest boot per session runs all the selected ones, beside the host's
own tests. With pytest-xdist the controller runs the guest and the workers hold its items (they
meet in a folder of the run's own). The guest runs the kernels compiled on the host
(tests/vcan_warmup.py). Registered by tests/conftest.py.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import tempfile
from pathlib import Path

import pytest

GUEST_ENV = "COFLEX_IN_GUEST"
# the run's folder shared by the process that runs the guest (the session's, or xdist's
# controller) and the processes that hold its items (the same one, or xdist's workers):
# ids.json (the tests to run, written at collection), boot (a test that is not a wall-clock
# one has begun: the guest may boot) and outcomes.json (the guest's results, or why none)
_DIR_KEY = "coflex_guest_dir"
_WAIT_SECONDS = 3600.0


def _guest_dir(config) -> Path | None:
    workerinput = getattr(config, "workerinput", None)
    if workerinput is not None:
        return Path(workerinput[_DIR_KEY]) if _DIR_KEY in workerinput else None
    return getattr(config, "_coflex_guest_dir", None)


def _write_json(path: Path, data) -> None:
    """Whole or not at all: the readers poll for the file."""
    partial = path.with_suffix(".partial")
    partial.write_text(json.dumps(data))
    os.replace(partial, path)


def pytest_configure(config):
    if not hasattr(config, "workerinput") and not os.environ.get(GUEST_ENV):
        config._coflex_guest_dir = Path(tempfile.mkdtemp(prefix="coflex-guest-run-"))


@pytest.hookimpl(optionalhook=True)
def pytest_configure_node(node):
    """xdist's controller tells each worker where the run's guest folder is."""
    node.workerinput[_DIR_KEY] = str(node.config._coflex_guest_dir)


@pytest.hookimpl(tryfirst=True)
def pytest_unconfigure(config):
    """A vcan guest still running (the session ended early: -x, ^C) is powered off."""
    thread = getattr(config, "_coflex_guest_thread", None)
    if thread is not None and thread.is_alive():
        config._coflex_guest_cancel.set()
        thread.join(timeout=30)
    folder = getattr(config, "_coflex_guest_dir", None)
    if folder is not None:
        shutil.rmtree(folder, ignore_errors=True)


def pytest_collection_modifyitems(session, config, items):
    wanted = [item for item in items if item.get_closest_marker("vcan")]
    folder = _guest_dir(config)
    if not wanted or folder is None or os.environ.get("COFLEX_TEST_CAN_INTERFACE") == "virtual":
        if folder is not None and not (folder / "ids.json").exists():
            _write_json(folder / "ids.json", [])
        return
    from tests.vcan_guest import ensure_native_vcan, native_vcan_available

    if native_vcan_available():
        ensure_native_vcan("vcan0")
        _write_json(folder / "ids.json", [])
        return
    if not (folder / "ids.json").exists():  # every xdist worker collects the same items
        _write_json(folder / "ids.json", [item.nodeid for item in wanted])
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
    """The session's process (xdist's controller, if any) runs the guest: it prepares it (build,
    compile, reference paths: on the host, at low priority) once the items are known, and
    boots it once the first test that is not a wall-clock one begins."""
    config = session.config
    if getattr(config, "_coflex_guest_dir", None) is not None and not config.option.collectonly:
        import threading

        config._coflex_guest_cancel = threading.Event()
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
    folder = _guest_dir(item.config)
    if folder is not None and not item.get_closest_marker("realtime") and not (folder / "boot").exists():
        (folder / "boot").touch()


class GuestFailure(Exception):
    """A test that failed (or never ran) inside the guest; its text is the guest's report."""


class GuestItem(pytest.Item):
    """Stands for one vcan test: passes or fails as that test did inside the guest."""

    def __init__(self, *, original, **kwargs):
        super().__init__(**kwargs)
        self.original_id = original.nodeid
        self.own_markers = list(original.own_markers)

    def runtest(self):
        outcomes, tail = _guest_outcomes(self.config)
        status, text = outcomes.get(self.original_id, ("missing", None))
        if status == "passed":
            return
        if text is None:
            text = f"{self.original_id} did not run in the guest; console tail:\n{tail}"
        raise GuestFailure(f"[in the vcan guest] {status}:\n{text}")

    def repr_failure(self, excinfo, style=None):
        if isinstance(excinfo.value, GuestFailure):
            return str(excinfo.value)
        return super().repr_failure(excinfo, style)

    def reportinfo(self):
        return self.path, None, f"{self.name} (in the vcan guest)"


def _guest_outcomes(config) -> tuple[dict, str]:
    """The outcome of every vcan test run in the guest, by test id, and the console's tail
    (waits for the guest, whichever process runs it)."""
    from tests.helpers import wait_until

    path = _guest_dir(config) / "outcomes.json"
    if not wait_until(path.exists, _WAIT_SECONDS, poll=0.5):
        return {}, f"no outcome from the guest's runner after {_WAIT_SECONDS:g} s"
    data = json.loads(path.read_text())
    return {k: tuple(v) for k, v in data["outcomes"].items()}, data["tail"]


def _wait_for(path: Path, cancel) -> bool:
    while not path.exists():
        if cancel.wait(0.5):
            return False
    return True


def _run_guest(config) -> None:
    """Run every selected vcan test in one guest boot; the outcomes and the console's tail go
    to outcomes.json whatever happens."""
    folder = config._coflex_guest_dir
    outcomes: dict = {}
    config._coflex_guest_tail = ""
    try:
        if not _wait_for(folder / "ids.json", config._coflex_guest_cancel):
            return
        ids = json.loads((folder / "ids.json").read_text())
        if ids:
            outcomes = _run_guest_tests(config, ids)
    except Exception as error:  # noqa: BLE001 - reported by every guest item
        import traceback

        config._coflex_guest_tail = "".join(traceback.format_exception(error))[-6000:]
    finally:
        _write_json(folder / "outcomes.json", {"outcomes": outcomes, "tail": config._coflex_guest_tail})


def _kernel_files(share: Path) -> set[tuple[str, bytes]]:
    """numba's cache indexes the guest gets: the share's and those the FMUs carry (unpacked
    in the guest); one the guest's run leaves that is none of them is a kernel it compiled."""
    import zipfile

    found = {(p.name, p.read_bytes()) for p in share.rglob("*.nbi")}
    for fmu in (share / "fmus").glob("*.fmu"):
        with zipfile.ZipFile(fmu) as archive:
            found |= {(Path(n).name, archive.read(n)) for n in archive.namelist() if n.endswith(".nbi")}
    return found


def _run_guest_tests(config, ids: list[str]) -> dict:
    import subprocess
    from xml.etree import ElementTree

    from tests.vcan_guest import GuestError, run_in_guest

    root = Path(__file__).resolve().parent.parent
    share = Path(tempfile.mkdtemp(prefix="coflex-vcan-"))
    references = {"COFLEX_REFERENCE_DIR": str(share / "references")}
    # on the host, beside the host's tests: the FMUs, the kernels (by then compiled:
    # tests/warm.py; the guest runs on the host's CPU, so they are its own) and the reference paths
    warmup = subprocess.run([sys.executable, "-m", "tests.vcan_warmup", str(share)], cwd=root,
                            env={**os.environ, **references}, capture_output=True, text=True, check=False)
    if warmup.returncode != 0:
        raise RuntimeError(f"tests.vcan_warmup failed (exit status {warmup.returncode}):\n{warmup.stderr[-4000:]}")
    env = {
        GUEST_ENV: "1",
        "COFLEX_FMU_DIR": str(share / "fmus"),
        "XDG_CACHE_HOME": str(share / "cache"),
        "PYTHONDONTWRITEBYTECODE": "1",
        **references,
    }
    if not _wait_for(config._coflex_guest_dir / "boot", config._coflex_guest_cancel):
        return {}
    junit = share / "junit.xml"
    command = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-o", "addopts=-ra",
               "--durations=8", f"--junitxml={junit}", *ids]
    outcomes: dict = {}
    config._coflex_guest_tail = ""
    kernels = _kernel_files(share)
    try:
        run = run_in_guest(command, cwd=root, env={**{k: v for k, v in os.environ.items()
                                                      if k in ("PATH", "VIRTUAL_ENV", "LANG")}, **env},
                           share=share, timeout=float(os.environ.get("COFLEX_GUEST_TIMEOUT", "2400")),
                           cancel=config._coflex_guest_cancel)
        config._coflex_guest_tail = run.output[-6000:]
        durations = run.output[run.output.find("slowest"):] if "slowest" in run.output else ""
        compiled = sorted(p.name for p in share.rglob("*.nbi") if (p.name, p.read_bytes()) not in kernels)
        config._coflex_guest_report = (f"vcan guest: exit status {run.returncode}, {run.wall_seconds:.0f} s "
                                       f"(boot {run.boot_seconds or float('nan'):.0f} s), kernels compiled in "
                                       f"the guest: {len(compiled)} {compiled[:8]}\n{durations[:3000]}")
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
    return outcomes
