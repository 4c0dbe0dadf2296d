# The quickstart's HJDQN before it took advantage learning and the compiled encoder (the Dubins entry of
# zoo_configs/hjdqn.yml, whose comments explain each choice, without advantage_learning and compile_backbone), with
# batches of 32 instead of 64: half the images per gradient step, so a gradient step costs about half as much.
# Measured over three seeds in docs/results/dubins.md.
sb3_hjsafe/DubinsCar-v0:
  n_timesteps: 60000
  policy: CnnPolicy
  backbone: scratch_cnn
  backbone_kwargs:
    size: XS
  finetune: true
  backbone_lr: 0.0005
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
  batch_size: 32
  train_freq: 1
  gradient_steps: 1
  target_update_interval: 1000
  exploration_fraction: 0.2
  exploration_final_eps: 0.1
