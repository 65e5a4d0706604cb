"""The generated step (``compiled=True`` on CPU tensors): the float64 reference, the split of small and
large tensors, schedules that compile nothing new, and a failed build that changes nothing.
The matrix of robustness tests runs it too (the ``generated`` value of the ``chunking`` fixture)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from conftest import PATHS
from reference import ReferenceDAmsGrad

from sb3_damsgrad import DAmsGrad
from sb3_damsgrad.optim import compiled_step

#: odd shapes: a 0-dim tensor, an empty one, one element, a matrix, a 3-d block
SHAPES = [(), (0,), (1,), (5, 3), (2, 3, 4)]
CASES = {
    "d-amsgrad": dict(lr=1e-2, betas=(0.9, 0.999), beta3=0.99, eps=1e-8, weight_decay=0.01, k_dof=math.inf),
    "td-amsgrad": dict(lr=1e-2, betas=(0.9, 0.999), beta3=0.999, eps=1e-6, weight_decay=0.01, k_dof=1.0),
    "amsgrad-end": dict(lr=1e-2, betas=(0.8, 0.99), beta3=1.0, eps=1e-8, weight_decay=0.0, k_dof=3.5),
    "beta1-zero": dict(lr=3e-3, betas=(0.0, 0.99), beta3=0.9, eps=1e-6, weight_decay=0.0, k_dof=2.0),
}
FAST_PATHS = ["foreach", "fused"]


def _gradients(steps: int, shapes: list[tuple[int, ...]], seed: int = 1) -> list[list[np.ndarray]]:
    """Gradients with a scale jump and an outlier."""
    rng = np.random.default_rng(seed)
    stream = []
    for t in range(steps):
        grads = [rng.normal(0.3, 1.0 if t < steps // 2 else 5.0, size=s) for s in shapes]
        if t == steps // 3:
            grads[3][0, 0] *= 40.0
        stream.append(grads)
    return stream


def _run(path: str, dtype: torch.dtype, kwargs: dict, shapes: list[tuple[int, ...]] = SHAPES, steps: int = 12,
         **options: object) -> tuple[list[torch.Tensor], DAmsGrad, ReferenceDAmsGrad]:  # fmt: skip
    init = [np.random.default_rng(i).normal(size=s) for i, s in enumerate(shapes)]
    params = [torch.tensor(x).to(dtype) for x in init]
    optimizer = DAmsGrad(params, **kwargs, compiled=True, **PATHS[path], **options)  # type: ignore[arg-type]
    reference = ReferenceDAmsGrad([p.double().numpy() for p in params], **kwargs)
    for grads in _gradients(steps, shapes):
        rounded = [torch.tensor(g).to(dtype) for g in grads]
        for p, g in zip(params, rounded):
            p.grad = g
        optimizer.step()
        reference.step([g.double().numpy() for g in rounded])
    return params, optimizer, reference


@pytest.mark.parametrize("case", sorted(CASES))
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=str)
@pytest.mark.parametrize("path", FAST_PATHS)
def test_the_generated_step_follows_the_float64_reference(path: str, dtype: torch.dtype, case: str) -> None:
    built = len(compiled_step._COMPILED)
    with np.errstate(invalid="ignore"):  # the reference's weight of the empty tensor is 0 / 0 (it moves nothing)
        params, optimizer, reference = _run(path, dtype, CASES[case])
    assert len(compiled_step._COMPILED) >= built and optimizer.param_groups[0]["compiled"]
    assert _took_generated_step(optimizer)
    tolerance = 1e-12 if dtype == torch.float64 else 2e-5
    for p, want, m, w in zip(params, reference.params, reference.m, reference.W):
        np.testing.assert_allclose(p.double().numpy(), want, rtol=tolerance, atol=tolerance)
        state = optimizer.state[p]
        np.testing.assert_allclose(state["exp_avg"].double().numpy(), m, rtol=tolerance, atol=tolerance)
        if dtype == torch.float64 and p.numel():
            assert state["t_weight"].item() == pytest.approx(w, rel=1e-12)
        assert state["step"].item() == 12


def _took_generated_step(optimizer: DAmsGrad) -> bool:
    buckets = [bucket for _, cached in optimizer._cache.values() for bucket in cached]
    return bool(buckets) and all(bucket.workspace.generated is not None for bucket in buckets)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=str)
@pytest.mark.parametrize("path", FAST_PATHS)
def test_large_tensors_take_their_own_generated_step(path: str, dtype: torch.dtype, monkeypatch: pytest.MonkeyPatch) -> None:
    """With a finite k_dof, tensors above MAX_NUMEL take a second generated step, built with the large
    tensors' options; one that it cannot take (column-major) keeps its path (here the reduction of
    tensors above a chunk), with every W in the same vectors."""
    from sb3_damsgrad.optim import t_momentum

    monkeypatch.setattr(compiled_step, "MAX_NUMEL", 12)
    monkeypatch.setattr(t_momentum, "_CHUNK", 20)
    shapes = [(3,), (4, 4), (2,), (5, 5), (1,), (6, 7)]  # small: 3, 2, 1; large: 16, 25; left to its path: 42
    kwargs = CASES["td-amsgrad"]
    init = [np.random.default_rng(i).normal(size=s) for i, s in enumerate(shapes)]
    params = [torch.tensor(x).to(dtype) for x in init]
    params[5] = params[5].t().contiguous().t()
    optimizer = DAmsGrad(params, **kwargs, compiled=True, track_replacements=True, **PATHS[path])  # type: ignore[arg-type]
    reference = ReferenceDAmsGrad([p.double().numpy() for p in params], **kwargs)
    rng = np.random.default_rng(3)
    for _ in range(10):
        grads = [torch.tensor(rng.normal(0.3, 2.0, size=s)).to(dtype) for s in shapes]
        for p, g in zip(params, grads):
            p.grad = g
        optimizer.step()
        reference.step([g.double().numpy() for g in grads])
    split = optimizer._cache[0][1][0].workspace.generated
    assert split is not None and split.small == [0, 2, 4] and split.large == [1, 3, 5] and not split.big
    assert split.large_workspace is not None
    large = split.large_workspace.generated
    assert large is not None and large.big and large.small == [0, 1] and large.large == [2]
    assert large.update is not None and split.update is not None and large.update is not split.update
    tolerance = 1e-12 if dtype == torch.float64 else 2e-5
    for p, want, w in zip(params, reference.params, reference.W):
        np.testing.assert_allclose(p.double().numpy(), want, rtol=tolerance, atol=tolerance)
        assert optimizer.state[p]["t_weight"].item() == pytest.approx(w, rel=1e-12 if dtype == torch.float64 else 1e-5)
        assert optimizer.state[p]["step"].item() == 10
    if dtype == torch.float64:
        assert optimizer.replacement_rate() == pytest.approx(reference.replacement_rate(), abs=1e-12)


@pytest.mark.parametrize("path", FAST_PATHS)
def test_a_bucket_of_only_large_tensors_takes_their_generated_step(path: str, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(compiled_step, "MAX_NUMEL", 4)
    shapes = [(3, 4), (9,)]
    kwargs = CASES["beta1-zero"]
    init = [np.random.default_rng(i).normal(size=s) for i, s in enumerate(shapes)]
    params = [torch.tensor(x) for x in init]
    optimizer = DAmsGrad(params, **kwargs, compiled=True, **PATHS[path])  # type: ignore[arg-type]
    reference = ReferenceDAmsGrad(init, **kwargs)
    for grads in _gradients(8, [*shapes, (1,), (2, 2)]):  # (the 2x2 takes an outlier)
        for p, g in zip(params, grads):
            p.grad = torch.tensor(g)
        optimizer.step()
        reference.step(grads[:2])
    split = optimizer._cache[0][1][0].workspace.generated
    assert split is not None and split.big and split.small == [0, 1] and not split.large
    for p, want in zip(params, reference.params):
        np.testing.assert_allclose(p.numpy(), want, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("path", FAST_PATHS)
def test_the_generated_step_counts_replacements_as_the_eager_one(path: str) -> None:
    kwargs = CASES["td-amsgrad"]
    rates = []
    for compiled in (False, True):
        torch.manual_seed(0)
        params = [torch.randn(s) for s in SHAPES]
        optimizer = DAmsGrad(params, **kwargs, compiled=compiled, track_replacements=True, **PATHS[path])  # type: ignore[arg-type]
        for grads in _gradients(10, SHAPES):
            for p, g in zip(params, grads):
                p.grad = torch.tensor(g, dtype=torch.float32)
            optimizer.step()
        counts = optimizer.replacement_counts()
        rates.append([(count.replaced, count.total) for count in counts])
    assert rates[0] == rates[1]


@pytest.mark.parametrize("path", FAST_PATHS)
def test_with_an_infinite_k_dof_every_tensor_takes_the_generated_step(path: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """d-AmsGrad's step is one pass whatever a tensor's size: none keeps its own path."""
    monkeypatch.setattr(compiled_step, "MAX_NUMEL", 4)
    shapes = [(3,), (4, 5), (7, 7)]
    kwargs = CASES["d-amsgrad"]
    init = [np.random.default_rng(i).normal(size=s) for i, s in enumerate(shapes)]
    params = [torch.tensor(x) for x in init]
    optimizer = DAmsGrad(params, **kwargs, compiled=True, **PATHS[path])  # type: ignore[arg-type]
    reference = ReferenceDAmsGrad(init, **kwargs)
    for grads in _gradients(8, [*shapes, (2, 2)]):
        for p, g in zip(params, grads):
            p.grad = torch.tensor(g)
        optimizer.step()
        reference.step(grads[:3])
    split = optimizer._cache[0][1][0].workspace.generated
    assert split is not None and split.small == [0, 1, 2] and not split.large
    for p, want in zip(params, reference.params):
        np.testing.assert_allclose(p.numpy(), want, rtol=1e-12, atol=1e-12)


def test_a_schedule_of_the_learning_rate_compiles_no_new_graph() -> None:
    """The lr and the step counts reach the kernel as a tensor: SB3's schedules set the lr every update."""
    from torch._dynamo.utils import counters

    params = [torch.randn(s) for s in [(4, 3), (3,), (1,)]]
    optimizer = DAmsGrad(params, lr=1e-3, k_dof=1.0, compiled=True)
    for p in params:
        p.grad = torch.randn_like(p)
    optimizer.step()
    graphs = counters["stats"]["unique_graphs"]
    for step in range(5):
        optimizer.param_groups[0]["lr"] = 1e-3 * (1 - step / 5)
        optimizer.step()
    assert counters["stats"]["unique_graphs"] == graphs


def _failing_build(*args: object) -> None:
    raise RuntimeError("InvalidCxxCompiler: No working C++ compiler found\n\nSet TORCHDYNAMO_VERBOSE=1 for more")


@pytest.mark.parametrize("path", FAST_PATHS)
def test_a_generated_step_that_cannot_be_built_changes_nothing(path: str, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(compiled_step, "generated_update", _failing_build)
    params = [torch.ones(3), torch.ones(2, 2)]
    optimizer = DAmsGrad(params, lr=0.1, k_dof=1.0, compiled=True, **PATHS[path])
    for p in params:
        p.grad = torch.ones_like(p)
    with pytest.raises(RuntimeError, match=r"^compiled=True: .*generated step.*InvalidCxxCompiler.*C\+\+ compiler"):
        optimizer.step()
    assert all(torch.equal(p, torch.ones_like(p)) for p in params)
    assert all(optimizer.state[p]["step"].item() == 0 for p in params)
    assert all(not optimizer.state[p]["exp_avg"].any() for p in params)
    assert optimizer._steps_taken == 0


@pytest.mark.parametrize("several", [False, True], ids=["one-bucket", "two-buckets"])
def test_a_large_tensors_step_that_cannot_be_built_changes_nothing(several: bool, monkeypatch: pytest.MonkeyPatch) -> None:
    """The small tensors' step is built, the large ones' fails: nothing has stepped (in one bucket the
    large tensors' step is built before the small one runs; over several, every build comes first)."""
    real = compiled_step.generated_update

    def large_fails(constants: compiled_step.Constants, tensors: list[list[torch.Tensor]]) -> object:
        if constants.large:
            _failing_build()
        return real(constants, tensors)

    monkeypatch.setattr(compiled_step, "MAX_NUMEL", 4)
    monkeypatch.setattr(compiled_step, "generated_update", large_fails)
    # (the other bucket first: it would step before the failing build, were that not built first)
    params = [torch.ones(2, dtype=torch.float64)] if several else []
    params += [torch.ones(3), torch.ones(2, 3)]
    optimizer = DAmsGrad(params, lr=0.1, k_dof=1.0, compiled=True)
    for p in params:
        p.grad = torch.ones_like(p)
    with pytest.raises(RuntimeError, match=r"^compiled=True: .*generated step.*C\+\+ compiler"):
        optimizer.step()
    assert all(torch.equal(p, torch.ones_like(p)) for p in params)
    assert all(optimizer.state[p]["step"].item() == 0 and not optimizer.state[p]["exp_avg"].any() for p in params)
    assert optimizer._steps_taken == 0


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16], ids=str)
def test_half_precision_keeps_the_eager_step(dtype: torch.dtype) -> None:
    """The generated step takes float32 and float64; half precision steps as with ``compiled=False``, to the bit."""
    results = []
    for compiled in (False, True):
        torch.manual_seed(0)
        params = [torch.randn(s).to(dtype) for s in [(4, 3), (3,)]]
        optimizer = DAmsGrad(params, lr=1e-2, eps=1e-3, k_dof=1.0, compiled=compiled)
        for _ in range(4):
            for p in params:
                p.grad = torch.randn_like(p)
            optimizer.step()
        assert not _took_generated_step(optimizer)
        results.append(params)
    assert all(torch.equal(a, b) for a, b in zip(*results))


@pytest.mark.parametrize("path", FAST_PATHS)
def test_torch_compile_of_step_over_the_generated_step_matches_it(path: str) -> None:
    """``torch.compile(optimizer.step)``: the foreach and fused paths run untraced and call the generated
    step's own compiled function, to the same bits."""
    results = []
    for wrap in (False, True):
        torch.manual_seed(0)
        params = [torch.randn(s) for s in [(4, 3), (3,)]]
        optimizer = DAmsGrad(params, lr=1e-2, beta3=0.99, k_dof=1.0, compiled=True, **PATHS[path])
        step = torch.compile(optimizer.step, backend="eager") if wrap else optimizer.step
        for _ in range(4):
            for p in params:
                p.grad = torch.randn_like(p)
            step()
        assert _took_generated_step(optimizer)
        results.append(params)
    assert all(torch.equal(a, b) for a, b in zip(*results))


def test_a_group_whose_hyperparameters_change_gets_a_step_built_for_them() -> None:
    params = [torch.randn(4, 3, dtype=torch.float64), torch.randn(3, dtype=torch.float64)]
    kwargs = dict(lr=1e-2, betas=(0.9, 0.99), beta3=0.995, eps=1e-6, weight_decay=0.0, k_dof=1.0)
    optimizer = DAmsGrad(params, **kwargs, compiled=True)  # type: ignore[arg-type]
    reference = ReferenceDAmsGrad([p.numpy() for p in params], **kwargs)
    rng = np.random.default_rng(0)
    for step in range(6):
        if step == 3:
            optimizer.param_groups[0].update(betas=(0.5, 0.9), beta3=0.95, weight_decay=0.1, k_dof=math.pi)
            reference.beta1, reference.beta2, reference.beta3 = 0.5, 0.9, 0.95
            reference.weight_decay, reference.k_dof = 0.1, math.pi
        grads = [rng.normal(size=tuple(p.shape)) for p in params]
        for p, g in zip(params, grads):
            p.grad = torch.tensor(g)
        optimizer.step()
        reference.step(grads)
    for p, want in zip(params, reference.params):
        np.testing.assert_allclose(p.numpy(), want, rtol=1e-12, atol=1e-12)


def test_float64_step_counts_are_counted_outside_the_kernel() -> None:
    """With float64 as torch's default dtype the step counts are float64 scalars, which torch.compile
    would not write to (torch 2.13): they are counted outside the kernel, and the step follows the reference."""
    default = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    try:
        with np.errstate(invalid="ignore"):
            params, optimizer, reference = _run("foreach", torch.float64, CASES["td-amsgrad"])
    finally:
        torch.set_default_dtype(default)
    assert all(optimizer.state[p]["step"].dtype == torch.float64 for p in params)
    assert all(optimizer.state[p]["step"].item() == 12 for p in params)
    for p, want in zip(params, reference.params):
        np.testing.assert_allclose(p.numpy(), want, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("path", FAST_PATHS)
def test_tensors_of_different_step_counts_take_their_own_bias_corrections(path: str) -> None:
    """A parameter given its first gradient later than the others has fewer steps: each tensor takes
    the bias correction of its own count, as on the eager path."""
    results = []
    for compiled in (False, True):
        torch.manual_seed(0)
        params = [torch.randn(4, 3, dtype=torch.float64), torch.randn(3, dtype=torch.float64)]
        optimizer = DAmsGrad(params, lr=1e-2, k_dof=1.0, compiled=compiled, **PATHS[path])
        for step in range(6):
            for i, p in enumerate(params):
                p.grad = torch.randn_like(p) if i == 0 or step >= 3 else None
            optimizer.step()
        assert [optimizer.state[p]["step"].item() for p in params] == [6, 3]
        results.append(params)
    for a, b in zip(*results):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)


def _eager_and_generated(make: object, steps: int = 4, **options: object) -> list[list[torch.Tensor]]:
    """The parameters after ``steps`` steps with ``compiled=False`` and with ``compiled=True``."""
    results = []
    for compiled in (False, True):
        torch.manual_seed(0)
        params, grads = make()  # type: ignore[operator]
        optimizer = DAmsGrad(params, lr=1e-2, k_dof=1.0, compiled=compiled, foreach=True, **options)  # type: ignore[arg-type]
        for _ in range(steps):
            for p, g in zip(params, grads()):
                p.grad = g
            optimizer.step()
        results.append([p.detach().clone() for p in params])
    return results


def test_tensors_the_kernel_cannot_take_keep_the_eager_step() -> None:
    """A parameter with gaps in memory, a parameter listed twice, and hand-set gradients with gaps or
    a zero stride: the kernel is built for contiguous tensors over their own memory, so these take
    the eager step (or a contiguous copy of the gradient), with the eager numbers."""
    base = torch.randn(4, 6, dtype=torch.float64)

    def make() -> tuple[list[torch.Tensor], object]:
        strided = torch.nn.Parameter(base.clone()[:, ::2])
        dense = torch.nn.Parameter(torch.randn(5, dtype=torch.float64))
        expanded = torch.nn.Parameter(torch.randn(2, 3, dtype=torch.float64))
        return [strided, dense, expanded], lambda: [
            torch.randn(4, 6, dtype=torch.float64)[:, ::2],
            torch.randn(10, dtype=torch.float64)[::2],
            torch.randn(1, 1, dtype=torch.float64).expand(2, 3),
        ]

    eager, generated = _eager_and_generated(make)
    for a, b in zip(eager, generated):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)

    def twice() -> tuple[list[torch.Tensor], object]:
        shared = torch.nn.Parameter(torch.randn(3, dtype=torch.float64))
        return [shared, shared], lambda: [torch.ones(3, dtype=torch.float64)] * 2

    with pytest.warns(UserWarning, match="duplicate parameters"):
        eager, generated = _eager_and_generated(twice)
    assert torch.equal(eager[0], generated[0])


def test_a_parameter_whose_data_changes_dtype_is_refused_as_on_the_eager_path() -> None:
    """``module.double()`` replaces each parameter's ``.data``: its id stays, and the bucket is built anew
    for the new dtype, whose state the eager step then refuses, with or without the generated step."""
    errors = []
    for compiled in (False, True):
        param = torch.nn.Parameter(torch.randn(4))
        optimizer = DAmsGrad([param], k_dof=1.0, compiled=compiled)
        param.grad = torch.randn(4)
        optimizer.step()
        param.data = param.data.double()
        param.grad = torch.randn(4, dtype=torch.float64)
        with pytest.raises(RuntimeError) as error:
            optimizer.step()
        errors.append(type(error.value))
    assert errors[0] is errors[1]


def test_a_failed_build_in_a_later_group_leaves_the_earlier_groups_unstepped(monkeypatch: pytest.MonkeyPatch) -> None:
    """Every group's generated step is built before any group steps."""
    built: list[object] = []
    real = compiled_step.generated_update

    def second_fails(constants: compiled_step.Constants, tensors: list[list[torch.Tensor]]) -> object:
        built.append(constants)
        if len(built) == 2:
            _failing_build()
        return real(constants, tensors)

    monkeypatch.setattr(compiled_step, "generated_update", second_fails)
    first, second = torch.ones(3), torch.ones(2, 2)
    optimizer = DAmsGrad([dict(params=[first]), dict(params=[second], eps=1e-6)], lr=0.1, k_dof=1.0, compiled=True)
    first.grad, second.grad = torch.ones(3), torch.ones(2, 2)
    with pytest.raises(RuntimeError, match="compiled=True"):
        optimizer.step()
    assert torch.equal(first, torch.ones(3)) and torch.equal(second, torch.ones(2, 2))
    assert all(optimizer.state[p]["step"].item() == 0 for p in (first, second))


def test_a_beta1_schedule_compiles_no_new_graph() -> None:
    """torch's OneCycleLR with cycle_momentum sets ``betas`` every step: beta1 is an input of the kernel."""
    params = [torch.randn(4, 3), torch.randn(3)]
    optimizer = DAmsGrad(params, lr=1e-3, k_dof=1.0, compiled=True)
    schedule = torch.optim.lr_scheduler.OneCycleLR(optimizer, max_lr=1e-2, total_steps=10)
    for p in params:
        p.grad = torch.randn_like(p)
    optimizer.step()
    schedule.step()
    built = len(compiled_step._COMPILED)
    for _ in range(4):
        optimizer.step()
        schedule.step()
    assert len(compiled_step._COMPILED) == built
    assert optimizer.param_groups[0]["betas"][0] != 0.95  # the schedule moved it
