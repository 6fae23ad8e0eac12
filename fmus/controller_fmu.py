"""Controller.fmu: a thin FMI 2.0 co-simulation facade over :class:`controller.Controller`.

Each ``do_step(t, h)`` that contains a sample instant k * sample_period (relative to the start
time) computes that sample's torques from the inputs at t and holds them as outputs, so the
outputs do not depend directly on the inputs. The communication step must not exceed the
sample period and should divide it (2 ms by default for both).
"""

from __future__ import annotations

import numpy as np
from coflex.controller import ConfigurationError, ControllerConfig, ControllerError
from coflex.controller import Controller as ControllerModel
from coflex.controller.config import DEFAULT_ADAPTATION_BOUNDS, FRICTION_REGRESSORS, MAX_PREDICTED_PERIODS
from coflex.controller.law import O_A_HAT, O_DESIRED, O_RHO, O_S_MU, O_TAU
from coflex.controller.trajectory import CircleTrajectory
from coflex.fmus.slave_rules import SlaveRules
from coflex.plant.signals import ANGLES, PAYLOAD_POSE, PAYLOAD_RATE, RATES, STRAINS, TORQUES
from pythonfmu import Fmi2Slave, Fmi2Variability
from pythonfmu.enums import Fmi2Status

# the projection's bounds: the controller's (see controller.config.DEFAULT_ADAPTATION_BOUNDS)
PROJECTION_DEFAULTS = DEFAULT_ADAPTATION_BOUNDS
_DEFAULTS = ControllerConfig()
# Every run parameter's one default: the command line, coflex run's settings, the sweeps and
# coflex hil read them here (default()); they come from the controller's configuration.
PARAMETERS = {
    # name: (default, description); the FMI type is the default's (slave_rules.fmi_type)
    "mode": (_DEFAULTS.mode, "pd (a_hat = 0), fixed (a_hat = a) or adaptive"),
    "mu": (_DEFAULTS.mu, "mu-tip rate weight, in [0, 1)"),
    "load_share": (_DEFAULTS.load_share, "load sharing C1 of arm 1, in (0, 1); C2 = 1 - C1"),
    "omega_c": (_DEFAULTS.omega_c, "Omega_c (rad/s): Lambda = Omega_c 1, K_d = Omega_c M"),
    "trajectory_period": (_DEFAULTS.trajectory.period, "T of the circle (s); the motion lasts 5 T"),
    "sample_period": (_DEFAULTS.sample_period, "controller sample period (s)"),
    "torque_limit": (_DEFAULTS.torque_limit, "joint torque saturation (N m)"),
    "ideal_payload_sensor": (_DEFAULTS.ideal_payload_sensor, "use the payload pose inputs instead of the estimate"),
    "modes_per_beam": (_DEFAULTS.modes_per_beam, "modes per beam of the controller's own modal model"),
    # the FMU's own choice: the compiled law (the configuration's default is the reference)
    "implementation": ("compiled",
                       ("compiled (numba, equal to the reference to rounding in a tenth of the time) or python "
                        "(the reference)")),
    "estimator": (_DEFAULTS.estimator, ("payload rate estimator: observer (the sensed pose's Kalman filter) or "
                                       "derivative (joint rates plus the gauges' filtered derivative)")),
    "observer_bandwidth_hz": (_DEFAULTS.observer_bandwidth_hz, "bandwidth of the observer, Hz (at most a quarter of the sample rate)"),
    "freeze_adaptation_when_saturated": (_DEFAULTS.freeze_adaptation_when_saturated, "no adaptation step in a sample whose torques saturate"),
    "adaptation_projection": (True, ("project a_hat onto the bounds below each sample (off: the "
                                              "paper's law unbounded, which drifts at rest under sensor noise)")),
    **{f"{name}_{end}": (value, (f"{'lower' if end == 'min' else 'upper'} bound of a_hat's {name} "
                                       "(with adaptation_projection)"))
       for name, bounds in zip(("m", "c_x", "c_y", "j_zz"), PROJECTION_DEFAULTS)
       for end, value in zip(("min", "max"), bounds)},
    "actuation_delay": (_DEFAULTS.actuation_delay,
                        (f"actuators' transport delay (s) the law predicts the state over, at most "
                         f"{MAX_PREDICTED_PERIODS} sample periods; 0: the paper's law unchanged")),
    "prediction_filter_hz": (_DEFAULTS.prediction_filter_hz,
                             "corner (Hz) of the prediction's low pass of the joints' free acceleration"),
    "adapt_friction": (_DEFAULTS.adapt_friction,
                       "adapt each joint's Coulomb and viscous friction and feed it forward"),
    "friction_regressor": (_DEFAULTS.friction_regressor,
                           f"joint rates of the friction regressor: one of {', '.join(FRICTION_REGRESSORS)}"),
    "friction_velocity": (_DEFAULTS.friction_velocity,
                          "v_s (rad/s) of the adapted Coulomb law tanh(omega / v_s)"),
    "friction_adaptation_rate": (_DEFAULTS.friction_adaptation_rate,
                                 ("the friction gain rule's decay rate, in units of Omega_c (0: no friction "
                                  "adaptation)")),
}


def default(name: str):
    """Controller.fmu's default of parameter ``name``: the one every run takes unless told."""
    return PARAMETERS[name][0]


INPUTS = ANGLES + RATES + STRAINS + PAYLOAD_POSE + PAYLOAD_RATE  # the law's layout (controller.law.I_THETA ...)
DIAGNOSTICS = (
    [(f"desired_{k}", f"desired payload pose {k}") for k in ("x", "y", "phi")]
    + [(f"estimated_{k}", f"estimated payload pose {k}") for k in ("x", "y", "phi")]
    + [(f"a_hat_{i}", f"estimate of a_{i}, a = (m, c_x, c_y, J_zz)") for i in range(1, 5)]
    + [(f"s_mu_{i}", f"s_mu component {i}") for i in range(1, 4)]
)

# where the outputs (TORQUES, then DIAGNOSTICS) sit in the law's flat outputs
OUTPUT_LAYOUT = np.concatenate([np.arange(start, start + size) for start, size in
                                ((O_TAU, 6), (O_DESIRED, 3), (O_RHO, 3), (O_A_HAT, 4), (O_S_MU, 3))])


class Controller(SlaveRules, Fmi2Slave):
    """The paper's passivity-based adaptive controller for the two cooperating flexible arms."""

    author = "coflex"
    description = ("Passivity-based adaptive controller (Damaren): mu-tip rate, load sharing, regressor "
                   "feedforward, adaptation law; encoders, joint rates and strain gauges in, joint torques out")

    build_errors = (ConfigurationError,)

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.modelName = "Controller"
        self._init_rules()
        self._start_time = 0.0
        self._add_parameters(PARAMETERS)
        self._add_inputs([(s.name, s.description) for s in INPUTS], Fmi2Variability.continuous)
        self._add_outputs([(s.name, s.description) for s in TORQUES] + DIAGNOSTICS, Fmi2Variability.discrete)

    def config(self) -> ControllerConfig:
        return ControllerConfig(mode=str(self.mode), mu=float(self.mu), load_share=float(self.load_share),
                                omega_c=float(self.omega_c), sample_period=float(self.sample_period),
                                torque_limit=float(self.torque_limit),
                                ideal_payload_sensor=bool(self.ideal_payload_sensor),
                                modes_per_beam=int(self.modes_per_beam), implementation=str(self.implementation),
                                estimator=str(self.estimator), observer_bandwidth_hz=float(self.observer_bandwidth_hz),
                                freeze_adaptation_when_saturated=bool(self.freeze_adaptation_when_saturated),
                                adaptation_bounds=self._bounds(),
                                trajectory=CircleTrajectory(period=float(self.trajectory_period)),
                                actuation_delay=float(self.actuation_delay),
                                prediction_filter_hz=float(self.prediction_filter_hz),
                                adapt_friction=bool(self.adapt_friction),
                                friction_regressor=str(self.friction_regressor),
                                friction_velocity=float(self.friction_velocity),
                                friction_adaptation_rate=float(self.friction_adaptation_rate))

    def _bounds(self):
        if not self.adaptation_projection:
            return None
        return tuple((float(getattr(self, f"{name}_min")), float(getattr(self, f"{name}_max")))
                     for name in ("m", "c_x", "c_y", "j_zz"))

    def _build(self) -> ControllerModel:
        if self._model is None:
            self._model = ControllerModel(self.config())
            self._model.load_kernels(OUTPUT_LAYOUT, self._output_values)  # now, not in the first sample
        return self._model

    def setup_experiment(self, start_time, stop_time=None, tolerance=None):
        self._start_time = float(start_time)

    def do_step(self, current_time: float, step_size: float) -> bool:
        if self._step_refused():
            return False
        try:
            controller = self._build()
        except ConfigurationError as error:
            self.log(f"Controller: bad parameters: {error}", Fmi2Status.error)
            return False
        period = controller.config.sample_period
        if step_size > period * (1.0 + 1e-9):
            self.log(f"Controller: communication step {step_size} s exceeds the sample period {period} s; "
                     "a step may hold at most one sample", Fmi2Status.error)
            return False
        elapsed = current_time - self._start_time
        # a sample instant in [t, t + h): the next one is samples * period
        if controller.samples * period < elapsed + step_size - 1e-9 * period:
            try:  # INPUTS are in the law's input layout
                controller.step_into(self._input_values, OUTPUT_LAYOUT, self._output_values)
            except ControllerError as error:
                self.log(f"Controller: sample at t = {current_time} s refused: {error}", Fmi2Status.error)
                return False
        return True

    def _get_fmu_state(self):
        state = {name: getattr(self, name) for name in PARAMETERS}
        state.update({s.name: value for s, value in zip(INPUTS, self._input_values)})
        state["outputs"] = self._output_values.tolist()
        state["start_time"] = self._start_time
        state["controller_state"] = [float(x) for x in self._build().get_state()]
        return state

    def _set_fmu_state(self, state):
        self._initialized = True
        for name in PARAMETERS:
            setattr(self, name, state[name])
        self._input_values[:] = [state[s.name] for s in INPUTS]
        self._model = None
        self._output_values[:] = state["outputs"]
        self._start_time = state["start_time"]
        self._build().set_state(np.array(state["controller_state"]))
