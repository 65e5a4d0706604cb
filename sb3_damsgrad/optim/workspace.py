"""What the foreach and fused paths reuse from step to step over the same tensors: :class:`Workspace`."""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import torch
from torch import Tensor

from sb3_damsgrad.optim import compiled_step
from sb3_damsgrad.optim.t_momentum import DistanceCache, accumulation_dtype, distance_cache

__all__ = ["GeneratedSplit", "Workspace", "damsgrad_workspace", "increment_steps", "t_weights_of"]


@dataclass
class Workspace:
    """What a step over the same tensors of one device and dtype reuses; built by :func:`damsgrad_workspace`.

    It serves while the same tensors are passed (each updated in place); build a new one when any
    of them is replaced, or the tensors are laid out anew in memory.

    :param distances: the t-momentum reduction's index tensors, scratch buffers and chunk views
        (``None`` with ``k_dof = inf``)
    :param t_weight_stack: a vector whose rows are the ``t_weights`` passed (their ``unbind()``), so
        that every ``W`` is updated in one op; ``None``: they are stacked and copied back at each step
    :param host_steps: the fused path's ``state_steps`` values on the host (the kernel's bias
        correction needs them, and reading a GPU's would sync); each fused step advances them
        (``None``: read at the next fused step)
    :param generated: with ``compiled=True``, how the tensors split between the generated step and
        their own path (``None``: split at the next such step)
    """

    distances: DistanceCache | None = None
    t_weight_stack: Tensor | None = None
    host_steps: list[float] | None = None
    generated: GeneratedSplit | None = None


@dataclass
class GeneratedSplit:
    """A workspace's tensors split between the generated step (:mod:`~sb3_damsgrad.optim.compiled_step`)
    and their own path, with what each part reuses.

    :param small: the positions of the tensors the generated step takes (none: every tensor takes its path)
    :param large: the positions of the others
    :param host_steps: the small tensors' step counts on the host (the generated step advances them)
    :param zero_dim: whether any small tensor is 0-dim
    :param big: whether this splits the tensors above :data:`~sb3_damsgrad.optim.compiled_step.MAX_NUMEL`
        elements (a finite ``k_dof``): their generated step is built for long loops, and the ones it
        cannot take (its ``large``) take their path
    :param large_workspace: the large tensors' workspace (``None``: built at their first step)
    :param key: what ``update`` was built for (``None``: not built yet)
    :param update: the compiled step of the tensors it takes (``small``)
    """

    small: list[int]
    large: list[int]
    host_steps: list[float]
    zero_dim: bool = False
    big: bool = False
    large_workspace: Workspace | None = None
    key: tuple[object, ...] | None = None
    update: compiled_step.GeneratedStep | None = None

    def __post_init__(self) -> None:
        #: the generated step's scalars (see :func:`~sb3_damsgrad.optim.compiled_step.generated_update`),
        #: filled on the host at each step through a NumPy view while the small tensors share one step count
        self.scalars = torch.zeros(4, dtype=torch.float64)
        self.scalars_view = self.scalars.numpy()

    def part(self, tensors: list[Tensor], large: bool = False) -> list[Tensor]:
        """The small (or the large) tensors of ``tensors``.

        :param tensors: a list over the workspace's tensors
        :param large: the large ones
        """
        if not self.large and not large:
            return tensors
        return [tensors[i] for i in (self.large if large else self.small)]


def damsgrad_workspace(
    params: list[Tensor],
    exp_avgs: list[Tensor],
    exp_avg_sqs: list[Tensor],
    state_steps: list[Tensor],
    t_weights: list[Tensor] | None = None,
    *,
    k_dof: float,
    fused: bool,
) -> Workspace:
    """Build a :class:`Workspace` for a step over these tensors (one device and dtype).

    :param params: the parameters
    :param exp_avgs: each tensor's ``m``
    :param exp_avg_sqs: each tensor's ``v``
    :param state_steps: each tensor's step count (read once, for the fused path)
    :param t_weights: each tensor's ``W``, to stack; the caller then passes the stack's rows as ``t_weights``
    :param k_dof: t-Adam's degrees of freedom (``math.inf``: no t-momentum)
    :param fused: whether the fused path will step them
    """
    if fused:
        for tensors in (exp_avgs, exp_avg_sqs):
            for p, t in zip(params, tensors):
                if t.stride() != p.stride():
                    raise ValueError(
                        f"the fused path needs each moment laid out in memory as its parameter: got strides {t.stride()} "
                        f"for a parameter's {p.stride()} (make them with torch.zeros_like(param))"
                    )
    finite = not math.isinf(k_dof)
    stack = None
    if t_weights is not None:
        stack = torch.stack([w.to(accumulation_dtype(exp_avgs[0].dtype)) for w in t_weights])
    return Workspace(
        distances=distance_cache(exp_avgs, exp_avg_sqs) if finite else None,
        t_weight_stack=stack,
        host_steps=torch.stack(state_steps).tolist() if fused else None,
    )


@functools.lru_cache(maxsize=64)
def cpu_scalar(value: float, dtype: torch.dtype) -> Tensor:
    """A 0-dim CPU tensor holding ``value``, made once per value and dtype (making one costs a few µs).

    :param value: the number
    :param dtype: its dtype
    """
    return torch.tensor(value, dtype=dtype)


def increment_steps(steps: list[Tensor]) -> None:
    """Add 1 to each step count.

    :param steps: 0-dim float tensors
    """
    if steps[0].is_cpu:
        # a CPU tensor scalar takes the fast overload instead of wrapping 1 once per tensor
        torch._foreach_add_(steps, cpu_scalar(1.0, steps[0].dtype), alpha=1.0)
    else:
        torch._foreach_add_(steps, 1)


def t_weights_of(t_weights: list[Tensor], workspace: Workspace) -> tuple[Tensor, bool]:
    """The weights as one vector in the accumulation dtype, and whether it must be copied back to ``t_weights``.

    :param t_weights: each tensor's ``W``
    :param workspace: the workspace of these tensors (its stack, where it has one)
    """
    if workspace.t_weight_stack is not None:
        return workspace.t_weight_stack, False
    distances = workspace.distances
    acc_dtype = distances.counts.dtype if distances is not None else t_weights[0].dtype
    return torch.stack([w.to(acc_dtype) for w in t_weights]), True
