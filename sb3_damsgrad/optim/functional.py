"""d-AmsGrad over lists of tensors, as ``torch.optim.adam.adam``: :func:`damsgrad` picks one of three paths.

- ``_single_tensor_damsgrad``: one tensor at a time (any tensor, any device);
- ``_multi_tensor_damsgrad``: ``torch._foreach_*`` ops over all tensors of one device and dtype;
- ``_fused_damsgrad``: torch's fused Adam kernel (CPU and CUDA), the fastest where it serves.

Each is stateless: it reads and updates the tensors it is given. What the foreach and fused paths
can reuse between steps over the same tensors (the t-momentum's index tensors and scratch buffers,
the fused path's step counts on the host) is an optional :class:`Workspace` built by
:func:`damsgrad_workspace`; :class:`~sb3_damsgrad.DAmsGrad` keeps one per device and dtype.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor
from torch.optim.optimizer import _default_to_fused_or_foreach, _get_fused_kernels_supported_devices, _get_value

from sb3_damsgrad.optim import t_momentum
from sb3_damsgrad.optim.fused_kernels import fused_adam, masked_t_kernels, t_kernels
from sb3_damsgrad.optim.generated import generated_step, takes_generated
from sb3_damsgrad.optim.t_momentum import HALF_DTYPES, accumulation_dtype, distance_cache
from sb3_damsgrad.optim.workspace import Workspace, cpu_scalar, damsgrad_workspace, increment_steps, t_weights_of

__all__ = ["IMPLEMENTATIONS", "Workspace", "check_fused", "damsgrad", "damsgrad_workspace", "select_path"]

#: the devices whose fused Adam kernel computes its bias corrections in float64, as the fused
#: t-momentum needs (MPS's takes beta1 as a float32), and the devices the default picks fused on
_T_FUSED_DEVICES = ("cpu", "cuda")


def is_dense(tensor: Tensor) -> bool:
    """Whether the tensor's elements fill its memory without gaps or overlaps, in any order of dimensions."""
    expected = 1
    for stride, size in sorted((st, n) for st, n in zip(tensor.stride(), tensor.shape) if n != 1):
        if size == 0:
            return True
        if stride != expected:
            return False
        expected *= size
    return True


def select_path(params: list[Tensor], *, foreach: bool | None, fused: bool | None) -> str:
    """The path for these parameters: forced by ``fused`` / ``foreach``, or the fastest one that
    serves them (fused, then foreach, then the per-tensor loop).

    :return: a key of :data:`IMPLEMENTATIONS`
    """
    if fused:
        return "fused"
    if foreach is not None:
        return "foreach" if foreach else "single_tensor"
    use_fused, use_foreach = _default_to_fused_or_foreach(params, differentiable=False, use_fused=fused is None)
    # elsewhere (MPS, XPU) torch's kernel is not what this project has tested, nor one torch defaults to
    if use_fused and all(is_dense(p) and p.device.type in _T_FUSED_DEVICES for p in params):
        return "fused"
    native = all(type(p) in (Tensor, torch.nn.Parameter) for p in params)
    return "foreach" if use_foreach or native else "single_tensor"


def check_fused(p: Tensor, k_dof: float) -> None:
    """Raise a ``RuntimeError`` unless the fused path can step ``p``."""
    devices = _get_fused_kernels_supported_devices()
    if p.device.type not in devices or not torch.is_floating_point(p) or p.is_complex():
        raise RuntimeError(
            f"fused=True needs real floating point parameters on one of {devices}; got {p.dtype} on {p.device.type}"
        )
    if not math.isinf(k_dof) and p.device.type not in _T_FUSED_DEVICES:
        raise RuntimeError(
            f"fused=True with a finite k_dof needs parameters on one of {_T_FUSED_DEVICES}, not {p.device.type}: "
            "the t-momentum runs torch's kernel with beta1 = 1 - 2^-24, whose bias correction needs the float64 "
            "arithmetic of those devices' kernels (use foreach=True)"
        )
    if not is_dense(p):
        raise RuntimeError(
            f"fused=True needs parameters without gaps in memory; got shape {tuple(p.shape)} with strides "
            f"{p.stride()} (use foreach=True, or a contiguous copy of the parameter)"
        )


def _scalar(value: float, like: Tensor) -> float | Tensor:
    """A scalar operand for ``torch._foreach_*`` ops over tensors like ``like``.

    On the CPU, a 0-dim tensor of the tensors' own dtype: there a foreach op takes about a third of
    the time it takes with a Python number or a float64 tensor over a float32 list (SB3's 13 small
    tensors), with the same result. Half-precision tensors take a float64 tensor: their op rounds a
    Python number to their own dtype first, a float64 tensor scalar it does not.
    """
    if like.device.type != "cpu":
        return value
    return cpu_scalar(value, torch.float64 if like.dtype in HALF_DTYPES else like.dtype)


def _like(param: Tensor, tensor: Tensor) -> Tensor:
    """``tensor``, or a copy of it laid out in memory as ``param`` is (strides included)."""
    return tensor if tensor.stride() == param.stride() else torch.empty_like(param).copy_(tensor)


def _count_replacements(
    counters: list[Tensor], exp_avg_sqs: list[Tensor], max_exp_avg_sqs: list[Tensor], found_inf: Tensor | None = None
) -> None:
    """Add, per tensor, the number of elements whose ``v_max`` was replaced by ``v`` (none where ``found_inf`` is 1).

    After ``v_max <- max(beta3 * v_max, v)`` an element was replaced exactly where ``v_max == v``.
    The counters are int64 tensors on the parameters' device: nothing syncs until they are read.
    """
    keep = None if found_inf is None else found_inf.eq(0).long()
    for counter, v, v_max in zip(counters, exp_avg_sqs, max_exp_avg_sqs):
        count = torch.count_nonzero(torch.eq(v_max, v))
        counter.add_(count if keep is None else count * keep)


def _t_momentum(
    grads: list[Tensor], exp_avgs: list[Tensor], exp_avg_sqs: list[Tensor], t_weights: list[Tensor], workspace: Workspace,
    *, beta1: float, eps: float, k_dof: float, compiled: bool, found_inf: Tensor | None = None,
) -> Tensor:  # fmt: skip
    """:func:`~sb3_damsgrad.optim.t_momentum.t_momentum_weights` over the workspace's cache and stack."""
    if workspace.distances is None:
        workspace.distances = distance_cache(exp_avgs, exp_avg_sqs)
    stack, copy_back = t_weights_of(t_weights, workspace)
    cache = workspace.distances
    one_minus_beta_w = t_momentum.t_momentum_weights(
        grads,
        exp_avgs,
        exp_avg_sqs,
        stack,
        beta1=beta1,
        eps=eps,
        k_dof=k_dof,
        cache=cache,
        compiled=compiled,
        found_inf=found_inf,
    )
    if copy_back:
        torch._foreach_copy_(t_weights, list(stack.unbind()))
    return one_minus_beta_w


def _single_tensor_damsgrad(
    params: list[Tensor], grads: list[Tensor], exp_avgs: list[Tensor], exp_avg_sqs: list[Tensor],
    max_exp_avg_sqs: list[Tensor], state_steps: list[Tensor], t_weights: list[Tensor],
    *, lr: float, beta1: float, beta2: float, beta3: float, eps: float, weight_decay: float, k_dof: float,
    compiled: bool = False, workspace: Workspace | None = None, replacement_counters: list[Tensor] | None = None,
    found_inf: Tensor | None = None,
) -> None:  # fmt: skip
    if found_inf is not None and found_inf.item():  # (a sync on an accelerator)
        return
    for i, param in enumerate(params):
        grad, exp_avg, exp_avg_sq, max_exp_avg_sq = grads[i], exp_avgs[i], exp_avg_sqs[i], max_exp_avg_sqs[i]
        step_t = state_steps[i]
        step_t += 1
        if weight_decay != 0:
            grad = grad.add(param, alpha=weight_decay)
        if math.isinf(k_dof):
            exp_avg.lerp_(grad, 1 - beta1)
        else:
            # in float32 for half-precision tensors, as on the other paths: k_dof * d alone can exceed float16
            acc_dtype = accumulation_dtype(param.dtype)
            t_weight = t_weights[i]
            d = max(grad.numel(), 1)  # as on the other paths: an empty tensor's weight stays finite
            diff = grad.to(acc_dtype) - exp_avg
            # NaN terms count as 0, as in the other paths' reduction (see t_momentum.squared_distances)
            sq_dist = diff.square_().div_(exp_avg_sq.to(acc_dtype) + eps).nan_to_num_(nan=0.0, posinf=math.inf).sum()
            w = (k_dof + 1.0) * d / (k_dof * d + sq_dist)
            new_total = t_weight + w
            exp_avg.lerp_(grad, (w / new_total).nan_to_num_(nan=0.0).to(exp_avg.dtype))  # (0 / 0: see t_momentum_weights)
            t_weight.copy_(new_total * beta1)
        exp_avg_sq.mul_(beta2).addcmul_(grad, grad, value=1 - beta2)
        if beta3 != 1.0:
            max_exp_avg_sq.mul_(beta3)
        torch.maximum(max_exp_avg_sq, exp_avg_sq, out=max_exp_avg_sq)
        if replacement_counters is not None:
            _count_replacements(replacement_counters[i : i + 1], [exp_avg_sq], [max_exp_avg_sq])

        step = _get_value(step_t)
        step_size = lr / (1 - beta1**step)
        bias_correction2_sqrt = (1 - beta2**step) ** 0.5
        denom = (max_exp_avg_sq.sqrt() / bias_correction2_sqrt).add_(eps)
        param.addcdiv_(exp_avg, denom, value=-step_size)


# torch.compile(optimizer.step) runs it eagerly: traced, the step counts are tensors, and dynamo's
# fake tensors fail on _foreach_addcdiv_ with a list of them (stacked, on a "meta" device)
@torch._disable_dynamo
def _multi_tensor_damsgrad(
    params: list[Tensor], grads: list[Tensor], exp_avgs: list[Tensor], exp_avg_sqs: list[Tensor],
    max_exp_avg_sqs: list[Tensor], state_steps: list[Tensor], t_weights: list[Tensor],
    *, lr: float, beta1: float, beta2: float, beta3: float, eps: float, weight_decay: float, k_dof: float,
    compiled: bool = False, workspace: Workspace | None = None, replacement_counters: list[Tensor] | None = None,
    found_inf: Tensor | None = None,
) -> None:  # fmt: skip
    if found_inf is not None and found_inf.item():  # (a sync on an accelerator)
        return
    # a compiled step hands a tensor lr over as it is (this function runs untraced)
    lr = lr.item() if isinstance(lr, Tensor) else lr
    if takes_generated(params, compiled, found_inf, workspace):
        generated_step(
            _multi_tensor_damsgrad, params, grads, exp_avgs, exp_avg_sqs, max_exp_avg_sqs, state_steps, t_weights,
            lr=lr, beta1=beta1, beta2=beta2, beta3=beta3, eps=eps, weight_decay=weight_decay, k_dof=k_dof,
            workspace=workspace or Workspace(), replacement_counters=replacement_counters, fused=False,
        )  # fmt: skip
        return
    if workspace is not None and workspace.generated is not None and workspace.generated.small:
        workspace.generated = None  # its host step counts would go stale
    if weight_decay != 0:
        grads = list(torch._foreach_add(grads, params, alpha=weight_decay))
    if math.isinf(k_dof):
        torch._foreach_lerp_(exp_avgs, grads, 1 - beta1)
    else:
        # before the step counts: where the compiled reduction fails (a compiler gone after dynamo's
        # reset), nothing has changed
        one_minus_beta_w = _t_momentum(
            grads,
            exp_avgs,
            exp_avg_sqs,
            t_weights,
            workspace or Workspace(),
            beta1=beta1,
            eps=eps,
            k_dof=k_dof,
            compiled=compiled,
        )
        torch._foreach_lerp_(exp_avgs, grads, one_minus_beta_w.to(params[0].dtype).unbind())
    increment_steps(state_steps)
    torch._foreach_mul_(exp_avg_sqs, beta2)
    torch._foreach_addcmul_(exp_avg_sqs, grads, grads, 1 - beta2)
    del grads
    if beta3 != 1.0:
        # v_max decays by the number v decays by above (torch's Adam gives beta2 as a Python number),
        # which half precision rounds: so beta3 = beta2 keeps v_max = v, Adam, in every dtype
        half = params[0].dtype in HALF_DTYPES
        torch._foreach_mul_(max_exp_avg_sqs, beta3 if half else _scalar(beta3, params[0]))
    torch._foreach_maximum_(max_exp_avg_sqs, exp_avg_sqs)
    if replacement_counters is not None:
        _count_replacements(replacement_counters, exp_avg_sqs, max_exp_avg_sqs)

    step_values = [_get_value(step) for step in state_steps]
    step_sizes = [-lr / (1 - beta1**step) for step in step_values]
    bias_correction2_sqrt = [(1 - beta2**step) ** 0.5 for step in step_values]
    denom = torch._foreach_sqrt(max_exp_avg_sqs)
    torch._foreach_div_(denom, bias_correction2_sqrt)
    torch._foreach_add_(denom, eps)
    torch._foreach_addcdiv_(params, exp_avgs, denom, step_sizes)


# torch.compile(optimizer.step) runs it eagerly, as the foreach path: traced, a tensor lr takes the kernel's
# tensor_lr overload, which has no fake kernel for inductor
@torch._disable_dynamo
def _fused_damsgrad(
    params: list[Tensor], grads: list[Tensor], exp_avgs: list[Tensor], exp_avg_sqs: list[Tensor],
    max_exp_avg_sqs: list[Tensor], state_steps: list[Tensor], t_weights: list[Tensor],
    *, lr: float, beta1: float, beta2: float, beta3: float, eps: float, weight_decay: float, k_dof: float,
    compiled: bool = False, workspace: Workspace | None = None, replacement_counters: list[Tensor] | None = None,
    found_inf: Tensor | None = None,
) -> None:  # fmt: skip
    lr = lr.item() if isinstance(lr, Tensor) else lr
    if takes_generated(params, compiled, found_inf, workspace):
        generated_step(
            _fused_damsgrad, params, grads, exp_avgs, exp_avg_sqs, max_exp_avg_sqs, state_steps, t_weights,
            lr=lr, beta1=beta1, beta2=beta2, beta3=beta3, eps=eps, weight_decay=weight_decay, k_dof=k_dof,
            workspace=workspace or Workspace(), replacement_counters=replacement_counters, fused=True,
        )  # fmt: skip
        return
    if workspace is None:
        workspace = damsgrad_workspace(params, exp_avgs, exp_avg_sqs, state_steps, k_dof=k_dof, fused=True)
    if workspace.host_steps is None:  # the generated step kept them since the workspace was built
        workspace.host_steps = torch.stack(state_steps).tolist()
    if workspace.generated is not None and workspace.generated.small:
        workspace.generated = None  # its host step counts would go stale
    host_steps = workspace.host_steps
    device = params[0].device
    # the kernel pairs elements in memory order: a gradient laid out otherwise than its parameter is copied
    if list(map(Tensor.stride, grads)) != list(map(Tensor.stride, params)):
        grads = [_like(p, g) for p, g in zip(params, grads)]
    # with found_inf, what runs outside the kernel is masked by it on the device (the kernel skips itself)
    skip = None if found_inf is None else found_inf.bool()
    decayed_grads = grads if skip is None else [torch.where(skip, 0.0, g) for g in grads]
    if not math.isinf(k_dof):
        # first: where the compiled reduction fails (a compiler gone after dynamo's reset), nothing has changed
        if weight_decay != 0:
            decayed_grads = list(torch._foreach_add(decayed_grads, params, alpha=weight_decay))
        one_minus_beta_w = _t_momentum(
            decayed_grads, exp_avgs, exp_avg_sqs, t_weights, workspace,
            beta1=beta1, eps=eps, k_dof=k_dof, compiled=compiled, found_inf=found_inf,
        )  # fmt: skip
    # torch's fused AMSGrad kernel computes max(v_max, v): scaling v_max by beta3 first makes it d-AmsGrad.
    if beta3 != 1.0:
        decay = _scalar(beta3, params[0])
        if skip is not None:
            decay = torch.where(skip, 1.0, torch.tensor(beta3, dtype=torch.float64, device=device))
        torch._foreach_mul_(max_exp_avg_sqs, decay)
    increment_steps(state_steps)
    if found_inf is not None:
        torch._foreach_sub_(state_steps, [found_inf] * len(state_steps))
    host_steps = workspace.host_steps = [step + 1.0 for step in host_steps]
    lists = (params, grads, exp_avgs, exp_avg_sqs, max_exp_avg_sqs, state_steps)
    kernel: dict[str, Any] = dict(amsgrad=True, beta2=beta2, weight_decay=weight_decay, eps=eps, maximize=False)
    if found_inf is not None:
        kernel["found_inf"] = found_inf
    everything = list(range(len(params)))
    if math.isinf(k_dof):
        fused_adam(lists, everything, lr=lr, beta1=beta1, **kernel)
    elif skip is not None:
        masked_t_kernels(lists, decayed_grads, one_minus_beta_w, skip, host_steps, lr=lr, beta1=beta1, kernel=kernel)
    else:
        t_kernels(lists, decayed_grads, one_minus_beta_w, host_steps, lr=lr, beta1=beta1, beta2=beta2, kernel=kernel)
    del decayed_grads
    if replacement_counters is not None:
        _count_replacements(replacement_counters, exp_avg_sqs, max_exp_avg_sqs, found_inf)


_StepFunction = Callable[..., None]

#: the paths by name (see :func:`damsgrad`): each takes the lists of tensors and the keyword arguments of :func:`damsgrad`
IMPLEMENTATIONS: dict[str, _StepFunction] = {
    "single_tensor": _single_tensor_damsgrad,
    "foreach": _multi_tensor_damsgrad,
    "fused": _fused_damsgrad,
}


def damsgrad(
    params: list[Tensor],
    grads: list[Tensor],
    exp_avgs: list[Tensor],
    exp_avg_sqs: list[Tensor],
    max_exp_avg_sqs: list[Tensor],
    state_steps: list[Tensor],
    t_weights: list[Tensor],
    *,
    foreach: bool | None = None,
    fused: bool | None = None,
    compiled: bool = False,
    workspace: Workspace | None = None,
    replacement_counters: list[Tensor] | None = None,
    found_inf: Tensor | None = None,
    lr: float | Tensor,
    beta1: float,
    beta2: float,
    beta3: float,
    eps: float,
    weight_decay: float,
    k_dof: float,
) -> None:
    """One d-AmsGrad step over lists of tensors, updating them in place (see :class:`~sb3_damsgrad.DAmsGrad`).

    The arguments are those of ``torch.optim.adam.adam`` plus ``beta3``, ``k_dof`` and each tensor's
    ``W`` (``t_weights``); hyperparameters are not validated here (:class:`~sb3_damsgrad.DAmsGrad` does).

    :param params: the parameters
    :param grads: their gradients
    :param exp_avgs: each parameter's ``m`` (laid out in memory as the parameter, for the fused path)
    :param exp_avg_sqs: each parameter's ``v``
    :param max_exp_avg_sqs: each parameter's ``v_max``
    :param state_steps: each parameter's step count, a 0-dim float tensor (on the parameter's device
        for the fused path, float32 there, as torch's Adam keeps it)
    :param t_weights: each parameter's ``W``, a 0-dim tensor in its accumulation dtype (float32 for
        half precision); unused with ``k_dof = inf``
    :param foreach: the multi-tensor path (``False``: the per-tensor loop); ``None`` with
        ``fused=None``: the fastest path that serves the parameters
    :param fused: torch's fused Adam kernel
    :param compiled: on the foreach and fused paths, step CPU tensors in kernels that ``torch.compile``
        generates (:mod:`~sb3_damsgrad.optim.generated`), and reduce the t-momentum distance of the large
        ones that those leave in a generated loop (see :class:`~sb3_damsgrad.DAmsGrad`)
    :param workspace: what a step over the same tensors of one device and dtype reuses
        (:func:`damsgrad_workspace`); ``None``: built for this step
    :param replacement_counters: per parameter, a 0-dim int64 tensor to which the number of
        elements whose ``v_max`` was replaced by ``v`` is added
    :param found_inf: a 0-dim float32 tensor on the parameters' device, 1 to skip the step (as in
        torch's fused kernels): every tensor stays as it was. The fused path reads it on the device
        (no host sync; a skipped step still advances the workspace's host step counts, which then
        only group the tensors); the others read it on the host
    :param lr: learning rate
    :param beta1: decay rate of the first momentum
    :param beta2: decay rate of the second momentum
    :param beta3: decay rate of the maximum second momentum
    :param eps: term added to the denominator, and to ``v`` in t-Adam's distance
    :param weight_decay: L2 penalty added to the gradient
    :param k_dof: t-Adam's degrees of freedom per element (``math.inf``: the usual momentum)
    """
    if not params:
        return
    path = select_path(params, foreach=foreach, fused=fused)
    if path == "fused":
        for p in params:
            check_fused(p, k_dof)
    lists = (params, grads, exp_avgs, exp_avg_sqs, max_exp_avg_sqs, state_steps, t_weights)
    kinds: dict[tuple[torch.device, torch.dtype], list[int]] = {}
    for i, p in enumerate(params):
        kinds.setdefault((p.device, p.dtype), []).append(i)
    if workspace is not None and len(kinds) > 1:
        raise ValueError("a workspace serves the tensors of one device and dtype: call damsgrad() once for each")
    hyperparameters = dict(lr=lr, beta1=beta1, beta2=beta2, beta3=beta3, eps=eps, weight_decay=weight_decay, k_dof=k_dof)
    for indices in kinds.values():
        kind_lists = lists if len(kinds) == 1 else tuple([tensors[i] for i in indices] for tensors in lists)
        counters = replacement_counters
        if counters is not None and len(kinds) > 1:
            counters = [counters[i] for i in indices]
        IMPLEMENTATIONS[path](
            *kind_lists, **hyperparameters, compiled=compiled, workspace=workspace, replacement_counters=counters,
            found_inf=found_inf,
        )  # fmt: skip
