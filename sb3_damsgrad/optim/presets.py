"""The paper's six optimizer variants as named presets of :class:`~sb3_damsgrad.DAmsGrad`.

Each preset is a subclass that only changes the defaults of ``beta3`` and ``k_dof``, so it can be
passed as SB3's ``optimizer_class``, pickled with a saved agent, and looked up by name::

    optimizer_class = TdAmsGrad
    optimizer_class = preset("td-amsgrad")

:data:`PRESET_DEFAULTS` holds each preset's ``beta3`` and ``k_dof``; :func:`preset_hyperparameters`
reads them for given ``betas`` without building an optimizer.
"""

from __future__ import annotations

import inspect
import math
from typing import Any, NamedTuple

from torch import Tensor
from torch.optim.optimizer import ParamsT

from sb3_damsgrad.optim.damsgrad import NO_PARAMS, DAmsGrad, validate_hyperparameters
from sb3_damsgrad.optim.validation import validate_nonfinite

__all__ = [
    "PRESETS",
    "PRESET_DEFAULTS",
    "SAME_AS_BETA2",
    "AmsGrad",
    "PlainAdam",
    "PresetDefaults",
    "TAdam",
    "TAmsGrad",
    "TdAmsGrad",
    "optimizer_defaults",
    "preset",
    "preset_hyperparameters",
]

#: ``beta3`` value meaning "equal to beta2": the Adam end of the family, whatever ``betas`` is given
SAME_AS_BETA2 = "beta2"


class PresetDefaults(NamedTuple):
    """The defaults a preset gives :class:`DAmsGrad`.

    :param beta3: ``beta3``, or :data:`SAME_AS_BETA2` for the Adam end (``beta3 = beta2``)
    :param k_dof: t-Adam's degrees of freedom (``math.inf``: the usual momentum)
    """

    beta3: float | str
    k_dof: float


def _beta2(betas: Any) -> Any:
    """``beta2`` of a pair ``betas``; ``None`` for anything else, which DAmsGrad refuses, naming ``betas``."""
    return betas[1] if isinstance(betas, (tuple, list)) and len(betas) == 2 else None


class _FollowsBeta2(DAmsGrad):
    """A preset whose ``beta3`` is ``beta2``: Adam's end of the family, for every param group."""

    def add_param_group(self, param_group: dict[str, Any]) -> None:
        """Add a param group; one with its own ``betas`` gets its own ``beta3 = beta2`` (Adam at its beta2).

        :param param_group: the group: ``params`` and any hyperparameter to override
        """
        own = _beta2(param_group.get("betas"))
        if "beta3" not in param_group and own is not None:
            param_group["beta3"] = own
        super().add_param_group(param_group)

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        """Load a state dict; a group saved without ``beta3`` (torch Adam's) is Adam at the beta2 it loaded.

        :param state_dict: the state dict
        """
        super().load_state_dict(state_dict)
        for group, saved in zip(self.param_groups, state_dict["param_groups"]):
            if "beta3" not in saved:
                group["beta3"] = group["betas"][1]


class PlainAdam(_FollowsBeta2):
    """Adam (``beta3 = beta2``), with v_max replacement diagnostics.

    :class:`DAmsGrad` with ``beta3`` equal to ``beta2`` (per param group) and ``k_dof = inf``; it steps as
    :class:`torch.optim.Adam` does. The arguments are :class:`DAmsGrad`'s, in the same order.
    """

    def __init__(
        self,
        params: ParamsT = NO_PARAMS,
        lr: float | Tensor = 1e-3,
        betas: tuple[float, float] = (0.9, 0.999),
        beta3: float | None = None,
        eps: float = 1e-8,
        weight_decay: float = 0.0,
        k_dof: float = math.inf,
        **kwargs: Any,
    ) -> None:
        beta3 = _beta2(betas) if beta3 is None else beta3
        super().__init__(params, lr, betas, beta3, eps, weight_decay, k_dof, **kwargs)


class AmsGrad(DAmsGrad):
    """AMSGrad (``beta3 = 1``): :class:`DAmsGrad` whose ``v_max`` never decays, as
    ``torch.optim.Adam(amsgrad=True)``. The arguments are :class:`DAmsGrad`'s, in the same order."""

    def __init__(
        self,
        params: ParamsT = NO_PARAMS,
        lr: float | Tensor = 1e-3,
        betas: tuple[float, float] = (0.9, 0.999),
        beta3: float = 1.0,
        eps: float = 1e-8,
        weight_decay: float = 0.0,
        k_dof: float = math.inf,
        **kwargs: Any,
    ) -> None:
        super().__init__(params, lr, betas, beta3, eps, weight_decay, k_dof, **kwargs)


class TAdam(_FollowsBeta2):
    """t-Adam: Student-t first momentum (``k_dof = 1``), ``beta3 = beta2`` (per param group).
    The arguments are :class:`DAmsGrad`'s, in the same order."""

    def __init__(
        self,
        params: ParamsT = NO_PARAMS,
        lr: float | Tensor = 1e-3,
        betas: tuple[float, float] = (0.9, 0.999),
        beta3: float | None = None,
        eps: float = 1e-8,
        weight_decay: float = 0.0,
        k_dof: float = 1.0,
        **kwargs: Any,
    ) -> None:
        beta3 = _beta2(betas) if beta3 is None else beta3
        super().__init__(params, lr, betas, beta3, eps, weight_decay, k_dof, **kwargs)


class TAmsGrad(DAmsGrad):
    """t-AmsGrad: t-Adam's momentum (``k_dof = 1``) with AMSGrad (``beta3 = 1``).
    The arguments are :class:`DAmsGrad`'s, in the same order."""

    def __init__(
        self,
        params: ParamsT = NO_PARAMS,
        lr: float | Tensor = 1e-3,
        betas: tuple[float, float] = (0.9, 0.999),
        beta3: float = 1.0,
        eps: float = 1e-8,
        weight_decay: float = 0.0,
        k_dof: float = 1.0,
        **kwargs: Any,
    ) -> None:
        super().__init__(params, lr, betas, beta3, eps, weight_decay, k_dof, **kwargs)


class TdAmsGrad(DAmsGrad):
    """td-AmsGrad, the paper's proposal: t-Adam's momentum (``k_dof = 1``) with d-AmsGrad
    (``beta3 = 0.99999``). The arguments are :class:`DAmsGrad`'s, in the same order."""

    def __init__(
        self,
        params: ParamsT = NO_PARAMS,
        lr: float | Tensor = 1e-3,
        betas: tuple[float, float] = (0.9, 0.999),
        beta3: float = 0.99999,
        eps: float = 1e-8,
        weight_decay: float = 0.0,
        k_dof: float = 1.0,
        **kwargs: Any,
    ) -> None:
        super().__init__(params, lr, betas, beta3, eps, weight_decay, k_dof, **kwargs)


#: the six variants by the names the paper and the YAMLs use
PRESETS: dict[str, type[DAmsGrad]] = {
    "adam": PlainAdam,
    "amsgrad": AmsGrad,
    "d-amsgrad": DAmsGrad,
    "t-adam": TAdam,
    "t-amsgrad": TAmsGrad,
    "td-amsgrad": TdAmsGrad,
}


def _signature_defaults(cls: type[DAmsGrad]) -> PresetDefaults:
    """A preset's ``beta3`` and ``k_dof`` as its constructor's signature gives them (``beta3=None``: beta2)."""
    parameters = inspect.signature(cls).parameters
    beta3 = parameters["beta3"].default
    return PresetDefaults(SAME_AS_BETA2 if beta3 is None else beta3, parameters["k_dof"].default)


#: each variant's defaults, by the names the paper and the YAMLs use, read from the classes' signatures
PRESET_DEFAULTS: dict[str, PresetDefaults] = {name: _signature_defaults(cls) for name, cls in PRESETS.items()}


def _key(name: str) -> str:
    key = name.strip().lower().replace("_", "-") if isinstance(name, str) else None
    if key not in PRESETS:
        raise ValueError(f"Unknown optimizer variant name={name!r}; choose one of {sorted(PRESETS)}")
    return key


def preset(name: str) -> type[DAmsGrad]:
    """The optimizer class of a named variant (case and ``_``/``-`` do not matter).

    :param name: one of ``adam``, ``amsgrad``, ``d-amsgrad``, ``t-adam``, ``t-amsgrad``, ``td-amsgrad``
    """
    return PRESETS[_key(name)]


def preset_hyperparameters(name: str, betas: tuple[float, float] = (0.9, 0.999)) -> tuple[float, float]:
    """The ``(beta3, k_dof)`` a named variant runs with at ``betas``.

    :param name: a preset name (see :func:`preset`)
    :param betas: ``(beta1, beta2)``, which fix ``beta3`` of the Adam presets
    """
    beta3, k_dof = PRESET_DEFAULTS[_key(name)]
    return float(betas[1] if beta3 == SAME_AS_BETA2 else beta3), float(k_dof)


def optimizer_defaults(cls: type[DAmsGrad], **kwargs: Any) -> dict[str, Any]:
    """The hyperparameters (``lr``, ``betas``, ``beta3``, ``eps``, ``weight_decay``, ``k_dof`` and the
    path flags) that ``cls(params, **kwargs)`` would give its param groups, checked as the constructor
    checks them, without building an optimizer.

    :param cls: :class:`DAmsGrad` or a subclass whose constructor passes its arguments on to it
    :param kwargs: the keyword arguments the class would be given
    :raises TypeError: for a keyword the class does not take
    :raises ValueError: naming the first invalid hyperparameter
    """
    bound = inspect.signature(cls).bind_partial(**kwargs)
    bound.apply_defaults()
    known = inspect.signature(DAmsGrad).parameters
    passed_on = bound.arguments.pop("kwargs", {})  # what the class hands on to DAmsGrad, which must take it
    for name in passed_on:
        if name not in known:
            raise TypeError(f"{cls.__name__}() got an unexpected keyword argument {name!r}")
    values = {**passed_on, **bound.arguments}
    own = inspect.signature(DAmsGrad).bind_partial(**{k: v for k, v in values.items() if k in known and k != "params"})
    own.apply_defaults()
    group = dict(own.arguments)
    group.pop("params", None)
    for flag in ("track_replacements", "track_every"):
        group.pop(flag, None)
    validate_nonfinite(group.pop("nonfinite", "isolate"))  # the optimizer's, not a param group's
    if group["beta3"] is None:  # the presets whose beta3 follows beta2
        group["beta3"] = _beta2(group["betas"])
    if isinstance(group["betas"], list):
        group["betas"] = tuple(group["betas"])
    validate_hyperparameters(group)
    return group
