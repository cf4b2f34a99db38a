"""Build the MIMO-APC of a loop file."""

from __future__ import annotations

import numpy as np

from apc_gateway.config.models import LoopConfig
from apc_gateway.control import (
    ActuatorLimits,
    AdaptationSettings,
    ArxModel,
    DriverBlock,
    MimoApc,
    ReferenceModel,
)

__all__ = ["build_controller"]


def build_controller(config: LoopConfig, y0: np.ndarray, u0: np.ndarray) -> MimoApc:
    """Create the controller of ``config`` at the operating point ``(y0, u0)``.

    Times in the config are plant seconds; the controller's sample time is ``period_s``.
    """
    c = config.controller
    T = config.period_s
    r = len(config.outputs)
    drivers = c.driver if isinstance(c.driver, list) else [c.driver] * r
    models = [
        ReferenceModel.first_order(d.tau_s, T)
        if d.kind == "first_order"
        else ReferenceModel.second_order(d.tau_s, d.zeta, T)
        for d in drivers
    ]
    a = c.adaptation
    adaptation = (
        AdaptationSettings(
            forgetting=a.forgetting,
            p0=a.p0,
            reset_threshold=(
                tuple(a.reset_threshold)
                if isinstance(a.reset_threshold, list)
                else a.reset_threshold
            ),
            reset_holdoff=a.reset_holdoff,
            reset_skip=a.reset_skip,
            trace_max=a.trace_max,
            dead_zone=a.dead_zone,
        )
        if a.enabled
        else None
    )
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
        adaptation=adaptation,
        offset=c.offset,
        y0=y0,
        u0=u0,
        rcond_min=c.rcond_min,
    )
