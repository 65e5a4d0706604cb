"""d-AmsGrad for JAX: optax transformations for SBX (``pip install "sb3-damsgrad[jax]"``).

``import optax`` inside this package imports the real optax: this subpackage is
``sb3_damsgrad.optax``, never a top-level ``optax``.
"""

from __future__ import annotations

try:
    import jax  # noqa: F401
    import optax  # noqa: F401
except ModuleNotFoundError as error:  # pragma: no cover - exercised where the extra is missing
    from sb3_damsgrad.extras import MissingExtraError

    raise MissingExtraError("jax", error.name or "jax", "sb3_damsgrad.optax") from error

from sb3_damsgrad.optax.alias import PRESETS, amsgrad, damsgrad, plain_adam, preset, t_adam, t_amsgrad, td_amsgrad
from sb3_damsgrad.optax.replacements import ReplacementReading, replacement_counts, replacement_states, replacements_between
from sb3_damsgrad.optax.transform import ScaleByDAmsGradState, scale_by_damsgrad

__all__ = [
    "PRESETS",
    "ReplacementReading",
    "ScaleByDAmsGradState",
    "amsgrad",
    "damsgrad",
    "plain_adam",
    "preset",
    "replacement_counts",
    "replacement_states",
    "replacements_between",
    "scale_by_damsgrad",
    "t_adam",
    "t_amsgrad",
    "td_amsgrad",
]
