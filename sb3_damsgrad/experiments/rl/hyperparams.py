"""The hyperparameters of each variant: rl_zoo3's tuned ones or the user's own YAML, with only the
optimizer changed (:func:`~sb3_damsgrad.zoo.hyperparams.damsgrad_hyperparams`, as ``hyperparams/``);
for the forks of a trained agent, the optimizer swap as a callback."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml

from sb3_damsgrad.experiments.common.variants import Variant
from sb3_damsgrad.zoo.hyperparams import ADAM_VARIANTS, _is_atari, damsgrad_hyperparams

__all__ = ["ONE_AGENT", "read_conf_file", "source_entry", "variant_entry"]

#: the key of the one entry of an rl_zoo3 ``config.yml`` (:func:`read_conf_file`), which holds no env id
ONE_AGENT = "<config.yml>"


def read_conf_file(conf_file: Path) -> dict[str, Any]:
    """A hyperparameter YAML as ``rl_zoo3 train -conf`` reads it: env id -> hyperparameters; or the
    ``config.yml`` of an rl_zoo3 log folder, the hyperparameters one agent was trained with, as
    ``{ONE_AGENT: hyperparameters}``.

    :param conf_file: the YAML
    :raises ValueError: if it is not a YAML mapping
    """
    if conf_file.suffix not in (".yml", ".yaml"):
        raise ValueError(f"--conf-file {conf_file}: expected a .yml or .yaml file")
    try:
        # rl_zoo3 writes the config.yml of a log folder as an OrderedDict, which safe_load refuses
        table = yaml.load(conf_file.read_text(), Loader=yaml.UnsafeLoader)
    except (OSError, yaml.YAMLError) as error:
        raise ValueError(f"--conf-file {conf_file}: {error}") from None
    if isinstance(table, dict) and "policy" in table:
        return {ONE_AGENT: dict(table)}
    if not isinstance(table, dict) or not all(isinstance(entry, dict) for entry in table.values()):
        raise ValueError(f"--conf-file {conf_file}: expected env ids mapped to hyperparameters, as rl_zoo3's YAMLs")
    return table


def source_entry(algo: str, env: str, conf_file: Path | None) -> dict[str, Any] | None:
    """The hyperparameters a variant's are made from: the user's entry for ``env`` in ``conf_file``
    (else its ``atari`` entry for an Atari game, else its ``default`` one, as rl_zoo3 reads it; or
    the one entry of a ``config.yml``), or ``None`` for rl_zoo3's own tuned entry.

    :param algo: rl_zoo3 algorithm name, for the message
    :param env: environment id
    :param conf_file: the user's YAML, or ``None``
    :raises ValueError: naming the file searched, where it has no entry for ``env``
    """
    if conf_file is None:
        return None
    table = read_conf_file(conf_file)
    for key in (env, "atari" if _is_atari(env) else None, "default", ONE_AGENT):
        if key in table:
            return dict(table[key])
    raise ValueError(f"no {algo} hyperparameters for env={env!r} in {conf_file} (nor an 'atari' or 'default' entry)")


def variant_entry(
    algo: str, env: str, variant: Variant, log_freq: int, conf_file: Path | None = None, swap: tuple[str, ...] | None = None
) -> dict[str, Any]:
    """The hyperparameters of one variant.

    :param algo: rl_zoo3 algorithm name
    :param env: environment id
    :param variant: the optimizer variant
    :param log_freq: ``log_freq`` of the replacement-rate callback
    :param conf_file: the user's YAML (default: rl_zoo3's tuned hyperparameters)
    :param swap: for the forks of a trained agent, the agent's optimizers (as
        :func:`~sb3_damsgrad.sb3.swap.agent_optimizers` names them): rl_zoo3 loads the agent with its
        saved optimizers, and a DAmsGrad variant swaps them all when training starts
        (:class:`~sb3_damsgrad.SwapOptimizerCallback`), keeping their moments; torch-adam (and the other
        variants of torch Adam) continues with the saved optimizers
    """
    entry = damsgrad_hyperparams(
        algo, env, variant.preset, log_freq, beta3=variant.beta3, params=source_entry(algo, env, conf_file)
    )
    if swap is not None and variant.preset not in ADAM_VARIANTS:
        kwargs = {} if variant.beta3 is None else {"beta3": variant.beta3}
        entry["callback"] = [
            {
                "sb3_damsgrad.SwapOptimizerCallback": {
                    "optimizer": variant.preset,
                    "only": list(swap),
                    "optimizer_kwargs": kwargs,
                }
            },
            {"sb3_damsgrad.VmaxReplacementCallback": {"log_freq": log_freq}},
        ]
    return entry
