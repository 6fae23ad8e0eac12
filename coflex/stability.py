"""Linear stability of the sampled closed loop: plant, zero-order hold, controller, estimator.

Over one sample period the loop is a map x_{k+1} = Phi(x_k) of the plant's state (z, z') and
the controller's (a_hat, the estimator's filter). Linearized at a point of a run, its
eigenvalues tell whether small perturbations grow: |lambda| > 1 grows by |lambda| per period.

- The plant's continuous dynamics z'' = f(z, z', tau) are linearized by central differences
  (A, B) and discretized exactly over the period with the torque held (the zero-order hold:
  expm of [[A, B], [0, 0]] h); its outputs (encoders, joint rates, gauges, the true payload
  pose and rate) by central differences too (H).
- The controller's sample (torques and next state from measurements and state) by central
  differences of :meth:`controller.Controller.step` itself, so the analysis covers exactly the
  law that runs, in either implementation.

At rest the regressor vanishes and a_hat does not move: its four eigenvalues are exactly 1
(neutral, reported apart). Along the motion the map is frozen at each instant (the loop is
time-varying, so frozen eigenvalues are a guide there, exact only at rest).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np
import scipy.linalg

from coflex.controller import Controller, ControllerConfig, Measurements, true_payload_parameters
from coflex.controller import estimation as estimation_module
from coflex.controller.law import S_A_HAT, S_ESTIMATOR
from coflex.plant import ActuatorModel, Plant, PlantState, default_parameters
from coflex.plant.parameters import PlantParameters
from coflex.plant.plant import DUE_TOLERANCE

from .closed_loop import HOLD_TIME

NEUTRAL_TOLERANCE = 1e-9  # |lambda - 1| below this: a neutral (parameter) mode
# central-difference steps: plant positions (m, rad; modal q in m), rates, torques, measurements
_STEP_POSE, _STEP_ELASTIC, _STEP_RATE, _STEP_TORQUE = 1e-7, 1e-8, 1e-6, 1e-3
_STEP_INPUTS = np.array([1e-7] * 6 + [1e-6] * 6 + [1e-9] * 8 + [1e-7] * 3 + [1e-6] * 3)


@dataclass(frozen=True)
class Mode:
    """One eigenvalue of the one-period map, as a continuous-time mode."""

    eigenvalue: tuple[float, float]  # lambda (real, imaginary), the one with imaginary part >= 0
    magnitude: float  # |lambda| per period
    frequency_hz: float  # |arg lambda| / (2 pi h): up to the Nyquist frequency
    growth_rate: float  # ln |lambda| / h, 1/s (> 0 grows)
    damping_ratio: float  # -Re(s) / |s| of s = ln(lambda) / h
    states: str  # the state groups that carry most of the mode


@dataclass(frozen=True)
class StabilityPoint:
    """The sampled loop linearized at one instant of a run.

    ``spectral_radius`` and ``modes`` are the whole loop's, the adaptation included;
    ``held_radius`` and ``held_mode`` the loop's with a_hat held at its value (the feedback
    loop alone: plant, hold, estimator, control law). ``margin`` = 1 - held_radius.
    """

    time: float
    a_hat: tuple[float, float, float, float]
    spectral_radius: float  # over the non-neutral modes
    modes: tuple[Mode, ...]  # least stable first
    neutral_modes: int
    held_radius: float
    held_mode: Mode | None
    margin: float


@dataclass
class StabilityReport:
    """Stability along a run of one controller configuration at one sample rate."""

    config: dict
    sample_rate_hz: float
    points: list[StabilityPoint] = field(default_factory=list)
    error: str | None = None  # a run that ended early: the points before it are kept

    @property
    def stable(self) -> bool:
        """The feedback loop is stable at every point (a_hat held), and so is the whole loop at
        the last point when the run ends at rest (where its linearization is exact)."""
        if not self.points or self.error:
            return False
        return all(p.margin > 0.0 for p in self.points)

    @property
    def worst(self) -> StabilityPoint:
        return min(self.points, key=lambda p: p.margin)

    def as_dict(self) -> dict:
        return {"config": self.config, "sample_rate_hz": self.sample_rate_hz, "stable": self.stable,
                "error": self.error, "points": [asdict(p) for p in self.points]}


@dataclass(frozen=True)
class LinearizedLoop:
    """The one-period map of plant and controller and the names of its state groups.

    Its state is (z, z') of the plant, then the controller's state at ``controller_indices``,
    then the ``transit`` torques in transit of an actuation ``delay`` (newest first: the
    torques given at the samples k-1, k-2, ...; the oldest is the one acting at sample k, as
    the plant holds them, torque-constant errors applied) (:func:`loop_state` reads it).
    """

    matrix: np.ndarray
    groups: tuple[tuple[str, slice], ...]
    period: float
    controller_indices: np.ndarray
    delay: float = 0.0
    transit: int = 0


def split_delay(delay: float, period: float) -> tuple[int, float]:
    """A delay as d = m T + f with 0 <= f < T, as the plant schedules it: over each period the
    plant sees the command of sample k-m-1 for the first f seconds, then that of k-m (a torque
    due within the plant's DUE_TOLERANCE of a period's boundary acts from the boundary)."""
    if not (math.isfinite(delay) and delay >= 0.0):
        raise ValueError(f"delay = {delay!r} s: must be a finite number >= 0")
    if not (math.isfinite(period) and period > 0.0):
        raise ValueError(f"period = {period!r} s: must be a finite number > 0")
    whole = math.floor(delay / period)
    fraction = delay - whole * period
    if fraction >= period - DUE_TOLERANCE:
        whole, fraction = whole + 1, 0.0
    elif fraction <= DUE_TOLERANCE:
        fraction = 0.0
    return whole, fraction


def transit_count(delay: float, period: float) -> int:
    """How many torques a delay keeps in transit at a sample: m + (1 if f > 0)."""
    whole, fraction = split_delay(delay, period)
    return whole + (1 if fraction > 0.0 else 0)


def loop_state(plant: Plant, controller: Controller, loop: LinearizedLoop) -> np.ndarray:
    """The loop's state vector, in the layout of ``loop.matrix``."""
    state = plant.get_state()
    parts = [state.z, state.z_rate, controller.get_state()[loop.controller_indices]]
    if loop.transit:
        pending = np.asarray(state.pending).reshape(-1, 7)
        if len(pending) >= loop.transit:
            raise ValueError(f"the plant holds {len(pending)} torques in transit: a delay of {loop.delay} s at "
                             f"{loop.period} s has at most {loop.transit - 1} pending beside the one acting")
        # torques not given yet at the start of a run: the plant keeps the acting one meanwhile
        parts += [row[1:] for row in pending[::-1]] + [state.applied] * (loop.transit - len(pending))
    return np.concatenate(parts)


def set_loop_state(plant: Plant, controller: Controller, loop: LinearizedLoop, x: np.ndarray) -> None:
    """Put the loop into state ``x`` (the layout of ``loop.matrix``), the torques in transit as
    the plant would hold them had they been given at the samples before."""
    n = plant.dof
    state = plant.get_state()
    x = np.asarray(x, dtype=float)
    count = len(loop.controller_indices)
    applied, pending = state.applied, state.pending
    if loop.transit:
        torques = x[2 * n + count:].reshape(loop.transit, 6)
        applied = torques[-1].copy()
        due = state.time + loop.delay - loop.period * np.arange(1, loop.transit)  # given at k-1, k-2, ...
        pending = np.column_stack((due, torques[:-1]))[::-1].copy()  # soonest due first
    plant.set_state(PlantState(state.time, x[:n].copy(), x[n:2 * n].copy(), state.step_size, state.counters,
                               state.chart, applied, pending))
    data = controller.get_state()
    data[loop.controller_indices] = x[2 * n:2 * n + count]
    controller.set_state(data)


def _plant_outputs(plant: Plant) -> np.ndarray:
    o = plant.outputs()
    return np.concatenate((o.theta, o.omega, o.strain, o.payload_pose, o.payload_rate))


def _plant_linearization(plant: Plant, tau: np.ndarray):
    """A, B of z'' = f(z, z', tau) at the plant's state (its joint friction included: the
    plant's own equations of motion), and H of its outputs."""
    state = plant.get_state()
    z0, v0 = state.z, state.z_rate
    n = plant.dof
    a = np.zeros((2 * n, 2 * n))
    a[:n, n:] = np.eye(n)
    b = np.zeros((2 * n, 6))
    h = np.zeros((26, 2 * n))
    steps = np.array([_STEP_POSE] * 3 + [_STEP_ELASTIC] * (n - 3) + [_STEP_RATE] * n)
    for i in range(2 * n):
        e = np.zeros(2 * n)
        e[i] = steps[i]
        up, down = (z0 + e[:n], v0 + e[n:]), (z0 - e[:n], v0 - e[n:])
        a[n:, i] = (plant.acceleration(tau, *up) - plant.acceleration(tau, *down)) / (2 * steps[i])
        plant.set_state(PlantState(state.time, up[0], up[1], state.step_size, chart=state.chart))
        high = _plant_outputs(plant)
        plant.set_state(PlantState(state.time, down[0], down[1], state.step_size, chart=state.chart))
        h[:, i] = (high - _plant_outputs(plant)) / (2 * steps[i])
    plant.set_state(state)
    for j in range(6):
        e = np.zeros(6)
        e[j] = _STEP_TORQUE
        b[n:, j] = (plant.acceleration(tau + e) - plant.acceleration(tau - e)) / (2 * _STEP_TORQUE)
    return a, b, h


def _controller_states(controller: Controller) -> tuple[np.ndarray, tuple[tuple[str, slice], ...]]:
    """Indices of the controller's state that the linearization perturbs, and their groups."""
    config = controller.config
    modes = controller.parameters.estimator.arms[0].tip_phi.shape[1]
    indices, groups = [], []
    if config.mode == "adaptive":
        indices += list(range(S_A_HAT, S_A_HAT + 4))
        groups.append(("a_hat", slice(0, 4)))
    start = len(indices)
    if config.estimator == "observer":
        first = S_ESTIMATOR + estimation_module.E_OBSERVER
        indices += list(range(first, first + 9))
        groups.append(("observer", slice(start, start + 9)))
    else:
        first = S_ESTIMATOR + estimation_module.E_PREVIOUS
        indices += list(range(first, first + 8 * modes))
        groups.append(("rate filter", slice(start, start + 8 * modes)))
    return np.array(indices, dtype=int), tuple(groups)


def _controller_linearization(controller: Controller, measurements: np.ndarray, indices: np.ndarray):
    """Torques and the perturbed part of the next state against measurements and state (the
    measurements the law reads: the payload pose and rate only with the ideal sensor)."""
    saved = controller.get_state()
    read = 26 if controller.config.ideal_payload_sensor else 20

    def sample(state, inputs):
        controller.set_state(state)
        tau = controller.step_flat(inputs)[:6].copy()
        return tau, controller.get_state()[indices]

    tau0, _ = sample(saved, measurements)
    d_input = np.zeros((6, 26))
    e_input = np.zeros((len(indices), 26))
    for j in range(read):
        e = np.zeros(26)
        e[j] = _STEP_INPUTS[j]
        (t1, x1), (t2, x2) = sample(saved, measurements + e), sample(saved, measurements - e)
        d_input[:, j] = (t1 - t2) / (2 * e[j])
        e_input[:, j] = (x1 - x2) / (2 * e[j])
    d_state = np.zeros((6, len(indices)))
    e_state = np.zeros((len(indices), len(indices)))
    for jj, j in enumerate(indices):
        step = 1e-7 * max(1.0, abs(saved[j]))
        up, down = saved.copy(), saved.copy()
        up[j] += step
        down[j] -= step
        (t1, x1), (t2, x2) = sample(up, measurements), sample(down, measurements)
        d_state[:, jj] = (t1 - t2) / (2 * step)
        e_state[:, jj] = (x1 - x2) / (2 * step)
    controller.set_state(saved)
    return tau0, d_input, e_input, d_state, e_state


@dataclass(frozen=True)
class _Pieces:
    """The loop's parts linearized at one instant, before the hold and the delay compose them:
    the plant's x' = A x + B tau (x = (z, z')) and outputs y = H x, the controller's
    tau = D_y y + D_c c and c+ = E_y y + E_c c, the drives' torque gains."""

    a: np.ndarray
    b: np.ndarray
    h: np.ndarray
    d_input: np.ndarray
    e_input: np.ndarray
    d_state: np.ndarray
    e_state: np.ndarray
    gains: np.ndarray
    period: float
    indices: np.ndarray
    groups: tuple[tuple[str, slice], ...]  # the plant's and the controller's


def _pieces(plant: Plant, controller: Controller) -> _Pieces:
    period = controller.config.sample_period
    measurements = _plant_outputs(plant)
    indices, controller_groups = _controller_states(controller)
    tau, d_input, e_input, d_state, e_state = _controller_linearization(controller, measurements, indices)
    # the torque acting at the start of the period: this sample's without a delay, else the plant's
    acting = plant.get_state().applied if plant.actuators.delay > 0.0 else tau * plant.actuators.torque_gains
    a, b, h = _plant_linearization(plant, acting)
    n = plant.dof
    modes = (n - 3) // 4
    beams = ("B1", "B2", "B5", "B4")
    # the chart's three coordinates: the payload pose, or three joint angles near an arm's stretch
    names = plant.coordinate_names()[:3]
    chart = "payload" if names[0].startswith("payload") else "joints " + ",".join(name.split("_")[-1] for name in names)
    groups = [(chart, slice(0, 3)), (f"{chart} rate", slice(n, n + 3))]
    for b_index, name in enumerate(beams):
        groups.append((f"{name}", slice(3 + b_index * modes, 3 + (b_index + 1) * modes)))
        groups.append((f"{name} rate", slice(n + 3 + b_index * modes, n + 3 + (b_index + 1) * modes)))
    groups += [(name, slice(2 * n + s.start, 2 * n + s.stop)) for name, s in controller_groups]
    return _Pieces(a, b, h, d_input, e_input, d_state, e_state, plant.actuators.torque_gains, period, indices,
                   tuple((g, s) for g, s in groups if s.stop > s.start))


def _hold(a: np.ndarray, b: np.ndarray, duration: float) -> tuple[np.ndarray, np.ndarray]:
    """exp(A t) and integral_0^t exp(A s) ds B over ``duration`` (a torque held)."""
    n2 = a.shape[0]
    augmented = np.zeros((n2 + b.shape[1], n2 + b.shape[1]))
    augmented[:n2, :n2] = a
    augmented[:n2, n2:] = b
    held = scipy.linalg.expm(augmented * duration)
    return held[:n2, :n2], held[:n2, n2:]


def _compose(p: _Pieces, delay: float) -> LinearizedLoop:
    """The one-period map of the parts with an actuation ``delay`` = m T + f: the plant sees
    the torque of sample k-m-1 for the first f seconds of the period, then that of k-m; the
    state carries the torques in transit."""
    period = p.period
    whole, fraction = split_delay(delay, period)
    transit = whole + (1 if fraction > 0.0 else 0)
    n2 = p.a.shape[0]
    nc = len(p.indices)
    size = n2 + nc + 6 * transit
    gain = np.diag(p.gains)
    feedback_x = gain @ p.d_input @ p.h  # the torque given now (as the drives apply it) from x and c
    feedback_c = gain @ p.d_state
    m = np.zeros((size, size))
    m[n2:n2 + nc, :n2] = p.e_input @ p.h
    m[n2:n2 + nc, n2:n2 + nc] = p.e_state
    slot = [slice(n2 + nc + 6 * i, n2 + nc + 6 * (i + 1)) for i in range(transit)]  # slot i: given at k-1-i

    def acting(columns: np.ndarray, which: int) -> None:  # x+ += columns @ (torque of sample k - which)
        if which == 0:
            m[:n2, :n2] += columns @ feedback_x
            m[:n2, n2:n2 + nc] += columns @ feedback_c
        else:
            m[:n2, slot[which - 1]] += columns

    if fraction == 0.0:
        a_d, b_d = _hold(p.a, p.b, period)
        m[:n2, :n2] += a_d
        acting(b_d, whole)
    else:
        a_first, b_first = _hold(p.a, p.b, fraction)
        a_then, b_then = _hold(p.a, p.b, period - fraction)
        m[:n2, :n2] += a_then @ a_first
        acting(a_then @ b_first, whole + 1)
        acting(b_then, whole)
    if transit:
        m[slot[0], :n2] = feedback_x
        m[slot[0], n2:n2 + nc] = feedback_c
        for i in range(1, transit):
            m[slot[i], slot[i - 1]] = np.eye(6)
    groups = p.groups + ((("torques in transit", slice(n2 + nc, size)),) if transit else ())
    return LinearizedLoop(m, groups, period, p.indices, float(delay), transit)


def linearize(plant: Plant, controller: Controller) -> LinearizedLoop:
    """The one-period map of the sampled loop at the plant's and controller's current states,
    through the plant's actuator model: its delay (the torques in transit join the state), its
    torque-constant errors and its joints' friction."""
    return _compose(_pieces(plant, controller), plant.actuators.delay)


def modes_of(loop: LinearizedLoop) -> tuple[list[Mode], int]:
    """The loop's modes, least stable first (one of each conjugate pair), and the number of
    neutral ones (|lambda - 1| tiny). A mode's ``states`` are the groups with the largest
    participation factors |l_i r_i| (left and right eigenvectors: independent of units)."""
    values, left, right = scipy.linalg.eig(loop.matrix, left=True, right=True)
    found, neutral = [], 0
    for k in np.argsort(-np.abs(values)):
        value = complex(values[k])
        if abs(value - 1.0) < NEUTRAL_TOLERANCE:
            neutral += 1
            continue
        if value.imag < 0.0:
            continue
        magnitude = abs(value)
        s = complex(math.log(magnitude), math.atan2(value.imag, value.real)) / loop.period if magnitude > 0 \
            else complex(-math.inf, 0.0)
        participation = np.abs(left[:, k].conj() * right[:, k])
        share = sorted(((float(participation[sl].sum()), name) for name, sl in loop.groups), reverse=True)
        total = sum(x for x, _ in share) or 1.0
        carriers = ", ".join(name for x, name in share[:3] if x > 0.15 * total)
        damping = -s.real / abs(s) if math.isfinite(s.real) and abs(s) > 0 else 1.0
        found.append(Mode(eigenvalue=(value.real, value.imag), magnitude=magnitude,
                          frequency_hz=abs(s.imag) / (2 * math.pi), growth_rate=s.real,
                          damping_ratio=damping, states=carriers))
    return found, neutral


def _without(loop: LinearizedLoop, name: str) -> LinearizedLoop:
    """The map without the states of group ``name``: with a_hat held those are constant by
    construction, their eigenvalues exactly 1 (numerically 1 +- 1e-9), and the rest of the map
    (block triangular) keeps the feedback loop's own eigenvalues."""
    keep = np.ones(loop.matrix.shape[0], dtype=bool)
    for group, sl in loop.groups:
        if group == name:
            keep[sl] = False
    position = np.cumsum(keep) - 1
    groups = tuple((g, slice(int(position[sl.start]), int(position[sl.stop - 1]) + 1))
                   for g, sl in loop.groups if g != name)
    return LinearizedLoop(loop.matrix[np.ix_(keep, keep)], groups, loop.period, loop.controller_indices)


def point(plant: Plant, controller: Controller) -> StabilityPoint:
    """The stability of the loop at the current states, with and without the adaptation."""
    modes, neutral = modes_of(linearize(plant, controller))
    held = controller
    if controller.config.mode == "adaptive":
        held = Controller(controller.config.replace(adaptation_gain=(0.0, 0.0, 0.0, 0.0)))
        held.set_state(controller.get_state())
    held_modes = modes_of(_without(linearize(plant, held), "a_hat"))[0] if held is not controller else modes
    held_radius = held_modes[0].magnitude if held_modes else 0.0
    return StabilityPoint(time=controller.time, a_hat=tuple(float(a) for a in controller.a_hat),
                          spectral_radius=modes[0].magnitude if modes else 0.0, modes=tuple(modes),
                          neutral_modes=neutral, held_radius=held_radius,
                          held_mode=held_modes[0] if held_modes else None, margin=1.0 - held_radius)


def analyze(config: ControllerConfig, times=None, plant_parameters: PlantParameters | None = None,
            stop_time: float | None = None, progress=None) -> StabilityReport:
    """Run ``config`` in closed loop with exact signals and linearize at each of ``times``
    (default: every second of the motion and the end of the hold). A run that fails keeps
    the points before it."""
    plant = Plant(default_parameters(modes_per_beam=2) if plant_parameters is None else plant_parameters)
    controller = Controller(config)
    period = config.sample_period
    stop = config.trajectory.duration + HOLD_TIME if stop_time is None else stop_time
    times = sorted(np.arange(1.0, stop, 1.0).tolist() + [stop]) if times is None else sorted(times)
    report = StabilityReport(config=_config_dict(config), sample_rate_hz=1.0 / period)
    samples = [max(1, round(t / period)) for t in times]
    k = 0
    for target in samples:
        while k < target:
            out = plant.outputs()
            command = controller.step(Measurements(out.theta, out.omega, out.strain, out.payload_pose,
                                                   out.payload_rate))
            try:
                plant.step(period, command.tau)
            except Exception as failure:  # noqa: BLE001 - the plant's own error, kept in the report
                report.error = f"the run ended at t = {k * period:.3f} s: {failure}"
                return report
            k += 1
        report.points.append(point(plant, controller))
        if progress is not None:
            progress(report.points[-1])
    return report


def at_rest(config: ControllerConfig, plant_parameters: PlantParameters | None = None) -> StabilityPoint:
    """The loop at rest during the hold after the motion, at the start point where the circle
    ends (the plant's initial configuration), with a_hat at its initial value."""
    plant = Plant(default_parameters(modes_per_beam=2) if plant_parameters is None else plant_parameters)
    controller = Controller(config)
    state = controller.get_state()
    state[4] = round((config.trajectory.duration + 0.5 * HOLD_TIME) / config.sample_period)
    controller.set_state(state)
    out = plant.outputs()  # one sample starts the estimator; the plant stays where it is
    controller.step(Measurements(out.theta, out.omega, out.strain, out.payload_pose, out.payload_rate))
    return point(plant, controller)


def _config_dict(config: ControllerConfig) -> dict:
    keys = ("mode", "mu", "load_share", "omega_c", "sample_period", "estimator", "observer_bandwidth_hz",
            "rate_filter_hz", "ideal_payload_sensor", "modes_per_beam", "implementation")
    return {k: getattr(config, k) for k in keys}


def table(report: StabilityReport) -> str:
    """The report as text: one line per point, the feedback loop's least stable mode and the
    whole loop's."""
    c = report.config
    lines = [f"sampled loop at {report.sample_rate_hz:g} Hz: mode {c['mode']}, C1 {c['load_share']}, mu {c['mu']}, "
             f"Omega_c {c['omega_c']}, estimator {c['estimator']}"
             + (f" ({c['observer_bandwidth_hz']:g} Hz)" if c["estimator"] == "observer" else "")
             + (", ideal payload sensor" if c["ideal_payload_sensor"] else ""),
             ("a_hat held (the feedback loop) | with the adaptation (frozen at each instant); a mode as "
              "f (Hz), growth (1/s) [carried by]"),
             (f"{'t (s)':>7s} {'m_hat':>7s} {'held':>8s} {'margin':>9s} {'least stable, a_hat held':46s} "
              f"{'whole':>8s}  least stable")]

    def mode(m: Mode | None) -> str:
        return "-" if m is None else f"{m.frequency_hz:6.1f} Hz {m.growth_rate:+8.2f} [{m.states}]"

    for p in report.points:
        lines.append(f"{p.time:7.2f} {p.a_hat[0]:7.2f} {p.held_radius:8.5f} {p.margin:+9.5f} {mode(p.held_mode):46s} "
                     f"{p.spectral_radius:8.5f}  {mode(p.modes[0] if p.modes else None)}")
    if report.error:
        lines.append(report.error)
    if report.points:
        worst = report.worst
        lines.append(("stable at every point" if report.stable else "NOT stable")
                     + f" with a_hat held: least margin {worst.margin:+.5f} (radius {worst.held_radius:.5f}) at "
                     f"t = {worst.time:.2f} s; with the adaptation the frozen radius reaches "
                     f"{max(p.spectral_radius for p in report.points):.5f} (frozen eigenvalues of a time-varying "
                     "loop: exact only at rest)")
    return "\n".join(lines)


def plot(reports: dict[str, StabilityReport], path, x: str | dict = "time", held_only: bool = False,
         x_label: str | None = None) -> None:
    """Eigenvalues on the unit circle (left) and the growth rate of each report's least stable
    mode, ln(spectral radius) / period, against ``x`` ("time", "m_hat", or each report's x values by label) (right; symmetric log
    axis, so that the few per second around zero stay legible beside hundreds), one colour
    per report; ``held_only``: only the loop with a_hat held (at rest the two agree)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_circle, ax_radius) = plt.subplots(1, 2, figsize=(11, 4.8))
    angle = np.linspace(0.0, 2 * np.pi, 400)
    ax_circle.plot(np.cos(angle), np.sin(angle), "k-", lw=0.8)
    for k, (label, report) in enumerate(reports.items()):
        colour = f"C{k}"
        values = np.array([m.eigenvalue for p in report.points for m in p.modes])
        if len(values):
            values = np.concatenate((values, values * [1, -1]))
            ax_circle.plot(values[:, 0], values[:, 1], ".", color=colour, ms=3, label=label)
        xs = x[label] if isinstance(x, dict) else [p.time if x == "time" else p.a_hat[0] for p in report.points]
        growth = np.log([p.held_radius for p in report.points]) * report.sample_rate_hz
        ax_radius.plot(xs, growth, "o-", color=colour, ms=3, label=f"{label}, a_hat held")
        if not held_only:
            ax_radius.plot(xs, np.log([p.spectral_radius for p in report.points]) * report.sample_rate_hz, "x:",
                           color=colour, ms=3, label=f"{label}, with the adaptation")
    ax_circle.set_aspect("equal")
    ax_circle.set_xlabel("Re lambda")
    ax_circle.set_ylabel("Im lambda")
    ax_circle.set_title("eigenvalues of the one-period map")
    ax_circle.legend(fontsize=8, loc="lower left")
    ax_radius.axhline(0.0, color="k", lw=0.8)
    ax_radius.set_xlabel(x_label or ("t (s)" if x == "time" else "m_hat (kg), held"))
    ax_radius.set_ylabel("ln(spectral radius) / period (1/s)")
    ax_radius.set_yscale("symlog", linthresh=1.0)
    ax_radius.set_title("growth rate of the least stable mode (above 0: unstable)")
    ax_radius.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def held_masses(config: ControllerConfig, masses, plant_parameters: PlantParameters | None = None) -> StabilityReport:
    """The loop at rest with m_hat held at each of ``masses`` (the other estimates at the
    payload's): how much estimated mass the sampled loop takes."""
    report = StabilityReport(config=_config_dict(config), sample_rate_hz=1.0 / config.sample_period)
    a = tuple(float(v) for v in true_payload_parameters())
    for mass in masses:
        held = config.replace(mode="adaptive", adaptation_gain=(0.0, 0.0, 0.0, 0.0), a_hat_initial=(float(mass), *a[1:]),
                              adaptation_bounds=None)
        report.points.append(at_rest(held, plant_parameters))
    return report
