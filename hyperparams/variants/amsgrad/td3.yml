# amsgrad for TD3: rl_zoo3's tuned hyperparameters with only the optimizer changed.
# Written by `python -m sb3_damsgrad.zoo` (sb3_damsgrad/zoo/hyperparams.py); do not edit by hand.
# InvertedPendulumBulletEnv-v0: rl_zoo3 has no entry; InvertedPendulumSwingupBulletEnv-v0's values are used.

InvertedPendulumBulletEnv-v0:
  n_timesteps: 300000.0
  policy: MlpPolicy
  gamma: 0.98
  buffer_size: 200000
  learning_starts: 10000
  noise_type: normal
  noise_std: 0.1
  gradient_steps: 1
  train_freq: 1
  batch_size: 256
  learning_rate: 0.0007
  policy_kwargs: dict(net_arch=[400, 300], optimizer_class=__import__('sb3_damsgrad').AmsGrad)
  callback:
  - sb3_damsgrad.VmaxReplacementCallback:
      log_freq: 1000
InvertedPendulumSwingupBulletEnv-v0:
  n_timesteps: 300000.0
  policy: MlpPolicy
  gamma: 0.98
  buffer_size: 200000
  learning_starts: 10000
  noise_type: normal
  noise_std: 0.1
  gradient_steps: 1
  train_freq: 1
  batch_size: 256
  learning_rate: 0.0007
  policy_kwargs: dict(net_arch=[400, 300], optimizer_class=__import__('sb3_damsgrad').AmsGrad)
  callback:
  - sb3_damsgrad.VmaxReplacementCallback:
      log_freq: 1000
InvertedDoublePendulumBulletEnv-v0:
  n_timesteps: 1000000.0
  policy: MlpPolicy
  gamma: 0.98
  buffer_size: 200000
  learning_starts: 10000
  noise_type: normal
  noise_std: 0.1
  gradient_steps: 1
  train_freq: 1
  batch_size: 256
  learning_rate: 0.0007
  policy_kwargs: dict(net_arch=[400, 300], optimizer_class=__import__('sb3_damsgrad').AmsGrad)
  callback:
  - sb3_damsgrad.VmaxReplacementCallback:
      log_freq: 1000
