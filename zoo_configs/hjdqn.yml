# HJDQN hyperparameters, rl-baselines3-zoo format (keyed by env id). Mappings, never strings to evaluate.
sb3_hjsafe/DubinsCar-v0:
  n_timesteps: 60000
  policy: CnnPolicy
  # The registry's scratch_cnn (stride-2 convolutions, a linear projection of the whole map, LayerNorm) trained
  # end to end with the critic: the paper's "Scratch" encoder in CNN form. The flattened map keeps where the car
  # is and where its nose points; a keypoint CNN (zoo_configs/dubins/hjdqn_keypoint_cnn.yml) did worse.
  # Results of both: docs/notes/history_dubins.md.
  backbone: scratch_cnn
  # XS (16-32-64-64 channels): a quarter of the S encoder's compute per image. Fewer gradient steps (train_freq: 2)
  # and smaller batches (zoo_configs/dubins/hjdqn_scratch_xs_batch32.yml) are faster and did worse; what was
  # measured: docs/notes/quickstart_speed.md.
  backbone_kwargs:
    size: XS
  finetune: true
  backbone_lr: 0.0005
  # torch.compile of the encoder for the gradient steps: the same training in less time. It needs a C++ compiler;
  # where there is none, the quickstart trains eagerly and says so. docs/notes/quickstart_speed.md.
  compile_backbone: true
  policy_kwargs:
    net_arch: [256, 256]
    # LeakyReLU, not SB3's ReLU: the frames differ only where the car is, so all units of the critic's first layer
    # see nearly the same input and can die together; the encoder then gets no gradient and the critic stays
    # constant. What happened with ReLU: docs/notes/quickstart_encoder.md.
    activation_fn: LeakyReLU
  n_envs: 4
  # Training episodes start anywhere (also inside hazards) and go on through failures, so the critic sees the
  # failure set; short episodes keep the starts spread over the whole state space.
  env_kwargs:
    start_box: 3.0
    start_in_failure: true
    terminate_on_failure: false
    max_episode_steps: 100
  gamma: 0.95
  # Advantage learning: one 0.05 s step turns the car by 0.06 rad, so the three turns' values lie close and an image
  # critic ranks them by its own error. Each target loses 0.9 of the action's gap to the best action, which keeps V
  # and the BRS and widens the gaps tenfold. docs/notes/quickstart_speed.md.
  advantage_learning: 0.9
  learning_rate: 0.0005
  buffer_size: 100000
  learning_starts: 2000
  batch_size: 64
  train_freq: 1
  gradient_steps: 1
  # Polyak-averaged target heads: 1% of the way to the online heads after every gradient step (the interval counts
  # environment steps: 4 envs, one gradient step per 4 steps); the encoder is shared by both networks.
  target_update_interval: 4
  tau: 0.01
  exploration_fraction: 0.2
  exploration_final_eps: 0.1

# Car following on highway-env: a critic on a short history of frames (the greyscale frames of now, 0.6 s and
# 1.2 s ago in the three channels: one frame shows the gap, not how fast it closes) and the ego's proprioception.
sb3_hjsafe/HighwayFollow-v0:
  n_timesteps: 10000
  policy: MultiInputPolicy
  backbone: scratch_cnn
  finetune: true
  backbone_lr: 0.0005
  policy_kwargs:
    net_arch: [256, 256]
    activation_fn: LeakyReLU
  n_envs: 2
  # Training episodes start with the two cars at speeds drawn apart (10-35 m/s) and gaps of 3-45 m, so that gaps
  # closing fast, where a critic trained from equal speeds called unsafe states safe, fill the buffer.
  env_kwargs:
    frame_history: 3
    history_stride: 3
    initial_gap: [3.0, 45.0]
    initial_speed: [10.0, 35.0]
  gamma: 0.95
  # Advantage learning (as on the Dubins car): each target loses 0.9 of the action's gap to the best of the five
  # accelerations, which keeps V and widens the gaps tenfold, so the shield's argmax is less at the mercy of the
  # critic's error. docs/notes/highway_follow_filter.md.
  advantage_learning: 0.9
  learning_rate: 0.0005
  buffer_size: 50000
  learning_starts: 1000
  batch_size: 64
  train_freq: 1
  gradient_steps: 1
  target_update_interval: 1000
  # epsilon reaches its final value after 6,000 steps
  exploration_fraction: 0.6
  exploration_final_eps: 0.1

# CarGoal on PyBullet: a critic on the car's own camera frames and its proprioception (velocities, wheel speeds).
# The margin is info["margin"] (the true signed distance to the nearest hazard) by default; the paper's setting
# takes a failure classifier's h(z) instead: --hyperparams "margin={classifier: runs/clf/classifier.safetensors}".
sb3_hjsafe/BulletCarGoal-v0:
  n_timesteps: 60000
  policy: MultiInputPolicy
  backbone: scratch_cnn
  backbone_kwargs:
    size: XS
  finetune: true
  backbone_lr: 0.0005
  policy_kwargs:
    net_arch: [256, 256]
    activation_fn: LeakyReLU
  n_envs: 4
  # short episodes from layouts and starts drawn anew: the critic sees many hazards from many sides
  env_kwargs:
    max_episode_steps: 100
  # at 1.8 m/s a hazard 2 m ahead is 11 steps away: gamma 0.95 looks about 20 steps (2 s) ahead
  gamma: 0.95
  learning_rate: 0.0005
  buffer_size: 60000
  learning_starts: 2000
  batch_size: 64
  train_freq: 1
  gradient_steps: 1
  target_update_interval: 1000
  # each target loses 0.9 of its action's gap to the best one: the gaps between the six actions widen tenfold
  advantage_learning: 0.9
  exploration_fraction: 0.3
  exploration_final_eps: 0.1

default:
  n_timesteps: 100000
  policy: CnnPolicy
  gamma: 0.98
  learning_rate: 0.0005
  buffer_size: 100000
  learning_starts: 2000
  batch_size: 64
