"""One table of cases, run on every path, dtype and param-group layout, as torch's ``OptimizerInfo``
runs its optimizers: each against the float64 reference, against the loop path in low precision,
and loaded into a clone that steps in lockstep."""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest
import torch
from conftest import PATHS
from reference import ReferenceDAmsGrad

from sb3_damsgrad import DAmsGrad


@dataclass(frozen=True)
class Case:
    """Hyperparameters of one run; ``groups`` override them for a second param group."""

    name: str
    lr: float = 1e-2
    betas: tuple[float, float] = (0.9, 0.999)
    beta3: float = 0.99999
    eps: float = 1e-6
    weight_decay: float = 0.0
    k_dof: float = math.inf
    second_group: dict[str, Any] = field(default_factory=dict)

    def kwargs(self, dtype: torch.dtype = torch.float64) -> dict[str, Any]:
        # float16's smallest normal number is 6e-5: there v = (1 - beta2) * g^2 of small gradients
        # underflows, and an eps below what the dtype holds makes the step m / eps (torch's Adam's too)
        eps = max(self.eps, 1e-2) if dtype == torch.float16 else self.eps
        return dict(lr=self.lr, betas=self.betas, beta3=self.beta3, eps=eps, weight_decay=self.weight_decay, k_dof=self.k_dof)


CASES = [
    Case("d-amsgrad"),
    Case("td-amsgrad", k_dof=1.0, weight_decay=0.01),
    Case("adam-end", beta3=0.999, weight_decay=0.05),
    Case("amsgrad-end", beta3=1.0, k_dof=3.5),
    Case("beta1-zero", betas=(0.0, 0.99), beta3=0.9, k_dof=2.0),
]
#: a second param group with its own lr, weight decay and momentum
SECOND_GROUP = dict(lr=3e-3, weight_decay=0.1, beta3=0.99, k_dof=1.0)
LAYOUTS = ["one-group", "two-groups"]
SHAPES = [(5, 3), (7,), (2, 3, 4), (1,), (9,)]
STEPS = 20
#: tolerance (relative and absolute) of the parameters against the float64 reference, by dtype (lr = 1e-2, 20 steps)
PARAM_TOLERANCE = {torch.float64: 1e-12, torch.float32: 2e-5, torch.float16: 4e-3, torch.bfloat16: 4e-2}
DTYPES = list(PARAM_TOLERANCE)


def _gradients(seed: int) -> list[list[np.ndarray]]:
    """Gradients with a scale jump, zeros and an outlier."""
    rng = np.random.default_rng(seed)
    stream = []
    for t in range(STEPS):
        scale = 1.0 if t < STEPS // 2 else 5.0
        grads = [rng.normal(0.3, scale, size=s) for s in SHAPES]
        if t == 7:
            grads[1][:] = 0.0
        if t == 13:
            grads[2][0, 0, 0] *= 40.0
        stream.append(grads)
    return stream


def _groups(case: Case, layout: str, params: list[torch.Tensor]) -> list[dict[str, Any]]:
    if layout == "one-group":
        return [dict(params=params)]
    return [dict(params=params[:2]), dict(params=params[2:], **SECOND_GROUP)]


def _references(case: Case, layout: str, init: list[np.ndarray], dtype: torch.dtype) -> list[tuple[ReferenceDAmsGrad, slice]]:
    own = case.kwargs(dtype)
    if layout == "one-group":
        return [(ReferenceDAmsGrad(init, **own), slice(None))]
    return [
        (ReferenceDAmsGrad(init[:2], **own), slice(0, 2)),
        (ReferenceDAmsGrad(init[2:], **{**own, **SECOND_GROUP}), slice(2, None)),
    ]


def _run(path: str, dtype: torch.dtype, case: Case, layout: str) -> tuple[list[torch.Tensor], DAmsGrad, list]:
    init = [np.random.default_rng(i).normal(size=s) for i, s in enumerate(SHAPES)]
    params = [torch.tensor(x).to(dtype) for x in init]
    optimizer = DAmsGrad(_groups(case, layout, params), **case.kwargs(dtype), **PATHS[path])
    exact = [p.double().numpy() for p in params]  # the reference starts from the same rounded values
    references = _references(case, layout, exact, dtype)
    for grads in _gradients(seed=1):
        rounded = [torch.tensor(g).to(dtype) for g in grads]
        for p, g in zip(params, rounded):
            p.grad = g
        optimizer.step()
        for reference, where in references:
            reference.step([g.double().numpy() for g in rounded[where]])
    return params, optimizer, references


@pytest.mark.parametrize("layout", LAYOUTS)
@pytest.mark.parametrize("case", CASES, ids=lambda case: case.name)
@pytest.mark.parametrize("dtype", DTYPES, ids=str)
def test_every_path_follows_the_float64_reference(path: str, dtype: torch.dtype, case: Case, layout: str) -> None:
    params, optimizer, references = _run(path, dtype, case, layout)
    expected = [p for reference, _ in references for p in reference.params]
    moments = [(m, v, v_max) for reference, _ in references for m, v, v_max in zip(reference.m, reference.v, reference.v_max)]
    weights = [w for reference, _ in references for w in reference.W]
    tolerance = PARAM_TOLERANCE[dtype]
    for p, want, (m, v, v_max), w in zip(params, expected, moments, weights):
        np.testing.assert_allclose(p.double().numpy(), want, rtol=tolerance, atol=tolerance)
        state = optimizer.state[p]
        scale = max(np.abs(m).max(), 1e-3)
        np.testing.assert_allclose(state["exp_avg"].double().numpy(), m, rtol=0, atol=tolerance * 10 * scale)
        if dtype == torch.float64:
            np.testing.assert_allclose(state["exp_avg_sq"].numpy(), v, rtol=1e-9)
            np.testing.assert_allclose(state["max_exp_avg_sq"].numpy(), v_max, rtol=1e-9)
            assert state["t_weight"].item() == pytest.approx(w, rel=1e-9)
        assert state["step"].item() == STEPS


@pytest.mark.parametrize("case", CASES, ids=lambda case: case.name)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float16, torch.bfloat16], ids=str)
@pytest.mark.parametrize("path", ["foreach", "fused"])
def test_every_path_follows_the_loop_in_low_precision(path: str, dtype: torch.dtype, case: Case) -> None:
    """As torch tests its fused kernels against the for-loop in fp16, bf16 and fp32."""
    ours, _, _ = _run(path, dtype, case, "two-groups")
    loop, _, _ = _run("single_tensor", dtype, case, "two-groups")
    ulp = {torch.float32: 2e-6, torch.float16: 2e-3, torch.bfloat16: 2e-2}[dtype]
    for a, b in zip(ours, loop):
        torch.testing.assert_close(a, b, rtol=0, atol=ulp)


@pytest.mark.parametrize("case", CASES, ids=lambda case: case.name)
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32, torch.bfloat16], ids=str)
def test_a_state_loaded_into_a_clone_steps_in_lockstep(path: str, dtype: torch.dtype, case: Case) -> None:
    """torch's state-dict determinism check: a clone that loads the state steps to the same bits."""
    init = [torch.randn(s).to(dtype) for s in SHAPES]
    params = [p.clone() for p in init]
    optimizer = DAmsGrad(_groups(case, "two-groups", params), **case.kwargs(dtype), **PATHS[path], track_replacements=True)
    stream = _gradients(seed=2)
    for grads in stream[:5]:
        for p, g in zip(params, grads):
            p.grad = torch.tensor(g).to(dtype)
        optimizer.step()
    clones = [p.detach().clone() for p in params]
    twin = DAmsGrad(_groups(case, "two-groups", clones), **case.kwargs(dtype), **PATHS[path], track_replacements=True)
    twin.load_state_dict(copy.deepcopy(optimizer.state_dict()))
    optimizer.replacement_counts(reset=True)  # both count from here
    for grads in stream[5:]:
        for p, q, g in zip(params, clones, grads):
            p.grad, q.grad = torch.tensor(g).to(dtype), torch.tensor(g).to(dtype)
        optimizer.step()
        twin.step()
        for p, q in zip(params, clones):
            assert torch.equal(p, q)
            for key in ("exp_avg", "exp_avg_sq", "max_exp_avg_sq", "t_weight", "step"):
                assert torch.equal(optimizer.state[p][key], twin.state[q][key]), key
    assert optimizer.group_replacement_rates() == twin.group_replacement_rates()
