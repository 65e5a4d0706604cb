"""Interleaved rounds of ``model.learn`` calls: the timing the throughput benchmarks share.

Every round runs each contender's ``learn`` once, in an order shuffled afresh each round, so that load
from other processes hits all contenders alike; a contender's ratio to a baseline is the median over
rounds of the ratios *measured in the same round*, on the wall clock and on the process's CPU time.
"""

from __future__ import annotations

import gc
import random
import statistics
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

#: the clocks that fps are measured on: the wall clock (the targets' own) and the process's CPU time
CLOCKS = ("wall", "cpu")


def timed(work: Callable[[], int]) -> dict[str, float]:
    """Run ``work`` with the garbage collector off and give its rate by clock.

    :param work: does the timed work and returns how many units (steps, calls) it did
    :return: units per second, by clock (see :data:`CLOCKS`)
    """
    gc.collect()
    gc.disable()
    try:
        start, start_cpu = time.perf_counter(), time.process_time()
        done = work()
        elapsed, elapsed_cpu = time.perf_counter() - start, time.process_time() - start_cpu
    finally:
        gc.enable()
    return {"wall": done / elapsed, "cpu": done / elapsed_cpu}


def learn(model: Any, callback: Any, steps: int, *, first: bool = False) -> dict[str, float]:
    """One ``model.learn`` call, timed, with the garbage collector off.

    :param model: an SB3 or SBX agent
    :param callback: the callback(s) of the call (``None`` or ``[]``: none)
    :param steps: environment steps to add
    :param first: the first call of this model (resets the step counter and takes ``learning_starts``)
    :return: environment steps per second, by clock (see :data:`CLOCKS`)
    """
    before = 0 if first else model.num_timesteps

    def work() -> int:
        model.learn(steps, callback=callback or None, reset_num_timesteps=first)
        return model.num_timesteps - before

    return timed(work)


@dataclass
class Throughput:
    """Per-round results of every contender.

    :param steps: environment steps per contender per round
    :param fps: per clock (see :data:`CLOCKS`), per contender, its environment steps per second in each round
    :param episodes: per contender, the number of episodes it finished in each round
    """

    steps: int
    fps: dict[str, dict[str, list[float]]] = field(default_factory=dict)
    episodes: dict[str, list[int]] = field(default_factory=dict)

    @property
    def contenders(self) -> list[str]:
        """The contenders' names, in the order they were built."""
        return list(self.episodes)

    @property
    def rounds(self) -> int:
        """Number of rounds run."""
        return len(next(iter(self.episodes.values()), []))

    def add(self, contender: str, fps: dict[str, float], episodes: int) -> None:
        """Record one round of one contender.

        :param contender: the contender's name
        :param fps: its environment steps per second, by clock
        :param episodes: the episodes it finished
        """
        for clock in CLOCKS:
            self.fps.setdefault(clock, {}).setdefault(contender, []).append(fps[clock])
        self.episodes.setdefault(contender, []).append(episodes)

    def median_fps(self, contender: str, clock: str = "wall") -> float:
        """Median over rounds of the environment steps per second.

        :param contender: the contender's name
        :param clock: ``wall`` or ``cpu``
        :return: steps per second
        """
        return statistics.median(self.fps[clock][contender])

    def ratios(self, contender: str, baseline: str, clock: str = "wall") -> list[float]:
        """Per-round ratios of a contender's fps to a baseline's in the same round (above 1: faster).

        :param contender: the contender's name
        :param baseline: the baseline's name
        :param clock: ``wall`` or ``cpu``
        :return: one ratio per round
        """
        return [f / b for f, b in zip(self.fps[clock][contender], self.fps[clock][baseline])]

    def ratio(self, contender: str, baseline: str, clock: str = "wall") -> float:
        """Median over rounds of :meth:`ratios`.

        :param contender: the contender's name
        :param baseline: the baseline's name
        :param clock: ``wall`` or ``cpu``
        :return: the median ratio
        """
        return statistics.median(self.ratios(contender, baseline, clock))


def shuffled_rounds(names: Sequence[str], rounds: int, seed: int) -> list[list[str]]:
    """The order of the contenders in each round, shuffled afresh every round (so that no contender
    always follows the same one, whose leftovers in caches or the allocator would then weigh on it alone).

    :param names: the contenders
    :param rounds: number of rounds
    :param seed: seed of the shuffles
    :return: one order per round
    """
    rng = random.Random(seed)
    orders = []
    for _ in range(rounds):
        order = list(names)
        rng.shuffle(order)
        orders.append(order)
    return orders


def benchmark(
    models: dict[str, Any],
    callbacks: dict[str, Callable[[], Any]],
    *,
    rounds: int,
    steps: int,
    seed: int = 0,
    timed: Callable[[Any, Any, int], dict[str, float]] = learn,
) -> Throughput:
    """Time every contender over interleaved rounds of ``learn`` calls.

    :param models: the warmed-up agents by contender name
    :param callbacks: by contender name, a function giving the callbacks of one ``learn`` call
    :param rounds: number of rounds
    :param steps: environment steps per contender per round
    :param seed: seed of the rounds' order
    :param timed: the timed call, given the model, its callbacks and ``steps``, returning a rate by clock
        (default :func:`learn`)
    :return: the per-round results
    """
    names = list(models)
    # the tables list the contenders in the order they were built, whatever order each round ran them in
    results = Throughput(steps, episodes={name: [] for name in names})
    for index, order in enumerate(shuffled_rounds(names, rounds, seed)):
        fps = {}
        for name in order:
            model = models[name]
            episodes = model._episode_num
            fps[name] = timed(model, callbacks[name](), steps)
            results.add(name, fps[name], model._episode_num - episodes)
        line = ", ".join(f"{name} {fps[name]['wall']:.1f} ({fps[name]['cpu']:.1f})" for name in names)
        print(f"round {index + 1}/{rounds} fps wall (cpu): {line}", flush=True)
    return results
