"""Read the v_max replacement rate back from SB3's CSV or TensorBoard logs and plot it to a PNG.

    python examples/plot_replacement_rate.py --steps 50000 --source csv
    python examples/plot_replacement_rate.py --steps 50000 --source tensorboard --output rate.png

Trains PPO with td-AmsGrad on CartPole-v1 with SB3's CSV and TensorBoard loggers on and
:class:`~sb3_damsgrad.VmaxReplacementCallback`, reads ``damsgrad/policy_replacement_rate`` back from
``progress.csv`` or from the TensorBoard event file, and plots it against the environment steps. Needs
matplotlib, and tensorboard for ``--source tensorboard`` (both in the ``[experiments]`` extra).
``SB3_DAMSGRAD_EXAMPLE_STEPS`` sets the default of ``--steps``.
"""

from __future__ import annotations

import argparse
import csv
import os
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
from stable_baselines3 import PPO
from stable_baselines3.common.logger import configure

from sb3_damsgrad import TdAmsGrad, VmaxReplacementCallback

KEY = "damsgrad/policy_replacement_rate"


def read_csv(log_dir: Path) -> tuple[list[int], list[float]]:
    """The rate per environment step from SB3's ``progress.csv`` (rows without a rate are other dumps)."""
    rates: dict[int, float] = {}
    with open(log_dir / "progress.csv", newline="") as file:
        for row in csv.DictReader(file):
            if row.get(KEY):
                # a step's last record holds every update since the previous step's
                rates[int(float(row["time/total_timesteps"]))] = float(row[KEY])
    return list(rates), list(rates.values())


def read_tensorboard(log_dir: Path) -> tuple[list[int], list[float]]:
    """The rate per environment step from the TensorBoard event file (the step is SB3's ``num_timesteps``)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(log_dir))
    events.Reload()
    rates = {event.step: event.value for event in events.Scalars(KEY)}  # the last record of each step
    return list(rates), list(rates.values())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=int(os.environ.get("SB3_DAMSGRAD_EXAMPLE_STEPS", 50_000)))
    parser.add_argument("--source", choices=("csv", "tensorboard"), default="csv")
    parser.add_argument("--log-dir", type=Path, default=Path("logs/ppo_cartpole"))
    parser.add_argument("--output", type=Path, default=Path("replacement_rate.png"))
    args = parser.parse_args()

    # eps=1e-5: the Adam setting SB3 gives PPO's policy, kept for a like-for-like comparison
    policy_kwargs = dict(optimizer_class=TdAmsGrad, optimizer_kwargs=dict(eps=1e-5))
    model = PPO("MlpPolicy", "CartPole-v1", n_steps=256, policy_kwargs=policy_kwargs, seed=0)
    model.set_logger(configure(str(args.log_dir), ["csv", "tensorboard"]))
    model.learn(args.steps, callback=VmaxReplacementCallback(log_freq=256))

    steps, rates = (read_csv if args.source == "csv" else read_tensorboard)(args.log_dir)
    if not rates:
        raise SystemExit(f"no {KEY} in {args.log_dir}: train for more steps")
    figure, axis = plt.subplots(figsize=(6, 3.5))
    axis.plot(steps, rates, marker=".")
    axis.set(xlabel="environment steps", ylabel="v_max replacement rate")
    axis.set_title(f"PPO on CartPole-v1, td-AmsGrad ({args.source})")
    axis.set_ylim(0, 1.05)
    figure.tight_layout()
    figure.savefig(args.output, dpi=100)
    first, last = f"{rates[0]:.3f} at step {steps[0]}", f"{rates[-1]:.3f} at step {steps[-1]}"
    print(f"{len(rates)} records from {args.source}: rate {first} -> {last}")
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
