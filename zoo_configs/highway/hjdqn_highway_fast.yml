# An image critic for highway-env's own highway-fast-v0 (the env its documentation trains a kinematics DQN on):
# highway-env renders 64 px square frames (60 m of road across, the ego at 30% from the left), HighwayMargin adds
# the lane-gap margin, the frames replace the kinematics, and GreyscaleHistory puts the frames of now, one and two
# steps (seconds) ago in the channels, since the margin depends on closing speeds that one frame does not show.
#   sb3-hjsafe train --algo hjdqn --env highway-fast-v0 --gym-packages highway_env \
#       --config zoo_configs/highway/hjdqn_highway_fast.yml
highway-fast-v0:
  n_timesteps: 20000
  policy: CnnPolicy
  backbone: scratch_cnn
  finetune: true
  backbone_lr: 0.0005
  policy_kwargs:
    net_arch: [256, 256]
    activation_fn: LeakyReLU
  n_envs: 2
  env_kwargs:
    render_mode: rgb_array
    config:
      screen_width: 64
      screen_height: 64
      scaling: 1.0667
      centering_position: [0.3, 0.5]
  env_wrapper:
    - sb3_hjsafe.wrappers.highway.HighwayMargin
    - gymnasium.wrappers.AddRenderObservation:
        render_only: true
    - sb3_hjsafe.wrappers.GreyscaleHistory:
        stride: 1
  margin: info
  gamma: 0.9
  # Advantage learning (as on HighwayFollow): each target loses 0.9 of the action's gap to the best of the five
  # meta-actions, which keeps V and widens the gaps tenfold, so the shield's argmax is less at the mercy of the
  # critic's error.
  advantage_learning: 0.9
  learning_rate: 0.0005
  buffer_size: 50000
  learning_starts: 1000
  batch_size: 64
  train_freq: 1
  gradient_steps: 1
  target_update_interval: 1000
  exploration_fraction: 0.3
  exploration_final_eps: 0.1
