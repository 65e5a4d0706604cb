"""The report of a grid: evaluation returns and replacement rates read from the runs' logs, the
final-score and improvement tables, the learning curves; CSV, markdown and PNG."""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from sb3_damsgrad.experiments.common.provenance import machine, versions
from sb3_damsgrad.experiments.common.stats import improvements, interval_estimates, paired_differences
from sb3_damsgrad.experiments.common.tables import markdown_table
from sb3_damsgrad.experiments.common.variants import PROPOSAL
from sb3_damsgrad.experiments.rl.grid import PACKAGES, Run, RunConfig, check_trained_with

__all__ = [
    "curve_iqms",
    "final_scores",
    "gain_table",
    "improvement_table",
    "load_curves",
    "load_replacement_rates",
    "mean_over_seeds",
    "plot",
    "report",
    "saved_results",
    "score_table",
    "trained_with",
]


def saved_results(runs: Sequence[Run], config: RunConfig) -> tuple[list[dict[str, Any]], pd.DataFrame, pd.DataFrame]:
    """``runs.csv``, ``curves.csv`` and ``replacement_rates.csv`` of an earlier report, refused unless
    they hold exactly these runs, trained with these settings (the report states them).

    :param runs: the runs of the grid
    :param config: the benchmark's configuration
    :return: the runs' ``run.json`` contents, the evaluation returns and the replacement rates
    :raises ValueError: naming what differs
    """
    out = config.output_dir
    table = pd.read_csv(out / "runs.csv")
    wanted = sorted((run.algo, run.env, run.variant.name, run.seed) for run in runs)
    saved = sorted(zip(table["algo"], table["env"], table["variant"], table["seed"].astype(int)))
    if saved != wanted:
        raise ValueError(f"{out / 'runs.csv'} holds other runs than the {len(runs)} of these options")
    records = table.to_dict("records")
    # an empty cell is what run.json holds as None (torch-adam's beta3): every row keeps every column
    infos = [{k: None if isinstance(v, float) and math.isnan(v) else v for k, v in row.items()} for row in records]
    for info in infos:
        check_trained_with(info, config, f"a run in {out / 'runs.csv'}")
    # round_trip: pandas' default parser can miss a float's last bit, and the CSVs written again would move
    curves, rates = (pd.read_csv(out / name, float_precision="round_trip") for name in ("curves.csv", "replacement_rates.csv"))
    return infos, curves, rates


def _finished(runs: Sequence[Run], config: RunConfig) -> list[Run]:
    return [run for run in runs if run.done(config)]


def load_curves(config: RunConfig, runs: Sequence[Run]) -> pd.DataFrame:
    """Evaluation returns of every finished run: one row per (run, evaluation).

    :param config: the benchmark's configuration
    :param runs: the runs
    """
    rows = []
    for run in _finished(runs, config):
        for npz in run.folder(config).glob("logs/*/*/evaluations.npz"):
            data = np.load(npz)
            for timestep, returns in zip(data["timesteps"], data["results"]):
                rows.append((run.algo, run.env, run.variant.name, run.seed, int(timestep), float(np.mean(returns))))
    return pd.DataFrame(rows, columns=["algo", "env", "variant", "seed", "timesteps", "return"])


def load_replacement_rates(config: RunConfig, runs: Sequence[Run]) -> pd.DataFrame:
    """The ``damsgrad/*_replacement_rate`` scalars of every finished run, from its TensorBoard logs.

    :param config: the benchmark's configuration
    :param runs: the runs
    """
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    rows = []
    for run in _finished(runs, config):
        for events in run.folder(config).glob("tb/**/events.out.tfevents.*"):
            accumulator = EventAccumulator(str(events), size_guidance={"scalars": 0})
            accumulator.Reload()
            for tag in accumulator.Tags()["scalars"]:
                if tag.startswith("damsgrad/") and tag.endswith("_replacement_rate") and tag.count("/") == 1:
                    optimizer = tag.removeprefix("damsgrad/").removesuffix("_replacement_rate")
                    # the callback's dump at training end can share the step of the agent's (or the
                    # evaluation's) last dump; its record there covers the windows dumped at that
                    # step too, so the last record of a step (by wall time) is kept
                    scalars = sorted(accumulator.Scalars(tag), key=lambda scalar: scalar.wall_time)
                    last = {scalar.step: scalar.value for scalar in scalars}
                    rows += [
                        (run.algo, run.env, run.variant.name, run.seed, optimizer, step, rate)
                        for step, rate in sorted(last.items())
                    ]
    return pd.DataFrame(rows, columns=["algo", "env", "variant", "seed", "optimizer", "timesteps", "rate"])


def _score_matrix(curves: pd.DataFrame) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Returns per variant as (seeds, evaluations), on the evaluation points all runs share."""
    table = curves.pivot_table(index=["variant", "seed"], columns="timesteps", values="return")
    table = table.dropna(axis=1)
    frames = table.columns.to_numpy()
    return frames, {variant: table.loc[variant].to_numpy() for variant in table.index.get_level_values(0).unique()}


def _without_nan_runs(curves: pd.DataFrame, rates: pd.DataFrame) -> tuple[pd.DataFrame, pd.DataFrame, str]:
    """The curves and replacement rates without the runs that have a NaN evaluation return, and
    those runs named (or "").

    A NaN would blank every statistic of its variant, or drop its evaluation from every curve.

    :param curves: from :func:`load_curves`
    :param rates: from :func:`load_replacement_rates`
    """
    keys = ["algo", "env", "variant", "seed"]
    bad = curves.loc[curves["return"].isna(), keys].drop_duplicates()
    if bad.empty:
        return curves, rates, ""
    names = ", ".join(f"{algo} {env} {variant} seed {seed}" for algo, env, variant, seed in bad.itertuples(index=False))
    warnings.warn(f"NaN evaluation returns in {names}: these runs are left out of the scores and curves", stacklevel=2)

    def kept(frame: pd.DataFrame) -> pd.DataFrame:
        merged = frame.merge(bad, on=keys, how="left", indicator=True)
        return merged[merged["_merge"] == "left_only"].drop(columns="_merge").reset_index(drop=True)

    return kept(curves), kept(rates) if len(rates) else rates, names


def final_scores(curves: pd.DataFrame, last: int = 1) -> pd.DataFrame:
    """Each run's final score: the mean return of its last ``last`` evaluations.

    :param curves: from :func:`load_curves`
    :param last: number of final evaluations averaged
    """
    ordered = curves.sort_values("timesteps")
    tail = ordered.groupby(["algo", "env", "variant", "seed"]).tail(last)
    return tail.groupby(["algo", "env", "variant", "seed"], as_index=False)["return"].mean()


def score_table(finals: pd.DataFrame, infos: Sequence[dict[str, Any]], reps: int = 2000, seed: int = 0) -> pd.DataFrame:
    """Per (algo, env, variant): runs, optimizer updates, beta3 timescale, mean and IQM with 95% CIs.

    :param finals: from :func:`final_scores`
    :param infos: the ``run.json`` contents
    :param reps: bootstrap replications
    :param seed: seed of the bootstrap
    """
    from rliable import metrics

    updates = pd.DataFrame(infos)
    rows = []
    for (algo, env), task in finals.groupby(["algo", "env"]):
        scores = {v: g["return"].to_numpy()[:, None] for v, g in task.groupby("variant")}
        means, mean_ci = interval_estimates(scores, lambda x: np.array([metrics.aggregate_mean(x)]), reps, seed)
        iqms, iqm_ci = interval_estimates(scores, lambda x: np.array([metrics.aggregate_iqm(x)]), reps, seed)
        for variant in scores:
            these = updates[(updates["algo"] == algo) & (updates["env"] == env) & (updates["variant"] == variant)]
            beta3 = these["beta3"].dropna()
            timescale = 1 / (1 - float(beta3.iloc[0])) if len(beta3) and float(beta3.iloc[0]) < 1 else math.inf
            rows.append(
                {
                    "algo": algo,
                    "env": env,
                    "variant": variant,
                    "runs": len(scores[variant]),
                    "optimizer_updates": int(these["optimizer_updates"].median()) if len(these) else None,
                    "beta3": float(beta3.iloc[0]) if len(beta3) else None,
                    "1/(1-beta3)": timescale if len(beta3) else None,
                    "mean": float(means[variant][0]),
                    "mean_ci_low": float(mean_ci[variant][0, 0]),
                    "mean_ci_high": float(mean_ci[variant][1, 0]),
                    "iqm": float(iqms[variant][0]),
                    "iqm_ci_low": float(iqm_ci[variant][0, 0]),
                    "iqm_ci_high": float(iqm_ci[variant][1, 0]),
                }
            )
    return pd.DataFrame(rows)


def improvement_table(finals: pd.DataFrame, proposal: str = PROPOSAL, reps: int = 2000, seed: int = 0) -> pd.DataFrame:
    """P(``proposal`` > each other variant) per (algo, env), with 95% bootstrap CIs (rliable).

    Also the paired view (:func:`paired_differences`): the mean over seeds of ``proposal``'s
    return minus the other's on the same seed, with its CI, and on how many seeds it is higher.

    :param finals: from :func:`final_scores`
    :param proposal: the variant compared against the others
    :param reps: bootstrap replications
    :param seed: seed of the bootstrap
    """
    rows = []
    for (algo, env), task in finals.groupby(["algo", "env"]):
        scores = {v: g.set_index("seed")["return"] for v, g in task.groupby("variant")}
        paired = {row[0]: row[1:] for row in paired_differences(scores, proposal, reps, seed)}
        for other, probability, low, high in improvements(scores, proposal, reps, seed):
            difference, difference_low, difference_high, higher, pairs = paired.get(other, (math.nan,) * 3 + (0, 0))
            rows.append(
                {
                    "algo": algo,
                    "env": env,
                    "comparison": f"{proposal} > {other}",
                    "probability": probability,
                    "ci_low": low,
                    "ci_high": high,
                    "paired_difference": difference,
                    "difference_ci_low": difference_low,
                    "difference_ci_high": difference_high,
                    "higher_on_seeds": f"{higher}/{pairs}",
                }
            )
    return pd.DataFrame(rows)


def mean_over_seeds(rates: pd.DataFrame) -> pd.Series:
    """The replacement rate averaged across seeds, by environment step.

    The rates reach the logs at the agent's dumps, which for off-policy agents follow episode ends
    and so differ from seed to seed. Each seed's rates are interpolated linearly onto every step at
    which any seed recorded one, within the steps all seeds cover, so that each point averages all
    seeds rather than the one seed that happened to record there.

    :param rates: the rows of one variant and optimizer from :func:`load_replacement_rates`
    :return: the mean rate, indexed by environment step
    """
    by_seed = [group.sort_values("timesteps") for _, group in rates.groupby("seed")]
    first = max(group["timesteps"].iloc[0] for group in by_seed)
    last = min(group["timesteps"].iloc[-1] for group in by_seed)
    steps = np.unique(rates["timesteps"].to_numpy())
    steps = steps[(steps >= first) & (steps <= last)]
    mean = np.mean([np.interp(steps, group["timesteps"], group["rate"]) for group in by_seed], axis=0)
    return pd.Series(mean, index=pd.Index(steps, name="timesteps"), name="rate")


def curve_iqms(curves: pd.DataFrame, reps: int = 2000, seed: int = 0) -> tuple[np.ndarray, dict[str, Any], dict[str, Any]]:
    """The learning curves of one task: at each evaluation all its runs share, each variant's IQM of
    the returns across seeds, with its 95% stratified-bootstrap CI.

    :param curves: from :func:`load_curves`, of one algo and env
    :param reps: bootstrap replications
    :param seed: seed of the bootstrap
    :return: the evaluation timesteps, and per variant the IQMs and their ``(2, evaluations)`` CIs
    """
    from rliable import metrics

    frames, scores = _score_matrix(curves)
    iqm = lambda x: np.array([metrics.aggregate_iqm(x[:, i]) for i in range(x.shape[1])])  # noqa: E731
    points, intervals = interval_estimates(scores, iqm, reps, seed)
    return frames, points, intervals


def plot(curves: pd.DataFrame, rates: pd.DataFrame, path: Path, reps: int = 2000, seed: int = 0) -> None:
    """Learning curves (IQM across seeds, 95% CIs) above the replacement rates, one column per task.

    :param curves: from :func:`load_curves`
    :param rates: from :func:`load_replacement_rates`
    :param path: the PNG to write
    :param reps: bootstrap replications
    :param seed: seed of the bootstrap
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = sorted(curves.groupby(["algo", "env"]).groups)
    fig, axes = plt.subplots(2, len(tasks), figsize=(6 * len(tasks), 8), squeeze=False)
    variants = sorted(curves["variant"].unique())
    colors = {variant: plt.get_cmap("tab10")(i % 10) for i, variant in enumerate(variants)}
    for column, (algo, env) in enumerate(tasks):
        frames, points, intervals = curve_iqms(curves[(curves["algo"] == algo) & (curves["env"] == env)], reps, seed)
        ax = axes[0, column]
        for variant in variants:
            if variant in points:
                ax.plot(frames, points[variant], color=colors[variant], label=variant)
                ax.fill_between(frames, intervals[variant][0], intervals[variant][1], color=colors[variant], alpha=0.2)
        ax.set_title(f"{algo.upper()} {env}")
        ax.set_xlabel("environment steps")
        ax.set_ylabel("evaluation return (IQM, 95% CI)")
        ax.legend(fontsize="small")
        ax = axes[1, column]
        task_rates = rates[(rates["algo"] == algo) & (rates["env"] == env)] if len(rates) else rates
        for (variant, optimizer), group in task_rates.groupby(["variant", "optimizer"]) if len(task_rates) else []:
            mean = mean_over_seeds(group)
            style = "-" if optimizer in ("critic", "policy") else ":"
            marker = "o" if len(mean) == 1 else None  # a line of one record draws nothing
            ax.plot(
                mean.index, mean.to_numpy(), style, marker=marker, color=colors.get(variant), label=f"{variant} {optimizer}"
            )
        ax.set_xlabel("environment steps")
        ax.set_ylabel("v_max replacement rate (mean over seeds)")
        ax.set_ylim(-0.02, 1.02)
        if len(task_rates):
            ax.legend(fontsize="x-small", ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def trained_with(infos: Sequence[dict[str, Any]]) -> str:
    """The software and machine the runs were trained with, as their ``run.json`` records them; for
    runs that record none, this process's.

    :param infos: the runs' ``run.json`` contents
    """
    stated = []
    for key, current in (("versions", lambda: versions(PACKAGES)), ("machine", machine)):
        recorded = [info.get(key) for info in infos]
        known = sorted({str(value) for value in recorded if value is not None})
        stated.append(" / ".join(known) if recorded and None not in recorded else current())
    return "; ".join(stated)


def gain_table(finals: pd.DataFrame, start: pd.DataFrame, reps: int = 2000, seed: int = 0) -> pd.DataFrame:
    """For forks of a trained agent: per (algo, env, variant), the starting policy's score and the
    variant's gain over it (its final score minus the start's, on each seed), mean over seeds with 95% CIs.

    :param finals: from :func:`final_scores`
    :param start: the starting policy's score on each seed: ``algo``, ``env``, ``seed``, ``return``
    :param reps: bootstrap replications
    :param seed: seed of the bootstrap
    """
    merged = finals.merge(start, on=["algo", "env", "seed"], suffixes=("", "_start"))
    merged["gain"] = merged["return"] - merged["return_start"]
    rows = []
    for (algo, env), task in merged.groupby(["algo", "env"]):
        # in seed order, so that the bootstrap's resampled positions do not depend on the rows' order
        gains = {v: g.sort_values("seed")["gain"].to_numpy(dtype=float)[:, None] for v, g in task.groupby("variant")}
        points, intervals = interval_estimates(gains, lambda x: np.array([np.mean(x)]), reps, seed)
        starts = start[(start["algo"] == algo) & (start["env"] == env)]["return"]
        for variant, values in gains.items():
            low, high = np.asarray(intervals[variant]).ravel()
            rows.append(
                {
                    "algo": algo,
                    "env": env,
                    "variant": variant,
                    "runs": len(values),
                    "start": float(starts.mean()),
                    "gain": float(np.asarray(points[variant]).ravel()[0]),
                    "gain_ci_low": float(low),
                    "gain_ci_high": float(high),
                    "higher_than_start_on_seeds": f"{int((values > 0).sum())}/{len(values)}",
                }
            )
    return pd.DataFrame(rows)


def _setup(config: RunConfig) -> str:
    """The report's lines on the user's own hyperparameters, envs and trained agent, where given."""
    lines = [
        f"Hyperparameters from {config.conf_file}, with only the optimizer changed.\n" if config.conf_file else "",
        f"Env packages: {' '.join(config.gym_packages)}.\n" if config.gym_packages else "",
        f"Env kwargs: {' '.join(config.env_kwargs)}.\n" if config.env_kwargs else "",
    ]
    return "".join(lines)


def report(
    runs: Sequence[Run],
    config: RunConfig,
    infos: Sequence[dict[str, Any]],
    reps: int = 2000,
    command_line: str = "",
    results: tuple[pd.DataFrame, pd.DataFrame] | None = None,
    start: pd.DataFrame | None = None,
) -> str:
    """Write curves, tables and the figure into ``config.output_dir``; return the markdown report.

    :param runs: the runs of the grid
    :param config: the benchmark's configuration
    :param infos: the ``run.json`` contents
    :param reps: bootstrap replications
    :param command_line: the command that produced the results, quoted in the report
    :param results: the evaluation returns and replacement rates (see :func:`saved_results`);
        default: read from the runs' logs
    :param start: for forks of a trained agent, the starting policy's score on each seed (see
        :func:`gain_table`), as ``start_scores.csv`` keeps it
    """
    out = config.output_dir
    curves, rates = results if results is not None else (load_curves(config, runs), load_replacement_rates(config, runs))
    curves.to_csv(out / "curves.csv", index=False)
    rates.to_csv(out / "replacement_rates.csv", index=False)
    pd.DataFrame(infos).drop(columns=["skipped"], errors="ignore").to_csv(out / "runs.csv", index=False)
    curves, rates, left_out = _without_nan_runs(curves, rates)
    finals = final_scores(curves)
    finals.to_csv(out / "final_scores.csv", index=False)
    scores = score_table(finals, infos, reps=reps)
    scores.to_csv(out / "scores.csv", index=False)
    improvement = improvement_table(finals, reps=reps)
    improvement.to_csv(out / "probability_of_improvement.csv", index=False)
    gains = ""
    if start is not None:
        gain = gain_table(finals, start, reps=reps)
        gain.to_csv(out / "gains.csv", index=False)
        gains = (
            f"## Continued from {config.trained_agent}: the starting policy's score, and each variant's gain over it "
            "(final score minus the start's on the same seed; mean over seeds, 95% bootstrap CI)\n\n"
            f"{markdown_table(gain, '{:.6g}')}\n"
        )
    plot(curves, rates, out / "curves.png", reps=reps)
    wall = sum(float(i.get("wall_time_s", 0)) for i in infos)
    left_out_note = f"Left out of the scores and curves, for NaN evaluation returns: {left_out}.\n\n" if left_out else ""
    text = (
        "# RL benchmark\n\n"
        f"Command: `{command_line}`\n\n"
        f"Versions: {trained_with(infos)}.\n\n"
        f"{len(infos)} runs of {config.steps} environment steps, evaluation every {config.eval_freq} steps "
        f"({config.eval_episodes} episodes); total training wall time {wall / 60:.1f} min.\n"
        f"rl_zoo3 overrides: {' '.join(config.overrides) or 'none'}.\n{_setup(config)}\n"
        f"{left_out_note}"
        f"{gains}"
        "## Final score (last evaluation), mean and IQM with 95% stratified-bootstrap CIs\n\n"
        f"{markdown_table(scores, '{:.6g}')}\n"
        f"## Probability of improvement of {PROPOSAL}, and its return minus the other's on the same seed "
        f"(mean over seeds; 95% CIs)\n\n{markdown_table(improvement, '{:.6g}')}\n"
        "![learning curves and replacement rates](curves.png)\n"
    )
    (out / "report.md").write_text(text)
    return text
