# Car following on highway-env (sb3_hjsafe/HighwayFollow-v0): the Scratch CNN on stacked frames trained with the
# critic, and a frozen EfficientNet-Lite0; critic-only, around the env's FollowPID; three seeds.
#   sb3-hjsafe grid zoo_configs/grids/highway_follow.yml
env: sb3_hjsafe/HighwayFollow-v0
algo: hjdqn
seeds: [0, 1, 2]
modes: [critic]
evaluate:
  episodes: 50
  tau: auto
  tau_candidates: [0, 2, 4, 6, 8]
backbones:
  scratch_cnn:
    training: [finetuned]
  efficientnet_lite0:
    training: [frozen, partial]
    hyperparams: {backbone_kwargs: {pretrained: true, image_size: 64}}
resources: {cpus: 1, gpus: 0}
