"""The CANopen objects the CiA 402 link uses, and the drive's state machine.

Object indices from CiA 301 (communication profile), CiA 402 (drives and motion control,
IEC 61800-7-201) and CiA 401 (generic I/O modules). Both sides use this module: the master
(:mod:`hil.cia402.master`) and the drive emulator (:mod:`hil.cia402.emulator`).
"""

from __future__ import annotations

import enum

# -- CiA 301 ---------------------------------------------------------------------------------
DEVICE_TYPE = 0x1000
ERROR_REGISTER = 0x1001
CONSUMER_HEARTBEAT_TIME = 0x1016  # sub k: (node id << 16) | time in ms
PRODUCER_HEARTBEAT_TIME = 0x1017  # ms
RPDO_COMMUNICATION, RPDO_MAPPING = 0x1400, 0x1600  # + n - 1 for RPDO n
TPDO_COMMUNICATION, TPDO_MAPPING = 0x1800, 0x1A00
SYNCHRONOUS = 1  # PDO transmission type: every SYNC

SYNC_COB_ID = 0x080
EMCY_BASE, TPDO_BASES, RPDO_BASES = 0x080, (0x180, 0x280, 0x380, 0x480), (0x200, 0x300, 0x400, 0x500)
SDO_TX_BASE, SDO_RX_BASE, HEARTBEAT_BASE = 0x580, 0x600, 0x700

# -- CiA 402 ---------------------------------------------------------------------------------
ERROR_CODE = 0x603F
CONTROLWORD = 0x6040
STATUSWORD = 0x6041
QUICK_STOP_OPTION = 0x605A
MODES_OF_OPERATION = 0x6060
MODES_OF_OPERATION_DISPLAY = 0x6061
POSITION_ACTUAL = 0x6064  # INTEGER32, position units (encoder counts here)
VELOCITY_ACTUAL = 0x606C  # INTEGER32, velocity units
TARGET_TORQUE = 0x6071  # INTEGER16, per mille of the rated torque
RATED_TORQUE = 0x6076  # UNSIGNED32, mN m
TORQUE_ACTUAL = 0x6077  # INTEGER16, per mille of the rated torque
SUPPORTED_DRIVE_MODES = 0x6502  # UNSIGNED32
CYCLIC_SYNCHRONOUS_TORQUE = 10  # modes of operation
CST_SUPPORTED = 1 << 9  # its bit in the supported drive modes

# -- CiA 401 ---------------------------------------------------------------------------------
ANALOG_INPUT_16 = 0x6401  # sub 1..8: INTEGER16
DEVICE_TYPE_DRIVE = 0x00020192  # CiA 402, servo drive (bit 17)
DEVICE_TYPE_IO = 0x00080191  # CiA 401, analog inputs (bit 19)

# -- what the loop exchanges every cycle -----------------------------------------------------
# (what, index, subindex, needed), in the order the master packs them into the PDOs a node's
# EDS offers (first fit, 64 bits per PDO); an object not needed is left out where it does not fit
DRIVE_INPUTS = (("position", POSITION_ACTUAL, 0, True), ("velocity", VELOCITY_ACTUAL, 0, True),
                ("status", STATUSWORD, 0, True), ("torque", TORQUE_ACTUAL, 0, False))
DRIVE_OUTPUTS = (("controlword", CONTROLWORD, 0, True), ("target", TARGET_TORQUE, 0, True))
AMPLIFIER_INPUTS = tuple(("gauge", ANALOG_INPUT_16, k, True) for k in range(1, 9))

# the PDOs that packing gives on nodes with four 64-bit PDOs per direction, as the testbed's
# (PDO number, ((index, subindex, bits), ...)); the bus budget uses this layout
DRIVE_RPDOS = ((1, ((CONTROLWORD, 0, 16), (TARGET_TORQUE, 0, 16))),)
DRIVE_TPDOS = ((1, ((POSITION_ACTUAL, 0, 32), (VELOCITY_ACTUAL, 0, 32))),
               (2, ((STATUSWORD, 0, 16), (TORQUE_ACTUAL, 0, 16))))
AMPLIFIER_TPDOS = ((1, tuple((ANALOG_INPUT_16, k, 16) for k in range(1, 5))),
                   (2, tuple((ANALOG_INPUT_16, k, 16) for k in range(5, 9))))


def pdo_bytes(entries) -> int:
    return sum(bits for _, _, bits in entries) // 8


# -- the CiA 402 state machine ---------------------------------------------------------------
class State(enum.Enum):
    NOT_READY_TO_SWITCH_ON = "not ready to switch on"
    SWITCH_ON_DISABLED = "switch on disabled"
    READY_TO_SWITCH_ON = "ready to switch on"
    SWITCHED_ON = "switched on"
    OPERATION_ENABLED = "operation enabled"
    QUICK_STOP_ACTIVE = "quick stop active"
    FAULT_REACTION_ACTIVE = "fault reaction active"
    FAULT = "fault"


# statusword bits 0-3, 5, 6 (mask, value) per state: CiA 402, table of the device states
_STATUS = {
    State.NOT_READY_TO_SWITCH_ON: (0x4F, 0x00),
    State.SWITCH_ON_DISABLED: (0x4F, 0x40),
    State.READY_TO_SWITCH_ON: (0x6F, 0x21),
    State.SWITCHED_ON: (0x6F, 0x23),
    State.OPERATION_ENABLED: (0x6F, 0x27),
    State.QUICK_STOP_ACTIVE: (0x6F, 0x07),
    State.FAULT_REACTION_ACTIVE: (0x4F, 0x0F),
    State.FAULT: (0x4F, 0x08),
}
VOLTAGE_ENABLED = 1 << 4
REMOTE = 1 << 9
TARGET_REACHED = 1 << 10


def state_of(statusword: int) -> State | None:
    """The device state a statusword reports (None for a pattern the profile does not define)."""
    for state, (mask, value) in _STATUS.items():
        if statusword & mask == value:
            return state
    return None


def statusword(state: State, remote: bool = True) -> int:
    """The statusword a drive in ``state`` reports (voltage enabled from ready to switch on on)."""
    word = _STATUS[state][1]
    if state in (State.READY_TO_SWITCH_ON, State.SWITCHED_ON, State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE):
        word |= VOLTAGE_ENABLED
    return word | (REMOTE if remote else 0)


class Command(enum.IntEnum):
    """Controlword commands (bits 0-3 and 7; halt and the mode bits clear)."""

    SHUTDOWN = 0x0006
    SWITCH_ON = 0x0007
    DISABLE_VOLTAGE = 0x0000
    QUICK_STOP = 0x0002
    DISABLE_OPERATION = 0x0007
    ENABLE_OPERATION = 0x000F
    FAULT_RESET = 0x0080


def command_of(controlword: int) -> Command | None:
    """The command a controlword carries (CiA 402's decoding, fault reset first)."""
    if controlword & 0x80:
        return Command.FAULT_RESET
    if controlword & 0x02 == 0:
        return Command.DISABLE_VOLTAGE
    if controlword & 0x06 == 0x02:
        return Command.QUICK_STOP
    if controlword & 0x07 == 0x06:
        return Command.SHUTDOWN
    if controlword & 0x0F == 0x07:
        return Command.SWITCH_ON  # also "disable operation" from operation enabled
    if controlword & 0x0F == 0x0F:
        return Command.ENABLE_OPERATION
    return None


def next_state(state: State, controlword: int) -> State:
    """The state after the drive receives ``controlword`` in ``state`` (CiA 402's transitions;
    a command not allowed in a state leaves it there). Quick stop active is left by disable
    voltage or enable operation; the drive itself moves on to switch on disabled once its quick
    stop has brought the torque to zero (:func:`after_quick_stop`)."""
    command = command_of(controlword)
    if state is State.FAULT:
        return State.SWITCH_ON_DISABLED if command is Command.FAULT_RESET else state
    if state in (State.NOT_READY_TO_SWITCH_ON, State.FAULT_REACTION_ACTIVE):
        return state
    if command is Command.DISABLE_VOLTAGE:
        return State.SWITCH_ON_DISABLED
    if state is State.QUICK_STOP_ACTIVE:
        return State.OPERATION_ENABLED if command is Command.ENABLE_OPERATION else state
    if command is Command.QUICK_STOP:
        return State.QUICK_STOP_ACTIVE if state is State.OPERATION_ENABLED else State.SWITCH_ON_DISABLED
    return _TRANSITIONS.get((state, command), state)


# the other commands' transitions (CiA 402's numbers 2-7)
_TRANSITIONS: dict[tuple[State, Command | None], State] = {
    (State.SWITCH_ON_DISABLED, Command.SHUTDOWN): State.READY_TO_SWITCH_ON,
    (State.READY_TO_SWITCH_ON, Command.SWITCH_ON): State.SWITCHED_ON,
    (State.READY_TO_SWITCH_ON, Command.ENABLE_OPERATION): State.OPERATION_ENABLED,  # 3 and 4 at once
    (State.SWITCHED_ON, Command.ENABLE_OPERATION): State.OPERATION_ENABLED,
    (State.SWITCHED_ON, Command.SHUTDOWN): State.READY_TO_SWITCH_ON,
    (State.OPERATION_ENABLED, Command.SWITCH_ON): State.SWITCHED_ON,
    (State.OPERATION_ENABLED, Command.SHUTDOWN): State.READY_TO_SWITCH_ON,
}


def after_quick_stop(state: State) -> State:
    """Where a drive goes once its quick stop has completed (quick stop option codes 1-4)."""
    return State.SWITCH_ON_DISABLED if state is State.QUICK_STOP_ACTIVE else state


# the controlwords that walk a drive from switch on disabled to operation enabled
ENABLE_SEQUENCE = (Command.SHUTDOWN, Command.SWITCH_ON, Command.ENABLE_OPERATION)


# EMCY error codes (CiA 301 / CiA 402) for the faults the emulator injects, by the DBC
# protocol's fault names where they have one
EMCY_CODES = {
    "overcurrent": 0x2310,  # continuous over-current
    "supply": 0x3220,  # DC link under-voltage
    "encoder": 0x7305,  # incremental sensor 1
    "watchdog": 0x8130,  # life guard / heartbeat error
    "stale_command": 0x8250,  # RPDO timeout
}
_ERROR_NAMES = {**{v: k for k, v in EMCY_CODES.items()}, 0x0000: "no error", 0x8100: "communication",
                0x8130: "heartbeat or life guard", 0x8210: "PDO too short", 0x8220: "PDO too long"}


def error_name(code: int) -> str:
    """A CiA 301 / 402 error code as words ("see the drive manual" for a vendor's own)."""
    return _ERROR_NAMES.get(code, "see the drive manual")
