"""``sb3-damsgrad rl``: benchmark optimizers on SB3 agents with the RL Zoo, report with rliable.

For every algo x env x optimizer variant x seed, one ``python -m rl_zoo3.train`` run with rl_zoo3's
tuned hyperparameters, or the user's own YAML (``--conf-file``), where only the optimizer differs
(:mod:`~sb3_damsgrad.experiments.rl.hyperparams`), periodic evaluation (rl_zoo3's EvalCallback) and
TensorBoard logs (the replacement rate of :class:`~sb3_damsgrad.VmaxReplacementCallback`). Runs go
in parallel processes (``--jobs``) or on a dask cluster (``--backend dask``); a finished run (its
``run.json`` exists) is skipped when the command runs again on the same folder, and Ctrl-C or
SIGTERM stops the grid, keeping its finished runs (:mod:`~sb3_damsgrad.experiments.rl.grid`).
``--trained-agent`` forks a checkpoint into every variant and seed
(:mod:`~sb3_damsgrad.experiments.rl.trained`). The report
(:mod:`~sb3_damsgrad.experiments.rl.results`): learning curves (IQM across seeds with 95%
stratified-bootstrap CIs, rliable) beside the replacement rates, a final-score table (mean and IQM
with 95% CIs, the number of optimizer updates next to the ``1/(1-beta3)`` timescale), the
probability that td-AmsGrad improves on each other variant with the paired-by-seed differences,
and for forks each variant's gain over the starting policy; CSV, markdown and PNG.

::

    sb3-damsgrad rl --algos sac --envs InvertedPendulumBulletEnv-v0 --seeds 5 --steps 20000 --jobs 2
    sb3-damsgrad rl --conf-file my.yml --gym-packages my_envs --envs MyEnv-v0 --trained-agent logs/sac/MyEnv-v0_1
"""

from sb3_damsgrad.experiments.rl.cli import add_arguments, main

__all__ = ["add_arguments", "main"]
