# TQC (sb3-contrib) residual on the expert (rl-zoo3 format; also read by `python -m train.train --algo tqc --mode residual`).
#   python -m rl_zoo3.train --algo tqc --env ChainedTracking-v0 --gym-packages chained_env \
#       -conf train/hyperparams/tqc_residual.yml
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
  top_quantiles_to_drop_per_net: 2
  policy_kwargs: "dict(net_arch=[256, 256], n_critics=2, n_quantiles=25)"
  env_wrapper:
    - train.policies.residual_wrapper:
        base: auto
        scale: [20.0, 20.0]
        t_off: Ts
        append_base_action: true
    - chained_env.wrappers.MultiScaleObservation
