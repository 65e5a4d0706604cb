"""d-AmsGrad: AMSGrad whose maximum second momentum decays (Kobayashi, eq. momentum_dmax).

Per parameter tensor ``theta`` with gradient ``g`` at step ``t``::

    g     <- g + weight_decay * theta
    m     <- beta1 * m + (1 - beta1) * g              (k_dof = inf)
    m     <- beta_w * m + (1 - beta_w) * g            (k_dof finite: t-Adam's Student-t momentum)
    v     <- beta2 * v + (1 - beta2) * g**2
    v_max <- max(beta3 * v_max, v)
    theta <- theta - lr / (1 - beta1**t) * m / (sqrt(v_max / (1 - beta2**t)) + eps)

``beta3 <= beta2`` is Adam, ``beta3 = 1`` is AMSGrad.

t-Adam's momentum is that of its journal version and its authors' code: ``w`` from the squared
distance of ``g`` to ``m`` in units of ``v + eps``, ``beta_w = W / (W + w)``, ``W <- beta1 * (W + w)``.

The arithmetic lives in one function per implementation path (per-tensor loop, multi-tensor
``torch._foreach_*``, and torch's fused Adam kernel); :class:`DAmsGrad` validates, owns the state
and picks the path.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, cast

import numpy as np
import torch
from torch import Tensor
from torch.optim.optimizer import (
    Optimizer,
    ParamsT,
    _default_to_fused_or_foreach,
    _get_fused_kernels_supported_devices,
    _get_scalar_dtype,
    _get_value,
)

__all__ = [
    "IMPLEMENTATIONS",
    "NO_PARAMS",
    "DAmsGrad",
    "ReplacementCount",
    "validate_flag",
    "validate_hyperparameters",
    "validate_learning",
    "validate_track_every",
]


class _NoParams:
    """The default of ``params``: none given, as in ``optimizer_class=TdAmsGrad()`` (SB3 gives them)."""

    def __repr__(self) -> str:
        return "<no params>"


#: ``params`` when none is given: the constructor raises a ``TypeError`` that says what to pass instead
NO_PARAMS: Any = _NoParams()

#: the hyperparameters each param group carries, beside ``params``
_GROUP_KEYS = ("lr", "betas", "beta3", "eps", "weight_decay", "k_dof")
#: the param-group keys that choose how a group steps, not what it computes: a loaded state keeps this optimizer's
_PATH_KEYS = ("foreach", "fused", "compiled")
#: the param-group keys of torch.optim.Adam that DAmsGrad has no use for (checked, then dropped, on load)
_ADAM_ONLY_KEYS = ("amsgrad", "maximize", "capturable", "differentiable", "decoupled_weight_decay")


def _is_number(value: Any) -> bool:
    """A real number (numpy's included), not a bool."""
    return isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_))


def validate_hyperparameters(group: dict[str, Any]) -> None:
    """Raise a ``ValueError`` naming the first invalid hyperparameter of a param group.

    :param group: a param group (or the optimizer's defaults)
    """
    lr = group["lr"]
    if isinstance(lr, Tensor):
        if lr.numel() != 1 or not lr.is_floating_point():
            raise ValueError(f"Invalid learning rate lr={lr!r}: as a Tensor it must be one floating point element")
        lr = float(lr)
    if not _is_number(lr) or not 0.0 <= lr < math.inf:
        raise ValueError(f"Invalid learning rate lr={group['lr']!r}: it must be finite and >= 0")
    eps = group["eps"]
    if not _is_number(eps) or not 0.0 <= eps < math.inf:
        raise ValueError(f"Invalid epsilon eps={eps!r}: it must be finite and >= 0")
    _validate_betas(group["betas"])
    beta3 = group["beta3"]
    if not _is_number(beta3) or not 0.0 <= beta3 <= 1.0:
        raise ValueError(f"Invalid beta3={beta3!r}: it must lie in [0, 1]")
    k_dof = group["k_dof"]
    if not _is_number(k_dof) or not k_dof > 0.0:
        raise ValueError(f"Invalid k_dof={k_dof!r}: it must be > 0 (math.inf for the usual momentum)")
    weight_decay = group["weight_decay"]
    if not _is_number(weight_decay) or not 0.0 <= weight_decay < math.inf:
        raise ValueError(f"Invalid weight_decay={weight_decay!r}: it must be finite and >= 0")
    for flag in ("foreach", "fused"):
        if group.get(flag) not in (None, True, False):
            raise ValueError(f"Invalid {flag}={group[flag]!r}: it must be True, False or None")
    validate_flag("compiled", group.get("compiled", False))
    if group.get("foreach") and group.get("fused"):
        raise ValueError("foreach=True and fused=True cannot be set together")
    # (over the group's keys: dynamo, tracing a compiled step, fails on `key in group`)
    for key in [key for key in group if key in _ADAM_ONLY_KEYS]:
        raise ValueError(
            f"Invalid param group key {key}={group[key]!r}: it is torch.optim.Adam's, which DAmsGrad does not "
            "take (beta3 sets the AMSGrad end; there is no maximize, capturable, differentiable or AdamW decay)"
        )


def _check_k_dof_fits(k_dof: float, params: list[Tensor]) -> None:
    """Raise a ``ValueError`` if ``k_dof`` times a tensor's size overflows the dtype t-Adam's weight
    is computed in (the weight would be NaN); ``math.inf`` is the limit such a ``k_dof`` approaches."""
    if math.isinf(k_dof):
        return
    for p in params:
        if not p.is_floating_point():
            continue
        dtype = _accumulation_dtype(p.dtype)
        largest = torch.finfo(dtype).max
        if max(p.numel(), 1) * (k_dof + 1.0) > largest:
            raise ValueError(
                f"Invalid k_dof={k_dof!r}: t-Adam's weight needs k_dof * numel, which for a parameter of "
                f"{p.numel()} elements exceeds {largest:.3g}, the largest {dtype} number (math.inf gives the usual momentum)"
            )


def _validate_betas(betas: Any) -> None:
    """Raise a ``ValueError`` unless ``betas`` is a pair of numbers in [0, 1)."""
    if not isinstance(betas, (tuple, list)) or len(betas) != 2:
        raise ValueError(f"Invalid betas={betas!r}: it must be a pair (beta1, beta2)")
    for index, beta in enumerate(betas):
        if isinstance(beta, Tensor):
            raise ValueError(f"Invalid beta parameter at index {index}: betas as Tensors are not supported, give numbers")
        if not _is_number(beta) or not 0.0 <= beta < 1.0:
            raise ValueError(f"Invalid beta parameter at index {index}: betas={betas!r}, each must lie in [0, 1)")


def validate_learning(lr: float, betas: tuple[float, float]) -> None:
    """Raise a ``ValueError`` naming ``lr`` or ``betas`` if DAmsGrad would refuse them (an experiment's
    settings, checked before its first run).

    :param lr: learning rate
    :param betas: ``(beta1, beta2)``
    """
    validate_hyperparameters(dict(lr=lr, betas=betas, beta3=1.0, eps=0.0, weight_decay=0.0, k_dof=math.inf))


def validate_track_every(track_every: Any) -> int:
    """``track_every`` as an int, or a ``ValueError`` naming it unless it is an integer >= 1.

    :param track_every: count replacements on every this many steps
    """
    if not isinstance(track_every, (int, np.integer)) or isinstance(track_every, bool) or track_every < 1:
        raise ValueError(f"Invalid track_every={track_every!r}: it must be an integer >= 1")
    return int(track_every)


def validate_flag(name: str, value: Any) -> bool:
    """``value`` as a bool, or a ``ValueError`` naming ``name`` unless it is one (a string such as
    ``"no"`` would otherwise count as true).

    :param name: the argument's name, for the message
    :param value: the argument
    """
    if not isinstance(value, (bool, np.bool_)):
        raise ValueError(f"Invalid {name}={value!r}: it must be True or False")
    return bool(value)


@dataclass
class ReplacementCount:
    """How often ``v_max`` was replaced by ``v_t`` for one parameter tensor since the last reset.

    :param param: the parameter tensor
    :param group_index: index of its param group
    :param replaced: elements (summed over steps) where ``v_t >= beta3 * v_max_{t-1}``
    :param total: elements (summed over steps) that were updated
    """

    param: Tensor
    group_index: int
    replaced: int
    total: int

    @property
    def rate(self) -> float:
        """Fraction of replaced elements (``nan`` when nothing was counted)."""
        return self.replaced / self.total if self.total else math.nan


@dataclass
class _Bucket:
    """The tensors of one param group on one device and dtype that take part in a step.

    Built once and cached between steps while the set of parameters with a gradient stays the same.
    """

    path: str
    indices: list[int]  # positions in the group's list of parameters with a gradient
    params: list[Tensor]
    states: list[dict[str, Any]]  # each parameter's entry of optimizer.state, holding the tensors below
    exp_avgs: list[Tensor]
    exp_avg_sqs: list[Tensor]
    max_exp_avg_sqs: list[Tensor]
    state_steps: list[Tensor]
    t_weights: list[Tensor]  # views of t_weight_stack: each parameter's state["t_weight"]
    t_weight_stack: Tensor
    numels: list[int]
    host_steps: list[float]  # fused path: the values of state_steps, on the host (reading a GPU's would sync)
    contiguous: bool  # whether every parameter is contiguous
    compiled: bool = False  # the group's `compiled`: large CPU tensors are reduced by _compiled_distance()
    counters: list[Tensor] = field(default_factory=list)
    counted_steps: int = 0
    scratch: Tensor | None = None
    numel_tensor: Tensor | None = None
    small: list[int] | None = None  # the tensors of the flat reduction, and their lengths on the device
    small_lengths: Tensor | None = None
    small_index: Tensor | None = None
    chunked: list[int] = field(default_factory=list)  # the others: reduced through the scratch buffers
    # per chunked tensor, the chunks of m and v (None where a chunk would be a copy) and of the scratch
    chunk_views: list[tuple[Sequence[Tensor] | None, Sequence[Tensor] | None, list[Tensor], list[Tensor]]] | None = None


def _is_dense(tensor: Tensor) -> bool:
    """Whether the tensor's elements fill its memory without gaps or overlaps, in any order of dimensions."""
    expected = 1
    for stride, size in sorted((st, n) for st, n in zip(tensor.stride(), tensor.shape) if n != 1):
        if size == 0:
            return True
        if stride != expected:
            return False
        expected *= size
    return True


def _scalar(value: float, device: torch.device) -> float | Tensor:
    """A scalar operand for ``torch._foreach_*`` ops.

    CPU foreach ops loop over the tensors and wrap a Python number once per tensor; a 0-dim float64
    tensor is wrapped once. In float32 and float64 both give the same result; a half-precision
    tensor's foreach op rounds a Python number to its own dtype first, a tensor scalar it does not.
    """
    return torch.tensor(value, dtype=torch.float64) if device.type == "cpu" else value


_DENORMAL = torch.tensor(1e-40, dtype=torch.float32)


@contextmanager
def _denormals_as_zero(device: torch.device) -> Iterator[None]:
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


#: on the CPU, tensors with more elements than this are reduced in chunks of this size, whose
#: temporaries stay in the core's L2 cache; the fused path also steps each of them on its own
_CHUNK = 1 << 16
#: the fused path's t-momentum runs torch's kernel with this beta1 (see _fused_damsgrad): the float32
#: number closest below 1, so the kernel's own (1 - beta1) * g is as small as a float32 kernel can take
_KERNEL_BETA1 = 1.0 - 2.0**-24
#: tensors up to this size are reduced together, concatenated into one flat buffer: there the cost
#: of an op call outweighs that of copying them
_BATCHED = 1 << 12
#: the devices torch.segment_reduce has kernels for
_SEGMENT_REDUCE_DEVICES = ("cpu", "cuda", "xpu")
#: the devices whose fused Adam kernel computes its bias corrections in float64, as the fused
#: t-momentum needs (MPS's takes beta1 as a float32), and the devices the default picks fused on
_T_FUSED_DEVICES = ("cpu", "cuda")


def _squared_distances(bucket: _Bucket, grads: list[Tensor], eps: float, acc_dtype: torch.dtype) -> Tensor:
    """``sum((g - m)^2 / (v + eps))`` of each tensor, in ``acc_dtype``, as one vector.

    Small tensors are concatenated into flat buffers and reduced with one segmented sum: a handful
    of ops whatever their number. The others go through two reused scratch buffers; on the CPU chunk
    by chunk, since fresh temporaries the size of a large tensor cost more in page faults and memory
    traffic than the arithmetic. With ``compiled``, CPU tensors larger than a chunk go through one
    loop that inductor generates instead.
    """
    device = bucket.params[0].device
    if bucket.small is None:
        # torch.segment_reduce has no kernel elsewhere (MPS): there every tensor is reduced on its own
        batched = _BATCHED if device.type in _SEGMENT_REDUCE_DEVICES else -1
        bucket.small = [i for i, n in enumerate(bucket.numels) if n <= batched]
        bucket.chunked = [i for i, n in enumerate(bucket.numels) if n > batched]
        lengths = [bucket.numels[i] for i in bucket.small]
        bucket.small_lengths = torch.tensor(lengths, dtype=torch.int64, device=device)
        # an index on the device: indexing with a list would copy it there, and a GPU would sync for it
        bucket.small_index = torch.tensor(bucket.small, dtype=torch.int64, device=device)
    small, chunked = bucket.small, bucket.chunked
    if small:
        flat = [torch.cat([tensors[i].reshape(-1) for i in small]).to(acc_dtype) for tensors in (grads, bucket.exp_avgs)]
        scale = torch.cat([bucket.exp_avg_sqs[i].reshape(-1) for i in small]).to(acc_dtype).add_(eps)
        diff = flat[0].sub_(flat[1])
        # unsafe: the lengths are ours and valid, and checking them reads two values back to the host
        segment_sums = torch.segment_reduce(diff.mul_(diff).div_(scale), "sum", lengths=bucket.small_lengths, unsafe=True)
        if not chunked:
            return segment_sums
    sums = torch.empty(len(grads), dtype=acc_dtype, device=device)
    if small:
        sums.index_copy_(0, cast(Tensor, bucket.small_index), segment_sums)
    # with dynamo off (TORCH_COMPILE_DISABLE=1) the compiled function would run eagerly, on whole-tensor temporaries
    if bucket.compiled and device.type == "cpu" and not torch._dynamo.config.disable:
        # tensors of a chunk or less take as few ops through the buffers as through the compiled loop
        reduce = _compiled_distance()
        for i in chunked:
            if bucket.numels[i] > _CHUNK:
                # detached and contiguous: a strided input, or a gradient that requires grad (create_graph=True),
                # would compile another graph (eps, a float, compiles none)
                vectors = [
                    tensors[i].detach().reshape(-1).contiguous() for tensors in (grads, bucket.exp_avgs, bucket.exp_avg_sqs)
                ]
                try:
                    sums[i] = reduce(*vectors, eps, acc_dtype)
                except Exception as error:  # inductor's failures share no type (the check at the first step has passed)
                    raise _compile_error(error, at_first_step=False) from error
        chunked = [i for i in chunked if bucket.numels[i] <= _CHUNK]
        if not chunked:
            return sums
    _reduce_through_scratch(bucket, grads, chunked, sums, eps)
    return sums


def _reduce_through_scratch(bucket: _Bucket, grads: list[Tensor], chunked: list[int], sums: Tensor, eps: float) -> None:
    """Write ``sum((g - m)^2 / (v + eps))`` of the tensors at ``chunked`` into ``sums``, chunk by chunk
    through the bucket's two scratch buffers (see :func:`_squared_distances`)."""
    device, acc_dtype = sums.device, sums.dtype
    # off the CPU a chunk is a whole tensor: there a kernel launch costs more than cache misses
    size = max(bucket.numels[i] for i in chunked)
    size = min(size, _CHUNK) if device.type == "cpu" else size
    if bucket.scratch is None or bucket.scratch.dtype != acc_dtype or bucket.scratch.shape[1] < size:
        bucket.scratch = torch.empty((2, size), dtype=acc_dtype, device=device)
        bucket.chunk_views = None
    chunk = bucket.scratch.shape[1]
    if bucket.chunk_views is None:
        # m and v are updated in place, so the views of their chunks stay valid from step to step;
        # slicing them anew costs more than the arithmetic on small chunks
        bucket.chunk_views = []
        for i in chunked:
            m, v = bucket.exp_avgs[i], bucket.exp_avg_sqs[i]
            lengths = [min(chunk, bucket.numels[i] - begin) for begin in range(0, bucket.numels[i], chunk)]
            bucket.chunk_views.append(
                (
                    m.view(-1).split(chunk) if m.is_contiguous() else None,
                    v.view(-1).split(chunk) if v.is_contiguous() else None,
                    [bucket.scratch[0, :n] for n in lengths],
                    [bucket.scratch[1, :n] for n in lengths],
                )
            )
    for i, (m_chunks, v_chunks, diffs, ratios) in zip(chunked, bucket.chunk_views):
        g_chunks = grads[i].reshape(-1).split(chunk)
        if m_chunks is None:
            m_chunks = bucket.exp_avgs[i].reshape(-1).split(chunk)
        if v_chunks is None:
            v_chunks = bucket.exp_avg_sqs[i].reshape(-1).split(chunk)
        parts = []
        # out= would compute in the tensors' own dtype, where float16 rounds the default eps to 0
        exact_dtype = m_chunks[0].dtype == acc_dtype
        for g, m, v, diff, ratio in zip(g_chunks, m_chunks, v_chunks, diffs, ratios):
            if exact_dtype:
                torch.sub(g, m, out=diff)
                torch.add(v, eps, out=ratio)
            else:
                diff.copy_(g).sub_(m)
                ratio.copy_(v).add_(eps)
            torch.div(diff, ratio, out=ratio)
            parts.append(torch.dot(diff, ratio))
        sums[i] = parts[0] if len(parts) == 1 else torch.stack(parts).sum()


def _tensor_squared_distance(g: Tensor, m: Tensor, v: Tensor, eps: float, acc_dtype: torch.dtype) -> Tensor:
    """``sum((g - m)^2 / (v + eps))`` of one tensor, computed in ``acc_dtype`` and summed in float64."""
    diff = g.to(acc_dtype) - m.to(acc_dtype)
    # a float64 sum: inductor's float32 sum of millions of elements is off by about 1e-6 relative
    return (diff.square() / (v.to(acc_dtype) + eps)).sum(dtype=torch.float64).to(acc_dtype)


_COMPILED_DISTANCE: list[Callable[..., Tensor]] = []  # built on first use: torch.compile imports dynamo (seconds)


def _compiled_distance() -> Callable[..., Tensor]:
    """:func:`_tensor_squared_distance` as one loop that inductor generates (one read of ``g``, ``m``
    and ``v``, where torch's ops take four passes per chunk); one graph per dtype (and per
    ``torch.set_num_threads`` setting, which dynamo guards on) serves every size (dynamic shapes).
    Not ``fullgraph``: past dynamo's recompile limit it runs eagerly, not fails mid-step. Not
    ``functools.cache``: dynamo, tracing a compiled ``optimizer.step``, warns of its wrapper."""
    if not _COMPILED_DISTANCE:
        _COMPILED_DISTANCE.append(torch.compile(_tensor_squared_distance, dynamic=True))
    return _COMPILED_DISTANCE[0]


def _check_compiles(dtype: torch.dtype, eps: float) -> None:
    """Compile :func:`_compiled_distance` for CPU tensors of ``dtype``, or raise a ``RuntimeError``
    saying why it cannot be (inductor needs a C++ compiler), before the step changes anything."""
    # three tensors (dynamo guards on aliasing), of size 2 (it specializes sizes 0 and 1)
    probes = [torch.zeros(2, dtype=dtype) for _ in range(3)]
    try:
        _compiled_distance()(*probes, eps, _accumulation_dtype(dtype))
    except Exception as error:  # inductor's failures (no compiler, a broken toolchain) share no type
        raise _compile_error(error) from error


def _compile_error(error: Exception, at_first_step: bool = True) -> RuntimeError:
    """The error of a failed compile of the reduction, with the first line of inductor's (the rest is
    dynamo's advice on logging).

    :param error: what the compiled function raised
    :param at_first_step: whether it raised in the check at the first step (a compile only), or later,
        in a step, where a recompile or the run itself may have failed
    """
    cause = str(error).strip().splitlines()[0] if str(error).strip() else ""
    what = "build" if at_first_step else "build or run"
    return RuntimeError(
        f"compiled=True: torch.compile could not {what} t-Adam's reduction on this machine "
        f"({type(error).__name__}: {cause}); inductor needs a working C++ compiler (or use compiled=False)"
    )


#: the half-precision dtypes, whose foreach ops round a Python scalar and whose t-momentum accumulates in float32
_HALF_DTYPES = (torch.float16, torch.bfloat16)


def _accumulation_dtype(dtype: torch.dtype) -> torch.dtype:
    """The dtype the t-momentum's reduction and weights are computed in: float32 for half precision."""
    return torch.float32 if dtype in _HALF_DTYPES else dtype


def _initial_t_weight(param: Tensor, beta1: float) -> Tensor:
    """t-Adam's ``W_0 = beta1 / (1 - beta1)`` for ``param``: one scalar, kept in the accumulation
    dtype (float32 for half precision, whose ulp near ``W`` can exceed a step's change of it)."""
    return torch.tensor(beta1 / (1 - beta1), dtype=_accumulation_dtype(param.dtype), device=param.device)


def _t_momentum_weights(
    bucket: _Bucket, grads: list[Tensor], *, beta1: float, eps: float, k_dof: float
) -> tuple[Tensor, Tensor]:
    """Student-t weights of t-Adam for each tensor, from ``m`` and ``v`` of the previous step.

    ``w = (nu + d) / (nu + sum((g - m)^2 / (v + eps)))`` with ``d = numel`` and ``nu = k_dof * d``;
    ``W <- beta1 * (W + w)`` is updated in place. One reduction per tensor, then the scalar algebra
    of all tensors at once, on the device: no host sync.

    :return: ``1 - beta_w`` and ``beta_w`` of all tensors, each as one vector in the accumulation
        dtype; ``beta_w = W_old / (W_old + w)``
    """
    acc_dtype = _accumulation_dtype(bucket.params[0].dtype)
    with _denormals_as_zero(bucket.params[0].device):
        sq_dists = _squared_distances(bucket, grads, eps, acc_dtype)
    numels = bucket.numel_tensor
    if numels is None or numels.dtype != acc_dtype:
        # an empty tensor's weight (0 / 0) counts as a 1-element tensor's: it moves nothing, and stays finite
        counts = [max(n, 1) for n in bucket.numels]
        numels = bucket.numel_tensor = torch.tensor(counts, dtype=acc_dtype, device=bucket.params[0].device)
    weights = numels * (k_dof + 1.0) / (sq_dists + numels * k_dof)
    old_totals = bucket.t_weight_stack
    totals = old_totals + weights
    one_minus_beta_w = weights / totals
    beta_w = old_totals / totals
    # every parameter's state["t_weight"] is a view of this stack
    bucket.t_weight_stack.copy_(totals * beta1)
    return one_minus_beta_w, beta_w


def _count_replacements(counters: list[Tensor], exp_avg_sqs: list[Tensor], max_exp_avg_sqs: list[Tensor]) -> None:
    """Add, per tensor, the number of elements whose ``v_max`` was replaced by ``v``.

    After ``v_max <- max(beta3 * v_max, v)`` an element was replaced exactly where ``v_max == v``.
    The counters are int64 tensors on the parameters' device: nothing syncs until they are read.
    """
    for counter, v, v_max in zip(counters, exp_avg_sqs, max_exp_avg_sqs):
        counter.add_(torch.count_nonzero(torch.eq(v_max, v)))


def _single_tensor_damsgrad(
    bucket: _Bucket,
    grads: list[Tensor],
    *,
    beta1: float,
    beta2: float,
    beta3: float,
    lr: float,
    weight_decay: float,
    eps: float,
    k_dof: float,
    track: bool,
) -> None:
    # in float32 for half-precision tensors, as on the other paths: k_dof * d alone can exceed float16
    acc_dtype = _accumulation_dtype(bucket.params[0].dtype)
    for i, param in enumerate(bucket.params):
        grad = grads[i]
        exp_avg = bucket.exp_avgs[i]
        exp_avg_sq = bucket.exp_avg_sqs[i]
        max_exp_avg_sq = bucket.max_exp_avg_sqs[i]
        step_t = bucket.state_steps[i]
        step_t += 1
        if weight_decay != 0:
            grad = grad.add(param, alpha=weight_decay)
        if math.isinf(k_dof):
            exp_avg.lerp_(grad, 1 - beta1)
        else:
            t_weight = bucket.t_weights[i]
            d = max(grad.numel(), 1)  # as on the other paths: an empty tensor's weight stays finite
            diff = grad.to(acc_dtype) - exp_avg
            sq_dist = diff.square_().div_(exp_avg_sq.to(acc_dtype) + eps).sum()
            w = (k_dof + 1.0) * d / (k_dof * d + sq_dist)
            new_total = t_weight + w
            exp_avg.lerp_(grad, (w / new_total).to(exp_avg.dtype))
            t_weight.copy_(new_total * beta1)
        exp_avg_sq.mul_(beta2).addcmul_(grad, grad, value=1 - beta2)
        if beta3 != 1.0:
            max_exp_avg_sq.mul_(beta3)
        torch.maximum(max_exp_avg_sq, exp_avg_sq, out=max_exp_avg_sq)
        if track:
            _count_replacements(bucket.counters[i : i + 1], [exp_avg_sq], [max_exp_avg_sq])

        step = _get_value(step_t)
        step_size = lr / (1 - beta1**step)
        bias_correction2_sqrt = (1 - beta2**step) ** 0.5
        denom = (max_exp_avg_sq.sqrt() / bias_correction2_sqrt).add_(eps)
        param.addcdiv_(exp_avg, denom, value=-step_size)


def _increment_steps(steps: list[Tensor]) -> None:
    if steps[0].is_cpu:
        # a CPU tensor scalar takes the fast overload instead of wrapping 1 once per tensor
        torch._foreach_add_(steps, torch.tensor(1.0), alpha=1.0)
    else:
        torch._foreach_add_(steps, 1)


# torch.compile(optimizer.step) runs it eagerly: traced, the step counts are tensors, and dynamo's
# fake tensors fail on _foreach_addcdiv_ with a list of them (stacked, on a "meta" device)
@torch._disable_dynamo
def _multi_tensor_damsgrad(
    bucket: _Bucket,
    grads: list[Tensor],
    *,
    beta1: float,
    beta2: float,
    beta3: float,
    lr: float,
    weight_decay: float,
    eps: float,
    k_dof: float,
    track: bool,
) -> None:
    params = bucket.params
    # a compiled step hands a tensor lr over as it is (this function runs untraced)
    lr = lr.item() if isinstance(lr, Tensor) else lr
    if weight_decay != 0:
        grads = list(torch._foreach_add(grads, params, alpha=weight_decay))
    if math.isinf(k_dof):
        torch._foreach_lerp_(bucket.exp_avgs, grads, 1 - beta1)
    else:
        # before the step counts: where the compiled reduction fails (a compiler gone after dynamo's
        # reset), nothing has changed
        one_minus_beta_w, _ = _t_momentum_weights(bucket, grads, beta1=beta1, eps=eps, k_dof=k_dof)
        torch._foreach_lerp_(bucket.exp_avgs, grads, one_minus_beta_w.to(params[0].dtype).unbind())
    _increment_steps(bucket.state_steps)
    torch._foreach_mul_(bucket.exp_avg_sqs, beta2)
    torch._foreach_addcmul_(bucket.exp_avg_sqs, grads, grads, 1 - beta2)
    del grads
    if beta3 != 1.0:
        # v_max decays by the number v decays by above (torch's Adam gives beta2 as a Python number),
        # which half precision rounds: so beta3 = beta2 keeps v_max = v, Adam, in every dtype
        half = params[0].dtype in _HALF_DTYPES
        torch._foreach_mul_(bucket.max_exp_avg_sqs, beta3 if half else _scalar(beta3, params[0].device))
    torch._foreach_maximum_(bucket.max_exp_avg_sqs, bucket.exp_avg_sqs)
    if track:
        _count_replacements(bucket.counters, bucket.exp_avg_sqs, bucket.max_exp_avg_sqs)

    step_values = [_get_value(step) for step in bucket.state_steps]
    step_sizes = [-lr / (1 - beta1**step) for step in step_values]
    bias_correction2_sqrt = [(1 - beta2**step) ** 0.5 for step in step_values]
    denom = torch._foreach_sqrt(bucket.max_exp_avg_sqs)
    torch._foreach_div_(denom, bias_correction2_sqrt)
    torch._foreach_add_(denom, eps)
    torch._foreach_addcdiv_(params, bucket.exp_avgs, denom, step_sizes)


def _fused_damsgrad(
    bucket: _Bucket,
    grads: list[Tensor],
    *,
    beta1: float,
    beta2: float,
    beta3: float,
    lr: float,
    weight_decay: float,
    eps: float,
    k_dof: float,
    track: bool,
) -> None:
    params = bucket.params
    device = params[0].device
    # the kernel pairs elements in memory order, so a gradient laid out otherwise than its parameter is copied
    if not (bucket.contiguous and all(map(Tensor.is_contiguous, grads))):
        grads = [_like(p, g) for p, g in zip(params, grads)]
    decayed_grads = grads
    if not math.isinf(k_dof):
        # first: where the compiled reduction fails (a compiler gone after dynamo's reset), nothing has changed
        if weight_decay != 0:
            decayed_grads = list(torch._foreach_add(grads, params, alpha=weight_decay))
        one_minus_beta_w, _ = _t_momentum_weights(bucket, decayed_grads, beta1=beta1, eps=eps, k_dof=k_dof)
    # torch's fused AMSGrad kernel computes max(v_max, v): scaling v_max by beta3 first makes it d-AmsGrad.
    if beta3 != 1.0:
        torch._foreach_mul_(bucket.max_exp_avg_sqs, _scalar(beta3, device))
    _increment_steps(bucket.state_steps)
    bucket.host_steps = [step + 1.0 for step in bucket.host_steps]
    kernel = dict(amsgrad=True, beta2=beta2, weight_decay=weight_decay, eps=eps, maximize=False)
    everything = range(len(params))
    if math.isinf(k_dof):
        _fused_adam(bucket, grads, everything, lr=lr, beta1=beta1, **kernel)
    else:
        alone: list[int] = []
        if device.type == "cpu" and max(bucket.numels) > _CHUNK:
            # A large CPU tensor steps on its own with beta_w as the kernel's beta1, which saves a pass
            # over m. Reading beta_w costs no device sync on the CPU.
            # in float64: the kernel takes 1 - beta1 from it, and beta_w near 1 in float32 would round
            # away the digits of 1 - beta_w that weigh an outlier's gradient
            factors = (1.0 - one_minus_beta_w.double()).tolist()
            for i, n in enumerate(bucket.numels):
                # beta_w = 1 (w = 0: an infinite distance) would make that correction 0 / 0
                if n > _CHUNK and factors[i] < 1.0:
                    correction = _bias_correction_ratio(factors[i], beta1, bucket.host_steps[i])
                    _fused_adam(bucket, grads, [i], lr=lr * correction, beta1=factors[i], **kernel)
                    alone.append(i)
        rest = [i for i in everything if i not in alone] if alone else everything
        if rest:
            # The kernel applies m <- b * m + (1 - b) * g with b = _KERNEL_BETA1. Moving m beforehand
            # to m' = m + c * (g - m), c = ((1 - beta_w) - (1 - b)) / b, makes that
            # beta_w * m + (1 - beta_w) * g. With b close to 1, c lies in (-2^-24, 1]: m' barely
            # extrapolates, so an outlier's g costs m only about 2^-48 |g| to cancellation (with
            # b = beta1 = 0.9 its c would be near 1 - 1 / 0.9, and m' as large as 0.1 |g|). c is taken
            # from 1 - beta_w, not as 1 - beta_w / b, which cancels for beta_w near 1.
            rest_weights = one_minus_beta_w[rest] if alone else one_minus_beta_w
            pre_weights = ((rest_weights - (1.0 - _KERNEL_BETA1)) / _KERNEL_BETA1).to(params[0].dtype).unbind()
            exp_avgs = [bucket.exp_avgs[i] for i in rest] if alone else bucket.exp_avgs
            rest_grads = [decayed_grads[i] for i in rest] if alone else decayed_grads
            torch._foreach_lerp_(exp_avgs, rest_grads, pre_weights)
            # the lr's correction depends on the step count
            by_step: dict[float, list[int]] = {}
            for i in rest:
                by_step.setdefault(bucket.host_steps[i], []).append(i)
            for step, indices in by_step.items():
                correction = _bias_correction_ratio(_KERNEL_BETA1, beta1, step)
                _fused_adam(bucket, grads, indices, lr=lr * correction, beta1=_KERNEL_BETA1, **kernel)
        del decayed_grads
    if track:
        _count_replacements(bucket.counters, bucket.exp_avg_sqs, bucket.max_exp_avg_sqs)


def _bias_correction_ratio(kernel_beta1: float, beta1: float, step: float) -> float:
    """``(1 - kernel_beta1**t) / (1 - beta1**t)``: torch's kernel divides ``lr`` by the first, so ``lr``
    times this ratio divides the step by the second, the bias correction of the paper's ``beta1``."""
    return (1.0 - kernel_beta1**step) / (1.0 - beta1**step)


def _like(param: Tensor, tensor: Tensor) -> Tensor:
    """``tensor``, or a copy of it laid out in memory as ``param`` is (strides included)."""
    return tensor if tensor.stride() == param.stride() else torch.empty_like(param).copy_(tensor)


def _fused_adam(bucket: _Bucket, grads: list[Tensor], indices: range | list[int], **hyperparameters: Any) -> None:
    """torch's fused Adam kernel on the tensors of the bucket at ``indices``."""
    lists: tuple[list[Tensor], ...] = (
        bucket.params,
        grads,
        bucket.exp_avgs,
        bucket.exp_avg_sqs,
        bucket.max_exp_avg_sqs,
        bucket.state_steps,
    )
    if len(indices) != len(bucket.params):
        lists = tuple([tensors[i] for i in indices] for tensors in lists)
    torch._fused_adam_(*lists, **hyperparameters)


def _loaded_count(value: Any) -> float | None:
    """A saved ``step`` or ``t_weight`` as a number, or ``None`` unless it is one finite number >= 0
    (a tensor of one element, as torch saves them, or a Python number, as older torch did)."""
    if isinstance(value, Tensor):
        if value.numel() != 1 or value.is_complex() or value.dtype == torch.bool:
            return None
        value = value.item()
    return float(value) if _is_number(value) and 0.0 <= value < math.inf else None


_StepFunction = Callable[..., None]

#: implementation paths by name; ``DAmsGrad._path`` picks one per step
IMPLEMENTATIONS: dict[str, _StepFunction] = {
    "single_tensor": _single_tensor_damsgrad,
    "foreach": _multi_tensor_damsgrad,
    "fused": _fused_damsgrad,
}


class DAmsGrad(Optimizer):
    """d-AmsGrad (Kobayashi), optionally with t-Adam's Student-t first momentum (td-AmsGrad).

    ``beta3 <= beta2`` reproduces :class:`torch.optim.Adam`, ``beta3 = 1`` reproduces
    ``torch.optim.Adam(amsgrad=True)``; values in between decay the maximum second momentum so the
    learning rate recovers when gradients shrink.

    :param params: iterable of parameters or param groups (each group may set its own ``lr``,
        ``betas``, ``beta3``, ``eps``, ``weight_decay``, ``k_dof``)
    :param lr: learning rate
    :param betas: decay rates ``(beta1, beta2)`` of the first and second momentum, each in [0, 1)
    :param beta3: decay rate of the maximum second momentum, in [0, 1]
    :param eps: term added to the denominator, and to ``v`` in t-Adam's distance; with ``eps = 0`` an
        element whose ``v`` is 0 gives 0 / 0 (NaN), as in torch's Adam, and with a finite ``k_dof`` that
        NaN reaches its whole tensor's weight
    :param weight_decay: L2 penalty added to the gradient (as ``torch.optim.Adam``'s ``weight_decay``)
    :param k_dof: degrees of freedom per element of t-Adam's Student-t momentum; ``math.inf`` gives
        the usual exponential moving average
    :param foreach: ``True`` forces the multi-tensor path, ``False`` the per-tensor loop (as in
        torch); ``None`` lets the optimizer pick
    :param fused: ``True`` forces the path on torch's fused Adam kernel (on devices other than CPU and
        CUDA with ``k_dof = inf`` only), ``False`` rules it out; ``None`` with ``foreach=None`` picks it
        wherever the kernel takes the parameters on CPU and CUDA (real floating point tensors without
        gaps in memory), else foreach
    :param compiled: with a finite ``k_dof``, on the foreach and fused paths, reduce each CPU tensor of
        more than 65,536 elements (t-Adam's ``sum((g - m)^2 / (v + eps))``) in one loop that
        ``torch.compile`` generates instead of four torch ops per chunk: the fastest td-AmsGrad on
        large CPU models, summed in float64. The first step compiles it (seconds; inductor caches it
        on disk) and needs what inductor needs, a C++ compiler: where it fails, that step raises a
        ``RuntimeError`` before changing anything. Off by default, as torch's optimizers never compile
        unasked
    :param track_replacements: count how often ``v_max`` is replaced by ``v_t``, for
        :meth:`replacement_rate`; also settable later as the attribute of that name (the SB3
        callback :class:`~sb3_damsgrad.VmaxReplacementCallback` turns it on). Off by default because
        counting reads ``v`` and ``v_max`` once more per step; the counters stay on the device.
    :param track_every: count on every this many steps only (the attribute of that name can be
        changed later); the rates are then exact over the counted steps, at a fraction of the cost
    """

    def __init__(
        self,
        params: ParamsT = NO_PARAMS,
        lr: float | Tensor = 1e-3,
        betas: tuple[float, float] = (0.9, 0.999),
        beta3: float = 0.99999,
        eps: float = 1e-8,
        weight_decay: float = 0.0,
        k_dof: float = math.inf,
        *,
        foreach: bool | None = None,
        fused: bool | None = None,
        compiled: bool = False,
        track_replacements: bool = False,
        track_every: int = 1,
    ) -> None:
        if params is NO_PARAMS:
            name = type(self).__name__
            raise TypeError(
                f"{name}() needs the parameters to optimize; to give SB3 this optimizer, pass the class itself: "
                f"policy_kwargs=dict(optimizer_class={name}), not {name}()"
            )
        defaults = dict(
            lr=lr,
            betas=tuple(betas) if isinstance(betas, (tuple, list)) else betas,
            beta3=beta3,
            eps=eps,
            weight_decay=weight_decay,
            k_dof=float(k_dof) if _is_number(k_dof) else k_dof,
            foreach=foreach,
            fused=fused,
            compiled=compiled,
        )
        validate_hyperparameters(defaults)
        self.track_replacements = track_replacements
        self.track_every = track_every
        self._steps_taken = 0
        self._validated: dict[int, tuple[Any, ...]] = {}
        self._cache: dict[int, tuple[tuple[int, ...], list[_Bucket]]] = {}
        self._counters: dict[Tensor, Tensor] = {}
        self._counted: dict[Tensor, int] = {}
        super().__init__(params, defaults)

    def __call__(self, *args: Any, **kwargs: Any) -> None:
        name = type(self).__name__
        raise TypeError(
            f"a {name} instance was called as if it were its class: give SB3 the class, "
            f"policy_kwargs=dict(optimizer_class={name}, optimizer_kwargs=...), not an optimizer"
        )

    # ------------------------------------------------------------------ setup and validation
    def add_param_group(self, param_group: dict[str, Any]) -> None:
        """Add a param group after validating its hyperparameters (see :class:`DAmsGrad`).

        :param param_group: the group: ``params`` and any hyperparameter to override
        """
        merged = {**self.defaults, **{k: v for k, v in param_group.items() if k != "params"}}
        validate_hyperparameters(merged)
        params = param_group["params"]
        if isinstance(params, set):  # refused as torch refuses it; list() below would hide the set
            raise TypeError(
                "optimizer parameters need to be organized in ordered collections, but the ordering of tensors "
                "in sets will change between runs. Please use a list instead."
            )
        # a generator could be read only once: torch's Optimizer takes a list too
        param_group["params"] = params = [params] if isinstance(params, Tensor) else list(params)
        # (name, tensor) pairs as torch takes them; anything else torch's add_param_group refuses
        tensors = [p[1] if isinstance(p, tuple) and len(p) == 2 else p for p in params]
        tensors = [p for p in tensors if isinstance(p, Tensor)]
        _check_k_dof_fits(merged["k_dof"], tensors)
        if merged["fused"]:
            for p in tensors:
                self._check_fused(p, merged["k_dof"])
        if "betas" in param_group:
            param_group["betas"] = tuple(param_group["betas"])
        if _is_number(param_group.get("k_dof")):
            param_group["k_dof"] = float(param_group["k_dof"])
        super().add_param_group(param_group)
        if getattr(self, "_cache", None) is not None:
            self._drop_cache()

    @property
    def track_replacements(self) -> bool:
        """Whether replacements are counted (see :class:`DAmsGrad`)."""
        return self._track_replacements

    @track_replacements.setter
    def track_replacements(self, value: bool) -> None:
        self._track_replacements = validate_flag("track_replacements", value)

    @property
    def track_every(self) -> int:
        """Replacements are counted on every this many steps (see :class:`DAmsGrad`)."""
        return self._track_every

    @track_every.setter
    def track_every(self, value: int) -> None:
        self._track_every = validate_track_every(value)

    def _check_group(self, index: int, group: dict[str, Any]) -> None:
        """Validate a param group's hyperparameters again if they changed since its last step (an LR
        schedule or a user may edit ``param_groups``, a tensor ``lr`` in place)."""
        lr, betas = group["lr"], group["betas"]
        key = (
            (id(lr), lr._version) if isinstance(lr, Tensor) else lr,
            # a copy: a list edited in place would still equal the key it is stored in
            tuple(betas) if isinstance(betas, list) else betas,
            group["beta3"],
            group["eps"],
            group["weight_decay"],
            group["k_dof"],
            # with their types: 1 == True, and a flag edited from True to 1 would skip the check
            *((group[flag], type(group[flag])) for flag in _PATH_KEYS),
            len(group),  # a key added: one of Adam's own
        )
        if self._validated.get(index) == key:
            return
        try:
            validate_hyperparameters(group)
        except ValueError as error:
            raise ValueError(f"param group {index}: {error}") from None
        self._validated[index] = key

    def _check_new_buckets(self, index: int, group: dict[str, Any], params: list[Tensor]) -> None:
        """What the group's buckets are built for: checked when they are built anew, for new parameters
        (appended, swapped in, given a gradient), a new ``k_dof`` or changed path flags (``foreach``,
        ``fused``, ``compiled``).

        :param index: the group's index
        :param group: the param group
        :param params: its parameters with a gradient
        """
        try:
            _check_k_dof_fits(group["k_dof"], params)
        except ValueError as error:
            raise ValueError(f"param group {index}: {error}") from None
        if self._path(group, params) == "fused":
            for p in params:
                self._check_fused(p, group["k_dof"])
        if group["compiled"] and not math.isinf(group["k_dof"]):
            # each bucket (device and dtype) takes its own path, as _buckets builds them
            dtypes = set()
            for kind in self._by_kind(params).values():
                kind_params = [params[i] for i in kind]
                if self._path(group, kind_params) != "single_tensor":
                    dtypes |= {p.dtype for p in kind_params if p.device.type == "cpu" and p.numel() > _CHUNK}
            for dtype in dtypes:
                _check_compiles(dtype, group["eps"])

    @staticmethod
    def _check_fused(p: Tensor, k_dof: float) -> None:
        devices = _get_fused_kernels_supported_devices()
        if p.device.type not in devices or not torch.is_floating_point(p) or p.is_complex():
            raise RuntimeError(
                f"fused=True needs real floating point parameters on one of {devices}; got {p.dtype} on {p.device.type}"
            )
        if not math.isinf(k_dof) and p.device.type not in _T_FUSED_DEVICES:
            raise RuntimeError(
                f"fused=True with a finite k_dof needs parameters on one of {_T_FUSED_DEVICES}, not {p.device.type}: "
                "the t-momentum runs torch's kernel with beta1 = 1 - 2^-24, whose bias correction needs the float64 "
                "arithmetic of those devices' kernels (use foreach=True)"
            )
        if not _is_dense(p):
            raise RuntimeError(
                f"fused=True needs parameters without gaps in memory; got shape {tuple(p.shape)} with strides "
                f"{p.stride()} (use foreach=True, or a contiguous copy of the parameter)"
            )

    def __getstate__(self) -> dict[str, Any]:
        state = super().__getstate__()
        # a copy keeps counting as the original does (the counts themselves stay with the original)
        state.update(track_replacements=self.track_replacements, track_every=self.track_every)
        state["_steps_taken"] = self._steps_taken
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        # torch's load_state_dict comes through here too, on a live optimizer whose counts must survive
        super().__setstate__(state)
        for name, default in (("track_replacements", False), ("track_every", 1)):
            if name in self.__dict__:  # from __getstate__: the property checks it
                setattr(self, name, self.__dict__.pop(name))
            self.__dict__.setdefault(f"_{name}", default)
        self.__dict__.setdefault("_validated", {})
        self.__dict__.setdefault("_steps_taken", 0)
        self.__dict__.setdefault("_counters", {})
        self.__dict__.setdefault("_counted", {})
        self._cache = {}
        for group in self.param_groups:
            group.setdefault("foreach", None)
            group.setdefault("fused", None)
            group.setdefault("compiled", False)

    @staticmethod
    def _path(group: dict[str, Any], params: list[Tensor]) -> str:
        """The implementation path for these parameters: forced by ``fused`` / ``foreach``, or the
        fastest one that serves them (fused, then foreach, then the per-tensor loop)."""
        if group["fused"]:
            return "fused"
        if group["foreach"] is not None:
            return "foreach" if group["foreach"] else "single_tensor"
        fused, foreach = _default_to_fused_or_foreach(params, differentiable=False, use_fused=group["fused"] is None)
        # elsewhere (MPS, XPU) torch's kernel is not what this project has tested, nor one torch defaults to
        if fused and all(_is_dense(p) and p.device.type in _T_FUSED_DEVICES for p in params):
            return "fused"
        native = all(type(p) in (Tensor, torch.nn.Parameter) for p in params)
        return "foreach" if foreach or native else "single_tensor"

    def implementation(self, group_index: int = 0) -> str:
        """The path a param group steps with: ``"fused"``, ``"foreach"`` or ``"single_tensor"``.

        :param group_index: index of the param group
        """
        group = self.param_groups[group_index]
        return self._path(group, group["params"])

    # ------------------------------------------------------------------ state
    @staticmethod
    def _cache_key(group: dict[str, Any], params: list[Tensor]) -> tuple[Any, ...]:
        # k_dof too: the buckets are built (and the fused path checked) for a finite or an infinite one,
        # and whether k_dof * numel fits the dtype is checked where they are built
        return (group["foreach"], group["fused"], group["compiled"], group["k_dof"], *(id(p) for p in params))

    def _cached_buckets(self, index: int, group: dict[str, Any], params: list[Tensor]) -> list[_Bucket] | None:
        """The group's buckets of the previous step, if they still serve these parameters and state."""
        cached = self._cache.get(index)
        if cached is not None and cached[0] == self._cache_key(group, params):
            if all(self._holds_state_of(bucket) for bucket in cached[1]):
                return cached[1]
        return None

    def _buckets(self, index: int, group: dict[str, Any], params: list[Tensor]) -> list[_Bucket]:
        """The group's parameters with a gradient, by device and dtype, with their state (built anew)."""
        cached = self._cache.get(index)
        if cached is not None:
            self._flush_counted(cached[1])
        key = self._cache_key(group, params)
        by_kind = self._by_kind(params)
        buckets = [self._new_bucket(group, [params[i] for i in indices], indices) for indices in by_kind.values()]
        self._cache[index] = (key, buckets)
        return buckets

    @staticmethod
    def _by_kind(params: list[Tensor]) -> dict[tuple[torch.device, torch.dtype], list[int]]:
        """The positions of ``params``, by device and dtype: the buckets of a step."""
        by_kind: dict[tuple[torch.device, torch.dtype], list[int]] = {}
        for i, p in enumerate(params):
            by_kind.setdefault((p.device, p.dtype), []).append(i)
        return by_kind

    def _holds_state_of(self, bucket: _Bucket) -> bool:
        """Whether the bucket still holds the optimizer's state tensors (a user may clear or replace them)."""
        for p, state, m, v, v_max, step, t_weight in zip(
            bucket.params,
            bucket.states,
            bucket.exp_avgs,
            bucket.exp_avg_sqs,
            bucket.max_exp_avg_sqs,
            bucket.state_steps,
            bucket.t_weights,
        ):
            if id(self.state.get(p)) != id(state):  # (not `is`: mypy would narrow state to Optional)
                return False
            if (
                state.get("exp_avg") is not m
                or state.get("exp_avg_sq") is not v
                or state.get("max_exp_avg_sq") is not v_max
                or state.get("step") is not step
                or state.get("t_weight") is not t_weight
            ):
                return False
        return True

    def _new_bucket(self, group: dict[str, Any], params: list[Tensor], indices: list[int]) -> _Bucket:
        path = self._path(group, params)
        fused = path == "fused"  # step has refused what fused=True cannot take
        beta1 = group["betas"][0]
        step_dtype = _get_scalar_dtype(is_fused=fused)
        # torch's fused kernel reads `step` on the parameter's device; the other paths read it on the host
        step_device = params[0].device if fused else torch.device("cpu")
        for p in params:
            state = self.state[p]
            if len(state) == 0:
                zeros = [torch.zeros_like(p, memory_format=torch.preserve_format) for _ in range(3)]
                state["step"] = torch.zeros((), dtype=step_dtype)
                state["exp_avg"], state["exp_avg_sq"], state["max_exp_avg_sq"] = zeros
                state["t_weight"] = _initial_t_weight(p, beta1)
            if state["step"].device != step_device or state["step"].dtype != step_dtype:
                state["step"] = state["step"].to(device=step_device, dtype=step_dtype)
            if fused:
                for key in ("exp_avg", "exp_avg_sq", "max_exp_avg_sq"):
                    state[key] = _like(p, state[key])
        states = [self.state[p] for p in params]
        # a copy made before t_weight was kept in float32 holds it in the parameter's dtype
        acc_dtype = _accumulation_dtype(params[0].dtype)
        t_weight_stack = torch.stack([s["t_weight"].to(acc_dtype) for s in states])
        for s, view in zip(states, t_weight_stack.unbind()):
            s["t_weight"] = view
        return _Bucket(
            path=path,
            indices=indices,
            params=params,
            states=states,
            exp_avgs=[s["exp_avg"] for s in states],
            exp_avg_sqs=[s["exp_avg_sq"] for s in states],
            max_exp_avg_sqs=[s["max_exp_avg_sq"] for s in states],
            state_steps=[s["step"] for s in states],
            t_weights=[s["t_weight"] for s in states],
            t_weight_stack=t_weight_stack,
            numels=[p.numel() for p in params],
            host_steps=torch.stack([s["step"] for s in states]).tolist() if fused else [],
            contiguous=all(p.is_contiguous() for p in params),
            compiled=bool(group["compiled"]),
        )

    def state_dict(self) -> dict[str, Any]:
        """torch's state dict, plus ``steps_taken``: the number of steps, which sets the steps that
        ``track_every`` counts replacements on, so that a resumed run counts on the same steps.

        :return: the state dict
        """
        state_dict = super().state_dict()
        state_dict["steps_taken"] = self._steps_taken
        return state_dict

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        """Load a DAmsGrad or :class:`torch.optim.Adam` state dict.

        From an Adam state dict (with or without ``amsgrad``) the moments carry over, a missing
        ``max_exp_avg_sq`` starts from ``exp_avg_sq``, ``beta3`` / ``k_dof`` keep the values
        this optimizer was built with, and the count of steps taken (see :meth:`state_dict`) is the
        largest saved ``step``. The implementation path (``foreach``, ``fused``, ``compiled``) stays this optimizer's own.

        :param state_dict: the state dict
        """
        own = [{key: group[key] for key in ("beta3", "k_dof", *_PATH_KEYS)} for group in self.param_groups]
        loaded: dict[str, Any] = {}

        def check(optimizer: Optimizer, state_dict: dict[str, Any]) -> None:
            # the last pre-hook: it sees the dict the caller's hooks made, and raises before anything is loaded
            for index, (saved, kept, group) in enumerate(zip(state_dict["param_groups"], own, self.param_groups)):
                self._check_loadable(index, saved, kept, state_dict["state"], group["params"])
            loaded["steps_taken"] = self._loaded_steps_taken(state_dict)
            self._drop_cache()
            loaded["groups"] = state_dict["param_groups"]
            loaded["t_weights"] = {
                key: state["t_weight"]
                for key, state in state_dict["state"].items()
                if isinstance(state.get("t_weight"), Tensor)
            }

        def complete(optimizer: Optimizer) -> None:
            # the first post-hook: the caller's see the state as it will step
            self._complete_loaded(loaded["groups"], own, loaded["t_weights"])
            self._steps_taken = loaded["steps_taken"]

        handles = (
            self.register_load_state_dict_pre_hook(check),
            self.register_load_state_dict_post_hook(complete, prepend=True),
        )
        try:
            super().load_state_dict(state_dict)
        finally:
            for handle in handles:
                handle.remove()

    def _complete_loaded(
        self, saved_groups: list[dict[str, Any]], own: list[dict[str, Any]], saved_t_weights: dict[Any, Tensor]
    ) -> None:
        """Make a loaded state DAmsGrad's: this optimizer's ``beta3`` / ``k_dof`` where the saved groups
        have none and its own path always, no Adam-only keys, ``v_max`` and ``t_weight`` for every state."""
        for group, saved, kept in zip(self.param_groups, saved_groups, own):
            for key, value in kept.items():
                if key not in saved or key in _PATH_KEYS:
                    group[key] = value
            for adam_only in _ADAM_ONLY_KEYS:
                group.pop(adam_only, None)
            beta1 = group["betas"][0]
            for key, p in zip(saved["params"], group["params"]):
                state = self.state.get(p)
                if not state:
                    continue
                if not isinstance(state["step"], Tensor):
                    state["step"] = torch.tensor(float(state["step"]), dtype=_get_scalar_dtype())
                if "max_exp_avg_sq" not in state:
                    state["max_exp_avg_sq"] = state["exp_avg_sq"].clone(memory_format=torch.preserve_format)
                if key in saved_t_weights:
                    # torch's loading cast it to the parameter's dtype, which rounds a float32 weight
                    state["t_weight"] = saved_t_weights[key].to(p.device, _accumulation_dtype(p.dtype), copy=True)
                elif "t_weight" not in state:
                    state["t_weight"] = _initial_t_weight(p, beta1)

    @staticmethod
    def _check_loadable(
        index: int, saved: dict[str, Any], kept: dict[str, Any], states: dict[Any, Any], params: list[Tensor]
    ) -> None:
        """Raise before anything is loaded if a saved param group or its state cannot resume here."""
        missing = [key for key in _GROUP_KEYS if key not in saved and key not in kept]
        if missing:
            raise ValueError(f"state_dict param group {index} lacks {missing}: it is not from DAmsGrad or torch.optim.Adam")
        # NAdam's and RAdam's groups have Adam's hyperparameters, but neither beta3 (DAmsGrad) nor amsgrad (Adam, AdamW)
        if "beta3" not in saved and "amsgrad" not in saved:
            raise ValueError(
                f"state_dict param group {index} has neither beta3 nor amsgrad: it is not from DAmsGrad or "
                "torch.optim.Adam (NAdam's or RAdam's moments do not step as Adam's)"
            )
        if saved.get("maximize"):
            raise ValueError(f"state_dict param group {index} has maximize=True: DAmsGrad only minimizes")
        if saved.get("decoupled_weight_decay") and saved["weight_decay"] != 0:
            raise ValueError(
                f"state_dict param group {index} has decoupled_weight_decay=True (AdamW): DAmsGrad's "
                "weight_decay is Adam's L2 penalty, so resuming would change the training"
            )
        validate_hyperparameters({**kept, **{key: saved[key] for key in _GROUP_KEYS if key in saved}})
        for key, param in zip(saved["params"], params):
            state = states.get(key)
            where = f"for parameter {key} of param group {index}"
            if state is None or (isinstance(state, dict) and not state):
                continue
            if not isinstance(state, dict):
                raise RuntimeError(f"state_dict's state {where} is a {type(state).__name__}, not a dict")
            lacking = {"exp_avg", "exp_avg_sq", "step"} - state.keys()
            if lacking:
                raise RuntimeError(f"state_dict lacks {sorted(lacking)} {where}")
            for name in ("exp_avg", "exp_avg_sq", "max_exp_avg_sq"):
                moment = state.get(name, param)
                if not isinstance(moment, Tensor):
                    raise RuntimeError(f"state_dict's {name} {where} is a {type(moment).__name__}, not a tensor")
                if moment.shape != param.shape:
                    raise RuntimeError(
                        f"state_dict's {name} {where} has shape {tuple(moment.shape)}, the parameter "
                        f"{tuple(param.shape)}: it is another model's state"
                    )
            # DAmsGrad saves t_weight as a tensor; torch saved step as a number before 1.12
            for name, kinds in (("step", (Tensor, numbers.Real)), ("t_weight", Tensor)):
                if name in state and (not isinstance(state[name], kinds) or _loaded_count(state[name]) is None):
                    raise RuntimeError(f"state_dict's {name} {where} is {state[name]!r}: it must be one finite number >= 0")

    @staticmethod
    def _loaded_steps_taken(state_dict: dict[str, Any]) -> int:
        """The saved count of steps taken; from a state dict without one (torch Adam's), the largest ``step``."""
        if "steps_taken" not in state_dict:
            steps = [_loaded_count(state.get("step")) for state in state_dict["state"].values() if isinstance(state, dict)]
            return int(max((step for step in steps if step is not None), default=0))
        steps_taken = state_dict["steps_taken"]
        if not isinstance(steps_taken, (int, np.integer)) or isinstance(steps_taken, bool) or steps_taken < 0:
            raise RuntimeError(f"state_dict's steps_taken={steps_taken!r} must be an integer >= 0")
        return int(steps_taken)

    # ------------------------------------------------------------------ the step
    @torch.no_grad()
    def step(self, closure: Callable[[], float] | None = None) -> float | None:  # type: ignore[override]
        """Perform one optimization step.

        Every gradient is checked before any parameter or state changes.

        :param closure: re-evaluates the model and returns the loss
        :return: the loss returned by ``closure``, if given
        """
        self._refuse_graph_capture()
        loss = None
        if closure is not None:
            with torch.enable_grad():
                loss = closure()

        stepped: list[tuple[int, dict[str, Any], list[Tensor], list[Tensor], list[_Bucket] | None]] = []
        for index, group in enumerate(self.param_groups):
            params = [p for p in group["params"] if p.grad is not None]
            if not params:
                continue
            grads = cast(list[Tensor], [p.grad for p in params])
            for p, g in zip(params, grads):
                if g.is_sparse:
                    raise RuntimeError("DAmsGrad does not support sparse gradients")
                if p.is_complex():
                    raise RuntimeError("DAmsGrad does not support complex parameters")
                if g.dtype != p.dtype:  # (torch lets a parameter's grad_dtype differ)
                    raise RuntimeError(f"DAmsGrad needs each gradient in its parameter's dtype: got {g.dtype} for {p.dtype}")
            self._check_group(index, group)
            buckets = self._cached_buckets(index, group, params)
            if buckets is None:
                self._check_new_buckets(index, group, params)
            stepped.append((index, group, params, grads, buckets))

        track = self.track_replacements and self._steps_taken % self.track_every == 0
        for index, group, params, grads, buckets in stepped:
            if buckets is None:
                buckets = self._buckets(index, group, params)
            beta1, beta2 = group["betas"]
            hyperparameters = dict(
                beta1=beta1,
                beta2=beta2,
                beta3=group["beta3"],
                lr=_get_value(group["lr"]),
                weight_decay=group["weight_decay"],
                eps=group["eps"],
                k_dof=group["k_dof"],
                track=track,
            )
            for bucket in buckets:
                if track:
                    self._attach_counters(bucket)
                bucket_grads = grads if len(buckets) == 1 else [grads[i] for i in bucket.indices]
                IMPLEMENTATIONS[bucket.path](bucket, bucket_grads, **hyperparameters)
                if track:  # after: a bucket whose step raised (a failed compile) counted nothing
                    bucket.counted_steps += 1
        # last: a step that raised before it changed anything (a compile that failed) is not counted
        self._steps_taken += 1
        return loss

    def _refuse_graph_capture(self) -> None:
        """Raise while a CUDA / XPU graph is being captured, as torch's optimizers do without
        ``capturable``: the loop and foreach paths keep step counts on the host, so a replayed graph
        would repeat the captured step's bias corrections."""
        if torch.compiler.is_compiling():  # inductor decides on graphs itself, as for torch's optimizers
            return
        accelerator = torch.accelerator.current_accelerator(check_available=True)
        if accelerator is not None and accelerator.type in ("cuda", "xpu"):
            if torch.accelerator.current_stream().is_capturing():
                raise RuntimeError(
                    f"Attempting {accelerator.type.upper()} graph capture of step() for an instance of "
                    f"{type(self).__name__}, which cannot be captured (it has no capturable mode)"
                )

    # ------------------------------------------------------------------ replacement diagnostics
    def _flush_counted(self, buckets: list[_Bucket]) -> None:
        """Move the count of tracked steps of cached buckets into the per-parameter element totals."""
        for bucket in buckets:
            if bucket.counted_steps == 0:  # its parameters may have no counters at all
                continue
            for p, n in zip(bucket.params, bucket.numels):
                self._counted[p] += bucket.counted_steps * n
            bucket.counted_steps = 0

    def _drop_cache(self) -> None:
        self._flush_all_counted()
        self._cache.clear()

    def _flush_all_counted(self) -> None:
        for _, buckets in self._cache.values():
            self._flush_counted(buckets)

    def _attach_counters(self, bucket: _Bucket) -> None:
        if len(bucket.counters) == len(bucket.params):
            return
        for p in bucket.params:
            if p not in self._counters:
                self._counters[p] = torch.zeros((), dtype=torch.int64, device=p.device)
                self._counted[p] = 0
        bucket.counters = [self._counters[p] for p in bucket.params]

    def replacement_counts(self, reset: bool = True) -> list[ReplacementCount]:
        """Per parameter tensor: how many elements had ``v_max`` replaced by ``v_t`` since the last reset.

        Syncs once per device.

        :param reset: zero the counters afterwards
        :return: one :class:`ReplacementCount` per parameter that was stepped while tracking
        """
        if not self.track_replacements and not self._counters:
            raise RuntimeError("replacement tracking is off: set track_replacements=True on the optimizer")
        self._flush_all_counted()
        group_of = {p: i for i, group in enumerate(self.param_groups) for p in group["params"]}
        by_device: dict[torch.device, list[Tensor]] = {}
        for p in self._counters:
            by_device.setdefault(p.device, []).append(p)
        counts: list[ReplacementCount] = []
        for params in by_device.values():
            values = torch.stack([self._counters[p] for p in params]).tolist()
            for p, replaced in zip(params, values):
                counts.append(ReplacementCount(p, group_of.get(p, -1), replaced, self._counted[p]))
        if reset:
            for p, counter in self._counters.items():
                counter.zero_()
                self._counted[p] = 0
        return counts

    def replacement_rate(self) -> float:
        """Fraction of elements, over all parameters and the counted steps since the counters were last
        reset (by this, :meth:`replacement_counts` or :meth:`group_replacement_rates`), whose ``v_max``
        was replaced by ``v_t`` (that is, ``v_t >= beta3 * v_max_{t-1}``). Resets the counters.

        :return: the fraction, or ``nan`` if no step was counted
        """
        counts = self.replacement_counts(reset=True)
        total = sum(c.total for c in counts)
        return sum(c.replaced for c in counts) / total if total else math.nan

    def group_replacement_rates(self, reset: bool = True) -> list[float]:
        """:meth:`replacement_rate` per param group (``nan`` for a group that was not stepped).

        :param reset: zero the counters afterwards
        """
        replaced = [0] * len(self.param_groups)
        total = [0] * len(self.param_groups)
        for c in self.replacement_counts(reset=reset):
            if c.group_index < 0:  # a parameter no longer in any group
                continue
            replaced[c.group_index] += c.replaced
            total[c.group_index] += c.total
        return [r / t if t else math.nan for r, t in zip(replaced, total)]
