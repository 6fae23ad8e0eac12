"""Run a command in a small user-mode Linux guest that has SocketCAN ``vcan0``, for hosts without CAN.

The CAN integration tests need a real SocketCAN interface. Where the host kernel has no CAN
support (no ``vcan`` module, as on this project's machines and CI), this module boots Debian's
user-mode Linux kernel (package ``user-mode-linux``: Linux 6.1 as a host process, with its
``can``, ``can-raw`` and ``vcan`` modules), whose root file system is the host's own root,
read-only through ``hostfs``, with tmpfs on the writable places, so the host's own Python
environment runs unchanged. It creates ``vcan0`` and runs the command there. The command's exit
status comes back through a writable control folder; a second writable folder (``share``) is
mounted at the same absolute path inside the guest for the command's results.

Usage::

    python -m tests.vcan_guest -- /work/venv/bin/python -m pytest -q tests/test_hil_vcan.py

or from Python: ``run_in_guest([...], cwd=Path.cwd())``. ``prepare()`` fetches Debian's package
with ``apt-get download`` and unpacks it into a cache (nothing is installed);
``.ci/install-vcan-guest`` makes sure apt knows it.

Why user-mode Linux and not a full virtual machine: without KVM (nested guests hang here),
qemu's TCG emulated every instruction, and Python ran 16-20x slower than on the host. In
user-mode Linux the guest's processes are host processes whose system calls the guest kernel
takes over (ptrace): their own code runs at the host's speed, and only a system call costs more
(about 18 us instead of under 1 us; a clock read is one, as the guest has no vDSO). Boot takes
1-2 s. The guest is one CPU; what it measures of timing says nothing of the host's.
"""

from __future__ import annotations

import argparse
import codecs
import fcntl
import hashlib
import os
import re
import shlex
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TextIO

__all__ = [
    "GuestError",
    "GuestImage",
    "GuestRun",
    "GuestTimeout",
    "ensure_native_vcan",
    "native_vcan_available",
    "prepare",
    "relevant_environment",
    "run_in_guest",
]

DEFAULT_CACHE_DIR = Path.home() / ".cache" / "coflex" / "vcan-guest"
#: Debian's package of the guest kernel (fetched and unpacked, not installed).
KERNEL_PACKAGE = "user-mode-linux"
#: Host programs the guest's init runs (the guest's root is the host's): Debian's packages.
REQUIRED_PACKAGES = {"kmod": "insmod", "iproute2": "ip", "mount": "mount"}
#: Kernel modules the guest needs (their dependencies are added from modules.dep).
GUEST_MODULES = ("can_raw", "vcan")
#: Where the guest mounts fresh tmpfs over the host's contents; host paths under them that the
#: command needs (its cwd, its virtualenv) are mounted back in read-only.
TMPFS_PATHS = ("/tmp", "/run", "/var/tmp")
#: Where the guest mounts its own kernel file systems: nothing of the host's is visible there.
KERNEL_PATHS = ("/dev", "/proc", "/sys")
GUEST_HOME = "/tmp/home"
GUEST_MEMORY = "3G"
DEFAULT_PATH = "/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin"
#: Host variables the CLI passes on: exact names and name prefixes.
PASSED_VARIABLES = ("PATH", "VIRTUAL_ENV", "LANG", "LANGUAGE", "TZ", "TERM", "CI")
PASSED_PREFIXES = ("PYTHON", "NUMBA", "COFLEX", "LC_")

READY_MARKER = "vcan-guest: ready"
_BUILD_FORMAT = "2"  # bump when the image layout changes in a way the init hash misses

# The guest's init, run by the host's /bin/sh (the guest's root is the host's, read-only).
# Everything it needs comes through the control folder, whose host path the kernel's command
# line gives (vcan_guest_ctl=..., in init's environment): modules (the module files to load, in
# order), share-path (the writable folder, mounted at its own path), expose (host paths under
# the tmpfs mounts to mount back in read-only) and command.sh (the command, its environment
# and cwd); it leaves the command's exit status in status.
INIT_SCRIPT = r"""#!/bin/sh
# init of the vcan guest (tests/vcan_guest.py): load the CAN modules, put tmpfs on the writable
# places of the host's read-only root, mount the control folder and the share from the host,
# create vcan0, run command.sh, leave its exit status in the control folder and power off.
export PATH=/usr/sbin:/usr/bin:/sbin:/bin
C=/run/vcan-guest-ctl

say() { echo "vcan-guest: $*"; }
halt_guest() {
    sync
    echo o > /proc/sysrq-trigger
    halt -f
    while :; do sleep 60; done
}
fail() {
    say "setup failed: $*"
    [ -f "$C/command.sh" ] && echo "$*" > "$C/setup-error"
    halt_guest
}

mount -t proc proc /proc || fail "mounting /proc"
mount -t sysfs sysfs /sys || fail "mounting /sys"
mountpoint -q /dev || mount -t devtmpfs devtmpfs /dev || fail "mounting /dev"
mkdir -p /dev/shm /dev/pts
mount -t tmpfs -o mode=1777 tmpfs /dev/shm || fail "mounting /dev/shm"
mount -t devpts devpts /dev/pts || fail "mounting /dev/pts"
[ -n "$vcan_guest_ctl" ] || fail "no vcan_guest_ctl on the kernel's command line"
while read -r module; do
    insmod "$module" || fail "insmod $module"
done < "$vcan_guest_ctl/modules"
mount -t tmpfs -o mode=0755 tmpfs /run || fail "mounting /run"
mkdir -p "$C" && mount -t hostfs -o "$vcan_guest_ctl" none "$C" || fail "mounting the control folder"
for d in /tmp /var/tmp; do
    mount -t tmpfs -o mode=1777 tmpfs "$d" || fail "mounting $d"
done
mkdir -p /tmp/home
while read -r path; do
    mkdir -p "$path" && mount -t hostfs -o "ro,$path" none "$path" || fail "exposing $path"
done < "$C/expose"
read -r share < "$C/share-path"
mkdir -p "$share" 2>/dev/null
mount -t hostfs -o "$share" none "$share" || fail "mounting the share at $share"

ip link set lo up
ip link add dev vcan0 type vcan || fail "creating vcan0"
ip link set up dev vcan0 || fail "bringing up vcan0"

say ready
env -i /bin/sh "$C/command.sh" < /dev/null
echo "$?" > "$C/status"
halt_guest
"""


class GuestError(RuntimeError):
    """The guest could not be prepared, booted or set up, or ended without an exit status."""


class GuestTimeout(GuestError):
    """The guest did not finish in time; its kernel and processes were killed."""


@dataclass(frozen=True)
class GuestImage:
    """A bootable guest: Debian's user-mode Linux kernel, its init and the modules it loads."""

    kernel: Path
    init: Path
    modules: tuple[Path, ...]  # in load order, dependencies first
    kernel_version: str  # the package's version, e.g. 6.1um4+b13


@dataclass(frozen=True)
class GuestRun:
    """The outcome of one ``run_in_guest``: the command's exit status and the guest console."""

    returncode: int
    console: str
    wall_seconds: float
    boot_seconds: float | None  # kernel start until the guest was ready to run the command
    share: Path

    @property
    def output(self) -> str:
        """The console from the command's start on (boot and power-off messages left out)."""
        _, found, after = self.console.partition(READY_MARKER + "\n")
        text = after if found else self.console
        return re.sub(r"(sysrq: Power Off\n)?reboot: Power down\n?$", "", text)


# --- native vcan -------------------------------------------------------------------------


def native_vcan_available(channel: str = "vcan0") -> bool:
    """Whether this host can use a vcan interface itself, so no guest is needed.

    True when ``channel`` exists and a CAN_RAW socket binds to it, or when a vcan interface can
    be created (and is deleted again) with ``ip``. The hil tests then only need
    ``ensure_native_vcan`` to create ``channel``.
    """
    if not hasattr(socket, "AF_CAN"):
        return False
    try:
        with socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW) as sock:
            if Path("/sys/class/net", channel).exists():
                try:
                    sock.bind((channel,))
                    return True
                except OSError:
                    pass
    except OSError:
        return False  # no CAN in this kernel (EAFNOSUPPORT)
    ip = shutil.which("ip") or "/usr/sbin/ip"
    name = f"vcanprobe{os.getpid() % 100000}"
    try:
        added = subprocess.run([ip, "link", "add", "dev", name, "type", "vcan"],
                               check=False, capture_output=True, timeout=10).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        return False
    if added:
        subprocess.run([ip, "link", "delete", "dev", name], check=False, capture_output=True, timeout=10)
    return added


def ensure_native_vcan(channel: str = "vcan0") -> None:
    """Create ``channel`` as a vcan interface on this host (if missing) and bring it up."""
    ip = shutil.which("ip") or "/usr/sbin/ip"
    if not Path("/sys/class/net", channel).exists():
        subprocess.run([ip, "link", "add", "dev", channel, "type", "vcan"], check=True)
    subprocess.run([ip, "link", "set", "up", "dev", channel], check=True)


# --- preparing the image -----------------------------------------------------------------


def _missing_packages() -> list[str]:
    """The Debian packages of REQUIRED_PACKAGES whose programs are not on this host."""
    return [package for package, program in REQUIRED_PACKAGES.items()
            if not (shutil.which(program) or Path("/usr/sbin", program).exists() or Path("/sbin", program).exists())]


def _check_packages() -> None:
    missing = _missing_packages()
    if missing:
        raise GuestError(f"missing Debian packages for the vcan guest: {' '.join(missing)} "
                         f"(run .ci/install-vcan-guest, or apt-get install {' '.join(missing)})")


def _newest_kernel_version() -> str | None:
    """The version of Debian's ``user-mode-linux`` that apt would fetch, e.g. 6.1um4+b13."""
    try:
        out = subprocess.run(["apt-cache", "policy", KERNEL_PACKAGE],
                             check=False, capture_output=True, text=True, timeout=60).stdout
    except (OSError, subprocess.TimeoutExpired):
        return None
    found = re.findall(r"^\s*Candidate:\s*(\S+)\s*$", out, re.MULTILINE)
    return found[0] if found and found[0] != "(none)" else None


def _cached_kernel_versions(cache: Path) -> list[str]:
    """Kernel versions with an image already built in ``cache``, newest build first."""
    images = sorted((p for p in (cache / "images").glob("*/kernel-version")),
                    key=lambda p: p.stat().st_mtime, reverse=True)
    return [p.read_text().strip() for p in images]


def _image_key(version: str) -> str:
    digest = hashlib.sha256("\0".join((_BUILD_FORMAT, INIT_SCRIPT, *GUEST_MODULES)).encode())
    return f"{version.replace('+', '_')}-{digest.hexdigest()[:12]}"


def _load_image(image_dir: Path) -> GuestImage | None:
    """The image built in ``image_dir``, or None if it is not (completely) there."""
    try:
        version = (image_dir / "kernel-version").read_text().strip()
        modules = tuple(Path(line) for line in (image_dir / "modules").read_text().splitlines() if line)
    except OSError:
        return None
    image = GuestImage(image_dir / "root" / "usr" / "bin" / "linux.uml", image_dir / "init", modules, version)
    if all(path.exists() for path in (image.kernel, image.init, *image.modules)):
        return image
    return None


def prepare(cache_dir: Path | None = None, *, kernel_version: str | None = None) -> GuestImage:
    """Return the guest image, building it into ``cache_dir`` first if needed.

    Fetches Debian's ``user-mode-linux`` package (the version apt would install, or
    ``kernel_version``) with ``apt-get download`` and unpacks it (never installs it), orders
    the CAN modules from its modules.dep and writes ``INIT_SCRIPT`` beside it. Images are kept
    under ``<cache>/images/<version>-<hash>`` keyed by the init script and module list, so a
    change to either rebuilds, and reused otherwise (offline too, when apt knows no package).
    """
    cache = Path(cache_dir) if cache_dir is not None else DEFAULT_CACHE_DIR
    if "," in str(cache.absolute()):
        raise GuestError(f"cache {cache}: the guest cannot mount a path with a comma")
    version = kernel_version or _newest_kernel_version()
    if version is None:
        cached = [v for v in _cached_kernel_versions(cache)
                  if _load_image(cache / "images" / _image_key(v)) is not None]
        if not cached:
            raise GuestError(f"apt-cache knows no {KERNEL_PACKAGE} (run apt-get update, or "
                             ".ci/install-vcan-guest) and no guest image is cached in " + str(cache))
        version = cached[0]
    image_dir = (cache / "images" / _image_key(version)).absolute()
    image = _load_image(image_dir)
    if image is not None:
        return image

    _check_packages()
    image_dir.parent.mkdir(parents=True, exist_ok=True)
    with open(image_dir.parent / ".lock", "w") as lock:  # one build at a time (xdist's processes)
        fcntl.flock(lock, fcntl.LOCK_EX)
        image = _load_image(image_dir)  # built by the process that held the lock before
        if image is None:
            _build(cache, version, image_dir)
            _prune(cache, version)
            image = _load_image(image_dir)
    if image is None:
        raise GuestError(f"the guest image in {image_dir} is incomplete")
    return image


def _build(cache: Path, version: str, image_dir: Path) -> None:
    """Fetch, unpack and order the package of ``version`` into ``image_dir``."""
    debs = cache / "debs"
    debs.mkdir(parents=True, exist_ok=True)
    deb = _download_package(version, debs)
    with tempfile.TemporaryDirectory(prefix="build-", dir=image_dir.parent) as tmp:
        staging = Path(tmp) / "image"
        staging.mkdir()
        _run(["dpkg-deb", "-x", str(deb), str(staging / "root")], f"unpacking {deb.name}")
        moddirs = sorted((staging / "root" / "usr" / "lib" / "uml" / "modules").glob("*/modules.dep"))
        if not moddirs:
            raise GuestError(f"{deb.name} has no usr/lib/uml/modules/<version>/modules.dep")
        moddir = moddirs[-1].parent
        order = module_load_order(moddir, GUEST_MODULES)
        final_moddir = image_dir / moddir.relative_to(staging)
        (staging / "modules").write_text("".join(f"{final_moddir / m}\n" for m in order))
        (staging / "init").write_text(INIT_SCRIPT)
        (staging / "init").chmod(0o755)
        (staging / "kernel-version").write_text(version + "\n")
        if image_dir.exists():  # an incomplete image (a build that was killed)
            shutil.rmtree(image_dir)
        staging.rename(image_dir)


def _prune(cache: Path, version: str) -> None:
    """Remove the images and packages of other versions (left by a package update)."""
    for old in (cache / "images").glob("*"):
        if old.is_dir() and not old.name.startswith(version.replace("+", "_") + "-"):
            shutil.rmtree(old, ignore_errors=True)
    for old in (cache / "debs").glob("*.deb"):
        if not old.name.startswith(f"{KERNEL_PACKAGE}_{version}_"):
            old.unlink(missing_ok=True)


def _run(cmd: Sequence[str], what: str, cwd: str | None = None) -> None:
    """Run a build step; a failure raises GuestError with the step's stderr."""
    result = subprocess.run(cmd, check=False, capture_output=True, text=True, cwd=cwd)
    if result.returncode != 0:
        raise GuestError(f"{what} failed ({shlex.join(cmd)}):\n{result.stderr.strip()}")


def _download_package(version: str, debs: Path) -> Path:
    """Debian's package of the guest kernel at ``version`` in ``debs``, downloaded if not there yet."""
    found = sorted(debs.glob(f"{KERNEL_PACKAGE}_{version}_*.deb"))
    if found:
        return found[-1]
    with tempfile.TemporaryDirectory(prefix="download-", dir=debs) as tmp:
        _run(["apt-get", "download", "-q", f"{KERNEL_PACKAGE}={version}"], f"downloading {KERNEL_PACKAGE}", cwd=tmp)
        got = list(Path(tmp).glob(f"{KERNEL_PACKAGE}_*.deb"))
        if not got:
            raise GuestError(f"apt-get download {KERNEL_PACKAGE} left no package file")
        target = debs / got[0].name
        os.replace(got[0], target)
    return target


def module_load_order(moddir: Path, wanted: Iterable[str]) -> list[str]:
    """Module files (relative to ``moddir``) to load, dependencies first, for ``wanted``.

    Resolved from depmod's modules.dep (and pre: softdeps) by a depth-first walk, so it does
    not rely on the order depmod lists dependencies in, which differs between kernel builds.
    Modules built into the kernel (modules.builtin) are left out.
    """
    def name(path: str) -> str:
        base = path.rsplit("/", 1)[-1]
        return re.sub(r"\.ko(\.(xz|gz|zst))?$", "", base).replace("-", "_")

    deps: dict[str, list[str]] = {}
    for line in (moddir / "modules.dep").read_text().splitlines():
        if ":" in line:
            module, _, rest = line.partition(":")
            deps[module.strip()] = rest.split()
    by_name = {name(path): path for path in deps}
    builtin = {name(line.strip()) for line in (moddir / "modules.builtin").read_text().splitlines()
               if line.strip()}
    softdeps: dict[str, list[str]] = {}
    softdep_file = moddir / "modules.softdep"
    if softdep_file.exists():
        for line in softdep_file.read_text().splitlines():
            words = line.split()
            if len(words) >= 3 and words[0] == "softdep":
                pre = words[3:words.index("post:")] if "post:" in words else words[3:]
                if words[2] == "pre:":
                    softdeps[name(words[1])] = [name(w) for w in pre]

    order: list[str] = []
    done: set[str] = set()
    active: set[str] = set()

    def visit(path: str) -> None:
        if path in done:
            return
        if path in active:
            raise GuestError(f"module dependency cycle at {path}")
        active.add(path)
        for soft in softdeps.get(name(path), []):
            if soft in by_name:
                visit(by_name[soft])
        for dep in deps[path]:
            visit(dep)
        active.discard(path)
        done.add(path)
        order.append(path)

    for module in wanted:
        key = module.replace("-", "_")
        if key in builtin:
            continue
        if key not in by_name:
            raise GuestError(f"kernel module {module} is neither built in nor in {moddir}/modules.dep")
        visit(by_name[key])
    return order


# --- running -----------------------------------------------------------------------------


def relevant_environment(environ: Mapping[str, str] | None = None) -> dict[str, str]:
    """The variables of ``environ`` (default: os.environ) worth passing into the guest."""
    environ = os.environ if environ is None else environ
    return {k: v for k, v in environ.items()
            if (k in PASSED_VARIABLES or k.startswith(PASSED_PREFIXES)) and _VARIABLE_NAME.fullmatch(k)}


_VARIABLE_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


def _command_script(command: Sequence[str], cwd: Path, env: Mapping[str, str]) -> str:
    """The shell script the guest runs: the exact environment, cwd, command."""
    lines = ["# written by tests/vcan_guest.py: run inside the guest with an empty env"]
    for key, value in env.items():
        if not _VARIABLE_NAME.fullmatch(key):
            raise ValueError(f"environment variable name {key!r} cannot be passed into the guest")
        lines.append(f"export {key}={shlex.quote(value)}")
    lines.append(f"cd {shlex.quote(str(cwd))} || exit 125")
    lines.append("exec " + shlex.join(command))
    return "\n".join(lines) + "\n"


def _is_within(path: Path, parent: Path | str) -> bool:
    return path == Path(parent) or Path(parent) in path.parents


def _exposed_paths(command: Sequence[str], cwd: Path, env: Mapping[str, str], share: Path) -> list[str]:
    """Host paths under TMPFS_PATHS the command needs: its cwd, VIRTUAL_ENV and the folder
    above its program's (a virtualenv's root for ``.../bin/python``), parents first."""
    wanted = [cwd]
    if env.get("VIRTUAL_ENV"):
        wanted.append(Path(env["VIRTUAL_ENV"]))
    if Path(command[0]).is_absolute():
        wanted.append(Path(command[0]).parent.parent)
    paths = {str(path) for path in wanted
             if any(_is_within(path, tmpfs) and path != Path(tmpfs) for tmpfs in TMPFS_PATHS)
             and not _is_within(path, share) and path.is_dir()}
    for path in paths | {str(share)}:
        if "\n" in path or "," in path:
            raise ValueError(f"path {path!r}: the guest cannot mount a path with a newline or a comma")
    return sorted(paths, key=len)


def run_in_guest(command: Sequence[str], *, cwd: Path, env: Mapping[str, str] | None = None,
                 timeout: float = 900, share: Path | None = None, image: GuestImage | None = None,
                 echo_console: bool | TextIO = False, cancel: threading.Event | None = None) -> GuestRun:
    """Boot the guest, run ``command`` in ``cwd`` with vcan0 up, and return its exit status.

    The command sees the host's root read-only, tmpfs at /tmp, /run, /var/tmp, /dev/shm (and
    HOME=/tmp/home unless ``env`` sets HOME) with its cwd and virtualenv mounted back in where
    they lie under these, and ``share`` (default: a fresh temp dir, kept and returned as
    ``GuestRun.share``; also in $VCAN_GUEST_SHARE) writable at its own path.
    It gets exactly ``env`` plus PATH, HOME and VCAN_GUEST_SHARE when ``env`` lacks them.
    ``echo_console`` streams the console to stderr (True) or to the given stream; setting
    ``cancel`` (from another thread) powers the guest off and raises GuestError.
    Raises GuestTimeout (with the console's tail) after ``timeout`` seconds, GuestError when
    the guest fails before or while setting up.
    """
    if not command:
        raise ValueError("empty command")
    cwd = Path(cwd).absolute()
    if any(_is_within(cwd, hidden) for hidden in KERNEL_PATHS):
        raise ValueError(f"cwd {cwd} is under {', '.join(KERNEL_PATHS)}, which the guest mounts anew")
    share = Path(tempfile.mkdtemp(prefix="vcan-guest-share-")) if share is None else Path(share).absolute()
    if not share.is_dir():
        raise ValueError(f"share {share} is not a directory")
    if share == Path("/") or any(_is_within(share, hidden) for hidden in KERNEL_PATHS):
        raise ValueError(f"share {share} cannot be mounted at /, nor under {', '.join(KERNEL_PATHS)}")
    full_env = {"PATH": DEFAULT_PATH, "HOME": GUEST_HOME, "VCAN_GUEST_SHARE": str(share), **(env or {})}
    script = _command_script(command, cwd, full_env)
    expose = _exposed_paths(command, cwd, full_env, share)
    image = image or prepare()

    echo: TextIO | None = sys.stderr if echo_console is True else (echo_console or None)
    with tempfile.TemporaryDirectory(prefix="vcan-guest-ctl-") as ctl_dir:
        ctl = Path(ctl_dir).absolute()
        if "," in str(ctl) or any(c.isspace() for c in str(ctl)):
            raise GuestError(f"control folder {ctl}: the guest cannot mount a path with a comma or a space")
        (ctl / "modules").write_text("".join(f"{path}\n" for path in image.modules))
        (ctl / "share-path").write_text(f"{share}\n")
        (ctl / "expose").write_text("".join(f"{path}\n" for path in expose))
        (ctl / "command.sh").write_text(script)
        argv = [
            str(image.kernel), f"mem={GUEST_MEMORY}", "rootfstype=hostfs", "rootflags=/", "ro",
            f"init={image.init}", f"vcan_guest_ctl={ctl}", "quiet", "con=null", "ssl=null",
            "con0=null,fd:1", f"uml_dir={ctl}", f"umid=vcan-guest-{os.getpid()}",
        ]
        console = _Console(echo)
        start = time.monotonic()
        # a session of its own: the guest's processes are host processes, killed together
        proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, start_new_session=True)
        reader = threading.Thread(target=console.pump, args=(proc, start), daemon=True)
        reader.start()
        try:
            deadline = start + timeout
            while proc.poll() is None:
                if cancel is not None and cancel.is_set():
                    raise GuestError(f"vcan guest cancelled while running {shlex.join(command)}")
                try:
                    proc.wait(timeout=max(0.0, min(0.5, deadline - time.monotonic())))
                except subprocess.TimeoutExpired:
                    if time.monotonic() >= deadline:
                        _kill(proc)
                        reader.join(timeout=5)
                        raise GuestTimeout(f"vcan guest timed out after {timeout:g} s running "
                                           f"{shlex.join(command)}; console tail:\n{console.tail()}") from None
        finally:
            _kill(proc)
        reader.join(timeout=10)
        wall = time.monotonic() - start
        status_file, error_file = ctl / "status", ctl / "setup-error"
        if error_file.exists():
            raise GuestError(f"vcan guest setup failed: {error_file.read_text().strip()}; "
                             f"console tail:\n{console.tail()}")
        if not status_file.exists():
            raise GuestError(f"vcan guest ended (kernel exit status {proc.returncode}) without the "
                             f"command's exit status; console tail:\n{console.tail()}")
        returncode = int(status_file.read_text().strip())
    return GuestRun(returncode, console.text(), wall, console.ready_at, share)


def _kill(proc: subprocess.Popen[bytes]) -> None:
    """The guest's kernel and every process of its session (its guest processes), killed while
    the kernel is not yet reaped (so that its process group's id cannot be anyone else's); a
    kernel that ended by itself has ended its processes."""
    if proc.returncode is None:
        try:
            os.killpg(proc.pid, 9)
        except ProcessLookupError:
            pass
    proc.wait()


class _Console:
    """Collects the guest's console output (optionally echoing it) and notes when the guest
    reports that it is ready."""

    def __init__(self, echo: TextIO | None) -> None:
        self._chunks: list[str] = []
        self._echo = echo
        self._line = ""
        self.ready_at: float | None = None

    def pump(self, proc: subprocess.Popen[bytes], start: float) -> None:
        decoder = codecs.getincrementaldecoder("utf-8")(errors="replace")
        assert proc.stdout is not None
        while chunk := os.read(proc.stdout.fileno(), 65536):
            text = decoder.decode(chunk).replace("\r", "")
            self._chunks.append(text)
            if self.ready_at is None:
                self._line = (self._line + text)[-4096:]
                if READY_MARKER in self._line:
                    self.ready_at = time.monotonic() - start
            if self._echo is not None:
                self._echo.write(text)
                self._echo.flush()

    def text(self) -> str:
        return "".join(self._chunks)

    def tail(self, lines: int = 40) -> str:
        return "\n".join(self.text().splitlines()[-lines:])


# --- command line ------------------------------------------------------------------------


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m tests.vcan_guest [--prepare-only] [--timeout S] [--share DIR] -- CMD ...``"""
    parser = argparse.ArgumentParser(
        prog="python -m tests.vcan_guest",
        description="Run CMD in a user-mode Linux guest with SocketCAN vcan0 up, from the current directory "
                    "with the current PATH, VIRTUAL_ENV, PYTHON*, NUMBA*, COFLEX* variables; "
                    "exit with its status.")
    parser.add_argument("--prepare-only", action="store_true",
                        help="only fetch and unpack the kernel (cached)")
    parser.add_argument("--timeout", type=float, default=900, help="seconds before the guest is killed")
    parser.add_argument("--share", type=Path,
                        help="host folder the command may write to (same path in the guest)")
    parser.add_argument("--cache-dir", type=Path, help=f"image cache (default {DEFAULT_CACHE_DIR})")
    parser.add_argument("--quiet", action="store_true", help="do not stream the guest console")
    parser.add_argument("command", nargs=argparse.REMAINDER, help="-- CMD ARGS...")
    args = parser.parse_args(argv)
    command = args.command[1:] if args.command[:1] == ["--"] else args.command
    try:
        image = prepare(args.cache_dir)
        if args.prepare_only:
            print(f"vcan guest image: {KERNEL_PACKAGE} {image.kernel_version}\n  {image.kernel}\n  {image.init}")
            return 0
        if not command:
            parser.error("no command given (after --)")
        own_share = args.share is None
        share = Path(tempfile.mkdtemp(prefix="vcan-guest-share-")) if own_share else args.share
        try:
            run = run_in_guest(command, cwd=Path.cwd(), env=relevant_environment(), timeout=args.timeout,
                               share=share, image=image, echo_console=False if args.quiet else sys.stdout)
        finally:
            if own_share:
                shutil.rmtree(share, ignore_errors=True)
    except GuestError as error:
        print(f"vcan_guest: {error}", file=sys.stderr)
        return 125
    boot = f"{run.boot_seconds:.1f} s boot, " if run.boot_seconds is not None else ""
    print(f"vcan_guest: exit status {run.returncode} ({boot}{run.wall_seconds:.1f} s in all)",
          file=sys.stderr)
    return run.returncode


if __name__ == "__main__":
    sys.exit(main())
