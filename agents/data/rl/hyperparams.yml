LPBF-Brick-v0:
  batch_size: 256
  buffer_size: 50000
  ent_coef: auto_0.1
  env_kwargs:
    fidelity: surrogate
  env_wrapper:
  - agents.rl.wrappers.DomainRandomization:
      absorptivity:
      - 0.2295
      - 0.3105
      layer_thickness:
      - 2.0e-05
      - 3.0e-05
      parts:
      - brick
      - overhang
      - random
  - agents.rl.wrappers.ResidualAction:
      n_knots: 2
      span_W: 25.0
  - agents.rl.wrappers.LayerMeanReward:
      rate: 0.05
  - agents.rl.wrappers.ControlObservation
  gamma: 0.9
  gradient_steps: 1
  learning_rate: 0.003
  learning_starts: 500
  n_envs: 1
  n_timesteps: 10000.0
  normalize: '{''norm_obs'': True, ''norm_reward'': True}'
  policy: MlpPolicy
  policy_kwargs: dict(net_arch=[64, 64])
  tau: 0.02
  train_freq: 1
