"""sb3-damsgrad: the d-AmsGrad optimizer (Kobayashi) for Stable-Baselines3 and the RL Zoo."""

from sb3_damsgrad.optimizer import DAmsGrad, ReplacementCount
from sb3_damsgrad.presets import PRESETS, AmsGrad, PlainAdam, TAdam, TAmsGrad, TdAmsGrad, preset

__version__ = "0.1.0"

__all__ = [
    "PRESETS",
    "AmsGrad",
    "DAmsGrad",
    "PlainAdam",
    "ReplacementCount",
    "TAdam",
    "TAmsGrad",
    "TdAmsGrad",
    "__version__",
    "preset",
]
