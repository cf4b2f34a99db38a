"""Build the MIMO-APC of a loop file."""

from __future__ import annotations

import numpy as np

from apc_gateway.config.models import AdaptationConfig, LoopConfig
from apc_gateway.control import (
    ActuatorLimits,
    AdaptationSettings,
    ArxModel,
    DriverBlock,
    MimoApc,
    OperatingLimits,
    ReferenceModel,
)

__all__ = ["adaptation_settings", "build_controller", "operating_limits"]


def adaptation_settings(a: AdaptationConfig) -> AdaptationSettings | None:
    """The estimator settings of an ``[controller.adaptation]`` section (``None``: fixed)."""
    if not a.enabled:
        return None
    return AdaptationSettings(
        forgetting=a.forgetting,
        p0=a.p0,
        reset_threshold=(
            tuple(a.reset_threshold) if isinstance(a.reset_threshold, list) else a.reset_threshold
        ),
        reset_holdoff=a.reset_holdoff,
        reset_skip=a.reset_skip,
        trace_max=a.trace_max,
        dead_zone=a.dead_zone,
        dead_zone_sigma=a.dead_zone_sigma,
        reset_sigma=a.reset_sigma,
        excitation_sigma=a.excitation_sigma,
    )


def operating_limits(config: LoopConfig) -> OperatingLimits:
    """The outputs' operating limits of a loop file (``-inf``/``inf`` where none is set)."""
    lows = [o.operating_limits[0] if o.operating_limits else -np.inf for o in config.outputs]
    highs = [o.operating_limits[1] if o.operating_limits else np.inf for o in config.outputs]
    return OperatingLimits(lows, highs, size=len(config.outputs))


def build_controller(config: LoopConfig, y0: np.ndarray, u0: np.ndarray) -> MimoApc:
    """Create the controller of ``config`` at the operating point ``(y0, u0)``.

    Times in the config are plant seconds; the controller's sample time is ``period_s``.
    """
    c = config.controller
    if c.prior is None:
        raise ValueError(f"{config.name}: the loop file has no [controller.prior]")
    T = config.period_s
    r = len(config.outputs)
    drivers = c.driver if isinstance(c.driver, list) else [c.driver] * r
    models = [
        ReferenceModel.first_order(d.tau_s, T)
        if d.kind == "first_order"
        else ReferenceModel.second_order(d.tau_s, d.zeta, T)
        for d in drivers
    ]
    limits = ActuatorLimits(
        [i.range[0] for i in config.inputs],
        [i.range[1] for i in config.inputs],
        [i.rate_max if i.rate_max is not None else np.inf for i in config.inputs],
        size=len(config.inputs),
    )
    return MimoApc(
        ArxModel(np.array(c.prior.A), np.array(c.prior.B)),
        horizon=c.horizon,
        sample_time=T,
        driver=DriverBlock(models, c.horizon),
        limits=limits,
        adaptation=adaptation_settings(c.adaptation),
        offset=c.offset,
        y0=y0,
        u0=u0,
        rcond_min=c.rcond_min,
        noise_filter_s=c.noise_filter_s,
        noise_filter_order=c.noise_filter_order,
        priority=[o.priority for o in config.outputs],
        operating_limits=operating_limits(config),
        constraint_aware=[d.constraint_aware for d in drivers],
        constraint_margin=c.constraint_margin,
        saturation_aware=c.saturation_aware,
    )
