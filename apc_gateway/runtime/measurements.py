"""The checks every measured output of a loop goes through before the controller sees it.

:class:`Measurements` runs each output's :class:`~apc_gateway.runtime.validation.
SignalValidator` (range, rate envelope, frozen value, protocol quality) and then the model
check (:class:`~apc_gateway.runtime.model_check.PredictionBand`) against the controller's
a-priori prediction, and keeps the latches and the error band between cycles.
"""

from __future__ import annotations

import numpy as np

from apc_gateway.config.models import LoopConfig
from apc_gateway.fieldbus.base import Quality, Reading, SignalValue

from .model_check import PredictionBand
from .validation import MeasurementCheck, SignalValidator

__all__ = ["Measurements", "influential_inputs"]


def influential_inputs(
    config: LoopConfig, *, samples: int = 20, share: float = 0.1
) -> list[tuple[int, ...]]:
    """The inputs that move each output, by the prior model's step responses.

    Input ``j`` moves output ``i`` when the prior's response of ``y_i`` to a unit step of
    ``u_j``, after ``max(samples, 3 * horizon)`` samples, is at least ``share`` of the
    largest response of ``y_i`` (scaled by the inputs' spans). A frozen check then
    never blames a sensor for not following an input that does not drive it (the drone's
    yaw does not answer the x command).

    Returns
    -------
    list of tuple of int
        Per output, the indexes of its influential inputs (never empty).
    """
    c = config.controller
    A, B = np.asarray(c.prior.A, dtype=float), np.asarray(c.prior.B, dtype=float)
    n, r, s = A.shape[0], A.shape[1], B.shape[2]
    steps = max(samples, 3 * c.horizon)
    spans = np.array([i.range[1] - i.range[0] for i in config.inputs], dtype=float)
    y = np.zeros((steps + n, r, s))  # response of every output to a step of every input
    for k in range(n, steps + n):
        acc = sum(A[i] @ y[k - 1 - i] for i in range(n))
        # an increments model sees the step once (du = 1 at the first sample), an
        # absolute one sees u = 1 from then on
        for i in range(B.shape[0]):
            if c.offset == "delta":
                if k - n == i:
                    acc = acc + B[i]
            elif k - n >= i:
                acc = acc + B[i]
        y[k] = acc
    final = np.abs(y.sum(axis=0) if c.offset == "delta" else y[-1]) * spans
    final = np.nan_to_num(final, nan=0.0, posinf=0.0, neginf=0.0)
    out = []
    for i in range(r):
        top = final[i].max()
        picked = tuple(int(j) for j in np.flatnonzero(final[i] >= share * top)) if top > 0 else ()
        out.append(picked or tuple(range(s)))
    return out


class Measurements:
    """Validators and the model check of a loop's outputs.

    Parameters
    ----------
    config : LoopConfig
    """

    def __init__(self, config: LoopConfig) -> None:
        inputs = [i.name for i in config.inputs]
        self.names = tuple(o.name for o in config.outputs)
        watched = influential_inputs(config)
        self.validators = [
            SignalValidator(
                o.name,
                MeasurementCheck(
                    o.range[0],
                    o.range[1],
                    o.max_rate,
                    frozen_cycles=o.frozen_cycles,
                    frozen_input_travel=o.frozen_input_travel,
                    frozen_inputs=(
                        watched[k]
                        if o.frozen_inputs is None
                        else tuple(inputs.index(n) for n in o.frozen_inputs)
                    ),
                    frozen_after_s=o.frozen_after_s,
                ),
            )
            for k, o in enumerate(config.outputs)
        ]
        self.band = PredictionBand(
            [o.model_check_band for o in config.outputs],
            [o.model_check_sigmas for o in config.outputs],
            [o.model_check for o in config.outputs],
        )

    def check(
        self,
        reading: Reading,
        t: float,
        inputs: np.ndarray | None,
        prediction: np.ndarray | None,
        horizon: np.ndarray,
    ) -> list[SignalValue]:
        """Judge every output of ``reading``; return them in controller order.

        Parameters
        ----------
        reading : Reading
        t : float
            Read time in plant seconds.
        inputs : ndarray, shape (s,), optional
            Applied inputs as fractions of their spans (frozen check).
        prediction : ndarray, shape (r,), optional
            The controller's a-priori prediction of this reading (None: no model check,
            e.g. before the first cycle or after the histories were lost).
        horizon : ndarray of int, shape (r,)
            Samples since each output's last measured value entered the histories (1 in
            normal operation).
        """
        out = [
            v.validate(reading.get(name), t, inputs)
            for name, v in zip(self.names, self.validators, strict=True)
        ]
        if prediction is None:  # no model (start, lost link): the rate envelope alone
            return out
        plausible = np.array([c.quality is Quality.GOOD for c in out])
        y = np.array([c.value for c in out])
        error = y - prediction
        suspect = self.band.suspect(error, horizon) & plausible
        if suspect.any():
            tol = self.band.tolerance(horizon)
            for i in np.flatnonzero(suspect):
                out[i] = self.validators[i].reject(
                    f"{self.names[i]}: {y[i]:g} disagrees with the model's prediction "
                    f"{prediction[i]:g} by {abs(error[i]):.4g} (band {tol[i]:.4g}): "
                    "suspect measurement"
                )
        fresh = np.array([not c.detail.startswith("released") for c in out])
        self.band.update(error, plausible & ~suspect & fresh & (np.asarray(horizon) <= 1))
        return out

    def acknowledge(self, output: str | None = None) -> list[str]:
        """Release the latch of one output (or all); return the outputs that were latched."""
        released = []
        for name, v in zip(self.names, self.validators, strict=True):
            if (output is None or name == output) and v.acknowledge():
                released.append(name)
        return released

    def any_frozen(self) -> bool:
        """Whether an output reads frozen now (the readings before it were the stuck value)."""
        return any(v.frozen for v in self.validators)

    def latched(self) -> dict[str, str]:
        """Output name -> why it is latched, for the latched outputs."""
        return {n: v.latched for n, v in zip(self.names, self.validators, strict=True) if v.latched}
