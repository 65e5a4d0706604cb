"""Continue an agent trained with torch's Adam on td-AmsGrad, keeping its moments.

Trains SAC with SB3's default Adam, saves it, loads it, swaps every optimizer (actor, critic and the
entropy coefficient's) to td-AmsGrad and trains on; then saves and loads the td-AmsGrad agent and
continues it once more, with ``SwapOptimizerCallback()`` to resume the entropy optimizer that SB3
rebuilds as Adam on load.

    python examples/swap_adam_agent.py --steps 2000

``SB3_DAMSGRAD_EXAMPLE_STEPS`` sets the default of ``--steps``, the steps of each of the three trainings.
"""

from __future__ import annotations

import argparse
import os

import torch
from stable_baselines3 import SAC

from sb3_damsgrad import SwapOptimizerCallback, TdAmsGrad, VmaxReplacementCallback, agent_optimizers, swap_optimizer


def describe(model: SAC) -> str:
    return ", ".join(f"{name} {type(optimizer).__name__}" for name, optimizer in agent_optimizers(model).items())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=int(os.environ.get("SB3_DAMSGRAD_EXAMPLE_STEPS", 2000)))
    args = parser.parse_args()

    adam_agent = SAC("MlpPolicy", "Pendulum-v1", learning_starts=100, seed=0)
    adam_agent.learn(args.steps)
    adam_agent.save("sac_adam")
    print("trained:", describe(adam_agent))

    model = SAC.load("sac_adam", env=adam_agent.get_env())
    moments = model.critic.optimizer.state_dict()["state"][0]["exp_avg"].clone()
    swapped = swap_optimizer(model, "td-amsgrad")  # moments, param groups and lr schedule kept
    print("swapped:", ", ".join(swapped))
    assert torch.equal(model.critic.optimizer.state_dict()["state"][0]["exp_avg"], moments), "the moments carry over"
    model.learn(args.steps, reset_num_timesteps=False, callback=VmaxReplacementCallback())
    model.save("sac_td_amsgrad")
    print("continued:", describe(model))

    model = SAC.load("sac_td_amsgrad", env=adam_agent.get_env())
    print("loaded:", describe(model))  # SB3 rebuilt the entropy optimizer as Adam, holding td-AmsGrad's state
    model.learn(args.steps, reset_num_timesteps=False, callback=[SwapOptimizerCallback(), VmaxReplacementCallback()])
    print("resumed:", describe(model))
    assert all(isinstance(optimizer, TdAmsGrad) for optimizer in agent_optimizers(model).values())
    print(f"total steps: {model.num_timesteps}")


if __name__ == "__main__":
    main()
