"""The controller in closed loop: the theorem's setting, the sensing, the paper's claims."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
from coflex.controller import Controller, ControllerConfig, Measurements
from coflex.controller.trajectory import DesiredState
from coflex.plant import Plant, default_parameters

from coflex.closed_loop import run_closed_loop, run_scenario, scenario_config
from tests.helpers import spatial_cross, spatial_mass_matrix


def _payload_acceleration(a, rho, rho_rate, tau_hat):
    """Eq. (12) for the rigid payload alone, from the 6-D forms, back in world rates."""
    big_m = spatial_mass_matrix(a)
    cph, sph = np.cos(rho[2]), np.sin(rho[2])
    p = np.array([[cph, sph, 0], [-sph, cph, 0], [0, 0, 1.0]])
    nu = p @ rho_rate
    nu6 = np.array([nu[0], nu[1], 0, 0, 0, nu[2]])
    cross = spatial_cross(nu6)
    force = np.linalg.solve(p.T, tau_hat)
    rhs = np.array([force[0], force[1], 0, 0, 0, force[2]]) - cross @ big_m @ nu6
    keep = [0, 1, 5]
    nu_dot = np.linalg.solve(big_m[np.ix_(keep, keep)], rhs[keep])
    p_dot = rho_rate[2] * np.array([[-sph, cph, 0], [-cph, -sph, 0], [0, 0, 0.0]])
    return np.linalg.solve(p, nu_dot - p_dot @ rho_rate)


@dataclass(frozen=True)
class RichTrajectory:
    """A persistently exciting motion about the circle's centre (all four parameters)."""

    period: float = 4.0
    duration: float = 24.0

    def __call__(self, t):
        amplitude = np.array([0.06, 0.05, 0.25])
        omega = np.array([[1.1, 2.3], [1.7, 0.9], [1.3, 2.9]])
        pose = np.array([-0.3, 0.75, 0.0])
        rate = np.zeros(3)
        acc = np.zeros(3)
        ramp = 1.0 - np.exp(-t) if t > 0 else 0.0
        for i in range(3):
            for w in omega[i]:
                pose[i] += 0.5 * amplitude[i] * ramp * np.sin(w * t)
                rate[i] += 0.5 * amplitude[i] * (ramp * w * np.cos(w * t) + np.exp(-t) * np.sin(w * t))
                acc[i] += 0.5 * amplitude[i] * (-ramp * w * w * np.sin(w * t) + 2 * np.exp(-t) * w * np.cos(w * t)
                                                - np.exp(-t) * np.sin(w * t))
        return DesiredState(pose, rate, acc)


def test_theorem_on_the_rigid_payload_alone():
    """Eq. (12) as the plant: V never increases, the error vanishes, a_hat approaches a."""
    period = 2e-3
    trajectory = RichTrajectory()
    config = ControllerConfig(mode="adaptive", sample_period=period, ideal_payload_sensor=True,
                              adaptation_gain=(800.0, 40.0, 40.0, 20.0), trajectory=trajectory)
    controller = Controller(config)
    kinematics = Plant(default_parameters(modes_per_beam=0))
    a = controller.a_true
    big_m = np.array([[a[0], 0, -a[2]], [0, a[0], a[1]], [-a[2], a[1], a[3]]])
    gamma_inv = np.linalg.inv(controller.gamma)
    lam = controller.lambda_gain
    rho = np.array(trajectory(0.0).pose) + np.array([0.01, -0.01, 0.02])
    rate = np.zeros(3)
    values, errors = [], []
    substeps = 2
    for k in range(int(trajectory.duration / period)):
        kinematics.reset(payload_pose=rho, payload_rate=rate)
        out = kinematics.outputs()
        a_hat = controller.a_hat.copy()
        command = controller.step(Measurements(out.theta, out.omega, np.zeros(8), rho, rate))
        desired = trajectory(k * period)
        error = rho - desired.pose
        p = np.array([[np.cos(rho[2]), np.sin(rho[2]), 0], [-np.sin(rho[2]), np.cos(rho[2]), 0], [0, 0, 1]])
        nu_tilde_r = p @ (rate - desired.rate + lam @ error)
        a_tilde = a_hat - a
        values.append(0.5 * nu_tilde_r @ big_m @ nu_tilde_r + 0.5 * a_tilde @ gamma_inv @ a_tilde)
        errors.append(np.linalg.norm(error[:2]))
        h = period / substeps
        for _ in range(substeps):  # RK4 with tau_hat held
            def f(state):
                return np.concatenate((state[3:], _payload_acceleration(a, state[:3], state[3:], command.tau_hat)))
            y = np.concatenate((rho, rate))
            k1 = f(y)
            k2 = f(y + 0.5 * h * k1)
            k3 = f(y + 0.5 * h * k2)
            k4 = f(y + h * k3)
            y = y + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            rho, rate = y[:3], y[3:]
    values = np.array(values)
    increases = np.diff(values)
    assert np.max(increases) <= 2e-3 * values[0]  # discrete sampling: tiny, not growing
    assert values[-1] < 0.05 * values[0]
    assert np.mean(errors[-1000:]) < 0.05 * np.mean(errors[:100])
    np.testing.assert_allclose(controller.a_hat[[0, 3]], a[[0, 3]], rtol=0.1)
    np.testing.assert_allclose(controller.a_hat[1:3], a[1:3], atol=0.02)


def _fixed_run_samples(plant_modes: int):
    plant = Plant(default_parameters(modes_per_beam=plant_modes))
    controller = Controller(ControllerConfig(mode="fixed", ideal_payload_sensor=True))
    samples = []
    for _ in range(1500):  # 3 s of the fixed-parameter run
        out = plant.outputs()
        samples.append(out)
        plant.step(0.002, controller.step(Measurements(out.theta, out.omega, out.strain,
                                                       out.payload_pose, out.payload_rate)).tau)
    return samples


def _estimation_errors(samples, modes: int, estimator: str):
    estimator = Controller(ControllerConfig(modes_per_beam=modes, estimator=estimator)).estimator()
    pose_error, rate_error = [], []
    for out in samples:
        estimate = estimator.update(Measurements(out.theta, out.omega, out.strain), 0.0)
        pose_error.append(np.linalg.norm(estimate.pose[:2] - out.payload_pose[:2]))
        rate_error.append(np.linalg.norm(estimate.rate[:2] - out.payload_rate[:2]))
    return np.sqrt(np.mean(np.square(pose_error))), np.sqrt(np.mean(np.square(rate_error)))


@pytest.mark.parametrize("estimator", ["observer", "derivative"])
def test_sensing_error_falls_as_the_modal_model_matches_the_plant(estimator):
    """Two gauges per beam determine two modes: the controller's model has 0, 1 or 2."""
    samples = _fixed_run_samples(plant_modes=3)
    errors = [_estimation_errors(samples, modes, estimator) for modes in (0, 1, 2)]
    pose, rate = np.array(errors).T
    assert pose[0] > 5e-3  # rigid kinematics of the encoder angles: millimetres off
    assert pose[0] > pose[1] > pose[2] and rate[0] > rate[1] > rate[2]
    assert pose[2] < 1e-5 and rate[2] < 1e-3  # m, m/s


def test_sensing_is_exact_on_the_plants_own_modal_model():
    """The sensed pose (the derivative estimator passes it through) is exact; the rates lag a
    little, the observer's (its model extrapolates over the period) less than the filtered
    derivative's."""
    samples = _fixed_run_samples(plant_modes=2)
    pose, rate = _estimation_errors(samples, 2, "derivative")
    assert pose < 1e-12
    assert rate < 1e-3
    observer_pose, observer_rate = _estimation_errors(samples, 2, "observer")
    assert observer_pose < 1e-6 and observer_rate < 0.5 * rate


def _vibration(strain, window=50):
    kernel = np.ones(window) / window
    smooth = np.column_stack([np.convolve(strain[:, i], kernel, mode="same") for i in range(strain.shape[1])])
    return np.sqrt(np.mean((strain - smooth)[window:-window] ** 2))


@pytest.fixture(scope="module")
def paper_runs():
    return {name: run_closed_loop(scenario_config(name)) for name in ("pd", "fixed", "adaptive")}


def test_paper_claims_hold_in_closed_loop(paper_runs):
    pd, fixed, adaptive = (paper_runs[n] for n in ("pd", "fixed", "adaptive"))
    assert fixed.error is None and adaptive.error is None
    m_pd, m_fixed, m_adaptive = (r.metrics() for r in (pd, fixed, adaptive))
    # PD errors are large; fixed parameters much better; adaptive better still
    assert m_pd["rms_position_error_mm"] > 2 * m_fixed["rms_position_error_mm"]
    assert m_fixed["rms_position_error_mm"] > 2 * m_adaptive["rms_position_error_mm"]
    assert m_pd["rms_orientation_error_mrad"] > m_fixed["rms_orientation_error_mrad"] > \
        m_adaptive["rms_orientation_error_mrad"]
    # vibration suppressed: the strain's oscillation about its 0.1 s moving average, over the
    # time PD ran (it stops where arm 2 reaches full stretch), fixed against PD ...
    n = len(pd.time)
    assert _vibration(fixed.strain[:n]) < 0.7 * _vibration(pd.strain[:n])
    # ... and after the stop the beams are quiet (residual strain far below the motion's)
    for result in (fixed, adaptive):
        motion = np.sqrt(np.mean(result.strain ** 2))
        assert max(result.metrics()["residual_strain_rms"].values()) < 0.05 * motion
    # the estimates settle above the payload's values: the arms' mass is "missing"
    assert m_adaptive["final_a_hat"][0] > 15.7
    assert m_adaptive["final_a_hat"][3] > 0.5609


def test_the_paper_setting_takes_every_period_as_one_exponential_step(paper_runs):
    """plant.exponential's claim, on the runs users make: with the paper's exact signals and
    ideal actuators, each 2 ms period of the 22 s scenarios is one exponential step of three
    evaluations (the result's plant_counters, what bench_testbed_cost.py compares settings by)."""
    for name in ("fixed", "adaptive"):
        counters, periods = paper_runs[name].plant_counters, len(paper_runs[name].time) - 1
        assert counters["exponential_steps"] == counters["steps"] == periods, (name, counters)
        assert counters["rejected_steps"] == 0 and counters["rhs_evaluations"] == 3 * periods + 1, (name, counters)


TRACKING = ("fixed", "adaptive", "adaptive_c1_0.25")  # the scenarios that complete in every setting


@pytest.fixture(scope="module")
def ideal_and_sensed():
    """Each scenario with the ideal payload sensor and sensed (encoders and gauges), exact signals."""
    return {name: {"ideal": run_closed_loop(scenario_config(name, ideal_payload_sensor=True)),
                   "sensed": run_closed_loop(scenario_config(name))} for name in TRACKING}


@pytest.mark.parametrize("name", TRACKING)
def test_the_sensed_loop_completes_and_tracks_like_the_ideal_sensor(ideal_and_sensed, name):
    """At the paper's 2 ms, from encoders and gauges: each run completes, and the adaptive
    runs (C1 = 0.5 and 0.25) track within 25 % of the ideal payload sensor's RMS error."""
    ideal, sensed = ideal_and_sensed[name]["ideal"], ideal_and_sensed[name]["sensed"]
    assert ideal.error is None and sensed.error is None, sensed.error
    expected = ideal.metrics()["rms_position_error_mm"]
    assert sensed.metrics()["rms_position_error_mm"] == pytest.approx(expected, rel=0.25 if name != "fixed" else 0.1)


@pytest.mark.slow
def test_the_default_bounds_keep_a_long_hold_still_under_the_testbeds_noise():
    """At rest the gauges' noise makes m_hat creep (about 2 kg/s at the observer's 20 Hz);
    unbounded, the paper's law runs away within a minute or two (m_hat 100 kg at 60 s, 4e4 kg
    at 150 s, the payload 0.3 m off). The default projection stops m_hat at its bound, where
    the loop at rest is stable: after 128 s of holding the payload is still where it should be
    (unbounded it is 0.3 m off by then)."""
    from coflex.controller.config import MAX_ADAPTED_MASS

    result = run_scenario("adaptive", "testbed", stop_time=150.0, implementation="compiled")  # its projection too
    assert result.error is None, result.error
    last = result.time >= 145.0
    error = np.hypot(*(result.payload_pose[last, :2] - result.desired_pose[last, :2]).T)
    assert error.max() < 1e-3, error.max()
    assert result.a_hat[:, 0].max() <= MAX_ADAPTED_MASS
