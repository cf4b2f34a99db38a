"""Run a controller against a plant model and score the run."""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import numpy as np

from apc_gateway.control import MimoApc, iae, ise, itae, overshoot
from plant_emulators.models.base import PlantModel

__all__ = ["ClosedLoopResult", "OutputIndices", "run_closed_loop", "summarize"]


@dataclass(frozen=True)
class ClosedLoopResult:
    """Trajectories of a closed-loop run.

    Attributes
    ----------
    t : ndarray, shape (N,)
        Sample times in seconds (the measurement at ``t[k]`` is ``y[k]``).
    y, ysp : ndarray, shape (N, r)
        Measured outputs and setpoints.
    u : ndarray, shape (N, s)
        Inputs applied from ``t[k]`` to ``t[k+1]``.
    prediction_error : ndarray, shape (N, r)
        The controller's a-priori one-step prediction error.
    resets : int
        Covariance resets during the run.
    sample_time : float
        Seconds.
    output_names, input_names : tuple of str
    reset_times : tuple of float
        Plant times (s) of the samples at which the covariance was reset (empty for a
        controller without adaptation).
    u_min, u_max : ndarray, shape (s,), or None
        The absolute input limits the controller worked with, if it has any.
    """

    t: np.ndarray
    y: np.ndarray
    ysp: np.ndarray
    u: np.ndarray
    prediction_error: np.ndarray
    resets: int
    sample_time: float
    output_names: tuple[str, ...]
    input_names: tuple[str, ...]
    reset_times: tuple[float, ...] = ()
    u_min: np.ndarray | None = field(default=None, compare=False)
    u_max: np.ndarray | None = field(default=None, compare=False)


def run_closed_loop(
    controller: MimoApc, plant: PlantModel, setpoints: np.ndarray
) -> ClosedLoopResult:
    """Run ``u = controller.step(y, ysp); y = plant.step(u, T)`` over a setpoint schedule.

    Parameters
    ----------
    controller : MimoApc
    plant : PlantModel
        Its ``step(u, dt)`` is called with ``dt = controller.sample_time``.
    setpoints : ndarray, shape (N, r)
        Setpoint of each sample.
    """
    T = controller.sample_time
    N = setpoints.shape[0]
    y_log = np.empty((N, controller.r))
    u_log = np.empty((N, controller.s))
    e_log = np.empty((N, controller.r))
    y = plant.outputs()
    resets0 = controller.estimator.resets
    seen = resets0
    reset_times: list[float] = []
    for k in range(N):
        y_log[k] = y
        u = controller.step(y, setpoints[k])
        e_log[k] = controller.estimator.last_error
        if controller.estimator.resets != seen:
            seen = controller.estimator.resets
            reset_times.append(k * T)
        u_log[k] = u
        y = plant.step(u, T)
    return ClosedLoopResult(
        t=T * np.arange(N),
        y=y_log,
        ysp=np.array(setpoints, dtype=float),
        u=u_log,
        prediction_error=e_log,
        resets=controller.estimator.resets - resets0,
        sample_time=T,
        output_names=tuple(plant.output_names),
        input_names=tuple(plant.input_names),
        reset_times=tuple(reset_times),
        u_min=np.array(controller.limits.u_min, dtype=float),
        u_max=np.array(controller.limits.u_max, dtype=float),
    )


@dataclass(frozen=True)
class OutputIndices:
    """Performance of one output over a whole run.

    ISE/IAE/ITAE are ``T sum`` over the run (t from 0), overshoot is the largest of the
    setpoint steps (in % of each step, from the previous setpoint), final_error is
    ``|y - ysp|`` at the last sample.
    """

    name: str
    ise: float
    iae: float
    itae: float
    overshoot_pct: float
    final_error: float


def summarize(result: ClosedLoopResult) -> list[OutputIndices]:
    """Compute the indices of every output of a run."""
    T = result.sample_time
    ise_v = ise(result.y, result.ysp, T)
    iae_v = iae(result.y, result.ysp, T)
    itae_v = itae(result.y, result.ysp, T)
    out = []
    for i, name in enumerate(result.output_names):
        sp = result.ysp[:, i]
        y = result.y[:, i]
        changes = np.flatnonzero(np.diff(sp)) + 1
        bounds = [0, *changes.tolist(), sp.size]
        worst = 0.0
        for a, b in itertools.pairwise(bounds):
            # a setpoint step starts from the previous setpoint; the first window from the
            # measured output, if it is clearly away from the setpoint (not just noise)
            if a > 0:
                start = sp[a - 1]
            elif abs(sp[0] - y[0]) > 0.01 * max(abs(sp[0]), 1.0):
                start = y[0]
            else:
                continue
            if abs(sp[a] - start) > 1e-9:
                worst = max(worst, overshoot(y[a:b], start, sp[a]))
        out.append(
            OutputIndices(
                name=name,
                ise=float(ise_v[i]),
                iae=float(iae_v[i]),
                itae=float(itae_v[i]),
                overshoot_pct=worst,
                final_error=float(abs(result.y[-1, i] - sp[-1])),
            )
        )
    return out
