"""Stable-Baselines3 glue: swap an agent's optimizers, and log the v_max replacement rate."""

from sb3_damsgrad.sb3.callbacks import SwapOptimizerCallback, VmaxReplacementCallback
from sb3_damsgrad.sb3.swap import agent_optimizers, swap_optimizer

__all__ = ["SwapOptimizerCallback", "VmaxReplacementCallback", "agent_optimizers", "swap_optimizer"]
