"""PASS / FAIL lines of the benchmark scripts' targets, with how sure each one is.

A target is met or missed by the median of the per-round ratios; a 95% bootstrap CI of that median
over the rounds says whether the rounds can tell the median from the limit at all.
"""

from __future__ import annotations

import statistics
from collections.abc import Sequence

import numpy as np


def median_ci(values: Sequence[float], reps: int = 2000, seed: int = 0) -> tuple[float, float]:
    """The 95% percentile-bootstrap CI of the median of ``values``.

    :param values: e.g. the per-round ratios
    :param reps: bootstrap resamples
    :param seed: seed of the resampling
    :return: the CI's low and high ends
    """
    data = np.asarray(values, dtype=float)
    rng = np.random.default_rng(seed)
    medians = np.median(data[rng.integers(0, len(data), size=(reps, len(data)))], axis=1)
    low, high = np.percentile(medians, [2.5, 97.5])
    return float(low), float(high)


def verdict(what: str, ratios: Sequence[float], limit: float, *, at_most: bool) -> str:
    """One target's line: PASS or FAIL by the median ratio, its bootstrap CI, and whether the CI holds the limit.

    :param what: the target, e.g. ``"DAmsGrad default <= 1.25x torch AMSGrad fused at mlp-10M"``
    :param ratios: the per-round ratios
    :param limit: the target ratio
    :param at_most: the ratio must be at most ``limit`` (step times), else at least (throughput)
    :return: the line
    """
    ratio = statistics.median(ratios)
    met = ratio <= limit if at_most else ratio >= limit
    low, high = median_ci(ratios)
    sure = "" if not low <= limit <= high else ", which holds the limit: within the noise of these rounds"
    ci = f"95% CI of the median over {len(ratios)} rounds {low:.3f}-{high:.3f}{sure}"
    return f"{'PASS' if met else 'FAIL'} {what}: {ratio:.3f}x ({ci})"
