"""The non-stationary tasks: switch points against info, rewards in the task's own units, pybullet's
dynamics actually changed, the evaluation copy's clock, and bad input refused by name."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest

import sb3_damsgrad.envs
from sb3_damsgrad.envs import TASKS, PhaseSchedule, RewardScaleSchedule, task_schedule

pytest.importorskip("pybullet_envs_gymnasium")

SCALE_ID = "InvertedPendulumSwingupRewardScaleBulletEnv-v0"
MASS_ID = "InvertedPendulumSwingupPoleMassBulletEnv-v0"
GRAVITY_ID = "InvertedPendulumSwingupGravityBulletEnv-v0"


def run(env: gym.Env, steps: int, seed: int = 0) -> list[tuple[float, bool, dict[str, Any]]]:
    """``steps`` random steps (resetting at episode ends): each step's reward, episode end and info."""
    env.reset(seed=seed)
    env.action_space.seed(seed)
    out = []
    for _ in range(steps):
        _, reward, terminated, truncated, info = env.step(env.action_space.sample())
        out.append((float(reward), terminated or truncated, info))
        if terminated or truncated:
            env.reset()
    return out


def test_registered_on_import() -> None:
    for env_id in TASKS:
        assert env_id in gym.registry
    sb3_damsgrad.envs.register_envs()  # a second call is harmless


def test_reward_scale_switch_points_against_info() -> None:
    env = gym.make(SCALE_ID, phase_steps=7, scales=(1.0, 10.0, 0.1, 1.0))
    steps = run(env, 40)
    for k, (reward, _, info) in enumerate(steps, start=1):
        assert info["env_step"] == k
        phase = min((k - 1) // 7, 3)
        assert info["phase"] == phase
        assert info["reward_scale"] == (1.0, 10.0, 0.1, 1.0)[phase]
        assert reward == pytest.approx(info["original_reward"] * info["reward_scale"], rel=1e-12)
    # the first step of each phase is step k * 7 + 1
    firsts = [k for k, (_, _, info) in enumerate(steps, start=1) if k > 1 and info["phase"] != steps[k - 2][2]["phase"]]
    assert firsts == [8, 15, 22]
    assert task_schedule(SCALE_ID, {"phase_steps": 7}).switch_steps(n_envs=8) == [56, 112, 168]


def test_original_return_is_in_the_task_units() -> None:
    # the time limit (inside, as in the registered tasks) ends an episode at 30 steps, across the switch at step 10
    env = RewardScaleSchedule(gym.make("InvertedPendulumSwingupBulletEnv-v0", max_episode_steps=30), 10, (1.0, 100.0))
    env.reset(seed=1)
    seen, originals = 0.0, 0.0
    for _ in range(30):
        _, reward, terminated, truncated, info = env.step(env.action_space.sample())
        seen += float(reward)
        originals += info["original_reward"]
    assert truncated and not terminated
    assert info["original_return"] == pytest.approx(originals)
    assert abs(seen) > 50 * abs(originals)  # 20 of its 30 rewards were scaled by 100
    # a step within the episode carries no return
    env.reset()
    assert "original_return" not in env.step(env.action_space.sample())[4]


def test_unscaled_task_gives_the_same_rewards() -> None:
    fixed = run(gym.make("InvertedPendulumSwingupFixedBulletEnv-v0", phase_steps=5), 25, seed=3)
    base = run(gym.make("InvertedPendulumSwingupBulletEnv-v0"), 25, seed=3)
    assert [r for r, _, _ in fixed] == [r for r, _, _ in base]
    assert [info["phase"] for _, _, info in fixed] == [min(k // 5, 3) for k in range(25)]


@pytest.mark.parametrize("env_id, quantity", [(MASS_ID, "pole_mass"), (GRAVITY_ID, "gravity")])
def test_dynamics_change_in_pybullet(env_id: str, quantity: str) -> None:
    factors = (1.0, 3.0, 0.5)
    env = gym.make(env_id, phase_steps=4, factors=factors)
    wrapper = env.env
    while not hasattr(wrapper, "current_value"):
        wrapper = wrapper.env
    env.reset(seed=0)
    base = wrapper.current_value()
    for k in range(1, 15):
        info = env.step(env.action_space.sample())[4]
        phase = min((k - 1) // 4, 2)
        assert info["phase"] == phase
        # what pybullet itself holds now, read back through its API
        assert wrapper.current_value() == pytest.approx(base * factors[phase], rel=1e-9)
        assert info[quantity] == pytest.approx(base * factors[phase], rel=1e-9)
    env.reset()  # the task's reset keeps the phase's value
    assert wrapper.current_value() == pytest.approx(base * factors[2], rel=1e-9)
    if quantity == "pole_mass":
        client, (body, link) = wrapper._client(), wrapper._pole()
        inertia = np.array(client.getDynamicsInfo(body, link)[2])
        assert inertia == pytest.approx(np.array(wrapper._base[1]) * factors[2])


def test_heavier_pole_changes_the_trajectory() -> None:
    # the same actions from the same state, with the pole twice as heavy from step 4 on
    actions = [np.array([0.8], dtype=np.float32)] * 12
    traces = []
    for factors in ((1.0, 1.0), (1.0, 2.0)):
        env = gym.make(MASS_ID, phase_steps=4, factors=factors)
        obs, _ = env.reset(seed=5)
        trace = [obs]
        for action in actions:
            obs, *_ = env.step(action)
            trace.append(obs)
        traces.append(np.array(trace))
    assert np.array_equal(traces[0][:5], traces[1][:5])
    assert not np.allclose(traces[0][6:], traces[1][6:])


def test_evaluation_copy_follows_training_and_reports_own_units() -> None:
    clock = "test-evaluation-clock"
    train = gym.make(SCALE_ID, phase_steps=3, clock=clock)
    evaluation = gym.make(SCALE_ID, phase_steps=3, clock=clock, evaluation=True)
    _, info = evaluation.reset(seed=0)
    assert info["phase"] == 0
    run(train, 7)  # 7 steps: phase 2 from step 7 on
    _, info = evaluation.reset(seed=0)
    assert info["phase"] == 2 and info["env_step"] == 7
    _, reward, _, _, info = evaluation.step(evaluation.action_space.sample())
    assert info["reward_scale"] == 1.0 and reward == info["original_reward"]
    assert info["env_step"] == 7  # evaluation steps count nothing


def test_evaluation_without_training_copy_is_refused() -> None:
    env = gym.make(SCALE_ID, phase_steps=3, clock="no-training-copy", evaluation=True)
    with pytest.raises(RuntimeError, match="evaluation=True: no training copy"):
        env.reset(seed=0)


def test_unknown_env_kwargs_refused_by_name() -> None:
    with pytest.raises(ValueError, match=r"takes no env kwargs \['scale'\]; it takes \['phase_steps', 'scales'"):
        gym.make(SCALE_ID, scale=(1.0, 2.0))
    with pytest.raises(ValueError, match=r"\['quantity_'\]"):
        task_schedule(MASS_ID, {"quantity_": "gravity"})


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(phase_steps=0), "phase_steps=0 must be an integer >= 1"),
        (dict(phase_steps=2.5), "phase_steps=2.5"),
        (dict(scales=()), "scales=()"),
        (dict(scales=(1.0, -1.0)), "each must be a finite number > 0, not -1.0"),
        (dict(scales=(1.0, float("nan"))), "not nan"),
        (dict(evaluation="yes"), "evaluation='yes'"),
    ],
)
def test_bad_schedules_refused(kwargs: dict[str, Any], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        gym.make(SCALE_ID, **kwargs)


def test_bad_quantity_refused() -> None:
    with pytest.raises(ValueError, match=r"quantity='length' must be one of \['pole_mass', 'gravity'\]"):
        gym.make(MASS_ID, quantity="length")


def test_schedule_that_does_not_fit_the_run_is_refused() -> None:
    schedule = PhaseSchedule(12_500, (1.0, 10.0, 0.1, 1.0))
    schedule.check_fits(400_000, n_envs=8)
    with pytest.raises(ValueError, match=r"phase_steps=12500 does not fit a run of 300000 steps: .* need 400000"):
        schedule.check_fits(300_000, n_envs=8)


def test_copies_not_claimed_for_training_follow_the_claimed_ones() -> None:
    clock = "test-claim-clock"
    train = gym.make(SCALE_ID, phase_steps=3, clock=clock)
    other = gym.make(SCALE_ID, phase_steps=3, clock=clock)  # e.g. an EvalCallback's, made from the same id
    run(other, 2)  # before any claim, every copy counts its own steps
    assert other.get_wrapper_attr("steps") == 2
    train.get_wrapper_attr("claim_training")()
    run(train, 7)
    _, info = other.reset(seed=0)
    assert info["phase"] == 2 and info["env_step"] == 7
    _, reward, _, _, info = other.step(other.action_space.sample())
    assert info["reward_scale"] == 1.0 and reward == info["original_reward"] and other.get_wrapper_attr("steps") == 2
    evaluation = gym.make(SCALE_ID, phase_steps=3, clock=clock, evaluation=True)
    with pytest.raises(RuntimeError, match="cannot be claimed for training"):
        evaluation.get_wrapper_attr("claim_training")()
