ChainedTracking-v0:
  n_timesteps: 100000
  n_envs: 8
  policy: MlpPolicy
  learning_rate: 0.00010336523046178714
  buffer_size: 200000
  batch_size: 256
  learning_starts: 2000
  gamma: 0.99
  tau: 0.005
  train_freq: 1
  gradient_steps: 8
  ent_coef: auto_0.01
  policy_kwargs: dict(net_arch=[64, 64])
  env_wrapper:
  - train.policies.residual_wrapper:
      base: auto
      scale:
      - 20.0
      - 20.0
      t_off: Ts
      append_base_action: true
  - chained_env.wrappers.MultiScaleObservation
