InvertedPendulumSwingupPoleMassBulletEnv-v0:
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
  monitor_kwargs: dict(info_keywords=('original_return', 'phase'))
  callback:
  - sb3_damsgrad.sb3.peers.PhaseLogCallback: {}
