# PPO from scratch (rl-zoo3 format; also read by `python -m train.train --algo ppo --mode direct`).
#   python -m rl_zoo3.train --algo ppo --env ChainedTracking-v0 --gym-packages chained_env \
#       -conf train/hyperparams/ppo.yml
ChainedTracking-v0:
  n_timesteps: 500000
  n_envs: 4
  policy: MlpPolicy
  normalize: "dict(norm_obs=True, norm_reward=False)"
  n_steps: 1024
  batch_size: 256
  n_epochs: 10
  learning_rate: 0.0003
  gamma: 0.99
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 0.0
  max_grad_norm: 0.5
  policy_kwargs: "dict(log_std_init=-2.0, net_arch=dict(pi=[128, 128], vf=[128, 128]))"
  env_wrapper:
    - chained_env.wrappers.PowerAction:
        power: 3.0
    - chained_env.wrappers.MultiScaleObservation
