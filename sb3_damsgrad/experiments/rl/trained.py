"""Forks of a trained agent: the checkpoint every run continues from, checked against ``--algos`` and
the env before any run, and the starting policy's score that the report measures the gains from.

An rl_zoo3 log folder (``logs/<algo>/<env>_<n>/``) holds the final model ``<env>.zip`` and, in
``<env>/``, the ``config.yml`` of its hyperparameters, the ``args.yml`` of its command and, for a
normalized env, ``vecnormalize.pkl``. rl_zoo3's ``-i`` loads that ``vecnormalize.pkl`` (and a
``replay_buffer.pkl`` beside the zip) for each run as it does for ``rl_zoo3 train -i``.
"""

from __future__ import annotations

import inspect
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

__all__ = ["TrainedAgent", "check_agent", "find_trained_agent", "start_scores"]


@dataclass(frozen=True)
class TrainedAgent:
    """A checkpoint to continue from.

    :param model: the model zip
    :param config: rl_zoo3's ``config.yml`` of its hyperparameters, where the log folder has one
    :param algo: the algorithm its ``args.yml`` names, where the log folder has one
    """

    model: Path
    config: Path | None = None
    algo: str | None = None

    def vecnormalize(self, env: str) -> Path | None:
        """The ``VecNormalize`` statistics rl_zoo3 loads with it, where they exist.

        :param env: the env id
        """
        path = self.model.parent / env / "vecnormalize.pkl"
        return path if path.is_file() else None


def find_trained_agent(path: Path, env: str) -> TrainedAgent:
    """The checkpoint ``--trained-agent`` names: a model zip, or an rl_zoo3 log folder holding ``<env>.zip``.

    :param path: the zip or the folder
    :param env: the env id the runs train on
    :raises ValueError: if there is no such zip
    """
    path = path.resolve()
    if path.is_dir():
        model = path / f"{env}.zip"
        if not model.is_file():
            found = sorted(p.name for p in path.glob("*.zip"))
            raise ValueError(f"--trained-agent {path}: no {model.name} in it (it holds {found or 'no zip'}); name the zip")
    elif path.is_file() and path.suffix == ".zip":
        model = path
    else:
        raise ValueError(f"--trained-agent {path}: expected a model zip or an rl_zoo3 log folder")
    params = model.parent / env
    config = params / "config.yml"
    args = params / "args.yml"
    algo = None
    if args.is_file():
        saved = yaml.load(args.read_text(), Loader=yaml.UnsafeLoader)
        algo = dict(saved).get("algo") if saved else None
    return TrainedAgent(model, config if config.is_file() else None, algo)


def _missing_parameters(algo_class: type, data: dict[str, Any]) -> set[str]:
    own = inspect.signature(algo_class).parameters
    skipped = {"policy", "env", "tensorboard_log", "verbose", "seed", "device", "_init_setup_model"}
    return {name for name, p in own.items() if name not in skipped and p.kind is p.POSITIONAL_OR_KEYWORD} - set(data)


def saved_algos(data: dict[str, Any]) -> list[str]:
    """The rl_zoo3 algorithms that could have saved a checkpoint: of those whose policies include its
    policy class, the ones whose constructor arguments it holds most of (A2C and PPO share a policy
    class, and only PPO saves ``n_epochs``, only A2C ``use_rms_prop``).

    :param data: the checkpoint's data (``load_from_zip_file``)
    """
    from rl_zoo3.utils import ALGOS

    policy = data.get("policy_class")
    candidates = [
        name
        for name, algo_class in ALGOS.items()
        if isinstance(policy, type) and any(policy is p for p in getattr(algo_class, "policy_aliases", {}).values())
    ]
    missing = {name: len(_missing_parameters(ALGOS[name], data)) for name in candidates}
    return [name for name in candidates if missing[name] == min(missing.values())]


def check_agent(
    agent: TrainedAgent, algo: str, env: str, hyperparams: dict[str, Any], env_kwargs: dict[str, Any]
) -> list[str]:
    """Refuse a checkpoint saved by another algorithm than ``algo``, or whose observation or action
    space is not the env's; return its optimizers, which the DAmsGrad variants swap.

    :param agent: the checkpoint
    :param algo: the algorithm the runs train (``--algos``)
    :param env: the env id
    :param hyperparams: the hyperparameters the runs train with (for their env wrapper and frame stack)
    :param env_kwargs: the env's keyword arguments
    :raises ValueError: naming what differs
    """
    from rl_zoo3.utils import ALGOS
    from stable_baselines3.common.save_util import load_from_zip_file

    from sb3_damsgrad.sb3.swap import agent_optimizers

    data, _, _ = load_from_zip_file(agent.model, device="cpu", load_data=True)
    data = data or {}
    if agent.algo is not None and agent.algo != algo:
        raise ValueError(f"--trained-agent {agent.model} was trained with --algo {agent.algo}, not {algo} (its args.yml)")
    algos = saved_algos(data)
    if algo not in algos:
        policy = getattr(data.get("policy_class"), "__name__", data.get("policy_class"))
        raise ValueError(
            f"--trained-agent {agent.model} was saved by {' or '.join(algos) or 'another algorithm'} ({policy}), not {algo}"
        )
    vec_env = make_env(env, hyperparams, env_kwargs, seed=0)
    try:
        for kind in ("observation_space", "action_space"):
            theirs, ours = data.get(kind), getattr(vec_env, kind)
            if theirs != ours:
                raise ValueError(
                    f"--trained-agent {agent.model} has the {kind.replace('_', ' ')} {theirs}, not {env}'s {ours}"
                )
        model = ALGOS[algo].load(agent.model, device="cpu")
    finally:
        vec_env.close()
    return list(agent_optimizers(model))


def make_env(env: str, hyperparams: dict[str, Any], env_kwargs: dict[str, Any], seed: int) -> Any:
    """One env as the runs see it: ``env_kwargs``, the hyperparameters' env wrapper and frame stack,
    and SB3's image transpose.

    :param env: the env id
    :param hyperparams: the runs' hyperparameters
    :param env_kwargs: the env's keyword arguments
    :param seed: the env's seed
    """
    from rl_zoo3.utils import get_wrapper_class
    from stable_baselines3.common.base_class import BaseAlgorithm
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecFrameStack

    vec_env = make_vec_env(env, n_envs=1, seed=seed, env_kwargs=env_kwargs, wrapper_class=get_wrapper_class(hyperparams))
    if hyperparams.get("frame_stack"):
        vec_env = VecFrameStack(vec_env, hyperparams["frame_stack"])
    return BaseAlgorithm._wrap_env(vec_env, verbose=0, monitor_wrapper=False)


def start_scores(
    agent: TrainedAgent,
    algo: str,
    env: str,
    seeds: list[int],
    episodes: int,
    hyperparams: dict[str, Any],
    env_kwargs: dict[str, Any],
) -> dict[int, float]:
    """The starting policy's score for each seed: its mean return over ``episodes`` episodes with
    deterministic actions, in an env seeded with the seed (as rl_zoo3's evaluations are made), with
    the checkpoint's ``VecNormalize`` statistics frozen.

    :param agent: the checkpoint
    :param algo: its algorithm
    :param env: the env id
    :param seeds: the runs' seeds
    :param episodes: episodes per evaluation
    :param hyperparams: the runs' hyperparameters
    :param env_kwargs: the env's keyword arguments
    """
    from rl_zoo3.utils import ALGOS
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.vec_env import VecNormalize

    model = ALGOS[algo].load(agent.model, device="cpu")
    scores = {}
    for seed in seeds:
        vec_env = make_env(env, hyperparams, env_kwargs, seed)
        statistics = agent.vecnormalize(env)
        if statistics is not None:
            vec_env = VecNormalize.load(str(statistics), vec_env)
            vec_env.training, vec_env.norm_reward = False, False
        returns, _ = evaluate_policy(model, vec_env, n_eval_episodes=episodes, deterministic=True, return_episode_rewards=True)
        vec_env.close()
        scores[seed] = float(np.mean(returns))
    return scores
