#!/bin/bash
# The SAC grid of docs/experiments/nonstationary-rl.md: SAC (sac.yml: rl_zoo3's swing-up settings on a [64, 64]
# network) on the swing-up whose reward scale switches x1 -> x10 -> x0.1 -> x1 every 10,000 environment steps
# (one env), 40,000 steps a run; then the same sequence on the fixed task (the same phases, nothing changed)
# for torch Adam and d-AmsGrad(0.9995), in docs/results/rl-nonstationary-sac-fixed. With train_freq 8 and
# gradient_steps 8 a phase holds about 10,000 updates of each optimizer: 1/(1-beta3) = 2,000 at beta3 = 0.9995
# and ln(100)/(1-beta3) = 9,210, its recovery after a tenfold drop of the gradients, fit inside it. It adds one
# seed to every variant per round, so that a stopped grid leaves whole seeds; run it again to resume
# (`sb3-damsgrad rl` skips finished runs and redoes a half-finished one). SEEDS (default 10) is the number of
# seeds to reach; JOBS (default 1) runs in parallel.
cd "$(dirname "$0")/../../.." || exit 1
OUT=docs/results/rl-nonstationary-sac
COMMON=(--algos sac --gym-packages sb3_damsgrad.envs --env-kwargs phase_steps:10000 --steps 40000 --eval-freq 5000
  --eval-episodes 3 --conf-file "$OUT/sac.yml" --jobs "${JOBS:-1}" --overwrite --no-progress)
# a round whose next seed has begun in a folder was reported there when it finished: a resumed grid skips it
begun() { compgen -G "$1/runs/sac/*/*/seed$2/run.json" > /dev/null; }
for seeds in $(seq 1 "${SEEDS:-10}"); do
  begun "$OUT" "$seeds" || sb3-damsgrad rl "${COMMON[@]}" --envs InvertedPendulumSwingupRewardScaleBulletEnv-v0 \
    --variants torch-adam "d-amsgrad(beta3=0.9995)" amsgrad adam-rel td-amsgrad \
    --seeds "$seeds" --output-dir "$OUT" "$@" || exit $?
  begun "$OUT-fixed" "$seeds" || sb3-damsgrad rl "${COMMON[@]}" --envs InvertedPendulumSwingupFixedBulletEnv-v0 \
    --variants torch-adam "d-amsgrad(beta3=0.9995)" \
    --seeds "$seeds" --output-dir "$OUT-fixed" "$@" || exit $?
  # d-AmsGrad's gain over torch Adam on the task minus its gain on the fixed task, by seed (switch_effect.md)
  python -m sb3_damsgrad.experiments.switch_effect "$OUT" "$OUT-fixed" > /dev/null || exit $?
done
