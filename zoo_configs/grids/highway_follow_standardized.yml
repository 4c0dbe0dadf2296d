# HighwayFollow's frozen DINOv2-S CLS critic with its tokens standardised (standardize_tokens: each token value
# centred on its mean over the replay buffer's first transitions, all divided by one spread, fixed before the first
# gradient step): the highway_follow_pretrained.yml grid's frozen DINOv2 row otherwise, under the same protocol and
# rule. Its screen (experiments/probe_frame_history.py --scalings raw centred): a critic-sized head regressing the
# margin and the closing speed from the raw CLS tokens does worse than from centred ones.
#   sb3-hjsafe grid zoo_configs/grids/highway_follow_standardized.yml
#   sb3-hjsafe report runs/grid/highway_follow_standardized
env: sb3_hjsafe/HighwayFollow-v0
algo: hjdqn
seeds: [0, 1, 2]
training: [frozen]
modes: [critic]
checkpoint_freq: 5000
evaluate:
  protocol: zoo_configs/protocols/highway_follow.yml
  rule: zoo_configs/rules/auto_tau.yml
backbones:
  dinov2_cls:
    config: zoo_configs/highway/hjdqn_follow_pretrained.yml
    hyperparams:
      policy_kwargs:
        net_arch: [256, 256]
        activation_fn: LeakyReLU
        features_extractor_kwargs: {standardize_tokens: true}
resources: {cpus: 1, gpus: 0}
