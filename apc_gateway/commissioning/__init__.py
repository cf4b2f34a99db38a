"""Commissioning a loop: step test, recording, identification (``docs/commissioning.md``).

Uses :mod:`apc_gateway.control` (the fit) and the runtime's loop and adapters (the step
test runs in the live :class:`~apc_gateway.runtime.ControlLoop`, in TEST mode); writes loop
files only through :mod:`apc_gateway.commissioning.loopfile` (one TOML writer).
"""

__all__: list[str] = []
