"""DAmsGrad inside every SB3 / sb3-contrib algorithm that owns an optimizer."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest
import torch
from sb3_contrib import QRDQN, TQC, TRPO, CrossQ, MaskablePPO, RecurrentPPO
from sb3_contrib.common.envs import InvalidActionEnvDiscrete
from stable_baselines3 import A2C, DDPG, DQN, PPO, SAC, TD3
from stable_baselines3.common.logger import configure

from sb3_damsgrad import (
    DAmsGrad,
    SwapOptimizerCallback,
    TdAmsGrad,
    VmaxReplacementCallback,
    agent_optimizers,
    swap_optimizer,
)

OFF_POLICY = dict(learning_starts=32, batch_size=32, buffer_size=2_000, train_freq=8, gradient_steps=2)
ALGORITHMS: dict[str, tuple[type, str, str, dict[str, Any]]] = {
    "ppo": (PPO, "MlpPolicy", "Pendulum-v1", dict(n_steps=64, batch_size=32, n_epochs=2)),
    "a2c": (A2C, "MlpPolicy", "Pendulum-v1", dict(n_steps=8)),
    "trpo": (TRPO, "MlpPolicy", "Pendulum-v1", dict(n_steps=64, batch_size=32, n_critic_updates=2)),
    "recurrent_ppo": (RecurrentPPO, "MlpLstmPolicy", "Pendulum-v1", dict(n_steps=64, batch_size=32, n_epochs=2)),
    "maskable_ppo": (MaskablePPO, "MlpPolicy", "masked", dict(n_steps=64, batch_size=32, n_epochs=2)),
    "sac": (SAC, "MlpPolicy", "Pendulum-v1", OFF_POLICY),
    "td3": (TD3, "MlpPolicy", "Pendulum-v1", OFF_POLICY),
    "ddpg": (DDPG, "MlpPolicy", "Pendulum-v1", OFF_POLICY),
    "tqc": (TQC, "MlpPolicy", "Pendulum-v1", OFF_POLICY),
    "crossq": (CrossQ, "MlpPolicy", "Pendulum-v1", OFF_POLICY),
    "dqn": (DQN, "MlpPolicy", "CartPole-v1", dict(OFF_POLICY, target_update_interval=50)),
    "qrdqn": (QRDQN, "MlpPolicy", "CartPole-v1", dict(OFF_POLICY, target_update_interval=50)),
}
ENTROPY = "ent_coef_optimizer"


def make_model(name: str, **policy_kwargs: Any) -> Any:
    cls, policy, env_id, kwargs = ALGORITHMS[name]
    env: Any = InvalidActionEnvDiscrete(dim=20, n_invalid_actions=5) if env_id == "masked" else env_id
    arch: Any = dict(n_lstm_layers=1, lstm_hidden_size=16) if name == "recurrent_ppo" else {}
    return cls(policy, env, seed=0, device="cpu", policy_kwargs=dict(net_arch=[32, 32], **arch, **policy_kwargs), **kwargs)


def assert_same_optimizer_state(a: torch.optim.Optimizer, b: torch.optim.Optimizer) -> None:
    sa, sb = a.state_dict(), b.state_dict()
    assert sa["state"].keys() == sb["state"].keys() and sa["state"]
    for index, state in sa["state"].items():
        assert state.keys() == sb["state"][index].keys()
        for key, value in state.items():
            assert torch.equal(value, sb["state"][index][key]), (index, key)
    for ga, gb in zip(sa["param_groups"], sb["param_groups"]):
        assert {k: v for k, v in ga.items() if k != "params"} == {k: v for k, v in gb.items() if k != "params"}


@pytest.mark.parametrize("name", sorted(ALGORITHMS))
def test_learn_save_load_continue(name: str, tmp_path: Path) -> None:
    model = make_model(name, optimizer_class=TdAmsGrad, optimizer_kwargs=dict(beta3=0.999))
    callbacks = [SwapOptimizerCallback("td-amsgrad", optimizer_kwargs=dict(beta3=0.999)), VmaxReplacementCallback(log_freq=32)]
    model.learn(160, callback=callbacks)
    optimizers = agent_optimizers(model)
    assert optimizers and all(type(opt) is TdAmsGrad for opt in optimizers.values())
    assert all(g["beta3"] == 0.999 and g["k_dof"] == 1.0 for opt in optimizers.values() for g in opt.param_groups)
    assert (ENTROPY in optimizers) == (name in ("sac", "tqc", "crossq"))
    assert set(callbacks[1].optimizers) == {name.removesuffix(".optimizer").removesuffix("_optimizer") for name in optimizers}

    model.save(tmp_path / "agent")
    loaded = type(model).load(tmp_path / "agent", env=model.get_env(), device="cpu")
    reloaded = agent_optimizers(loaded)
    assert reloaded.keys() == optimizers.keys()
    for attribute, opt in optimizers.items():
        # SB3 rebuilds the entropy optimizer as torch Adam; it still holds d-AmsGrad's state
        expected = torch.optim.Adam if attribute == ENTROPY else TdAmsGrad
        assert type(reloaded[attribute]) is expected
        if attribute == ENTROPY:
            assert reloaded[attribute].state_dict()["state"].keys() == opt.state_dict()["state"].keys()
        else:
            assert_same_optimizer_state(opt, reloaded[attribute])
    if ENTROPY in reloaded:
        swap_optimizer(loaded, "td-amsgrad", only=ENTROPY, beta3=0.999)
    # track_every samples the steps counted from the first: a resumed agent samples the same ones
    steps_taken = {attribute: opt._steps_taken for attribute, opt in optimizers.items()}
    assert {attribute: opt._steps_taken for attribute, opt in agent_optimizers(loaded).items()} == steps_taken

    steps = loaded.num_timesteps
    fresh = [SwapOptimizerCallback("td-amsgrad", optimizer_kwargs=dict(beta3=0.999)), VmaxReplacementCallback(log_freq=32)]
    loaded.learn(96, reset_num_timesteps=False, callback=fresh)
    assert loaded.num_timesteps >= steps + 96
    assert all(type(opt) is TdAmsGrad for opt in agent_optimizers(loaded).values())
    for opt in agent_optimizers(loaded).values():
        assert all(state["step"].item() > 0 for state in opt.state.values())


def test_swap_on_entropy_keeps_state_of_a_resumed_run(tmp_path: Path) -> None:
    """After Algo.load the entropy Adam holds d-AmsGrad's state: swapping back loses nothing."""
    model = make_model("sac", optimizer_class=TdAmsGrad)
    model.learn(96, callback=SwapOptimizerCallback())
    before = model.ent_coef_optimizer.state_dict()
    model.save(tmp_path / "sac")
    loaded = SAC.load(tmp_path / "sac", env=model.get_env(), device="cpu")
    callback = SwapOptimizerCallback()
    loaded.learn(0, callback=callback, reset_num_timesteps=False)
    assert callback.swapped == [ENTROPY] and type(loaded.ent_coef_optimizer) is TdAmsGrad
    after = loaded.ent_coef_optimizer.state_dict()
    for key in ("exp_avg", "exp_avg_sq", "max_exp_avg_sq", "t_weight", "step"):
        assert torch.equal(before["state"][0][key], after["state"][0][key])


def test_swap_callback_names_a_misspelt_optimizer_or_attribute() -> None:
    with pytest.raises(ValueError, match="td-adamsgrad"):
        SwapOptimizerCallback("td-adamsgrad")
    model = make_model("sac", optimizer_class=TdAmsGrad)
    with pytest.raises(ValueError, match=r"only=\['ent_coef'\] names no optimizer of this SAC"):
        model.learn(0, callback=SwapOptimizerCallback(only=["ent_coef"]))
    model.learn(0, callback=SwapOptimizerCallback())  # the entropy optimizer's own name is fine
    assert SwapOptimizerCallback(only=ENTROPY).only == (ENTROPY,)  # one name, as a YAML may give it
    assert swap_optimizer(model, "td-amsgrad", only=ENTROPY) == [ENTROPY]
    with pytest.raises(ValueError, match="optimizer_class=3 is neither"):
        SwapOptimizerCallback(3)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("make", "match"),
    [
        (lambda: SwapOptimizerCallback(torch.optim.SGD), "optimizer_class='SGD' is neither a DAmsGrad class"),
        (lambda: SwapOptimizerCallback(torch.optim.Adam), "for torch's Adam, the preset 'adam'"),
        (lambda: SwapOptimizerCallback(""), "name=''"),
        (lambda: SwapOptimizerCallback(False), "optimizer_class=False"),  # type: ignore[arg-type]
        (lambda: SwapOptimizerCallback(only=None), "only=None"),  # type: ignore[arg-type]
        (lambda: SwapOptimizerCallback(optimizer_kwargs="beta3"), "optimizer_kwargs='beta3'"),  # type: ignore[arg-type]
        (lambda: SwapOptimizerCallback(optimizer_kwargs=dict(beta3=2.0)), "beta3=2.0"),
        (lambda: SwapOptimizerCallback("policy", optimizer_kwargs=dict(k_dof=-1)), "k_dof=-1"),
        (lambda: SwapOptimizerCallback(optimizer_kwargs=dict(foo=1)), "foo"),
        (lambda: VmaxReplacementCallback(log_freq=math.nan), "log_freq=nan"),
        (lambda: VmaxReplacementCallback(log_freq=0), "log_freq=0"),
        (lambda: VmaxReplacementCallback(log_freq=-1), "log_freq=-1"),
        (lambda: VmaxReplacementCallback(log_freq=np.float32(1000.5)), "log_freq=np.float32"),
        (lambda: VmaxReplacementCallback(log_freq=1.5), "log_freq=1.5"),
        (lambda: VmaxReplacementCallback(log_freq=True), "log_freq=True"),
        (lambda: VmaxReplacementCallback(log_freq="100"), "log_freq='100'"),  # type: ignore[arg-type]
        (lambda: VmaxReplacementCallback(per_layer="no"), "per_layer='no'"),  # type: ignore[arg-type]
        (lambda: VmaxReplacementCallback(diagnostics="no"), "diagnostics='no'"),  # type: ignore[arg-type]
    ],
)
def test_callback_arguments_are_refused_by_name_when_built(make: Any, match: str) -> None:
    """What would fail only inside model.learn, or count as true ("no"), fails when the callback is built."""
    with pytest.raises((ValueError, TypeError), match=match):
        make()


def test_callback_arguments_a_yaml_may_give_are_taken() -> None:
    assert VmaxReplacementCallback(log_freq=1.0e3).log_freq == 1000  # YAML's 1.0e+3 is a float
    for whole in (np.float16(1000.0), np.float32(1000.0), np.float64(1000.0), np.int32(1000)):  # e.g. from a numpy grid
        callback = VmaxReplacementCallback(log_freq=whole)
        assert callback.log_freq == 1000 and type(callback.log_freq) is int
    assert SwapOptimizerCallback(only={ENTROPY}).only == (ENTROPY,)  # as swap_optimizer takes any collection


def test_following_the_policy_takes_the_keywords_of_its_class() -> None:
    """The policy's class is known only when training starts: a DAmsGrad subclass of it may take more."""

    class Labelled(DAmsGrad):
        def __init__(self, params: Any, label: str = "", **kwargs: Any) -> None:
            super().__init__(params, **kwargs)
            self.label = label

    model = make_model("sac", optimizer_class=Labelled)
    callback = SwapOptimizerCallback("policy", optimizer_kwargs=dict(label="x", beta3=0.9))
    model.learn(0, callback=callback)
    assert model.ent_coef_optimizer.label == "x" and model.ent_coef_optimizer.param_groups[0]["beta3"] == 0.9
    with pytest.raises(ValueError, match=r"beta3=2\.0"):  # DAmsGrad's own keywords are still checked when built
        SwapOptimizerCallback("policy", optimizer_kwargs=dict(label="x", beta3=2.0))


def test_a_swap_to_a_class_that_cannot_take_the_moments_changes_nothing() -> None:
    """SGD would hold Adam's groups and fail at the next update (KeyError 'momentum'); torch Adam would
    keep beta3 and k_dof unused: both are refused before the agent changes."""
    model = make_model("sac", optimizer_class=TdAmsGrad)
    before = dict(agent_optimizers(model))
    for cls in (torch.optim.SGD, torch.optim.Adam, torch.optim.RMSprop):
        with pytest.raises(ValueError, match="is neither a DAmsGrad class"):
            swap_optimizer(model, cls)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="include_entropy='no'"):
        swap_optimizer(model, "td-amsgrad", include_entropy="no")  # type: ignore[arg-type]
    assert agent_optimizers(model) == before and model.policy.optimizer_class is TdAmsGrad


def test_swap_callback_takes_a_class_or_follows_the_policy() -> None:
    model = make_model("sac", optimizer_class=TdAmsGrad, optimizer_kwargs=dict(beta3=0.9995))
    callback = SwapOptimizerCallback(DAmsGrad, optimizer_kwargs=dict(k_dof=3.0))
    model.learn(0, callback=callback)
    assert callback.swapped == [ENTROPY] and type(model.ent_coef_optimizer) is DAmsGrad
    assert model.ent_coef_optimizer.param_groups[0]["k_dof"] == 3.0
    model = make_model("sac", optimizer_class=TdAmsGrad, optimizer_kwargs=dict(beta3=0.9995))
    model.learn(0, callback=SwapOptimizerCallback("policy"))
    group = model.ent_coef_optimizer.param_groups[0]
    assert type(model.ent_coef_optimizer) is TdAmsGrad and (group["beta3"], group["k_dof"]) == (0.9995, 1.0)
    assert group["betas"] == (0.9, 0.999) and group["eps"] == 1e-8  # SB3's entropy Adam's, as before the swap
    model = make_model("sac", optimizer_class=DAmsGrad, optimizer_kwargs=dict(beta3=0.99, k_dof=5.0))
    model.learn(0, callback=SwapOptimizerCallback("policy", optimizer_kwargs={"beta3": 0.9}))
    group = model.ent_coef_optimizer.param_groups[0]  # the callback's own kwargs win over the policy's
    assert type(model.ent_coef_optimizer) is DAmsGrad and (group["beta3"], group["k_dof"]) == (0.9, 5.0)
    adam_agent = make_model("sac")  # e.g. one that rl_zoo3 -i loaded with the Adam it was saved with
    with pytest.raises(ValueError, match=r"follows the policy's optimizer, but this SAC's is Adam.*-optimize, add --gym-pa"):
        adam_agent.learn(0, callback=SwapOptimizerCallback("policy"))
    assert type(adam_agent.ent_coef_optimizer) is torch.optim.Adam


def test_rates_of_an_optimizer_swapped_by_a_callback_listed_after_the_rate_callback(tmp_path: Path) -> None:
    model = make_model("sac", optimizer_class=TdAmsGrad)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    rates = VmaxReplacementCallback(log_freq=32)
    model.learn(128, callback=[rates, SwapOptimizerCallback()])
    assert sorted(rates.optimizers) == ["actor", "critic", "ent_coef"]
    rows = pd.read_csv(tmp_path / "progress.csv")
    assert rows["damsgrad/ent_coef_replacement_rate"].dropna().between(0, 1).all()
    assert rows["damsgrad/ent_coef_replacement_rate"].notna().sum() >= 1


def test_a_swap_to_the_class_an_optimizer_has_keeps_it_and_its_hyperparameters() -> None:
    model = make_model("sac", optimizer_class=TdAmsGrad, optimizer_kwargs=dict(beta3=0.999))
    callback = SwapOptimizerCallback()
    model.learn(64, callback=callback)
    entropy = model.ent_coef_optimizer
    callback = SwapOptimizerCallback()
    model.learn(32, callback=callback, reset_num_timesteps=False)
    assert callback.swapped == [] and model.ent_coef_optimizer is entropy  # a resumed run keeps its state
    swap_optimizer(model, "td-amsgrad")  # the same class: the loaded beta3 stays
    assert model.actor.optimizer.param_groups[0]["beta3"] == 0.999


def test_a_same_class_swap_keeps_the_policys_own_hyperparameters(tmp_path: Path) -> None:
    """The live optimizers keep their loaded beta3 on a swap to their own class: the policy's kwargs must
    say so too, or the entropy optimizer following the policy and Algo.load would get the preset's."""
    model = make_model("sac", optimizer_class=TdAmsGrad, optimizer_kwargs=dict(beta3=0.999))
    swap_optimizer(model, "td-amsgrad", include_entropy=False)
    assert model.actor.optimizer.param_groups[0]["beta3"] == 0.999
    assert model.policy.optimizer_kwargs == {"beta3": 0.999}
    model.learn(16, callback=SwapOptimizerCallback("policy"))
    assert model.ent_coef_optimizer.param_groups[0]["beta3"] == 0.999
    swap_optimizer(model, "td-amsgrad", include_entropy=False, k_dof=2.0)  # new kwargs on top of the kept ones
    assert model.policy.optimizer_kwargs == {"beta3": 0.999, "k_dof": 2.0}
    model.save(tmp_path / "sac")
    loaded = SAC.load(tmp_path / "sac", device="cpu")
    assert loaded.policy_kwargs["optimizer_kwargs"] == {"beta3": 0.999, "k_dof": 2.0}
    assert (loaded.actor.optimizer.param_groups[0]["beta3"], loaded.actor.optimizer.param_groups[0]["k_dof"]) == (0.999, 2.0)
    swap_optimizer(model, "amsgrad", include_entropy=False)  # another class: its own beta3, not the old class's
    assert model.policy.optimizer_kwargs == {} and model.actor.optimizer.param_groups[0]["beta3"] == 1.0


def test_learning_rate_schedule_still_drives_lr() -> None:
    model = PPO("MlpPolicy", "Pendulum-v1", n_steps=64, batch_size=64, n_epochs=1, seed=0, device="cpu",
                learning_rate=lambda remaining: 1e-3 * remaining, policy_kwargs=dict(optimizer_class=TdAmsGrad))  # fmt: skip
    model.learn(192)
    expected = model.lr_schedule(model._current_progress_remaining)
    assert model.policy.optimizer.param_groups[0]["lr"] == pytest.approx(expected)
    assert expected < 1e-3


def test_callback_keys_land_in_csv_with_rates_in_unit_interval(tmp_path: Path) -> None:
    # beta3 above beta2: v_max >= v, with replacements that are neither all nor none
    model = make_model("sac", optimizer_class=TdAmsGrad, optimizer_kwargs=dict(beta3=0.9999))
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(256, log_interval=1, callback=[SwapOptimizerCallback(), VmaxReplacementCallback(log_freq=40, per_layer=True)])
    table = pd.read_csv(tmp_path / "progress.csv")
    columns = [c for c in table.columns if c.startswith("damsgrad/") and "replacement" in c]
    for label in ("actor", "critic", "ent_coef"):
        assert f"damsgrad/{label}_replacement_rate" in columns
    assert any("/actor/" in c for c in columns)  # per layer
    values = table[columns].to_numpy().ravel()
    values = values[~pd.isna(values)]
    assert len(values) > 0 and ((values >= 0) & (values <= 1)).all() and (values < 1).any()
    ratios = table["damsgrad/critic_vmax_over_v"].dropna()
    assert len(ratios) and (ratios >= 1.0).all() and (ratios > 1.0).any()


def test_records_land_every_log_freq_steps_and_tracking_starts_fresh() -> None:
    at: list[int] = []

    class Spy(VmaxReplacementCallback):
        def _record(self, final: bool) -> None:
            at.append(self.num_timesteps)
            super()._record(final)

    model = make_model("sac", optimizer_class=TdAmsGrad)
    model.actor.optimizer.track_replacements = True
    model.learn(64)  # counts that belong to no run of the callback
    callback = Spy(log_freq=32)
    callback.init_callback(model)
    callback.on_training_start(locals(), globals())
    for label, optimizer in callback.optimizers.items():
        assert optimizer.track_replacements and optimizer.track_every == callback.track_every == 10, label
        assert all(c.total == 0 for c in optimizer.replacement_counts(reset=False)), label
    model.learn(100, callback=Spy(log_freq=32), reset_num_timesteps=False)
    # every log_freq steps, then at training end (SAC collects train_freq = 8 steps at a time)
    assert at == [64 + 32, 64 + 64, 64 + 96, model.num_timesteps] and model.num_timesteps == 168


def test_the_rate_callback_warns_when_the_agent_has_no_damsgrad() -> None:
    model = make_model("ppo")  # e.g. an Adam agent that rl_zoo3 -i continued with a td-AmsGrad YAML
    # or a trial of rl_zoo3 -optimize without the package's samplers: the warning names both causes
    with pytest.warns(
        UserWarning, match=r"no DAmsGrad \({'policy.optimizer': 'Adam'}\).*--gym-packages sb3_damsgrad.zoo.tuning"
    ):
        model.learn(64, callback=VmaxReplacementCallback(log_freq=32))


def test_second_momentum_diagnostics_against_the_state() -> None:
    from sb3_damsgrad.sb3.callbacks import second_momentum_diagnostics

    p = torch.zeros(3, dtype=torch.float64)
    optimizer = DAmsGrad([p], lr=0.01, betas=(0.9, 0.99), beta3=0.999, k_dof=math.inf)
    assert all(math.isnan(value) for value in second_momentum_diagnostics(optimizer).values())
    for grad in ([3.0, -1.0, 0.5], [0.1, 0.2, -0.1], [0.0, 0.1, 0.1]):  # shrinking: v_max stays above v
        p.grad = torch.tensor(grad, dtype=torch.float64)
        optimizer.step()
    state = optimizer.state[p]
    m, v, v_max, t = state["exp_avg"], state["exp_avg_sq"], state["max_exp_avg_sq"], float(state["step"])
    update = 0.01 / (1 - 0.9**t) * m.abs() / ((v_max / (1 - 0.99**t)).sqrt() + 1e-8)
    diagnostics = second_momentum_diagnostics(optimizer)
    assert diagnostics["vmax_over_v"] == pytest.approx(float(v_max.sum() / v.sum()), rel=1e-12)
    assert diagnostics["vmax_over_v"] > 1.0
    assert diagnostics["mean_update"] == pytest.approx(float(update.mean()), rel=1e-12)


def test_swap_an_adam_agent_keeps_its_moments(tmp_path: Path) -> None:
    model = make_model("sac")  # SB3's default: torch Adam everywhere
    model.learn(96)
    model.save(tmp_path / "adam")
    loaded = SAC.load(tmp_path / "adam", env=model.get_env(), device="cpu")
    adam_states = {name: opt.state_dict() for name, opt in agent_optimizers(loaded).items()}
    swapped = swap_optimizer(loaded, "td-amsgrad", beta3=0.9999)
    assert sorted(swapped) == sorted(adam_states)
    for name, opt in agent_optimizers(loaded).items():
        assert type(opt) is TdAmsGrad and opt.param_groups[0]["beta3"] == 0.9999
        assert opt.param_groups[0]["lr"] == adam_states[name]["param_groups"][0]["lr"]
        for index, adam_state in adam_states[name]["state"].items():
            state = opt.state_dict()["state"][index]
            assert torch.equal(state["exp_avg"], adam_state["exp_avg"])
            assert torch.equal(state["max_exp_avg_sq"], adam_state["exp_avg_sq"])
            assert state["step"].item() == adam_state["step"].item()
    loaded.learn(64, reset_num_timesteps=False)
    loaded.save(tmp_path / "swapped")
    again = SAC.load(tmp_path / "swapped", device="cpu")
    assert type(again.actor.optimizer) is TdAmsGrad and type(again.critic.optimizer) is TdAmsGrad
    assert again.actor.optimizer.param_groups[0]["beta3"] == 0.9999


def test_swap_rejects_bad_hyperparameters_before_changing_the_agent() -> None:
    model = make_model("ppo")
    before = model.policy.optimizer
    with pytest.raises(ValueError, match="beta3"):
        swap_optimizer(model, DAmsGrad, beta3=2.0)
    with pytest.raises(ValueError, match="name"):
        swap_optimizer(model, "rmsprop")
    with pytest.raises(ValueError, match=r"lr=0\.001.*learning_rate"):  # SB3 would fail to load the agent
        swap_optimizer(model, "td-amsgrad", lr=1e-3)
    with pytest.raises(ValueError, match=r"lr=0\.001"):
        SwapOptimizerCallback(optimizer_kwargs=dict(lr=1e-3))
    with pytest.raises(ValueError, match=r"params=.*cannot be given"):
        swap_optimizer(model, "td-amsgrad", params=[torch.zeros(1)])
    with pytest.raises(ValueError, match=r"params=.*cannot be given"):
        SwapOptimizerCallback(optimizer_kwargs=dict(params=[]))
    assert model.policy.optimizer is before and not math.isnan(before.param_groups[0]["lr"])


def test_the_last_window_is_written_when_training_ends_on_a_record(tmp_path: Path) -> None:
    """The run ends on a record (256 = 2 x 128) and SAC dumps nothing more (log_interval): the
    callback dumps that window itself."""
    model = make_model("sac", optimizer_class=TdAmsGrad)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(256, log_interval=1000, callback=VmaxReplacementCallback(log_freq=128))
    table = pd.read_csv(tmp_path / "progress.csv")
    assert table["damsgrad/actor_replacement_rate"].notna().sum() == 1


def count_windows(monkeypatch: pytest.MonkeyPatch) -> list[tuple[int, int]]:
    """Spy on every counted window: ``(replaced, total)`` of each ``replacement_counts(reset=True)``."""
    windows: list[tuple[int, int]] = []
    original = DAmsGrad.replacement_counts

    def spy(self: DAmsGrad, reset: bool = True) -> Any:
        counts = original(self, reset)
        if reset and sum(c.total for c in counts):
            windows.append((sum(c.replaced for c in counts), sum(c.total for c in counts)))
        return counts

    monkeypatch.setattr(DAmsGrad, "replacement_counts", spy)
    return windows


def test_the_update_after_the_last_step_is_logged(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """PPO trains after its last rollout (192 = 3 x 64, on a record): each of the 3 train() calls
    reaches the log, the last one through the callback's dump at training end. SB3 dumped the
    second at that same step, so the last record there covers both: the step's last record is the
    rate of everything since the previous step's (a reader keeping one value per step keeps it)."""
    windows = count_windows(monkeypatch)
    model = PPO("MlpPolicy", "CartPole-v1", n_steps=64, batch_size=64, n_epochs=1, seed=0, device="cpu",
                policy_kwargs=dict(optimizer_class=TdAmsGrad))  # fmt: skip
    model.set_logger(configure(str(tmp_path), ["csv"]))
    callback = VmaxReplacementCallback(log_freq=64, track_every=1)
    model.learn(192, callback=callback)
    table = pd.read_csv(tmp_path / "progress.csv").dropna(subset=["damsgrad/policy_replacement_rate"])
    assert len(windows) == 3
    (r1, t1), (r2, t2), (r3, t3) = windows
    assert table["damsgrad/policy_replacement_rate"].to_list() == pytest.approx(
        [r1 / t1, r2 / t2, (r2 + r3) / (t2 + t3)], rel=1e-12
    )
    assert table["time/total_timesteps"].iloc[1] == 192
    # the callback's own dump at training end names its step too: a CSV keeps no other
    assert table["time/total_timesteps"].to_list() == [128, 192, 192]
    assert callback._watcher not in model.logger.output_formats  # gone with the training


def test_the_record_at_training_end_leaves_out_windows_dumped_at_an_earlier_step(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """SAC dumps at the episode end (Pendulum: step 200), which held the records at 100 and 200; the
    record at training end (256) covers only the windows counted after that dump."""
    windows = count_windows(monkeypatch)
    model = make_model("sac", optimizer_class=TdAmsGrad)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(256, log_interval=1, callback=VmaxReplacementCallback(log_freq=100, track_every=1))
    table = pd.read_csv(tmp_path / "progress.csv").dropna(subset=["damsgrad/actor_replacement_rate"])
    assert len(windows) == 6 and table["time/total_timesteps"].to_list() == [200, 256]  # actor, critic at 100, 200, 256
    for i, label in enumerate(("actor", "critic")):
        (r1, t1), (r2, t2), (r3, t3) = windows[i::2]
        expected = [(r1 + r2) / (t1 + t2), r3 / t3]  # the dump at 200, then the windows after it only
        assert table[f"damsgrad/{label}_replacement_rate"].to_list() == pytest.approx(expected, rel=1e-12)


def test_nothing_counted_after_a_dump_at_the_last_step_records_nothing_more(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """SAC dumps at step 200 and trains once more, on steps that track_every does not count: the
    record at training end has no window of its own and repeats nothing of the dumped ones."""
    windows = count_windows(monkeypatch)
    model = make_model("sac", optimizer_class=TdAmsGrad)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    # optimizer steps 0-15 before the record at 100, 16-39 before the one at 200, then 40 and 41: counted are 0 and 30
    model.learn(200, log_interval=1, callback=VmaxReplacementCallback(log_freq=100, track_every=30))
    assert len(windows) == 4 and model.actor.optimizer._steps_taken == 42
    table = pd.read_csv(tmp_path / "progress.csv")
    assert table["time/total_timesteps"].to_list() == [200]
    for i, label in enumerate(("actor", "critic")):
        (r1, t1), (r2, t2) = windows[i::2]
        assert table[f"damsgrad/{label}_replacement_rate"].item() == pytest.approx((r1 + r2) / (t1 + t2), rel=1e-12)


def test_records_between_two_dumps_are_merged(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """SB3's logger keeps one value per key until it dumps: with log_freq far below the dump interval
    the dumped rate covers every window since the previous dump, not only the last one."""
    windows = count_windows(monkeypatch)
    layer_windows: list[list[tuple[int, int, int]]] = []
    counted = DAmsGrad.replacement_counts

    def per_layer(self: DAmsGrad, reset: bool = True) -> Any:
        counts = counted(self, reset)
        if reset and sum(c.total for c in counts):
            layer_windows.append([(id(c.param), c.replaced, c.total) for c in counts])
        return counts

    monkeypatch.setattr(DAmsGrad, "replacement_counts", per_layer)
    model = make_model("sac", optimizer_class=TdAmsGrad)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(256, log_interval=1000, callback=VmaxReplacementCallback(log_freq=32, track_every=1, per_layer=True))
    table = pd.read_csv(tmp_path / "progress.csv")
    assert len(windows) > 4 and len(table) == 1  # the actor's and critic's windows, one dump at the end
    actor, critic = (table[f"damsgrad/{label}_replacement_rate"].item() for label in ("actor", "critic"))
    merged = [sum(r for r, _ in windows[i::2]) / sum(t for _, t in windows[i::2]) for i in (0, 1)]
    assert (actor, critic) == pytest.approx(merged, rel=1e-12)
    assert table.filter(like="damsgrad/actor/").notna().all(axis=None)
    # each layer's rate is merged over the same windows
    names = {id(p): name for name, p in model.policy.named_parameters()}
    compared = 0
    for label, optimizer_windows in (("actor", layer_windows[0::2]), ("critic", layer_windows[1::2])):
        for param_id, name in names.items():
            counted = [(r, t) for window in optimizer_windows for i, r, t in window if i == param_id]
            if counted:
                expected = sum(r for r, _ in counted) / sum(t for _, t in counted)
                assert table[f"damsgrad/{label}/{name}_replacement_rate"].item() == pytest.approx(expected, rel=1e-12)
                compared += 1
    assert compared == len(list(model.actor.parameters())) + len(list(model.critic.parameters()))


def test_per_layer_rates_keep_out_of_the_stdout_table(tmp_path: Path) -> None:
    """SB3's stdout table cuts keys to 36 characters, where PPO's ``mlp_extractor.policy_net.0.weight``
    and ``.0.bias`` collide; CSV and TensorBoard get every layer."""
    model = PPO("MlpPolicy", "CartPole-v1", n_steps=64, batch_size=64, n_epochs=1, seed=0, device="cpu",
                policy_kwargs=dict(optimizer_class=TdAmsGrad))  # fmt: skip
    model.set_logger(configure(str(tmp_path), ["stdout", "csv"]))
    model.learn(128, callback=VmaxReplacementCallback(log_freq=64, per_layer=True))
    table = pd.read_csv(tmp_path / "progress.csv")
    assert "damsgrad/policy/mlp_extractor.policy_net.0.bias_replacement_rate" in table.columns


def test_swap_names_the_optimizers_an_unknown_only_could_mean() -> None:
    model = make_model("sac")
    with pytest.raises(ValueError, match=r"actor\.optimizer"):
        swap_optimizer(model, "td-amsgrad", only=("actor",))
    assert type(model.actor.optimizer) is torch.optim.Adam


@pytest.mark.parametrize("name", ["t-adam", "adam", "amsgrad", "d-amsgrad"])
def test_a_swap_to_another_preset_takes_its_beta3_and_k_dof(name: str) -> None:
    """Loading a TdAmsGrad's state keeps its beta3 and k_dof (right for resuming); a swap to another
    preset must end on that preset's, with beta3 = beta2 at the Adam end."""
    model = make_model("ppo", optimizer_class=TdAmsGrad, optimizer_kwargs=dict(betas=(0.9, 0.99)))
    model.learn(64)
    swap_optimizer(model, name)
    group = model.policy.optimizer.param_groups[0]
    expected = {"t-adam": (0.99, 1.0), "adam": (0.99, math.inf), "amsgrad": (1.0, math.inf), "d-amsgrad": (0.99999, math.inf)}
    assert (group["beta3"], group["k_dof"]) == expected[name] and group["betas"] == (0.9, 0.99)
    swap_optimizer(model, name, beta3=0.9995)
    assert model.policy.optimizer.param_groups[0]["beta3"] == 0.9995


def test_a_swap_from_adam_with_another_beta2_ends_at_the_adam_end() -> None:
    model = make_model("sac", optimizer_kwargs=dict(betas=(0.9, 0.99)))
    model.learn(64)
    swap_optimizer(model, "t-adam")
    assert all(opt.param_groups[0]["beta3"] == 0.99 for opt in (model.actor.optimizer, model.critic.optimizer))
    # Adam's betas carry over to the new class in the policy's kwargs, which Algo.load rebuilds from
    assert model.policy.optimizer_kwargs == {"betas": (0.9, 0.99)} == model.policy_kwargs["optimizer_kwargs"]


def test_a_swap_of_part_of_a_policy_is_refused_before_anything_changes() -> None:
    """SB3 keeps one optimizer_class per policy: Algo.load would rebuild the critic with the actor's class."""
    model = make_model("sac")
    with pytest.raises(ValueError, match=r"critic\.optimizer"):
        swap_optimizer(model, "td-amsgrad", only=("actor.optimizer",))
    assert type(model.actor.optimizer) is torch.optim.Adam and model.policy.optimizer_class is torch.optim.Adam
    assert swap_optimizer(model, "td-amsgrad", only=("ent_coef_optimizer",)) == ["ent_coef_optimizer"]


def test_an_entropy_only_swap_leaves_the_policys_optimizer_alone(tmp_path: Path) -> None:
    """The policy's optimizer_class is what Algo.load rebuilds the actor and critic with: a swap of the
    entropy optimizer alone must not make an Adam agent's policy a td-AmsGrad one."""
    model = make_model("sac")
    assert swap_optimizer(model, "td-amsgrad", only=ENTROPY) == [ENTROPY]
    assert model.policy.optimizer_class is torch.optim.Adam and model.policy.optimizer_kwargs == {}
    assert "optimizer_class" not in model.policy_kwargs and "optimizer_kwargs" not in model.policy_kwargs
    model.save(tmp_path / "sac")
    loaded = SAC.load(tmp_path / "sac", device="cpu")
    assert loaded.policy.optimizer_class is torch.optim.Adam
    assert type(loaded.actor.optimizer) is torch.optim.Adam and type(loaded.critic.optimizer) is torch.optim.Adam


def test_a_swap_from_rmsprop_is_refused_by_name_with_nothing_changed() -> None:
    """A2C's default RMSprop has no Adam moments: the error says so (it was the loader's 'lacks
    betas'), before any optimizer is swapped."""
    model = make_model("a2c")
    before = model.policy.optimizer
    with pytest.raises(ValueError, match="RMSprop, whose state has no Adam moments"):
        swap_optimizer(model, "td-amsgrad")
    assert model.policy.optimizer is before and model.policy.optimizer_class is torch.optim.RMSprop


def test_the_rate_callback_warns_of_an_adam_holding_a_damsgrads_state_after_load(tmp_path: Path) -> None:
    """SB3 rebuilds the entropy optimizer with torch's Adam on load: without SwapOptimizerCallback it
    continues as Adam, untracked, though it holds td-AmsGrad's state."""
    model = make_model("sac", optimizer_class=TdAmsGrad)
    model.learn(64, callback=[SwapOptimizerCallback(), VmaxReplacementCallback(log_freq=32)])
    model.save(tmp_path / "sac")
    loaded = SAC.load(tmp_path / "sac", env=model.get_env(), device="cpu")
    assert type(loaded.ent_coef_optimizer) is torch.optim.Adam
    with pytest.warns(UserWarning, match=r"\{'ent_coef_optimizer': 'Adam'\} of this SAC hold a DAmsGrad's state"):
        loaded.learn(32, callback=VmaxReplacementCallback(log_freq=32), reset_num_timesteps=False)
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # swapped again: nothing to warn of
        loaded.learn(32, callback=[SwapOptimizerCallback(), VmaxReplacementCallback(log_freq=32)], reset_num_timesteps=False)
    assert type(loaded.ent_coef_optimizer) is TdAmsGrad


def test_the_swap_callback_warns_when_an_agent_has_nothing_it_swaps_by_default() -> None:
    model = make_model("ppo")  # no entropy optimizer, and a policy left to policy_kwargs
    with pytest.warns(
        UserWarning, match=r"no \['ent_coef_optimizer'\], so nothing was swapped, and \{'policy.optimizer': 'Adam'\}"
    ):
        model.learn(64, callback=SwapOptimizerCallback())
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a td-AmsGrad policy: nothing else to swap, nothing to warn of
        make_model("ppo", optimizer_class=TdAmsGrad).learn(64, callback=SwapOptimizerCallback())


def _large_generated_numels(model: Any) -> list[int]:
    """The sizes of the tensors that the policy optimizers' large-tensor generated steps took (``compiled=True``)."""
    numels = []
    for name, opt in agent_optimizers(model).items():
        for _, cached in opt._cache.values() if name != ENTROPY else ():
            for bucket in cached:
                split = bucket.workspace.generated
                large = None if split is None or split.large_workspace is None else split.large_workspace.generated
                if large is not None and large.big and large.update is not None:
                    numels += [p.numel() for p in large.part(split.part(bucket.params, large=True))]
    return numels


def test_an_agent_with_a_large_layer_takes_its_generated_step_and_keeps_it_when_loaded(tmp_path: Path) -> None:
    """``optimizer_kwargs=dict(compiled=True)`` reaches the policy's optimizers, whose 300x300 layer
    (90,000 elements, above the small tensors' step) takes the large tensors' generated step, and comes back with
    a loaded agent."""
    policy_kwargs = dict(net_arch=[300, 300], optimizer_class=TdAmsGrad, optimizer_kwargs=dict(compiled=True))
    model = SAC("MlpPolicy", "Pendulum-v1", seed=0, device="cpu", policy_kwargs=policy_kwargs, **OFF_POLICY)
    model.learn(48)
    assert 90_000 in _large_generated_numels(model)
    model.save(tmp_path / "agent")
    loaded = SAC.load(tmp_path / "agent", env=model.get_env(), device="cpu")
    policy_optimizers = {name: opt for name, opt in agent_optimizers(loaded).items() if name != ENTROPY}
    assert policy_optimizers and all(g["compiled"] for opt in policy_optimizers.values() for g in opt.param_groups)
    loaded.learn(16, reset_num_timesteps=False)
    assert 90_000 in _large_generated_numels(loaded)


def test_an_agent_with_compiled_true_takes_the_generated_step_and_resumes(tmp_path: Path) -> None:
    """SB3's small networks take td-AmsGrad's generated step (every tensor under 65,536 elements), the
    replacement callback reads its counts, and a loaded agent's optimizers continue from the saved state."""
    model = make_model("sac", optimizer_class=TdAmsGrad, optimizer_kwargs=dict(compiled=True, beta3=0.999))
    rates = VmaxReplacementCallback(log_freq=16)
    model.learn(96, callback=rates)
    optimizers = {name: opt for name, opt in agent_optimizers(model).items() if name != ENTROPY}
    for opt in optimizers.values():
        buckets = [bucket for _, cached in opt._cache.values() for bucket in cached]
        assert buckets and all(bucket.workspace.generated is not None for bucket in buckets)
    assert all(0.0 <= rate <= 1.0 for rate in model.logger.name_to_value.values() if isinstance(rate, float))
    model.save(tmp_path / "agent")
    loaded = SAC.load(tmp_path / "agent", env=model.get_env(), device="cpu")
    for name, opt in optimizers.items():
        assert_same_optimizer_state(opt, agent_optimizers(loaded)[name])
    saved_steps = {name: [s["step"].item() for s in opt.state.values()] for name, opt in optimizers.items()}
    loaded.learn(32, reset_num_timesteps=False, callback=VmaxReplacementCallback(log_freq=16))
    for name, opt in agent_optimizers(loaded).items():
        if name != ENTROPY:
            assert [s["step"].item() for s in opt.state.values()] > saved_steps[name]
            buckets = [bucket for _, cached in opt._cache.values() for bucket in cached]
            assert buckets and all(bucket.workspace.generated is not None for bucket in buckets)


def test_the_default_swap_after_load_resumes_the_saved_entropy_optimizer_as_trained(tmp_path: Path) -> None:
    kwargs = dict(beta3=0.9995)
    model = make_model("sac", optimizer_class=DAmsGrad, optimizer_kwargs=kwargs)
    model.learn(64, callback=SwapOptimizerCallback("d-amsgrad", optimizer_kwargs=kwargs))
    model.save(tmp_path / "agent")
    loaded = SAC.load(tmp_path / "agent", device="cpu", env=model.get_env())
    assert type(loaded.ent_coef_optimizer) is torch.optim.Adam  # SB3 rebuilds it as Adam over the saved state
    loaded.learn(10, callback=SwapOptimizerCallback(), reset_num_timesteps=False)
    entropy = loaded.ent_coef_optimizer
    assert isinstance(entropy, DAmsGrad)
    assert [(g["beta3"], g["k_dof"]) for g in entropy.param_groups] == [(0.9995, math.inf)]


def test_the_default_swap_of_a_fresh_adam_takes_td_amsgrad() -> None:
    model = make_model("sac")
    model.learn(40, callback=SwapOptimizerCallback())
    assert type(model.ent_coef_optimizer) is TdAmsGrad


def test_an_optimizer_instance_given_for_its_class_is_refused_in_one_line() -> None:
    with pytest.raises(TypeError, match=r"pass the class itself: policy_kwargs=dict\(optimizer_class=TdAmsGrad\)"):
        make_model("sac", optimizer_class=TdAmsGrad())
    instance = TdAmsGrad([torch.nn.Parameter(torch.zeros(1))])
    with pytest.raises(TypeError, match="give SB3 the class"):
        make_model("ppo", optimizer_class=instance)
