"""RL Zoo hyperparameters that differ from rl_zoo3's tuned ones only in the optimizer.

``hyperparams/<algo>.yml`` (td-AmsGrad) and ``hyperparams/variants/<variant>/<algo>.yml`` are
written by :func:`write_hyperparams` from the YAMLs that ship with the installed rl_zoo3, so they
cannot drift from them; ``python -m sb3_damsgrad.zoo.hyperparams`` writes them again.

rl_zoo3 evaluates a YAML's ``policy_kwargs`` string inside its own module, where ``sb3_damsgrad``
is not imported; the strings therefore reach the optimizer through the builtin
``__import__('sb3_damsgrad')``, which works with ``rl_zoo3 train``, ``python -m rl_zoo3.train`` and
any other ExperimentManager user without an extra flag.
"""

from __future__ import annotations

import argparse
import ast
import difflib
import inspect
from importlib import resources
from pathlib import Path
from typing import Any

import yaml

from sb3_damsgrad.envs.registration import TASKS, base_env_id, monitor_keywords
from sb3_damsgrad.optim.presets import PRESETS
from sb3_damsgrad.sb3.callbacks import POLICY_OPTIMIZER, validate_log_freq

__all__ = [
    "ADAM_VARIANTS",
    "ALGOS",
    "ENVS",
    "PEERS",
    "TORCH_ADAM",
    "VARIANTS",
    "check_beta3",
    "check_override_names",
    "damsgrad_hyperparams",
    "policy_kwargs_string",
    "write_hyperparams",
    "zoo_hyperparams",
]

#: the variant name of SB3's own default optimizer, torch.optim.Adam
TORCH_ADAM = "torch-adam"
#: the algorithms and PyBullet pendulum tasks ``hyperparams/`` covers
ALGOS = ("ppo", "sac", "td3", "tqc")
ENVS = ("InvertedPendulumBulletEnv-v0", "InvertedPendulumSwingupBulletEnv-v0", "InvertedDoublePendulumBulletEnv-v0")
#: rl_zoo3 has no tuned entry for the balance task; the swing-up of the same robot stands in
SOURCE_ENV = {"InvertedPendulumBulletEnv-v0": "InvertedPendulumSwingupBulletEnv-v0"}
#: every variant a YAML set can be written for
VARIANTS = (TORCH_ADAM, *PRESETS)
#: torch Adam with a peer's fix for non-stationary RL (:mod:`sb3_damsgrad.sb3.peers`): Adam-Rel (Ellis et al.
#: 2024), the optimizer's state reset at each phase switch (Asadi et al. 2023), beta1 = beta2 (Dohare et al. 2024)
PEERS = ("adam-rel", "reset-at-switch", "adam-equal-betas")
#: the variants that train torch's Adam (no beta3)
ADAM_VARIANTS = (TORCH_ADAM, *PEERS)
#: the betas of adam-equal-betas (Dohare et al. set beta1 = beta2 = 0.99 for PPO)
EQUAL_BETAS = (0.99, 0.99)
#: Adam-Rel's reset period in gradient updates for off-policy agents on a task without phases
ADAM_REL_PERIOD = 1000
#: the callbacks of the peers, by module path (rl_zoo3 imports the module)
PEER_CALLBACKS = {
    "adam-rel": "sb3_damsgrad.sb3.peers.AdamRelCallback",
    "reset-at-switch": "sb3_damsgrad.sb3.peers.ResetAtSwitchCallback",
}
#: rl_zoo3 algorithms without a gradient optimizer (ARS searches in parameter space)
NO_OPTIMIZER_ALGOS = ("ars",)
#: algorithms whose entropy coefficient has its own, hard-coded Adam
ENTROPY_ALGOS = ("sac", "tqc", "crossq")
#: on-policy algorithms, whose ActorCriticPolicy gives torch Adam eps=1e-5
ON_POLICY_ALGOS = ("ppo", "a2c", "trpo", "ppo_lstm", "ppo_mask")
#: what SB3 gives torch Adam beyond torch's defaults, by algorithm: the variants (YAMLs and tuning)
#: get the same, so that only the optimizer changes (CrossQ's policy sets beta1 = 0.5 for Adam only)
SB3_ADAM_KWARGS: dict[str, dict[str, Any]] = {
    **{algo: {"eps": 1e-5} for algo in ON_POLICY_ALGOS},
    "crossq": {"betas": (0.5, 0.999)},
}
DEFAULT_VARIANT = "td-amsgrad"
DEFAULT_LOG_FREQ = 1000


def check_beta3(beta3: float) -> float:
    """``beta3``, or a ``ValueError`` naming it unless it lies in [0, 1]. The optimizer refuses it
    too, but only once its variant trains, after the variants before it.

    :param beta3: a variant's ``beta3``
    """
    if not 0.0 <= beta3 <= 1.0:
        raise ValueError(f"beta3={beta3!r} must be in [0, 1]")
    return beta3


def zoo_hyperparams(algo: str, env_id: str) -> dict[str, Any]:
    """rl_zoo3's own tuned hyperparameters for ``algo`` on ``env_id`` (anchors resolved).

    :param algo: rl_zoo3 algorithm name, e.g. ``"sac"``
    :param env_id: environment id, e.g. ``"InvertedPendulumSwingupBulletEnv-v0"``
    """
    from rl_zoo3.utils import ALGOS as ZOO_ALGOS

    folder = resources.files("rl_zoo3").joinpath("hyperparams")
    if algo not in ZOO_ALGOS or not folder.joinpath(f"{algo}.yml").is_file():
        # her.yml is a file there, but no algorithm rl_zoo3 train takes
        known = sorted(name for name in ZOO_ALGOS if folder.joinpath(f"{name}.yml").is_file())
        raise ValueError(f"rl_zoo3 has no hyperparameters for algo={algo!r}; it has {', '.join(known)}")
    table = yaml.load(folder.joinpath(f"{algo}.yml").read_text(), Loader=yaml.UnsafeLoader)  # as rl_zoo3 reads it
    base = base_env_id(env_id)  # a non-stationary task takes its PyBullet task's values
    source = SOURCE_ENV.get(base, base)
    if source not in table and "atari" in table and _is_atari(env_id):
        source = "atari"  # as rl_zoo3 reads it: one entry for every Atari game
    if source not in table:
        bullet = sorted(env for env in table if "Bullet" in env)
        stand_in = f" (nor for {source}, whose values stand in for it)" if source != env_id else ""
        listed = f"its PyBullet ones: {', '.join(bullet)}" if bullet else f"it has none for PyBullet; {len(table)} others"
        raise ValueError(
            f"rl_zoo3 has no tuned {algo} hyperparameters for env={env_id!r}{stand_in} (its 'default' entry, tuned "
            f"for no task, is not used); {listed} (searched {folder.joinpath(f'{algo}.yml')})"
        )
    return dict(table[source])


#: the hyperparameters rl_zoo3's ExperimentManager takes for itself; it passes every other one to the algorithm
ZOO_KEYS = (
    "n_envs",
    "n_timesteps",
    "normalize",
    "monitor_kwargs",
    "env_kwargs",
    "frame_stack",
    "env_wrapper",
    "vec_env_wrapper",
    "callback",
    "noise_type",
    "noise_std",
)
#: the algorithm arguments the ExperimentManager sets itself (a hyperparameter of the same name is passed twice)
ZOO_SET_ARGUMENTS = ("env", "tensorboard_log", "seed", "verbose", "device")


def check_override_names(algo: str, names: list[str] | tuple[str, ...]) -> None:
    """Refuse hyperparameter names that neither rl_zoo3 nor ``algo``'s constructor takes, which rl_zoo3 would
    refuse with a ``TypeError`` only once the first run has built its environments.

    :param algo: rl_zoo3 algorithm name, e.g. ``"sac"``
    :param names: the hyperparameter names, e.g. ``["learning_starts"]``
    :raises ValueError: naming the first such name, with the closest accepted ones
    """
    from rl_zoo3.utils import ALGOS as ZOO_ALGOS

    parameters = inspect.signature(ZOO_ALGOS[algo].__init__).parameters
    if any(parameter.kind is inspect.Parameter.VAR_KEYWORD for parameter in parameters.values()):
        return
    accepted = {*ZOO_KEYS, *(name for name in parameters if name not in ("self", *ZOO_SET_ARGUMENTS))}
    for name in names:
        if name in ZOO_SET_ARGUMENTS:
            raise ValueError(f"hyperparameter {name!r}: rl_zoo3 sets it itself, from its own options")
        if name not in accepted:
            close = difflib.get_close_matches(name, sorted(accepted), n=3)
            hint = f"; did you mean {', '.join(close)}?" if close else ""
            raise ValueError(f"hyperparameter {name!r}: neither rl_zoo3 nor {ZOO_ALGOS[algo].__name__} takes it{hint}")


def _is_atari(env_id: str) -> bool:
    """Whether gymnasium knows ``env_id`` as an Atari game (rl_zoo3's test), once ale-py, where it is
    installed, has registered its games, as rl_zoo3 train does on start."""
    import gymnasium

    try:
        import ale_py  # type: ignore[import-not-found,unused-ignore]

        gymnasium.register_envs(ale_py)
    except ImportError:
        pass
    spec = gymnasium.envs.registry.get(env_id)
    return spec is not None and "AtariEnv" in str(spec.entry_point)


def policy_kwargs_string(zoo_policy_kwargs: str | None, variant: str, algo: str, beta3: float | None = None) -> str | None:
    """The ``policy_kwargs`` string of a variant: rl_zoo3's, plus the optimizer.

    :param zoo_policy_kwargs: rl_zoo3's string, e.g. ``"dict(net_arch=[400, 300])"``, or ``None``
    :param variant: a name from :data:`VARIANTS`
    :param algo: rl_zoo3 algorithm name, for what SB3 gives torch Adam there (:data:`SB3_ADAM_KWARGS`)
    :param beta3: a ``beta3`` other than the preset's
    """
    if variant == TORCH_ADAM:
        return zoo_policy_kwargs
    inner = (zoo_policy_kwargs or "dict()").strip()
    try:
        call = ast.parse(inner, mode="eval").body
    except SyntaxError:
        call = None
    if not (isinstance(call, ast.Call) and isinstance(call.func, ast.Name) and call.func.id == "dict" and not call.args):
        raise ValueError(f"cannot extend policy_kwargs={zoo_policy_kwargs!r}: expected 'dict(name=value, ...)'")
    chosen = sorted({str(keyword.arg) for keyword in call.keywords} & {"optimizer_class", "optimizer_kwargs"})
    if chosen:
        # such an entry was tuned for its own optimizer (e.g. A2C's RMSpropTFLike), whose settings do not carry over
        raise ValueError(f"policy_kwargs={zoo_policy_kwargs!r} already sets {', '.join(chosen)}: no {variant} variant of it")
    extra = f"optimizer_class=__import__('sb3_damsgrad').{PRESETS[variant].__name__}"
    optimizer_kwargs = [f"{key}={value!r}" for key, value in SB3_ADAM_KWARGS.get(algo, {}).items()]
    if beta3 is not None:
        optimizer_kwargs.append(f"beta3={beta3!r}")
    if optimizer_kwargs:
        extra += f", optimizer_kwargs=dict({', '.join(optimizer_kwargs)})"
    body = inner[inner.index("(") + 1 : inner.rindex(")")].strip().removesuffix(",").rstrip()  # some end in ", )"
    return f"dict({body + ', ' if body else ''}{extra})"


def damsgrad_hyperparams(
    algo: str,
    env_id: str,
    variant: str = DEFAULT_VARIANT,
    log_freq: int = DEFAULT_LOG_FREQ,
    beta3: float | None = None,
    params: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """rl_zoo3's hyperparameters (or ``params``) with only the optimizer changed, and the replacement callback on.

    For SAC, TQC and CrossQ the entropy-coefficient optimizer is swapped to the policy's by
    :class:`~sb3_damsgrad.SwapOptimizerCallback` (``optimizer: policy``), so the whole agent uses
    one optimizer.

    :param algo: rl_zoo3 algorithm name
    :param env_id: environment id
    :param variant: a name from :data:`VARIANTS`
    :param log_freq: ``log_freq`` of :class:`~sb3_damsgrad.VmaxReplacementCallback`
    :param beta3: a ``beta3`` other than the preset's
    :param params: the hyperparameters to change, e.g. an entry of the user's own YAML; default
        rl_zoo3's tuned ones (:func:`zoo_hyperparams`)
    """
    if variant not in (*VARIANTS, *PEERS):
        raise ValueError(f"Unknown variant={variant!r}; choose one of {list(VARIANTS) + list(PEERS)}")
    peer, variant = (variant, TORCH_ADAM) if variant in PEERS else (None, variant)
    log_freq = validate_log_freq(log_freq)  # here, not when rl_zoo3 builds the callback from the YAML
    if beta3 is not None:
        if variant == TORCH_ADAM:
            raise ValueError(f"beta3={beta3!r}: {TORCH_ADAM} takes no beta3 (it is SB3's Adam)")
        check_beta3(beta3)
    if algo in NO_OPTIMIZER_ALGOS and variant != TORCH_ADAM:
        raise ValueError(f"algo={algo!r} trains without a gradient optimizer: it has no {variant} variant")
    source = "rl_zoo3's" if params is None else "the"
    params = zoo_hyperparams(algo, env_id) if params is None else dict(params)
    try:
        kwargs = policy_kwargs_string(params.get("policy_kwargs"), variant, algo, beta3)
    except ValueError as error:
        raise ValueError(f"{source} {algo} entry for {env_id}: {error}") from None
    if kwargs is not None:
        params["policy_kwargs"] = kwargs
    if algo == "a2c" and variant == TORCH_ADAM:
        params["use_rms_prop"] = False  # SB3's A2C defaults to RMSprop, which is not the Adam this baseline names
    if variant != TORCH_ADAM:
        callbacks: list[Any] = []
        if algo in ENTROPY_ALGOS:
            # the policy's optimizer, with its beta3 and k_dof: also those an -optimize trial samples
            callbacks.append({"sb3_damsgrad.SwapOptimizerCallback": {"optimizer": POLICY_OPTIMIZER}})
        callbacks.append({"sb3_damsgrad.VmaxReplacementCallback": {"log_freq": log_freq}})
        params["callback"] = callbacks
    return with_task_logs(env_id, with_peer(algo, env_id, peer, params))


def with_peer(algo: str, env_id: str, peer: str | None, params: dict[str, Any]) -> dict[str, Any]:
    """torch-adam's hyperparameters with a peer's fix: its callback, or adam-equal-betas' betas.

    Adam-Rel resets at each rollout of an on-policy agent; an off-policy one resets at each phase
    switch of a non-stationary task, else every :data:`ADAM_REL_PERIOD` updates.

    :param algo: rl_zoo3 algorithm name
    :param env_id: environment id
    :param peer: a name from :data:`PEERS`, or ``None`` (``params`` unchanged)
    :param params: torch-adam's hyperparameters
    """
    if peer is None:
        return params
    if peer == "adam-equal-betas":
        optimizer_kwargs = {**SB3_ADAM_KWARGS.get(algo, {}), "betas": EQUAL_BETAS}
        params["policy_kwargs"] = _with_optimizer_kwargs(params.get("policy_kwargs"), optimizer_kwargs)
        return params
    kwargs: dict[str, Any] = {}
    if peer == "adam-rel":
        kwargs["every"] = "rollout" if algo in ON_POLICY_ALGOS else ("switch" if env_id in TASKS else ADAM_REL_PERIOD)
    params["callback"] = [*params.get("callback", []), {PEER_CALLBACKS[peer]: kwargs}]
    return params


def _with_optimizer_kwargs(zoo_policy_kwargs: str | None, optimizer_kwargs: dict[str, Any]) -> str:
    """rl_zoo3's ``policy_kwargs`` string with ``optimizer_kwargs`` added (torch Adam's)."""
    inner = (zoo_policy_kwargs or "dict()").strip()
    if "optimizer_kwargs" in inner or not (inner.startswith("dict(") and inner.endswith(")")):
        raise ValueError(f"cannot add optimizer_kwargs to policy_kwargs={zoo_policy_kwargs!r}")
    body = inner[len("dict(") : -1].strip().removesuffix(",").rstrip()
    extra = f"optimizer_kwargs=dict({', '.join(f'{key}={value!r}' for key, value in optimizer_kwargs.items())})"
    return f"dict({body + ', ' if body else ''}{extra})"


def with_task_logs(env_id: str, params: dict[str, Any]) -> dict[str, Any]:
    """For a non-stationary task (:mod:`sb3_damsgrad.envs`): SB3's ``Monitor`` records each episode's
    return in the task's own units and its phase, and :class:`~sb3_damsgrad.sb3.peers.PhaseLogCallback`
    logs them; any other task's ``params`` unchanged.

    :param env_id: environment id
    :param params: the variant's hyperparameters
    """
    keywords = monitor_keywords(env_id)
    if keywords:
        params["monitor_kwargs"] = f"dict(info_keywords={tuple(keywords)!r})"  # rl_zoo3 evaluates it: Monitor takes a tuple
        params["callback"] = [*params.get("callback", []), {"sb3_damsgrad.sb3.peers.PhaseLogCallback": {}}]
    return params


def _yaml_text(algo: str, variant: str) -> str:
    header = (
        f"# {variant} for {algo.upper()}: rl_zoo3's tuned hyperparameters with only the optimizer changed.\n"
        "# Written by `python -m sb3_damsgrad.zoo` (sb3_damsgrad/zoo/hyperparams.py); do not edit by hand.\n"
    )
    notes = "".join(f"# {env}: rl_zoo3 has no entry; {src}'s values are used.\n" for env, src in SOURCE_ENV.items())
    table = {env: damsgrad_hyperparams(algo, env, variant) for env in ENVS}
    return header + notes + "\n" + yaml.safe_dump(table, sort_keys=False, width=200)


def write_hyperparams(directory: str | Path, variant: str = DEFAULT_VARIANT, algos: tuple[str, ...] = ALGOS) -> list[Path]:
    """Write ``<directory>/<algo>.yml`` for a variant, all of :data:`ENVS` in each.

    :param directory: output folder (created)
    :param variant: a name from :data:`VARIANTS`
    :param algos: the algorithms to write
    :return: the written paths
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    paths = []
    for algo in algos:
        path = directory / f"{algo}.yml"
        path.write_text(_yaml_text(algo, variant))
        paths.append(path)
    return paths


def expected_files(root: str | Path = "hyperparams") -> dict[Path, str]:
    """The content every committed YAML under ``root`` must have.

    :param root: the ``hyperparams`` folder
    """
    root = Path(root)
    files = {root / f"{algo}.yml": _yaml_text(algo, DEFAULT_VARIANT) for algo in ALGOS}
    for variant in VARIANTS:
        files.update({root / "variants" / variant / f"{algo}.yml": _yaml_text(algo, variant) for algo in ALGOS})
    return files


def main(argv: list[str] | None = None) -> int:
    """Write ``hyperparams/`` again from the installed rl_zoo3.

    :param argv: command-line arguments (default ``sys.argv[1:]``)
    """
    parser = argparse.ArgumentParser(
        prog="python -m sb3_damsgrad.zoo",
        description=__doc__.splitlines()[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument("root", nargs="?", default="hyperparams", help="the hyperparams folder to write")
    args = parser.parse_args(argv)
    for path, text in expected_files(args.root).items():
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
        print(path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
