"""What both FMU facades share: fixed parameters, model errors as FMI statuses, and Real
inputs and outputs held in float64 vectors with a direct get_real / set_real.

A mixin next to ``Fmi2Slave`` rather than a subclass of it, so that pythonfmu's loader
still sees each facade as a direct ``Fmi2Slave`` class. Bundled into both FMUs.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import numpy as np
from pythonfmu import Boolean, Fmi2Causality, Fmi2Variability, Integer, Real, String
from pythonfmu.enums import Fmi2Status

if TYPE_CHECKING:  # the facades' other base, which the mixin's methods call
    from pythonfmu import Fmi2Slave as _Slave
else:
    _Slave = object


def fmi_type(value: Any) -> type:
    """The FMI 2.0 type of a parameter whose default is ``value``: a parameter's type is its
    default's, which comes from the model's dataclass field (bool, int, float or str)."""
    for python, fmi in ((bool, Boolean), (int, Integer), (float, Real), (str, String)):
        if isinstance(value, python):
            return fmi
    raise TypeError(f"default {value!r} ({type(value).__name__}): an FMU parameter is a bool, int, float or str")


class SlaveRules(_Slave):
    """``_build()`` makes the model from the parameters; ``build_errors`` are the model's
    errors for bad parameters.

    Real inputs registered with :meth:`_add_inputs` live in ``self._input_values`` and Real
    outputs registered with :meth:`_add_outputs` in ``self._output_values`` (float64 vectors,
    in the order registered, written in place). :meth:`get_real` / :meth:`set_real` serve
    them as whole vectors (the FMU's runtime copies a float64 vector straight into the host's
    array) instead of pythonfmu's per-variable type check and getter / setter call; every
    other variable (parameters, wrong types) goes through pythonfmu's own, unchanged.
    """

    build_errors: tuple[type[Exception], ...] = ()

    def _init_rules(self) -> None:
        self._model: Any = None  # each facade's own model, built by _build
        self._initialized = False
        self._refused: str | None = None
        self._input_values = np.zeros(0)
        self._input_index: dict[int, int] = {}  # value reference -> position
        self._input_refs: list[int] = []
        self._output_values = np.zeros(0)
        self._output_index: dict[int, int] = {}
        self._output_refs: list[int] = []
        # the tuples of value references the runtime hands in for every input / output in order
        # (fmus/native/runtime.c keeps one per call type): recognized by identity after the first
        self._all_inputs: tuple[int, ...] | None = None
        self._all_outputs: tuple[int, ...] | None = None

    def _build(self):
        """The model the facade wraps, built from its parameters on first use (each facade's own)."""
        raise NotImplementedError

    # -- parameters ----------------------------------------------------------------------
    def _add_parameters(self, table: Mapping[str, tuple[Any, str]]) -> None:
        """Fixed parameters ``name: (default, description)``, each of the FMI type of its
        default (:func:`fmi_type`), set through :meth:`_set_parameter`."""
        for name, (default, text) in table.items():
            setattr(self, name, default)
            self.register_variable(fmi_type(default)(name, causality=Fmi2Causality.parameter,
                                                     variability=Fmi2Variability.fixed, description=text,
                                                     setter=lambda v, n=name: self._set_parameter(n, v)))

    # -- Real inputs and outputs --------------------------------------------------------
    def _add_inputs(self, variables, variability) -> None:
        """Real inputs ``(name, description)``, each 0.0 until set."""
        variables = list(variables)
        first = len(self._input_values)
        self._input_values = np.concatenate((self._input_values, np.zeros(len(variables))))
        for position, (name, description) in enumerate(variables, start=first):
            variable = Real(name, causality=Fmi2Causality.input, variability=variability, description=description,
                            getter=lambda i=position: self._input_values[i],
                            setter=lambda value, i=position: self._set_input(i, value))
            self.register_variable(variable)
            self._input_index[variable.value_reference] = position
            self._input_refs.append(variable.value_reference)

    def _set_input(self, position: int, value: float) -> None:
        self._input_values[position] = value

    def _add_outputs(self, variables, variability) -> None:
        """Real outputs ``(name, description)``, each 0.0 until the model sets them."""
        variables = list(variables)
        first = len(self._output_values)
        self._output_values = np.concatenate((self._output_values, np.zeros(len(variables))))
        for position, (name, description) in enumerate(variables, start=first):
            variable = Real(name, causality=Fmi2Causality.output, variability=variability, description=description,
                            getter=lambda i=position: self._current_outputs()[i])
            self.register_variable(variable)
            self._output_index[variable.value_reference] = position
            self._output_refs.append(variable.value_reference)

    def _current_outputs(self) -> np.ndarray:
        """The output values to report (a facade may bring its model up to date first)."""
        return self._output_values

    def get_real(self, vrs):
        if vrs is self._all_outputs or self._every(vrs, self._output_refs, "_all_outputs"):
            # every output in order, what a master reads each step: read (copied) by the runtime
            # before anything changes it
            return self._current_outputs()
        index = self._output_index
        try:
            positions = [index[vr] for vr in vrs]
        except KeyError:  # not only outputs
            return super().get_real(vrs)
        return self._current_outputs()[positions]

    def set_real(self, vrs, values) -> None:
        if vrs is self._all_inputs or self._every(vrs, self._input_refs, "_all_inputs"):
            self._input_values[:] = values  # every input in order: what a master sets each step
            return
        index = self._input_index
        inputs = self._input_values
        for vr, value in zip(vrs, values):
            position = index.get(vr)
            if position is None:  # a parameter, or not a Real: pythonfmu's setter or type error
                super().set_real([vr], [value])
            else:
                inputs[position] = value

    def _every(self, vrs, refs: list[int], seen: str) -> bool:
        """Whether ``vrs`` are ``refs`` in order; a tuple that is, kept in ``seen``, is known by
        identity from then on."""
        if list(vrs) != refs:
            return False
        if type(vrs) is tuple:
            setattr(self, seen, vrs)
        return True

    # -- parameters and errors ----------------------------------------------------------
    def _set_parameter(self, name: str, value) -> None:
        if self._initialized:  # variability "fixed": FMI 2.0 allows no change after initialization
            # refused: logged now, and the next doStep fails, so that a master that does not
            # read the log stops too
            self._refused = f"{self.modelName}: parameter {name} cannot change after initialization"
            self.log(self._refused, Fmi2Status.error)
            return
        setattr(self, name, value)
        self._model = None

    def exit_initialization_mode(self):
        try:
            self._build()
        except self.build_errors as error:
            self.log(f"{self.modelName}: bad parameters: {error}", Fmi2Status.error)
            raise
        self._initialized = True

    def _step_refused(self) -> bool:
        """True (and logged) when a refused parameter change must fail this step."""
        if self._refused:
            self.log(self._refused, Fmi2Status.error)
        return bool(self._refused)
