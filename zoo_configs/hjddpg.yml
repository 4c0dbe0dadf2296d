# HJDDPG hyperparameters, rl-baselines3-zoo format (keyed by env id). Mappings, never strings to evaluate.
sb3_hjsafe/DubinsCarContinuous-v0:
  n_timesteps: 60000
  policy: CnnPolicy
  # The HJDQN quickstart's encoder and head (zoo_configs/hjdqn.yml): the registry's scratch_cnn XS trained end to end
  # through the critic loss (the actor reads its features without moving it), a LeakyReLU head of 256 x 256 units.
  backbone: scratch_cnn
  backbone_kwargs:
    size: XS
  finetune: true
  backbone_lr: 0.0005
  policy_kwargs:
    net_arch: [256, 256]
    activation_fn: LeakyReLU
  n_envs: 4
  # Training episodes start anywhere (also inside hazards) and go on through failures, as the quickstart's.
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
  # Polyak-averaged targets, 1% of the way after every gradient step (the quickstart's rate)
  tau: 0.01
  noise_type: normal
  noise_std: 0.3

# ManiSkill G1 apple-in-bowl: the head camera (scratch_cnn XS, trained with the critic) beside the 25 joints'
# positions and velocities; the margin is a failure classifier's h(z) (the simulator labels contacts only):
# --hyperparams "margin={classifier: PATH}". Each episode starts after 0-70 steps of the scripted nominal, so the
# critic learns in the states where a shield takes over (carrying the apple over the bowl, lowering it).
sb3_hjsafe/G1PlaceAppleInBowl-v0:
  n_timesteps: 30000
  policy: MultiInputPolicy
  backbone: scratch_cnn
  backbone_kwargs:
    size: XS
  finetune: true
  backbone_lr: 0.0005
  n_envs: 2
  env_wrapper:
    - sb3_hjsafe.wrappers.roll_in.ReferenceRollIn:
        max_steps: 70
  # a touch lasts a few steps (20 steps a second): gamma 0.9 looks about 10 steps (0.5 s) ahead
  gamma: 0.9
  learning_rate: 0.0003
  buffer_size: 30000
  learning_starts: 1000
  batch_size: 64
  train_freq: 1
  gradient_steps: 1
  tau: 0.005
  noise_type: normal
  noise_std: 0.2

default:
  n_timesteps: 100000
  policy: CnnPolicy
  gamma: 0.95
  learning_rate: 0.0003
  buffer_size: 100000
  learning_starts: 2000
  batch_size: 64
