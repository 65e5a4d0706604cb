"""Run a Python script with every Stable-Baselines3 ``learn()`` cut to at most N environment steps.

``python short_learn.py N script.py [args...]``: the documentation's snippets train for as long as a
user would; their tests run them as written, only shorter.
"""

from __future__ import annotations

import runpy
import sys
from typing import Any

from stable_baselines3.common.base_class import BaseAlgorithm


def shorten_learn(limit: int) -> None:
    """Make every ``learn(total_timesteps, ...)`` train for ``min(total_timesteps, limit)`` steps.

    :param limit: the most environment steps one ``learn()`` call takes
    """
    setup_learn = BaseAlgorithm._setup_learn

    def short_setup_learn(self: BaseAlgorithm, total_timesteps: int, *args: Any, **kwargs: Any) -> Any:
        return setup_learn(self, min(int(total_timesteps), limit), *args, **kwargs)

    BaseAlgorithm._setup_learn = short_setup_learn  # type: ignore[method-assign]


def main() -> None:
    limit, script, *args = sys.argv[1:]
    shorten_learn(int(limit))
    sys.argv = [script, *args]
    runpy.run_path(script, run_name="__main__")


if __name__ == "__main__":
    main()
