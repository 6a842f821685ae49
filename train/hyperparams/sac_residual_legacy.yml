# The residual SAC settings before issue 14 (one env, 256x256, one gradient step per env step): ~27 env steps/s
# here. Kept for the throughput comparison in docs/training.md; the default is sac_residual.yml.
#   python -m train.train --algo sac --mode residual --hyperparams train/hyperparams/sac_residual_legacy.yml
#   python -m rl_zoo3.train --algo sac --env ChainedTracking-v0 --gym-packages chained_env \
#       -conf train/hyperparams/sac_residual.yml
# The agent corrects the base expert by +-20 physical units, only while t < Ts (the expert's open-loop
# stage of Sigma2); `train.train` also shrinks the actor's last layer so the residual starts near 0
# (rl-zoo3 cannot: its residual starts from SB3's default init).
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
  ent_coef: auto_0.01
  policy_kwargs: "dict(net_arch=[256, 256])"
  env_wrapper:
    - train.policies.residual_wrapper:
        base: auto
        scale: [20.0, 20.0]
        t_off: Ts
        append_base_action: true
    - chained_env.wrappers.MultiScaleObservation
