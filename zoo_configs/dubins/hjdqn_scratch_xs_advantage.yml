# The quickstart's HJDQN (the Dubins entry of zoo_configs/hjdqn.yml) with the target heads copied every 1,000
# environment steps instead of Polyak-averaged: compiled encoder and advantage learning 0.9. Measured over three
# seeds in docs/notes/quickstart_speed.md.
sb3_hjsafe/DubinsCar-v0:
  n_timesteps: 60000
  policy: CnnPolicy
  backbone: scratch_cnn
  backbone_kwargs:
    size: XS
  finetune: true
  backbone_lr: 0.0005
  compile_backbone: true
  advantage_learning: 0.9
  policy_kwargs:
    net_arch: [256, 256]
    activation_fn: LeakyReLU
  n_envs: 4
  env_kwargs:
    start_box: 3.0
    start_in_failure: true
    terminate_on_failure: false
    max_episode_steps: 100
  gamma: 0.95
  learning_rate: 0.0005
  buffer_size: 100000
  learning_starts: 2000
  batch_size: 64
  train_freq: 1
  gradient_steps: 1
  target_update_interval: 1000
  exploration_fraction: 0.2
  exploration_final_eps: 0.1
