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

from sb3_damsgrad.optim.damsgrad import DAmsGrad, validate_flag
from sb3_damsgrad.optim.presets import optimizer_defaults, preset

__all__ = [
    "ENTROPY_OPTIMIZER",
    "agent_optimizers",
    "check_swap_kwargs",
    "optimizer_label",
    "resolve_optimizer",
    "swap_optimizer",
]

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


def resolve_optimizer(optimizer_class: type[DAmsGrad] | str) -> type[DAmsGrad]:
    """A DAmsGrad class, given as itself or as a preset name such as ``"td-amsgrad"``.

    Only DAmsGrad classes: they take the Adam moments a swap carries over and drop Adam's own
    hyperparameters, where another class (SGD, RMSprop, even torch Adam) would take a state it
    cannot step with, or keep ``beta3`` / ``k_dof`` unused. The preset ``"adam"`` (``beta3 = beta2``)
    steps as torch's Adam does.

    :param optimizer_class: a :class:`DAmsGrad` subclass or a preset name
    """
    if isinstance(optimizer_class, str):
        return preset(optimizer_class)
    if not (isinstance(optimizer_class, type) and issubclass(optimizer_class, DAmsGrad)):
        raise ValueError(
            f"optimizer_class={getattr(optimizer_class, '__name__', optimizer_class)!r} is neither a DAmsGrad class nor "
            "a preset name: an agent's optimizers swap to DAmsGrad variants only (for torch's Adam, the preset 'adam')"
        )
    return optimizer_class


def swap_optimizer(
    model: BaseAlgorithm,
    optimizer_class: type[DAmsGrad] | str = "td-amsgrad",
    *,
    include_entropy: bool = True,
    only: str | tuple[str, ...] | None = None,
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

    :param model: any SB3 or sb3-contrib algorithm whose optimizers are torch Adam or DAmsGrad (A2C's
        default RMSprop, whose state has no Adam moments, is refused)
    :param optimizer_class: a :class:`DAmsGrad` class or a preset name such as ``"td-amsgrad"``
    :param include_entropy: also swap ``ent_coef_optimizer`` where the agent has one
    :param only: swap only these attributes (e.g. ``("ent_coef_optimizer",)``, or one as a string); default all
    :param optimizer_kwargs: hyperparameters of the new optimizer (e.g. ``beta3``, ``k_dof``);
        they win over those in the old state dict
    :return: the attribute paths of the optimizers that were swapped
    """
    check_swap_kwargs(optimizer_kwargs)
    include_entropy = validate_flag("include_entropy", include_entropy)
    if isinstance(only, str):
        only = (only,)
    cls = resolve_optimizer(optimizer_class)
    optimizers = agent_optimizers(model)
    unknown = sorted(set(only or ()) - set(optimizers))
    if unknown:
        raise ValueError(f"only={unknown} names no optimizer of this {type(model).__name__}; it has {sorted(optimizers)}")
    todo = [
        name for name in optimizers if (name in only if only is not None else include_entropy or name != ENTROPY_OPTIMIZER)
    ]
    policy_wide = [name for name in optimizers if name != ENTROPY_OPTIMIZER]
    kept = [name for name in policy_wide if name not in todo]
    if kept and len(kept) < len(policy_wide):
        # SB3 keeps one optimizer_class per policy and rebuilds all of these from it on load
        raise ValueError(
            f"only={list(only or ())} swaps some of {policy_wide} but not {kept}: Algo.load would rebuild "
            f"them all as one class; swap them all, or only {ENTROPY_OPTIMIZER!r}"
        )
    for name in todo:
        if not isinstance(optimizers[name], (torch.optim.Adam, DAmsGrad)):
            # checked for all before any is swapped
            raise ValueError(
                f"{name} is a {type(optimizers[name]).__name__}, whose state has no Adam moments to carry over: "
                "only torch.optim.Adam and DAmsGrad optimizers can be swapped"
            )
    for name in todo:
        old = optimizers[name]
        groups = [{"params": group["params"], "lr": group["lr"]} for group in old.param_groups]
        new = cls(groups, **optimizer_kwargs)
        new.load_state_dict(old.state_dict())
        for group in new.param_groups:
            group.update(_own_hyperparameters(cls, group, optimizer_kwargs, keep_loaded=type(old) is cls))
        recursive_setattr(model, name, new)
    swapped_policy = [name for name in todo if name != ENTROPY_OPTIMIZER]
    if swapped_policy:
        # the live optimizers kept what they loaded (keep_loaded) where their class is unchanged: so do the policy's kwargs
        same_class = model.policy.optimizer_class is cls and all(type(optimizers[name]) is cls for name in swapped_policy)
        _remember_in_policy(model, cls, optimizer_kwargs, same_class)
    return todo


def check_swap_kwargs(optimizer_kwargs: dict[str, Any]) -> None:
    """Refuse what an agent's optimizer may not be given: SB3 passes ``lr`` itself, from the agent's
    ``learning_rate`` schedule, at every update and when ``Algo.load`` rebuilds the optimizer (where a
    second ``lr`` in ``optimizer_kwargs`` fails), and ``params`` are the agent's.

    :param optimizer_kwargs: hyperparameters meant for the new optimizer
    """
    for key in ("lr", "params"):
        if key in optimizer_kwargs:
            raise ValueError(
                f"{key}={optimizer_kwargs[key]!r} cannot be given to an agent's optimizer: SB3 sets lr from the "
                "agent's learning_rate at every update, and the params are the agent's (set learning_rate instead)"
            )


def _own_hyperparameters(
    cls: type[torch.optim.Optimizer], group: dict[str, Any], optimizer_kwargs: dict[str, Any], keep_loaded: bool
) -> dict[str, Any]:
    """What a param group loaded from the old optimizer must take from the new one.

    The caller's hyperparameters (validated by ``cls`` already) always win. Loading another class's
    state keeps its ``beta3`` and ``k_dof`` (a saved DAmsGrad's win over the constructor's, which is
    right for resuming), so a swap to another class puts back the ones that class stands for, with
    ``beta3`` of the Adam presets following the loaded ``beta2``.
    """
    own = {key: value for key, value in optimizer_kwargs.items() if key in group}
    if keep_loaded or not issubclass(cls, DAmsGrad):
        return own
    defaults = optimizer_defaults(cls, **{"betas": group["betas"], **optimizer_kwargs})
    return {"beta3": defaults["beta3"], "k_dof": defaults["k_dof"], **own}


def _remember_in_policy(
    model: BaseAlgorithm, cls: type[torch.optim.Optimizer], optimizer_kwargs: dict[str, Any], same_class: bool
) -> None:
    """Make ``model.save`` record the new optimizer, so ``Algo.load`` rebuilds it (not Adam).

    :param model: the agent whose policy optimizers were swapped
    :param cls: the new optimizer class
    :param optimizer_kwargs: the hyperparameters the swap was given
    :param same_class: the policy's optimizers had ``cls`` already and kept their loaded hyperparameters:
        the policy's kwargs keep theirs too (its ``beta3``, ``k_dof``, ...), under ``optimizer_kwargs``;
        otherwise only Adam's ``eps``, ``weight_decay`` and ``betas`` carry over to the new class
    """
    old = model.policy.optimizer_kwargs
    kept = dict(old) if same_class else {k: v for k, v in old.items() if k in ("eps", "weight_decay", "betas")}
    kwargs = {**kept, **optimizer_kwargs}
    model.policy.optimizer_class = cls
    model.policy.optimizer_kwargs = kwargs
    model.policy_kwargs = {**model.policy_kwargs, "optimizer_class": cls, "optimizer_kwargs": kwargs}
