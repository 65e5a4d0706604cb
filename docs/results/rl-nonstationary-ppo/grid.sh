#!/bin/bash
# The PPO grid of docs/experiments/nonstationary-rl.md: rl_zoo3's PPO on the swing-up whose reward scale
# switches x1 -> x10 -> x0.1 -> x1 every 50,000 environment steps (6,250 steps of each of PPO's 8 copies),
# 200,000 steps a run, one run at a time; then the same sequence on the fixed task (the same phases, nothing
# changed) for torch Adam and d-AmsGrad(0.9995), in docs/results/rl-nonstationary-ppo-fixed. It adds one seed to every variant per round, so that a stopped
# grid leaves whole seeds; run it again to resume (`sb3-damsgrad rl` skips finished runs and redoes a
# half-finished one). SEEDS (default 10) is the number of seeds to reach; JOBS (default 1) runs in parallel.
# Each round writes the report (report.md, CSVs, curves.png) and the per-phase report (phases.md) of the runs so
# far, over the earlier round's (--overwrite: the folder holds results; finished runs are kept and skipped).
cd "$(dirname "$0")/../../.." || exit 1
OUT=docs/results/rl-nonstationary-ppo
COMMON=(--algos ppo --gym-packages sb3_damsgrad.envs --env-kwargs phase_steps:6250 --steps 200000 --eval-freq 10000
  --eval-episodes 3 --jobs "${JOBS:-1}" --overwrite --no-progress)
# a round whose next seed has begun was reported when it finished: a resumed grid skips it
begun() { compgen -G "$OUT/runs/ppo/*/*/seed$1/run.json" > /dev/null; }
for seeds in $(seq 1 "${SEEDS:-10}"); do
  begun "$seeds" && continue
  sb3-damsgrad rl "${COMMON[@]}" --envs InvertedPendulumSwingupRewardScaleBulletEnv-v0 \
    --variants torch-adam "d-amsgrad(beta3=0.9995)" amsgrad adam-rel reset-at-switch "d-amsgrad(beta3=0.9999)" \
      d-amsgrad adam-equal-betas td-amsgrad \
    --seeds "$seeds" --output-dir "$OUT" "$@" || exit $?
  sb3-damsgrad rl "${COMMON[@]}" --envs InvertedPendulumSwingupFixedBulletEnv-v0 \
    --variants torch-adam "d-amsgrad(beta3=0.9995)" \
    --seeds "$seeds" --output-dir "$OUT-fixed" "$@" || exit $?
  # d-AmsGrad's gain over torch Adam on the task minus its gain on the fixed task, by seed (switch_effect.md)
  python -m sb3_damsgrad.experiments.switch_effect "$OUT" "$OUT-fixed" > /dev/null || exit $?
done
