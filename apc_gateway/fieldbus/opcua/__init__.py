"""OPC UA client adapter on asyncua 2.1 (:class:`OpcUaAdapter`, :class:`OpcUaPoint`).

The adapter implements :class:`~apc_gateway.fieldbus.base.FieldbusAdapter` for one server
(PLC): one Read and one Write service call per cycle, typed values with their status,
exponential backoff with background connection attempts, security without any fallback,
and nothing but the :class:`~apc_gateway.fieldbus.base.FieldbusError` tree leaving it.
The rooms, one concept each (docs/opcua.md has the why and every message):

==============  ===========================================================================
``adapter``     :class:`OpcUaAdapter`: the interface, the requests, quality logging
``session``     one connection attempt, disposal, :class:`Connection` (the live session,
                background attempts, backoff), :class:`OpcUaStats`
``security``    local security material, endpoint choice, server certificate checks,
                the refusals with their hints
``nodes``       node ids, the per-session node table, value codecs (typed I/O)
``errors``      the error classes and how status codes sort into them
``lib``         the one module importing asyncua (and the places that reach inside it)
==============  ===========================================================================
"""

from .adapter import OpcUaAdapter
from .errors import OpcUaCommandError, OpcUaNodeError, OpcUaSecurityError, OpcUaWriteRefusedError
from .lib import status_name
from .nodes import OpcUaPoint
from .session import OpcUaStats

__all__ = [
    "OpcUaAdapter",
    "OpcUaCommandError",
    "OpcUaNodeError",
    "OpcUaPoint",
    "OpcUaSecurityError",
    "OpcUaStats",
    "OpcUaWriteRefusedError",
    "status_name",
]
