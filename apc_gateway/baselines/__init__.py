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
from .pid import AntiWindup, DecentralizedPid, PidGains
from .siso_apc import DecentralizedSisoApc, decentralized_siso_apc
from .tuning import (
    JOHANSSON_P_MINUS,
    StepScore,
    TuningResult,
    diagonal_lag,
    johansson_pi,
    score_step,
    tune_min_itae,
    tune_pd_min_itae,
)

__all__ = [
    "JOHANSSON_P_MINUS",
    "AntiWindup",
    "CondensedMpc",
    "DecentralizedPid",
    "DecentralizedSisoApc",
    "MpcError",
    "MpcInputError",
    "MpcUnavailableError",
    "PidGains",
    "StepScore",
    "TuningResult",
    "arx_state",
    "arx_to_state_space",
    "decentralized_siso_apc",
    "diagonal_lag",
    "johansson_pi",
    "score_step",
    "tune_min_itae",
    "tune_pd_min_itae",
]
