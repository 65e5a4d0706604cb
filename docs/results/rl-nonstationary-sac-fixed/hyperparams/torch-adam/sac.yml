InvertedPendulumSwingupFixedBulletEnv-v0:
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
  monitor_kwargs: dict(info_keywords=('original_return', 'phase'))
  callback:
  - sb3_damsgrad.sb3.peers.PhaseLogCallback: {}
