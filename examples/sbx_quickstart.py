"""SBX's SAC with td-AmsGrad on Pendulum-v1 (JAX), logging the v_max replacement rate; needs the [jax] extra.

    python examples/sbx_quickstart.py                 # 20,000 steps
    python examples/sbx_quickstart.py --steps 2000

``SB3_DAMSGRAD_EXAMPLE_STEPS`` sets the default of ``--steps`` (the tests run a few hundred).
"""

from __future__ import annotations

import argparse
import os

from sbx import SAC

from sb3_damsgrad.optax import VmaxReplacementCallback, swap_entropy_optimizer, td_amsgrad


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=int(os.environ.get("SB3_DAMSGRAD_EXAMPLE_STEPS", 20_000)))
    parser.add_argument("--output", default="sbx_sac_td_amsgrad", help="where the agent is saved (.zip)")
    args = parser.parse_args()

    # track_replacements=True: the optimizer states count the v_max replacements that the callback logs
    policy_kwargs = dict(optimizer_class=td_amsgrad, optimizer_kwargs=dict(track_replacements=True))
    model = SAC("MlpPolicy", "Pendulum-v1", policy_kwargs=policy_kwargs, verbose=1, seed=0)
    # SBX hard-codes optax.adam for the entropy coefficient
    swap_entropy_optimizer(model, td_amsgrad, track_replacements=True)
    model.learn(args.steps, callback=VmaxReplacementCallback(log_freq=1000), log_interval=10)
    model.save(args.output)

    loaded = SAC.load(args.output, env=model.get_env())
    loaded.learn(args.steps // 10 or 1, reset_num_timesteps=False)  # continues with the saved optimizers
    print(f"saved to {args.output}.zip and continued: {loaded.num_timesteps} steps")


if __name__ == "__main__":
    main()
