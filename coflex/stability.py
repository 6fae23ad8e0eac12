"""Linear stability of the sampled closed loop: plant, zero-order hold, actuation delay,
controller, estimator.

Over one sample period the loop is a map x_{k+1} = Phi_k(x_k) of the plant's state (z, z'),
the controller's (a_hat, the estimator's filter) and the torques in transit of an actuation
delay. Linearized at a sample, it tells how small perturbations grow over that period.

- The plant's continuous dynamics z'' = f(z, z', tau) (its joint friction included) are
  linearized by central differences (A, B) and discretized exactly over the period with the
  torque held (expm of [[A, B], [0, 0]] t); its outputs (encoders, joint rates, gauges, the
  true payload pose and rate) by central differences too (H).
- A delay d = m T + f (0 <= f < T) as the plant's actuator model schedules it: over each
  period the plant sees the torque of sample k-m-1 for the first f seconds, then that of k-m;
  the m (f = 0) or m + 1 torques given and not yet done join the state.
- The controller's sample (torques and next state from measurements and state) by central
  differences of the controller's own step, so the analysis covers exactly the law that runs.

At rest the loop is time-invariant and its eigenvalues are exact: |lambda| > 1 grows by
|lambda| per period (there the regressor vanishes and a_hat does not move: its four
eigenvalues are exactly 1, neutral, reported apart). Along the motion the loop is
time-varying and frozen eigenvalues prove nothing: :func:`analyze` multiplies the one-period
maps along the actual run into state-transition matrices and judges the growth from each
window's start to the end of the run (finite-time exponents). docs/stability.md says how.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field

import numpy as np
import scipy.linalg

from coflex.controller import (
    Controller,
    ControllerConfig,
    ControllerError,
    Measurements,
    true_payload_parameters,
)
from coflex.controller import estimation as estimation_module
from coflex.controller.law import S_ESTIMATOR, state_offsets
from coflex.controller.trajectory import CircleTrajectory
from coflex.plant import (
    ActuatorModel,
    Plant,
    PlantError,
    PlantState,
    SensorModel,
    Sensors,
    default_parameters,
)
from coflex.plant.integrator import DUE_TOLERANCE
from coflex.plant.parameters import PlantParameters

from .closed_loop import HOLD_TIME

NEUTRAL_TOLERANCE = 1e-9  # |lambda - 1| below this: a neutral (parameter) mode
ADAPTED = ("a_hat", "friction")  # the adapted estimates: held, the loop is the feedback loop alone
# central-difference steps: plant positions (m, rad; modal q in m), rates, torques, measurements
_STEP_POSE, _STEP_ELASTIC, _STEP_RATE, _STEP_TORQUE = 1e-7, 1e-8, 1e-6, 1e-3
_STEP_INPUTS = np.array([1e-7] * 6 + [1e-6] * 6 + [1e-9] * 8 + [1e-7] * 3 + [1e-6] * 3)
STRIDE = 10  # samples between two linearizations along a run (20 ms at 2 ms)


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
    a_hat: tuple[float, ...]  # the four estimates
    spectral_radius: float  # over the non-neutral modes
    modes: tuple[Mode, ...]  # least stable first
    neutral_modes: int
    held_radius: float
    held_mode: Mode | None
    margin: float


@dataclass(frozen=True)
class Growth:
    """How much the linearized loop grows from ``start`` to ``stop`` (s) of a run: the spectral
    radius of the state-transition matrix (the one-period maps along the run multiplied),
    ``growth``, and ``exponent`` = ln(growth) / (stop - start), 1/s (the finite-time
    exponent; below 0: it decays), for the feedback loop (a_hat held at its values along the
    run) and, ``whole_*``, with the adaptation's states (whose parameter directions are
    neutral at rest, so their exponent cannot be below 0 where the run ends at rest)."""

    start: float
    stop: float
    growth: float
    exponent: float
    whole_growth: float
    whole_exponent: float


@dataclass(frozen=True)
class Window:
    """One window of a run: the growth over it (``over``, a diagnostic: a perturbation may grow
    for a while and decay later) and from its start to the end of the run (``to_end``: the
    verdict's, has a perturbation of that instant grown by the end?)."""

    over: Growth
    to_end: Growth

    @property
    def start(self) -> float:
        return self.over.start

    @property
    def stop(self) -> float:
        return self.over.stop


@dataclass
class StabilityReport:
    """Stability along a run of one controller configuration at one sample rate, or at rest.

    Along a run (``windows``), the verdict is the growth along it: from every window's start
    to the end of the run, the feedback loop's exponent below 0. The frozen-time ``points``
    are a diagnostic there (eigenvalues of a time-varying loop prove nothing); at rest (a
    report of points only) they are exact.
    """

    config: dict
    sample_rate_hz: float
    points: list[StabilityPoint] = field(default_factory=list)
    error: str | None = None  # a run that ended early: what it measured before is kept
    windows: list[Window] = field(default_factory=list)
    delay: float = 0.0  # s, the actuation delay
    actuators: dict | None = None
    sensors: str = "exact"
    window_length: float | None = None  # s; None: a report at rest
    stride: int = 1
    chart_changes: int = 0

    @property
    def along_run(self) -> bool:
        """A report of a run (:func:`analyze`), not of the loop at rest."""
        return self.window_length is not None

    @property
    def stable(self) -> bool:
        """Along a run: it ran to the end, and from every window's start to the end the feedback
        loop's exponent is below 0. At rest: the feedback loop's spectral radius (a_hat held) is
        below 1 at every point (exact there)."""
        if self.error:
            return False
        if self.along_run:
            return bool(self.windows) and all(w.to_end.exponent < 0.0 for w in self.windows)
        return self.frozen_stable

    @property
    def frozen_stable(self) -> bool:
        """Every frozen point's feedback loop (a_hat held) has its spectral radius below 1."""
        return bool(self.points) and all(p.margin > 0.0 for p in self.points)

    @property
    def worst(self) -> StabilityPoint:
        return min(self.points, key=lambda p: p.margin)

    @property
    def worst_window(self) -> Window:
        """The window whose start the loop grows most from, to the end of the run."""
        return max(self.windows, key=lambda w: w.to_end.exponent)

    @property
    def largest_exponent(self) -> float:
        """The verdict's number: the largest exponent from a window's start to the end, 1/s
        (nan without windows)."""
        return self.worst_window.to_end.exponent if self.windows else math.nan

    def as_dict(self) -> dict:
        return {"config": self.config, "sample_rate_hz": self.sample_rate_hz, "stable": self.stable,
                "frozen_stable": self.frozen_stable,
                "largest_exponent": self.largest_exponent if self.windows else None,
                "delay": self.delay, "actuators": self.actuators, "sensors": self.sensors,
                "window_length": self.window_length, "stride": self.stride, "chart_changes": self.chart_changes,
                "error": self.error, "windows": [_finite(asdict(w)) for w in self.windows],
                "points": [asdict(p) for p in self.points]}


def _finite(value):
    """``value`` with its infinite floats (a growth beyond a float's range) as None, for JSON."""
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    return None if isinstance(value, float) and not math.isfinite(value) else value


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
    """The controller's 26 measurements (theta, omega, strain, payload pose and rate): the
    first entries of :meth:`plant.Plant.signals`."""
    return plant.signals()[:26].copy()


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
    """Indices of the controller's state that the linearization perturbs, and their groups: every
    part the next sample reads (the prediction's memory with an actuation delay, the friction
    estimates when they adapt)."""
    config = controller.config
    modes = controller.parameters.estimator.arms[0].tip_phi.shape[1]
    offsets = state_offsets(controller.parameters)
    indices: list[int] = []
    groups: list[tuple[str, slice]] = []

    def add(name: str, part: slice) -> None:
        groups.append((name, slice(len(indices), len(indices) + part.stop - part.start)))
        indices.extend(range(part.start, part.stop))

    if config.mode == "adaptive":
        add("a_hat", offsets["a_hat"])
        if config.adapt_friction:
            add("friction", offsets["friction"])
    start = len(indices)
    if config.estimator == "observer":
        first = S_ESTIMATOR + estimation_module.E_OBSERVER
        indices += list(range(first, first + 9))
        groups.append(("observer", slice(start, start + 9)))
    else:
        first = S_ESTIMATOR + estimation_module.E_PREVIOUS
        indices += list(range(first, first + 8 * modes))
        groups.append(("rate filter", slice(start, start + 8 * modes)))
    if config.actuation_delay > 0.0:  # the prediction over the delay (controller/prediction.py)
        add("previous rates", offsets["rates"])
        add("free acceleration", offsets["free"])
        add("torques given", offsets["torques"])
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


def _pieces(plant: Plant, controller: Controller, measurements: np.ndarray | None = None) -> _Pieces:
    """The parts at the current states; the controller's at ``measurements`` (default: the
    plant's exact signals)."""
    period = controller.config.sample_period
    measurements = _plant_outputs(plant) if measurements is None else measurements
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


def _without(loop: LinearizedLoop, names: tuple[str, ...]) -> LinearizedLoop:
    """The map without the states of groups ``names``. For :data:`ADAPTED`: the loop with the
    estimates held at their values (the adaptation's rows dropped; the torques and every other
    state's update read the estimates before this sample's adaptation step, so the rest of the
    map is the feedback loop's own, and its eigenvalues are the held loop's)."""
    keep = _keep(loop, names)
    position = np.cumsum(keep) - 1
    groups = tuple((g, slice(int(position[sl.start]), int(position[sl.stop - 1]) + 1))
                   for g, sl in loop.groups if g not in names)
    return LinearizedLoop(loop.matrix[np.ix_(keep, keep)], groups, loop.period, loop.controller_indices,
                          loop.delay, loop.transit)


def _keep(loop: LinearizedLoop, names: tuple[str, ...]) -> np.ndarray:
    keep = np.ones(loop.matrix.shape[0], dtype=bool)
    for group, sl in loop.groups:
        if group in names:
            keep[sl] = False
    return keep


def _point(loop: LinearizedLoop, controller: Controller) -> StabilityPoint:
    modes, neutral = modes_of(loop)
    held_modes = modes_of(_without(loop, ADAPTED))[0] if controller.config.mode == "adaptive" else modes
    held_radius = held_modes[0].magnitude if held_modes else 0.0
    return StabilityPoint(time=controller.time, a_hat=tuple(float(a) for a in controller.a_hat),
                          spectral_radius=modes[0].magnitude if modes else 0.0, modes=tuple(modes),
                          neutral_modes=neutral, held_radius=held_radius,
                          held_mode=held_modes[0] if held_modes else None, margin=1.0 - held_radius)


def point(plant: Plant, controller: Controller) -> StabilityPoint:
    """The stability of the loop at the current states, with and without the adaptation (the
    plant's actuator model included: its delay's torques in transit are part of the state)."""
    return _point(linearize(plant, controller), controller)


def _fast(config: ControllerConfig) -> ControllerConfig:
    """The compiled implementation of the same law where it can follow the trajectory (the two
    agree to rounding; a run's linearizations call the law some 70 times per sample)."""
    if config.implementation == "python" and type(config.trajectory) is CircleTrajectory:
        return config.replace(implementation="compiled")
    return config


def _actuators(actuators: ActuatorModel | None, delay: float | None) -> ActuatorModel:
    model = ActuatorModel.ideal() if actuators is None else actuators
    return model if delay is None else model.replace(delay=float(delay))


class _Product:
    """A product of one-period maps, kept as a matrix of unit size and its log scale (a run's
    growth or decay stays in range)."""

    def __init__(self, matrix: np.ndarray, log_scale: float = 0.0):
        self.matrix = matrix
        self.log_scale = log_scale

    @classmethod
    def identity(cls, size: int) -> _Product:
        return cls(np.eye(size))

    def apply(self, step: np.ndarray) -> None:
        self.matrix = step @ self.matrix
        self._rescale()

    def then(self, later: _Product) -> _Product:
        """This product followed by ``later``."""
        product = _Product(later.matrix @ self.matrix, self.log_scale + later.log_scale)
        product._rescale()
        return product

    def _rescale(self) -> None:
        size = float(np.abs(self.matrix).max())
        if size > 1e30 or 0.0 < size < 1e-30:
            self.matrix = self.matrix / size
            self.log_scale += math.log(size)

    def log_radius(self) -> float:
        radius = float(np.max(np.abs(np.linalg.eigvals(self.matrix))))
        return self.log_scale + math.log(radius) if radius > 0.0 else -math.inf


def _growth(start: float, stop: float, held: _Product, whole: _Product) -> Growth:
    span = stop - start
    h, w = held.log_radius(), whole.log_radius()
    return Growth(start, stop, _exp(h), h / span, _exp(w), w / span)


def _exp(value: float) -> float:
    return math.exp(value) if value < 709.0 else math.inf


def _factor(growth: float, exponent: float, span: float) -> str:
    """A growth factor for the table: e^(exponent span) where it does not fit a float."""
    return f"{growth:10.4g}" if math.isfinite(growth) else f"{'e^' + format(exponent * span, '.0f'):>10s}"


def _chart_jacobian(plant: Plant, old) -> np.ndarray:
    """d (z, z') in the plant's current chart / d (z, z') in chart ``old``, at the current state
    (central differences through :meth:`plant.Plant.set_chart`)."""
    n = plant.dof
    current = plant.get_state()
    assert current.chart is not None, "a flexible plant always has a chart"
    plant.set_chart(old.pivot)
    before = plant.get_state()
    steps = np.array([_STEP_POSE] * 3 + [_STEP_ELASTIC] * (n - 3) + [_STEP_RATE] * n)
    jacobian = np.zeros((2 * n, 2 * n))
    for i in range(2 * n):
        columns = []
        for sign in (1.0, -1.0):
            x = np.concatenate((before.z, before.z_rate))
            x[i] += sign * steps[i]
            plant.set_state(PlantState(before.time, x[:n], x[n:], before.step_size, chart=before.chart))
            plant.set_chart(current.chart.pivot)
            moved = plant.get_state()
            columns.append(np.concatenate((moved.z, moved.z_rate)))
        jacobian[:, i] = (columns[0] - columns[1]) / (2 * steps[i])
    plant.set_state(current)
    return jacobian


def analyze(config: ControllerConfig, times=None, plant_parameters: PlantParameters | None = None,
            stop_time: float | None = None, progress=None, *, delay: float | None = None,
            actuators: ActuatorModel | None = None, sensors: SensorModel | None = None,
            window: float | None = None, stride: int = STRIDE) -> StabilityReport:
    """Run ``config`` in closed loop and measure the linearized loop's growth along the run.

    The run: plant (``actuators``, default ideal; ``delay`` replaces its delay, s) and
    controller at the sample period, the measurements through ``sensors`` (default exact;
    the testbed's noise and rounding enter the linearization as inputs, not as states), the
    compiled implementation of the law where it can follow the trajectory. Along it, the
    one-period map (:func:`linearize`) at every ``stride``-th sample, held over the next
    ``stride`` samples, multiplied into state-transition matrices (through the plant's change
    of coordinates where it changes charts). The run is cut into windows ``window`` s long
    (default: the trajectory's period T, so that they start at its phases: the acceleration,
    each circle, the deceleration, the hold; the last ends with the run). The verdict
    (:attr:`StabilityReport.stable`): from every window's start to the end of the run, the
    feedback loop's transition matrix (a_hat held at its values along the run) has a spectral
    radius below 1 (its exponent below 0).

    At each of ``times`` (default: every second and the end) it also records the frozen-time
    eigenvalues (:class:`StabilityPoint`), a diagnostic only along the motion. A run that
    fails keeps what it measured before, and is not stable.
    """
    if not (isinstance(stride, int) and stride >= 1):
        raise ValueError(f"stride = {stride!r}: a whole number of samples >= 1")
    model = _actuators(actuators, delay)
    run_config = _fast(config)
    plant = Plant(default_parameters(modes_per_beam=2) if plant_parameters is None else plant_parameters, model)
    controller = Controller(run_config)
    measure = Sensors(SensorModel.exact() if sensors is None else sensors)
    period = config.sample_period
    stop = config.trajectory.duration + HOLD_TIME if stop_time is None else stop_time
    length = config.trajectory.period if window is None else window
    if not (length > 0.0 and stop > 0.0):
        raise ValueError(f"window = {length!r} s and stop_time = {stop!r} s: both must be > 0")
    times = sorted(np.arange(1.0, stop, 1.0).tolist() + [stop]) if times is None else sorted(times)
    report = StabilityReport(config=config_summary(run_config), sample_rate_hz=1.0 / period, delay=model.delay,
                             actuators=model.as_dict(), sensors=signals_summary(measure.model), window_length=length,
                             stride=stride)
    count = round(stop / period)
    window_samples = max(1, round(length / period))
    frozen = {max(1, round(t / period)) for t in times}
    spans: list[tuple[int, int, _Product, _Product]] = []  # each window's (start, stop, held, whole)
    held: _Product | None = None
    whole: _Product | None = None
    started, maps = 0, None
    k = 0
    try:
        while k <= count:
            out = plant.signals()
            theta, omega, strain = measure.measure(k, out[0:6], out[6:12], out[12:20])
            inputs = np.concatenate((theta, omega, strain, out[20:26]))
            if k % stride == 0 and k < count or k in frozen or maps is None:
                loop = _compose(_pieces(plant, controller, inputs), model.delay)
                if k in frozen:
                    report.points.append(_point(loop, controller))
                    if progress is not None:
                        progress(report.points[-1])
                if k % stride == 0 or maps is None:
                    keep = _keep(loop, ADAPTED)
                    maps = (loop.matrix[np.ix_(keep, keep)], loop.matrix, keep)
            if k == count:
                break
            if held is None or whole is None:
                held, whole = _Product.identity(len(maps[0])), _Product.identity(len(maps[1]))
            chart = plant.chart
            plant.step(period, measure.actuate(controller.step_flat(inputs)[:6]))
            if plant.chart == chart:
                held.apply(maps[0])
                whole.apply(maps[1])
            else:  # the same perturbation in the plant's new coordinates
                report.chart_changes += 1
                change = np.eye(len(maps[1]))
                n2 = 2 * plant.dof
                change[:n2, :n2] = _chart_jacobian(plant, chart)
                held.apply(change[np.ix_(maps[2], maps[2])] @ maps[0])
                whole.apply(change @ maps[1])
                maps = None  # linearize again in the new chart
            k += 1
            if k % window_samples == 0 or k == count:
                spans.append((started, k, held, whole))
                held = whole = None
                started = k
    except (PlantError, ControllerError) as failure:  # the loop's own error, kept in the report
        report.error = f"the run ended at t = {k * period:.3f} s: {failure}"
        if held is not None and whole is not None and k > started:
            spans.append((started, k, held, whole))
    # from each window's start to the end: the later windows' products after its own
    end = spans[-1][1] if spans else 0
    tail_held = tail_whole = None
    for first, last, h, w in reversed(spans):
        tail_held = h if tail_held is None else h.then(tail_held)
        tail_whole = w if tail_whole is None else w.then(tail_whole)
        report.windows.insert(0, Window(_growth(first * period, last * period, h, w),
                                        _growth(first * period, end * period, tail_held, tail_whole)))
    return report


def signals_summary(model: SensorModel) -> str:
    """How a run's signals are measured, in words."""
    if model == SensorModel.exact():
        return "exact"
    kind = "testbed" if model.replace(seed=0) == SensorModel.testbed() else "modelled"
    return f"{kind} (seed {model.seed}: noise and rounding along the run, linearized as exact)"


def at_rest(config: ControllerConfig, plant_parameters: PlantParameters | None = None,
            actuators: ActuatorModel | None = None, delay: float | None = None) -> StabilityPoint:
    """The loop at rest during the hold after the motion, at the start point where the circle
    ends (the plant's initial configuration), with a_hat at its initial value; through
    ``actuators`` (default ideal) with ``delay`` (s) in place of theirs."""
    return point(*_rest(config, plant_parameters, _actuators(actuators, delay)))


def _rest(config: ControllerConfig, plant_parameters: PlantParameters | None, actuators: ActuatorModel):
    plant = Plant(default_parameters(modes_per_beam=2) if plant_parameters is None else plant_parameters, actuators)
    controller = Controller(config)
    state = controller.get_state()
    state[4] = round((config.trajectory.duration + 0.5 * HOLD_TIME) / config.sample_period)
    controller.set_state(state)
    out = plant.outputs()  # one sample starts the estimator; the plant stays where it is
    controller.step(Measurements(out.theta, out.omega, out.strain, out.payload_pose, out.payload_rate))
    return plant, controller


def config_summary(config: ControllerConfig) -> dict:
    keys = ("mode", "mu", "load_share", "omega_c", "sample_period", "estimator", "observer_bandwidth_hz",
            "rate_filter_hz", "ideal_payload_sensor", "modes_per_beam", "implementation")
    return {k: getattr(config, k) for k in keys}


def describe_delay(delay: float, period: float) -> str:
    """A delay in seconds and as d = m T + f."""
    whole, fraction = split_delay(delay, period)
    return f"{1e3 * delay:g} ms (m = {whole}, f = {1e3 * fraction:g} ms at T = {1e3 * period:g} ms)"


def heading(config: dict, actuators: dict | None = None, sensors: str = "exact") -> str:
    """One line naming the loop: the controller (:func:`config_summary`'s keys), the actuators
    (:meth:`ActuatorModel.as_dict`) and the signals."""
    c = config
    actuators = actuators or {}
    friction = np.any(actuators.get("coulomb_friction", 0.0)) or np.any(actuators.get("viscous_friction", 0.0))
    return (f"sampled loop at {1.0 / c['sample_period']:g} Hz: mode {c['mode']}, C1 {c['load_share']}, mu {c['mu']}, "
            f"Omega_c {c['omega_c']}, estimator {c['estimator']}"
            + (f" ({c['observer_bandwidth_hz']:g} Hz)" if c["estimator"] == "observer" else "")
            + (", ideal payload sensor" if c["ideal_payload_sensor"] else "")
            + f"; actuation delay {describe_delay(actuators.get('delay', 0.0), c['sample_period'])}"
            + (", joint friction" if friction else "") + f"; {sensors} signals")


def table(report: StabilityReport) -> str:
    """The report as text: the frozen-time eigenvalues (one line per point: the feedback loop's
    least stable mode and the whole loop's), then, along a run, the growth over each window and
    the verdict (the last line)."""
    along = report.along_run
    frozen = "frozen-time eigenvalues (diagnostic, not a proof for a time-varying loop)" if along else \
        "eigenvalues of the loop at rest (time-invariant there: conclusive)"
    lines = [heading(report.config, report.actuators, report.sensors),
             f"{frozen}: a_hat held (the feedback loop) | with the adaptation; a mode as f (Hz), growth (1/s) "
             "[carried by]",
             (f"{'t (s)':>7s} {'m_hat':>7s} {'held':>8s} {'margin':>9s} {'least stable, a_hat held':46s} "
              f"{'whole':>8s}  least stable")]

    def mode(m: Mode | None) -> str:
        return "-" if m is None else f"{m.frequency_hz:6.1f} Hz {m.growth_rate:+8.2f} [{m.states}]"

    for p in report.points:
        lines.append(f"{p.time:7.2f} {p.a_hat[0]:7.2f} {p.held_radius:8.5f} {p.margin:+9.5f} {mode(p.held_mode):46s} "
                     f"{p.spectral_radius:8.5f}  {mode(p.modes[0] if p.modes else None)}")
    if report.points:
        worst = report.worst
        summary = (f"least margin {worst.margin:+.5f} (radius {worst.held_radius:.5f}) at t = {worst.time:.2f} s with "
                   f"a_hat held; with the adaptation the radius reaches "
                   f"{max(p.spectral_radius for p in report.points):.5f}")
        if along:
            lines.append(f"frozen-time eigenvalues (diagnostic): {summary}")
        else:
            lines.append(("stable at rest" if report.stable else "NOT stable at rest") + f": {summary}")
    if report.windows:
        lines.append(f"growth along the run: the one-period maps (linearized every {report.stride} samples) multiplied "
                     f"over windows of {report.window_length:g} s"
                     + (f" (across {report.chart_changes} changes of the plant's coordinates)"
                        if report.chart_changes else "")
                     + "; growth = spectral radius of the state-transition matrix, exponent = ln(growth) / time")
        lines.append(f"{'':13s}  a_hat held: over the window      from its start to the end  "
                     "| with the adaptation's states: over, to the end")
        lines.append(f"{'window (s)':>13s}  {'growth':>10s} {'exponent':>12s}   {'growth':>10s} {'exponent':>12s}  "
                     f"| {'exponent':>12s} {'exponent':>12s}")
        for w in report.windows:
            o, e = w.over, w.to_end
            lines.append(f"{w.start:6.2f}-{w.stop:6.2f}  {_factor(o.growth, o.exponent, o.stop - o.start)} "
                         f"{o.exponent:+8.4f} 1/s   {_factor(e.growth, e.exponent, e.stop - e.start)} "
                         f"{e.exponent:+8.4f} 1/s  | {o.whole_exponent:+8.4f} 1/s {e.whole_exponent:+8.4f} 1/s")
    if report.error:
        lines.append(report.error)
    if along:
        if report.windows:
            w = report.worst_window
            lines.append(("stable along the motion" if report.stable else "NOT stable along the motion")
                         + f": largest finite-time exponent {w.to_end.exponent:+.4f} 1/s (a_hat held; growth "
                         f"{_factor(w.to_end.growth, w.to_end.exponent, w.to_end.stop - w.start).strip()} from "
                         f"t = {w.start:.2f} s to the end, {w.to_end.stop:.2f} s)"
                         + ("" if report.error is None else "; the run did not reach its end"))
        else:
            lines.append("NOT stable along the motion: the run ended before its first sample")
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


def held_masses(config: ControllerConfig, masses, plant_parameters: PlantParameters | None = None,
                actuators: ActuatorModel | None = None) -> StabilityReport:
    """The loop at rest with m_hat held at each of ``masses`` (the other estimates at the
    payload's): how much estimated mass the sampled loop takes (through ``actuators``,
    default ideal)."""
    model = _actuators(actuators, None)
    report = StabilityReport(config=config_summary(config), sample_rate_hz=1.0 / config.sample_period,
                             delay=model.delay, actuators=model.as_dict())
    a = tuple(float(v) for v in true_payload_parameters())
    for mass in masses:
        held = config.replace(mode="adaptive", adaptation_gain=(0.0, 0.0, 0.0, 0.0), a_hat_initial=(float(mass), *a[1:]),
                              adaptation_bounds=None)
        report.points.append(at_rest(held, plant_parameters, model))
    return report


@dataclass(frozen=True)
class DelayMargin:
    """The largest actuation delay found stable, by a scan upwards and a bisection.

    ``margin`` (s): the largest delay found stable (None: not stable without a delay);
    ``unstable`` (s): the smallest found unstable above it (None: none up to the scan's end),
    so the loop's margin lies between the two; ``evaluations``: (delay s, stable, number) in
    the order tried, the number the verdict's (the feedback loop's spectral radius at rest,
    the largest window exponent along the motion, 1/s).
    """

    where: str
    margin: float | None
    unstable: float | None
    evaluations: tuple[tuple[float, bool, float], ...]

    def describe(self, period: float) -> str:
        if self.margin is None:
            return f"delay margin {self.where}: none (not stable without a delay)"
        above = ("no delay tried was unstable" if self.unstable is None else
                 f"unstable from {1e3 * self.unstable:.4g} ms")
        return (f"delay margin {self.where}: {1e3 * self.margin:.4g} ms = {self.margin / period:.3g} periods "
                f"(stable up to it, {above})")


def _search(stable, start: float, step: float, max_delay: float, tolerance: float) -> tuple:
    """Scan from ``start`` by ``step`` up to ``max_delay`` for the first unstable delay, then
    bisect down to ``tolerance``. ``stable(d)`` returns (stable, number)."""
    tried: list[tuple[float, bool, float]] = []

    def check(d: float) -> bool:
        verdict, number = stable(d)
        tried.append((d, bool(verdict), float(number)))
        return bool(verdict)

    low, high = None, None
    if check(start):
        low = start
        d = start
        while d + step <= max_delay + 1e-12:
            d = d + step
            if check(d):
                low = d
            else:
                high = d
                break
    else:
        high = start
        if start > 0.0 and check(0.0):
            low = 0.0
    while low is not None and high is not None and high - low > tolerance:
        middle = 0.5 * (low + high)
        if check(middle):
            low = middle
        else:
            high = middle
    return low, high, tuple(tried)


def rest_radii(config: ControllerConfig, delays, plant_parameters: PlantParameters | None = None,
               actuators: ActuatorModel | None = None) -> list[float]:
    """The feedback loop's spectral radius at rest (:func:`at_rest`, a_hat held) at each of
    ``delays`` (s): the plant and the controller linearized once, the hold and the delay
    composed for each."""
    pieces = _pieces(*_rest(config, plant_parameters, _actuators(actuators, 0.0)))
    return [_held_radius(_compose(pieces, float(d))) for d in delays]


def _held_radius(loop: LinearizedLoop) -> float:
    keep = _keep(loop, ADAPTED)
    values = np.linalg.eigvals(loop.matrix[np.ix_(keep, keep)])
    # a neutral mode (|lambda - 1| tiny) is a parameter's held in a controller without the a_hat group
    values = values[np.abs(values - 1.0) >= NEUTRAL_TOLERANCE]
    return float(np.max(np.abs(values))) if len(values) else 0.0


def delay_margin_at_rest(config: ControllerConfig, plant_parameters: PlantParameters | None = None,
                         actuators: ActuatorModel | None = None, step: float | None = None,
                         max_delay: float | None = None, tolerance: float = 1e-6) -> DelayMargin:
    """The largest delay that keeps the loop at rest (:func:`at_rest`) stable: its feedback
    loop's spectral radius below 1, scanned from 0 by ``step`` (default a quarter period) up to
    ``max_delay`` (default 20 periods), then bisected to ``tolerance`` (s). Exact at rest (the
    loop is time-invariant there), and cheap: one linearization for every delay."""
    period = config.sample_period
    pieces = _pieces(*_rest(config, plant_parameters, _actuators(actuators, 0.0)))

    def stable(d: float):
        radius = _held_radius(_compose(pieces, d))
        return radius < 1.0, radius

    low, high, tried = _search(stable, 0.0, 0.25 * period if step is None else step,
                               20 * period if max_delay is None else max_delay, tolerance)
    return DelayMargin("at rest", low, high, tried)


def delay_margin_along_motion(config: ControllerConfig, plant_parameters: PlantParameters | None = None,
                              actuators: ActuatorModel | None = None, sensors: SensorModel | None = None,
                              start: float = 0.0, step: float | None = None, max_delay: float | None = None,
                              tolerance: float | None = None, progress=None, **options) -> DelayMargin:
    """The largest delay that keeps the loop stable along the motion by :func:`analyze`'s
    verdict (every window's exponent below 0), scanned from ``start`` by ``step`` (default one
    period) up to ``max_delay`` (default 10 periods), then bisected to ``tolerance`` (default a
    twentieth of a period). Each delay is one run (``options``: :func:`analyze`'s
    ``stop_time``, ``window``, ``stride``); ``progress(delay, report)`` after each."""
    period = config.sample_period

    def stable(d: float):
        report = analyze(config, times=[], plant_parameters=plant_parameters, actuators=actuators, sensors=sensors,
                         delay=d, **options)
        if progress is not None:
            progress(d, report)
        return report.stable, report.largest_exponent if report.windows else math.inf

    low, high, tried = _search(stable, start, period if step is None else step,
                               10 * period if max_delay is None else max_delay,
                               period / 20 if tolerance is None else tolerance)
    return DelayMargin("along the motion", low, high, tried)


def plot_delay(curves: Mapping[str, tuple[list[float], list[float], DelayMargin | None]], path, period: float,
               motion: Mapping[str, DelayMargin] | None = None, styles: dict[str, dict] | None = None) -> None:
    """Stability at rest against the actuation delay: each curve's growth rate
    ln(spectral radius) / period of the feedback loop at rest (label -> (delays s, radii,
    its margin at rest)), the margins marked (a circle at rest; a triangle along the motion,
    from ``motion``, label -> margin) on a symmetric log axis; ``styles``: label -> the
    curve's matplotlib colour and linestyle (default: a colour each)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 5))
    for k, (label, (delays, radii, margin)) in enumerate(curves.items()):
        style = {"color": f"C{k}", "linestyle": "-", **((styles or {}).get(label, {}))}
        colour = style["color"]
        growth = np.log(np.asarray(radii)) / period
        ax.plot(1e3 * np.asarray(delays), growth, lw=1.4, label=label, **style)
        if margin is not None and margin.margin is not None:
            ax.plot([1e3 * margin.margin], [0.0], "o", color=colour, ms=7, mfc="none", mew=1.2)
            ax.axvline(1e3 * margin.margin, color=colour, lw=0.7, ls=":")
        along = (motion or {}).get(label)
        if along is not None and along.margin is not None:
            filled = style["linestyle"] in ("-", "solid")  # hollow beside a dashed curve
            ax.plot([1e3 * along.margin], [0.0], "v", color=colour, ms=8, mew=1.6,
                    mfc=colour if filled else "none")
    ax.axhline(0.0, color="k", lw=0.8)
    ax.set_yscale("symlog", linthresh=1.0)
    ax.set_xlabel("actuation delay (ms)")
    ax.set_ylabel("ln(spectral radius) / period at rest (1/s)")
    title = "the sampled loop at rest against the actuation delay (above 0: unstable)"
    ax.set_title(title + ("\no: margin at rest, v: margin along the motion" if motion else "\no: margin at rest"),
                 fontsize=10)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def delay_figure(path, scenarios=("pd", "fixed", "adaptive", "adaptive_c1_0.25"), settings=("paper", "testbed"),
                 max_delay: float = 0.012, along_motion: bool = False, progress=None) -> dict:
    """The figure of docs/stability.md: each scenario's loop at rest against the delay in each
    setting (paper: the true payload pose fed back; testbed: the pose estimated; both with
    exact signals and no friction at rest, and the paper's law, which predicts no delay, as
    ``coflex stability`` analyses it), the margins at rest marked, and with
    ``along_motion`` the margins along the motion too (:func:`delay_margin_along_motion`, in
    the testbed setting with its sensors' noise; a run per delay tried, minutes per scenario).
    Returns the margins, label -> {"at rest": DelayMargin, "along the motion": DelayMargin}."""
    from .closed_loop import SETTINGS, scenario_config

    curves, motion, margins, styles = {}, {}, {}, {}
    for setting in settings:
        for k, name in enumerate(scenarios):
            config = scenario_config(name, ideal_payload_sensor=SETTINGS[setting]["controller"]["ideal_payload_sensor"])
            label = f"{name}, {setting}"
            styles[label] = {"color": f"C{k}", "linestyle": "-" if setting == settings[0] else "--"}
            delays = np.linspace(0.0, max_delay, round(max_delay / (0.125 * config.sample_period)) + 1)
            rest = delay_margin_at_rest(config)
            curves[label] = (delays.tolist(), rest_radii(config, delays), rest)
            margins[label] = {"at rest": rest}
            if along_motion:
                sensors = SETTINGS[setting]["sensors"]
                motion[label] = delay_margin_along_motion(config, sensors=sensors)
                margins[label]["along the motion"] = motion[label]
            if progress is not None:
                progress(label, margins[label])
    plot_delay(curves, path, config.sample_period, motion or None, styles)
    return margins
