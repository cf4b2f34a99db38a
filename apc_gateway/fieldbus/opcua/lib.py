"""The asyncua binding: the one module of :mod:`apc_gateway` that imports asyncua (2.1).

The rest of :mod:`apc_gateway.fieldbus.opcua` uses asyncua through the names re-exported
here, and the few places where the adapter reaches into asyncua's internals (to discard a
client without a request, to turn a ServiceFault answer to OpenSecureChannel into a status
error) live here too, so an asyncua upgrade is checked in one file.
"""

from __future__ import annotations

import asyncio
import logging
from typing import Any

from asyncua import Client, ua
from asyncua.client.ua_client import UaClientState
from asyncua.common.utils import Buffer, ServiceError
from asyncua.crypto.security_policies import SecurityPolicyBasic256Sha256
from asyncua.crypto.truststore import TrustStore
from asyncua.crypto.validator import CertificateValidator, CertificateValidatorOptions
from asyncua.ua.ua_binary import nodeid_from_binary, struct_from_binary

__all__ = [
    "CertificateValidator",
    "CertificateValidatorOptions",
    "Client",
    "SecurityPolicyBasic256Sha256",
    "ServiceError",
    "TrustStore",
    "UaClientState",
    "kill",
    "report_channel_faults",
    "service_fault_code",
    "status_name",
    "ua",
]

_log = logging.getLogger("apc_gateway.fieldbus.opcua")


def status_name(code: int) -> str:
    """Symbolic name of an OPC UA StatusCode (info bits ignored), e.g. ``"BadOutOfRange"``.

    Parameters
    ----------
    code : int
        The 32-bit status code.

    Returns
    -------
    str
        The name, or e.g. ``"Bad (0x80FF0000)"`` for a code asyncua does not know.
    """
    base = int(code) & 0xFFFF0000
    try:
        name = ua.StatusCode(base).name
    except Exception:  # defensive: never fail on a status code
        name = ""
    if name in ("", "Good", "Uncertain", "Bad") and base != 0:
        return f"{name or 'StatusCode'} (0x{base:08X})"
    return name


_SERVICE_FAULT = ua.FourByteNodeId(ua.ObjectIds.ServiceFault_Encoding_DefaultBinary)


def service_fault_code(body: Buffer) -> int | None:
    """The ServiceResult of a message body that is a ServiceFault, else None."""
    try:
        data = body.copy()
        if nodeid_from_binary(data) != _SERVICE_FAULT:
            return None
        return int(struct_from_binary(ua.ResponseHeader, data).ServiceResult.value)
    except Exception:  # not decodable: let asyncua handle it as before
        return None


def report_channel_faults(client: Client) -> None:
    """Make a ServiceFault answer to OpenSecureChannel a status error of the handshake.

    asyncua 2.1 decodes any answer to OpenSecureChannel as an OpenSecureChannelResponse.
    Servers it did not write (node-opcua, PLCs) refuse a channel, e.g. for an untrusted
    client certificate, with a ServiceFault (``BadSecurityChecksFailed``): asyncua then
    logs a traceback (NotEnoughData) and fails the handshake with a bare
    ``AssertionError``. Raised from the protocol's message hook instead, the status
    reaches asyncua's own error path (one log line, the pending request fails with it)
    and :func:`~.security.session_refusal` gives the hint about our certificate.
    """
    uaclient = client.uaclient
    make = uaclient._make_protocol

    def make_protocol() -> Any:
        protocol = make()
        process = protocol._process_received_message

        def checked(msg: Any) -> None:
            if isinstance(msg, ua.Message) and isinstance(
                msg.SecurityHeader(), ua.AsymmetricAlgorithmHeader
            ):
                code = service_fault_code(msg.body())
                if code is not None:
                    raise ua.UaStatusCodeError(code)
            process(msg)

        protocol._process_received_message = checked
        return protocol

    uaclient._make_protocol = make_protocol


def kill(client: Client) -> None:
    """Stop a client's background tasks and close its socket, without any request."""
    try:
        client.uaclient.request_disconnect()
        for attr in ("_supervisor_task", "_stale_watchdog_task", "_renew_channel_task"):
            task = getattr(client, attr, None)
            if isinstance(task, asyncio.Task) and not task.done():
                task.cancel()
        client.disconnect_socket()
    except Exception as exc:  # never let cleanup raise
        _log.debug("OPC UA: error while discarding a client: %r", exc)
