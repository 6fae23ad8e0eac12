"""Plant.fmu: a thin FMI 2.0 co-simulation facade over :class:`plant.Plant`.

Variables follow testbed.md's signal table. The plant is built lazily from the parameters
the first time an output is read or a step is taken, and rebuilt when a parameter changes.
The FMU state captures the plant's whole state (not only the registered variables).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from coflex.fmus.slave_rules import SlaveRules
from coflex.plant import (
    ActuatorModel,
    ParameterError,
    PlantError,
    PlantState,
    SensorModel,
    Sensors,
    default_parameters,
    testbed,
)
from coflex.plant import Plant as PlantModel
from coflex.plant.signals import PLANT_OUTPUTS, TORQUES
from pythonfmu import Boolean, Fmi2Causality, Fmi2Slave, Fmi2Variability
from pythonfmu.enums import Fmi2Status


def _channels(value: float | tuple[float, ...], count: int) -> list[float]:
    """A per-channel field of the sensor model (one value or ``count``) as ``count`` floats."""
    return [float(v) for v in np.broadcast_to(np.asarray(value, dtype=float), (count,))]


# the defaults come from the models' dataclasses: the plant's testbed data, the testbed's
# sensors and actuators (each switched on by sensor_model / actuator_model)
PLANT_DEFAULTS = default_parameters()
SENSOR_DEFAULTS = SensorModel.testbed()
ACTUATOR_DEFAULTS = ActuatorModel.testbed()

PARAMETERS = {
    # name: (default, description); the FMI type is the default's (slave_rules.fmi_type)
    "modes_per_beam": (PLANT_DEFAULTS.modes_per_beam, "assumed modes per beam (0 = rigid, up to 8)"),
    "damping_ratio": (PLANT_DEFAULTS.damping_ratio, "modal damping ratio of every beam mode"),
    "bending_stiffness_scale": (1.0, "factor on every beam's EI (39.3 N m^2)"),
    "payload_mass_scale": (1.0, "factor on the payload's m, c and J"),
    "rtol": (PLANT_DEFAULTS.rtol, "relative tolerance of the plant's integrator"),
    "exponential_step": (PLANT_DEFAULTS.exponential_step,
                         "the integrator tries each step as one exponential step first (false: Rosenbrock-W alone)"),
    "initial_payload_x": (PLANT_DEFAULTS.initial_payload_pose[0], "initial payload pose x (m)"),
    "initial_payload_y": (PLANT_DEFAULTS.initial_payload_pose[1], "initial payload pose y (m)"),
    "initial_payload_phi": (PLANT_DEFAULTS.initial_payload_pose[2], "initial payload pose phi (rad)"),
    # the sensor model (plant.sensors): off, the paper's exact signals; on, the testbed's
    "sensor_model": (False, ("true: the encoders, joint rates and gauges report as the testbed's (the "
                                      "sensor parameters below) and torques apply at torque_resolution; false: "
                                      "exact signals")),
    "encoder_counts_per_rev": (SENSOR_DEFAULTS.encoder_counts_per_rev,
                               "encoder counts per revolution (0: exact angles)"),
    "rate_resolution": (SENSOR_DEFAULTS.rate_resolution, "joint-rate resolution, rad/s (0: exact)"),
    **{f"rate_noise_rms_{j}": (rms, f"white noise on omega_{j} per sample, rad/s RMS")
       for j, rms in enumerate(_channels(SENSOR_DEFAULTS.rate_noise_rms, 6), start=1)},
    **{f"strain_noise_rms_{g}": (rms, f"white noise on strain_{g} per sample, RMS")
       for g, rms in enumerate(_channels(SENSOR_DEFAULTS.strain_noise_rms, 8), start=1)},
    **{f"strain_offset_{g}": (offset, f"offset added to strain_{g}")
       for g, offset in enumerate(_channels(SENSOR_DEFAULTS.strain_offset, 8), start=1)},
    "strain_resolution": (SENSOR_DEFAULTS.strain_resolution, "gauge resolution (0: exact)"),
    "torque_resolution": (SENSOR_DEFAULTS.torque_resolution, "resolution of the applied torques, N m (0: exact)"),
    "sensor_seed": (SENSOR_DEFAULTS.seed, "seed of the sensor noise"),
    "sensor_sample_period": (testbed.CONTROL_PERIOD, "the noise's sample: output at time t is sample round(t / this), s"),
    # the actuator model (plant.actuators): off, the paper's ideal actuators; on, the testbed's
    "actuator_model": (False, ("true: the torques act through the actuator parameters below (delay, "
                                        "joint friction, torque-constant errors); false: ideal actuators")),
    "actuation_delay": (ACTUATOR_DEFAULTS.delay,
                        "from the torques' sample to the instant they act, s (the inputs at t act from t + this)"),
    "coulomb_friction": (float(ACTUATOR_DEFAULTS.coulomb[0]), "Coulomb friction of every joint, N m"),
    "viscous_friction": (float(ACTUATOR_DEFAULTS.viscous[0]), "viscous friction of every joint, N m s/rad"),
    "friction_velocity": (ACTUATOR_DEFAULTS.friction_velocity,
                          "the Coulomb law's smoothing rate: tanh(omega / this), rad/s"),
    **{f"torque_constant_error_{j}": (error, f"joint {j}'s drive applies (1 + this) x tau_{j}")
       for j, error in enumerate(_channels(ACTUATOR_DEFAULTS.torque_constant_error, 6), start=1)},
}


def default(name: str):
    """Plant.fmu's default of parameter ``name``: the one every run takes unless told."""
    return PARAMETERS[name][0]


ACTUATOR_PARAMETERS = {"actuation_delay": "delay", "coulomb_friction": "coulomb_friction",
                       "viscous_friction": "viscous_friction", "friction_velocity": "friction_velocity"}
SENSOR_PARAMETERS = ("encoder_counts_per_rev", "rate_resolution", "strain_resolution", "torque_resolution")
# the sensor model's per-channel fields and their FMU parameters (name_1 .. name_n)
SENSOR_CHANNELS = {"rate_noise_rms": 6, "strain_noise_rms": 8, "strain_offset": 8}


def sensor_parameters(model: SensorModel) -> dict:
    """Plant.fmu's parameters that select ``model`` (the inverse of selected_sensor_model)."""
    values: dict[str, bool | int | float] = {"sensor_model": not model.is_exact, "sensor_seed": int(model.seed)}
    values.update({name: getattr(model, name) for name in SENSOR_PARAMETERS})
    for name, count in SENSOR_CHANNELS.items():
        values.update({f"{name}_{k}": v for k, v in enumerate(_channels(getattr(model, name), count), start=1)})
    return values
# outputs after the signal table's: (name, description)
EXTRA_OUTPUTS = (("closure_error", "loop closure error, position norm (m)"), ("energy", "mechanical energy (J)"))


class Plant(SlaveRules, Fmi2Slave):
    """The testbed: two flexible arms holding one payload, exact closed-chain dynamics."""

    author = "coflex"
    description = ("Two planar three-joint arms with flexible links holding one rigid payload "
                   "(Damaren's testbed, shared/testbed.md): joint torques in, encoders, joint rates, "
                   "strain gauges and the true payload pose out")

    build_errors = (PlantError,)

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.modelName = "Plant"
        self._init_rules()
        self._failed = False
        self._add_parameters(PARAMETERS)
        self._sensors: Sensors | None = None
        self._applied = np.zeros(len(TORQUES))  # the torques as the drives apply them (Sensors.actuate)
        self._add_inputs([(s.name, s.description) for s in TORQUES], Fmi2Variability.continuous)
        self._add_outputs([(s.name, s.description) for s in PLANT_OUTPUTS] + list(EXTRA_OUTPUTS),
                          Fmi2Variability.continuous)
        self.register_variable(Boolean("failed", causality=Fmi2Causality.output,
                                       variability=Fmi2Variability.discrete,
                                       description="true once a step has failed",
                                       getter=lambda: self._failed))

    # -- parameters and lazy construction -----------------------------------------------
    def parameters(self):
        params = default_parameters(modes_per_beam=int(self.modes_per_beam), damping_ratio=float(self.damping_ratio),
                                    rtol=float(self.rtol), exponential_step=bool(self.exponential_step),
                                    initial_payload_pose=(float(self.initial_payload_x), float(self.initial_payload_y),
                                                          float(self.initial_payload_phi)))
        return params.scaled(payload_mass=float(self.payload_mass_scale),
                             beam_stiffness=float(self.bending_stiffness_scale))

    def selected_sensor_model(self) -> SensorModel:
        """The sensor model the parameters select (exact signals when ``sensor_model`` is off)."""
        if not self.sensor_model_on:
            return SensorModel.exact()
        values: dict[str, Any] = {name: float(getattr(self, name)) for name in SENSOR_PARAMETERS}
        values["encoder_counts_per_rev"] = int(self.encoder_counts_per_rev)
        for name, count in SENSOR_CHANNELS.items():
            values[name] = tuple(float(getattr(self, f"{name}_{k}")) for k in range(1, count + 1))
        return SensorModel(**values, seed=int(self.sensor_seed))

    @property
    def sensor_model_on(self) -> bool:
        return bool(self.sensor_model)

    def selected_actuator_model(self) -> ActuatorModel:
        """The actuator model the parameters select (ideal when ``actuator_model`` is off)."""
        if not self.actuator_model:
            return ActuatorModel.ideal()
        return ActuatorModel(**{field: float(getattr(self, name)) for name, field in ACTUATOR_PARAMETERS.items()},
                             torque_constant_error=tuple(float(getattr(self, f"torque_constant_error_{j}"))
                                                         for j in range(1, 7)))

    def _build(self) -> PlantModel:
        if self._model is None:
            if not float(self.sensor_sample_period) > 0.0:
                raise ParameterError(f"sensor_sample_period = {self.sensor_sample_period!r}: must be > 0 s")
            self._sensors = Sensors(self.selected_sensor_model())
            self._exact_sensing = self._sensors.model.is_exact
            self._model = PlantModel(self.parameters(), self.selected_actuator_model())
            self._model.load_kernels()  # now, not in the first step
            self._refresh()
        return self._model

    def _refresh(self) -> None:
        """The outputs from the plant's state: the signal table's, then EXTRA_OUTPUTS (the
        plant's signal vector has this layout), through the sensor model."""
        self._model.signals(self._output_values)
        self._sense()

    def _sense(self) -> None:
        """The sensor model on the plant's signals in the outputs (exact sensing: as they are)."""
        if self._exact_sensing:
            return
        assert self._sensors is not None and self._model is not None, "_build makes the sensors with the model"
        self._sensors.measure_signals(round(self._model.time / float(self.sensor_sample_period)), self._output_values)

    def _current_outputs(self) -> np.ndarray:
        if self._model is None:
            try:
                self._build()
            except PlantError as error:  # reported once by exit_initialization_mode / do_step
                self.log(str(error), Fmi2Status.error)
        return self._output_values

    # -- FMI ------------------------------------------------------------------------------
    def do_step(self, current_time: float, step_size: float) -> bool:
        if self._step_refused():
            return False
        try:
            plant = self._build()
            assert self._sensors is not None, "_build makes the sensors with the model"
            # tau_1..tau_6 as the drives apply them; the step writes the plant's signals into the outputs
            plant.step(step_size, self._sensors.actuate(self._input_values, self._applied), self._output_values)
        except PlantError as error:
            self._failed = True
            self.log(f"Plant: step at t = {current_time} s failed: {error}", Fmi2Status.error)
            return False
        self._sense()
        return True

    # -- full state: the plant's state too, not only the registered variables -------------
    def _get_fmu_state(self):
        state = {name: getattr(self, name) for name in PARAMETERS}
        state.update({s.name: value for s, value in zip(TORQUES, self._input_values)})
        state["failed"] = self._failed
        state["plant_state"] = self._build().get_state().to_array().tolist()
        return state

    def _set_fmu_state(self, state):
        for name in PARAMETERS:
            setattr(self, name, state[name])
        self._model = None
        self._initialized = True
        self._input_values[:] = [state[s.name] for s in TORQUES]
        self._failed = bool(state["failed"])
        plant = self._build()
        plant.set_state(PlantState.from_array(np.array(state["plant_state"]), plant.dof))
        self._refresh()

