"""End-to-end SBX (JAX) SAC training throughput (environment steps per second) with td-AmsGrad.

Three contenders train SBX's SAC on ``Pendulum-v1`` in one process, on the CPU, with rl_zoo3's
Pendulum settings (``learning_rate: 0.001``, the rest SAC's defaults) and a small ``learning_starts``
so that the timed part is training:

* ``sbx-adam``: SBX's defaults (``optax.adam`` everywhere), no callback; the baseline;
* ``td-amsgrad``: ``policy_kwargs=dict(optimizer_class=sb3_damsgrad.optax.td_amsgrad)`` and the entropy
  coefficient's optimizer swapped to td-AmsGrad (``swap_entropy_optimizer``), the preset's defaults;
* ``td-amsgrad+callback``: the same built with ``track_replacements=True`` (the optimizers count their
  v_max replacements in their state, every 10th step) and ``sb3_damsgrad.optax.VmaxReplacementCallback(log_freq=1000)``,
  which reads those counts into SB3's logger.

Every model is built with the same seed and warmed up by one ``learn`` call, which also compiles its
jitted functions. Then every round calls ``model.learn(--steps, reset_num_timesteps=False)`` once per
contender, in an order shuffled afresh each round (``benchmarks/rounds.py``); the table gives the
median fps and, per contender, the median over rounds of its fps ratio to ``sbx-adam`` measured in the
same round, on the wall clock and on the process's CPU time. The target checked at the end: both
td-AmsGrad contenders keep at least 0.97x the fps of ``sbx-adam``.

``--part train`` times the training alone, where the optimizer runs: ``--steps`` calls of
``model.train(gradient_steps=1, ...)`` per contender per round, as ``learn`` makes one per environment
step, each waited for until its result is computed; the rates are then train calls per second.
There ``td-amsgrad+callback`` counts its replacements as in ``learn``, and its callback does not act.

    python benchmarks/sbx_throughput.py                                  # 40 rounds x 250 steps
    python benchmarks/sbx_throughput.py --rounds 3 --steps 300 --output /tmp/sbx_throughput.md
    python benchmarks/sbx_throughput.py --part train --rounds 40 --steps 200
"""

from __future__ import annotations

import argparse
import os
import re
import sys
from collections.abc import Callable, Sequence
from importlib.metadata import version
from pathlib import Path
from typing import Any

try:
    import sb3_damsgrad.optax as jx
except ModuleNotFoundError:  # run from a checkout where the package is not installed
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    import sb3_damsgrad.optax as jx
import jax
import sbx
from machine import (
    MEASURED_JAX_MODULES,
    code_line,
    command_line,
    system_lines,
)  # benchmarks/ is on sys.path when a script in it runs
from rounds import CLOCKS, Throughput, benchmark, learn, timed
from verdict import verdict

ENV_ID = "Pendulum-v1"
LEARNING_RATE = 1e-3  # rl_zoo3's hyperparams/sac.yml, Pendulum-v1
BASELINE = "sbx-adam"
TD = "td-amsgrad"
TD_CALLBACK = "td-amsgrad+callback"
#: the lowest acceptable fps ratio to ``sbx-adam``
TARGET_RATIO = 0.97


def make_model(name: str, *, learning_starts: int, seed: int) -> Any:
    """One contender's SBX SAC, built and not yet trained.

    :param name: the contender
    :param learning_starts: random steps before training
    :param seed: seed of the agent and its environment
    :return: the agent
    """
    optimizer_kwargs = dict(track_replacements=name == TD_CALLBACK)
    policy_kwargs = {} if name == BASELINE else dict(optimizer_class=jx.td_amsgrad, optimizer_kwargs=optimizer_kwargs)
    model = sbx.SAC(
        "MlpPolicy",
        ENV_ID,
        learning_rate=LEARNING_RATE,
        learning_starts=learning_starts,
        policy_kwargs=policy_kwargs,
        seed=seed,
    )
    if name != BASELINE:
        jx.swap_entropy_optimizer(model, jx.td_amsgrad, **optimizer_kwargs)
    return model


def callbacks(name: str) -> Callable[[], list[Any]]:
    """The callbacks of one ``learn`` call of a contender, made afresh for each call.

    :param name: the contender
    :return: a function giving them
    """
    if name == TD_CALLBACK:
        return lambda: [jx.VmaxReplacementCallback(log_freq=1000)]
    return list


def train_calls(model: Any, callback: Any, steps: int) -> dict[str, float]:
    """``steps`` calls of ``model.train(gradient_steps=1)``, timed until the last one's result is computed.

    :param model: the agent, trained past ``learning_starts``
    :param callback: unused (the callbacks act in ``learn`` only)
    :param steps: the number of calls
    :return: calls per second, by clock (see :data:`rounds.CLOCKS`)
    """

    def work() -> int:
        for _ in range(steps):
            model.train(gradient_steps=1, batch_size=model.batch_size)
        jax.block_until_ready(model.policy.actor_state.params)
        return steps

    return timed(work)


def compiled_kernels(model: Any) -> dict[str, int]:
    """What XLA compiled for one SAC training step of ``model`` (``gradient_steps=1``): its fused loops
    and copies, each a kernel that runs on every step, and the arrays the step takes in.

    One ``model.train`` call runs (a gradient step, as in the warm-up) to capture the jitted ``_train``'s
    arguments, then ``_train`` is lowered with them and compiled.

    :param model: an SBX SAC, trained past ``learning_starts``
    :return: ``fusions``, ``copies`` and ``arrays`` (the entry computation's parameters)
    """
    jitted, captured = model._train, []

    def capture(*args: Any, **kwargs: Any) -> Any:
        captured.append((args, kwargs))
        return jitted(*args, **kwargs)

    model._train = capture  # an instance attribute, over the class's jitted classmethod
    try:
        model.train(gradient_steps=1, batch_size=model.batch_size)
    finally:
        del model._train
    args, kwargs = captured[0]
    text = jitted.lower(type(model), *args, **kwargs).compile().as_text()
    entry = text[text.index("\nENTRY") :].split("\n}\n")[0]
    count = lambda op: len(re.findall(rf"= \S+ {op}\(", text))  # noqa: E731
    return {"fusions": count("fusion"), "copies": count("copy"), "arrays": len(re.findall(r"= \S+ parameter\(", entry))}


def format_kernels(kernels: dict[str, dict[str, int]]) -> list[str]:
    """A markdown table of :func:`compiled_kernels` by contender.

    :param kernels: the counts by contender
    :return: the table's lines, with a heading
    """
    lines = [
        "### the compiled training step (one gradient step, XLA's optimized program)",
        "",
        "| contender | fused loops | copies | arrays in |",
        "|---|---:|---:|---:|",
    ]
    return lines + [f"| {name} | {k['fusions']} | {k['copies']} | {k['arrays']} |" for name, k in kernels.items()]


def format_table(results: Throughput, part: str) -> list[str]:
    """A markdown table of the throughput results.

    :param results: the per-round results
    :param part: ``learn`` (environment steps per second) or ``train`` (train calls per second)
    :return: the table's lines, with a heading
    """
    what, unit, rate = ("environment steps per second", "steps", "fps")
    if part == "train":
        what, unit, rate = ("train calls per second", "calls", "calls/s")
    lines = [
        f"### SBX SAC on {ENV_ID}: {what} ({results.rounds} rounds x {results.steps} {unit})",
        "",
        "wall: `time.perf_counter`; cpu: `time.process_time` of this process; ratios are medians of per-round ratios",
        "",
        f"| contender | median {rate} wall | ratio vs {BASELINE} wall | median {rate} cpu | ratio vs {BASELINE} cpu |",
        "|---|---:|---:|---:|---:|",
    ]
    for name in results.contenders:
        cells = [name]
        for clock in CLOCKS:
            cells += [f"{results.median_fps(name, clock):.1f}", f"{results.ratio(name, BASELINE, clock):.3f}"]
        lines.append("| " + " | ".join(cells) + " |")
    for clock in CLOCKS:
        lines += ["", f"per-round {'fps ' if part == 'learn' else ''}ratios, {clock}:", ""]
        for name in results.contenders[1:]:
            lines.append(f"- {name} vs {BASELINE}: " + ", ".join(f"{r:.3f}" for r in results.ratios(name, BASELINE, clock)))
    return lines


def check_targets(results: Throughput, rate: str = "fps") -> list[str]:
    """PASS / FAIL lines: each td-AmsGrad contender keeps at least ``TARGET_RATIO`` of ``sbx-adam``'s rate.

    :param results: the per-round results
    :param rate: what the rates are, for the lines
    :return: one line per contender and clock
    """
    return [
        verdict(
            f"{name} {rate} >= {TARGET_RATIO:.2f}x {BASELINE}, {clock} clock",
            results.ratios(name, BASELINE, clock),
            TARGET_RATIO,
            at_most=False,
        )
        for clock in CLOCKS
        for name in results.contenders[1:]
    ]


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """Parse the command line.

    :param argv: the arguments (``sys.argv[1:]`` when ``None``)
    :return: the parsed options
    """
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0] if __doc__ else None)
    # many short rounds: the machine's speed drifts over seconds, and contenders measured close together in
    # time share more of it, so the per-round ratios scatter less than over a few long rounds
    parser.add_argument("--rounds", type=int, default=40, help="interleaved timed rounds (default: 40)")
    parser.add_argument("--steps", type=int, default=250, help="environment steps per contender per round (default: 250)")
    parser.add_argument("--warmup", type=int, default=500, help="steps of each model's first, untimed learn (default: 500)")
    parser.add_argument("--learning-starts", type=int, default=100, help="random steps before training (default: 100)")
    parser.add_argument("--seed", type=int, default=0, help="seed of every agent, environment and round order")
    parser.add_argument(
        "--part", choices=("learn", "train"), default="learn", help="time learn() (default) or the training alone"
    )
    parser.add_argument("--output", type=Path, default=None, help="also write the report to this markdown file")
    args = parser.parse_args(argv)
    for option in ("rounds", "steps", "warmup"):
        if getattr(args, option) < 1:
            parser.error(f"--{option} must be >= 1")
    if not 0 <= args.learning_starts < args.warmup:
        parser.error("--learning-starts must be >= 0 and below --warmup, so that the warm-up trains (and compiles) too")
    return args


def main(argv: Sequence[str] | None = None) -> int:
    """Run the benchmark and print (and optionally write) the report.

    :param argv: the arguments (``sys.argv[1:]`` when ``None``)
    :return: the exit status
    """
    args = parse_args(argv)
    report = [
        f"## SBX SAC training throughput{'' if args.part == 'learn' else ': the training alone'}",
        "",
        *system_lines(with_load=True),
        f"- jax {jax.__version__} ({jax.default_backend()}), optax {version('optax')}, sbx-rl {version('sbx-rl')}, "
        f"XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}",
        code_line(MEASURED_JAX_MODULES),
        f"- command: `{command_line(argv)}`",
        "",
    ]
    print("\n".join(report), flush=True)
    names = (BASELINE, TD, TD_CALLBACK)
    models = {}
    for name in names:
        models[name] = make_model(name, learning_starts=args.learning_starts, seed=args.seed)
        fps = learn(models[name], callbacks(name)(), args.warmup, first=True)
        print(f"warm-up {name}: {args.warmup} steps at {fps['wall']:.1f} fps (jit compile included)", flush=True)
    timed = learn if args.part == "learn" else train_calls
    results = benchmark(
        models, {name: callbacks(name) for name in names}, rounds=args.rounds, steps=args.steps, seed=args.seed, timed=timed
    )
    kernels = format_kernels({name: compiled_kernels(model) for name, model in models.items()}) if args.part == "train" else []
    lines = [
        "",
        *format_table(results, args.part),
        *(["", *kernels] if kernels else []),
        "",
        "### targets",
        "",
        *check_targets(results, "fps" if args.part == "learn" else "train calls/s"),
        "",
    ]
    print("\n".join(lines), flush=True)
    report += lines
    if args.output is not None:
        args.output.parent.mkdir(parents=True, exist_ok=True)
        args.output.write_text("\n".join(report).rstrip() + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
