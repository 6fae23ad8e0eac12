"""Electronic data sheets (CiA 306 EDS) for the emulated nodes, written from the standard's
objects: a CiA 402 servo drive and a CiA 401 analog input module.

The shipped files (``hil/cia402/drive.eds``, ``amplifier.eds``) are this module's output
(``python -m coflex.hil.cia402.eds``); a test writes a drive of another vendor (other
manufacturer-specific objects, another factory PDO mapping) to show that the link works from
the bus description alone.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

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
