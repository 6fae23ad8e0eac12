"""Tests of the vcan guest runner (tests/vcan_guest.py) that really boot the user-mode Linux guest.

One boot checks the API (exit status 0, environment, a cwd under /tmp, the share, the host's
root read-only, python-can over SocketCAN vcan0) and one checks the CLI (a non-zero exit
status, the console output, the project as cwd); the timeout check kills the guest, every
process of it included, while its command sleeps.
"""

from __future__ import annotations

import errno
import json
import os
import platform
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from tests import vcan_guest
from tests.vcan_guest import GuestImage, GuestRun, GuestTimeout, module_load_order, run_in_guest

ROOT = Path(__file__).resolve().parents[1]
PYTHON = sys.executable
# a file the guest must not be able to write in the host's root: under /usr, which no tmpfs of
# the guest covers (a checkout may lie under /tmp, which one does)
ROOT_PROBE = Path("/usr/.coflex-vcan-guest-probe")

pytestmark = pytest.mark.slow

GUEST_CHECKS = textwrap.dedent("""
    import json, os, sys
    from pathlib import Path

    import can

    result = {"cwd": os.getcwd(), "variable": os.environ.get("COFLEX_VCAN_GUEST_TEST"),
              "home": os.environ["HOME"], "share_variable": os.environ["VCAN_GUEST_SHARE"]}
    Path(os.environ["HOME"], "probe").write_text("writable")
    result["home_writable"] = True
    with can.Bus(interface="socketcan", channel="vcan0", receive_own_messages=True) as tx, \\
            can.Bus(interface="socketcan", channel="vcan0") as rx:
        tx.send(can.Message(arbitration_id=0x123, data=[1, 2, 3, 4], is_extended_id=False))
        received, own = rx.recv(timeout=5), tx.recv(timeout=5)
    frame = lambda m: None if m is None else [m.arbitration_id, list(m.data)]
    result["received"], result["own"] = frame(received), frame(own)
    result["beside"] = Path("beside.txt").read_text()
    result["read_only"] = []
    for probe in (Path("probe.txt"), Path(sys.argv[2])):  # in the exposed cwd, in the host's root
        try:
            probe.write_text("written in the guest")
        except OSError as error:
            result["read_only"].append(error.errno)
    Path(sys.argv[1]).write_text(json.dumps(result))
""")


@pytest.fixture(scope="module")
def image() -> GuestImage:
    """The cached guest image; a host without the Debian packages fails here, saying which."""
    if sys.platform != "linux" or platform.machine() != "x86_64":
        pytest.fail("the vcan guest needs an x86_64 Linux host")
    missing = vcan_guest._missing_packages()
    if missing:
        pytest.fail(f"vcan guest packages missing ({' '.join(missing)}): run .ci/install-vcan-guest")
    return vcan_guest.prepare()


@pytest.fixture(scope="module")
def api_run(image: GuestImage, tmp_path_factory: pytest.TempPathFactory) -> GuestRun:
    """One boot through run_in_guest that runs GUEST_CHECKS with python-can on vcan0, from a
    cwd under /tmp (hidden by the guest's tmpfs unless bound back in) outside the share."""
    share, cwd = tmp_path_factory.mktemp("share"), tmp_path_factory.mktemp("cwd")
    (cwd / "checks.py").write_text(GUEST_CHECKS)
    (cwd / "beside.txt").write_text("read from the cwd")
    ROOT_PROBE.unlink(missing_ok=True)
    return run_in_guest([PYTHON, "checks.py", str(share / "result.json"), str(ROOT_PROBE)], cwd=cwd,
                        env={"COFLEX_VCAN_GUEST_TEST": "it's a \"$test\" `x`"}, share=share,
                        image=image, timeout=600)


def test_exit_status_zero_and_boot_time(api_run: GuestRun) -> None:
    assert api_run.returncode == 0, api_run.console
    assert api_run.boot_seconds is not None and 0 < api_run.boot_seconds < api_run.wall_seconds


def test_share_environment_and_cwd(api_run: GuestRun) -> None:
    result = json.loads((api_run.share / "result.json").read_text())
    assert Path(result["cwd"]).name.startswith("cwd") and result["beside"] == "read from the cwd"
    assert result["variable"] == "it's a \"$test\" `x`"
    assert result["share_variable"] == str(api_run.share)
    assert result["home"] == vcan_guest.GUEST_HOME and result["home_writable"]


def test_the_hosts_files_are_read_only_in_the_guest(api_run: GuestRun) -> None:
    result = json.loads((api_run.share / "result.json").read_text())
    assert result["read_only"] == [errno.EROFS, errno.EROFS]
    assert not ROOT_PROBE.exists()


def test_socketcan_frame_between_two_buses(api_run: GuestRun) -> None:
    result = json.loads((api_run.share / "result.json").read_text())
    assert result["received"] == [0x123, [1, 2, 3, 4]]
    assert result["own"] == [0x123, [1, 2, 3, 4]]


def test_cli_passes_non_zero_status_and_output(image: GuestImage) -> None:
    code = ("import can; b = can.Bus(interface='socketcan', channel='vcan0'); print('ok'); "
            "b.shutdown(); raise SystemExit(3)")
    done = subprocess.run([PYTHON, "-m", "tests.vcan_guest", "--timeout", "600", "--", PYTHON, "-c", code],
                          check=False, cwd=ROOT, capture_output=True, text=True, timeout=700)
    assert done.returncode == 3, done.stdout + done.stderr
    assert "ok" in done.stdout.splitlines()
    assert "exit status 3" in done.stderr


def test_timeout_kills_the_guest(image: GuestImage, tmp_path: Path) -> None:
    """A command that outlasts the timeout: the guest's kernel and every process of it (host
    processes that carry the kernel's command line, with this process's umid) are gone."""
    start = time.monotonic()
    with pytest.raises(GuestTimeout, match="timed out after 5 s"):
        run_in_guest(["sleep", "600"], cwd=ROOT, share=tmp_path, image=image, timeout=5)
    assert time.monotonic() - start < 60
    umid = f"umid=vcan-guest-{os.getpid()}".encode()
    left = []
    for cmdline in Path("/proc").glob("[0-9]*/cmdline"):
        try:
            if umid in cmdline.read_bytes().split(b"\0"):
                left.append(cmdline.parent.name)
        except OSError:
            pass  # a process that ended meanwhile
    assert left == []


def test_cwd_under_the_guests_own_dev_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="mounts anew"):
        run_in_guest(["true"], cwd=Path("/dev/shm"), share=tmp_path)


def test_paths_under_tmpfs_are_exposed_parents_first(tmp_path: Path) -> None:
    (tmp_path / "venv" / "bin").mkdir(parents=True)
    (tmp_path / "share").mkdir()
    exposed = vcan_guest._exposed_paths([str(tmp_path / "venv/bin/python")], tmp_path,
                                        {"VIRTUAL_ENV": "/work/venv"}, tmp_path / "share")
    assert exposed == [str(tmp_path), str(tmp_path / "venv")]
    # nothing to bind back for a cwd outside the tmpfs places (wherever this checkout lies)
    assert vcan_guest._exposed_paths(["python"], Path("/usr"), {}, tmp_path / "share") == []


def test_module_order_follows_dependencies_not_listing_order(tmp_path: Path) -> None:
    """modules.dep lists dependencies in a build-specific order; the walk must not rely on it."""
    (tmp_path / "modules.dep").write_text(textwrap.dedent("""\
        kernel/virtio/virtio_pci.ko: kernel/virtio/virtio_ring.ko kernel/virtio/virtio.ko
        kernel/virtio/virtio.ko: kernel/virtio/virtio_ring.ko
        kernel/virtio/virtio_ring.ko:
        kernel/net/can/can-raw.ko: kernel/net/can/can.ko
        kernel/net/can/can.ko:
    """))
    (tmp_path / "modules.builtin").write_text("kernel/fs/9p/9p.ko\n")
    order = module_load_order(tmp_path, ["virtio_pci", "9p", "can-raw"])
    assert order == ["kernel/virtio/virtio_ring.ko", "kernel/virtio/virtio.ko", "kernel/virtio/virtio_pci.ko",
                     "kernel/net/can/can.ko", "kernel/net/can/can-raw.ko"]
