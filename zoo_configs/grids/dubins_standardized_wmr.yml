# The Dubins table's WM-R row on today's recipe: the ResNet trained with a DINO-WM world model (the paper's WM-R;
# zoo_configs/dubins/world_model_wmr.yml: frameskip 5, reconstruction weight 30), then frozen as the critic's encoder,
# its tokens standardised (standardize_tokens, as the frozen EfficientNet-Lite0 and DINOv2-S rows of
# dubins_standardized.yml), on zoo_configs/dubins/hjdqn_pretrained.yml and that grid's evaluation, unchanged. The
# world model's dataset is dubins.yml's (noisy PID episodes from starts anywhere, the hazards included). Critic-only
# (WM-R's frameskip 5 gives no one-step lookahead). Three seeds; fixed before any of its cells ran.
#   sb3-hjsafe grid zoo_configs/grids/dubins_standardized_wmr.yml
#   sb3-hjsafe report runs/grid/dubins_standardized_wmr
env: sb3_hjsafe/DubinsCar-v0
algo: hjdqn
seeds: [0, 1, 2]
training: [frozen]
modes: [critic]
checkpoint_freq: 20000
dataset:
  episodes: 200
  noise: 0.5
  env_kwargs: {start_box: 3.0, start_in_failure: true}
# dubins_standardized.yml's evaluation, unchanged
evaluate:
  episodes: 50
  tau: auto
  tau_tolerance: 0.95
  checkpoints: true
  starts: recoverable
  validation_side_by_side: 10
backbones:
  wmr:
    config: zoo_configs/dubins/hjdqn_pretrained.yml
    world_model: {config: zoo_configs/dubins/world_model_wmr.yml}
    hyperparams:
      backbone: wmr
      backbone_kwargs: {weights: "{world_model}"}
      policy_kwargs:
        net_arch: [256, 256]
        activation_fn: LeakyReLU
        features_extractor_kwargs: {standardize_tokens: true}
resources: {cpus: 1, gpus: 0}
