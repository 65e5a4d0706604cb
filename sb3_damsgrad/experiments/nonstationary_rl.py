"""The per-phase report of an ``sb3-damsgrad rl`` grid on a non-stationary task of :mod:`sb3_damsgrad.envs`.

For each run, the returns of its training episodes in the task's own units (SB3's ``Monitor``
records ``original_return`` and ``phase``) and of its evaluations, split at the schedule's switch
points. Per phase and over the whole run: each variant's IQM across seeds with its 95%
stratified-bootstrap CI (rliable), the paired difference to torch-adam (and of each d-AmsGrad to
AMSGrad) by seed, rliable performance profiles, the optimizer updates of a phase next to
``1/(1-beta3)`` and ``ln(100)/(1-beta3)`` (the updates ``v_max`` takes to follow a tenfold drop of
the gradients), and the ``v_max`` replacement rate per phase; a figure whose curves mark the switches.

::

    python -m sb3_damsgrad.experiments.nonstationary_rl docs/results/rl-nonstationary-ppo
"""

from __future__ import annotations

import argparse
import ast
import inspect
import itertools
import json
import math
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import yaml

from sb3_damsgrad.envs import TASKS, task_schedule

__all__ = [
    "check_schedule",
    "load_episodes",
    "main",
    "paired_difference",
    "phase_report",
    "phase_scores",
    "plotted_optimizer",
    "run_phases",
    "updates_table",
]

KEYS = ["algo", "env", "variant", "seed"]
REFERENCE = "torch-adam"
AMSGRAD = "amsgrad"


def _flag_values(args: list[str], flag: str) -> list[str]:
    if flag not in args:
        return []
    values = []
    for token in args[args.index(flag) + 1 :]:
        if token.startswith("-") and not token.lstrip("-")[:1].isdigit():
            break
        values.append(token)
    return values


def _store_dict(entries: Sequence[str]) -> dict[str, Any]:
    """Entries of an rl_zoo3 option read by its StoreDict (``--env-kwargs``, ``--hyperparams``: ``name:value``)
    as that action reads them."""
    kwargs = {}
    for entry in entries:
        name, _, value = entry.partition(":")
        kwargs[name] = ast.literal_eval(value)
    return kwargs


def check_schedule(env: str, entry: dict[str, Any], env_kwargs: Sequence[str], steps: int) -> None:
    """Refuse, before any run starts, a non-stationary task whose phases do not fit ``--steps``, or
    env kwargs its wrapper does not take; any other env passes.

    :param env: environment id
    :param entry: the run's hyperparameters (its ``n_envs``)
    :param env_kwargs: ``--env-kwargs``, e.g. ``("phase_steps:6250",)``
    :param steps: ``--steps``
    :raises ValueError: naming the option
    """
    try:
        schedule = task_schedule(env, _store_dict(env_kwargs))
        if schedule is not None:
            schedule.check_fits(steps, int(entry.get("n_envs", 1)))
    except ValueError as error:
        raise ValueError(f"--env-kwargs / --steps of {env}: {error}") from None


def run_phases(info: dict[str, Any]) -> dict[str, Any]:
    """A finished run's schedule: its switch points in environment steps, and its optimizer updates per rollout.

    :param info: the run's ``run.json``
    :return: ``n_envs``, ``switches`` (the run's steps after which each later phase starts), ``phases``,
        ``rollout_steps`` and ``updates_per_rollout`` (PPO-style agents; ``None`` otherwise), and
        ``learning_starts`` (off-policy agents: the steps before their first update; ``None`` otherwise)
    """
    args = [str(token) for token in info["args"]]
    schedule = task_schedule(info["env"], _store_dict(_flag_values(args, "--env-kwargs")))
    if schedule is None:
        raise ValueError(f"{info['env']} is no task of sb3_damsgrad.envs: it has no phases")
    entry = yaml.safe_load(Path(args[args.index("-conf") + 1]).read_text())[info["env"]]
    n_envs = int(entry.get("n_envs", 1))
    rollout = int(entry["n_steps"]) * n_envs if "n_steps" in entry and "n_epochs" in entry else None
    updates = int(entry["n_epochs"]) * math.ceil(rollout / int(entry.get("batch_size", 64))) if rollout else None
    starts = None if rollout else _learning_starts(info["algo"], entry, _flag_values(args, "--hyperparams"))
    return {
        "n_envs": n_envs,
        "switches": schedule.switch_steps(n_envs),
        "phases": schedule.phases,
        "values": list(schedule.values),
        "rollout_steps": rollout,
        "updates_per_rollout": updates,
        "learning_starts": starts,
        "steps": int(args[args.index("-n") + 1]),
    }


def _learning_starts(algo: str, entry: dict[str, Any], overrides: Sequence[str]) -> int | None:
    """The environment steps an off-policy run takes before its first update: its ``--hyperparams``
    override, else its YAML entry's, else the algorithm's default (``None`` for one that has none)."""
    given = _store_dict(overrides).get("learning_starts", entry.get("learning_starts"))
    if given is not None:
        return int(given)
    from rl_zoo3.utils import ALGOS

    default = inspect.signature(ALGOS[algo]).parameters.get("learning_starts")
    return None if default is None else int(default.default)


def load_episodes(out: Path) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Every training episode of the finished runs under ``out/runs``, and each run's schedule.

    :param out: the grid's output folder
    :return: the episodes (``timesteps``: the run's environment steps at the episode's end) and one
        row per run with its schedule (:func:`run_phases`)
    """
    episodes, schedules = [], []
    for path in sorted(out.glob("runs/*/*/*/seed*/run.json")):
        info = json.loads(path.read_text())
        if info["env"] not in TASKS:  # a fixed task of the same grid has no phases
            continue
        phases = run_phases(info)
        key = {k: info[k] for k in KEYS}
        schedules.append({**key, **{k: json.dumps(v) if isinstance(v, list) else v for k, v in phases.items()}})
        for monitor in sorted(path.parent.glob("logs/*/*/*.monitor.csv")):
            table = pd.read_csv(monitor, skiprows=1)
            # the copies step together: a copy's own steps times n_envs are the run's
            table["timesteps"] = table["l"].cumsum() * phases["n_envs"]
            for row in table.itertuples(index=False):
                episodes.append({**key, "copy": monitor.name.split(".")[0], "timesteps": int(row.timesteps),
                                 "original_return": float(row.original_return), "phase": int(row.phase)})  # fmt: skip
    return pd.DataFrame(episodes), pd.DataFrame(schedules)


def _phase_of(timesteps: np.ndarray, switches: list[int]) -> np.ndarray:
    """The phase of the step ``timesteps`` (a step after switch ``k`` is in phase ``k + 1``)."""
    return np.searchsorted(np.asarray(switches), timesteps, side="left")


def phase_scores(episodes: pd.DataFrame, curves: pd.DataFrame, schedules: pd.DataFrame) -> pd.DataFrame:
    """Each run's score per phase and over the whole run (``phase`` = ``"all"``): the mean original
    return of its training episodes that ended in the phase, and the mean of its evaluations there.

    :param episodes: from :func:`load_episodes`
    :param curves: the grid's ``curves.csv`` (evaluation returns, in the task's units)
    :param schedules: from :func:`load_episodes`
    """
    rows = []
    for record in schedules.to_dict("records"):
        key = {k: record[k] for k in KEYS}
        switches = json.loads(record["switches"])
        mine = episodes.loc[(episodes[KEYS] == pd.Series(key)).all(axis=1)]
        evals = curves.loc[(curves[KEYS] == pd.Series(key)).all(axis=1)] if len(curves) else curves
        train_phase = _phase_of(mine["timesteps"].to_numpy(), switches)
        eval_phase = _phase_of(evals["timesteps"].to_numpy(), switches) if len(evals) else np.array([], dtype=int)
        for phase in [*range(int(record["phases"])), "all"]:
            in_train = np.ones(len(mine), bool) if phase == "all" else train_phase == phase
            in_eval = np.ones(len(evals), bool) if phase == "all" else eval_phase == phase
            train = mine["original_return"].to_numpy()[in_train]
            rows.append({**key, "phase": str(phase),
                         "train_return": float(train.mean()) if len(train) else math.nan,
                         "train_episodes": int(in_train.sum()),
                         "eval_return": float(evals["return"].to_numpy()[in_eval].mean()) if in_eval.any() else math.nan,
                         "evaluations": int(in_eval.sum())})  # fmt: skip
    return pd.DataFrame(rows)


def _rliable(scores: dict[str, np.ndarray], func: Callable[[np.ndarray], np.ndarray], reps: int, seed: int) -> Any:
    """rliable's point estimates and 95% stratified-bootstrap CIs, each entry resampled from ``seed``."""
    from rliable import library as rly

    state = np.random.get_state()
    points: dict[str, Any] = {}
    intervals: dict[str, Any] = {}
    try:
        for name, values in scores.items():
            np.random.seed(seed)  # rliable 1.2 draws from numpy's global RNG
            with warnings.catch_warnings():
                warnings.filterwarnings("ignore", category=FutureWarning)
                point, interval = rly.get_interval_estimates({name: values}, func, reps=reps)
            points.update(point)
            intervals.update(interval)
    finally:
        np.random.set_state(state)
    return points, intervals


def paired_difference(a: pd.Series, b: pd.Series, reps: int, seed: int) -> tuple[float, float, float, str]:
    """Mean over the common seeds of ``a - b``, its 95% percentile-bootstrap CI, and on how many seeds ``a`` is higher."""
    common = a.index.intersection(b.index).sort_values()
    difference = (a[common] - b[common]).to_numpy(dtype=float)
    difference = difference[~np.isnan(difference)]
    if len(difference) == 0:
        return math.nan, math.nan, math.nan, "0/0"
    rng = np.random.default_rng(seed)
    means = difference[rng.integers(0, len(difference), (reps, len(difference)))].mean(axis=1)
    low, high = np.percentile(means, [2.5, 97.5])
    return float(difference.mean()), float(low), float(high), f"{int((difference > 0).sum())}/{len(difference)}"


def iqm_table(scores: pd.DataFrame, column: str, reps: int = 2000, seed: int = 0) -> pd.DataFrame:
    """Per (algo, env, phase, variant): the runs, and the IQM across seeds of ``column`` with its 95% CI.

    :param scores: from :func:`phase_scores`
    :param column: ``"train_return"`` or ``"eval_return"``
    :param reps: bootstrap replications
    :param seed: seed of the bootstrap
    """
    from rliable import metrics

    rows = []
    for (algo, env, phase), task in scores.groupby(["algo", "env", "phase"], sort=False):
        values = {v: g[column].dropna().to_numpy()[:, None] for v, g in task.groupby("variant", sort=False)}
        values = {v: x for v, x in values.items() if len(x)}
        points, intervals = _rliable(values, lambda x: np.array([metrics.aggregate_iqm(x)]), reps, seed)
        for variant, x in values.items():
            rows.append({"algo": algo, "env": env, "phase": phase, "variant": variant, "runs": len(x),
                         "iqm": float(points[variant][0]), "ci_low": float(intervals[variant][0, 0]),
                         "ci_high": float(intervals[variant][1, 0])})  # fmt: skip
    return pd.DataFrame(rows)


def paired_table(scores: pd.DataFrame, column: str, reps: int = 2000, seed: int = 0) -> pd.DataFrame:
    """Per phase: each variant minus torch-adam on the same seed, and each d-AmsGrad minus AMSGrad.

    :param scores: from :func:`phase_scores`
    :param column: ``"train_return"`` or ``"eval_return"``
    :param reps: bootstrap replications
    :param seed: seed of the bootstrap
    """
    rows = []
    for (algo, env, phase), task in scores.groupby(["algo", "env", "phase"], sort=False):
        by_variant = {v: g.set_index("seed")[column] for v, g in task.groupby("variant", sort=False)}
        pairs = [(v, REFERENCE) for v in by_variant if v != REFERENCE and REFERENCE in by_variant]
        pairs += [(v, AMSGRAD) for v in by_variant if v.startswith("d-amsgrad") and AMSGRAD in by_variant]
        for variant, other in pairs:
            mean, low, high, higher = paired_difference(by_variant[variant], by_variant[other], reps, seed)
            rows.append({"algo": algo, "env": env, "phase": phase, "comparison": f"{variant} - {other}",
                         "difference": mean, "ci_low": low, "ci_high": high, "higher_on_seeds": higher})  # fmt: skip
    return pd.DataFrame(rows)


def updates_table(runs: pd.DataFrame, schedules: pd.DataFrame) -> pd.DataFrame:
    """Per variant: ``beta3``, ``1/(1-beta3)``, the updates ``v_max`` takes to follow a tenfold drop of
    the gradients (``ln(100)/(1-beta3)``), and the optimizer updates per phase and per run.

    The updates of PPO-style agents follow from their rollouts (``n_epochs`` times the batches of a
    rollout, at each rollout's end), whatever resets the optimizer's step counts (Adam-Rel); other
    agents take the run's ``optimizer_updates`` in proportion to a phase's steps after
    ``learning_starts``. The last phase holds to the end of the last rollout, which SB3 collects in full.

    :param runs: the grid's ``runs.csv``
    :param schedules: from :func:`load_episodes`
    """
    rows = []
    for record in schedules.drop_duplicates(["algo", "env", "variant"]).to_dict("records"):
        switches, steps = json.loads(record["switches"]), int(record["steps"])
        bounds = [0, *switches, steps]
        these = runs[
            (runs["algo"] == record["algo"]) & (runs["env"] == record["env"]) & (runs["variant"] == record["variant"])
        ]
        beta3 = these["beta3"].dropna()
        b3 = float(beta3.iloc[0]) if len(beta3) else None
        if pd.notna(record.get("updates_per_rollout")):
            rollout, per = int(record["rollout_steps"]), int(record["updates_per_rollout"])
            # SB3 trains until a rollout ends at or past the run's steps
            ends = rollout * np.arange(1, math.ceil(steps / rollout) + 1)
            bounds[-1] = max(steps, int(ends[-1]))
            per_phase = [int(((ends > lo) & (ends <= hi)).sum()) * per for lo, hi in itertools.pairwise(bounds)]
        else:
            total = float(these["optimizer_updates"].median())
            starts = record.get("learning_starts")
            start = min(int(starts), steps - 1) if pd.notna(starts) else 0  # NaN: not recorded
            per_phase = [round(total * max(0, hi - max(lo, start)) / (steps - start)) for lo, hi in itertools.pairwise(bounds)]
        timescale = 1 / (1 - b3) if b3 is not None and b3 < 1 else math.inf
        rows.append({"algo": record["algo"], "env": record["env"], "variant": record["variant"],
                     "beta3": "" if b3 is None else f"{b3:.12g}",
                     "1/(1-beta3)": "" if b3 is None else f"{timescale:.6g}",
                     "ln(100)/(1-beta3)": "" if b3 is None else f"{math.log(100) * timescale:.6g}",
                     "updates_per_phase": " / ".join(map(str, per_phase)), "updates": sum(per_phase)})  # fmt: skip
    return pd.DataFrame(rows)


def rate_table(rates: pd.DataFrame, schedules: pd.DataFrame) -> pd.DataFrame:
    """The ``v_max`` replacement rate per phase: mean over seeds of each run's mean rate in the phase,
    and in the phase's last quarter (where a d-AmsGrad has had the longest to recover).

    :param rates: the grid's ``replacement_rates.csv``
    :param schedules: from :func:`load_episodes`
    """
    rows: list[dict[str, Any]] = []
    if rates.empty:
        return pd.DataFrame(rows)
    merged = rates.merge(schedules[[*KEYS, "switches", "steps"]], on=KEYS)
    for (algo, env, variant, optimizer), group in merged.groupby(["algo", "env", "variant", "optimizer"], sort=False):
        switches, steps = json.loads(group["switches"].iloc[0]), int(group["steps"].iloc[0])
        bounds = [0, *switches, steps]
        row: dict[str, Any] = {"algo": algo, "env": env, "variant": variant, "optimizer": optimizer}
        for phase, (lo, hi) in enumerate(itertools.pairwise(bounds)):
            inside = group[(group["timesteps"] > lo) & (group["timesteps"] <= hi)]
            late = inside[inside["timesteps"] > hi - (hi - lo) / 4]
            row[f"phase {phase}"] = inside.groupby("seed")["rate"].mean().mean() if len(inside) else math.nan
            row[f"phase {phase} last quarter"] = late.groupby("seed")["rate"].mean().mean() if len(late) else math.nan
        rows.append(row)
    return pd.DataFrame(rows)


def performance_profiles(scores: pd.DataFrame, column: str, reps: int = 2000, seed: int = 0) -> dict[str, Any]:
    """rliable performance profiles over the runs' phase scores (each phase a task): for each return
    ``tau``, the fraction of (run, phase) scores above it, with 95% CIs.

    :param scores: from :func:`phase_scores`, of one algo and env
    :param column: ``"train_return"`` or ``"eval_return"``
    :param reps: bootstrap replications
    :param seed: seed of the bootstrap
    :return: ``taus``, and per variant its profile and CI
    """
    from rliable import library as rly

    per_phase = scores[scores["phase"] != "all"]
    matrices = {}
    for variant, group in per_phase.groupby("variant", sort=False):
        table = group.pivot_table(index="seed", columns="phase", values=column).dropna()
        if len(table):
            matrices[variant] = table.to_numpy()
    if not matrices:
        return {"taus": np.array([]), "profiles": {}, "intervals": {}}
    everything = np.concatenate([m.ravel() for m in matrices.values()])
    taus = np.linspace(everything.min(), everything.max(), 81)
    state = np.random.get_state()
    try:
        np.random.seed(seed)
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", category=FutureWarning)
            profiles, intervals = rly.create_performance_profile(matrices, taus, reps=reps)
    finally:
        np.random.set_state(state)
    return {"taus": taus, "profiles": profiles, "intervals": intervals}


def plot(episodes: pd.DataFrame, rates: pd.DataFrame, scores: pd.DataFrame, schedules: pd.DataFrame, path: Path) -> None:
    """One row per task: training returns (IQM across seeds of 10,000-step bins) and replacement
    rates, with the switches marked, beside the performance profiles.

    :param episodes: from :func:`load_episodes`
    :param rates: the grid's ``replacement_rates.csv``
    :param scores: from :func:`phase_scores`
    :param schedules: from :func:`load_episodes`
    :param path: the PNG to write
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    variants = list(dict.fromkeys(schedules["variant"]))
    colors = {v: plt.get_cmap("tab10")(i % 10) for i, v in enumerate(variants)}
    tasks = list(dict.fromkeys(zip(schedules["algo"], schedules["env"])))
    fig, rows = plt.subplots(len(tasks), 3, figsize=(19, 5.5 * len(tasks)), squeeze=False)
    for axes, (algo, env) in zip(rows, tasks):
        frames = {"episodes": episodes, "rates": rates, "scores": scores, "schedules": schedules}
        task = {name: f[(f["algo"] == algo) & (f["env"] == env)] if len(f) else f for name, f in frames.items()}
        _plot_task(axes, task, colors)
        axes[0].set_title(f"{algo.upper()} {env}", fontsize="small")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plotted_optimizer(rates: pd.DataFrame) -> str | None:
    """The optimizer whose replacement rate the figure shows: ``policy`` (PPO, A2C: one optimizer), else
    ``critic`` (SAC, TD3, TQC: its loss carries the reward's scale), else the first one logged; ``None``
    where no rate was logged.

    :param rates: one task's rows of ``replacement_rates.csv``
    """
    logged = list(dict.fromkeys(rates["optimizer"])) if len(rates) else []
    for name in ("policy", "critic"):
        if name in logged:
            return name
    return logged[0] if logged else None


def _plot_task(axes: Any, task: dict[str, pd.DataFrame], colors: dict[str, Any]) -> None:
    from scipy import stats

    switches = json.loads(task["schedules"]["switches"].iloc[0])
    values = json.loads(task["schedules"]["values"].iloc[0])
    width = 10_000
    for variant, mine in task["episodes"].groupby("variant", sort=False):
        bins = (mine["timesteps"] - 1) // width
        per_seed = mine.groupby([bins, "seed"])["original_return"].mean().unstack()
        iqm = per_seed.apply(lambda row: stats.trim_mean(row.dropna(), 0.25), axis=1)
        label = f"{variant} ({per_seed.shape[1]} seeds)"
        axes[0].plot((iqm.index + 0.5) * width, iqm.to_numpy(), color=colors[variant], label=label)
    rates = task["rates"]
    optimizer = plotted_optimizer(rates)
    for variant, group in rates.groupby("variant", sort=False) if len(rates) else []:
        mean = group[group["optimizer"] == optimizer].groupby("timesteps")["rate"].mean()
        axes[1].plot(mean.index, mean.to_numpy(), color=colors.get(variant), label=variant)
    for ax in axes[:2]:
        for k, switch in enumerate(switches):
            ax.axvline(switch, color="grey", linestyle="--", linewidth=0.8)
            ax.text(switch, 1.0, f" x{values[k + 1]:g}", transform=ax.get_xaxis_transform(), va="top", fontsize=8)
        ax.set_xlabel("environment steps")
    axes[0].set_ylabel("training episode return, task's units (IQM over seeds)")
    axes[0].legend(fontsize="x-small")
    axes[1].set_ylabel(f"{optimizer or 'policy'} v_max replacement rate (mean over seeds)")
    if len(rates):
        axes[1].legend(fontsize="x-small")
    profile = performance_profiles(task["scores"], "train_return", reps=500)
    for variant, curve in profile["profiles"].items():
        axes[2].plot(profile["taus"], curve, color=colors[variant], label=variant)
        low, high = profile["intervals"][variant]
        axes[2].fill_between(profile["taus"], low, high, color=colors[variant], alpha=0.15)
    axes[2].set_xlabel("return tau (per phase, training episodes)")
    axes[2].set_ylabel("fraction of (run, phase) scores > tau")
    axes[2].set_title("performance profiles (rliable, 95% CIs)", fontsize="small")


def _markdown(frame: pd.DataFrame) -> str:
    if frame.empty:
        return "(no rows)\n"
    cell = lambda v: f"{v:.4g}" if isinstance(v, float) and not math.isnan(v) else ("" if isinstance(v, float) else str(v))  # noqa: E731
    lines = ["| " + " | ".join(map(str, frame.columns)) + " |", "|" + "---|" * len(frame.columns)]
    lines += ["| " + " | ".join(cell(v) for v in row) + " |" for row in frame.itertuples(index=False)]
    return "\n".join(lines) + "\n"


def phase_report(out: Path, reps: int = 2000) -> str:
    """Write ``episodes.csv``, ``phase_schedules.csv``, ``phase_scores.csv``, the tables and
    ``phases.png`` into ``out``; return the markdown (also ``phases.md``).

    The episodes are read from ``out/runs`` where it exists, else from the ``episodes.csv`` and
    ``phase_schedules.csv`` written before.

    :param out: the grid's output folder (with ``runs.csv``, ``curves.csv`` and ``replacement_rates.csv``)
    :param reps: bootstrap replications
    """
    read = lambda name: pd.read_csv(out / name) if (out / name).exists() else pd.DataFrame(columns=[*KEYS, "timesteps"])  # noqa: E731
    runs, curves, rates = read("runs.csv"), read("curves.csv"), read("replacement_rates.csv")
    if (out / "runs").is_dir():
        episodes, schedules = load_episodes(out)
        if len(runs):  # the runs of the command that wrote runs.csv, not every finished run in the folder
            reported = set(runs[KEYS].apply(tuple, axis=1))
            schedules = schedules[schedules[KEYS].apply(tuple, axis=1).isin(reported)].reset_index(drop=True)
            episodes = episodes[episodes[KEYS].apply(tuple, axis=1).isin(reported)].reset_index(drop=True)
        episodes.to_csv(out / "episodes.csv", index=False)
        schedules.to_csv(out / "phase_schedules.csv", index=False)
    else:
        episodes, schedules = pd.read_csv(out / "episodes.csv"), pd.read_csv(out / "phase_schedules.csv")
    if schedules.empty:
        text = "# Per-phase report\n\nNo finished run of a task of sb3_damsgrad.envs yet.\n"
        (out / "phases.md").write_text(text)
        return text
    done = schedules[KEYS].apply(tuple, axis=1)
    curves = curves[curves[KEYS].apply(tuple, axis=1).isin(set(done))] if len(curves) else curves
    scores = phase_scores(episodes, curves, schedules)
    scores.to_csv(out / "phase_scores.csv", index=False)
    tables = {
        "iqm_train": iqm_table(scores, "train_return", reps),
        "iqm_eval": iqm_table(scores, "eval_return", reps),
        "paired_train": paired_table(scores, "train_return", reps),
        "paired_eval": paired_table(scores, "eval_return", reps),
        "updates": updates_table(runs, schedules),
        "rates": rate_table(rates, schedules),
    }
    for name, table in tables.items():
        table.to_csv(out / f"phases_{name}.csv", index=False)
    plot(episodes, rates, scores, schedules, out / "phases.png")
    seeds = schedules.groupby("variant", sort=False)["seed"].nunique()
    text = (
        "# Per-phase report\n\n"
        "Written by `python -m sb3_damsgrad.experiments.nonstationary_rl FOLDER` (and by `sb3-damsgrad rl`) from the runs of "
        f"`report.md` in this folder: "
        f"{len(schedules)} finished runs ({', '.join(f'{v}: {n}' for v, n in seeds.items())} seeds). "
        f"Switches after environment steps {json.loads(schedules['switches'].iloc[0])}; "
        + "; ".join(
            f"{env}: x{' -> x'.join(f'{v:g}' for v in json.loads(values))}"
            for env, values in schedules.drop_duplicates("env")[["env", "values"]].itertuples(index=False)
        )
        + ". Returns in the task's own units. "
        "`phase` `all`: the whole run.\n\n"
        "## Training episodes: IQM across seeds of each run's mean return in the phase (95% CIs)\n\n"
        f"{_markdown(tables['iqm_train'])}\n"
        "## Evaluations (rl_zoo3's EvalCallback, following the training phase): IQM across seeds of each run's mean\n\n"
        f"{_markdown(tables['iqm_eval'])}\n"
        "## Paired by seed, training episodes: difference of the means (95% bootstrap CI over seeds)\n\n"
        f"{_markdown(tables['paired_train'])}\n"
        "## Paired by seed, evaluations\n\n"
        f"{_markdown(tables['paired_eval'])}\n"
        "## Optimizer updates per phase next to the beta3 timescales\n\n"
        f"{_markdown(tables['updates'])}\n"
        "## v_max replacement rate per phase (mean over seeds)\n\n"
        f"{_markdown(tables['rates'])}\n"
        "![training returns, replacement rates and performance profiles, switches marked](phases.png)\n"
    )
    (out / "phases.md").write_text(text)
    return text


def main(argv: list[str] | None = None) -> int:
    """``python -m sb3_damsgrad.experiments.nonstationary_rl OUT``.

    :param argv: command-line arguments (default ``sys.argv[1:]``)
    """
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("output_dir", type=Path, help="the sb3-damsgrad rl output folder")
    parser.add_argument("--bootstrap-reps", type=int, default=2000, help="bootstrap replications of the CIs")
    args = parser.parse_args(argv)
    print(phase_report(args.output_dir, args.bootstrap_reps))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
