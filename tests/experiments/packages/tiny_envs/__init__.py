"""A user's own package of envs, as ``--gym-packages tiny_envs`` imports it: one tiny reaching task.

``TinyReach-v0``: a point on a line moves by half its action each step and is rewarded by minus its
distance to a target; 16 steps an episode. ``target`` and ``observation_size`` are its env kwargs.
"""

from __future__ import annotations

from typing import Any, ClassVar

import gymnasium
import numpy as np
from gymnasium import spaces


class TinyReach(gymnasium.Env[np.ndarray, np.ndarray]):
    """Move a point to ``target``: observes its position and the target (and zeros up to ``observation_size``).

    :param target: where the point is to go, in [-1, 1]
    :param observation_size: the size of the observation, at least 2
    :param render_mode: ``"rgb_array"`` (SB3's ``make_vec_env`` asks for it) or ``None``
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"]}

    def __init__(self, target: float = 0.5, observation_size: int = 2, render_mode: str | None = None) -> None:
        self.render_mode = render_mode
        self.target = float(target)
        self.observation_space = spaces.Box(-1.0, 1.0, shape=(observation_size,), dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
        self.position = 0.0

    def _observation(self) -> np.ndarray:
        observation = np.zeros(self.observation_space.shape, dtype=np.float32)
        observation[:2] = (self.position, self.target)
        return observation

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self.position = float(self.np_random.uniform(-1.0, 1.0))
        return self._observation(), {}

    def render(self) -> np.ndarray:
        """A 1 x 21 strip, white where the point is."""
        frame = np.zeros((1, 21, 3), dtype=np.uint8)
        frame[0, round((self.position + 1.0) * 10.0)] = 255
        return frame

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        self.position = float(np.clip(self.position + 0.5 * float(np.asarray(action).ravel()[0]), -1.0, 1.0))
        return self._observation(), -abs(self.position - self.target), False, False, {}


gymnasium.register("TinyReach-v0", entry_point=TinyReach, max_episode_steps=16)
