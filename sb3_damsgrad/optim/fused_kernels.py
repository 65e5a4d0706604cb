"""The fused path's calls of torch's fused Adam kernel, t-Adam's momentum included.

The kernel applies ``m <- b * m + (1 - b) * g`` with one ``b`` per call; t-Adam's ``beta_w`` is one per
tensor. :func:`t_kernels` gives each tensor its own ``1 - beta_w`` by moving ``m`` beforehand and
correcting the kernel's ``lr`` for its bias correction; :func:`masked_t_kernels` does the same with no
host sync, for steps that ``found_inf`` may skip.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from sb3_damsgrad.optim import t_momentum
from sb3_damsgrad.optim.t_momentum import HALF_DTYPES

__all__ = ["KERNEL_BETA1", "fused_adam", "masked_t_kernels", "t_kernels"]

#: the fused path's t-momentum runs torch's kernel with this beta1 (see t_kernels): the float32
#: number closest below 1, so the kernel's own (1 - beta1) * g is as small as a float32 kernel can take
KERNEL_BETA1 = 1.0 - 2.0**-24


def t_kernels(
    lists: tuple[list[Tensor], ...], decayed_grads: list[Tensor], one_minus_beta_w: Tensor, host_steps: list[float],
    *, lr: float, beta1: float, beta2: float, kernel: dict[str, Any],
) -> None:  # fmt: skip
    """The kernel calls of the t-momentum's step: each tensor's ``m`` moves by its own ``1 - beta_w``."""
    params, exp_avgs = lists[0], lists[2]
    numels = [p.numel() for p in params]
    everything = list(range(len(params)))
    eps, weight_decay = kernel["eps"], kernel["weight_decay"]
    alone: list[int] = []
    host_weights: list[float] | None = None
    if params[0].device.type == "cpu":
        # Reading beta_w costs no device sync on the CPU. In float64: the kernel takes 1 - beta1 from
        # it, and beta_w near 1 in float32 would round away the digits of 1 - beta_w that weigh an
        # outlier's gradient.
        host_weights = one_minus_beta_w.double().tolist()
        factors = [1.0 - weight for weight in host_weights]
        for i, n in enumerate(numels):
            if factors[i] == 1.0:
                # w = 0 (an infinite distance), or 1 - beta_w below float64's resolution: m stays, where the
                # kernel's correction would be 0 / 0 and the move of m below would cancel
                _step_keeping_m(*(tensors[i] for tensors in lists), lr=lr, beta1=beta1, beta2=beta2, eps=eps,
                                weight_decay=weight_decay)  # fmt: skip
                alone.append(i)
            elif n > t_momentum._CHUNK or factors[i] > KERNEL_BETA1:
                # A large CPU tensor steps on its own with beta_w as the kernel's beta1, which saves a pass
                # over m; so does one whose 1 - beta_w is below the kernel's 1 - b, whose move of m would cancel
                correction = _bias_correction_ratio(factors[i], beta1, host_steps[i])
                fused_adam(lists, [i], lr=lr * correction, beta1=factors[i], **kernel)
                alone.append(i)
    rest = [i for i in everything if i not in alone] if alone else everything
    if rest:
        # The kernel applies m <- b * m + (1 - b) * g with b = KERNEL_BETA1. Moving m beforehand
        # to m' = m + c * (g - m), c = ((1 - beta_w) - (1 - b)) / b, makes that
        # beta_w * m + (1 - beta_w) * g. With b close to 1, c lies in (-2^-24, 1]: m' barely
        # extrapolates, so an outlier's g costs m only about 2^-48 |g| to cancellation (with
        # b = beta1 = 0.9 its c would be near 1 - 1 / 0.9, and m' as large as 0.1 |g|). c is taken
        # from 1 - beta_w, not as 1 - beta_w / b, which cancels for beta_w near 1.
        pre_weights: list[float] | tuple[Tensor, ...]
        if host_weights is not None and params[0].dtype not in HALF_DTYPES:
            # on the host, in float64 (a list of numbers: four tensor ops fewer, each a few µs on SB3's sizes)
            pre_weights = [(host_weights[i] - (1.0 - KERNEL_BETA1)) / KERNEL_BETA1 for i in rest]
        else:
            rest_weights = one_minus_beta_w[rest] if alone else one_minus_beta_w
            pre_weights = ((rest_weights - (1.0 - KERNEL_BETA1)) / KERNEL_BETA1).to(params[0].dtype).unbind()
        torch._foreach_lerp_([exp_avgs[i] for i in rest], [decayed_grads[i] for i in rest], pre_weights)
        # the lr's correction depends on the step count
        by_step: dict[float, list[int]] = {}
        for i in rest:
            by_step.setdefault(host_steps[i], []).append(i)
        for step, indices in by_step.items():
            correction = _bias_correction_ratio(KERNEL_BETA1, beta1, step)
            fused_adam(lists, indices, lr=lr * correction, beta1=KERNEL_BETA1, **kernel)


def masked_t_kernels(
    lists: tuple[list[Tensor], ...], decayed_grads: list[Tensor], one_minus_beta_w: Tensor, skip: Tensor,
    host_steps: list[float], *, lr: float, beta1: float, kernel: dict[str, Any],
) -> None:  # fmt: skip
    """The t-momentum's kernel calls of a step that ``found_inf`` may skip, with no host sync: the move
    of ``m`` is masked, and the lr's correction is computed on the device from the step counts (which
    a skipped step leaves as they were). The host's counts of the workspace group the tensors: those
    of one workspace step together, so a skip shifts them all alike."""
    params, exp_avgs, state_steps = lists[0], lists[2], lists[5]
    pre_weights = (one_minus_beta_w - (1.0 - KERNEL_BETA1)) / KERNEL_BETA1
    torch._foreach_lerp_(exp_avgs, decayed_grads, torch.where(skip, 0.0, pre_weights).to(params[0].dtype).unbind())
    by_step: dict[float, list[int]] = {}
    for i, step in enumerate(host_steps):
        by_step.setdefault(step, []).append(i)
    for indices in by_step.values():
        count = state_steps[indices[0]].double()
        correction = (1.0 - count.new_tensor(KERNEL_BETA1).pow(count)) / (1.0 - count.new_tensor(beta1).pow(count))
        fused_adam(lists, indices, lr=lr * correction, beta1=KERNEL_BETA1, **kernel)


def _step_keeping_m(
    param: Tensor, grad: Tensor, exp_avg: Tensor, exp_avg_sq: Tensor, max_exp_avg_sq: Tensor, step_t: Tensor,
    *, lr: float, beta1: float, beta2: float, eps: float, weight_decay: float,
) -> None:  # fmt: skip
    """The kernel's step of one CPU tensor with ``m`` as it is (``beta_w = 1``): ``v``, ``v_max``
    (decayed by ``beta3`` and its step counted already) and the parameter."""
    if weight_decay != 0:
        grad = grad.add(param, alpha=weight_decay)
    exp_avg_sq.mul_(beta2).addcmul_(grad, grad, value=1 - beta2)
    torch.maximum(max_exp_avg_sq, exp_avg_sq, out=max_exp_avg_sq)
    step = step_t.item()
    denom = (max_exp_avg_sq.sqrt() / (1 - beta2**step) ** 0.5).add_(eps)
    param.addcdiv_(exp_avg, denom, value=-lr / (1 - beta1**step))


def _bias_correction_ratio(kernel_beta1: float, beta1: float, step: float) -> float:
    """``(1 - kernel_beta1**t) / (1 - beta1**t)``: torch's kernel divides ``lr`` by the first, so ``lr``
    times this ratio divides the step by the second, the bias correction of the paper's ``beta1``."""
    return (1.0 - kernel_beta1**step) / (1.0 - beta1**step)


def fused_adam(lists: tuple[list[Tensor], ...], indices: list[int], **hyperparameters: Any) -> None:
    """torch's fused Adam kernel on the tensors at ``indices`` of each list (params, grads, m, v, v_max, steps)."""
    if len(indices) != len(lists[0]):
        lists = tuple([tensors[i] for i in indices] for tensors in lists)
    torch._fused_adam_(*lists, **hyperparameters)
