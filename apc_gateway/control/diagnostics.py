"""A snapshot of what the controller did at its last sample (for telemetry and tests)."""

from __future__ import annotations

from dataclasses import asdict, dataclass

__all__ = ["ControllerDiagnostics"]


@dataclass(frozen=True)
class ControllerDiagnostics:
    """A snapshot of what the controller did at its last sample.

    Attributes
    ----------
    sample : int
        Samples processed (``step`` and ``track``).
    prediction_error : tuple of float
        A-priori one-step prediction error ``e_k`` per output (output units).
    trace_p : float
        ``trace(P)`` of the estimator.
    resets : int
        Covariance resets so far.
    trace_bound_count : int
        Times the trace bound engaged.
    adapted : bool
        Whether the estimator updated Theta at the last sample.
    h_rcond : float
        Reciprocal condition number of the priority-weighted ``H`` at the last ``step``
        (1 is best; equal weights: of ``H``).
    law_status : str
        ``"ok"``, ``"ill_conditioned"`` or ``"singular"`` (see
        :class:`~apc_gateway.control.law.LawStatus`).
    limited : tuple of bool
        Inputs changed by the limits (re-solve or clipping) at the last ``step``.
    desired : tuple of float
        ``y_d(k+Np)`` of the last ``step`` (after the constraint-aware driver).
    u_law : tuple of float
        The law's output before the limits.
    saturated : tuple of bool
        Inputs at a limit at the last ``step`` (on a range bound or moved by a full rate
        step).
    approach_scale : float
        The constraint-aware driver's scale of the approach (1: not slowed).
    setpoint_clamped : tuple of bool
        Setpoints clamped onto an operating limit at the last ``step``.
    noise_std : tuple of float
        Online estimate of the measurement noise of each output (standard deviation,
        output units; 0 until enough samples were seen).
    dead_zone : tuple of float
        The noise band of the averaged prediction error at the last sample (output units):
        the estimator fits a sample only when the averaged error leaves it (and the
        outputs moved beyond noise); empty without adaptation.
    """

    sample: int
    prediction_error: tuple[float, ...]
    trace_p: float
    resets: int
    trace_bound_count: int
    adapted: bool
    h_rcond: float
    law_status: str
    limited: tuple[bool, ...]
    desired: tuple[float, ...]
    u_law: tuple[float, ...]
    saturated: tuple[bool, ...] = ()
    approach_scale: float = 1.0
    setpoint_clamped: tuple[bool, ...] = ()
    noise_std: tuple[float, ...] = ()
    dead_zone: tuple[float, ...] = ()

    def as_dict(self) -> dict[str, object]:
        """Return a JSON-friendly dict."""
        return asdict(self)
