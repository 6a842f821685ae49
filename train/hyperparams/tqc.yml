# TQC (sb3-contrib) from scratch (rl-zoo3 format; also read by `python -m train.train --algo tqc --mode direct`).
#   python -m rl_zoo3.train --algo tqc --env ChainedTracking-v0 --gym-packages chained_env \
#       -conf train/hyperparams/tqc.yml
# Multi-scale observation features tanh(e/s), s in {0.01, 0.1, 1, 10}: errors span 1e-3 to 10.
# Cubic action map (PowerAction, train.train --action-power 3): with u2_max = 2500 a linear map
# puts the expert's |u2| ~ 1 at |a2| ~ 4e-4, below SAC's exploration noise.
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
  ent_coef: auto_0.1
  top_quantiles_to_drop_per_net: 2
  policy_kwargs: "dict(net_arch=[256, 256], n_critics=2, n_quantiles=25)"
  env_wrapper:
    - chained_env.wrappers.PowerAction:
        power: 3.0
    - chained_env.wrappers.MultiScaleObservation
