"""The paper's passivity-based adaptive controller (Sec. 4-5): mu-tip rate, load sharing,
regressor feedforward, adaptation law, and the payload's pose and rate from encoders and
strain gauges.

Uses the plant's testbed data and kinematics only; nothing here knows about FMI or CAN.
"""

from .config import (
    ESTIMATORS,
    FRICTION_REGRESSORS,
    IMPLEMENTATIONS,
    MAX_PREDICTED_PERIODS,
    MODES,
    ControllerConfig,
    adaptation_gain,
    feedback_gain,
    true_payload_parameters,
)
from .controller import Controller, ControllerOutput, Measurements
from .errors import ConfigurationError, ControllerError
from .estimation import PayloadEstimate, PayloadEstimator
from .trajectory import CircleTrajectory, DesiredState

__all__ = [
    "ESTIMATORS", "FRICTION_REGRESSORS", "IMPLEMENTATIONS", "MAX_PREDICTED_PERIODS", "MODES", "CircleTrajectory",
    "ConfigurationError", "Controller",
    "ControllerConfig", "ControllerError", "ControllerOutput", "DesiredState", "Measurements",
    "PayloadEstimate", "PayloadEstimator", "adaptation_gain", "feedback_gain", "true_payload_parameters",
]
