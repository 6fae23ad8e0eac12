"""What the bus's rounding alone does to the adaptive scenario, without any bus: the
reference for the HIL runs' agreement with the co-simulation (README, "HIL over CAN")."""

from __future__ import annotations

import numpy as np
import pytest
from coflex.hil import Protocol

from coflex.closed_loop import run_closed_loop, scenario_config
from tests.reference.bus_rounding import rounded_loop


@pytest.mark.slow
def test_at_1_khz_the_rounding_of_the_fd_protocol_leaves_the_whole_adaptive_scenario_on_its_path():
    config = scenario_config("adaptive", sample_period=0.001)
    exact = run_closed_loop(config)
    rounded = rounded_loop(Protocol.load("fd"), config, len(exact.time))
    distance = np.hypot(*(rounded[:, :2] - exact.payload_pose[:, :2]).T)
    tracking = np.hypot(*(exact.payload_pose[:, :2] - exact.desired_pose[:, :2]).T)
    print(f"1 kHz, 22 s: rounded vs exact max {1e3 * distance.max():.4f} mm; tracking rms "
          f"{1e3 * np.sqrt(np.mean(tracking ** 2)):.3f} mm")
    assert distance.max() < 0.02 * np.sqrt(np.mean(tracking ** 2))
