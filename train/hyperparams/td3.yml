# TD3 from scratch (rl-zoo3 format; also read by `python -m train.train --algo td3 --mode direct`).
ChainedTracking-v0:
  n_timesteps: 100000
  policy: MlpPolicy
  learning_rate: 0.0003
  buffer_size: 200000
  batch_size: 256
  learning_starts: 2000
  gamma: 0.99
  tau: 0.005
  train_freq: 1
  gradient_steps: 1
  noise_type: normal
  noise_std: 0.1
  policy_kwargs: "dict(net_arch=[256, 256])"
  env_wrapper:
    - chained_env.wrappers.PowerAction:
        power: 3.0
    - chained_env.wrappers.MultiScaleObservation
