"""The operator console: commands, state and events of the loops on a Zenoh fabric.

:class:`~apc_gateway.console.client.Console` is the Python API (``apc-gateway cmd``,
``status``, ``events`` and the web HMI use it); :mod:`apc_gateway.console.fabric` is the
only client-side module that imports zenoh. Importing this package does not import zenoh.
"""

__all__: list[str] = []
