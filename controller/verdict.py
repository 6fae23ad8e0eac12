"""Did a run track, or run away? One verdict for the direct loop, the co-simulation, the
sweeps and the HIL loop, from a run's time series alone."""

from __future__ import annotations

import numpy as np

from ..plant import testbed
from .config import DEFAULT_ADAPTATION_BOUNDS, ControllerConfig

# A run that went the whole way "ran away" (status ``ran_away``, not ``completed``) when its
# payload strayed farther from the desired pose than the circle's radius (PD, the worst loop
# that tracks, stays within 0.10 m), when a joint's torque stayed at the limit this long, or
# when an adapted parameter reached its bound (the projection holds it there: the adaptation
# has nothing left to give).
RUNAWAY_POSITION_ERROR = testbed.CIRCLE_RADIUS  # m
RUNAWAY_SATURATION_TIME = 0.5  # s


def runaway(time, payload_pose, desired_pose, tau, a_hat, torque_limit: float | None = None,
            adaptation_bounds=DEFAULT_ADAPTATION_BOUNDS) -> dict | None:
    """Why and when a run ran away ({"reason", "time"}, see RUNAWAY_POSITION_ERROR), or None.

    ``torque_limit`` None: the controller's default; ``adaptation_bounds`` None: unbounded."""
    t = np.asarray(time, dtype=float)
    found: list[tuple[float, str]] = []
    error = np.asarray(payload_pose)[:, :2] - np.asarray(desired_pose)[:, :2]
    distance = np.hypot(error[:, 0], error[:, 1])
    off = np.flatnonzero(distance > RUNAWAY_POSITION_ERROR)
    if off.size:
        k = off[0]
        found.append((t[k], f"the payload {1e3 * distance[k]:.0f} mm from its desired position (limit "
                            f"{1e3 * RUNAWAY_POSITION_ERROR:.0f} mm)"))
    limit = ControllerConfig().torque_limit if torque_limit is None else torque_limit
    tau = np.abs(np.asarray(tau, dtype=float))
    if len(t) > 1:
        period = float(np.median(np.diff(t)))
        needed = max(1, round(RUNAWAY_SATURATION_TIME / period))
        for joint in range(tau.shape[1]):
            saturated = np.concatenate(([0], (tau[:, joint] >= limit * (1 - 1e-9)).astype(np.int8), [0]))
            edges = np.flatnonzero(np.diff(saturated))
            for start, stop in zip(edges[::2], edges[1::2]):
                if stop - start >= needed:
                    found.append((t[start + needed - 1], f"tau_{joint + 1} at its {limit:g} N m limit for "
                                                         f"{RUNAWAY_SATURATION_TIME:g} s"))
                    break
    if adaptation_bounds is not None:
        names = ("m_hat", "c_x_hat", "c_y_hat", "J_zz_hat")
        a_hat = np.asarray(a_hat, dtype=float)
        for i, (low, high) in enumerate(adaptation_bounds):
            for bound in (low, high):  # m >= 0 and J_zz >= 0 are plausibility, not a runaway
                at = np.flatnonzero(np.abs(a_hat[:, i] - bound) <= 1e-9 * abs(bound))
                if bound != 0.0 and at.size:
                    found.append((t[at[0]], f"{names[i]} at its bound {bound:g}"))
    if not found:
        return None
    when, reason = min(found)
    return {"reason": reason, "time": float(when)}


__all__ = ["RUNAWAY_POSITION_ERROR", "RUNAWAY_SATURATION_TIME", "runaway"]
