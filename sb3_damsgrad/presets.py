"""The paper's six optimizer variants as named presets of :class:`~sb3_damsgrad.DAmsGrad`.

Each preset is a subclass that only changes the defaults of ``beta3`` and ``k_dof``, so it can be
passed as SB3's ``optimizer_class``, pickled with a saved agent, and looked up by name::

    optimizer_class = TdAmsGrad
    optimizer_class = preset("td-amsgrad")
"""

from __future__ import annotations

import math
from typing import Any

from torch.optim.optimizer import ParamsT

from sb3_damsgrad.optimizer import DAmsGrad

__all__ = ["PRESETS", "AmsGrad", "PlainAdam", "TAdam", "TAmsGrad", "TdAmsGrad", "preset"]

#: ``beta3`` value meaning "equal to beta2": the Adam end of the family, whatever ``betas`` is given
SAME_AS_BETA2 = "beta2"


#: DAmsGrad's positional arguments after ``params``, in order
_POSITIONAL = ("lr", "betas", "beta3", "eps", "weight_decay", "k_dof")


def _beta2(betas: Any) -> Any:
    """``beta2`` of a pair ``betas``; ``None`` for anything else, which DAmsGrad refuses, naming ``betas``."""
    return betas[1] if isinstance(betas, (tuple, list)) and len(betas) == 2 else None


def _make_preset(name: str, summary: str, *, beta3: float | str, k_dof: float) -> type[DAmsGrad]:
    follows_beta2 = beta3 == SAME_AS_BETA2

    def __init__(self: DAmsGrad, params: ParamsT, *args: Any, **kwargs: Any) -> None:
        if len(args) > len(_POSITIONAL):
            raise TypeError(f"{name}() takes at most {len(_POSITIONAL) + 1} positional arguments ({len(args) + 1} given)")
        for key, value in zip(_POSITIONAL, args):
            if key in kwargs:
                raise TypeError(f"{name}() got multiple values for argument {key!r}")
            kwargs[key] = value
        kwargs.setdefault("k_dof", k_dof)
        if "beta3" not in kwargs:
            own = _beta2(kwargs.get("betas", (0.9, 0.999))) if follows_beta2 else beta3
            if own is not None:
                kwargs["beta3"] = own
        DAmsGrad.__init__(self, params, **kwargs)

    def add_param_group(self: DAmsGrad, param_group: dict[str, Any]) -> None:
        # a group with its own betas is Adam at its own beta2
        own = _beta2(param_group.get("betas"))
        if "beta3" not in param_group and own is not None:
            param_group["beta3"] = own
        DAmsGrad.add_param_group(self, param_group)

    def load_state_dict(self: DAmsGrad, state_dict: dict[str, Any]) -> None:
        DAmsGrad.load_state_dict(self, state_dict)
        # a group loaded without beta3 (torch Adam's) is Adam at the beta2 it loaded
        for group, saved in zip(self.param_groups, state_dict["param_groups"]):
            if "beta3" not in saved:
                group["beta3"] = group["betas"][1]

    shown_beta3 = "beta2" if follows_beta2 else beta3
    doc = (
        f"{summary}\n\n:class:`DAmsGrad` with the defaults ``beta3={shown_beta3}``, ``k_dof={k_dof}``; "
        "every argument of :class:`DAmsGrad` can still be given, in the same order."
        + (" A param group with its own ``betas`` gets its own ``beta3 = beta2``." if follows_beta2 else "")
        + "\n\n:param params: iterable of parameters or param groups\n"
        ":param args: :class:`DAmsGrad`'s positional arguments after ``params`` (``lr``, ``betas``, ...)\n"
        ":param kwargs: any other keyword argument of :class:`DAmsGrad`\n"
    )
    namespace: dict[str, Any] = {"__init__": __init__, "__doc__": doc, "__module__": __name__}
    if follows_beta2:
        namespace.update(add_param_group=add_param_group, load_state_dict=load_state_dict)
    cls = type(name, (DAmsGrad,), namespace)
    cls.__qualname__ = name
    return cls


PlainAdam = _make_preset(
    "PlainAdam", "Adam (beta3 = beta2), with v_max replacement diagnostics.", beta3=SAME_AS_BETA2, k_dof=math.inf
)
AmsGrad = _make_preset("AmsGrad", "AMSGrad (beta3 = 1).", beta3=1.0, k_dof=math.inf)
TAdam = _make_preset("TAdam", "t-Adam: Student-t first momentum (k_dof = 1), beta3 = beta2.", beta3=SAME_AS_BETA2, k_dof=1.0)
TAmsGrad = _make_preset("TAmsGrad", "t-AmsGrad: t-Adam's momentum with AMSGrad (beta3 = 1).", beta3=1.0, k_dof=1.0)
TdAmsGrad = _make_preset(
    "TdAmsGrad",
    "td-AmsGrad, the paper's proposal: t-Adam's momentum with d-AmsGrad (beta3 = 0.99999).",
    beta3=0.99999,
    k_dof=1.0,
)

#: the six variants by the names the paper and the YAMLs use
PRESETS: dict[str, type[DAmsGrad]] = {
    "adam": PlainAdam,
    "amsgrad": AmsGrad,
    "d-amsgrad": DAmsGrad,
    "t-adam": TAdam,
    "t-amsgrad": TAmsGrad,
    "td-amsgrad": TdAmsGrad,
}


def preset(name: str) -> type[DAmsGrad]:
    """The optimizer class of a named variant (case and ``_``/``-`` do not matter).

    :param name: one of ``adam``, ``amsgrad``, ``d-amsgrad``, ``t-adam``, ``t-amsgrad``, ``td-amsgrad``
    """
    key = name.strip().lower().replace("_", "-") if isinstance(name, str) else None
    if key not in PRESETS:
        raise ValueError(f"Unknown optimizer variant name={name!r}; choose one of {sorted(PRESETS)}")
    return PRESETS[key]
