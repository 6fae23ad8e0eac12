"""Electronic data sheets (CiA 306 EDS): written for the emulated nodes from the standard's
objects (a CiA 402 servo drive and a CiA 401 analog input module), and read for the master:
what a node's EDS offers (:func:`read_offer`: its PDOs, 1 to 512 per direction, with the
sub-indices and mapping entries each has; its objects, and whether each can be mapped).

The shipped files (``hil/cia402/drive.eds``, ``amplifier.eds``) are this module's output
(``python -m coflex.hil.cia402.eds``); a test writes a drive of another vendor (other
manufacturer-specific objects, another factory PDO mapping) to show that the link works from
the bus description alone.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

import canopen
from canopen.objectdictionary import ODVariable

from . import profile as p

# CiA 301 data types
BOOLEAN, INTEGER8, INTEGER16, INTEGER32, UNSIGNED8, UNSIGNED16, UNSIGNED32 = 1, 2, 3, 4, 5, 6, 7
VAR, ARRAY, RECORD = 7, 8, 9


@dataclass(frozen=True)
class Entry:
    name: str
    data_type: int
    access: str = "rw"  # ro, rw, rww (written by RPDO), rwr (read by TPDO), const
    default: str = "0"
    mappable: bool = False


@dataclass(frozen=True)
class Object:
    index: int
    name: str
    entries: tuple[Entry, ...]  # one for a VAR; sub 0 first for an ARRAY / RECORD
    kind: int = VAR


def var(index: int, name: str, data_type: int, access: str = "rw", default: str = "0", mappable: bool = False):
    return Object(index, name, (Entry(name, data_type, access, default, mappable),))


def _pdo_objects(receive: bool, factory: dict[int, tuple[int, ...]]) -> list[Object]:
    """Four PDOs' communication and mapping records; ``factory`` maps a PDO number to its
    factory-mapped objects (index << 16 | sub << 8 | bits)."""
    objects = []
    bases = p.RPDO_BASES if receive else p.TPDO_BASES
    for n in range(1, 5):
        communication = (p.RPDO_COMMUNICATION if receive else p.TPDO_COMMUNICATION) + n - 1
        kind = "RPDO" if receive else "TPDO"
        # COB-ID: valid (bit 31 clear) only for the PDOs with a factory mapping
        valid = 0 if n in factory else 0x80000000
        entries = [Entry("Highest sub-index supported", UNSIGNED8, "const", "5"),
                   Entry("COB-ID", UNSIGNED32, "rw", f"$NODEID+0x{bases[n - 1] + valid:X}"),
                   Entry("Transmission type", UNSIGNED8, "rw", "0xFF"),
                   Entry("Inhibit time", UNSIGNED16, "rw", "0"),
                   Entry("Reserved", UNSIGNED8, "rw", "0"),
                   Entry("Event timer", UNSIGNED16, "rw", "0")]
        objects.append(Object(communication, f"{kind} {n} communication parameter", tuple(entries), RECORD))
        mapped = factory.get(n, ())
        entries = [Entry("Number of mapped objects", UNSIGNED8, "rw", str(len(mapped)))]
        entries += [Entry(f"Mapped object {k}", UNSIGNED32, "rw", f"0x{mapped[k - 1]:08X}" if k <= len(mapped) else "0")
                    for k in range(1, 9)]
        mapping = (p.RPDO_MAPPING if receive else p.TPDO_MAPPING) + n - 1
        objects.append(Object(mapping, f"{kind} {n} mapping parameter", tuple(entries), RECORD))
    return objects


def _communication(device_type: int, vendor: str) -> list[Object]:
    return [
        var(p.DEVICE_TYPE, "Device type", UNSIGNED32, "ro", f"0x{device_type:08X}"),
        var(p.ERROR_REGISTER, "Error register", UNSIGNED8, "ro", "0", mappable=True),
        var(0x1008, "Manufacturer device name", UNSIGNED32, "const", "0"),
        Object(p.CONSUMER_HEARTBEAT_TIME, "Consumer heartbeat time",
               (Entry("Highest sub-index supported", UNSIGNED8, "const", "1"),
                Entry("Consumer heartbeat time 1", UNSIGNED32, "rw", "0")), ARRAY),
        var(p.PRODUCER_HEARTBEAT_TIME, "Producer heartbeat time", UNSIGNED16, "rw", "0"),
        Object(0x1018, "Identity object",
               (Entry("Highest sub-index supported", UNSIGNED8, "const", "4"),
                Entry("Vendor-ID", UNSIGNED32, "ro", vendor),
                Entry("Product code", UNSIGNED32, "ro", "0x00000402"),
                Entry("Revision number", UNSIGNED32, "ro", "0x00010000"),
                Entry("Serial number", UNSIGNED32, "ro", "0")), RECORD),
    ]


def mapping_entry(index: int, subindex: int, bits: int) -> int:
    return index << 16 | subindex << 8 | bits


def drive_objects(vendor: str = "0x00C0F1E7", factory_rpdos=None, factory_tpdos=None,
                  vendor_objects: tuple[Object, ...] = ()) -> list[Object]:
    """A CiA 402 servo drive with cyclic synchronous torque (mode 10); by default its factory
    mapping is the profile's usual one (RPDO 1 controlword, TPDO 1 statusword), not the link's."""
    rpdos = factory_rpdos if factory_rpdos is not None else {1: (mapping_entry(p.CONTROLWORD, 0, 16),)}
    tpdos = factory_tpdos if factory_tpdos is not None else {1: (mapping_entry(p.STATUSWORD, 0, 16),)}
    return (_communication(p.DEVICE_TYPE_DRIVE, vendor) + _pdo_objects(True, rpdos) + _pdo_objects(False, tpdos)
            + list(vendor_objects) + [
                var(p.ERROR_CODE, "Error code", UNSIGNED16, "ro", "0", mappable=True),
                var(p.CONTROLWORD, "Controlword", UNSIGNED16, "rww", "0", mappable=True),
                var(p.STATUSWORD, "Statusword", UNSIGNED16, "ro", "0", mappable=True),
                var(p.QUICK_STOP_OPTION, "Quick stop option code", INTEGER16, "rw", "2"),
                var(p.MODES_OF_OPERATION, "Modes of operation", INTEGER8, "rww", "0", mappable=True),
                var(p.MODES_OF_OPERATION_DISPLAY, "Modes of operation display", INTEGER8, "ro", "0", mappable=True),
                var(p.POSITION_ACTUAL, "Position actual value", INTEGER32, "ro", "0", mappable=True),
                var(p.VELOCITY_ACTUAL, "Velocity actual value", INTEGER32, "ro", "0", mappable=True),
                var(p.TARGET_TORQUE, "Target torque", INTEGER16, "rww", "0", mappable=True),
                var(p.RATED_TORQUE, "Motor rated torque", UNSIGNED32, "rw", "1000"),
                var(p.TORQUE_ACTUAL, "Torque actual value", INTEGER16, "ro", "0", mappable=True),
                var(0x6502, "Supported drive modes", UNSIGNED32, "ro", "0x00000200"),  # bit 9: cst
            ])


def amplifier_objects(vendor: str = "0x00C0F1E7") -> list[Object]:
    """A CiA 401 module with eight 16-bit analog inputs, TPDO 1 and 2 mapping four each."""
    inputs = Object(p.ANALOG_INPUT_16, "Read analog input 16-bit",
                    (Entry("Highest sub-index supported", UNSIGNED8, "const", "8"),)
                    + tuple(Entry(f"Analog input {k}", INTEGER16, "ro", "0", True) for k in range(1, 9)), ARRAY)
    factory = {1: tuple(mapping_entry(p.ANALOG_INPUT_16, k, 16) for k in range(1, 5)),
               2: tuple(mapping_entry(p.ANALOG_INPUT_16, k, 16) for k in range(5, 9))}
    return (_communication(p.DEVICE_TYPE_IO, vendor) + _pdo_objects(True, {}) + _pdo_objects(False, factory)
            + [inputs])


def _entry_lines(section: str, entry: Entry) -> list[str]:
    return [f"[{section}]", f"ParameterName={entry.name}", "ObjectType=0x7", f"DataType=0x{entry.data_type:04X}", f"AccessType={entry.access}",
              f"DefaultValue={entry.default}", f"PDOMapping={int(entry.mappable)}"]


def write(path: Path | str, objects: list[Object], product: str, vendor_name: str = "coflex") -> Path:
    """The EDS of ``objects`` at ``path``."""
    path = Path(path)
    mandatory = [o for o in objects if o.index in (0x1000, 0x1001, 0x1018)]
    optional = [o for o in objects if o not in mandatory and not 0x2000 <= o.index < 0x6000]
    manufacturer = [o for o in objects if 0x2000 <= o.index < 0x6000]
    lines = ["[FileInfo]", f"FileName={path.name}", "FileVersion=1", "FileRevision=0", "EDSVersion=4.0",
             f"Description={product} (coflex drive emulator)", "CreatedBy=coflex hil.cia402.eds", "",
             "[DeviceInfo]", f"VendorName={vendor_name}", f"ProductName={product}", "BaudRate_1000=1",
             "BaudRate_500=1", "BaudRate_250=1", "SimpleBootUpMaster=0", "SimpleBootUpSlave=1", "Granularity=8",
             "DynamicChannelsSupported=0", "GroupMessaging=0", "NrOfRXPDO=4", "NrOfTXPDO=4", "LSS_Supported=0", "",
             "[DummyUsage]", *(f"Dummy000{k}=0" for k in range(1, 8)), ""]
    for title, group in (("MandatoryObjects", mandatory), ("OptionalObjects", optional),
                         ("ManufacturerObjects", manufacturer)):
        lines += [f"[{title}]", f"SupportedObjects={len(group)}"]
        lines += [f"{k}=0x{o.index:04X}" for k, o in enumerate(group, start=1)] + [""]
    for o in sorted(objects, key=lambda o: o.index):
        section = f"{o.index:04X}"
        if o.kind == VAR:
            lines += _entry_lines(section, o.entries[0]) + [""]
            continue
        lines += [f"[{section}]", f"ParameterName={o.name}", f"ObjectType=0x{o.kind:X}",
                  f"SubNumber={len(o.entries)}", ""]
        for sub, entry in enumerate(o.entries):
            lines += _entry_lines(f"{section}sub{sub}", entry) + [""]
    path.write_text("\n".join(lines))
    return path


def main(out: str = str(Path(__file__).parent)) -> None:
    write(Path(out) / "drive.eds", drive_objects(), "CiA 402 servo drive, cyclic synchronous torque")
    write(Path(out) / "amplifier.eds", amplifier_objects(), "CiA 401 strain amplifier, 8 x 16-bit inputs")


if __name__ == "__main__":
    main(*sys.argv[1:])


# -- what a node's EDS offers (read by the master) -------------------------------------------------
CLASSIC_PDO_BITS = 64  # CiA 301: a PDO on classic CAN carries at most 8 bytes


@dataclass(frozen=True)
class PdoOffer:
    """One PDO a node's EDS has: its number (1..512), its communication and mapping records,
    the sub-indices its communication record has (sub 5, the event timer, is optional), how
    many entries its mapping takes, and whether the master can write them. A mapping that
    cannot be written is the EDS's default one, ``fixed``."""

    number: int
    communication: int
    mapping: int
    subindices: frozenset[int]
    slots: int
    dynamic: bool
    fixed: tuple[tuple[int, int, int], ...]  # (index, subindex, bits) of the default mapping
    default_cob_id: int
    configurable: bool  # COB-ID and transmission type writable
    event_timer_writable: bool

    @property
    def has_event_timer(self) -> bool:
        return 5 in self.subindices and self.event_timer_writable


@dataclass(frozen=True)
class NodeOffer:
    """What one node's object dictionary (its EDS) offers the link: its receive and transmit
    PDOs and its objects, looked up by index and sub-index."""

    od: canopen.ObjectDictionary
    rpdos: tuple[PdoOffer, ...]
    tpdos: tuple[PdoOffer, ...]

    def has(self, index: int, subindex: int | None = None) -> bool:
        if index not in self.od:
            return False
        entry = self.od[index]
        return subindex is None or isinstance(entry, ODVariable) or subindex in entry.subindices

    def variable(self, index: int, subindex: int = 0):
        """The object's ODVariable (None if the EDS has no such object)."""
        if not self.has(index, subindex):
            return None
        entry = self.od[index]
        return entry if isinstance(entry, ODVariable) else entry[subindex]

    def unmappable(self, index: int, subindex: int, receive: bool) -> str | None:
        """Why the object cannot go into a PDO of that direction (None: it can)."""
        var = self.variable(index, subindex)
        if var is None:
            return "not in its EDS"
        if not var.pdo_mappable:
            return "not PDO-mappable in its EDS (PDOMapping=0)"
        if receive and not var.writable:
            return f"not writable (AccessType={var.access_type}), so not in an RPDO"
        if not receive and not var.readable:
            return f"not readable (AccessType={var.access_type}), so not in a TPDO"
        if len(var) % 8 or len(var) > CLASSIC_PDO_BITS:
            return f"{len(var)} bits: not a whole number of bytes up to 64"
        return None


def read_offer(od: canopen.ObjectDictionary) -> NodeOffer:
    """The PDOs (1 to 512 per direction) and objects that a node's object dictionary, read from
    its EDS by the canopen library, offers."""
    return NodeOffer(od, _pdo_offers(od, p.RPDO_COMMUNICATION, p.RPDO_MAPPING),
                     _pdo_offers(od, p.TPDO_COMMUNICATION, p.TPDO_MAPPING))


def _pdo_offers(od, communication: int, mapping: int) -> tuple[PdoOffer, ...]:
    offers = []
    for n in range(512):
        if communication + n not in od or mapping + n not in od:
            continue
        comm, mapped = od[communication + n], od[mapping + n]
        subs = frozenset(comm.subindices)
        if not {1, 2} <= subs or 0 not in mapped.subindices:
            continue  # not a PDO the master can use: no COB-ID or transmission type, no mapping count
        slots = min(max(mapped.subindices), 64)
        entries = []
        for sub in range(1, min(int(mapped[0].default or 0), slots) + 1):
            value = int(mapped[sub].default or 0) if sub in mapped.subindices else 0
            entries.append((value >> 16, (value >> 8) & 0xFF, value & 0xFF))
        dynamic = mapped[0].writable and all(mapped[s].writable for s in mapped.subindices if 1 <= s <= slots)
        offers.append(PdoOffer(n + 1, communication + n, mapping + n, subs, slots, dynamic, tuple(entries),
                               int(comm[1].default or 0), comm[1].writable and comm[2].writable,
                               5 in subs and comm[5].writable))
    return tuple(offers)
