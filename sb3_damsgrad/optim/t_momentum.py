"""t-Adam's Student-t momentum: the weights ``w`` of each tensor and the reduction they come from.

``w = (nu + d) / (nu + sum((g - m)^2 / (v + eps)))`` with ``d = numel`` and ``nu = k_dof * d``;
``beta_w = W / (W + w)`` and ``W <- beta1 * (W + w)``. The reduction reads ``g``, ``m`` and ``v`` once
more than torch's Adam does, and is where td-AmsGrad's extra time goes: small tensors are reduced
together, large ones through reused scratch buffers (or, with ``compiled``, one loop inductor
generates). :func:`distance_cache` builds what those reuse from step to step. With ``compiled``, the
float32 and float64 CPU tensors take :mod:`~sb3_damsgrad.optim.compiled_step` instead, the reduction
included, where they are laid out as it needs.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager, nullcontext
from typing import NamedTuple

import torch
from torch import Tensor

from sb3_damsgrad.optim import compiled_step

__all__ = [
    "DistanceCache",
    "accumulation_dtype",
    "check_compiles",
    "distance_cache",
    "initial_t_weight",
    "squared_distances",
    "t_momentum_weights",
]

#: on the CPU, tensors with more elements than this are reduced in chunks of this size, whose
#: temporaries stay in the core's L2 cache; the fused path also steps each of them on its own
_CHUNK = 1 << 16
#: tensors up to this size are reduced together, concatenated into one flat buffer: there the cost
#: of an op call outweighs that of copying them
_BATCHED = 1 << 12
#: the devices torch.segment_reduce has kernels for
_SEGMENT_REDUCE_DEVICES = ("cpu", "cuda", "xpu")
#: the devices whose large tensors' distances are read on the host, to reduce a NaN one again (no device to sync with)
_SUMS_READ_ON_HOST = ("cpu",)
#: the half-precision dtypes, whose foreach ops round a Python scalar and whose t-momentum accumulates in float32
HALF_DTYPES = (torch.float16, torch.bfloat16)


def accumulation_dtype(dtype: torch.dtype) -> torch.dtype:
    """The dtype the t-momentum's reduction and weights are computed in: float32 for half precision."""
    return torch.float32 if dtype in HALF_DTYPES else dtype


def initial_t_weight(param: Tensor, beta1: float) -> Tensor:
    """t-Adam's ``W_0 = beta1 / (1 - beta1)`` for ``param``: one scalar, kept in the accumulation
    dtype (float32 for half precision, whose ulp near ``W`` can exceed a step's change of it)."""
    return torch.tensor(beta1 / (1 - beta1), dtype=accumulation_dtype(param.dtype), device=param.device)


_DENORMAL = torch.tensor(1e-40, dtype=torch.float32)


@contextmanager
def denormals_as_zero(device: torch.device) -> Iterator[None]:
    """Treat denormal floats as zero on the CPU for a block, unless the caller already does.

    Where a unit is dead its gradient is exactly 0 and ``m`` decays into the denormals, where it
    stays (0.9 * 5.6e-45 rounds to itself); x86 arithmetic on denormals is about 20x slower, and
    the t-momentum reduction reads ``m`` once more than torch's Adam does. Its result changes by
    at most a denormal amount.
    """
    if device.type != "cpu" or float(_DENORMAL * 1.0) == 0.0 or not torch.set_flush_denormal(True):
        yield
        return
    try:
        yield
    finally:
        torch.set_flush_denormal(False)


#: the chunks of one large tensor's ``m`` and ``v`` (``None`` where a chunk would be a copy) and of the two scratch buffers
_ChunkViews = tuple[Sequence[Tensor] | None, Sequence[Tensor] | None, list[Tensor], list[Tensor]]


class DistanceCache(NamedTuple):
    """What the reduction of one list of tensors reuses from step to step; see :func:`distance_cache`.

    :param numels: each tensor's number of elements
    :param counts: the same in the accumulation dtype, on the device, with an empty tensor counted as 1
        (its weight, 0 / 0, then moves nothing and stays finite)
    :param small: the positions of the tensors concatenated into one flat buffer and reduced at once
    :param small_lengths: their lengths, on the device (for ``torch.segment_reduce``)
    :param small_index: ``small`` on the device (indexing with a list would copy it there: a GPU would sync)
    :param chunked: the positions of the others, reduced through the scratch buffers
    :param chunk: the length of a chunk (off the CPU, the largest tensor: a kernel launch costs more than cache misses)
    :param scratch: two buffers of ``chunk`` elements in the accumulation dtype (``None`` without chunked tensors)
    :param chunk_views: per chunked tensor, its chunks of ``m`` and ``v`` and of the scratch buffers;
        ``m`` and ``v`` are updated in place, so these views stay valid while the same tensors are passed
    :param small_flat: the flat views of the small tensors' ``m`` and ``v`` (valid as ``chunk_views``), and
        a buffer of three rows that their concatenations and the gradients' fill; ``None`` without small
        tensors, where one is not contiguous, or where the accumulation dtype is not the tensors' own
    """

    numels: list[int]
    counts: Tensor
    small: list[int]
    small_lengths: Tensor
    small_index: Tensor
    chunked: list[int]
    chunk: int
    scratch: Tensor | None
    chunk_views: list[_ChunkViews]
    small_flat: tuple[list[Tensor], list[Tensor], Tensor] | None = None


def distance_cache(exp_avgs: list[Tensor], exp_avg_sqs: list[Tensor]) -> DistanceCache:
    """Build what :func:`squared_distances` reuses for these moments (one device and dtype).

    It serves while the same ``exp_avgs`` and ``exp_avg_sqs`` tensors are passed, updated in place;
    build a new one when any of them is replaced.

    :param exp_avgs: each tensor's ``m``
    :param exp_avg_sqs: each tensor's ``v``
    """
    device, acc_dtype = exp_avgs[0].device, accumulation_dtype(exp_avgs[0].dtype)
    numels = [m.numel() for m in exp_avgs]
    # torch.segment_reduce has no kernel elsewhere (MPS): there every tensor is reduced on its own
    batched = _BATCHED if device.type in _SEGMENT_REDUCE_DEVICES else -1
    small = [i for i, n in enumerate(numels) if n <= batched]
    chunked = [i for i, n in enumerate(numels) if n > batched]
    size = max((numels[i] for i in chunked), default=0)
    chunk = min(size, _CHUNK) if device.type == "cpu" else size
    scratch = torch.empty((2, chunk), dtype=acc_dtype, device=device) if chunked else None
    chunk_views: list[_ChunkViews] = []
    for i in chunked:
        m, v = exp_avgs[i], exp_avg_sqs[i]
        lengths = [min(chunk, numels[i] - begin) for begin in range(0, numels[i], chunk)]
        # slicing anew at each step costs more than the arithmetic on small chunks
        chunk_views.append(
            (
                m.view(-1).split(chunk) if m.is_contiguous() else None,
                v.view(-1).split(chunk) if v.is_contiguous() else None,
                [scratch[0, :n] for n in lengths],  # type: ignore[index]
                [scratch[1, :n] for n in lengths],  # type: ignore[index]
            )
        )
    small_flat = None
    moments = [tensors[i] for tensors in (exp_avgs, exp_avg_sqs) for i in small]
    if small and exp_avgs[0].dtype == acc_dtype and all(t.is_contiguous() for t in moments):
        buffer = torch.empty((3, sum(numels[i] for i in small)), dtype=acc_dtype, device=device)
        small_flat = ([exp_avgs[i].view(-1) for i in small], [exp_avg_sqs[i].view(-1) for i in small], buffer)
    return DistanceCache(
        small_flat=small_flat,
        numels=numels,
        counts=torch.tensor([max(n, 1) for n in numels], dtype=acc_dtype, device=device),
        small=small,
        small_lengths=torch.tensor([numels[i] for i in small], dtype=torch.int64, device=device),
        small_index=torch.tensor(small, dtype=torch.int64, device=device),
        chunked=chunked,
        chunk=chunk,
        scratch=scratch,
        chunk_views=chunk_views,
    )


def _finite_or_inf(terms: Tensor) -> Tensor:
    """``terms`` with NaN set to 0, in place: an element whose gradient (or ``m``, or ``v``) is not
    finite drops out of its tensor's distance, which stays that of the other elements."""
    return terms.nan_to_num_(nan=0.0, posinf=math.inf)


def squared_distances(
    grads: list[Tensor],
    exp_avgs: list[Tensor],
    exp_avg_sqs: list[Tensor],
    eps: float,
    cache: DistanceCache,
    compiled: bool = False,
) -> Tensor:
    """``sum((g - m)^2 / (v + eps))`` of each tensor, in the accumulation dtype, as one vector.

    A NaN term (a non-finite gradient element, or one whose ``m`` or ``v`` such a gradient made NaN)
    counts as 0, so that it stays in its own element; an infinite one (an overflow) gives ``w = 0``.

    Small tensors are concatenated into flat buffers and reduced with one segmented sum: a handful
    of ops whatever their number. The others go through two reused scratch buffers; on the CPU chunk
    by chunk, since fresh temporaries the size of a large tensor cost more in page faults and memory
    traffic than the arithmetic. With ``compiled``, CPU tensors larger than a chunk go through one
    loop that inductor generates instead.

    :param grads: the gradients
    :param exp_avgs: each tensor's ``m``
    :param exp_avg_sqs: each tensor's ``v``
    :param eps: added to ``v``
    :param cache: from :func:`distance_cache` for these moments
    :param compiled: reduce CPU tensors above a chunk with :func:`_compiled_distance`
    """
    device, acc_dtype = exp_avgs[0].device, cache.counts.dtype
    small, chunked = cache.small, cache.chunked
    if small:
        diff, m_flat, scale = _concatenated_small(grads, exp_avgs, exp_avg_sqs, cache)
        diff.sub_(m_flat)
        scale.add_(eps)
        # unsafe: the lengths are ours and valid, and checking them reads two values back to the host
        terms = _finite_or_inf(diff.mul_(diff).div_(scale))
        segment_sums = torch.segment_reduce(terms, "sum", lengths=cache.small_lengths, unsafe=True)
        if not chunked:
            return segment_sums
    sums = torch.empty(len(grads), dtype=acc_dtype, device=device)
    if small:
        sums.index_copy_(0, cache.small_index, segment_sums)
    # with dynamo off (TORCH_COMPILE_DISABLE=1) the compiled function would run eagerly, on whole-tensor temporaries
    if compiled and device.type == "cpu" and not torch._dynamo.config.disable:
        # tensors of a chunk or less take as few ops through the buffers as through the compiled loop
        reduce = _compiled_distance()
        for i in chunked:
            if cache.numels[i] > _CHUNK:
                # detached and contiguous: a strided input, or a gradient that requires grad (create_graph=True),
                # would compile another graph (eps, a float, compiles none)
                vectors = [tensors[i].detach().reshape(-1).contiguous() for tensors in (grads, exp_avgs, exp_avg_sqs)]
                try:
                    sums[i] = reduce(*vectors, eps, acc_dtype)
                except Exception as error:  # inductor's failures share no type (the check at the first step has passed)
                    raise compile_error(error, at_first_step=False) from error
        chunked = [i for i in chunked if cache.numels[i] <= _CHUNK]
        if not chunked:
            return sums
    _reduce_through_scratch(grads, exp_avgs, exp_avg_sqs, cache, chunked, sums, eps)
    return sums


def _concatenated_small(
    grads: list[Tensor], exp_avgs: list[Tensor], exp_avg_sqs: list[Tensor], cache: DistanceCache
) -> tuple[Tensor, Tensor, Tensor]:
    """The small tensors' ``g``, ``m`` and ``v``, each concatenated into one flat tensor in the
    accumulation dtype: into the rows of the cache's buffer where it has one (out= takes no gradient
    that requires grad, so only with grad mode off), else into new tensors."""
    small, acc_dtype = cache.small, cache.counts.dtype
    if cache.small_flat is not None and not torch.is_grad_enabled():
        m_flat, v_flat, buffer = cache.small_flat
        torch.cat([grads[i].reshape(-1) for i in small], out=buffer[0])
        torch.cat(m_flat, out=buffer[1])
        torch.cat(v_flat, out=buffer[2])
        return buffer[0], buffer[1], buffer[2]
    g, m, v = (torch.cat([tensors[i].reshape(-1) for i in small]).to(acc_dtype) for tensors in (grads, exp_avgs, exp_avg_sqs))
    return g, m, v


def _reduce_through_scratch(
    grads: list[Tensor],
    exp_avgs: list[Tensor],
    exp_avg_sqs: list[Tensor],
    cache: DistanceCache,
    chunked: list[int],
    sums: Tensor,
    eps: float,
) -> None:
    """Write ``sum((g - m)^2 / (v + eps))`` of the tensors at ``chunked`` into ``sums``, chunk by chunk
    through the cache's two scratch buffers (see :func:`squared_distances`).

    On the devices of :data:`_SUMS_READ_ON_HOST` each chunk is one dot product, and a tensor whose
    sum is NaN is reduced again with its NaN terms as 0 (reading the sum costs no sync there);
    elsewhere every chunk sets its NaN terms to 0 before its sum.
    """
    views = dict(zip(cache.chunked, cache.chunk_views))
    on_host = sums.device.type in _SUMS_READ_ON_HOST
    for i in chunked:
        m_chunks, v_chunks, diffs, ratios = views[i]
        chunks = (
            grads[i].reshape(-1).split(cache.chunk),
            m_chunks or exp_avgs[i].reshape(-1).split(cache.chunk),
            v_chunks or exp_avg_sqs[i].reshape(-1).split(cache.chunk),
            diffs,
            ratios,
        )
        total = _chunked_sum(*chunks, eps=eps, leave_out_nan=not on_host)
        if on_host and math.isnan(total.item()):  # a non-finite element: rare, so reduced again
            total = _chunked_sum(*chunks, eps=eps, leave_out_nan=True)
        sums[i] = total


def _chunked_sum(
    g_chunks: Sequence[Tensor],
    m_chunks: Sequence[Tensor],
    v_chunks: Sequence[Tensor],
    diffs: list[Tensor],
    ratios: list[Tensor],
    *,
    eps: float,
    leave_out_nan: bool,
) -> Tensor:
    """``sum((g - m)^2 / (v + eps))`` over the chunks, computed in the scratch buffers' chunks;
    with ``leave_out_nan``, NaN terms count as 0."""
    parts = []
    # out= would compute in the tensors' own dtype, where float16 rounds the default eps to 0
    exact_dtype = m_chunks[0].dtype == diffs[0].dtype
    for g, m, v, diff, ratio in zip(g_chunks, m_chunks, v_chunks, diffs, ratios):
        if exact_dtype:
            torch.sub(g, m, out=diff)
            torch.add(v, eps, out=ratio)
        else:
            diff.copy_(g).sub_(m)
            ratio.copy_(v).add_(eps)
        torch.div(diff, ratio, out=ratio)
        parts.append(_finite_or_inf(ratio.mul_(diff)).sum() if leave_out_nan else torch.dot(diff, ratio))
    return parts[0] if len(parts) == 1 else torch.stack(parts).sum()


#: the compiled reduction sums a tensor's terms in rows of this many, then the rows' sums
_ROW = 1 << 10


def _tensor_squared_distance(g: Tensor, m: Tensor, v: Tensor, eps: float, acc_dtype: torch.dtype) -> Tensor:
    """``sum((g - m)^2 / (v + eps))`` over tensors of the same shape, computed in ``acc_dtype`` and summed
    in float64 along their last dimension, then the partial sums: a float64 scalar."""
    diff = g.to(acc_dtype) - m.to(acc_dtype)
    terms = diff.square() / (v.to(acc_dtype) + eps)
    # NaN terms as 0 (the terms are >= 0 or NaN): inductor vectorizes this comparison, not isnan or nan_to_num
    terms = torch.where(terms == terms, terms, 0.0)
    return terms.sum(-1, dtype=torch.float64).sum()


_COMPILED_DISTANCE: list[Callable[..., Tensor]] = []  # built on first use: torch.compile imports dynamo (seconds)


def _compiled_distance() -> Callable[..., Tensor]:
    """The distance of one flat tensor (``g``, ``m``, ``v``, ``eps``, the accumulation dtype), in that dtype:
    its rows of :data:`_ROW` elements through :func:`_tensor_squared_distance` as one loop that inductor
    generates (one read of ``g``, ``m`` and ``v``, where torch's ops take four passes per chunk), the last
    ``numel % _ROW`` elements through torch's ops.

    Summed in float64, since inductor's float32 sum of millions of elements is off by about 1e-6 relative;
    by rows, since inductor vectorizes those sums across the rows (on a 2-core AVX2 CPU about twice as fast
    as its sum of the whole tensor, and with the NaN terms set to 0 by a comparison, about 6x as fast as
    that sum through ``nan_to_num``). One graph per dtype (and
    per ``torch.set_num_threads`` setting, which dynamo guards on) serves every number of rows (dynamic
    shapes). Not ``fullgraph``: past dynamo's recompile limit it runs eagerly, not fails mid-step. Not
    ``functools.cache``: dynamo, tracing a compiled ``optimizer.step``, warns of its wrapper."""
    if not _COMPILED_DISTANCE:
        rows = torch.compile(_tensor_squared_distance, dynamic=True)

        def distance(g: Tensor, m: Tensor, v: Tensor, eps: float, acc_dtype: torch.dtype) -> Tensor:
            full = g.numel() // _ROW * _ROW
            total: Tensor | None = None
            if full:
                head = [t[:full].view(-1, _ROW) for t in (g, m, v)]
                total = rows(head[0], head[1], head[2], eps, acc_dtype)
            if total is None or full < g.numel():
                tail = _tensor_squared_distance(g[full:], m[full:], v[full:], eps, acc_dtype)
                total = tail if total is None else total + tail
            return total.to(acc_dtype)

        _COMPILED_DISTANCE.append(distance)
    return _COMPILED_DISTANCE[0]


def compiles_for(params: list[Tensor]) -> set[torch.dtype]:
    """The dtypes of the CPU tensors among ``params`` that the compiled reduction takes (those above a chunk)."""
    return {p.dtype for p in params if p.device.type == "cpu" and p.numel() > _CHUNK}


def check_compiles(dtype: torch.dtype, eps: float) -> None:
    """Compile :func:`_compiled_distance` for CPU tensors of ``dtype``, or raise a ``RuntimeError``
    saying why it cannot be (inductor needs a C++ compiler), before the step changes anything."""
    # three tensors (dynamo guards on aliasing), of 2 rows (it specializes sizes 0 and 1)
    probes = [torch.zeros(2 * _ROW, dtype=dtype) for _ in range(3)]
    try:
        _compiled_distance()(*probes, eps, accumulation_dtype(dtype))
    except Exception as error:  # inductor's failures (no compiler, a broken toolchain) share no type
        raise compile_error(error) from error


def compile_error(error: Exception, at_first_step: bool = True) -> RuntimeError:
    """The error of a failed compile of the reduction (see :func:`~sb3_damsgrad.optim.compiled_step.compile_error`).

    :param error: what the compiled function raised
    :param at_first_step: whether it raised in the check at the first step (a compile only), or later,
        in a step, where a recompile or the run itself may have failed
    """
    return compiled_step.compile_error(error, "t-Adam's reduction", "build" if at_first_step else "build or run")


def t_momentum_weights(
    grads: list[Tensor],
    exp_avgs: list[Tensor],
    exp_avg_sqs: list[Tensor],
    t_weights: Tensor,
    *,
    beta1: float,
    eps: float,
    k_dof: float,
    cache: DistanceCache,
    compiled: bool = False,
    found_inf: Tensor | None = None,
) -> Tensor:
    """Student-t weights of t-Adam for each tensor, from ``m`` and ``v`` of the previous step.

    One reduction per tensor, then the scalar algebra of all tensors at once, on the device: no
    host sync. ``W <- beta1 * (W + w)`` is written into ``t_weights`` in place.

    :param grads: the gradients (weight decay added)
    :param exp_avgs: each tensor's ``m``
    :param exp_avg_sqs: each tensor's ``v``
    :param t_weights: every tensor's ``W``, stacked into one vector in the accumulation dtype
    :param beta1: the first momentum's decay rate
    :param eps: added to ``v``
    :param k_dof: degrees of freedom per element (finite)
    :param cache: from :func:`distance_cache` for these moments
    :param compiled: see :func:`squared_distances`
    :param found_inf: a 0-dim tensor on the device: where it is 1, ``t_weights`` stay as they were
    :return: ``1 - beta_w`` of all tensors, as one vector in the accumulation dtype;
        ``beta_w = W_old / (W_old + w)``
    """
    # only for tensors above a batch: toggling the CPU's denormal mode costs about 30 µs a step (a sixth of
    # SB3's 64x64 step), more than denormal arithmetic can cost on the few thousand elements of the others
    flush = denormals_as_zero(exp_avgs[0].device) if cache.chunked else nullcontext()
    with flush:
        sq_dists = squared_distances(grads, exp_avgs, exp_avg_sqs, eps, cache, compiled)
    counts = cache.counts
    weights = counts * (k_dof + 1.0) / (sq_dists + counts * k_dof)
    totals = t_weights + weights
    # 0 / 0 where W = 0 (beta1 = 0) meets w = 0 (an infinite distance): m stays, as for any w = 0
    one_minus_beta_w = (weights / totals).nan_to_num_(nan=0.0)
    new_weights = totals * beta1
    t_weights.copy_(new_weights if found_inf is None else torch.where(found_inf.bool(), t_weights, new_weights))
    return one_minus_beta_w
