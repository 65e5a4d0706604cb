"""d-AmsGrad for JAX: optax transformations for SBX (``pip install "sb3-damsgrad[jax]"``).

``import optax`` inside this package imports the real optax: this subpackage is
``sb3_damsgrad.optax``, never a top-level ``optax``.
"""

from __future__ import annotations

import importlib
from typing import Any

try:
    import jax  # noqa: F401
    import optax  # noqa: F401
except ModuleNotFoundError as error:  # pragma: no cover - exercised where the extra is missing
    from sb3_damsgrad.extras import MissingExtraError

    raise MissingExtraError("jax", error.name or "jax", "sb3_damsgrad.optax") from error

from sb3_damsgrad.optax.alias import PRESETS, amsgrad, damsgrad, plain_adam, preset, t_adam, t_amsgrad, td_amsgrad
from sb3_damsgrad.optax.replacements import (
    ReplacementReading,
    damsgrad_states,
    replacement_counts,
    replacement_states,
    replacements_between,
)
from sb3_damsgrad.optax.transform import ScaleByDAmsGradState, scale_by_damsgrad

#: the SBX glue, imported on first use (it imports stable-baselines3, and with it torch)
_AGENTS = ("VmaxReplacementCallback", "agent_train_states", "swap_entropy_optimizer")

__all__ = [
    "PRESETS",
    "ReplacementReading",
    "ScaleByDAmsGradState",
    "VmaxReplacementCallback",
    "agent_train_states",
    "amsgrad",
    "damsgrad",
    "damsgrad_states",
    "plain_adam",
    "preset",
    "replacement_counts",
    "replacement_states",
    "replacements_between",
    "scale_by_damsgrad",
    "swap_entropy_optimizer",
    "t_adam",
    "t_amsgrad",
    "td_amsgrad",
]


def __getattr__(name: str) -> Any:
    if name not in _AGENTS:
        raise AttributeError(f"module 'sb3_damsgrad.optax' has no attribute {name!r}")
    value = getattr(importlib.import_module("sb3_damsgrad.optax.agents"), name)
    globals()[name] = value
    return value
