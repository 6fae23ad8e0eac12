"""What both FMU facades share: fixed parameters, and model errors as FMI statuses.

A mixin next to ``Fmi2Slave`` rather than a subclass of it, so that pythonfmu's loader
still sees each facade as a direct ``Fmi2Slave`` class. Bundled into both FMUs.
"""

from __future__ import annotations

from pythonfmu.enums import Fmi2Status


class SlaveRules:
    """``_build()`` makes the model from the parameters; ``build_errors`` are the model's
    errors for bad parameters."""

    build_errors: tuple[type[Exception], ...] = ()

    def _init_rules(self) -> None:
        self._model = None
        self._initialized = False
        self._refused: str | None = None

    def _build(self):
        raise NotImplementedError

    def _set_parameter(self, name: str, value) -> None:
        if self._initialized:  # variability "fixed": FMI 2.0 allows no change after initialization
            # refused, and reported by the next doStep (an exception here would go through
            # pythonfmu's C bridge, which does not survive it)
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
