"""The signal table of testbed.md: one interface for the plant FMU, the drives and the controller."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Signal:
    name: str
    unit: str
    description: str


TORQUES = tuple(Signal(f"tau_{n}", "N.m", f"joint {n} motor torque, positive on the body farther from "
                       "the arm's base") for n in range(1, 7))
ANGLES = tuple(Signal(f"theta_{n}", "rad", f"joint {n} encoder angle (farther body relative to nearer, "
                      "counter-clockwise positive)") for n in range(1, 7))
RATES = tuple(Signal(f"omega_{n}", "rad/s", f"joint {n} rate from the drive") for n in range(1, 7))
_GAUGE_BODIES = ("B1", "B1", "B2", "B2", "B5", "B5", "B4", "B4")
STRAINS = tuple(Signal(f"strain_{k}", "1", f"surface strain (h/2) kappa, gauge {k} on {body} at "
                       f"{'10' if k % 2 else '50'} % of the beam from its base-side end")
                for k, body in enumerate(_GAUGE_BODIES, start=1))
PAYLOAD_POSE = (
    Signal("payload_x", "m", "payload pose: x of the midpoint of joints 3 and 4"),
    Signal("payload_y", "m", "payload pose: y of the midpoint of joints 3 and 4"),
    Signal("payload_phi", "rad", "payload pose: angle of the vector from joint 4 to joint 3"),
)
PAYLOAD_RATE = (
    Signal("payload_vx", "m/s", "payload rate: dx/dt"),
    Signal("payload_vy", "m/s", "payload rate: dy/dt"),
    Signal("payload_omega", "rad/s", "payload rate: dphi/dt"),
)
SENSORS = ANGLES + RATES + STRAINS
PLANT_OUTPUTS = SENSORS + PAYLOAD_POSE + PAYLOAD_RATE
