"""The RL Zoo YAMLs in hyperparams/: in sync with rl_zoo3's values, and runnable with rl_zoo3's commands."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import optuna
import pytest
import torch
import yaml
from rl_zoo3 import hyperparams_opt

from sb3_damsgrad import PRESETS, TdAmsGrad
from sb3_damsgrad.zoo.hyperparams import (
    ALGOS,
    ENVS,
    TORCH_ADAM,
    VARIANTS,
    check_override_names,
    damsgrad_hyperparams,
    expected_files,
    zoo_hyperparams,
)

ROOT = Path(__file__).resolve().parents[2]
#: overrides that make a run last a few seconds; everything else comes from the YAML
SHORT = {
    "ppo": ["n_envs:2", "n_steps:64", "batch_size:64", "n_epochs:1"],
    "sac": ["learning_starts:100"],
    "td3": ["learning_starts:100"],
    "tqc": ["learning_starts:100"],
}
STEPS = {"ppo": "256", "sac": "300", "td3": "300", "tqc": "300"}


def zoo(*args: str, cwd: Path, module: bool = False) -> str:
    command = [sys.executable, "-m", "rl_zoo3.train"] if module else [str(Path(sys.executable).parent / "rl_zoo3"), "train"]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    result = subprocess.run([*command, *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    return result.stdout


def test_committed_yamls_are_the_generated_ones() -> None:
    for path, text in expected_files(ROOT / "hyperparams").items():
        assert path.read_text() == text, f"{path} is stale: run `python -m sb3_damsgrad.zoo.hyperparams`"


@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize("algo", ALGOS)
def test_only_the_optimizer_differs_from_rl_zoo3(algo: str, variant: str) -> None:
    namespace = {"nn": torch.nn}
    for env in ENVS:
        ours, theirs = damsgrad_hyperparams(algo, env, variant), zoo_hyperparams(algo, env)
        assert {k: v for k, v in ours.items() if k not in ("policy_kwargs", "callback")} == {
            k: v for k, v in theirs.items() if k != "policy_kwargs"
        }
        our_kwargs = eval(ours.get("policy_kwargs", "dict()"), namespace)
        their_kwargs = eval(theirs.get("policy_kwargs", "dict()"), namespace)
        optimizer = our_kwargs.pop("optimizer_class", None)
        assert optimizer is (None if variant == TORCH_ADAM else PRESETS[variant])
        optimizer_kwargs = our_kwargs.pop("optimizer_kwargs", {})
        assert optimizer_kwargs == ({"eps": 1e-5} if algo == "ppo" and variant != TORCH_ADAM else {})
        assert our_kwargs == their_kwargs


def test_policy_kwargs_with_a_trailing_comma_stay_python() -> None:
    # rl_zoo3 writes some entries as "dict(..., lstm_hidden_size=128, )"
    kwargs = damsgrad_hyperparams("ppo_lstm", "HalfCheetahBulletEnv-v0", "td-amsgrad")["policy_kwargs"]
    theirs = zoo_hyperparams("ppo_lstm", "HalfCheetahBulletEnv-v0")["policy_kwargs"]
    assert theirs.replace(" ", "").endswith(",)")
    ours = eval(kwargs, {"nn": torch.nn})
    assert ours.pop("optimizer_class") is TdAmsGrad and ours.pop("optimizer_kwargs") == {"eps": 1e-5}
    assert ours == eval(theirs, {"nn": torch.nn})


def test_the_default_yamls_are_td_amsgrad() -> None:
    for algo in ALGOS:
        table = yaml.safe_load((ROOT / "hyperparams" / f"{algo}.yml").read_text())
        assert set(table) == set(ENVS)
        for entry in table.values():
            assert "TdAmsGrad" in entry["policy_kwargs"]
            assert any("VmaxReplacementCallback" in str(c) for c in entry["callback"])


@pytest.mark.parametrize("env", ENVS)
@pytest.mark.parametrize("algo", ALGOS)
def test_every_entry_trains_with_rl_zoo3(algo: str, env: str, tmp_path: Path) -> None:
    out = zoo("--algo", algo, "--env", env, "-conf", str(ROOT / "hyperparams" / f"{algo}.yml"), "-n", STEPS[algo],
              "--hyperparams", *SHORT[algo], "-f", "logs", "--seed", "0", "--eval-freq", "-1", cwd=tmp_path)  # fmt: skip
    rates = [line for line in out.splitlines() if "replacement_rate" in line]
    assert rates, out[-2000:]
    assert all(0.0 <= float(line.split("|")[2]) <= 1.0 for line in rates)
    assert (tmp_path / "logs" / algo / f"{env}_1" / f"{env}.zip").exists()


def test_python_m_train_then_enjoy(tmp_path: Path) -> None:
    env = "InvertedPendulumBulletEnv-v0"
    zoo("--algo", "sac", "--env", env, "-conf", str(ROOT / "hyperparams" / "sac.yml"), "-n", "200",
        "--hyperparams", "learning_starts:100", "-f", "logs", "--seed", "0", "--eval-freq", "-1",
        cwd=tmp_path, module=True)  # fmt: skip
    enjoy = subprocess.run(
        [str(Path(sys.executable).parent / "rl_zoo3"), "enjoy", "--algo", "sac", "--env", env, "-f", "logs", "--exp-id", "1",
         "--no-render", "-n", "50", "--deterministic"],
        cwd=tmp_path, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert enjoy.returncode == 0, enjoy.stdout[-2000:] + enjoy.stderr[-2000:]


def test_optimize_searches_beta3_and_k_dof(tmp_path: Path) -> None:
    out = zoo("--algo", "td3", "--env", "InvertedPendulumBulletEnv-v0", "-conf", str(ROOT / "hyperparams" / "td3.yml"),
              "-n", "200", "--hyperparams", "learning_starts:100", "-optimize", "--n-trials", "2", "--n-jobs", "1",
              "--sampler", "random", "--pruner", "none", "--n-evaluations", "1", "--eval-episodes", "1",
              "--gym-packages", "sb3_damsgrad.zoo.tuning", "-f", "logs", "--seed", "0", cwd=tmp_path)  # fmt: skip
    assert "one_minus_beta3" in out and "k_dof" in out, out[-3000:]


@pytest.mark.parametrize("algo", ["td3", "ppo"])
def test_a_trials_params_convert_to_damsgrad(algo: str) -> None:
    """What ``rl_zoo3 train --trial-id`` trains: ``HYPERPARAMS_CONVERTER[algo](trial.params)`` (in load_trial)."""
    import optuna

    from sb3_damsgrad import DAmsGrad
    from sb3_damsgrad.zoo import tuning

    tuning.install()  # a second time: nothing is wrapped twice
    trial = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=0)).ask()
    sampled = hyperparams_opt.HYPERPARAMS_SAMPLER[algo](trial, 1, 1, {"using_her_replay_buffer": False})
    converted = hyperparams_opt.HYPERPARAMS_CONVERTER[algo](trial.params)
    assert not {"one_minus_beta3", "k_dof"} & set(converted)
    # beta3 from beta2 = 0.999 up: below it every beta3 is the same optimizer (Adam's second momentum)
    space = trial.distributions["one_minus_beta3"]
    assert (space.low, space.high, space.log) == (1e-6, pytest.approx(1e-3, rel=1e-12), True)
    k_dof = trial.distributions["k_dof"]  # from heavy tails (0.1) to near Adam's Gaussian momentum (100)
    assert (type(k_dof), k_dof.low, k_dof.high, k_dof.log) == (optuna.distributions.FloatDistribution, 0.1, 100.0, True)
    kwargs = converted["policy_kwargs"]
    assert kwargs["optimizer_class"] is DAmsGrad
    eps = {"eps": 1e-5} if algo == "ppo" else {}
    assert kwargs["optimizer_kwargs"] == {"beta3": 1 - trial.params["one_minus_beta3"], "k_dof": trial.params["k_dof"], **eps}
    assert kwargs == sampled["policy_kwargs"]  # the trial re-trains with what it was tuned with
    converter = hyperparams_opt.HYPERPARAMS_CONVERTER[algo]
    assert getattr(converter, "damsgrad", False) and not getattr(converter.__wrapped__, "damsgrad", False)  # type: ignore[attr-defined]


@pytest.mark.parametrize(("algo", "own_keys"), [("td3", {"net_arch"}), ("ppo", {"net_arch", "activation_fn"})])
def test_a_wrapped_sampler_keeps_rl_zoo3s_policy_kwargs(algo: str, own_keys: set[str]) -> None:
    """The optimizer is added to the policy_kwargs rl_zoo3's own sampler returned, which keep every key."""
    from sb3_damsgrad import DAmsGrad
    from sb3_damsgrad.zoo import tuning

    tuning.install()
    trial = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=0)).ask()
    sampler = hyperparams_opt.HYPERPARAMS_SAMPLER[algo]
    sampled = sampler(trial, 1, 1, {"using_her_replay_buffer": False})
    own = sampler.__wrapped__(optuna.trial.FixedTrial(trial.params), 1, 1, {"using_her_replay_buffer": False})  # type: ignore[attr-defined]
    assert set(own["policy_kwargs"]) == own_keys
    optimizer_kwargs = {**({"eps": 1e-5} if algo == "ppo" else {}), "beta3": 1 - trial.params["one_minus_beta3"],
                        "k_dof": trial.params["k_dof"]}  # fmt: skip
    expected = {**own["policy_kwargs"], "optimizer_class": DAmsGrad, "optimizer_kwargs": optimizer_kwargs}
    assert sampled["policy_kwargs"] == expected
    assert {k: v for k, v in sampled.items() if k != "policy_kwargs"} == {k: v for k, v in own.items() if k != "policy_kwargs"}


def test_a_trial_with_half_of_damsgrads_params_is_refused() -> None:
    from sb3_damsgrad.zoo import tuning

    tuning.install()
    trial = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=0)).ask()
    hyperparams_opt.HYPERPARAMS_SAMPLER["td3"](trial, 1, 1, {"using_her_replay_buffer": False})
    params = {k: v for k, v in trial.params.items() if k != "k_dof"}
    with pytest.raises(ValueError, match=r"lack \['k_dof'\]"):
        hyperparams_opt.HYPERPARAMS_CONVERTER["td3"](params)


def test_retraining_a_tuned_trial_keeps_damsgrad(tmp_path: Path) -> None:
    import optuna
    from optuna.storages.journal import JournalFileBackend
    from stable_baselines3 import TD3

    from sb3_damsgrad import DAmsGrad

    storage, conf = str(tmp_path / "study.log"), str(ROOT / "hyperparams" / "td3.yml")
    common = ["--algo", "td3", "--env", "InvertedPendulumBulletEnv-v0", "-conf", conf, "-n", "200",
              "--hyperparams", "learning_starts:100", "--gym-packages", "sb3_damsgrad.zoo.tuning", "-f", "logs",
              "--seed", "0", "--storage", storage, "--study-name", "s"]  # fmt: skip
    zoo(*common, "-optimize", "--n-trials", "2", "--n-jobs", "1", "--sampler", "random", "--pruner", "none",
        "--n-evaluations", "1", "--eval-episodes", "1", "--no-optim-plots", cwd=tmp_path)  # fmt: skip
    zoo(*common, "--trial-id", "1", "--eval-freq", "-1", cwd=tmp_path)  # rl_zoo3 ignores --trial-id 0 (tests it for truth)
    study = optuna.load_study(storage=optuna.storages.JournalStorage(JournalFileBackend(storage)), study_name="s")
    params = study.trials[1].params
    (path,) = (tmp_path / "logs" / "td3").glob("InvertedPendulumBulletEnv-v0_*/InvertedPendulumBulletEnv-v0.zip")
    model = TD3.load(path)
    for optimizer in (model.actor.optimizer, model.critic.optimizer):
        assert type(optimizer) is DAmsGrad
        assert optimizer.param_groups[0]["beta3"] == pytest.approx(1 - params["one_minus_beta3"], rel=0, abs=1e-12)
        assert optimizer.param_groups[0]["k_dof"] == pytest.approx(params["k_dof"])


def test_tuning_module_puts_damsgrad_in_every_sampler() -> None:
    import optuna

    import sb3_damsgrad.zoo.tuning  # noqa: F401  (installs the wrapped samplers)

    trial = optuna.trial.FixedTrial(
        {"one_minus_beta3": 1e-4, "k_dof": 2.0, "gamma": 0.99, "learning_rate": 1e-3, "batch_size": 64, "buffer_size": 10000,
         "learning_starts": 0, "train_freq": 8, "tau": 0.01, "net_arch": "small", "noise_type": None, "noise_std": 0.1,
         "activation_fn": "relu", "one_minus_gamma": 0.01, "batch_size_pow": 6, "learning_rate_": 1e-3},
    )  # fmt: skip
    try:
        params = hyperparams_opt.HYPERPARAMS_SAMPLER["td3"](trial, 1, 1, {"using_her_replay_buffer": False})
    except ValueError as error:  # rl_zoo3's own space asks for a parameter the fixed trial lacks
        pytest.skip(f"rl_zoo3's td3 space changed: {error}")
    kwargs = params["policy_kwargs"]
    assert kwargs["optimizer_kwargs"]["beta3"] == pytest.approx(1 - 1e-4) and kwargs["optimizer_kwargs"]["k_dof"] == 2.0
    assert kwargs["optimizer_class"].__name__ == "DAmsGrad"
    assert TdAmsGrad.__mro__[1] is kwargs["optimizer_class"]


def test_crossq_variants_keep_sb3s_beta1_and_swap_the_entropy_optimizer() -> None:
    """CrossQ's policy gives torch Adam beta1 = 0.5 (only when no optimizer_kwargs are given): the
    variants must get it too, and the entropy coefficient's Adam is swapped as for SAC and TQC."""
    from sb3_contrib import CrossQ

    env = "HalfCheetahBulletEnv-v0"
    betas = {}
    for variant in (TORCH_ADAM, "td-amsgrad"):
        params = damsgrad_hyperparams("crossq", env, variant)
        kwargs = eval(params.get("policy_kwargs") or "dict()")  # as rl_zoo3 reads it
        optimizer = {k: v for k, v in kwargs.items() if k.startswith("optimizer")}
        model = CrossQ("MlpPolicy", "Pendulum-v1", policy_kwargs=dict(net_arch=[8], **optimizer), device="cpu")
        betas[variant] = model.actor.optimizer.param_groups[0]["betas"]
    assert betas["td-amsgrad"] == betas[TORCH_ADAM] == (0.5, 0.999)
    callbacks = damsgrad_hyperparams("crossq", env, "td-amsgrad")["callback"]
    assert {"sb3_damsgrad.SwapOptimizerCallback": {"optimizer": "policy"}} in callbacks


@pytest.mark.parametrize("algo", ["sac", "tqc"])
def test_a_tuning_trials_entropy_optimizer_takes_the_trials_beta3_and_k_dof(algo: str) -> None:
    """Under -optimize the sampled policy_kwargs meet the YAML's callbacks: the entropy optimizer must
    follow the trial, not the preset the YAML names."""
    from rl_zoo3.utils import get_callback_list
    from sb3_contrib import TQC
    from stable_baselines3 import SAC

    from sb3_damsgrad import DAmsGrad

    entry = yaml.safe_load((ROOT / "hyperparams" / f"{algo}.yml").read_text())["InvertedPendulumBulletEnv-v0"]
    trial_kwargs = dict(optimizer_class=DAmsGrad, optimizer_kwargs=dict(beta3=0.99, k_dof=50.0))  # as tuning samples them
    model = {"sac": SAC, "tqc": TQC}[algo]("MlpPolicy", "Pendulum-v1", policy_kwargs=dict(net_arch=[8], **trial_kwargs),
                                           learning_starts=8, device="cpu", seed=0)  # fmt: skip
    model.learn(16, callback=get_callback_list(entry))
    for optimizer in (model.actor.optimizer, model.critic.optimizer, model.ent_coef_optimizer):
        assert type(optimizer) is DAmsGrad
        assert (optimizer.param_groups[0]["beta3"], optimizer.param_groups[0]["k_dof"]) == (0.99, 50.0)


def test_the_torch_adam_baseline_of_a2c_is_adam() -> None:
    """SB3's A2C trains with RMSprop unless told otherwise; the baseline named torch-adam must not."""
    from stable_baselines3 import A2C

    hyperparams = damsgrad_hyperparams("a2c", "HalfCheetahBulletEnv-v0", TORCH_ADAM)
    model = A2C("MlpPolicy", "Pendulum-v1", use_rms_prop=hyperparams["use_rms_prop"], device="cpu")
    assert type(model.policy.optimizer) is torch.optim.Adam


def test_an_atari_game_takes_rl_zoo3s_atari_entry() -> None:
    """As rl_zoo3 reads its YAMLs; A2C's then picks its own optimizer, which refuses the variants."""
    import gymnasium

    gymnasium.register(id="FakePongNoFrameskip-v4", entry_point="ale_py.env:AtariEnv")  # not made, only looked up
    try:
        assert zoo_hyperparams("ppo", "FakePongNoFrameskip-v4")["policy"] == "CnnPolicy"
        with pytest.raises(ValueError, match="already sets optimizer_class"):
            damsgrad_hyperparams("a2c", "FakePongNoFrameskip-v4", "td-amsgrad")
    finally:
        del gymnasium.envs.registry["FakePongNoFrameskip-v4"]
    with pytest.raises(ValueError, match=r"no tuned sac hyperparameters for env='FakePongNoFrameskip-v4'.*'default'"):
        zoo_hyperparams("sac", "FakePongNoFrameskip-v4")


def test_only_an_atari_game_takes_the_atari_entry(monkeypatch: pytest.MonkeyPatch) -> None:
    """Other registered envs, and unknown ids, are refused; a game's own entry comes first, as in rl_zoo3."""
    import dataclasses

    import gymnasium

    for env_id in ("FrozenLake-v1", "NoSuchEnv-v0"):
        with pytest.raises(ValueError, match=f"no tuned ppo hyperparameters for env='{env_id}'"):
            zoo_hyperparams("ppo", env_id)
    gymnasium.register(id="FakePongNoFrameskip-v4", entry_point="ale_py.env:AtariEnv")
    try:
        with pytest.raises(ValueError) as refused:  # sac.yml has no atari entry to stand in
            zoo_hyperparams("sac", "FakePongNoFrameskip-v4")
        assert "nor for atari" not in str(refused.value)
    finally:
        del gymnasium.envs.registry["FakePongNoFrameskip-v4"]
    spec = gymnasium.envs.registry["CartPole-v1"]
    monkeypatch.setitem(gymnasium.envs.registry, "CartPole-v1", dataclasses.replace(spec, entry_point="ale_py.env:AtariEnv"))
    assert zoo_hyperparams("ppo", "CartPole-v1")["policy"] == "MlpPolicy"


def test_a_beta3_the_yaml_could_not_train_with_is_refused_when_asked_for() -> None:
    """The CLI checks beta3; the Python API wrote it into the YAML (1.5 failed only when rl_zoo3
    built the model) and dropped it for torch-adam without a word."""
    env = "InvertedPendulumSwingupBulletEnv-v0"
    with pytest.raises(ValueError, match=r"beta3=1\.5 must be in"):
        damsgrad_hyperparams("sac", env, "td-amsgrad", beta3=1.5)
    with pytest.raises(ValueError, match="torch-adam takes no beta3"):
        damsgrad_hyperparams("sac", env, TORCH_ADAM, beta3=0.5)
    assert "beta3=0.999" in damsgrad_hyperparams("sac", env, "td-amsgrad", beta3=0.999)["policy_kwargs"]
    for log_freq in (0, 1.5, "x"):
        with pytest.raises(ValueError, match="log_freq"):
            damsgrad_hyperparams("sac", env, "td-amsgrad", log_freq=log_freq)  # type: ignore[arg-type]


def test_an_algorithm_without_pybullet_entries_is_told_so() -> None:
    with pytest.raises(ValueError, match="it has none for PyBullet") as refused:
        zoo_hyperparams("dqn", "InvertedPendulumBulletEnv-v0")
    assert not str(refused.value).endswith(": ")


def test_every_name_in_rl_zoo3s_own_yamls_passes_the_override_check() -> None:
    from importlib import resources

    from rl_zoo3.utils import ALGOS as ZOO_ALGOS

    folder = resources.files("rl_zoo3").joinpath("hyperparams")
    checked = 0
    for algo in ZOO_ALGOS:
        if not folder.joinpath(f"{algo}.yml").is_file():
            continue
        table = yaml.load(folder.joinpath(f"{algo}.yml").read_text(), Loader=yaml.UnsafeLoader)
        for entry in table.values():
            check_override_names(algo, list(entry))  # the names rl_zoo3 itself trains with are not refused
            checked += 1
    assert checked > 100
    with pytest.raises(ValueError, match="'n_epochs': neither rl_zoo3 nor SAC takes it"):
        check_override_names("sac", ["n_envs", "normalize", "n_epochs"])
    with pytest.raises(ValueError, match="'device': rl_zoo3 sets it itself"):
        check_override_names("ppo", ["device"])
