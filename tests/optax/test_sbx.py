"""SBX agents with the optax presets: train, save, load and continue; the entropy optimizer swapped; the callback."""

from __future__ import annotations

import csv
import warnings
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

jax = pytest.importorskip("jax")
pytest.importorskip("optax")
sbx = pytest.importorskip("sbx")
import gymnasium as gym  # noqa: E402
from stable_baselines3.common.logger import configure  # noqa: E402

import sb3_damsgrad.optax as jx  # noqa: E402

#: agent, environment, its settings for a run of a few dozen steps, and the labels it should show
AGENTS = {
    "SAC": ("Pendulum-v1", dict(learning_starts=20, gradient_steps=1), {"actor", "critic", "ent_coef"}),
    "TQC": ("Pendulum-v1", dict(learning_starts=20, gradient_steps=1), {"actor", "critic", "ent_coef"}),
    "CrossQ": ("Pendulum-v1", dict(learning_starts=20, gradient_steps=1), {"actor", "critic", "ent_coef"}),
    "PPO": ("CartPole-v1", dict(n_steps=32, batch_size=16, n_epochs=1), {"policy"}),
    "DQN": ("CartPole-v1", dict(learning_starts=20, train_freq=4), {"policy"}),
}


def counts(model) -> dict[str, list[int]]:
    """Each labelled optimizer's step counts, from its d-AmsGrad states."""
    return {
        label: [r.count for owner, name in places for r in jx.replacement_counts(getattr(owner, name).opt_state)]
        for label, places in jx.agent_train_states(model).items()
    }


def assert_loaded_steps_as_saved(model, loaded) -> None:
    """Every optimizer state (moments, v_max, t-weights, counters, hyperparameters) loaded bit for bit, and
    the loaded optimizer's next update on the same gradients gives the saved agent's params to the bit."""
    for places, loaded_places in zip(jx.agent_train_states(model).values(), jx.agent_train_states(loaded).values()):
        for (owner, name), (loaded_owner, loaded_name) in zip(places, loaded_places):
            saved, again = getattr(owner, name), getattr(loaded_owner, loaded_name)
            leaves, treedef = jax.tree.flatten(saved.opt_state)
            loaded_leaves, loaded_treedef = jax.tree.flatten(again.opt_state)
            assert treedef == loaded_treedef, name
            assert all(np.array_equal(a, b) for a, b in zip(leaves, loaded_leaves)), name
            grads = jax.tree.map(lambda p: jax.numpy.full_like(p, 0.1), saved.params)
            stepped, stepped_again = saved.apply_gradients(grads=grads), again.apply_gradients(grads=grads)
            for a, b in zip(jax.tree.leaves(stepped.params), jax.tree.leaves(stepped_again.params)):
                np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("algo", sorted(AGENTS))
def test_agent_trains_with_a_preset_and_loads_its_optimizers_exactly(algo: str, tmp_path: Path) -> None:
    """Each agent trains with td-AmsGrad as optimizer_class (and as its entropy optimizer), saves, and loads
    optimizers that step as the saved ones (SBX compiles each agent's training step: this test takes long)."""
    env_id, kwargs, labels = AGENTS[algo]
    cls = getattr(sbx, algo)
    net_arch = [8] if algo != "CrossQ" else dict(pi=[8], qf=[8])
    policy_kwargs = dict(optimizer_class=jx.td_amsgrad, optimizer_kwargs=dict(track_replacements=True), net_arch=net_arch)
    model = cls("MlpPolicy", env_id, policy_kwargs=policy_kwargs, seed=0, **kwargs)
    if "ent_coef" in labels:
        jx.swap_entropy_optimizer(model, jx.td_amsgrad, track_replacements=True)
    model.learn(64)
    trained = counts(model)
    assert set(trained) == labels and all(all(c > 0 for c in v) for v in trained.values())
    model.save(tmp_path / "agent")
    loaded = cls.load(tmp_path / "agent", env=gym.make(env_id))
    assert counts(loaded) == trained
    assert_loaded_steps_as_saved(model, loaded)


def test_sac_continues_after_loading_and_the_callback_logs_the_torch_keys(tmp_path: Path) -> None:
    """SBX SAC on Pendulum-v1 with td-AmsGrad everywhere and the callback: the torch callback's keys with
    rates in (0, 1], counted on every step here; loaded, it continues with the saved optimizers."""
    model = sbx.SAC(
        "MlpPolicy",
        "Pendulum-v1",
        policy_kwargs=dict(
            optimizer_class=jx.td_amsgrad, optimizer_kwargs=dict(track_replacements=True, track_every=1), net_arch=[8]
        ),
        learning_starts=20,
        seed=0,
    )
    ent_coef = jax.tree.leaves(model.ent_coef_state.params)
    jx.swap_entropy_optimizer(model, "td-amsgrad", track_replacements=True, track_every=1)
    assert all(np.array_equal(a, b) for a, b in zip(ent_coef, jax.tree.leaves(model.ent_coef_state.params)))
    model.set_logger(configure(str(tmp_path / "log"), ["csv"]))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # every optimizer counts: the callback has nothing to warn of
        model.learn(80, callback=jx.VmaxReplacementCallback(log_freq=30))
    rows = list(csv.DictReader((tmp_path / "log" / "progress.csv").open()))
    keys = {f"damsgrad/{label}_replacement_rate" for label in ("actor", "critic", "ent_coef")}
    assert keys <= set(rows[-1])
    rates = [float(row[key]) for row in rows for key in keys if row.get(key)]
    assert rates and all(0.0 < rate <= 1.0 for rate in rates)
    (reading,) = jx.replacement_counts(model.ent_coef_state.opt_state)
    assert reading.counted == reading.count == 60  # every gradient step counted

    model.save(tmp_path / "agent")
    loaded = sbx.SAC.load(tmp_path / "agent", env=gym.make("Pendulum-v1"))
    before = counts(loaded)
    loaded.set_logger(configure(str(tmp_path / "log2"), ["csv"]))
    loaded.learn(30, reset_num_timesteps=False, callback=jx.VmaxReplacementCallback(log_freq=10))
    assert all(c1 == c0 + 30 for label in before for c0, c1 in zip(before[label], counts(loaded)[label]))
    rows = list(csv.DictReader((tmp_path / "log2" / "progress.csv").open()))
    assert keys <= set(rows[-1]) and all(0.0 < float(rows[-1][key]) <= 1.0 for key in keys)


def test_swap_entropy_optimizer_refuses_agents_without_one_and_bad_hyperparameters() -> None:
    state = SimpleNamespace(opt_state=(), apply_fn=None, params={})
    with pytest.raises(ValueError, match="Invalid b3="):
        jx.swap_entropy_optimizer(SimpleNamespace(ent_coef_state=state, lr_schedule=lambda _: 1e-3), "td-amsgrad", b3=2.0)
    assert state.opt_state == ()  # refused before anything changed
    with pytest.raises(ValueError, match="no entropy-coefficient optimizer"):
        jx.swap_entropy_optimizer(SimpleNamespace(policy=None))


def test_callback_rejects_a_bad_log_freq() -> None:
    with pytest.raises(ValueError, match="Invalid log_freq=0"):
        jx.VmaxReplacementCallback(log_freq=0)


def test_callback_warns_when_no_optimizer_counts() -> None:
    """The presets count nothing by default (as torch's): the callback says how to make them count."""
    model = sbx.SAC("MlpPolicy", "Pendulum-v1", policy_kwargs=dict(optimizer_class=jx.td_amsgrad, net_arch=[8]), seed=0)
    with pytest.warns(UserWarning, match=r"of \['actor', 'critic'\] do not count.*track_replacements=True"):
        model.learn(2, callback=jx.VmaxReplacementCallback(log_freq=1))


def test_callback_warns_naming_the_optimizer_that_does_not_count() -> None:
    """Actor and critic count, the swapped entropy optimizer was built without counting: it is named."""
    policy_kwargs = dict(optimizer_class=jx.td_amsgrad, optimizer_kwargs=dict(track_replacements=True), net_arch=[8])
    model = sbx.SAC("MlpPolicy", "Pendulum-v1", policy_kwargs=policy_kwargs, seed=0)
    jx.swap_entropy_optimizer(model, jx.td_amsgrad)
    with pytest.warns(UserWarning, match=r"of \['ent_coef'\] do not count"):
        model.learn(2, callback=jx.VmaxReplacementCallback(log_freq=1))
