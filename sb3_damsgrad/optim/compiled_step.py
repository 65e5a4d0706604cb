"""The whole step of CPU tensors as one loop nest that inductor generates (``compiled=True``).

At SB3's sizes (tensors of a few thousand elements) the eager td-AmsGrad step is some thirty torch ops
of a few µs each, whatever the tensors' size. With ``compiled=True`` the CPU tensors of one dtype take
one function that ``torch.compile`` turns into one C++ kernel: per tensor, t-Adam's distance
``sum((g - m)^2 / (v + eps))`` (in float64) and its weights' scalar algebra (for a finite ``k_dof``),
then the update of ``m``, ``v``, ``v_max`` and the parameter in one pass, with the ``beta3`` decay
inside it. With a finite ``k_dof``, the tensors above :data:`MAX_NUMEL` elements take a function of
their own, compiled with other options (``Constants.large``).

Each set of hyperparameters and tensor layouts gets its own copy of the function, with its own code
object: dynamo counts recompiles per code object (8 by default, then runs the function eagerly, with
other rounding), so one graph per copy keeps a process's steps on the same kernel. The learning
rate and the step counts are inputs (a tensor of the scalars they give), not constants: a schedule
recompiles nothing.
"""

from __future__ import annotations

import itertools
import math
import types
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import cast

import torch
from torch import Tensor

__all__ = ["MAX_NUMEL", "Constants", "GeneratedStep", "compile_error", "generated_update", "serves"]

#: with a finite k_dof, the generated step of the small tensors takes those of up to this many elements;
#: the larger ones take a generated step of their own (see _LARGE_OPTIONS)
MAX_NUMEL = 1 << 16
#: whether those larger tensors take that step of their own; ``False``: their path, with the reduction
#: as a generated loop (the path of the tensors neither step takes, which the tests reach this way too)
LARGE_STEP = True
#: the dtypes it takes (half precision keeps the eager path, whose t-momentum accumulates in float32)
DTYPES = (torch.float32, torch.float64)
#: inductor's options for it: no size asserts (one per tensor: about a third of a 64x64 step), and
#: small intermediates (each tensor's weight) computed once into a buffer, not again per element
_INDUCTOR_OPTIONS = {"size_asserts": False, "realize_reads_threshold": 1}
#: inductor's options for the large tensors' step: there that buffer makes inductor write ``v`` and ``v_max``
#: through temporaries (about twice the step's memory traffic), and a factor computed again per vector costs
#: nothing beside a long loop
_LARGE_OPTIONS = {"size_asserts": False}


@dataclass(frozen=True)
class Constants:
    """What a generated step is specialized on, besides the tensors' layouts (``lr`` and ``beta1`` are inputs:
    schedules set them, torch's ``OneCycleLR`` both).

    :param beta2: decay rate of the second momentum
    :param beta3: decay rate of the maximum second momentum
    :param eps: term added to the denominator and to ``v`` in the distance
    :param k_dof: t-Adam's degrees of freedom per element (``math.inf``: the usual momentum)
    :param weight_decay: L2 penalty added to the gradient
    :param counts: each tensor's number of elements, an empty tensor counted as 1
    :param positions: the tensors' rows in the weights' vector (``None``: all of its rows, in order)
    :param track: whether the step adds each tensor's number of replaced ``v_max`` to a counter
    :param large: whether it steps the tensors above :data:`MAX_NUMEL` elements (compiled with :data:`_LARGE_OPTIONS`)
    """

    beta2: float
    beta3: float
    eps: float
    k_dof: float
    weight_decay: float
    counts: tuple[float, ...]
    positions: tuple[int, ...] | None
    track: bool
    large: bool = False


def serves(params: Sequence[Tensor]) -> bool:
    """Whether the generated step can take tensors of this bucket: CPU tensors of :data:`DTYPES`, with
    dynamo on and not being traced itself.

    :param params: the bucket's parameters (one device and dtype)
    """
    first = params[0]
    if first.device.type != "cpu" or first.dtype not in DTYPES or torch._dynamo.config.disable:
        return False
    return not torch.compiler.is_compiling()


def _t_factors(
    grads: list[Tensor], exp_avgs: list[Tensor], exp_avg_sqs: list[Tensor], weights: Tensor, beta1: Tensor,
    constants: Constants,
) -> list[Tensor]:  # fmt: skip
    """Each tensor's ``1 - beta_w`` of t-Adam (traced), ``W <- beta1 * (W + w)`` written into ``weights``."""
    sums = []
    for g, m, v in zip(grads, exp_avgs, exp_avg_sqs):
        terms = (g - m).square() / (v + constants.eps)
        # NaN terms as 0, infinite ones kept (see t_momentum.squared_distances)
        sums.append(torch.where(terms == terms, terms, 0.0).sum(dtype=torch.float64))
    counts = torch.tensor(constants.counts, dtype=torch.float64)
    w = counts * (constants.k_dof + 1.0) / (torch.stack(sums) + counts * constants.k_dof)
    positions = None if constants.positions is None else list(constants.positions)
    totals = (weights if positions is None else weights[positions]).double() + w
    # 0 / 0 where W = 0 (beta1 = 0) meets w = 0 (an infinite distance): m stays. A comparison, not
    # nan_to_num: inductor computes each tensor's factor again at every vector of its loop
    factors = w / totals
    factors = torch.where(factors == factors, factors, 0.0).to(exp_avgs[0].dtype)
    if positions is None:
        weights.copy_(totals * beta1)
    else:
        weights[positions] = (totals * beta1).to(weights.dtype)
    return list(factors.unbind())


def _update_function(constants: Constants) -> Callable[..., None]:
    """The step over lists of tensors that dynamo traces, with ``constants`` built in.

    :param constants: what it is specialized on
    :return: a function of the arguments of :class:`GeneratedStep`
    """
    beta2, beta3, eps = constants.beta2, constants.beta3, constants.eps
    weight_decay, track, t_momentum = constants.weight_decay, constants.track, not math.isinf(constants.k_dof)

    def update(
        params: list[Tensor], grads: list[Tensor], exp_avgs: list[Tensor], exp_avg_sqs: list[Tensor],
        max_exp_avg_sqs: list[Tensor], weights: Tensor, scalars: Tensor, counters: list[Tensor], steps: list[Tensor],
    ) -> None:  # fmt: skip
        if weight_decay != 0:
            grads = [g + weight_decay * p for p, g in zip(params, grads)]
        # one row of scalars for every tensor, or one row per tensor: lr / (1 - beta1^t), sqrt(1 - beta2^t), beta1, 1 - beta1
        first = scalars if scalars.dim() == 1 else scalars[0]
        rows = (
            list(scalars.to(params[0].dtype).unbind(0)) if scalars.dim() == 2 else [scalars.to(params[0].dtype)] * len(params)
        )
        if t_momentum:
            factors = _t_factors(grads, exp_avgs, exp_avg_sqs, weights, first[2], constants)
        else:
            factors = [row[3] for row in rows]
        for i, (p, g, m, v, v_max) in enumerate(zip(params, grads, exp_avgs, exp_avg_sqs, max_exp_avg_sqs)):
            m.add_(factors[i] * (g - m))
            v.mul_(beta2).addcmul_(g, g, value=1 - beta2)
            v_max.copy_(torch.maximum(v_max * beta3 if beta3 != 1.0 else v_max, v))
            if track:
                counters[i].add_(torch.eq(v_max, v).sum())
            p.sub_(rows[i][0] * (m / (v_max.sqrt() / rows[i][1] + eps)))
        for step in steps:
            step.add_(1.0)

    return update


class GeneratedStep:
    """One compiled step for a set of :class:`Constants` and tensor layouts: called as the function
    it compiles, ``(params, grads, exp_avgs, exp_avg_sqs, max_exp_avg_sqs, weights, scalars, counters, steps)``.

    It is compiled once, on copies of the tensors it is built for, so that a build that fails (no C++
    compiler) changes none of them (the copies take, while it builds, five times the tensors' memory).
    Its calls then go to inductor's compiled function directly, past dynamo's guards (about 60 µs for
    SB3's 13 tensors, more than inductor's kernel takes): the caller passes tensors of the layouts it
    was built for, which :func:`generated_update` keys it on.

    :param constants: what the step is specialized on
    :param tensors: the five lists, then the weights' vector, the scalars, the counters and the steps (as in a call)
    """

    def __init__(self, constants: Constants, tensors: Sequence[Sequence[Tensor]]) -> None:
        function = _update_function(constants)
        code = function.__code__.replace(co_name=f"generated_update_{next(_COPIES)}")
        copy = types.FunctionType(code, function.__globals__, code.co_name, None, function.__closure__)
        captured: list[tuple[Callable[..., object], list[int]]] = []
        options = _LARGE_OPTIONS if constants.large else _INDUCTOR_OPTIONS

        def backend(graph: torch.fx.GraphModule, example_inputs: list[Tensor]) -> Callable[..., object]:
            from torch._inductor.compile_fx import compile_fx

            compiled = cast(Callable[..., object], compile_fx(graph, example_inputs, config_patches=options))
            captured.append((compiled, [id(t) for t in example_inputs]))
            return compiled

        with torch.no_grad():
            # (the gradients too, which it only reads: copies alias nothing, as gradients views of one buffer would)
            copies = [[t.detach().clone(memory_format=torch.preserve_format) for t in group] for group in tensors]
            step = torch.compile(copy, backend=backend, fullgraph=True, dynamic=False)
            step(*copies[:5], copies[5][0], copies[6][0], copies[7], copies[8])
        if len(captured) != 1:
            raise RuntimeError(f"dynamo built {len(captured)} graphs for one generated step")
        compiled, ids = captured[0]
        positions = {id(t): i for i, t in enumerate(t for group in copies for t in group)}
        self._order = [positions[i] for i in ids]  # (a graph input that is none of ours would raise here)
        self._compiled = compiled

    @torch.no_grad()
    def __call__(
        self, params: list[Tensor], grads: list[Tensor], exp_avgs: list[Tensor], exp_avg_sqs: list[Tensor],
        max_exp_avg_sqs: list[Tensor], weights: Tensor, scalars: Tensor, counters: list[Tensor], steps: list[Tensor],
    ) -> None:  # fmt: skip
        """One step, in place, over tensors of the layouts it was built for (see :func:`generated_update`)."""
        flat = [*params, *grads, *exp_avgs, *exp_avg_sqs, *max_exp_avg_sqs, weights, scalars, *counters, *steps]
        self._compiled(*[flat[i] for i in self._order])


_COMPILED: dict[tuple[object, ...], GeneratedStep] = {}
_COPIES = itertools.count()


def generated_update(constants: Constants, tensors: Sequence[Sequence[Tensor]]) -> GeneratedStep:
    """The compiled step for ``constants`` and the layouts of ``tensors``, built on first use (see
    :class:`GeneratedStep`); it serves any tensors of the same layouts.

    :param constants: what the step is specialized on
    :param tensors: the tensors of a call: params, grads, m, v and v_max (lists), then ``[weights]``,
        ``[scalars]`` and the counters: ``weights`` the vector of every ``W`` (updated in place),
        ``scalars`` a float64 row ``(lr / (1 - beta1^t), sqrt(1 - beta2^t), beta1, 1 - beta1)`` for
        every tensor, or one such row per tensor, the counters int64 scalars (with ``track``, else none), the steps the
        step counts it adds 1 to (float32 ones; else none, and the caller counts them)
    """
    layouts = tuple((t.dtype, tuple(t.shape), t.stride()) for group in tensors for t in group)
    key = (constants, layouts, torch.get_num_threads())
    if key not in _COMPILED:
        _COMPILED[key] = GeneratedStep(constants, tensors)
    return _COMPILED[key]


def compile_error(error: Exception, what: str = "the generated step", action: str = "build") -> RuntimeError:
    """The error of a compile that failed, with the first line of inductor's (the rest is dynamo's advice
    on logging).

    :param error: what the compile (or the compiled function) raised
    :param what: what was compiled
    :param action: what could not be done (``"build"``, or ``"build or run"`` where the run may have failed)
    """
    cause = str(error).strip().splitlines()[0] if str(error).strip() else ""
    return RuntimeError(
        f"compiled=True: torch.compile could not {action} {what} on this machine "
        f"({type(error).__name__}: {cause}); inductor needs a working C++ compiler (or use compiled=False)"
    )
