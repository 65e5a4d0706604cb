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


def _make_preset(name: str, summary: str, *, beta3: float | str, k_dof: float) -> type[DAmsGrad]:
    def __init__(self: DAmsGrad, params: ParamsT, lr: float = 1e-3, **kwargs: Any) -> None:
        kwargs.setdefault("k_dof", k_dof)
        if "beta3" not in kwargs:
            kwargs["beta3"] = kwargs.get("betas", (0.9, 0.999))[1] if beta3 == SAME_AS_BETA2 else beta3
        DAmsGrad.__init__(self, params, lr=lr, **kwargs)

    shown_beta3 = "beta2" if beta3 == SAME_AS_BETA2 else beta3
    doc = (
        f"{summary}\n\n:class:`DAmsGrad` with the defaults ``beta3={shown_beta3}``, ``k_dof={k_dof}``; "
        "every argument of :class:`DAmsGrad` can still be given.\n\n"
        ":param params: iterable of parameters or param groups\n:param lr: learning rate\n"
        ":param kwargs: any other keyword argument of :class:`DAmsGrad`\n"
    )
    cls = type(name, (DAmsGrad,), {"__init__": __init__, "__doc__": doc, "__module__": __name__})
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
    key = name.strip().lower().replace("_", "-")
    if key not in PRESETS:
        raise ValueError(f"Unknown optimizer variant name={name!r}; choose one of {sorted(PRESETS)}")
    return PRESETS[key]
