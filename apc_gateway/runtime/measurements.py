"""The checks every measured output of a loop goes through before the controller sees it.

:class:`Measurements` runs each output's :class:`~apc_gateway.runtime.validation.
SignalValidator` (range, rate envelope, frozen value, protocol quality) and then the model
check (:class:`~apc_gateway.runtime.model_check.PredictionBand`) against the controller's
a-priori prediction, and keeps the latches and the error band between cycles.
"""

from __future__ import annotations

import math

import numpy as np

from apc_gateway.config.models import LoopConfig
from apc_gateway.fieldbus.base import Quality, Reading, SignalValue

from .model_check import PredictionBand
from .validation import MeasurementCheck, SignalValidator

__all__ = ["Measurements", "prior_step_responses"]

_MOTION_SAMPLES = 200
"""Samples of input history the frozen check's motion rule looks back over."""


def prior_step_responses(config: LoopConfig, samples: int) -> np.ndarray:
    """Step responses of the loop file's prior model, shape ``(samples, r, s)``.

    ``S[k, i, j]``: the change of output ``i``, ``k + 1`` samples after a unit step of
    input ``j`` (output units per input unit), for the model form the loop uses (an
    increments model when ``controller.offset = "delta"``). Non-finite values (an
    explosive prior) become 0: they must not make a frozen check fire.
    """
    c = config.controller
    if c.prior is None:  # no model yet (a loop being commissioned): no motion rule
        return np.zeros((samples, len(config.outputs), len(config.inputs)))
    A, B = np.asarray(c.prior.A, dtype=float), np.asarray(c.prior.B, dtype=float)
    n, r, s = A.shape[0], A.shape[1], B.shape[2]
    y = np.zeros((samples + n, r, s))
    with np.errstate(all="ignore"):
        for k in range(n, samples + n):
            acc = sum(A[i] @ y[k - 1 - i] for i in range(n))
            # an increments model sees the step once (du = 1 at the first sample), an
            # absolute one sees u = 1 from then on
            for i in range(B.shape[0]):
                if (k - n == i) if c.offset == "delta" else (k - n >= i):
                    acc = acc + B[i]
            y[k] = acc
        out = np.cumsum(y[n:], axis=0) if c.offset == "delta" else y[n:]
    return np.nan_to_num(out, nan=0.0, posinf=0.0, neginf=0.0)


class Measurements:
    """Validators and the model check of a loop's outputs.

    Parameters
    ----------
    config : LoopConfig
    """

    def __init__(self, config: LoopConfig) -> None:
        self.names = tuple(o.name for o in config.outputs)
        self.validators = [
            SignalValidator(
                o.name,
                MeasurementCheck(
                    o.range[0],
                    o.range[1],
                    o.max_rate,
                    frozen_cycles=o.frozen_cycles,
                    frozen_motion=(
                        None
                        if o.frozen_motion is None
                        else o.frozen_motion * (o.range[1] - o.range[0])
                    ),
                    frozen_after_s=o.frozen_after_s,
                ),
            )
            for o in config.outputs
        ]
        self._steps = prior_step_responses(config, _MOTION_SAMPLES)
        # input increments in a doubled ring (2N, s): row p and p + N hold the same
        # increment, so ring[head : head + N] is always the last N, newest first,
        # without shifting the buffer every cycle
        self._ring = np.zeros((2 * _MOTION_SAMPLES, len(config.inputs)))
        self._head = 0
        self._du_n = 0
        self._u_prev: np.ndarray | None = None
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
            The inputs the plant has now (read back), in their units (frozen check);
            None when unknown.
        prediction : ndarray, shape (r,), optional
            The controller's a-priori prediction of this reading (None: no model check,
            e.g. before the first cycle or after the histories were lost).
        horizon : ndarray of int, shape (r,)
            Samples since each output's last measured value entered the histories (1 in
            normal operation).
        """
        known = self._push_inputs(inputs)
        names, validators = self.names, self.validators
        samples = [reading.get(name) for name in names]
        # the motion rule is consulted only for a reading equal to its predecessor (a
        # possible stuck sensor), and only as far back as the longest such run
        runs = [v.run_after(c.value) for v, c in zip(validators, samples, strict=True)]
        longest = max(runs)
        motion = self._motion(longest) if known and longest > 0 else None
        out = [
            v.validate(c, t, None if motion is None else motion[:, i])
            for i, (v, c) in enumerate(zip(validators, samples, strict=True))
        ]
        if prediction is None:  # no model (start, lost link): the rate envelope alone
            return out
        plausible = [c.quality is Quality.GOOD for c in out]
        predicted = prediction.tolist()
        error = [c.value - p for c, p in zip(out, predicted, strict=True)]
        hor = np.asarray(horizon).tolist()
        suspect = [
            s and ok for s, ok in zip(self.band.suspects(error, hor), plausible, strict=True)
        ]
        if any(suspect):
            tol = self.band.tolerance(horizon)
            for i, bad in enumerate(suspect):
                if not bad:
                    continue
                out[i] = validators[i].reject(
                    f"{names[i]}: {out[i].value:g} disagrees with the model's prediction "
                    f"{predicted[i]:g} by {abs(error[i]):.4g} (band {tol[i]:.4g}): "
                    "suspect measurement"
                )
        self.band.take(
            error,
            [
                ok and not bad and h <= 1 and not c.detail.startswith("released")
                for ok, bad, h, c in zip(plausible, suspect, hor, out, strict=True)
            ],
        )
        return out

    def _push_inputs(self, inputs: np.ndarray | None) -> bool:
        """Record this cycle's input increment; False when the inputs are unknown."""
        if inputs is None or not all(map(math.isfinite, inputs.tolist())):
            self._u_prev = None
            return False
        n = _MOTION_SAMPLES
        head = self._head = (self._head - 1) % n
        ring = self._ring
        if self._u_prev is None:
            ring[head] = 0.0
        else:
            np.subtract(inputs, self._u_prev, out=ring[head])
        ring[head + n] = ring[head]
        self._u_prev = np.array(inputs, dtype=float)
        self._du_n = min(self._du_n + 1, n)
        return True

    def _motion(self, rows: int) -> np.ndarray:
        """Predicted output motion over the last 1..k samples, shape ``(k, r)`` (abs).

        ``k = min(rows, samples recorded)``: a validator whose run of identical readings
        is ``c`` long looks at row ``c - 1`` only (:meth:`~.validation.SignalValidator.
        run_after`), so the rows beyond the longest run are not computed.
        """
        n = min(self._du_n, rows)
        # the m-th entry: sum over the last m increments of S[j] @ du[j]
        du = self._ring[self._head : self._head + n]
        contrib = np.matmul(self._steps[:n], du[:, :, None])[:, :, 0]
        return np.abs(np.cumsum(contrib, 0))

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

    def frozen_since(self) -> int:
        """Cycles since the oldest stuck reading of the frozen outputs (0: none frozen)."""
        return max((v.frozen_for for v in self.validators if v.frozen), default=0)

    def latched(self) -> dict[str, str]:
        """Output name -> why it is latched, for the latched outputs."""
        return {n: v.latched for n, v in zip(self.names, self.validators, strict=True) if v.latched}
