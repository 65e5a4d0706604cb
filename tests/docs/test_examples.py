"""Each script of examples/ runs as a user would run it, with a few hundred environment steps
(``SB3_DAMSGRAD_EXAMPLE_STEPS``), in a fresh interpreter and an empty folder."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"


def run_example(name: str, directory: Path, steps: int, *args: str) -> str:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MPLBACKEND": "Agg", "SB3_DAMSGRAD_EXAMPLE_STEPS": str(steps)}
    result = subprocess.run(
        [sys.executable, str(EXAMPLES / name), *args], cwd=directory, env=env, capture_output=True, text=True, timeout=600
    )
    assert result.returncode == 0, f"{name} failed:\n{result.stdout[-3000:]}\n{result.stderr[-3000:]}"
    return result.stdout


def test_every_example_has_a_test() -> None:
    tested = {"sb3_quickstart.py", "swap_adam_agent.py", "rl_zoo.py", "plot_replacement_rate.py"}
    tested.add("sbx_quickstart.py")  # tested in tests/optax/test_example.py (it needs the [jax] extra)
    assert {path.name for path in EXAMPLES.glob("*.py")} == tested


def test_sb3_quickstart(tmp_path: Path) -> None:
    stdout = run_example("sb3_quickstart.py", tmp_path, 300)
    assert "|    actor_replacement_rate" in stdout and "|    ent_coef_replacement_rate" in stdout
    assert "actor: TdAmsGrad\ncritic: TdAmsGrad\nent_coef: TdAmsGrad\n" in stdout
    assert (tmp_path / "sac_td_amsgrad.zip").is_file()


def test_swap_adam_agent(tmp_path: Path) -> None:
    stdout = run_example("swap_adam_agent.py", tmp_path, 300)
    assert "trained: actor.optimizer Adam, critic.optimizer Adam, ent_coef_optimizer Adam" in stdout
    assert "loaded: actor.optimizer TdAmsGrad, critic.optimizer TdAmsGrad, ent_coef_optimizer Adam" in stdout
    assert "resumed: actor.optimizer TdAmsGrad, critic.optimizer TdAmsGrad, ent_coef_optimizer TdAmsGrad" in stdout
    assert "total steps: 900" in stdout


def test_rl_zoo(tmp_path: Path) -> None:
    stdout = run_example("rl_zoo.py", tmp_path, 300)
    assert "|    critic_replacement_rate" in stdout  # VmaxReplacementCallback from the YAML
    assert "actor: TdAmsGrad, critic: TdAmsGrad" in stdout
    assert (tmp_path / "logs/sac/InvertedPendulumBulletEnv-v0_1/InvertedPendulumBulletEnv-v0.zip").is_file()


@pytest.mark.parametrize("source", ["csv", "tensorboard"])
def test_plot_replacement_rate(source: str, tmp_path: Path) -> None:
    # PPO with n_steps=256: a record at each of 4 rollouts, the first one's update written at the second's dump
    stdout = run_example("plot_replacement_rate.py", tmp_path, 1024, "--source", source)
    assert f"3 records from {source}: rate " in stdout
    assert (tmp_path / "replacement_rate.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
