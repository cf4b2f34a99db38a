"""The OPC UA adapter's errors and how the server's status codes are sorted into them."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

from ..base import FieldbusError, InvalidCommandError, WriteRefusedError

__all__ = [
    "CERT_REFUSED",
    "SESSION_LOST",
    "USER_REFUSED",
    "OpcUaCommandError",
    "OpcUaNodeError",
    "OpcUaSecurityError",
    "OpcUaWriteRefusedError",
    "Refused",
    "Refuser",
]

#: Service results that mean the session or the channel is gone (reconnect), as opposed
#: to a refusal of the request by a server that is still talking to us.
SESSION_LOST = frozenset(
    {
        "BadCommunicationError",
        "BadConnectionClosed",
        "BadDisconnect",
        "BadInvalidTimestamp",
        "BadNoCommunication",
        "BadNonceInvalid",
        "BadNotConnected",
        "BadRequestInterrupted",
        "BadRequestTimeout",
        "BadSecureChannelClosed",
        "BadSecureChannelIdInvalid",
        "BadSecureChannelTokenUnknown",
        "BadSecurityChecksFailed",
        "BadServerHalted",
        "BadServerNotConnected",
        "BadSessionClosed",
        "BadSessionIdInvalid",
        "BadSessionNotActivated",
        "BadShutdown",
        "BadTcpInternalError",
        "BadTimeout",
    }
)
CERT_REFUSED = frozenset(
    {
        "BadApplicationSignatureInvalid",
        "BadCertificateChainIncomplete",
        "BadCertificateInvalid",
        "BadCertificateIssuerRevocationUnknown",
        "BadCertificateIssuerRevoked",
        "BadCertificateIssuerTimeInvalid",
        "BadCertificateIssuerUseNotAllowed",
        "BadCertificatePolicyCheckFailed",
        "BadCertificateRevocationUnknown",
        "BadCertificateRevoked",
        "BadCertificateTimeInvalid",
        "BadCertificateUntrusted",
        "BadCertificateUriInvalid",
        "BadCertificateUseNotAllowed",
        "BadNoValidCertificates",
        "BadSecurityChecksFailed",
        "BadSecurityModeRejected",
        "BadSecurityPolicyRejected",
    }
)
USER_REFUSED = frozenset(
    {
        "BadIdentityTokenInvalid",
        "BadIdentityTokenRejected",
        "BadUserAccessDenied",
        "BadUserSignatureInvalid",
    }
)


class OpcUaSecurityError(FieldbusError):
    """A security refusal, by us or by the server; the message says what and why.

    By us: untrusted server certificate, no endpoint with the configured security, a
    certificate, key or password that cannot be used. By the server: our user or our
    client certificate. Retried only after the backoff interval,
    like any failed connection attempt (the cause may be fixed meanwhile).
    """


class OpcUaNodeError(FieldbusError):
    """A node of the loop file does not exist on the server or has an unusable type."""


class OpcUaCommandError(InvalidCommandError):
    """A command that cannot be written over OPC UA (raised before anything is sent)."""


class OpcUaWriteRefusedError(WriteRefusedError):
    """The server refused a write, per item or as a whole (ServiceFault).

    Attributes
    ----------
    refusals : Mapping[str, str]
        Status name by refused signal (e.g. ``{"v1": "BadOutOfRange"}``). Signals not
        listed were written (none, when ``whole_request``).
    whole_request : bool
        The server refused the whole Write request with a ServiceFault.
    """

    def __init__(self, refusals: Mapping[str, str], *, whole_request: bool = False) -> None:
        self.refusals = dict(refusals)
        self.whole_request = whole_request
        if whole_request:
            status = next(iter(self.refusals.values()), "?")
            names = ", ".join(self.refusals)
            text = f"write refused by the server: {status} (nothing written: {names})"
        else:
            parts = ", ".join(f"{n}: {s}" for n, s in self.refusals.items())
            text = f"write refused by the server ({parts})"
        super().__init__(text)


class Refused(Exception):  # noqa: N818 (internal carrier, never escapes)
    """Carries a translated connection failure out of the attempt."""

    def __init__(self, error: FieldbusError, reason: str) -> None:
        super().__init__(reason)
        self.error = error
        self.reason = reason


@dataclass(frozen=True)
class Refuser:
    """Makes the :class:`Refused` carrier of one endpoint (``OPC UA <endpoint>: ...``)."""

    where: str

    def __call__(self, cls: type[FieldbusError], reason: str) -> Refused:
        """A refusal of class ``cls`` for ``reason``."""
        return Refused(cls(f"OPC UA {self.where}: {reason}"), reason)
