"""Non-finite gradients: the checks behind ``DAmsGrad(nonfinite="skip")`` and ``nonfinite="raise"``."""

from __future__ import annotations

import math
from typing import Any

import torch
from torch import Tensor

__all__ = ["nonfinite_flags", "raise_on_nonfinite"]


def raise_on_nonfinite(index: int, group: dict[str, Any]) -> None:
    """A ``RuntimeError`` naming the first parameter of the group whose gradient is not finite (one sync per parameter).

    :param index: the group's index
    :param group: the param group
    """
    names = group.get("param_names")
    for i, p in enumerate(group["params"]):
        if p.grad is not None and not bool(torch.isfinite(p.grad).all()):
            name = f"{names[i]!r} (parameter {i} of param group {index})" if names else f"parameter {i} of param group {index}"
            raise RuntimeError(f"non-finite gradient (NaN or inf) for {name}, with nonfinite='raise': nothing was stepped")


def nonfinite_flags(grads: list[Tensor]) -> dict[torch.device, Tensor]:
    """Per device of the gradients, a float32 0-dim tensor on it that is 1 where any gradient (on any
    device) is not finite, else 0: the ``found_inf`` of :func:`~sb3_damsgrad.optim.functional.damsgrad`.
    Nothing is read back to the host.

    :param grads: every gradient of the step
    """
    by_device: dict[torch.device, list[Tensor]] = {}
    for g in grads:
        by_device.setdefault(g.device, []).append(g)
    # an inf or NaN element makes its tensor's largest magnitude inf or NaN
    flags = {
        device: torch.stack(torch._foreach_norm(tensors, math.inf)).isfinite().all().logical_not().float()
        for device, tensors in by_device.items()
    }
    if len(flags) == 1:
        return flags
    return {device: torch.stack([flag.to(device, non_blocking=True) for flag in flags.values()]).amax() for device in flags}
