"""The integrator's frictional step (plant.frictional): its mode matrices against scipy's matrix
exponential, its modal basis against scipy's generalized eigenproblem, its fast solve against
scipy's Radau on the same equation written here from the module's docstring, one period in the
basis of an older mass matrix against a tight Rosenbrock-W reference, and the plant with it
against the Rosenbrock-W method at tight tolerances where joints stick and slip."""

from __future__ import annotations

import numpy as np
import pytest
from coflex.plant import ActuatorModel, Plant, PlantState, default_parameters, exponential, frictional, kernel
from coflex.plant.chain import borrow_chain
from numba import njit
from scipy.integrate import solve_ivp
from scipy.linalg import eigh, expm

PERIOD = 0.002


@njit(cache=False)
def _mode_matrices(stiffness, damping, delta):
    out = np.empty(frictional.MODE_ENTRIES)
    frictional.mode_matrices(stiffness, damping, delta, out)
    return out


@njit(cache=False)
def _modal_basis(mass, stiffness, damping):
    n = mass.shape[0]
    lower = np.empty((n, n))
    frictional.cholesky(mass, lower)
    phi = np.empty((n, n))
    lam = np.empty(n)
    modal_damping = np.empty(n)
    ok = frictional.modal_basis(mass, lower, stiffness, damping, phi, lam, modal_damping, np.empty((n, n)),
                                np.empty((n, n)), np.empty(n))
    return ok, phi, lam, modal_damping


@njit(cache=False)
def _fast_solve(law, modes, substeps, duration, forcing, times, count, node_c, node_b, q, qd):
    counts = np.zeros(2, dtype=np.int64)
    work = np.empty(frictional.fast_work_size(q.shape[0]))
    ok = frictional.fast_solve(law, modes, substeps, duration, duration, forcing, times, count, node_c, node_b, q,
                               qd, 1e-13, counts, work)
    return ok, counts[1]


@njit(cache=False)
def _frictional_period(model, pivot, branch, second_branch, z, v, tau, reference):
    """One frictional step of a period from (z, z') with torques tau, in the modal basis of
    ``reference`` (empty: the mass matrix at z); returns (accepted, z1, z1', the mass matrix at z)."""
    chain = borrow_chain(model)
    ndof = z.shape[0]
    ws = kernel.workspace(chain.n)
    a0 = np.empty(ndof)
    kernel.acceleration(chain, pivot, branch, second_branch, z, v, tau, ws, a0)
    mass0 = ws.mass.copy()
    jacobian0 = ws.jacobian.copy()
    stiffness = np.zeros((ndof, ndof))
    damping = np.zeros((ndof, ndof))
    kernel.fill_elastic_matrices(chain, stiffness, damping)
    basis = np.zeros(frictional.basis_size(ndof))
    frictional.build_basis(reference if reference.shape[0] else mass0, stiffness, damping, PERIOD, basis)
    accepted, z1, v1, _, _ = frictional.frictional_step(
        chain, (pivot, branch, second_branch), z, v, a0, mass0, jacobian0, basis, tau, PERIOD, 1e-6, 1e-8, 1e-6, ws,
        np.zeros(2, dtype=np.int64), np.empty(frictional.work_size(ndof)))
    return accepted, z1, v1, mass0


@pytest.mark.parametrize("stiffness", [0.0, 40.0, 4e3, 1.6e6])
@pytest.mark.parametrize("damping", [0.0, 0.7, 25.0])
@pytest.mark.parametrize("delta", [PERIOD / 16, PERIOD / 4, PERIOD])
def test_mode_matrices_are_the_exact_propagator_of_a_mode_with_polynomial_forcing(stiffness, damping, delta):
    """For q'' + d q' + k q = u0 + u1 s + u2 s^2 / 2 the exact flow over delta is the top rows of
    expm of the augmented matrix [[S, e2, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1], [0, 0, 0, 0]] delta."""
    m = _mode_matrices(stiffness, damping, delta)
    augmented = np.zeros((5, 5))
    augmented[0, 1] = 1.0
    augmented[1, 0], augmented[1, 1], augmented[1, 2] = -stiffness, -damping, 1.0
    augmented[2, 3] = augmented[3, 4] = 1.0
    x = expm(delta * augmented)
    f = frictional
    mine = np.array([[m[f.E00], m[f.E01], m[f.P1Q], m[f.P2Q], m[f.P3Q]],
                     [m[f.E10], m[f.E11], m[f.P1V], m[f.P2V], m[f.P3V]]])
    scale = np.array([1.0, max(1.0, np.sqrt(stiffness))])[:, None]  # q' rows are the frequency times q's
    np.testing.assert_allclose(mine / scale, x[:2] / scale, rtol=1e-11, atol=1e-13)


def test_the_modal_basis_diagonalizes_mass_and_stiffness():
    rng = np.random.default_rng(4)
    n = 11
    a = rng.normal(size=(n, n))
    mass = a @ a.T + n * np.eye(n)
    b = rng.normal(size=(n, 8))
    stiffness = b @ np.diag(np.logspace(2, 6, 8)) @ b.T  # three rigid modes, as the chain's
    damping = 0.01 * stiffness + 0.1 * np.eye(n)
    ok, phi, lam, modal_damping = _modal_basis(mass, stiffness, damping)
    assert ok
    np.testing.assert_allclose(phi.T @ mass @ phi, np.eye(n), atol=1e-10)
    truth = np.clip(eigh(stiffness, mass, eigvals_only=True), 0.0, None)
    np.testing.assert_allclose(np.sort(lam), np.sort(truth), rtol=1e-9, atol=1e-6)
    np.testing.assert_allclose(phi.T @ stiffness @ phi, np.diag(lam), atol=1e-7 * lam.max())
    np.testing.assert_allclose(modal_damping, np.diag(phi.T @ damping @ phi), rtol=1e-10, atol=1e-14 * modal_damping.max())


def _fast_system(seed: int = 7):
    """Eleven modes up to the chain's 200 Hz, six joints with the testbed's friction, the joint
    rates' and the friction's maps moving quadratically in time, a quadratic forcing."""
    rng = np.random.default_rng(seed)
    n = 11
    lam = np.r_[0.0, 0.0, 0.0, (2 * np.pi * np.linspace(8.0, 200.0, n - 3)) ** 2]
    modal_damping = 0.02 * np.sqrt(lam) + 0.05
    node_c = np.stack([rng.normal(size=(6, n)) * 0.3 for _ in range(3)])
    node_c[1] = node_c[0] + 0.01 * node_c[1]
    node_c[2] = node_c[0] + 0.02 * node_c[2]
    node_b = np.ascontiguousarray(np.transpose(node_c, (0, 2, 1))) * 2.0
    times = np.array([0.0, PERIOD / 2, PERIOD])
    forcing = rng.normal(size=(3, n)) * np.array([[0.5], [0.3], [0.2]])
    law = np.array([[0.1] * 6, [0.02] * 6, [1e-3] * 6])
    q0 = rng.normal(size=n) * 1e-4
    qd0 = rng.normal(size=n) * 2e-3  # joint rates of a few times the friction band's width
    return lam, modal_damping, node_c, node_b, times, forcing, law, q0, qd0


def _maps(times, node, t):
    weights = [np.prod([(t - times[j]) / (times[i] - times[j]) for j in range(3) if j != i]) for i in range(3)]
    return sum(w * m for w, m in zip(weights, node))


@pytest.mark.parametrize("band", [1e-3, 1e-1])
def test_the_fast_solve_converges_to_its_equation_at_second_order(band):
    """q'' = -lam q - d q' + B(t) tau_f(C(t) q') + p(t/h), against DOP853 at tight tolerances: order
    2 through the testbed's friction band (joint rates crossing its knee within the period) and,
    where the friction is smooth on the substeps' scale (a band 100 times wider), Richardson's
    extrapolation from 16 and 8 substeps gains two orders."""
    lam, modal_damping, node_c, node_b, times, forcing, law, q0, qd0 = _fast_system()
    law[2] = band

    def rate(t, y):
        n = lam.size
        q, qd = y[:n], y[n:]
        w = _maps(times, node_c, t) @ qd
        torque = -(law[0] * np.tanh(w / law[2]) + law[1] * w)
        s = t / PERIOD
        return np.r_[qd, -lam * q - modal_damping * qd + _maps(times, node_b, t) @ torque
                     + forcing[0] + s * forcing[1] + s * s * forcing[2]]

    exact = solve_ivp(rate, (0.0, PERIOD), np.r_[q0, qd0], method="DOP853", rtol=1e-13, atol=1e-16).y[:, -1]
    results = {}
    for substeps in (8, 16, 32):
        modes = np.stack([_mode_matrices(k, d, PERIOD / substeps) for k, d in zip(lam, modal_damping)])
        q, qd = q0.copy(), qd0.copy()
        ok, taken = _fast_solve(law, modes, substeps, PERIOD, forcing, times, 3, node_c, node_b, q, qd)
        assert ok and taken == substeps
        results[substeps] = np.r_[q, qd]
    errors = {k: np.max(np.abs(v - exact)) for k, v in results.items()}
    assert 3.0 < errors[8] / errors[16] < 5.0 and 3.0 < errors[16] / errors[32] < 5.0
    if band > 1e-2:
        richardson = results[16] + (results[16] - results[8]) / 3.0
        assert np.max(np.abs(richardson - exact)) < 0.01 * errors[16]


def _stick_slip_torques(periods: int, seed: int = 11) -> np.ndarray:
    """Torque chatter of the sensed loop's size (0.2 N m RMS per period) about small means, at
    joints whose Coulomb friction is 0.1 N m: they stick and slip every few periods."""
    rng = np.random.default_rng(seed)
    mean = np.array([0.05, -0.04, 0.03, -0.03, 0.04, -0.05])
    return mean + 0.2 * rng.normal(size=(periods, 6))


def test_where_joints_stick_and_slip_the_frictional_step_takes_the_periods_as_accurately_as_the_w_method():
    torques = _stick_slip_torques(300)

    def run(**changes):
        plant = Plant(default_parameters(**changes), ActuatorModel.testbed())
        outputs = []
        for tau in torques:
            plant.step(PERIOD, tau)
            outputs.append(plant.outputs())
        return plant, outputs

    reference = run(rtol=1e-11, atol_position=1e-13, atol_velocity=1e-11, exponential_step=False)[1]
    plant, fast = run()
    _, rosenbrock = run(exponential_step=False)
    counters = plant.counters
    assert counters["frictional_steps"] > 0.3 * len(torques)
    assert counters["rhs_evaluations"] < 5.0 * len(torques)
    for name in ("theta", "omega", "payload_pose", "strain"):
        error = max(np.max(np.abs(getattr(f, name) - getattr(r, name))) for f, r in zip(fast, reference))
        error_rosenbrock = max(np.max(np.abs(getattr(f, name) - getattr(r, name)))
                               for f, r in zip(rosenbrock, reference))
        assert error <= 2.0 * error_rosenbrock, name


def test_a_period_in_the_basis_of_an_older_mass_matrix_is_as_accurate_as_in_its_own():
    """The plant keeps the frictional step's modal basis for up to REFRESH_AFTER frictional steps:
    in the basis of the mass matrix of 4 x REFRESH_AFTER periods earlier (the chain moved), a
    period where joints stick and slip lands as close to a tight Rosenbrock-W reference from the
    same state as in the basis of its own start (errors in the step's tolerance scale)."""
    torques = _stick_slip_torques(300)
    actuators = ActuatorModel.testbed(delay=0.0)  # the torque given is the torque acting
    plant = Plant(default_parameters(), actuators)
    states, frictional_periods = [], []
    for tau in torques:
        states.append(plant.get_state())
        before = plant.counters["frictional_steps"]
        plant.step(PERIOD, tau)
        if plant.counters["frictional_steps"] > before:
            frictional_periods.append(len(states) - 1)
    back = 4 * frictional.REFRESH_AFTER
    periods = [k for k in frictional_periods if k >= back][::40]
    assert len(periods) >= 4
    truth_parameters = default_parameters(rtol=1e-11, atol_position=1e-13, atol_velocity=1e-11, exponential_step=False)
    for k in periods:
        start, earlier = states[k], states[k - back]
        assert earlier.chart == start.chart

        def period(state, tau, reference):
            c = state.chart
            return _frictional_period(plant._packed, c.pivot - 1, float(c.branch), float(c.second_branch), state.z,
                                      state.z_rate, tau, reference)

        older_mass = period(earlier, torques[k - back], np.zeros((0, 0)))[3]
        own_accepted, own_z, own_v, mass = period(start, torques[k], np.zeros((0, 0)))
        old_accepted, old_z, old_v, _ = period(start, torques[k], older_mass)
        assert np.linalg.norm(older_mass - mass) > 1e-4 * np.linalg.norm(mass)  # a basis of its own
        truth = Plant(truth_parameters, actuators)
        truth.set_state(start)
        truth.step(PERIOD, torques[k])
        true_z, true_v = truth.get_state().z, truth.get_state().z_rate
        assert own_accepted and old_accepted
        for own, old, true, atol in ((own_z, old_z, true_z, 1e-8), (own_v, old_v, true_v, 1e-6)):
            scale = atol + 1e-6 * np.abs(true)
            assert np.max(np.abs(old - true) / scale) <= 1.5 * np.max(np.abs(own - true) / scale) + 0.05, k


def test_a_period_refused_in_a_stale_basis_is_taken_in_a_new_one():
    """The integrator's retry: with the kept basis built from a reference mass matrix ten times
    the chain's (in the state's linear part), a frictional period is refused in it, then taken in
    a basis of its own start, to the bit as by a plant whose state asked for a new basis."""
    torques = _stick_slip_torques(200)
    plant = Plant(default_parameters(), ActuatorModel.testbed())
    n = plant.dof
    reference = slice(exponential.LINEAR_HEADER + 2 * n * n, exponential.LINEAR_HEADER + 3 * n * n)
    candidates = []
    for k, tau in enumerate(torques):
        state = plant.get_state()
        before = plant.counters["frictional_steps"]
        plant.step(PERIOD, tau)
        linear = state.linear
        if (plant.counters["frictional_steps"] > before and linear[exponential.FRICTIONAL_LAST] == 1.0
                and linear[exponential.FRICTIONAL_VALID] == 1.0
                and 0 < linear[exponential.FRICTIONAL_AGE] < frictional.REFRESH_AFTER - 1):
            candidates.append((state, tau))
    assert len(candidates) >= 3
    retried = 0
    for state, tau in candidates[:3]:
        stale, fresh = state.copy(), state.copy()
        stale.linear[reference] *= 10.0
        fresh.linear[exponential.FRICTIONAL_VALID] = 0.0
        ends = []
        for start in (stale, fresh):
            p = Plant(default_parameters(), ActuatorModel.testbed())
            p.set_state(start)
            counters = p.counters
            p.step(PERIOD, tau)
            ends.append((p.get_state(), p.counters["rejected_steps"] - counters["rejected_steps"],
                         p.counters["frictional_steps"] - counters["frictional_steps"]))
        (stale_end, stale_refused, stale_frictional), (fresh_end, fresh_refused, _) = ends
        assert stale_frictional == 1 and stale_end.linear[exponential.FRICTIONAL_AGE] == 1.0
        retried += stale_refused - fresh_refused
        np.testing.assert_array_equal(stale_end.z, fresh_end.z)
        np.testing.assert_array_equal(stale_end.z_rate, fresh_end.z_rate)
    assert retried >= 1  # the stale basis's attempt was refused and counted


def test_a_restored_state_repeats_bit_for_bit_through_frictional_steps():
    torques = _stick_slip_torques(120, seed=3)
    plant = Plant(default_parameters(), ActuatorModel.testbed())
    for tau in torques[:60]:
        plant.step(PERIOD, tau)
    saved = plant.get_state()

    def continued(p):
        for tau in torques[60:]:
            p.step(PERIOD, tau)
        return p.outputs(), p.counters

    # saved with a modal basis in use, which the state carries only as its reference mass matrix
    assert saved.linear[exponential.FRICTIONAL_VALID] == 1.0
    assert 0 < saved.linear[exponential.FRICTIONAL_AGE] < frictional.REFRESH_AFTER
    first, counters = continued(plant)
    plant.set_state(saved)
    again, _ = continued(plant)
    other = Plant(default_parameters(), ActuatorModel.testbed())
    other.set_state(PlantState.from_array(saved.to_array(), other.dof))
    elsewhere, _ = continued(other)
    for out in (again, elsewhere):
        for name in ("theta", "omega", "strain", "payload_pose", "payload_rate"):
            np.testing.assert_array_equal(getattr(out, name), getattr(first, name))
    assert counters["frictional_steps"] > 0


def test_a_state_saved_before_the_basis_was_kept_continues_with_a_new_one():
    """A linear part in the layout of states saved before it held the frictional step's
    reference (its header up to FRICTIONAL_LAST, M_0, D_0) is read as the current one with the
    basis marked for a rebuild: the same run, to the bit, as the current state so marked."""
    torques = _stick_slip_torques(90, seed=5)
    plant = Plant(default_parameters(), ActuatorModel.testbed())
    for tau in torques[:45]:
        plant.step(PERIOD, tau)
    saved = plant.get_state()
    n = plant.dof
    header = exponential.LINEAR_HEADER
    legacy = saved.copy()
    legacy.linear = np.concatenate((saved.linear[:exponential.FRICTIONAL_VALID],
                                    saved.linear[header:header + 2 * n * n]))
    assert legacy.linear.size == exponential.legacy_linear_size(n)
    marked = saved.copy()
    marked.linear[exponential.FRICTIONAL_VALID] = 0.0

    def continued(state):
        p = Plant(default_parameters(), ActuatorModel.testbed())
        p.set_state(state)
        for tau in torques[45:]:
            p.step(PERIOD, tau)
        return p.outputs(), p.counters["frictional_steps"]

    expected, frictional_steps = continued(marked)
    assert frictional_steps > 0
    for state in (legacy, PlantState.from_array(legacy.to_array(), n)):
        out, _ = continued(state)
        for name in ("theta", "omega", "strain", "payload_pose"):
            np.testing.assert_array_equal(getattr(out, name), getattr(expected, name))
