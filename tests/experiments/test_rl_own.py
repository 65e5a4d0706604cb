"""`sb3-damsgrad rl` on a user's own env, YAML and trained agent, and a grid stopped by a signal."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest
import yaml

from sb3_damsgrad.experiments.cli import main

PACKAGES = Path(__file__).parent / "packages"
CONF = PACKAGES / "tiny.yml"
TINY = ["rl", "--algos", "sac", "--envs", "TinyReach-v0", "--gym-packages", "tiny_envs", "--conf-file", str(CONF),
        "--steps", "48", "--eval-freq", "24", "--eval-episodes", "2", "--log-freq", "16", "--bootstrap-reps", "50",
        "--no-progress"]  # fmt: skip


@pytest.fixture(autouse=True)
def tiny_envs(monkeypatch: pytest.MonkeyPatch) -> None:
    """The user's package importable here and in the runs' processes."""
    monkeypatch.syspath_prepend(str(PACKAGES))
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(PACKAGES), *filter(None, [os.environ.get("PYTHONPATH")])]))


def _train_agent(path: Path, algo: str = "sac", observation_size: int = 2) -> Path:
    """A tiny agent trained with SB3's Adam, saved as a model zip."""
    import gymnasium
    import tiny_envs  # noqa: F401
    from rl_zoo3.utils import ALGOS

    env = gymnasium.make("TinyReach-v0", observation_size=observation_size)
    kwargs = dict(learning_starts=16, batch_size=16, buffer_size=1000) if algo == "sac" else dict(n_steps=32, batch_size=16)
    model = ALGOS[algo]("MlpPolicy", env, policy_kwargs=dict(net_arch=[16]), seed=0, **kwargs)
    model.learn(32 if algo == "sac" else 0)
    model.save(path)
    return path


def test_a_users_env_and_yaml_through_the_whole_grid(tmp_path: Path) -> None:
    out = tmp_path / "rl"
    args = [*TINY, "--env-kwargs", "target:-0.25", "--variants", "td-amsgrad", "torch-adam", "--seeds", "1"]
    assert main([*args, "--output-dir", str(out)]) == 0
    scores = pd.read_csv(out / "scores.csv")
    assert sorted(scores["variant"]) == ["td-amsgrad", "torch-adam"] and (scores["runs"] == 1).all()
    assert (scores["optimizer_updates"] > 0).all()
    # the variants are the user's entry with only the optimizer changed
    entry = yaml.safe_load((out / "hyperparams" / "td-amsgrad" / "sac.yml").read_text())["TinyReach-v0"]
    user = yaml.safe_load(CONF.read_text())["TinyReach-v0"]
    assert entry.pop("policy_kwargs") == "dict(net_arch=[16], optimizer_class=__import__('sb3_damsgrad').TdAmsGrad)"
    assert {k: v for k, v in entry.items() if k != "callback"} == {k: v for k, v in user.items() if k != "policy_kwargs"}
    adam = yaml.safe_load((out / "hyperparams" / "torch-adam" / "sac.yml").read_text())["TinyReach-v0"]
    assert adam == user
    info = json.loads(next(out.glob("runs/**/run.json")).read_text())
    assert info["args"][info["args"].index("--env-kwargs") + 1] == "target:-0.25"
    assert info["args"][info["args"].index("--gym-packages") + 1] == "tiny_envs"
    report = (out / "report.md").read_text()
    assert f"Hyperparameters from {CONF}" in report and "Env kwargs: target:-0.25." in report
    assert "td-amsgrad > torch-adam" in report
    rates = pd.read_csv(out / "replacement_rates.csv")
    assert set(rates["variant"]) == {"td-amsgrad"} and rates["rate"].between(0, 1).all()


def test_a_trained_agent_forked_into_two_variants_and_two_seeds(tmp_path: Path) -> None:
    from stable_baselines3.common.save_util import load_from_zip_file

    from sb3_damsgrad.experiments.rl.grid import optimizer_updates

    agent = _train_agent(tmp_path / "agent.zip")
    before = optimizer_updates(agent)
    out = tmp_path / "fork"
    args = [*TINY, "--trained-agent", str(agent), "--variants", "td-amsgrad", "torch-adam", "--seeds", "2"]
    assert main([*args, "--output-dir", str(out)]) == 0
    gains = pd.read_csv(out / "gains.csv").set_index("variant")
    assert sorted(gains.index) == ["td-amsgrad", "torch-adam"] and (gains["runs"] == 2).all()
    start = pd.read_csv(out / "start_scores.csv")
    assert sorted(start["seed"]) == [0, 1] and set(start["trained_agent"]) == {str(agent.resolve())}
    finals = pd.read_csv(out / "final_scores.csv").merge(start, on=["algo", "env", "seed"], suffixes=("", "_start"))
    for variant, rows in finals.groupby("variant"):
        assert gains.loc[variant, "gain"] == pytest.approx((rows["return"] - rows["return_start"]).mean())
        assert gains.loc[variant, "start"] == pytest.approx(start["return"].mean())
        assert gains.loc[variant, "gain_ci_low"] <= gains.loc[variant, "gain"] <= gains.loc[variant, "gain_ci_high"]
    report = (out / "report.md").read_text()
    assert f"Continued from {agent.resolve()}" in report and "td-amsgrad > torch-adam" in report
    for variant, damsgrad in (("td-amsgrad", True), ("torch-adam", False)):
        for folder in sorted(out.glob(f"runs/sac/TinyReach-v0/{variant}/seed*")):
            model = next(folder.glob("logs/sac/TinyReach-v0_1/TinyReach-v0.zip"))
            _, params, _ = load_from_zip_file(model, device="cpu")
            # every optimizer of SAC is swapped, and continues from the checkpoint's moments and step count
            for name in ("actor.optimizer", "critic.optimizer", "ent_coef_optimizer"):
                assert ("beta3" in params[name]["param_groups"][0]) is damsgrad, (variant, name)
            assert optimizer_updates(model) > before
    # the forks resume as any grid: the checkpoint's score is kept, not measured again
    mtime = (out / "start_scores.csv").stat().st_mtime_ns
    assert main([*args, "--output-dir", str(out), "--overwrite"]) == 0
    assert (out / "start_scores.csv").stat().st_mtime_ns == mtime


def test_an_rl_zoo3_log_folder_is_forked_with_its_config_and_vecnormalize(tmp_path: Path) -> None:
    conf = tmp_path / "normalized.yml"
    user = yaml.safe_load(CONF.read_text())
    conf.write_text(yaml.safe_dump({"TinyReach-v0": {**user["TinyReach-v0"], "normalize": True}}))
    logs = tmp_path / "logs"
    train = [sys.executable, "-m", "rl_zoo3.train", "--algo", "sac", "--env", "TinyReach-v0", "--gym-packages", "tiny_envs",
             "-conf", str(conf), "-n", "32", "-f", str(logs), "--seed", "0", "--eval-freq", "-1"]  # fmt: skip
    subprocess.run(train, check=True, capture_output=True, env=dict(os.environ, OMP_NUM_THREADS="1"))
    folder = logs / "sac" / "TinyReach-v0_1"
    assert (folder / "TinyReach-v0" / "vecnormalize.pkl").is_file()
    out = tmp_path / "fork"
    options = [arg for arg in TINY if arg not in ("--conf-file", str(CONF))]
    assert (
        main([*options, "--trained-agent", str(folder), "--variants", "td-amsgrad", "--seeds", "1", "--output-dir", str(out)])
        == 0
    )
    entry = yaml.safe_load((out / "hyperparams" / "td-amsgrad" / "sac.yml").read_text())["TinyReach-v0"]
    assert entry["normalize"] is True and entry["learning_starts"] == 16  # its config.yml
    log = next(out.glob("runs/**/train.log")).read_text()
    assert "Loading saved VecNormalize stats" in log


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ("ppo", "was saved by ppo"),
        ("observation_size", "has the observation space Box(-1.0, 1.0, (3,), float32), not TinyReach-v0's"),
    ],
)
def test_a_checkpoint_of_another_algorithm_or_env_is_refused_before_any_run(
    change: str, message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    agent = _train_agent(tmp_path / "agent.zip", **({"algo": "ppo"} if change == "ppo" else {"observation_size": 3}))
    out = tmp_path / "fork"
    assert main([*TINY, "--trained-agent", str(agent), "--variants", "td-amsgrad", "--output-dir", str(out)]) == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.parametrize(
    ("options", "message"),
    [
        (["--envs", "Pendulum-v1"], f"no sac hyperparameters for env='Pendulum-v1' in {CONF}"),
        (["--gym-packages", "no_such_envs"], "--gym-packages no_such_envs: No module named 'no_such_envs'"),
        (["--conf-file", "missing.yml"], "missing.yml: no such file"),
        (["--env-kwargs", "target"], "'target' is not name:value"),
        (["--trained-agent", "nowhere"], "expected a model zip or an rl_zoo3 log folder"),
        (["--envs", "TinyReach-v0", "Pendulum-v1", "--trained-agent", str(CONF)], "give one --algos and one --envs"),
    ],
)
def test_a_users_setup_is_refused_before_any_run(
    options: list[str], message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    try:
        status = main([*TINY, *options, "--output-dir", str(tmp_path / "rl")])
    except SystemExit as exit_:
        status = exit_.code
    assert status == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "rl").exists()


def test_an_env_without_a_registration_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    conf = tmp_path / "conf.yml"
    conf.write_text(yaml.safe_dump({"Missing-v0": yaml.safe_load(CONF.read_text())["TinyReach-v0"]}))
    args = [*TINY, "--conf-file", str(conf), "--envs", "Missing-v0", "--output-dir", str(tmp_path / "rl")]
    assert main(args) == 2
    assert "env='Missing-v0' is not registered with gymnasium (after rl_zoo3's envs and --gym-packages tiny_envs)" in (
        capsys.readouterr().err
    )


def _finished(out: Path) -> list[Path]:
    return sorted(out.glob("runs/**/run.json"))


def _stop_after(command: list[str], out: Path, finished: int, number: signal.Signals) -> subprocess.CompletedProcess[str]:
    """Run the grid, and send it ``number`` once ``finished`` runs are done and the next one trains."""
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 300

    def waiting() -> bool:
        training = [log for log in out.glob("runs/**/train.log") if not (log.parent / "run.json").exists()]
        return len(_finished(out)) < finished or not training

    while waiting() and process.poll() is None and time.monotonic() < deadline:
        time.sleep(0.01)
    process.send_signal(number)
    stdout, stderr = process.communicate(timeout=60)
    return subprocess.CompletedProcess(command, process.returncode, stdout, stderr)


def _check_stopped(stopped: subprocess.CompletedProcess[str], out: Path, finished: int) -> None:
    """The grid stopped with the runs done kept and counted, and the run it stopped marked to train again.

    A signal that reaches the grid after the run in flight saved its model (a slow machine can hold
    the test back that long) leaves that run finished: it counts, and no run is marked.
    """
    assert stopped.returncode == 130, stopped.stderr
    assert "Traceback" not in stopped.stderr
    done = len(_finished(out))
    assert done in (finished, finished + 1)
    message = f"interrupted after {done} of 3 runs; run the same command again to resume"
    assert stopped.stderr.strip().splitlines()[-1] == message
    assert not (out / "report.md").exists()
    marked = [folder for folder in out.glob("runs/sac/TinyReach-v0/td-amsgrad/seed*") if (folder / "INTERRUPTED").exists()]
    if done == finished:
        assert len(marked) == 1 and not (marked[0] / "run.json").exists()
    else:
        assert not marked


def test_a_grid_stopped_by_a_signal_keeps_its_finished_runs_and_resumes(tmp_path: Path) -> None:
    out = tmp_path / "rl"
    command = [sys.executable, "-m", "sb3_damsgrad", *TINY, "--variants", "td-amsgrad", "--seeds", "3", "--steps", "96",
               "--output-dir", str(out)]  # fmt: skip
    _check_stopped(_stop_after(command, out, 1, signal.SIGINT), out, 1)  # Ctrl-C
    first = _finished(out)[0]
    kept = first.stat().st_mtime_ns

    _check_stopped(_stop_after(command, out, 2, signal.SIGTERM), out, 2)
    assert first.stat().st_mtime_ns == kept

    done = subprocess.run(command, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert first.stat().st_mtime_ns == kept and len(_finished(out)) == 3
    runs = pd.read_csv(out / "runs.csv")
    assert sorted(runs["seed"]) == [0, 1, 2]
    assert not list(out.glob("runs/**/INTERRUPTED"))


def test_a_stopped_grid_in_a_new_folder_names_it_to_resume(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from sb3_damsgrad.experiments.rl import cli, grid

    def stopped(runs: list[grid.Run], config: grid.RunConfig, **kwargs: object) -> None:
        raise grid.GridInterrupted(1, len(runs))

    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(cli, "run_all", stopped)
    assert main([*TINY, "--variants", "td-amsgrad", "--seeds", "3"]) == 130
    captured = capsys.readouterr()
    folder = next((tmp_path / "runs").iterdir()).relative_to(tmp_path)
    assert f"writing to {folder}" in captured.out and folder.name.startswith("rl-")
    assert captured.err == f"interrupted after 1 of 3 runs; run the same command again with --output-dir {folder} to resume\n"
