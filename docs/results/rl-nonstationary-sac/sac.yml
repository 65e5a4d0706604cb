# SAC's hyperparameters for the grid in grid.sh: rl_zoo3's tuned InvertedPendulumSwingupBulletEnv-v0 entry
# (gSDE, learning rate 7.3e-4, batch 256, train_freq 8, gradient_steps 8) with a [64, 64] network in place of
# [400, 300] (a cheaper update on a CPU) and learning_starts 1,000 in place of 10,000 (which would be the whole
# first phase). Each variant changes only the optimizer. The fixed-task baseline takes the same values.
InvertedPendulumSwingupRewardScaleBulletEnv-v0: &swingup
  n_timesteps: 40000
  policy: MlpPolicy
  learning_rate: 0.00073
  buffer_size: 300000
  batch_size: 256
  ent_coef: auto
  gamma: 0.98
  tau: 0.02
  train_freq: 8
  gradient_steps: 8
  learning_starts: 1000
  use_sde: true
  policy_kwargs: dict(log_std_init=-3, net_arch=[64, 64], use_expln=True)
InvertedPendulumSwingupFixedBulletEnv-v0: *swingup
