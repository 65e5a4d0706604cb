"""The functional damsgrad() over lists of tensors: stateless, and the class's arithmetic to the bit."""

from __future__ import annotations

import math

import pytest
import torch
from conftest import PATHS

from sb3_damsgrad import DAmsGrad
from sb3_damsgrad.optim.functional import IMPLEMENTATIONS, damsgrad, damsgrad_workspace
from sb3_damsgrad.optim.t_momentum import initial_t_weight

SHAPES = [(5, 3), (7,), (2, 3, 4), (1,)]


def _fresh_state(params: list[torch.Tensor], fused: bool, beta1: float) -> dict[str, list[torch.Tensor]]:
    device_steps = fused  # the fused kernel reads its step counts on the parameters' device, in float32
    return dict(
        exp_avgs=[torch.zeros_like(p) for p in params],
        exp_avg_sqs=[torch.zeros_like(p) for p in params],
        max_exp_avg_sqs=[torch.zeros_like(p) for p in params],
        state_steps=[torch.zeros((), dtype=torch.float32 if device_steps else torch.get_default_dtype()) for _ in params],
        t_weights=[initial_t_weight(p, beta1) for p in params],
    )


@pytest.mark.parametrize("k_dof", [math.inf, 1.0])
@pytest.mark.parametrize("with_workspace", [False, True])
def test_the_functional_steps_as_the_class_to_the_bit(path: str, k_dof: float, with_workspace: bool, chunking: str) -> None:
    """Without a workspace the functional builds what it needs at each step; with one it reuses it:
    either way the numbers are the class's."""
    hyperparameters = dict(lr=1e-2, beta1=0.8, beta2=0.99, beta3=0.999, eps=1e-6, weight_decay=0.01, k_dof=k_dof)
    generator = torch.Generator().manual_seed(0)
    init = [torch.randn(s, generator=generator) for s in SHAPES]
    ours, theirs = [p.clone() for p in init], [p.clone() for p in init]
    optimizer = DAmsGrad(
        theirs, lr=1e-2, betas=(0.8, 0.99), beta3=0.999, eps=1e-6, weight_decay=0.01, k_dof=k_dof, **PATHS[path]
    )
    state = _fresh_state(ours, path == "fused", 0.8)
    workspace = None
    if with_workspace:
        workspace = damsgrad_workspace(
            ours, state["exp_avgs"], state["exp_avg_sqs"], state["state_steps"], k_dof=k_dof, fused=path == "fused"
        )
    counters = [torch.zeros((), dtype=torch.int64) for _ in ours]
    for _ in range(8):
        grads = [torch.randn(s, generator=generator) for s in SHAPES]
        for p, g in zip(theirs, grads):
            p.grad = g.clone()
        optimizer.step()
        damsgrad(
            ours,
            grads,
            **state,
            **PATHS[path],
            workspace=workspace,
            replacement_counters=counters,
            compiled=chunking in ("compiled", "generated"),
            **hyperparameters,
        )  # type: ignore[arg-type]
    for a, b in zip(ours, theirs):
        assert torch.equal(a, b)
    for i, b in enumerate(theirs):
        theirs_state = optimizer.state[b]
        assert torch.equal(state["exp_avgs"][i], theirs_state["exp_avg"])
        assert torch.equal(state["max_exp_avg_sqs"][i], theirs_state["max_exp_avg_sq"])
        assert torch.equal(state["t_weights"][i], theirs_state["t_weight"])
        assert state["state_steps"][i].item() == 8
    assert all(int(c) > 0 for c in counters)


def test_the_functional_splits_mixed_dtypes_and_refuses_one_workspace_for_them() -> None:
    params = [torch.ones(3), torch.ones(2, dtype=torch.float64)]
    state = _fresh_state(params, False, 0.9)
    grads = [torch.ones(3), torch.ones(2, dtype=torch.float64)]
    hyperparameters = dict(lr=0.1, beta1=0.9, beta2=0.999, beta3=0.99, eps=1e-8, weight_decay=0.0, k_dof=1.0)
    damsgrad(params, grads, **state, foreach=True, **{**hyperparameters, "k_dof": math.inf})  # type: ignore[arg-type]
    assert all(p.lt(1).all() for p in params) and [s.item() for s in state["state_steps"]] == [1.0, 1.0]
    workspace = damsgrad_workspace(params[:1], state["exp_avgs"][:1], state["exp_avg_sqs"][:1], [], k_dof=1.0, fused=False)
    with pytest.raises(ValueError, match="one device and dtype"):
        damsgrad(params, grads, **state, foreach=True, workspace=workspace, **hyperparameters)  # type: ignore[arg-type]


def test_a_fused_workspace_refuses_moments_laid_out_otherwise_than_their_parameters() -> None:
    p = torch.zeros(4, 6).t()  # strides (1, 4)
    with pytest.raises(ValueError, match="laid out in memory as its parameter"):
        damsgrad_workspace(
            [p], [torch.zeros(6, 4)], [torch.zeros(6, 4)], [torch.zeros((), dtype=torch.float32)], k_dof=1.0, fused=True
        )


def test_every_implementation_takes_lists_of_tensors_and_keywords_only() -> None:
    import inspect

    for name, function in IMPLEMENTATIONS.items():
        signature = inspect.signature(inspect.unwrap(function))
        positional = [p.name for p in signature.parameters.values() if p.kind == p.POSITIONAL_OR_KEYWORD]
        assert positional == ["params", "grads", "exp_avgs", "exp_avg_sqs", "max_exp_avg_sqs", "state_steps", "t_weights"], (
            name
        )
        assert "workspace" in signature.parameters and "replacement_counters" in signature.parameters
