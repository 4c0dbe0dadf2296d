# The compiled HJDQN without advantage learning (zoo_configs/dubins/hjdqn_scratch_xs_compiled.yml) with
# Polyak-averaged target heads: the target network's heads move 1% of the way to the online ones after every
# gradient step (target_update_interval counts environment steps: 4 envs, one gradient step per 4 steps) instead of
# being copied every 1,000 environment steps. Measured over three seeds in docs/notes/quickstart_speed.md.
sb3_hjsafe/DubinsCar-v0:
  n_timesteps: 60000
  policy: CnnPolicy
  backbone: scratch_cnn
  backbone_kwargs:
    size: XS
  finetune: true
  backbone_lr: 0.0005
  compile_backbone: true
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
  target_update_interval: 4
  tau: 0.01
  exploration_fraction: 0.2
  exploration_final_eps: 0.1
