# Nominal agents trained by rl-zoo3 itself (python -m rl_zoo3.train --algo dqn -conf <this file>), which this
# package then shields. highway-fast-v0: the DQN of highway-env's own documentation (kinematics observations).
highway-fast-v0:
  n_timesteps: 20000
  policy: MlpPolicy
  policy_kwargs: "dict(net_arch=[256, 256])"
  learning_rate: 0.0005
  buffer_size: 15000
  learning_starts: 200
  batch_size: 32
  gamma: 0.8
  train_freq: 1
  gradient_steps: 1
  target_update_interval: 50
  exploration_fraction: 0.7
