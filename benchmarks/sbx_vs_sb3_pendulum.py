"""SAC with td-AmsGrad on Pendulum-v1: SBX (JAX, ``sb3_damsgrad.optax``) against SB3 (torch, ``sb3_damsgrad``).

Both take rl_zoo3's Pendulum-v1 settings (``learning_rate: 0.001``, the rest SAC's defaults, which SB3 and
SBX share) and td-AmsGrad for the actor, the critic and the entropy coefficient. Each seed trains both,
then evaluates the deterministic policy over ``--eval-episodes`` episodes; the table gives each run's
mean return and its training speed (steps per second, SBX's jit compile included).

    python benchmarks/sbx_vs_sb3_pendulum.py                           # 5 seeds x 20,000 steps (rl_zoo3's)
    python benchmarks/sbx_vs_sb3_pendulum.py --seeds 0 1 --steps 5000 --output /tmp/pendulum.md
"""

from __future__ import annotations

import argparse
import os
import platform
import shlex
import statistics
import subprocess
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3 import SAC
from stable_baselines3.common.evaluation import evaluate_policy

try:
    import sb3_damsgrad.optax as jx
except ModuleNotFoundError:  # run from a checkout where the package is not installed
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    import sb3_damsgrad.optax as jx
import sbx

from sb3_damsgrad import SwapOptimizerCallback, TdAmsGrad

LEARNING_RATE = 1e-3  # rl_zoo3's hyperparams/sac.yml, Pendulum-v1


def train(framework: str, seed: int, steps: int) -> tuple[object, float]:
    """Train one SAC agent; return it and its steps per second."""
    start = time.perf_counter()
    if framework == "sb3":
        model = SAC(
            "MlpPolicy", "Pendulum-v1", learning_rate=LEARNING_RATE, policy_kwargs=dict(optimizer_class=TdAmsGrad), seed=seed
        )
        model.learn(steps, callback=SwapOptimizerCallback("td-amsgrad"))
    else:
        model = sbx.SAC(
            "MlpPolicy",
            "Pendulum-v1",
            learning_rate=LEARNING_RATE,
            policy_kwargs=dict(optimizer_class=jx.td_amsgrad),
            seed=seed,
        )
        jx.swap_entropy_optimizer(model, jx.td_amsgrad)
        model.learn(steps)
    return model, steps / (time.perf_counter() - start)


def cpu_model() -> str:
    """``lscpu``'s model name."""
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
        return next(line.split(":", 1)[1].strip() for line in out.splitlines() if line.startswith("Model name"))
    except (OSError, subprocess.CalledProcessError, StopIteration):
        return platform.processor() or "unknown"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads (default: 1)")
    parser.add_argument("--output", type=Path, help="also write the report (Markdown) here")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    command = shlex.join(["python", "benchmarks/sbx_vs_sb3_pendulum.py", *(argv if argv is not None else sys.argv[1:])])

    results: dict[str, list[float]] = {"sb3": [], "sbx": []}
    rows = []
    for seed in args.seeds:
        for framework in ("sb3", "sbx"):
            model, fps = train(framework, seed, args.steps)
            env = gym.make("Pendulum-v1")
            env.reset(seed=1000 + seed)
            mean, std = evaluate_policy(model, env, n_eval_episodes=args.eval_episodes, deterministic=True)
            results[framework].append(float(mean))
            rows.append(f"| {seed} | {framework} | {mean:.1f} | {std:.1f} | {fps:.0f} |")
            print(rows[-1], flush=True)

    lines = [
        "## SAC with td-AmsGrad on Pendulum-v1: SBX (JAX) against SB3 (torch)",
        "",
        f"- CPU: {cpu_model()}, {len(os.sched_getaffinity(0))} usable cores (shared with other processes)",
        f"- Python {platform.python_version()}, {args.steps:,} steps per run, learning_rate {LEARNING_RATE}, "
        f"{args.eval_episodes} deterministic evaluation episodes",
        f"- torch {torch.__version__} ({torch.get_num_threads()} thread(s)), XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}",
        f"- command: `{command}`",
        "",
        "| seed | framework | mean return | std | steps/s |",
        "|---:|---|---:|---:|---:|",
        *rows,
        "",
        "| framework | seeds | mean of mean returns | median | min | max |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for framework, values in results.items():
        lines.append(
            f"| {framework} | {len(values)} | {np.mean(values):.1f} | {statistics.median(values):.1f} | "
            f"{min(values):.1f} | {max(values):.1f} |"
        )
    report = "\n".join(lines)
    print(report)
    if args.output:
        args.output.write_text(report + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
