"""The report of the latent-dynamics experiment: errors with bootstrap CIs, the probability of
improvement and the paired differences, the markdown report and the figure."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from matplotlib.figure import Figure

from sb3_damsgrad.experiments.common.provenance import stamp
from sb3_damsgrad.experiments.common.stats import improvements, interval_estimates, paired_differences
from sb3_damsgrad.experiments.common.tables import markdown_table
from sb3_damsgrad.experiments.common.variants import PROPOSAL, Variant, display_name, timescale
from sb3_damsgrad.experiments.latent.data import GAITS
from sb3_damsgrad.experiments.latent.model import METRICS, Config

__all__ = [
    "IMPROVEMENT_COLUMNS",
    "PACKAGES",
    "error_table",
    "improvement_table",
    "plot",
    "report",
    "software_versions",
    "summary_table",
]

#: the distributions whose versions the report states
PACKAGES = ("torch", "rliable", "sb3-damsgrad")


def software_versions() -> str:
    """The versions of torch, rliable, this package and Python, and the machine, as the report states them."""
    return stamp(PACKAGES)


def summary_table(runs: pd.DataFrame, variants: Sequence[Variant], reps: int = 2000, seed: int = 0) -> pd.DataFrame:
    """Per variant and error: the mean over seeds with its 95% stratified-bootstrap CI (rliable).

    :param runs: see :func:`run_all`
    :param variants: the variants, in the order of the table
    :param reps: bootstrap replications
    :param seed: seed of the bootstrap
    """
    rows = []
    by_seed = runs.sort_values("seed", kind="stable")  # so that the CIs do not depend on the order of the rows
    for column, _ in METRICS:
        scores = {name: group[column].to_numpy()[:, None] for name, group in by_seed.groupby("variant", sort=False)}
        points, intervals = interval_estimates(scores, lambda s: np.array([np.mean(s)]), reps, seed)
        for variant in variants:
            low, high = np.asarray(intervals[variant.name]).ravel()
            rows.append(
                {
                    "variant": variant.name,
                    "metric": column,
                    "mean": float(np.asarray(points[variant.name]).ravel()[0]),
                    "ci_low": float(low),
                    "ci_high": float(high),
                }
            )
    return pd.DataFrame(rows)


#: the columns of probability_of_improvement.csv
IMPROVEMENT_COLUMNS = (
    "comparison", "metric", "probability", "ci_low", "ci_high",
    "error_difference", "difference_ci_low", "difference_ci_high", "lower_on_seeds",
)  # fmt: skip


def improvement_table(runs: pd.DataFrame, proposal: str = PROPOSAL, reps: int = 2000, seed: int = 0) -> pd.DataFrame:
    """P(``proposal`` has the lower error than each other variant) per error, with 95% CIs (rliable),
    and the paired view: ``proposal``'s error minus the other's on the same seed (which fixes the
    initialization and the batches of both), mean over seeds with its 95% CI, and on how many seeds
    ``proposal``'s error is the lower one.

    :param runs: see :func:`run_all`
    :param proposal: the variant compared with the others
    :param reps: bootstrap replications
    :param seed: seed of the bootstrap
    """
    rows = []
    for column, _ in METRICS:
        # rliable's probability of improvement is P(X > Y): lower errors are better, so negate them
        scores = {name: -group.set_index("seed")[column] for name, group in runs.groupby("variant")}
        paired = {row[0]: row[1:] for row in paired_differences(scores, proposal, reps, seed)}
        for other, probability, low, high in improvements(scores, proposal, reps, seed):
            # the scores are negated errors: negate the difference back, which swaps its CI's ends
            difference, difference_low, difference_high, lower, pairs = paired[other]
            rows.append(
                {
                    "comparison": f"{display_name(proposal)} better than {display_name(other)}",
                    "metric": column,
                    "probability": probability,
                    "ci_low": low,
                    "ci_high": high,
                    "error_difference": -difference,
                    "difference_ci_low": -difference_high,
                    "difference_ci_high": -difference_low,
                    "lower_on_seeds": f"{lower}/{pairs}",
                }
            )
    return pd.DataFrame(rows, columns=[*IMPROVEMENT_COLUMNS])


def _variant_rows(variants: Sequence[Variant], seeds: Sequence[int], config: Config) -> pd.DataFrame:
    rows = [{**timescale(v, config.betas), "updates per run": config.updates, "runs (seeds)": len(seeds)} for v in variants]
    return pd.DataFrame(rows)


def error_table(summary: pd.DataFrame) -> pd.DataFrame:
    cells: dict[str, dict[str, str]] = {}
    for row in summary.itertuples(index=False):
        title = dict(METRICS)[str(row.metric)]
        cells.setdefault(display_name(str(row.variant)), {})[title] = f"{row.mean:.4g} [{row.ci_low:.4g}, {row.ci_high:.4g}]"
    return pd.DataFrame.from_dict(cells, orient="index").rename_axis("variant").reset_index()


def _improvement_cells(improvement: pd.DataFrame) -> pd.DataFrame:
    cells: dict[str, dict[str, str]] = {}
    for row in improvement.itertuples(index=False):
        title = dict(METRICS)[str(row.metric)]
        cells.setdefault(str(row.comparison), {})[title] = f"{row.probability:.2f} [{row.ci_low:.2f}, {row.ci_high:.2f}]"
    return pd.DataFrame.from_dict(cells, orient="index").rename_axis("comparison").reset_index()


def _difference_cells(improvement: pd.DataFrame) -> pd.DataFrame:
    cells: dict[str, dict[str, str]] = {}
    for row in improvement.itertuples(index=False):
        title = dict(METRICS)[str(row.metric)]
        other = str(row.comparison).split(" better than ", 1)[1]
        cell = (
            f"{row.error_difference:+.3g} [{row.difference_ci_low:+.3g}, {row.difference_ci_high:+.3g}], {row.lower_on_seeds}"
        )
        cells.setdefault(f"{display_name(PROPOSAL)} minus {other}", {})[title] = cell
    return pd.DataFrame.from_dict(cells, orient="index").rename_axis("difference").reset_index()


def report(
    variants: Sequence[Variant],
    seeds: Sequence[int],
    config: Config,
    summary: pd.DataFrame,
    improvement: pd.DataFrame,
    runs: pd.DataFrame,
    command_line: str = "",
    versions: str = "",
) -> str:
    """The markdown report: setup, versions, updates next to each ``beta3`` timescale, the two tables.

    :param variants: the variants
    :param seeds: the seeds
    :param config: the model, data and schedule
    :param summary: see :func:`summary_table`
    :param improvement: see :func:`improvement_table`
    :param runs: see :func:`run_all`
    :param command_line: the command that produced the results, for the record
    :param versions: the software the results were produced with (:func:`software_versions`); by
        default this process's
    """
    data = config.data
    lines = [
        "# Latent dynamics of hexapod walking (the paper's q-VAE experiment, on CPG data made at run time)\n",
        *([f"Command: `{command_line}`\n"] if command_line else []),
        f"Versions: {versions or software_versions()}. "
        f"{len(runs)} runs, {runs['wall_s'].sum() / 60:.1f} min of training in all "
        f"({runs['wall_s'].median():.0f} s per run, median).\n",
        f"Data: {data.train_trajectories} training and {data.test_trajectories} held-out trajectories of "
        f"{data.length} states ({data.dt:g} s apart) of 18 joint angles from coupled CPG oscillators "
        f"({', '.join(GAITS)} gaits), data seed {data.seed}. Model: encoder, latent dynamics (residual) and "
        f"decoder, each {config.layers} hidden layers of {config.hidden} with LayerNorm and Swish; latent "
        f"dimension {config.latent_dim}; loss -ln p(x'|z') + {config.kl_weight:g} KL + {config.latent_weight:g} "
        f"(-ln rho(z'|x')), i.e. q-VAE at q = 1. lr={config.lr:g}, betas={config.betas}, batch "
        f"{config.batch_size}, seeds {list(seeds)}.\n",
        f"Each run made **{config.updates} optimizer updates**; d-AmsGrad forgets v_max on the timescale "
        "1/(1-beta3), so a beta3 whose timescale is far beyond the updates behaves as t-AmsGrad here.\n",
        markdown_table(_variant_rows(variants, seeds, config)),
        f"## Prediction errors on the held-out trajectories after {config.updates} updates: "
        "mean over seeds [95% bootstrap CI]\n",
        "State errors are MSEs of standardized joint angles (1 = predicting the mean); latent errors are "
        "divided by the variance of the encoder's latents. 1-step: from the previous state; T-step: "
        f"from the first state of each window of {config.horizon + 1} states only, {config.horizon} steps ahead.\n",
        markdown_table(error_table(summary)),
    ]
    if not improvement.empty:
        lines += [
            f"## Probability that {display_name(PROPOSAL)} predicts better (lower error) [95% CI]\n",
            "rliable's probability of improvement: it compares the two sets of runs as independent samples.\n",
            markdown_table(_improvement_cells(improvement)),
            f"## Paired by seed: {display_name(PROPOSAL)}'s error minus the other's\n",
            "A seed fixes the initialization, the batches and the encoder's samples of every variant alike, "
            "so the runs come in pairs. Mean over seeds of the per-seed difference [95% bootstrap CI over "
            f"seeds], then the seeds on which {display_name(PROPOSAL)}'s error is the lower one. Negative: "
            f"{display_name(PROPOSAL)} predicts better.\n",
            markdown_table(_difference_cells(improvement)),
        ]
    lines.append("![prediction errors, training loss and replacement rate](latent.png)\n")
    return "\n".join(lines)


def _log_scale_if_positive(ax: Any, values: np.ndarray, scale: str) -> None:
    """Put ``ax`` on ``scale`` unless no plotted value is finite and positive (every run diverged),
    where matplotlib would refuse the log scale when the figure is saved, and the report be lost."""
    finite = values[np.isfinite(values)]
    if (finite > 0).any():
        ax.set_yscale(scale)


def plot(runs: pd.DataFrame, curves: pd.DataFrame, summary: pd.DataFrame, variants: Sequence[Variant], path: Path) -> None:
    """The four errors per variant (each seed a dot, the mean with its 95% CI) above the curves.

    The lower row: the held-out T-step state and 1-step latent errors, the training loss and the
    v_max replacement rate over the updates (means over seeds).

    :param runs: see :func:`run_all`
    :param curves: see :func:`run_all`
    :param summary: see :func:`summary_table`
    :param variants: the variants, in the order of the legend
    :param path: the PNG to write
    """
    figure = Figure(figsize=(16.0, 8.0), layout="constrained")
    axes = figure.subplots(2, len(METRICS), squeeze=False)
    colors = {variant.name: f"C{i % 10}" for i, variant in enumerate(variants)}
    jitter = np.random.default_rng(0)
    for column, (metric, title) in enumerate(METRICS):
        ax = axes[0, column]
        for position, variant in enumerate(variants):
            values = runs.loc[runs["variant"] == variant.name, metric].to_numpy()
            spread = jitter.uniform(-0.15, 0.15, len(values))
            ax.scatter(position + spread, values, s=12, color=colors[variant.name], alpha=0.6)
            row = summary[(summary["variant"] == variant.name) & (summary["metric"] == metric)].iloc[0]
            with np.errstate(invalid="ignore"):  # runs that all diverged: inf - inf, a bar not drawn
                below, above = row["mean"] - row["ci_low"], row["ci_high"] - row["mean"]
            ax.errorbar(position, row["mean"], yerr=[[below], [above]], fmt="_", markersize=22, capsize=6, color="black")
        labels = [display_name(v.name).replace("(beta3=", "\nbeta3=").rstrip(")") for v in variants]
        ax.set_xticks(range(len(variants)), labels, fontsize=7, rotation=30, ha="right", rotation_mode="anchor")
        _log_scale_if_positive(ax, runs[metric].to_numpy(), "log")
        ax.set_title(f"{title} error")
        ax.grid(True, axis="y", which="both", alpha=0.3)
    axes[0, 0].set_ylabel("held-out error after training\n(dots: seeds, bar: mean, 95% CI)")
    lower = (
        ("state_Tstep", "held-out T-step state error"),
        ("latent_1step", "held-out 1-step latent error"),
        ("loss", "training loss (window mean)"),
        ("replacement_rate", "v_max replacement rate"),
    )
    for column, (quantity, title) in enumerate(lower):
        ax = axes[1, column]
        for variant in variants:
            values = curves[curves["variant"] == variant.name].dropna(subset=[quantity]).groupby("step")[quantity].mean()
            ax.plot(values.index, values.to_numpy(), color=colors[variant.name], label=display_name(variant.name))
        if quantity == "replacement_rate":
            # t-AmsGrad's rate falls towards 0, which a log scale cannot show
            ax.set_yscale("symlog", linthresh=1e-4)
            ax.set_ylim(0.0, 2.0)
        else:
            _log_scale_if_positive(ax, curves[quantity].to_numpy(dtype=float), "log" if quantity != "loss" else "symlog")
        ax.set_xlabel("optimizer updates")
        ax.set_title(title, fontsize=10)
        ax.grid(True, which="major", alpha=0.3)
    axes[1, 3].legend(fontsize=8, loc="lower left")
    figure.suptitle(
        f"Latent dynamics of CPG hexapod walking: {runs['seed'].nunique()} seeds per variant, "
        f"{int(runs['updates'].iloc[0])} updates per run; lower row: means over seeds"
    )
    figure.savefig(path, dpi=110)
