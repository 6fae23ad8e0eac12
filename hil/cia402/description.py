"""The bus description: which CANopen node is which joint, on which bus, with which scaling.

A TOML or YAML file (the testbed's: ``hil/cia402/testbed.toml``) with ``[buses.NAME]``
(``channel``, ``bitrate``), ``[heartbeat]`` (``master_ms``, ``drive_ms``, ``timeout_ms``),
``[drive_defaults]`` merged into every drive, and ``[[nodes]]``: per node its ``id``, ``role``
("joint 1" ... "joint 6", or "strain amplifier"), ``bus``, ``eds`` (relative to the file) and
scaling: for a drive ``encoder_counts_per_rev``, ``rated_torque_mNm`` (what 0x6076 must read)
and ``velocity_unit_rad_s`` (rad/s per unit of 0x606C); for the amplifier
``strain_per_count`` (of 0x6401). Every problem is reported at once, naming the entry.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from ..errors import HilError

DEFAULT = Path(__file__).with_name("testbed.toml")
AMPLIFIER_ROLE = "strain amplifier"
JOINT_ROLES = tuple(f"joint {n}" for n in range(1, 7))


class BusDescriptionError(HilError, ValueError):
    """A bus description that cannot describe the testbed; the message lists every problem."""


@dataclass(frozen=True)
class Bus:
    name: str
    channel: str
    bitrate: int = 1_000_000


@dataclass(frozen=True)
class Drive:
    """A CiA 402 drive of one joint (1..6)."""

    node_id: int
    joint: int
    bus: str
    eds: Path
    encoder_counts_per_rev: int
    rated_torque_mNm: int
    velocity_unit_rad_s: float

    @property
    def radians_per_count(self) -> float:
        return 2.0 * math.pi / self.encoder_counts_per_rev

    @property
    def newton_metres_per_unit(self) -> float:
        """N m per unit of target and actual torque (per mille of the rated torque)."""
        return self.rated_torque_mNm / 1e6


@dataclass(frozen=True)
class Amplifier:
    """The CiA 401 strain amplifier: gauges 1..8 on its analog inputs 1..8."""

    node_id: int
    bus: str
    eds: Path
    strain_per_count: float


@dataclass(frozen=True)
class Heartbeat:
    master_ms: int = 50  # the master's heartbeat, consumed by every drive
    drive_ms: int = 50  # every node's heartbeat, consumed by the master
    timeout_ms: int = 150  # a heartbeat missing this long ends the run (both ways)


@dataclass(frozen=True)
class BusDescription:
    path: Path
    buses: dict[str, Bus]
    drives: tuple[Drive, ...]  # joints 1..6 in order
    amplifier: Amplifier
    heartbeat: Heartbeat = field(default_factory=Heartbeat)

    @classmethod
    def load(cls, path: Path | str | None = None) -> BusDescription:
        """The description in ``path`` (TOML or YAML; default: the testbed's)."""
        path = Path(DEFAULT if path is None else path)
        try:
            text = path.read_text()
        except OSError as error:
            raise BusDescriptionError(f"{path}: cannot read the bus description: {error}") from error
        try:
            data = yaml.safe_load(text) if path.suffix in (".yaml", ".yml") else tomllib.loads(text)
        except (tomllib.TOMLDecodeError, yaml.YAMLError) as error:
            raise BusDescriptionError(f"{path}: not valid {path.suffix[1:].upper()}: {error}") from error
        return cls.from_dict(data, path)

    @classmethod
    def from_dict(cls, data: dict, path: Path) -> BusDescription:
        problems: list[str] = []
        buses = {}
        for name, entry in (data.get("buses") or {}).items():
            channel, bitrate = entry.get("channel"), entry.get("bitrate", 1_000_000)
            if not isinstance(channel, str) or not channel:
                problems.append(f"buses.{name}.channel = {channel!r}: a CAN interface name (e.g. can0)")
            if not isinstance(bitrate, int) or not 10_000 <= bitrate <= 1_000_000:
                problems.append(f"buses.{name}.bitrate = {bitrate!r}: bit/s, 10000 to 1000000")
            buses[name] = Bus(name, str(channel), int(bitrate) if isinstance(bitrate, int) else 0)
        if not buses:
            problems.append("no [buses.NAME] entry: at least one bus")
        beat = data.get("heartbeat") or {}
        heartbeat = Heartbeat(**{k: beat[k] for k in ("master_ms", "drive_ms", "timeout_ms") if k in beat})
        unknown = set(beat) - {"master_ms", "drive_ms", "timeout_ms"}
        if unknown:
            problems.append(f"heartbeat: unknown keys {sorted(unknown)} (master_ms, drive_ms, timeout_ms)")
        for key in ("master_ms", "drive_ms", "timeout_ms"):
            value = getattr(heartbeat, key)
            if not isinstance(value, int) or not 1 <= value <= 65535:
                problems.append(f"heartbeat.{key} = {value!r}: whole milliseconds, 1 to 65535")
        if isinstance(heartbeat.timeout_ms, int) and isinstance(heartbeat.drive_ms, int) \
                and heartbeat.timeout_ms <= max(heartbeat.drive_ms, heartbeat.master_ms or 0):
            problems.append(f"heartbeat.timeout_ms = {heartbeat.timeout_ms}: must exceed the heartbeat periods")
        defaults = data.get("drive_defaults") or {}
        drives: dict[int, Drive] = {}
        claimed: set[int] = set()  # the joints of the drive entries, with or without problems
        amplifier: Amplifier | None = None
        amplifiers = 0
        seen: dict[tuple[Any, Any], str] = {}
        for position, node in enumerate(data.get("nodes") or [], start=1):
            where = f"nodes[{position}]"
            role = node.get("role")
            entry = {**defaults, **node} if role in JOINT_ROLES else dict(node)
            # as the file has them (any type): every problem is reported below, then raised at once
            node_id: Any = entry.get("id")
            bus: Any = entry.get("bus")
            eds = entry.get("eds")
            if not isinstance(node_id, int) or not 1 <= node_id <= 127:
                problems.append(f"{where}.id = {node_id!r}: a CANopen node id, 1 to 127")
            if bus not in buses:
                problems.append(f"{where}.bus = {bus!r}: one of the buses {sorted(buses)}")
            elif (bus, node_id) in seen:
                problems.append(f"{where}.id = {node_id}: {seen[(bus, node_id)]} has it on bus {bus} already")
            else:
                seen[(bus, node_id)] = where
            eds_path = (path.parent / eds) if isinstance(eds, str) else None
            if eds_path is None or not eds_path.is_file():
                problems.append(f"{where}.eds = {eds!r}: no such file next to {path.name}")
            if role in JOINT_ROLES:
                counts: Any = entry.get("encoder_counts_per_rev")
                rated: Any = entry.get("rated_torque_mNm")
                velocity: Any = entry.get("velocity_unit_rad_s")
                if not isinstance(counts, int) or counts < 4:
                    problems.append(f"{where}.encoder_counts_per_rev = {counts!r}: a whole number >= 4")
                if not isinstance(rated, int) or rated < 1:
                    problems.append(f"{where}.rated_torque_mNm = {rated!r}: whole mN m >= 1")
                if not isinstance(velocity, (int, float)) or not velocity > 0:
                    problems.append(f"{where}.velocity_unit_rad_s = {velocity!r}: rad/s per velocity unit, > 0")
                joint = JOINT_ROLES.index(role) + 1
                if joint in claimed:
                    problems.append(f"{where}.role = {role!r}: joint {joint} has a drive already")
                claimed.add(joint)
                if eds_path is not None:
                    drives[joint] = Drive(node_id, joint, bus, eds_path, counts, rated, velocity)
            elif role == AMPLIFIER_ROLE:
                scale: Any = entry.get("strain_per_count")
                if not isinstance(scale, (int, float)) or not scale > 0:
                    problems.append(f"{where}.strain_per_count = {scale!r}: strain per count of 0x6401, > 0")
                if amplifiers:
                    problems.append(f"{where}: a second strain amplifier")
                amplifiers += 1
                if eds_path is not None:
                    amplifier = Amplifier(node_id, bus, eds_path, scale)
            else:
                problems.append(f"{where}.role = {role!r}: one of {list(JOINT_ROLES) + [AMPLIFIER_ROLE]}")
        missing = [n for n in range(1, 7) if n not in claimed]
        if missing:
            problems.append(f"no drive for joints {missing}: every joint 1-6 needs one")
        if not amplifiers:
            problems.append(f"no node with role {AMPLIFIER_ROLE!r}")
        if problems or amplifier is None:  # no problem: every node's entry is complete
            raise BusDescriptionError(f"{path}: " + "; ".join(problems))
        return cls(path, buses, tuple(drives[n] for n in range(1, 7)), amplifier, heartbeat)

    def nodes_on(self, bus: str) -> list[Drive | Amplifier]:
        """The nodes on bus ``bus``, drives by joint, then the amplifier."""
        return [d for d in self.drives if d.bus == bus] + ([self.amplifier] if self.amplifier.bus == bus else [])
