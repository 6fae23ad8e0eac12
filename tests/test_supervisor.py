"""The safety envelope and the braking stop (hil.supervisor) on the direct loop: each limit,
provoked, is named at the cycle the run's own signals first leave it (computed here from the
recorded series, independently of the supervisor's bookkeeping); the braking stop brings the
chain to rest in less time and travel than torque-off, within the torque limit, and the
chain's energy never rises under it (collocated rate feedback is passive)."""

from __future__ import annotations

import numpy as np
import pytest
from coflex.controller import Controller, Measurements
from coflex.hil.supervisor import BrakingStop, Envelope, Supervisor
from coflex.plant import ActuatorModel, Plant, default_parameters

from coflex.closed_loop import scenario_config

PERIOD = 0.002


def supervised(scenario: str, envelope: Envelope, cycles: int, flip: int | None = None, **config):
    """The testbed setting's loop (sensed, the testbed's actuators) under a supervisor; ``flip``:
    a joint (1..6) whose drive applies its torque with the wrong sign. Returns the breach and
    the series up to it."""
    plant = Plant(default_parameters(), ActuatorModel.testbed())
    controller = Controller(scenario_config(scenario, **config))
    supervisor = Supervisor(envelope)
    rows = []
    for k in range(cycles):
        out = plant.outputs()
        command = controller.step(Measurements(out.theta, out.omega, out.strain, out.payload_pose, out.payload_rate))
        rows.append((out.theta, out.omega, out.strain, command.estimated_pose, command.desired_pose, command.tau,
                     command.a_hat))
        breach = supervisor.check(k, k * PERIOD, *rows[-1])
        if breach is not None:
            return breach, rows
        tau = command.tau.copy()
        if flip is not None:
            tau[flip - 1] = -tau[flip - 1]
        plant.step(PERIOD, tau)
    return None, rows


def first(condition) -> int:
    hits = np.flatnonzero(condition)
    assert hits.size, "the run never left the limit"
    return int(hits[0])


@pytest.mark.parametrize("limit, changes, scenario, config", [
    ("tracking_error", {"tracking_error_limit": 0.004}, "fixed", {}),
    ("joint_rate", {"joint_rate_limit": 0.3}, "fixed", {}),
    ("strain", {"strain_limit": 1e-4}, "fixed", {}),
    ("mass_estimate", {"mass_estimate_range": (0.0, 20.0)}, "adaptive", {}),
    ("torque_saturation", {"torque_limit": 0.5, "saturation_cycles": 50}, "fixed", {"torque_limit": 0.5}),
])
def test_each_limit_is_named_at_the_cycle_the_run_leaves_it(limit, changes, scenario, config):
    breach, rows = supervised(scenario, Envelope(**changes), 3000, **config)
    assert breach is not None and breach.limit == limit
    theta, omega, strain, estimated, desired, tau, a_hat = (np.array(series) for series in zip(*rows))
    if limit == "tracking_error":
        expected = first(np.hypot(*(estimated[:, :2] - desired[:, :2]).T) > 0.004)
    elif limit == "joint_rate":
        expected = first(np.abs(omega).max(axis=1) > 0.3)
    elif limit == "strain":
        expected = first(np.abs(strain).max(axis=1) > 1e-4)
    elif limit == "mass_estimate":
        expected = first(a_hat[:, 0] > 20.0)
    else:
        saturated = (np.abs(tau) >= 0.5 * (1 - 1e-9)).astype(int)
        run = np.zeros(6, dtype=int)
        counts = []
        for row in saturated:
            run = np.where(row, run + 1, 0)
            counts.append(run.max())
        expected = first(np.array(counts) >= 50)
    assert breach.cycle == expected
    assert limit in breach.text() and f"cycle {expected}" in breach.text()


def test_a_drive_whose_torque_sign_is_inverted_leaves_the_envelope_soon():
    """Joint 2's drive inverted from the start: the default envelope is left within 1.5 s (its
    joint rate passes 3 rad/s at 1.06 s), while the healthy loop stays inside it for 4 s."""
    breach, _ = supervised("fixed", Envelope(), 1000, flip=2)
    assert breach is not None and breach.cycle < 750, breach
    healthy, _ = supervised("fixed", Envelope(), 2000)
    assert healthy is None


def stop_from_motion(style: str, stop: BrakingStop | None = None, seconds: float = 6.0):
    """The fixed scenario for 4 s (the payload moving at about 0.2 m/s), then the stop: braking
    torques, or none. Returns (time to rest, payload travel, energies, torques)."""
    stop = BrakingStop() if stop is None else stop
    plant = Plant(default_parameters(), ActuatorModel.testbed())
    controller = Controller(scenario_config("fixed"))
    for _ in range(2000):
        out = plant.outputs()
        command = controller.step(Measurements(out.theta, out.omega, out.strain, out.payload_pose, out.payload_rate))
        plant.step(PERIOD, command.tau)
    travel, energies, torques, quiet = 0.0, [], [], 0
    start = plant.outputs().payload_pose[:2].copy()
    for k in range(round(seconds / PERIOD)):
        out = plant.outputs()
        energies.append(out.energy)
        quiet = quiet + 1 if stop.at_rest(out.omega) else 0
        if quiet >= stop.rest_cycles:
            return (k - stop.rest_cycles + 1) * PERIOD, travel, np.array(energies), np.array(torques)
        tau = stop.torques(out.omega) if style == "brake" else np.zeros(6)
        torques.append(tau)
        plant.step(PERIOD, tau)
        here = plant.outputs().payload_pose[:2]
        travel += float(np.hypot(*(here - start)))
        start = here.copy()
    return np.inf, travel, np.array(energies), np.array(torques)


@pytest.mark.slow
def test_the_braking_stop_comes_to_rest_sooner_and_shorter_than_torque_off():
    braked, braked_travel, energies, torques = stop_from_motion("brake")
    coasted, coasted_travel, _, _ = stop_from_motion("torque_off")
    print(f"braking stop: at rest after {braked:.3f} s and {1e3 * braked_travel:.1f} mm; torque-off: "
          f"{coasted:.3f} s and {1e3 * coasted_travel:.1f} mm")
    assert braked < 2.0 and braked < 0.5 * coasted
    assert braked_travel < 0.2 * coasted_travel
    assert np.abs(torques).max() <= BrakingStop().torque_limit
    # passivity: once the controller's last torque, in transit for a period, has acted, the
    # chain's energy never rises
    assert np.all(np.diff(energies[1:]) <= 1e-9 * energies[0])
    # a gain beyond the delay's bound is not passive: the wrists oscillate at the limit
    _, _, energies, torques = stop_from_motion("brake", BrakingStop(damping=10.0), seconds=2.0)
    assert np.sum(np.diff(energies[1:]) > 1e-9 * energies[0]) > 100 and np.abs(torques).max() == 20.0


def test_envelopes_load_from_toml_and_bad_ones_name_the_value(tmp_path):
    path = tmp_path / "envelope.toml"
    path.write_text("joint_rate_limit = 1.5\nmass_estimate_range = [5.0, 40.0]\n")
    envelope = Envelope.load(path)
    assert envelope.joint_rate_limit == 1.5 and envelope.mass_estimate_range == (5.0, 40.0)
    assert envelope.strain_limit == Envelope().strain_limit
    path.write_text("joint_rate_limit = -1\n")
    with pytest.raises(ValueError, match="joint_rate_limit = -1: must be a finite number > 0"):
        Envelope.load(path)
    path.write_text("rate_limit = 1\n")
    with pytest.raises(ValueError, match=r"unknown envelope limit\(s\) \['rate_limit'\]"):
        Envelope.load(path)
