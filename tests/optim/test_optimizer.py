"""DAmsGrad against the paper's equations, torch.optim.Adam at its boundaries, and its own contract."""

from __future__ import annotations

import copy
import io
import math
import pickle
import re

import numpy as np
import pytest
import torch
from conftest import PATHS, TORCH_PATHS
from reference import ReferenceDAmsGrad

from sb3_damsgrad import PRESETS, AmsGrad, DAmsGrad, PlainAdam, TAdam, TAmsGrad, TdAmsGrad, preset
from sb3_damsgrad.optim import t_momentum
from sb3_damsgrad.optim.functional import IMPLEMENTATIONS

SHAPES = [(5, 3), (7,), (2, 3, 4), (1,)]


def gradient_stream(shapes: list[tuple[int, ...]], steps: int, seed: int) -> list[list[np.ndarray]]:
    """Non-stationary gradients: the scale jumps up, then down, and rare outliers appear."""
    rng = np.random.default_rng(seed)
    stream = []
    for t in range(steps):
        scale = 1.0 if t < steps // 3 else (20.0 if t < 2 * steps // 3 else 0.05)
        grads = []
        for shape in shapes:
            g = rng.normal(0.0, scale, size=shape) + 0.3 * scale
            outliers = rng.random(shape) < 0.03
            g[outliers] *= 50.0
            grads.append(g)
        stream.append(grads)
    return stream


def set_grads(params: list[torch.Tensor], grads: list[np.ndarray]) -> None:
    for p, g in zip(params, grads):
        p.grad = torch.as_tensor(g, dtype=p.dtype)


@pytest.mark.parametrize("k_dof", [math.inf, 1.0, 3.5])
@pytest.mark.parametrize("weight_decay", [0.0, 0.05])
def test_matches_reference_equations(path: str, k_dof: float, weight_decay: float, chunking: str) -> None:
    init = [np.random.default_rng(i).normal(size=s) for i, s in enumerate(SHAPES)]
    params = [torch.tensor(x, dtype=torch.float64) for x in init]
    first, second = params[:2], params[2:]
    group2 = dict(lr=3e-3, beta3=0.999, k_dof=2.0 if math.isinf(k_dof) else math.inf)
    optimizer = DAmsGrad(
        [dict(params=first), dict(params=second, **group2)],
        lr=1e-2, betas=(0.8, 0.99), beta3=0.9999, eps=1e-6, weight_decay=weight_decay, k_dof=k_dof, **PATHS[path],
        track_replacements=True,
    )  # fmt: skip
    ref1 = ReferenceDAmsGrad(init[:2], 1e-2, (0.8, 0.99), 0.9999, 1e-6, weight_decay, k_dof)
    ref2 = ReferenceDAmsGrad(init[2:], 3e-3, (0.8, 0.99), 0.999, 1e-6, weight_decay, group2["k_dof"])
    for t, grads in enumerate(gradient_stream(SHAPES, 90, seed=1)):
        if t == 45:  # SB3 changes group["lr"] between steps
            optimizer.param_groups[0]["lr"] = ref1.lr = 4e-3
        set_grads(params, grads)
        optimizer.step()
        ref1.step(grads[:2])
        ref2.step(grads[2:])
        if t % 30 == 29:
            rates = optimizer.group_replacement_rates()
            assert rates[0] == pytest.approx(ref1.replacement_rate(), abs=1e-12)
            assert rates[1] == pytest.approx(ref2.replacement_rate(), abs=1e-12)
    for p, expected in zip(params, ref1.params + ref2.params):
        np.testing.assert_allclose(p.numpy(), expected, rtol=1e-9, atol=1e-12)
    for p, m, v, v_max in zip(params, ref1.m + ref2.m, ref1.v + ref2.v, ref1.v_max + ref2.v_max):
        state = optimizer.state[p]
        np.testing.assert_allclose(state["exp_avg"].numpy(), m, rtol=1e-9, atol=1e-14)
        np.testing.assert_allclose(state["exp_avg_sq"].numpy(), v, rtol=1e-9)
        np.testing.assert_allclose(state["max_exp_avg_sq"].numpy(), v_max, rtol=1e-9)
        assert state["step"].item() == 90


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.bfloat16])
@pytest.mark.parametrize(("beta3", "amsgrad"), [("beta2", False), (0.3, False), (0.0, False), (1.0, True)])
def test_boundaries_reproduce_torch_adam(path: str, dtype: torch.dtype, beta3: float | str, amsgrad: bool) -> None:
    """beta3 <= beta2 is Adam, beta3 = 1 is AMSGrad: the same numbers as torch on the same path."""
    ours = [torch.randn(s, dtype=dtype) for s in SHAPES]
    theirs = [p.clone() for p in ours]
    # bfloat16 rounds 0.999 * v back to v, so v would never fall and Adam could not differ from AMSGrad
    beta2 = 0.99 if dtype == torch.bfloat16 else 0.999
    beta3 = beta2 if beta3 == "beta2" else beta3
    kwargs = dict(lr=1e-2, betas=(0.9, beta2), eps=1e-8, weight_decay=0.01)
    optimizer = DAmsGrad(ours, beta3=beta3, **kwargs, **PATHS[path], track_replacements=True)
    adam = torch.optim.Adam(theirs, amsgrad=amsgrad, **kwargs, **TORCH_PATHS[path])
    for grads in gradient_stream(SHAPES, 60, seed=2):
        set_grads(ours, grads)
        set_grads(theirs, grads)
        optimizer.step()
        adam.step()
    # torch's fused AMSGrad kernel rounds v_max to bfloat16 before its denominator, plain Adam does
    # not: there the two kernels differ by bfloat16 rounding; everywhere else the numbers are equal
    tolerance = {} if path == "fused" and dtype == torch.bfloat16 and not amsgrad else dict(rtol=0, atol=0)
    for a, b in zip(ours, theirs):
        torch.testing.assert_close(a, b, **tolerance)
        state, adam_state = optimizer.state[a], adam.state[b]
        torch.testing.assert_close(state["exp_avg"], adam_state["exp_avg"], **tolerance)
        expected_max = adam_state["max_exp_avg_sq"] if amsgrad else adam_state["exp_avg_sq"]
        torch.testing.assert_close(state["max_exp_avg_sq"], expected_max, **tolerance)
    if not amsgrad:  # at the Adam end v_t always replaces v_max
        assert optimizer.replacement_rate() == 1.0
    else:  # v fell below its maximum somewhere: the boundary was put to the test
        assert any(bool((optimizer.state[p]["max_exp_avg_sq"] > optimizer.state[p]["exp_avg_sq"]).any()) for p in ours)


def first_replacement_step(V: float, g2: float, beta2: float, beta3: float, horizon: int) -> int | None:
    """The paper's eq. damsgrad_anal: the smallest t with beta3^t V <= beta2^t V + (1 - beta2^t) g^2."""
    for t in range(1, horizon + 1):
        if beta3**t * V <= beta2**t * V + (1 - beta2**t) * g2:
            return t
    return None


@pytest.mark.parametrize(("beta3", "k_dof"), [(0.999, math.inf), (0.999, 1.0), (1.0, math.inf)])
def test_first_replacement_after_a_drop_follows_the_analysis(path: str, beta3: float, k_dof: float) -> None:
    beta2, big, small, warmup, horizon = 0.99, 3.0, 0.2, 2000, 6000
    param = torch.zeros(4, dtype=torch.float64)
    optimizer = DAmsGrad(
        [param], lr=1e-3, betas=(0.9, beta2), beta3=beta3, k_dof=k_dof, **PATHS[path], track_replacements=True
    )
    for _ in range(warmup):  # a constant gradient: v grows towards g^2 and replaces v_max every step
        param.grad = torch.full_like(param, big)
        optimizer.step()
    assert optimizer.replacement_rate() == 1.0
    V = optimizer.state[param]["max_exp_avg_sq"][0].item()
    expected = first_replacement_step(V, small**2, beta2, beta3, horizon)
    seen = None
    for t in range(1, horizon + 1):
        param.grad = torch.full_like(param, small)
        optimizer.step()
        rate = optimizer.replacement_rate()
        if rate > 0:
            seen = t
            assert rate == 1.0
            break
    assert seen == expected
    if beta3 == 1.0:
        assert seen is None
    else:
        assert expected is not None and 100 < expected < horizon


def train(optimizer: torch.optim.Optimizer, params: list[torch.Tensor], grads: list[list[np.ndarray]]) -> None:
    for g in grads:
        set_grads(params, g)
        optimizer.step()


@pytest.mark.parametrize("k_dof", [math.inf, 1.0])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float16, torch.bfloat16])
def test_save_and_resume_is_bit_exact(path: str, k_dof: float, dtype: torch.dtype, chunking: str) -> None:
    stream = gradient_stream(SHAPES, 40, seed=3)
    init = [torch.randn(s).to(dtype) for s in SHAPES]
    straight = [p.clone() for p in init]
    tracking = dict(track_replacements=True, track_every=3)  # counts on steps 0, 3, ...: 27 is the first after 25
    opt = DAmsGrad(straight, lr=1e-2, beta3=0.99, k_dof=k_dof, **PATHS[path], **tracking)
    train(opt, straight, stream[:25])
    opt.replacement_counts(reset=True)
    train(opt, straight, stream[25:])

    first = [p.clone() for p in init]
    opt1 = DAmsGrad(first, lr=1e-2, beta3=0.99, k_dof=k_dof, **PATHS[path], **tracking)
    train(opt1, first, stream[:25])
    buffer = io.BytesIO()
    torch.save({"params": first, "optimizer": opt1.state_dict()}, buffer)
    buffer.seek(0)
    saved = torch.load(buffer, weights_only=True)
    resumed = [p.clone() for p in saved["params"]]
    opt2 = DAmsGrad(resumed, lr=0.5, beta3=0.5, k_dof=7.0, **PATHS[path], **tracking)  # hyperparameters come from the save
    opt2.load_state_dict(saved["optimizer"])
    assert opt2.param_groups[0]["beta3"] == 0.99 and opt2.param_groups[0]["k_dof"] == k_dof
    train(opt2, resumed, stream[25:])
    counts = [[(c.replaced, c.total) for c in o.replacement_counts()] for o in (opt, opt2)]
    assert counts[0] == counts[1] and sum(total for _, total in counts[0]) == 5 * sum(map(math.prod, SHAPES))
    for a, b in zip(straight, resumed):
        assert torch.equal(a, b)
        for key in ("exp_avg", "exp_avg_sq", "max_exp_avg_sq", "t_weight", "step"):
            assert torch.equal(opt.state[a][key], opt2.state[b][key])


@pytest.mark.parametrize("amsgrad", [False, True])
def test_loads_a_torch_adam_state_dict(path: str, amsgrad: bool) -> None:
    stream = gradient_stream(SHAPES, 30, seed=4)
    params = [torch.randn(s, dtype=torch.float64) for s in SHAPES]
    adam = torch.optim.Adam(params, lr=1e-2, amsgrad=amsgrad, fused=True)
    train(adam, params, stream[:20])
    mirror = [p.clone() for p in params]
    adam_mirror = torch.optim.Adam(mirror, lr=1e-2, amsgrad=True)
    adam_mirror.load_state_dict(copy.deepcopy(adam.state_dict()))  # a state dict shares adam's tensors
    adam_mirror.param_groups[0]["amsgrad"] = True  # torch's load takes the saved group's amsgrad

    optimizer = DAmsGrad(params, lr=1.0, beta3=1.0, k_dof=math.inf, **PATHS[path])
    optimizer.load_state_dict(adam.state_dict())
    group = optimizer.param_groups[0]
    assert group["lr"] == 1e-2 and group["beta3"] == 1.0 and group["k_dof"] == math.inf
    assert "amsgrad" not in group
    assert optimizer._steps_taken == 20  # Adam saves no count of steps: it is the largest step
    for p in params:
        state, adam_state = optimizer.state[p], adam.state[p]
        assert torch.equal(state["exp_avg"], adam_state["exp_avg"])
        expected_max = adam_state["max_exp_avg_sq"] if amsgrad else adam_state["exp_avg_sq"]
        assert torch.equal(state["max_exp_avg_sq"], expected_max)
        assert state["step"].item() == 20
    # with beta3 = 1 the continuation is AMSGrad from the same moments
    if not amsgrad:
        for p in mirror:
            adam_mirror.state[p]["max_exp_avg_sq"] = adam_mirror.state[p]["exp_avg_sq"].clone()
    train(optimizer, params, stream[20:])
    train(adam_mirror, mirror, stream[20:])
    for a, b in zip(params, mirror):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-14)


def test_default_path_is_fused_on_cpu_and_matches_the_others() -> None:
    results = []
    for kwargs in [{}, *PATHS.values()]:
        params = [torch.ones(3, dtype=torch.float64)]
        opt = DAmsGrad(params, lr=0.1, k_dof=1.0, **kwargs)
        for g in gradient_stream([(3,)], 10, seed=5):
            set_grads(params, g)
            opt.step()
        results.append(params[0])
    assert DAmsGrad([torch.zeros(1, requires_grad=True)]).implementation() == "fused"
    assert DAmsGrad([torch.zeros(1, requires_grad=True)], fused=False).implementation() == "foreach"
    assert DAmsGrad([torch.zeros(1, requires_grad=True)], foreach=False).implementation() == "single_tensor"
    for r in results[1:]:
        torch.testing.assert_close(r, results[0], rtol=1e-12, atol=1e-14)


def test_parameters_without_grad_stay_and_closure_returns_loss(path: str) -> None:
    moving, frozen = torch.ones(3, requires_grad=True), torch.ones(2, requires_grad=True)
    optimizer = DAmsGrad([moving, frozen], lr=0.1, **PATHS[path], track_replacements=True)

    def closure() -> torch.Tensor:
        optimizer.zero_grad()
        loss = (moving**2).sum()
        loss.backward()
        return loss

    assert optimizer.step(closure).item() == pytest.approx(3.0)
    assert torch.equal(frozen, torch.ones(2))
    assert frozen not in optimizer.state or not optimizer.state[frozen]
    assert (moving < 1).all()
    counts = optimizer.replacement_counts()
    assert [(c.replaced, c.total) for c in counts] == [(3, 3)]


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        (dict(lr=-1e-3), "lr"),
        (dict(eps=-1.0), "eps"),
        (dict(betas=(1.0, 0.999)), "betas"),
        (dict(betas=(0.9, -0.1)), "betas"),
        (dict(betas=(0.9,)), "betas"),
        (dict(betas=0.9), "betas"),
        (dict(beta3=1.5), "beta3"),
        (dict(beta3=-0.1), "beta3"),
        (dict(beta3=math.nan), "beta3"),
        (dict(k_dof=0.0), "k_dof"),
        (dict(k_dof=-1.0), "k_dof"),
        (dict(k_dof=math.nan), "k_dof"),
        (dict(weight_decay=-0.1), "weight_decay"),
        (dict(lr=math.nan), "lr"),
        (dict(lr=math.inf), "lr"),
        (dict(eps=math.inf), "eps"),
        (dict(weight_decay=math.inf), "weight_decay"),
        (dict(lr=torch.tensor(True)), "lr"),
        (dict(lr=torch.tensor(1)), "lr"),
        (dict(lr=torch.tensor([1e-3, 1e-3])), "lr"),
        (dict(compiled="yes"), "compiled"),
        (dict(compiled=None), "compiled"),
    ],
)
def test_bad_hyperparameters_raise_value_error_naming_them(kwargs: dict, name: str) -> None:
    with pytest.raises(ValueError, match=name):
        DAmsGrad([torch.zeros(2, requires_grad=True)], **kwargs)
    for cls in PRESETS.values():  # the Adam presets read beta2 from betas before DAmsGrad checks it
        with pytest.raises(ValueError, match=name):
            cls([torch.zeros(2, requires_grad=True)], **kwargs)
    with pytest.raises(ValueError, match=name):  # the same checks hold for a param group of its own
        DAmsGrad(
            [dict(params=[torch.zeros(1, requires_grad=True)]), dict(params=[torch.zeros(1, requires_grad=True)], **kwargs)]
        )


@pytest.mark.parametrize(
    "kwargs", [dict(eps=0.0), dict(lr=0.0), dict(weight_decay=0.0), dict(beta3=0.0), dict(beta3=1.0), dict(betas=(0.0, 0.0))]
)
def test_the_ends_of_each_range_are_accepted(path: str, kwargs: dict) -> None:
    """The checks are those of torch's Adam (eps, lr, weight_decay >= 0, betas in [0, 1)) plus beta3
    in [0, 1]: their ends train, as with torch."""
    p = torch.ones(3, requires_grad=True)
    optimizer = DAmsGrad([p], **{"lr": 0.1, **kwargs}, **PATHS[path])
    p.grad = torch.tensor([1.0, -2.0, 0.5])
    optimizer.step()
    assert torch.isfinite(p).all()


def test_sparse_gradient_fails_before_anything_changes(path: str) -> None:
    dense, sparse = torch.ones(3, requires_grad=True), torch.ones(4, requires_grad=True)
    optimizer = DAmsGrad([dict(params=[dense]), dict(params=[sparse])], lr=0.1, **PATHS[path])
    dense.grad = torch.ones(3)
    sparse.grad = torch.ones(4).to_sparse()
    with pytest.raises(RuntimeError, match="sparse"):
        optimizer.step()
    assert torch.equal(dense, torch.ones(3)) and not optimizer.state


def test_fused_refuses_what_the_kernel_cannot_take() -> None:
    with pytest.raises(RuntimeError, match="fused"):
        DAmsGrad([torch.zeros(2, dtype=torch.int64)], fused=True)
    with pytest.raises(ValueError, match="foreach"):
        DAmsGrad([torch.zeros(2, requires_grad=True)], foreach=True, fused=True)


def test_presets_by_class_and_name() -> None:
    expected = {
        "adam": (PlainAdam, 0.999, math.inf),
        "amsgrad": (AmsGrad, 1.0, math.inf),
        "d-amsgrad": (DAmsGrad, 0.99999, math.inf),
        "t-adam": (TAdam, 0.999, 1.0),
        "t-amsgrad": (TAmsGrad, 1.0, 1.0),
        "td-amsgrad": (TdAmsGrad, 0.99999, 1.0),
    }
    assert set(PRESETS) == set(expected)
    for name, (cls, beta3, k_dof) in expected.items():
        assert preset(name) is cls and preset(name.upper().replace("-", "_")) is cls
        group = cls([torch.zeros(1, requires_grad=True)], lr=3e-4).param_groups[0]
        assert (group["beta3"], group["k_dof"], group["lr"]) == (beta3, k_dof, 3e-4)
    # "t-Adam is beta3 = beta2" holds whatever betas are given; explicit arguments win
    assert TAdam([torch.zeros(1, requires_grad=True)], betas=(0.9, 0.99)).param_groups[0]["beta3"] == 0.99
    assert TdAmsGrad([torch.zeros(1, requires_grad=True)], beta3=0.9, k_dof=2).param_groups[0]["k_dof"] == 2.0
    for name in ("sgd", 3, None):
        with pytest.raises(ValueError, match=f"name={name!r}"):
            preset(name)  # type: ignore[arg-type]


def test_replacement_counting_is_off_until_switched_on() -> None:
    p = torch.zeros(3, requires_grad=True)
    optimizer = DAmsGrad([p])
    p.grad = torch.ones(3)
    optimizer.step()
    with pytest.raises(RuntimeError, match="track_replacements"):
        optimizer.replacement_rate()
    optimizer.track_replacements = True
    optimizer.step()
    assert optimizer.replacement_rate() == 1.0  # only the tracked step counts
    assert math.isnan(optimizer.replacement_rate())
    for flag in ("no", 1, None):  # "no" would count as true
        with pytest.raises(ValueError, match=f"track_replacements={flag!r}"):
            optimizer.track_replacements = flag  # type: ignore[assignment]
        with pytest.raises(ValueError, match="track_replacements"):
            DAmsGrad([p], track_replacements=flag)  # type: ignore[arg-type]
    assert optimizer.track_replacements is True
    optimizer.track_replacements = np.bool_(False)  # type: ignore[assignment]
    assert optimizer.track_replacements is False


def test_mixed_devices_and_dtypes_in_one_group(path: str) -> None:
    """A group holding float32 and float64 tensors is split by dtype, as torch's own Adam does."""
    params = [torch.ones(3, dtype=torch.float32), torch.ones(2, dtype=torch.float64)]
    twins = [p.clone() for p in params]
    optimizer = DAmsGrad(params, lr=0.1, beta3=0.99, k_dof=1.0, **PATHS[path], track_replacements=True)
    singles = [DAmsGrad([t], lr=0.1, beta3=0.99, k_dof=1.0, **PATHS[path]) for t in twins]
    for grads in gradient_stream([(3,), (2,)], 20, seed=6):
        set_grads(params, grads)
        set_grads(twins, grads)
        optimizer.step()
        for opt in singles:
            opt.step()
    for a, b in zip(params, twins):
        assert torch.equal(a, b)
    assert [c.total for c in optimizer.replacement_counts()] == [60, 40]


def test_track_every_counts_only_those_steps() -> None:
    p = torch.zeros(4, requires_grad=True)
    optimizer = DAmsGrad([p], beta3=0.5, track_replacements=True, track_every=3)
    for _ in range(7):  # steps 0, 3 and 6 are counted
        p.grad = torch.ones(4)
        optimizer.step()
    assert [(c.replaced, c.total) for c in optimizer.replacement_counts()] == [(12, 12)]
    with pytest.raises(ValueError, match="track_every"):
        DAmsGrad([p], track_every=0)


@pytest.mark.parametrize("flush", [False, True])
def test_t_momentum_leaves_the_callers_denormal_setting_alone(flush: bool) -> None:
    tiny = torch.tensor(1e-40)
    torch.set_flush_denormal(flush)
    try:
        p = torch.zeros(3, requires_grad=True)
        optimizer = DAmsGrad([p], k_dof=1.0)
        for _ in range(3):
            p.grad = torch.tensor([0.0, 1e-3, -1e-3])
            optimizer.step()
        assert (float(tiny * 1.0) == 0.0) == flush
    finally:
        torch.set_flush_denormal(False)


def test_gradients_may_come_and_go_and_groups_be_added_without_tracking(path: str) -> None:
    """Tensors with different step counts then share a step (the fused path groups them by count)."""
    a, b = torch.zeros(3, dtype=torch.float64), torch.zeros(2, dtype=torch.float64)
    optimizer = DAmsGrad([a, b], lr=0.1, k_dof=1.0, **PATHS[path])
    twin_a, twin_b = a.clone(), b.clone()
    twins = [DAmsGrad([t], lr=0.1, k_dof=1.0, **PATHS[path]) for t in (twin_a, twin_b)]
    generator = torch.Generator().manual_seed(3)
    for step in range(6):
        grad_a, grad_b = torch.randn(3, generator=generator, dtype=torch.float64), torch.randn(2, dtype=torch.float64)
        a.grad, twin_a.grad = grad_a, grad_a.clone()
        b.grad = twin_b.grad = None if step in (1, 2) else grad_b
        optimizer.step()
        twins[0].step()
        if b.grad is not None:
            twins[1].step()
        if step == 3:
            optimizer.add_param_group(dict(params=[torch.zeros(1, requires_grad=True)]))
    assert optimizer.state[b]["step"].item() == 4
    torch.testing.assert_close(a, twin_a, rtol=1e-14, atol=0)
    torch.testing.assert_close(b, twin_b, rtol=1e-14, atol=0)


def test_half_precision_t_momentum_agrees_on_every_path(path: str) -> None:
    """k_dof * numel overflows float16 (40000 > 65504 / 2): the t-weight is computed in float32.

    (eps = 1e-4: the default 1e-8 is 0 in float16, as it is for torch's Adam.)
    """
    p = torch.zeros(40000, dtype=torch.float16)
    reference = torch.zeros(40000, dtype=torch.float32)
    optimizer = DAmsGrad([p], lr=1e-2, eps=1e-4, k_dof=1.0, **PATHS[path])
    full = DAmsGrad([reference], lr=1e-2, eps=1e-4, k_dof=1.0, foreach=False)
    generator = torch.Generator().manual_seed(0)
    for _ in range(5):
        grad = torch.randn(40000, generator=generator)
        p.grad, reference.grad = grad.half(), grad.half().float()
        optimizer.step()
        full.step()
    torch.testing.assert_close(optimizer.state[p]["exp_avg"].float(), full.state[reference]["exp_avg"], rtol=0, atol=2e-3)
    torch.testing.assert_close(p.float(), reference, rtol=0, atol=2e-4)  # |p| ~ 1e-2 after 5 steps
    torch.testing.assert_close(optimizer.state[p]["t_weight"].float(), full.state[reference]["t_weight"], rtol=1e-2, atol=0)


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_half_precision_reduction_adds_eps_in_float32(path: str, dtype: torch.dtype, chunking: str) -> None:
    """The default eps = 1e-8 is 0 in float16: the t-momentum's ``(g - m)^2 / (v + eps)`` must take it
    in float32, or an element with ``g = m = v = 0`` gives 0 / 0 and turns the whole tensor's ``m`` to
    NaN (the tensors reduced through the scratch buffers, above 4096 elements, take that route)."""
    n = 6000
    p = torch.zeros(n, dtype=dtype)
    reference = torch.zeros(n, dtype=torch.float32)
    optimizer = DAmsGrad([p], lr=1e-2, k_dof=1.0, **PATHS[path])
    full = DAmsGrad([reference], lr=1e-2, k_dof=1.0, foreach=False)
    generator = torch.Generator().manual_seed(0)
    for _ in range(3):
        grad = torch.randn(n, generator=generator)
        grad[:10] = 0.0
        p.grad, reference.grad = grad.to(dtype), grad.to(dtype).float()
        optimizer.step()
        full.step()
    torch.testing.assert_close(optimizer.state[p]["t_weight"].float(), full.state[reference]["t_weight"], rtol=1e-2, atol=0)
    torch.testing.assert_close(optimizer.state[p]["exp_avg"].float(), full.state[reference]["exp_avg"], rtol=0, atol=1e-2)


def test_cleared_or_replaced_state_and_a_changed_path_take_effect(path: str, monkeypatch: pytest.MonkeyPatch) -> None:
    p = torch.zeros(3)
    optimizer = DAmsGrad([p], lr=0.1, **PATHS[path])
    for _ in range(3):
        p.grad = torch.ones(3)
        optimizer.step()
    optimizer.state.clear()  # as a user resets the moments
    p.grad = torch.ones(3)
    optimizer.step()
    assert optimizer.state[p]["step"].item() == 1
    torch.testing.assert_close(optimizer.state[p]["exp_avg"], torch.full((3,), 0.1))
    optimizer.state[p]["exp_avg"] = torch.zeros(3)
    optimizer.step()
    torch.testing.assert_close(optimizer.state[p]["exp_avg"], torch.full((3,), 0.1))

    called = []

    def recording(name: str):
        function = IMPLEMENTATIONS[name]
        return lambda *args, **kwargs: (called.append(name), function(*args, **kwargs))

    for name in list(IMPLEMENTATIONS):
        monkeypatch.setitem(IMPLEMENTATIONS, name, recording(name))
    other = "single_tensor" if path != "single_tensor" else "foreach"
    optimizer.param_groups[0].update(PATHS[other])
    optimizer.step()
    assert called == [other] and optimizer.implementation() == other


@pytest.mark.parametrize(
    "replaced", [("exp_avg",), ("exp_avg_sq",), ("max_exp_avg_sq",), ("step",), ("t_weight",), ("exp_avg", "exp_avg_sq")]
)
def test_replaced_moments_reach_the_t_momentum_reduction(path: str, chunking: str, replaced: tuple[str, ...]) -> None:
    """The buckets keep the state tensors (and views of them) between steps: each state tensor a
    user replaces, alone or with others, must be the one stepped next, as after loading the same
    state into a fresh optimizer."""
    p = torch.zeros(12, dtype=torch.float64)
    hyperparameters = dict(lr=0.1, beta3=0.99, k_dof=1.0)
    optimizer = DAmsGrad([p], **hyperparameters, **PATHS[path])
    generator = torch.Generator().manual_seed(0)
    for _ in range(3):
        p.grad = torch.randn(12, dtype=torch.float64, generator=generator)
        optimizer.step()
    values = {"exp_avg": 5.0, "exp_avg_sq": 0.5, "max_exp_avg_sq": 4.0, "step": 10.0, "t_weight": 3.0}
    for key in replaced:
        optimizer.state[p][key] = torch.full_like(optimizer.state[p][key], values[key])
    q = p.detach().clone()
    reference = DAmsGrad([q], **hyperparameters, **PATHS[path])
    reference.load_state_dict(copy.deepcopy(optimizer.state_dict()))  # torch's load keeps tensors it need not cast
    for _ in range(2):
        grad = torch.randn(12, dtype=torch.float64, generator=generator)
        p.grad, q.grad = grad.clone(), grad.clone()
        optimizer.step()
        reference.step()
    assert torch.equal(p, q)
    assert torch.equal(optimizer.state[p]["t_weight"], reference.state[q]["t_weight"])


def test_a_refused_param_group_is_not_added() -> None:
    optimizer = DAmsGrad([torch.zeros(2, requires_grad=True)], fused=True)
    with pytest.raises(RuntimeError, match="fused"):
        optimizer.add_param_group(dict(params=[torch.zeros(2, dtype=torch.int64)]))
    with pytest.raises(ValueError, match="foreach"):
        optimizer.add_param_group(dict(params=[torch.zeros(2, requires_grad=True)], foreach=True))
    with pytest.raises(ValueError, match="beta3"):
        optimizer.add_param_group(dict(params=[torch.zeros(2, requires_grad=True)], beta3=2.0))
    with pytest.raises(ValueError, match="k_dof=3e"):  # k_dof * numel overflows float32: refused when given
        optimizer.add_param_group(dict(params=[torch.zeros(2, requires_grad=True)], k_dof=3e38))
    with pytest.raises(ValueError, match="k_dof=3e"):
        DAmsGrad([torch.zeros(2, requires_grad=True)], k_dof=3e38)
    assert len(optimizer.param_groups) == 1
    optimizer.add_param_group(dict(params=(torch.zeros(2, requires_grad=True) for _ in range(2)), fused=False))
    assert len(optimizer.param_groups[1]["params"]) == 2


def _with(state_dict: dict, **group: object) -> dict:
    return {**state_dict, "param_groups": [{**state_dict["param_groups"][0], **group}]}


def _with_state(state_dict: dict, **state: object) -> dict:
    return {**state_dict, "state": {0: {**state_dict["state"][0], **state}}}


def _trained(optimizer_class: type[torch.optim.Optimizer], **kwargs) -> tuple[torch.Tensor, torch.optim.Optimizer]:
    p = torch.zeros(3, requires_grad=True)
    optimizer = optimizer_class([p], lr=0.1, **kwargs)
    for _ in range(2):
        p.grad = torch.arange(3.0)
        optimizer.step()
    return p, optimizer


@pytest.mark.parametrize(
    ("make", "match"),
    [
        (lambda: _trained(torch.optim.SGD, momentum=0.9)[1].state_dict(), "lacks"),
        (lambda: _trained(torch.optim.Adam, maximize=True)[1].state_dict(), "maximize"),
        (lambda: _trained(torch.optim.AdamW, weight_decay=0.5)[1].state_dict(), "decoupled"),
        (lambda: _trained(torch.optim.NAdam)[1].state_dict(), "neither beta3 nor amsgrad"),
        (lambda: _trained(torch.optim.RAdam)[1].state_dict(), "neither beta3 nor amsgrad"),
        (lambda: _with(_trained(DAmsGrad)[1].state_dict(), beta3=2.0), "beta3"),
        (lambda: {**_trained(DAmsGrad)[1].state_dict(), "state": {0: {"step": torch.tensor(2.0)}}}, "lacks"),
        # what a hand-edited or corrupted file may hold, each refused by name before anything is loaded
        (lambda: {**_trained(DAmsGrad)[1].state_dict(), "state": {0: 5}}, "state for parameter 0 .* int, not a dict"),
        (lambda: {**_trained(DAmsGrad)[1].state_dict(), "state": {0: 0}}, "state for parameter 0 .* int, not a dict"),
        (lambda: {**_trained(DAmsGrad)[1].state_dict(), "state": {0: []}}, "state for parameter 0 .* list, not a dict"),
        (lambda: _with_state(_trained(DAmsGrad)[1].state_dict(), exp_avg=[0.0] * 3), "exp_avg .* list, not a tensor"),
        (lambda: _with_state(_trained(DAmsGrad)[1].state_dict(), step=torch.tensor(math.nan)), "step .* finite"),
        (lambda: _with_state(_trained(DAmsGrad)[1].state_dict(), step=torch.tensor(-5.0)), "step .* >= 0"),
        (lambda: _with_state(_trained(DAmsGrad)[1].state_dict(), step=torch.tensor([2.0, 2.0])), "step .* one finite"),
        (lambda: _with_state(_trained(DAmsGrad)[1].state_dict(), step="2"), "step"),
        (lambda: _with_state(_trained(DAmsGrad)[1].state_dict(), t_weight=9.0), "t_weight"),
        (lambda: _with_state(_trained(DAmsGrad)[1].state_dict(), t_weight=torch.ones(3)), "t_weight"),
        (lambda: _with_state(_trained(DAmsGrad)[1].state_dict(), t_weight=torch.tensor(math.nan)), "t_weight"),
        (lambda: {**_trained(DAmsGrad)[1].state_dict(), "steps_taken": -1}, "steps_taken"),
        (lambda: {**_trained(DAmsGrad)[1].state_dict(), "steps_taken": 2.5}, "steps_taken"),
    ],
)
def test_a_refused_state_dict_changes_nothing(make, match: str) -> None:
    p, optimizer = _trained(DAmsGrad, beta3=0.99, track_replacements=True)
    before = copy.deepcopy(optimizer.state_dict())
    with pytest.raises((ValueError, RuntimeError), match=match):
        optimizer.load_state_dict(make())
    after = optimizer.state_dict()
    assert after["param_groups"] == before["param_groups"]
    assert all(torch.equal(after["state"][0][k], before["state"][0][k]) for k in before["state"][0])
    p.grad = torch.ones(3)
    optimizer.step()  # and it still steps
    # an AdamW without weight decay is Adam, and loads
    adam_w = _trained(torch.optim.AdamW, weight_decay=0.0)[1]
    DAmsGrad([torch.zeros(3, requires_grad=True)]).load_state_dict(adam_w.state_dict())


def test_a_resumed_run_counts_on_the_steps_taken_not_on_a_parameters_step(path: str) -> None:
    """A parameter without a gradient is not stepped, but the step is taken: the state dict's
    steps_taken, not the largest step, is where the resumed run's track_every picks up."""
    tracked, idle = torch.zeros(4), torch.zeros(3)
    optimizer = DAmsGrad([tracked, idle], beta3=0.5, **PATHS[path], track_replacements=True, track_every=3)
    for step in range(5):  # idle has a gradient from step 3 on: its step is 2, the steps taken 5
        tracked.grad = torch.ones(4)
        idle.grad = torch.ones(3) if step >= 3 else None
        optimizer.step()
    saved = optimizer.state_dict()
    assert saved["steps_taken"] == 5 and max(s["step"].item() for s in saved["state"].values()) == 5
    saved["state"][0]["step"] = saved["state"][0]["step"].clone().fill_(3.0)  # the largest step is now 3, not 5
    resumed = DAmsGrad([tracked.clone(), idle.clone()], **PATHS[path], track_replacements=True, track_every=3)
    resumed.load_state_dict(saved)
    assert resumed._steps_taken == 5
    params = resumed.param_groups[0]["params"]
    counted = []
    for _ in range(2):  # steps 5 and 6: only 6 is counted (from the largest step, 3 would be, and 4 not)
        for p in params:
            p.grad = torch.ones_like(p)
        resumed.step()
        counted.append(sum(c.total for c in resumed.replacement_counts()))
    assert counted == [0, 4 + 3]


def test_counts_survive_loading_and_copies_keep_counting(path: str) -> None:
    p = torch.zeros(4, requires_grad=True)
    optimizer = DAmsGrad([p], beta3=0.5, **PATHS[path], track_replacements=True, track_every=2)
    for _ in range(3):  # steps 0 and 2 are counted
        p.grad = torch.ones(4)
        optimizer.step()
    optimizer.load_state_dict(optimizer.state_dict())
    p.grad = torch.ones(4)
    optimizer.step()  # step 3: not counted
    optimizer.step()  # step 4: counted
    assert [(c.replaced, c.total) for c in optimizer.replacement_counts()] == [(12, 12)]
    twin = copy.deepcopy(optimizer)
    assert (twin.track_replacements, twin.track_every, twin._steps_taken) == (True, 2, 5)


def test_memory_layouts_the_fused_kernel_cannot_walk(chunking: str) -> None:
    """torch's fused kernel pairs elements in memory order: a parameter with gaps is refused (and the
    default steps it with foreach), a gradient laid out otherwise than its parameter is copied first."""
    gappy = torch.zeros(6, 8, dtype=torch.float64)[:, ::2]
    with pytest.raises(RuntimeError, match="gaps"):
        DAmsGrad([gappy], fused=True)
    assert DAmsGrad([gappy]).implementation() == "foreach"
    params = {name: torch.randn(6, 4, dtype=torch.float64, generator=torch.Generator().manual_seed(1)).t() for name in PATHS}
    optimizers = {name: DAmsGrad([p], lr=0.1, beta3=0.99, k_dof=1.0, **PATHS[name]) for name, p in params.items()}
    generator = torch.Generator().manual_seed(2)
    for _ in range(4):
        grad = torch.randn(4, 6, dtype=torch.float64, generator=generator)  # contiguous, the parameter is not
        for name, p in params.items():
            p.grad = grad.clone()
            optimizers[name].step()
    for name in ("foreach", "fused"):
        torch.testing.assert_close(params[name], params["single_tensor"], rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("outlier", [1e4, 1e8])
@pytest.mark.parametrize(("dtype", "tolerance"), [(torch.float32, 1e-6), (torch.bfloat16, 0.03)])
def test_an_outlier_costs_every_path_the_same_precision(
    path: str, dtype: torch.dtype, tolerance: float, outlier: float, chunking: str
) -> None:
    """After a gradient 10^4 or 10^8 times the usual, t-Adam's momentum barely moves; each path's ``m``
    stays as close to a float64 loop as its dtype allows. The fused path's move of ``m`` before the
    kernel would lose a factor 100 here to cancellation at 10^4, and 10^5 at 10^8, with its weight
    computed as 1 - beta_w / b in float32, or with b = 1 - 2^-16; chunked, a tensor of more than 4
    elements runs its own kernel call with beta_w as the kernel's beta1, in float64."""
    generator = torch.Generator().manual_seed(0)
    grads = [torch.randn(256, generator=generator) * 0.1 + 1.0 for _ in range(60)]
    grads[40] = grads[40] * outlier
    momenta = []
    for run_dtype, kwargs in ((torch.float64, PATHS["single_tensor"]), (dtype, PATHS[path])):
        p = torch.zeros(256, dtype=run_dtype)
        optimizer = DAmsGrad([p], lr=1e-3, k_dof=1.0, **kwargs)
        for grad in grads:
            p.grad = grad.to(dtype).to(run_dtype)
            optimizer.step()
        momenta.append(optimizer.state[p]["exp_avg"].double())
    exact, measured = momenta
    assert ((measured - exact).abs() / exact.abs()).max() < tolerance


@pytest.mark.parametrize(
    ("key", "value", "name"),
    [
        ("lr", -1.0, "lr"),
        ("lr", math.nan, "lr"),
        ("lr", "0.1", "lr"),
        ("eps", -1.0, "eps"),
        ("betas", (1.0, 0.999), "betas"),
        ("betas", (0.9, 1.5), "betas"),
        ("beta3", 2.0, "beta3"),
        ("k_dof", 0.0, "k_dof"),
        # 2 elements times 3e38 overflow float32: t-Adam's weight would be NaN
        ("k_dof", 3e38, "k_dof * numel, which for a parameter of 2 elements exceeds 3.4e+38"),
        ("weight_decay", -1.0, "weight_decay"),
        ("foreach", "no", "foreach"),
        ("fused", True, "foreach=True and fused=True"),
    ],
)
def test_hyperparameters_edited_between_steps_are_checked_before_anything_changes(
    path: str, key: str, value: object, name: str
) -> None:
    """An LR schedule or a user may edit ``param_groups``; a bad value raises at the next step,
    naming the group and the argument, before any parameter, state or step count changes."""
    first, second = torch.ones(3), torch.ones(2)
    optimizer = DAmsGrad([dict(params=[first]), dict(params=[second])], lr=0.1, **PATHS[path])
    for p in (first, second):
        p.grad = torch.ones_like(p)
    optimizer.step()
    before = copy.deepcopy((first, second, optimizer.state_dict()["state"], optimizer._steps_taken))
    optimizer.param_groups[1]["foreach"] = True  # so that fused=True clashes on every path
    optimizer.param_groups[1]["fused"] = False
    optimizer.param_groups[1][key] = value
    with pytest.raises(ValueError, match=rf"param group 1: .*{re.escape(name)}"):
        optimizer.step()
    after = (first, second, optimizer.state_dict()["state"], optimizer._steps_taken)
    torch.testing.assert_close(after, before, rtol=0, atol=0)
    optimizer.param_groups[1].update(foreach=PATHS[path]["foreach"], fused=PATHS[path]["fused"])
    optimizer.param_groups[1][key] = optimizer.defaults[key]
    optimizer.param_groups[0]["lr"] = np.float32(0.5)  # a valid edit takes effect
    optimizer.step()
    assert first[0].item() == pytest.approx(1.0 - 0.1 - 0.5, rel=1e-5)


def test_a_group_refused_by_the_fused_kernel_leaves_the_others_unstepped() -> None:
    plain, gappy = torch.zeros(3), torch.zeros(6, 8)[:, ::2]
    optimizer = DAmsGrad([dict(params=[plain]), dict(params=[gappy])], lr=0.1)
    optimizer.param_groups[1]["fused"] = True
    plain.grad, gappy.grad = torch.ones(3), torch.ones(6, 4)
    with pytest.raises(RuntimeError, match="gaps"):
        optimizer.step()
    assert torch.equal(plain, torch.zeros(3)) and not optimizer.state and optimizer._steps_taken == 0


@pytest.mark.parametrize("value", [0, 2.5, True, "2"])
def test_track_every_is_checked_when_set(value: object) -> None:
    optimizer = DAmsGrad([torch.zeros(2)])
    with pytest.raises(ValueError, match="track_every"):
        optimizer.track_every = value  # type: ignore[assignment]
    with pytest.raises(ValueError, match="track_every"):
        DAmsGrad([torch.zeros(2)], track_every=value)  # type: ignore[arg-type]
    optimizer.track_every = np.int64(3)  # type: ignore[assignment]
    assert optimizer.track_every == 3 and pickle.loads(pickle.dumps(optimizer)).track_every == 3


def test_a_state_dict_of_other_shapes_is_refused_before_anything_is_loaded() -> None:
    """Another model's state would make the kernel read past a parameter's moments."""
    p = torch.zeros(4)
    source = DAmsGrad([p])
    p.grad = torch.ones(4)
    source.step()
    r = torch.zeros(5)
    target = DAmsGrad([r], lr=0.5)
    with pytest.raises(RuntimeError, match=r"exp_avg for parameter 0 of param group 0 has shape \(4,\), the parameter \(5,\)"):
        target.load_state_dict(source.state_dict())
    assert not target.state and target.param_groups[0]["lr"] == 0.5


@pytest.mark.parametrize("cls", [PlainAdam, TAdam])
def test_adam_presets_follow_each_groups_beta2(cls: type[DAmsGrad]) -> None:
    """beta3 = beta2 per param group: in the constructor, in add_param_group and on loading a torch
    Adam state dict (not once from the constructor's betas: a group's own beta2 is its Adam)."""
    a, b, c = torch.zeros(2), torch.zeros(2), torch.zeros(2)
    optimizer = cls([dict(params=[a], betas=(0.9, 0.9)), dict(params=[b])], lr=0.1)
    optimizer.add_param_group(dict(params=[c], betas=(0.5, 0.5)))
    optimizer.add_param_group(dict(params=[torch.zeros(1)], betas=(0.5, 0.5), beta3=1.0))
    assert [group["beta3"] for group in optimizer.param_groups] == [0.9, 0.999, 0.5, 1.0]
    adam = torch.optim.Adam([torch.zeros(2)], betas=(0.9, 0.99))
    loaded = cls([torch.zeros(2)])
    loaded.load_state_dict(adam.state_dict())
    assert loaded.param_groups[0]["beta3"] == 0.99
    positional = cls([torch.zeros(2)], 0.01, (0.8, 0.95))
    assert positional.param_groups[0]["lr"] == 0.01 and positional.param_groups[0]["beta3"] == 0.95
    with pytest.raises(TypeError, match="multiple values for argument 'lr'"):
        cls([torch.zeros(2)], 0.01, lr=0.1)


def test_group_rates_leave_out_parameters_no_longer_in_a_group() -> None:
    p, q = torch.zeros(3), torch.zeros(3)
    optimizer = DAmsGrad([dict(params=[p], beta3=0.5), dict(params=[q], beta3=1.0)], track_replacements=True)
    for scale in (1.0, 0.1):
        p.grad, q.grad = torch.full((3,), scale), torch.full((3,), scale)
        optimizer.step()
    del optimizer.param_groups[1]
    assert optimizer.group_replacement_rates() == [1.0]


def test_an_empty_parameter_keeps_a_finite_t_weight(path: str, chunking: str) -> None:
    empty, full = torch.zeros(0), torch.zeros(6)
    optimizer = DAmsGrad([empty, full], k_dof=1.0, **PATHS[path])
    for _ in range(3):
        empty.grad, full.grad = torch.zeros(0), torch.randn(6)
        optimizer.step()
    assert math.isfinite(optimizer.state[empty]["t_weight"].item())


def test_a_set_of_parameters_is_refused_as_torch_refuses_it() -> None:
    """A set's order changes between runs, and a state dict maps state to parameters by position."""
    a, b = torch.zeros(2), torch.zeros(3)
    with pytest.raises(TypeError, match="ordered collections"):
        DAmsGrad([dict(params={a, b})])
    optimizer = DAmsGrad([a])
    with pytest.raises(TypeError, match="ordered collections"):
        optimizer.add_param_group(dict(params={b}))
    assert len(optimizer.param_groups) == 1


def test_betas_edited_in_place_are_checked_again(path: str) -> None:
    """A list ``betas`` (e.g. loaded from JSON or YAML) edited in place is a change like any other."""
    p = torch.ones(3)
    optimizer = DAmsGrad([p], lr=0.1, **PATHS[path])
    optimizer.param_groups[0]["betas"] = [0.9, 0.999]
    p.grad = torch.ones(3)
    optimizer.step()
    before = p.clone()
    optimizer.param_groups[0]["betas"][1] = 1.5
    with pytest.raises(ValueError, match=r"param group 0: .*beta"):
        optimizer.step()
    assert torch.equal(p, before)


def test_beta1_edited_to_zero_and_back_follows_the_reference(path: str, chunking: str) -> None:
    """At ``beta1 = 0`` the t-momentum still weighs ``m`` by the ``W`` of earlier steps, and ``W``
    becomes 0 (the fused path must not take ``m = g`` there, nor leave ``W`` as it was)."""
    init = [np.random.default_rng(i).normal(size=s) for i, s in enumerate(SHAPES)]
    params = [torch.tensor(x, dtype=torch.float64) for x in init]
    optimizer = DAmsGrad(params, lr=1e-2, eps=1e-6, k_dof=1.0, **PATHS[path])
    reference = ReferenceDAmsGrad(init, 1e-2, (0.9, 0.999), 0.99999, 1e-6, 0.0, 1.0)
    for t, grads in enumerate(gradient_stream(SHAPES, 12, seed=2)):
        if t in (4, 8):
            reference.beta1 = 0.0 if t == 4 else 0.9
            optimizer.param_groups[0]["betas"] = (reference.beta1, 0.999)
        set_grads(params, grads)
        optimizer.step()
        reference.step(grads)
        if t == 4:
            assert all(optimizer.state[p]["t_weight"].item() == 0.0 for p in params)
    for p, expected, m, W in zip(params, reference.params, reference.m, reference.W):
        np.testing.assert_allclose(p.numpy(), expected, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(optimizer.state[p]["exp_avg"].numpy(), m, rtol=1e-9, atol=1e-14)
        assert optimizer.state[p]["t_weight"].item() == pytest.approx(W, rel=1e-9)


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_half_precision_keeps_the_t_weight_in_float32(path: str, dtype: torch.dtype) -> None:
    """``W`` is one scalar per tensor, like ``step``: in bfloat16 at ``beta1 = 0.999`` (``W`` near
    1000, an ulp of 4) each step's change rounded away and ``W`` stayed where it began."""
    params = [torch.zeros(s, dtype=dtype) for s in SHAPES]
    full = [torch.zeros(s) for s in SHAPES]
    optimizer = DAmsGrad(params, lr=1e-3, betas=(0.999, 0.999), k_dof=1.0, **PATHS[path])
    reference = DAmsGrad(full, lr=1e-3, betas=(0.999, 0.999), k_dof=1.0, foreach=False)
    for grads in gradient_stream(SHAPES, 30, seed=3):
        set_grads(params, grads)
        for q, p in zip(full, params):
            q.grad = p.grad.float()
        optimizer.step()
        reference.step()
    for p, q in zip(params, full):
        assert optimizer.state[p]["t_weight"].dtype == torch.float32
        assert optimizer.state[p]["t_weight"].item() != 999.0  # it moved
        torch.testing.assert_close(optimizer.state[p]["t_weight"], reference.state[q]["t_weight"], rtol=1e-3, atol=0)
    copy_ = DAmsGrad([torch.zeros(s, dtype=dtype) for s in SHAPES], betas=(0.999, 0.999), k_dof=1.0, **PATHS[path])
    copy_.load_state_dict(optimizer.state_dict())  # torch casts a loaded state to the parameter's dtype
    for p, q in zip(params, copy_.param_groups[0]["params"]):
        assert torch.equal(copy_.state[q]["t_weight"], optimizer.state[p]["t_weight"])
    older = optimizer.state_dict()  # W in the parameter's dtype, as a user may set it
    older["state"] = {k: {**v, "t_weight": v["t_weight"].to(dtype)} for k, v in older["state"].items()}
    copy_.load_state_dict(older)
    for p, q in zip(params, copy_.param_groups[0]["params"]):
        assert copy_.state[q]["t_weight"].dtype == torch.float32
        assert copy_.state[q]["t_weight"].item() == optimizer.state[p]["t_weight"].to(dtype).item()


def test_half_precision_t_weight_starts_and_stays_in_float32() -> None:
    """``W_0 = 999`` at ``beta1 = 0.999`` is 1000 in bfloat16; a W in the parameter's dtype (as a user
    may set it) is taken into float32 at the next step."""
    p, q = torch.zeros(4, dtype=torch.bfloat16), torch.zeros(4)
    optimizer = DAmsGrad([p], lr=1e-3, betas=(0.999, 0.999), k_dof=1.0, foreach=True)
    reference = DAmsGrad([q], lr=1e-3, betas=(0.999, 0.999), k_dof=1.0, foreach=True)
    p.grad = torch.tensor([1.0, -2.0, 0.5, 0.25], dtype=torch.bfloat16)
    q.grad = p.grad.float()
    optimizer.step()
    reference.step()
    assert optimizer.state[p]["t_weight"].item() == pytest.approx(reference.state[q]["t_weight"].item(), rel=1e-6)
    optimizer.state[p]["t_weight"] = optimizer.state[p]["t_weight"].to(torch.bfloat16)
    optimizer.step()
    assert optimizer.state[p]["t_weight"].dtype == torch.float32


def test_a_loaded_t_weight_is_not_the_saved_optimizers_tensor() -> None:
    p, q = torch.zeros(4), torch.zeros(4)
    saved = DAmsGrad([p], lr=1e-3, k_dof=1.0, foreach=True)
    p.grad = torch.ones(4)
    saved.step()
    loaded = DAmsGrad([q], lr=1e-3, k_dof=1.0, foreach=True)
    loaded.load_state_dict(saved.state_dict())
    before = loaded.state[q]["t_weight"].item()
    p.grad = torch.full((4,), 3.0)
    saved.step()
    assert loaded.state[q]["t_weight"].item() == before


@pytest.mark.parametrize("name", ["adam", "t-adam"])
def test_adam_presets_take_list_betas(name: str) -> None:
    """betas as a list (from YAML or JSON) are a pair too: the preset is Adam at that beta2."""
    optimizer = PRESETS[name]([torch.zeros(2)], betas=[0.9, 0.99])
    assert optimizer.param_groups[0]["beta3"] == 0.99
    optimizer.add_param_group(dict(params=[torch.zeros(2)], betas=[0.8, 0.95]))
    assert optimizer.param_groups[1]["beta3"] == 0.95


@pytest.mark.parametrize(("k_dof", "tensor_lr"), [(math.inf, False), (1.0, False), (math.inf, True)])
def test_a_compiled_step_matches_the_eager_one(path: str, k_dof: float, tensor_lr: bool) -> None:
    """``torch.compile(optimizer.step)`` runs (the eager backend: dynamo's tracing, where a step count
    is a tensor, without a C++ compile). The loop traced takes its bias corrections from the float32
    step tensors, as torch's compiled Adam does: float32 precision in float64. The foreach and fused
    paths run untraced: to the bit."""
    runs = []
    for compiled in (False, True):
        torch.manual_seed(0)
        params = [torch.randn(shape, dtype=torch.float64, requires_grad=True) for shape in SHAPES]
        lr = torch.tensor(0.01) if tensor_lr else 0.01
        optimizer = DAmsGrad(params, lr=lr, beta3=0.99, k_dof=k_dof, **PATHS[path])
        step = torch.compile(optimizer.step, backend="eager") if compiled else optimizer.step
        for grads in gradient_stream(SHAPES, 3, seed=1):
            set_grads(params, grads)
            step()
            if tensor_lr:  # as torch's schedulers change a tensor lr: in place
                optimizer.param_groups[0]["lr"].mul_(0.5)
        torch._dynamo.reset()
        runs.append([p.detach() for p in params])
    rtol = 1e-5 if path == "single_tensor" else 0.0
    torch.testing.assert_close(runs[1], runs[0], rtol=rtol, atol=0)


def test_named_parameters_are_taken_on_every_path(path: str) -> None:
    model = torch.nn.Linear(3, 2)
    optimizer = DAmsGrad(model.named_parameters(), lr=0.1, **PATHS[path])
    assert optimizer.param_groups[0]["param_names"] == ["weight", "bias"]
    model(torch.ones(1, 3)).sum().backward()
    optimizer.step()
    with pytest.raises(TypeError, match="Tensors"):
        DAmsGrad([torch.zeros(2), 3.0], **PATHS[path])


@pytest.mark.parametrize("key", ["amsgrad", "maximize", "capturable", "differentiable", "decoupled_weight_decay"])
def test_a_param_group_with_an_adam_only_key_is_refused(key: str) -> None:
    """The constructor refuses these keywords; a param group holding one is refused by name too
    (ignored, it would make the optimizer refuse its own state dict)."""
    p = torch.zeros(3, requires_grad=True)
    with pytest.raises(ValueError, match=key):
        DAmsGrad([dict(params=[p], **{key: True})])
    optimizer = DAmsGrad([p])
    with pytest.raises(ValueError, match=key):
        optimizer.add_param_group(dict(params=[torch.zeros(2, requires_grad=True)], **{key: False}))
    assert len(optimizer.param_groups) == 1
    # and so is one put into a group after its first step (maximize=True would go on descending)
    p.grad = torch.ones(3)
    optimizer.step()
    before = p.clone()
    optimizer.param_groups[0][key] = True
    with pytest.raises(ValueError, match=f"param group 0: .*{key}"):
        optimizer.step()
    assert torch.equal(p, before)


def test_load_state_dict_hooks_see_and_shape_what_is_loaded() -> None:
    """Pre-hooks run before the checks and their dict is the one loaded; post-hooks see the loaded
    state complete (beta3, v_max, t_weight) and their edits stay, as torch's Optimizer promises."""
    adam_param = torch.ones(3, requires_grad=True)
    adam = torch.optim.Adam([adam_param])
    adam_param.grad = torch.ones(3)
    adam.step()
    legacy = copy.deepcopy(adam.state_dict())
    legacy["state"][0]["m"] = legacy["state"][0].pop("exp_avg")

    def rename(optimizer: torch.optim.Optimizer, state_dict: dict) -> dict:
        state_dict = copy.deepcopy(state_dict)
        state_dict["state"][0]["exp_avg"] = state_dict["state"][0].pop("m")
        state_dict["state"][0]["t_weight"] = torch.tensor(5.0)
        return state_dict

    seen = {}

    def edit(optimizer: torch.optim.Optimizer) -> None:
        group = optimizer.param_groups[0]
        seen.update(keys=sorted(optimizer.state[p]), beta3=group.get("beta3"), adam_keys="amsgrad" in group)
        group["beta3"] = 0.5

    p = torch.ones(3, requires_grad=True)
    optimizer = DAmsGrad([p], beta3=0.9999, k_dof=1.0)
    optimizer.register_load_state_dict_pre_hook(rename)
    optimizer.register_load_state_dict_post_hook(edit)
    optimizer.load_state_dict(legacy)
    assert seen == dict(keys=["exp_avg", "exp_avg_sq", "max_exp_avg_sq", "step", "t_weight"], beta3=0.9999, adam_keys=False)
    assert optimizer.param_groups[0]["beta3"] == 0.5
    assert optimizer.state[p]["t_weight"].item() == 5.0
    assert torch.equal(optimizer.state[p]["exp_avg"], adam.state[adam_param]["exp_avg"])


def test_a_tensor_lr_edited_in_place_is_checked_again(path: str) -> None:
    p = torch.zeros(3, requires_grad=True)
    optimizer = DAmsGrad([p], lr=torch.tensor(0.1), **PATHS[path])
    p.grad = torch.ones(3)
    optimizer.step()
    before = p.detach().clone()
    optimizer.param_groups[0]["lr"].fill_(-5.0)
    with pytest.raises(ValueError, match="lr"):
        optimizer.step()
    assert torch.equal(p, before)


def test_tensor_betas_are_refused_as_tensors() -> None:
    with pytest.raises(ValueError, match="Tensor"):
        DAmsGrad([torch.zeros(2, requires_grad=True)], betas=(torch.tensor(0.9), torch.tensor(0.999)))


def test_the_t_momentum_reads_nothing_back_to_the_host() -> None:
    """On a GPU a value read back waits for every queued kernel: the t-momentum's segmented sum
    checked its lengths that way, and putting its sums in place indexed with a host list."""
    from torch.profiler import profile

    params = [torch.randn(s) for s in [(64, 8), (64,), (256, 64)]]  # flat-reduced, and one reduced in chunks
    for kwargs in (dict(foreach=True), dict(fused=True)):
        optimizer = DAmsGrad(params, k_dof=1.0, **kwargs)
        for _ in range(2):
            for p in params:
                p.grad = torch.randn_like(p)
            optimizer.step()
        with profile() as prof:
            optimizer.step()
        readers = set()
        for event in prof.events():
            if event.name == "aten::_local_scalar_dense":
                while event.cpu_parent is not None and event.name in ("aten::_local_scalar_dense", "aten::item"):
                    event = event.cpu_parent
                readers.add(event.name)
        # (what is left reads CPU tensors: the loop's step counts, on the host on every device)
        assert not readers & {"aten::segment_reduce", "aten::index_put_", "aten::index", "aten::_to_copy"}, readers


def test_where_segment_reduce_has_no_kernel_each_tensor_is_reduced_on_its_own(monkeypatch: pytest.MonkeyPatch) -> None:
    """MPS has no torch.segment_reduce: there the small tensors go the large ones' way, to the same weights."""
    from sb3_damsgrad.optim import t_momentum as module

    shapes, stream = [(5, 3), (7,), (300,)], gradient_stream([(5, 3), (7,), (300,)], 6, seed=5)
    results = []
    for devices in (module._SEGMENT_REDUCE_DEVICES, ()):
        monkeypatch.setattr(module, "_SEGMENT_REDUCE_DEVICES", devices)
        params = [torch.ones(s, dtype=torch.float64) for s in shapes]
        optimizer = DAmsGrad(params, lr=0.1, beta3=0.99, k_dof=1.0, foreach=True)
        train(optimizer, params, stream)
        results.append([optimizer.state[p]["t_weight"].clone() for p in params] + params)
    torch.testing.assert_close(results[1], results[0], rtol=1e-12, atol=0)


def test_the_fused_t_momentum_is_refused_where_the_kernel_rounds_its_bias_correction(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """MPS's fused kernel takes beta1 as a float32: the t-momentum's 1 - 2^-24 would lose its bias
    correction. Such devices (here the meta device, posing as one) default to foreach, and fused=True
    with a finite k_dof is refused; with k_dof = inf the kernel is torch's AMSGrad, and serves."""
    from sb3_damsgrad.optim import functional as module

    monkeypatch.setattr(module, "_get_fused_kernels_supported_devices", lambda: ["cpu", "cuda", "meta"])
    meta = torch.zeros(4, device="meta")
    with pytest.raises(RuntimeError, match="fused=True with a finite k_dof needs parameters on one of"):
        DAmsGrad([meta], k_dof=1.0, fused=True)
    DAmsGrad([meta], fused=True)
    optimizer = DAmsGrad([meta], k_dof=1.0)
    assert optimizer.implementation() == "foreach"
    optimizer = DAmsGrad([meta], fused=True)
    optimizer.param_groups[0]["k_dof"] = 1.0  # edited later: refused at the next step
    meta.grad = torch.zeros(4, device="meta")
    with pytest.raises(RuntimeError, match="finite k_dof"):
        optimizer.step()
    # edited after steps (the CPU posing as such a device, since the meta device cannot step):
    # the buckets of k_dof = inf do not serve a finite one, and their rebuild checks the path again
    p = torch.zeros(4, requires_grad=True)
    optimizer = DAmsGrad([p], fused=True)
    p.grad = torch.ones(4)
    optimizer.step()
    monkeypatch.setattr(module, "_T_FUSED_DEVICES", ("cuda",))
    optimizer.param_groups[0]["k_dof"] = 1.0
    before = p.clone()
    with pytest.raises(RuntimeError, match="finite k_dof"):
        optimizer.step()
    assert torch.equal(p, before)


def test_a_graph_capture_is_refused_before_anything_changes(monkeypatch: pytest.MonkeyPatch) -> None:
    """As torch's Adam without capturable: a replayed graph would repeat the captured bias corrections."""

    class Capturing:
        def is_capturing(self) -> bool:
            return True

    p = torch.zeros(3, requires_grad=True)
    optimizer = DAmsGrad([p], lr=0.1)
    p.grad = torch.ones(3)
    monkeypatch.setattr(torch.accelerator, "current_accelerator", lambda check_available=False: torch.device("cuda"))
    monkeypatch.setattr(torch.accelerator, "current_stream", lambda device=None: Capturing())
    with pytest.raises(RuntimeError, match="CUDA graph capture of step"):
        optimizer.step()
    assert torch.equal(p, torch.zeros(3)) and not optimizer.state


def test_a_gradient_of_another_dtype_is_refused_before_anything_changes(path: str) -> None:
    """torch lets a parameter's grad_dtype differ (float32 gradients of bfloat16 weights); the kernels
    do not take them, and failed after part of the state had moved."""
    first, second = torch.zeros(3, dtype=torch.bfloat16), torch.zeros(2, dtype=torch.bfloat16, requires_grad=True)
    optimizer = DAmsGrad([first, second], lr=0.1, **PATHS[path])
    first.grad = torch.ones(3, dtype=torch.bfloat16)
    second.grad_dtype = None
    second.grad = torch.ones(2)
    with pytest.raises(RuntimeError, match=r"gradient in its parameter's dtype: got torch\.float32 for torch\.bfloat16"):
        optimizer.step()
    assert torch.equal(first, torch.zeros(3, dtype=torch.bfloat16)) and not optimizer.state


def test_k_dof_is_checked_for_parameters_appended_or_swapped_in(path: str) -> None:
    """k_dof * numel must fit the dtype for every parameter that steps: one appended to a group, or
    put in place of another, was stepped unchecked (NaN weights)."""
    for edit in ("append", "swap"):
        p = torch.zeros(1)
        optimizer = DAmsGrad([p], k_dof=1e38, **PATHS[path])
        p.grad = torch.ones(1)
        optimizer.step()
        big = torch.zeros(10)
        big.grad = torch.ones(10)
        if edit == "append":
            optimizer.param_groups[0]["params"].append(big)
        else:
            optimizer.param_groups[0]["params"][0] = big
        with pytest.raises(ValueError, match=r"param group 0: Invalid k_dof=1e\+38.* 10 elements"):
            optimizer.step()
        assert torch.equal(big, torch.zeros(10)) and big not in optimizer.state, edit


def test_a_param_group_with_any_tensor_too_large_for_its_k_dof_is_not_added() -> None:
    optimizer = DAmsGrad([torch.zeros(1)])
    with pytest.raises(ValueError, match="10 elements"):
        optimizer.add_param_group(dict(params=[torch.zeros(1), torch.zeros(10)], k_dof=1e38))
    assert len(optimizer.param_groups) == 1


@pytest.mark.parametrize("k_dof", [math.inf, 1.0])
def test_a_transposed_gradient_steps_the_fused_path_as_the_others(k_dof: float) -> None:
    """torch's fused kernel pairs elements in memory order: a gradient laid out otherwise than its
    parameter must be copied first."""
    results = []
    for options in (PATHS["foreach"], PATHS["fused"]):
        p = torch.ones(3, 4)
        optimizer = DAmsGrad([p], lr=0.1, k_dof=k_dof, **options)
        for t in range(3):
            p.grad = torch.arange(12.0).reshape(4, 3).t() * (t + 1)  # (3, 4) with strides (1, 3)
            optimizer.step()
        results.append(p)
    torch.testing.assert_close(results[1], results[0], rtol=1e-6, atol=1e-7)


def test_an_infinite_distance_leaves_m_to_every_path_alike(chunking: str) -> None:
    """A gradient so large that (g - m)^2 / (v + eps) overflows gives w = 0 (beta_w = 1): m stays, and
    the fused path's per-tensor kernel call (for large CPU tensors) must not divide 0 by 0 in its
    lr correction."""
    results = []
    for options in (PATHS["single_tensor"], PATHS["fused"]):
        p = torch.ones(8)
        optimizer = DAmsGrad([p], lr=0.1, k_dof=1.0, **options)
        p.grad = torch.full((8,), 1e19)  # 1e38 / 1e-8 is inf in float32
        optimizer.step()
        results.append((p, optimizer.state[p]["exp_avg"]))
    assert torch.isfinite(results[1][0]).all()
    assert torch.equal(results[1][1], torch.zeros(8))  # beta_w = 1: m did not move
    torch.testing.assert_close(results[1][0], results[0][0])


def test_steps_taken_from_an_adam_state_dict_is_its_largest_step() -> None:
    a, b = torch.zeros(2, requires_grad=True), torch.zeros(3, requires_grad=True)
    adam = torch.optim.Adam([a, b])
    for t in range(5):
        a.grad = torch.ones(2)
        b.grad = torch.ones(3) if t < 2 else None  # b stepped twice, a five times
        adam.step()
    optimizer = DAmsGrad([a, b])
    optimizer.load_state_dict(adam.state_dict())
    assert optimizer.state_dict()["steps_taken"] == 5


def test_a_state_with_beta1_zero_saves_and_loads(path: str) -> None:
    """With beta1 = 0 every t_weight is 0, a valid count to load."""
    p = torch.ones(3)
    optimizer = DAmsGrad([p], betas=(0.0, 0.99), k_dof=1.0, **PATHS[path])
    p.grad = torch.ones(3)
    optimizer.step()
    assert optimizer.state[p]["t_weight"].item() == 0.0
    again = DAmsGrad([p], betas=(0.0, 0.99), k_dof=1.0, **PATHS[path])
    again.load_state_dict(optimizer.state_dict())
    assert again.state[p]["t_weight"].item() == 0.0


def test_loading_another_paths_state_keeps_this_optimizers_path() -> None:
    p = torch.ones(3)
    foreach = DAmsGrad([p], **PATHS["foreach"])
    p.grad = torch.ones(3)
    foreach.step()
    fused = DAmsGrad([p], **PATHS["fused"])
    fused.load_state_dict(foreach.state_dict())
    assert fused.param_groups[0]["fused"] is True and fused.param_groups[0]["foreach"] is False
    fused.step()
    assert fused.implementation() == "fused"


def test_the_t_weight_of_a_loaded_adam_state_starts_from_its_beta1() -> None:
    p = torch.ones(3, requires_grad=True)
    adam = torch.optim.Adam([p], betas=(0.8, 0.999))
    p.grad = torch.ones(3)
    adam.step()
    optimizer = TAdam([p])
    optimizer.load_state_dict(adam.state_dict())
    assert optimizer.state[p]["t_weight"].item() == pytest.approx(0.8 / 0.2)  # W_0 = beta1 / (1 - beta1)


def test_counts_gathered_before_tracking_is_switched_off_can_still_be_read() -> None:
    p = torch.ones(3)
    optimizer = DAmsGrad([p], track_replacements=True)
    p.grad = torch.ones(3)
    optimizer.step()  # the first step replaces every v_max
    optimizer.track_replacements = False
    assert optimizer.replacement_rate() == 1.0


def test_group_rates_leave_out_the_counts_of_a_removed_group() -> None:
    """A removed group's counts went to the last group's rate."""
    p, q = torch.zeros(3), torch.zeros(3)
    optimizer = DAmsGrad([dict(params=[p], beta3=0.5), dict(params=[q], beta3=1.0)], track_replacements=True)
    for scale in (10.0, 0.01, 0.01):
        p.grad, q.grad = torch.full((3,), scale), torch.full((3,), scale)
        optimizer.step()
    # p's v_max (beta3 = 0.5) was replaced at each step, q's (beta3 = 1, AMSGrad) only at the first
    del optimizer.param_groups[1]
    assert optimizer.group_replacement_rates() == [1.0]


COMPILED_SHAPES = [(300, 250), (350, 200), (5, 3)]  # two tensors above a chunk (65,536), one in the generated step


def column_major(tensor: torch.Tensor) -> torch.Tensor:
    """``tensor``'s values laid out column-major: dense (the fused path takes it) but not contiguous, so
    that ``compiled=True``'s generated step leaves it to its path and the compiled reduction."""
    return tensor.t().contiguous().t()


@pytest.mark.parametrize("path", ["foreach", "fused"])
def test_the_compiled_reduction_of_large_cpu_tensors_follows_the_reference(path: str, compiled_calls: list[int]) -> None:
    """At the real chunk size: the large tensors that the generated step leaves go through inductor's
    loop (and only they), and the run follows the float64 reference as the other paths do."""
    init = [np.random.default_rng(i).normal(size=s) for i, s in enumerate(COMPILED_SHAPES)]
    params = [torch.tensor(x, dtype=torch.float64) for x in init]
    params[:2] = [column_major(p) for p in params[:2]]
    optimizer = DAmsGrad(params, lr=1e-2, betas=(0.8, 0.99), beta3=0.999, eps=1e-6, k_dof=1.0, compiled=True, **PATHS[path])
    reference = ReferenceDAmsGrad(init, 1e-2, (0.8, 0.99), 0.999, 1e-6, 0.0, 1.0)
    for grads in gradient_stream(COMPILED_SHAPES, 12, seed=2):
        set_grads(params, grads)
        optimizer.step()
        reference.step(grads)
    # first the check that it compiles, once for the dtype
    assert compiled_calls == [2 * t_momentum._ROW] + [75_000, 70_000] * 12
    for p, expected, m in zip(params, reference.params, reference.m):
        np.testing.assert_allclose(p.numpy(), expected, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(optimizer.state[p]["exp_avg"].numpy(), m, rtol=1e-9, atol=1e-14)


def test_the_compiled_reduction_of_float32_sums_in_float64() -> None:
    """Inductor's float32 sum of millions of elements is off by about 1e-5 relative; in float64 the
    distance of float32 tensors is as exact as their float64 arithmetic allows."""
    from sb3_damsgrad.optim import t_momentum as optimizer_module

    generator = torch.Generator().manual_seed(0)
    g, m, v = (torch.rand(3_000_000, generator=generator) for _ in range(3))
    distance = optimizer_module._compiled_distance()(g, m, v, 1e-8, torch.float32)
    exact = ((g.double() - m.double()).square() / (v.double() + 1e-8)).sum().item()
    assert distance.dtype == torch.float32
    assert distance.item() == pytest.approx(exact, rel=1e-7)  # float32 rounds it by up to 6e-8


def _failing_compiler(*args: object) -> torch.Tensor:
    raise RuntimeError("InvalidCxxCompiler: No working C++ compiler found\n\nSet TORCHDYNAMO_VERBOSE=1 for more")


def test_a_compiler_that_fails_is_reported_before_anything_changes(monkeypatch: pytest.MonkeyPatch) -> None:
    from sb3_damsgrad.optim import t_momentum as optimizer_module

    monkeypatch.setattr(optimizer_module, "_compiled_distance", lambda: _failing_compiler)
    small, large = torch.ones(3), column_major(torch.ones(280, 250))
    optimizer = DAmsGrad([dict(params=[small]), dict(params=[large], k_dof=1.0, compiled=True)], lr=0.1)
    small.grad, large.grad = torch.ones(3), torch.ones(280, 250)
    with pytest.raises(RuntimeError, match=r"compiled=True: .*C\+\+ compiler"):
        optimizer.step()
    assert not optimizer.state and torch.equal(small, torch.ones(3)) and torch.equal(large, torch.ones(280, 250))
    # where it would not be used (no large CPU tensor, k_dof = inf, the loop path) nothing is compiled
    for kwargs in (dict(params=[small], k_dof=1.0), dict(params=[large]), dict(params=[large], k_dof=1.0, foreach=False)):
        DAmsGrad(**kwargs, compiled=True).step()  # type: ignore[arg-type]


def test_a_loaded_state_keeps_this_optimizers_compiled() -> None:
    param = torch.ones(3)
    saved = DAmsGrad([param], k_dof=1.0, compiled=True)
    param.grad = torch.ones(3)
    saved.step()
    for compiled in (False, True):
        loaded = DAmsGrad([param.clone()], k_dof=1.0, compiled=compiled)
        loaded.load_state_dict(saved.state_dict())
        assert loaded.param_groups[0]["compiled"] is compiled
    older = saved.state_dict()
    del older["param_groups"][0]["compiled"]  # a state dict without it, as torch's Adam's
    for compiled in (False, True):
        loaded = DAmsGrad([param.clone()], k_dof=1.0, compiled=compiled)
        loaded.load_state_dict(older)
        assert loaded.param_groups[0]["compiled"] is compiled


def test_compiled_edited_from_true_to_a_number_is_checked_again() -> None:
    param = torch.ones(3)
    optimizer = DAmsGrad([param], k_dof=1.0, compiled=True)
    param.grad = torch.ones(3)
    optimizer.step()
    optimizer.param_groups[0]["compiled"] = 1  # equal to True, so an untyped check key would skip it
    with pytest.raises(ValueError, match="compiled=1"):
        optimizer.step()


def test_gradients_that_require_grad_compile_no_second_graph(monkeypatch: pytest.MonkeyPatch) -> None:
    """Gradients taken with ``create_graph=True`` require grad; dynamo would guard on that."""
    from torch._dynamo.utils import counters

    torch._dynamo.reset()
    counters.clear()
    params = [column_major(torch.randn(300, 250)).requires_grad_()]
    optimizer = DAmsGrad(params, k_dof=1.0, compiled=True)
    for create_graph in (False, True, True):
        # (autograd.grad: backward(create_graph=True) would warn of the cycle from a parameter to its grad)
        (params[0].grad,) = torch.autograd.grad((params[0] ** 3).sum(), params, create_graph=create_graph)
        assert params[0].grad.requires_grad is create_graph
        optimizer.step()
    assert counters["stats"]["unique_graphs"] == 1


@pytest.mark.parametrize("path", ["foreach", "fused"])
def test_a_compiled_step_with_the_compiled_reduction_matches_the_eager_one(path: str, compiled_calls: list[int]) -> None:
    """``torch.compile(optimizer.step)`` over ``compiled=True``: the foreach and fused paths run untraced
    and call the reduction's own compiled function; the results stay those of the eager step, to the bit."""
    shapes = [(300, 250), (7,)]
    runs = []
    for wrap in (False, True):
        torch.manual_seed(0)
        params = [torch.randn(shape) for shape in shapes]
        params = [column_major(params[0]).requires_grad_(), params[1].requires_grad_()]
        optimizer = DAmsGrad(params, lr=0.01, beta3=0.99, k_dof=1.0, compiled=True, **PATHS[path])
        step = torch.compile(optimizer.step, backend="eager") if wrap else optimizer.step
        for _ in range(3):
            for p in params:
                p.grad = torch.randn_like(p)
            step()
        runs.append([p.detach().clone() for p in params])
        if not wrap:
            assert compiled_calls.count(75_000) == 3
    torch.testing.assert_close(runs[1], runs[0], rtol=0, atol=0)


@pytest.mark.parametrize("path", ["foreach", "fused"])
def test_a_compile_that_fails_after_the_first_step_changes_nothing(path: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """After ``torch._dynamo.reset()`` the reduction compiles again, inside a step whose buckets are
    cached (and so not checked again): it runs before anything in the step changes."""
    from sb3_damsgrad.optim import t_momentum as optimizer_module

    params = [column_major(torch.randn(300, 250)), torch.randn(10)]
    optimizer = DAmsGrad(params, k_dof=1.0, beta3=0.99, compiled=True, **PATHS[path])
    for p in params:
        p.grad = torch.randn_like(p)
    optimizer.step()
    before = copy.deepcopy((params, optimizer.state_dict()))
    monkeypatch.setattr(optimizer_module, "_compiled_distance", lambda: _failing_compiler)
    cause = r"\(RuntimeError: InvalidCxxCompiler: No working C\+\+ compiler found\);"  # its first line only
    with pytest.raises(RuntimeError, match=rf"^compiled=True: .*{cause}"):
        optimizer.step()
    after = (params, optimizer.state_dict())
    assert all(torch.equal(a, b) for a, b in zip(before[0], after[0]))
    assert after[1]["steps_taken"] == before[1]["steps_taken"] == 1
    for key, state in before[1]["state"].items():
        for name, value in state.items():
            assert torch.equal(value, after[1]["state"][key][name]), name


def test_the_compile_check_follows_each_buckets_own_path(monkeypatch: pytest.MonkeyPatch) -> None:
    """A tensor subclass makes the group's path the loop, but the plain large tensor's bucket still
    steps fused, with the compiled reduction: it is checked before anything changes."""
    from sb3_damsgrad.optim import t_momentum as optimizer_module

    class Subclass(torch.Tensor):
        pass

    monkeypatch.setattr(optimizer_module, "_compiled_distance", lambda: _failing_compiler)
    small = torch.zeros(10, dtype=torch.float64).as_subclass(Subclass)
    large = column_major(torch.ones(300, 250))
    optimizer = DAmsGrad([small, large], k_dof=1.0, compiled=True)
    small.grad = torch.ones(10, dtype=torch.float64).as_subclass(Subclass)
    large.grad = torch.ones(300, 250)
    with pytest.raises(RuntimeError, match="compiled=True"):
        optimizer.step()
    assert not optimizer.state and optimizer._steps_taken == 0
    assert torch.equal(small, torch.zeros(10, dtype=torch.float64)) and torch.equal(large, torch.ones(300, 250))


def test_with_dynamo_disabled_the_compiled_reduction_takes_the_chunks(monkeypatch: pytest.MonkeyPatch) -> None:
    """``TORCH_COMPILE_DISABLE=1`` would run the compiled function eagerly, on whole-tensor
    temporaries, slower than the chunks: the chunks then serve, with the same results as compiled=False."""
    from sb3_damsgrad.optim import t_momentum as optimizer_module

    runs = []
    for compiled in (False, True):
        torch.manual_seed(0)
        params = [column_major(torch.randn(300, 250)), torch.randn(10)]
        optimizer = DAmsGrad(params, k_dof=1.0, compiled=compiled)
        for p in params:
            p.grad = torch.randn_like(p)
        optimizer.step()  # compiles (checked) with dynamo on
        with monkeypatch.context() as patch, torch._dynamo.config.patch(disable=True):
            patch.setattr(optimizer_module, "_compiled_distance", lambda: _failing_compiler)
            for _ in range(2):
                for p in params:
                    p.grad = torch.randn_like(p)
                optimizer.step()
        runs.append(params)
    torch.testing.assert_close(runs[1], runs[0], rtol=1e-6, atol=0)
