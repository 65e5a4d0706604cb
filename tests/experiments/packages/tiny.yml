# A user's own hyperparameters for TinyReach-v0 (tiny_envs), as rl_zoo3 train -conf takes them
TinyReach-v0:
  n_timesteps: 1000
  policy: 'MlpPolicy'
  learning_rate: 0.001
  learning_starts: 16
  batch_size: 16
  buffer_size: 1000
  train_freq: 1
  gradient_steps: 1
  policy_kwargs: "dict(net_arch=[16])"
