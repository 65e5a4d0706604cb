"""Non-finite gradients: the default keeps them in their own element, "skip" leaves the step out, "raise" names them."""

from __future__ import annotations

import copy
import math
import pickle

import pytest
import torch
from conftest import PATHS

from sb3_damsgrad import DAmsGrad
from sb3_damsgrad.optim.functional import damsgrad, damsgrad_workspace
from sb3_damsgrad.optim.t_momentum import initial_t_weight

SHAPES = [(5, 3), (7,), (2, 3, 4)]
STATE_KEYS = ("exp_avg", "exp_avg_sq", "max_exp_avg_sq", "t_weight", "step")


def _grads(step: int, bad: float | None, bad_step: int) -> list[torch.Tensor]:
    generator = torch.Generator().manual_seed(step)
    grads = [torch.randn(s, generator=generator) for s in SHAPES]
    if bad is not None and step == bad_step:
        grads[0][1, 2] = bad
    return grads


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize("k_dof", [math.inf, 1.0])
def test_by_default_a_non_finite_element_stays_in_its_own_element(path: str, k_dof: float, bad: float, chunking: str) -> None:
    params = [torch.zeros(s) for s in SHAPES]
    optimizer = DAmsGrad(params, lr=1e-2, beta3=0.999, k_dof=k_dof, **PATHS[path])
    for step in range(8):
        for p, g in zip(params, _grads(step, bad, 3)):
            p.grad = g
        optimizer.step()
    for i, p in enumerate(params):
        others = torch.ones(p.shape, dtype=torch.bool)
        if i == 0:
            others[1, 2] = False  # (the bad element itself may end non-finite, as with torch's Adam, or not)
        assert torch.isfinite(p[others]).all(), i
        for key in ("exp_avg", "exp_avg_sq", "max_exp_avg_sq"):
            assert torch.isfinite(optimizer.state[p][key][others]).all(), (i, key)
        assert math.isfinite(optimizer.state[p]["t_weight"].item())
    # the other tensors step as if the bad gradient had never come: they are apart from it
    clean = [torch.zeros(s) for s in SHAPES[1:]]
    reference = DAmsGrad(clean, lr=1e-2, beta3=0.999, k_dof=k_dof, **PATHS[path])
    for step in range(8):
        for p, g in zip(clean, _grads(step, None, 3)[1:]):
            p.grad = g
        reference.step()
    for p, q in zip(params[1:], clean):
        assert torch.equal(p, q)


@pytest.mark.parametrize("k_dof", [math.inf, 1.0])
@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_skip_leaves_out_the_step_as_if_it_never_came(path: str, k_dof: float, bad: float, chunking: str) -> None:
    runs = []
    for nonfinite in ("skip", "isolate"):
        params = [torch.zeros(s) for s in SHAPES]
        kwargs = dict(lr=1e-2, beta3=0.999, k_dof=k_dof, track_replacements=True, track_every=2)
        optimizer = DAmsGrad(params, **kwargs, nonfinite=nonfinite, **PATHS[path])
        for step in range(8):
            if nonfinite == "isolate" and step == 3:
                continue  # the run that never saw step 3's gradient
            for p, g in zip(params, _grads(step, bad, 3)):
                p.grad = g
            optimizer.step()
        runs.append((params, optimizer))
    (skipping, a), (clean, b) = runs
    assert a.skipped_steps == 1 and b.skipped_steps == 0
    assert a.state_dict()["steps_taken"] == b.state_dict()["steps_taken"] == 7
    for p, q in zip(skipping, clean):
        assert torch.equal(p, q)
        for key in STATE_KEYS:
            assert torch.equal(a.state[p][key], b.state[q][key]), key
    assert [(c.replaced, c.total) for c in a.replacement_counts()] == [(c.replaced, c.total) for c in b.replacement_counts()]


def test_a_skip_in_one_group_leaves_every_group_as_it_was(path: str) -> None:
    first, second = torch.zeros(3), torch.zeros(4)
    optimizer = DAmsGrad([dict(params=[first]), dict(params=[second], lr=0.5)], k_dof=1.0, nonfinite="skip", **PATHS[path])
    first.grad, second.grad = torch.ones(3), torch.ones(4)
    optimizer.step()
    before = copy.deepcopy((first, second, optimizer.state_dict()["state"]))
    first.grad, second.grad = torch.ones(3), torch.tensor([1.0, math.nan, 1.0, 1.0])
    optimizer.step()
    torch.testing.assert_close((first, second, optimizer.state_dict()["state"]), before, rtol=0, atol=0)
    assert optimizer.skipped_steps == 1


def _in_the_kernel(event: object) -> bool:
    """Whether a profiled event runs inside torch's fused kernel (whose CPU version reads its scalars
    where it runs, on the host; the CUDA one reads them on the device)."""
    while event is not None:
        if event.name == "aten::_fused_adam_":  # type: ignore[attr-defined]
            return True
        event = event.cpu_parent  # type: ignore[attr-defined]
    return False


@pytest.mark.parametrize("k_dof", [math.inf, 1.0])
def test_the_fused_path_skips_on_the_device_without_reading_anything_back(
    k_dof: float, chunking: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """What an accelerator runs: the functional's fused path given ``found_inf`` masks the step on the
    device (here the CPU stands in for it): a skipped step leaves every tensor as it was, the others
    follow the foreach path, and nothing is read back to the host."""
    import contextlib

    from torch.profiler import profile

    from sb3_damsgrad.optim import t_momentum

    # the CPU's check of its denormal mode, and of a large tensor's NaN distance, read CPU numbers;
    # on other devices neither is made
    monkeypatch.setattr(t_momentum, "denormals_as_zero", lambda device: contextlib.nullcontext())
    monkeypatch.setattr(t_momentum, "_SUMS_READ_ON_HOST", ())

    generator = torch.Generator().manual_seed(0)
    params = [torch.randn(s, generator=generator) for s in SHAPES]
    twins = [p.clone() for p in params]
    hyperparameters = dict(lr=1e-2, beta1=0.9, beta2=0.999, beta3=0.99, eps=1e-8, weight_decay=0.01, k_dof=k_dof)

    def fresh(ps: list[torch.Tensor]) -> dict[str, list[torch.Tensor]]:
        return dict(
            exp_avgs=[torch.zeros_like(p) for p in ps],
            exp_avg_sqs=[torch.zeros_like(p) for p in ps],
            max_exp_avg_sqs=[torch.zeros_like(p) for p in ps],
            state_steps=[torch.zeros(()) for _ in ps],
            t_weights=[initial_t_weight(p, 0.9) for p in ps],
        )

    state, twin_state = fresh(params), fresh(twins)
    workspace = damsgrad_workspace(
        params, state["exp_avgs"], state["exp_avg_sqs"], state["state_steps"], k_dof=k_dof, fused=True
    )
    for step in range(6):
        grads = _grads(step, math.nan, 2)
        found = torch.tensor(float(step == 2))
        before = copy.deepcopy((params, state))
        with profile() as prof:
            damsgrad(params, grads, **state, fused=True, workspace=workspace, found_inf=found, **hyperparameters)
        assert not [e for e in prof.events() if e.name == "aten::_local_scalar_dense" and not _in_the_kernel(e)]
        if step == 2:
            torch.testing.assert_close((params, state), before, rtol=0, atol=0)
            continue
        damsgrad(twins, grads, **twin_state, foreach=True, **hyperparameters)
    torch.testing.assert_close(params, twins, rtol=1e-5, atol=1e-7)
    torch.testing.assert_close(state["t_weights"], twin_state["t_weights"], rtol=1e-6, atol=0)
    assert [s.item() for s in state["state_steps"]] == [5.0] * len(SHAPES)


def test_raise_names_the_parameter_before_anything_changes(path: str) -> None:
    model = torch.nn.Sequential(torch.nn.Linear(3, 2), torch.nn.Linear(2, 1))
    optimizer = DAmsGrad(model.named_parameters(), nonfinite="raise", **PATHS[path])
    model(torch.ones(4, 3)).sum().backward()
    optimizer.step()
    before = copy.deepcopy((list(model.parameters()), optimizer.state_dict()["state"]))
    model[1].bias.grad[0] = math.inf
    with pytest.raises(RuntimeError, match=r"non-finite gradient .* for '1\.bias' \(parameter 3 of param group 0\)"):
        optimizer.step()
    torch.testing.assert_close((list(model.parameters()), optimizer.state_dict()["state"]), before, rtol=0, atol=0)
    plain = DAmsGrad([torch.zeros(2)], nonfinite="raise", **PATHS[path])
    plain.param_groups[0]["params"][0].grad = torch.tensor([0.0, math.nan])
    with pytest.raises(RuntimeError, match=r"for parameter 0 of param group 0"):
        plain.step()


@pytest.mark.parametrize("value", ["ignore", None, True, "SKIP"])
def test_nonfinite_is_checked_by_name(value: object) -> None:
    with pytest.raises(ValueError, match=f"nonfinite={value!r}"):
        DAmsGrad([torch.zeros(2)], nonfinite=value)  # type: ignore[arg-type]
    optimizer = DAmsGrad([torch.zeros(2)])
    with pytest.raises(ValueError, match="nonfinite"):
        optimizer.nonfinite = value  # type: ignore[assignment]
    assert optimizer.nonfinite == "isolate"


def test_nonfinite_and_its_count_are_saved_loaded_pickled_and_copied() -> None:
    p = torch.zeros(3)
    optimizer = DAmsGrad([p], nonfinite="skip")
    for grad in (torch.ones(3), torch.full((3,), math.nan), torch.ones(3)):
        p.grad = grad
        optimizer.step()
    saved = optimizer.state_dict()
    assert (saved["nonfinite"], saved["skipped_steps"]) == ("skip", 1)
    loaded = DAmsGrad([p.clone()])
    loaded.load_state_dict(saved)
    assert (loaded.nonfinite, loaded.skipped_steps) == ("skip", 1)
    for twin in (copy.deepcopy(optimizer), pickle.loads(pickle.dumps(optimizer))):
        assert (twin.nonfinite, twin.skipped_steps) == ("skip", 1)
    adam = torch.optim.Adam([q := torch.zeros(3)])
    q.grad = torch.ones(3)
    adam.step()
    raising = DAmsGrad([torch.zeros(3)], nonfinite="raise")
    raising.load_state_dict(adam.state_dict())  # a torch Adam state: this optimizer's policy stays
    assert (raising.nonfinite, raising.skipped_steps) == ("raise", 0)
    bad = {**saved, "nonfinite": "ignore"}
    with pytest.raises(RuntimeError, match="nonfinite='ignore'"):
        loaded.load_state_dict(bad)
    assert loaded.nonfinite == "skip"


def test_an_infinite_gradient_at_beta1_zero_stays_in_its_element(path: str) -> None:
    """At ``beta1 = 0`` ``W`` is 0, and an infinite distance gives ``w = 0``: ``beta_w`` is 0 / 0,
    which must keep ``m`` (as for any ``w = 0``), not turn the whole tensor NaN (found by hypothesis)."""
    p = torch.tensor([0.5, -0.5], dtype=torch.float64)
    optimizer = DAmsGrad([p], lr=0.0625, betas=(0.0, 0.5), beta3=0.0, eps=5e-4, k_dof=1.0, **PATHS[path])
    p.grad = torch.tensor([math.inf, 0.07], dtype=torch.float64)
    optimizer.step()
    assert torch.isfinite(p[1]) and torch.isfinite(optimizer.state[p]["exp_avg"][1])
    assert math.isfinite(optimizer.state[p]["t_weight"].item())
