"""End-to-end SB3 SAC training throughput (environment steps per second) with td-AmsGrad and its callbacks.

Five contenders train SAC on ``InvertedPendulumBulletEnv-v0`` in one process, on the CPU, with one
torch thread and the RL Zoo's SAC hyperparameters for the PyBullet pendulums (``hyperparams/sac.yml``:
``net_arch=[400, 300]``, ``train_freq=8``, ``gradient_steps=8``, ``batch_size=256``, gSDE), except a
small ``learning_starts`` so that the timed part is training:

* ``sb3-adam``: SB3's defaults (torch Adam), no callback; the baseline;
* ``td-amsgrad``: ``policy_kwargs=dict(optimizer_class=TdAmsGrad)``, no callback (replacement
  tracking stays off);
* ``td-amsgrad+callback``: the same plus ``[SwapOptimizerCallback(), VmaxReplacementCallback(log_freq=1000)]``,
  the configuration of the RL Zoo YAMLs (the entropy-coefficient optimizer becomes td-AmsGrad too, and
  every td-AmsGrad counts its v_max replacements);
* ``sb3-adam+callback``: SB3's defaults plus ``VmaxReplacementCallback`` alone (its cost when there is
  nothing to track);
* ``td-amsgrad+vmax-callback``: ``td-amsgrad`` plus ``VmaxReplacementCallback`` alone (the actor's and
  critic's td-AmsGrad count their replacements, the entropy optimizer stays Adam).

Every model is built once with the same seed and warmed up with one ``learn`` call (which also takes
the random ``learning_starts`` steps). Then every round calls
``model.learn(--steps, reset_num_timesteps=False, callback=...)`` once per contender, in an order
shuffled afresh each round (interleaved, so load from other processes hits all contenders alike),
timed with ``time.perf_counter``: ``fps = environment steps / seconds``. The table gives the median fps
over rounds and, per contender, the median over rounds of its fps ratio to ``sb3-adam`` (and to
``td-amsgrad``) *measured in the same round*. The same numbers are also given from the process's CPU
time (``time.process_time``), which other processes on shared cores disturb much less than the wall
clock: the targets are checked on both, the wall-clock lines being the ones the issue asks for.

Run it from the repository root::

    python benchmarks/sac_throughput.py                              # 5 rounds x 1000 steps
    python benchmarks/sac_throughput.py --rounds 8 --steps 500 --output /tmp/sac_throughput.md
    python benchmarks/sac_throughput.py --profile                    # also the per-component time breakdown
    python benchmarks/sac_throughput.py --rounds 0 --profile --cprofile   # only the profiles
    python benchmarks/sac_throughput.py --flush-denormal             # with torch.set_flush_denormal(True)

``--flush-denormal`` sets the CPU's flush-to-zero / denormals-are-zero mode for the whole process (all
contenders): the first moments of parameters whose gradient is zero decay into float32 denormals and
stay there (``0.9 * 5.6e-45`` rounds back to ``5.6e-45``), and every CPU op that reads them is slow.

``--profile`` times, over ``--profile-rounds`` more interleaved learn calls per contender, where the time
of a learn call goes (rollouts, environment, callbacks, training, each optimizer's ``step``, the v_max
replacement counting) in CPU time, by wrapping those functions with ``time.process_time`` (about a
microsecond per call, unlike cProfile, which slows every Python call); ``--cprofile`` also prints
cProfile's top functions of one learn call per contender.

The targets checked at the end (PASS / FAIL lines):

* ``td-amsgrad+callback`` fps at least 0.98x ``sb3-adam`` (the issue's target);
* the callbacks cost under 2%: ``td-amsgrad+callback`` fps at least 0.98x ``td-amsgrad``;
* ``VmaxReplacementCallback`` alone costs under 2%: ``td-amsgrad+vmax-callback`` fps at least 0.98x
  ``td-amsgrad``;

each on the wall clock, then on CPU time.
"""

from __future__ import annotations

import argparse
import cProfile
import gc
import io
import pstats
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

import gymnasium as gym
import pybullet_envs_gymnasium  # noqa: F401  (registers the PyBullet environments)
import torch
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, ConvertCallback
from torch.optim import Optimizer

try:
    import sb3_damsgrad  # noqa: F401
except ModuleNotFoundError:  # run from a checkout where the package is not installed
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from machine import code_line, command_line, system_lines  # benchmarks/ is on sys.path when a script in it runs
from rounds import CLOCKS, Throughput, benchmark, learn, shuffled_rounds
from verdict import verdict

from sb3_damsgrad import DAmsGrad, SwapOptimizerCallback, TdAmsGrad, VmaxReplacementCallback, agent_optimizers
from sb3_damsgrad.optim import functional as functional_module  # where the eager and fused paths count replacements

ENV_ID = "InvertedPendulumBulletEnv-v0"
BASELINE = "sb3-adam"
TD = "td-amsgrad"
TD_CALLBACK = "td-amsgrad+callback"
ADAM_CALLBACK = "sb3-adam+callback"
#: td-AmsGrad with the replacement callback alone: counting changes no number of the optimizer (unlike
#: swapping the entropy optimizer), so the ratio to ``td-amsgrad`` is the callback's own cost
TD_VMAX_CALLBACK = "td-amsgrad+vmax-callback"
#: the lowest acceptable fps ratio of every target
TARGET_RATIO = 0.98
#: ``log_freq`` of the VmaxReplacementCallback, as in the RL Zoo YAMLs
LOG_FREQ = 1000

#: SAC hyperparameters of ``hyperparams/sac.yml`` for InvertedPendulumBulletEnv-v0 (``learning_starts`` apart)
SAC_KWARGS: dict[str, Any] = dict(
    learning_rate=7.3e-4,
    buffer_size=300_000,
    batch_size=256,
    ent_coef="auto",
    gamma=0.98,
    tau=0.02,
    train_freq=8,
    gradient_steps=8,
    use_sde=True,
)
POLICY_KWARGS: dict[str, Any] = dict(log_std_init=-3, net_arch=[400, 300], use_expln=True)


# ---------------------------------------------------------------------------- contenders
CallbackFactory = Callable[[], list[BaseCallback]]


@dataclass(frozen=True)
class Contender:
    """One SAC configuration.

    :param name: the name shown in the tables
    :param optimizer_class: the policy's ``optimizer_class`` (``None``: SB3's default, torch Adam)
    :param callbacks: builds the callbacks of one ``learn`` call (an empty list: no callback)
    """

    name: str
    optimizer_class: type[Optimizer] | None
    callbacks: CallbackFactory


def _no_callback() -> list[BaseCallback]:
    return []


def _zoo_callbacks() -> list[BaseCallback]:
    return [SwapOptimizerCallback(), VmaxReplacementCallback(log_freq=LOG_FREQ)]


def _replacement_callback() -> list[BaseCallback]:
    return [VmaxReplacementCallback(log_freq=LOG_FREQ)]


def contenders() -> dict[str, Contender]:
    """The configurations timed, by name, the baseline first.

    :return: the contenders
    """
    listed = [
        Contender(BASELINE, None, _no_callback),
        Contender(TD, TdAmsGrad, _no_callback),
        Contender(TD_CALLBACK, TdAmsGrad, _zoo_callbacks),
        Contender(ADAM_CALLBACK, None, _replacement_callback),
        Contender(TD_VMAX_CALLBACK, TdAmsGrad, _replacement_callback),
    ]
    return {c.name: c for c in listed}


def make_model(contender: Contender, *, learning_starts: int, seed: int) -> SAC:
    """A SAC agent on the CPU with the RL Zoo's hyperparameters and the contender's optimizer.

    :param contender: the configuration
    :param learning_starts: random steps before the first gradient step
    :param seed: seed of the agent and its environment
    :return: the agent, not trained yet
    """
    policy_kwargs = dict(POLICY_KWARGS)
    if contender.optimizer_class is not None:
        policy_kwargs["optimizer_class"] = contender.optimizer_class
    env = gym.make(ENV_ID)
    return SAC(
        "MlpPolicy",
        env,
        learning_starts=learning_starts,
        policy_kwargs=policy_kwargs,
        seed=seed,
        device="cpu",
        verbose=0,
        **SAC_KWARGS,
    )


# ---------------------------------------------------------------------------- profiling
class Clock:
    """CPU seconds (of the process) and calls accumulated per key by :meth:`wrap`-ped functions."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}
        self.calls: dict[str, int] = {}

    def add(self, key: str, seconds: float) -> None:
        """Add one call's time.

        :param key: what was timed
        :param seconds: its duration
        """
        self.seconds[key] = self.seconds.get(key, 0.0) + seconds
        self.calls[key] = self.calls.get(key, 0) + 1

    def wrap(self, key: str, function: Callable[..., Any]) -> Callable[..., Any]:
        """A function that calls ``function`` and adds its time to ``key``.

        :param key: what is timed
        :param function: the function to time
        :return: the timed function
        """
        clock = time.process_time

        def timed(*args: Any, **kwargs: Any) -> Any:
            start = clock()
            try:
                return function(*args, **kwargs)
            finally:
                self.add(key, clock() - start)

        return timed


#: rows of the breakdown, in order: (key, label); nested rows are indented and included in the row above
BREAKDOWN_ROWS: tuple[tuple[str, str], ...] = (
    ("learn", "learn() total"),
    ("collect_rollouts", "collect_rollouts"),
    ("sample_action", "&nbsp;&nbsp;policy action (_sample_action)"),
    ("env.step", "&nbsp;&nbsp;env.step"),
    ("callback.step", "&nbsp;&nbsp;callbacks: update_locals + on_step"),
    ("train", "train"),
    ("optimizers", "&nbsp;&nbsp;optimizer.step, all"),
    ("actor.optimizer", "&nbsp;&nbsp;&nbsp;&nbsp;actor.optimizer.step"),
    ("critic.optimizer", "&nbsp;&nbsp;&nbsp;&nbsp;critic.optimizer.step"),
    ("ent_coef_optimizer", "&nbsp;&nbsp;&nbsp;&nbsp;ent_coef_optimizer.step"),
    ("count", "&nbsp;&nbsp;&nbsp;&nbsp;of which _count_replacements"),
    ("callback.start_end", "callbacks: on_training_start + on_training_end"),
    # not nested in one row: its records at steps are in the per-step row, the one at training end in the row above
    ("record", "VmaxReplacementCallback records (within the two callback rows)"),
)
OPTIMIZER_KEYS = ("actor.optimizer", "critic.optimizer", "ent_coef_optimizer")


def _set_attribute(target: object, name: str, value: Any, undo: list[Callable[[], None]]) -> None:
    """Set an attribute and remember how to restore it.

    :param target: the object (or module)
    :param name: the attribute
    :param value: its new value
    :param undo: where the restoring function is appended
    """
    had = name in vars(target)
    old = vars(target).get(name)

    def restore() -> None:
        if had:
            setattr(target, name, old)
        else:
            delattr(target, name)

    setattr(target, name, value)
    undo.append(restore)


def instrument(model: SAC, callback: BaseCallback, clock: Clock) -> Callable[[], None]:
    """Time the parts of ``model.learn`` into ``clock`` (instance attributes shadow the methods).

    :param model: the agent, after its first ``learn`` (so that its optimizers are final)
    :param callback: the callback that the ``learn`` call gets (a :class:`CallbackList` or :class:`ConvertCallback`)
    :param clock: where the times go
    :return: a function that removes the instrumentation
    """
    undo: list[Callable[[], None]] = []
    _set_attribute(model, "collect_rollouts", clock.wrap("collect_rollouts", model.collect_rollouts), undo)
    _set_attribute(model, "train", clock.wrap("train", model.train), undo)
    _set_attribute(model, "_sample_action", clock.wrap("sample_action", model._sample_action), undo)
    _set_attribute(model.env, "step", clock.wrap("env.step", model.env.step), undo)
    for name, opt in agent_optimizers(model).items():
        _set_attribute(opt, "step", clock.wrap(name, opt.step), undo)
    counting = clock.wrap("count", functional_module._count_replacements)
    _set_attribute(functional_module, "_count_replacements", counting, undo)
    for method in ("update_locals", "on_step"):
        _set_attribute(callback, method, clock.wrap("callback.step", getattr(callback, method)), undo)
    for method in ("on_training_start", "on_training_end"):
        _set_attribute(callback, method, clock.wrap("callback.start_end", getattr(callback, method)), undo)
    children = callback.callbacks if isinstance(callback, CallbackList) else []
    for child in children:
        if isinstance(child, VmaxReplacementCallback):
            # _record: the records at steps (through record) and the one at training end
            _set_attribute(child, "_record", clock.wrap("record", child._record), undo)

    def remove() -> None:
        for restore in reversed(undo):
            restore()

    return remove


def profile_once(model: SAC, contender: Contender, steps: int) -> dict[str, tuple[float, int]]:
    """One instrumented ``learn`` call: CPU time and calls per breakdown key, per 1000 environment steps.

    :param model: the warmed-up agent
    :param contender: its configuration
    :param steps: environment steps of the call
    :return: ``{key: (milliseconds per 1000 steps, calls per 1000 steps)}``
    """
    callbacks = contender.callbacks()
    # what SB3 builds from the ``callback`` argument, built here so that it can be instrumented
    callback: BaseCallback = CallbackList(callbacks) if callbacks else ConvertCallback(None)
    clock = Clock()
    remove = instrument(model, callback, clock)
    before = model.num_timesteps
    gc.collect()
    gc.disable()
    try:
        start = time.process_time()
        model.learn(steps, callback=callback, reset_num_timesteps=False)
        clock.add("learn", time.process_time() - start)
    finally:
        gc.enable()
        remove()
    clock.seconds["optimizers"] = sum(clock.seconds.get(key, 0.0) for key in OPTIMIZER_KEYS)
    clock.calls["optimizers"] = sum(clock.calls.get(key, 0) for key in OPTIMIZER_KEYS)
    scale = 1000 / (model.num_timesteps - before)
    return {key: (1e3 * seconds * scale, round(clock.calls[key] * scale)) for key, seconds in clock.seconds.items()}


def profile_breakdown(
    models: dict[str, SAC], configs: dict[str, Contender], *, rounds: int, steps: int, seed: int = 0
) -> dict[str, dict[str, tuple[float, int]]]:
    """Median over interleaved instrumented rounds of :func:`profile_once`.

    :param models: the warmed-up agents by contender name
    :param configs: the contenders by name
    :param rounds: number of instrumented rounds
    :param steps: environment steps per contender per round
    :param seed: seed of the rounds' order
    :return: per contender, ``{key: (median milliseconds per 1000 steps, calls per 1000 steps)}``
    """
    samples: dict[str, list[dict[str, tuple[float, int]]]] = {name: [] for name in models}
    names = list(models)
    for index, order in enumerate(shuffled_rounds(names, rounds, seed)):
        for name in order:
            samples[name].append(profile_once(models[name], configs[name], steps))
        print(f"profile round {index + 1}/{rounds} done", flush=True)
    medians: dict[str, dict[str, tuple[float, int]]] = {}
    for name, runs in samples.items():
        keys = {key for run in runs for key in run}
        medians[name] = {
            key: (statistics.median(run.get(key, (0.0, 0))[0] for run in runs), max(run.get(key, (0.0, 0))[1] for run in runs))
            for key in keys
        }
    return medians


def format_breakdown(medians: dict[str, dict[str, tuple[float, int]]], rounds: int, steps: int) -> list[str]:
    """Markdown tables of the time breakdown, with the differences that the targets are about.

    :param medians: the result of :func:`profile_breakdown`
    :param rounds: number of instrumented rounds
    :param steps: environment steps per call
    :return: the tables' lines, with a heading
    """
    names = list(medians)

    def ms(name: str, key: str) -> float:
        return medians[name].get(key, (0.0, 0))[0]

    lines = [
        f"### where the time goes: CPU ms per 1000 environment steps (median of {rounds} instrumented rounds x {steps} steps)",
        "",
        "| part | " + " | ".join(names) + f" | {TD_CALLBACK} minus {TD} | {TD_CALLBACK} minus {BASELINE} |",
        "|---|" + "---:|" * (len(names) + 2),
    ]
    for key, label in BREAKDOWN_ROWS:
        if not any(key in medians[name] for name in names):
            continue
        cells = [f"{ms(name, key):,.1f}" if key in medians[name] else "-" for name in names]
        deltas = [f"{ms(TD_CALLBACK, key) - ms(other, key):+,.1f}" for other in (TD, BASELINE)]
        lines.append(f"| {label} | " + " | ".join(cells + deltas) + " |")
    lines += [
        "",
        "µs per call (calls per 1000 environment steps):",
        "",
        "| call | " + " | ".join(names) + " |",
        "|---|" + "---:|" * len(names),
    ]
    for key in (*OPTIMIZER_KEYS, "count", "callback.step", "record"):
        cells = []
        for name in names:
            milliseconds, calls = medians[name].get(key, (0.0, 0))
            cells.append(f"{1e3 * milliseconds / calls:,.1f} ({calls:,})" if calls else "-")
        lines.append(f"| {key} | " + " | ".join(cells) + " |")
    total = ms(BASELINE, "learn")
    extra = ms(TD_CALLBACK, "learn") - total
    parts = ", ".join(
        f"{label} {ms(TD_CALLBACK, key) - ms(BASELINE, key):+.1f}"
        for key, label in (
            ("optimizers", "optimizer steps"),
            ("count", "of which counting"),
            ("callback.step", "callbacks per step"),
            ("callback.start_end", "callbacks at start/end"),
            ("env.step", "env.step"),
            ("sample_action", "policy action"),
        )
    )
    lines += [
        "",
        f"{TD_CALLBACK} takes {extra:+.1f} ms per 1000 steps more than {BASELINE} ({100 * extra / total:+.1f}% of its "
        f"{total:,.0f} ms): {parts}",
    ]
    return lines


def cprofile_tables(models: dict[str, SAC], configs: dict[str, Contender], *, steps: int, row_limit: int = 15) -> list[str]:
    """cProfile's top functions by own time of one ``learn`` call per contender.

    cProfile slows every Python call, so Python-heavy code looks more expensive than it is.

    :param models: the warmed-up agents by contender name
    :param configs: the contenders by name
    :param steps: environment steps of each call
    :param row_limit: functions per table
    :return: the tables' lines
    """
    lines = []
    for name, model in models.items():
        profiler = cProfile.Profile()
        callbacks = configs[name].callbacks()
        profiler.enable()
        model.learn(steps, callback=callbacks or None, reset_num_timesteps=False)
        profiler.disable()
        stream = io.StringIO()
        pstats.Stats(profiler, stream=stream).sort_stats("tottime").print_stats(row_limit)
        body = stream.getvalue().strip().splitlines()
        start = next((i for i, line in enumerate(body) if "ncalls" in line), 0)
        lines += [f"#### cProfile of {name} ({steps} steps), top {row_limit} by tottime", "", "```"]
        lines += [*body[max(start - 2, 0) :], "```", ""]
    return lines


# ---------------------------------------------------------------------------- reporting
def _package_version(name: str) -> str:
    try:
        return version(name)
    except PackageNotFoundError:
        return "?"


def machine_info(flush_denormal: bool = False) -> list[str]:
    """Lines describing the machine and the software.

    :param flush_denormal: whether ``torch.set_flush_denormal(True)`` is in effect
    :return: markdown bullet lines
    """
    return [
        *system_lines(with_load=True),
        f"- stable-baselines3 {_package_version('stable-baselines3')}, gymnasium {_package_version('gymnasium')}, "
        f"pybullet {_package_version('pybullet')}, pybullet-envs-gymnasium {_package_version('pybullet-envs-gymnasium')}",
        code_line(),
        f"- torch threads: {torch.get_num_threads()}, dtype float32, device cpu, flush denormals: "
        f"{'on' if flush_denormal else 'off'}",
    ]


def optimizer_summary(model: SAC) -> str:
    """The agent's optimizers, and whether each counts its v_max replacements.

    :param model: the agent
    :return: e.g. ``actor TdAmsGrad (tracking), critic TdAmsGrad (tracking), ent_coef Adam``
    """
    parts = []
    for name, opt in agent_optimizers(model).items():
        label = name.removesuffix(".optimizer").removesuffix("_optimizer")
        tracking = " (tracking)" if isinstance(opt, DAmsGrad) and opt.track_replacements else ""
        parts.append(f"{label} {type(opt).__name__}{tracking}")
    return ", ".join(parts)


def format_table(results: Throughput, models: dict[str, SAC]) -> list[str]:
    """A markdown table of the throughput results.

    :param results: the per-round results
    :param models: the agents (for their optimizers)
    :return: the table's lines, with a heading
    """
    names = results.contenders
    lines = [
        f"### SAC on {ENV_ID}: environment steps per second ({results.rounds} rounds x {results.steps} steps)",
        "",
        "wall: `time.perf_counter`; cpu: `time.process_time` of this process; ratios are medians of per-round ratios",
        "",
        f"| contender | median fps wall | ratio vs {BASELINE} wall | p25-p75 wall | ratio vs {TD} wall "
        f"| median fps cpu | ratio vs {BASELINE} cpu | p25-p75 cpu | ratio vs {TD} cpu | episodes/round | optimizers |",
        "|---|" + "---:|" * 9 + "---|",
    ]
    for name in names:
        cells = [name]
        for clock in CLOCKS:
            ratios = sorted(results.ratios(name, BASELINE, clock))
            q1, _, q3 = statistics.quantiles(ratios, n=4, method="inclusive") if len(ratios) > 1 else (ratios[0],) * 3
            vs_td = f"{results.ratio(name, TD, clock):.3f}" if name in (TD_CALLBACK, TD_VMAX_CALLBACK) and TD in names else "-"
            cells += [
                f"{results.median_fps(name, clock):.1f}",
                f"{results.ratio(name, BASELINE, clock):.3f}",
                f"{q1:.3f}-{q3:.3f}",
                vs_td,
            ]
        cells += [f"{statistics.median(results.episodes[name]):g}", optimizer_summary(models[name])]
        lines.append("| " + " | ".join(cells) + " |")
    for clock in CLOCKS:
        lines += ["", f"per-round fps ratios, {clock}:", ""]
        pairs = [(name, BASELINE) for name in names if name != BASELINE]
        pairs += [(name, TD) for name in (TD_CALLBACK, TD_VMAX_CALLBACK) if name in names and TD in names]
        for name, baseline in pairs:
            ratios = ", ".join(f"{r:.3f}" for r in results.ratios(name, baseline, clock))
            lines.append(f"- {name} vs {baseline}: {ratios}")
    return lines


def check_targets(results: Throughput) -> list[str]:
    """PASS / FAIL lines for the throughput targets.

    :param results: the per-round results
    :return: one line per target
    """
    targets = [
        (TD_CALLBACK, BASELINE, "the target"),
        (TD_CALLBACK, TD, "callback overhead < 2%"),
        (TD_VMAX_CALLBACK, TD, "VmaxReplacementCallback alone < 2%"),
    ]
    lines = []
    for clock in CLOCKS:
        for contender, baseline, why in targets:
            if contender not in results.contenders or baseline not in results.contenders:
                continue
            what = f"{contender} fps >= {TARGET_RATIO:.2f}x {baseline} ({why}), {clock} clock"
            lines.append(verdict(what, results.ratios(contender, baseline, clock), TARGET_RATIO, at_most=False))
    return lines


# ---------------------------------------------------------------------------- command line
def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """Parse the command line.

    :param argv: the arguments (``sys.argv[1:]`` when ``None``)
    :return: the parsed options
    """
    names = list(contenders())
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0] if __doc__ else None)
    parser.add_argument("--rounds", type=int, default=5, help="interleaved timed rounds (default: 5; 0: profile only)")
    parser.add_argument("--steps", type=int, default=1000, help="environment steps per contender per round (default: 1000)")
    parser.add_argument(
        "--warmup", type=int, default=500, help="environment steps of each model's first, untimed learn (default: 500)"
    )
    parser.add_argument("--learning-starts", type=int, default=100, help="random steps before training (default: 100)")
    parser.add_argument(
        "--contenders", nargs="+", choices=names, default=names, help=f"contenders to run (default: all; {BASELINE} always)"
    )
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads (default: 1)")
    parser.add_argument("--seed", type=int, default=0, help="seed of every agent and environment")
    parser.add_argument(
        "--flush-denormal", action="store_true", help="torch.set_flush_denormal(True) for the whole run (all contenders)"
    )
    parser.add_argument("--output", type=Path, default=None, help="also write the report to this markdown file")
    parser.add_argument("--profile", action="store_true", help="also time the parts of learn() per contender")
    parser.add_argument("--profile-rounds", type=int, default=3, help="instrumented rounds of --profile (default: 3)")
    parser.add_argument("--cprofile", action="store_true", help="also print cProfile's top functions of one learn call")
    args = parser.parse_args(argv)
    for option in ("rounds", "steps", "warmup", "learning_starts", "profile_rounds", "threads"):
        value = getattr(args, option)
        least = 0 if option in ("rounds", "learning_starts") else 1
        if value < least:
            parser.error(f"--{option.replace('_', '-')} must be >= {least}")
    if args.warmup <= args.learning_starts:
        parser.error("--warmup must exceed --learning-starts, so that the warm-up trains too")
    if args.rounds == 0 and not (args.profile or args.cprofile):
        parser.error("--rounds 0 needs --profile or --cprofile")
    if args.profile and not {TD, TD_CALLBACK} <= {BASELINE, *args.contenders}:
        parser.error(f"--profile compares {TD_CALLBACK} with {TD}: give both in --contenders")
    return args


def main(argv: Sequence[str] | None = None) -> int:
    """Run the benchmark and print (and optionally write) the report.

    :param argv: the arguments (``sys.argv[1:]`` when ``None``)
    :return: the exit status
    """
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.set_default_dtype(torch.float32)
    flush_denormal = bool(args.flush_denormal and torch.set_flush_denormal(True))
    if args.flush_denormal and not flush_denormal:
        print("note: --flush-denormal is not supported on this CPU; running without it")
    command = command_line(argv)
    configs = {name: c for name, c in contenders().items() if name == BASELINE or name in args.contenders}
    report = ["## SAC training throughput", "", *machine_info(flush_denormal), f"- command: `{command}`", ""]
    print("\n".join(report), flush=True)
    models: dict[str, SAC] = {}
    for name, contender in configs.items():
        models[name] = make_model(contender, learning_starts=args.learning_starts, seed=args.seed)
        fps = learn(models[name], contender.callbacks(), args.warmup, first=True)
        print(f"warm-up {name}: {args.warmup} steps at {fps['wall']:.1f} fps ({fps['cpu']:.1f} on CPU time)", flush=True)
    if args.rounds:
        callbacks = {name: contender.callbacks for name, contender in configs.items()}
        results = benchmark(models, callbacks, rounds=args.rounds, steps=args.steps, seed=args.seed)
        table = ["", *format_table(results, models), ""]
        print("\n".join(table), flush=True)
        report += table
        verdicts = check_targets(results)  # the targets whose two contenders ran
        if verdicts:
            targets = ["### targets", "", *verdicts, ""]
            print("\n".join(targets), flush=True)
            report += targets
    if args.profile:
        medians = profile_breakdown(models, configs, rounds=args.profile_rounds, steps=args.steps, seed=args.seed)
        lines = ["", *format_breakdown(medians, args.profile_rounds, args.steps), ""]
        print("\n".join(lines), flush=True)
        report += lines
    if args.cprofile:
        lines = cprofile_tables(models, configs, steps=args.steps)
        print("\n".join(lines), flush=True)
        report += lines
    if args.output is not None:
        args.output.write_text("\n".join(report) + "\n", encoding="utf-8")
        print(f"report written to {args.output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
