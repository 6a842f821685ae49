# SAC residual on the expert (rl-zoo3 format; also read by `python -m train.train --algo sac --mode residual`).
#   python -m rl_zoo3.train --algo sac --env ChainedTracking-v0 --gym-packages chained_env \
#       -conf train/hyperparams/sac_residual.yml
# The agent corrects the base expert by +-20 physical units, only while t < Ts (the expert's open-loop
# stage of Sigma2); `train.train` also shrinks the actor's last layer so the residual starts near 0
# (rl-zoo3 cannot: its residual starts from SB3's default init).
# Throughput (issue 14): 8 envs (train.train runs them as one batched native vector env, the expert
# batched inside VectorResidualAction; rl-zoo3 as a DummyVecEnv), a 128x128 network for the
# 23-feature observation (16 multiscale error features, 5 reference/time, 2 base action), and
# one gradient step on a batch of 512 per 8 env steps (update-to-data ratio 1/8: 64 replayed samples
# per env step, against 256 before).
# Today's settings before that: sac_residual_legacy.yml. Table: docs/training.md, "Throughput".
ChainedTracking-v0:
  n_timesteps: 100000
  n_envs: 8
  policy: MlpPolicy
  learning_rate: 0.0003
  buffer_size: 200000
  batch_size: 512
  learning_starts: 2000
  gamma: 0.99
  tau: 0.005
  train_freq: 1
  gradient_steps: 1
  ent_coef: auto_0.01
  policy_kwargs: "dict(net_arch=[128, 128])"
  env_wrapper:
    - train.policies.residual_wrapper:
        base: auto
        scale: [20.0, 20.0]
        t_off: Ts
        append_base_action: true
    - chained_env.wrappers.MultiScaleObservation
