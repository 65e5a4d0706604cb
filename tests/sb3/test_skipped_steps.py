"""An agent whose optimizer skips the steps of non-finite gradients trains on, and logs what it skipped."""

from __future__ import annotations

import math
from pathlib import Path

import pandas as pd
import torch
from stable_baselines3 import SAC
from stable_baselines3.common.logger import configure

from sb3_damsgrad import TdAmsGrad, VmaxReplacementCallback


def test_sac_with_a_nan_gradient_once_trains_on_and_logs_one_skipped_step(tmp_path: Path) -> None:
    model = SAC(
        "MlpPolicy", "Pendulum-v1", seed=0, device="cpu", learning_starts=32, batch_size=32, buffer_size=2_000,
        train_freq=8, gradient_steps=2,
        policy_kwargs=dict(net_arch=[32, 32], optimizer_class=TdAmsGrad, optimizer_kwargs=dict(nonfinite="skip")),
    )  # fmt: skip
    model.set_logger(configure(str(tmp_path), ["csv"]))
    weight = model.critic.qf0[0].weight
    calls = [0]

    def poison_once(grad: torch.Tensor) -> torch.Tensor:
        # SAC's backward passes reach the critic twice per gradient step: for the critic's loss (even
        # calls), then for the actor's (odd calls, whose critic gradients the critic's optimizer zeroes)
        calls[0] += 1
        return torch.full_like(grad, math.nan) if calls[0] == 11 else grad

    weight.register_hook(poison_once)
    model.learn(256, log_interval=1, callback=VmaxReplacementCallback(log_freq=40))
    assert calls[0] > 11
    table = pd.read_csv(tmp_path / "progress.csv")
    assert table["damsgrad/critic_skipped_steps"].dropna().iloc[-1] == 1
    assert table["damsgrad/actor_skipped_steps"].dropna().iloc[-1] == 0
    assert model.critic.optimizer.skipped_steps == 1
    assert all(torch.isfinite(p).all() for p in model.policy.parameters())
    assert table["train/critic_loss"].dropna().map(math.isfinite).all()
