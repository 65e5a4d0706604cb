"""The registered non-stationary task ids, and what the RL Zoo needs to know of them.

``import sb3_damsgrad.envs`` registers them (``rl_zoo3 train --gym-packages sb3_damsgrad.envs``).
pybullet is imported only when one of them is made.
"""

from __future__ import annotations

import inspect
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym

from sb3_damsgrad.envs.schedule import PhaseSchedule
from sb3_damsgrad.envs.wrappers import DynamicsSchedule, RewardScaleSchedule, ScheduledWrapper

__all__ = ["TASKS", "Task", "base_env_id", "make_task", "monitor_keywords", "register_envs", "task_schedule"]

#: steps of one copy per phase: with rl_zoo3's PPO (8 copies) a phase is 100,000 environment steps
DEFAULT_PHASE_STEPS = 12_500


@dataclass(frozen=True)
class Task:
    """A registered non-stationary task.

    :param env_id: its id
    :param base_id: the PyBullet task it wraps
    :param wrapper: the schedule's wrapper class
    :param defaults: the wrapper's arguments, as registered (``gymnasium.make``'s kwargs win)
    """

    env_id: str
    base_id: str
    wrapper: type[ScheduledWrapper]
    defaults: dict[str, Any] = field(default_factory=dict)


def _tasks() -> dict[str, Task]:
    tasks = {}
    for robot in ("InvertedPendulum", "InvertedPendulumSwingup"):
        base = f"{robot}BulletEnv-v0"
        steps = {"phase_steps": DEFAULT_PHASE_STEPS}
        for kind, wrapper, extra in (
            ("RewardScale", RewardScaleSchedule, {"scales": (1.0, 10.0, 0.1, 1.0)}),
            # the fixed-task baseline: the same phases, marked in info, with nothing changed
            ("Fixed", RewardScaleSchedule, {"scales": (1.0, 1.0, 1.0, 1.0)}),
            ("PoleMass", DynamicsSchedule, {"factors": (1.0, 2.0, 0.5, 1.0), "quantity": "pole_mass"}),
            ("Gravity", DynamicsSchedule, {"factors": (1.0, 1.5, 0.5, 1.0), "quantity": "gravity"}),
        ):
            env_id = f"{robot}{kind}BulletEnv-v0"
            tasks[env_id] = Task(env_id, base, wrapper, {**steps, **extra})
    return tasks


#: every registered task, by id
TASKS: dict[str, Task] = _tasks()


def _accepted(task: Task) -> list[str]:
    return [name for name in inspect.signature(task.wrapper.__init__).parameters if name not in ("self", "env")]


def make_task(env_id: str, render_mode: str | None = None, **kwargs: Any) -> ScheduledWrapper:
    """Make a registered task: its PyBullet task, wrapped in its schedule (``gymnasium.make``'s entry point).

    :param env_id: the task's id
    :param render_mode: passed to the PyBullet task
    :param kwargs: the wrapper's arguments (e.g. ``phase_steps``, ``scales``, ``evaluation``)
    :raises ValueError: naming any argument the wrapper does not take
    """
    task = TASKS[env_id]
    accepted = _accepted(task)
    unknown = sorted(set(kwargs) - set(accepted))
    if unknown:
        raise ValueError(f"{env_id} takes no env kwargs {unknown}; it takes {accepted}")
    import pybullet_envs_gymnasium  # noqa: F401  (registers the PyBullet tasks)

    base = gym.make(task.base_id, render_mode=render_mode)
    return task.wrapper(base, **{**task.defaults, **kwargs})


def register_envs() -> None:
    """Register every task of :data:`TASKS` with gymnasium (again, harmlessly, on a second call)."""
    for env_id, task in TASKS.items():
        if env_id not in gym.registry:
            # the base task's time limit is inside: the wrapper sees its truncation
            gym.register(env_id, entry_point=f"{__name__}:make_task", kwargs={"env_id": env_id, **task.defaults})


def base_env_id(env_id: str) -> str:
    """The PyBullet task a registered task wraps; any other id unchanged.

    :param env_id: an environment id
    """
    return TASKS[env_id].base_id if env_id in TASKS else env_id


def task_schedule(env_id: str, env_kwargs: dict[str, Any] | None = None) -> PhaseSchedule | None:
    """The schedule a registered task runs with these env kwargs (``None`` for any other id).

    :param env_id: an environment id
    :param env_kwargs: the kwargs it is made with (rl_zoo3's ``--env-kwargs``)
    :raises ValueError: naming any argument the task's wrapper does not take
    """
    if env_id not in TASKS:
        return None
    task = TASKS[env_id]
    kwargs = {**task.defaults, **(env_kwargs or {})}
    unknown = sorted(set(kwargs) - set(_accepted(task)))
    if unknown:
        raise ValueError(f"{env_id} takes no env kwargs {unknown}; it takes {_accepted(task)}")
    name = "scales" if "scales" in kwargs else "factors"
    return PhaseSchedule(kwargs["phase_steps"], tuple(kwargs[name]), name)


def monitor_keywords(env_id: str) -> tuple[str, ...]:
    """What SB3's ``Monitor`` should record of each episode of ``env_id`` (``info_keywords``).

    :param env_id: an environment id
    """
    return ("original_return", "phase") if env_id in TASKS else ()
