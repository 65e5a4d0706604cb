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
  policy_kwargs: dict(optimizer_class=__import__('sb3_damsgrad').DAmsGrad, optimizer_kwargs=dict(eps=1e-05, beta3=0.9995))
  callback:
  - sb3_damsgrad.VmaxReplacementCallback:
      log_freq: 1000
  - sb3_damsgrad.sb3.peers.PhaseLogCallback: {}
  monitor_kwargs: dict(info_keywords=('original_return', 'phase'))
