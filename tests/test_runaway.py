"""A run that ran away is ``ran_away``, not ``completed``: in the verdict itself (series of
known crossings), the direct loop (two periods of actuation delay, the measured runaway),
``coflex run`` through the FMUs and the HIL summary (torques held at a limit too low to track).
The sweeps' status column is checked in tests/test_sweep.py ("starved")."""

from __future__ import annotations

import json

import numpy as np
import pytest
from coflex.controller.config import DEFAULT_ADAPTATION_BOUNDS
from coflex.controller.verdict import RUNAWAY_POSITION_ERROR, runaway
from coflex.plant import ActuatorModel

from coflex.closed_loop import run_scenario

T = np.arange(0.0, 5.0 + 1e-9, 0.002)


def series(error=0.0, tau=1.0, m_hat=20.0):
    """A run with a payload error (m, a number or per-sample array), torques and m_hat."""
    desired = np.column_stack([np.zeros_like(T), np.zeros_like(T), np.zeros_like(T)])
    pose = desired + np.column_stack([np.broadcast_to(error, T.shape), np.zeros_like(T), np.zeros_like(T)])
    torques = np.broadcast_to(np.asarray(tau, dtype=float).reshape(-1, 1) if np.ndim(tau) else tau, (T.size, 6))
    a_hat = np.column_stack([np.broadcast_to(m_hat, T.shape), np.zeros_like(T), np.zeros_like(T),
                             np.full_like(T, 0.5)])
    return T, pose, desired, np.array(torques), a_hat


def test_a_run_that_tracks_did_not_run_away():
    assert runaway(*series(error=0.9 * RUNAWAY_POSITION_ERROR, tau=19.9)) is None


def test_the_payload_beyond_the_limit_is_named_with_its_first_instant():
    error = np.where(T >= 1.234 - 1e-9, 1.2 * RUNAWAY_POSITION_ERROR, 0.0)
    verdict = runaway(*series(error=error))
    assert verdict["time"] == pytest.approx(1.234)
    assert "180 mm from its desired position (limit 150 mm)" in verdict["reason"]


def test_a_torque_at_its_limit_for_half_a_second_ran_away_and_shorter_did_not():
    for held, expected in ((0.498, None), (0.6, 2.0 + 0.5 - 0.002)):
        tau = np.where((T >= 2.0 - 1e-9) & (T < 2.0 + held - 1e-9), -20.0, 3.0)
        t, pose, desired, _, a_hat = series()
        torques = np.tile(tau.reshape(-1, 1), (1, 6))
        verdict = runaway(t, pose, desired, torques, a_hat, torque_limit=20.0)
        if expected is None:
            assert verdict is None
        else:
            assert verdict["time"] == pytest.approx(expected)
            assert verdict["reason"] == "tau_1 at its 20 N m limit for 0.5 s"


def test_an_estimate_at_its_bound_ran_away_but_zero_lower_bounds_do_not_count():
    m_hat = np.where(T >= 3.0 - 1e-9, DEFAULT_ADAPTATION_BOUNDS[0][1], 20.0)
    verdict = runaway(*series(m_hat=m_hat))
    assert verdict == {"reason": "m_hat at its bound 100", "time": pytest.approx(3.0)}
    assert runaway(*series(m_hat=0.0)) is None  # PD's a_hat = 0: m >= 0 is plausibility
    assert runaway(*series(m_hat=m_hat), adaptation_bounds=None) is None


def test_the_earliest_reason_is_reported():
    error = np.where(T >= 4.0, 0.2, 0.0)
    m_hat = np.where(T >= 3.0 - 1e-9, 100.0, 20.0)
    assert runaway(*series(error=error, m_hat=m_hat))["reason"] == "m_hat at its bound 100"


@pytest.mark.slow
def test_two_periods_of_actuation_delay_make_the_adaptive_loop_run_away():
    late = run_scenario("adaptive", "testbed", actuators=ActuatorModel.testbed(delay=0.004),
                        actuation_delay=0.0).metrics()  # the paper's law
    assert late["status"] == "ran_away" and not late["completed"]
    assert late["ran_away"]["reason"] == "m_hat at its bound 100"
    on_time = run_scenario("adaptive", "testbed", actuators=ActuatorModel.testbed(), actuation_delay=0.0).metrics()
    assert on_time["status"] == "completed" and on_time["ran_away"] is None


@pytest.fixture(scope="module")
def fmus(tmp_path_factory):
    from coflex.fmus.build import build_fmus

    return build_fmus(tmp_path_factory.mktemp("runaway_fmus"))


def test_coflex_run_reports_a_run_away_run(fmus, tmp_path):
    from coflex.run import RunSettings, run_scenarios, summary_table

    settings = RunSettings(scenarios=("fixed",), settings=("paper",), stop_time=1.0, torque_limit=0.3)
    summary = run_scenarios(fmus, tmp_path, settings, quiet=True)
    entry = summary["paper"]["fixed"]
    assert entry["status"] == "ran_away" and entry["completed"] is False
    assert entry["ran_away"]["reason"].endswith("at its 0.3 N m limit for 0.5 s")
    assert json.loads((tmp_path / "metrics.json").read_text())["scenarios"]["fixed"]["status"] == "ran_away"
    assert f"ran away at {entry['ran_away']['time']:.2f} s" in summary_table(summary)
    # the recorded times: the cold start and the stepping are parts of the whole, and the
    # real-time factor is of the stepping alone
    assert 0 < entry["initialization_time_s"] and 0 < entry["cosim_time_s"]
    assert entry["initialization_time_s"] + entry["cosim_time_s"] <= entry["wall_time_s"]
    assert entry["real_time_factor"] == pytest.approx(entry["simulated_time"] / entry["cosim_time_s"])


def test_the_hil_summary_reports_a_run_away_run(fmus, tmp_path):
    from coflex.hil.adapter import AdapterSettings

    from tests.test_cia402_link import _adapter_run

    run, _ = _adapter_run(fmus["Controller"], (), {"mode": "fixed", "torque_limit": 0.1},
                          AdapterSettings(clock="lockstep"), cycles=600)
    summary = run.summary
    assert summary.stop_reason == "completed" and summary.status == "ran_away"
    assert summary.ran_away["reason"].endswith("at its 0.1 N m limit for 0.5 s")
    assert f"RAN AWAY at {summary.ran_away['time']:.3f} s" in summary.text()
    run.write(tmp_path)
    assert json.loads((tmp_path / "hil.json").read_text())["status"] == "ran_away"
