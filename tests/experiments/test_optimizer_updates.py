"""The optimizer updates a saved agent took, as the RL reports count them next to ``1/(1-beta3)``."""

from __future__ import annotations

from pathlib import Path

from stable_baselines3 import PPO, SAC

from sb3_damsgrad.experiments.rl.grid import optimizer_updates
from sb3_damsgrad.sb3.peers import AdamRelCallback


def test_ppo_counts_every_minibatch_step_though_adam_rel_restarts_the_step_counts(tmp_path: Path) -> None:
    model = PPO("MlpPolicy", "CartPole-v1", n_steps=32, batch_size=16, n_epochs=2, seed=0, device="cpu")
    model.learn(64, callback=AdamRelCallback())
    model.save(tmp_path / "ppo.zip")
    # 2 rollouts x 2 epochs x 2 minibatches of the 32-step rollout
    assert optimizer_updates(tmp_path / "ppo.zip") == 8
    steps = {int(state["step"]) for state in model.policy.optimizer.state.values()}
    assert steps == {4}  # the optimizer's own count restarted at the second rollout


def test_off_policy_agents_count_their_gradient_steps(tmp_path: Path) -> None:
    model = SAC("MlpPolicy", "Pendulum-v1", learning_starts=10, gradient_steps=2, batch_size=8, seed=0, device="cpu")
    model.learn(20)
    model.save(tmp_path / "sac.zip")
    steps = {int(state["step"]) for state in model.critic.optimizer.state.values()}
    assert optimizer_updates(tmp_path / "sac.zip") == model._n_updates == max(steps) > 0
