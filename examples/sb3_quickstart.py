"""SAC with td-AmsGrad on Pendulum-v1, logging the v_max replacement rate (the README's quick start).

    python examples/sb3_quickstart.py                 # 20,000 steps, a few minutes on a CPU
    python examples/sb3_quickstart.py --steps 2000

``SB3_DAMSGRAD_EXAMPLE_STEPS`` sets the default of ``--steps`` (the tests run a few hundred).
"""

from __future__ import annotations

import argparse
import os

from stable_baselines3 import SAC

from sb3_damsgrad import SwapOptimizerCallback, TdAmsGrad, VmaxReplacementCallback


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=int(os.environ.get("SB3_DAMSGRAD_EXAMPLE_STEPS", 20_000)))
    parser.add_argument("--output", default="sac_td_amsgrad", help="where the agent is saved (.zip)")
    args = parser.parse_args()

    model = SAC(
        "MlpPolicy",
        "Pendulum-v1",
        policy_kwargs=dict(optimizer_class=TdAmsGrad),  # actor and critic
        verbose=1,
        seed=0,
    )
    callbacks = [
        SwapOptimizerCallback("td-amsgrad"),  # SB3 hard-codes the entropy coefficient's optimizer as Adam
        VmaxReplacementCallback(log_freq=1000),  # damsgrad/*_replacement_rate in the stdout table
    ]
    model.learn(args.steps, callback=callbacks)
    model.save(args.output)
    for name, optimizer in (("actor", model.actor.optimizer), ("critic", model.critic.optimizer)):
        print(f"{name}: {type(optimizer).__name__}")
    print(f"ent_coef: {type(model.ent_coef_optimizer).__name__}")
    print(f"saved {args.output}.zip")


if __name__ == "__main__":
    main()
