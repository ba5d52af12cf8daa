# PPO on the layer-to-layer env, rl-zoo3 format: the same recipe, plant, wrappers and
# normalisation as sac.yml (docs/rl.md).
LPBF-Brick-v0:
  n_envs: 1
  n_timesteps: !!float 50000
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
  n_steps: 500
  batch_size: 100
  n_epochs: 10
  learning_rate: !!float 3e-3   # tuned (docs/rl.md): best of 3e-4, 1e-3, 3e-3
  gamma: 0.9
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 0.0
  policy_kwargs: "dict(log_std_init=-1.0, net_arch=[64, 64])"
