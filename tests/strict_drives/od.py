"""Object dictionary of one emulated node, read from an EDS file (CiA 306), own code.

Only what the strict devices need: the CiA 301 basic data types BOOLEAN, INTEGER8/16/32,
UNSIGNED8/16/32 and VISIBLE_STRING; object types VAR (0x7), ARRAY (0x8) and RECORD (0x9);
access types ro, wo, rw, rwr, rww, const; ``$NODEID`` in default values; LowLimit /
HighLimit; the ``[DummyUsage]`` section (dummy mapping of data-type indices in RPDOs).
"""

from __future__ import annotations

import configparser
import re
import struct
from dataclasses import dataclass, field
from pathlib import Path

BOOLEAN, INTEGER8, INTEGER16, INTEGER32 = 0x0001, 0x0002, 0x0003, 0x0004
UNSIGNED8, UNSIGNED16, UNSIGNED32, VISIBLE_STRING = 0x0005, 0x0006, 0x0007, 0x0009

# data type -> (struct format, size in bytes)
_FORMATS = {
    BOOLEAN: ("<B", 1), INTEGER8: ("<b", 1), INTEGER16: ("<h", 2), INTEGER32: ("<i", 4),
    UNSIGNED8: ("<B", 1), UNSIGNED16: ("<H", 2), UNSIGNED32: ("<I", 4),
}
_RANGES = {
    BOOLEAN: (0, 1), INTEGER8: (-0x80, 0x7F), INTEGER16: (-0x8000, 0x7FFF),
    INTEGER32: (-0x80000000, 0x7FFFFFFF),
    UNSIGNED8: (0, 0xFF), UNSIGNED16: (0, 0xFFFF), UNSIGNED32: (0, 0xFFFFFFFF),
}
VAR, ARRAY, RECORD = 0x7, 0x8, 0x9
ACCESS_TYPES = ("ro", "wo", "rw", "rwr", "rww", "const")


class EdsError(ValueError):
    """An EDS file this parser cannot use (names the file and the section)."""


def type_size(data_type: int) -> int | None:
    """Bytes of a fixed-size basic type, None for VISIBLE_STRING."""
    entry = _FORMATS.get(data_type)
    return entry[1] if entry else None


def type_range(data_type: int) -> tuple[int, int]:
    return _RANGES[data_type]


@dataclass
class Variable:
    """One sub-object: its description from the EDS and its current value."""

    index: int
    sub: int
    name: str
    data_type: int
    access: str
    pdo_mapping: bool
    default: int | bytes
    low: int | None = None
    high: int | None = None
    value: int | bytes = 0

    @property
    def readable(self) -> bool:
        return self.access != "wo"

    @property
    def writable(self) -> bool:
        return self.access in ("rw", "wo", "rwr", "rww")

    @property
    def size(self) -> int | None:
        return type_size(self.data_type)

    @property
    def bits(self) -> int:
        size = self.size
        return 0 if size is None else 8 * size

    def encode(self, value=None) -> bytes:
        value = self.value if value is None else value
        if self.data_type == VISIBLE_STRING:
            return bytes(value)
        return struct.pack(_FORMATS[self.data_type][0], int(value))

    def decode(self, data: bytes):
        if self.data_type == VISIBLE_STRING:
            return bytes(data)
        return struct.unpack(_FORMATS[self.data_type][0], bytes(data))[0]

    def reset(self) -> None:
        self.value = self.default


@dataclass
class DictObject:
    index: int
    name: str
    object_type: int
    subs: dict[int, Variable] = field(default_factory=dict)


@dataclass
class Dictionary:
    """The node's objects by index, plus the EDS's DummyUsage (data types allowed as dummies)."""

    objects: dict[int, DictObject]
    dummies: frozenset[int]
    source: str = ""

    def __contains__(self, index: int) -> bool:
        return index in self.objects

    def var(self, index: int, sub: int = 0) -> Variable:
        return self.objects[index].subs[sub]

    def get(self, index: int, sub: int = 0):
        return self.objects[index].subs[sub].value

    def set(self, index: int, sub: int, value) -> None:
        self.objects[index].subs[sub].value = value

    def reset(self, low: int = 0x0000, high: int = 0xFFFF) -> None:
        """Every value with its index in [low, high] back to the EDS default."""
        for index, obj in self.objects.items():
            if low <= index <= high:
                for var in obj.subs.values():
                    var.reset()


_NUMBER = re.compile(r"^\s*([+-]?)\s*(0[xX][0-9a-fA-F]+|[0-9]+)\s*$")


def parse_number(text: str, node_id: int) -> int:
    """A CiA 306 integer: decimal, 0x hex or leading-0 octal, optionally ``$NODEID`` plus/minus terms."""
    text = text.strip()
    if not text:
        raise ValueError("empty number")
    expression = re.sub(r"\$NODEID", str(node_id), text, flags=re.IGNORECASE)
    total = 0
    for sign, term in re.findall(r"([+-]?)\s*([^+\-\s]+)", expression):
        match = _NUMBER.match(term)
        if not match:
            raise ValueError(f"not a number: {text!r}")
        digits = match.group(2)
        if digits.lower().startswith("0x"):
            value = int(digits, 16)
        elif len(digits) > 1 and digits.startswith("0"):
            value = int(digits, 8)
        else:
            value = int(digits)
        total += -value if sign == "-" else value
    return total


def _value(data_type: int, text: str | None, node_id: int, where: str):
    if data_type == VISIBLE_STRING:
        return (text or "").encode("latin-1")
    if text is None or not text.strip():
        return 0
    try:
        value = parse_number(text, node_id)
    except ValueError as error:
        raise EdsError(f"{where}: {error}") from None
    low, high = _RANGES[data_type]
    if data_type in (UNSIGNED32, UNSIGNED16, UNSIGNED8) and value < 0:
        raise EdsError(f"{where}: {text!r} is negative for an unsigned type")
    if not low <= value <= high:
        raise EdsError(f"{where}: {text!r} outside the data type's range")
    return value


def _variable(section, index: int, sub: int, node_id: int, where: str) -> Variable:
    try:
        data_type = parse_number(section.get("DataType", ""), node_id)
    except ValueError:
        raise EdsError(f"{where}: DataType missing or not a number") from None
    if data_type not in _FORMATS and data_type != VISIBLE_STRING:
        raise EdsError(f"{where}: data type 0x{data_type:04X} not supported")
    access = section.get("AccessType", "").strip().lower()
    if access not in ACCESS_TYPES:
        raise EdsError(f"{where}: AccessType {access!r} not one of {ACCESS_TYPES}")
    default = _value(data_type, section.get("DefaultValue"), node_id, where)
    low = section.get("LowLimit")
    high = section.get("HighLimit")
    var = Variable(index=index, sub=sub, name=section.get("ParameterName", "").strip(), data_type=data_type,
                   access=access, pdo_mapping=section.get("PDOMapping", "0").strip() in ("1", "0x1", "0x01"),
                   default=default,
                   low=_value(data_type, low, node_id, where) if low and low.strip() else None,
                   high=_value(data_type, high, node_id, where) if high and high.strip() else None)
    var.reset()
    return var


def load_eds(path: str | Path, node_id: int) -> Dictionary:
    """The object dictionary an EDS file describes, with ``$NODEID`` = ``node_id``."""
    path = Path(path)
    parser = configparser.ConfigParser(interpolation=None, strict=False)
    parser.optionxform = str  # keys keep their case
    try:
        parser.read_string(path.read_text(encoding="latin-1"), source=str(path))
    except configparser.Error as error:
        raise EdsError(f"{path}: {error}") from None
    objects: dict[int, DictObject] = {}
    for name in parser.sections():
        if not re.fullmatch(r"[0-9A-Fa-f]{4}", name):
            continue
        index = int(name, 16)
        section = parser[name]
        where = f"{path.name} [{name}]"
        try:
            object_type = parse_number(section.get("ObjectType", "0x7"), node_id)
        except ValueError:
            raise EdsError(f"{where}: ObjectType not a number") from None
        obj = DictObject(index, section.get("ParameterName", "").strip(), object_type)
        if object_type == VAR:
            obj.subs[0] = _variable(section, index, 0, node_id, where)
        elif object_type in (ARRAY, RECORD):
            pattern = re.compile(rf"{name}sub([0-9A-Fa-f]+)$", re.IGNORECASE)
            for other in parser.sections():
                match = pattern.fullmatch(other)
                if match:
                    sub = int(match.group(1), 16)
                    obj.subs[sub] = _variable(parser[other], index, sub, node_id, f"{path.name} [{other}]")
            if 0 not in obj.subs:
                raise EdsError(f"{where}: an ARRAY/RECORD needs sub-index 0")
            declared = section.get("SubNumber")
            if declared is not None and parse_number(declared, node_id) != len(obj.subs):
                raise EdsError(f"{where}: SubNumber={declared} but {len(obj.subs)} sub-sections")
        else:
            raise EdsError(f"{where}: object type 0x{object_type:X} not supported")
        objects[index] = obj
    dummies = set()
    if parser.has_section("DummyUsage"):
        for key, text in parser["DummyUsage"].items():
            match = re.fullmatch(r"Dummy([0-9A-Fa-f]{4})", key)
            if match and text.strip() == "1":
                dummies.add(int(match.group(1), 16))
    return Dictionary(objects, frozenset(dummies), str(path))


__all__ = [
    "ARRAY", "BOOLEAN", "DictObject", "Dictionary", "EdsError", "INTEGER16", "INTEGER32", "INTEGER8",
    "RECORD",
    "UNSIGNED16", "UNSIGNED32", "UNSIGNED8", "VAR", "VISIBLE_STRING", "Variable", "load_eds", "parse_number",
    "type_range", "type_size",
]
