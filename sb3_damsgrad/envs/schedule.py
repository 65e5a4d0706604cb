"""A piecewise-constant schedule over an environment copy's own steps: the phases of a non-stationary task."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

__all__ = ["PhaseSchedule"]


@dataclass(frozen=True)
class PhaseSchedule:
    """``values[k]`` holds from step ``k * phase_steps`` (0-based, counting each step this copy takes) to
    the step before ``(k + 1) * phase_steps``; the last value holds to the end of the run.

    :param phase_steps: steps of one environment copy per phase; ``n_envs`` copies stepping together
        switch at ``n_envs * phase_steps`` environment steps of the run
    :param values: the schedule's value in each phase (e.g. reward scales ``(1, 10, 0.1, 1)``)
    :param name: what the values are, for error messages (e.g. ``"scales"``)
    """

    phase_steps: int
    values: tuple[float, ...]
    name: str = "values"

    def __post_init__(self) -> None:
        steps = self.phase_steps
        if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
            raise ValueError(f"phase_steps={steps!r} must be an integer >= 1")
        if isinstance(self.values, (str, bytes)) or not isinstance(self.values, Sequence) or len(self.values) == 0:
            raise ValueError(f"{self.name}={self.values!r} must be a non-empty sequence of numbers")
        values = []
        for value in self.values:
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
                raise ValueError(f"{self.name}={self.values!r}: each must be a finite number > 0, not {value!r}")
            values.append(float(value))
        object.__setattr__(self, "values", tuple(values))

    @property
    def phases(self) -> int:
        """The number of phases."""
        return len(self.values)

    def phase(self, steps_before: int) -> int:
        """The phase of the step that follows ``steps_before`` steps of this copy.

        :param steps_before: the steps this copy took before
        """
        return min(steps_before // self.phase_steps, self.phases - 1)

    def value(self, steps_before: int) -> float:
        """The schedule's value at the step that follows ``steps_before`` steps of this copy.

        :param steps_before: the steps this copy took before
        """
        return self.values[self.phase(steps_before)]

    def switch_steps(self, n_envs: int = 1) -> list[int]:
        """The run's environment steps after which each phase after the first starts.

        :param n_envs: environment copies stepping together (rl_zoo3's ``n_envs``)
        """
        return [k * self.phase_steps * n_envs for k in range(1, self.phases)]

    def check_fits(self, total_steps: int, n_envs: int = 1) -> None:
        """Refuse a run too short for every phase to take its full length.

        :param total_steps: the run's environment steps (rl_zoo3's ``-n``)
        :param n_envs: environment copies stepping together
        :raises ValueError: naming ``phase_steps``, with the steps the run would need
        """
        needed = self.phases * self.phase_steps * n_envs
        if total_steps < needed:
            raise ValueError(
                f"phase_steps={self.phase_steps} does not fit a run of {total_steps} steps: {self.phases} phases of "
                f"{self.phase_steps} steps per copy x {n_envs} copies need {needed} (run >= {needed} steps, or give a "
                f"smaller phase_steps, e.g. {max(1, total_steps // (self.phases * n_envs))})"
            )
