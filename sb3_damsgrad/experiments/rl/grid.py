"""The grid of an RL benchmark: one ``python -m rl_zoo3.train`` run per algo x env x optimizer
variant x seed, in parallel processes or on a dask cluster; a finished run (its ``run.json``
exists) is skipped when the grid runs again in the same folder."""

from __future__ import annotations

import ast
import json
import os
import platform
import shlex
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor, as_completed
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import yaml

from sb3_damsgrad.experiments.common.provenance import machine, versions
from sb3_damsgrad.experiments.common.variants import Variant
from sb3_damsgrad.experiments.rl.hyperparams import variant_entry

__all__ = [
    "INTERRUPTED",
    "PACKAGES",
    "Backend",
    "GridInterrupted",
    "Run",
    "RunConfig",
    "check_resumable",
    "check_trained_with",
    "command",
    "execute",
    "optimizer_updates",
    "plan",
    "recorded_settings",
    "run_all",
    "stop_on_signals",
    "trained_steps",
    "write_hyperparams",
]

#: the distributions whose versions a run records
PACKAGES = ("torch", "stable-baselines3", "sb3-contrib", "rl-zoo3", "pybullet", "rliable", "sb3-damsgrad")


@dataclass(frozen=True)
class RunConfig:
    """What every run of a benchmark shares.

    :param output_dir: the benchmark's folder
    :param steps: environment steps per run (``-n`` of rl_zoo3)
    :param eval_freq: evaluate every this many environment steps
    :param eval_episodes: episodes per evaluation
    :param overrides: extra ``--hyperparams`` for rl_zoo3, e.g. ``("learning_starts:1000",)``
    :param log_freq: ``log_freq`` of the replacement callback
    :param conf_file: the user's hyperparameter YAML (default: rl_zoo3's tuned hyperparameters)
    :param gym_packages: modules rl_zoo3 imports to register the user's envs (``--gym-packages``)
    :param env_kwargs: rl_zoo3's ``--env-kwargs``, e.g. ``("goal:0.5",)``
    :param trained_agent: a model zip every run continues from (``-i`` of rl_zoo3)
    :param swap: the trained agent's optimizers, which the DAmsGrad variants swap
    """

    output_dir: Path
    steps: int
    eval_freq: int
    eval_episodes: int = 5
    overrides: tuple[str, ...] = ()
    log_freq: int = 1000
    conf_file: Path | None = None
    gym_packages: tuple[str, ...] = ()
    env_kwargs: tuple[str, ...] = ()
    trained_agent: Path | None = None
    swap: tuple[str, ...] | None = None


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
    """The RL Zoo YAML of a run's variant (shared by all seeds), written from rl_zoo3's values or the user's.

    :param run: the run
    :param config: the benchmark's configuration
    """
    path = run.hyperparams_file(config)
    table = yaml.safe_load(path.read_text()) if path.exists() else {}
    if run.env not in table:
        table[run.env] = variant_entry(run.algo, run.env, run.variant, config.log_freq, config.conf_file, config.swap)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(yaml.safe_dump(table, sort_keys=False, width=200))
    return path


#: rl_zoo3's options whose values the settings of a run are read back from, as (flag, setting)
SETTING_FLAGS = (
    ("-n", "steps"),
    ("--eval-freq", "eval_freq"),
    ("--eval-episodes", "eval_episodes"),
    ("--gym-packages", "gym_packages"),
    ("--env-kwargs", "env_kwargs"),
    ("-i", "trained_agent"),
    ("--hyperparams", "overrides"),
)
#: the settings of several values
LISTS = ("gym_packages", "env_kwargs", "overrides")


def wanted_settings(config: RunConfig) -> dict[str, Any]:
    """The settings of :data:`SETTING_FLAGS` that ``config`` trains with.

    :param config: the benchmark's configuration
    """
    return {
        "steps": config.steps,
        "eval_freq": config.eval_freq,
        "eval_episodes": config.eval_episodes,
        "gym_packages": config.gym_packages,
        "env_kwargs": config.env_kwargs,
        "trained_agent": None if config.trained_agent is None else str(config.trained_agent),
        "overrides": config.overrides,
    }


def check_trained_with(info: dict[str, Any], config: RunConfig, where: str, hint: str = "") -> None:
    """Refuse a finished run whose recorded settings (:func:`recorded_settings`) are not ``config``'s.

    :param info: the run's ``run.json`` content (or its row of ``runs.csv``)
    :param config: the benchmark's configuration
    :param where: what the error calls the run
    :param hint: what the error suggests doing
    :raises ValueError: naming the first setting that differs
    """
    recorded = recorded_settings(info)
    for key, value in wanted_settings(config).items():
        if recorded[key] != value:
            raise ValueError(f"{where} was trained with {key}={recorded[key]}, not {value}{hint}")


def recorded_settings(info: dict[str, Any]) -> dict[str, Any]:
    """The settings a finished run was trained with, read back from the command line in its ``run.json``.

    :param info: the content of ``run.json`` (or its row of ``runs.csv``, which holds the list as its repr)
    :return: the settings of :data:`SETTING_FLAGS`, as :func:`wanted_settings` gives them
    """
    args = info["args"]
    tokens = [str(token) for token in (ast.literal_eval(args) if isinstance(args, str) else args)]
    flags = {flag for flag, _ in SETTING_FLAGS} | {token for token in tokens if token.startswith("--")}
    settings: dict[str, Any] = {}
    for flag, key in SETTING_FLAGS:
        start = tokens.index(flag) + 1 if flag in tokens else len(tokens)
        end = next((i for i in range(start, len(tokens)) if tokens[i] in flags), len(tokens))
        values = tokens[start:end]
        if key in LISTS:
            settings[key] = tuple(values)
        elif key == "trained_agent":
            settings[key] = values[0] if values else None
        else:
            settings[key] = int(values[0])
    return settings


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
        if entry is None:
            continue
        for callback in entry.get("callback", []):
            log_freq = callback.get("sb3_damsgrad.VmaxReplacementCallback", {}).get("log_freq", config.log_freq)
            if log_freq != config.log_freq:
                raise ValueError(f"{path} records replacement rates with log_freq={log_freq}, not {config.log_freq}: {hint}")
        wanted = variant_entry(run.algo, run.env, run.variant, config.log_freq, config.conf_file, config.swap)
        if entry != yaml.safe_load(yaml.safe_dump(wanted, sort_keys=False)):
            raise ValueError(f"{path} holds other hyperparameters for {run.env} than these options give: {hint}")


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
    if config.gym_packages:
        args += ["--gym-packages", *config.gym_packages]
    if config.env_kwargs:
        args += ["--env-kwargs", *config.env_kwargs]
    if config.trained_agent is not None:
        args += ["-i", str(config.trained_agent)]
    if config.overrides:
        args += ["--hyperparams", *config.overrides]
    return args


class RunInterrupted(Exception):
    """A run ended by a stop of the grid (:func:`stop_on_signals`); it has no ``run.json`` and is run again."""


#: set while the grid stops: the runs end, and no queued run starts
_stopping = threading.Event()
#: set while this process handles SIGINT and SIGTERM (:func:`stop_on_signals`)
_handling = threading.Event()
#: the rl_zoo3 processes running in this process, each the leader of its own process group
_processes: set[subprocess.Popen[bytes]] = set()
_processes_lock = threading.Lock()
#: a file in the folder of a run that a stop ended: the run is trained again from the start
INTERRUPTED = "INTERRUPTED"


def _end_processes() -> None:
    with _processes_lock:
        for process in _processes:
            try:
                os.killpg(process.pid, signal.SIGTERM)
            except (ProcessLookupError, PermissionError):  # ended already, or not a group of its own
                process.terminate()


@contextmanager
def stop_on_signals() -> Iterator[None]:
    """Within it, SIGINT (Ctrl-C) and SIGTERM stop the grid: the running rl_zoo3 processes are ended,
    no queued run starts, and a ``KeyboardInterrupt`` reaches the caller once the runs have ended.

    The runs train in process groups of their own, so that a Ctrl-C reaches this process alone
    (rl_zoo3 would take it as the end of training and save the model as if finished). On a dask
    cluster the runs of the workers are not this process's: a Ctrl-C in the terminal reaches them in
    their workers' group, and a run that saved fewer steps than asked for is not counted (:func:`execute`).
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def stop(signum: int, frame: Any) -> None:
        _stopping.set()
        _end_processes()
        raise KeyboardInterrupt

    _stopping.clear()
    _handling.set()
    previous = {number: signal.signal(number, stop) for number in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        _handling.clear()
        for number, handler in previous.items():
            signal.signal(number, handler)


def _train(args: list[str], folder: Path) -> int:
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    with open(folder / "train.log", "w") as log:
        # a group of its own where this process ends it on a stop; a dask worker's runs stay in the
        # worker's group, which a Ctrl-C in the terminal reaches
        own_group = _handling.is_set()
        process = subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=own_group)
        with _processes_lock:
            _processes.add(process)
        try:
            if _stopping.is_set():  # the stop came while this one started
                _end_processes()
            return process.wait()
        finally:
            with _processes_lock:
                _processes.discard(process)


def execute(run: Run, config: RunConfig, hyperparams_file: Path) -> dict[str, Any]:
    """Train one run (unless it is done) and write its ``run.json``.

    :param run: the run
    :param config: the benchmark's configuration
    :param hyperparams_file: the YAML from :func:`write_hyperparams`
    :return: the content of ``run.json``
    :raises RunInterrupted: if the grid stopped while it trained
    """
    folder = run.folder(config)
    if run.done(config):
        return dict(json.loads((folder / "run.json").read_text()), skipped=True)
    shutil.rmtree(folder, ignore_errors=True)  # a run that did not finish starts again
    folder.mkdir(parents=True)
    args = command(run, config, hyperparams_file)
    start = time.perf_counter()
    returncode = _train(args, folder)
    wall = time.perf_counter() - start
    if _stopping.is_set():
        (folder / INTERRUPTED).write_text("stopped before the end: trained again when the grid resumes\n")
        raise RunInterrupted(f"run {run} was stopped")
    if returncode != 0:
        tail = (folder / "train.log").read_text()[-2000:]
        raise RuntimeError(f"run {run} failed with exit code {returncode}:\n{tail}")
    model_zip = _model_zip(folder)
    trained = trained_steps(model_zip)
    if trained < config.steps:  # rl_zoo3 saves the model of a training it was told to stop
        raise RuntimeError(f"run {run} ended after {trained} of {config.steps} steps (see {folder / 'train.log'})")
    info = {
        **{k: v for k, v in asdict(run).items() if k != "variant"},
        "variant": run.variant.name,
        "beta3": run.variant.hyperparameters()[0],
        "command": shlex.join(args),
        "args": args,
        "wall_time_s": round(wall, 1),
        "optimizer_updates": optimizer_updates(model_zip),
        "python": platform.python_version(),
        "versions": versions(PACKAGES),
        "machine": machine(),
    }
    (folder / "run.json").write_text(json.dumps(info, indent=2))
    return info


def _model_zip(folder: Path) -> Path:
    zips = sorted((folder / "logs").glob("*/*/*.zip"))
    final = [z for z in zips if z.stem == z.parent.name.rsplit("_", 1)[0] and not z.stem.startswith("best")]
    if not final:
        raise FileNotFoundError(f"no final model under {folder / 'logs'}")
    return final[0]


def trained_steps(model_zip: Path) -> int:
    """The environment steps a saved agent's last ``learn`` counted (``num_timesteps``).

    :param model_zip: an SB3 model file
    """
    from stable_baselines3.common.save_util import load_from_zip_file

    data, _, _ = load_from_zip_file(model_zip, device="cpu", load_data=True)
    return int((data or {}).get("num_timesteps", 0))


def optimizer_updates(model_zip: Path) -> int:
    """The number of optimizer steps a saved agent took, from its update counter ``_n_updates``.

    SB3's on-policy agents with minibatches (PPO and its sb3-contrib kin) count epochs there, each of
    ``ceil(n_steps * n_envs / batch_size)`` steps; the others count gradient steps (A2C one per rollout).
    The optimizers' own ``step`` counts would not do: Adam-Rel resets them and "reset at switch" drops them.
    An agent without the counter gives the largest ``step`` in its optimizers' state.

    :param model_zip: an SB3 model file
    """
    from stable_baselines3.common.save_util import load_from_zip_file

    data, params, _ = load_from_zip_file(model_zip, device="cpu")
    data = data or {}
    if "_n_updates" in data:
        updates = int(data["_n_updates"])
        if all(key in data for key in ("n_epochs", "n_steps", "batch_size")):
            updates *= -(-int(data["n_steps"]) * int(data.get("n_envs", 1)) // int(data["batch_size"]))
        return updates
    optimizer_states: list[Any] = [v for k, v in (params or {}).items() if "optimizer" in k]
    steps = [float(s["step"]) for value in optimizer_states for s in value.get("state", {}).values() if "step" in s]
    return int(max(steps, default=0))


Backend = Callable[[list[tuple[Run, Path]], RunConfig, int], Iterable[dict[str, Any]]]


def _local_backend(todo: list[tuple[Run, Path]], config: RunConfig, jobs: int) -> Iterable[dict[str, Any]]:
    # a failed run (or a stop) ends the grid: the queued runs do not train first. The worker whose run
    # failed says so itself, since it takes the next queued run before this thread could cancel it.
    stop = threading.Event()

    def unless_stopped(run: Run, path: Path) -> dict[str, Any] | None:
        if stop.is_set() or _stopping.is_set():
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
        try:
            with Client(scheduler or cluster) as client:
                futures = [client.submit(execute, run, config, path, pure=False) for run, path in todo]
                for future in dask_completed(futures):
                    yield future.result()
        finally:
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


class GridInterrupted(Exception):
    """The grid was stopped (Ctrl-C or SIGTERM): its finished runs are kept, the others run when it resumes.

    :param finished: the runs finished, before and during this call
    :param total: the runs of the grid
    """

    def __init__(self, finished: int, total: int) -> None:
        super().__init__(f"interrupted after {finished} of {total} runs")
        self.finished = finished
        self.total = total


def run_all(
    runs: Sequence[Run], config: RunConfig, jobs: int = 1, backend: Backend | None = None, progress: bool = True
) -> list[dict[str, Any]]:
    """Train every run that is not done, with a progress bar; SIGINT and SIGTERM stop the grid
    (:func:`stop_on_signals`).

    :param runs: the runs
    :param config: the benchmark's configuration
    :param jobs: runs at the same time
    :param backend: where runs execute (default: local processes)
    :param progress: show a progress bar over the runs
    :return: the ``run.json`` content of every run
    :raises GridInterrupted: if the grid was stopped
    """
    from tqdm.auto import tqdm

    infos = [dict(json.loads((r.folder(config) / "run.json").read_text()), skipped=True) for r in runs if r.done(config)]
    todo = [(r, write_hyperparams(r, config)) for r in runs if not r.done(config)]
    try:
        with (
            stop_on_signals(),
            tqdm(total=len(runs), initial=len(infos), desc="rl runs", unit="run", disable=not progress) as bar,
        ):
            for info in (backend or _local_backend)(todo, config, jobs):
                infos.append(info)
                bar.set_postfix_str(f"{info['algo']} {info['variant']} seed{info['seed']} {info['wall_time_s']}s")
                bar.update()
    except (KeyboardInterrupt, RunInterrupted):
        raise GridInterrupted(sum(run.done(config) for run in runs), len(runs)) from None
    return infos
