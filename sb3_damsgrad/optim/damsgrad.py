"""d-AmsGrad: AMSGrad whose maximum second momentum decays (Kobayashi, eq. momentum_dmax).

Per parameter tensor ``theta`` with gradient ``g`` at step ``t``::

    g     <- g + weight_decay * theta
    m     <- beta1 * m + (1 - beta1) * g              (k_dof = inf)
    m     <- beta_w * m + (1 - beta_w) * g            (k_dof finite: t-Adam's Student-t momentum)
    v     <- beta2 * v + (1 - beta2) * g**2
    v_max <- max(beta3 * v_max, v)
    theta <- theta - lr / (1 - beta1**t) * m / (sqrt(v_max / (1 - beta2**t)) + eps)

``beta3 <= beta2`` is Adam, ``beta3 = 1`` is AMSGrad.

t-Adam's momentum is that of its journal version and its authors' code: ``w`` from the squared
distance of ``g`` to ``m`` in units of ``v + eps``, ``beta_w = W / (W + w)``, ``W <- beta1 * (W + w)``.

:class:`DAmsGrad` validates, owns the state and picks a path; the arithmetic is the functional
:func:`~sb3_damsgrad.optim.functional.damsgrad`'s, the t-momentum's reduction lives in
:mod:`~sb3_damsgrad.optim.t_momentum`, the loading of state dicts in :mod:`~sb3_damsgrad.optim.state_dict`.
"""

from __future__ import annotations

import math
import operator
from collections.abc import Callable, Iterator
from typing import Any, cast

import torch
from torch import Tensor
from torch.optim.optimizer import Optimizer, ParamsT, _get_value

from sb3_damsgrad.optim import functional, generated, t_momentum
from sb3_damsgrad.optim.buckets import Bucket, build_bucket
from sb3_damsgrad.optim.functional import IMPLEMENTATIONS
from sb3_damsgrad.optim.nonfinite import nonfinite_flags, raise_on_nonfinite
from sb3_damsgrad.optim.replacements import ReplacementCount, ReplacementCounters
from sb3_damsgrad.optim.state_dict import check_loadable, complete_loaded, loaded_nonfinite, loaded_steps_taken
from sb3_damsgrad.optim.validation import (
    PATH_KEYS,
    check_k_dof_fits,
    is_number,
    validate_flag,
    validate_hyperparameters,
    validate_learning,
    validate_nonfinite,
    validate_track_every,
)

__all__ = [
    "IMPLEMENTATIONS",
    "NO_PARAMS",
    "DAmsGrad",
    "ReplacementCount",
    "validate_flag",
    "validate_hyperparameters",
    "validate_learning",
    "validate_track_every",
]

_DTYPE_AND_SHAPE = operator.attrgetter("dtype", "shape")


class _NoParams:
    """The default of ``params``: none given, as in ``optimizer_class=TdAmsGrad()`` (SB3 gives them)."""

    def __repr__(self) -> str:
        return "<no params>"


#: ``params`` when none is given: the constructor raises a ``TypeError`` that says what to pass instead
NO_PARAMS: Any = _NoParams()


class DAmsGrad(Optimizer):
    """d-AmsGrad (Kobayashi), optionally with t-Adam's Student-t first momentum (td-AmsGrad).

    ``beta3 <= beta2`` reproduces :class:`torch.optim.Adam`, ``beta3 = 1`` reproduces
    ``torch.optim.Adam(amsgrad=True)``; values in between decay the maximum second momentum so the
    learning rate recovers when gradients shrink.

    :param params: iterable of real floating point parameters or param groups (each group may set its
        own ``lr``, ``betas``, ``beta3``, ``eps``, ``weight_decay``, ``k_dof``); complex parameters are
        refused by name (keep such a parameter real, as ``torch.view_as_real`` gives it, and view it as complex in the model)
    :param lr: learning rate
    :param betas: decay rates ``(beta1, beta2)`` of the first and second momentum, each in [0, 1)
    :param beta3: decay rate of the maximum second momentum, in [0, 1]
    :param eps: term added to the denominator, and to ``v`` in t-Adam's distance; with ``eps = 0`` an
        element whose ``v`` is 0 gives 0 / 0 (NaN) in its update, as in torch's Adam (t-Adam's distance
        leaves such a term out, as it leaves out every NaN term)
    :param weight_decay: L2 penalty added to the gradient (as ``torch.optim.Adam``'s ``weight_decay``)
    :param k_dof: degrees of freedom per element of t-Adam's Student-t momentum; ``math.inf`` gives
        the usual exponential moving average
    :param foreach: ``True`` forces the multi-tensor path, ``False`` the per-tensor loop (as in
        torch); ``None`` lets the optimizer pick
    :param fused: ``True`` forces the path on torch's fused Adam kernel (on devices other than CPU and
        CUDA with ``k_dof = inf`` only), ``False`` rules it out; ``None`` with ``foreach=None`` picks it
        wherever the kernel takes the parameters on CPU and CUDA (real floating point tensors without
        gaps in memory), else foreach
    :param compiled: on the foreach and fused paths, let ``torch.compile`` generate the step of CPU
        tensors (float32 and float64) as one kernel: with ``k_dof = inf`` the whole d-AmsGrad step of
        every tensor in one pass, as torch's fused kernel moves its tensors; with a finite ``k_dof``
        the whole td-AmsGrad step (the t-momentum's reduction, its weights, ``m``, ``v``, ``v_max``
        and the parameter) of the tensors of up to 65,536 elements, where the eager step is some
        thirty torch ops: the fastest td-AmsGrad at SB3's sizes. Larger tensors of a finite
        ``k_dof`` take a generated step of their own, a reduction pass over ``g``, ``m`` and ``v``
        then the update pass; both sum the reduction in float64. Those neither takes (laid out
        otherwise than contiguous, with moments laid out unlike them, or listed twice) keep their
        path, with the reduction in one generated loop. The first step compiles (seconds to tens
        of seconds per param group and dtype, for each of the two steps; inductor caches it on
        disk), on copies of the tensors (briefly five times their memory), and needs what
        inductor needs, a C++ compiler: where it fails, that step raises a ``RuntimeError``
        before changing anything. Half precision, and steps with
        ``nonfinite="skip"`` on an accelerator, keep the eager path. Off by default, as torch's
        optimizers never compile unasked
    :param track_replacements: count how often ``v_max`` is replaced by ``v_t``, for
        :meth:`replacement_rate`; also settable later as the attribute of that name (the SB3
        callback :class:`~sb3_damsgrad.VmaxReplacementCallback` turns it on). Off by default because
        counting reads ``v`` and ``v_max`` once more per step; the counters stay on the device.
    :param track_every: count on every this many steps only (the attribute of that name can be
        changed later); the rates are then exact over the counted steps, at a fraction of the cost
    :param nonfinite: what a step does with a gradient holding NaN or inf (also the attribute of
        that name, saved in the state dict):

        - ``"isolate"`` (the default): only that element of the parameter and its moments turns
          non-finite, as with torch's Adam, on every path and whatever ``k_dof`` (t-Adam's distance
          leaves such an element out, so its tensor's weight stays finite);
        - ``"skip"``: a step in which any gradient of the optimizer is non-finite leaves every
          parameter and state tensor as it was, and counts in :attr:`skipped_steps`. On the CPU the
          check is read on the host (no device to sync with); on an accelerator the fused path masks
          the step on the device, as torch's ``found_inf`` does, with no host sync (such a step then
          counts in ``steps_taken``), and the other paths read the check (one sync);
        - ``"raise"``: a ``RuntimeError`` naming the parameter, before anything changes (one sync
          per parameter: for debugging).
    """

    def __init__(
        self,
        params: ParamsT = NO_PARAMS,
        lr: float | Tensor = 1e-3,
        betas: tuple[float, float] = (0.9, 0.999),
        beta3: float = 0.99999,
        eps: float = 1e-8,
        weight_decay: float = 0.0,
        k_dof: float = math.inf,
        *,
        foreach: bool | None = None,
        fused: bool | None = None,
        compiled: bool = False,
        track_replacements: bool = False,
        track_every: int = 1,
        nonfinite: str = "isolate",
    ) -> None:
        if params is NO_PARAMS:
            name = type(self).__name__
            raise TypeError(
                f"{name}() needs the parameters to optimize; to give SB3 this optimizer, pass the class itself: "
                f"policy_kwargs=dict(optimizer_class={name}), not {name}()"
            )
        defaults = dict(
            lr=lr,
            betas=tuple(betas) if isinstance(betas, (tuple, list)) else betas,
            beta3=beta3,
            eps=eps,
            weight_decay=weight_decay,
            k_dof=float(k_dof) if is_number(k_dof) else k_dof,
            foreach=foreach,
            fused=fused,
            compiled=compiled,
        )
        validate_hyperparameters(defaults)
        self.track_replacements = track_replacements
        self.track_every = track_every
        self.nonfinite = nonfinite
        self._skipped = 0
        self._skipped_on_device: dict[torch.device, Tensor] = {}
        self._steps_taken = 0
        self._validated: dict[int, tuple[Any, ...]] = {}
        self._cache: dict[int, tuple[tuple[Any, ...], list[Bucket]]] = {}
        self._replacements = ReplacementCounters()
        super().__init__(params, defaults)

    def __call__(self, *args: Any, **kwargs: Any) -> None:
        name = type(self).__name__
        raise TypeError(
            f"a {name} instance was called as if it were its class: give SB3 the class, "
            f"policy_kwargs=dict(optimizer_class={name}, optimizer_kwargs=...), not an optimizer"
        )

    # ------------------------------------------------------------------ setup and validation
    def add_param_group(self, param_group: dict[str, Any]) -> None:
        """Add a param group after validating its hyperparameters (see :class:`DAmsGrad`).

        :param param_group: the group: ``params`` and any hyperparameter to override
        """
        merged = {**self.defaults, **{k: v for k, v in param_group.items() if k != "params"}}
        validate_hyperparameters(merged)
        params = param_group["params"]
        if isinstance(params, set):  # refused as torch refuses it; list() below would hide the set
            raise TypeError(
                "optimizer parameters need to be organized in ordered collections, but the ordering of tensors "
                "in sets will change between runs. Please use a list instead."
            )
        # a generator could be read only once: torch's Optimizer takes a list too
        param_group["params"] = params = [params] if isinstance(params, Tensor) else list(params)
        # (name, tensor) pairs as torch takes them; anything else torch's add_param_group refuses
        tensors = [p[1] if isinstance(p, tuple) and len(p) == 2 else p for p in params]
        tensors = [p for p in tensors if isinstance(p, Tensor)]
        for i, p in enumerate(tensors):
            if p.is_complex():
                raise ValueError(
                    f"DAmsGrad does not take complex parameters: parameter {i} of param group {len(self.param_groups)} "
                    f"is {p.dtype} (keep it real, as torch.view_as_real gives it, and view it as complex in the model)"
                )
        check_k_dof_fits(merged["k_dof"], tensors)
        if merged["fused"]:
            for p in tensors:
                functional.check_fused(p, merged["k_dof"])
        if "betas" in param_group:
            param_group["betas"] = tuple(param_group["betas"])
        if is_number(param_group.get("k_dof")):
            param_group["k_dof"] = float(param_group["k_dof"])
        super().add_param_group(param_group)
        if getattr(self, "_cache", None) is not None:
            self._drop_cache()

    @property
    def track_replacements(self) -> bool:
        """Whether replacements are counted (see :class:`DAmsGrad`)."""
        return self._track_replacements

    @track_replacements.setter
    def track_replacements(self, value: bool) -> None:
        self._track_replacements = validate_flag("track_replacements", value)

    @property
    def nonfinite(self) -> str:
        """The policy for non-finite gradients (see :class:`DAmsGrad`)."""
        return self._nonfinite

    @nonfinite.setter
    def nonfinite(self, value: str) -> None:
        self._nonfinite = validate_nonfinite(value)

    @property
    def skipped_steps(self) -> int:
        """The steps ``nonfinite="skip"`` skipped since this optimizer was built or its state loaded
        (reading a count kept on an accelerator syncs with it)."""
        return self._skipped + sum(int(count.item()) for count in self._skipped_on_device.values())

    @property
    def track_every(self) -> int:
        """Replacements are counted on every this many steps (see :class:`DAmsGrad`)."""
        return self._track_every

    @track_every.setter
    def track_every(self, value: int) -> None:
        self._track_every = validate_track_every(value)

    def _check_group(self, index: int, group: dict[str, Any]) -> None:
        """Validate a param group's hyperparameters again if they changed since its last step (an LR
        schedule or a user may edit ``param_groups``, a tensor ``lr`` in place)."""
        lr, betas = group["lr"], group["betas"]
        key = (
            (id(lr), lr._version) if isinstance(lr, Tensor) else lr,
            # a copy: a list edited in place would still equal the key it is stored in
            tuple(betas) if isinstance(betas, list) else betas,
            group["beta3"],
            group["eps"],
            group["weight_decay"],
            group["k_dof"],
            # with their types: 1 == True, and a flag edited from True to 1 would skip the check
            *((group[flag], type(group[flag])) for flag in PATH_KEYS),
            len(group),  # a key added: one of Adam's own
        )
        if self._validated.get(index) == key:
            return
        try:
            validate_hyperparameters(group)
        except ValueError as error:
            raise ValueError(f"param group {index}: {error}") from None
        self._validated[index] = key

    def _check_new_buckets(self, index: int, group: dict[str, Any], params: list[Tensor]) -> None:
        """What the group's buckets are built for: checked when they are built anew, for new parameters
        (appended, swapped in, given a gradient), a new ``k_dof`` or changed path flags (``foreach``,
        ``fused``, ``compiled``).

        :param index: the group's index
        :param group: the param group
        :param params: its parameters with a gradient
        """
        try:
            check_k_dof_fits(group["k_dof"], params)
        except ValueError as error:
            raise ValueError(f"param group {index}: {error}") from None
        if self._path(group, params) == "fused":
            for p in params:
                functional.check_fused(p, group["k_dof"])
        if group["compiled"] and not math.isinf(group["k_dof"]):
            # each bucket (device and dtype) takes its own path, as _buckets builds them
            dtypes: set[torch.dtype] = set()
            for kind in self._by_kind(params).values():
                kind_params = [params[i] for i in kind]
                if self._path(group, kind_params) != "single_tensor":
                    # (also where the generated steps take them all: which they leave is known only as they split)
                    dtypes |= t_momentum.compiles_for(kind_params)
            for dtype in dtypes:
                t_momentum.check_compiles(dtype, group["eps"])

    def __getstate__(self) -> dict[str, Any]:
        state = super().__getstate__()
        # a copy keeps counting as the original does (the counts themselves stay with the original)
        state.update(track_replacements=self.track_replacements, track_every=self.track_every, nonfinite=self.nonfinite)
        state["_steps_taken"] = self._steps_taken
        state["_skipped"] = self.skipped_steps
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        # torch's load_state_dict comes through here too, on a live optimizer whose counts must survive
        super().__setstate__(state)
        for name, default in (("track_replacements", False), ("track_every", 1), ("nonfinite", "isolate")):
            if name in self.__dict__:  # from __getstate__: the property checks it
                setattr(self, name, self.__dict__.pop(name))
            self.__dict__.setdefault(f"_{name}", default)
        self.__dict__.setdefault("_validated", {})
        self.__dict__.setdefault("_steps_taken", 0)
        self.__dict__.setdefault("_skipped", 0)
        self.__dict__.setdefault("_skipped_on_device", {})
        self.__dict__.setdefault("_replacements", ReplacementCounters())
        self._cache = {}
        # a torch Adam's groups, loaded, have none of these yet (load_state_dict then sets this optimizer's)
        for group in self.param_groups:
            group.setdefault("foreach", None)
            group.setdefault("fused", None)
            group.setdefault("compiled", False)

    @staticmethod
    def _path(group: dict[str, Any], params: list[Tensor]) -> str:
        """The implementation path for these parameters (see :func:`~sb3_damsgrad.optim.functional.select_path`)."""
        return functional.select_path(params, foreach=group["foreach"], fused=group["fused"])

    def implementation(self, group_index: int = 0) -> str:
        """The path a param group steps with: ``"fused"``, ``"foreach"`` or ``"single_tensor"``.

        :param group_index: index of the param group
        """
        group = self.param_groups[group_index]
        return self._path(group, group["params"])

    # ------------------------------------------------------------------ state
    @staticmethod
    def _cache_key(group: dict[str, Any], params: list[Tensor]) -> tuple[Any, ...]:
        # k_dof too: the buckets are built (and the fused path checked) for a finite or an infinite one,
        # and whether k_dof * numel fits the dtype is checked where they are built; the strides: a parameter
        # laid out anew (channels_last) needs its moments laid out as it is, for the fused kernel
        flags = (group["foreach"], group["fused"], group["compiled"], group["k_dof"])
        key = (*flags, tuple(map(id, params)), tuple(map(Tensor.stride, params)))  # (maps: a few µs less a step)
        if group["compiled"]:
            # a parameter whose .data is replaced keeps its id, and the generated step is built for its dtype and shape
            key += tuple(map(_DTYPE_AND_SHAPE, params))
        return key

    def _cached_buckets(self, index: int, group: dict[str, Any], params: list[Tensor]) -> list[Bucket] | None:
        """The group's buckets of the previous step, if they still serve these parameters and state."""
        cached = self._cache.get(index)
        if cached is not None and cached[0] == self._cache_key(group, params):
            if all(bucket.holds(self.state) for bucket in cached[1]):
                return cached[1]
        return None

    def _buckets(self, index: int, group: dict[str, Any], params: list[Tensor]) -> list[Bucket]:
        """The group's parameters with a gradient, by device and dtype, with their state (built anew)."""
        cached = self._cache.get(index)
        if cached is not None:
            self._flush_counted(cached[1])
        key = self._cache_key(group, params)
        by_kind = self._by_kind(params)
        buckets = [self._new_bucket(group, [params[i] for i in indices], indices) for indices in by_kind.values()]
        self._cache[index] = (key, buckets)
        return buckets

    @staticmethod
    def _by_kind(params: list[Tensor]) -> dict[tuple[torch.device, torch.dtype], list[int]]:
        """The positions of ``params``, by device and dtype: the buckets of a step."""
        by_kind: dict[tuple[torch.device, torch.dtype], list[int]] = {}
        for i, p in enumerate(params):
            by_kind.setdefault((p.device, p.dtype), []).append(i)
        return by_kind

    def _new_bucket(self, group: dict[str, Any], params: list[Tensor], indices: list[int]) -> Bucket:
        return build_bucket(self.state, group, params, indices, self._path(group, params))

    def state_dict(self) -> dict[str, Any]:
        """torch's state dict, plus ``steps_taken``: the number of steps, which sets the steps that
        ``track_every`` counts replacements on, so that a resumed run counts on the same steps; and
        ``nonfinite`` with ``skipped_steps``, the policy and its count.

        :return: the state dict
        """
        state_dict = super().state_dict()
        state_dict["steps_taken"] = self._steps_taken
        state_dict["nonfinite"] = self.nonfinite
        state_dict["skipped_steps"] = self.skipped_steps
        return state_dict

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        """Load a DAmsGrad or :class:`torch.optim.Adam` state dict.

        From an Adam state dict (with or without ``amsgrad``) the moments carry over, a missing
        ``max_exp_avg_sq`` starts from ``exp_avg_sq``, ``beta3`` / ``k_dof`` keep the values
        this optimizer was built with, and the count of steps taken (see :meth:`state_dict`) is the
        largest saved ``step``. The implementation path (``foreach``, ``fused``, ``compiled``) stays this optimizer's own.

        :param state_dict: the state dict
        """
        own = [{key: group[key] for key in ("beta3", "k_dof", *PATH_KEYS)} for group in self.param_groups]
        loaded: dict[str, Any] = {}

        def check(optimizer: Optimizer, state_dict: dict[str, Any]) -> None:
            # the last pre-hook: it sees the dict the caller's hooks made, and raises before anything is loaded
            for index, (saved, kept, group) in enumerate(zip(state_dict["param_groups"], own, self.param_groups)):
                check_loadable(index, saved, kept, state_dict["state"], group["params"])
            loaded["steps_taken"] = loaded_steps_taken(state_dict)
            loaded["nonfinite"] = loaded_nonfinite(state_dict, self.nonfinite)
            self._drop_cache()
            loaded["groups"] = state_dict["param_groups"]
            loaded["t_weights"] = {
                key: state["t_weight"]
                for key, state in state_dict["state"].items()
                if isinstance(state.get("t_weight"), Tensor)
            }

        def complete(optimizer: Optimizer) -> None:
            # the first post-hook: the caller's see the state as it will step
            complete_loaded(self.state, self.param_groups, loaded["groups"], own, loaded["t_weights"])
            self._steps_taken = loaded["steps_taken"]
            self._nonfinite, self._skipped = loaded["nonfinite"]
            self._skipped_on_device = {}

        handles = (
            self.register_load_state_dict_pre_hook(check),
            self.register_load_state_dict_post_hook(complete, prepend=True),
        )
        try:
            super().load_state_dict(state_dict)
        finally:
            for handle in handles:
                handle.remove()

    # ------------------------------------------------------------------ the step
    @torch.no_grad()
    def step(self, closure: Callable[[], float] | None = None) -> float | None:  # type: ignore[override]
        """Perform one optimization step.

        Every gradient is checked before any parameter or state changes.

        :param closure: re-evaluates the model and returns the loss
        :return: the loss returned by ``closure``, if given
        """
        self._refuse_graph_capture()
        loss = None
        if closure is not None:
            with torch.enable_grad():
                loss = closure()

        stepped = self._checked_groups()
        found_inf = None
        if self.nonfinite == "skip":
            found_inf = nonfinite_flags([grad for _, _, _, grads, _ in stepped for grad in grads])
        if found_inf is not None and all(device.type == "cpu" for device in found_inf):
            if any(found.item() for found in found_inf.values()):  # (CPU tensors: no device to sync with)
                self._skipped += 1
                return loss
            found_inf = None
        track = self.track_replacements and self._steps_taken % self.track_every == 0
        built = [(group, grads, self._buckets(index, group, params) if buckets is None else buckets)
                 for index, group, params, grads, buckets in stepped]  # fmt: skip
        # every generated step first: a compile that fails stops the step before any bucket has stepped
        # (a single bucket builds its own before it changes anything)
        if found_inf is None and sum(len(buckets) for _, _, buckets in built) > 1:
            for group, grads, buckets in built:
                if group["compiled"]:
                    self._prepare_generated(group, grads, buckets, track)
        for group, grads, buckets in built:
            self._step_group(group, grads, buckets, track, found_inf)
        # last: a step that raised before it changed anything (a compile that failed) is not counted
        self._steps_taken += 1
        if found_inf is not None:
            for device, found in found_inf.items():
                counted = self._skipped_on_device.setdefault(device, torch.zeros((), dtype=torch.int64, device=device))
                counted.add_(found.long())
        return loss

    def _checked_groups(self) -> list[tuple[int, dict[str, Any], list[Tensor], list[Tensor], list[Bucket] | None]]:
        """Each param group with a gradient: its index, parameters with a gradient, gradients and cached
        buckets (``None``: to build), every one checked before anything changes."""
        stepped: list[tuple[int, dict[str, Any], list[Tensor], list[Tensor], list[Bucket] | None]] = []
        for index, group in enumerate(self.param_groups):
            params = [p for p in group["params"] if p.grad is not None]
            if not params:
                continue
            grads = cast(list[Tensor], [p.grad for p in params])
            for p, g in zip(params, grads):
                if g.is_sparse:
                    raise RuntimeError("DAmsGrad does not support sparse gradients")
                if p.is_complex():
                    raise RuntimeError("DAmsGrad does not support complex parameters")
                if g.dtype != p.dtype:  # (torch lets a parameter's grad_dtype differ)
                    raise RuntimeError(f"DAmsGrad needs each gradient in its parameter's dtype: got {g.dtype} for {p.dtype}")
            if self.nonfinite == "raise":
                raise_on_nonfinite(index, group)
            self._check_group(index, group)
            buckets = self._cached_buckets(index, group, params)
            if buckets is None:
                self._check_new_buckets(index, group, params)
            stepped.append((index, group, params, grads, buckets))
        return stepped

    @staticmethod
    def _hyperparameters(group: dict[str, Any]) -> dict[str, Any]:
        """The group's hyperparameters as the functional takes them."""
        beta1, beta2 = group["betas"]
        return dict(
            lr=_get_value(group["lr"]),
            beta1=beta1,
            beta2=beta2,
            beta3=group["beta3"],
            eps=group["eps"],
            weight_decay=group["weight_decay"],
            k_dof=group["k_dof"],
        )

    def _with_grads(self, grads: list[Tensor], buckets: list[Bucket], track: bool) -> Iterator[tuple[Bucket, list[Tensor]]]:
        """Each bucket with its gradients, its replacement counters attached where this step counts them."""
        for bucket in buckets:
            if track and len(bucket.counters) != len(bucket.params):
                bucket.counters = self._replacements.attach(bucket.params)
            yield bucket, grads if len(buckets) == 1 else [grads[i] for i in bucket.indices]

    def _prepare_generated(self, group: dict[str, Any], grads: list[Tensor], buckets: list[Bucket], track: bool) -> None:
        """Build the generated steps (``compiled=True``) of a group's buckets, changing nothing."""
        hyperparameters = self._hyperparameters(group)
        for bucket, bucket_grads in self._with_grads(grads, buckets, track):
            taken = generated.takes_generated(bucket.params, True, None, bucket.workspace)
            if bucket.path != "single_tensor" and taken:
                generated.prepare(
                    bucket.params, bucket_grads, bucket.exp_avgs, bucket.exp_avg_sqs, bucket.max_exp_avg_sqs,
                    bucket.state_steps, bucket.t_weights, **hyperparameters, workspace=bucket.workspace,
                    replacement_counters=bucket.counters if track else None, fused=bucket.path == "fused",
                )  # fmt: skip

    def _step_group(
        self, group: dict[str, Any], grads: list[Tensor], buckets: list[Bucket], track: bool,
        found_inf: dict[torch.device, Tensor] | None,
    ) -> None:  # fmt: skip
        """Step a param group's buckets, each on its own path."""
        hyperparameters = self._hyperparameters(group)
        hyperparameters["compiled"] = bool(group["compiled"])
        for bucket, bucket_grads in self._with_grads(grads, buckets, track):
            IMPLEMENTATIONS[bucket.path](
                bucket.params, bucket_grads, bucket.exp_avgs, bucket.exp_avg_sqs, bucket.max_exp_avg_sqs,
                bucket.state_steps, bucket.t_weights, **hyperparameters, workspace=bucket.workspace,
                replacement_counters=bucket.counters if track else None,
                found_inf=None if found_inf is None else found_inf[bucket.params[0].device],
            )  # fmt: skip
            if track:  # after: a bucket whose step raised (a failed compile) counted nothing
                bucket.counted_steps += 1

    def _refuse_graph_capture(self) -> None:
        """Raise while a CUDA / XPU graph is being captured, as torch's optimizers do without
        ``capturable``: the loop and foreach paths keep step counts on the host, so a replayed graph
        would repeat the captured step's bias corrections."""
        if torch.compiler.is_compiling():  # inductor decides on graphs itself, as for torch's optimizers
            return
        accelerator = torch.accelerator.current_accelerator(check_available=True)
        if accelerator is not None and accelerator.type in ("cuda", "xpu"):
            if torch.accelerator.current_stream().is_capturing():
                raise RuntimeError(
                    f"Attempting {accelerator.type.upper()} graph capture of step() for an instance of "
                    f"{type(self).__name__}, which cannot be captured (it has no capturable mode)"
                )

    # ------------------------------------------------------------------ replacement diagnostics
    def _flush_counted(self, buckets: list[Bucket]) -> None:
        """Move the count of tracked steps of cached buckets into the per-parameter element totals."""
        for bucket in buckets:
            if bucket.counted_steps:  # (a bucket never counted may have no counters at all)
                self._replacements.add_counted(bucket.params, [p.numel() for p in bucket.params], bucket.counted_steps)
                bucket.counted_steps = 0

    def _drop_cache(self) -> None:
        self._flush_all_counted()
        self._cache.clear()

    def _flush_all_counted(self) -> None:
        for _, buckets in self._cache.values():
            self._flush_counted(buckets)

    def replacement_counts(self, reset: bool = True) -> list[ReplacementCount]:
        """Per parameter tensor: how many elements had ``v_max`` replaced by ``v_t`` since the last reset.

        Syncs once per device.

        :param reset: zero the counters afterwards
        :return: one :class:`ReplacementCount` per parameter that was stepped while tracking
        """
        if not self.track_replacements and not self._replacements:
            raise RuntimeError("replacement tracking is off: set track_replacements=True on the optimizer")
        self._flush_all_counted()
        group_of = {p: i for i, group in enumerate(self.param_groups) for p in group["params"]}
        return self._replacements.counts(group_of, reset)

    def replacement_rate(self) -> float:
        """Fraction of elements, over all parameters and the counted steps since the counters were last
        reset (by this, :meth:`replacement_counts` or :meth:`group_replacement_rates`), whose ``v_max``
        was replaced by ``v_t`` (that is, ``v_t >= beta3 * v_max_{t-1}``). Resets the counters.

        :return: the fraction, or ``nan`` if no step was counted
        """
        counts = self.replacement_counts(reset=True)
        total = sum(c.total for c in counts)
        return sum(c.replaced for c in counts) / total if total else math.nan

    def group_replacement_rates(self, reset: bool = True) -> list[float]:
        """:meth:`replacement_rate` per param group (``nan`` for a group that was not stepped).

        :param reset: zero the counters afterwards
        """
        replaced = [0] * len(self.param_groups)
        total = [0] * len(self.param_groups)
        for c in self.replacement_counts(reset=reset):
            if c.group_index < 0:  # a parameter no longer in any group
                continue
            replaced[c.group_index] += c.replaced
            total[c.group_index] += c.total
        return [r / t if t else math.nan for r, t in zip(replaced, total)]
