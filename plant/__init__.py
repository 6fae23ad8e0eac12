"""The testbed plant: data, kinematics and exact closed-chain flexible dynamics.

Nothing here knows about FMI or CAN.
"""

from .actuators import ActuatorModel
from .chain import Chart
from .errors import (
    ConfigurationError,
    MassDataError,
    MechanismSingularityError,
    ParameterError,
    PlantError,
    StepError,
)
from .parameters import BeamPart, FlexibleBody, Payload, PlantParameters, RigidPart
from .plant import Plant, PlantOutputs, PlantState
from .sensors import SensorModel, Sensors
from .testbed import default_parameters

__all__ = [
    "ActuatorModel", "BeamPart", "Chart", "ConfigurationError", "FlexibleBody", "MassDataError",
    "MechanismSingularityError", "ParameterError", "Payload", "Plant", "PlantError", "PlantOutputs",
    "PlantParameters", "PlantState", "RigidPart", "SensorModel", "Sensors", "StepError", "default_parameters",
]
