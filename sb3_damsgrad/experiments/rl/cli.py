"""The options of ``sb3-damsgrad rl``, their checks before any run, and the command itself."""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import shlex
import sys
import time
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import pandas as pd

from sb3_damsgrad.envs import TASKS
from sb3_damsgrad.experiments.common.arguments import positive_int, zoo_hyperparameter
from sb3_damsgrad.experiments.common.output import add_output_options, resolve_output_dir
from sb3_damsgrad.experiments.common.seeds import add_seed_options, seeds_from_args
from sb3_damsgrad.experiments.common.variants import PROPOSAL, TORCH_ADAM, beta3_argument, expand_variants, variant_argument
from sb3_damsgrad.experiments.nonstationary_rl import check_schedule, phase_report
from sb3_damsgrad.experiments.rl.grid import GridInterrupted, Run, RunConfig, check_resumable, plan, run_all
from sb3_damsgrad.experiments.rl.hyperparams import source_entry, variant_entry
from sb3_damsgrad.experiments.rl.results import report, saved_results
from sb3_damsgrad.experiments.rl.trained import check_agent, find_trained_agent, start_scores
from sb3_damsgrad.zoo.hyperparams import ENVS, check_override_names, zoo_hyperparams

__all__ = ["DEFAULT_VARIANTS", "EXIT_INTERRUPTED", "add_arguments", "command_line", "main"]

DEFAULT_VARIANTS = ("t-adam", "t-amsgrad", "td-amsgrad", TORCH_ADAM)
#: the exit status of a grid stopped by Ctrl-C or SIGTERM (128 + SIGINT, as a shell reports it)
EXIT_INTERRUPTED = 130
#: the file of the report, whose presence makes a folder one of results
REPORT = "report.md"


def env_kwarg(text: str) -> str:
    """An rl_zoo3 ``--env-kwargs`` entry, ``name:value`` with a Python expression as its value
    (rl_zoo3 evaluates it); returned unchanged.

    :param text: the value given on the command line
    """
    name, colon, value = text.partition(":")
    if not colon or not name.isidentifier() or not value:
        raise argparse.ArgumentTypeError(f"{text!r} is not name:value (e.g. goal:0.5)")
    try:
        eval(value, {})  # as rl_zoo3's StoreDict takes it
    except Exception as error:  # whatever the expression raises: rl_zoo3 would raise it in every run
        raise argparse.ArgumentTypeError(f"{text!r}: cannot evaluate {value!r} ({type(error).__name__}: {error})") from None
    return text


def env_kwargs_dict(entries: Sequence[str]) -> dict[str, Any]:
    """``--env-kwargs`` as the env's keyword arguments, evaluated as rl_zoo3 does.

    :param entries: ``name:value`` strings
    """
    return {name: eval(value, {}) for name, _, value in (entry.partition(":") for entry in entries)}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the options of ``sb3-damsgrad rl``.

    :param parser: the subcommand's parser
    """
    parser.add_argument("--algos", nargs="+", default=["sac"], help="rl_zoo3 algorithm names")
    parser.add_argument("--envs", nargs="+", default=[ENVS[0]], help="environment ids (any rl_zoo3 can make)")
    variants_help = "PRESET, PRESET(beta3=V) or torch-adam"
    parser.add_argument("--variants", nargs="+", type=variant_argument, default=list(DEFAULT_VARIANTS), help=variants_help)
    parser.add_argument("--beta3", nargs="*", type=beta3_argument, default=[], help="extra td-amsgrad beta3 values to sweep")
    add_seed_options(parser, default=5)
    parser.add_argument("--steps", type=positive_int, default=20_000, help="environment steps per run")
    parser.add_argument("--eval-freq", type=positive_int, default=2_000, help="evaluate every this many steps")
    parser.add_argument("--eval-episodes", type=positive_int, default=5, help="episodes per evaluation")
    parser.add_argument(
        "--hyperparams",
        nargs="*",
        type=zoo_hyperparameter,
        default=[],
        help="extra rl_zoo3 --hyperparams, e.g. learning_starts:1000",
    )
    parser.add_argument(
        "--conf-file",
        type=Path,
        default=None,
        help="your hyperparameter YAML, as rl_zoo3 train -conf takes it (env id -> hyperparameters), or the config.yml "
        "of an rl_zoo3 log folder; each variant changes only its optimizer (none: rl_zoo3's tuned hyperparameters)",
    )
    parser.add_argument(
        "--gym-packages", nargs="+", default=[], metavar="MODULE", help="modules to import that register your envs"
    )
    parser.add_argument(
        "--env-kwargs", nargs="+", type=env_kwarg, default=[], metavar="NAME:VALUE", help="keyword arguments of the env"
    )
    parser.add_argument(
        "--trained-agent",
        type=Path,
        default=None,
        metavar="PATH",
        help="a model zip, or an rl_zoo3 log folder (its <env>.zip, and <env>/config.yml and vecnormalize.pkl where "
        "present): every variant and seed continues from it for --steps; the report gives the gains over its score",
    )
    parser.add_argument("--log-freq", type=positive_int, default=1000, help="steps between replacement-rate records")
    parser.add_argument("--jobs", type=positive_int, default=1, help="runs in parallel")
    parser.add_argument("--backend", choices=["local", "dask"], default="local", help="where runs execute")
    parser.add_argument("--scheduler", default=None, help="dask scheduler address (none: a local cluster)")
    parser.add_argument("--bootstrap-reps", type=positive_int, default=2000, help="bootstrap replications of the CIs")
    add_output_options(parser, "rl")
    parser.add_argument(
        "--report-only",
        action="store_true",
        help="train nothing: write the tables, figure and report again from runs.csv, curves.csv and replacement_rates.csv",
    )
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")


#: options that do not change what the runs train, left out of the command a report quotes
_NOT_QUOTED = ("run", "command", "report_only", "no_progress", "overwrite")


def command_line(args: argparse.Namespace) -> str:
    """The ``sb3-damsgrad rl`` command line that gives these options.

    :param args: the parsed options
    """
    parts = ["sb3-damsgrad", "rl"]
    for key, value in vars(args).items():
        if key in _NOT_QUOTED or value is None or value == [] or (key == "first_seed" and value == 0):
            continue
        values = value if isinstance(value, list) else [value]
        parts += [f"--{key.replace('_', '-')}", *(shlex.quote(str(v)) for v in values)]
    return " ".join(parts)


def import_env_packages(packages: Sequence[str]) -> None:
    """Register the envs rl_zoo3 train registers (PyBullet's, ...) and those of ``packages``.

    :param packages: ``--gym-packages``
    """
    import rl_zoo3.import_envs  # noqa: F401

    for name in packages:
        try:
            importlib.import_module(name)
        except ImportError as error:
            raise ValueError(f"--gym-packages {name}: {error}") from None


def check_options(args: argparse.Namespace, config: RunConfig, runs: Sequence[Run]) -> RunConfig:
    """Refuse options that cannot give a report, before any run starts; for a trained agent, return
    the configuration with its checkpoint and optimizers.

    :param args: the parsed options
    :param config: the benchmark's configuration
    :param runs: the runs of the grid
    :raises ValueError: naming the option
    """
    import gymnasium

    if args.scheduler is not None and args.backend != "dask":
        raise ValueError(f"--scheduler {args.scheduler} is a dask scheduler: give --backend dask too")
    if args.backend == "dask" and importlib.util.find_spec("dask") is None:
        raise ValueError('--backend dask needs dask: pip install "sb3-damsgrad[distributed]"')
    if args.trained_agent is not None and (len(set(args.algos)) != 1 or len(set(args.envs)) != 1):
        raise ValueError("--trained-agent continues one agent: give one --algos and one --envs")
    if args.eval_freq > args.steps:
        raise ValueError(f"--eval-freq {args.eval_freq} > --steps {args.steps}: the runs would never be evaluated")
    if config.conf_file is not None and not config.conf_file.is_file():
        raise ValueError(f"--conf-file {config.conf_file}: no such file")
    agent = None if args.trained_agent is None else find_trained_agent(args.trained_agent, args.envs[0])
    if agent is not None and config.conf_file is None and agent.config is not None:
        config = replace(config, conf_file=agent.config)  # the hyperparameters it was trained with
    import_env_packages(config.gym_packages)
    for algo, env, variant in sorted({(run.algo, run.env, run.variant) for run in runs}, key=str):
        entry = variant_entry(algo, env, variant, config.log_freq, config.conf_file)
        check_schedule(env, entry, config.env_kwargs, config.steps)  # a non-stationary task's phases fit the runs
    for algo in sorted({run.algo for run in runs}):  # every override goes to every algo
        try:
            check_override_names(algo, [override.partition(":")[0] for override in config.overrides])
        except ValueError as error:
            raise ValueError(f"--hyperparams: {error}") from None
    for env in sorted({run.env for run in runs}):
        if env not in gymnasium.registry:
            packages = f" and --gym-packages {' '.join(config.gym_packages)}" if config.gym_packages else ""
            raise ValueError(f"env={env!r} is not registered with gymnasium (after rl_zoo3's envs{packages})")
    if agent is None:
        return config
    algo, env = args.algos[0], args.envs[0]
    swap = check_agent(agent, algo, env, _entry(algo, env, config), env_kwargs_dict(config.env_kwargs))
    return replace(config, trained_agent=agent.model, swap=tuple(swap))


def _entry(algo: str, env: str, config: RunConfig) -> dict[str, Any]:
    entry = source_entry(algo, env, config.conf_file)
    return zoo_hyperparams(algo, env) if entry is None else entry


def starting_scores(args: argparse.Namespace, config: RunConfig, seeds: list[int]) -> pd.DataFrame:
    """The starting policy's score on each seed, kept in ``start_scores.csv`` (reused when the grid resumes).

    :param args: the parsed options
    :param config: the benchmark's configuration, with its trained agent
    :param seeds: the seeds
    """
    path = config.output_dir / "start_scores.csv"
    algo, env = args.algos[0], args.envs[0]
    if path.exists():
        saved = pd.read_csv(path, float_precision="round_trip")
        if sorted(saved["seed"]) == seeds and set(saved["trained_agent"]) == {str(config.trained_agent)}:
            return saved
    assert config.trained_agent is not None
    agent = find_trained_agent(config.trained_agent, env)
    scores = start_scores(
        agent, algo, env, seeds, config.eval_episodes, _entry(algo, env, config), env_kwargs_dict(config.env_kwargs)
    )
    rows = [
        {"algo": algo, "env": env, "seed": seed, "return": score, "trained_agent": str(agent.model)}
        for seed, score in scores.items()
    ]
    frame = pd.DataFrame(rows)
    config.output_dir.mkdir(parents=True, exist_ok=True)
    frame.to_csv(path, index=False)
    return frame


def main(args: argparse.Namespace) -> int:
    """Run ``sb3-damsgrad rl``.

    :param args: the parsed options
    """
    try:  # a misspelt algo or env, or settings that cannot give a report, fail here, before any run starts
        output_dir = resolve_output_dir(args, "rl", (REPORT,), rewrite=args.report_only)
        config = RunConfig(
            output_dir=output_dir.resolve(),
            steps=args.steps,
            eval_freq=args.eval_freq,
            eval_episodes=args.eval_episodes,
            overrides=tuple(args.hyperparams),
            log_freq=args.log_freq,
            conf_file=None if args.conf_file is None else args.conf_file.resolve(),
            gym_packages=tuple(args.gym_packages),
            env_kwargs=tuple(args.env_kwargs),
        )
        variants = expand_variants(args.variants, args.beta3, bases=(PROPOSAL,))
        seeds = seeds_from_args(args)
        runs = plan(args.algos, args.envs, variants, seeds)
        config = check_options(args, config, runs)
        check_resumable(runs, config)
        saved = saved_results(runs, config) if args.report_only else None
        starts = None
        if saved is not None and config.trained_agent is not None:
            starts = pd.read_csv(config.output_dir / "start_scores.csv", float_precision="round_trip")
    except (ValueError, FileNotFoundError) as error:
        print(f"sb3-damsgrad rl: error: {error}", file=sys.stderr)
        return 2
    start = time.perf_counter()
    resume = "run the same command again to resume"
    if args.output_dir is None:  # the report quotes the command that writes to this folder again
        args.output_dir = output_dir
        resume = f"run the same command again with --output-dir {output_dir} to resume"
    if saved is not None:
        infos, results = saved[0], saved[1:]
    else:
        config.output_dir.mkdir(parents=True, exist_ok=True)
        backend = None
        if args.backend == "dask":
            from sb3_damsgrad.experiments.rl.grid import _dask_backend

            backend = _dask_backend(args.scheduler)
        try:
            if config.trained_agent is not None:
                starts = starting_scores(args, config, seeds)
            infos, results = run_all(runs, config, jobs=args.jobs, backend=backend, progress=not args.no_progress), None
        except GridInterrupted as stopped:
            print(f"{stopped}; {resume}", file=sys.stderr)
            return EXIT_INTERRUPTED
        except KeyboardInterrupt:  # while the starting policy was evaluated
            print(f"interrupted after 0 of {len(runs)} runs; {resume}", file=sys.stderr)
            return EXIT_INTERRUPTED
    print(
        report(runs, config, infos, reps=args.bootstrap_reps, command_line=command_line(args), results=results, start=starts)
    )
    if any(run.env in TASKS for run in runs):  # the non-stationary tasks' report per phase (phases.md)
        print(phase_report(config.output_dir, args.bootstrap_reps))
    print(f"wall time {time.perf_counter() - start:.0f} s; results in {config.output_dir}")
    return 0
