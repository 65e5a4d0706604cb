"""The host side of the generated step (``compiled=True``): which tensors of a workspace it takes,
its inputs at each step, its build before anything changes, and the other tensors on their own path.

The kernel of :mod:`~sb3_damsgrad.optim.compiled_step` is called past dynamo's guards, so what it
is called with is checked here: it takes contiguous parameters whose moments have their dtype and
shape, each over its own memory, with contiguous gradients; the key it is built for holds
everything else its code depends on (the hyperparameters other than ``lr`` and ``beta1``, which are
inputs, the shapes of its inputs and the number of threads).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import torch
from torch import Tensor
from torch.optim.optimizer import _get_value

from sb3_damsgrad.optim import compiled_step
from sb3_damsgrad.optim.workspace import GeneratedSplit, Workspace, damsgrad_workspace, increment_steps, t_weights_of

__all__ = ["generated_step", "prepare", "takes_generated"]

_StepFunction = Callable[..., None]


def takes_generated(params: list[Tensor], compiled: bool, found_inf: Tensor | None, workspace: Workspace | None) -> bool:
    """Whether a foreach or fused step of these tensors (one device and dtype) goes through the generated step.

    :param params: the parameters
    :param compiled: the group's ``compiled``
    :param found_inf: the step's ``found_inf`` (a step it may skip keeps the eager path)
    :param workspace: the tensors' workspace, whose split decides once made
    """
    if not compiled or found_inf is not None:
        return False
    split = None if workspace is None else workspace.generated
    if split is not None:
        return bool(split.small)
    return compiled_step.serves(params)


def _split_of(
    lists: tuple[list[Tensor], ...], state_steps: list[Tensor], k_dof: float, workspace: Workspace, big: bool = False
) -> GeneratedSplit:
    """The workspace's split, made at its first generated step (``lists``: params, grads, m, v, v_max).

    With a finite ``k_dof`` the tensors above :data:`~sb3_damsgrad.optim.compiled_step.MAX_NUMEL` elements
    are left to a split of their own (``big``), made by :func:`_large_workspace`; a workspace of only
    such tensors is split as theirs at once.
    """
    if workspace.generated is not None:
        return workspace.generated
    params, _, exp_avgs, exp_avg_sqs, max_exp_avg_sqs = lists

    def takes(i: int, limit: float) -> bool:
        own = (params[i], exp_avgs[i], exp_avg_sqs[i], max_exp_avg_sqs[i])
        alike = all(t.dtype == params[i].dtype and t.shape == params[i].shape for t in own)
        return params[i].numel() <= limit and alike and all(t.is_contiguous() for t in own)

    # with k_dof = inf every size: the step is one pass, as the fused kernel's
    limit = math.inf if math.isinf(k_dof) or big else compiled_step.MAX_NUMEL
    small = [i for i in range(len(params)) if takes(i, limit)]
    if not small and not big and limit < math.inf and compiled_step.LARGE_STEP:
        big, small = True, [i for i in range(len(params)) if takes(i, math.inf)]
    # a parameter listed twice, or two over the same memory, would step once in the kernel: the eager path steps them
    pointers = [params[i].data_ptr() for i in small if params[i].numel()]
    if len(set(pointers)) < len(pointers):
        small = []
    large = [i for i in range(len(params)) if i not in set(small)]
    split = GeneratedSplit(
        small, large, host_steps=[float(_get_value(state_steps[i])) for i in small],
        zero_dim=any(params[i].dim() == 0 for i in small), big=big,
    )  # fmt: skip
    workspace.generated = split
    if small:
        workspace.host_steps = None  # the split keeps the step counts on the host now
    return split


def _large_workspace(
    split: GeneratedSplit, lists: list[list[Tensor]], state_steps: list[Tensor], k_dof: float, fused: bool
) -> Workspace:
    """The workspace of the split's large tensors (``lists``: theirs), made at their first step. With a
    finite ``k_dof`` it splits them in turn (a ``big`` split, with ``compiled_step.LARGE_STEP``); what a big
    split, or one with ``k_dof = inf``, leaves takes its path, never split again."""
    if split.large_workspace is None:
        workspace = damsgrad_workspace(lists[0], lists[2], lists[3], state_steps, k_dof=k_dof, fused=fused)
        if split.big or math.isinf(k_dof) or not compiled_step.LARGE_STEP:
            workspace.generated = GeneratedSplit([], list(range(len(lists[0]))), [])
        else:
            _split_of(tuple(lists), state_steps, k_dof, workspace, big=True)
        split.large_workspace = workspace
    return split.large_workspace


def _large_part(
    split: GeneratedSplit, lists: tuple[list[Tensor], ...], state_steps: list[Tensor], t_weights: list[Tensor],
    replacement_counters: list[Tensor] | None,
) -> tuple[list[list[Tensor]], list[Tensor], list[Tensor], list[Tensor] | None]:  # fmt: skip
    """The split's large tensors of the five lists, their step counts, ``W`` and replacement counters."""
    counters = None if replacement_counters is None else split.part(replacement_counters, large=True)
    others = [split.part(tensors, large=True) for tensors in lists]
    return others, split.part(state_steps, large=True), split.part(t_weights, large=True), counters


class _Inputs(NamedTuple):
    """A generated step's arguments, and the small tensors' step counts after it."""

    lists: list[list[Tensor]]  # params, grads, m, v, v_max
    weights: Tensor
    copy_back: bool  # whether the weights are a stack to copy back into t_weights
    scalars: Tensor
    counters: list[Tensor]
    steps_in_kernel: list[Tensor]
    steps: list[float]


def _inputs(
    split: GeneratedSplit, lists: tuple[list[Tensor], ...], state_steps: list[Tensor], t_weights: list[Tensor],
    replacement_counters: list[Tensor] | None, workspace: Workspace, *, lr: float, beta1: float, beta2: float, k_dof: float,
) -> _Inputs:  # fmt: skip
    """The arguments of the split's generated step at this step."""
    small = [split.part(tensors) for tensors in lists]
    small[1] = [g if g.is_contiguous() else g.contiguous() for g in small[1]]  # (a gradient set by hand)
    if split.zero_dim:
        # as 1-element views: torch.compile drops in-place writes to 0-dim float64 CPU inputs (torch 2.13)
        small = [[t.view(1) if t.dim() == 0 else t for t in tensors] for tensors in small]
    # (with k_dof = inf the step reads no weights: any tensor serves as the argument)
    weights, copy_back = (split.scalars, False) if math.isinf(k_dof) else t_weights_of(t_weights, workspace)
    steps = [step + 1.0 for step in split.host_steps]
    if steps.count(steps[0]) == len(steps):
        view = split.scalars_view
        view[0], view[1], view[2], view[3] = lr / (1 - beta1 ** steps[0]), (1 - beta2 ** steps[0]) ** 0.5, beta1, 1 - beta1
        scalars = split.scalars
    else:  # (a tensor given its first gradient later, or a loaded state of several step counts)
        rows = [(lr / (1 - beta1**step), (1 - beta2**step) ** 0.5, beta1, 1 - beta1) for step in steps]
        scalars = torch.tensor(rows, dtype=torch.float64)
    counters = [] if replacement_counters is None else split.part(replacement_counters)
    # float32 step counts are counted in the kernel (torch.compile drops writes to 0-dim float64 ones)
    in_kernel = state_steps[0].dtype == torch.float32 and state_steps[0].is_cpu
    return _Inputs(small, weights, copy_back, scalars, counters, split.part(state_steps) if in_kernel else [], steps)


def _key(split: GeneratedSplit, state_steps: list[Tensor], track: bool, *, beta2: float, beta3: float, eps: float,
         k_dof: float, weight_decay: float) -> tuple[object, ...]:  # fmt: skip
    """What the split's compiled step must have been built for at this step (cheap: read at every step)."""
    one_count = split.host_steps.count(split.host_steps[0]) == len(split.host_steps)
    in_kernel = state_steps[0].dtype == torch.float32 and state_steps[0].is_cpu
    return (beta2, beta3, eps, k_dof, weight_decay, one_count, track, in_kernel, torch.get_num_threads())


def _build(split: GeneratedSplit, inputs: _Inputs, key: tuple[object, ...], *, beta2: float, beta3: float, eps: float,
           k_dof: float, weight_decay: float) -> compiled_step.GeneratedStep:  # fmt: skip
    """Build the split's compiled step for these inputs (it raises a ``RuntimeError`` where the compile
    fails, before anything changes)."""
    constants = compiled_step.Constants(
        beta2=beta2, beta3=beta3, eps=eps, k_dof=k_dof, weight_decay=weight_decay,
        counts=tuple(float(max(p.numel(), 1)) for p in inputs.lists[0]),
        positions=None if not split.large else tuple(split.small), track=bool(inputs.counters), large=split.big,
    )  # fmt: skip
    tensors = [*inputs.lists, [inputs.weights], [inputs.scalars], inputs.counters, inputs.steps_in_kernel]
    try:
        split.update = compiled_step.generated_update(constants, tensors)
    except Exception as error:  # inductor's failures (no compiler, a broken toolchain) share no type
        raise compiled_step.compile_error(error) from error
    split.key = key
    return split.update


def _built(split: GeneratedSplit, state_steps: list[Tensor], replacement_counters: list[Tensor] | None,
           constants: dict[str, float], inputs: Callable[[], _Inputs]) -> compiled_step.GeneratedStep:  # fmt: skip
    """The split's compiled step for this step's key, built from ``inputs()`` where it has none for it."""
    key = _key(split, state_steps, replacement_counters is not None, **constants)
    if split.update is not None and split.key == key:
        return split.update
    return _build(split, inputs(), key, **constants)


def prepare(
    params: list[Tensor], grads: list[Tensor], exp_avgs: list[Tensor], exp_avg_sqs: list[Tensor],
    max_exp_avg_sqs: list[Tensor], state_steps: list[Tensor], t_weights: list[Tensor], *, workspace: Workspace,
    replacement_counters: list[Tensor] | None, lr: float, beta1: float, beta2: float, beta3: float, eps: float,
    weight_decay: float, k_dof: float, fused: bool,
) -> None:  # fmt: skip
    """Split the workspace's tensors and build their generated steps (the large tensors' too), changing
    none of them: a caller stepping several buckets builds every one first, so that a compile that fails
    stops all before any steps.

    The arguments are those of :func:`generated_step` (without ``run``).
    """
    lists = (params, grads, exp_avgs, exp_avg_sqs, max_exp_avg_sqs)
    split = _split_of(lists, state_steps, k_dof, workspace)
    if not split.small:  # (every tensor on its path, as in generated_step)
        return
    constants = dict(beta2=beta2, beta3=beta3, eps=eps, k_dof=k_dof, weight_decay=weight_decay)
    _built(split, state_steps, replacement_counters, constants, lambda: _inputs(
        split, lists, state_steps, t_weights, replacement_counters, workspace, lr=lr, beta1=beta1, beta2=beta2,
        k_dof=k_dof))  # fmt: skip
    if split.large:  # (as generated_step steps them: their workspace splits them, or not)
        others, large_steps, large_weights, counters = _large_part(split, lists, state_steps, t_weights, replacement_counters)
        large_workspace = _large_workspace(split, others, large_steps, k_dof, fused)
        if large_workspace.generated is not None and large_workspace.generated.small:
            p, g, m, v, v_max = others
            prepare(
                p, g, m, v, v_max, large_steps, large_weights, workspace=large_workspace, replacement_counters=counters,
                lr=lr, beta1=beta1, beta2=beta2, beta3=beta3, eps=eps, weight_decay=weight_decay, k_dof=k_dof, fused=fused,
            )  # fmt: skip


def generated_step(
    run: _StepFunction, params: list[Tensor], grads: list[Tensor], exp_avgs: list[Tensor], exp_avg_sqs: list[Tensor],
    max_exp_avg_sqs: list[Tensor], state_steps: list[Tensor], t_weights: list[Tensor],
    *, lr: float, beta1: float, beta2: float, beta3: float, eps: float, weight_decay: float, k_dof: float,
    workspace: Workspace, replacement_counters: list[Tensor] | None, fused: bool,
) -> None:  # fmt: skip
    """A step with ``compiled=True``: the small tensors (every one, with ``k_dof = inf``) in one generated
    step, the others on their own path. The generated step is built first and the others step before it
    runs, so that a compile that fails raises before anything changes.

    :param run: the path function of the others (foreach or fused)
    :param params: the parameters (one device and dtype); the lists after them, and the hyperparameters,
        as for :func:`~sb3_damsgrad.optim.functional.damsgrad`
    :param workspace: their workspace, which keeps the split
    :param replacement_counters: per parameter, where to count replaced ``v_max`` (``None``: not counted)
    :param fused: whether ``run`` is the fused path (for the others' workspace)
    """
    lists = (params, grads, exp_avgs, exp_avg_sqs, max_exp_avg_sqs)
    hyperparameters = dict(lr=lr, beta1=beta1, beta2=beta2, beta3=beta3, eps=eps, weight_decay=weight_decay, k_dof=k_dof)
    split = _split_of(lists, state_steps, k_dof, workspace)
    if not split.small:  # none it can take: every tensor on its path (the split says so from now on)
        run(*lists, state_steps, t_weights, **hyperparameters, compiled=True, workspace=workspace,
            replacement_counters=replacement_counters)  # fmt: skip
        return
    inputs = _inputs(split, lists, state_steps, t_weights, replacement_counters, workspace, lr=lr, beta1=beta1,
                     beta2=beta2, k_dof=k_dof)  # fmt: skip
    constants = dict(beta2=beta2, beta3=beta3, eps=eps, k_dof=k_dof, weight_decay=weight_decay)
    update = _built(split, state_steps, replacement_counters, constants, lambda: inputs)
    weights, copy_back = inputs.weights, inputs.copy_back
    if split.large:
        others, large_steps, large_weights, counters = _large_part(split, lists, state_steps, t_weights, replacement_counters)
        run(*others, large_steps, large_weights, **hyperparameters, compiled=True,
            workspace=_large_workspace(split, others, large_steps, k_dof, fused), replacement_counters=counters)  # fmt: skip
        if copy_back:
            weights, _ = t_weights_of(t_weights, workspace)  # the large tensors' W moved
    p, g, m, v, v_max = inputs.lists
    update(p, g, m, v, v_max, weights, inputs.scalars, inputs.counters, inputs.steps_in_kernel)
    if copy_back:
        torch._foreach_copy_(t_weights, list(weights.unbind()))
    split.host_steps = inputs.steps
    if not inputs.steps_in_kernel:
        increment_steps(split.part(state_steps))
