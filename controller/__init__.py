"""The paper's passivity-based adaptive controller (Sec. 4-5): mu-tip rate, load sharing,
regressor feedforward, adaptation law, and sensing from encoders and strain gauges.

Uses the plant's testbed data and kinematics only; nothing here knows about FMI or CAN.
"""

from .config import MODES, ControllerConfig, adaptation_gain, feedback_gain, true_payload_parameters
from .controller import Controller, ControllerOutput
from .errors import ConfigurationError, ControllerError
from .sensing import Measurements, PayloadEstimator
from .trajectory import CircleTrajectory, DesiredState

__all__ = [
    "MODES", "CircleTrajectory", "ConfigurationError", "Controller", "ControllerConfig",
    "ControllerError", "ControllerOutput", "DesiredState", "Measurements", "PayloadEstimator",
    "adaptation_gain", "feedback_gain", "true_payload_parameters",
]
