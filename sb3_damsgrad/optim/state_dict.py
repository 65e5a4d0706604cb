"""Loading a DAmsGrad or torch Adam state dict: the checks made before anything is loaded, and the
completion of a loaded state into DAmsGrad's (``v_max``, ``t_weight``, ``beta3``, ``k_dof``)."""

from __future__ import annotations

import math
import numbers
from typing import Any

import numpy as np
import torch
from torch import Tensor
from torch.optim.optimizer import _get_scalar_dtype

from sb3_damsgrad.optim.t_momentum import accumulation_dtype, initial_t_weight
from sb3_damsgrad.optim.validation import (
    ADAM_ONLY_KEYS,
    GROUP_KEYS,
    PATH_KEYS,
    is_number,
    validate_hyperparameters,
    validate_nonfinite,
)

__all__ = ["check_loadable", "complete_loaded", "loaded_count", "loaded_nonfinite", "loaded_steps_taken"]


def loaded_count(value: Any) -> float | None:
    """A saved ``step`` or ``t_weight`` as a number, or ``None`` unless it is one finite number >= 0
    (a tensor of one element, or a Python number, as a torch Adam state dict may hold a step)."""
    if isinstance(value, Tensor):
        if value.numel() != 1 or value.is_complex() or value.dtype == torch.bool:
            return None
        value = value.item()
    return float(value) if is_number(value) and 0.0 <= value < math.inf else None


def check_loadable(
    index: int, saved: dict[str, Any], kept: dict[str, Any], states: dict[Any, Any], params: list[Tensor]
) -> None:
    """Raise before anything is loaded if a saved param group or its state cannot resume here.

    :param index: the group's index
    :param saved: the saved param group
    :param kept: what the loading optimizer keeps of its own group (``beta3``, ``k_dof``, the path keys)
    :param states: the saved state, by parameter key
    :param params: the loading optimizer's parameters of the group
    """
    missing = [key for key in GROUP_KEYS if key not in saved and key not in kept]
    if missing:
        raise ValueError(f"state_dict param group {index} lacks {missing}: it is not from DAmsGrad or torch.optim.Adam")
    # NAdam's and RAdam's groups have Adam's hyperparameters, but neither beta3 (DAmsGrad) nor amsgrad (Adam, AdamW)
    if "beta3" not in saved and "amsgrad" not in saved:
        raise ValueError(
            f"state_dict param group {index} has neither beta3 nor amsgrad: it is not from DAmsGrad or "
            "torch.optim.Adam (NAdam's or RAdam's moments do not step as Adam's)"
        )
    if saved.get("maximize"):
        raise ValueError(f"state_dict param group {index} has maximize=True: DAmsGrad only minimizes")
    if saved.get("decoupled_weight_decay") and saved["weight_decay"] != 0:
        raise ValueError(
            f"state_dict param group {index} has decoupled_weight_decay=True (AdamW): DAmsGrad's "
            "weight_decay is Adam's L2 penalty, so resuming would change the training"
        )
    validate_hyperparameters({**kept, **{key: saved[key] for key in GROUP_KEYS if key in saved}})
    for key, param in zip(saved["params"], params):
        state = states.get(key)
        if state is None or (isinstance(state, dict) and not state):
            continue
        _check_loadable_state(state, param, f"for parameter {key} of param group {index}")


def _check_loadable_state(state: Any, param: Tensor, where: str) -> None:
    """Raise unless ``state`` is one parameter's Adam or DAmsGrad state, of its shape."""
    if not isinstance(state, dict):
        raise RuntimeError(f"state_dict's state {where} is a {type(state).__name__}, not a dict")
    lacking = {"exp_avg", "exp_avg_sq", "step"} - state.keys()
    if lacking:
        raise RuntimeError(f"state_dict lacks {sorted(lacking)} {where}")
    for name in ("exp_avg", "exp_avg_sq", "max_exp_avg_sq"):
        moment = state.get(name, param)
        if not isinstance(moment, Tensor):
            raise RuntimeError(f"state_dict's {name} {where} is a {type(moment).__name__}, not a tensor")
        if moment.shape != param.shape:
            raise RuntimeError(
                f"state_dict's {name} {where} has shape {tuple(moment.shape)}, the parameter "
                f"{tuple(param.shape)}: it is another model's state"
            )
    # DAmsGrad saves t_weight as a tensor; a torch Adam state dict may hold step as a number
    for name, kinds in (("step", (Tensor, numbers.Real)), ("t_weight", Tensor)):
        if name in state and (not isinstance(state[name], kinds) or loaded_count(state[name]) is None):
            raise RuntimeError(f"state_dict's {name} {where} is {state[name]!r}: it must be one finite number >= 0")


def loaded_steps_taken(state_dict: dict[str, Any]) -> int:
    """The saved count of steps taken; from a state dict without one (torch Adam's), the largest ``step``.

    :param state_dict: the state dict being loaded
    """
    if "steps_taken" not in state_dict:
        steps = [loaded_count(state.get("step")) for state in state_dict["state"].values() if isinstance(state, dict)]
        return int(max((step for step in steps if step is not None), default=0))
    steps_taken = state_dict["steps_taken"]
    if not isinstance(steps_taken, (int, np.integer)) or isinstance(steps_taken, bool) or steps_taken < 0:
        raise RuntimeError(f"state_dict's steps_taken={steps_taken!r} must be an integer >= 0")
    return int(steps_taken)


def loaded_nonfinite(state_dict: dict[str, Any], own: str) -> tuple[str, int]:
    """The saved ``nonfinite`` policy and its count of skipped steps; from a state dict without them
    (torch Adam's), the loading optimizer's policy and 0.

    :param state_dict: the state dict being loaded
    :param own: the loading optimizer's policy
    """
    try:
        nonfinite = validate_nonfinite(state_dict.get("nonfinite", own))
    except ValueError as error:
        raise RuntimeError(f"state_dict's {error}") from None
    skipped = state_dict.get("skipped_steps", 0)
    if not isinstance(skipped, (int, np.integer)) or isinstance(skipped, bool) or skipped < 0:
        raise RuntimeError(f"state_dict's skipped_steps={skipped!r} must be an integer >= 0")
    return nonfinite, int(skipped)


def complete_loaded(
    state: dict[Tensor, dict[str, Any]],
    param_groups: list[dict[str, Any]],
    saved_groups: list[dict[str, Any]],
    own: list[dict[str, Any]],
    saved_t_weights: dict[Any, Tensor],
) -> None:
    """Make a loaded state DAmsGrad's: this optimizer's ``beta3`` / ``k_dof`` where the saved groups
    have none and its own path always, no Adam-only keys, ``v_max`` and ``t_weight`` for every state.

    :param state: the optimizer's state, as torch loaded it
    :param param_groups: the optimizer's param groups, as torch loaded them
    :param saved_groups: the saved param groups
    :param own: per group, what the optimizer keeps of its own (``beta3``, ``k_dof``, the path keys)
    :param saved_t_weights: the saved ``t_weight`` tensors by parameter key, before torch cast them
    """
    for group, saved, kept in zip(param_groups, saved_groups, own):
        for key, value in kept.items():
            if key not in saved or key in PATH_KEYS:
                group[key] = value
        for adam_only in ADAM_ONLY_KEYS:
            group.pop(adam_only, None)
        beta1 = group["betas"][0]
        for key, p in zip(saved["params"], group["params"]):
            p_state = state.get(p)
            if not p_state:
                continue
            if not isinstance(p_state["step"], Tensor):
                p_state["step"] = torch.tensor(float(p_state["step"]), dtype=_get_scalar_dtype())
            elif p_state["step"].dim():  # one element (checked), as torch's Adam takes it: the paths step 0-dim counts
                p_state["step"] = p_state["step"].reshape(())
            if "max_exp_avg_sq" not in p_state:
                p_state["max_exp_avg_sq"] = p_state["exp_avg_sq"].clone(memory_format=torch.preserve_format)
            if key in saved_t_weights:
                # torch's loading cast it to the parameter's dtype, which rounds a float32 weight
                p_state["t_weight"] = saved_t_weights[key].to(p.device, accumulation_dtype(p.dtype), copy=True).reshape(())
            elif "t_weight" not in p_state:
                p_state["t_weight"] = initial_t_weight(p, beta1)
