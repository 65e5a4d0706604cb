"""The per-phase report of a non-stationary grid, on runs written by hand: switch points, the phases'
scores and updates, pairing by seed, and the replacement rate per phase."""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd
import pytest
import yaml

pytest.importorskip("rliable")

from sb3_damsgrad.experiments.nonstationary_rl import check_schedule, phase_report, plotted_optimizer, updates_table

ENV = "InvertedPendulumSwingupRewardScaleBulletEnv-v0"


def fake_grid(out: Path) -> None:
    """Two variants x 2 seeds of PPO with 2 copies, phase_steps 2048 per copy: switches at 4096, 8192, 12288."""
    conf = out / "hyperparams" / "ppo.yml"
    conf.parent.mkdir(parents=True)
    conf.write_text(yaml.safe_dump({ENV: {"n_envs": 2, "n_steps": 1024, "batch_size": 512, "n_epochs": 3}}))
    curves, rates, runs = [], [], []
    for variant, offset in (("torch-adam", 0.0), ("d-amsgrad", 10.0)):
        for seed in (0, 1):
            folder = out / "runs" / "ppo" / ENV / variant / f"seed{seed}"
            args = ["python", "-m", "rl_zoo3.train", "-conf", str(conf), "-n", "16384", "--env-kwargs", "phase_steps:2048"]
            info = {"algo": "ppo", "env": ENV, "variant": variant, "seed": seed, "args": args, "optimizer_updates": 6}
            info["beta3"] = 0.999 if variant == "d-amsgrad" else None
            (folder / "logs" / "ppo" / f"{ENV}_1").mkdir(parents=True)
            (folder / "run.json").write_text(json.dumps(info))
            runs.append(info)
            for copy in (0, 1):
                # episodes of 1024 steps of a copy: each ends at a multiple of 2048 run steps; return = phase * 100 + offset
                rows = [{"r": 0.0, "l": 1024, "t": 0.0, "original_return": (k // 2) * 100 + offset + seed, "phase": k // 2}
                        for k in range(8)]  # fmt: skip
                monitor = folder / "logs" / "ppo" / f"{ENV}_1" / f"{copy}.monitor.csv"
                monitor.write_text('#{"t_start": 0}\n' + pd.DataFrame(rows).to_csv(index=False))
            key = {"algo": "ppo", "env": ENV, "variant": variant, "seed": seed}
            curves += [{**key, "timesteps": t, "return": t / 100 + offset} for t in (4096, 8192, 12288, 16384)]
            if variant == "d-amsgrad":
                # 0 in the first half of phase 2 (steps 8193-10240), 0.5 elsewhere
                rates += [{**key, "optimizer": "policy", "timesteps": t, "rate": 0.0 if 8192 < t <= 10240 else 0.5}
                          for t in range(1024, 16385, 1024)]  # fmt: skip
    pd.DataFrame(runs).to_csv(out / "runs.csv", index=False)
    pd.DataFrame(curves).to_csv(out / "curves.csv", index=False)
    pd.DataFrame(rates).to_csv(out / "replacement_rates.csv", index=False)


def test_phase_report(tmp_path: Path) -> None:
    fake_grid(tmp_path)
    text = phase_report(tmp_path, reps=50)
    assert "Switches after environment steps [4096, 8192, 12288]" in text
    scores = pd.read_csv(tmp_path / "phase_scores.csv").set_index(["variant", "seed", "phase"])
    # an episode ending at step 4096 is phase 0's last; episode k (of each copy) ends at 2048 (k + 1)
    assert scores.loc[("torch-adam", 0, "0"), "train_return"] == 0.0
    assert scores.loc[("torch-adam", 0, "0"), "train_episodes"] == 4
    assert scores.loc[("d-amsgrad", 1, "2"), "train_return"] == 211.0
    assert scores.loc[("torch-adam", 0, "all"), "train_return"] == 150.0
    # evaluations at 4096 | 8192 | 12288 | 16384: one per phase
    assert scores.loc[("torch-adam", 1, "1"), "eval_return"] == 81.92
    paired = pd.read_csv(tmp_path / "phases_paired_train.csv").set_index(["phase", "comparison"])
    row = paired.loc[("1", "d-amsgrad - torch-adam")]
    assert row["difference"] == 10.0 and row["higher_on_seeds"] == "2/2"
    updates = pd.read_csv(tmp_path / "phases_updates.csv").set_index("variant")
    # rollouts of 2048 steps end at 2048, 4096, ...: two per phase of 4096 steps, 3 epochs x 4 batches each
    assert updates.loc["d-amsgrad", "updates_per_phase"] == "24 / 24 / 24 / 24"
    # a run of 15,000 steps trains 8 rollouts, the last ending at 16,384 (in phase 3)
    schedules = pd.read_csv(tmp_path / "phase_schedules.csv").assign(steps=15_000)
    runs = pd.read_csv(tmp_path / "runs.csv")
    assert updates_table(runs, schedules).iloc[0]["updates_per_phase"] == "24 / 24 / 24 / 24"
    assert updates.loc["d-amsgrad", "1/(1-beta3)"] == pytest.approx(1000)
    rates = pd.read_csv(tmp_path / "phases_rates.csv").iloc[0]
    assert rates["phase 1"] == 0.5 and rates["phase 2"] == pytest.approx(0.25) and rates["phase 2 last quarter"] == 0.5
    assert (tmp_path / "phases.png").stat().st_size > 0
    # without runs/ (as committed), the report is written again from its CSVs, to the same tables
    first = (tmp_path / "phases_iqm_train.csv").read_text()
    for path in sorted((tmp_path / "runs").rglob("*"), reverse=True):
        path.rmdir() if path.is_dir() else path.unlink()
    (tmp_path / "runs").rmdir()
    assert phase_report(tmp_path, reps=50) == text
    assert (tmp_path / "phases_iqm_train.csv").read_text() == first


def test_check_schedule_refuses_what_does_not_fit_by_name() -> None:
    check_schedule(ENV, {"n_envs": 8}, ("phase_steps:6250",), 200_000)
    check_schedule("InvertedPendulumSwingupBulletEnv-v0", {"n_envs": 8}, (), 10)  # no phases: nothing to fit
    with pytest.raises(ValueError, match=r"--env-kwargs / --steps of .*: phase_steps=6250 does not fit a run of 199999 steps"):
        check_schedule(ENV, {"n_envs": 8}, ("phase_steps:6250",), 199_999)
    with pytest.raises(ValueError, match=r"takes no env kwargs \['phase_step'\]"):
        check_schedule(ENV, {"n_envs": 8}, ("phase_step:6250",), 200_000)


@pytest.mark.parametrize(
    ("logged", "shown"),
    [(["policy"], "policy"), (["actor", "critic", "ent_coef"], "critic"), (["q_net"], "q_net"), ([], None)],
)
def test_the_figure_shows_the_policy_or_the_critic_rate(logged: list[str], shown: str | None) -> None:
    rates = pd.DataFrame({"optimizer": logged, "rate": [0.5] * len(logged)})
    assert plotted_optimizer(rates) == shown


@pytest.mark.parametrize(
    ("entry", "overrides", "starts", "per_phase"),
    [
        ({"learning_starts": 1000}, [], 1000, "9000 / 10000 / 10000 / 10000"),
        ({"learning_starts": 1000}, ["--hyperparams", "learning_starts:11000"], 11000, "0 / 9000 / 10000 / 10000"),
        ({}, [], 100, "9900 / 10000 / 10000 / 10000"),  # SAC's own default
    ],
)
def test_an_off_policy_run_updates_after_its_learning_starts(
    tmp_path: Path, entry: dict[str, int], overrides: list[str], starts: int, per_phase: str
) -> None:
    from sb3_damsgrad.experiments.nonstationary_rl import run_phases

    conf = tmp_path / "sac.yml"
    conf.write_text(yaml.safe_dump({ENV: {"n_envs": 1, "train_freq": 8, "gradient_steps": 8, **entry}}))
    args = ["python", "-m", "rl_zoo3.train", "-conf", str(conf), "-n", "40000", "--env-kwargs", "phase_steps:10000",
            *overrides]  # fmt: skip
    info = {"algo": "sac", "env": ENV, "variant": "torch-adam", "seed": 0, "args": args}
    phases = run_phases(info)
    assert phases["learning_starts"] == starts and phases["updates_per_rollout"] is None
    schedules = pd.DataFrame([{**{k: info[k] for k in ("algo", "env", "variant", "seed")},
                               **{k: json.dumps(v) if isinstance(v, list) else v for k, v in phases.items()}}])  # fmt: skip
    runs = pd.DataFrame([{**info, "beta3": None, "optimizer_updates": 40000 - starts}])
    assert updates_table(runs, schedules).iloc[0]["updates_per_phase"] == per_phase
