"""SB3 callbacks: log d-AmsGrad's v_max replacement rate, and swap an agent's optimizers at start."""

from __future__ import annotations

import inspect
import math
import warnings
from collections.abc import Callable, Iterable
from typing import Any

import numpy as np
import torch
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import KVWriter

from sb3_damsgrad.optim.damsgrad import DAmsGrad, validate_flag, validate_track_every
from sb3_damsgrad.optim.presets import TdAmsGrad, optimizer_defaults
from sb3_damsgrad.sb3.swap import (
    ENTROPY_OPTIMIZER,
    agent_optimizers,
    check_swap_kwargs,
    optimizer_label,
    resolve_optimizer,
    swap_optimizer,
)

__all__ = ["POLICY_OPTIMIZER", "SwapOptimizerCallback", "VmaxReplacementCallback", "validate_log_freq"]

#: ``SwapOptimizerCallback(optimizer=...)``: the class and d-AmsGrad hyperparameters of the policy's optimizer
POLICY_OPTIMIZER = "policy"
#: why an agent built from a YAML that names a DAmsGrad may have none: the two ways rl_zoo3 drops it
_NO_DAMSGRAD_CAUSES = (
    "Under rl_zoo3 train -optimize, add --gym-packages sb3_damsgrad.zoo.tuning: rl_zoo3's samplers replace the "
    "YAML's policy_kwargs, and with them the optimizer; rl_zoo3 -i continues a loaded agent with the optimizer "
    "it was saved with"
)
#: the hyperparameters d-AmsGrad adds to Adam's; ``"policy"`` copies these (lr, betas and eps stay SB3's)
DAMSGRAD_OWN = ("beta3", "k_dof")


def validate_log_freq(log_freq: Any) -> int:
    """``log_freq`` as an int, or a ``ValueError`` naming it unless it is a whole number >= 1 (a YAML's
    ``1.0e+3`` is one, so is a whole numpy float of any precision).

    :param log_freq: record every this many environment steps
    """
    floating = isinstance(log_freq, (float, np.floating))
    whole = isinstance(log_freq, (int, np.integer)) or (floating and float(log_freq).is_integer())
    if not whole or isinstance(log_freq, bool) or log_freq < 1:
        raise ValueError(f"Invalid log_freq={log_freq!r}: it must be a whole number >= 1")
    return int(log_freq)


class _DumpWatcher(KVWriter):
    """An SB3 logger output that writes nothing: it hands the keys and step of each dump to ``on_dump``.

    :param on_dump: called with the dumped keys and the dump's step
    """

    def __init__(self, on_dump: Callable[[Iterable[str], int], None]) -> None:
        self.on_dump = on_dump

    def write(self, key_values: dict[str, Any], key_excluded: dict[str, tuple[str, ...]], step: int = 0) -> None:
        self.on_dump(key_values, step)

    def close(self) -> None:
        pass


class VmaxReplacementCallback(BaseCallback):
    """Record the v_max replacement rate of every :class:`DAmsGrad` the agent owns.

    For each optimizer (policy, actor, critic, and the entropy-coefficient optimizer when it was
    swapped) the SB3 logger gets, every ``log_freq`` environment steps:

    - ``damsgrad/<name>_replacement_rate``: fraction of elements whose ``v_max`` was replaced by
      ``v_t`` over the optimizer steps since the logger last wrote it out (SB3's logger keeps one
      value per key until it dumps, so records between two dumps are merged, not overwritten);
    - with ``diagnostics``: ``damsgrad/<name>_vmax_over_v`` and ``damsgrad/<name>_mean_update``
      (see :func:`second_momentum_diagnostics`);
    - with ``per_layer``: ``damsgrad/<name>/<parameter name>_replacement_rate`` (CSV, TensorBoard
      and the other formats, not the stdout table, which cuts keys to 36 characters);
    - for an optimizer with ``nonfinite="skip"``: ``damsgrad/<name>_skipped_steps``, the steps it
      skipped for a non-finite gradient so far.

    SB3 trains once more after the last environment step: that update's rates are recorded and
    dumped when training ends. If the logger dumped at that same step already (an evaluation, PPO
    after its last rollout), the record at training end covers the windows dumped there too, and
    supersedes them as the step's last record. Counting stays on the parameters' device; the
    callback syncs once per record. It counts on every ``track_every``-th optimizer step (see
    :class:`DAmsGrad`), which keeps its cost below 1% of SAC's throughput on a CPU;
    ``track_every=1`` counts every step (about 3%). Usable from an RL Zoo YAML:
    ``callback: [sb3_damsgrad.VmaxReplacementCallback: {log_freq: 1000}]``.

    :param log_freq: record every this many environment steps (summed over envs)
    :param track_every: count replacements on every this many optimizer steps
    :param per_layer: also record the rate of each parameter tensor
    :param diagnostics: also record ``vmax_over_v`` and ``mean_update``
    :param verbose: verbosity level: 1 prints the optimizers found when training starts
    """

    def __init__(
        self, log_freq: int = 1000, track_every: int = 10, per_layer: bool = False, diagnostics: bool = True, verbose: int = 0
    ) -> None:
        super().__init__(verbose)
        self.log_freq = validate_log_freq(log_freq)
        self.track_every = validate_track_every(track_every)  # as the optimizer will check it
        self.per_layer = validate_flag("per_layer", per_layer)
        self.diagnostics = validate_flag("diagnostics", diagnostics)
        self.optimizers: dict[str, DAmsGrad] = {}
        self._param_names: dict[int, str] = {}
        self._last_record = 0
        self._undumped: dict[str, tuple[int, int]] = {}
        # per key, the step of its last dump and the counts of the windows dumped at that step
        self._dumped: dict[str, tuple[int, int, int]] = {}
        self._watcher = _DumpWatcher(self._on_dump)
        self._looked_again = False

    def _on_training_start(self) -> None:
        self.optimizers = {}
        self._find_optimizers()
        self._looked_again = False
        self._param_names = {id(p): name for name, p in self.model.policy.named_parameters()}
        log_ent_coef = getattr(self.model, "log_ent_coef", None)
        if log_ent_coef is not None:
            self._param_names[id(log_ent_coef)] = "log_ent_coef"
        self._last_record = self.num_timesteps
        self._undumped = {}
        self._dumped = {}
        if self._watcher not in self.logger.output_formats:
            self.logger.output_formats.append(self._watcher)
        if self.verbose >= 1:
            print(f"VmaxReplacementCallback: tracking {sorted(self.optimizers) or 'no DAmsGrad optimizer'}")

    def _find_optimizers(self) -> None:
        """Track every DAmsGrad of the agent, each new one from now on."""
        found = {optimizer_label(name): opt for name, opt in agent_optimizers(self.model).items() if isinstance(opt, DAmsGrad)}
        for label, opt in found.items():
            if self.optimizers.get(label) is not opt:
                opt.track_replacements = True
                opt.track_every = self.track_every
                opt.replacement_counts(reset=True)  # start the window at this training run
        self.optimizers = found

    def _on_step(self) -> bool:
        if not self._looked_again:
            # a SwapOptimizerCallback listed after this one swapped when training started, after this
            # callback looked; no optimizer has stepped before the first environment step
            self._looked_again = True
            self._find_optimizers()
            # an Adam whose groups hold beta3 loaded a DAmsGrad's state: SB3 rebuilt it as Adam on load
            stale = {
                name: type(opt).__name__
                for name, opt in agent_optimizers(self.model).items()
                if not isinstance(opt, DAmsGrad) and any("beta3" in group for group in opt.param_groups)
            }
            if stale:
                warnings.warn(
                    f"VmaxReplacementCallback: {stale} of this {type(self.model).__name__} hold a DAmsGrad's state, "
                    "as SB3 rebuilds the entropy optimizer with torch's Adam when it loads an agent: they step as "
                    "Adam and are not tracked. Pass SwapOptimizerCallback() to learn to continue them with d-AmsGrad",
                    stacklevel=2,
                )
            if not self.optimizers:
                found = {name: type(opt).__name__ for name, opt in agent_optimizers(self.model).items()}
                warnings.warn(
                    f"VmaxReplacementCallback: this {type(self.model).__name__} has no DAmsGrad ({found}), so it "
                    f"records nothing. {_NO_DAMSGRAD_CAUSES}",
                    stacklevel=2,
                )
        if self.num_timesteps - self._last_record >= self.log_freq:
            self.record()
        return True

    def _on_training_end(self) -> None:
        # the agent trained after the last _on_step, and may dump nothing more
        self._record(final=True)
        # off before the last dump: that record already holds the windows dumped at this step
        if self._watcher in self.logger.output_formats:
            self.logger.output_formats.remove(self._watcher)
        if any(key.startswith("damsgrad/") for key in self.logger.name_to_value):
            # the step in the row too, as SB3's dumps have it: CSV keeps no step of its own
            self.logger.record("time/total_timesteps", self.num_timesteps, exclude="tensorboard")
            self.logger.dump(self.num_timesteps)

    def _on_dump(self, keys: Iterable[str], step: int) -> None:
        for key in keys:
            if key in self._undumped:
                replaced, total = self._undumped[key]
                earlier_step, earlier_replaced, earlier_total = self._dumped.get(key, (step, 0, 0))
                if earlier_step == step:
                    replaced, total = replaced + earlier_replaced, total + earlier_total
                self._dumped[key] = (step, replaced, total)

    def record(self) -> None:
        """Record the rates counted since the logger's last dump into the logger (and reset the counters)."""
        self._record(final=False)

    def _record(self, final: bool) -> None:
        """:param final: the record at training end, which the callback dumps at once (at the step of
        the logger's last dump, maybe: then it covers the windows dumped there too)"""
        self._last_record = self.num_timesteps
        for label, opt in self.optimizers.items():
            if opt.nonfinite == "skip":  # the steps skipped so far for a non-finite gradient
                self.logger.record(f"damsgrad/{label}_skipped_steps", opt.skipped_steps)
            counts = opt.replacement_counts(reset=True)
            key = f"damsgrad/{label}_replacement_rate"
            rate = self._rate_since_dump(key, sum(c.replaced for c in counts), sum(c.total for c in counts), final)
            if rate is None:
                continue
            self.logger.record(key, rate)
            if self.per_layer:
                for c in counts:
                    name = self._param_names.get(id(c.param), f"param{c.group_index}")
                    layer_key = f"damsgrad/{label}/{name}_replacement_rate"
                    layer_rate = self._rate_since_dump(layer_key, c.replaced, c.total, final)
                    if layer_rate is not None:
                        # SB3's stdout table cuts keys to 36 characters, where layer names collide
                        self.logger.record(layer_key, layer_rate, exclude="stdout")
            if self.diagnostics:
                for key, value in second_momentum_diagnostics(opt).items():
                    self.logger.record(f"damsgrad/{label}_{key}", value)

    def _rate_since_dump(self, key: str, replaced: int, total: int, final: bool) -> float | None:
        """The rate of ``key`` over this window and every earlier one the logger has not dumped yet.

        :param key: the logger key
        :param replaced: elements replaced in this window
        :param total: elements counted in this window
        :param final: also over the windows dumped at the current step (see :meth:`_record`)
        :return: the rate, or ``None`` while nothing was counted since the last dump
        """
        if key in self.logger.name_to_value:  # recorded before, not dumped since
            earlier_replaced, earlier_total = self._undumped.get(key, (0, 0))
            replaced, total = replaced + earlier_replaced, total + earlier_total
        if final and total:
            step, dumped_replaced, dumped_total = self._dumped.get(key, (-1, 0, 0))
            if step == self.num_timesteps:
                replaced, total = replaced + dumped_replaced, total + dumped_total
        self._undumped[key] = (replaced, total)
        return replaced / total if total else None


@torch.no_grad()
def second_momentum_diagnostics(optimizer: DAmsGrad) -> dict[str, float]:
    """Two cheap summaries of an optimizer's state, next to the replacement rate.

    - ``vmax_over_v``: ``sum(v_max) / sum(v)`` over all elements: 1 at the Adam end; well above 1
      when a stale maximum holds the step size down;
    - ``mean_update``: mean ``|lr / (1 - beta1^t) * m / (sqrt(v_max / (1 - beta2^t)) + eps)|``, the
      size of the last update per element.

    :param optimizer: a :class:`DAmsGrad`
    :return: both values (``nan`` before the first step)
    """
    v_sum = v_max_sum = update_sum = 0.0
    count = 0
    for group in optimizer.param_groups:
        beta1, beta2 = group["betas"]
        for p in group["params"]:
            state = optimizer.state.get(p)
            if not state or float(state["step"]) == 0:
                continue
            step = float(state["step"])
            v_max = state["max_exp_avg_sq"].double()
            v_sum += float(state["exp_avg_sq"].double().sum())
            v_max_sum += float(v_max.sum())
            denom = (v_max / (1 - beta2**step)).sqrt_().add_(group["eps"])
            update_sum += float(state["exp_avg"].double().abs().div_(denom).sum()) * float(group["lr"]) / (1 - beta1**step)
            count += p.numel()
    if count == 0:
        return {"vmax_over_v": math.nan, "mean_update": math.nan}
    return {"vmax_over_v": v_max_sum / v_sum if v_sum > 0 else math.nan, "mean_update": update_sum / count}


class SwapOptimizerCallback(BaseCallback):
    """Put an agent's optimizers on another optimizer when training starts (see :func:`swap_optimizer`).

    Its main use is the entropy-coefficient optimizer of SAC, TQC and CrossQ, which SB3 hard-codes
    as torch Adam, also after ``Algo.load``; :class:`VmaxReplacementCallback` finds the swapped
    optimizer whichever of the two is listed first. From an RL Zoo YAML::

        callback:
          - sb3_damsgrad.SwapOptimizerCallback:
              optimizer: policy
              only: [ent_coef_optimizer]
          - sb3_damsgrad.VmaxReplacementCallback

    ``optimizer: policy`` (:data:`POLICY_OPTIMIZER`) takes the class of the policy's own
    optimizer and its ``beta3`` and ``k_dof``, so the whole agent uses one optimizer, also in a
    ``rl_zoo3 train -optimize`` trial, which samples them (:mod:`sb3_damsgrad.zoo.tuning`). An optimizer
    that already has the requested class is left alone, so a resumed run keeps its state.

    :param optimizer: preset name (``td-amsgrad``, ``t-amsgrad``, ...) or :class:`DAmsGrad` class of
        the new optimizer, or ``"policy"``; ``None`` (the default) resumes an optimizer that ``Algo.load``
        rebuilt as torch Adam over a saved DAmsGrad's state as it was trained (the policy's DAmsGrad class,
        else :class:`DAmsGrad`, with the saved ``beta3`` and ``k_dof``), and swaps any other to td-AmsGrad
    :param only: attribute paths to swap (or one, as a string); default ``[ent_coef_optimizer]``
    :param optimizer_kwargs: hyperparameters of the new optimizer (with ``"policy"``: they win over
        the policy's)
    :param verbose: verbosity level: 1 prints what was swapped
    """

    def __init__(
        self,
        optimizer: str | type[DAmsGrad] | None = None,
        only: str | list[str] | tuple[str, ...] = (ENTROPY_OPTIMIZER,),
        optimizer_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
    ) -> None:
        super().__init__(verbose)
        self.optimizer = optimizer
        # a misspelt name fails here, not when training starts; the policy's optimizer is known only then
        self.optimizer_class = None if optimizer in (None, POLICY_OPTIMIZER) else resolve_optimizer(optimizer)
        if isinstance(only, str):
            only = (only,)
        if not isinstance(only, (list, tuple, set, frozenset)) or not all(isinstance(name, str) for name in only):
            raise ValueError(f"Invalid only={only!r}: it must be an attribute path or a list of them")
        self.only = tuple(sorted(only) if isinstance(only, (set, frozenset)) else only)
        if optimizer_kwargs is not None and not isinstance(optimizer_kwargs, dict):
            raise ValueError(f"Invalid optimizer_kwargs={optimizer_kwargs!r}: it must be a dict")
        self.optimizer_kwargs = dict(optimizer_kwargs or {})
        check_swap_kwargs(self.optimizer_kwargs)
        # bad hyperparameters fail here too, as the optimizer would refuse them. The policy's class ("policy"),
        # known only when training starts, is a DAmsGrad, which may take more keywords than DAmsGrad's own;
        # the default (None) swaps a fresh Adam to td-AmsGrad, so it takes TdAmsGrad's
        if self.optimizer == POLICY_OPTIMIZER:
            own = inspect.signature(DAmsGrad).parameters
            optimizer_defaults(DAmsGrad, **{k: v for k, v in self.optimizer_kwargs.items() if k in own})
        else:
            optimizer_defaults(self.optimizer_class or TdAmsGrad, **self.optimizer_kwargs)
        self.swapped: list[str] = []

    def _policy_optimizer(self, optimizers: dict[str, torch.optim.Optimizer]) -> tuple[type[DAmsGrad], dict[str, Any]]:
        """The class of the policy's optimizer and its own hyperparameters, under this callback's ``optimizer_kwargs``."""
        policy = self.model.policy
        cls = policy.optimizer_class
        if not (isinstance(cls, type) and issubclass(cls, DAmsGrad)):
            # e.g. rl_zoo3 -i, which builds a loaded agent with the optimizer it was saved with
            raise ValueError(
                f"optimizer={POLICY_OPTIMIZER!r} follows the policy's optimizer, but this {type(self.model).__name__}'s "
                f"is {getattr(cls, '__name__', cls)}, not a DAmsGrad. {_NO_DAMSGRAD_CAUSES}; or name a preset, "
                f"with only={sorted(optimizers)} to swap them all"
            )
        own = {key: value for key, value in policy.optimizer_kwargs.items() if key in DAMSGRAD_OWN}
        return cls, {**own, **self.optimizer_kwargs}

    def _resumed(self, optimizers: dict[str, torch.optim.Optimizer]) -> tuple[type[DAmsGrad], dict[str, Any]] | None:
        """With ``optimizer=None``: the class and hyperparameters a torch Adam that loaded a DAmsGrad's
        state was trained with (the policy's DAmsGrad class, else :class:`DAmsGrad`, at the loaded
        ``beta3`` and ``k_dof``), or ``None`` where no such Adam is to be swapped."""
        for name in self.only:
            old = optimizers.get(name)
            if type(old) is torch.optim.Adam and all("beta3" in group for group in old.param_groups):
                group = old.param_groups[0]
                policy_class = self.model.policy.optimizer_class
                cls = policy_class if isinstance(policy_class, type) and issubclass(policy_class, DAmsGrad) else DAmsGrad
                return cls, {"beta3": group["beta3"], "k_dof": group["k_dof"], **self.optimizer_kwargs}
        return None

    def _on_training_start(self) -> None:
        optimizers = agent_optimizers(self.model)
        resumed = self._resumed(optimizers) if self.optimizer is None else None
        if resumed is not None:
            cls, kwargs = resumed
        elif self.optimizer == POLICY_OPTIMIZER:
            cls, kwargs = self._policy_optimizer(optimizers)
        else:
            cls, kwargs = self.optimizer_class or TdAmsGrad, self.optimizer_kwargs
        # the entropy optimizer may be absent (a fixed ent_coef, an on-policy agent); other names are typos
        unknown = sorted(name for name in self.only if name not in optimizers and name != ENTROPY_OPTIMIZER)
        if unknown:
            raise ValueError(
                f"only={unknown} names no optimizer of this {type(self.model).__name__}; it has {sorted(optimizers)}"
            )
        todo = tuple(name for name, opt in optimizers.items() if name in self.only and type(opt) is not cls)
        self.swapped = swap_optimizer(self.model, cls, only=todo, **kwargs) if todo else []
        absent = [name for name in self.only if name not in optimizers]
        others = {name: type(opt).__name__ for name, opt in optimizers.items() if not isinstance(opt, DAmsGrad)}
        if absent and not todo and others:
            # e.g. an on-policy agent, whose policy optimizer this callback leaves to policy_kwargs by default
            warnings.warn(
                f"SwapOptimizerCallback: this {type(self.model).__name__} has no {absent}, so nothing was swapped, "
                f"and {others} stay as they are: set optimizer_class in policy_kwargs, or give only={sorted(others)}",
                stacklevel=2,
            )
        if self.verbose >= 1:
            print(f"SwapOptimizerCallback: {self.swapped or 'nothing to swap'} -> {cls.__name__}")

    def _on_step(self) -> bool:
        return True
