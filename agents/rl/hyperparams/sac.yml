# SAC on the layer-to-layer env, rl-zoo3 format (one entry per env id): the recipe of
# docs/rl.md. Trained on the surrogate plant (fidelity="surrogate": the thermal plant
# at dx = 7 um as a fitted layer model), each print on a plant drawn at random
# (absorptivity 0.27 +- 15 %, layer thickness 20-30 um, brick, overhang or a random
# trapezoid); a residual of up to 25 W on two knots over the nominal agent's power;
# observation: theta, layer index, the last layer's error and power, the next mask's
# shape; reward: the squared layer-mean depth error plus a small power-change term.
LPBF-Brick-v0:
  n_envs: 1
  n_timesteps: !!float 10000
  policy: 'MlpPolicy'
  env_kwargs:
    fidelity: surrogate
  env_wrapper:
    - agents.rl.wrappers.DomainRandomization:
        absorptivity: [0.2295, 0.3105]
        layer_thickness: [20.0e-6, 30.0e-6]
        parts: [brick, overhang, random]
    - agents.rl.wrappers.ResidualAction:
        n_knots: 2
        span_W: 25.0
    - agents.rl.wrappers.LayerMeanReward:
        rate: 0.05
    - agents.rl.wrappers.ControlObservation
  normalize: "{'norm_obs': True, 'norm_reward': True}"
  learning_rate: !!float 3e-3   # tuned (docs/rl.md): best of 3e-4, 1e-3, 3e-3
  buffer_size: 50000
  batch_size: 256
  learning_starts: 500
  gamma: 0.9
  tau: 0.02
  train_freq: 1
  gradient_steps: 1
  ent_coef: 'auto_0.1'
  policy_kwargs: "dict(net_arch=[64, 64])"
