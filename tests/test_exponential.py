"""The integrator's exponential step (plant.exponential): its phi-functions against the exact
solution of linear differential equations (scipy's solve_ivp at tight tolerances, independent
of the implementation), the plant with it against the Rosenbrock-W method at tight tolerances,
and its linear part in the plant's state (a restored run repeats bit for bit)."""

from __future__ import annotations

import numpy as np
import pytest
from coflex.plant import ParameterError, Plant, PlantState, default_parameters
from coflex.plant import exponential
from scipy.integrate import solve_ivp

AMPLITUDE = np.array([0.5, -0.4, 0.2, -0.2, 0.4, -0.5])
FREQUENCY = np.array([0.5, 0.7, 0.9, 1.1, 1.3, 1.5])
PERIOD = 0.002


def _torque(k: int) -> np.ndarray:
    return AMPLITUDE * np.sin(2 * np.pi * FREQUENCY * PERIOD * k)


def _oscillators(seed: int = 3) -> np.ndarray:
    """A: lightly damped coupled oscillators up to about 1300 rad/s, as the beams' modes."""
    rng = np.random.default_rng(seed)
    n = 4
    q, _ = np.linalg.qr(rng.normal(size=(n, n)))
    stiffness = q @ np.diag([50.0, 4e3, 3e5, 1.7e6]) @ q.T
    damping = 0.02 * np.sqrt(np.abs(stiffness)) + 0.5 * np.eye(n)
    a = np.zeros((2 * n, 2 * n))
    a[:n, n:] = np.eye(n)
    a[n:, :n] = -stiffness
    a[n:, n:] = -damping
    return a


@pytest.mark.parametrize("velocity_forcing", [False, True])
@pytest.mark.parametrize("h", [2e-4, 2e-3, 2e-2])
def test_phi_functions_solve_the_linear_equation_with_polynomial_forcing(h, velocity_forcing):
    """y' = A y + b0 + b1 t / h + b2 (t / h)^2 / 2 has y(h) = phi_0 y0 + h (phi_1 b0 + phi_2 b1 + phi_3 b2),
    and the same at h / 2 with the half-step functions (b's rescaled); with the forcing in the
    velocities alone (as the step's remainder g), from phi_1..phi_3's right halves alone (the
    cache's, ``first``), their left halves 0."""
    a = _oscillators()
    rng = np.random.default_rng(5)
    y0, b0, b1, b2 = rng.normal(size=(4, a.shape[0]))
    first = a.shape[0] // 2 if velocity_forcing else 0
    for b in (b0, b1, b2):
        b[:first] = 0.0
    (p0, p1, p2, p3), (q0, q1, q2, q3) = exponential.phi_functions(h * a, first)
    for p in (p1, p2, p3, q1, q2, q3):
        assert not p[:, :first].any()

    def exact(t_end):
        solution = solve_ivp(lambda t, y: a @ y + b0 + b1 * t / h + b2 * (t / h) ** 2 / 2, (0.0, t_end), y0,
                             method="DOP853", rtol=1e-13, atol=1e-13)
        return solution.y[:, -1]

    full = p0 @ y0 + h * (p1 @ b0 + p2 @ b1 + p3 @ b2)
    half = q0 @ y0 + 0.5 * h * (q1 @ b0 + 0.5 * q2 @ b1 + 0.25 * q3 @ b2)
    for value, t_end in ((full, h), (half, 0.5 * h)):
        truth = exact(t_end)
        np.testing.assert_allclose(value, truth, rtol=0, atol=1e-9 * np.max(np.abs(truth)))


def test_the_cached_exponential_is_the_free_motion_of_the_plants_linear_part():
    """e^{hA} of the plant's linear part (M, K, D at rest) moves (z, z') as M z'' + D z' + K z = 0 does."""
    plant = Plant(default_parameters(modes_per_beam=2))
    plant.step(PERIOD, np.zeros(6))
    linear = plant.get_state().linear
    n = plant.dof
    mass, damping = exponential.linear_parts(linear, n)
    stiffness = plant.stiffness_matrix()
    cache = np.zeros(exponential.cache_size(n))
    assert exponential.build_cache(stiffness, linear, PERIOD, cache)
    _, _, e_full, *_ = exponential.cache_parts(cache, n)
    y0 = np.concatenate((np.zeros(3), np.full(n - 3, 1e-3), np.zeros(3), np.full(n - 3, -0.1)))
    minv = np.linalg.inv(mass)
    solution = solve_ivp(lambda t, y: np.concatenate((y[n:], -minv @ (stiffness @ y[:n] + damping @ y[n:]))),
                         (0.0, PERIOD), y0, method="DOP853", rtol=1e-13, atol=1e-15)
    truth = solution.y[:, -1]
    np.testing.assert_allclose(e_full @ y0, truth, rtol=0, atol=1e-9 * np.max(np.abs(truth)))


def test_the_exponential_step_takes_whole_periods_and_is_as_accurate_as_the_rosenbrock_method():
    def run(**changes):
        plant = Plant(default_parameters(modes_per_beam=2, **changes))
        for k in range(500):
            plant.step(PERIOD, _torque(k))
        return plant

    reference = run(rtol=1e-11, atol_position=1e-13, atol_velocity=1e-11, exponential_step=False).outputs()
    fast, rosenbrock = run(), run(exponential_step=False)
    assert fast.counters["exponential_steps"] == 500  # one per period, no fallback
    assert fast.counters["rhs_evaluations"] < rosenbrock.counters["rhs_evaluations"]
    for name in ("theta", "omega", "payload_pose", "strain"):
        error = np.max(np.abs(getattr(fast.outputs(), name) - getattr(reference, name)))
        error_rosenbrock = np.max(np.abs(getattr(rosenbrock.outputs(), name) - getattr(reference, name)))
        assert error <= error_rosenbrock, name


def test_a_restored_state_repeats_bit_for_bit_with_the_linear_part():
    """Saved between two rebuilds of the linear part, restored into the same plant and into a new
    one (whose phi-functions are computed afresh from the state), through the flat array."""
    plant = Plant(default_parameters(modes_per_beam=2))
    for k in range(37):
        plant.step(PERIOD, _torque(k))
    saved = plant.get_state()
    assert saved.linear.size == exponential.linear_size(plant.dof)
    assert 0 < saved.linear[exponential.AGE] < exponential.REFRESH_AFTER

    def continued(p):
        for k in range(37, 100):
            p.step(PERIOD, _torque(k))
        return p.outputs(), p.counters

    first, counters = continued(plant)
    plant.set_state(saved)
    again, _ = continued(plant)
    other = Plant(default_parameters(modes_per_beam=2))
    other.set_state(PlantState.from_array(saved.to_array(), other.dof))
    elsewhere, _ = continued(other)
    for out in (again, elsewhere):
        for name in ("theta", "omega", "strain", "payload_pose", "payload_rate"):
            np.testing.assert_array_equal(getattr(out, name), getattr(first, name))
    assert counters["exponential_steps"] > 0 and counters["linear_builds"] >= 2


def test_a_state_with_a_linear_part_of_the_wrong_size_is_refused():
    plant = Plant(default_parameters(modes_per_beam=2))
    state = plant.get_state()
    state.linear = np.zeros(7)
    with pytest.raises(ParameterError, match="linear part of 7 values"):
        plant.set_state(state)
