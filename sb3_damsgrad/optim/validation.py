"""The checks of DAmsGrad's arguments: each raises a ``ValueError`` naming the argument before anything changes."""

from __future__ import annotations

import math
import numbers
from typing import Any

import numpy as np
import torch
from torch import Tensor

from sb3_damsgrad.optim.t_momentum import accumulation_dtype

__all__ = [
    "ADAM_ONLY_KEYS",
    "GROUP_KEYS",
    "NONFINITE_POLICIES",
    "PATH_KEYS",
    "check_k_dof_fits",
    "is_number",
    "validate_flag",
    "validate_hyperparameters",
    "validate_learning",
    "validate_nonfinite",
    "validate_track_every",
]

#: the hyperparameters each param group carries, beside ``params``
GROUP_KEYS = ("lr", "betas", "beta3", "eps", "weight_decay", "k_dof")
#: the param-group keys that choose how a group steps, not what it computes: a loaded state keeps this optimizer's
PATH_KEYS = ("foreach", "fused", "compiled")
#: what a step does with a non-finite gradient element (see :class:`~sb3_damsgrad.DAmsGrad`)
NONFINITE_POLICIES = ("isolate", "skip", "raise")
#: the param-group keys of torch.optim.Adam that DAmsGrad has no use for (checked, then dropped, on load)
ADAM_ONLY_KEYS = ("amsgrad", "maximize", "capturable", "differentiable", "decoupled_weight_decay")


def is_number(value: Any) -> bool:
    """A real number (numpy's included), not a bool."""
    return isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_))


def validate_hyperparameters(group: dict[str, Any]) -> None:
    """Raise a ``ValueError`` naming the first invalid hyperparameter of a param group.

    :param group: a param group (or the optimizer's defaults)
    """
    lr = group["lr"]
    if isinstance(lr, Tensor):
        if lr.numel() != 1 or not lr.is_floating_point():
            raise ValueError(f"Invalid learning rate lr={lr!r}: as a Tensor it must be one floating point element")
        lr = float(lr)
    if not is_number(lr) or not 0.0 <= lr < math.inf:
        raise ValueError(f"Invalid learning rate lr={group['lr']!r}: it must be finite and >= 0")
    eps = group["eps"]
    if not is_number(eps) or not 0.0 <= eps < math.inf:
        raise ValueError(f"Invalid epsilon eps={eps!r}: it must be finite and >= 0")
    _validate_betas(group["betas"])
    beta3 = group["beta3"]
    if not is_number(beta3) or not 0.0 <= beta3 <= 1.0:
        raise ValueError(f"Invalid beta3={beta3!r}: it must lie in [0, 1]")
    k_dof = group["k_dof"]
    if not is_number(k_dof) or not k_dof > 0.0:
        raise ValueError(f"Invalid k_dof={k_dof!r}: it must be > 0 (math.inf for the usual momentum)")
    weight_decay = group["weight_decay"]
    if not is_number(weight_decay) or not 0.0 <= weight_decay < math.inf:
        raise ValueError(f"Invalid weight_decay={weight_decay!r}: it must be finite and >= 0")
    for flag in ("foreach", "fused"):
        if group.get(flag) not in (None, True, False):
            raise ValueError(f"Invalid {flag}={group[flag]!r}: it must be True, False or None")
    validate_flag("compiled", group.get("compiled", False))
    if group.get("foreach") and group.get("fused"):
        raise ValueError("foreach=True and fused=True cannot be set together")
    # (over the group's keys: dynamo, tracing a compiled step, fails on `key in group`)
    for key in [key for key in group if key in ADAM_ONLY_KEYS]:
        raise ValueError(
            f"Invalid param group key {key}={group[key]!r}: it is torch.optim.Adam's, which DAmsGrad does not "
            "take (beta3 sets the AMSGrad end; there is no maximize, capturable, differentiable or AdamW decay)"
        )


def check_k_dof_fits(k_dof: float, params: list[Tensor]) -> None:
    """Raise a ``ValueError`` if t-Adam's weight of a tensor cannot be computed in the dtype it is kept in.

    At the large end ``k_dof * numel`` overflows (the weight would be NaN; ``math.inf`` is the limit
    such a ``k_dof`` approaches). At the small end the weight of an all-zero gradient,
    ``(1 + k_dof) / k_dof``, overflows, or its running sum ``W`` does, up to ``1 / eps`` times it
    (``beta1`` closer to 1 than the dtype's ``eps`` is 1): below ``1 / (max * eps)`` the parameters would turn NaN.

    :param k_dof: t-Adam's degrees of freedom per element
    :param params: the parameters of the group
    """
    if math.isinf(k_dof):
        return
    for p in params:
        if not p.is_floating_point():
            continue
        dtype = accumulation_dtype(p.dtype)
        info = torch.finfo(dtype)
        if max(p.numel(), 1) * (k_dof + 1.0) > info.max:
            raise ValueError(
                f"Invalid k_dof={k_dof!r}: t-Adam's weight needs k_dof * numel, which for a parameter of "
                f"{p.numel()} elements exceeds {info.max:.3g}, the largest {dtype} number (math.inf gives the usual momentum)"
            )
        smallest = 1.0 / (info.max * info.eps)
        if k_dof < smallest:
            raise ValueError(
                f"Invalid k_dof={k_dof!r}: t-Adam's weight of a zero gradient is (1 + k_dof) / k_dof, whose running sum "
                f"overflows {dtype} for a k_dof below {smallest:.3g}"
            )


def _validate_betas(betas: Any) -> None:
    """Raise a ``ValueError`` unless ``betas`` is a pair of numbers in [0, 1)."""
    if not isinstance(betas, (tuple, list)) or len(betas) != 2:
        raise ValueError(f"Invalid betas={betas!r}: it must be a pair (beta1, beta2)")
    for index, beta in enumerate(betas):
        if isinstance(beta, Tensor):
            raise ValueError(f"Invalid beta parameter at index {index}: betas as Tensors are not supported, give numbers")
        if not is_number(beta) or not 0.0 <= beta < 1.0:
            raise ValueError(f"Invalid beta parameter at index {index}: betas={betas!r}, each must lie in [0, 1)")


def validate_learning(lr: float, betas: tuple[float, float]) -> None:
    """Raise a ``ValueError`` naming ``lr`` or ``betas`` if DAmsGrad would refuse them (an experiment's
    settings, checked before its first run).

    :param lr: learning rate
    :param betas: ``(beta1, beta2)``
    """
    validate_hyperparameters(dict(lr=lr, betas=betas, beta3=1.0, eps=0.0, weight_decay=0.0, k_dof=math.inf))


def validate_track_every(track_every: Any) -> int:
    """``track_every`` as an int, or a ``ValueError`` naming it unless it is an integer >= 1.

    :param track_every: count replacements on every this many steps
    """
    if not isinstance(track_every, (int, np.integer)) or isinstance(track_every, bool) or track_every < 1:
        raise ValueError(f"Invalid track_every={track_every!r}: it must be an integer >= 1")
    return int(track_every)


def validate_flag(name: str, value: Any) -> bool:
    """``value`` as a bool, or a ``ValueError`` naming ``name`` unless it is one (a string such as
    ``"no"`` would otherwise count as true).

    :param name: the argument's name, for the message
    :param value: the argument
    """
    if not isinstance(value, (bool, np.bool_)):
        raise ValueError(f"Invalid {name}={value!r}: it must be True or False")
    return bool(value)


def validate_nonfinite(value: Any) -> str:
    """``value``, or a ``ValueError`` naming ``nonfinite`` unless it is one of :data:`NONFINITE_POLICIES`.

    :param value: the policy for non-finite gradients
    """
    if not isinstance(value, str) or value not in NONFINITE_POLICIES:
        raise ValueError(f"Invalid nonfinite={value!r}: it must be one of {', '.join(map(repr, NONFINITE_POLICIES))}")
    return value
