#!/bin/bash
# The dynamics-change grid of docs/experiments/nonstationary-rl.md: rl_zoo3's PPO on the swing-up whose pole mass
# switches x1 -> x2 -> x0.5 -> x1 (pybullet's changeDynamics) every 50,000 environment steps (6,250 steps of each
# of PPO's 8 copies), 200,000 steps a run: the phases of the reward-scale grid (rl-nonstationary-ppo), whose
# fixed-task baseline (rl-nonstationary-ppo-fixed) serves this grid too. It adds one seed to every variant per
# round, so that a stopped grid leaves whole seeds; run it again to resume (`sb3-damsgrad rl` skips finished
# runs and redoes a half-finished one). SEEDS (default 10) is the number of seeds to reach; JOBS (default 1) runs
# in parallel.
cd "$(dirname "$0")/../../.." || exit 1
OUT=docs/results/rl-nonstationary-ppo-polemass
FIXED=docs/results/rl-nonstationary-ppo-fixed
COMMON=(--algos ppo --gym-packages sb3_damsgrad.envs --env-kwargs phase_steps:6250 --steps 200000 --eval-freq 10000
  --eval-episodes 3 --jobs "${JOBS:-1}" --overwrite --no-progress)
# a round whose next seed has begun was reported when it finished: a resumed grid skips it
begun() { compgen -G "$OUT/runs/ppo/*/*/seed$1/run.json" > /dev/null; }
for seeds in $(seq 1 "${SEEDS:-10}"); do
  begun "$seeds" && continue
  sb3-damsgrad rl "${COMMON[@]}" --envs InvertedPendulumSwingupPoleMassBulletEnv-v0 \
    --variants torch-adam "d-amsgrad(beta3=0.9995)" \
    --seeds "$seeds" --output-dir "$OUT" "$@" || exit $?
  # d-AmsGrad's gain over torch Adam on this task minus its gain on the fixed task, by seed (switch_effect.md)
  python -m sb3_damsgrad.experiments.switch_effect "$OUT" "$FIXED" > /dev/null || exit $?
done
