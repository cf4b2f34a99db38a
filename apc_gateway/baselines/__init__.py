"""Reference controllers the MIMO-APC is benchmarked against (speed and control quality).

The baselines need optional dependencies (``pip install 'apc-gateway[bench]'``); importing
this package never does, only constructing a controller.
"""

from .mpc import (
    CondensedMpc,
    MpcError,
    MpcInputError,
    MpcUnavailableError,
    arx_state,
    arx_to_state_space,
)

__all__ = [
    "CondensedMpc",
    "MpcError",
    "MpcInputError",
    "MpcUnavailableError",
    "arx_state",
    "arx_to_state_space",
]
