# The paper's Dubins grid: Scratch, WM-R, EfficientNet-Lite0 and DINOv2-S CLS; the pre-trained backbones frozen and
# with their last block trained; critic-only and (frozen backbones) dynamics lookahead; three seeds.
#   sb3-hjsafe grid zoo_configs/grids/dubins.yml                  # runs/grid/dubins; run again to resume
#   sb3-hjsafe grid zoo_configs/grids/dubins.yml --backend ray    # the same steps as Ray tasks
# Every field: docs/guide/grid.md.
env: sb3_hjsafe/DubinsCar-v0
algo: hjdqn
seeds: [0, 1, 2]
training: [frozen, partial]
partial_blocks: 1
modes: [critic, lookahead]
# One dataset for the world models: noisy PID episodes from starts anywhere (also in the hazards), the states the
# critic is trained on.
dataset:
  episodes: 200
  noise: 0.5
  env_kwargs: {start_box: 3.0, start_in_failure: true}
# The main job's protocol: tau chosen on validation seeds, 50 recoverable test starts.
evaluate:
  episodes: 50
  tau: auto
  starts: recoverable
backbones:
  scratch_cnn:  # the paper's Scratch: a CNN trained with the critic (zoo_configs/hjdqn.yml)
    training: [finetuned]
  wmr:  # WM-R: the ResNet trained with the world model (frameskip 5, so no lookahead), then frozen or its last stage trained
    config: zoo_configs/dubins/hjdqn_efficientnet_lite0.yml
    hyperparams: {backbone_kwargs: {weights: "{world_model}"}}
    world_model: {config: zoo_configs/dubins/world_model_wmr.yml}
    modes: [critic]
  efficientnet_lite0:
    config: zoo_configs/dubins/hjdqn_efficientnet_lite0.yml
    world_model: {config: zoo_configs/dubins/world_model_efficientnet_lite0.yml}
  dinov2_cls:
    config: zoo_configs/dubins/hjdqn_dinov2_cls.yml
    world_model: {config: zoo_configs/dubins/world_model_dinov2_cls.yml}
resources: {cpus: 2, gpus: 0}
