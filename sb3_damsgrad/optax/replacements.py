"""Read the ``v_max`` replacement counts that :func:`~sb3_damsgrad.optax.scale_by_damsgrad` keeps in its state.

The counts live in the optimizer state (one uint32 per leaf, wrapping around), so reading them is one
device-to-host copy of a small vector, outside the jitted step.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import numpy as np

from sb3_damsgrad.optax.transform import ScaleByDAmsGradState

__all__ = ["ReplacementReading", "damsgrad_states", "replacement_counts", "replacement_states", "replacements_between"]


class ReplacementReading(NamedTuple):
    """The counters of one :class:`ScaleByDAmsGradState` at one moment, on the host.

    :param count: the state's step count
    :param counted: the steps it counted replacements on
    :param replaced: per leaf, the wrapping uint32 count of replaced elements
    :param sizes: per leaf, its number of elements
    """

    count: int  # type: ignore[assignment]  # the state's name for it, over tuple.count
    counted: int
    replaced: np.ndarray
    sizes: np.ndarray


def damsgrad_states(opt_state: Any) -> list[ScaleByDAmsGradState]:
    """The :class:`ScaleByDAmsGradState` nodes of an optimizer state, in tree order (inside ``optax.chain``,
    ``optax.inject_hyperparams`` or any other wrapper).

    :param opt_state: an optax optimizer state
    """
    nodes = jax.tree.leaves(opt_state, is_leaf=lambda node: isinstance(node, ScaleByDAmsGradState))
    return [node for node in nodes if isinstance(node, ScaleByDAmsGradState)]


def replacement_states(opt_state: Any) -> list[ScaleByDAmsGradState]:
    """The :class:`ScaleByDAmsGradState` nodes of an optimizer state that count replacements, in tree order.

    :param opt_state: an optax optimizer state
    """
    return [node for node in damsgrad_states(opt_state) if jax.tree.leaves(node.replaced)]  # () where not counting


def replacement_counts(opt_state: Any) -> list[ReplacementReading]:
    """The replacement counters of every counting d-AmsGrad state in ``opt_state``, copied to the host.

    :param opt_state: an optax optimizer state
    """
    readings = []
    for state in replacement_states(opt_state):
        count, counted, replaced = jax.device_get((state.count, state.counted, state.replaced))
        sizes = np.array([leaf.size for leaf in jax.tree.leaves(state.nu)], dtype=np.int64)
        readings.append(ReplacementReading(int(count), int(counted), np.asarray(replaced, dtype=np.uint32), sizes))
    return readings


def replacements_between(earlier: ReplacementReading | None, later: ReplacementReading) -> tuple[int, int]:
    """Elements replaced and elements updated between two readings of the same state.

    Exact while fewer than 2**32 elements of one leaf were replaced in between (the counters wrap).

    :param earlier: the earlier reading, or ``None`` for the state's start
    :param later: the later reading
    :return: ``(replaced, total)``
    """
    if earlier is None or earlier.count > later.count or earlier.sizes.shape != later.sizes.shape:
        earlier = ReplacementReading(0, 0, np.zeros_like(later.replaced), later.sizes)  # a fresh or swapped state
    replaced = int((later.replaced - earlier.replaced).astype(np.int64).sum())  # uint32 differences wrap
    return replaced, (later.counted - earlier.counted) * int(later.sizes.sum())
