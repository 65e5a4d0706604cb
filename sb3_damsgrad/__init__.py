"""sb3-damsgrad: the d-AmsGrad optimizer (Kobayashi) for Stable-Baselines3 and the RL Zoo.

The names below are re-exported from :mod:`sb3_damsgrad.optim` and :mod:`sb3_damsgrad.sb3`, and
imported on first use: ``sb3-damsgrad --help`` and ``import sb3_damsgrad`` need no torch.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from sb3_damsgrad._version import __version__

if TYPE_CHECKING:
    from sb3_damsgrad.optim import (
        PRESETS,
        AmsGrad,
        DAmsGrad,
        PlainAdam,
        ReplacementCount,
        TAdam,
        TAmsGrad,
        TdAmsGrad,
        preset,
    )
    from sb3_damsgrad.sb3 import SwapOptimizerCallback, VmaxReplacementCallback, agent_optimizers, swap_optimizer

#: each public name and the subpackage that defines it
_EXPORTS = {
    **dict.fromkeys(
        ("PRESETS", "AmsGrad", "DAmsGrad", "PlainAdam", "ReplacementCount", "TAdam", "TAmsGrad", "TdAmsGrad", "preset"),
        "sb3_damsgrad.optim",
    ),
    **dict.fromkeys(
        ("SwapOptimizerCallback", "VmaxReplacementCallback", "agent_optimizers", "swap_optimizer"), "sb3_damsgrad.sb3"
    ),
}

__all__ = [
    "PRESETS",
    "AmsGrad",
    "DAmsGrad",
    "PlainAdam",
    "ReplacementCount",
    "SwapOptimizerCallback",
    "TAdam",
    "TAmsGrad",
    "TdAmsGrad",
    "VmaxReplacementCallback",
    "__version__",
    "agent_optimizers",
    "preset",
    "swap_optimizer",
]


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module 'sb3_damsgrad' has no attribute {name!r}")
    value = getattr(importlib.import_module(_EXPORTS[name]), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return __all__
