"""The statistics of the experiments' reports: rliable's bootstrap CIs, the probability of
improvement, and differences paired by seed."""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Any

import numpy as np
import pandas as pd

__all__ = ["improvements", "interval_estimates", "paired_differences"]


def interval_estimates(score_dict: dict[str, Any], func: Callable[..., np.ndarray], reps: int, seed: int) -> Any:
    """rliable's point estimates and 95% stratified-bootstrap CIs of ``func`` for each entry of ``score_dict``.

    :param score_dict: name -> scores of shape ``(runs, tasks)`` (or a pair of them, for ``func``
        such as rliable's ``probability_of_improvement``)
    :param func: the aggregate, from scores to a vector of estimates
    :param reps: bootstrap replications
    :param seed: seed of the bootstrap
    :return: ``(points, intervals)``, dictionaries keyed like ``score_dict``
    """
    from rliable import library as rly

    # rliable 1.2 draws its resampling indices from numpy's global RNG and leaves ``random_state``
    # unused there: seeding the global one (and restoring it after) is what makes the CIs reproducible.
    # Each entry is resampled from the seed itself, so that its CI depends neither on the other
    # entries nor on their order (one stream through all of them would).
    global_state = np.random.get_state()
    points: dict[str, Any] = {}
    intervals: dict[str, Any] = {}
    try:
        for name, scores in score_dict.items():
            np.random.seed(seed)
            with warnings.catch_warnings():  # arch's, about the random_state rliable passes on
                warnings.filterwarnings("ignore", "random_state is deprecated", FutureWarning)
                point, interval = rly.get_interval_estimates(
                    {name: scores}, func, reps=reps, random_state=np.random.RandomState(seed)
                )
            points.update(point)
            intervals.update(interval)
        return points, intervals
    finally:
        np.random.set_state(global_state)


def improvements(scores: dict[str, pd.Series], proposal: str, reps: int, seed: int) -> list[tuple[str, float, float, float]]:
    """P(``proposal``'s score > each other variant's), with 95% bootstrap CIs (rliable).

    :param scores: variant -> the score of each of its runs, indexed by the run's seed (rliable
        resamples each side on its own; the runs go in seed order, so that the CIs do not depend on
        the order of the rows)
    :param proposal: the variant compared with the others
    :param reps: bootstrap replications
    :param seed: seed of the bootstrap
    :return: ``(other variant, probability, ci_low, ci_high)`` per other variant; none without ``proposal``
    """
    from rliable import metrics

    if proposal not in scores or len(scores) < 2:
        return []
    arrays = {v: s.sort_index().to_numpy(dtype=float)[:, None] for v, s in scores.items()}
    pairs = {f"{proposal},{v}": (arrays[proposal], a) for v, a in arrays.items() if v != proposal}
    points, intervals = interval_estimates(pairs, metrics.probability_of_improvement, reps, seed)
    rows = []
    for pair, point in points.items():
        low, high = np.asarray(intervals[pair]).ravel()
        rows.append((pair.split(",", 1)[1], float(np.asarray(point).ravel()[0]), float(low), float(high)))
    return rows


def paired_differences(
    scores: dict[str, pd.Series], proposal: str, reps: int, seed: int
) -> list[tuple[str, float, float, float, int, int]]:
    """``proposal``'s score minus each other variant's on the same seed: mean and 95% bootstrap CI.

    A seed gives every variant the same initial weights and environment seeds, so the runs come in
    pairs; rliable's probability of improvement resamples the two sides independently and cannot
    see that. Here the per-seed differences are resampled, each seed with its pair. Runs pair by
    their seed, over the seeds both variants have.

    :param scores: variant -> the score of each of its runs, indexed by the run's seed
    :param proposal: the variant compared with the others
    :param reps: bootstrap replications
    :param seed: seed of the bootstrap
    :return: ``(other variant, mean difference, ci_low, ci_high, seeds where proposal is higher,
        seeds)`` per other variant with a seed in common; none without ``proposal``
    """
    if proposal not in scores:
        return []
    differences = {}
    for other, other_scores in scores.items():
        # in seed order, so that the bootstrap's resampled positions do not depend on the rows' order
        common = scores[proposal].index.intersection(other_scores.index).sort_values()
        if other != proposal and len(common):
            differences[other] = (scores[proposal][common] - other_scores[common]).to_numpy(dtype=float)[:, None]
    if not differences:
        return []
    points, intervals = interval_estimates(differences, lambda d: np.array([np.mean(d)]), reps, seed)
    rows = []
    for other, difference in differences.items():
        low, high = np.asarray(intervals[other]).ravel()
        point = float(np.asarray(points[other]).ravel()[0])
        rows.append((other, point, float(low), float(high), int((difference > 0).sum()), len(difference)))
    return rows
