"""Find the optimizers an SB3 / sb3-contrib agent owns, and put them on d-AmsGrad.

An agent names its optimizers in ``_get_torch_save_params()`` (``policy.optimizer`` for PPO, A2C,
DQN, TRPO...; ``actor.optimizer``, ``critic.optimizer`` and ``ent_coef_optimizer`` for SAC, TD3,
TQC, CrossQ), which is also how SB3 saves and loads their state.
"""

from __future__ import annotations

from typing import Any

import torch
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.save_util import recursive_getattr, recursive_setattr

from sb3_damsgrad.presets import preset

__all__ = ["ENTROPY_OPTIMIZER", "agent_optimizers", "optimizer_label", "swap_optimizer"]

#: the attribute of SAC, TQC and CrossQ that holds the hard-coded Adam of the entropy coefficient
ENTROPY_OPTIMIZER = "ent_coef_optimizer"


def agent_optimizers(model: BaseAlgorithm) -> dict[str, torch.optim.Optimizer]:
    """The optimizers of an agent by attribute path, e.g. ``{"actor.optimizer": ..., "critic.optimizer": ...}``.

    :param model: any SB3 or sb3-contrib algorithm
    """
    state_dicts, _ = model._get_torch_save_params()
    found: dict[str, torch.optim.Optimizer] = {}
    for name in state_dicts:
        value = recursive_getattr(model, name)
        if isinstance(value, torch.optim.Optimizer):
            found[name] = value
    return found


def optimizer_label(attribute: str) -> str:
    """A short logger label for an optimizer attribute: ``actor.optimizer`` -> ``actor``.

    :param attribute: attribute path as in :func:`agent_optimizers`
    """
    return attribute.removesuffix(".optimizer").removesuffix("_optimizer")


def _resolve(optimizer_class: type[torch.optim.Optimizer] | str) -> type[torch.optim.Optimizer]:
    return preset(optimizer_class) if isinstance(optimizer_class, str) else optimizer_class


def swap_optimizer(
    model: BaseAlgorithm,
    optimizer_class: type[torch.optim.Optimizer] | str = "td-amsgrad",
    *,
    include_entropy: bool = True,
    only: tuple[str, ...] | None = None,
    **optimizer_kwargs: Any,
) -> list[str]:
    """Continue an agent with another optimizer, keeping its moments, param groups and lr schedule.

    Each optimizer is rebuilt over the same parameters and loads the old one's state dict: from
    :class:`torch.optim.Adam` the moments carry over and ``max_exp_avg_sq`` starts from
    ``exp_avg_sq`` (see :meth:`DAmsGrad.load_state_dict`). The policy's ``optimizer_class`` and
    ``optimizer_kwargs`` are updated too, so ``model.save`` / ``Algo.load`` rebuild the new
    optimizer. SB3 keeps setting ``lr`` from ``model.lr_schedule`` at every update.

    The entropy-coefficient optimizer of SAC, TQC and CrossQ is hard-coded as torch Adam by SB3 and
    comes back as Adam (holding the saved state) after ``Algo.load``: swap it again after loading,
    or use :class:`~sb3_damsgrad.SwapOptimizerCallback`, which does so when training starts.

    :param model: any SB3 or sb3-contrib algorithm
    :param optimizer_class: an optimizer class or a preset name such as ``"td-amsgrad"``
    :param include_entropy: also swap ``ent_coef_optimizer`` where the agent has one
    :param only: swap only these attributes (e.g. ``("ent_coef_optimizer",)``); default all
    :param optimizer_kwargs: hyperparameters of the new optimizer (e.g. ``beta3``, ``k_dof``);
        they win over those in the old state dict
    :return: the attribute paths of the optimizers that were swapped
    """
    cls = _resolve(optimizer_class)
    optimizers = agent_optimizers(model)
    unknown = sorted(set(only or ()) - set(optimizers))
    if unknown:
        raise ValueError(f"only={unknown} names no optimizer of this {type(model).__name__}; it has {sorted(optimizers)}")
    swapped = []
    for name, old in optimizers.items():
        if only is not None and name not in only:
            continue
        if name == ENTROPY_OPTIMIZER and not include_entropy and only is None:
            continue
        groups = [{"params": group["params"], "lr": group["lr"]} for group in old.param_groups]
        new = cls(groups, **optimizer_kwargs)
        state = old.state_dict()
        new.load_state_dict(state)
        for group in new.param_groups:  # the caller's hyperparameters (validated by cls above) win over the loaded ones
            group.update({k: v for k, v in optimizer_kwargs.items() if k in group})
        recursive_setattr(model, name, new)
        swapped.append(name)
    if any(name != ENTROPY_OPTIMIZER for name in swapped):
        _remember_in_policy(model, cls, optimizer_kwargs)
    return swapped


def _remember_in_policy(model: BaseAlgorithm, cls: type[torch.optim.Optimizer], optimizer_kwargs: dict[str, Any]) -> None:
    """Make ``model.save`` record the new optimizer, so ``Algo.load`` rebuilds it (not Adam)."""
    kept = {k: v for k, v in model.policy.optimizer_kwargs.items() if k in ("eps", "weight_decay", "betas")}
    kwargs = {**kept, **optimizer_kwargs}
    model.policy.optimizer_class = cls
    model.policy.optimizer_kwargs = kwargs
    model.policy_kwargs = {**model.policy_kwargs, "optimizer_class": cls, "optimizer_kwargs": kwargs}
