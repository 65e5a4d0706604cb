"""SBX glue: the optimizer states of an SBX agent, its entropy optimizer swapped, and the replacement-rate callback.

SBX agents hold flax ``TrainState`` objects (``policy.actor_state``, ``policy.qf_state``, ...,
``ent_coef_state`` on the agent for SAC, TQC and CrossQ) whose ``opt_state`` holds the
:class:`~sb3_damsgrad.optax.ScaleByDAmsGradState` of a preset passed as ``optimizer_class``. They are
saved and loaded with the agent, so a loaded agent continues with the optimizers it was saved with.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Any

import jax
import optax
from stable_baselines3.common.callbacks import BaseCallback

from sb3_damsgrad.optax.alias import preset
from sb3_damsgrad.optax.replacements import (
    ReplacementReading,
    damsgrad_states,
    replacement_counts,
    replacements_between,
)

__all__ = ["VmaxReplacementCallback", "agent_train_states", "swap_entropy_optimizer"]

#: the policy attributes of SBX agents that hold a TrainState
_POLICY_STATES = ("actor_state", "qf_state", "qf1_state", "qf2_state", "vf_state")


def _label(attribute: str, actor_critic: bool) -> str:
    """The torch callback's label for an SBX state: ``actor``, ``critic``, ``ent_coef``, or ``policy``
    where SB3's agent has one optimizer (PPO, DQN)."""
    if attribute == "ent_coef_state":
        return "ent_coef"
    if not actor_critic:
        return "policy"
    return "actor" if attribute == "actor_state" else "critic"


def agent_train_states(model: Any) -> dict[str, list[tuple[Any, str]]]:
    """An SBX agent's TrainStates by the labels of :class:`sb3_damsgrad.VmaxReplacementCallback`, each as
    ``(owner, attribute)``: ``actor`` / ``critic`` (TQC's two critics together) / ``ent_coef`` for SAC, TQC,
    CrossQ and TD3; ``policy`` for PPO (actor and value function together, as SB3's one optimizer) and DQN.

    :param model: an SBX agent
    """
    policy = getattr(model, "policy", None)
    # an on-policy agent (a value function) and DQN (no actor) have one optimizer in SB3
    actor_critic = hasattr(policy, "actor_state") and not hasattr(policy, "vf_state")
    found: dict[str, list[tuple[Any, str]]] = {}
    owners = [(policy, name) for name in _POLICY_STATES] + [(model, "ent_coef_state")]
    for owner, name in owners:
        state = getattr(owner, name, None)
        if state is not None and hasattr(state, "opt_state"):
            found.setdefault(_label(name, actor_critic), []).append((owner, name))
    return found


def swap_entropy_optimizer(
    model: Any, optimizer_class: Callable[..., optax.GradientTransformation] | str = "td-amsgrad", **optimizer_kwargs: Any
) -> None:
    """Give an SBX SAC / TQC / CrossQ the optimizer ``optimizer_class`` for its entropy coefficient, which
    SBX hard-codes as ``optax.adam(learning_rate=lr_schedule(1))``. The coefficient keeps its value and
    its optimizer starts afresh, wrapped in ``optax.inject_hyperparams`` as SBX wraps the others. Call it
    after building the agent and before ``learn``; a saved agent keeps the swapped optimizer.

    :param model: an SBX agent that learns its entropy coefficient
    :param optimizer_class: an optax optimizer factory (a preset of :mod:`sb3_damsgrad.optax`) or a preset name
    :param optimizer_kwargs: its hyperparameters; ``learning_rate`` defaults to the agent's initial one
    :raises ValueError: if the agent has no entropy optimizer, or naming an invalid hyperparameter
    """
    state = getattr(model, "ent_coef_state", None)
    if state is None or not hasattr(state, "opt_state"):
        raise ValueError(f"{type(model).__name__} has no entropy-coefficient optimizer (ent_coef_state) to swap")
    factory = preset(optimizer_class) if isinstance(optimizer_class, str) else optimizer_class
    optimizer_kwargs.setdefault("learning_rate", model.lr_schedule(1))
    factory(**optimizer_kwargs)  # the checks, raised here, before anything changes
    tx = optax.inject_hyperparams(factory)(**optimizer_kwargs)
    model.ent_coef_state = type(state).create(apply_fn=state.apply_fn, params=state.params, tx=tx)


class VmaxReplacementCallback(BaseCallback):
    """Record the v_max replacement rate of every d-AmsGrad optimizer of an SBX agent into SB3's logger,
    under the keys of the torch callback (:class:`sb3_damsgrad.VmaxReplacementCallback`):
    ``damsgrad/<label>_replacement_rate`` with the labels of :func:`agent_train_states`.

    The rate is the fraction of elements whose ``v_max`` was replaced by ``v`` over the optimizer steps
    counted (every ``track_every``-th, as the optimizer was built) since the logger last wrote the key
    out. The counts are part of the optimizer state, updated inside the jitted step; the callback reads
    them every ``log_freq`` environment steps (a copy of a few scalars to the host) and when training ends.
    The optimizers count only when built with ``track_replacements=True`` (off by default, as in torch,
    where the torch callback turns it on; an optax state's layout is fixed when it is built): where a
    d-AmsGrad optimizer does not count, or none does, the callback warns when training starts.

    :param log_freq: record every this many environment steps
    :param verbose: 1 prints the optimizers found when training starts
    """

    def __init__(self, log_freq: int = 1000, verbose: int = 0) -> None:
        super().__init__(verbose)
        if not isinstance(log_freq, int) or isinstance(log_freq, bool) or log_freq < 1:
            raise ValueError(f"Invalid log_freq={log_freq!r}: it must be an integer >= 1")
        self.log_freq = log_freq
        self._readings: dict[tuple[str, int], ReplacementReading] = {}
        self._undumped: dict[str, tuple[int, int]] = {}
        self._last_record = 0

    def _read(self) -> dict[str, list[tuple[tuple[str, int], ReplacementReading]]]:
        readings: dict[str, list[tuple[tuple[str, int], ReplacementReading]]] = {}
        for label, places in agent_train_states(self.model).items():
            for owner, name in places:
                for index, reading in enumerate(replacement_counts(getattr(owner, name).opt_state)):
                    readings.setdefault(label, []).append(((name, index), reading))
        return readings

    def _uncounted(self) -> set[str]:
        """The labels with a d-AmsGrad optimizer state built without ``track_replacements=True``."""
        return {
            label
            for label, places in agent_train_states(self.model).items()
            for owner, name in places
            if any(not jax.tree.leaves(node.replaced) for node in damsgrad_states(getattr(owner, name).opt_state))
        }

    def _on_training_start(self) -> None:
        found = self._read()
        self._readings = {key: reading for readings in found.values() for key, reading in readings}
        self._undumped = {}
        self._last_record = self.num_timesteps
        uncounted = sorted(label for label in self._uncounted() if label not in found)
        if uncounted or not found:
            which = f"the d-AmsGrad optimizers of {uncounted} do" if uncounted else "no optimizer of this agent does"
            warnings.warn(
                f"VmaxReplacementCallback: {which} not count v_max replacements, so no rate is logged for them; build "
                "them with optimizer_kwargs=dict(track_replacements=True) (the entropy coefficient's: "
                "swap_entropy_optimizer(model, ..., track_replacements=True))",
                stacklevel=2,
            )
        if self.verbose >= 1:
            print(f"VmaxReplacementCallback: tracking {sorted(found) or 'no counting d-AmsGrad optimizer'}")

    def _on_step(self) -> bool:
        if self.num_timesteps - self._last_record >= self.log_freq:
            self.record()
        return True

    def _on_training_end(self) -> None:
        self.record()
        if any(key.startswith("damsgrad/") for key in self.logger.name_to_value):
            self.logger.dump(self.num_timesteps)

    def record(self) -> None:
        """Record each label's rate over the steps counted since the logger last wrote its key."""
        self._last_record = self.num_timesteps
        for label, found in self._read().items():
            replaced = total = 0
            for key, reading in found:
                more_replaced, more_total = replacements_between(self._readings.get(key), reading)
                replaced, total = replaced + more_replaced, total + more_total
                self._readings[key] = reading
            name = f"damsgrad/{label}_replacement_rate"
            if name in self.logger.name_to_value:  # recorded since the last dump: this record covers both
                earlier_replaced, earlier_total = self._undumped.get(name, (0, 0))
                replaced, total = replaced + earlier_replaced, total + earlier_total
            self._undumped[name] = (replaced, total)
            if total:
                self.logger.record(name, replaced / total)
