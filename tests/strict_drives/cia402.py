"""A strict CiA 402 servo drive (cyclic synchronous torque only) on the CiA 301 core.

Power state machine (CiA 402), driven by the controlword 0x6040 (bits 7, 3, 2, 1, 0):

    shutdown 0xxx x110: switch on disabled -> ready to switch on (2), switched on -> ready
        to switch on (6), operation enabled -> ready to switch on (8)
    switch on 0xxx 0111: ready to switch on -> switched on (3); in operation enabled it is
        "disable operation": -> switched on (5)
    enable operation 0xxx 1111: switched on -> operation enabled (4); ready to switch on ->
        switched on -> operation enabled (3 + 4); quick stop active -> operation enabled (16,
        only with a quick stop option code 5..8)
    disable voltage 0xxx xx0x: ready to switch on / switched on / operation enabled / quick
        stop active -> switch on disabled (7, 10, 9, 12)
    quick stop 0xxx x01x: ready to switch on / switched on -> switch on disabled (7, 10);
        operation enabled -> quick stop active (11), which with the quick stop option code
        0x605A 0..4 (default 2) goes on at once to switch on disabled (12: in torque mode the
        stop is the torque's removal), with 5..8 stays until disable voltage or enable
        operation
    fault reset: the 0 -> 1 edge of bit 7, fault -> switch on disabled (15), only when no
        fault cause is present any more; with bit 7 set no other command is taken
    a fault: any state -> fault reaction active (13) -> fault (14) at once (torque off)

Statusword 0x6041 (bits 0..6, plus bit 9 remote, bit 12 "target torque followed" in
operation enabled in mode 10): not ready to switch on 0x0000, switch on disabled 0x0240,
ready to switch on 0x0231, switched on 0x0233, operation enabled 0x0237 (0x1237 in mode 10),
quick stop active 0x0217, fault reaction active 0x021F, fault 0x0208.

Modes: 0x6502 = 0x00000200 (cyclic synchronous torque only); 0x6060 accepts 0 (no mode)
and 10, other values abort 0x06090030; 0x6061 follows 0x6060 at once. The target torque
0x6071 (INTEGER16, per mille of the motor rated torque 0x6076 in mN m) is applied only in
operation enabled and mode 10, otherwise the torque is 0. 0x6077 is the torque applied, in
the same unit. 0x6076 cannot be written in operation enabled (0x08000022).

Faults: a heartbeat consumer timeout (in any NMT and any CiA 402 state) performs the abort
connection option code 0x6007 (default 1: fault, 0x603F = 0x8130; 2: disable voltage; 3:
quick stop; 0: no action), then EMCY 0x8130. Entering NMT stopped, or an NMT reset
communication, while in operation enabled or quick stop active performs the same option
with the code 0x8100. A plant failure is an encoder fault (0x7305), which stays. 0x603F is
cleared by a successful fault reset, with EMCY 0x0000.
"""

from __future__ import annotations

import math

from . import core

NRTSO = "not ready to switch on"
SOD = "switch on disabled"
RTSO = "ready to switch on"
SO = "switched on"
OE = "operation enabled"
QSA = "quick stop active"
FRA = "fault reaction active"
FAULT = "fault"

STATUSWORD = {NRTSO: 0x0000, SOD: 0x0040, RTSO: 0x0031, SO: 0x0033, OE: 0x0037, QSA: 0x0017, FRA: 0x001F,
              FAULT: 0x0008}
CST = 10
EMCY_COMMUNICATION = 0x8100
EMCY_ENCODER = 0x7305
REQUIRED = (0x603F, 0x6040, 0x6041, 0x6060, 0x6061, 0x6064, 0x606C, 0x6071, 0x6076, 0x6077, 0x6502)


def _clamp(value: float, low: int, high: int) -> int:
    return int(min(max(value, low), high))


def command(controlword: int) -> str:
    """The CiA 402 command a controlword codes (bit 7 clear)."""
    if not controlword & 0x02:
        return "disable voltage"
    if not controlword & 0x04:
        return "quick stop"
    if not controlword & 0x01:
        return "shutdown"
    return "enable operation" if controlword & 0x08 else "switch on"


class Cia402Drive(core.Node):
    kind = "drive"
    plant_objects = frozenset({(0x6064, 0), (0x606C, 0)})

    def __init__(self, node_id: int, eds_path, send, clock, joint: int, counts_per_rev: int,
                 velocity_unit: float, actuate):
        super().__init__(node_id, eds_path, send, clock)
        missing = [f"0x{i:04X}" for i in REQUIRED if i not in self.od]
        if missing:
            raise ValueError(f"{eds_path}: a CiA 402 drive needs {', '.join(missing)}")
        self.joint = joint
        self.counts_per_rev = counts_per_rev
        self.velocity_unit = velocity_unit
        self._actuate = actuate
        self.state = NRTSO
        self.applied_nm = 0.0
        self.plant_failed = False
        self._previous_controlword = 0
        self._sample: tuple[float, float] | None = None
        self.transitions: list[tuple[str, str]] = []

    # -- resets -----------------------------------------------------------------------------------
    def application_reset(self) -> None:
        self.state = NRTSO
        self._previous_controlword = 0
        if self._sample is not None:
            self.take_sample(*self._sample)  # the encoder is read again at once
        self._set_state(SOD)  # transition 1, after the drive's own initialisation
        if self.plant_failed:
            self.causes.add(("plant",))
            self._fault(EMCY_ENCODER)
            self.errors[EMCY_ENCODER] = 0x00
            self._update_error_register()

    def before_reset(self, application: bool) -> None:
        if not application and self.state in (OE, QSA):
            self._abort_connection(EMCY_COMMUNICATION)

    def before_stopped(self) -> None:
        if self.state in (OE, QSA):
            self._abort_connection(EMCY_COMMUNICATION)

    def _abort_connection(self, code: int) -> None:
        self.communication_error(code)
        self.raise_error(code, 0x10)

    # -- faults ------------------------------------------------------------------------------------
    def communication_error(self, code: int) -> None:
        option = self.od.get(0x6007) if 0x6007 in self.od else 1
        if option == 1:
            self._fault(code)
        elif option == 2:
            self._command("disable voltage")
        elif option == 3:
            self._command("quick stop")

    def error_latched(self, code: int) -> bool:
        return self.state in (FRA, FAULT)

    def _fault(self, code: int) -> None:
        self.od.set(0x603F, 0, code)
        self._set_state(FRA)  # 13: the torque is removed
        self._set_state(FAULT)  # 14

    def plant_failure(self) -> None:
        self.plant_failed = True
        self.causes.add(("plant",))
        self._fault(EMCY_ENCODER)
        self.raise_error(EMCY_ENCODER, 0x00)

    # -- dictionary --------------------------------------------------------------------------------
    def validate(self, var, value) -> None:
        super().validate(var, value)
        if var.index == 0x6060 and value not in (0, CST):
            raise core.SdoAbort(core.ABORT_VALUE, f"mode {value} not supported")
        if var.index == 0x6076 and self.state == OE:
            raise core.SdoAbort(core.ABORT_DEVICE_STATE, "rated torque in operation enabled")

    def written(self, var, old) -> None:
        super().written(var, old)
        if var.index == 0x6040:
            self._controlword(var.value)
        elif var.index == 0x6060:
            self.od.set(0x6061, 0, var.value)
            self._update()
        elif var.index in (0x6071, 0x6076):
            self._update()

    # -- state machine ----------------------------------------------------------------------------
    def _controlword(self, controlword: int) -> None:
        previous, self._previous_controlword = self._previous_controlword, controlword
        if self.state == FAULT:
            if controlword & 0x80 and not previous & 0x80 and not self.causes:
                self._fault_reset()
            return
        if self.state in (NRTSO, FRA) or controlword & 0x80:
            return
        self._command(command(controlword))

    def _command(self, name: str) -> None:
        state = self.state
        if state == SOD:
            if name == "shutdown":
                self._set_state(RTSO)  # 2
        elif state == RTSO:
            if name == "switch on":
                self._set_state(SO)  # 3
            elif name == "enable operation":
                self._set_state(SO)  # 3
                self._set_state(OE)  # 4
            elif name in ("disable voltage", "quick stop"):
                self._set_state(SOD)  # 7
        elif state == SO:
            if name == "enable operation":
                self._set_state(OE)  # 4
            elif name == "shutdown":
                self._set_state(RTSO)  # 6
            elif name in ("disable voltage", "quick stop"):
                self._set_state(SOD)  # 10
        elif state == OE:
            if name == "switch on":
                self._set_state(SO)  # 5 (disable operation)
            elif name == "shutdown":
                self._set_state(RTSO)  # 8
            elif name == "disable voltage":
                self._set_state(SOD)  # 9
            elif name == "quick stop":
                self._set_state(QSA)  # 11
                option = self.od.get(0x605A) if 0x605A in self.od else 2
                if option <= 4:
                    self._set_state(SOD)  # 12, the stop being complete
        elif state == QSA:
            if name == "disable voltage":
                self._set_state(SOD)  # 12
            elif name == "enable operation":
                option = self.od.get(0x605A) if 0x605A in self.od else 2
                if 5 <= option <= 8:
                    self._set_state(OE)  # 16

    def _fault_reset(self) -> None:
        self._set_state(SOD)  # 15
        self.od.set(0x603F, 0, 0)
        had_errors = bool(self.errors)
        self.errors.clear()
        self._update_error_register()
        if had_errors:
            self.emcy(core.EMCY_RESET)

    def _set_state(self, state: str) -> None:
        if state != self.state:
            self.transitions.append((self.state, state))
        self.state = state
        self._update()

    def _update(self) -> None:
        """Torque applied, 0x6077 and the statusword from the state, the mode and the target."""
        rated = self.od.get(0x6076) or 1
        mode = self.od.get(0x6061)
        if self.state == OE and mode == CST:
            self.applied_nm = float(self._actuate(self.od.get(0x6071) * rated / 1e6))
        else:
            self.applied_nm = 0.0
        self.od.set(0x6077, 0, _clamp(round(self.applied_nm * 1e6 / rated), -0x8000, 0x7FFF))
        statusword = STATUSWORD[self.state]
        if self.state != NRTSO:
            statusword |= 0x0200
        if self.state == OE and mode == CST:
            statusword |= 0x1000
        self.od.set(0x6041, 0, statusword)

    # -- the plant's sample ----------------------------------------------------------------------
    def take_sample(self, theta: float, omega: float) -> None:
        self._sample = (theta, omega)
        counts = round(theta / (2.0 * math.pi) * self.counts_per_rev)
        self.od.set(0x6064, 0, _clamp(counts, -0x80000000, 0x7FFFFFFF))
        self.od.set(0x606C, 0, _clamp(round(omega / self.velocity_unit), -0x80000000, 0x7FFFFFFF))


__all__ = ["Cia402Drive", "command", "NRTSO", "SOD", "RTSO", "SO", "OE", "QSA", "FRA", "FAULT"]
