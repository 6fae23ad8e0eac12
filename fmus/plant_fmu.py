"""Plant.fmu: a thin FMI 2.0 co-simulation facade over :class:`plant.Plant`.

Variables follow testbed.md's signal table. The plant is built lazily from the parameters
the first time an output is read or a step is taken, and rebuilt when a parameter changes.
The FMU state captures the plant's whole state (not only the registered variables).
"""

from __future__ import annotations

import math

import numpy as np
from pythonfmu import Boolean, Fmi2Causality, Fmi2Slave, Fmi2Variability, Integer, Real
from pythonfmu.enums import Fmi2Status

from fmus.slave_rules import SlaveRules
from plant import Plant as PlantModel
from plant import PlantError, PlantState, default_parameters
from plant.signals import PLANT_OUTPUTS, TORQUES

PARAMETERS = {
    # name: (default, description)
    "modes_per_beam": (2, "assumed modes per beam (0 = rigid, up to 8)"),
    "damping_ratio": (0.01, "modal damping ratio of every beam mode"),
    "bending_stiffness_scale": (1.0, "factor on every beam's EI (39.3 N m^2)"),
    "payload_mass_scale": (1.0, "factor on the payload's m, c and J"),
    "rtol": (1e-6, "relative tolerance of the plant's integrator"),
    "initial_payload_x": (-0.3, "initial payload pose x (m)"),
    "initial_payload_y": (0.9, "initial payload pose y (m)"),
    "initial_payload_phi": (0.0, "initial payload pose phi (rad)"),
}
# outputs after the signal table's: (name, description)
EXTRA_OUTPUTS = (("closure_error", "loop closure error, position norm (m)"), ("energy", "mechanical energy (J)"))


class Plant(SlaveRules, Fmi2Slave):
    """The testbed: two flexible arms holding one payload, exact closed-chain dynamics."""

    author = "coflex"
    description = ("Two planar three-joint arms with flexible links holding one rigid payload "
                   "(Damaren's testbed, shared/testbed.md): joint torques in, encoders, joint rates, "
                   "strain gauges and the true payload pose out")

    build_errors = (PlantError,)

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.modelName = "Plant"
        self._init_rules()
        self._failed = False
        for name, (default, _) in PARAMETERS.items():
            setattr(self, name, default)
        self.register_variable(Integer("modes_per_beam", causality=Fmi2Causality.parameter,
                                       variability=Fmi2Variability.fixed,
                                       description=PARAMETERS["modes_per_beam"][1],
                                       setter=lambda v: self._set_parameter("modes_per_beam", int(v))))
        for name, (_, text) in PARAMETERS.items():
            if name == "modes_per_beam":
                continue
            self.register_variable(Real(name, causality=Fmi2Causality.parameter,
                                        variability=Fmi2Variability.fixed, description=text,
                                        setter=lambda v, n=name: self._set_parameter(n, float(v))))
        self._add_inputs([(s.name, s.description) for s in TORQUES], Fmi2Variability.continuous)
        self._add_outputs([(s.name, s.description) for s in PLANT_OUTPUTS] + list(EXTRA_OUTPUTS),
                          Fmi2Variability.continuous)
        self.register_variable(Boolean("failed", causality=Fmi2Causality.output,
                                       variability=Fmi2Variability.discrete,
                                       description="true once a step has failed",
                                       getter=lambda: self._failed))

    # -- parameters and lazy construction -----------------------------------------------
    def parameters(self):
        params = default_parameters(modes_per_beam=int(self.modes_per_beam), damping_ratio=self.damping_ratio,
                                    rtol=self.rtol,
                                    initial_payload_pose=(self.initial_payload_x, self.initial_payload_y,
                                                          self.initial_payload_phi))
        return params.scaled(payload_mass=self.payload_mass_scale, beam_stiffness=self.bending_stiffness_scale)

    def _build(self) -> PlantModel:
        if self._model is None:
            self._model = PlantModel(self.parameters())
            self._refresh()
        return self._model

    def _refresh(self) -> None:
        """The outputs from the plant's state: the signal table's, then EXTRA_OUTPUTS."""
        out = self._model.outputs()
        values = np.concatenate((out.theta, out.omega, out.strain, out.payload_pose, out.payload_rate)).tolist()
        values.append(math.hypot(out.closure_error[0], out.closure_error[1]))
        values.append(out.energy)
        self._output_values = values

    def _current_outputs(self) -> list[float]:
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
            plant.step(step_size, self._input_values)  # tau_1..tau_6
        except PlantError as error:
            self._failed = True
            self.log(f"Plant: step at t = {current_time} s failed: {error}", Fmi2Status.error)
            return False
        self._refresh()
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
        self._input_values = [state[s.name] for s in TORQUES]
        self._failed = bool(state["failed"])
        plant = self._build()
        plant.set_state(PlantState.from_array(np.array(state["plant_state"]), plant.dof))
        self._refresh()

