"""The strict device set: six CiA 402 drives and a CiA 401 strain amplifier, in lockstep with a plant.

Layout (a bus description TOML file in the format of docs/cia402.md): ``[buses.NAME]``
(channel, bitrate), ``[heartbeat]`` (read by the master only), ``[drive_defaults]``
(scaling keys every drive takes unless its entry has its own) and one ``[[nodes]]`` entry
per node: ``id``, ``role`` ("joint 1" .. "joint 6" or "strain amplifier"), ``bus``, ``eds``
(relative to the file) and the scaling: ``encoder_counts_per_rev``, ``rated_torque_mNm``
(what 0x6076 reads; checked against the EDS default), ``velocity_unit_rad_s`` for drives,
``strain_per_count`` for the amplifier.

Conversions (exactly these; ``round`` is round half to even; theta, omega, strain are the
plant's ``outputs()`` passed through ``Sensors(sensor_model).measure(k, ...)``, torques
through ``Sensors.actuate``):

    0x6064 position actual (INTEGER32) = round(theta_j / (2 pi) * encoder_counts_per_rev)
    0x606C velocity actual (INTEGER32) = round(omega_j / velocity_unit_rad_s)
    0x6071 target torque (INTEGER16, per mille of 0x6076): tau_j [N m] = actuate(value * 0x6076 / 1e6)
    0x6077 torque actual (INTEGER16) = round(tau_j applied * 1e6 / 0x6076)
    0x6401 sub g (INTEGER16) = round(strain_g / strain_per_count), saturated at -32768 / 32767

(each INTEGER32 saturated at its range too). Joint n is the drive with role "joint n"; gauge
g is 0x6401 sub g of the amplifier.

Timing (lockstep): each bus counts its SYNC frames (a frame whose CAN-ID is 0x1005's of a
node on it, with 0 or 1 data bytes), the first being SYNC 0. At SYNC k on a bus, each of its
nodes, in this order: (1) its drive's applied torque is taken as the torque that acted over
[(k-1)T, kT] (k > 0); (2) its synchronous TPDOs due at this SYNC take the values of their
non-plant objects (statusword, 0x6077, ...) as they are now; (3) the synchronous RPDOs
received since the previous SYNC are written (controlword, target torque, ...), so they act
from kT. When SYNC k has been seen on every bus of the set, the plant is advanced from
(k-1)T to kT with the torques of (1) (nothing for k = 0), sampled at kT (``measure(k, ...)``),
the sample written to 0x6064 / 0x606C / 0x6401, and the TPDOs of (2) are sent on their buses
with it. So a torque computed from the sample of SYNC k, sent in a synchronous RPDO before
SYNC k + 1, acts over [(k+1)T, (k+2)T] and reads back in the TPDO of SYNC k + 2 (0x6077).
An event-driven RPDO (or an SDO write) acts on arrival: it changes the applied torque at
once, which (1) takes at the bus's next SYNC for the whole interval before it. A drive that
leaves operation enabled (or faults) before the bus's next SYNC applied no torque over that
interval. Heartbeats, heartbeat timeouts and inhibit times run on the wall clock
(``time.monotonic``), as on real devices.
"""

from __future__ import annotations

import math
import re
import threading
import time
import tomllib
from dataclasses import dataclass
from pathlib import Path

import can
import numpy as np

from . import core
from .cia401 import Cia401AnalogInputs
from .cia402 import Cia402Drive

DRIVE_KEYS = ("encoder_counts_per_rev", "rated_torque_mNm", "velocity_unit_rad_s")
AMPLIFIER_KEYS = ("strain_per_count",)


class LayoutError(ValueError):
    """Every problem of a bus description, at once."""


@dataclass(frozen=True)
class NodeSpec:
    id: int
    role: str
    bus: str
    eds: Path
    encoder_counts_per_rev: int | None = None
    rated_torque_mNm: int | None = None
    velocity_unit_rad_s: float | None = None
    strain_per_count: float | None = None

    @property
    def joint(self) -> int | None:
        match = re.fullmatch(r"joint ([1-6])", self.role)
        return int(match.group(1)) if match else None


@dataclass(frozen=True)
class Layout:
    path: Path
    buses: dict
    heartbeat: dict
    nodes: tuple[NodeSpec, ...]


def load_layout(path: str | Path) -> Layout:
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError) as error:
        raise LayoutError(f"{path}: {error}") from None
    problems = []
    buses = data.get("buses")
    if not isinstance(buses, dict) or not buses:
        problems.append("[buses]: at least one [buses.NAME] table")
        buses = {}
    for name, bus in buses.items():
        if not isinstance(bus, dict) or "channel" not in bus:
            problems.append(f"[buses.{name}]: needs a channel")
    defaults = data.get("drive_defaults", {})
    nodes = []
    seen_ids, seen_roles = set(), set()
    for n, entry in enumerate(data.get("nodes", []), 1):
        where = f"[[nodes]] #{n}"
        if not isinstance(entry, dict):
            problems.append(f"{where}: not a table")
            continue
        node_id, role, bus, eds = entry.get("id"), entry.get("role"), entry.get("bus"), entry.get("eds")
        where = f"[[nodes]] #{n} (id {node_id}, {role})"
        if not (isinstance(node_id, int) and 1 <= node_id <= 127) or node_id in seen_ids:
            problems.append(f"{where}: id must be a node id 1..127, once")
        seen_ids.add(node_id)
        role_ok = isinstance(role, str) and (re.fullmatch(r"joint [1-6]", role) or role == "strain amplifier")
        if not role_ok or role in seen_roles:
            problems.append(f"{where}: role must be 'joint 1'..'joint 6' or 'strain amplifier', once")
        seen_roles.add(role)
        if bus not in buses:
            problems.append(f"{where}: bus {bus!r} is not one of [buses]: {sorted(buses)}")
        eds_path = (path.parent / str(eds)) if eds else None
        if eds_path is None or not eds_path.is_file():
            problems.append(f"{where}: eds file {eds!r} not found beside {path.name}")
        keys = DRIVE_KEYS if role != "strain amplifier" else AMPLIFIER_KEYS
        scaling = {}
        for key in keys:
            value = entry.get(key, defaults.get(key) if role != "strain amplifier" else None)
            if not (isinstance(value, (int, float)) and not isinstance(value, bool) and value > 0):
                problems.append(f"{where}: {key} must be a number > 0")
            scaling[key] = value
        nodes.append(NodeSpec(id=node_id, role=role, bus=bus, eds=eds_path, **scaling))
    if not nodes:
        problems.append("[[nodes]]: no nodes")
    if problems:
        raise LayoutError(f"{path}: " + "; ".join(problems))
    return Layout(path, buses, data.get("heartbeat", {}), tuple(nodes))


class _Port:
    def __init__(self, name: str, bus: can.BusABC):
        self.name = name
        self.bus = bus
        self.nodes: list[core.Node] = []
        self.syncs = 0
        self.send_lock = threading.Lock()
        self.thread: threading.Thread | None = None
        self.send_errors: list[str] = []


class StrictDriveSet:
    """The devices of a layout on the given python-can buses (``buses``: bus name -> bus), in
    lockstep with ``plant`` (default ``Plant(default_parameters(modes_per_beam=2))``) and the
    sensors of ``sensor_model`` (default exact), control period ``period`` s."""

    def __init__(self, layout: Layout, buses: dict[str, can.BusABC], plant=None, sensor_model=None,
                 period: float = 0.002):
        from coflex.plant import Plant, SensorModel, Sensors, default_parameters

        missing = sorted(set(layout.buses) - set(buses))
        if missing:
            raise LayoutError(f"{layout.path}: no python-can bus given for {missing}")
        if not (period > 0 and math.isfinite(period)):
            raise ValueError(f"period = {period!r}: must be > 0")
        self.layout = layout
        self.period = float(period)
        self.plant = Plant(default_parameters(modes_per_beam=2)) if plant is None else plant
        self.sensors = Sensors(SensorModel.exact() if sensor_model is None else sensor_model)
        self._lock = threading.RLock()
        self._changed = threading.Condition(self._lock)
        self._stopping = threading.Event()
        self.ports = {name: _Port(name, buses[name]) for name in layout.buses}
        self.nodes: dict[int, core.Node] = {}
        self.drives: dict[int, Cia402Drive] = {}
        self.amplifier: Cia401AnalogInputs | None = None
        self._bus_of: dict[int, _Port] = {}
        for spec in layout.nodes:
            port = self.ports[spec.bus]
            send = self._sender(spec.id, port)
            if spec.joint is not None:
                node = Cia402Drive(spec.id, spec.eds, send, time.monotonic, spec.joint,
                                   int(spec.encoder_counts_per_rev), float(spec.velocity_unit_rad_s),
                                   self._actuate)
                if node.od.var(0x6076).default != spec.rated_torque_mNm:
                    raise LayoutError(f"{layout.path}: node {spec.id}: rated_torque_mNm = "
                                      f"{spec.rated_torque_mNm} "
                                      f"but its EDS's 0x6076 is {node.od.var(0x6076).default}")
                self.drives[spec.joint] = node
            else:
                node = Cia401AnalogInputs(spec.id, spec.eds, send, time.monotonic,
                                          float(spec.strain_per_count))
                self.amplifier = node
            self.nodes[spec.id] = node
            self._bus_of[spec.id] = port
            port.nodes.append(node)
        self._samples = 0  # samples taken: the next is of SYNC self._samples
        self._torque_at: dict[int, dict[int, float]] = {}  # SYNC k -> joint -> N m over [(k-1)T, kT]
        self._pending: dict[int, list] = {}  # SYNC k -> [(node, TPDOs due)]
        self._history: list[np.ndarray] = []
        self.plant_error: Exception | None = None
        self.internal_errors: list[str] = []
        self._started = False

    @classmethod
    def from_toml(cls, path, buses: dict[str, can.BusABC], plant=None, sensor_model=None,
                  period: float = 0.002) -> StrictDriveSet:
        return cls(load_layout(path), buses, plant=plant, sensor_model=sensor_model, period=period)

    # -- life cycle ---------------------------------------------------------------------------------
    def start(self) -> None:
        """One reader thread per bus; every node powers on (boot-up, pre-operational)."""
        if self._started:
            raise RuntimeError("already started")
        self._started = True
        self._stopping.clear()
        with self._lock:
            self._take_sample(0)  # the sample of SYNC 0 is the plant's state now
        for port in self.ports.values():
            port.thread = threading.Thread(target=self._run, args=(port,), name=f"strict-{port.name}",
                                           daemon=True)
            port.thread.start()
        with self._lock:
            for node in self.nodes.values():
                node.power_on()

    def stop(self) -> None:
        self._stopping.set()
        for port in self.ports.values():
            if port.thread is not None:
                port.thread.join(timeout=2.0)
                port.thread = None
        self._started = False

    def __enter__(self) -> StrictDriveSet:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    # -- what a test reads ----------------------------------------------------------------------------
    def nmt_state(self, node_id: int) -> str:
        with self._lock:
            return self.nodes[node_id].nmt_name

    def cia402_state(self, node_id: int) -> str | None:
        """The drive's CiA 402 state ("operation enabled", ...); None for the amplifier."""
        with self._lock:
            return getattr(self.nodes[node_id], "state", None)

    def error_code(self, node_id: int) -> int | None:
        """0x603F of a drive; None for the amplifier (CiA 401 has no such object)."""
        with self._lock:
            node = self.nodes[node_id]
            return node.od.get(0x603F) if 0x603F in node.od else None

    def error_register(self, node_id: int) -> int:
        with self._lock:
            return self.nodes[node_id].od.get(0x1001)

    def emcy_log(self, node_id: int) -> list:
        with self._lock:
            return list(self.nodes[node_id].emcy_log)

    def value(self, node_id: int, index: int, sub: int = 0):
        """An object's current value, read locally (not over the bus)."""
        with self._lock:
            return self.nodes[node_id].od.get(index, sub)

    @property
    def samples(self) -> int:
        """Samples taken: the plant is at time (samples - 1) * period."""
        with self._lock:
            return self._samples

    @property
    def torque_history(self) -> np.ndarray:
        """(steps, 6): row j the torques in N m (joints 1..6) that acted over [jT, (j+1)T]."""
        with self._lock:
            return np.array(self._history).reshape(-1, 6)

    def sync_counts(self) -> dict[str, int]:
        with self._lock:
            return {name: port.syncs for name, port in self.ports.items()}

    def wait_samples(self, count: int, timeout: float = 2.0) -> bool:
        """Wait until ``count`` samples have been taken (SYNC count - 1 seen on every bus)."""
        deadline = time.monotonic() + timeout
        with self._changed:
            while self._samples < count:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._changed.wait(left)
            return True

    def send_errors(self) -> dict[str, list[str]]:
        with self._lock:
            return {name: list(port.send_errors) for name, port in self.ports.items()}

    # -- internals ----------------------------------------------------------------------------------
    def _actuate(self, tau: float) -> float:
        return float(self.sensors.actuate(np.array([tau]))[0])

    def _sender(self, node_id: int, port: _Port):
        def send(can_id: int, data: bytes) -> None:
            message = can.Message(arbitration_id=can_id, data=data, is_extended_id=False)
            with port.send_lock:
                try:
                    port.bus.send(message, timeout=0.2)
                except can.CanError as error:
                    port.send_errors.append(f"0x{can_id:03X}: {error}")
            if 0x701 <= can_id <= 0x77F and data:  # the other nodes on the bus hear it too
                now = time.monotonic()
                for other in port.nodes:
                    if other.id != node_id:
                        other.on_heartbeat(node_id, data[0], now)
        return send

    def _run(self, port: _Port) -> None:
        bus = port.bus
        while not self._stopping.is_set():
            with self._lock:
                timers = [t for t in (node.next_timer() for node in port.nodes) if t is not None]
            wait = 0.01 if not timers else min(0.01, max(0.0002, min(timers) - time.monotonic()))
            try:
                message = bus.recv(timeout=wait)
            except (can.CanError, OSError, ValueError) as error:
                port.send_errors.append(f"recv: {error}")
                time.sleep(0.01)
                continue
            now = time.monotonic()
            with self._lock:
                try:
                    if message is not None:
                        self._dispatch(port, message, now)
                    for node in port.nodes:
                        node.tick(now)
                except Exception as error:  # a bug of the test double: kept for the test to see
                    self.internal_errors.append(f"{port.name}: {type(error).__name__}: {error}")

    def _dispatch(self, port: _Port, message: can.Message, now: float) -> None:
        if message.is_error_frame or message.is_remote_frame or message.is_extended_id:
            return
        can_id, data = message.arbitration_id, bytes(message.data)
        if can_id == 0x000:
            if len(data) == 2:
                for node in list(port.nodes):
                    if data[1] in (0, node.id):
                        node.on_nmt(data[0])
            return
        sync_nodes = [node for node in port.nodes if node.nmt != core.INITIALISING and node.sync_id == can_id]
        if sync_nodes:
            self._on_sync(port, sync_nodes, len(data), now)
            return
        if 0x701 <= can_id <= 0x77F:
            if data:
                for node in port.nodes:
                    node.on_heartbeat(can_id - 0x700, data[0], now)
            return
        for node in port.nodes:
            if can_id == 0x600 + node.id:
                node.on_sdo(data)
                return
            if node.on_frame(can_id, data):
                return

    def _on_sync(self, port: _Port, sync_nodes: list, length: int, now: float) -> None:
        if length > 1:
            for node in sync_nodes:
                node.on_sync(length)  # EMCY 0x8240, ignored
            return
        k = port.syncs
        port.syncs += 1
        for node in port.nodes:
            if isinstance(node, Cia402Drive) and k > 0:
                self._torque_at.setdefault(k, {})[node.joint] = node.applied_nm
            if node in sync_nodes:
                due = node.on_sync(length)
                if due:
                    self._pending.setdefault(k, []).append((node, due))
                node.check_events(now)
        self._advance(now)

    def _advance(self, now: float) -> None:
        while all(port.syncs > self._samples for port in self.ports.values()):
            k = self._samples
            if k > 0:
                torques = self._torque_at.pop(k, {})
                tau = np.zeros(6)
                for joint, value in torques.items():
                    tau[joint - 1] = value
                if self.plant_error is None:
                    try:
                        self.plant.step(self.period, tau)
                    except Exception as error:  # a plant failure: the drives see an encoder fault
                        self.plant_error = error
                        for drive in self.drives.values():
                            drive.plant_failure()
                    else:
                        self._history.append(tau)
            if self.plant_error is None:
                self._take_sample(k)
            for node, due in self._pending.pop(k, []):
                node.send_sync_tpdos(due, now)
            for node in self.nodes.values():
                node.check_events(now)
            self._samples += 1
            self._changed.notify_all()

    def _take_sample(self, k: int) -> None:
        out = self.plant.outputs()
        theta, omega, strain = self.sensors.measure(k, out.theta, out.omega, out.strain)
        for joint, drive in self.drives.items():
            drive.take_sample(float(theta[joint - 1]), float(omega[joint - 1]))
        if self.amplifier is not None:
            self.amplifier.take_sample(strain)


__all__ = ["Layout", "LayoutError", "NodeSpec", "StrictDriveSet", "load_layout"]
