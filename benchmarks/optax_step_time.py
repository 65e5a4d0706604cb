"""Per-step time of the optax d-AmsGrad transformations against ``optax.amsgrad``, under ``jax.jit`` on the CPU.

Each contender is one jitted ``update`` plus ``optax.apply_updates`` over the same float32 MLP-shaped
pytree (about 10M parameters by default), without donating buffers, as SBX's training steps run
(``--donate`` donates the params and the optimizer state). The gradients are drawn once. After a
warm-up (which compiles), every round times ``--steps`` steps of each contender in a freshly shuffled order, so that load from
other processes hits all of them alike; the table gives the median time per step over rounds and
the median over rounds of each contender's ratio to ``optax.amsgrad`` measured in the same round.

Run from the repository root::

    python benchmarks/optax_step_time.py
    python benchmarks/optax_step_time.py --rounds 15 --steps 20 --output /tmp/optax_step_time.md

Targets (PASS / FAIL lines at the end): d-AmsGrad at most 1.10x ``optax.amsgrad``, td-AmsGrad at most 1.5x.
"""

from __future__ import annotations

import argparse
import itertools
import os
import platform
import random
import shlex
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1")

import jax
import jax.numpy as jnp
import optax

try:
    import sb3_damsgrad.optax as damsgrad_optax
except ModuleNotFoundError:  # run from a checkout where the package is not installed
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    import sb3_damsgrad.optax as damsgrad_optax

BASELINE = "optax.amsgrad"
#: contender -> its optimizer; the targets name two of them
CONTENDERS: dict[str, Callable[[], optax.GradientTransformation]] = {
    BASELINE: lambda: optax.amsgrad(1e-3),
    "optax.adam": lambda: optax.adam(1e-3),
    "d-AmsGrad": lambda: damsgrad_optax.damsgrad(1e-3),
    "d-AmsGrad, track_replacements=True": lambda: damsgrad_optax.damsgrad(1e-3, track_replacements=True),
    "d-AmsGrad, track_replacements=True, track_every=1": lambda: damsgrad_optax.damsgrad(
        1e-3, track_replacements=True, track_every=1
    ),
    "td-AmsGrad": lambda: damsgrad_optax.td_amsgrad(1e-3),
    "td-AmsGrad, track_replacements=True": lambda: damsgrad_optax.td_amsgrad(1e-3, track_replacements=True),
    "td-AmsGrad, inject_hyperparams": lambda: optax.inject_hyperparams(damsgrad_optax.td_amsgrad)(learning_rate=1e-3),
    # a k_dof given to inject_hyperparams is traced: the momentum is then chosen at run time
    "td-AmsGrad, inject_hyperparams(k_dof=1.0)": lambda: optax.inject_hyperparams(damsgrad_optax.td_amsgrad)(
        learning_rate=1e-3, k_dof=1.0
    ),
}
TARGETS = {"d-AmsGrad": 1.10, "td-AmsGrad": 1.5}


def mlp_params(widths: list[int], key: jax.Array) -> dict[str, dict[str, jax.Array]]:
    """A flax-like pytree of dense layers through ``widths``.

    :param widths: layer widths, input first
    :param key: PRNG key
    """
    params = {}
    for index, (n_in, n_out) in enumerate(itertools.pairwise(widths)):
        key, sub = jax.random.split(key)
        params[f"Dense_{index}"] = {"kernel": jax.random.normal(sub, (n_in, n_out)) * 0.01, "bias": jnp.zeros(n_out)}
    return params


def make_step(optimizer: optax.GradientTransformation, donate: bool) -> Callable:
    """One jitted training step of ``optimizer``, with the params and the state donated or not."""

    def step(params, state, grads):
        updates, state = optimizer.update(grads, state, params)
        return optax.apply_updates(params, updates), state

    return jax.jit(step, donate_argnums=(0, 1) if donate else ())


def cpu_model() -> str:
    """``lscpu``'s model name."""
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
        return next(line.split(":", 1)[1].strip() for line in out.splitlines() if line.startswith("Model name"))
    except (OSError, subprocess.CalledProcessError, StopIteration):
        return platform.processor() or "unknown"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--widths", type=int, nargs="+", default=[256, 2048, 2048, 2048, 1024, 256])
    parser.add_argument("--rounds", type=int, default=15)
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--donate", action="store_true", help="donate the params and the state to each step")
    parser.add_argument("--output", type=Path, help="also write the report (Markdown) here")
    args = parser.parse_args(argv)

    params0 = mlp_params(args.widths, jax.random.PRNGKey(args.seed))
    grads = jax.tree.map(lambda p: jax.random.normal(jax.random.PRNGKey(1), p.shape, p.dtype), params0)
    numel = sum(leaf.size for leaf in jax.tree.leaves(params0))
    runs = {}
    for name, build in CONTENDERS.items():
        optimizer = build()
        params = jax.tree.map(jnp.copy, params0)
        runs[name] = [make_step(optimizer, args.donate), params, optimizer.init(params)]
    for run in runs.values():
        for _ in range(args.warmup):
            run[1], run[2] = run[0](run[1], run[2], grads)
        jax.block_until_ready(run[1])

    times: dict[str, list[float]] = {name: [] for name in runs}
    rng = random.Random(args.seed)
    for _ in range(args.rounds):
        order = list(runs)
        rng.shuffle(order)
        for name in order:
            run = runs[name]
            start = time.perf_counter()
            for _ in range(args.steps):
                run[1], run[2] = run[0](run[1], run[2], grads)
            jax.block_until_ready((run[1], run[2]))
            times[name].append((time.perf_counter() - start) / args.steps)

    lines = [
        "## optax d-AmsGrad step time (jax.jit, CPU)",
        "",
        f"- CPU: {cpu_model()}, {len(os.sched_getaffinity(0))} usable cores (shared with other processes)",
        f"- jax {jax.__version__}, optax {optax.__version__}, Python {platform.python_version()}, float32, "
        f"XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}",
        f"- {numel:,} parameters in {len(jax.tree.leaves(params0))} leaves (MLP {args.widths}); "
        f"{args.rounds} rounds x {args.steps} steps, interleaved; buffers donated: {args.donate}",
        f"- command: `python {shlex.join(['benchmarks/optax_step_time.py', *(argv if argv is not None else sys.argv[1:])])}`",
        "",
        f"| contender | median ms/step | median ratio vs {BASELINE} | ratio p25-p75 |",
        "|---|---:|---:|---:|",
    ]
    ratios = {}
    for name in runs:
        per_round = [t / b for t, b in zip(times[name], times[BASELINE])]
        quartiles = statistics.quantiles(per_round, n=4)
        ratios[name] = statistics.median(per_round)
        median_ms = statistics.median(times[name]) * 1e3
        lines.append(f"| {name} | {median_ms:.2f} | {ratios[name]:.3f} | {quartiles[0]:.2f}-{quartiles[2]:.2f} |")
    lines.append("")
    for name, limit in TARGETS.items():
        verdict = "PASS" if ratios[name] <= limit else "FAIL"
        lines.append(f"- {verdict}: {name} {ratios[name]:.3f}x {BASELINE} (target <= {limit:.2f}x)")
    report = "\n".join(lines)
    print(report)
    if args.output:
        args.output.write_text(report + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
