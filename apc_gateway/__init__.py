"""apc-gateway: a MIMO adaptive predictive controller (MIMO-APC) that runs beside a PLC.

The control mathematics lives in :mod:`apc_gateway.control` (numpy only, no I/O).
"""

__all__ = ["__version__"]

__version__ = "0.1.0"
