"""The command line of ``sb3-damsgrad latent``: train every variant and seed, or rewrite the report
from the saved runs."""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from collections.abc import Sequence
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import pandas as pd
import torch

from sb3_damsgrad.experiments.common.arguments import non_negative_int, positive_int
from sb3_damsgrad.experiments.common.output import add_output_options, resolve_output_dir
from sb3_damsgrad.experiments.common.seeds import add_seed_options, check_seeds, seeds_from_args
from sb3_damsgrad.experiments.common.variants import PROPOSAL, Variant, add_variant_options, expand_variants, parse_variant
from sb3_damsgrad.experiments.latent.data import DataConfig
from sb3_damsgrad.experiments.latent.model import Config, run_all
from sb3_damsgrad.experiments.latent.report import improvement_table, plot, report, software_versions, summary_table

__all__ = ["CONFIG_FILE", "DEFAULT_VARIANTS", "EXTRA_BETA3", "add_arguments", "config_from_args", "main", "run", "saved_runs"]

#: variants of the paper's comparison; the extra beta3 values below are added as td-AmsGrad
DEFAULT_VARIANTS = ("t-adam", "t-amsgrad", "td-amsgrad")
#: the settings of the trained runs, next to runs.csv: what --report-only checks its options against
CONFIG_FILE = "config.json"
#: the files whose presence makes a folder one of results
RESULTS = ("latent.md", "runs.csv", "summary.csv")
#: 0.99999 forgets on a timescale of 1e5 updates, beyond these runs; the sweep puts the timescale
#: below (2000) and near (10000) the default number of updates
EXTRA_BETA3 = (0.9995, 0.9999)


def run(
    output_dir: str | Path,
    variants: Sequence[Variant | str] = DEFAULT_VARIANTS,
    seeds: Sequence[int] = tuple(range(10)),
    config: Config | None = None,
    jobs: int = 1,
    progress: bool = False,
    reps: int = 2000,
    command_line: str = "",
    report_only: bool = False,
) -> str:
    """Train every variant with every seed, then write the tables, the figure and the report.

    :param output_dir: folder for the outputs (created if missing)
    :param variants: the variants, or their names (see :func:`~sb3_damsgrad.experiments.common.variants.parse_variant`)
    :param seeds: one run per seed and variant
    :param config: the model, data and schedule; ``None`` for :class:`Config`'s defaults
    :param jobs: parallel processes
    :param progress: show a progress bar over all updates
    :param reps: bootstrap replications of the CIs
    :param command_line: the command, written into the report
    :param report_only: train nothing; read the runs from ``runs.csv`` and ``curves.csv`` in
        ``output_dir`` (written by an earlier run with the same variants and seeds); the report
        keeps the command and versions the runs were trained with, from ``config.json``
    :return: the markdown report
    """
    config = Config() if config is None else config
    check_seeds(seeds)
    parsed = [v if isinstance(v, Variant) else parse_variant(v) for v in variants]
    output = Path(output_dir)
    output.mkdir(parents=True, exist_ok=True)
    versions = software_versions()
    if report_only:
        runs, curves = saved_runs(output, parsed, seeds, config)
        saved = json.loads((output / CONFIG_FILE).read_text())
        command_line, versions = saved["command"], saved["versions"]
    else:
        runs, curves = run_all(parsed, seeds, config, jobs=jobs, progress=progress)
        runs.to_csv(output / "runs.csv", index=False)
        curves.to_csv(output / "curves.csv", index=False)
        provenance = {"command": command_line, "versions": versions}
        (output / CONFIG_FILE).write_text(json.dumps({**_settings(config), **provenance}, indent=2) + "\n")
    summary = summary_table(runs, parsed, reps)
    summary.to_csv(output / "summary.csv", index=False)
    improvement = improvement_table(runs, reps=reps)
    improvement.to_csv(output / "probability_of_improvement.csv", index=False)
    plot(runs, curves, summary, parsed, output / "latent.png")
    text = report(parsed, seeds, config, summary, improvement, runs, command_line, versions)
    (output / "latent.md").write_text(text)
    return text


def _settings(config: Config) -> dict[str, Any]:
    """A config as flat ``{"updates": ..., "data.seed": ...}``, in JSON's types."""
    flat: dict[str, Any] = {}
    for key, value in json.loads(json.dumps(asdict(config))).items():
        flat.update({f"{key}.{k}": v for k, v in value.items()} if isinstance(value, dict) else {key: value})
    return flat


def saved_runs(
    output: Path, variants: Sequence[Variant], seeds: Sequence[int], config: Config
) -> tuple[pd.DataFrame, pd.DataFrame]:
    """``runs.csv`` and ``curves.csv`` of an earlier run, refused unless they hold exactly these runs,
    trained with ``config`` (the report states its settings).

    :param output: the experiment's folder
    :param variants: the variants the report is about
    :param seeds: its seeds
    :param config: the settings the report states
    :raises ValueError: naming what differs
    """
    # round_trip: pandas' default parser can miss a float's last bit, and the tables would move
    runs, curves = (pd.read_csv(output / name, float_precision="round_trip") for name in ("runs.csv", "curves.csv"))
    wanted = sorted((v.name, int(s)) for v in variants for s in seeds)
    if sorted(zip(runs["variant"], runs["seed"].astype(int))) != wanted:
        raise ValueError(
            f"{output / 'runs.csv'} holds other runs than variants={[v.name for v in variants]} x seeds={list(seeds)}"
        )
    saved = json.loads((output / CONFIG_FILE).read_text())
    if set(runs["updates"]) != {saved["updates"]}:
        counts = sorted(set(runs["updates"]))
        raise ValueError(f"{output / 'runs.csv'} holds runs of {counts} updates, not all of {saved['updates']}")
    for key, value in _settings(config).items():
        if key in saved and saved[key] != value:
            raise ValueError(
                f"the runs in {output} were trained with {key}={saved[key]!r}, not {value!r}: "
                "give the options they were trained with"
            )
    return runs, curves


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the options of the ``latent`` subcommand.

    :param parser: the subcommand's parser
    """
    defaults, data = Config(), DataConfig()
    add_output_options(parser, "latent")
    add_variant_options(parser, DEFAULT_VARIANTS, EXTRA_BETA3, swept="a td-AmsGrad variant")
    add_seed_options(parser, default=10)
    parser.add_argument("--updates", type=int, default=defaults.updates, help="optimizer updates per run")
    parser.add_argument("--eval-every", type=int, default=defaults.eval_every, help="updates between held-out evaluations")
    parser.add_argument("--log-every", type=int, default=defaults.log_every, help="updates per logged window")
    parser.add_argument("--horizon", type=int, default=defaults.horizon, help="T of the T-step prediction errors")
    parser.add_argument("--lr", type=float, default=defaults.lr, help="learning rate")
    parser.add_argument(
        "--betas", nargs=2, type=float, default=list(defaults.betas), metavar=("BETA1", "BETA2"),
        help="decay rates of the first and second momentum",
    )  # fmt: skip
    parser.add_argument("--batch-size", type=int, default=defaults.batch_size, help="transitions per update")
    parser.add_argument("--latent-dim", type=int, default=defaults.latent_dim, help="dimension of the latent")
    parser.add_argument("--hidden", type=int, default=defaults.hidden, help="units per hidden layer")
    parser.add_argument("--layers", type=int, default=defaults.layers, help="hidden layers per network")
    parser.add_argument("--kl-weight", type=float, default=defaults.kl_weight, help="beta of the KL term")
    parser.add_argument("--latent-weight", type=float, default=defaults.latent_weight, help="gamma of the latent term")
    parser.add_argument("--train-trajectories", type=int, default=data.train_trajectories, help="training trajectories")
    parser.add_argument("--test-trajectories", type=int, default=data.test_trajectories, help="held-out trajectories")
    parser.add_argument("--length", type=int, default=data.length, help="states per trajectory")
    parser.add_argument("--data-seed", type=non_negative_int, default=data.seed, help="seed of the data set")
    parser.add_argument("--jobs", type=positive_int, default=1, help="parallel training processes (one torch thread each)")
    parser.add_argument("--bootstrap-reps", type=positive_int, default=2000, help="bootstrap replications of the CIs")
    parser.add_argument(
        "--report-only", action="store_true", help="train nothing: write the tables, figure and report from runs.csv"
    )
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")


def config_from_args(args: argparse.Namespace) -> Config:
    """The :class:`Config` the parsed options describe.

    :param args: the parsed options (see :func:`add_arguments`)
    """
    data = replace(
        DataConfig(),
        train_trajectories=args.train_trajectories,
        test_trajectories=args.test_trajectories,
        length=args.length,
        seed=args.data_seed,
    )
    return Config(
        data=data,
        updates=args.updates,
        lr=args.lr,
        betas=(args.betas[0], args.betas[1]),
        batch_size=args.batch_size,
        latent_dim=args.latent_dim,
        hidden=args.hidden,
        layers=args.layers,
        kl_weight=args.kl_weight,
        latent_weight=args.latent_weight,
        log_every=args.log_every,
        eval_every=args.eval_every,
        horizon=args.horizon,
    )


def main(args: argparse.Namespace) -> int:
    """Run the ``latent`` subcommand and print the report.

    :param args: the parsed options (see :func:`add_arguments`)
    :return: the exit status
    """
    try:  # a bad option fails here, before any run starts
        config = config_from_args(args)
        variants = expand_variants(args.variants, args.beta3, bases=(PROPOSAL,), betas=config.betas)
        seeds = seeds_from_args(args)
        output_dir = resolve_output_dir(args, "latent", RESULTS, rewrite=args.report_only)
        if args.report_only:
            saved_runs(output_dir, variants, seeds, config)
    except (ValueError, FileNotFoundError) as error:
        print(f"sb3-damsgrad latent: error: {error}", file=sys.stderr)
        return 2
    for beta3 in args.beta3:
        if beta3 <= config.betas[1]:
            print(f"note: beta3={beta3:g} <= beta2={config.betas[1]:g} makes td-AmsGrad t-Adam")
    # the report names the command that trained the runs (--report-only keeps the one saved with them)
    command_line = shlex.join(["sb3-damsgrad", *sys.argv[1:]]) if sys.argv[1:2] == ["latent"] else ""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        text = run(output_dir, variants, seeds, config, jobs=args.jobs, progress=not args.no_progress,
                   reps=args.bootstrap_reps, command_line=command_line, report_only=args.report_only)  # fmt: skip
    finally:
        torch.set_num_threads(threads)
    print(text)
    print(f"wrote {output_dir}/runs.csv, curves.csv, summary.csv, probability_of_improvement.csv, latent.md, latent.png")
    return 0
