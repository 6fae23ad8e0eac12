"""A strict CiA 401 analog-input module: a strain-gauge amplifier with eight 16-bit inputs.

0x6401 sub 1..8 (INTEGER16, read-only, mappable) are gauges 1..8, ``round(strain /
strain_per_count)`` saturated at -32768 / 32767. No RPDO at all. Event-driven TPDOs that
carry analog inputs are sent only while the analog input global interrupt enable 0x6423 is
TRUE (CiA 401; FALSE by default); synchronous TPDOs are not affected by it. A heartbeat
consumer timeout: EMCY 0x8130 with error register bit 4, cleared (EMCY 0x0000) when the
heartbeat comes back or the entry is disarmed.
"""

from __future__ import annotations

from . import core

REQUIRED = (0x6401,)


class Cia401AnalogInputs(core.Node):
    kind = "amplifier"

    def __init__(self, node_id: int, eds_path, send, clock, strain_per_count: float):
        super().__init__(node_id, eds_path, send, clock)
        if 0x6401 not in self.od:
            raise ValueError(f"{eds_path}: a CiA 401 analog-input module needs 0x6401")
        self.inputs = sorted(sub for sub in self.od.objects[0x6401].subs if sub)
        self.plant_objects = frozenset((0x6401, sub) for sub in self.inputs)
        self.strain_per_count = strain_per_count
        self._sample = None

    def application_reset(self) -> None:
        if self._sample is not None:
            self.take_sample(self._sample)

    def event_allowed(self, pdo: core.Pdo) -> bool:
        if any(index == 0x6401 for index, _, _ in pdo.entries):
            return 0x6423 not in self.od or bool(self.od.get(0x6423))
        return True

    def take_sample(self, strain) -> None:
        self._sample = strain
        for sub in self.inputs:
            if sub <= len(strain):
                counts = round(float(strain[sub - 1]) / self.strain_per_count)
                self.od.set(0x6401, sub, int(min(max(counts, -0x8000), 0x7FFF)))


__all__ = ["Cia401AnalogInputs"]
