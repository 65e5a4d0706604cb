"""The optax d-AmsGrad transformations against the torch optimizer, optax's AMSGrad, jit and inject_hyperparams."""

from __future__ import annotations

import math

import numpy as np
import pytest

jax = pytest.importorskip("jax")
optax = pytest.importorskip("optax")
import jax.numpy as jnp  # noqa: E402
import torch  # noqa: E402

import sb3_damsgrad.optax as jx  # noqa: E402
from sb3_damsgrad import preset as torch_preset  # noqa: E402

PRESET_NAMES = sorted(jx.PRESETS)
#: odd shapes: a matrix, a vector, a scalar, a 3-D block and an empty leaf
SHAPES = {"w": (3, 5), "b": (7,), "s": (), "c": (2, 3, 4), "e": (0, 3)}


def gradient_sequence(steps: int, dtype: np.dtype, seed: int = 0) -> tuple[dict, list[dict]]:
    """Initial params and ``steps`` gradients whose scale shrinks, with outliers every seventh step (where
    v_max and the Student-t weight both matter)."""
    rng = np.random.default_rng(seed)
    params = {k: rng.normal(size=s).astype(dtype) for k, s in SHAPES.items()}
    grads = [
        {k: (rng.normal(size=s) * (4.0 if t % 7 == 0 else 1.0) / (1 + 0.3 * t)).astype(dtype) for k, s in SHAPES.items()}
        for t in range(steps)
    ]
    return params, grads


def run_torch(name: str, params: dict, grads: list[dict], **kwargs) -> tuple[dict, torch.optim.Optimizer, dict]:
    tensors = {k: torch.tensor(v, requires_grad=True) for k, v in params.items()}
    optimizer = torch_preset(name)(list(tensors.values()), foreach=False, fused=False, **kwargs)
    for g in grads:
        for k, t in tensors.items():
            t.grad = torch.tensor(g[k])
        optimizer.step()
    return {k: t.detach().numpy() for k, t in tensors.items()}, optimizer, tensors


def run_jax(tx, params: dict, grads: list[dict]) -> tuple[dict, object]:
    params = jax.tree.map(jnp.asarray, params)
    state = tx.init(params)

    @jax.jit
    def step(params, state, g):
        updates, state = tx.update(g, state, params)
        return optax.apply_updates(params, updates), state

    for g in grads:
        params, state = step(params, state, jax.tree.map(jnp.asarray, g))
    return jax.tree.map(np.asarray, params), state


def damsgrad_state(state) -> jx.ScaleByDAmsGradState:
    (found,) = jx.replacement_states(state) or [s for s in jax.tree.leaves(state, is_leaf=_is_state) if _is_state(s)]
    return found


def _is_state(node) -> bool:
    return isinstance(node, jx.ScaleByDAmsGradState)


def assert_close(actual: dict, expected: dict, rtol: float) -> None:
    """Elementwise within ``rtol`` of each element, or of the leaf's largest magnitude for elements near 0
    (where a last-bit difference of an update is a large fraction of the element)."""
    for key in expected:
        a, e = np.asarray(actual[key]), np.asarray(expected[key])
        assert a.dtype == e.dtype and a.shape == e.shape, key
        if e.size:
            scale = np.maximum(np.abs(e), np.abs(e).max())
            assert np.all(np.abs(a - e) <= rtol * scale), (key, np.max(np.abs(a - e) / scale))


@pytest.mark.parametrize("name", PRESET_NAMES)
@pytest.mark.parametrize("precision", ["float64", "float32"])
def test_matches_the_torch_optimizer_on_every_preset(name: str, precision: str) -> None:
    rtol = 1e-12 if precision == "float64" else 1e-6
    with jax.enable_x64(precision == "float64"):
        params, grads = gradient_sequence(40, np.dtype(precision))
        expected, optimizer, tensors = run_torch(name, params, grads, lr=1e-2, weight_decay=0.01)
        actual, state = run_jax(jx.preset(name)(learning_rate=1e-2, weight_decay=0.01), params, grads)
        assert_close(actual, expected, rtol)
        inner = damsgrad_state(state)
        assert int(inner.count) == 40
        for key, moments in (("exp_avg", inner.mu), ("exp_avg_sq", inner.nu), ("max_exp_avg_sq", inner.nu_max)):
            assert_close(moments, {k: optimizer.state[t][key].numpy() for k, t in tensors.items()}, rtol * 10)
        assert inner.t_weight.shape == (len(params),)  # one W per leaf, in the order of jax.tree.leaves
        t_weights = jax.tree.unflatten(jax.tree.structure(params), [np.asarray(w) for w in inner.t_weight])
        assert_close(t_weights, {k: optimizer.state[t]["t_weight"].numpy() for k, t in tensors.items()}, rtol * 10)


@pytest.mark.parametrize("name", ["td-amsgrad", "t-adam"])
def test_leaves_of_mixed_dtypes_step_as_each_leaf_alone(name: str) -> None:
    """t-Adam's weight runs per leaf: in a pytree of float64, float32 and bfloat16 leaves (one vector of W in
    the widest accumulation dtype, float64) each leaf steps bit for bit as it steps alone, its W in its own
    accumulation dtype (float32 for bfloat16)."""
    dtypes = {"w": jnp.float64, "b": jnp.float32, "c": jnp.bfloat16, "s": jnp.float32}
    with jax.enable_x64(True):
        params, grads = gradient_sequence(12, np.dtype("float64"), seed=2)
        cast = lambda tree: {k: jnp.asarray(tree[k], dtypes[k]) for k in dtypes}  # noqa: E731
        params, grads = cast(params), [cast(g) for g in grads]
        together, state = run_jax(jx.preset(name)(learning_rate=1e-2), params, grads)
        inner = damsgrad_state(state)
        assert inner.t_weight.dtype == jnp.float64 and inner.t_weight.shape == (len(dtypes),)
        t_weights = jax.tree.unflatten(jax.tree.structure(params), list(inner.t_weight))
        for key in dtypes:
            alone_grads = [{key: g[key]} for g in grads]
            alone, alone_state = run_jax(jx.preset(name)(learning_rate=1e-2), {key: params[key]}, alone_grads)
            assert together[key].dtype == alone[key].dtype
            np.testing.assert_array_equal(together[key], alone[key])
            (alone_weight,) = damsgrad_state(alone_state).t_weight
            assert alone_weight.dtype == (jnp.float64 if key == "w" else jnp.float32)
            assert float(t_weights[key]) == float(alone_weight)
        # a state copied to the host (numpy arrays) steps outside jit as on the device
        g = jax.tree.map(jnp.asarray, grads[0])
        tx = jx.preset(name)(learning_rate=1e-2)
        on_device, on_host = tx.update(g, state, params)[1], tx.update(g, jax.device_get(state), params)[1]
        np.testing.assert_array_equal(damsgrad_state(on_host).t_weight, damsgrad_state(on_device).t_weight)


def test_t_weight_is_computed_in_the_params_dtype_whatever_the_updates_dtype() -> None:
    """float64 params given float32 updates: t-Adam's weight runs in float64, as for float64 updates."""
    with jax.enable_x64(True):
        params = {"w": jnp.linspace(-1.0, 1.0, 12, dtype=jnp.float64)}
        g32 = {"w": jnp.linspace(0.3, -0.7, 12, dtype=jnp.float32)}
        tx = jx.td_amsgrad(learning_rate=1e-2)
        state = tx.init(params)
        state = tx.update({"w": jnp.ones(12, jnp.float64)}, state, params)[1]  # m, v away from 0
        from_32 = damsgrad_state(tx.update(g32, state, params)[1]).t_weight
        from_64 = damsgrad_state(tx.update({"w": g32["w"].astype(jnp.float64)}, state, params)[1]).t_weight
        assert from_32.dtype == jnp.float64
        np.testing.assert_array_equal(from_32, from_64)


@pytest.mark.parametrize("given", [False, True])
@pytest.mark.parametrize("name", ["d-amsgrad", "td-amsgrad", "adam"])
def test_inject_hyperparams_matches_the_direct_transformation(name: str, given: bool) -> None:
    """Injected, every numeric argument is traced (k_dof and weight_decay too where given, the momentum then
    picked at run time); in float64 it steps as the direct build."""
    with jax.enable_x64(True):
        params, grads = gradient_sequence(15, np.dtype("float64"), seed=1)
        direct, _ = run_jax(jx.preset(name)(learning_rate=3e-3), params, grads)
        given_kwargs = dict(k_dof=1.0 if name.startswith("t") else math.inf, weight_decay=0.0) if given else {}
        injected_tx = optax.inject_hyperparams(jx.preset(name))(learning_rate=3e-3, **given_kwargs)
        injected, state = run_jax(injected_tx, params, grads)
        assert_close(injected, direct, 1e-13)
        assert set(state.hyperparams) >= {"learning_rate", "b1", "b2", "eps", "track_every", *given_kwargs}


def test_inject_hyperparams_in_float32_rounds_the_hyperparameters_to_float32() -> None:
    """optax.inject_hyperparams casts hyperparameters to the params' dtype: b2 = 0.999 becomes 0.99900001,
    which moves 1 - b2 by 1.3e-5 relative; the injected run is the direct one at the float32 values."""
    params, grads = gradient_sequence(15, np.dtype("float32"), seed=2)
    injected, _ = run_jax(optax.inject_hyperparams(jx.td_amsgrad)(learning_rate=1e-2), params, grads)
    f32 = {k: float(np.float32(v)) for k, v in dict(b1=0.9, b2=0.999, b3=0.99999, eps=1e-8).items()}
    direct, _ = run_jax(jx.td_amsgrad(learning_rate=float(np.float32(1e-2)), **f32), params, grads)
    assert_close(injected, direct, 2e-6)


def test_changing_an_injected_k_dof_switches_the_momentum_at_run_time() -> None:
    """A k_dof given to inject_hyperparams is injected: set to inf in the state, it takes the plain momentum
    branch of the same jitted step."""
    with jax.enable_x64(True):
        params, grads = gradient_sequence(10, np.dtype("float64"), seed=3)
        tx = optax.inject_hyperparams(jx.td_amsgrad)(learning_rate=1e-2, k_dof=1.0)
        state = tx.init(jax.tree.map(jnp.asarray, params))
        state.hyperparams["k_dof"] = jnp.asarray(math.inf)
        update = jax.jit(tx.update)
        p = jax.tree.map(jnp.asarray, params)
        for g in grads:
            u, state = update(jax.tree.map(jnp.asarray, g), state, p)
            p = optax.apply_updates(p, u)
        expected, _ = run_jax(jx.damsgrad(learning_rate=1e-2), params, grads)
        assert_close(jax.tree.map(np.asarray, p), expected, 1e-13)


@pytest.mark.parametrize("sequence", ["b2 = 0", "growing"])
def test_beta3_one_matches_optax_amsgrad_where_the_conventions_agree(sequence: str) -> None:
    """optax.amsgrad keeps the max of v / (1 - b2**t), this package the max of v, corrected at step t. With
    b2 = 0 no correction applies; with gradients that grow, v grows and the max is the current step's."""
    with jax.enable_x64(True):
        params, grads = gradient_sequence(25, np.dtype("float64"), seed=4)
        b2 = 0.0 if sequence == "b2 = 0" else 0.999
        if sequence == "growing":
            grads = [{k: np.full(s, 0.1 * (1.1**t)) for k, s in SHAPES.items()} for t in range(25)]
        ours, _ = run_jax(jx.amsgrad(learning_rate=1e-2, b2=b2), params, grads)
        theirs, _ = run_jax(optax.amsgrad(learning_rate=1e-2, b2=b2), params, grads)
        assert_close(ours, theirs, 1e-12)


def test_optax_amsgrad_keeps_the_corrected_maximum_after_a_drop() -> None:
    """After the gradients shrink, optax's maximum holds the early, more strongly corrected v: its steps
    are smaller than torch's AMSGrad, which this package follows."""
    with jax.enable_x64(True):
        params = {"w": np.zeros(4)}
        grads = [{"w": np.full(4, 1.0)}] * 3 + [{"w": np.full(4, 0.01)}] * 20
        ours, _ = run_jax(jx.amsgrad(learning_rate=1e-2), params, grads)
        theirs, _ = run_jax(optax.amsgrad(learning_rate=1e-2), params, grads)
        expected, _, _ = run_torch("amsgrad", params, grads, lr=1e-2)
        assert_close(ours, expected, 1e-12)
        assert np.all(np.abs(theirs["w"] - ours["w"]) > 1e-4)


def test_replacement_counts_match_the_torch_optimizer() -> None:
    """Counted on every step (track_every=1), the replaced elements are torch's over the same steps."""
    params, grads = gradient_sequence(20, np.dtype("float64"), seed=5)
    with jax.enable_x64(True):
        _, state = run_jax(jx.td_amsgrad(learning_rate=1e-2, track_replacements=True, track_every=1), params, grads)
        tensors = {k: torch.tensor(v, requires_grad=True) for k, v in params.items()}
        optimizer = torch_preset("td-amsgrad")(list(tensors.values()), lr=1e-2, foreach=False, fused=False)
        optimizer.track_replacements = True
        for g in grads:
            for k, t in tensors.items():
                t.grad = torch.tensor(g[k])
            optimizer.step()
    counts = {id(c.param): c for c in optimizer.replacement_counts()}
    (reading,) = jx.replacement_counts(state)
    replaced = damsgrad_state(state).replaced
    assert reading.count == 20 and reading.counted == 20 and replaced.shape == (len(SHAPES),)
    assert replaced.dtype == jnp.uint32 and reading.replaced.shape == (len(SHAPES),)
    for key, n in zip(sorted(SHAPES), reading.replaced):  # dict pytrees flatten in sorted key order
        assert int(n) == counts[id(tensors[key])].replaced, key
    (on_host,) = jx.replacement_counts(jax.device_get(state))  # a state copied to the host (numpy) reads the same
    np.testing.assert_array_equal(on_host.replaced, reading.replaced)


def test_scale_by_damsgrad_counts_only_when_asked() -> None:
    params = {"w": jnp.zeros(3)}
    assert jx.scale_by_damsgrad().init(params).replaced == ()
    counting = jx.scale_by_damsgrad(track_replacements=True).init({"w": jnp.zeros(3), "b": jnp.zeros(())})
    assert counting.replaced.shape == (2,) and counting.replaced.dtype == jnp.uint32  # one counter per leaf


def test_track_every_counts_only_those_steps() -> None:
    params, grads = gradient_sequence(23, np.dtype("float32"), seed=6)
    _, every = run_jax(jx.damsgrad(learning_rate=1e-2, track_replacements=True, track_every=1), params, grads[:20])
    _, tenth = run_jax(jx.damsgrad(learning_rate=1e-2, track_replacements=True, track_every=10), params, grads)
    _, off = run_jax(jx.damsgrad(learning_rate=1e-2), params, grads)  # off by default, as in torch
    (reading,) = jx.replacement_counts(tenth)
    assert reading.count == 23 and reading.counted == 2
    assert jx.replacement_counts(off) == [] and damsgrad_state(off).replaced == ()
    assert int(reading.replaced.sum()) <= int(jx.replacement_counts(every)[0].replaced.sum())


def test_counters_wrap_and_differences_stay_exact() -> None:
    earlier = jx.ReplacementReading(count=5, counted=5, replaced=np.array([2**32 - 3], np.uint32), sizes=np.array([10]))
    later = jx.ReplacementReading(count=7, counted=7, replaced=np.array([4], np.uint32), sizes=np.array([10]))
    assert jx.replacements_between(earlier, later) == (7, 20)


def test_any_pytree_and_no_host_sync_in_update() -> None:
    """A nested pytree with tuples, lists and None; update traces once and runs under the transfer guard."""
    params = {"a": (jnp.ones((2, 3)), [jnp.zeros(4), None]), "b": {"c": jnp.full((1,), 2.0, jnp.float32)}}
    tx = optax.inject_hyperparams(jx.td_amsgrad)(learning_rate=1e-2)
    state = tx.init(params)
    traces = []

    @jax.jit
    def step(params, state):
        traces.append(1)
        grads = jax.tree.map(lambda p: p * 0.5 + 1.0, params)
        updates, state = tx.update(grads, state, params)
        return optax.apply_updates(params, updates), state

    with jax.transfer_guard("disallow"):  # part of jit's cache key: every step runs under it
        for _ in range(4):
            params, state = step(params, state)
    assert len(traces) == 1
    assert jax.tree.structure(params) == jax.tree.structure(
        {"a": (jnp.ones((2, 3)), [jnp.zeros(4), None]), "b": {"c": jnp.full((1,), 2.0, jnp.float32)}}
    )
    assert int(damsgrad_state(state).count) == 4


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        (dict(learning_rate=-1.0), "learning_rate"),
        (dict(learning_rate=math.nan), "learning_rate"),
        (dict(b1=1.0), "b1"),
        (dict(b2=-0.1), "b2"),
        (dict(b3=1.5), "b3"),
        (dict(eps=-1e-8), "eps"),
        (dict(eps=math.inf), "eps"),
        (dict(k_dof=0.0), "k_dof"),
        (dict(k_dof="one"), "k_dof"),
        (dict(weight_decay=-0.1), "weight_decay"),
        (dict(track_every=0), "track_every"),
        (dict(track_replacements="yes"), "track_replacements"),
        (dict(b1=None), "b1"),
        (dict(b3=None), "b3"),
        (dict(b3=jnp.asarray(2.0)), "b3"),
    ],
)
def test_bad_hyperparameters_raise_when_built_naming_them(kwargs: dict, name: str) -> None:
    with pytest.raises(ValueError, match=f"Invalid {name}="):
        jx.damsgrad(**kwargs)


def test_bad_hyperparameters_under_inject_hyperparams_raise_at_init_outside_jit() -> None:
    tx = optax.inject_hyperparams(jx.td_amsgrad)(learning_rate=1e-2, b3=1.5)
    with pytest.raises(ValueError, match="Invalid b3="):
        tx.init({"w": jnp.zeros(3)})


def test_k_dof_too_large_for_a_leaf_and_integer_params_raise_at_init() -> None:
    with pytest.raises(ValueError, match=r"Invalid k_dof=.*\['w'\]"):
        jx.t_adam(k_dof=1e38).init({"w": jnp.zeros(10)})
    with pytest.raises(ValueError, match="floating point params"):
        jx.damsgrad().init({"n": jnp.zeros(3, jnp.int32)})


def test_presets_by_name_and_their_defaults() -> None:
    assert jx.preset("TD_AmsGrad") is jx.td_amsgrad and jx.preset("d-amsgrad") is jx.damsgrad
    with pytest.raises(ValueError, match="name='sgd'"):
        jx.preset("sgd")
    params = {"w": jnp.ones(3)}
    grads = {"w": jnp.full(3, 0.5)}
    for name in PRESET_NAMES:
        state = damsgrad_state(jx.preset(name)().update(grads, jx.preset(name)().init(params), params)[1])
        if name in ("adam", "t-adam"):  # b3 = b2: v_max is v
            np.testing.assert_array_equal(state.nu_max["w"], state.nu["w"])


@pytest.mark.parametrize("name", sorted(jx.PRESETS))
def test_presets_under_inject_hyperparams_compile_their_momentum_statically(name: str) -> None:
    """SBX injects every numeric argument: the defaults of k_dof and weight_decay (None) stay static, so the
    step has no run-time choice of momentum (lax.cond) and no weight-decay term; a given k_dof is injected."""
    params = {"w": jnp.ones((3, 4)), "b": jnp.zeros(4)}
    tx = optax.inject_hyperparams(jx.preset(name))(learning_rate=1e-3)
    state = tx.init(params)
    assert set(state.hyperparams) == {"learning_rate", "b1", "b2", "b3", "eps", "track_every"} - (
        {"b3"} if name in ("adam", "t-adam") else set()
    )
    jaxpr = str(jax.make_jaxpr(lambda g, s: tx.update(g, s))(params, state))  # nested jaxprs printed too
    assert " cond[" not in jaxpr  # no params given: a traced weight_decay would have refused the update
    assert ("reduce_sum" in jaxpr) == name.startswith("t")  # t-Adam's reduction, in the t-presets only
    injected = optax.inject_hyperparams(jx.preset(name))(learning_rate=1e-3, k_dof=2.0)
    assert "k_dof" in injected.init(params).hyperparams
