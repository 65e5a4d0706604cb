"""Train SAC with td-AmsGrad through the RL Zoo, from the YAML of ``hyperparams/``, and load the result.

    python examples/rl_zoo.py --steps 20000

It runs ``python -m rl_zoo3.train`` on ``InvertedPendulumBulletEnv-v0`` with ``hyperparams/sac.yml``
(rl_zoo3's tuned values with only the optimizer changed, and both callbacks on), with
``learning_starts`` lowered so that a short run trains, then loads the saved agent and prints its
optimizers. Outside the clone it first writes the YAMLs with ``python -m sb3_damsgrad.zoo``. Needs the
``[zoo]`` extra. ``SB3_DAMSGRAD_EXAMPLE_STEPS`` sets the default of ``--steps``.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path

ENV_ID = "InvertedPendulumBulletEnv-v0"
CLONE_HYPERPARAMS = Path(__file__).resolve().parents[1] / "hyperparams"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=int(os.environ.get("SB3_DAMSGRAD_EXAMPLE_STEPS", 20_000)))
    parser.add_argument("--log-folder", default="logs")
    args = parser.parse_args()

    hyperparams = CLONE_HYPERPARAMS
    if not (hyperparams / "sac.yml").exists():
        hyperparams = Path("hyperparams")
        subprocess.run([sys.executable, "-m", "sb3_damsgrad.zoo", str(hyperparams)], check=True)

    # the YAML's learning_starts is 10,000: below that, SAC never steps an optimizer
    learning_starts = min(10_000, args.steps // 2)
    train = [sys.executable, "-m", "rl_zoo3.train", "--algo", "sac", "--env", ENV_ID, "-conf", str(hyperparams / "sac.yml")]
    train += ["-n", str(args.steps), "--seed", "0", "-f", args.log_folder, "--eval-freq", "-1"]
    train += ["--hyperparams", f"learning_starts:{learning_starts}"]
    print("+", " ".join(train), flush=True)
    subprocess.run(train, check=True)

    import pybullet_envs_gymnasium  # noqa: F401  (registers the PyBullet tasks)
    from stable_baselines3 import SAC

    run_folder = Path(args.log_folder, "sac")
    latest = max(run_folder.glob(f"{ENV_ID}_*"), key=lambda path: int(path.name.rsplit("_", 1)[1]))
    model = SAC.load(latest / f"{ENV_ID}.zip")
    print(f"loaded {latest / ENV_ID}.zip after {model.num_timesteps} steps")
    print(f"actor: {type(model.actor.optimizer).__name__}, critic: {type(model.critic.optimizer).__name__}")


if __name__ == "__main__":
    main()
