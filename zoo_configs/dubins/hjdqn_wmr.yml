# HJDQN on a frozen WM-R encoder: the ResNet trained from scratch jointly with a Dubins world model
# (`sb3-hjsafe train-wm` with zoo_configs/dubins/world_model_wmr.yml, written to runs/wm/wmr), then frozen. The
# encoder runs once per environment step and the replay buffer holds its 256-d latents, so gradient steps cost a
# few milliseconds: four per environment step are affordable.
sb3_hjsafe/DubinsCar-v0:
  n_timesteps: 60000
  policy: CnnPolicy
  backbone: wmr
  backbone_kwargs: {weights: runs/wm/wmr/model}
  policy_kwargs:
    net_arch: [256, 256]
  n_envs: 4
  env_kwargs:
    init_box: 3.0
    init_in_failure: true
    terminate_on_failure: false
    max_episode_steps: 100
  gamma: 0.95
  learning_rate: 0.0005
  buffer_size: 100000
  learning_starts: 2000
  batch_size: 128
  train_freq: 1
  gradient_steps: 4
  target_update_interval: 1000
  exploration_fraction: 0.2
  exploration_final_eps: 0.1
