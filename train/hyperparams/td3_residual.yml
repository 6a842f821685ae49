# TD3 residual on the expert (rl-zoo3 format; also read by `python -m train.train --algo td3 --mode residual`).
#   python -m rl_zoo3.train --algo td3 --env ChainedTracking-v0 --gym-packages chained_env \
#       -conf train/hyperparams/td3_residual.yml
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
  noise_std: 0.05
  policy_kwargs: "dict(net_arch=[256, 256])"
  env_wrapper:
    - train.policies.residual_wrapper:
        base: auto
        scale: [20.0, 20.0]
        t_off: Ts
        append_base_action: true
    - chained_env.wrappers.MultiScaleObservation
