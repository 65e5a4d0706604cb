"""The d-AmsGrad optimizer family: :class:`DAmsGrad`, its functional form and the paper's presets."""

from sb3_damsgrad.optim.damsgrad import DAmsGrad, ReplacementCount
from sb3_damsgrad.optim.presets import PRESETS, AmsGrad, PlainAdam, TAdam, TAmsGrad, TdAmsGrad, preset

__all__ = ["PRESETS", "AmsGrad", "DAmsGrad", "PlainAdam", "ReplacementCount", "TAdam", "TAmsGrad", "TdAmsGrad", "preset"]
