"""d-AmsGrad as an optax gradient transformation: :func:`scale_by_damsgrad` and its state.

Per leaf ``theta`` of the params pytree, with update ``g`` at step ``t`` (the equations of
:class:`sb3_damsgrad.DAmsGrad`, in torch's convention)::

    m     <- m + (1 - beta1) * (g - m)                (k_dof = inf)
    m     <- m + (1 - beta_w) * (g - m)               (k_dof finite: t-Adam's Student-t momentum)
    v     <- beta2 * v + (1 - beta2) * g**2
    v_max <- max(beta3 * v_max, v)                    (the raw v: bias correction comes after)
    u     <- m / (sqrt(v_max) / sqrt(1 - beta2**t) + eps) / (1 - beta1**t)

t-Adam's weight runs per leaf, as it runs per tensor in torch: ``w = (k_dof + 1) * d /
(k_dof * d + sum((g - m)**2 / (v + eps)))`` over the leaf's ``d`` elements, ``1 - beta_w = w / (W + w)``,
``W <- beta1 * (W + w)``.

:func:`optax.scale_by_amsgrad` differs in where the bias correction goes: it keeps the maximum of
the bias-corrected ``v / (1 - beta2**t)``, where this transformation (and torch's
``Adam(amsgrad=True)``) keeps the maximum of the raw ``v`` and corrects it at the current step. The
two agree only where that maximum is the current ``v`` (``v`` not decreasing), or where no
correction applies (``beta2 = 0``); early in training optax's maximum holds the larger,
earlier-corrected values.
"""

from __future__ import annotations

import math
import numbers
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

__all__ = ["ScaleByDAmsGradState", "check_hyperparameters", "concrete", "scale_by_damsgrad"]


class ScaleByDAmsGradState(NamedTuple):
    """The state of :func:`scale_by_damsgrad`.

    :param count: steps taken (int32, as optax counts)
    :param mu: first momentum ``m``, one array per leaf
    :param nu: second momentum ``v``, one array per leaf
    :param nu_max: the decaying maximum of the raw ``v``, one array per leaf
    :param t_weight: t-Adam's accumulated weight ``W`` of every leaf, as one vector with an entry per leaf in
        the order of ``jax.tree.leaves`` (``beta1 / (1 - beta1)`` and unchanged with ``k_dof = inf``); it is
        in the widest accumulation dtype of the leaves (float32 for half precision), and each leaf's ``W`` is
        computed in its own, which the wider dtype holds exactly
    :param replaced: per leaf, the elements whose ``v_max`` was replaced by ``v`` summed over the counted
        steps, as one uint32 vector in the order of ``jax.tree.leaves`` that wraps around (read differences
        modulo 2**32; see :func:`~sb3_damsgrad.optax.replacement_counts`); an empty tuple where nothing is
        counted
    :param counted: the steps counted so far (every ``track_every``-th step), int32
    """

    count: jax.Array  # type: ignore[assignment]  # optax's name for it, over tuple.count
    mu: optax.Updates
    nu: optax.Updates
    nu_max: optax.Updates
    t_weight: optax.Updates
    replaced: optax.Updates
    counted: jax.Array


_HALF = (jnp.float16, jnp.bfloat16)


def concrete(value: Any) -> Any:
    """``value`` as a Python number where it is a concrete scalar (a number, or an array of one element), or
    ``None`` where it is traced, known only inside a jitted function (``optax.inject_hyperparams`` under
    ``jax.jit``). Anything else comes back as it is.

    :param value: a hyperparameter
    """
    if isinstance(value, jax.core.Tracer):
        return None
    if isinstance(value, (jax.Array, np.ndarray, np.generic)) and np.size(value) == 1:
        array = np.asarray(value)
        return array.item() if array.dtype != np.bool_ else value
    return value


def _is_number(value: Any) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_))


def _check(name: str, value: Any, low: float, high: float, *, high_open: bool, rule: str) -> None:
    """Raise a ``ValueError`` naming ``name`` unless the concrete ``value`` lies in [low, high) or [low, high]."""
    if value is None:
        raise ValueError(f"Invalid {name}=None: it must be a number; {rule}")
    number = concrete(value)
    if number is None:  # traced: checked where it was concrete (at init), never inside jit
        return
    inside = _is_number(number) and low <= number and (number < high if high_open else number <= high)
    if not inside:
        raise ValueError(f"Invalid {name}={value!r}: {rule}")


def check_hyperparameters(b1: Any, b2: Any, b3: Any, eps: Any, k_dof: Any, weight_decay: Any = 0.0) -> None:
    """Raise a ``ValueError`` naming the first invalid hyperparameter, as :class:`sb3_damsgrad.DAmsGrad`
    checks them; traced values (inside ``jax.jit``) are skipped.

    :param b1: decay rate of ``m``, in [0, 1)
    :param b2: decay rate of ``v``, in [0, 1)
    :param b3: decay rate of ``v_max``, in [0, 1]
    :param eps: denominator term, finite and >= 0
    :param k_dof: t-Adam's degrees of freedom per element, > 0 (``math.inf``: the usual momentum)
    :param weight_decay: L2 penalty, finite and >= 0
    """
    _check("b1", b1, 0.0, 1.0, high_open=True, rule="it must lie in [0, 1)")
    _check("b2", b2, 0.0, 1.0, high_open=True, rule="it must lie in [0, 1)")
    _check("b3", b3, 0.0, 1.0, high_open=False, rule="it must lie in [0, 1]")
    _check("eps", eps, 0.0, math.inf, high_open=True, rule="it must be finite and >= 0")
    number = concrete(k_dof)
    if k_dof is None or (number is not None and not (_is_number(number) and number > 0.0)):
        raise ValueError(f"Invalid k_dof={k_dof!r}: it must be > 0 (math.inf for the usual momentum)")
    _check("weight_decay", weight_decay, 0.0, math.inf, high_open=True, rule="it must be finite and >= 0")


def _accumulation_dtype(dtype: Any) -> Any:
    """The dtype of t-Adam's reduction and weight: float32 for half precision, as in torch."""
    return jnp.float32 if dtype in _HALF else dtype


def _cast(value: Any, dtype: Any) -> Any:
    """A Python number stays one (weakly typed: it takes each leaf's dtype); an array is cast to ``dtype``."""
    return value if isinstance(value, (int, float)) else jnp.asarray(value).astype(dtype)


def _one_minus_power(base: Any, count: jax.Array) -> jax.Array:
    """``1 - base**count`` as ``-expm1(count * log(base))``: accurate in float32 too, where ``1 - 0.999**1``
    computed from a float32 power is off by 1e-5 relative. A Python ``base`` is logged in double precision."""
    log_base: Any
    if isinstance(base, (int, float)):
        log_base = math.log(base) if base > 0 else -math.inf
    else:
        log_base = jnp.log(jnp.asarray(base, count.dtype))
    return -jnp.expm1(count * log_base)


#: a float32 sum of 0s and 1s is exact in any order while it stays <= 2**24
_EXACT_COUNT = 1 << 24


def _count_equal(a: jax.Array, b: jax.Array) -> jax.Array:
    """The number of elements where ``a == b``, as uint32. Summed as float32 over rows of at most 2**24
    elements, where every partial sum is an exact integer: XLA fuses it into the loop that computes
    ``a`` (``count_nonzero``'s integer sum stays a separate pass, as slow as the update itself)."""
    hits = (a == b).reshape(-1).astype(jnp.float32)
    rows = hits.size // _EXACT_COUNT
    if rows == 0:
        return jnp.sum(hits).astype(jnp.uint32)
    full = jnp.sum(hits[: rows * _EXACT_COUNT].reshape(rows, _EXACT_COUNT), axis=1).astype(jnp.uint32)
    return jnp.sum(full, dtype=jnp.uint32) + jnp.sum(hits[rows * _EXACT_COUNT :]).astype(jnp.uint32)


def _count_replacements(
    state: ScaleByDAmsGradState, nu_max: Any, nu: Any, count: jax.Array, track: bool, every: Any
) -> tuple[Any, jax.Array]:
    """The replacement counters after this step: on every ``every``-th step (a ``lax.cond``, so the
    other steps skip the pass over ``v`` and ``v_max``) each leaf adds its elements where ``v_max == v``
    to its entry of the counter vector."""
    if not track:
        return state.replaced, state.counted

    def counted(_: Any) -> tuple[Any, jax.Array]:
        counts = [_count_equal(vm, v) for vm, v in zip(jax.tree.leaves(nu_max), jax.tree.leaves(nu))]
        return state.replaced + (jnp.stack(counts) if counts else 0), state.counted + 1

    if isinstance(every, int) and every == 1:
        return counted(None)
    return jax.lax.cond(count % every == 0, counted, lambda _: (state.replaced, state.counted), None)


def _lerp(start: jax.Array, end: jax.Array, weight: Any) -> jax.Array:
    """``torch.lerp``: ``start + weight * (end - start)`` where ``|weight| < 0.5``, else
    ``end - (end - start) * (1 - weight)``, the form that is exact at ``weight = 1``."""
    if isinstance(weight, (int, float)):
        return start + weight * (end - start) if abs(weight) < 0.5 else end - (end - start) * (1.0 - weight)
    near_start = jnp.abs(weight) < 0.5
    base = jnp.where(near_start, start, end)
    coefficient = jnp.where(near_start, weight, weight - 1)
    return base + coefficient * (end - start)


def _squared_distance(g: jax.Array, m: jax.Array, v: jax.Array, eps: Any, acc: Any) -> jax.Array:
    """A leaf's ``sum((g - m)^2 / (v + eps))`` in its accumulation dtype ``acc``, with torch's single-tensor arithmetic."""
    # m - g (squared, the same number as g - m), and eps through a barrier with g: XLA then shares neither
    # g - m nor a broadcast eps with the update's loops or another leaf's reduction, where it would write
    # them out to memory for the reduction (an extra pass over memory each)
    diff = m.astype(acc) - g.astype(acc)
    _, own_eps = jax.lax.optimization_barrier((g, jnp.asarray(eps).astype(acc)))
    return jnp.sum(diff * diff / (v.astype(acc) + own_eps))


def _t_weights(updates: Any, mu: Any, nu: Any, t_weight: jax.Array, *, b1: Any, eps: Any, k_dof: Any) -> tuple[Any, Any]:
    """t-Adam's ``1 - beta_w`` (in each leaf's dtype) of every leaf and the new vector of ``W``, from ``m`` and ``v``
    of the previous step, with torch's single-tensor arithmetic.

    Each leaf's distance is its own reduction; the weights' scalar algebra runs on the vector of every leaf's
    distance (one vector per accumulation dtype), and ``W`` stays one vector: under XLA on the CPU each fused
    loop, and each array in and out of a jitted step, costs some µs however small, and leaf by leaf that
    algebra would be three loops and two arrays per leaf.
    """
    g_leaves, treedef = jax.tree.flatten(updates)
    m_leaves, v_leaves = jax.tree.leaves(mu), jax.tree.leaves(nu)  # (the structure of updates)
    weights: list[Any] = [None] * len(g_leaves)
    groups: dict[Any, list[int]] = {}
    for i, m in enumerate(m_leaves):  # the params' dtype (m keeps it), as in torch and the check at init
        groups.setdefault(jnp.dtype(_accumulation_dtype(m.dtype)), []).append(i)
    whole = len(groups) == 1  # every leaf in one dtype: the vector needs no gather or scatter
    totals = jnp.asarray(t_weight)  # (a state on the host holds numpy arrays)
    new_totals = totals
    for acc, indices in groups.items():
        sums = jnp.stack([_squared_distance(g_leaves[i], m_leaves[i], v_leaves[i], eps, acc) for i in indices])
        d = [float(max(g_leaves[i].size, 1)) for i in indices]  # an empty leaf's weight counts as a 1-element leaf's
        numerator: Any
        offset: Any
        if isinstance(k_dof, (int, float)):  # in double precision, then rounded to acc (as torch's numbers)
            numerator, offset = jnp.asarray([(k_dof + 1.0) * n for n in d], acc), jnp.asarray([k_dof * n for n in d], acc)
        else:
            k, counts = jnp.asarray(k_dof).astype(acc), jnp.asarray(d, acc)
            numerator, offset = (k + 1) * counts, k * counts
        w = jnp.reciprocal(offset + sums) * numerator  # torch's number / tensor
        total = (totals if whole else totals[np.asarray(indices)]).astype(acc) + w
        factor, carried = w / total, (total * _cast(b1, acc)).astype(totals.dtype)
        new_totals = carried if whole else new_totals.at[np.asarray(indices)].set(carried)
        for row, i in enumerate(indices):
            weights[i] = factor[row].astype(m_leaves[i].dtype)
    return jax.tree.unflatten(treedef, weights), new_totals


def _first_momentum(updates: Any, state: ScaleByDAmsGradState, *, b1: Any, eps: Any, k_dof: Any) -> tuple[Any, Any]:
    """The new ``m`` and ``W`` of every leaf. A traced ``k_dof`` picks its branch at run time (``lax.cond``):
    ``k_dof = inf`` skips the reduction there too."""
    one_minus_b1: Any = 1 - b1 if isinstance(b1, (int, float)) else 1 - jnp.asarray(b1)

    def plain(_: Any) -> tuple[Any, Any]:
        return jax.tree.map(lambda m: jnp.asarray(one_minus_b1).astype(m.dtype), state.mu), state.t_weight

    def student(_: Any) -> tuple[Any, Any]:
        return _t_weights(updates, state.mu, state.nu, state.t_weight, b1=b1, eps=eps, k_dof=k_dof)

    number = concrete(k_dof)
    if number is not None and math.isinf(number):
        mu = jax.tree.map(lambda g, m: _lerp(m, g, _cast(one_minus_b1, m.dtype)), updates, state.mu)
        return mu, state.t_weight
    if number is None:
        weights, t_weight = jax.lax.cond(jnp.isinf(k_dof), plain, student, None)
    else:
        weights, t_weight = student(None)
    return jax.tree.map(lambda g, m, weight: _lerp(m, g, weight), updates, state.mu, weights), t_weight


def _init_t_weight(params: Any, b1: Any, k_dof: Any) -> jax.Array:
    """``W_0 = beta1 / (1 - beta1)`` of every leaf as one vector in the leaves' widest accumulation dtype, after
    checking that ``k_dof * size`` fits each leaf's accumulation dtype (t-Adam's weight would be NaN)."""
    number = concrete(k_dof)
    dtypes = []
    for path, p in jax.tree_util.tree_flatten_with_path(params)[0]:
        if not jnp.issubdtype(p.dtype, jnp.floating):
            raise ValueError(f"scale_by_damsgrad needs floating point params: {jax.tree_util.keystr(path)} is {p.dtype}")
        acc = _accumulation_dtype(p.dtype)
        largest = float(jnp.finfo(acc).max)
        if number is not None and not math.isinf(number) and max(p.size, 1) * (number + 1.0) > largest:
            raise ValueError(
                f"Invalid k_dof={k_dof!r}: t-Adam's weight needs k_dof * size, which for the leaf "
                f"{jax.tree_util.keystr(path)} of {p.size} elements exceeds {largest:.3g}, the largest {acc} number"
            )
        dtypes.append(acc)
    widest = jnp.result_type(*dtypes) if dtypes else jnp.float32
    initial = b1 / (1 - b1) if isinstance(b1, (int, float)) else jnp.asarray(b1) / (1 - jnp.asarray(b1))
    if not dtypes:
        return jnp.zeros([0], widest)
    # each leaf's W_0 rounded to its own dtype first, as its later values are
    return jnp.stack([jnp.asarray(initial).astype(acc).astype(widest) for acc in dtypes])


def scale_by_damsgrad(
    b1: float = 0.9,
    b2: float = 0.999,
    b3: float = 0.99999,
    eps: float = 1e-8,
    k_dof: float | None = None,
    *,
    track_replacements: bool = False,
    track_every: int = 10,
) -> optax.GradientTransformation:
    """Rescale updates by d-AmsGrad's (and td-AmsGrad's) step direction, in torch's convention.

    ``b3 <= b2`` gives Adam, ``b3 = 1`` AMSGrad (with the maximum of the raw ``v``, unlike
    :func:`optax.scale_by_amsgrad`); a finite ``k_dof`` gives t-Adam's Student-t first momentum.
    Works under :func:`jax.jit` and :func:`optax.inject_hyperparams` (every numeric argument may be
    injected, ``k_dof`` included), on any pytree; ``update`` never syncs with the host.

    :param b1: decay rate of the first momentum, in [0, 1)
    :param b2: decay rate of the second momentum, in [0, 1)
    :param b3: decay rate of the maximum second momentum, in [0, 1]
    :param eps: term added to the denominator, and to ``v`` in t-Adam's distance
    :param k_dof: t-Adam's degrees of freedom per element, > 0; ``math.inf`` gives the usual momentum, as
        ``None`` does (the default: a ``None`` stays static under ``optax.inject_hyperparams``, a number is
        traced there and the momentum is then chosen at run time)
    :param track_replacements: count, per leaf, the elements whose ``v_max`` was replaced by ``v``
        (read by :func:`~sb3_damsgrad.optax.replacement_counts` and the SBX callback); off by default, as
        in the torch class
    :param track_every: count on every this many steps only (``count % track_every == 0``, a
        ``lax.cond``): counting reads ``v`` and ``v_max`` once more, about a quarter of the update's memory
        traffic on the steps it runs; the rates are exact over the counted steps
    :raises ValueError: naming the first invalid hyperparameter, when it is built (concrete values)
        or, for ``k_dof`` too large for a leaf's size, at ``init``
    """
    k_dof = math.inf if k_dof is None else k_dof
    check_hyperparameters(b1, b2, b3, eps, k_dof)
    if not isinstance(track_replacements, (bool, np.bool_)):
        raise ValueError(f"Invalid track_replacements={track_replacements!r}: it must be True or False")
    every = concrete(track_every)  # optax.inject_hyperparams injects it as an int32 array
    whole = isinstance(every, (int, np.integer)) and not isinstance(every, (bool, np.bool_))
    if every is not None and (not whole or every < 1):
        raise ValueError(f"Invalid track_every={track_every!r}: it must be an integer >= 1")

    def init_fn(params: optax.Params) -> ScaleByDAmsGradState:
        zeros = optax.tree.zeros_like(params)
        return ScaleByDAmsGradState(
            count=jnp.zeros([], jnp.int32),
            mu=zeros,
            nu=optax.tree.zeros_like(params),
            nu_max=optax.tree.zeros_like(params),
            t_weight=_init_t_weight(params, b1, k_dof),
            replaced=jnp.zeros([len(jax.tree.leaves(params))], jnp.uint32) if track_replacements else (),
            counted=jnp.zeros([], jnp.int32),
        )

    def update_fn(updates: optax.Updates, state: ScaleByDAmsGradState, params: optax.Params | None = None) -> tuple:
        del params
        mu, t_weight = _first_momentum(updates, state, b1=b1, eps=eps, k_dof=k_dof)
        one_minus_b2 = 1.0 - b2
        nu = jax.tree.map(lambda g, v: v * _cast(b2, v.dtype) + _cast(one_minus_b2, v.dtype) * g * g, updates, state.nu)
        nu_max = jax.tree.map(lambda vm, v: jnp.maximum(vm * _cast(b3, v.dtype), v), state.nu_max, nu)
        count = optax.safe_increment(state.count)
        replaced, counted = _count_replacements(state, nu_max, nu, count, track_replacements, track_every)
        # the scalars in the widest float dtype enabled (float64 under jax_enable_x64), cast per leaf
        steps = count.astype(jnp.result_type(float))
        bias_correction1 = _one_minus_power(b1, steps)
        bias_correction2_sqrt = jnp.sqrt(_one_minus_power(b2, steps))

        def direction(m: jax.Array, vm: jax.Array) -> jax.Array:
            denominator = jnp.sqrt(vm) / bias_correction2_sqrt.astype(vm.dtype) + _cast(eps, vm.dtype)
            return m / denominator / bias_correction1.astype(m.dtype)

        new_updates = jax.tree.map(direction, mu, nu_max)
        return new_updates, ScaleByDAmsGradState(count, mu, nu, nu_max, t_weight, replaced, counted)

    return optax.GradientTransformation(init_fn, update_fn)
