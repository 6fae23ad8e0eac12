"""The controller's settings (defaults from the paper, Sec. 5) and its computed gains."""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass

import numpy as np

from ..plant import testbed
from . import payload_model
from .errors import ConfigurationError
from .trajectory import CircleTrajectory

MODES = ("pd", "fixed", "adaptive")
IMPLEMENTATIONS = ("python", "compiled")
ESTIMATORS = ("observer", "derivative")
# the joint rates the friction regressor Y_f is evaluated at (:mod:`controller.friction`)
FRICTION_REGRESSORS = ("desired", "reference", "measured")
# the longest actuation delay the controller predicts over, in sample periods: its memory of the
# torques it gave (:mod:`controller.prediction`) covers this many and the two samples before
MAX_PREDICTED_PERIODS = 10
# the observer's bandwidth may not exceed this fraction of the sample rate
MAX_OBSERVER_BANDWIDTH_FRACTION = 0.25
# The default projection of a_hat (the paper's law inside it). Without it, the testbed's gauge
# noise makes m_hat creep while the payload holds still (about 2 kg/s at the observer's 20 Hz)
# and the adaptation runs away after about a minute (m_hat 100 kg at 60 s, 4e4 kg at 150 s,
# the payload 0.3 m off): the paper's law cannot stay stable there. The loop at rest is stable
# up to m_hat of about 150 kg on a plant with three modes per beam (`coflex stability
# --m-hat 150,160 --plant-modes 3`): m stays within 100 kg, and c and J_zz within what a body
# of that mass within one payload length of the grasp can have (|c| <= m l, J_zz <= m l^2).
# The loop also needs m_hat below about 8 times the payload's true mass (the chain's 9 Hz
# mode, `coflex stability --payload-mass 5 --m-hat 30,40`): the bound suits payloads from
# about 12.5 kg; bound a lighter one's m lower.
MAX_ADAPTED_MASS = 100.0  # kg
_REACH = testbed.PAYLOAD_LENGTH
DEFAULT_ADAPTATION_BOUNDS = ((0.0, MAX_ADAPTED_MASS), (-MAX_ADAPTED_MASS * _REACH, MAX_ADAPTED_MASS * _REACH),
                             (-MAX_ADAPTED_MASS * _REACH, MAX_ADAPTED_MASS * _REACH),
                             (0.0, MAX_ADAPTED_MASS * _REACH ** 2))


@dataclass(frozen=True)
class ControllerConfig:
    """Every setting of the controller; all overridable.

    ``mode``: "pd" (a_hat = 0), "fixed" (a_hat = the payload's true a) or "adaptive"
    (a_hat(0) = ``a_hat_initial``, eq. 23). ``load_share`` is C1 (C2 = 1 - C1), ``mu`` the
    mu-tip rate's weight, ``omega_c`` sets Lambda = omega_c 1 and K_d (Sec. 5).
    ``adaptation_gain`` overrides the computed diagonal Gamma (4 values).
    ``ideal_payload_sensor`` uses the plant's true payload pose and rate instead of the
    estimate from encoders and strain gauges. ``modes_per_beam`` sizes the controller's own
    modal model of the beams. ``estimator`` (:mod:`controller.estimation`): "observer" (a
    steady-state Kalman filter of the sensed pose, bandwidth ``observer_bandwidth_hz``) or
    "derivative" (joint rates plus the elastic estimates' derivative filtered at
    ``rate_filter_hz``; unstable at 2 ms once m_hat exceeds about 50 kg).
    ``adaptation_bounds``: four (low, high) pairs for (m, c_x, c_y, J_zz); a_hat is projected
    onto them each sample (default :data:`DEFAULT_ADAPTATION_BOUNDS`, why there; None: the
    paper's law unbounded). ``freeze_adaptation_when_saturated``: no
    adaptation step in a sample whose torques saturate. ``implementation``: "python" (the
    reference) or "compiled" (numba, a tenth of the time per sample, for the HIL loop; agrees
    to rounding, see :mod:`controller.law`).

    ``actuation_delay`` (s, 0: the paper's law unchanged): the actuators' transport delay, from
    a sample to the instant its torques act, at most :data:`MAX_PREDICTED_PERIODS` sample
    periods; the law then runs on the state predicted for that instant
    (:mod:`controller.prediction`; ``prediction_filter_hz``: the corner of its low pass of the
    joints' free acceleration). ``adapt_friction``: the joints' Coulomb and viscous
    friction coefficients as 12 more adapted parameters, fed forward (:mod:`controller.friction`):
    Coulomb law tanh(omega / ``friction_velocity``), regressor at the ``friction_regressor``
    joint rates (one of :data:`FRICTION_REGRESSORS`), gain ``friction_adaptation_gain`` (12
    values: Coulomb of joints 1..6, then viscous) or by the rule of
    :func:`controller.friction.friction_adaptation_gain` with decay rate
    ``friction_adaptation_rate`` Omega_c, from ``friction_initial`` (12 values >= 0; None: 0; read only
    with ``adapt_friction``).
    """

    mode: str = "adaptive"
    mu: float = testbed.MU
    load_share: float = testbed.LOAD_SHARE_BALANCED
    omega_c: float = testbed.OMEGA_C
    sample_period: float = testbed.CONTROL_PERIOD
    torque_limit: float = testbed.TORQUE_LIMIT
    a_hat_initial: tuple[float, float, float, float] | None = None
    adaptation_gain: tuple[float, float, float, float] | None = None
    ideal_payload_sensor: bool = False
    modes_per_beam: int = 2
    estimator: str = "observer"
    observer_bandwidth_hz: float = 20.0
    rate_filter_hz: float = 50.0
    adaptation_bounds: tuple[tuple[float, float], ...] | None = DEFAULT_ADAPTATION_BOUNDS
    freeze_adaptation_when_saturated: bool = False
    trajectory: CircleTrajectory = dataclasses.field(default_factory=CircleTrajectory)
    implementation: str = "python"
    actuation_delay: float = 0.0
    prediction_filter_hz: float = 20.0
    adapt_friction: bool = False
    friction_velocity: float = testbed.FRICTION_VELOCITY
    friction_regressor: str = "desired"
    friction_adaptation_rate: float = 4.0
    friction_adaptation_gain: tuple[float, ...] | None = None
    friction_initial: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        problems = []
        if self.mode not in MODES:
            problems.append(f"mode = {self.mode!r}: expected one of {MODES}")
        if self.implementation not in IMPLEMENTATIONS:
            problems.append(f"implementation = {self.implementation!r}: expected one of {IMPLEMENTATIONS}")
        elif self.implementation == "compiled" and type(self.trajectory) is not CircleTrajectory:
            problems.append(f"trajectory {self.trajectory!r}: the compiled implementation follows the "
                            "CircleTrajectory only; use implementation 'python' for others")
        if not (0.0 < self.load_share < 1.0):
            problems.append(f"load_share (C1) = {self.load_share!r}: must lie in (0, 1)")
        if not (0.0 <= self.mu < 1.0):
            problems.append(f"mu = {self.mu!r}: must lie in [0, 1)")
        if self.estimator not in ESTIMATORS:
            problems.append(f"estimator = {self.estimator!r}: expected one of {ESTIMATORS}")
        for name in ("omega_c", "sample_period", "torque_limit", "rate_filter_hz", "observer_bandwidth_hz"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0.0):
                problems.append(f"{name} = {value!r}: must be a finite number > 0")
        if not problems:
            limit = MAX_OBSERVER_BANDWIDTH_FRACTION / self.sample_period
            if self.estimator == "observer" and self.observer_bandwidth_hz > limit:
                problems.append(f"observer_bandwidth_hz = {self.observer_bandwidth_hz!r}: the observer cannot "
                                f"run at a sample period of {self.sample_period} s with a bandwidth above "
                                f"{limit:g} Hz (a quarter of the sample rate); lower the bandwidth or the period")
        problems += self._bound_problems()
        if self.adaptation_gain is not None and (
                len(self.adaptation_gain) != 4 or not all(g >= 0.0 for g in self.adaptation_gain)):
            problems.append(f"adaptation_gain = {self.adaptation_gain!r}: four values >= 0 expected")
        if self.a_hat_initial is not None and (len(self.a_hat_initial) != 4 or not all(
                math.isfinite(a) for a in self.a_hat_initial)):
            problems.append(f"a_hat_initial = {self.a_hat_initial!r}: four finite values (m, c_x, c_y, J_zz)")
        if not (isinstance(self.modes_per_beam, int) and 0 <= self.modes_per_beam <= 8):
            problems.append(f"modes_per_beam = {self.modes_per_beam!r}: an integer in [0, 8]")
        problems += self._delay_problems() + self._friction_problems()
        if problems:
            raise ConfigurationError("; ".join(problems))

    def _bound_problems(self) -> list[str]:
        bounds = self.adaptation_bounds
        if bounds is None:
            return []
        names = ("m", "c_x", "c_y", "J_zz")
        try:
            pairs = [(float(low), float(high)) for low, high in bounds]
        except (TypeError, ValueError):
            pairs = []
        if len(pairs) != 4:
            return [f"adaptation_bounds = {bounds!r}: four (low, high) pairs for (m, c_x, c_y, J_zz)"]
        problems = [f"adaptation_bounds for {name} = ({low!r}, {high!r}): need low < high, not NaN"
                    for name, (low, high) in zip(names, pairs) if not low < high]
        problems += [f"adaptation_bounds for {name} = ({low!r}, {high!r}) exclude the payload's true "
                     f"{name} = {value:.6g}: the projection keeps the Lyapunov argument only if they contain it"
                     for name, (low, high), value in zip(names, pairs, true_payload_parameters())
                     if low < high and not low <= value <= high]
        if self.mode == "adaptive" and self.a_hat_initial is not None and len(self.a_hat_initial) == 4:
            problems += [f"a_hat_initial for {name} = {value!r} lies outside adaptation_bounds ({low!r}, {high!r})"
                         for name, (low, high), value in zip(names, pairs, self.a_hat_initial)
                         if low < high and not low <= value <= high]
        return problems

    def _delay_problems(self) -> list[str]:
        delay = self.actuation_delay
        if not (_number(delay) and math.isfinite(delay) and delay >= 0.0):
            return [f"actuation_delay = {delay!r}: must be a finite number of seconds >= 0 "
                    "(0: the paper's law)"]
        period = self.sample_period
        corner = self.prediction_filter_hz
        if not (_number(corner) and math.isfinite(corner) and corner > 0.0):
            return [f"prediction_filter_hz = {corner!r}: must be a finite number > 0"]
        if _number(period) and math.isfinite(period) and period > 0.0:
            longest = MAX_PREDICTED_PERIODS * period
            if delay > longest * (1.0 + 1e-12):
                return [f"actuation_delay = {delay!r} s: the controller predicts at most "
                        f"{MAX_PREDICTED_PERIODS} sample periods ahead ({longest:g} s at a sample period of "
                        f"{period:g} s)"]
        return []

    def _friction_problems(self) -> list[str]:
        problems = []
        if not isinstance(self.adapt_friction, (bool, np.bool_)):
            problems.append(f"adapt_friction = {self.adapt_friction!r}: expected True or False")
        if self.friction_regressor not in FRICTION_REGRESSORS:
            problems.append(f"friction_regressor = {self.friction_regressor!r}: expected one of "
                            f"{FRICTION_REGRESSORS}")
        velocity = self.friction_velocity
        if not (_number(velocity) and math.isfinite(velocity) and velocity > 0.0):
            problems.append(f"friction_velocity = {velocity!r} rad/s: must be a finite number > 0")
        rate = self.friction_adaptation_rate
        if not (_number(rate) and math.isfinite(rate) and rate >= 0.0):
            problems.append(f"friction_adaptation_rate = {rate!r}: must be a finite number >= 0")
        for name in ("friction_adaptation_gain", "friction_initial"):
            values = getattr(self, name)
            if values is None:
                continue
            try:
                array = np.asarray(values, dtype=float)
            except (TypeError, ValueError):
                array = np.zeros(0)
            if array.shape != (12,) or not (np.isfinite(array).all() and (array >= 0.0).all()):
                problems.append(f"{name} = {values!r}: twelve finite values >= 0 (Coulomb of joints "
                                "1..6, then viscous)")
        return problems

    def replace(self, **changes) -> ControllerConfig:
        return dataclasses.replace(self, **changes)

    @property
    def load_shares(self) -> tuple[float, float]:
        return (self.load_share, 1.0 - self.load_share)


def _number(value) -> bool:
    numeric = isinstance(value, (int, float, np.integer, np.floating))
    return numeric and not isinstance(value, (bool, np.bool_))


def true_payload_parameters() -> np.ndarray:
    """a = (m, c_x, c_y, J_zz) of the testbed's payload in its frame (testbed.md)."""
    return np.array(testbed.payload().body_frame_parameters())


def feedback_gain(omega_c: float, a=None, centre=testbed.CIRCLE_CENTRE) -> np.ndarray:
    """K_d = Omega_c P(rho_c)^T M P(rho_c) (Sec. 5), with the payload's true M."""
    a = true_payload_parameters() if a is None else a
    p = payload_model.body_rate_map(centre[2])
    return omega_c * p.T @ payload_model.mass_matrix(a) @ p


def adaptation_gain(trajectory: CircleTrajectory, omega_c: float, feedback: np.ndarray,
                    points: int = 400) -> np.ndarray:
    """Diagonal Gamma of testbed.md: Gamma_mm = 4 Omega_c T / G_mm,
    G = int_0^T W^T(dnu_d, nu_d, nu_d) K_d^-1 W(dnu_d, nu_d, nu_d) dt.

    The orientation is constant along the circle, so W's J_zz column vanishes and G_JJ = 0;
    as documented in testbed.md, G_JJ is evaluated with the missing angular acceleration
    replaced by |dv_d| / (half the payload length).

    Remembered per process for each (trajectory, Omega_c, K_d, points): the quadrature's
    nodes come from a 400 x 400 eigenproblem, which takes 15 ms to seconds (multithreaded
    BLAS on a busy machine), and every controller instance would compute the same.
    """
    feedback = np.asarray(feedback, dtype=float)
    try:
        hash(trajectory)
    except TypeError:  # an unhashable trajectory: computed each time
        return _adaptation_gain(trajectory, float(omega_c), feedback, points)
    return _remembered_adaptation_gain(trajectory, float(omega_c), feedback.tobytes(), feedback.shape,
                                       points).copy()


@functools.lru_cache(maxsize=16)
def _remembered_adaptation_gain(trajectory, omega_c: float, feedback: bytes, shape: tuple,
                                points: int) -> np.ndarray:
    return _adaptation_gain(trajectory, omega_c, np.frombuffer(feedback).reshape(shape), points)


def _adaptation_gain(trajectory, omega_c: float, feedback: np.ndarray, points: int) -> np.ndarray:
    period = trajectory.period
    half_length = 0.5 * testbed.PAYLOAD_LENGTH
    nodes, weights = np.polynomial.legendre.leggauss(points)
    times = 0.5 * period * (nodes + 1.0)
    weights = 0.5 * period * weights
    k_inv = np.linalg.inv(feedback)
    g = np.zeros((4, 4))
    g_jj = 0.0
    for t, w in zip(times, weights):
        d = trajectory(t)
        p = payload_model.body_rate_map(d.pose[2])
        nu_d = p @ d.rate
        nu_d_dot = payload_model.body_rate_map_derivative(d.pose[2], d.rate[2]) @ d.rate + p @ d.acceleration
        big_w = payload_model.regressor(nu_d_dot, nu_d, nu_d)
        g += w * big_w.T @ k_inv @ big_w
        alpha = np.hypot(nu_d_dot[0], nu_d_dot[1]) / half_length
        g_jj += w * alpha**2 * k_inv[2, 2]
    diagonal = np.diag(g).copy()
    diagonal[3] = g_jj if diagonal[3] <= 1e-12 * g_jj else diagonal[3]
    return 4.0 * omega_c * period / diagonal
