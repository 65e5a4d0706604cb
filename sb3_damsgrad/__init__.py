"""sb3-damsgrad: the d-AmsGrad optimizer (Kobayashi) for Stable-Baselines3 and the RL Zoo."""

from sb3_damsgrad.agents import agent_optimizers, swap_optimizer
from sb3_damsgrad.callbacks import SwapOptimizerCallback, VmaxReplacementCallback
from sb3_damsgrad.optimizer import DAmsGrad, ReplacementCount
from sb3_damsgrad.presets import PRESETS, AmsGrad, PlainAdam, TAdam, TAmsGrad, TdAmsGrad, preset

__version__ = "0.1.0"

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
