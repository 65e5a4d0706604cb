"""Per-step time of :class:`sb3_damsgrad.DAmsGrad` against ``torch.optim.Adam(amsgrad=True)``.

Each contender owns a copy of the same parameters, whose gradients are drawn once and never change;
only ``optimizer.step()`` is timed. After a warm-up, every round runs each contender for ``--steps``
steps in a freshly shuffled order (interleaved, so load from other processes hits all contenders
alike). The tables give the median per-step time over rounds and, per contender, the median over
rounds of its ratio to each torch baseline *measured in the same round*.

Run it from the repository root (one CPU thread, float32)::

    python benchmarks/step_time.py                          # every parameter set, on the CPU
    python benchmarks/step_time.py --sizes sb3-64x64 mlp-10M --rounds 31 --steps 200
    python benchmarks/step_time.py --output /tmp/step_time.md
    python benchmarks/step_time.py --device cuda            # skipped when CUDA is unavailable
    python benchmarks/step_time.py --sizes sb3-64x64 --profile   # also print torch.profiler tables

The targets checked at the end (PASS / FAIL / SKIP lines):

* default DAmsGrad (``k_dof=inf``) at most 1.25x torch's fused AMSGrad at ``mlp-10M``;
* default td-AmsGrad (``k_dof=1``) at most 2.0x torch's fused AMSGrad at ``mlp-10M``;
* default DAmsGrad at most 1.0x torch's foreach AMSGrad at ``sb3-64x64``, ``sac-256x256`` and ``paper-5x100``.
"""

from __future__ import annotations

import argparse
import gc
import itertools
import math
import random
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import torch
from machine import code_line, command_line, system_lines  # benchmarks/ is on sys.path when a script in it runs
from torch.optim import Adam, Optimizer
from verdict import verdict

try:
    from sb3_damsgrad import DAmsGrad
except ModuleNotFoundError:  # run from a checkout where the package is not installed
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from sb3_damsgrad import DAmsGrad

Shape = tuple[int, ...]

#: the two torch baselines every ratio is taken against
FUSED_BASELINE = "torch AMSGrad fused"
FOREACH_BASELINE = "torch AMSGrad foreach"
DEFAULT = "DAmsGrad default"
TD_DEFAULT = "td-AmsGrad default"
#: parameter sets at SB3's usual network sizes (the foreach target applies to them)
SB3_SIZES = ("sb3-64x64", "sac-256x256", "paper-5x100")
LARGE_SIZE = "mlp-10M"
#: above this many parameters a set counts as large (fewer rounds and steps by default)
LARGE_NUMEL = 1_000_000


# ---------------------------------------------------------------------------- parameter sets
def linear(n_in: int, n_out: int) -> list[Shape]:
    """Shapes of a ``torch.nn.Linear(n_in, n_out)``: weight then bias.

    :param n_in: input features
    :param n_out: output features
    :return: ``[(n_out, n_in), (n_out,)]``
    """
    return [(n_out, n_in), (n_out,)]


def mlp(sizes: Sequence[int], layer_norm: bool = False) -> list[Shape]:
    """Shapes of an MLP of ``torch.nn.Linear`` layers through ``sizes``.

    :param sizes: layer widths, input first, output last
    :param layer_norm: add a ``torch.nn.LayerNorm`` (weight and bias) after every hidden layer
    :return: weight and bias shapes, layer by layer
    """
    shapes: list[Shape] = []
    for index, (n_in, n_out) in enumerate(itertools.pairwise(sizes)):
        shapes += linear(n_in, n_out)
        if layer_norm and index < len(sizes) - 2:
            shapes += [(n_out,), (n_out,)]
    return shapes


def param_sets(obs_dim: int = 5, act_dim: int = 1) -> dict[str, list[Shape]]:
    """The benchmarked parameter sets, from real layer shapes.

    :param obs_dim: observation size
    :param act_dim: action size
    :return: shapes of each set by name
    """
    sb3_ppo = (
        mlp([obs_dim, 64, 64])  # mlp_extractor.policy_net
        + mlp([obs_dim, 64, 64])  # mlp_extractor.value_net
        + linear(64, act_dim)  # action_net
        + linear(64, 1)  # value_net
        + [(act_dim,)]  # log_std
    )
    sac_actor = mlp([obs_dim, 256, 256]) + linear(256, act_dim) + linear(256, act_dim)  # latent_pi, mu, log_std
    sac_critic = mlp([obs_dim + act_dim, 256, 256, 1])
    return {
        "sb3-64x64": sb3_ppo,
        "sac-256x256": sac_actor + sac_critic + sac_critic,
        "paper-5x100": mlp([obs_dim, 100, 100, 100, 100, 100, 1], layer_norm=True),
        LARGE_SIZE: mlp([1000, 1800, 1800, 1800, 1000]),
    }


def numel(shapes: Sequence[Shape]) -> int:
    """Number of scalars in a parameter set.

    :param shapes: tensor shapes
    :return: the total element count
    """
    return sum(math.prod(shape) for shape in shapes)


def make_tensors(shapes: Sequence[Shape], device: torch.device, seed: int) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    """Random float32 parameter values and gradients, identical for a given seed.

    :param shapes: tensor shapes
    :param device: where the tensors live
    :param seed: seed of the generator
    :return: ``(values, grads)``
    """
    generator = torch.Generator().manual_seed(seed)
    values = [0.1 * torch.randn(shape, generator=generator) for shape in shapes]
    grads = [0.01 * torch.randn(shape, generator=generator) for shape in shapes]
    return [v.to(device) for v in values], [g.to(device) for g in grads]


def copy_params(values: Sequence[torch.Tensor], grads: Sequence[torch.Tensor]) -> list[torch.nn.Parameter]:
    """Fresh leaf parameters with their gradient already assigned.

    :param values: parameter values to copy
    :param grads: gradients to copy
    :return: one ``torch.nn.Parameter`` per tensor, ``.grad`` set
    """
    params = []
    for value, grad in zip(values, grads):
        param = torch.nn.Parameter(value.clone())
        param.grad = grad.clone()
        params.append(param)
    return params


# ---------------------------------------------------------------------------- contenders
OptimizerFactory = Callable[[list[torch.nn.Parameter]], Optimizer]

_PATHS: dict[str, dict[str, bool]] = {
    "single_tensor": dict(foreach=False, fused=False),
    "foreach": dict(foreach=True, fused=False),
    "fused": dict(foreach=False, fused=True),
}


def contenders() -> dict[str, OptimizerFactory]:
    """The optimizers timed, by the name shown in the tables.

    :return: a factory per contender that builds the optimizer over given parameters
    """
    factories: dict[str, OptimizerFactory] = {
        FUSED_BASELINE: lambda p: Adam(p, amsgrad=True, fused=True),
        FOREACH_BASELINE: lambda p: Adam(p, amsgrad=True, foreach=True),
        DEFAULT: lambda p: DAmsGrad(p),
        f"{DEFAULT}, track_replacements=True": lambda p: DAmsGrad(p, track_replacements=True),
        TD_DEFAULT: lambda p: DAmsGrad(p, k_dof=1.0),
        f"{TD_DEFAULT}, track_replacements=True": lambda p: DAmsGrad(p, k_dof=1.0, track_replacements=True),
    }
    for label, k_dof in (("DAmsGrad", math.inf), ("td-AmsGrad", 1.0)):
        for path, flags in _PATHS.items():
            factories[f"{label} {path}"] = lambda p, k=k_dof, f=flags: DAmsGrad(p, k_dof=k, **f)
    return factories


# ---------------------------------------------------------------------------- timing
@dataclass
class Timings:
    """Per-round per-step times (seconds) of every contender of one parameter set.

    :param name: the parameter set
    :param numel: its number of scalars
    :param n_tensors: its number of tensors
    :param steps: steps per contender per round
    :param per_round: per contender, one per-step time per round
    """

    name: str
    numel: int
    n_tensors: int
    steps: int
    per_round: dict[str, list[float]] = field(default_factory=dict)

    def median_time(self, contender: str) -> float:
        """Median over rounds of the per-step time.

        :param contender: the contender's name
        :return: seconds per step
        """
        return statistics.median(self.per_round[contender])

    def ratios(self, contender: str, baseline: str) -> list[float]:
        """Per-round ratios of a contender's step time to a baseline's in the same round.

        :param contender: the contender's name
        :param baseline: the baseline's name
        :return: one ratio per round
        """
        return [t / b for t, b in zip(self.per_round[contender], self.per_round[baseline])]

    def ratio(self, contender: str, baseline: str) -> float:
        """Median over rounds of :meth:`ratios`.

        :param contender: the contender's name
        :param baseline: the baseline's name
        :return: the median ratio
        """
        return statistics.median(self.ratios(contender, baseline))


def synchronize(device: torch.device) -> None:
    """Wait for the device's queued work (a no-op on the CPU).

    :param device: the device
    """
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def time_steps(optimizer: Optimizer, steps: int, device: torch.device) -> float:
    """Run ``steps`` optimizer steps and return the time of one step.

    On the CPU every step is timed on its own and the median is returned, which drops steps hit by a
    preemption; on CUDA the steps are timed together (one sync at each end) and the mean is returned.

    :param optimizer: the optimizer, its parameters' gradients already set
    :param steps: number of steps
    :param device: the parameters' device
    :return: seconds per step
    """
    clock = time.perf_counter
    if device.type == "cuda":
        synchronize(device)
        start = clock()
        for _ in range(steps):
            optimizer.step()
        synchronize(device)
        return (clock() - start) / steps
    samples = []
    for _ in range(steps):
        start = clock()
        optimizer.step()
        samples.append(clock() - start)
    return statistics.median(samples)


def benchmark_set(
    name: str,
    shapes: Sequence[Shape],
    factories: dict[str, OptimizerFactory],
    *,
    rounds: int,
    steps: int,
    warmup: int,
    device: torch.device,
    seed: int,
) -> Timings:
    """Time every contender on one parameter set, interleaved over shuffled rounds.

    :param name: the parameter set's name
    :param shapes: its tensor shapes
    :param factories: the contenders
    :param rounds: number of rounds
    :param steps: steps per contender per round
    :param warmup: untimed steps per contender before the first round
    :param device: where the parameters live
    :param seed: seed of the parameters, gradients and round order
    :return: the per-round timings
    """
    values, grads = make_tensors(shapes, device, seed)
    optimizers = {label: factory(copy_params(values, grads)) for label, factory in factories.items()}
    del values, grads
    for optimizer in optimizers.values():
        for _ in range(warmup):
            optimizer.step()
    synchronize(device)
    timings = Timings(name, numel(shapes), len(shapes), steps, {label: [] for label in optimizers})

    def run(label: str) -> None:
        timings.per_round[label].append(time_steps(optimizers[label], steps, device))

    interleaved_rounds(list(optimizers), rounds, seed, run)
    return timings


def interleaved_rounds(labels: Sequence[str], rounds: int, seed: int, run: Callable[[str], None]) -> None:
    """Call ``run(label)`` once per label in each round, in a freshly shuffled order every round (so
    that load from other processes hits every contender alike), with the garbage collector off.

    :param labels: the contenders
    :param rounds: number of rounds
    :param seed: seed of the round order
    :param run: times one contender once and keeps the result
    """
    order = list(labels)
    rng = random.Random(seed)
    gc.collect()
    gc.disable()
    try:
        for _ in range(rounds):
            rng.shuffle(order)
            for label in order:
                run(label)
    finally:
        gc.enable()


# ---------------------------------------------------------------------------- reporting
def machine_info(device: torch.device) -> list[str]:
    """Lines describing the machine and the software.

    :param device: the benchmarked device
    :return: markdown bullet lines
    """
    lines = [*system_lines(), f"- torch threads: {torch.get_num_threads()}, dtype float32, device {device}"]
    if device.type == "cuda":
        lines.append(f"- GPU: {torch.cuda.get_device_name(device)}, CUDA {torch.version.cuda}")
    return lines


def format_table(timings: Timings) -> list[str]:
    """A markdown table of one parameter set's results.

    :param timings: the set's timings
    :return: the table's lines, with a heading
    """
    lines = [
        f"### {timings.name}: {timings.numel:,} parameters in {timings.n_tensors} tensors "
        f"({len(timings.per_round[FUSED_BASELINE])} rounds x {timings.steps} steps)",
        "",
        "| contender | median µs/step | ratio vs fused | ratio vs foreach | vs fused p25-p75 |",
        "|---|---:|---:|---:|---:|",
    ]
    for label in timings.per_round:
        ratios = sorted(timings.ratios(label, FUSED_BASELINE))
        q1, _, q3 = statistics.quantiles(ratios, n=4, method="inclusive") if len(ratios) > 1 else (ratios[0],) * 3
        lines.append(
            f"| {label} | {1e6 * timings.median_time(label):,.1f} | {timings.ratio(label, FUSED_BASELINE):.3f} "
            f"| {timings.ratio(label, FOREACH_BASELINE):.3f} | {q1:.2f}-{q3:.2f} |"
        )
    return lines


def check_targets(results: dict[str, Timings]) -> list[str]:
    """PASS / FAIL / SKIP lines for the speed targets.

    :param results: timings by parameter set
    :return: one line per target
    """
    targets = [(LARGE_SIZE, DEFAULT, FUSED_BASELINE, 1.25), (LARGE_SIZE, TD_DEFAULT, FUSED_BASELINE, 2.0)]
    targets += [(size, DEFAULT, FOREACH_BASELINE, 1.0) for size in SB3_SIZES]
    lines = []
    for size, contender, baseline, limit in targets:
        what = f"{contender} <= {limit:.2f}x {baseline} at {size}"
        if size not in results:
            lines.append(f"SKIP {what} (not run)")
            continue
        lines.append(verdict(what, results[size].ratios(contender, baseline), limit, at_most=True))
    return lines


# ---------------------------------------------------------------------------- profiling
def profile_set(
    name: str,
    shapes: Sequence[Shape],
    factories: dict[str, OptimizerFactory],
    *,
    steps: int,
    device: torch.device,
    seed: int,
    row_limit: int = 12,
) -> list[str]:
    """``torch.profiler`` tables (ops by self time) of the torch fused baseline and the default paths.

    :param name: the parameter set's name
    :param shapes: its tensor shapes
    :param factories: the contenders
    :param steps: profiled steps per contender
    :param device: where the parameters live
    :param seed: seed of the parameters and gradients
    :param row_limit: rows per table
    :return: the tables' lines
    """
    from torch.profiler import ProfilerActivity, profile

    activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if device.type == "cuda" else [])
    sort_by = "self_device_time_total" if device.type == "cuda" else "self_cpu_time_total"
    values, grads = make_tensors(shapes, device, seed)
    lines = []
    for label in (FUSED_BASELINE, DEFAULT, TD_DEFAULT):
        optimizer = factories[label](copy_params(values, grads))
        for _ in range(3):
            optimizer.step()
        synchronize(device)
        with profile(activities=activities) as prof:
            for _ in range(steps):
                optimizer.step()
            synchronize(device)
        lines += [f"#### profile of {label} at {name} ({steps} steps)", "", "```"]
        lines += [prof.key_averages().table(sort_by=sort_by, row_limit=row_limit), "```", ""]
    return lines


# ---------------------------------------------------------------------------- command line
def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """Parse the command line.

    :param argv: the arguments (``sys.argv[1:]`` when ``None``)
    :return: the parsed options
    """
    sets = list(param_sets())
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0] if __doc__ else None)
    parser.add_argument("--sizes", nargs="+", choices=sets, default=sets, help="parameter sets to run (default: all)")
    parser.add_argument("--rounds", type=int, default=None, help="interleaved rounds (default: 25, or 9 above 1M parameters)")
    parser.add_argument(
        "--steps", type=int, default=None, help="steps per contender per round (default: 100, or 3 above 1M parameters)"
    )
    parser.add_argument("--warmup", type=int, default=None, help="untimed steps per contender (default: 20, or 2 above 1M)")
    parser.add_argument("--device", default="cpu", choices=["cpu", "cuda"], help="device of the parameters")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads (default: 1)")
    parser.add_argument("--seed", type=int, default=0, help="seed of parameters, gradients and round order")
    parser.add_argument("--output", type=Path, default=None, help="also write the report to this markdown file")
    parser.add_argument("--profile", action="store_true", help="also print torch.profiler tables of the default paths")
    args = parser.parse_args(argv)
    for option in ("rounds", "steps", "warmup", "threads"):
        value = getattr(args, option)
        least = 0 if option == "warmup" else 1
        if value is not None and value < least:
            parser.error(f"--{option} must be >= {least}")
    return args


def main(argv: Sequence[str] | None = None) -> int:
    """Run the benchmark and print (and optionally write) the report.

    :param argv: the arguments (``sys.argv[1:]`` when ``None``)
    :return: the exit status
    """
    args = parse_args(argv)
    if args.device == "cuda" and not torch.cuda.is_available():
        print("SKIP: --device cuda asked for but CUDA is not available")
        return 0
    torch.set_num_threads(args.threads)
    torch.set_default_dtype(torch.float32)
    device = torch.device(args.device)
    shapes_by_set = param_sets()
    factories = contenders()
    report = ["## DAmsGrad step time", "", *machine_info(device), code_line(), f"- command: `{command_line(argv)}`", ""]
    print("\n".join(report), flush=True)
    results: dict[str, Timings] = {}
    for name in args.sizes:
        shapes = shapes_by_set[name]
        large = numel(shapes) > LARGE_NUMEL
        rounds = args.rounds or (9 if large else 25)
        steps = args.steps or (3 if large else 100)
        warmup = args.warmup if args.warmup is not None else (2 if large else 20)
        results[name] = benchmark_set(
            name, shapes, factories, rounds=rounds, steps=steps, warmup=warmup, device=device, seed=args.seed
        )
        table = [*format_table(results[name]), ""]
        print("\n".join(table), flush=True)
        report += table
    targets = ["### targets", "", *check_targets(results), ""]
    print("\n".join(targets), flush=True)
    report += targets
    if args.profile:
        for name in args.sizes:
            steps = 5 if numel(shapes_by_set[name]) > LARGE_NUMEL else 50
            lines = profile_set(name, shapes_by_set[name], factories, steps=steps, device=device, seed=args.seed)
            print("\n".join(lines), flush=True)
            report += lines
    if args.output is not None:
        args.output.write_text("\n".join(report) + "\n", encoding="utf-8")
        print(f"report written to {args.output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
