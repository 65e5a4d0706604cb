"""The peers a user would weigh against d-AmsGrad on non-stationary tasks, as SB3 callbacks.

- :class:`AdamRelCallback`: Adam-Rel (Ellis et al., 2024, "Adam on Local Time"): at each new
  objective, reset the optimizers' step counts (the bias corrections start again) and keep their
  moments. PPO: at each rollout; off-policy agents: every ``every`` gradient updates, or at each
  phase switch of the task.
- :class:`ResetAtSwitchCallback`: reset the optimizers' whole state at each phase switch (Asadi
  et al., 2023, reset at each change of target).
- :class:`PhaseLogCallback`: log the task's phase and its episodes' returns in the task's own units.

The phase comes from ``info["phase"]`` of the task's steps (:mod:`sb3_damsgrad.envs`). The third
peer, Adam with ``beta1 = beta2`` (Dohare et al., 2024), is an optimizer setting, not a callback.
"""

from __future__ import annotations

import warnings

import numpy as np
import torch
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.on_policy_algorithm import OnPolicyAlgorithm

from sb3_damsgrad.optim.damsgrad import DAmsGrad
from sb3_damsgrad.sb3.swap import ENTROPY_OPTIMIZER, agent_optimizers, optimizer_label

__all__ = [
    "RESETTABLE",
    "AdamRelCallback",
    "PhaseLogCallback",
    "ResetAtSwitchCallback",
    "reset_optimizer_state",
    "reset_step_counts",
]

#: optimizers whose update depends on ``state["step"]`` through Adam's bias corrections
RESETTABLE: tuple[type[torch.optim.Optimizer], ...] = (torch.optim.Adam, torch.optim.AdamW, DAmsGrad)


def reset_step_counts(optimizer: torch.optim.Optimizer) -> int:
    """Set every ``state["step"]`` to 0 and keep the moments (``exp_avg``, ``exp_avg_sq``, d-AmsGrad's
    ``max_exp_avg_sq`` and ``t_weight``): the next step's bias corrections are those of a first step.

    Each count is replaced by a new zero tensor of its dtype and device, not zeroed in place: a
    :class:`DAmsGrad` checks at each step that its cached tensor lists still hold the state's
    tensors, so a replaced count rebuilds them (with the fused path's host copy of the counts).

    :param optimizer: a torch optimizer (Adam, AdamW or DAmsGrad; see :data:`RESETTABLE`)
    :return: the number of parameters whose count was reset
    """
    reset = 0
    for state in optimizer.state.values():
        step = state.get("step")
        if isinstance(step, torch.Tensor):
            state["step"] = torch.zeros_like(step)
            reset += 1
        elif step is not None:  # a number, as torch kept it once
            state["step"] = 0
            reset += 1
    return reset


def reset_optimizer_state(optimizer: torch.optim.Optimizer) -> int:
    """Drop the whole state (moments and step counts): each parameter starts again as at its first step.

    :param optimizer: any torch optimizer
    :return: the number of parameters whose state was dropped
    """
    dropped = len(optimizer.state)
    optimizer.state.clear()
    return dropped


class _PhaseWatcher(BaseCallback):
    """Follows ``info["phase"]`` of the agent's environment copies; calls :meth:`_on_switch` when it changes.

    :param verbose: 1 prints each switch
    """

    def __init__(self, verbose: int = 0) -> None:
        super().__init__(verbose)
        self.phase: int | None = None
        self.switches: list[int] = []  # the agent's num_timesteps at each switch seen
        self._warned_no_phase = False

    def _on_step(self) -> bool:
        infos = self.locals.get("infos") or []
        phases = [info["phase"] for info in infos if "phase" in info]
        if not phases:
            if infos and not self._warned_no_phase:
                self._warned_no_phase = True
                warnings.warn(
                    f"{type(self).__name__}: the env's infos have no 'phase' (make the task with sb3_damsgrad.envs' "
                    "schedules): it sees no switch",
                    stacklevel=2,
                )
            return True
        phase = int(max(phases))  # copies stepping together switch at the same step
        if self.phase is not None and phase != self.phase:
            self.switches.append(self.num_timesteps)
            if self.verbose:
                print(f"{type(self).__name__}: phase {self.phase} -> {phase} at step {self.num_timesteps}")
            self._on_switch(phase)
        self.phase = phase
        return True

    def _on_switch(self, phase: int) -> None:
        """Called at the first step of each new phase.

        :param phase: the new phase
        """


class _OptimizerReset(_PhaseWatcher):
    """Finds the agent's optimizers at training start, and warns once for those it cannot reset.

    :param include_entropy: also reset SAC's entropy-coefficient optimizer
    :param verbose: 1 prints each reset
    """

    #: the optimizers whose state this reset changes meaningfully
    resettable: tuple[type[torch.optim.Optimizer], ...] = (torch.optim.Optimizer,)

    def __init__(self, include_entropy: bool = True, verbose: int = 0) -> None:
        super().__init__(verbose)
        if not isinstance(include_entropy, (bool, np.bool_)):
            raise ValueError(f"include_entropy={include_entropy!r} must be True or False")
        self.include_entropy = bool(include_entropy)
        self.resets = 0
        self._warned: set[str] = set()  # the optimizers warned of, by attribute: once each

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        """The agent's optimizers this callback resets (looked up each time: a swap replaces them)."""
        found = agent_optimizers(self.model)
        if not self.include_entropy:
            found.pop(ENTROPY_OPTIMIZER, None)
        kept = {}
        for name, optimizer in found.items():
            if isinstance(optimizer, self.resettable):
                kept[name] = optimizer
            elif name not in self._warned:
                self._warned.add(name)
                warnings.warn(f"{type(self).__name__}: {name} {self._why_not(optimizer)}; it is left as it is", stacklevel=2)
        return kept

    def _why_not(self, optimizer: torch.optim.Optimizer) -> str:
        return f"is a {type(optimizer).__name__}"

    def reset(self) -> None:
        """Reset every optimizer of the agent now."""
        for name, optimizer in self.optimizers().items():
            self._reset(optimizer)
            if self.verbose:
                print(f"{type(self).__name__}: reset {optimizer_label(name)} at step {self.num_timesteps}")
        self.resets += 1
        self.logger.record(f"peers/{self._log_key}", self.resets)

    _log_key = "resets"

    def _reset(self, optimizer: torch.optim.Optimizer) -> None:
        raise NotImplementedError


class AdamRelCallback(_OptimizerReset):
    """Adam-Rel: reset the optimizers' step counts, keeping the moments, at each new objective.

    Works with torch's Adam and AdamW and with :class:`~sb3_damsgrad.DAmsGrad` (see
    :func:`reset_step_counts`). Another optimizer (SGD, RMSprop), whose update has no bias
    correction to restart, is left alone with one warning.

    :param every: ``"rollout"``: before each training phase of an on-policy agent (PPO, A2C: each
        rollout is a new objective); ``"switch"``: at each phase switch of the task
        (``info["phase"]``); an int: every this many gradient updates of an off-policy agent
        (SAC, TD3, ...), checked at each rollout's start, so at the first one after each multiple
    :param include_entropy: also reset SAC's entropy-coefficient optimizer
    :param verbose: 1 prints each reset
    """

    resettable = RESETTABLE
    _log_key = "adam_rel_resets"

    def __init__(self, every: str | int = "rollout", include_entropy: bool = True, verbose: int = 0) -> None:
        super().__init__(include_entropy, verbose)
        integer = isinstance(every, (int, np.integer)) and not isinstance(every, bool)
        if not (every in ("rollout", "switch") or (integer and int(every) >= 1)):
            raise ValueError(f"every={every!r} must be 'rollout', 'switch' or an integer >= 1 (gradient updates)")
        self.every: str | int = int(every) if integer else every
        self._next_update: int | None = None

    def _init_callback(self) -> None:
        on_policy = isinstance(self.model, OnPolicyAlgorithm)
        if self.every == "rollout" and not on_policy:
            raise ValueError(
                f"every='rollout' is for on-policy agents; a {type(self.model).__name__} collects a short rollout "
                "between updates: give every=N (gradient updates) or every='switch'"
            )
        if isinstance(self.every, int) and on_policy:
            name = type(self.model).__name__
            raise ValueError(f"every={self.every} counts an off-policy agent's updates; for {name} give 'rollout'")

    def _why_not(self, optimizer: torch.optim.Optimizer) -> str:
        return f"is a {type(optimizer).__name__}, whose update has no step count to reset (Adam-Rel resets Adam's)"

    def _reset(self, optimizer: torch.optim.Optimizer) -> None:
        reset_step_counts(optimizer)

    def _on_rollout_end(self) -> None:
        if self.every == "rollout":  # train() follows: its epochs are the new objective's
            self.reset()

    def _on_rollout_start(self) -> None:
        if isinstance(self.every, int):
            updates = int(getattr(self.model, "_n_updates", 0))
            if self._next_update is None:
                self._next_update = (updates // self.every + 1) * self.every
            if updates >= self._next_update:
                self.reset()
                self._next_update = (updates // self.every + 1) * self.every

    def _on_switch(self, phase: int) -> None:
        if self.every == "switch":
            self.reset()

    def _on_step(self) -> bool:
        if self.every == "switch":
            return super()._on_step()
        return True


class ResetAtSwitchCallback(_OptimizerReset):
    """Reset the optimizers' whole state (moments and step counts) at each phase switch of the task.

    :param include_entropy: also reset SAC's entropy-coefficient optimizer
    :param verbose: 1 prints each reset
    """

    _log_key = "state_resets"

    def _reset(self, optimizer: torch.optim.Optimizer) -> None:
        reset_optimizer_state(optimizer)

    def _on_switch(self, phase: int) -> None:
        self.reset()


class PhaseLogCallback(_PhaseWatcher):
    """Log ``nonstationary/phase`` at each step's dump and ``nonstationary/ep_original_return``: the
    mean return, in the task's own units, of the episodes that ended since the last dump.

    When training starts it claims the agent's copies of a task of :mod:`sb3_damsgrad.envs` as the
    training ones (the other copies of the task in the process, such as an ``EvalCallback``'s, then
    follow their phase and score in the task's units), and refuses a run too short for its
    schedule (:meth:`~sb3_damsgrad.envs.PhaseSchedule.check_fits`) before any update.

    :param verbose: 1 prints each switch
    """

    def _on_training_start(self) -> None:
        env = self.training_env
        try:
            schedules = env.get_attr("schedule")
        except AttributeError:  # not a scheduled task: nothing to claim or check
            return
        remaining = int(self.locals.get("total_timesteps", 0)) - self.num_timesteps
        # a copy made after this (a continued run's) counts from its own 0
        steps = min(env.get_attr("steps"))
        schedules[0].check_fits(remaining + steps * env.num_envs, env.num_envs)
        env.env_method("claim_training")

    def _on_step(self) -> bool:
        super()._on_step()
        if self.phase is not None:
            self.logger.record("nonstationary/phase", self.phase)
        for info in self.locals.get("infos") or []:
            if "original_return" in info:
                self.logger.record_mean("nonstationary/ep_original_return", float(info["original_return"]))
        return True
