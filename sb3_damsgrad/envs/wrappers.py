"""Non-stationary tasks as gymnasium wrappers: a reward-scale schedule, and a dynamics schedule that
changes a PyBullet task's pole mass or gravity through pybullet's own API.

Each copy counts its own steps; ``info`` of every step holds ``phase`` (0, 1, ...) and ``env_step``
(this copy's steps so far, this one included), so each switch can be checked against ``info``: the
step with ``env_step == k * phase_steps + 1`` is the first of phase ``k``. At an episode's end
``info["original_return"]`` is its return in the task's own units (SB3's ``Monitor`` records it
with ``info_keywords=("original_return",)``).

An evaluation copy counts no steps of its own: it follows the training copies of the same
``clock`` in its process (rl_zoo3 builds both there), takes their phase at each reset, and reports
rewards in the task's own units, so that an evaluation scores the current task in one unit
throughout. A copy is one when made with ``evaluation=True`` (rl_zoo3's ``--eval-env-kwargs
evaluation:True``), or when the agent's own copies were claimed as the training ones
(:meth:`ScheduledWrapper.claim_training`, which :class:`~sb3_damsgrad.sb3.peers.PhaseLogCallback`
calls when training starts) and it is not among them: then rl_zoo3's or SB3's ``EvalCallback``
scores each task as it is at the time.
"""

from __future__ import annotations

import weakref
from collections.abc import Sequence
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np

from sb3_damsgrad.envs.schedule import PhaseSchedule

__all__ = ["DYNAMICS_QUANTITIES", "DynamicsSchedule", "RewardScaleSchedule", "ScheduledWrapper"]

#: the training copies of each clock in this process, which evaluation copies follow
_TRAINING_COPIES: dict[str, weakref.WeakSet[ScheduledWrapper]] = {}
#: the copies claimed as an agent's training copies, by clock
_CLAIMED: dict[str, weakref.WeakSet[ScheduledWrapper]] = {}


class ScheduledWrapper(gym.Wrapper):
    """What both schedules share: the step count, the phase, the evaluation copy's clock, ``info``.

    :param env: the environment
    :param schedule: the phases
    :param evaluation: follow the training copies of ``clock`` instead of counting steps
    :param clock: the name that pairs evaluation copies with training copies (default: the
        wrapper's class and the wrapped env's id)
    """

    def __init__(self, env: gym.Env, schedule: PhaseSchedule, evaluation: bool = False, clock: str | None = None) -> None:
        super().__init__(env)
        if not isinstance(evaluation, (bool, np.bool_)):
            raise ValueError(f"evaluation={evaluation!r} must be True or False")
        if clock is not None and not isinstance(clock, str):
            raise ValueError(f"clock={clock!r} must be a string")
        self.schedule = schedule
        self.evaluation = bool(evaluation)
        spec_id = env.spec.id if env.spec is not None else type(env.unwrapped).__name__
        self.clock = clock if clock is not None else f"{type(self).__name__}:{spec_id}"
        self.steps = 0  # this copy's steps (a training copy's; an evaluation copy's stays 0)
        self.phase = 0
        self._episode_return = 0.0
        if not self.evaluation:
            _TRAINING_COPIES.setdefault(self.clock, weakref.WeakSet()).add(self)

    def claim_training(self) -> None:
        """Mark this copy as one an agent trains on: the copies of its clock that are not claimed
        then act as evaluation copies."""
        if self.evaluation:
            raise RuntimeError(f"an evaluation copy (evaluation=True) of clock={self.clock!r} cannot be claimed for training")
        _CLAIMED.setdefault(self.clock, weakref.WeakSet()).add(self)

    @property
    def following(self) -> bool:
        """Whether this copy is an evaluation copy: made as one, or not among the claimed training copies."""
        claimed = _CLAIMED.get(self.clock)
        return self.evaluation or (claimed is not None and len(claimed) > 0 and self not in claimed)

    def training_steps(self) -> int:
        """The steps of the training copies this copy follows (this copy's own, for a training copy).

        :raises RuntimeError: for an evaluation copy with no training copy of its clock in this process
        """
        if not self.following:
            return self.steps
        claimed = _CLAIMED.get(self.clock)
        copies = list(claimed if claimed else _TRAINING_COPIES.get(self.clock, ()))
        if not copies:
            raise RuntimeError(
                f"evaluation=True: no training copy of clock={self.clock!r} in this process to follow; make the "
                "training env in the same process (rl_zoo3's default vec env), or give the same clock to both"
            )
        return max(copy.steps for copy in copies)

    def _enter_phase(self, phase: int) -> None:
        """Make the task that of ``phase`` (the dynamics schedule sets pybullet's values here)."""
        self.phase = phase

    def _phase_info(self, info: dict[str, Any]) -> dict[str, Any]:
        info["phase"] = self.phase
        info["env_step"] = self.training_steps()
        return info

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        observation, info = self.env.reset(seed=seed, options=options)
        self._episode_return = 0.0
        self._enter_phase(self.schedule.phase(self.training_steps()))
        return observation, self._phase_info(dict(info))

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        if not self.following:
            phase = self.schedule.phase(self.steps)
            if phase != self.phase:
                self._enter_phase(phase)  # before the step: the step is the new phase's first
            self.steps += 1
        observation, reward, terminated, truncated, info = self.env.step(action)
        info = self._phase_info(dict(info))
        self._episode_return += float(reward)
        if terminated or truncated:
            info["original_return"] = self._episode_return
        return observation, self._reward(float(reward), info), terminated, truncated, info

    def _reward(self, reward: float, info: dict[str, Any]) -> float:
        """The reward the agent sees, given the task's own (and ``info``, to record what was done)."""
        return reward


class RewardScaleSchedule(ScheduledWrapper):
    """Multiply the reward by ``scales[k]`` in phase ``k``: the change in the gradients' scale that
    d-AmsGrad's ``beta3`` is meant to follow. ``info`` adds ``reward_scale`` and ``original_reward``.

    :param env: the environment
    :param phase_steps: steps of this copy per phase
    :param scales: the reward scale of each phase (> 0)
    :param evaluation: an evaluation copy: it reports the task's own rewards (see the module)
    :param clock: the name that pairs evaluation copies with training copies
    """

    def __init__(
        self,
        env: gym.Env,
        phase_steps: int,
        scales: Sequence[float] = (1.0, 10.0, 0.1, 1.0),
        evaluation: bool = False,
        clock: str | None = None,
    ) -> None:
        super().__init__(env, PhaseSchedule(phase_steps, tuple(scales), "scales"), evaluation, clock)

    def _reward(self, reward: float, info: dict[str, Any]) -> float:
        scale = 1.0 if self.following else self.schedule.values[self.phase]
        info["reward_scale"] = scale
        info["original_reward"] = reward
        return reward * scale


#: what :class:`DynamicsSchedule` can change
DYNAMICS_QUANTITIES = ("pole_mass", "gravity")


class DynamicsSchedule(ScheduledWrapper):
    """Multiply a PyBullet task's pole mass (with its inertia) or its gravity by ``factors[k]`` in phase
    ``k``, through pybullet's ``changeDynamics`` / ``setGravity`` on the env's own client. The value is
    set again after every reset, so it holds whatever the task resets. ``info[quantity]`` is the value set.

    :param env: a PyBullet task (``pybullet_envs_gymnasium``); the pole mass needs a part named ``pole``
    :param phase_steps: steps of this copy per phase
    :param factors: the factor of each phase (> 0) on the task's own value
    :param quantity: ``"pole_mass"`` or ``"gravity"``
    :param evaluation: an evaluation copy: it takes the training copies' phase at each reset
    :param clock: the name that pairs evaluation copies with training copies
    """

    def __init__(
        self,
        env: gym.Env,
        phase_steps: int,
        factors: Sequence[float] = (1.0, 2.0, 0.5, 1.0),
        quantity: str = "pole_mass",
        evaluation: bool = False,
        clock: str | None = None,
    ) -> None:
        if quantity not in DYNAMICS_QUANTITIES:
            raise ValueError(f"quantity={quantity!r} must be one of {list(DYNAMICS_QUANTITIES)}")
        self.quantity = quantity
        self._base: tuple[float, tuple[float, ...]] | None = None  # the task's own value (and the pole's inertia)
        super().__init__(env, PhaseSchedule(phase_steps, tuple(factors), "factors"), evaluation, clock)

    def _client(self) -> Any:
        client = getattr(self.env.unwrapped, "_p", None)
        if client is None or not hasattr(client, "changeDynamics"):
            raise RuntimeError(
                f"DynamicsSchedule needs a PyBullet task with its client in unwrapped._p; {self.env.unwrapped!r} has none"
            )
        return client

    def _pole(self) -> tuple[int, int]:
        parts = getattr(getattr(self.env.unwrapped, "robot", None), "parts", {})
        if "pole" not in parts:
            raise RuntimeError(f"quantity='pole_mass' needs a robot part named 'pole'; {self.env.unwrapped!r} has none")
        pole = parts["pole"]
        return pole.bodies[pole.bodyIndex], pole.bodyPartIndex

    def current_value(self) -> float:
        """The quantity as pybullet holds it now (the pole's mass, or gravity along z)."""
        client = self._client()
        if self.quantity == "pole_mass":
            return float(client.getDynamicsInfo(*self._pole())[0])
        return float(client.getPhysicsEngineParameters()["gravityAccelerationZ"])

    def _enter_phase(self, phase: int) -> None:
        super()._enter_phase(phase)
        client = self._client()
        if self._base is None:
            inertia = tuple(client.getDynamicsInfo(*self._pole())[2]) if self.quantity == "pole_mass" else ()
            self._base = (self.current_value(), inertia)
        factor = self.schedule.values[phase]
        base, inertia = self._base
        if self.quantity == "pole_mass":
            body, link = self._pole()
            client.changeDynamics(body, link, mass=base * factor, localInertiaDiagonal=[i * factor for i in inertia])
        else:
            client.setGravity(0.0, 0.0, base * factor)

    def _phase_info(self, info: dict[str, Any]) -> dict[str, Any]:
        info = super()._phase_info(info)
        if self._base is not None:
            info[self.quantity] = self._base[0] * self.schedule.values[self.phase]
        return info
