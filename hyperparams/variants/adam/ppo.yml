# adam for PPO: rl_zoo3's tuned hyperparameters with only the optimizer changed.
# Written by `python -m sb3_damsgrad.zoo` (sb3_damsgrad/zoo/hyperparams.py); do not edit by hand.
# InvertedPendulumBulletEnv-v0: rl_zoo3 has no entry; InvertedPendulumSwingupBulletEnv-v0's values are used.

InvertedPendulumBulletEnv-v0:
  normalize: true
  n_envs: 8
  n_timesteps: 2000000.0
  policy: MlpPolicy
  n_steps: 2048
  batch_size: 64
  gae_lambda: 0.95
  gamma: 0.99
  n_epochs: 10
  ent_coef: 0.0
  learning_rate: 0.00025
  clip_range: 0.2
  policy_kwargs: dict(optimizer_class=__import__('sb3_damsgrad').PlainAdam, optimizer_kwargs=dict(eps=1e-05))
  callback:
  - sb3_damsgrad.VmaxReplacementCallback:
      log_freq: 1000
InvertedPendulumSwingupBulletEnv-v0:
  normalize: true
  n_envs: 8
  n_timesteps: 2000000.0
  policy: MlpPolicy
  n_steps: 2048
  batch_size: 64
  gae_lambda: 0.95
  gamma: 0.99
  n_epochs: 10
  ent_coef: 0.0
  learning_rate: 0.00025
  clip_range: 0.2
  policy_kwargs: dict(optimizer_class=__import__('sb3_damsgrad').PlainAdam, optimizer_kwargs=dict(eps=1e-05))
  callback:
  - sb3_damsgrad.VmaxReplacementCallback:
      log_freq: 1000
InvertedDoublePendulumBulletEnv-v0:
  normalize: true
  n_envs: 8
  n_timesteps: 2000000.0
  policy: MlpPolicy
  n_steps: 2048
  batch_size: 64
  gae_lambda: 0.95
  gamma: 0.99
  n_epochs: 10
  ent_coef: 0.0
  learning_rate: 0.00025
  clip_range: 0.2
  policy_kwargs: dict(optimizer_class=__import__('sb3_damsgrad').PlainAdam, optimizer_kwargs=dict(eps=1e-05))
  callback:
  - sb3_damsgrad.VmaxReplacementCallback:
      log_freq: 1000
