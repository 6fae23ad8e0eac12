"""The strict device set's EDS files (CiA 306), written from CiA 301 / 402 / 401 objects.

``python -m tests.strict_drives.eds_gen`` rewrites ``drive_2pdo.eds``, ``drive_8pdo.eds`` and
``amplifier.eds`` beside this file; a test checks the files are this module's output.

Drives (CiA 402 servo drive, device type 0x00020192): n RPDOs and n TPDOs (n = 2 or 8). The
RPDO communication records 0x1400.. have sub-indices 0..2 only (COB-ID, transmission type: no
inhibit time, no event timer, CiA 301 makes both optional), the TPDO ones 0..3 (with the
inhibit time, no event timer). Factory mapping as CiA 402's predefined set: RPDO 1 controlword,
RPDO 2 controlword + modes of operation, TPDO 1 statusword, TPDO 2 statusword + modes of
operation display, all event-driven (255); the other PDOs invalid and empty. Dummy mapping
(data types 0x0002..0x0007) is allowed in RPDOs.

Amplifier (CiA 401, analog inputs only, device type 0x00040191): no RPDO at all, 4 TPDOs with
CiA 401's predefined mapping: TPDO 1 (digital inputs: there are none) invalid, TPDO 2 analog
inputs 1-4, TPDO 3 analog inputs 5-8 (both event-driven, which CiA 401 gates with the global
interrupt enable 0x6423, FALSE by default), TPDO 4 invalid.
"""

from __future__ import annotations

from pathlib import Path

from . import od

HERE = Path(__file__).resolve().parent
RATED_TORQUE_MNM = 2000
VENDOR_ID = 0x5354524B  # "STRK": a test double, not a real vendor's product
DRIVE_PRODUCT = {2: 0x00000402, 8: 0x00000408}
AMPLIFIER_PRODUCT = 0x00000401

RO, RW, CONST, RWW = "ro", "rw", "const", "rww"


def _var(name, data_type, access, default, mapping=False, low=None, high=None):
    return {"name": name, "type": data_type, "access": access, "default": default, "mapping": mapping,
            "low": low, "high": high}


def _comm_objects(device_name: str, device_type: int, product: int) -> dict[int, tuple]:
    """CiA 301 communication objects shared by every node. Each entry: (name, object type, subs)."""
    U8, U16, U32 = od.UNSIGNED8, od.UNSIGNED16, od.UNSIGNED32
    return {
        0x1000: ("Device type", od.VAR, {0: _var("Device type", U32, RO, f"0x{device_type:08X}")}),
        0x1001: ("Error register", od.VAR, {0: _var("Error register", U8, RO, "0x00", mapping=True)}),
        0x1003: ("Pre-defined error field", od.ARRAY, {
            0: _var("Number of errors", U8, RW, "0"),
            **{i: _var(f"Standard error field {i}", U32, RO, "0x00000000") for i in range(1, 5)}}),
        0x1005: ("COB-ID SYNC", od.VAR, {0: _var("COB-ID SYNC", U32, RW, "0x00000080")}),
        0x1008: ("Manufacturer device name", od.VAR,
                 {0: _var("Manufacturer device name", od.VISIBLE_STRING, CONST, device_name)}),
        0x100A: ("Manufacturer software version", od.VAR, {0: _var("Manufacturer software version",
                                                                    od.VISIBLE_STRING, CONST, "strict 1.0")}),
        0x1014: ("COB-ID EMCY", od.VAR, {0: _var("COB-ID EMCY", U32, RW, "$NODEID+0x80")}),
        0x1016: ("Consumer heartbeat time", od.ARRAY, {
            0: _var("Highest sub-index supported", U8, CONST, "2"),
            1: _var("Consumer heartbeat time 1", U32, RW, "0x00000000"),
            2: _var("Consumer heartbeat time 2", U32, RW, "0x00000000")}),
        0x1017: ("Producer heartbeat time", od.VAR, {0: _var("Producer heartbeat time", U16, RW, "0")}),
        0x1018: ("Identity object", od.RECORD, {
            0: _var("Highest sub-index supported", U8, CONST, "4"),
            1: _var("Vendor-ID", U32, RO, f"0x{VENDOR_ID:08X}"),
            2: _var("Product code", U32, RO, f"0x{product:08X}"),
            3: _var("Revision number", U32, RO, "0x00010000"),
            4: _var("Serial number", U32, RO, "0x00000000")}),
        0x1029: ("Error behavior", od.ARRAY, {
            0: _var("Highest sub-index supported", U8, CONST, "1"),
            1: _var("Communication error", U8, RW, "0x00", low="0x00", high="0x02")}),
    }


def _pdo_objects(kind: str, count: int, factory: dict[int, tuple[str, list[int], int]]) -> dict[int, tuple]:
    """PDO communication and mapping records. ``factory``: PDO number -> (COB-ID text,
    mapping entries, transmission type); numbers not in it are invalid and empty."""
    U8, U16, U32 = od.UNSIGNED8, od.UNSIGNED16, od.UNSIGNED32
    base_cob = {"R": [0x200, 0x300, 0x400, 0x500], "T": [0x180, 0x280, 0x380, 0x480]}[kind]
    comm, mapping, label = (0x1400, 0x1600, "RPDO") if kind == "R" else (0x1800, 0x1A00, "TPDO")
    objects = {}
    for n in range(count):
        if n + 1 in factory:
            cob, entries, transmission = factory[n + 1]
        else:
            cob = f"$NODEID+0x{0x80000000 + base_cob[n]:08X}" if n < 4 else "0x80000000"
            entries, transmission = [], 255
        subs = {0: _var("Highest sub-index supported", U8, CONST, "2" if kind == "R" else "3"),
                1: _var(f"COB-ID used by {label}", U32, RW, cob),
                2: _var("Transmission type", U8, RW, str(transmission))}
        if kind == "T":
            subs[3] = _var("Inhibit time", U16, RW, "0")
        objects[comm + n] = (f"{label} communication parameter {n + 1}", od.RECORD, subs)
        msubs = {0: _var("Number of mapped objects", U8, RW, str(len(entries)))}
        for i in range(1, 9):
            value = entries[i - 1] if i <= len(entries) else 0
            msubs[i] = _var(f"Mapped object {i}", U32, RW, f"0x{value:08X}")
        objects[mapping + n] = (f"{label} mapping parameter {n + 1}", od.RECORD, msubs)
    return objects


def drive_objects(pdos: int) -> dict[int, tuple]:
    I8, I16, I32, U16, U32 = od.INTEGER8, od.INTEGER16, od.INTEGER32, od.UNSIGNED16, od.UNSIGNED32
    objects = _comm_objects(f"strict CiA 402 servo drive, {pdos} RPDOs / {pdos} TPDOs", 0x00020192,
                            DRIVE_PRODUCT[pdos])
    objects.update(_pdo_objects("R", pdos, {1: ("$NODEID+0x200", [0x60400010], 255),
                                            2: ("$NODEID+0x300", [0x60400010, 0x60600008], 255)}))
    objects.update(_pdo_objects("T", pdos, {1: ("$NODEID+0x180", [0x60410010], 255),
                                            2: ("$NODEID+0x280", [0x60410010, 0x60610008], 255)}))

    def single(name, data_type, access, default, mapping=False, low=None, high=None):
        return (name, od.VAR, {0: _var(name, data_type, access, default, mapping, low, high)})

    objects.update({
        0x6007: single("Abort connection option code", I16, RW, "1", low="0", high="3"),
        0x603F: single("Error code", U16, RO, "0x0000", mapping=True),
        0x6040: single("Controlword", U16, RWW, "0x0000", mapping=True),
        0x6041: single("Statusword", U16, RO, "0x0000", mapping=True),
        0x605A: single("Quick stop option code", I16, RW, "2", low="0", high="8"),
        0x6060: single("Modes of operation", I8, RWW, "0", mapping=True),
        0x6061: single("Modes of operation display", I8, RO, "0", mapping=True),
        0x6064: single("Position actual value", I32, RO, "0", mapping=True),
        0x606C: single("Velocity actual value", I32, RO, "0", mapping=True),
        0x6071: single("Target torque", I16, RWW, "0", mapping=True),
        0x6076: single("Motor rated torque", U32, RW, str(RATED_TORQUE_MNM), low="1"),
        0x6077: single("Torque actual value", I16, RO, "0", mapping=True),
        0x6502: single("Supported drive modes", U32, RO, "0x00000200"),
    })
    return dict(sorted(objects.items()))


def amplifier_objects() -> dict[int, tuple]:
    objects = _comm_objects("strict CiA 401 strain-gauge amplifier, 8 analog inputs", 0x00040191,
                            AMPLIFIER_PRODUCT)
    inputs = [0x64010010 + 0x100 * g for g in range(1, 9)]
    objects.update(_pdo_objects("T", 4, {2: ("$NODEID+0x280", inputs[:4], 255),
                                         3: ("$NODEID+0x380", inputs[4:], 255)}))
    objects[0x6401] = ("Read analog input 16-bit", od.ARRAY, {
        0: _var("Highest sub-index supported", od.UNSIGNED8, CONST, "8"),
        **{i: _var(f"Analog input {i}", od.INTEGER16, RO, "0", mapping=True) for i in range(1, 9)}})
    objects[0x6423] = ("Analog input global interrupt enable", od.VAR, {
        0: _var("Analog input global interrupt enable", od.BOOLEAN, RW, "0")})
    return dict(sorted(objects.items()))


def render(objects: dict[int, tuple], file_name: str, description: str, product_name: str, product: int,
           rx: int, tx: int, dummies: bool) -> str:
    lines = ["[FileInfo]", f"FileName={file_name}", "FileVersion=1", "FileRevision=0", "EDSVersion=4.0",
             f"Description={description}", "CreationTime=12:00PM", "CreationDate=01-01-2025",
             "CreatedBy=coflex tests/strict_drives/eds_gen.py", "ModificationTime=12:00PM",
             "ModificationDate=01-01-2025", "ModifiedBy=coflex tests/strict_drives/eds_gen.py", "",
             "[DeviceInfo]", "VendorName=coflex strict test double", f"VendorNumber=0x{VENDOR_ID:08X}",
             f"ProductName={product_name}", f"ProductNumber=0x{product:08X}", "RevisionNumber=0x00010000",
             f"OrderCode=STRICT-{product:04X}"]
    lines += [f"BaudRate_{rate}={1 if rate in (125, 250, 500, 1000) else 0}"
              for rate in (10, 20, 50, 125, 250, 500, 800, 1000)]
    lines += ["SimpleBootUpMaster=0", "SimpleBootUpSlave=1", "Granularity=8", "DynamicChannelsSupported=0",
              "GroupMessaging=0", f"NrOfRXPDO={rx}", f"NrOfTXPDO={tx}", "LSS_Supported=0", "",
              "[DummyUsage]"]
    lines += [f"Dummy{t:04X}={1 if dummies and t >= 2 else 0}" for t in range(1, 8)]
    lines += ["", "[Comments]", "Lines=1",
              "Line1=Written from CiA 301/402/401 for coflex's master tests.", ""]
    mandatory = [i for i in objects if i in (0x1000, 0x1001, 0x1018)]
    optional = [i for i in objects if i not in mandatory and (0x1000 <= i <= 0x1FFF or i >= 0x6000)]
    manufacturer = [i for i in objects if 0x2000 <= i <= 0x5FFF]
    for title, indices in (("MandatoryObjects", mandatory), ("OptionalObjects", optional),
                           ("ManufacturerObjects", manufacturer)):
        lines += [f"[{title}]", f"SupportedObjects={len(indices)}"]
        lines += [f"{n}=0x{index:04X}" for n, index in enumerate(indices, 1)]
        lines.append("")
    for index, (name, object_type, subs) in objects.items():
        lines += [f"[{index:04X}]", f"ParameterName={name}", f"ObjectType=0x{object_type:X}"]
        if object_type == od.VAR:
            lines += _var_lines(subs[0])
        else:
            lines.append(f"SubNumber={len(subs)}")
            lines.append("")
            for sub, var in subs.items():
                lines += [f"[{index:04X}sub{sub:X}]", f"ParameterName={var['name']}", "ObjectType=0x7"]
                lines += _var_lines(var)
                lines.append("")
            continue
        lines.append("")
    return "\r\n".join(lines).rstrip("\r\n") + "\r\n"


def _var_lines(var: dict) -> list[str]:
    lines = [f"DataType=0x{var['type']:04X}", f"AccessType={var['access']}"]
    if var["low"] is not None:
        lines.append(f"LowLimit={var['low']}")
    if var["high"] is not None:
        lines.append(f"HighLimit={var['high']}")
    lines += [f"DefaultValue={var['default']}", f"PDOMapping={1 if var['mapping'] else 0}"]
    return lines


def files() -> dict[str, str]:
    """File name -> text of every EDS file of the set."""
    out = {}
    for pdos in (2, 8):
        name = f"drive_{pdos}pdo.eds"
        out[name] = render(drive_objects(pdos), name,
                           f"Strict CiA 402 servo drive, {pdos} RPDOs and {pdos} TPDOs",
                           f"Strict CiA 402 drive {pdos}/{pdos}", DRIVE_PRODUCT[pdos], pdos, pdos, True)
    out["amplifier.eds"] = render(amplifier_objects(), "amplifier.eds",
                                  "Strict CiA 401 strain-gauge amplifier, 8 analog inputs, TPDOs only",
                                  "Strict CiA 401 analog input module", AMPLIFIER_PRODUCT, 0, 4, False)
    return out


def write(directory: Path = HERE) -> None:
    for name, text in files().items():
        (directory / name).write_bytes(text.encode("latin-1"))


if __name__ == "__main__":
    write()
