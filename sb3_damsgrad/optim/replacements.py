"""How often d-AmsGrad's ``v_max`` is replaced by ``v_t``: the counters behind ``DAmsGrad.replacement_rate``."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

__all__ = ["ReplacementCount", "ReplacementCounters"]


@dataclass
class ReplacementCount:
    """How often ``v_max`` was replaced by ``v_t`` for one parameter tensor since the last reset.

    :param param: the parameter tensor
    :param group_index: index of its param group
    :param replaced: elements (summed over steps) where ``v_t >= beta3 * v_max_{t-1}``
    :param total: elements (summed over steps) that were updated
    """

    param: Tensor
    group_index: int
    replaced: int
    total: int

    @property
    def rate(self) -> float:
        """Fraction of replaced elements (``nan`` when nothing was counted)."""
        return self.replaced / self.total if self.total else math.nan


class ReplacementCounters:
    """Per parameter: an int64 counter on its device of the elements replaced (the steps add to it
    without a sync), and on the host the number of elements counted."""

    def __init__(self) -> None:
        self.replaced: dict[Tensor, Tensor] = {}
        self.counted: dict[Tensor, int] = {}

    def __bool__(self) -> bool:
        return bool(self.replaced)

    def attach(self, params: list[Tensor]) -> list[Tensor]:
        """The counters of ``params``, made where missing.

        :param params: the parameters a step counts for
        """
        for p in params:
            if p not in self.replaced:
                self.replaced[p] = torch.zeros((), dtype=torch.int64, device=p.device)
                self.counted[p] = 0
        return [self.replaced[p] for p in params]

    def add_counted(self, params: list[Tensor], numels: list[int], steps: int) -> None:
        """Count ``steps`` steps of each of ``params``.

        :param params: parameters with counters
        :param numels: the number of elements each step of each counted
        :param steps: the number of counted steps they took
        """
        for p, n in zip(params, numels):
            self.counted[p] += steps * n

    def counts(self, group_of: dict[Tensor, int], reset: bool) -> list[ReplacementCount]:
        """The counts of every parameter with a counter; syncs once per device.

        :param group_of: each parameter's param group (missing: -1)
        :param reset: zero the counters afterwards
        """
        by_device: dict[torch.device, list[Tensor]] = {}
        for p in self.replaced:
            by_device.setdefault(p.device, []).append(p)
        counts: list[ReplacementCount] = []
        for params in by_device.values():
            values = torch.stack([self.replaced[p] for p in params]).tolist()
            for p, replaced in zip(params, values):
                counts.append(ReplacementCount(p, group_of.get(p, -1), replaced, self.counted[p]))
        if reset:
            for p, counter in self.replaced.items():
                counter.zero_()
                self.counted[p] = 0
        return counts
