# td-amsgrad for TQC: rl_zoo3's tuned hyperparameters with only the optimizer changed.
# Written by `python -m sb3_damsgrad.zoo` (sb3_damsgrad/zoo/hyperparams.py); do not edit by hand.
# InvertedPendulumBulletEnv-v0: rl_zoo3 has no entry; InvertedPendulumSwingupBulletEnv-v0's values are used.

InvertedPendulumBulletEnv-v0:
  n_timesteps: 300000.0
  policy: MlpPolicy
  learning_rate: 0.00073
  buffer_size: 300000
  batch_size: 256
  ent_coef: auto
  gamma: 0.98
  tau: 0.02
  train_freq: 8
  gradient_steps: 8
  learning_starts: 10000
  use_sde: true
  policy_kwargs: dict(log_std_init=-3, net_arch=[400, 300], use_expln=True, optimizer_class=__import__('sb3_damsgrad').TdAmsGrad)
  callback:
  - sb3_damsgrad.SwapOptimizerCallback:
      optimizer: policy
  - sb3_damsgrad.VmaxReplacementCallback:
      log_freq: 1000
InvertedPendulumSwingupBulletEnv-v0:
  n_timesteps: 300000.0
  policy: MlpPolicy
  learning_rate: 0.00073
  buffer_size: 300000
  batch_size: 256
  ent_coef: auto
  gamma: 0.98
  tau: 0.02
  train_freq: 8
  gradient_steps: 8
  learning_starts: 10000
  use_sde: true
  policy_kwargs: dict(log_std_init=-3, net_arch=[400, 300], use_expln=True, optimizer_class=__import__('sb3_damsgrad').TdAmsGrad)
  callback:
  - sb3_damsgrad.SwapOptimizerCallback:
      optimizer: policy
  - sb3_damsgrad.VmaxReplacementCallback:
      log_freq: 1000
InvertedDoublePendulumBulletEnv-v0:
  n_timesteps: 500000.0
  policy: MlpPolicy
  learning_rate: 0.00073
  buffer_size: 300000
  batch_size: 256
  ent_coef: auto
  gamma: 0.98
  tau: 0.02
  train_freq: 8
  gradient_steps: 8
  learning_starts: 10000
  use_sde: true
  policy_kwargs: dict(log_std_init=-3, net_arch=[400, 300], use_expln=True, optimizer_class=__import__('sb3_damsgrad').TdAmsGrad)
  callback:
  - sb3_damsgrad.SwapOptimizerCallback:
      optimizer: policy
  - sb3_damsgrad.VmaxReplacementCallback:
      log_freq: 1000
