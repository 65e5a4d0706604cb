"""The t-momentum reduction of small tensors through the cache's reused buffer (grad mode off) is the
one without it (grad mode on), bit for bit, and follows ``m`` and ``v`` as they are updated in place."""

from __future__ import annotations

import pytest
import torch

from sb3_damsgrad.optim import t_momentum

EPS = 1e-8


def moments(dtype: torch.dtype, shapes: list[tuple[int, ...]]) -> tuple[list[torch.Tensor], ...]:
    """Seeded gradients, ``m`` and ``v`` of the given shapes."""
    generator = torch.Generator().manual_seed(1)
    grads = [torch.randn(shape, generator=generator).to(dtype) for shape in shapes]
    exp_avgs = [0.5 * torch.randn(shape, generator=generator).to(dtype) for shape in shapes]
    exp_avg_sqs = [torch.rand(shape, generator=generator).to(dtype) for shape in shapes]
    return grads, exp_avgs, exp_avg_sqs


def reference(grads: list[torch.Tensor], exp_avgs: list[torch.Tensor], exp_avg_sqs: list[torch.Tensor]) -> torch.Tensor:
    """``sum((g - m)^2 / (v + eps))`` of each tensor in float64."""
    return torch.stack(
        [((g.double() - m.double()) ** 2 / (v.double() + EPS)).sum() for g, m, v in zip(grads, exp_avgs, exp_avg_sqs)]
    )


SHAPES = [(3, 5), (7,), (2, 2, 3), (1,)]


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.float16])
def test_the_small_tensors_buffer_gives_the_reduction_without_it(dtype: torch.dtype) -> None:
    grads, exp_avgs, exp_avg_sqs = moments(dtype, SHAPES)
    cache = t_momentum.distance_cache(exp_avgs, exp_avg_sqs)
    assert cache.small == list(range(len(SHAPES)))
    # the buffer serves where the tensors accumulate in their own dtype (half precision in float32 does not)
    assert (cache.small_flat is None) == (dtype == torch.float16)
    with torch.no_grad():
        buffered = t_momentum.squared_distances(grads, exp_avgs, exp_avg_sqs, EPS, cache)
    with torch.enable_grad():
        fresh = t_momentum.squared_distances(grads, exp_avgs, exp_avg_sqs, EPS, cache)
    assert torch.equal(buffered, fresh)
    rtol = 1e-3 if dtype == torch.float16 else 1e-6
    torch.testing.assert_close(buffered.double(), reference(grads, exp_avgs, exp_avg_sqs), rtol=rtol, atol=0.0)


def test_the_buffer_follows_moments_updated_in_place_and_new_gradients() -> None:
    grads, exp_avgs, exp_avg_sqs = moments(torch.float32, SHAPES)
    cache = t_momentum.distance_cache(exp_avgs, exp_avg_sqs)
    with torch.no_grad():
        first = t_momentum.squared_distances(grads, exp_avgs, exp_avg_sqs, EPS, cache)
        for m, v in zip(exp_avgs, exp_avg_sqs):
            m.mul_(0.5)
            v.add_(1.0)
        new_grads = [g.flip(0) for g in grads]  # new tensors, as a fresh backward gives
        second = t_momentum.squared_distances(new_grads, exp_avgs, exp_avg_sqs, EPS, cache)
    assert not torch.equal(first, second)
    torch.testing.assert_close(second.double(), reference(new_grads, exp_avgs, exp_avg_sqs), rtol=1e-6, atol=0.0)


def test_a_non_contiguous_moment_is_read_anew_at_each_step() -> None:
    grads, exp_avgs, exp_avg_sqs = moments(torch.float32, [(4, 3), (5,)])
    exp_avgs[0] = torch.randn(3, 4).t()  # the same shape, laid out transposed
    cache = t_momentum.distance_cache(exp_avgs, exp_avg_sqs)
    assert cache.small_flat is None
    with torch.no_grad():
        exp_avgs[0].mul_(2.0)
        sums = t_momentum.squared_distances(grads, exp_avgs, exp_avg_sqs, EPS, cache)
    torch.testing.assert_close(sums.double(), reference(grads, exp_avgs, exp_avg_sqs), rtol=1e-6, atol=0.0)
