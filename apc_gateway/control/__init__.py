"""The MIMO-APC control core: numpy/scipy only, no I/O, no clocks.

Typical use::

    from apc_gateway.control import (ArxModel, DriverBlock, ActuatorLimits,
                                     AdaptationSettings, MimoApc)
    ctrl = MimoApc(model, horizon=4, sample_time=1.0,
                   driver=DriverBlock.first_order(3.0, 1.0, 4, outputs=2),
                   limits=ActuatorLimits(0.0, 10.0, size=2),
                   adaptation=AdaptationSettings(forgetting=1.0, reset_threshold=0.5))
    u = ctrl.step(y, ysp)        # AUTO
    ctrl.track(y, u_manual)      # MANUAL / HOLD: learn from what the plant got
"""

from .arx import ArxModel, incremental_to_absolute
from .constrained import approach_scale, at_limits, bounded_law, input_box
from .controller import MimoApc, OffsetMode
from .diagnostics import ControllerDiagnostics
from .driver import DriverBlock, ReferenceModel
from .errors import ControlError, DimensionError, MeasurementError, ParameterError, StateError
from .identify import fit_arx
from .law import LawFactor, LawStatus, factorize_law, solve_law
from .limits import ActuatorLimits
from .mrls import AdaptationEvent, AdaptationSettings, Mrls
from .noise import NoiseEstimator, prediction_error_std
from .observer import FilteredPredictor, observer_polynomial
from .performance import iae, ise, itae, overshoot, settling_time
from .prediction import HorizonPredictor, PredictionCoefficients, prediction_coefficients
from .setpoints import OperatingLimits, SetpointClamp, clamp_setpoints

__all__ = [
    "ActuatorLimits",
    "AdaptationEvent",
    "AdaptationSettings",
    "ArxModel",
    "ControlError",
    "ControllerDiagnostics",
    "DimensionError",
    "DriverBlock",
    "FilteredPredictor",
    "HorizonPredictor",
    "LawFactor",
    "LawStatus",
    "MeasurementError",
    "MimoApc",
    "Mrls",
    "NoiseEstimator",
    "OffsetMode",
    "OperatingLimits",
    "ParameterError",
    "PredictionCoefficients",
    "ReferenceModel",
    "SetpointClamp",
    "StateError",
    "approach_scale",
    "at_limits",
    "bounded_law",
    "clamp_setpoints",
    "factorize_law",
    "fit_arx",
    "iae",
    "incremental_to_absolute",
    "input_box",
    "ise",
    "itae",
    "observer_polynomial",
    "overshoot",
    "prediction_coefficients",
    "prediction_error_std",
    "settling_time",
    "solve_law",
]
