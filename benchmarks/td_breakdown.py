"""Where td-AmsGrad's step time goes at 10M parameters: the default step, the td step, and its reduction.

Times, interleaved in one process on the CPU with one thread, the default DAmsGrad step (``k_dof``
infinite), the td-AmsGrad step (``k_dof=1``) and, inside the latter, the t-momentum reduction
``sum((g - m)^2 / (v + eps))`` of every tensor (``_squared_distances``), and the time it takes just to
read ``g``, ``m`` and ``v`` once (the floor of any such reduction), on the parameter set of
``step_time.py``'s ``mlp-10M``. Prints the medians over rounds::

    python benchmarks/td_breakdown.py --rounds 9 --steps 3
"""

from __future__ import annotations

import argparse
import statistics
import time
from typing import Any

import torch
from step_time import LARGE_SIZE, param_sets  # this folder's step-time benchmark, for the same tensors

import sb3_damsgrad.optimizer as optimizer_module
from sb3_damsgrad import DAmsGrad

SHAPES = param_sets()[LARGE_SIZE]


def build(**kwargs: Any) -> DAmsGrad:
    """A DAmsGrad over fresh parameters with fixed random gradients, stepped once.

    :param kwargs: DAmsGrad's keyword arguments
    """
    params = [torch.randn(shape, requires_grad=True) for shape in SHAPES]
    for p in params:
        p.grad = torch.randn_like(p) * 1e-2
    optimizer = DAmsGrad(params, lr=1e-3, **kwargs)
    optimizer.step()
    return optimizer


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=9, help="interleaved rounds")
    parser.add_argument("--steps", type=int, default=3, help="steps per contender and round")
    args = parser.parse_args()
    torch.set_num_threads(1)
    contenders = {"DAmsGrad default": build(), "td-AmsGrad default": build(k_dof=1.0)}

    reduction = [0.0]
    original = optimizer_module._squared_distances

    def timed(*a: Any, **k: Any) -> Any:
        start = time.perf_counter()
        result = original(*a, **k)
        reduction[0] += time.perf_counter() - start
        return result

    optimizer_module._squared_distances = timed
    td = contenders["td-AmsGrad default"]
    state = [td.state[p] for p in td.param_groups[0]["params"]]
    operands = [p.grad for p in td.param_groups[0]["params"]] + [s[k] for s in state for k in ("exp_avg", "exp_avg_sq")]
    times: dict[str, list[float]] = {name: [] for name in [*contenders, "td-AmsGrad reduction", "read g, m, v once"]}
    for _ in range(args.rounds):
        # the floor of any reduction over g, m and v: reading each once (a sum each)
        start = time.perf_counter()
        for _ in range(args.steps):
            for tensor in operands:
                tensor.sum()
        times["read g, m, v once"].append((time.perf_counter() - start) / args.steps * 1e3)
        for name, optimizer in contenders.items():
            reduction[0] = 0.0
            start = time.perf_counter()
            for _ in range(args.steps):
                optimizer.step()
            times[name].append((time.perf_counter() - start) / args.steps * 1e3)
            if name.startswith("td"):
                times["td-AmsGrad reduction"].append(reduction[0] / args.steps * 1e3)
    print(f"mlp-10M ({sum(torch.Size(s).numel() for s in SHAPES):,} parameters), {args.rounds} rounds x {args.steps} steps")
    for name, values in times.items():
        print(f"{name:22s} median {statistics.median(values):8.2f} ms/step")


if __name__ == "__main__":
    main()
