# HJDQN with a small keypoint CNN (spatial-softmax head; sb3_hjsafe.common.torch_layers.KeypointCNN) trained from
# scratch with the critic: the quickstart's encoder before the registry's scratch_cnn replaced it.
sb3_hjsafe/DubinsCar-v0:
  n_timesteps: 60000
  policy: CnnPolicy
  policy_kwargs:
    features_extractor_class: KeypointCNN
    features_extractor_kwargs: {channels: 16, keypoints: 16, features_dim: 128}
    net_arch: [256, 256]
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
