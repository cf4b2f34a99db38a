"""Telemetry sinks behind one interface (:mod:`apc_gateway.telemetry.base`)."""

from .base import NullSink, StateProvider, TelemetrySink

__all__ = ["NullSink", "StateProvider", "TelemetrySink"]

# The wire contract (no messaging library). The Zenoh sink and ``tail`` import zenoh: get
# them from :mod:`apc_gateway.telemetry.zenoh_sink` / :mod:`apc_gateway.telemetry.tail`.
from .records import (
    EVENT_JSON_SCHEMA,
    EVENT_SCHEMA,
    TELEMETRY_JSON_SCHEMA,
    TELEMETRY_SCHEMA,
    encode,
    event_record,
    telemetry_record,
)

__all__ += [
    "EVENT_JSON_SCHEMA",
    "EVENT_SCHEMA",
    "TELEMETRY_JSON_SCHEMA",
    "TELEMETRY_SCHEMA",
    "encode",
    "event_record",
    "telemetry_record",
]
