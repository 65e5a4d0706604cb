"""d-AmsGrad and the paper's six variants as optax optimizers, for SBX's ``optimizer_class``.

Each is a function of ``learning_rate`` and the hyperparameters that returns an
:class:`optax.GradientTransformation`, as :func:`optax.adam` is::

    from sbx import SAC
    from sb3_damsgrad.optax import td_amsgrad

    model = SAC("MlpPolicy", "Pendulum-v1", policy_kwargs=dict(optimizer_class=td_amsgrad))

The presets only change the defaults of ``b3`` and ``k_dof``, as the torch presets
(:data:`sb3_damsgrad.optim.presets.PRESET_DEFAULTS`) do; :func:`plain_adam` and :func:`t_adam` take
``b3 = b2`` unless given one.

``k_dof`` and ``weight_decay`` default to ``None`` (the preset's value, and 0) rather than to numbers:
:func:`optax.inject_hyperparams`, which SBX's SAC, TQC and PPO wrap ``optimizer_class`` in, injects each
numeric argument, defaults included, as a traced array. A ``None`` stays a Python value, so the compiled step knows
whether it runs t-Adam's momentum and weight decay at all, instead of choosing at run time (a
``lax.cond``) and adding ``0 * theta`` to every gradient.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import jax
import numpy as np
import optax

from sb3_damsgrad.optax.transform import check_hyperparameters, concrete, scale_by_damsgrad

__all__ = [
    "PRESETS",
    "amsgrad",
    "damsgrad",
    "plain_adam",
    "preset",
    "t_adam",
    "t_amsgrad",
    "td_amsgrad",
]


def _check_learning_rate(learning_rate: Any) -> None:
    """Raise a ``ValueError`` naming ``learning_rate`` unless it is a schedule or a concrete number >= 0."""
    if callable(learning_rate):
        return
    number = concrete(learning_rate)
    if number is None:
        return
    if isinstance(number, (bool, np.bool_)) or not isinstance(number, (int, float)) or not 0.0 <= number < math.inf:
        raise ValueError(f"Invalid learning_rate={learning_rate!r}: it must be finite and >= 0, or a schedule")


def _add_weight_decay(weight_decay: Any) -> optax.GradientTransformation:
    """``g + weight_decay * theta``, torch's ``weight_decay`` (L2 added to the gradient before the moments).

    A Python ``0.0`` is a no-op that needs no params; a traced one (``inject_hyperparams``) needs them.
    """

    def update_fn(updates: optax.Updates, state: optax.EmptyState, params: optax.Params | None = None) -> tuple:
        if isinstance(weight_decay, (int, float)) and weight_decay == 0:
            return updates, state
        if params is None:
            raise ValueError("weight_decay needs the params: call update(updates, state, params)")
        return jax.tree.map(lambda g, p: g + weight_decay * p, updates, params), state

    return optax.GradientTransformation(lambda _: optax.EmptyState(), update_fn)


def damsgrad(
    learning_rate: optax.ScalarOrSchedule = 1e-3,
    b1: float = 0.9,
    b2: float = 0.999,
    b3: float = 0.99999,
    eps: float = 1e-8,
    weight_decay: float | None = None,
    k_dof: float | None = None,
    *,
    track_replacements: bool = False,
    track_every: int = 10,
) -> optax.GradientTransformation:
    """d-AmsGrad (Kobayashi): AMSGrad whose maximum second momentum decays by ``b3`` per step.

    The arguments are :class:`sb3_damsgrad.DAmsGrad`'s (``b1, b2`` for ``betas``, ``learning_rate`` for
    ``lr``, which may be an optax schedule); see :func:`~sb3_damsgrad.optax.scale_by_damsgrad`.

    :param learning_rate: learning rate, or a schedule of the step count
    :param b1: decay rate of the first momentum, in [0, 1)
    :param b2: decay rate of the second momentum, in [0, 1)
    :param b3: decay rate of the maximum second momentum, in [0, 1]
    :param eps: term added to the denominator, and to ``v`` in t-Adam's distance
    :param weight_decay: L2 penalty added to the update before the moments, as torch's ``weight_decay``;
        ``None`` is 0
    :param k_dof: t-Adam's degrees of freedom per element; ``math.inf`` gives the usual momentum; ``None``
        is the preset's value (``math.inf`` here)
    :param track_replacements: count the ``v_max`` replacements in the state (see ``scale_by_damsgrad``),
        for :class:`~sb3_damsgrad.optax.VmaxReplacementCallback`; off by default, as in the torch class
    :param track_every: count them on every this many steps only
    :raises ValueError: naming the first invalid hyperparameter
    """
    weight_decay = 0.0 if weight_decay is None else weight_decay
    k_dof = math.inf if k_dof is None else k_dof
    _check_learning_rate(learning_rate)
    check_hyperparameters(b1, b2, b3, eps, k_dof, weight_decay)
    return optax.chain(
        _add_weight_decay(weight_decay),
        scale_by_damsgrad(b1, b2, b3, eps, k_dof, track_replacements=track_replacements, track_every=track_every),
        optax.scale_by_learning_rate(learning_rate),
    )


def plain_adam(
    learning_rate: optax.ScalarOrSchedule = 1e-3,
    b1: float = 0.9,
    b2: float = 0.999,
    b3: float | None = None,
    eps: float = 1e-8,
    weight_decay: float | None = None,
    k_dof: float | None = None,
    *,
    track_replacements: bool = False,
    track_every: int = 10,
) -> optax.GradientTransformation:
    """Adam (``b3 = b2``), with the optional replacement counts (``track_replacements=True``); it steps as
    torch's Adam does. Arguments: :func:`damsgrad`'s."""
    b3 = b2 if b3 is None else b3
    return damsgrad(
        learning_rate, b1, b2, b3, eps, weight_decay, k_dof, track_replacements=track_replacements, track_every=track_every
    )


def amsgrad(
    learning_rate: optax.ScalarOrSchedule = 1e-3,
    b1: float = 0.9,
    b2: float = 0.999,
    b3: float = 1.0,
    eps: float = 1e-8,
    weight_decay: float | None = None,
    k_dof: float | None = None,
    *,
    track_replacements: bool = False,
    track_every: int = 10,
) -> optax.GradientTransformation:
    """AMSGrad (``b3 = 1``) in torch's convention (the maximum of the raw ``v``, unlike :func:`optax.amsgrad`).
    Arguments: :func:`damsgrad`'s."""
    return damsgrad(
        learning_rate, b1, b2, b3, eps, weight_decay, k_dof, track_replacements=track_replacements, track_every=track_every
    )


def t_adam(
    learning_rate: optax.ScalarOrSchedule = 1e-3,
    b1: float = 0.9,
    b2: float = 0.999,
    b3: float | None = None,
    eps: float = 1e-8,
    weight_decay: float | None = None,
    k_dof: float | None = None,
    *,
    track_replacements: bool = False,
    track_every: int = 10,
) -> optax.GradientTransformation:
    """t-Adam: Student-t first momentum (``k_dof = 1``), ``b3 = b2``. Arguments: :func:`damsgrad`'s."""
    b3 = b2 if b3 is None else b3
    k_dof = 1.0 if k_dof is None else k_dof
    return damsgrad(
        learning_rate, b1, b2, b3, eps, weight_decay, k_dof, track_replacements=track_replacements, track_every=track_every
    )


def t_amsgrad(
    learning_rate: optax.ScalarOrSchedule = 1e-3,
    b1: float = 0.9,
    b2: float = 0.999,
    b3: float = 1.0,
    eps: float = 1e-8,
    weight_decay: float | None = None,
    k_dof: float | None = None,
    *,
    track_replacements: bool = False,
    track_every: int = 10,
) -> optax.GradientTransformation:
    """t-AmsGrad: t-Adam's momentum (``k_dof = 1``) with AMSGrad (``b3 = 1``). Arguments: :func:`damsgrad`'s."""
    k_dof = 1.0 if k_dof is None else k_dof
    return damsgrad(
        learning_rate, b1, b2, b3, eps, weight_decay, k_dof, track_replacements=track_replacements, track_every=track_every
    )


def td_amsgrad(
    learning_rate: optax.ScalarOrSchedule = 1e-3,
    b1: float = 0.9,
    b2: float = 0.999,
    b3: float = 0.99999,
    eps: float = 1e-8,
    weight_decay: float | None = None,
    k_dof: float | None = None,
    *,
    track_replacements: bool = False,
    track_every: int = 10,
) -> optax.GradientTransformation:
    """td-AmsGrad, the paper's proposal: t-Adam's momentum (``k_dof = 1``) with d-AmsGrad (``b3 = 0.99999``).
    Arguments: :func:`damsgrad`'s."""
    k_dof = 1.0 if k_dof is None else k_dof
    return damsgrad(
        learning_rate, b1, b2, b3, eps, weight_decay, k_dof, track_replacements=track_replacements, track_every=track_every
    )


#: the six variants by the names of :data:`sb3_damsgrad.PRESETS`
PRESETS: dict[str, Callable[..., optax.GradientTransformation]] = {
    "adam": plain_adam,
    "amsgrad": amsgrad,
    "d-amsgrad": damsgrad,
    "t-adam": t_adam,
    "t-amsgrad": t_amsgrad,
    "td-amsgrad": td_amsgrad,
}


def preset(name: str) -> Callable[..., optax.GradientTransformation]:
    """The optax optimizer of a named variant (case and ``_``/``-`` do not matter).

    :param name: one of ``adam``, ``amsgrad``, ``d-amsgrad``, ``t-adam``, ``t-amsgrad``, ``td-amsgrad``
    """
    key = name.strip().lower().replace("_", "-") if isinstance(name, str) else None
    if key not in PRESETS:
        raise ValueError(f"Unknown optimizer variant name={name!r}; choose one of {sorted(PRESETS)}")
    return PRESETS[key]
