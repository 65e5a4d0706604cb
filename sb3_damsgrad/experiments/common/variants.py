"""Optimizer variants as the experiments name them: a preset, optionally with its own ``beta3``.

``"td-amsgrad"``, ``"t-adam(beta3=0.9995)"``, and ``"torch-adam"`` (SB3's default optimizer, for
the RL benchmark) are variant names; :func:`expand_variants` adds a ``beta3`` sweep.
"""

from __future__ import annotations

import argparse
import re
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch

from sb3_damsgrad.optim.damsgrad import DAmsGrad
from sb3_damsgrad.optim.presets import preset, preset_hyperparameters
from sb3_damsgrad.zoo.hyperparams import ADAM_VARIANTS, TORCH_ADAM, check_beta3

__all__ = [
    "PROPOSAL",
    "TORCH_ADAM",
    "Variant",
    "add_variant_options",
    "beta3_argument",
    "check_beta3",
    "display_name",
    "expand_variants",
    "parse_variant",
    "preset_variant_argument",
    "timescale",
    "variant_argument",
]

#: the variant the reports compare with each other one: the paper's proposal
PROPOSAL = "td-amsgrad"

_DISPLAY_NAMES = {
    "adam": "Adam",
    "amsgrad": "AMSGrad",
    "d-amsgrad": "d-AmsGrad",
    "t-adam": "t-Adam",
    "t-amsgrad": "t-AmsGrad",
    "td-amsgrad": "td-AmsGrad",
}


def display_name(variant: str) -> str:
    """The paper's spelling of a variant name (``"td-amsgrad"`` -> ``"td-AmsGrad"``); any suffix is kept.

    :param variant: a preset name, optionally followed by a suffix such as ``"(beta3=0.999)"``
    """
    for key in sorted(_DISPLAY_NAMES, key=len, reverse=True):
        if variant.startswith(key):
            return _DISPLAY_NAMES[key] + variant[len(key) :]
    return variant


_PATTERN = re.compile(r"^\s*([A-Za-z_-]+)\s*(?:\(\s*beta3\s*=\s*([0-9.eE+-]+)\s*\))?\s*$")


@dataclass(frozen=True)
class Variant:
    """An optimizer preset, optionally with its own ``beta3``; or torch's Adam.

    :param name: the name used in tables and figures, e.g. ``"td-amsgrad(beta3=0.999)"``
    :param preset: the preset name (see :data:`~sb3_damsgrad.PRESETS`), or ``"torch-adam"``
    :param beta3: ``beta3`` given to the preset; ``None`` keeps its default
    """

    name: str
    preset: str
    beta3: float | None = None

    def make(self, params: Sequence[torch.Tensor], lr: float, betas: tuple[float, float]) -> DAmsGrad:
        """The optimizer of this variant, counting ``v_max`` replacements.

        :param params: the parameters
        :param lr: learning rate
        :param betas: ``(beta1, beta2)``
        """
        if self.preset in ADAM_VARIANTS:
            raise ValueError(f"{self.preset} trains SB3's default optimizer, not a DAmsGrad preset")
        kwargs: dict[str, Any] = {} if self.beta3 is None else {"beta3": self.beta3}
        return preset(self.preset)(params, lr=lr, betas=betas, track_replacements=True, **kwargs)

    def hyperparameters(self, betas: tuple[float, float] = (0.9, 0.999)) -> tuple[float | None, float]:
        """The ``(beta3, k_dof)`` this variant runs with (``beta3`` is ``None`` for torch Adam).

        :param betas: ``(beta1, beta2)``, which fix ``beta3`` of the Adam presets
        """
        if self.preset in ADAM_VARIANTS:
            return None, float("inf")
        beta3, k_dof = preset_hyperparameters(self.preset, betas)
        return (beta3 if self.beta3 is None else float(self.beta3)), k_dof

    @property
    def folder(self) -> str:
        """A file-system friendly form of the name."""
        return re.sub(r"[^A-Za-z0-9_.-]+", "_", self.name).strip("_")


def variant_argument(name: str, torch_adam: bool = True) -> str:
    """An argparse ``type`` for a variant name: the name unchanged, or a usage error that explains it.

    :param name: the name given on the command line
    :param torch_adam: whether ``torch-adam`` is accepted (the RL benchmark trains SB3's own Adam; the
        other experiments run DAmsGrad presets only)
    """
    try:
        variant = parse_variant(name)
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from None
    if variant.preset in ADAM_VARIANTS and not torch_adam:
        raise argparse.ArgumentTypeError("torch-adam is for `sb3-damsgrad rl`; here the variants are DAmsGrad presets")
    return name


def beta3_argument(text: str) -> float:
    """An argparse ``type`` for a ``beta3`` value: the number, or a usage error if it is not in [0, 1].

    :param text: the value given on the command line
    """
    try:
        return check_beta3(float(text))
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from None


def preset_variant_argument(name: str) -> str:
    """:func:`variant_argument` without ``torch-adam``.

    :param name: the name given on the command line
    """
    return variant_argument(name, torch_adam=False)


def add_variant_options(parser: argparse.ArgumentParser, variants: Sequence[str], beta3: Sequence[float], swept: str) -> None:
    """The ``--variants`` and ``--beta3`` options of an experiment on DAmsGrad presets (read them with
    :func:`expand_variants`).

    :param parser: the experiment's parser
    :param variants: the default variant names
    :param beta3: the default extra ``beta3`` values
    :param swept: what each extra ``beta3`` is added as, for the help text, e.g. ``"a td-AmsGrad variant"``
    """
    parser.add_argument(
        "--variants",
        nargs="+",
        type=preset_variant_argument,
        default=list(variants),
        metavar="NAME",
        help="preset names, optionally as PRESET(beta3=VALUE)",
    )
    parser.add_argument(
        "--beta3",
        nargs="*",
        type=beta3_argument,
        default=list(beta3),
        metavar="BETA3",
        help=f"extra beta3 values, each added as {swept} (none: give the option alone)",
    )


def _with_beta3(key: str, beta3: float) -> Variant:
    # repr is the shortest text that reads back as the same float: :g's 6 digits would read 0.9999995 back as 1
    beta3 = check_beta3(float(beta3))
    return Variant(f"{key}(beta3={beta3!r})", key, beta3)


def parse_variant(name: str) -> Variant:
    """A variant from its name: a preset name, optionally followed by ``(beta3=VALUE)`` with ``VALUE`` in
    [0, 1], or ``torch-adam``.

    :param name: e.g. ``"amsgrad"`` or ``"td-amsgrad(beta3=0.999)"``
    """
    match = _PATTERN.match(name)
    if match is None:
        raise ValueError(f"Cannot read variant name={name!r}: expected PRESET or PRESET(beta3=VALUE)")
    key = match.group(1).lower().replace("_", "-")
    if key in ADAM_VARIANTS:  # torch Adam, alone or with a peer's fix (adam-rel, reset-at-switch, adam-equal-betas)
        if match.group(2) is not None:
            raise ValueError(f"{key} takes no beta3")
        return Variant(key, key)
    preset(key)  # unknown presets fail here
    if match.group(2) is None:
        return Variant(key, key)
    return _with_beta3(key, float(match.group(2)))


def expand_variants(
    names: Sequence[str],
    extra_beta3: Sequence[float] = (),
    bases: Sequence[str] = ("d-amsgrad", "td-amsgrad"),
    betas: tuple[float, float] = (0.9, 0.999),
) -> list[Variant]:
    """The variants named, then each of ``bases`` for each extra ``beta3``, without repeats: a
    ``beta3`` a preset already has (``td-amsgrad(beta3=0.99999)``, or ``t-adam(beta3=0.999)`` at
    ``beta2 = 0.999``) is that preset, trained once. Two presets that meet at a ``beta3``
    (``td-amsgrad(beta3=0.999)`` is t-Adam there) stay two variants: a check of that boundary.

    :param names: variant names (see :func:`parse_variant`)
    :param extra_beta3: ``beta3`` values to add as ``BASE(beta3=...)``
    :param bases: the presets the extra ``beta3`` values apply to
    :param betas: ``(beta1, beta2)`` of the runs, which fix ``beta3`` of the Adam presets
    """
    swept = [_with_beta3(base, b) for b in extra_beta3 for base in bases]
    variants: dict[tuple[str, float | None], Variant] = {}
    for variant in [*(parse_variant(name) for name in names), *swept]:
        own = None if variant.preset in ADAM_VARIANTS else Variant(variant.preset, variant.preset).hyperparameters(betas)[0]
        same_as_preset = variant.beta3 is None or variant.beta3 == own
        # under the preset's own name, which the reports look the proposal up by
        plain = Variant(variant.preset, variant.preset) if same_as_preset else variant
        variants.setdefault((variant.preset, None if same_as_preset else variant.beta3), plain)
    return list(variants.values())


def timescale(variant: Variant, betas: tuple[float, float] = (0.9, 0.999)) -> dict[str, str]:
    """A report's cells for a DAmsGrad variant: its name, ``beta3``, the timescale ``1/(1-beta3)``
    over which its ``v_max`` forgets (in optimizer updates), and ``k_dof``.

    :param variant: a DAmsGrad variant (not torch Adam)
    :param betas: ``(beta1, beta2)``, which fix ``beta3`` of the Adam presets
    """
    beta3, k_dof = variant.hyperparameters(betas)
    if beta3 is None:
        raise ValueError(f"{variant.name} is not a DAmsGrad variant")
    return {
        "variant": display_name(variant.name),
        "beta3": f"{beta3:.12g}",  # not :g, whose 6 digits would show 0.9999995 as 1
        "1/(1-beta3)": "inf" if beta3 == 1.0 else f"{1.0 / (1.0 - beta3):.6g}",
        "k_dof": f"{k_dof:g}",
    }
