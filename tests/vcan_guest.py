"""Run a command in a small qemu guest that has SocketCAN ``vcan0``, for hosts without CAN.

The CAN integration tests need a real SocketCAN interface. Where the host kernel has no CAN
support (no ``vcan`` module, as on this project's machines and CI), this module boots Debian's
own kernel under qemu (TCG, no KVM: nested guests hang), with a busybox initramfs that loads
the virtio/9p/CAN modules, mounts the host's root filesystem read-only over 9p, puts tmpfs on
the writable places, creates ``vcan0`` and runs the command in a chroot of the host's root, so
the host's own Python environment runs unchanged. The command's exit status comes back through
a writable 9p control share; a second writable share (``share``) is mounted at the same absolute
path inside the guest for the command's results.

Usage::

    python -m tests.vcan_guest -- /work/venv/bin/python -m pytest -q tests/test_hil_vcan.py

or from Python: ``run_in_guest([...], cwd=Path.cwd())``. ``.ci/install-vcan-guest`` installs
the Debian packages needed; ``prepare()`` fetches and caches the kernel and initramfs.

Expect the guest to boot in 6-10 s, Python code to run ~18x slower than on the host and imports
~30x (TCG emulation; ``-cpu max`` because numpy needs instructions the default model lacks).
numba compiles there ~20x slower too: compile on the host and let the guest claim the host's
CPU key (``NUMBA_CPU_NAME``, ``NUMBA_CPU_FEATURES``; ``-cpu max`` emulates the instructions),
as tests/vcan_warmup.py does.
"""

from __future__ import annotations

import argparse
import codecs
import gzip
import hashlib
import lzma
import os
import re
import shlex
import shutil
import socket
import stat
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
#: Debian packages this module uses, by the program it needs from each.
REQUIRED_PACKAGES = {"qemu-system-x86": "qemu-system-x86_64", "busybox-static": "busybox", "kmod": "depmod"}
#: Kernel modules the guest needs (their dependencies are added from modules.dep).
GUEST_MODULES = ("virtio_pci", "9pnet_virtio", "9p", "can_raw", "vcan")
#: Where the guest mounts fresh tmpfs over the host's contents; host paths under them that the
#: command needs (its cwd, its virtualenv) are bound back in read-only.
TMPFS_PATHS = ("/tmp", "/run", "/var/tmp")
#: Where the guest mounts its own kernel file systems: nothing of the host's is visible there.
KERNEL_PATHS = ("/dev", "/proc", "/sys")
GUEST_HOME = "/tmp/home"
DEFAULT_PATH = "/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin"
#: Host variables the CLI passes on: exact names and name prefixes.
PASSED_VARIABLES = ("PATH", "VIRTUAL_ENV", "LANG", "LANGUAGE", "TZ", "TERM", "CI")
PASSED_PREFIXES = ("PYTHON", "NUMBA", "COFLEX", "LC_")

READY_MARKER = "vcan-guest: ready"
_BUILD_FORMAT = "1"  # bump when the initramfs layout changes in a way the init hash misses

# The guest's /init. Everything it needs from the host comes through the control share "ctl":
# share-path (where to mount the "share" tag inside the chroot), expose (host paths under the
# tmpfs mounts to bind back in) and command.sh (the command, its environment and cwd); it
# leaves the command's exit status in ctl/status. The host's root is mounted at /host and bound
# to the chroot's root, so that /host still shows what the tmpfs mounts hide in the chroot.
INIT_SCRIPT = r"""#!/bin/busybox sh
# /init of the vcan guest (tests/vcan_guest.py): load the modules, mount the host's root
# read-only over 9p with tmpfs on the writable places, create vcan0, run ctl/command.sh in a
# chroot of the host's root, leave its exit status in ctl/status and power off.
/bin/busybox --install -s /bin
export PATH=/bin
R=/newroot
P9=trans=virtio,version=9p2000.L,msize=262144

say() { echo "vcan-guest: $*"; }
halt_guest() {
    sync
    poweroff -f
    echo o > /proc/sysrq-trigger
    while :; do sleep 60; done
}
fail() {
    say "setup failed: $*"
    [ -f /ctl/share-path ] && echo "$*" > /ctl/setup-error
    halt_guest
}

mount -t proc proc /proc
mount -t sysfs sysfs /sys
mount -t devtmpfs devtmpfs /dev
while read -r module; do
    insmod "/modules/$module" || fail "insmod $module"
done < /modules/order

mount -t 9p -o "$P9" ctl /ctl || fail "mounting the control share"
mount -t 9p -o "$P9,ro,cache=loose" hostroot /host || fail "mounting the host's root"
mount --bind /host "$R" || fail "binding the host's root"
mount -t proc proc "$R/proc" || fail "mounting /proc"
mount -t sysfs sysfs "$R/sys" || fail "mounting /sys"
mount -t devtmpfs devtmpfs "$R/dev" || fail "mounting /dev"
mkdir -p "$R/dev/shm" "$R/dev/pts"
mount -t tmpfs -o mode=1777 tmpfs "$R/dev/shm" || fail "mounting /dev/shm"
mount -t devpts devpts "$R/dev/pts" || fail "mounting /dev/pts"
mount -t tmpfs -o mode=0755 tmpfs "$R/run" || fail "mounting /run"
for d in /tmp /var/tmp; do
    mount -t tmpfs -o mode=1777 tmpfs "$R$d" || fail "mounting $d"
done
mkdir -p "$R/tmp/home"
while read -r path; do
    mkdir -p "$R$path" && mount --bind "/host$path" "$R$path" || fail "exposing $path"
done < /ctl/expose
read -r share < /ctl/share-path
mkdir -p "$R$share" 2>/dev/null
mount -t 9p -o "$P9" share "$R$share" || fail "mounting the share at $share"
cp /ctl/command.sh "$R/run/vcan-guest-command.sh" || fail "copying the command"

ip link set lo up
chroot "$R" /usr/sbin/ip link add dev vcan0 type vcan || fail "creating vcan0"
chroot "$R" /usr/sbin/ip link set up dev vcan0 || fail "bringing up vcan0"

say ready
env -i chroot "$R" /bin/sh /run/vcan-guest-command.sh < /dev/null
echo "$?" > /ctl/status
halt_guest
"""


class GuestError(RuntimeError):
    """The guest could not be prepared, booted or set up, or ended without an exit status."""


class GuestTimeout(GuestError):
    """The guest did not finish in time; qemu was killed."""


@dataclass(frozen=True)
class GuestImage:
    """A bootable guest: Debian's kernel and the initramfs built for it."""

    kernel: Path
    initramfs: Path
    kernel_version: str


@dataclass(frozen=True)
class GuestRun:
    """The outcome of one ``run_in_guest``: the command's exit status and the guest console."""

    returncode: int
    console: str
    wall_seconds: float
    boot_seconds: float | None  # qemu start until the guest was ready to run the command
    share: Path

    @property
    def output(self) -> str:
        """The console from the command's start on (boot and power-off messages left out)."""
        _, found, after = self.console.partition(READY_MARKER + "\n")
        text = after if found else self.console
        return re.sub(r"\[ *\d+\.\d+\] reboot: Power down\n?$", "", text)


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
    """The Debian packages of REQUIRED_PACKAGES that are not installed."""
    missing = []
    for package, program in REQUIRED_PACKAGES.items():
        status = subprocess.run(["dpkg-query", "-W", "-f=${Status}", package],
                                check=False, capture_output=True, text=True)
        if not status.stdout.endswith("install ok installed") and not shutil.which(program):
            missing.append(package)
    return missing


def _check_packages() -> None:
    missing = _missing_packages()
    if missing:
        raise GuestError(f"missing Debian packages for the vcan guest: {' '.join(missing)} "
                         f"(run .ci/install-vcan-guest, or apt-get install {' '.join(missing)})")


def _busybox() -> Path:
    """busybox-static's binary (the guest has no libc of its own before the chroot)."""
    for candidate in (Path("/bin/busybox"), Path("/usr/bin/busybox")):
        if candidate.exists() and not _has_interpreter(candidate):
            return candidate
    raise GuestError("no static busybox found: apt-get install busybox-static")


def _has_interpreter(path: Path) -> bool:
    """Whether the ELF64 file at ``path`` is dynamically linked (has a PT_INTERP header)."""
    data = path.read_bytes()
    if data[:4] != b"\x7fELF" or data[4] != 2:
        return True
    phoff = int.from_bytes(data[0x20:0x28], "little")
    phentsize = int.from_bytes(data[0x36:0x38], "little")
    phnum = int.from_bytes(data[0x38:0x3A], "little")
    return any(int.from_bytes(data[phoff + i * phentsize:phoff + i * phentsize + 4], "little") == 3
               for i in range(phnum))


def _newest_kernel_version() -> str | None:
    """The kernel version that Debian's ``linux-image-amd64`` depends on, e.g. 6.1.0-58-amd64."""
    try:
        out = subprocess.run(["apt-cache", "depends", "linux-image-amd64"],
                             check=False, capture_output=True, text=True, timeout=60).stdout
    except (OSError, subprocess.TimeoutExpired):
        return None
    found = re.findall(r"^\s*Depends:\s*linux-image-(\S+-amd64)\s*$", out, re.MULTILINE)
    return found[0] if found else None


def _cached_kernel_versions(cache: Path) -> list[str]:
    """Kernel versions with an image already built in ``cache``, newest build first."""
    images = sorted((p for p in (cache / "images").glob("*/vmlinuz")),
                    key=lambda p: p.stat().st_mtime, reverse=True)
    return [(p.parent / "kernel-version").read_text().strip() for p in images
            if (p.parent / "kernel-version").exists()]


def _image_key(version: str) -> str:
    digest = hashlib.sha256("\0".join((_BUILD_FORMAT, INIT_SCRIPT, *GUEST_MODULES)).encode())
    return f"{version}-{digest.hexdigest()[:12]}"


def prepare(cache_dir: Path | None = None, *, kernel_version: str | None = None) -> GuestImage:
    """Return the guest image, building it into ``cache_dir`` first if needed.

    Picks the kernel that ``linux-image-amd64`` depends on (or ``kernel_version``), fetches
    its package with ``apt-get download`` (unpacked, never installed), runs depmod on it and
    builds an initramfs of busybox-static, the modules and ``INIT_SCRIPT``. Images are kept
    under ``<cache>/images/<version>-<hash>`` keyed by the init script and module list, so a
    change to either rebuilds, and reused otherwise (offline too, when apt knows no kernel).
    """
    cache = Path(cache_dir) if cache_dir is not None else DEFAULT_CACHE_DIR
    version = kernel_version or _newest_kernel_version()
    if version is None:
        cached = [v for v in _cached_kernel_versions(cache)
                  if (cache / "images" / _image_key(v) / "vmlinuz").exists()]
        if not cached:
            raise GuestError("apt-cache knows no linux-image-amd64 (run apt-get update, or "
                             ".ci/install-vcan-guest) and no guest image is cached in " + str(cache))
        version = cached[0]
    image_dir = cache / "images" / _image_key(version)
    image = GuestImage(image_dir / "vmlinuz", image_dir / "initramfs.cpio", version)
    if image.kernel.exists() and image.initramfs.exists():
        return image

    _check_packages()
    debs = cache / "debs"
    debs.mkdir(parents=True, exist_ok=True)
    deb = _download_kernel(version, debs)
    with tempfile.TemporaryDirectory(prefix="build-", dir=cache) as tmp:
        root = Path(tmp) / "root"
        _run(["dpkg-deb", "-x", str(deb), str(root)], f"unpacking {deb.name}")
        _run(["depmod", "-b", str(root), version], f"depmod for {version}")
        staging = Path(tmp) / "image"
        staging.mkdir()
        moddir = root / "lib" / "modules" / version
        order = module_load_order(moddir, GUEST_MODULES)
        _write_initramfs(staging / "initramfs.cpio", moddir, order)
        shutil.copyfile(root / "boot" / f"vmlinuz-{version}", staging / "vmlinuz")
        (staging / "kernel-version").write_text(version + "\n")
        (staging / "modules").write_text("".join(f"{m}\n" for m in order))
        image_dir.parent.mkdir(parents=True, exist_ok=True)
        try:
            staging.rename(image_dir)
        except OSError:
            if not image.kernel.exists():  # not a concurrent build that finished first
                raise
    _prune(cache, version)
    return image


def _prune(cache: Path, version: str) -> None:
    """Remove the images and packages of other kernel versions (left by a kernel update)."""
    for old in (cache / "images").glob("*"):
        if old.is_dir() and not old.name.startswith(version + "-"):
            shutil.rmtree(old, ignore_errors=True)
    for old in (cache / "debs").glob("linux-image-*.deb"):
        if not old.name.startswith(f"linux-image-{version}_"):
            old.unlink(missing_ok=True)


def _run(cmd: Sequence[str], what: str, cwd: str | None = None) -> None:
    """Run a build step; a failure raises GuestError with the step's stderr."""
    result = subprocess.run(cmd, check=False, capture_output=True, text=True, cwd=cwd)
    if result.returncode != 0:
        raise GuestError(f"{what} failed ({shlex.join(cmd)}):\n{result.stderr.strip()}")


def _download_kernel(version: str, debs: Path) -> Path:
    """The package of ``linux-image-<version>`` in ``debs``, downloaded if not there yet."""
    package = f"linux-image-{version}"
    found = sorted(debs.glob(f"{package}_*.deb"))
    if found:
        return found[-1]
    with tempfile.TemporaryDirectory(prefix="download-", dir=debs) as tmp:
        _run(["apt-get", "download", "-q", package], f"downloading {package}", cwd=tmp)
        got = list(Path(tmp).glob(f"{package}_*.deb"))
        if not got:
            raise GuestError(f"apt-get download {package} left no package file")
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


def _module_bytes(path: Path) -> bytes:
    """A module file's contents, decompressed (busybox insmod may not read compressed ones)."""
    data = path.read_bytes()
    if path.suffix == ".xz":
        return lzma.decompress(data)
    if path.suffix == ".gz":
        return gzip.decompress(data)
    if path.suffix == ".zst":
        if not shutil.which("zstd"):
            raise GuestError(f"{path.name} is zstd-compressed: apt-get install zstd")
        return subprocess.run(["zstd", "-dc", str(path)], capture_output=True, check=True).stdout
    return data


def _write_initramfs(target: Path, moddir: Path, order: Sequence[str]) -> None:
    """Write the initramfs as an uncompressed newc cpio archive.

    Written here rather than with cpio(1) so that /dev/console can be a device node without
    root and the archive is reproducible; uncompressed because the guest unpacks it faster.
    """
    modules = [(f"{i:02d}-{Path(p).name.split('.ko')[0]}.ko", _module_bytes(moddir / p))
               for i, p in enumerate(order)]
    entries: list[tuple[str, int, bytes, int, int]] = []  # name, mode, data, rdev major/minor
    for directory in ("bin", "dev", "proc", "sys", "ctl", "host", "newroot", "modules"):
        entries.append((directory, stat.S_IFDIR | 0o755, b"", 0, 0))
    entries.append(("dev/console", stat.S_IFCHR | 0o600, b"", 5, 1))
    entries.append(("bin/busybox", stat.S_IFREG | 0o755, _busybox().read_bytes(), 0, 0))
    entries.append(("init", stat.S_IFREG | 0o755, INIT_SCRIPT.encode(), 0, 0))
    for file_name, data in modules:
        entries.append((f"modules/{file_name}", stat.S_IFREG | 0o644, data, 0, 0))
    order_text = "".join(f"{file_name}\n" for file_name, _ in modules).encode()
    entries.append(("modules/order", stat.S_IFREG | 0o644, order_text, 0, 0))

    def pad(n: int) -> bytes:
        return b"\0" * (-n % 4)

    tmp = target.with_suffix(".tmp")
    with tmp.open("wb") as out:
        for ino, (entry, mode, data, major, minor) in enumerate([*entries, ("TRAILER!!!", 0, b"", 0, 0)], 1):
            fields = (ino, mode, 0, 0, 1 if not stat.S_ISDIR(mode) else 2, 0, len(data),
                      0, 0, major, minor, len(entry) + 1, 0)
            header = b"070701" + b"".join(b"%08X" % f for f in fields) + entry.encode() + b"\0"
            out.write(header + pad(len(header)) + data + pad(len(data)))
    tmp.replace(target)


# --- running -----------------------------------------------------------------------------


def relevant_environment(environ: Mapping[str, str] | None = None) -> dict[str, str]:
    """The variables of ``environ`` (default: os.environ) worth passing into the guest."""
    environ = os.environ if environ is None else environ
    return {k: v for k, v in environ.items()
            if (k in PASSED_VARIABLES or k.startswith(PASSED_PREFIXES)) and _VARIABLE_NAME.fullmatch(k)}


_VARIABLE_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


def _command_script(command: Sequence[str], cwd: Path, env: Mapping[str, str]) -> str:
    """The shell script the guest runs in the chroot: the exact environment, cwd, command."""
    lines = ["# written by tests/vcan_guest.py: run inside the guest's chroot with an empty env"]
    for key, value in env.items():
        if not _VARIABLE_NAME.fullmatch(key):
            raise ValueError(f"environment variable name {key!r} cannot be passed into the guest")
        lines.append(f"export {key}={shlex.quote(value)}")
    lines.append(f"cd {shlex.quote(str(cwd))} || exit 125")
    lines.append("exec " + shlex.join(command))
    return "\n".join(lines) + "\n"


_VIRTFS = "security_model=none,multidevs=remap"


def _qemu_escape(path: Path) -> str:
    """A path as a value in a qemu option list (commas doubled)."""
    return str(path).replace(",", ",,")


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
        if "\n" in path:
            raise ValueError(f"path {path!r} with a newline cannot be passed into the guest")
    return sorted(paths, key=len)


def run_in_guest(command: Sequence[str], *, cwd: Path, env: Mapping[str, str] | None = None,
                 timeout: float = 900, share: Path | None = None, image: GuestImage | None = None,
                 echo_console: bool | TextIO = False, cancel: threading.Event | None = None) -> GuestRun:
    """Boot the guest, run ``command`` in ``cwd`` with vcan0 up, and return its exit status.

    The command sees the host's root read-only, tmpfs at /tmp, /run, /var/tmp, /dev/shm (and
    HOME=/tmp/home unless ``env`` sets HOME) with its cwd and virtualenv bound back in where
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
    qemu = shutil.which("qemu-system-x86_64")
    if qemu is None:
        raise GuestError("qemu-system-x86_64 not found: run .ci/install-vcan-guest "
                         "(apt-get install qemu-system-x86)")

    echo: TextIO | None = sys.stderr if echo_console is True else (echo_console or None)
    with tempfile.TemporaryDirectory(prefix="vcan-guest-ctl-") as ctl_dir:
        ctl = Path(ctl_dir)
        (ctl / "share-path").write_text(f"{share}\n")
        (ctl / "expose").write_text("".join(f"{path}\n" for path in expose))
        (ctl / "command.sh").write_text(script)
        argv = [
            qemu, "-accel", "tcg", "-cpu", "max", "-m", "2G", "-smp", "2",
            "-nodefaults", "-no-user-config", "-display", "none", "-serial", "stdio", "-no-reboot",
            "-kernel", str(image.kernel), "-initrd", str(image.initramfs),
            "-append", "console=ttyS0 quiet panic=-1 mitigations=off tsc=reliable",
            "-virtfs", f"local,path=/,mount_tag=hostroot,{_VIRTFS},readonly=on",
            "-virtfs", f"local,path={_qemu_escape(ctl)},mount_tag=ctl,{_VIRTFS}",
            "-virtfs", f"local,path={_qemu_escape(share)},mount_tag=share,{_VIRTFS}",
        ]
        console = _Console(echo)
        start = time.monotonic()
        proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT)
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
                        proc.kill()
                        proc.wait()
                        reader.join(timeout=5)
                        raise GuestTimeout(f"vcan guest timed out after {timeout:g} s running "
                                           f"{shlex.join(command)}; console tail:\n{console.tail()}") from None
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        reader.join(timeout=10)
        wall = time.monotonic() - start
        status_file, error_file = ctl / "status", ctl / "setup-error"
        if error_file.exists():
            raise GuestError(f"vcan guest setup failed: {error_file.read_text().strip()}; "
                             f"console tail:\n{console.tail()}")
        if not status_file.exists():
            raise GuestError(f"vcan guest ended (qemu exit status {proc.returncode}) without the "
                             f"command's exit status; console tail:\n{console.tail()}")
        returncode = int(status_file.read_text().strip())
    return GuestRun(returncode, console.text(), wall, console.ready_at, share)


class _Console:
    """Collects qemu's serial console output (optionally echoing it) and notes when the guest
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
        description="Run CMD in a qemu guest with SocketCAN vcan0 up, from the current directory "
                    "with the current PATH, VIRTUAL_ENV, PYTHON*, NUMBA*, COFLEX* variables; "
                    "exit with its status.")
    parser.add_argument("--prepare-only", action="store_true",
                        help="only fetch the kernel and build the initramfs (cached)")
    parser.add_argument("--timeout", type=float, default=900, help="seconds before qemu is killed")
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
            print(f"vcan guest image: kernel {image.kernel_version}\n  {image.kernel}\n  {image.initramfs}")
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
