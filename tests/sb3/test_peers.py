"""The peers as callbacks: Adam-Rel's step-count reset (on the optimizer's state, with torch Adam and
every DAmsGrad path), the reset at each phase switch, the phase log, and what they refuse or warn of."""

from __future__ import annotations

import copy
import warnings
from pathlib import Path
from typing import Any

import gymnasium as gym
import pandas as pd
import pytest
import torch
from stable_baselines3 import PPO, SAC
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.logger import configure

from sb3_damsgrad import DAmsGrad, TdAmsGrad
from sb3_damsgrad.envs import RewardScaleSchedule
from sb3_damsgrad.sb3.peers import (
    AdamRelCallback,
    PhaseLogCallback,
    ResetAtSwitchCallback,
    reset_optimizer_state,
    reset_step_counts,
)
from tests.conftest import PATHS

PPO_KWARGS = dict(n_steps=64, batch_size=32, n_epochs=2, seed=0, device="cpu", policy_kwargs=dict(net_arch=[16]))
PPO_UPDATES = 4  # per rollout: 2 epochs of 2 batches


def stepped(optimizer: torch.optim.Optimizer, params: list[torch.Tensor], steps: int, seed: int = 0) -> None:
    generator = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        for p in params:
            p.grad = torch.randn(p.shape, generator=generator)
        optimizer.step()


def moments(optimizer: torch.optim.Optimizer) -> list[dict[str, torch.Tensor]]:
    return [{k: v.clone() for k, v in state.items() if k != "step"} for state in optimizer.state.values()]


def test_reset_step_counts_torch_adam_restarts_bias_correction_and_keeps_moments() -> None:
    p = torch.nn.Parameter(torch.randn(5))
    optimizer = torch.optim.Adam([p], lr=0.1)
    stepped(optimizer, [p], 3)
    kept = moments(optimizer)
    assert reset_step_counts(optimizer) == 1
    state = optimizer.state[p]
    assert float(state["step"]) == 0.0 and state["step"].dtype == torch.float32
    assert all(torch.equal(kept[0][k], state[k]) for k in kept[0])
    m, v, before = state["exp_avg"].clone(), state["exp_avg_sq"].clone(), p.detach().clone()
    g = torch.randn(5)
    p.grad = g
    optimizer.step()
    # the first step's bias corrections, on the kept moments
    m1, v1 = 0.9 * m + 0.1 * g, 0.999 * v + 0.001 * g * g
    expected = before - 0.1 * (m1 / 0.1) / ((v1 / 0.001).sqrt() + 1e-8)
    assert torch.allclose(p.detach(), expected, rtol=1e-6, atol=1e-7)
    assert float(state["step"]) == 1.0


@pytest.mark.parametrize("path", sorted(PATHS))
def test_reset_step_counts_damsgrad_keeps_its_caches_consistent(path: str) -> None:
    # after the reset, the next step is that of a new optimizer loaded with the reset state (which has no cache)
    params = [torch.nn.Parameter(torch.randn(6)), torch.nn.Parameter(torch.randn(3, 2))]
    optimizer = TdAmsGrad(params, lr=0.01, beta3=0.99, **PATHS[path])
    stepped(optimizer, params, 4)
    kept = moments(optimizer)
    reset_step_counts(optimizer)
    for state, before in zip(optimizer.state.values(), kept):
        assert float(state["step"]) == 0.0
        for key in ("exp_avg", "exp_avg_sq", "max_exp_avg_sq", "t_weight"):
            assert torch.equal(state[key], before[key]), key
    copies = [torch.nn.Parameter(p.detach().clone()) for p in params]
    fresh = TdAmsGrad(copies, lr=0.01, beta3=0.99, **PATHS[path])
    fresh.load_state_dict(copy.deepcopy(optimizer.state_dict()))  # (its tensors would be the optimizer's own)
    stepped(optimizer, params, 2, seed=1)
    stepped(fresh, copies, 2, seed=1)
    for p, q in zip(params, copies):
        assert torch.equal(p, q)
    assert [float(s["step"]) for s in optimizer.state.values()] == [2.0, 2.0]


def test_reset_optimizer_state_starts_again() -> None:
    params = [torch.nn.Parameter(torch.randn(4))]
    copies = [torch.nn.Parameter(params[0].detach().clone())]
    optimizer, fresh = DAmsGrad(params, lr=0.01, beta3=0.9), DAmsGrad(copies, lr=0.01, beta3=0.9)
    stepped(optimizer, params, 3)
    copies[0].data.copy_(params[0].detach())
    assert reset_optimizer_state(optimizer) == 1 and len(optimizer.state) == 0
    stepped(optimizer, params, 2, seed=1)
    stepped(fresh, copies, 2, seed=1)
    assert torch.equal(params[0], copies[0])


@pytest.mark.parametrize("optimizer_class", [torch.optim.Adam, TdAmsGrad])
def test_adam_rel_resets_at_each_ppo_rollout(optimizer_class: type) -> None:
    model = PPO(
        "MlpPolicy", "Pendulum-v1", **{**PPO_KWARGS, "policy_kwargs": dict(net_arch=[16], optimizer_class=optimizer_class)}
    )
    callback = AdamRelCallback()
    model.learn(3 * 64, callback=callback)
    assert callback.resets == 3
    steps = {float(s["step"]) for s in model.policy.optimizer.state.values()}
    assert steps == {PPO_UPDATES}  # only the last rollout's updates since its reset
    plain = PPO(
        "MlpPolicy", "Pendulum-v1", **{**PPO_KWARGS, "policy_kwargs": dict(net_arch=[16], optimizer_class=optimizer_class)}
    )
    plain.learn(3 * 64)
    assert {float(s["step"]) for s in plain.policy.optimizer.state.values()} == {3 * PPO_UPDATES}


def test_adam_rel_reset_keeps_the_agents_moments() -> None:
    model = PPO("MlpPolicy", "Pendulum-v1", **PPO_KWARGS)
    model.learn(64)
    callback = AdamRelCallback()
    callback.init_callback(model)
    kept = moments(model.policy.optimizer)
    callback.reset()
    for state, before in zip(model.policy.optimizer.state.values(), kept):
        assert float(state["step"]) == 0.0
        assert torch.equal(state["exp_avg"], before["exp_avg"]) and torch.equal(state["exp_avg_sq"], before["exp_avg_sq"])


def sac(**kwargs: Any) -> SAC:
    return SAC("MlpPolicy", "Pendulum-v1", learning_starts=16, batch_size=16, buffer_size=500, train_freq=8, gradient_steps=2,
               seed=0, device="cpu", policy_kwargs=dict(net_arch=[16]), **kwargs)  # fmt: skip


def test_adam_rel_every_n_updates_off_policy() -> None:
    model = sac()
    callback = AdamRelCallback(every=6)
    model.learn(200, callback=callback)
    updates = model._n_updates
    # 2 updates per rollout: a reset at the start of the rollouts after 6, 12, ... updates
    assert callback.resets == (updates - 2) // 6
    for name in ("actor", "critic"):
        steps = {float(s["step"]) for s in getattr(model, name).optimizer.state.values()}
        assert steps == {updates - 6 * callback.resets}, name
    assert {float(s["step"]) for s in model.ent_coef_optimizer.state.values()} == {updates - 6 * callback.resets}


def scheduled_pendulum(phase_steps: int = 100) -> gym.Env:
    return RewardScaleSchedule(gym.make("Pendulum-v1"), phase_steps, (1.0, 10.0), clock="test-peers")


class StateAt(BaseCallback):
    """Records the policy optimizer's state size at each step."""

    def __init__(self) -> None:
        super().__init__()
        self.sizes: dict[int, int] = {}
        self.steps: dict[int, set[float]] = {}

    def _on_step(self) -> bool:
        state = self.model.policy.optimizer.state
        self.sizes[self.num_timesteps] = len(state)
        self.steps[self.num_timesteps] = {float(s["step"]) for s in state.values()}
        return True


def test_reset_at_switch_clears_the_state_at_the_switch() -> None:
    model = PPO("MlpPolicy", scheduled_pendulum(), **PPO_KWARGS)
    reset, spy = ResetAtSwitchCallback(), StateAt()
    model.learn(3 * 64, callback=CallbackList([reset, spy]))
    # step 101 is the first of phase 1, in the second rollout (steps 65-128), after one training phase
    assert reset.switches == [101] and reset.resets == 1
    assert spy.sizes[100] > 0 and spy.sizes[101] == 0 and spy.sizes[128] == 0
    assert spy.steps[129] == {PPO_UPDATES}  # the updates after the switch


def test_adam_rel_at_switch_resets_the_step_counts_only() -> None:
    model = PPO("MlpPolicy", scheduled_pendulum(), **PPO_KWARGS)
    rel, spy = AdamRelCallback(every="switch"), StateAt()
    model.learn(3 * 64, callback=CallbackList([rel, spy]))
    assert rel.switches == [101] and rel.resets == 1
    assert spy.steps[100] == {PPO_UPDATES} and spy.steps[101] == {0.0} and spy.sizes[101] == spy.sizes[100]
    assert spy.steps[129] == {PPO_UPDATES}


def test_warns_once_for_an_optimizer_it_cannot_reset() -> None:
    model = PPO(
        "MlpPolicy", "Pendulum-v1", **{**PPO_KWARGS, "policy_kwargs": dict(net_arch=[16], optimizer_class=torch.optim.SGD)}
    )
    with pytest.warns(UserWarning, match="policy.optimizer is a SGD, whose update has no step count to reset") as record:
        model.learn(3 * 64, callback=AdamRelCallback())
    assert sum("SGD" in str(w.message) for w in record) == 1


def test_warns_once_without_phases() -> None:
    model = PPO("MlpPolicy", "Pendulum-v1", **PPO_KWARGS)
    with pytest.warns(UserWarning, match="the env's infos have no 'phase'") as record:
        model.learn(2 * 64, callback=ResetAtSwitchCallback())
    assert sum("no 'phase'" in str(w.message) for w in record) == 1


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(every="epoch"), "every='epoch' must be 'rollout', 'switch' or an integer >= 1"),
        (dict(every=0), "every=0"),
        (dict(every=True), "every=True"),
        (dict(include_entropy="yes"), "include_entropy='yes' must be True or False"),
    ],
)
def test_bad_arguments_refused(kwargs: dict[str, Any], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        AdamRelCallback(**kwargs)


def test_rollout_reset_refused_for_off_policy_and_updates_for_on_policy() -> None:
    with pytest.raises(ValueError, match="every='rollout' is for on-policy agents; a SAC"):
        sac().learn(16, callback=AdamRelCallback())
    with pytest.raises(ValueError, match="every=5 counts an off-policy agent's updates; for PPO give 'rollout'"):
        PPO("MlpPolicy", "Pendulum-v1", **PPO_KWARGS).learn(64, callback=AdamRelCallback(every=5))


def test_phase_log_records_phase_and_original_returns(tmp_path: Path) -> None:
    model = PPO("MlpPolicy", scheduled_pendulum(200), **{**PPO_KWARGS, "n_steps": 200, "batch_size": 100})
    model.set_logger(configure(str(tmp_path), ["csv"]))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the infos have a phase: no warning
        model.learn(400, callback=PhaseLogCallback())
    table = pd.read_csv(tmp_path / "progress.csv")
    assert table["nonstationary/phase"].tolist() == [0, 1]
    # the first episode (steps 1-200) in the task's units; the agent's own log saw the same rewards there
    assert table["nonstationary/ep_original_return"].iloc[0] == pytest.approx(table["rollout/ep_rew_mean"].iloc[0], rel=1e-5)
    # the second (phase 1, x10): the agent saw ten times its original return
    second = 2 * table["rollout/ep_rew_mean"].iloc[1] - table["rollout/ep_rew_mean"].iloc[0]
    assert second == pytest.approx(10 * table["nonstationary/ep_original_return"].iloc[1], rel=1e-4)


def test_phase_log_claims_the_training_copies_for_an_eval_callback(tmp_path: Path) -> None:
    from stable_baselines3.common.callbacks import EvalCallback
    from stable_baselines3.common.monitor import Monitor

    train_env = RewardScaleSchedule(gym.make("Pendulum-v1"), 100, (1.0, 10.0), clock="test-eval-claim")
    eval_env = Monitor(RewardScaleSchedule(gym.make("Pendulum-v1"), 100, (1.0, 10.0), clock="test-eval-claim"))
    model = PPO("MlpPolicy", train_env, **PPO_KWARGS)
    evaluations = EvalCallback(eval_env, n_eval_episodes=1, eval_freq=256, log_path=str(tmp_path), verbose=0)
    model.learn(256, callback=CallbackList([PhaseLogCallback(), evaluations]))
    # the evaluation ran in phase 1 (x10) but scored the task in its own units: a pendulum's return is in [-3000, 0]
    assert eval_env.get_wrapper_attr("phase") == 1 and eval_env.get_wrapper_attr("steps") == 0
    assert -2000 < evaluations.last_mean_reward < 0


def test_phase_log_refuses_a_run_too_short_for_the_schedule() -> None:
    model = PPO("MlpPolicy", scheduled_pendulum(100), **PPO_KWARGS)
    with pytest.raises(ValueError, match=r"phase_steps=100 does not fit a run of 150 steps: 2 phases .* need 200"):
        model.learn(150, callback=PhaseLogCallback())
    assert len(model.policy.optimizer.state) == 0  # no update
