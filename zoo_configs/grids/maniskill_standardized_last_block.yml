# ManiSkill G1 apple-in-bowl's DINOv2-S CLS critic (56 px) with its last block trained at a tenth of the head's rate
# (the paper's fine-tuning on CPU terms) on standardised tokens (standardize_tokens, fitted with the pre-trained
# top's statistics on the replay buffer's first transitions before the first gradient step, and fixed): the frozen
# DINOv2-S row of maniskill_standardized.yml with its last block trained. Otherwise unchanged: the recipe
# (zoo_configs/maniskill/hjddpg_pretrained.yml), the h(z) of the failure classifier on the frozen DINOv2-S (it runs
# its own last block on the critic's stored trunk outputs), the task's shipped protocol and the default rule around
# the pick-and-place script, three seeds, 15,000 steps each. The dataset and classifier options equal
# maniskill_standardized.yml's. Fixed before any of its cells ran.
#   sb3-hjsafe grid zoo_configs/grids/maniskill_standardized_last_block.yml
#   sb3-hjsafe report runs/grid/maniskill_standardized_last_block
env: sb3_hjsafe/G1PlaceAppleInBowl-v0
algo: hjddpg
seeds: [0, 1, 2]
n_timesteps: 15000
training: [partial]
partial_blocks: 1
modes: [critic]
checkpoint_freq: 2500
dataset:
  episodes: 240
  noise: 0.05
  seed: 100000
hyperparams:
  margin: {classifier: "{classifier}"}
  policy_kwargs:
    features_extractor_kwargs: {standardize_tokens: true}
evaluate:
  protocol: zoo_configs/protocols/maniskill.yml
  rule: zoo_configs/rules/auto_tau.yml
backbones:
  dinov2_cls:
    config: zoo_configs/maniskill/hjddpg_pretrained.yml
resources: {cpus: 1, gpus: 0}
