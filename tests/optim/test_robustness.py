"""What an adversarial audit tried against DAmsGrad: memory layouts, compiled steps, overflowing
distances, odd loaded shapes, extreme k_dof, complex parameters."""

from __future__ import annotations

import copy
import math

import pytest
import torch
from conftest import PATHS

from sb3_damsgrad import DAmsGrad


def _state_tensors(optimizer: torch.optim.Optimizer, params: list[torch.Tensor]) -> list[torch.Tensor]:
    keys = ("step", "exp_avg", "exp_avg_sq", "max_exp_avg_sq", "t_weight")
    return [optimizer.state[p][key] for p in params for key in keys]


@pytest.mark.parametrize("k_dof", [math.inf, 1.0])
def test_a_parameter_laid_out_anew_in_memory_steps_as_on_the_loop(k_dof: float) -> None:
    """``module.to(memory_format=torch.channels_last)`` gives the same parameters new strides; the
    fused kernel pairs elements in memory order, so the moments must follow."""
    results = []
    for options in (PATHS["single_tensor"], {}):  # the loop, and the default (fused on the CPU)
        torch.manual_seed(0)
        conv = torch.nn.Conv2d(3, 4, 3).double()
        optimizer = DAmsGrad(conv.parameters(), lr=1e-2, k_dof=k_dof, **options)
        x = torch.randn(2, 3, 6, 6, dtype=torch.float64)
        for step in range(3):
            if step == 1:
                conv.to(memory_format=torch.channels_last)
            optimizer.zero_grad()
            conv(x.contiguous(memory_format=torch.channels_last) if step else x).square().sum().backward()
            optimizer.step()
        results.append([p.detach().clone() for p in conv.parameters()])
    torch.testing.assert_close(results[1], results[0], rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("path", ["foreach", "fused"])
def test_an_inductor_compiled_step_with_a_tensor_lr_matches_the_eager_one(path: str) -> None:
    """torch's fused kernel with a tensor lr has no fake kernel for inductor: the step must run, and
    give the eager numbers, not fail after part of the state moved."""
    runs = []
    for compiled in (False, True):
        torch.manual_seed(0)
        p = torch.nn.Parameter(torch.randn(5))
        optimizer = DAmsGrad([p], lr=torch.tensor(1e-2), k_dof=1.0, **PATHS[path])
        step = torch.compile(optimizer.step, backend="inductor") if compiled else optimizer.step
        for t in range(3):
            p.grad = torch.randn(5)
            (optimizer.step if t == 0 else step)()
        torch._dynamo.reset()
        runs.append([p.detach().clone(), *_state_tensors(optimizer, [p])])
    torch.testing.assert_close(runs[1], runs[0], rtol=0, atol=0)


@pytest.mark.parametrize("path", sorted(PATHS))
@pytest.mark.parametrize("numel", [4, 8])
def test_an_overflowing_distance_keeps_m_on_every_path(path: str, numel: int, chunking: str) -> None:
    """``(g - m)^2 / (v + eps)`` overflowing gives ``w = 0``, ``beta_w = 1``: ``m`` stays where it was."""
    p = torch.nn.Parameter(torch.zeros(numel))
    optimizer = DAmsGrad([p], k_dof=1.0, **PATHS[path])
    for _ in range(300):
        p.grad = torch.ones(numel)
        optimizer.step()
    m = optimizer.state[p]["exp_avg"].clone()
    assert (m > 0.9).all()
    p.grad = torch.full((numel,), 1e19)
    optimizer.step()
    assert torch.equal(optimizer.state[p]["exp_avg"], m)
    assert torch.isfinite(p).all()


@pytest.mark.parametrize("key", ["step", "t_weight"])
def test_a_loaded_count_of_one_element_in_a_vector_is_taken_as_a_scalar(path: str, key: str) -> None:
    """torch's Adam takes a ``step`` of shape ``(1,)``; so does DAmsGrad, and its ``t_weight`` too."""
    p = torch.nn.Parameter(torch.randn(5))
    optimizer = DAmsGrad([p], k_dof=1.0, beta3=0.99, **PATHS[path])
    p.grad = torch.randn(5)
    optimizer.step()
    saved = copy.deepcopy(optimizer.state_dict())
    reshaped = copy.deepcopy(saved)
    reshaped["state"][0][key] = reshaped["state"][0][key].reshape(1)
    runs = []
    for state_dict in (saved, reshaped):
        q = torch.nn.Parameter(p.detach().clone())
        loaded = DAmsGrad([q], k_dof=1.0, beta3=0.99, **PATHS[path])
        loaded.load_state_dict(state_dict)
        for _ in range(2):
            q.grad = torch.linspace(-1.0, 1.0, 5)
            loaded.step()
        runs.append([q.detach().clone(), *_state_tensors(loaded, [q])])
    assert runs[1][1].shape == () == runs[1][5].shape  # step and t_weight
    torch.testing.assert_close(runs[1], runs[0], rtol=0, atol=0)


@pytest.mark.parametrize(("k_dof", "dtype"), [(1e-40, torch.float32), (5e-324, torch.float64), (1e-33, torch.bfloat16)])
def test_a_k_dof_too_small_for_the_weights_dtype_is_refused_by_name(k_dof: float, dtype: torch.dtype) -> None:
    """An all-zero gradient gives ``w = (1 + k_dof) / k_dof``: infinite, or ``W`` overflowing later,
    for a ``k_dof`` this small; NaN parameters would follow."""
    with pytest.raises(ValueError, match=f"Invalid k_dof={k_dof!r}"):
        DAmsGrad([torch.zeros(3, dtype=dtype)], k_dof=k_dof)
    optimizer = DAmsGrad([p := torch.zeros(3, dtype=dtype)], k_dof=1.0)
    optimizer.param_groups[0]["k_dof"] = k_dof
    p.grad = torch.zeros(3, dtype=dtype)
    with pytest.raises(ValueError, match=f"param group 0: Invalid k_dof={k_dof!r}"):
        optimizer.step()
    assert not optimizer.state


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_the_smallest_k_dof_taken_trains_finitely_on_zero_gradients(path: str, dtype: torch.dtype) -> None:
    info = torch.finfo(dtype)
    k_dof = 2.0 / (info.max * info.eps)
    p = torch.zeros(3, dtype=dtype)
    optimizer = DAmsGrad([p], k_dof=k_dof, betas=(0.999, 0.999), **PATHS[path])
    for _ in range(50):
        p.grad = torch.zeros(3, dtype=dtype)
        optimizer.step()
    assert torch.isfinite(p).all() and math.isfinite(optimizer.state[p]["t_weight"].item())


def test_complex_parameters_are_refused_by_name_when_given() -> None:
    real, z = torch.zeros(2), torch.zeros(3, dtype=torch.complex64)
    with pytest.raises(ValueError, match=r"parameter 1 of param group 0 is torch\.complex64"):
        DAmsGrad([real, z])
    optimizer = DAmsGrad([real])
    with pytest.raises(ValueError, match=r"parameter 0 of param group 1 is torch\.complex64"):
        optimizer.add_param_group(dict(params=[z]))
    assert len(optimizer.param_groups) == 1
    optimizer.param_groups[0]["params"].append(z)  # put in place by hand: refused at the step, before anything changes
    real.grad, z.grad = torch.ones(2), torch.ones(3, dtype=torch.complex64)
    with pytest.raises(RuntimeError, match="complex"):
        optimizer.step()
    assert not optimizer.state
