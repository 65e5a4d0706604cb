"""The tensors of a param group that step together, kept by :class:`~sb3_damsgrad.DAmsGrad` between steps."""

from __future__ import annotations

import itertools
import operator
from dataclasses import dataclass, field
from typing import Any, cast

import torch
from torch import Tensor
from torch.optim.optimizer import _get_scalar_dtype

from sb3_damsgrad.optim.functional import _like
from sb3_damsgrad.optim.t_momentum import initial_t_weight
from sb3_damsgrad.optim.workspace import Workspace, damsgrad_workspace

__all__ = ["STATE_KEYS", "Bucket", "build_bucket"]


@dataclass
class Bucket:
    """The tensors of one param group on one device and dtype that take part in a step, kept between
    steps while the group's parameters with a gradient and their state stay the same."""

    path: str
    indices: list[int]  # positions in the group's list of parameters with a gradient
    params: list[Tensor]
    states: list[dict[str, Any]]  # each parameter's entry of optimizer.state, holding the tensors below
    exp_avgs: list[Tensor]
    exp_avg_sqs: list[Tensor]
    max_exp_avg_sqs: list[Tensor]
    state_steps: list[Tensor]
    t_weights: list[Tensor]  # the rows of workspace.t_weight_stack: each parameter's state["t_weight"]
    workspace: Workspace
    counters: list[Tensor] = field(default_factory=list)
    counted_steps: int = 0

    def __post_init__(self) -> None:
        self._state_ids = [id(own) for own in self.states]
        tensors = zip(self.exp_avgs, self.exp_avg_sqs, self.max_exp_avg_sqs, self.state_steps, self.t_weights)
        self._tensor_ids = [id(tensor) for row in tensors for tensor in row]

    def holds(self, state: dict[Tensor, dict[str, Any]]) -> bool:
        """Whether the bucket still holds the optimizer's state tensors (a user may clear or replace them)."""
        # by identity, as lists of ids: a check at every step, a few µs for SB3's 13 tensors
        if list(map(id, map(state.get, self.params))) != self._state_ids:
            return False
        try:
            return list(map(id, itertools.chain.from_iterable(map(_STATE_TENSORS, self.states)))) == self._tensor_ids
        except KeyError:
            return False


STATE_KEYS = ("exp_avg", "exp_avg_sq", "max_exp_avg_sq", "step", "t_weight")
_STATE_TENSORS = operator.itemgetter(*STATE_KEYS)


def build_bucket(
    state: dict[Tensor, dict[str, Any]], group: dict[str, Any], params: list[Tensor], indices: list[int], path: str
) -> Bucket:
    """The bucket of ``params`` (one device and dtype) of a param group, their state made where missing.

    :param state: the optimizer's state
    :param group: the param group
    :param params: its parameters of one device and dtype with a gradient
    :param indices: their positions among the group's parameters with a gradient
    :param path: the path they step with
    """
    fused = path == "fused"  # step has refused what fused=True cannot take
    step_dtype = _get_scalar_dtype(is_fused=fused)
    # torch's fused kernel reads `step` on the parameter's device; the other paths read it on the host
    step_device = params[0].device if fused else torch.device("cpu")
    for p in params:
        own = state[p]
        if len(own) == 0:
            own["step"] = torch.zeros((), dtype=step_dtype)
            for key in ("exp_avg", "exp_avg_sq", "max_exp_avg_sq"):
                own[key] = torch.zeros_like(p, memory_format=torch.preserve_format)
            own["t_weight"] = initial_t_weight(p, group["betas"][0])
        if own["step"].device != step_device or own["step"].dtype != step_dtype:
            own["step"] = own["step"].to(device=step_device, dtype=step_dtype)
        if fused:  # the kernel pairs elements in memory order
            for key in ("exp_avg", "exp_avg_sq", "max_exp_avg_sq"):
                own[key] = _like(p, own[key])
    states = [state[p] for p in params]
    lists = {key: [s[key] for s in states] for key in STATE_KEYS}
    # one vector of every W (taken into the accumulation dtype, whatever a user or a load set): its rows are the state's
    workspace = damsgrad_workspace(
        params, lists["exp_avg"], lists["exp_avg_sq"], lists["step"], lists["t_weight"], k_dof=group["k_dof"], fused=fused
    )
    stack = cast(Tensor, workspace.t_weight_stack)
    for s, row in zip(states, stack.unbind()):
        s["t_weight"] = row
    return Bucket(
        path=path,
        indices=indices,
        params=params,
        states=states,
        exp_avgs=lists["exp_avg"],
        exp_avg_sqs=lists["exp_avg_sq"],
        max_exp_avg_sqs=lists["max_exp_avg_sq"],
        state_steps=lists["step"],
        t_weights=[s["t_weight"] for s in states],
        workspace=workspace,
    )
