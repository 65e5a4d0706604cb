"""Properties that hold for any shapes, hyperparameters in their valid ranges and gradient sequences
(with zeros, outliers and non-finite values), searched by hypothesis.

The example counts come from the profile tests/conftest.py loads: ``ci`` by default (a few seeded
examples per test); a longer search::

    HYPOTHESIS_PROFILE=long OMP_NUM_THREADS=1 python -m pytest -q tests/optim/test_properties.py
"""

from __future__ import annotations

import io
import math
from typing import Any

import numpy as np
import torch
from conftest import PATHS, TORCH_PATHS
from hypothesis import given
from hypothesis import strategies as st
from reference import ReferenceDAmsGrad

from sb3_damsgrad import DAmsGrad

SHAPES = st.lists(st.lists(st.integers(1, 5), min_size=1, max_size=3).map(tuple), min_size=1, max_size=3)
KINDS = st.sampled_from(["normal", "normal", "zeros", "outlier"])


@st.composite
def hyperparameters(draw: st.DrawFn, k_dof: bool = True) -> dict[str, Any]:
    beta2 = draw(st.floats(0.5, 0.9999))
    return dict(
        lr=draw(st.floats(1e-4, 1e-1)),
        betas=(draw(st.floats(0.0, 0.99)), beta2),
        beta3=draw(st.floats(0.0, 1.0)),
        eps=draw(st.floats(1e-8, 1e-3)),
        weight_decay=draw(st.sampled_from([0.0, 0.0, 1e-3, 0.1])),
        k_dof=draw(st.one_of(st.just(math.inf), st.floats(0.5, 10.0))) if k_dof else math.inf,
    )


@st.composite
def gradient_sequences(draw: st.DrawFn, shapes: list[tuple[int, ...]]) -> list[list[np.ndarray]]:
    """Per step, per tensor: normal draws, all zeros, or normal draws with one outlier 10^4 times larger."""
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    steps = draw(st.lists(st.lists(KINDS, min_size=len(shapes), max_size=len(shapes)), min_size=1, max_size=10))
    stream = []
    for kinds in steps:
        grads = []
        for shape, kind in zip(shapes, kinds):
            g = np.zeros(shape) if kind == "zeros" else rng.normal(0.2, 1.0, size=shape)
            if kind == "outlier":
                g.flat[rng.integers(g.size)] *= 1e4
            grads.append(g)
        stream.append(grads)
    return stream


def _train(optimizer: torch.optim.Optimizer, params: list[torch.Tensor], stream: list[list[np.ndarray]]) -> None:
    for grads in stream:
        for p, g in zip(params, grads):
            p.grad = torch.as_tensor(g, dtype=p.dtype)
        optimizer.step()


def _same_state(a: torch.optim.Optimizer, b: torch.optim.Optimizer, pa: list[torch.Tensor], pb: list[torch.Tensor]) -> None:
    for p, q in zip(pa, pb):
        assert torch.equal(p, q)
        for key, value in a.state[p].items():
            assert torch.equal(value, b.state[q][key]), key


@given(data=st.data(), shapes=SHAPES, kwargs=hyperparameters())
def test_every_path_follows_the_reference(data: st.DataObject, shapes: list[tuple[int, ...]], kwargs: dict[str, Any]) -> None:
    stream = data.draw(gradient_sequences(shapes))
    init = [np.random.default_rng(i).normal(size=s) for i, s in enumerate(shapes)]
    reference = ReferenceDAmsGrad(init, **kwargs)
    for grads in stream:
        reference.step(grads)
    for path in sorted(PATHS):
        params = [torch.tensor(x) for x in init]
        _train(DAmsGrad(params, **kwargs, **PATHS[path]), params, stream)
        for p, want in zip(params, reference.params):
            np.testing.assert_allclose(p.numpy(), want, rtol=1e-7, atol=1e-9, err_msg=path)


@given(data=st.data(), shapes=SHAPES, kwargs=hyperparameters(), path=st.sampled_from(sorted(PATHS)))
def test_a_save_at_any_step_resumes_bit_exact(
    data: st.DataObject, shapes: list[tuple[int, ...]], kwargs: dict[str, Any], path: str
) -> None:
    stream = data.draw(gradient_sequences(shapes))
    cut = data.draw(st.integers(0, len(stream)))
    init = [torch.randn(s) for s in shapes]
    straight = [p.clone() for p in init]
    optimizer = DAmsGrad(straight, **kwargs, **PATHS[path])
    _train(optimizer, straight, stream)
    first = [p.clone() for p in init]
    before = DAmsGrad(first, **kwargs, **PATHS[path])
    _train(before, first, stream[:cut])
    buffer = io.BytesIO()
    torch.save({"params": first, "optimizer": before.state_dict()}, buffer)
    buffer.seek(0)
    saved = torch.load(buffer, weights_only=True)
    resumed = [p.clone() for p in saved["params"]]
    after = DAmsGrad(resumed, **PATHS[path])  # the hyperparameters come from the save
    after.load_state_dict(saved["optimizer"])
    _train(after, resumed, stream[cut:])
    _same_state(optimizer, after, straight, resumed)


@given(data=st.data(), shapes=SHAPES, kwargs=hyperparameters(k_dof=False), path=st.sampled_from(sorted(PATHS)))
def test_beta3_at_most_beta2_is_torch_adam(
    data: st.DataObject, shapes: list[tuple[int, ...]], kwargs: dict[str, Any], path: str
) -> None:
    kwargs["beta3"] = data.draw(st.floats(0.0, kwargs["betas"][1]))
    _equals_torch(data, shapes, kwargs, path, amsgrad=False)


@given(data=st.data(), shapes=SHAPES, kwargs=hyperparameters(k_dof=False), path=st.sampled_from(sorted(PATHS)))
def test_beta3_one_is_torch_amsgrad(
    data: st.DataObject, shapes: list[tuple[int, ...]], kwargs: dict[str, Any], path: str
) -> None:
    kwargs["beta3"] = 1.0
    _equals_torch(data, shapes, kwargs, path, amsgrad=True)


def _equals_torch(
    data: st.DataObject, shapes: list[tuple[int, ...]], kwargs: dict[str, Any], path: str, amsgrad: bool
) -> None:
    stream = data.draw(gradient_sequences(shapes))
    ours = [torch.randn(s) for s in shapes]
    theirs = [p.clone() for p in ours]
    adam_kwargs = {key: kwargs[key] for key in ("lr", "betas", "eps", "weight_decay")}
    optimizer = DAmsGrad(ours, **kwargs, **PATHS[path])
    adam = torch.optim.Adam(theirs, amsgrad=amsgrad, **adam_kwargs, **TORCH_PATHS[path])
    _train(optimizer, ours, stream)
    _train(adam, theirs, stream)
    for p, q in zip(ours, theirs):
        assert torch.equal(p, q)
        assert torch.equal(optimizer.state[p]["exp_avg"], adam.state[q]["exp_avg"])
        expected = adam.state[q]["max_exp_avg_sq"] if amsgrad else adam.state[q]["exp_avg_sq"]
        assert torch.equal(optimizer.state[p]["max_exp_avg_sq"], expected)


@given(
    data=st.data(),
    shapes=SHAPES,
    kwargs=hyperparameters(),
    path=st.sampled_from(sorted(PATHS)),
    bad=st.sampled_from([math.nan, math.inf, -math.inf]),
)
def test_a_non_finite_element_stays_put_or_its_step_is_skipped(
    data: st.DataObject, shapes: list[tuple[int, ...]], kwargs: dict[str, Any], path: str, bad: float
) -> None:
    stream = data.draw(gradient_sequences(shapes))
    step, tensor = data.draw(st.integers(0, len(stream) - 1)), data.draw(st.integers(0, len(shapes) - 1))
    element = data.draw(st.integers(0, math.prod(shapes[tensor]) - 1))
    poisoned = [[g.copy() for g in grads] for grads in stream]
    poisoned[step][tensor].flat[element] = bad
    init = [torch.randn(s, dtype=torch.float64) for s in shapes]
    # by default: every other element stays finite
    params = [p.clone() for p in init]
    optimizer = DAmsGrad(params, **kwargs, **PATHS[path])
    _train(optimizer, params, poisoned)
    for i, p in enumerate(params):
        others = torch.ones(p.numel(), dtype=torch.bool)
        if i == tensor:
            others[element] = False
        for value in (p, optimizer.state[p]["exp_avg"], optimizer.state[p]["max_exp_avg_sq"]):
            assert torch.isfinite(value.reshape(-1)[others]).all()
        assert math.isfinite(optimizer.state[p]["t_weight"].item())
    # skip: as a run that never saw that step's gradients
    skipping = [p.clone() for p in init]
    optimizer = DAmsGrad(skipping, **kwargs, nonfinite="skip", **PATHS[path])
    _train(optimizer, skipping, poisoned)
    clean = [p.clone() for p in init]
    reference = DAmsGrad(clean, **kwargs, **PATHS[path])
    _train(reference, clean, stream[:step] + stream[step + 1 :])
    assert optimizer.skipped_steps == 1
    _same_state(optimizer, reference, skipping, clean)
