"""``sb3-damsgrad rl``: benchmark optimizers on existing SB3 agents with the RL Zoo, report with rliable.

For every algo x env x optimizer variant x seed, one ``python -m rl_zoo3.train`` run with rl_zoo3's
tuned hyperparameters where only the optimizer differs (:mod:`sb3_damsgrad.zoo.hyperparams`), periodic
evaluation (rl_zoo3's EvalCallback) and TensorBoard logs (the replacement rate of
:class:`~sb3_damsgrad.VmaxReplacementCallback`). Runs go in parallel processes (``--jobs``) or on a
dask cluster (``--backend dask``); a finished run (its ``run.json`` exists) is skipped when the
command is run again. The report: learning curves (IQM across seeds with 95% stratified-bootstrap
CIs, rliable) beside the replacement rates, a final-score table (mean and IQM with 95% CIs, the
number of optimizer updates next to the ``1/(1-beta3)`` timescale) and the probability that
td-AmsGrad improves on each other variant; CSV, markdown and PNG.

::

    sb3-damsgrad rl --algos sac --envs InvertedPendulumBulletEnv-v0 --seeds 5 --steps 20000 --jobs 2
"""

from __future__ import annotations

import argparse
import ast
import importlib.util
import json
import math
import os
import platform
import shlex
import shutil
import subprocess
import sys
import threading
import time
import warnings
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import yaml

from sb3_damsgrad.experiments.common.arguments import positive_int, zoo_hyperparameter
from sb3_damsgrad.experiments.common.variants import TORCH_ADAM, Variant, beta3_argument, expand_variants, variant_argument
from sb3_damsgrad.zoo.hyperparams import ENVS, check_override_names, damsgrad_hyperparams

__all__ = ["Run", "RunConfig", "add_arguments", "check_resumable", "main", "plan", "report", "run_all", "saved_results"]

DEFAULT_VARIANTS = ("t-adam", "t-amsgrad", "td-amsgrad", TORCH_ADAM)
PROPOSAL = "td-amsgrad"


@dataclass(frozen=True)
class RunConfig:
    """What every run of a benchmark shares.

    :param output_dir: the benchmark's folder
    :param steps: environment steps per run (``-n`` of rl_zoo3)
    :param eval_freq: evaluate every this many environment steps
    :param eval_episodes: episodes per evaluation
    :param overrides: extra ``--hyperparams`` for rl_zoo3, e.g. ``("learning_starts:1000",)``
    :param log_freq: ``log_freq`` of the replacement callback
    """

    output_dir: Path
    steps: int
    eval_freq: int
    eval_episodes: int = 5
    overrides: tuple[str, ...] = ()
    log_freq: int = 1000


@dataclass(frozen=True)
class Run:
    """One training run of the grid.

    :param algo: rl_zoo3 algorithm name
    :param env: environment id
    :param variant: the optimizer variant
    :param seed: the seed
    """

    algo: str
    env: str
    variant: Variant
    seed: int

    def folder(self, config: RunConfig) -> Path:
        """Where this run keeps its logs, model and ``run.json``.

        :param config: the benchmark's configuration
        """
        return config.output_dir / "runs" / self.algo / self.env / self.variant.folder / f"seed{self.seed}"

    def done(self, config: RunConfig) -> bool:
        """Whether the run finished before (its ``run.json`` exists).

        :param config: the benchmark's configuration
        """
        return (self.folder(config) / "run.json").exists()

    def hyperparams_file(self, config: RunConfig) -> Path:
        """The RL Zoo YAML of this run's variant and algorithm (shared by all its seeds and envs).

        :param config: the benchmark's configuration
        """
        return config.output_dir / "hyperparams" / self.variant.folder / f"{self.algo}.yml"


def write_hyperparams(run: Run, config: RunConfig) -> Path:
    """The RL Zoo YAML of a run's variant (shared by all seeds), written from rl_zoo3's values.

    :param run: the run
    :param config: the benchmark's configuration
    """
    path = run.hyperparams_file(config)
    table = yaml.safe_load(path.read_text()) if path.exists() else {}
    if run.env not in table:
        table[run.env] = damsgrad_hyperparams(run.algo, run.env, run.variant.preset, config.log_freq, beta3=run.variant.beta3)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(yaml.safe_dump(table, sort_keys=False, width=200))
    return path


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


def check_trained_with(info: dict[str, Any], config: RunConfig, where: str, hint: str = "") -> None:
    """Refuse a finished run whose recorded settings (:func:`recorded_settings`) are not ``config``'s.

    :param info: the run's ``run.json`` content (or its row of ``runs.csv``)
    :param config: the benchmark's configuration
    :param where: what the error calls the run
    :param hint: what the error suggests doing
    :raises ValueError: naming the first setting that differs
    """
    wanted: dict[str, Any] = {"steps": config.steps, "eval_freq": config.eval_freq, "eval_episodes": config.eval_episodes}
    wanted["overrides"] = config.overrides
    recorded = recorded_settings(info)
    for key, value in wanted.items():
        if recorded[key] != value:
            raise ValueError(f"{where} was trained with {key}={recorded[key]}, not {value}{hint}")


def recorded_settings(info: dict[str, Any]) -> dict[str, Any]:
    """The settings a finished run was trained with, read back from the command line in its ``run.json``.

    :param info: the content of ``run.json``
    :return: ``steps``, ``eval_freq``, ``eval_episodes`` and ``overrides``, as in :class:`RunConfig`
    """
    # runs written before "args" was kept have only the command, whose overrides had no spaces;
    # runs.csv holds the list as its repr
    args = info.get("args")
    args = ast.literal_eval(args) if isinstance(args, str) else args
    tokens = [str(token) for token in args] if args is not None else str(info["command"]).split()
    after = {flag: tokens[tokens.index(flag) + 1] for flag in ("-n", "--eval-freq", "--eval-episodes")}
    # --hyperparams comes last (see command)
    overrides = tuple(tokens[tokens.index("--hyperparams") + 1 :]) if "--hyperparams" in tokens else ()
    return {
        "steps": int(after["-n"]),
        "eval_freq": int(after["--eval-freq"]),
        "eval_episodes": int(after["--eval-episodes"]),
        "overrides": overrides,
    }


def check_resumable(runs: Sequence[Run], config: RunConfig) -> None:
    """Refuse an output folder whose finished runs or YAMLs were made with other settings.

    Finished runs are skipped and the YAMLs reused when a benchmark runs again, so other settings
    would mix into one report under the new ones.

    :param runs: the runs of the grid
    :param config: the benchmark's configuration
    :raises ValueError: naming the first setting that differs
    """
    hint = f"give another --output-dir, or delete {config.output_dir}'s runs/ and hyperparams/"
    for run in runs:
        if run.done(config):
            info = json.loads((run.folder(config) / "run.json").read_text())
            check_trained_with(info, config, str(run.folder(config)), f": {hint}")
        path = run.hyperparams_file(config)
        entry = (yaml.safe_load(path.read_text()) or {}).get(run.env) if path.exists() else None
        for callback in (entry or {}).get("callback", []):
            log_freq = callback.get("sb3_damsgrad.VmaxReplacementCallback", {}).get("log_freq", config.log_freq)
            if log_freq != config.log_freq:
                raise ValueError(f"{path} records replacement rates with log_freq={log_freq}, not {config.log_freq}: {hint}")


def command(run: Run, config: RunConfig, hyperparams_file: Path) -> list[str]:
    """The rl_zoo3 command line of a run.

    :param run: the run
    :param config: the benchmark's configuration
    :param hyperparams_file: the YAML from :func:`write_hyperparams`
    """
    folder = run.folder(config)
    args = [
        sys.executable, "-m", "rl_zoo3.train",
        "--algo", run.algo, "--env", run.env, "-conf", str(hyperparams_file),
        "-n", str(config.steps), "--seed", str(run.seed),
        "-f", str(folder / "logs"), "-tb", str(folder / "tb"),
        "--eval-freq", str(config.eval_freq), "--eval-episodes", str(config.eval_episodes), "--n-eval-envs", "1",
        "--log-interval", "-1", "--verbose", "1",
    ]  # fmt: skip
    if config.overrides:
        args += ["--hyperparams", *config.overrides]
    return args


def execute(run: Run, config: RunConfig, hyperparams_file: Path) -> dict[str, Any]:
    """Train one run (unless it is done) and write its ``run.json``.

    :param run: the run
    :param config: the benchmark's configuration
    :param hyperparams_file: the YAML from :func:`write_hyperparams`
    :return: the content of ``run.json``
    """
    folder = run.folder(config)
    if run.done(config):
        return dict(json.loads((folder / "run.json").read_text()), skipped=True)
    shutil.rmtree(folder, ignore_errors=True)  # a run that did not finish starts again
    folder.mkdir(parents=True)
    args = command(run, config, hyperparams_file)
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    start = time.perf_counter()
    with open(folder / "train.log", "w") as log:
        result = subprocess.run(args, stdout=log, stderr=subprocess.STDOUT, env=env, check=False)
    wall = time.perf_counter() - start
    if result.returncode != 0:
        tail = (folder / "train.log").read_text()[-2000:]
        raise RuntimeError(f"run {run} failed with exit code {result.returncode}:\n{tail}")
    info = {
        **{k: v for k, v in asdict(run).items() if k != "variant"},
        "variant": run.variant.name,
        "beta3": run.variant.hyperparameters()[0],
        "command": shlex.join(args),
        "args": args,
        "wall_time_s": round(wall, 1),
        "optimizer_updates": optimizer_updates(_model_zip(folder)),
        "python": platform.python_version(),
        "versions": _versions(),
        "machine": _machine(),
    }
    (folder / "run.json").write_text(json.dumps(info, indent=2))
    return info


def _model_zip(folder: Path) -> Path:
    zips = sorted((folder / "logs").glob("*/*/*.zip"))
    final = [z for z in zips if z.stem == z.parent.name.rsplit("_", 1)[0] and not z.stem.startswith("best")]
    if not final:
        raise FileNotFoundError(f"no final model under {folder / 'logs'}")
    return final[0]


def optimizer_updates(model_zip: Path) -> int:
    """The number of optimizer steps a saved agent took: the largest ``step`` in its optimizers' state.

    :param model_zip: an SB3 model file
    """
    from stable_baselines3.common.save_util import load_from_zip_file

    _, params, _ = load_from_zip_file(model_zip, device="cpu", load_data=False)
    optimizer_states: list[Any] = [v for k, v in (params or {}).items() if "optimizer" in k]
    steps = [float(s["step"]) for value in optimizer_states for s in value.get("state", {}).values() if "step" in s]
    return int(max(steps, default=0))


Backend = Callable[[list[tuple[Run, Path]], RunConfig, int], Iterable[dict[str, Any]]]


def _local_backend(todo: list[tuple[Run, Path]], config: RunConfig, jobs: int) -> Iterable[dict[str, Any]]:
    # a failed run (or a stop) ends the grid: the queued runs do not train first. The worker whose run
    # failed says so itself, since it takes the next queued run before this thread could cancel it.
    stop = threading.Event()

    def unless_stopped(run: Run, path: Path) -> dict[str, Any] | None:
        if stop.is_set():
            return None
        try:
            return execute(run, config, path)
        except BaseException:
            stop.set()
            raise

    with ThreadPoolExecutor(max_workers=jobs) as pool:
        futures: list[Future[dict[str, Any] | None]] = [pool.submit(unless_stopped, run, path) for run, path in todo]
        try:
            for future in as_completed(futures):
                result = future.result()
                if result is not None:  # None: skipped after a failure, whose error comes next
                    yield result
        except BaseException:
            stop.set()
            for future in futures:
                future.cancel()
            raise


def _dask_backend(scheduler: str | None) -> Backend:
    def backend(todo: list[tuple[Run, Path]], config: RunConfig, jobs: int) -> Iterable[dict[str, Any]]:
        from dask.distributed import Client, LocalCluster
        from dask.distributed import as_completed as dask_completed

        cluster = None if scheduler else LocalCluster(n_workers=jobs, threads_per_worker=1, processes=True)
        with Client(scheduler or cluster) as client:
            futures = [client.submit(execute, run, config, path, pure=False) for run, path in todo]
            for future in dask_completed(futures):
                yield future.result()
        if cluster is not None:
            cluster.close()

    return backend


def plan(algos: Sequence[str], envs: Sequence[str], variants: Sequence[Variant], seeds: Sequence[int]) -> list[Run]:
    """Every run of the grid.

    :param algos: rl_zoo3 algorithm names
    :param envs: environment ids
    :param variants: optimizer variants
    :param seeds: seeds
    """
    # a name given twice is one run: two would train in one folder, and count twice in the report
    algos, envs = list(dict.fromkeys(algos)), list(dict.fromkeys(envs))
    return [Run(a, e, v, s) for a in algos for e in envs for v in variants for s in seeds]


def run_all(runs: Sequence[Run], config: RunConfig, jobs: int = 1, backend: Backend | None = None) -> list[dict[str, Any]]:
    """Train every run that is not done, with a progress bar.

    :param runs: the runs
    :param config: the benchmark's configuration
    :param jobs: runs at the same time
    :param backend: where runs execute (default: local processes)
    :return: the ``run.json`` content of every run
    """
    from tqdm.auto import tqdm

    infos = [dict(json.loads((r.folder(config) / "run.json").read_text()), skipped=True) for r in runs if r.done(config)]
    todo = [(r, write_hyperparams(r, config)) for r in runs if not r.done(config)]
    with tqdm(total=len(runs), initial=len(infos), desc="rl runs", unit="run") as bar:
        for info in (backend or _local_backend)(todo, config, jobs):
            infos.append(info)
            bar.set_postfix_str(f"{info['algo']} {info['variant']} seed{info['seed']} {info['wall_time_s']}s")
            bar.update()
    return infos


# ---------------------------------------------------------------------------------------------- report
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


def interval_estimates(score_dict: dict[str, Any], func: Callable[..., np.ndarray], reps: int, seed: int) -> Any:
    """rliable's point estimates and 95% stratified-bootstrap CIs of ``func`` for each entry of ``score_dict``.

    :param score_dict: name -> scores of shape ``(runs, tasks)`` (or a pair of them, for ``func``
        such as rliable's ``probability_of_improvement``)
    :param func: the aggregate, from scores to a vector of estimates
    :param reps: bootstrap replications
    :param seed: seed of the bootstrap
    :return: ``(points, intervals)``, dictionaries keyed like ``score_dict``
    """
    from rliable import library as rly

    # rliable 1.2 draws its resampling indices from numpy's global RNG and leaves ``random_state``
    # unused there: seeding the global one (and restoring it after) is what makes the CIs reproducible.
    # Each entry is resampled from the seed itself, so that its CI depends neither on the other
    # entries nor on their order (one stream through all of them would).
    global_state = np.random.get_state()
    points: dict[str, Any] = {}
    intervals: dict[str, Any] = {}
    try:
        for name, scores in score_dict.items():
            np.random.seed(seed)
            with warnings.catch_warnings():  # arch's, about the random_state rliable passes on
                warnings.filterwarnings("ignore", "random_state is deprecated", FutureWarning)
                point, interval = rly.get_interval_estimates(
                    {name: scores}, func, reps=reps, random_state=np.random.RandomState(seed)
                )
            points.update(point)
            intervals.update(interval)
        return points, intervals
    finally:
        np.random.set_state(global_state)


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


def improvements(scores: dict[str, pd.Series], proposal: str, reps: int, seed: int) -> list[tuple[str, float, float, float]]:
    """P(``proposal``'s score > each other variant's), with 95% bootstrap CIs (rliable).

    :param scores: variant -> the score of each of its runs, indexed by the run's seed (rliable
        resamples each side on its own; the runs go in seed order, so that the CIs do not depend on
        the order of the rows)
    :param proposal: the variant compared with the others
    :param reps: bootstrap replications
    :param seed: seed of the bootstrap
    :return: ``(other variant, probability, ci_low, ci_high)`` per other variant; none without ``proposal``
    """
    from rliable import metrics

    if proposal not in scores or len(scores) < 2:
        return []
    arrays = {v: s.sort_index().to_numpy(dtype=float)[:, None] for v, s in scores.items()}
    pairs = {f"{proposal},{v}": (arrays[proposal], a) for v, a in arrays.items() if v != proposal}
    points, intervals = interval_estimates(pairs, metrics.probability_of_improvement, reps, seed)
    rows = []
    for pair, point in points.items():
        low, high = np.asarray(intervals[pair]).ravel()
        rows.append((pair.split(",", 1)[1], float(np.asarray(point).ravel()[0]), float(low), float(high)))
    return rows


def paired_differences(
    scores: dict[str, pd.Series], proposal: str, reps: int, seed: int
) -> list[tuple[str, float, float, float, int, int]]:
    """``proposal``'s score minus each other variant's on the same seed: mean and 95% bootstrap CI.

    A seed gives every variant the same initial weights and environment seeds, so the runs come in
    pairs; rliable's probability of improvement resamples the two sides independently and cannot
    see that. Here the per-seed differences are resampled, each seed with its pair. Runs pair by
    their seed, over the seeds both variants have.

    :param scores: variant -> the score of each of its runs, indexed by the run's seed
    :param proposal: the variant compared with the others
    :param reps: bootstrap replications
    :param seed: seed of the bootstrap
    :return: ``(other variant, mean difference, ci_low, ci_high, seeds where proposal is higher,
        seeds)`` per other variant with a seed in common; none without ``proposal``
    """
    if proposal not in scores:
        return []
    differences = {}
    for other, other_scores in scores.items():
        # in seed order, so that the bootstrap's resampled positions do not depend on the rows' order
        common = scores[proposal].index.intersection(other_scores.index).sort_values()
        if other != proposal and len(common):
            differences[other] = (scores[proposal][common] - other_scores[common]).to_numpy(dtype=float)[:, None]
    if not differences:
        return []
    points, intervals = interval_estimates(differences, lambda d: np.array([np.mean(d)]), reps, seed)
    rows = []
    for other, difference in differences.items():
        low, high = np.asarray(intervals[other]).ravel()
        point = float(np.asarray(points[other]).ravel()[0])
        rows.append((other, point, float(low), float(high), int((difference > 0).sum()), len(difference)))
    return rows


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


def _versions() -> str:
    from importlib.metadata import version

    names = ("torch", "stable-baselines3", "sb3-contrib", "rl-zoo3", "pybullet", "rliable", "sb3-damsgrad")
    return ", ".join(f"{name} {version(name)}" for name in names) + f", Python {platform.python_version()}"


def _machine() -> str:
    return f"{platform.machine()} CPU, {os.cpu_count()} cores"


def trained_with(infos: Sequence[dict[str, Any]]) -> str:
    """The software and machine the runs were trained with, as their ``run.json`` records them; for
    runs from before it did, this process's (``--report-only`` elsewhere would state its own).

    :param infos: the runs' ``run.json`` contents
    """
    stated = []
    for key, current in (("versions", _versions), ("machine", _machine)):
        recorded = [info.get(key) for info in infos]
        known = sorted({str(value) for value in recorded if value is not None})
        stated.append(" / ".join(known) if recorded and None not in recorded else current())
    return "; ".join(stated)


def _markdown(frame: pd.DataFrame) -> str:
    if frame.empty:
        return "(no rows)\n"
    header = "| " + " | ".join(map(str, frame.columns)) + " |\n|" + "---|" * len(frame.columns) + "\n"
    cells = frame.apply(lambda row: "| " + " | ".join(_cell(v) for v in row) + " |", axis=1)
    return header + "\n".join(cells) + "\n"


def _cell(value: Any) -> str:
    if isinstance(value, float):
        return "inf" if math.isinf(value) else ("" if math.isnan(value) else f"{value:.6g}")
    return "" if value is None else str(value)


def report(
    runs: Sequence[Run],
    config: RunConfig,
    infos: Sequence[dict[str, Any]],
    reps: int = 2000,
    command_line: str = "",
    results: tuple[pd.DataFrame, pd.DataFrame] | None = None,
) -> str:
    """Write curves, tables and the figure into ``config.output_dir``; return the markdown report.

    :param runs: the runs of the grid
    :param config: the benchmark's configuration
    :param infos: the ``run.json`` contents
    :param reps: bootstrap replications
    :param command_line: the command that produced the results, quoted in the report
    :param results: the evaluation returns and replacement rates (see :func:`saved_results`);
        default: read from the runs' logs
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
    plot(curves, rates, out / "curves.png", reps=reps)
    wall = sum(float(i.get("wall_time_s", 0)) for i in infos)
    left_out_note = f"Left out of the scores and curves, for NaN evaluation returns: {left_out}.\n\n" if left_out else ""
    text = (
        "# RL benchmark\n\n"
        f"Command: `{command_line}`\n\n"
        f"Versions: {trained_with(infos)}.\n\n"
        f"{len(infos)} runs of {config.steps} environment steps, evaluation every {config.eval_freq} steps "
        f"({config.eval_episodes} episodes); total training wall time {wall / 60:.1f} min.\n"
        f"rl_zoo3 overrides: {' '.join(config.overrides) or 'none'}.\n\n"
        f"{left_out_note}"
        "## Final score (last evaluation), mean and IQM with 95% stratified-bootstrap CIs\n\n"
        f"{_markdown(scores)}\n"
        f"## Probability of improvement of {PROPOSAL}, and its return minus the other's on the same seed "
        f"(mean over seeds; 95% CIs)\n\n{_markdown(improvement)}\n"
        "![learning curves and replacement rates](curves.png)\n"
    )
    (out / "report.md").write_text(text)
    return text


# ---------------------------------------------------------------------------------------------- command line
def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the options of ``sb3-damsgrad rl``.

    :param parser: the subcommand's parser
    """
    parser.add_argument("--algos", nargs="+", default=["sac"], help="rl_zoo3 algorithm names")
    parser.add_argument("--envs", nargs="+", default=[ENVS[0]], help="environment ids")
    variants_help = "PRESET, PRESET(beta3=V) or torch-adam"
    parser.add_argument("--variants", nargs="+", type=variant_argument, default=list(DEFAULT_VARIANTS), help=variants_help)
    parser.add_argument("--beta3", nargs="*", type=beta3_argument, default=[], help="extra td-amsgrad beta3 values to sweep")
    parser.add_argument("--seeds", type=positive_int, default=5, help="number of seeds (0, 1, ...)")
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
    parser.add_argument("--log-freq", type=positive_int, default=1000, help="steps between replacement-rate records")
    parser.add_argument("--jobs", type=positive_int, default=1, help="runs in parallel")
    parser.add_argument("--backend", choices=["local", "dask"], default="local", help="where runs execute")
    parser.add_argument("--scheduler", default=None, help="dask scheduler address (none: a local cluster)")
    parser.add_argument("--bootstrap-reps", type=positive_int, default=2000, help="bootstrap replications of the CIs")
    parser.add_argument("--output-dir", type=Path, default=Path("docs/results/rl"), help="output folder")
    parser.add_argument(
        "--report-only",
        action="store_true",
        help="train nothing: write the tables, figure and report again from runs.csv, curves.csv and replacement_rates.csv",
    )


def command_line(args: argparse.Namespace) -> str:
    """The ``sb3-damsgrad rl`` command line that gives these options.

    :param args: the parsed options
    """
    parts = ["sb3-damsgrad", "rl"]
    for key, value in vars(args).items():
        if key in ("run", "command", "report_only") or value is None or value == []:
            continue
        values = value if isinstance(value, list) else [value]
        parts += [f"--{key.replace('_', '-')}", *(shlex.quote(str(v)) for v in values)]
    return " ".join(parts)


def main(args: argparse.Namespace) -> int:
    """Run ``sb3-damsgrad rl``.

    :param args: the parsed options
    """
    config = RunConfig(
        output_dir=args.output_dir.resolve(),
        steps=args.steps,
        eval_freq=args.eval_freq,
        eval_episodes=args.eval_episodes,
        overrides=tuple(args.hyperparams),
        log_freq=args.log_freq,
    )
    variants = expand_variants(args.variants, args.beta3, bases=(PROPOSAL,))
    runs = plan(args.algos, args.envs, variants, list(range(args.seeds)))
    try:  # a misspelt algo or env, or settings that cannot give a report, fail here, before any run starts
        if args.scheduler is not None and args.backend != "dask":
            raise ValueError(f"--scheduler {args.scheduler} is a dask scheduler: give --backend dask too")
        if args.backend == "dask" and importlib.util.find_spec("dask") is None:
            raise ValueError('--backend dask needs dask: pip install "sb3-damsgrad[distributed]"')
        if args.eval_freq > args.steps:
            raise ValueError(f"--eval-freq {args.eval_freq} > --steps {args.steps}: the runs would never be evaluated")
        for algo, env, variant in sorted({(run.algo, run.env, run.variant) for run in runs}, key=str):
            damsgrad_hyperparams(algo, env, variant.preset, config.log_freq, beta3=variant.beta3)
        for algo in sorted({run.algo for run in runs}):  # every override goes to every algo
            try:
                check_override_names(algo, [override.partition(":")[0] for override in config.overrides])
            except ValueError as error:
                raise ValueError(f"--hyperparams: {error}") from None
        check_resumable(runs, config)
        saved = saved_results(runs, config) if args.report_only else None
    except (ValueError, FileNotFoundError) as error:
        print(f"sb3-damsgrad rl: error: {error}", file=sys.stderr)
        return 2
    start = time.perf_counter()
    if saved is not None:
        infos, results = saved[0], saved[1:]
    else:
        config.output_dir.mkdir(parents=True, exist_ok=True)
        backend = _dask_backend(args.scheduler) if args.backend == "dask" else None
        infos, results = run_all(runs, config, jobs=args.jobs, backend=backend), None
    print(report(runs, config, infos, reps=args.bootstrap_reps, command_line=command_line(args), results=results))
    print(f"wall time {time.perf_counter() - start:.0f} s; results in {config.output_dir}")
    return 0
