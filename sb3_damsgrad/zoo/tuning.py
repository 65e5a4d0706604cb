"""d-AmsGrad's ``beta3`` and ``k_dof`` in the search space of ``rl_zoo3 train -optimize``.

rl_zoo3's samplers return a fresh ``policy_kwargs`` for every trial, which replaces the YAML's and
with it the optimizer, so tuning would silently fall back to Adam. rl_zoo3 has no registry for
samplers, but it imports every module named by ``--gym-packages`` before it starts; importing this
module wraps each sampler so that it also samples ``beta3`` and ``k_dof`` and trains with
:class:`~sb3_damsgrad.DAmsGrad`::

    rl_zoo3 train --algo sac --env InvertedPendulumBulletEnv-v0 -conf hyperparams/sac.yml \
        -optimize --n-trials 20 --gym-packages sb3_damsgrad.zoo.tuning

The search: ``1 - beta3`` log-uniform in [1e-6, 1e-3] (trial parameter ``one_minus_beta3``), from
``beta3 = beta2`` (SB3's 0.999: t-Adam; any smaller ``beta3`` is that same optimizer, a region the
sampler would spend trials on) to a memory of 1e6 updates, and ``k_dof`` log-uniform in [0.1, 100]
(t-Adam's momentum: the t-variants), on top of rl_zoo3's own space for the algorithm.

Re-training a trial (``--storage S --study-name N --trial-id K``; rl_zoo3 2.9 loads from the study
only with ``--trial-id``, and without it trains the YAML's hyperparameters) goes through rl_zoo3's
``HYPERPARAMS_CONVERTER``, which this module wraps too: with ``--gym-packages sb3_damsgrad.zoo.tuning``
on that command as well, the trial's ``one_minus_beta3`` and ``k_dof`` become the same d-AmsGrad
optimizer it was tuned with (without it, rl_zoo3 fails on the unknown ``one_minus_beta3``). rl_zoo3
ignores ``--trial-id 0``: it tests the id for truth.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import optuna
from rl_zoo3 import hyperparams_opt

from sb3_damsgrad.optim.damsgrad import DAmsGrad
from sb3_damsgrad.zoo.hyperparams import NO_OPTIMIZER_ALGOS, SB3_ADAM_KWARGS

__all__ = ["install", "sample_optimizer_params"]

#: the beta2 of every SB3 Adam (rl_zoo3's samplers leave betas alone): at beta3 <= beta2 DAmsGrad is Adam
SB3_BETA2 = 0.999

_Sampler = Callable[[optuna.Trial, int, int, dict[str, Any]], dict[str, Any]]
_Converter = Callable[[dict[str, Any]], dict[str, Any]]


def sample_optimizer_params(trial: optuna.Trial) -> dict[str, float]:
    """Sample d-AmsGrad's own hyperparameters.

    :param trial: the Optuna trial
    :return: ``{"beta3": ..., "k_dof": ...}``
    """
    one_minus_beta3 = trial.suggest_float("one_minus_beta3", 1e-6, 1.0 - SB3_BETA2, log=True)
    k_dof = trial.suggest_float("k_dof", 0.1, 100.0, log=True)
    return _optimizer_params(one_minus_beta3, k_dof)


def _optimizer_params(one_minus_beta3: float, k_dof: float) -> dict[str, float]:
    return {"beta3": 1.0 - one_minus_beta3, "k_dof": k_dof}


def _with_damsgrad(hyperparams: dict[str, Any], optimizer_params: dict[str, float], algo: str) -> dict[str, Any]:
    """``hyperparams`` with DAmsGrad in its ``policy_kwargs`` (a dict, as rl_zoo3's samplers and converters give)."""
    optimizer_kwargs: dict[str, Any] = {**SB3_ADAM_KWARGS.get(algo, {}), **optimizer_params}
    policy_kwargs = dict(hyperparams.get("policy_kwargs", {}))
    policy_kwargs.update(optimizer_class=DAmsGrad, optimizer_kwargs=optimizer_kwargs)
    return {**hyperparams, "policy_kwargs": policy_kwargs}


def _with_optimizer(sampler: _Sampler, algo: str) -> _Sampler:
    @functools.wraps(sampler)
    def sample(trial: optuna.Trial, n_actions: int, n_envs: int, additional_args: dict[str, Any]) -> dict[str, Any]:
        hyperparams = sampler(trial, n_actions, n_envs, additional_args)
        return _with_damsgrad(hyperparams, sample_optimizer_params(trial), algo)

    sample.damsgrad = True  # type: ignore[attr-defined]
    return sample


def _converting_optimizer(converter: _Converter, algo: str) -> _Converter:
    """The converter of a trial's params (``rl_zoo3 train --trial-id``): ``one_minus_beta3``, ``k_dof`` -> DAmsGrad."""

    @functools.wraps(converter)
    def convert(params: dict[str, Any]) -> dict[str, Any]:
        if "one_minus_beta3" not in params and "k_dof" not in params:
            return converter(params)  # a trial tuned without this module: rl_zoo3's optimizer, as it was tuned
        missing = [name for name in ("one_minus_beta3", "k_dof") if name not in params]
        if missing:
            raise ValueError(
                f"the trial's params {sorted(params)} lack {missing}: it was not tuned with sb3_damsgrad.zoo.tuning"
            )
        params = dict(params)
        optimizer_params = _optimizer_params(params.pop("one_minus_beta3"), params.pop("k_dof"))
        return _with_damsgrad(converter(params), optimizer_params, algo)

    convert.damsgrad = True  # type: ignore[attr-defined]
    return convert


def install() -> None:
    """Wrap every sampler of rl_zoo3, and the converter of its trials' params, once (importing this module does it)."""
    samplers: dict[str, _Sampler] = hyperparams_opt.HYPERPARAMS_SAMPLER  # type: ignore[assignment]
    converters: dict[str, _Converter] = hyperparams_opt.HYPERPARAMS_CONVERTER  # type: ignore[assignment]
    for algo, sampler in list(samplers.items()):
        if algo in NO_OPTIMIZER_ALGOS:
            continue
        if not getattr(sampler, "damsgrad", False):
            samplers[algo] = _with_optimizer(sampler, algo)
        converter = converters.get(algo)
        if converter is not None and not getattr(converter, "damsgrad", False):
            converters[algo] = _converting_optimizer(converter, algo)


install()
