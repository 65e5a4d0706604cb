"""Non-stationary PyBullet pendulum tasks, registered with gymnasium on import.

``rl_zoo3 train --gym-packages sb3_damsgrad.envs --env InvertedPendulumSwingupRewardScaleBulletEnv-v0``,
or ``import sb3_damsgrad.envs`` then ``gymnasium.make(...)``. The wrappers need only gymnasium and
numpy; the PyBullet tasks (``pybullet_envs_gymnasium``, in the ``[zoo]`` extra) are imported when a task is made.
"""

from sb3_damsgrad.envs.registration import TASKS, base_env_id, make_task, monitor_keywords, register_envs, task_schedule
from sb3_damsgrad.envs.schedule import PhaseSchedule
from sb3_damsgrad.envs.wrappers import DYNAMICS_QUANTITIES, DynamicsSchedule, RewardScaleSchedule, ScheduledWrapper

__all__ = [
    "DYNAMICS_QUANTITIES",
    "TASKS",
    "DynamicsSchedule",
    "PhaseSchedule",
    "RewardScaleSchedule",
    "ScheduledWrapper",
    "base_env_id",
    "make_task",
    "monitor_keywords",
    "register_envs",
    "task_schedule",
]

register_envs()
