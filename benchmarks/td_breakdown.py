"""Where d-AmsGrad's and td-AmsGrad's step time goes at 10M parameters, and what one-pass routes would cost.

Times, interleaved in one process on the CPU with one thread, torch's fused AMSGrad step (the
baseline of the targets), the default DAmsGrad step (``k_dof`` infinite), the td-AmsGrad step
(``k_dof=1``) and, inside the latter, the t-momentum reduction ``sum((g - m)^2 / (v + eps))`` of every
tensor (``squared_distances``), and the time it takes just to read ``g``, ``m`` and ``v`` once (a sum
each), on the parameter set of ``step_time.py``'s ``mlp-10M``. It also times torch's fused AMSGrad
kernel given a ``grad_scale``: what a d-AmsGrad step in one pass of that kernel costs at least (its
moments kept in units scaled by powers of ``beta3``, the decay carried by the kernel's per-call
scalars; the kernel then writes the unscaled gradient back, one more write per element).

With ``--compiled`` it also times, through ``torch.compile`` (inductor; needs a C++ compiler, and
compiles for about half a minute first), the reduction as one generated pass per tensor and the whole
d-AmsGrad update as one generated loop per tensor; and it prints two sums of the per-round times:
``default + one-pass reduction`` (td-AmsGrad's step as it could run with a reduction of our own) and
``fused + one-pass reduction`` (its floor where the update costs no more than torch's kernel).
Each round runs the contenders in a fresh random order, with the garbage collector off; it prints the
median time over rounds and the median of the per-round ratios to torch's fused AMSGrad::

    python benchmarks/td_breakdown.py --rounds 9 --steps 3 --compiled
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from typing import Any

import torch
from machine import code_line, command_line, system_lines  # benchmarks/ is on sys.path when a script in it runs

# this folder's step-time benchmark, for the same tensors and contenders
from step_time import (
    DEFAULT,
    FUSED_BASELINE,
    LARGE_SIZE,
    TD_DEFAULT,
    Timings,
    contenders,
    copy_params,
    interleaved_rounds,
    make_tensors,
    numel,
    param_sets,
)

from sb3_damsgrad.optim import t_momentum as optimizer_module

SHAPES = param_sets()[LARGE_SIZE]
FLOOR = "default + one-pass reduction"
KERNEL_FLOOR = "fused + one-pass reduction"
REDUCTION = "td-AmsGrad reduction"
SCALED_KERNEL = "fused kernel with grad_scale"
GENERATED_UPDATE = "generated d-AmsGrad loop"
#: the hyperparameters of the kernel passes (the defaults of the benchmarked optimizers)
KERNEL = dict(lr=1e-3, beta1=0.9, beta2=0.999, weight_decay=0.0, eps=1e-8, amsgrad=True, maximize=False)
BETA3 = 0.99999


def build(name: str) -> torch.optim.Optimizer:
    """One of ``step_time.py``'s contenders over fresh parameters of the benchmarked set, stepped once.

    :param name: the contender's name in ``step_time.contenders()``
    """
    values, grads = make_tensors(SHAPES, torch.device("cpu"), seed=0)
    optimizer = contenders()[name](copy_params(values, grads))
    optimizer.step()
    return optimizer


def compiled_reduction(eps: float) -> Callable[[list[torch.Tensor], list[torch.Tensor], list[torch.Tensor]], None]:
    """The t-momentum reduction of every tensor, each as one pass that inductor generates.

    :param eps: the optimizer's ``eps``
    :return: a function of the lists of ``g``, ``m`` and ``v`` that reduces every tensor
    """

    @torch.compile(dynamic=False)
    def one_pass(g: torch.Tensor, m: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        return ((g - m).square() / (v + eps)).sum()

    def reduce_all(grads: list[torch.Tensor], exp_avgs: list[torch.Tensor], exp_avg_sqs: list[torch.Tensor]) -> None:
        for g, m, v in zip(grads, exp_avgs, exp_avg_sqs):
            one_pass(g, m, v)

    return reduce_all


def kernel_tensors() -> tuple[list[torch.Tensor], ...]:
    """Fresh parameters, gradients, moments and step counts of the benchmarked set, for kernel calls."""
    values, grads = make_tensors(SHAPES, torch.device("cpu"), seed=0)
    moments = tuple([torch.zeros_like(p) for p in values] for _ in range(3))
    return (values, grads, *moments, [torch.zeros(()) for _ in values])


def scaled_kernel() -> Callable[[], None]:
    """torch's fused AMSGrad kernel, given a ``grad_scale`` (1: the tensors' values stay meaningful)."""
    lists = kernel_tensors()
    scale, one = torch.ones(()), torch.ones(())

    def step() -> None:
        torch._foreach_add_(lists[5], one, alpha=1.0)
        torch._fused_adam_(*lists, **KERNEL, grad_scale=scale)

    return step


def generated_update() -> Callable[[], None]:
    """The d-AmsGrad update (``m``, ``v``, the decayed ``v_max`` and the parameter) as one loop per tensor
    that inductor generates; its step-dependent scalars are 0-dim tensors, so that no step recompiles."""

    @torch.compile(dynamic=False)
    def update(p: torch.Tensor, g: torch.Tensor, m: torch.Tensor, v: torch.Tensor, v_max: torch.Tensor,
               step_size: torch.Tensor, bias_correction2_sqrt: torch.Tensor) -> None:  # fmt: skip
        m.lerp_(g, 1 - KERNEL["beta1"])
        v.mul_(KERNEL["beta2"]).addcmul_(g, g, value=1 - KERNEL["beta2"])
        v_max.copy_(torch.maximum(v_max * BETA3, v))
        p.sub_(m / (v_max.sqrt() / bias_correction2_sqrt + KERNEL["eps"]) * step_size)

    lists = kernel_tensors()
    count = [0]

    def step() -> None:
        count[0] += 1
        step_size = torch.tensor(KERNEL["lr"] / (1 - KERNEL["beta1"] ** count[0]))
        correction = torch.tensor((1 - KERNEL["beta2"] ** count[0]) ** 0.5)
        for p, g, m, v, v_max in zip(*lists[:5]):
            update(p, g, m, v, v_max, step_size, correction)

    return step


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=9, help="interleaved rounds")
    parser.add_argument("--steps", type=int, default=3, help="steps per contender and round")
    parser.add_argument("--compiled", action="store_true", help="also time a one-pass reduction from torch.compile")
    args = parser.parse_args()
    for option in ("rounds", "steps"):
        if getattr(args, option) < 1:
            parser.error(f"--{option} must be positive")
    torch.set_num_threads(1)
    optimizers = {name: build(name) for name in (FUSED_BASELINE, DEFAULT, TD_DEFAULT)}

    reduction = [0.0]
    original = optimizer_module.squared_distances

    def timed(*a: Any, **k: Any) -> Any:
        start = time.perf_counter()
        result = original(*a, **k)
        reduction[0] += time.perf_counter() - start
        return result

    optimizer_module.squared_distances = timed
    td = optimizers[TD_DEFAULT]
    params = td.param_groups[0]["params"]
    grads = [p.grad for p in params]
    exp_avgs, exp_avg_sqs = ([td.state[p][key] for p in params] for key in ("exp_avg", "exp_avg_sq"))
    passes: dict[str, Callable[[], object]] = {
        "read g, m, v once": lambda: [t.sum() for t in grads + exp_avgs + exp_avg_sqs],
        SCALED_KERNEL: scaled_kernel(),
    }
    if args.compiled:
        one_pass = compiled_reduction(td.param_groups[0]["eps"])
        try:
            one_pass(grads, exp_avgs, exp_avg_sqs)  # compiles, once per tensor shape
        except Exception as error:  # inductor's failures (no C++ compiler, ...) have no common type
            parser.error(f"--compiled: torch.compile failed on this machine: {type(error).__name__}: {error}")
        passes["one-pass reduction"] = lambda: one_pass(grads, exp_avgs, exp_avg_sqs)
        passes[GENERATED_UPDATE] = generated_update()
    timers: dict[str, Callable[[], object]] = {**passes, **{name: optimizer.step for name, optimizer in optimizers.items()}}
    per_round: dict[str, list[float]] = {name: [] for name in [*optimizers, REDUCTION, *passes]}
    timings = Timings(LARGE_SIZE, numel(SHAPES), len(SHAPES), args.steps, per_round)
    for run in timers.values():  # untimed: first touches of the scratch buffers and caches
        run()

    def run_timed(name: str) -> None:
        reduction[0] = 0.0
        start = time.perf_counter()
        for _ in range(args.steps):
            timers[name]()
        per_round[name].append((time.perf_counter() - start) / args.steps)
        if name == TD_DEFAULT:
            per_round[REDUCTION].append(reduction[0] / args.steps)

    interleaved_rounds(list(timers), args.rounds, 0, run_timed)
    if args.compiled:
        for name, update in ((FLOOR, DEFAULT), (KERNEL_FLOOR, FUSED_BASELINE)):
            per_round[name] = [a + b for a, b in zip(per_round[update], per_round["one-pass reduction"])]
    print(command_line(None))
    for line in [*system_lines(with_load=True), code_line()]:
        print(line.removeprefix("- "))
    print(f"mlp-10M ({timings.numel:,} parameters), {args.rounds} rounds x {args.steps} steps")
    for name in per_round:
        # as in step_time.py: the median of the per-round ratios, each against the same round's baseline
        ratio = timings.ratio(name, FUSED_BASELINE)
        print(f"{name:28s} median {timings.median_time(name) * 1e3:8.2f} ms/step   {ratio:5.2f}x {FUSED_BASELINE}")


if __name__ == "__main__":
    main()
